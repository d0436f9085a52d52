"""Dyna-Q+'s bonus weight kappa on the +-100 blocking and shortcut mazes (docs/benchmark.md shows the table).

    python benchmarks/bench_kappa.py --runs 10                 # print the table
    python benchmarks/bench_kappa.py --runs 100 --publish      # the docs' table and its raw cells

Each run pre-trains once per problem (the benchmark's protocol, epsilon-greedy, seed 0), then Dyna-Q+ learns
from that Q and model with each kappa of :data:`KAPPAS`. kappa 1e-3 is the benchmark's ``dyna-q+`` and kappa 0.1
its ``dyna-q+-scaled`` (1e-3 x the +-100 reward scale), the same methods on the same random streams, so their
cells are the benchmark's; the other kappas are methods of their own here. Per cell the benchmark's
``cell_summary``: total interaction and its ratio to the physical limit, episodes and steps until the greedy
policy is optimal (mean and median over the runs that got there).

``--publish`` writes the cells (a ``summary.json``'s ``cells`` and ``limits``) to
``docs/results/kappa/kappa.json`` and the table (:func:`table_rows`) to ``docs/results/benchmark_kappa.csv``,
which ``scripts/tables.py`` also writes from the JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from sb3_incrl.experiments import baselines
from sb3_incrl.experiments.benchmark import (
    TIMED,
    cell_summary,
    limit_record,
    optimal_runs_text,
    pooled_cells,
    steps_to_optimal_text,
    total_text,
)
from sb3_incrl.experiments.engine import Protocol
from sb3_incrl.experiments.methods import run_one
from sb3_incrl.experiments.problems import PROBLEMS
from sb3_incrl.experiments.registry import METHODS, Method, register_method
from sb3_incrl.experiments.results import publish_results

ROOT = Path(__file__).resolve().parent.parent
RAW = ROOT / "docs" / "results" / "kappa" / "kappa.json"
PROBLEMS_RUN = ("blocking-maze", "shortcut-maze")
EXPLORATION = "epsilon_greedy"
#: kappa -> the method that runs it (the registry's where it has one)
KAPPAS = {"1e-3": "dyna-q+", "1e-2": "dyna-q+-kappa-1e-2", "0.1": "dyna-q+-scaled", "0.3": "dyna-q+-kappa-0.3"}


def register_kappas() -> None:
    """The kappas the registry has no method for, as methods (Dyna-Q+ with that kappa, unscaled)."""
    for kappa, name in KAPPAS.items():
        if name not in METHODS:
            options = dataclasses.replace(baselines.DEFAULTS, kappa=float(kappa))
            learn = baselines.planning_learner("dyna_q_plus", options)
            register_method(Method(name, f"Dyna-Q+ (kappa {kappa})", baselines.start_from_old, learn))


def table_rows(raw: Mapping[str, Any]) -> list[list[str]]:
    """The published table, header first: per kappa, the blocking maze's total (ratio) and episodes until the
    greedy policy is optimal, the shortcut maze's total (ratio), runs optimal and steps until then."""
    cells = pooled_cells([raw])
    header = [
        "kappa",
        "blocking maze: total (/ limit)",
        "blocking: greedy optimal after (episodes)",
        "shortcut maze: total (/ limit)",
        "shortcut: greedy policy optimal (runs)",
        "shortcut: steps until optimal (mean, median)",
    ]
    rows = [header]
    for kappa, method in raw["kappas"].items():
        blocking, shortcut = (cells[p, EXPLORATION, method] for p in PROBLEMS_RUN)
        after = "never" if blocking["episodes_to_optimal"] is None else f"{blocking['episodes_to_optimal']:.1f}"
        if blocking["runs_never_optimal"]:
            after += f" ({blocking['runs_never_optimal']} never)"
        rows.append(
            [kappa, total_text(blocking), after, total_text(shortcut), optimal_runs_text(shortcut),
             steps_to_optimal_text(shortcut)]
        )
    return rows


def measure(runs: int, seed: int) -> dict[str, Any]:
    """Every kappa's cell on both problems over ``runs`` runs (the benchmark's summary layout)."""
    register_kappas()
    protocol, methods = Protocol(), list(KAPPAS.values())
    cells, limits = [], {}
    for name in PROBLEMS_RUN:
        problem = PROBLEMS[name]
        limit = limit_record(problem, protocol, EXPLORATION)
        records = [run_one(problem, protocol, EXPLORATION, seed, i, methods) for i in range(runs)]
        for method in methods:  # wall seconds left out, as a benchmark's summary.json leaves them
            cell = cell_summary(records, method, limit, METHODS[method].label)
            kept = {k: v for k, v in cell.items() if k not in TIMED}
            cells.append({"problem": name, "exploration": EXPLORATION, "kind": "deterministic", **kept})
        limits[f"{name}/{EXPLORATION}"] = {k: v for k, v in limit.items() if k != "per_episode"}
    return {"seed": seed, "runs": runs, "protocol": protocol.to_dict(), "kappas": KAPPAS, "cells": cells,
            "limits": limits}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--publish", action="store_true", help="write the raw cells and the docs' table")
    args = parser.parse_args()
    began = time.process_time()
    raw = measure(args.runs, args.seed)
    print(f"{args.runs} runs, seed {args.seed}, {time.process_time() - began:.0f} CPU-s")
    for row in table_rows(raw):
        print("| " + " | ".join(row) + " |")
    if args.publish:
        written = publish_results(RAW, raw, {"benchmark_kappa": table_rows(raw)})
        print("wrote " + ", ".join(str(path.relative_to(ROOT)) for path in written))


if __name__ == "__main__":
    main()
