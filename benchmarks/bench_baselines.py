"""The baselines after a drift, from the same pre-trained Q and model, as a table (docs/guide/tabular_q.md shows it).

    python benchmarks/bench_baselines.py --problem maze --runs 6
    python benchmarks/bench_baselines.py --publish    # the docs' table: maze, 6 runs, RL with pi*_old first
    python benchmarks/bench_baselines.py --problem shortcut-maze-book --episodes 300 --kappa 1e-3 \
        --methods dyna-q,dyna-q+,prioritized-sweeping,incremental

Per method (mean over runs, epsilon-greedy, the protocol's post-drift schedule): steps per episode
over the first 100 episodes, total interaction (learning + detector), planning backups (compute),
the episode after which the greedy route is first optimal (-1: never) with the real steps until then,
how many runs got there, and wall seconds.

``--publish`` (Maze-v0, every method of :data:`PUBLISHED`) writes every run's numbers to
``docs/results/baselines/baselines_maze.json`` and the table (:func:`table_rows`) to
``docs/results/baselines_maze.csv``, which ``scripts/tables.py`` also writes from the JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
from sb3_incrl.experiments import baselines
from sb3_incrl.experiments.engine import Protocol, pretrain, stage_rng
from sb3_incrl.experiments.methods import after_drift
from sb3_incrl.experiments.problems import PROBLEMS
from sb3_incrl.experiments.registry import METHODS, Method
from sb3_incrl.experiments.results import publish_results

ROOT = Path(__file__).resolve().parent.parent
RAW = ROOT / "docs" / "results" / "baselines" / "baselines_maze.json"
#: the methods of the published table (docs/guide/tabular_q.md), in its order
PUBLISHED = "with,incremental,replan,dyna-q,dyna-q+,prioritized-sweeping,prql"
#: the per-run numbers, in the order of a run's tuple
FIELDS = ("steps_first_100", "total_steps", "planning_backups", "episodes_to_optimal", "steps_until_optimal",
          "seconds")


def label(method: str, kappa: float) -> str:
    """A method's row label in the published table."""
    if method == "incremental":
        return f"{METHODS[method].label} (m = 12)"
    if method == "dyna-q+":
        said = f"{kappa:.0e}".replace("e-0", "e-") if kappa < 0.01 else f"{kappa:g}"  # 1e-3, 0.1
        return f"{METHODS[method].label} (kappa {said})"
    return METHODS[method].label


def table_rows(raw: dict[str, Any]) -> list[list[str]]:
    """The published table (``docs/results/baselines_maze.csv``) from every run's numbers, header first: means over
    the runs; the episode after which the greedy route is first optimal over the runs that got there (and how many
    never did); bold, the least total interaction."""
    header = ["method", "mean steps, first 100 episodes",
              f"total interaction, {raw['episodes']} episodes (learning + detector)", "planning backups",
              "greedy route optimal after episode"]
    totals = {m: float(np.mean([r["total_steps"] for r in runs])) for m, runs in raw["methods"].items()}
    rows = [header]
    for m, runs in raw["methods"].items():
        reached = [r["episodes_to_optimal"] for r in runs if r["episodes_to_optimal"] >= 0]
        first = f"{np.mean(reached):.1f}" if reached else "never"
        first = "0" if first == "0.0" else first
        if len(reached) < len(runs):
            first += f" ({len(runs) - len(reached)}/{len(runs)} never)"
        total = f"{totals[m]:,.0f}"
        rows.append([label(m, raw["kappa"]), f"{np.mean([r['steps_first_100'] for r in runs]):,.1f}",
                     f"**{total}**" if totals[m] == min(totals.values()) else total,
                     f"{np.mean([r['planning_backups'] for r in runs]):,.0f}", first])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--problem", default="maze", choices=sorted(PROBLEMS))
    parser.add_argument("--methods", default="incremental,replan,dyna-q,dyna-q+,prioritized-sweeping,prql")
    parser.add_argument("--runs", type=int, default=6)
    parser.add_argument("--episodes", type=int, default=Protocol.episodes)
    parser.add_argument("--kappa", type=float, default=baselines.DEFAULTS.kappa, help="Dyna-Q+'s bonus weight")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--publish", action="store_true", help="Maze-v0, the published methods; write the raw runs "
                        "and the docs' table")
    args = parser.parse_args()
    if args.publish:
        args.problem, args.methods = "maze", PUBLISHED
    options = dataclasses.replace(baselines.DEFAULTS, kappa=args.kappa)
    METHODS["dyna-q+"] = Method("dyna-q+", "Dyna-Q+", baselines.start_from_old,
                                baselines.planning_learner("dyna_q_plus", options))
    methods = args.methods.split(",")
    problem, protocol = PROBLEMS[args.problem], Protocol(episodes=args.episodes)
    original, drifted = problem.tables(False, protocol.gamma), problem.tables(True, protocol.gamma)
    rows: dict[str, list[tuple[float, ...]]] = {m: [] for m in methods}
    for run in range(args.runs):
        q_old, model_old, _ = pretrain(original, protocol, "epsilon_greedy",
                                       stage_rng(args.seed, run, "epsilon_greedy", "pretrain"))
        for m in methods:
            r = after_drift(m, q_old, model_old, drifted, protocol, "epsilon_greedy", args.seed, run)
            first = r["episodes_to_optimal"]
            until = r["detector_steps"] + int(r["steps"][:first].sum()) if first >= 0 else np.nan
            rows[m].append((r["steps"][:100].mean(), r["total_steps"], r["planning_backups"], first, until,
                            r["seconds"]))
    print(f"{args.problem}: {args.runs} runs, {args.episodes} episodes after the drift, epsilon-greedy, "
          f"Dyna-Q+ kappa {args.kappa:g}; optimal route {original.optimal_steps} -> {drifted.optimal_steps} steps")
    print("| method | mean steps, first 100 episodes | total interaction | planning backups | "
          "first optimal after episode | real steps until then | runs optimal | seconds |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for m in methods:
        a = np.array(rows[m], dtype=float)
        reached = a[:, 3] >= 0
        first = f"{a[reached, 3].mean():.1f}" if reached.any() else "never"
        until = f"{np.nanmean(a[:, 4]):,.0f}" if reached.any() else "-"
        print(f"| {METHODS[m].label} | {a[:, 0].mean():.1f} | {a[:, 1].mean():,.0f} | {a[:, 2].mean():,.0f} | "
              f"{first} | {until} | {int(reached.sum())}/{len(a)} | {a[:, 5].mean():.1f} |")
    if args.publish:
        raw = {"problem": args.problem, "runs": args.runs, "episodes": args.episodes, "kappa": args.kappa,
               "seed": args.seed, "exploration": "epsilon_greedy",
               "methods": {m: [dict(zip(FIELDS, (None if np.isnan(x) else float(x) for x in run))) for run in rows[m]]
                           for m in methods}}
        written = publish_results(RAW, raw, {"baselines_maze": table_rows(raw)})
        print("wrote " + ", ".join(str(path.relative_to(ROOT)) for path in written))


if __name__ == "__main__":
    main()
