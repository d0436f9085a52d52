"""``sb3-incrl benchmark``: every method on every problem, against the physical limit.

A matrix of problems x methods x explorations. Each run pre-trains once in the original
world (the protocol of ``docs/protocol.md``), applies the problem's drift, then runs every
method from that same pre-trained Q-table and model for ``--episodes`` episodes. Per cell
(problem, exploration, method), over the runs:

- **total interaction** (learning + detector steps) and its ratio to the **physical limit**
  (the exact expected interaction of the new optimal Q* under the same exploration schedule,
  :mod:`sb3_incrl.experiments.limits`; random tie-breaking, the first-index limit beside it);
- **episodes until the greedy policy is optimal** (its return is V*(start));
- **planning backups** (model backups: the method's compute) and **wall seconds**.

Runs are spread over processes like ``reproduce`` (``--jobs``, ``--backend``), every finished
run is written at once (``runs/<problem>/<exploration>/run_0007.json``), so the same command
with the same ``--out`` resumes; the limits are written once per problem and exploration
(``limits/``). Then ``matrix.csv`` (one row per cell), ``runs.csv`` (one row per run and
method), ``summary.json`` and the figures (``ratio_<exploration>.png``, one learning-curve
figure per problem) are written and the matrix is printed.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from sb3_incrl.core.qlearning import EXPLORATIONS
from sb3_incrl.core.stochastic import StochasticTable
from sb3_incrl.experiments import results
from sb3_incrl.experiments.dispatch import BACKENDS
from sb3_incrl.experiments.engine import Protocol
from sb3_incrl.experiments.figures import Panel, plot_panels, plot_ratios
from sb3_incrl.experiments.limits import physical_limit
from sb3_incrl.experiments.methods import METHODS, run_one
from sb3_incrl.experiments.problems import PROBLEMS, STOCHASTIC_PROBLEMS, Problem, StochasticProblem, Tables
from sb3_incrl.experiments.run_folder import Done, Options, Stage, Task, drive, jobs, name_list, out_dir, positive_int
from sb3_incrl.experiments.stochastic_methods import (
    STOCHASTIC_EXPLORATIONS,
    STOCHASTIC_METHODS,
    StochasticProtocol,
    check_exploration,
    check_stochastic_methods,
    run_one_stochastic,
)
from sb3_incrl.jsonio import write_json_atomic
from sb3_incrl.validation import check_members

#: the problems of the matrix when ``--problems`` is not given
DEFAULT_PROBLEMS = ("maze", "simple-maze", "blocking-maze", "shortcut-maze", "warehouse-pod-r0", "warehouse-aisle-r0")
#: bumped when the files change meaning, so that an old folder is not resumed by mistake
FORMAT = 1
#: the per-run numbers of ``runs.csv`` (and the cells' means)
RUN_KEYS = ("total_steps", "learning_steps", "detector_steps", "episodes_to_optimal", "planning_backups", "seconds")


class Kind(NamedTuple):
    """What the benchmark runs for a kind of problem: its methods, explorations, runs and limit's world."""

    name: str
    methods: Mapping[str, Any]  # name -> entry with a ``label``
    explorations: tuple[str, ...]
    run_one: Callable[..., dict[str, Any]]  # (problem, protocol, exploration, seed, run_index, methods) -> record
    check_methods: Callable[[Sequence[str], str], None]  # ValueError naming a method the kind cannot run
    check_exploration: Callable[[str], None]


def _check_deterministic_methods(methods: Sequence[str], problem: str) -> None:
    check_members("method", methods, METHODS, f"is unknown for {problem}")


def _any_exploration(exploration: str) -> None:
    """The deterministic protocol runs every exploration (``--exploration`` already refused unknown ones)."""


DETERMINISTIC = Kind(
    "deterministic", METHODS, tuple(EXPLORATIONS), run_one, _check_deterministic_methods, _any_exploration
)
#: NS-Gym's slip changes: (S, A, K) tables, the methods of ``stochastic_methods``, epsilon-greedy only
STOCHASTIC = Kind(
    "stochastic",
    STOCHASTIC_METHODS,
    STOCHASTIC_EXPLORATIONS,
    run_one_stochastic,
    check_stochastic_methods,
    check_exploration,
)
#: every problem of the benchmark, deterministic and stochastic
ALL_PROBLEMS: dict[str, Problem | StochasticProblem] = {**PROBLEMS, **STOCHASTIC_PROBLEMS}


def kind_of(problem: Problem | StochasticProblem) -> Kind:
    return STOCHASTIC if isinstance(problem, StochasticProblem) else DETERMINISTIC


def run_problem(
    problem: Problem | StochasticProblem,
    protocol: Protocol | StochasticProtocol,
    exploration: str,
    seed: int,
    run_index: int,
    methods: Sequence[str],
) -> dict[str, Any]:
    """One run of any problem (a task of ``run_tasks``): its kind's ``run_one``."""
    return kind_of(problem).run_one(problem, protocol, exploration, seed, run_index, methods)


class Plan(NamedTuple):
    """The methods and explorations of each problem, and each kind's protocol."""

    methods: dict[str, list[str]]
    explorations: dict[str, list[str]]
    protocols: dict[str, Protocol | StochasticProtocol]  # by kind name

    def protocol(self, problem: Problem | StochasticProblem) -> Protocol | StochasticProtocol:
        return self.protocols[kind_of(problem).name]


def plan(
    problems: Sequence[Problem | StochasticProblem],
    methods: Sequence[str] | None,
    exploration: str,
    episodes: int | None,
) -> Plan:
    """Per problem its methods (``None``: every method of its kind) and explorations (``both``: every one of
    its kind); ValueError naming a method or exploration a problem's kind cannot run."""
    per_method, per_exploration = {}, {}
    for p in problems:
        kind = kind_of(p)
        chosen = list(kind.methods) if methods is None else list(methods)
        kind.check_methods(chosen, repr(p.name))
        per_method[p.name] = chosen
        if exploration == "both":
            per_exploration[p.name] = [e for e in EXPLORATIONS if e in kind.explorations]
        else:
            kind.check_exploration(exploration)
            per_exploration[p.name] = [exploration]
    episodes_kw: dict[str, Any] = {} if episodes is None else {"episodes": episodes}
    kinds = {kind_of(p).name for p in problems}
    if STOCHASTIC.name in kinds and importlib.util.find_spec("ns_gym") is None:
        raise ValueError(
            f"the stochastic problems ({', '.join(p.name for p in problems if kind_of(p) is STOCHASTIC)}) "
            "need NS-Gym: pip install -e '.[nsgym]'"
        )
    protocols = {
        name: cls(**episodes_kw)
        for name, cls in (("deterministic", Protocol), ("stochastic", StochasticProtocol))
        if name in kinds
    }
    return Plan(per_method, per_exploration, protocols)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--suite",
        choices=["matrix", "generated"],
        default="matrix",
        help="matrix: the problems below (default); generated: generated worlds, see "
        "`sb3-incrl benchmark --suite generated --help` (sb3_incrl.experiments.generated)",
    )
    parser.add_argument(
        "--problems",
        type=name_list(list(ALL_PROBLEMS), "problem"),
        default=list(DEFAULT_PROBLEMS),
        help=f"comma-separated problems, or all (default {','.join(DEFAULT_PROBLEMS)}; stochastic: "
        f"{','.join(STOCHASTIC_PROBLEMS)})",
    )
    parser.add_argument(
        "--methods",
        type=name_list(list(METHODS), "method", all_means_each_kinds=True),
        default=None,
        help=f"comma-separated methods, or all (default all: every method of a problem's kind; "
        f"deterministic: {','.join(METHODS)}; stochastic: {','.join(STOCHASTIC_METHODS)})",
    )
    parser.add_argument(
        "--exploration",
        choices=[*EXPLORATIONS, "both"],
        default="both",
        help="exploration of every stage (default both; stochastic problems: epsilon_greedy only)",
    )
    parser.add_argument("--runs", type=positive_int, default=10, help="independent runs per cell (default 10)")
    parser.add_argument(
        "--episodes",
        type=positive_int,
        default=None,
        help=f"episodes after the drift (default {Protocol.episodes}; stochastic problems: "
        f"{StochasticProtocol.episodes})",
    )
    parser.add_argument("--jobs", type=jobs, default=-1, help="worker processes (default -1: all cores)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the benchmark (default 0)")
    parser.add_argument(
        "--out", type=out_dir, default=Path("results") / "benchmark", help="output folder (default results/benchmark)"
    )
    parser.add_argument(
        "--backend",
        choices=BACKENDS,
        default="loky",
        help="loky: local processes; ray: a Ray cluster (pip install 'sb3-incrl[ray]')",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="also recompute run files that do not read back (finished runs are always kept)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def limit_record(
    problem: Problem | StochasticProblem, protocol: Protocol | StochasticProtocol, exploration: str
) -> dict[str, Any]:
    """The physical limit of one problem and exploration (random ties; first-index ties for epsilon-greedy)."""
    tables: Tables | StochasticTable
    if isinstance(problem, StochasticProblem):
        assert isinstance(protocol, StochasticProtocol)
        tables, protocol = problem.tables(True), protocol.for_problem(problem)
    else:
        tables = problem.tables(True, protocol.gamma)
    limit = physical_limit(tables, protocol, exploration)
    record = {
        "problem": problem.name,
        "exploration": exploration,
        "total": limit.total,
        "per_episode": limit.per_episode,
        "cap_bound": limit.cap_bound,
        "optimal_steps": limit.optimal_steps,
    }
    if exploration == "epsilon_greedy":
        record["total_first_index_ties"] = physical_limit(tables, protocol, exploration, ties="first").total
    return record


def _limit_path(out: Path, problem: str, exploration: str) -> Path:
    return out / "limits" / f"{problem}_{exploration}.json"


def cell_summary(
    records: Sequence[Mapping[str, Any]], method: str, limit: Mapping[str, Any], label: str
) -> dict[str, Any]:
    """One cell of the matrix: means over runs (standard error of the total), ratios to the limit.

    ``steps_to_optimal`` (and its median): the steps of the episodes before the greedy policy was first optimal
    (over the runs where it was), the stochastic problems' headline (``bench_slip_change``'s number);
    ``final_value_gap``: how far the last greedy policy's exact value falls short of V*(start), as a
    fraction of |V*(start)| (stochastic problems; "optimal" is a gap <= 5 %).
    """
    items = [r["methods"][method] for r in records]
    total = np.array([m["total_steps"] for m in items], float)
    reached = [m["episodes_to_optimal"] for m in items if m["episodes_to_optimal"] >= 0]
    before = [
        int(np.sum(m["steps"][: m["episodes_to_optimal"]])) + m["detector_steps"]
        for m in items
        if m["episodes_to_optimal"] >= 0
    ]
    early = min(results.EARLY_EPISODES, len(items[0]["steps"]))
    cell = {
        "method": method,
        "label": label,
        "runs": len(items),
        "total_steps": float(total.mean()),
        "total_steps_se": float(total.std(ddof=1) / np.sqrt(total.size)) if total.size > 1 else 0.0,
        "limit": limit["total"],
        "ratio_to_limit": float(total.mean() / limit["total"]),
        "mean_steps_early": float(np.mean([np.mean(m["steps"][:early]) for m in items])),
        "episodes_to_optimal": float(np.mean(reached)) if reached else None,
        "steps_to_optimal": float(np.mean(before)) if before else None,
        "steps_to_optimal_se": float(np.std(before, ddof=1) / np.sqrt(len(before))) if len(before) > 1 else 0.0,
        "steps_to_optimal_median": float(np.median(before)) if before else None,
        "runs_never_optimal": len(items) - len(reached),
    }
    if "changes_found" in items[0]:  # a stochastic problem: the change test's alarms, the last greedy policy's value
        cell["changes_found"] = float(np.mean([m["changes_found"] for m in items]))
        v_star = np.array([r["optimal_return"]["drifted"] for r in records])
        cell["final_value_gap"] = float(np.mean((v_star - [m["value"] for m in items]) / np.abs(v_star)))
    if "total_first_index_ties" in limit:
        cell["ratio_to_first_index_limit"] = float(total.mean() / limit["total_first_index_ties"])
    for key in ("learning_steps", "detector_steps", "planning_backups", "seconds"):
        cell[key] = float(np.mean([m[key] for m in items]))
    return cell


def write_runs_csv(path: Path, records: Sequence[Mapping[str, Any]]) -> None:
    """One row per (problem, exploration, run, method of the run): the scalar numbers of ``RUN_KEYS``."""
    rows = [
        [r["problem"], r["exploration"], r["run"], method, *(r["methods"][method][k] for k in RUN_KEYS)]
        for r in records
        for method in r["methods"]
    ]
    results.write_csv_atomic(path, [["problem", "exploration", "run", "method", *RUN_KEYS], *rows])


_MATRIX_COLUMNS = (
    "problem",
    "exploration",
    "kind",
    "method",
    "runs",
    "total_steps",
    "total_steps_se",
    "limit",
    "ratio_to_limit",
    "ratio_to_first_index_limit",
    "mean_steps_early",
    "episodes_to_optimal",
    "steps_to_optimal",
    "steps_to_optimal_se",
    "steps_to_optimal_median",
    "runs_never_optimal",
    "changes_found",
    "final_value_gap",
    "learning_steps",
    "detector_steps",
    "planning_backups",
    "seconds",
)


def write_matrix_csv(path: Path, cells: Sequence[Mapping[str, Any]]) -> None:
    rows = [[cell.get(column, "") for column in _MATRIX_COLUMNS] for cell in cells]
    results.write_csv_atomic(path, [list(_MATRIX_COLUMNS), *rows])


def _fmt(value: float | None, digits: int = 0) -> str:
    return "never" if value is None else f"{value:,.{digits}f}"


def _markdown(rows: Sequence[Sequence[str]], text_columns: int) -> str:
    """Rows (header first) as a Markdown table, the first ``text_columns`` left-aligned, the others right."""
    rule = "|" + "|".join(["---"] * text_columns + ["---:"] * (len(rows[0]) - text_columns)) + "|"
    lines = ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join([lines[0], rule, *lines[1:]])


def matrix_table_rows(cells: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    """The matrix's table, header first: one row per cell (what ``docs/benchmark.md``'s matrices show)."""
    rows = [
        [
            "problem",
            "exploration",
            "method",
            "steps/episode, first 100",
            "total interaction",
            "/ limit",
            "episodes to optimal",
            "detector steps",
            "planning backups",
            "seconds",
        ]
    ]
    for c in cells:
        reach = _fmt(c["episodes_to_optimal"], 1)
        if c["runs_never_optimal"]:
            reach += f" ({c['runs_never_optimal']}/{c['runs']} never)"
        rows.append(
            [
                c["problem"],
                c["exploration"],
                c["method"],
                _fmt(c["mean_steps_early"], 1),
                f"{_fmt(c['total_steps'])} +- {_fmt(c['total_steps_se'])}",
                f"{c['ratio_to_limit']:.3f}",
                reach,
                _fmt(c["detector_steps"]),
                _fmt(c["planning_backups"]),
                f"{c['seconds']:.3f}",
            ]
        )
    return rows


def matrix_table(cells: Sequence[Mapping[str, Any]]) -> str:
    """The matrix as Markdown (printed; ``docs/benchmark.md`` publishes it from ``matrix.csv``)."""
    return _markdown(matrix_table_rows(cells), 3)


def limits_table_rows(limits: Mapping[tuple[str, str], Mapping[str, Any]]) -> list[list[str]]:
    """The physical limits, header first: per problem and exploration, random and first-index ties (a stochastic
    problem's "optimal route" is the greedy Q* policy's expected episode length)."""
    rows = [["problem", "exploration", "optimal route", "limit (random ties)", "limit (first-index ties)"]]
    for (problem, exploration), lim in limits.items():
        first, route = lim.get("total_first_index_ties"), lim["optimal_steps"]
        rows.append(
            [
                problem,
                exploration,
                str(route) if isinstance(route, int) else f"{route:.1f}",
                f"{lim['total']:,.1f}",
                "-" if first is None else f"{first:,.1f}",
            ]
        )
    return rows


def limits_table(limits: Mapping[tuple[str, str], Mapping[str, Any]]) -> str:
    """The physical limits as Markdown (:func:`limits_table_rows`)."""
    return _markdown(limits_table_rows(limits), 2)


def stochastic_table_rows(cells: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    """The stochastic problems' cells, header first: steps until the greedy policy is within 5 % of V*(start)."""
    rows = [
        [
            "problem",
            "method",
            "episodes to optimal",
            "steps to optimal",
            "steps/episode, first 100",
            "total interaction",
            "/ limit",
            "last greedy policy's gap to V*",
            "changes found",
            "planning backups",
            "seconds",
        ]
    ]
    for c in cells:
        never = f" ({c['runs_never_optimal']}/{c['runs']} never)" if c["runs_never_optimal"] else ""
        reached_se = "" if c["steps_to_optimal"] is None else f" +- {_fmt(c['steps_to_optimal_se'])}"
        rows.append(
            [
                c["problem"],
                c["method"],
                f"{_fmt(c['episodes_to_optimal'], 1)}{never}",
                f"{_fmt(c['steps_to_optimal'])}{reached_se}",
                _fmt(c["mean_steps_early"], 1),
                f"{_fmt(c['total_steps'])} +- {_fmt(c['total_steps_se'])}",
                f"{c['ratio_to_limit']:.3f}",
                f"{100 * c['final_value_gap']:.1f} %",
                f"{c['changes_found']:.1f}",
                _fmt(c["planning_backups"]),
                f"{c['seconds']:.3f}",
            ]
        )
    return rows


def stochastic_table(cells: Sequence[Mapping[str, Any]]) -> str:
    """The stochastic problems' cells as Markdown (:func:`stochastic_table_rows`)."""
    return _markdown(stochastic_table_rows(cells), 2)


#: ``matrix.csv``'s columns that are counts (the others but the names are numbers, "" where a cell has none)
_COUNT_COLUMNS = ("runs", "runs_never_optimal")
_NAME_COLUMNS = ("problem", "exploration", "kind", "method")


def cells_from_matrix_csv(rows: Sequence[Mapping[str, str]]) -> list[dict[str, Any]]:
    """``matrix.csv``'s rows (as ``csv.DictReader`` reads them) back as the cells it was written from."""

    def value(column: str, text: str) -> Any:
        if column in _NAME_COLUMNS:
            return text
        if text == "":
            return None
        return int(text) if column in _COUNT_COLUMNS else float(text)

    return [{column: value(column, text) for column, text in row.items()} for row in rows]


def published_matrix(rows: Sequence[Mapping[str, str]]) -> list[list[str]]:
    """A published matrix (``scripts/tables.py``'s source) from a run's ``matrix.csv``."""
    return matrix_table_rows(cells_from_matrix_csv(rows))


def published_stochastic(rows: Sequence[Mapping[str, str]]) -> list[list[str]]:
    """The published stochastic table from a run's ``matrix.csv`` (its stochastic cells)."""
    return stochastic_table_rows([c for c in cells_from_matrix_csv(rows) if c["kind"] == STOCHASTIC.name])


def published_stochastic_limit(summary: Mapping[str, Any]) -> list[list[str]]:
    """The stochastic problems' limits from a run's ``summary.json``: per episode (a constant epsilon gives every
    episode the same expected length) and over the run's episodes."""
    protocol = summary["config"]["stochastic_protocol"]
    episodes = protocol["episodes"]
    rows = [[f"limit ({episodes} episodes, epsilon {protocol['epsilon']:g})", "per episode", "total"]]
    for key, lim in summary["limits"].items():
        rows.append([key.split("/")[0], f"{lim['total'] / episodes:.2f}", f"{lim['total']:,.1f}"])
    return rows


def published_limits(summary: Mapping[str, Any]) -> list[list[str]]:
    """The published limits from a run's ``summary.json``."""
    limits = {tuple(key.split("/")): lim for key, lim in summary["limits"].items()}
    return limits_table_rows(limits)


#: the published pivots' columns: a problem's column header
PROBLEM_COLUMNS = {
    "maze": "Maze-v0",
    "simple-maze": "SimpleMaze-v0",
    "blocking-maze": "blocking maze",
    "shortcut-maze": "shortcut maze",
    "warehouse-pod-r0": "warehouse pod",
    "warehouse-aisle-r0": "warehouse aisle",
}
#: the problems whose drift blocks the old route (every default problem but the shortcut maze)
BLOCKING_PROBLEMS = ("maze", "simple-maze", "blocking-maze", "warehouse-pod-r0", "warehouse-aisle-r0")
#: the project's goal: total interaction within this ratio of the limit (bold in the pivots)
GOAL = 1.02

#: a pivot's rows: (method, the row's label)
Rows = Sequence[tuple[str, str]]
#: cells by (problem, exploration, method)
Cells = dict[tuple[str, str, str], Mapping[str, Any]]

#: every method of the ratio tables (docs/benchmark.md), in their order
RATIO_ROWS: Rows = (
    ("incremental", "`incremental` (paper, detector at the drift)"),
    ("incremental-surprise", "`incremental-surprise`"),
    ("incremental-online", "`incremental-online`"),
    ("incremental-local", "`incremental-local`"),
    ("incremental-route", "`incremental-route`"),
    ("incremental-local-route", "`incremental-local-route`"),
    ("incremental-default", "`incremental-default` (`IncrementalAdapt()`)"),
    ("replan", "`replan` (m = infinity, detector at the drift)"),
    ("dyna-q", "Dyna-Q"),
    ("dyna-q+", "Dyna-Q+ (kappa 1e-3)"),
    ("dyna-q+-scaled", "Dyna-Q+ scaled (kappa 0.1)"),
    ("prioritized-sweeping", "prioritized sweeping"),
    ("prql", "PRQ-learning"),
)
#: the softmax ratio table: every method but Dyna-Q+ scaled (which no softmax run has)
SOFTMAX_ROWS: Rows = tuple(row for row in RATIO_ROWS if row[0] != "dyna-q+-scaled")
#: the summary of the guide (docs/guide/adaptation.md)
SUMMARY_ROWS: Rows = (
    ("incremental", "paper's scheme, detector at the drift (`incremental`)"),
    ("incremental-surprise", "paper's scheme at the first surprise (`incremental-surprise`)"),
    ("incremental-online", "scheme without detector (`incremental-online`)"),
    ("incremental-local-route", "local + route detectors (`incremental-local-route`)"),
    ("incremental-default", "the default, `IncrementalAdapt()` (`incremental-default`)"),
    ("replan", "replan (m = infinity)"),
    ("dyna-q", "Dyna-Q, 50 backups per step"),
    ("dyna-q+", "Dyna-Q+ (kappa 1e-3)"),
    ("dyna-q+-scaled", "Dyna-Q+ scaled (kappa 0.1)"),
    ("prioritized-sweeping", "prioritized sweeping"),
    ("prql", "PRQ-learning"),
)
#: the blocking drifts' compute table
BACKUP_ROWS: Rows = (
    ("incremental", "paper's scheme (`incremental`, detector at the drift)"),
    ("incremental-online", "scheme without detector (`incremental-online`)"),
    ("incremental-local", "local detector at each surprise (`incremental-local`, radius 3)"),
    ("incremental-route", "route detector at each surprise (`incremental-route`)"),
    ("incremental-local-route", "local (radius 1) + route detectors (`incremental-local-route`)"),
    ("incremental-default", "the default (`incremental-default`: `IncrementalAdapt()`)"),
    ("dyna-q", "Dyna-Q, 50 backups per step"),
    ("dyna-q+", "Dyna-Q+ (kappa 1e-3)"),
    ("prioritized-sweeping", "prioritized sweeping, 50 per step"),
)
#: the surprise-started schemes' detector table
DETECTOR_ROWS: Rows = tuple(
    (m, f"`{m}`")
    for m in (
        "incremental-online",
        "incremental-local",
        "incremental-route",
        "incremental-local-route",
        "incremental-default",
    )
)
#: the shortcut maze's table: the Dyna-Q+ variants against the schemes
SHORTCUT_ROWS: Rows = (
    ("dyna-q", "Dyna-Q"),
    ("dyna-q+", "Dyna-Q+ (kappa 1e-3)"),
    ("dyna-q+-scaled", "Dyna-Q+ scaled (kappa 0.1)"),
    ("incremental-local-route", "`incremental-local-route`"),
    ("incremental-default", "`incremental-default` (`IncrementalAdapt()`)"),
)


def pooled_cells(summaries: Sequence[Mapping[str, Any]]) -> Cells:
    """The cells of several runs' ``summary.json`` by (problem, exploration, method); ValueError naming a cell
    that two of them give different numbers (one source for every number)."""
    cells: Cells = {}
    for summary in summaries:
        for c in summary["cells"]:
            key = (c["problem"], c["exploration"], c["method"])
            if key in cells and cells[key] != c:
                raise ValueError(f"two pooled runs disagree on the cell {'/'.join(key)}")
            cells[key] = c
    return cells


def ratio_text(c: Mapping[str, Any]) -> str:
    """A cell's ratio to the limit (3 decimals below 10), bold within :data:`GOAL`."""
    ratio = c["ratio_to_limit"]
    text = f"{ratio:.3f}" if ratio < 10 else f"{ratio:,.1f}"
    return f"**{text}**" if ratio <= GOAL else text


def total_text(c: Mapping[str, Any]) -> str:
    """A cell's mean total interaction with its ratio to the limit: ``17,035 (1.012)``."""
    return f"{c['total_steps']:,.0f} ({c['ratio_to_limit']:.3f})"


def optimal_runs_text(c: Mapping[str, Any]) -> str:
    """In how many runs the greedy policy became optimal: ``74/100``."""
    return f"{c['runs'] - c['runs_never_optimal']}/{c['runs']}"


def steps_to_optimal_text(c: Mapping[str, Any]) -> str:
    """The steps until the greedy policy was optimal (mean, median over the runs that got there)."""
    reached = c["runs"] - c["runs_never_optimal"]
    if reached == 0:
        return "-"
    if reached == 1:
        return f"{c['steps_to_optimal']:,.0f} (one run)"
    return f"{c['steps_to_optimal']:,.0f}, {c['steps_to_optimal_median']:,.0f}"


def _runs_note(c: Mapping[str, Any], runs: int) -> str:
    """`` (3 never)`` where runs never reached the optimum; the cell's runs too where they are not the table's."""
    never = c["runs_never_optimal"]
    if c["runs"] != runs:
        runs_said = "1 run" if c["runs"] == 1 else f"{c['runs']} runs"
        return f" ({never} of {c['runs']} never)" if never else f" ({runs_said})"
    return f" ({never} never)" if never else ""


def pivot(
    cells: Cells,
    exploration: str,
    rows: Rows,
    problems: Sequence[str],
    text: Callable[[Mapping[str, Any], int], str],
    missing: str = "-",
) -> list[list[str]]:
    """Methods x problems, header first: ``text(cell, the table's runs)`` per cell, ``missing`` where no run
    has the cell; the table's runs are the most common of its cells' (the most runs among as common ones)."""
    found = {(m, p): cells[p, exploration, m] for m, _ in rows for p in problems if (p, exploration, m) in cells}
    if not found:
        raise ValueError(f"no cell of the table's methods and problems under {exploration}")
    counts = [c["runs"] for c in found.values()]
    runs = max(set(counts), key=lambda n: (counts.count(n), n))
    body = [[label, *(text(found[m, p], runs) if (m, p) in found else missing for p in problems)] for m, label in rows]
    return [["method", *(PROBLEM_COLUMNS[p] for p in problems)], *body]


def ratio_cell(c: Mapping[str, Any], runs: int) -> str:
    """Ratio to the limit, runs never optimal."""
    return ratio_text(c) + _runs_note(c, runs)


def backups_cell(c: Mapping[str, Any], runs: int) -> str:
    """Ratio to the limit (planning backups per run)."""
    return f"{ratio_text(c)} ({c['planning_backups']:,.0f})" + _runs_note(c, runs)


def detector_cell(c: Mapping[str, Any], runs: int) -> str:
    """Episodes until the greedy policy is optimal (detector steps per run)."""
    reach = _fmt(c["episodes_to_optimal"], 1)
    return f"{reach} ({c['detector_steps']:,.0f})" + _runs_note(c, runs)


def published_ratio_epsilon_greedy(summaries: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    """Every method's ratio to the limit on the six problems, epsilon-greedy (docs/benchmark.md)."""
    return pivot(pooled_cells(summaries), "epsilon_greedy", RATIO_ROWS, DEFAULT_PROBLEMS, ratio_cell)


def published_ratio_softmax(summaries: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    """Every method's ratio to the limit on the six problems, softmax ("not run" where no run has it)."""
    return pivot(pooled_cells(summaries), "softmax", SOFTMAX_ROWS, DEFAULT_PROBLEMS, ratio_cell, "not run")


def published_summary_epsilon_greedy(summaries: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    """The guide's summary (docs/guide/adaptation.md): the main methods' ratios, epsilon-greedy."""
    return pivot(pooled_cells(summaries), "epsilon_greedy", SUMMARY_ROWS, DEFAULT_PROBLEMS, ratio_cell)


def published_backups(summary: Mapping[str, Any]) -> list[list[str]]:
    """The blocking drifts' ratios with each method's planning backups, epsilon-greedy."""
    return pivot(pooled_cells([summary]), "epsilon_greedy", BACKUP_ROWS, BLOCKING_PROBLEMS, backups_cell)


def published_detector_steps(summary: Mapping[str, Any]) -> list[list[str]]:
    """The surprise-started schemes on the blocking drifts: episodes to optimal (detector steps), epsilon-greedy."""
    return pivot(pooled_cells([summary]), "epsilon_greedy", DETECTOR_ROWS, BLOCKING_PROBLEMS, detector_cell)


def published_shortcut(summaries: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    """The blocking and shortcut mazes: total (ratio) on both, and how the shortcut's greedy policy got optimal."""
    cells = pooled_cells(summaries)
    header = [
        "method",
        "blocking maze",
        "shortcut maze",
        "shortcut: greedy optimal (runs)",
        "shortcut: steps until the greedy policy is optimal (mean, median)",
    ]
    rows = [header]
    for method, label in SHORTCUT_ROWS:
        blocking, shortcut = (cells[p, "epsilon_greedy", method] for p in ("blocking-maze", "shortcut-maze"))
        rows.append(
            [
                label,
                total_text(blocking),
                total_text(shortcut),
                optimal_runs_text(shortcut),
                steps_to_optimal_text(shortcut),
            ]
        )
    return rows


def _union(per_problem: Mapping[str, list[str]], problems: Sequence[str]) -> list[str]:
    """Every name the problems have, in order (a deterministic matrix: its list, as before stochastic problems)."""
    return list(dict.fromkeys(x for p in problems for x in per_problem[p]))


def _config(args: argparse.Namespace, the_plan: Plan) -> dict[str, Any]:
    """What resume compares: the chosen problems, their methods and explorations (as lists), the protocols."""
    config = {
        "format": FORMAT,
        "seed": args.seed,
        "problems": args.problems,
        "methods": _union(the_plan.methods, args.problems),
        "explorations": _union(the_plan.explorations, args.problems),
    }
    if "deterministic" in the_plan.protocols:
        config["protocol"] = the_plan.protocols["deterministic"].to_dict()
    if "stochastic" in the_plan.protocols:
        config["stochastic_protocol"] = the_plan.protocols["stochastic"].to_dict()
    return config


def _error(message: str) -> int:
    print(f"sb3-incrl benchmark: error: {message}", file=sys.stderr)
    return 2


#: what every limit record holds
LIMIT_KEYS = ("problem", "exploration", "total", "per_episode", "cap_bound", "optimal_steps")


def stages(
    problems: Sequence[Problem | StochasticProblem], the_plan: Plan, runs: int, seed: int, out: Path
) -> list[Stage]:
    """The benchmark's work: the limit of every (problem, exploration), then every run."""
    cases = [(p, e) for p in problems for e in the_plan.explorations[p.name]]
    limits = [
        Task(_limit_path(out, p.name, e), (p, the_plan.protocol(p), e), {"problem": p.name, "exploration": e})
        for p, e in cases
    ]
    tasks = [
        Task(
            results.run_path(out, e, i, p.name),
            (p, the_plan.protocol(p), e, seed, i, the_plan.methods[p.name]),
            {"problem": p.name, "exploration": e, "run": i},
        )
        for p, e in cases
        for i in range(runs)
    ]
    return [
        Stage("limits", limit_record, limits, LIMIT_KEYS),
        Stage("runs", run_problem, tasks, results.RUN_KEYS, "benchmark"),
    ]


def run(args: argparse.Namespace) -> int:
    problems = [ALL_PROBLEMS[name] for name in args.problems]
    try:
        the_plan = plan(problems, args.methods, args.exploration, args.episodes)
    except ValueError as err:
        return _error(str(err))
    config = _config(args, the_plan)
    out: Path = args.out
    cases = [(p, e) for p in problems for e in the_plan.explorations[p.name]]

    def finish(done: Done) -> int:
        limits = {(p.name, e): lim for (p, e), lim in zip(cases, done.records["limits"])}
        runs = iter(done.records["runs"])
        records = {(p.name, e): [next(runs) for _ in range(args.runs)] for p, e in cases}
        cells = _write_outputs(problems, the_plan, records, limits, config, args.runs, out)
        print(limits_table(limits))
        print()
        print(matrix_table(cells))
        stochastic = [c for c in cells if c["kind"] == STOCHASTIC.name]
        if stochastic:
            print("\nStochastic problems (optimal: the greedy policy's exact value within 5 % of V*(start)):\n")
            print(stochastic_table(stochastic))
        print(
            f"\n{done.computed['runs']} runs computed in {done.seconds:.1f} s ({done.resumed['runs']} resumed); "
            f"results in {out}/"
        )
        return 0

    work = stages(problems, the_plan, args.runs, args.seed, out)
    return drive("sb3-incrl benchmark", out, config, work, Options.from_args(args), finish)


#: the cells' numbers that are wall-clock measurements: in ``matrix.csv`` and the printed tables, not in
#: ``summary.json`` (which a resumed benchmark writes byte for byte as an uninterrupted one)
TIMED = ("seconds",)


def _write_outputs(
    problems: list[Problem | StochasticProblem],
    the_plan: Plan,
    records: Mapping[tuple[str, str], list[dict[str, Any]]],
    limits: Mapping[tuple[str, str], Mapping[str, Any]],
    config: dict[str, Any],
    runs: int,
    out: Path,
) -> list[dict[str, Any]]:
    """``matrix.csv``, ``runs.csv``, ``summary.json`` and the figures; returns the matrix's cells."""
    cells = [
        {
            "problem": p.name,
            "exploration": e,
            "kind": kind_of(p).name,
            **cell_summary(records[p.name, e], m, limits[p.name, e], kind_of(p).methods[m].label),
        }
        for p in problems
        for e in the_plan.explorations[p.name]
        for m in the_plan.methods[p.name]
    ]
    write_matrix_csv(out / "matrix.csv", cells)
    write_runs_csv(out / "runs.csv", [r for recs in records.values() for r in recs])
    write_json_atomic(
        out / "summary.json",
        {
            "config": config,
            "runs": runs,
            "cells": [{k: v for k, v in c.items() if k not in TIMED} for c in cells],
            "limits": {
                f"{p}/{e}": {k: v for k, v in lim.items() if k != "per_episode"} for (p, e), lim in limits.items()
            },
        },
    )
    _figures(problems, the_plan, records, limits, cells, runs, out)
    return cells


def _figures(
    problems: list[Problem | StochasticProblem],
    the_plan: Plan,
    records: Mapping[tuple[str, str], list[dict[str, Any]]],
    limits: Mapping[tuple[str, str], Mapping[str, Any]],
    cells: list[dict[str, Any]],
    runs: int,
    out: Path,
) -> None:
    """Per exploration the ratios to the limit (problem x method), per problem the learning curves."""
    for e in dict.fromkeys(c["exploration"] for c in cells):
        ratios = {(c["problem"], c["method"]): c["ratio_to_limit"] for c in cells if c["exploration"] == e}
        plot_ratios(
            ratios, f"total interaction / physical limit, {e.replace('_', '-')}, {runs} runs", out / f"ratio_{e}.png"
        )
    for p in problems:
        optimum = records[p.name, the_plan.explorations[p.name][0]][0]["optimal_steps"]["drifted"]
        label = f"greedy Q* policy (expected {optimum:.1f} steps)" if kind_of(p) is STOCHASTIC else None
        panels = [
            Panel(
                {m: results.steps_matrix(records[p.name, e], m) for m in the_plan.methods[p.name]},
                optimum,
                f"{p.name} after the drift, {e.replace('_', '-')}, {runs} runs",
                np.array(limits[p.name, e]["per_episode"]),
                label,
            )
            for e in the_plan.explorations[p.name]
        ]
        plot_panels(panels, out / f"{p.name}.png")
