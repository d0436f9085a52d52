"""Results of a reproduction on disk (plain JSON and CSV) and their summary.

Layout of an output folder::

    config.json                     what was run (problem, engine, seed, protocol): resume checks it
    runs/<exploration>/run_0007.json one file per finished run, written atomically
    steps.csv                       steps of every episode after the drift, one row per run and method
    summary.json                    the numbers of the summary table, per exploration and method
    <problem>_<exploration>.png     the figures

An experiment of several problems (the warehouse: drift types x robots) puts each problem's
runs in ``runs/<problem>/<exploration>/``, adds a ``problem`` column to ``steps.csv``, and
summarizes per part (drift type, pooling its robots' runs) and per problem.

A run file exists only once its run is complete (written to a temporary name, then renamed),
so an interrupted reproduction restarted with the same ``--out`` recomputes exactly the
missing runs.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_incrl.experiments.methods import METHOD_LABELS, PAPER_METHODS
from sb3_incrl.jsonio import atomic_path, jsonable, write_json_atomic

#: episodes after the drift averaged in the summary's first column (the paper's early phase)
EARLY_EPISODES = 100


def run_path(out: Path, exploration: str, run_index: int, problem: str | None = None) -> Path:
    """Where a run is saved: ``runs/[<problem>/]<exploration>/run_0007.json`` (no problem folder for one problem)."""
    folder = out / "runs" if problem is None else out / "runs" / problem
    return folder / exploration / f"run_{run_index:04d}.json"


def save_run(out: Path, record: Mapping[str, Any], nested: bool = False) -> None:
    """Save a finished run; ``nested``: in its problem's folder (experiments of several problems)."""
    path = run_path(out, record["exploration"], record["run"], record["problem"] if nested else None)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, jsonable(record), indent=None)  # ~6 bytes a number: runs hold every episode


class DamagedRunFile(ValueError):
    """A run file that cannot be read back (edited, truncated by a full disk ...); the message names it."""


#: what every run record holds (a file without them is damaged)
RUN_KEYS = ("exploration", "run", "problem", "methods", "pretrain", "optimal_steps")


def load_run(out: Path, exploration: str, run_index: int, problem: str | None = None) -> dict[str, Any] | None:
    """A finished run's record, or None if it has not been written yet; :class:`DamagedRunFile` if unreadable."""
    path = run_path(out, exploration, run_index, problem)
    if not path.is_file():
        return None
    try:
        with open(path) as handle:
            record = json.load(handle)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DamagedRunFile(f"run file {path} is damaged ({type(err).__name__}: {err})") from None
    missing = [key for key in RUN_KEYS if not isinstance(record, dict) or key not in record]
    if missing:
        raise DamagedRunFile(f"run file {path} is damaged (it lacks {missing})")
    return record


def run_is_readable(out: Path, exploration: str, run_index: int, problem: str | None = None) -> bool:
    """Whether a finished run's file exists and reads back as a record."""
    try:
        return load_run(out, exploration, run_index, problem) is not None
    except DamagedRunFile:
        return False


def steps_matrix(records: Sequence[Mapping[str, Any]], method: str) -> np.ndarray:
    """Steps of each episode after the drift, ``(runs, episodes)``, for one method."""
    return np.array([r["methods"][method]["steps"] for r in records], dtype=np.int64)


def write_steps_csv(
    path: Path, records_by_exploration: Mapping[str, Sequence[Mapping[str, Any]]], with_problem: bool = False
) -> None:
    """One row per ([problem,] exploration, method, run): the steps of episodes 1..N after the drift."""
    first = ["problem"] if with_problem else []
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as handle:
        writer = csv.writer(handle)
        header_written = False
        for exploration, records in records_by_exploration.items():
            for method in PAPER_METHODS:
                for record in records:
                    steps = record["methods"][method]["steps"]
                    if not header_written:
                        writer.writerow([*first, "exploration", "method", "run", *range(1, len(steps) + 1)])
                        header_written = True
                    problem = [record["problem"]] if with_problem else []
                    writer.writerow([*problem, exploration, method, record["run"], *steps])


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
        "label": METHOD_LABELS[method],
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
    """The summary as a Markdown table (printed, and pasted in the README)."""
    lines = [f"| {_HEADER}", "|---|---|---:|---:|---:|---:|---:|"]
    return "\n".join(lines + [f"| {row}" for row in _table_rows(summary)])


def parts_table(summaries: Mapping[str, Mapping[str, Any]], part_name: str = "drift") -> str:
    """The summaries of several parts (e.g. the warehouse's drift types) as one Markdown table."""
    lines = [f"| {part_name} | {_HEADER}", "|---|---|---|---:|---:|---:|---:|---:|"]
    return "\n".join(
        lines + [f"| {part} | {row}" for part, summary in summaries.items() for row in _table_rows(summary)]
    )
