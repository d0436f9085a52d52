"""Warehouse-v0: episodes and steps to an optimal route after each drift type, per method (docs/warehouse.md).

The measurement is ``tests/test_warehouse.py``'s ``compare`` (the compiled core, 10 seeds x each drift's
affected robots; RL without pi*_old, RL with pi*_old, and the paper's scheme with its detector's steps
counted), which the test checks against bounds; this script runs it for every drift and publishes it:

    python benchmarks/bench_warehouse.py [--publish]

``--publish`` writes the per-method means to ``docs/results/warehouse/warehouse_budget.json`` and the table
(:func:`table_rows`) to ``docs/results/warehouse_budget.csv``, which ``scripts/tables.py`` also writes from
the JSON.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RAW = ROOT / "docs" / "results" / "warehouse" / "warehouse_budget.json"
HEADER = [
    "drift",
    "RL without pi*_old: episodes / steps (unreached)",
    "RL with pi*_old",
    "incremental",
    "steps ratio incremental / without, / with",
]


def _steps(value: float) -> str:
    """Steps as the page writes them: thousands set apart by a space."""
    return f"{value:,.0f}".replace(",", " ")


def table_rows(raw: dict[str, Any]) -> list[list[str]]:
    """The published table from the per-method means of every drift, header first."""
    rows = [HEADER]
    for drift, result in raw["drifts"].items():
        runs = result["runs"]
        cells = []
        for method in ("without", "with", "incremental"):
            m = result[method]
            unreached = f"{m['unreached']} of {runs}" if m["unreached"] else "0"
            cells.append(f"{m['episodes']:.1f} / {_steps(m['steps'])} ({unreached})")
        inc = result["incremental"]["steps"]
        ratios = f"{inc / result['without']['steps']:.2f}, {inc / result['with']['steps']:.2f}"
        rows.append([drift, *cells, ratios])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--publish", action="store_true", help="write the raw means and the docs' table")
    args = parser.parse_args()
    sys.path.insert(0, str(ROOT / "tests"))  # the test module holds the measurement (and its conftest schedule)
    from sb3_incrl.experiments.results import publish_results

    import test_warehouse

    drifts = {}
    for drift, (_, _, robots) in test_warehouse.DRIFTS.items():
        started = time.perf_counter()
        drifts[drift] = {"runs": len(robots) * len(test_warehouse.SEEDS), **test_warehouse.compare(drift)}
        print(f"{drift}: {drifts[drift]} ({time.perf_counter() - started:.0f} s)", flush=True)
    raw = {"seeds": len(test_warehouse.SEEDS), "drifts": drifts}
    for row in table_rows(raw):
        print(" | ".join(row))
    if args.publish:
        written = publish_results(RAW, raw, {"warehouse_budget": table_rows(raw)})
        print("wrote " + ", ".join(str(path.relative_to(ROOT)) for path in written))


if __name__ == "__main__":
    main()
