"""MiniGrid DistShift1 -> DistShift2 per seed (docs/minigrid.md), published from ``examples/minigrid_distshift.py``.

The measurement is the example's (``after_drift`` with and without ``IncrementalAdapt``, ``from_scratch``);
this script runs it and writes every seed's numbers (needs the ``minigrid`` extra):

    python benchmarks/bench_minigrid.py [--seeds 5] [--budget 60000] [--publish]

``--publish`` writes them to ``docs/results/minigrid/minigrid_distshift.json`` and the table
(:func:`table_rows`) to ``docs/results/minigrid_distshift.csv``, which ``scripts/tables.py`` also writes
from the JSON (without importing MiniGrid).
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RAW = ROOT / "docs" / "results" / "minigrid" / "minigrid_distshift.json"
HEADER = ["seed", "incremental: learning steps", "+ detector steps", "old policy", "from scratch"]


def table_rows(raw: dict[str, Any]) -> list[list[str]]:
    """The published table from every seed's steps (None: not within the budget), header first."""
    never = f"> {raw['budget']:,}"
    rows = [HEADER]
    for r in raw["seeds"]:
        cells = [r["incremental"], r["detector_steps"], r["old_policy"], r["from_scratch"]]
        rows.append([str(r["seed"]), *(never if c is None else f"{c:,}" for c in cells)])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--budget", type=int, default=60_000)
    parser.add_argument("--publish", action="store_true", help="write the raw steps and the docs' table")
    args = parser.parse_args()
    spec = importlib.util.spec_from_file_location("minigrid_distshift", ROOT / "examples" / "minigrid_distshift.py")
    assert spec is not None and spec.loader is not None
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)

    from sb3_incrl.experiments.results import publish_results

    seeds = []
    for seed in range(args.seeds):
        started = time.perf_counter()
        steps, detector = example.after_drift(seed, args.budget, adapt=True)
        old, _ = example.after_drift(seed, args.budget, adapt=False)
        scratch = example.from_scratch(seed, args.budget)
        seeds.append(
            {
                "seed": seed,
                "incremental": steps,
                "detector_steps": int(detector),
                "old_policy": old,
                "from_scratch": scratch,
            }
        )
        print(f"{seeds[-1]} ({time.perf_counter() - started:.0f} s)", flush=True)
    raw = {"budget": args.budget, "drift_at": example.DRIFT_AT, "seeds": seeds}
    for row in table_rows(raw):
        print(" | ".join(row))
    if args.publish:
        written = publish_results(RAW, raw, {"minigrid_distshift": table_rows(raw)})
        print("wrote " + ", ".join(str(path.relative_to(ROOT)) for path in written))


if __name__ == "__main__":
    main()
