"""Results of a reproduction on disk (plain JSON and CSV) and their summary.

Layout of an output folder::

    config.json                     what was run (problem, engine, seed, protocol): resume checks it
    runs/<exploration>/run_0007.json one file per finished run, written atomically
    steps.csv                       steps of every episode after the drift, one row per run and method
    summary.json                    the numbers of the summary table, per exploration and method
    <problem>_<exploration>.png     the figures

A run file exists only once its run is complete (written to a temporary name, then renamed),
so an interrupted reproduction restarted with the same ``--out`` recomputes exactly the
missing runs.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_incrl.experiments.engine import METHOD_LABELS, METHODS

#: episodes after the drift averaged in the summary's first column (the paper's early phase)
EARLY_EPISODES = 100


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON so that ``path`` holds either nothing or the whole file, never a part."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w") as handle:
        json.dump(data, handle, indent=1)
    os.replace(tmp, path)


def jsonable(value: Any) -> Any:
    """Nested dicts/lists with numpy arrays and scalars turned into JSON types."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def run_path(out: Path, exploration: str, run_index: int) -> Path:
    return out / "runs" / exploration / f"run_{run_index:04d}.json"


def save_run(out: Path, record: Mapping[str, Any]) -> None:
    path = run_path(out, record["exploration"], record["run"])
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, jsonable(record))


def load_run(out: Path, exploration: str, run_index: int) -> dict[str, Any] | None:
    """A finished run's record, or None if it has not been written yet."""
    path = run_path(out, exploration, run_index)
    if not path.is_file():
        return None
    with open(path) as handle:
        return json.load(handle)


def steps_matrix(records: Sequence[Mapping[str, Any]], method: str) -> np.ndarray:
    """Steps of each episode after the drift, ``(runs, episodes)``, for one method."""
    return np.array([r["methods"][method]["steps"] for r in records], dtype=np.int64)


def write_steps_csv(path: Path, records_by_exploration: Mapping[str, Sequence[Mapping[str, Any]]]) -> None:
    """One row per (exploration, method, run): the steps of episodes 1..N after the drift."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w", newline="") as handle:
        writer = csv.writer(handle)
        header_written = False
        for exploration, records in records_by_exploration.items():
            for method in METHODS:
                for record in records:
                    steps = record["methods"][method]["steps"]
                    if not header_written:
                        writer.writerow(["exploration", "method", "run", *range(1, len(steps) + 1)])
                        header_written = True
                    writer.writerow([exploration, method, record["run"], *steps])
    os.replace(tmp, path)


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
        "mean_steps_last_100": float(steps[:, -min(100, steps.shape[1]):].mean()),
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


def summarize(records_by_exploration: Mapping[str, Sequence[Mapping[str, Any]]]) -> dict[str, Any]:
    """Per exploration: pre-training and each method's summary."""
    out: dict[str, Any] = {}
    for exploration, records in records_by_exploration.items():
        pre = [r["pretrain"] for r in records]
        out[exploration] = {
            "runs": len(records),
            "optimal_steps": records[0]["optimal_steps"],
            "pretrain": {
                "episodes": float(np.mean([p["episodes"] for p in pre])),
                "learning_steps": float(np.mean([p["learning_steps"] for p in pre])),
                "optimal_runs": int(sum(bool(p["optimal"]) for p in pre)),
            },
            "methods": {method: summarize_method(records, method) for method in METHODS},
        }
    return out


def _fmt(value: float | None, digits: int = 0) -> str:
    return "never" if value is None else f"{value:,.{digits}f}"


def summary_table(summary: Mapping[str, Any]) -> str:
    """The summary as a Markdown table (printed, and pasted in the README)."""
    lines = [
        "| exploration | method | mean steps/episode, first 100 | episodes to optimal path "
        "| learning steps | detector steps | total steps |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for exploration, part in summary.items():
        for method, m in part["methods"].items():
            reach = _fmt(m["episodes_to_optimal"], 1)
            if m["runs_never_optimal"]:
                reach += f" ({m['runs_never_optimal']}/{m['runs']} never)"
            lines.append(
                f"| {exploration} | {m['label']} | {_fmt(m['mean_steps_early'], 1)} | {reach} "
                f"| {_fmt(m['learning_steps'])} | {_fmt(m['detector_steps'])} | {_fmt(m['total_steps'])} |"
            )
    return "\n".join(lines)
