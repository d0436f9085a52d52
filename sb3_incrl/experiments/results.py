"""Results of a reproduction on disk (plain JSON and CSV) and their summary.

Layout of an output folder::

    config.json                     what was run (problem, engine, seed, protocol): resume checks it
    runs/<exploration>/run_0007.json one file per finished run, written atomically
    steps.csv                       steps of every episode after the drift, one row per run and method
    summary.json                    the numbers of the summary table, per exploration and method
    timing.json                     wall seconds, runs computed and resumed by the last command
    <problem>_<exploration>.png     the figures

An experiment of several problems (the warehouse: drift types x robots) puts each problem's
runs in ``runs/<problem>/<exploration>/``, adds a ``problem`` column to ``steps.csv``, and
summarizes per part (drift type, pooling its robots' runs) and per problem.

A run file exists only once its run is complete (written to a temporary name, flushed, then
renamed; see :mod:`sb3_incrl.experiments.run_folder`), so an interrupted reproduction restarted
with the same ``--out`` recomputes exactly the missing runs; ``timing.json`` holds the wall time
and how many runs were computed and resumed (everything else is the same after a resume).
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_incrl.experiments.methods import PAPER_METHODS
from sb3_incrl.experiments.registry import method_label
from sb3_incrl.jsonio import write_json_atomic, write_text_atomic

#: episodes after the drift averaged in the summary's first column (the paper's early phase)
EARLY_EPISODES = 100


def run_path(out: Path, exploration: str, run_index: int, problem: str | None = None) -> Path:
    """Where a run is saved: ``runs/[<problem>/]<exploration>/run_0007.json`` (no problem folder for one problem)."""
    folder = out / "runs" if problem is None else out / "runs" / problem
    return folder / exploration / f"run_{run_index:04d}.json"


#: what every run record holds (a file without them is damaged)
RUN_KEYS = ("exploration", "run", "problem", "methods", "pretrain", "optimal_steps")


def steps_matrix(records: Sequence[Mapping[str, Any]], method: str) -> np.ndarray:
    """Steps of each episode after the drift, ``(runs, episodes)``, for one method."""
    return np.array([r["methods"][method]["steps"] for r in records], dtype=np.int64)


def write_steps_csv(
    path: Path, records_by_exploration: Mapping[str, Sequence[Mapping[str, Any]]], with_problem: bool = False
) -> None:
    """One row per ([problem,] exploration, method, run): the steps of episodes 1..N after the drift."""
    first = ["problem"] if with_problem else []
    rows: list[list[Any]] = []
    for exploration, records in records_by_exploration.items():
        for method in PAPER_METHODS:
            for record in records:
                steps = record["methods"][method]["steps"]
                if not rows:
                    rows.append([*first, "exploration", "method", "run", *range(1, len(steps) + 1)])
                problem = [record["problem"]] if with_problem else []
                rows.append([*problem, exploration, method, record["run"], *steps])
    write_csv_atomic(path, rows)


def write_csv_atomic(path: Path, rows: Iterable[Sequence[Any]], lineterminator: str = "\r\n") -> None:
    """Write CSV rows atomically (see :func:`sb3_incrl.jsonio.atomic_path`)."""
    text = io.StringIO(newline="")
    csv.writer(text, lineterminator=lineterminator).writerows(rows)
    write_text_atomic(path, text.getvalue())


def publish_table(name: str, rows: Iterable[Sequence[Any]], folder: str | os.PathLike = "docs/results") -> Path:
    """Write a measured table as ``<folder>/<name>.csv`` (header row first, cells as shown).

    The published-table contract: the pages show it between ``<!-- table: <name> -->`` and
    ``<!-- /table -->``, and ``python scripts/tables.py`` rewrites those blocks from this file.
    """
    path = Path(folder) / f"{name}.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_csv_atomic(path, rows, lineterminator="\n")  # as scripts/tables.py writes every results CSV
    return path


def publish_results(raw_path: str | os.PathLike, raw: Any, tables: Mapping[str, Iterable[Sequence[Any]]]) -> list[Path]:
    """Write a benchmark's raw results as JSON at ``raw_path`` (``docs/results/<topic>/<name>.json``) and each
    table written from them with :func:`publish_table` into ``docs/results`` (``raw_path``'s grandparent),
    where ``scripts/tables.py``'s ``SOURCES`` names the function that writes it from that raw file; the
    paths written, the raw file first."""
    raw_path = Path(raw_path)
    raw_path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(raw_path, raw, indent=1)
    return [raw_path, *(publish_table(name, rows, raw_path.parent.parent) for name, rows in tables.items())]


def _mean(values: Iterable[float]) -> float | None:
    values = list(values)
    return float(np.mean(values)) if values else None


def summarize_method(records: Sequence[Mapping[str, Any]], method: str) -> dict[str, Any]:
    """The summary numbers of one method over runs (means over runs)."""
    items = [r["methods"][method] for r in records]
    steps = steps_matrix(records, method)
    early = min(EARLY_EPISODES, steps.shape[1])
    reached = [m["episodes_to_optimal"] for m in items if m["episodes_to_optimal"] >= 0]
    stable = [m["episodes_to_stable_optimal"] for m in items if m["episodes_to_stable_optimal"] >= 0]
    summary = {
        "label": method_label(method),
        "runs": len(items),
        "early_episodes": early,
        "mean_steps_early": float(steps[:, :early].mean()),
        "mean_steps_first_episode": float(steps[:, 0].mean()),
        "mean_steps_last_100": float(steps[:, -min(100, steps.shape[1]) :].mean()),
        "episodes_to_optimal": _mean(reached),
        "runs_never_optimal": len(items) - len(reached),
        "episodes_to_stable_optimal": _mean(stable),
        "learning_steps": float(np.mean([m["learning_steps"] for m in items])),
        "detector_steps": float(np.mean([m["detector_steps"] for m in items])),
        "total_steps": float(np.mean([m["total_steps"] for m in items])),
    }
    if method == "incremental":
        for key in ("detector_coverage", "drift_pairs", "neighbourhood_pairs", "sweeps", "sweep_backups"):
            summary[key] = float(np.mean([m[key] for m in items]))
        summary["coverage_reached_runs"] = int(sum(bool(m["coverage_reached"]) for m in items))
    return summary


def optimal_steps(records: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """The optimal route's length before and after the drift: the runs' own if they share it (one
    problem), else its mean over the runs (a part pooling several robots)."""
    values = [r["optimal_steps"] for r in records]
    if all(v == values[0] for v in values):
        return dict(values[0])
    return {key: float(np.mean([v[key] for v in values])) for key in values[0]}


def summarize(records_by_exploration: Mapping[str, Sequence[Mapping[str, Any]]]) -> dict[str, Any]:
    """Per exploration: pre-training and each method's summary (means over the records given:
    the runs of one problem, or of all the problems of a part)."""
    out: dict[str, Any] = {}
    for exploration, records in records_by_exploration.items():
        pre = [r["pretrain"] for r in records]
        problems = sorted({r["problem"] for r in records})
        out[exploration] = {
            "runs": len(records),
            **({"problems": problems} if len(problems) > 1 else {}),
            "optimal_steps": optimal_steps(records),
            "pretrain": {
                "episodes": float(np.mean([p["episodes"] for p in pre])),
                "learning_steps": float(np.mean([p["learning_steps"] for p in pre])),
                "optimal_runs": int(sum(bool(p["optimal"]) for p in pre)),
            },
            "methods": {method: summarize_method(records, method) for method in PAPER_METHODS},
        }
    return out


def _fmt(value: float | None, digits: int = 0) -> str:
    return "never" if value is None else f"{value:,.{digits}f}"


def _table_cells(summary: Mapping[str, Any]) -> list[list[str]]:
    """The cells of one summary's rows (per exploration and method)."""
    rows = []
    for exploration, part in summary.items():
        for m in part["methods"].values():
            reach = _fmt(m["episodes_to_optimal"], 1)
            if m["runs_never_optimal"]:
                reach += f" ({m['runs_never_optimal']}/{m['runs']} never)"
            rows.append(
                [
                    exploration,
                    m["label"],
                    _fmt(m["mean_steps_early"], 1),
                    reach,
                    _fmt(m["learning_steps"]),
                    _fmt(m["detector_steps"]),
                    _fmt(m["total_steps"]),
                ]
            )
    return rows


def _table_rows(summary: Mapping[str, Any]) -> list[str]:
    """The rows of one summary (per exploration and method), without the leading ``| ``."""
    return [" | ".join(cells) + " |" for cells in _table_cells(summary)]


_HEADER = (
    "exploration | method | mean steps/episode, first 100 | episodes to optimal path "
    "| learning steps | detector steps | total steps |"
)


def report_rows(report: Mapping[str, Any], part_name: str = "drift") -> list[list[str]]:
    """The printed table of a ``summary.json`` as rows of cells, header first (what ``scripts/tables.py``
    publishes): one row per exploration and method, and per part when the experiment has parts."""
    header = [cell.strip() for cell in _HEADER.rstrip(" |").split("|")]
    if "problems" not in report:
        return [header, *_table_cells(report["summary"])]
    parts = report["summary"].items()
    return [[part_name, *header], *([part, *cells] for part, summary in parts for cells in _table_cells(summary))]


def summary_table(summary: Mapping[str, Any]) -> str:
    """The summary as a Markdown table (printed; the pages show it from ``summary.json`` through :func:`report_rows`)."""
    lines = [f"| {_HEADER}", "|---|---|---:|---:|---:|---:|---:|"]
    return "\n".join(lines + [f"| {row}" for row in _table_rows(summary)])


def parts_table(summaries: Mapping[str, Mapping[str, Any]], part_name: str = "drift") -> str:
    """The summaries of several parts (e.g. the warehouse's drift types) as one Markdown table."""
    lines = [f"| {part_name} | {_HEADER}", "|---|---|---|---:|---:|---:|---:|---:|"]
    return "\n".join(
        lines + [f"| {part} | {row}" for part, summary in summaries.items() for row in _table_rows(summary)]
    )


def matrix_rows(summary: Mapping[str, Any]) -> list[list[str]]:
    """A ``sb3-incrl benchmark`` run's ``summary.json`` as a table, header first (what ``scripts/tables.py``
    publishes): one row per problem, exploration and method, in the run's order."""
    header = [
        "problem",
        "exploration",
        "method",
        "runs",
        "total interaction",
        "/ limit",
        "never optimal",
        "detector steps",
        "planning backups",
    ]
    rows = [
        [
            c["problem"],
            c["exploration"],
            c["label"],
            str(c["runs"]),
            f"{c['total_steps']:,.0f} +- {c['total_steps_se']:,.0f}",
            f"{c['ratio_to_limit']:.3f}",
            str(c["runs_never_optimal"]),
            f"{c['detector_steps']:,.0f}",
            f"{c['planning_backups']:,.0f}",
        ]
        for c in summary["cells"]
    ]
    return [header, *rows]
