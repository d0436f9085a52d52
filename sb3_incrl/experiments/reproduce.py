"""``sb3-incrl reproduce maze|simple-maze|warehouse``: the paper's experiments, their CSV, JSON and figures.

Runs ``--runs`` independent runs of the protocol (``docs/protocol.md``) per exploration and
problem, spread over ``--jobs`` processes, writes each finished run at once (so a restart
with the same arguments and ``--out`` resumes), then the steps CSV, the JSON summary and the
figures, and prints the summary table. A maze is one problem: one figure per exploration.
The warehouse is one part per drift type, each with one problem per robot it affects:
results are averaged over a part's robots and runs, one figure per part (a panel per
exploration), and one picture per part of the layout before and after the drift with the
robots' greedy routes of run 0 drawn on it.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, cast

from sb3_incrl.core.qlearning import EXPLORATIONS
from sb3_incrl.envs.warehouse import Warehouse
from sb3_incrl.experiments import results
from sb3_incrl.experiments.dispatch import BACKENDS
from sb3_incrl.experiments.engine import Protocol
from sb3_incrl.experiments.figures import Panel, plot_learning_steps, plot_panels, plot_pictures
from sb3_incrl.experiments.methods import PAPER_METHODS, run_one
from sb3_incrl.experiments.problems import EXPERIMENTS, Experiment, Problem
from sb3_incrl.experiments.registry import method_label
from sb3_incrl.experiments.run_folder import Done, Options, Stage, Task, drive, jobs, out_dir, positive_int
from sb3_incrl.jsonio import write_json_atomic

#: the LoCA benchmarks (``experiments/loca_report.py``)
LOCA_EXPERIMENTS = ("loca", "loca2", "loca-sizes")
#: NS-Gym's own evaluation of the package's learners (``experiments/nsgym_eval.py``)
NSGYM_EXPERIMENTS = ("nsgym",)
#: ``--engine`` choices: both give the same record per run (see ``_runner``)
ENGINES = ("batch", "sb3")
#: bumped when the run files change meaning, so that an old folder is not resumed by mistake
FORMAT = 2  # 2: greedy routes judged by return and recorded


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "problem", choices=sorted([*EXPERIMENTS, *LOCA_EXPERIMENTS, *NSGYM_EXPERIMENTS]), help="which experiment"
    )
    parser.add_argument(
        "--runs",
        type=positive_int,
        default=None,
        help="independent runs per exploration (default 100; loca, loca2: every method's and reference agent's "
        "runs, default a budget per method: TabularQ and reference Q-learning 10, mb_vi 2, Sarsa(lambda) and mb_su 5, "
        "the others 3 (loca2: TabularQ 5, the others 3); "
        "nsgym: episodes per cell, default 100 (MCTS 5))",
    )
    parser.add_argument(
        "--episodes",
        type=positive_int,
        default=Protocol.episodes,
        help=f"episodes after the drift (default {Protocol.episodes})",
    )
    parser.add_argument(
        "--exploration",
        choices=[*EXPLORATIONS, "both"],
        default="both",
        help="exploration of every stage (default both, one figure each)",
    )
    parser.add_argument("--jobs", type=jobs, default=-1, help="worker processes (default -1: all cores)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the experiment (default 0)")
    parser.add_argument("--out", type=out_dir, default=None, help="output folder (default results/<problem>)")
    parser.add_argument(
        "--engine",
        choices=ENGINES,
        default="batch",
        help="batch: compiled engine (fast); sb3: TabularQ + IncrementalAdapt via model.learn (slow)",
    )
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="loky",
        help="loky: local processes; ray: a Ray cluster (pip install 'sb3-incrl[ray]')",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--methods",
        default=None,
        help="loca, loca2, loca-sizes, nsgym: comma-separated methods (default: all; loca-sizes: tabular-q, dyna-q, dyna-q+, prioritized-sweeping, incremental)",
    )
    parser.add_argument(
        "--phase-steps",
        type=positive_int,
        nargs=3,
        default=None,
        help="loca, loca2, loca-sizes: steps of phases 1, 2, 3",
    )
    parser.add_argument(
        "--sizes",
        default=None,
        help="loca-sizes: comma-separated grids ROWSxCOLUMNS (default 4x15,4x25,12x25,6x40,8x60; 4x25 is the reference's)",
    )
    parser.add_argument(
        "--reference-code",
        type=Path,
        default=None,
        help="loca: a checkout of chandar-lab/LoCA; runs its agents (qlearning, sarsa_lambda, mb_su, mb_vi) too",
    )
    parser.add_argument(
        "--reference-agents", default=None, help="loca, with --reference-code: comma-separated agents (default: all)"
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="check every run file already in --out and recompute the damaged ones (finished runs "
        "are always kept and resumed)",
    )


def _runner(engine: str):
    if engine == "sb3":
        from sb3_incrl.experiments.sb3_path import run_one_sb3

        return run_one_sb3
    return run_one


def _config(args: argparse.Namespace, protocol: Protocol) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "problem": args.problem,
        "engine": args.engine,
        "seed": args.seed,
        "protocol": protocol.to_dict(),
    }


Records = dict[str, dict[str, list[dict[str, Any]]]]  # problem -> exploration -> runs


def run(args: argparse.Namespace) -> int:
    if args.problem in LOCA_EXPERIMENTS:
        from sb3_incrl.experiments.loca_report import run as run_loca

        return run_loca(args)
    if args.problem in NSGYM_EXPERIMENTS:
        from sb3_incrl.experiments.nsgym_eval import run as run_nsgym

        return run_nsgym(args)
    if args.runs is None:
        args.runs = 100
    experiment = EXPERIMENTS[args.problem]
    protocol = Protocol(episodes=args.episodes)
    out = args.out if args.out is not None else Path("results") / args.problem
    explorations = list(EXPLORATIONS) if args.exploration == "both" else [args.exploration]
    nested = not experiment.single
    tasks = [
        Task(
            results.run_path(out, e, i, p.name if nested else None),
            (p, protocol, e, args.seed, i),
            {"problem": p.name, "exploration": e, "run": i},
        )
        for p in experiment.problems
        for e in explorations
        for i in range(args.runs)
    ]
    stage = Stage("runs", _runner(args.engine), tasks, results.RUN_KEYS, f"reproduce {args.problem}")

    def finish(done: Done) -> int:
        runs = iter(done.records["runs"])
        records: Records = {
            p.name: {e: [next(runs) for _ in range(args.runs)] for e in explorations} for p in experiment.problems
        }
        table = _write_outputs(experiment, records, args, out, _config(args, protocol))
        print(table)
        print(
            f"\n{done.computed['runs']} runs computed in {done.seconds:.1f} s ({done.resumed['runs']} resumed); "
            f"results in {out}/"
        )
        return 0

    return drive("sb3-incrl reproduce", out, _config(args, protocol), [stage], Options.from_args(args), finish)


def _write_outputs(
    experiment: Experiment, records: Records, args: argparse.Namespace, out: Path, config: dict[str, Any]
) -> str:
    """The steps CSV, the summary JSON (numbers of the records only: the same for a resumed experiment)
    and the figures; returns the summary table."""
    nested = not experiment.single
    pooled = {part: _pool(records, problems) for part, problems in experiment.parts.items()}
    results.write_steps_csv(out / "steps.csv", _pool(records, experiment.problems), with_problem=nested)
    report: dict[str, Any] = {"config": config, "runs": args.runs}
    if nested:
        summaries = {part: results.summarize(recs) for part, recs in pooled.items()}
        report["summary"] = summaries
        report["problems"] = {name: results.summarize(recs) for name, recs in records.items()}
        table = results.parts_table(summaries)
    else:
        report["summary"] = results.summarize(next(iter(pooled.values())))
        table = results.summary_table(report["summary"])
    write_json_atomic(out / "summary.json", report)
    _figures(experiment, pooled, records, args, out)
    return table


def _pool(records: Records, problems: tuple[Problem, ...]) -> dict[str, list[dict[str, Any]]]:
    """Per exploration, the runs of all ``problems`` (a part: the robots a drift affects)."""
    explorations = next(iter(records.values()))
    return {e: [r for p in problems for r in records[p.name][e]] for e in explorations}


def _figures(
    experiment: Experiment,
    pooled: dict[str, dict[str, list[dict[str, Any]]]],
    records: Records,
    args: argparse.Namespace,
    out: Path,
) -> None:
    """The learning curves (one figure per exploration for one problem, else one per part) and the route pictures."""

    def panel(recs: list[dict[str, Any]], exploration: str, title: str, sep: str = ", ") -> Panel:
        steps = {m: results.steps_matrix(recs, m) for m in PAPER_METHODS}
        runs = f"{args.runs} runs" + (f" x {len(recs) // args.runs} robots" if len(recs) > args.runs else "")
        return Panel(
            steps,
            results.optimal_steps(recs)["drifted"],
            f"{title}{sep}{exploration.replace('_', '-')}, {runs} ({args.engine} engine)",
        )

    if experiment.single:
        problem = experiment.problems[0]
        for exploration, recs in pooled[problem.name].items():
            p = panel(recs, exploration, f"{problem.env_id} after the drift")
            plot_learning_steps(p.steps_by_method, p.optimal_steps, p.title, out / f"{args.problem}_{exploration}.png")
        return
    for part, by_exploration in pooled.items():
        drift = experiment.parts[part][0].drifts[0]["kind"]
        plot_panels(
            [panel(recs, e, f"{args.problem}: {part} ({drift})", "\n") for e, recs in by_exploration.items()],
            out / f"{args.problem}_{part}.png",
        )
        if experiment.route_pictures:
            plot_pictures(
                route_pictures(experiment.parts[part], records),
                f"{args.problem}, {part} ({drift}): greedy routes of run 0 before and after the drift",
                out / f"{args.problem}_{part}_routes.png",
            )


def route_pictures(problems: tuple[Problem, ...], records: Records) -> list[list[tuple[str, Any]]]:
    """Per exploration: the layout with the robots' routes after pre-training, then the drifted
    layout with each method's route after the episodes (run 0; ``render_image(routes=...)``)."""
    original = cast(Warehouse, problems[0].make_env(drifted=False).unwrapped)
    drifted = cast(Warehouse, problems[0].make_env(drifted=True).unwrapped)
    robot = {p.name: p.env_kwargs.get("robot", 0) for p in problems}
    rows = []
    for exploration in records[problems[0].name]:
        runs = {p.name: records[p.name][exploration][0] for p in problems}
        before = {robot[n]: r["pretrain"]["route"] for n, r in runs.items()}
        row = [(f"before the drift ({exploration.replace('_', '-')})", original.render_image(routes=before))]
        for method in PAPER_METHODS:
            after = {robot[n]: r["methods"][method]["route"] for n, r in runs.items()}
            row.append((f"after: {method_label(method)}", drifted.render_image(routes=after)))
        rows.append(row)
    return rows
