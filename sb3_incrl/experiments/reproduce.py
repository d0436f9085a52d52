"""``sb3-incrl reproduce maze|simple-maze``: the paper's maze experiment, its CSV, JSON and figures.

Runs ``--runs`` independent runs of the protocol (``docs/protocol.md``) per exploration,
spread over ``--jobs`` processes, writes each finished run at once (so a restart with the
same arguments and ``--out`` resumes), then the steps CSV, the JSON summary and one figure
per exploration, and prints the summary table.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from sb3_incrl.core.qlearning import EXPLORATIONS
from sb3_incrl.experiments import results
from sb3_incrl.experiments.dispatch import BACKENDS, run_tasks
from sb3_incrl.experiments.engine import METHODS, Protocol, run_one
from sb3_incrl.experiments.figures import plot_learning_steps
from sb3_incrl.experiments.problems import PROBLEMS

#: ``--engine`` choices: both give the same record per run (see ``_runner``)
ENGINES = ("batch", "sb3")
#: bumped when the run files change meaning, so that an old folder is not resumed by mistake
FORMAT = 1


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be >= 1")
    return value


def _jobs(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value == 0 or value < -1:
        raise argparse.ArgumentTypeError(f"{value} is not allowed: give a number of processes >= 1, or -1 for all cores")
    return value


def _out_dir(text: str) -> Path:
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} exists and is not a directory; give a new or an existing folder")
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("problem", choices=sorted(PROBLEMS), help="which experiment")
    parser.add_argument("--runs", type=_positive_int, default=100, help="independent runs per exploration (default 100)")
    parser.add_argument("--episodes", type=_positive_int, default=Protocol.episodes,
                        help=f"episodes after the drift (default {Protocol.episodes})")
    parser.add_argument("--exploration", choices=[*EXPLORATIONS, "both"], default="both",
                        help="exploration of every stage (default both, one figure each)")
    parser.add_argument("--jobs", type=_jobs, default=-1, help="worker processes (default -1: all cores)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the experiment (default 0)")
    parser.add_argument("--out", type=_out_dir, default=None, help="output folder (default results/<problem>)")
    parser.add_argument("--engine", choices=ENGINES, default="batch",
                        help="batch: compiled engine (fast); sb3: TabularQ + IncrementalAdapt via model.learn (slow)")
    parser.add_argument("--backend", choices=BACKENDS, default="loky",
                        help="loky: local processes; ray: a Ray cluster (pip install 'sb3-incrl[ray]')")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _runner(engine: str):
    if engine == "sb3":
        from sb3_incrl.experiments.sb3_path import run_one_sb3

        return run_one_sb3
    return run_one


def _config(args: argparse.Namespace, protocol: Protocol) -> dict[str, Any]:
    return {"format": FORMAT, "problem": args.problem, "engine": args.engine, "seed": args.seed,
            "protocol": protocol.to_dict()}


def _check_resumable(out: Path, config: dict[str, Any]) -> str | None:
    """Why ``out`` cannot hold this experiment, or None (new folder, or the same experiment)."""
    path = out / "config.json"
    if not path.is_file():
        if out.is_dir() and (out / "runs").exists():
            return f"{out} holds runs but no config.json; use another --out"
        return None
    try:
        with open(path) as handle:
            saved = json.load(handle)
    except (OSError, json.JSONDecodeError) as err:
        return f"{path} is unreadable ({err}); use another --out"
    if saved != config:
        changed = sorted(k for k in config if saved.get(k) != config[k])
        return (f"{out} holds a different experiment (differs in: {', '.join(changed)}); "
                "run with the same arguments to resume, or use another --out")
    return None


def run(args: argparse.Namespace) -> int:
    problem = PROBLEMS[args.problem]
    protocol = Protocol(episodes=args.episodes)
    out = args.out if args.out is not None else Path("results") / args.problem
    explorations = list(EXPLORATIONS) if args.exploration == "both" else [args.exploration]
    config = _config(args, protocol)
    problem_why = _check_resumable(out, config)
    if args.backend == "ray" and importlib.util.find_spec("ray") is None:
        problem_why = "--backend ray needs Ray: pip install 'sb3-incrl[ray]'"
    if problem_why:
        print(f"sb3-incrl reproduce: error: {problem_why}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    results.write_json_atomic(out / "config.json", config)

    todo = [(e, i) for e in explorations for i in range(args.runs) if results.load_run(out, e, i) is None]
    done = len(explorations) * args.runs - len(todo)
    started = time.perf_counter()
    tasks = [(problem, protocol, e, args.seed, i) for e, i in todo]
    bar = tqdm(total=len(explorations) * args.runs, initial=done, unit="run", desc=f"reproduce {args.problem}",
               disable=args.no_progress, file=sys.stderr)
    with bar:
        for record in run_tasks(_runner(args.engine), tasks, args.jobs, args.backend):
            results.save_run(out, record)
            bar.update()
    elapsed = time.perf_counter() - started

    records = {e: [results.load_run(out, e, i) for i in range(args.runs)] for e in explorations}
    results.write_steps_csv(out / "steps.csv", records)
    summary = results.summarize(records)
    results.write_json_atomic(out / "summary.json", {"config": config, "runs": args.runs,
                                                     "computed_runs": len(todo), "resumed_runs": done,
                                                     "seconds": elapsed, "summary": summary})
    for exploration, recs in records.items():
        steps = {m: results.steps_matrix(recs, m) for m in METHODS}
        title = (f"{problem.env_id} after the drift, {exploration.replace('_', '-')}, "
                 f"{args.runs} runs ({args.engine} engine)")
        plot_learning_steps(steps, recs[0]["optimal_steps"]["drifted"], title,
                            out / f"{args.problem}_{exploration}.png")
    print(results.summary_table(summary))
    print(f"\n{len(todo)} runs computed in {elapsed:.1f} s ({done} resumed); results in {out}/")
    return 0
