"""The baselines after a drift, from the same pre-trained Q and model, as a table (docs/guide/tabular_q.md shows it).

    python benchmarks/bench_baselines.py --problem maze --runs 6
    python benchmarks/bench_baselines.py --problem shortcut-maze-book --episodes 300 --kappa 1e-3 \
        --methods dyna-q,dyna-q+,prioritized-sweeping,incremental

Per method (mean over runs, epsilon-greedy, the protocol's post-drift schedule): steps per episode
over the first 100 episodes, total interaction (learning + detector), planning backups (compute),
the episode after which the greedy route is first optimal (-1: never) with the real steps until then,
how many runs got there, and wall seconds.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from sb3_incrl.experiments import baselines
from sb3_incrl.experiments.engine import Protocol, pretrain, stage_rng
from sb3_incrl.experiments.methods import after_drift
from sb3_incrl.experiments.registry import METHODS, Method
from sb3_incrl.experiments.problems import PROBLEMS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--problem", default="maze", choices=sorted(PROBLEMS))
    parser.add_argument("--methods", default="incremental,replan,dyna-q,dyna-q+,prioritized-sweeping,prql")
    parser.add_argument("--runs", type=int, default=6)
    parser.add_argument("--episodes", type=int, default=Protocol.episodes)
    parser.add_argument("--kappa", type=float, default=baselines.DEFAULTS.kappa, help="Dyna-Q+'s bonus weight")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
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


if __name__ == "__main__":
    main()
