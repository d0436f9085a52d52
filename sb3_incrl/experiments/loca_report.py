"""``sb3-incrl reproduce loca|loca2|loca-sizes``: every method of the package through the LoCA protocol, its table
and figure; ``loca-sizes``: LoCA on grids of other sizes (:func:`run_sizes`).

Each method is a small entry of :data:`METHODS` (its model and callback, all with the reference
agents' settings: alpha 0.2, epsilon 0.1, gamma 0.97, q_init 4 (LoCA) or 8 (LoCA2)); the
methods run in parallel processes (``--jobs``). The reference agents' numbers, measured with the
reference code (``docs/loca.md`` says how), are read from ``--reference`` and shown beside them.
Writes ``<name>_runs/<method>.json`` as each method finishes (a later call with the same settings,
runs and seed reuses it: methods can be run apart, e.g. ``--methods tabular-q``, then assembled by
one call), ``<name>.json`` (every run's scores), ``<name>.csv`` (the table) and ``<name>.png``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, NamedTuple, cast

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

from sb3_incrl.algorithm import TabularQ
from sb3_incrl.callbacks import IncrementalAdapt
from sb3_incrl.experiments.baselines import DEFAULTS as BASELINES
from sb3_incrl.experiments.dispatch import run_tasks
from sb3_incrl.experiments.loca import LOCA, LOCA2, PHASES, LoCASettings, optimal_return, run_loca
from sb3_incrl.experiments.loca_reference import AGENTS as REFERENCE_AGENTS
from sb3_incrl.experiments.loca_reference import code_folder, run_reference_agent
from sb3_incrl.jsonio import atomic_path, jsonable, write_json_atomic
from sb3_incrl.planners import PRQL, DynaQ, DynaQPlus, PrioritizedSweepingQ

#: ``reproduce`` problem name -> settings
EXPERIMENTS = {"loca": LOCA, "loca2": LOCA2}


def reference_hyperparameters(settings: LoCASettings) -> dict[str, Any]:
    """The reference agents' Q-learning settings as ``TabularQ`` takes them (constant epsilon 0.1)."""
    return {
        "learning_rate": 0.2,
        "gamma": settings.gamma,
        "exploration_fraction": 0.0,
        "exploration_initial_eps": 0.1,
        "exploration_final_eps": 0.1,
        "q_init": settings.q_init,
    }


def _learner(cls: type[TabularQ], callback: Callable[[], BaseCallback] | None = None, **options: Any):
    def make(env: gym.Env, settings: LoCASettings, seed: int) -> tuple[BaseAlgorithm, BaseCallback | None]:
        model = cls("TabularPolicy", env, seed=seed, **reference_hyperparameters(settings), **options)
        return model, None if callback is None else callback()

    return make


def _prql_after(model: TabularQ, callback: BaseCallback | None, settings: LoCASettings):
    """PRQL reuses the policy phase 1 learned: a new PRQL learner with the pre-trained Q as its old policy."""
    prql = PRQL(
        "TabularPolicy",
        model.get_env(),
        old_q_table=model.q_table.copy(),
        psi=BASELINES.psi,
        nu=BASELINES.nu,
        upsilon=BASELINES.upsilon,
        delta_tau=BASELINES.delta_tau,
        **reference_hyperparameters(settings),
    )
    return prql, callback


class LoCAMethod(NamedTuple):
    """A row of the table: its label, how its learner is built, and what takes over after phase 1 (PRQL)."""

    label: str
    make: Callable[[gym.Env, LoCASettings, int], tuple[BaseAlgorithm, BaseCallback | None]]
    switch: Callable[..., tuple[BaseAlgorithm, BaseCallback | None]] | None = None
    #: whether it runs a detector (its share of the interaction is shown)
    detects: bool = False


_PLANNING: dict[str, Any] = {"planning_steps": BASELINES.planning_steps}
METHODS: dict[str, LoCAMethod] = {
    "tabular-q": LoCAMethod("TabularQ", _learner(TabularQ)),
    "dyna-q": LoCAMethod("DynaQ", _learner(DynaQ, **_PLANNING)),
    "dyna-q+": LoCAMethod("DynaQPlus", _learner(DynaQPlus, kappa=BASELINES.kappa, **_PLANNING)),
    "prioritized-sweeping": LoCAMethod(
        "PrioritizedSweepingQ", _learner(PrioritizedSweepingQ, theta=BASELINES.theta, **_PLANNING)
    ),
    "prql": LoCAMethod("PRQL (phase 1: TabularQ)", _learner(TabularQ), _prql_after),
    "incremental": LoCAMethod("TabularQ + IncrementalAdapt()", _learner(TabularQ, IncrementalAdapt), detects=True),
    "incremental-paper": LoCAMethod(
        "TabularQ + IncrementalAdapt.paper()", _learner(TabularQ, IncrementalAdapt.paper), detects=True
    ),
}


#: runs per method when ``--runs`` is not given: 10 for TabularQ (its agreement with the reference
#: Q-learning is judged at 10 runs each), 3 for the others (their phase 1, shared by the runs, is most of
#: the cost), so that the whole table, the reference agents included, is one command of about 15 minutes
#: on 2 cores (``docs/loca.md`` gives the CPU seconds measured per method)
RUNS: dict[str, dict[str, int]] = {"loca": {"tabular-q": 10}, "loca2": {"tabular-q": 5}}
DEFAULT_RUNS = 3
#: the reference agents' runs (``--reference-code``): Q-learning 10 (the agreement), mb_vi 2 (5 value-iteration
#: sweeps per step in numpy: its pre-training alone is about 6 CPU-minutes here), the others 5
REFERENCE_RUNS: dict[str, int] = {"qlearning": 10, "sarsa_lambda": 5, "mb_su": 5, "mb_vi": 2}
#: the order in which tasks start: the longest first (so that ``--jobs 2`` balances), by CPU time measured here
COST_ORDER = (
    "reference:mb_vi",
    "dyna-q+",
    "dyna-q",
    "prioritized-sweeping",
    "tabular-q",
    "incremental",
    "incremental-paper",
    "prql",
    "reference:mb_su",
    "reference:sarsa_lambda",
    "reference:qlearning",
)


def run_method(name: str, settings: LoCASettings, runs: int, seed: int) -> dict[str, Any]:
    """The protocol for one method of :data:`METHODS`, timed."""
    started, cpu = time.perf_counter(), time.process_time()
    method = METHODS[name]
    result = run_loca(method.make, settings, runs, seed, method.switch)
    timing = {"seconds": time.perf_counter() - started, "cpu_seconds": time.process_time() - cpu}
    return {"method": name, "label": method.label, "n": runs, **timing, **result}


def run_task(task: str, settings: LoCASettings, runs: int, seed: int, code: str | None) -> dict[str, Any]:
    """A method of :data:`METHODS`, or ``reference:<agent>``: a reference agent run by the reference code in ``code``."""
    if task.startswith("reference:"):
        assert code is not None
        agent = task.split(":", 1)[1]
        return {"task": task, **run_reference_agent(code, agent, runs, seed, settings.steps)}
    return {"task": task, **run_method(task, settings, runs, seed)}


def _cell(mean: float, se: float, digits: int) -> str:
    return f"{mean:,.{digits}f} ± {se:,.{digits}f}"


def reference_agents(out: Path, name: str) -> list[dict[str, Any]]:
    """The reference code's agents measured here (``<out>/<name>_reference.json``, if there)."""
    path = out / f"{name}_reference.json"
    return json.loads(path.read_text())["agents"] if path.exists() else []


def _run_records(method: dict[str, Any]) -> list[dict[str, Any]]:
    runs = method.get("runs")
    return runs if isinstance(runs, list) else []


def _detector_steps(method: dict[str, Any]) -> str:
    runs = _run_records(method)
    if not runs or "detector_steps" not in runs[0] or not METHODS[method["method"]].detects:
        return "-"
    return f"{np.mean([r['detector_steps'] for r in runs]):,.0f}"


def detector_share(method: dict[str, Any], settings: LoCASettings) -> float | None:
    """The detector's share of a run's interaction in phases 2-3: its steps over (its steps + the learner's)."""
    runs = _run_records(method)
    if not runs or "detector_steps" not in runs[0] or not METHODS[method["method"]].detects:
        return None
    detector = float(np.mean([r["detector_steps"] for r in runs]))
    return detector / (detector + sum(settings.steps[1:]))


def _share(method: dict[str, Any], settings: LoCASettings) -> str:
    share = detector_share(method, settings)
    return "-" if share is None else f"{100 * share:.3g} %"


def _cpu(method: dict[str, Any]) -> str:
    return f"{method['cpu_seconds']:,.0f}" if "cpu_seconds" in method else "-"


def table_rows(
    methods: list[dict[str, Any]], references: list[dict[str, Any]], settings: LoCASettings
) -> tuple[list[str], list[list[str]]]:
    """The table: header and rows, the package's methods then the reference agents (LoCA: the regret;
    LoCA2: the last return of each phase and the mean over phase 3, beside an optimal policy's)."""
    everything = [(m, "sb3-incrl") for m in methods] + [(r, "reference") for r in references]
    if settings.metric == "success":
        header = [
            "Method",
            "Code",
            "LoCA regret (± s.e.)",
            "Runs",
            "Detector steps per run",
            "Detector share of interaction, phases 2-3",
            "CPU seconds",
        ]
        rows = [
            [
                m["label"],
                code,
                _cell(m["regret"], m["regret_se"], 0),
                str(m["n"]),
                _detector_steps(m),
                _share(m, settings),
                _cpu(m),
            ]
            for m, code in everything
        ]
        return header, rows
    header = [
        "Method",
        "Code",
        *(f"Return, end of phase {i + 1}" for i in range(3)),
        "Mean return, phase 3",
        "Runs",
        "Detector share of interaction, phases 2-3",
        "CPU seconds",
    ]
    optimal = [f"{optimal_return(settings, p):.3f}" for p in PHASES]
    rows = [["optimal policy", "exact", *optimal, optimal[-1], "-", "-", "-"]]
    for m, code in everything:
        finals = [_cell(m[p]["final"], m[p]["final_se"], 3) for p in PHASES]
        mean = _cell(m["test"]["mean"], m["test"]["mean_se"], 3)
        rows.append([m["label"], code, *finals, mean, str(m["n"]), _share(m, settings), _cpu(m)])
    return header, rows


def write_csv(path: Path, header: list[str], rows: list[list[str]]) -> None:
    """The table as the docs' table contract wants it: the header row, then the cells as shown."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(rows)


def settings_of(fields: dict[str, Any]) -> LoCASettings:
    """The settings a results file records (JSON lists as tuples; a field it lacks takes its default)."""
    values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
    return LoCASettings(**values)


def report_rows(report: dict[str, Any]) -> list[list[str]]:
    """The table of a ``<name>.json`` report (its methods and the reference agents it holds), header first:
    what ``scripts/tables.py`` writes ``docs/results/loca.csv`` and ``loca2.csv`` from."""
    header, rows = table_rows(report["methods"], report.get("references", []), settings_of(report["settings"]))
    return [header, *rows]


def mean_curve(entry: dict[str, Any]) -> np.ndarray:
    """The evaluated phases' scores one after the other, averaged over the runs (a reference agent's: as stored)."""
    if "curve" in entry:
        return np.asarray(entry["curve"], dtype=np.float64)
    return np.mean([np.concatenate([r["scores"][p] for p in PHASES]) for r in entry["runs"]], axis=0)


def plot_curves(
    path: Path, methods: list[dict[str, Any]], references: list[dict[str, Any]], settings: LoCASettings, title: str
) -> None:
    """The evaluation curve of every method (solid) and reference agent (dashed), against the steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    offsets = np.cumsum([0, *settings.steps])
    x = np.concatenate([offsets[PHASES.index(p)] + np.array(settings.evaluation_points(p)) for p in settings.evaluated])
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for entry, style in [(m, "-") for m in methods] + [(r, "--") for r in references]:
        curve = mean_curve(entry)
        if curve.shape != x.shape:  # a reference agent stored at other phase lengths
            continue
        ax.plot(x / 1000, curve, style, linewidth=1.4, label=f"{entry['label']} ({entry['n']} runs)")
    for p in settings.evaluated:
        ax.hlines(
            optimal_return(settings, p),
            offsets[PHASES.index(p)] / 1000,
            offsets[PHASES.index(p) + 1] / 1000,
            colors="grey",
            linestyles=":",
            linewidth=1,
        )
    ax.set_xlabel("steps (thousands)" + (" of phase 3" if settings.evaluated == ("test",) else ""))
    ax.set_ylabel("fraction ending in the better terminal" if settings.metric == "success" else "return")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _method_path(out: Path, name: str, task: str) -> Path:
    if task.startswith("reference:"):
        return out / f"{name}_reference_runs" / f"{task.split(':', 1)[1]}.json"
    return out / f"{name}_runs" / f"{task}.json"


def _saved(path: Path, key: dict[str, Any]) -> dict[str, Any] | None:
    """A result saved at ``path`` by an earlier call with the same settings (as resolved), runs and seed
    (else None: recompute)."""
    try:
        saved = json.loads(path.read_text())
        same = saved.get("n") == key["n"] and saved.get("seed") == key["seed"]
        same = same and settings_of(saved["settings"]).resolved() == settings_of(key["settings"]).resolved()
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None
    return saved if same else None


def _recorded(settings: LoCASettings) -> dict[str, Any]:
    """What a results file records of ``settings``: every size-dependent value explicit."""
    return cast(dict[str, Any], jsonable(asdict(settings.resolved())))


def _runs_of(name: str, task: str, runs: int | None) -> int:
    if runs is not None:
        return runs
    if task.startswith("reference:"):
        return REFERENCE_RUNS[task.split(":", 1)[1]]
    return RUNS[name].get(task, DEFAULT_RUNS)


def _order(tasks: list[str]) -> list[str]:
    rank = {t: i for i, t in enumerate(COST_ORDER)}
    return sorted(tasks, key=lambda t: rank.get(t, len(rank)))


def _write_references(out: Path, name: str, references: list[dict[str, Any]]) -> None:
    """``<name>_reference.json``: the reference agents measured here (read back by :func:`reference_agents`);
    an agent not run this time keeps its earlier entry."""
    source = (
        "chandar-lab/LoCA, LoCA_tabular/, run by sb3_incrl.experiments.loca_reference (main.py settings: alpha 0.2, "
        "Sarsa(lambda) 0.05, lambda 0.95, epsilon 0.1, q_init 4, model_iterations 5; one pre-training, then the "
        "runs of phases 2-3), numpy.random.seed(seed)"
    )
    merged = {entry["method"]: entry for entry in reference_agents(out, name)}
    merged.update({entry["method"]: entry for entry in references})
    ordered = [merged[a] for a in REFERENCE_AGENTS if a in merged]
    write_json_atomic(out / f"{name}_reference.json", jsonable({"source": source, "agents": ordered}))


def run(args: argparse.Namespace) -> int:
    """``reproduce loca|loca2``: every method (or ``--methods``) through the protocol, then JSON, CSV, figure;
    with ``--reference-code`` (LoCA only) the reference agents too, by the reference code.
    ``reproduce loca-sizes`` is :func:`run_sizes`."""
    if args.problem == "loca-sizes":
        return run_sizes(args)
    name = args.problem
    settings = EXPERIMENTS[name]
    if getattr(args, "phase_steps", None):
        settings = replace(settings, steps=tuple(args.phase_steps))
    methods = args.methods.split(",") if getattr(args, "methods", None) else list(METHODS)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        print(f"sb3-incrl reproduce: error: unknown methods {unknown}; allowed: {list(METHODS)}", file=sys.stderr)
        return 2
    code = getattr(args, "reference_code", None)
    agents: list[str] = []
    if code is not None:
        if settings.metric != "success":
            print(f"sb3-incrl reproduce: error: --reference-code runs LoCA's agents, not {name}'s", file=sys.stderr)
            return 2
        try:
            code = str(code_folder(code))
        except FileNotFoundError as err:
            print(f"sb3-incrl reproduce: error: {err}", file=sys.stderr)
            return 2
        chosen = getattr(args, "reference_agents", None)
        agents = chosen.split(",") if chosen else list(REFERENCE_AGENTS)
        if any(a not in REFERENCE_AGENTS for a in agents):
            print(f"sb3-incrl reproduce: error: reference agents are {list(REFERENCE_AGENTS)}", file=sys.stderr)
            return 2
    out = args.out if args.out is not None else Path("results") / name
    (out / f"{name}_runs").mkdir(parents=True, exist_ok=True)
    if agents:
        (out / f"{name}_reference_runs").mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    tasks = [*methods, *(f"reference:{a}" for a in agents)]

    def key(task: str) -> dict[str, Any]:
        return {"settings": _recorded(settings), "n": _runs_of(name, task, args.runs), "seed": args.seed}

    done = {t: saved for t in tasks if (saved := _saved(_method_path(out, name, t), key(t))) is not None}
    todo = [(t, settings, _runs_of(name, t, args.runs), args.seed, code) for t in _order(tasks) if t not in done]
    for result in run_tasks(run_task, todo, args.jobs):
        write_json_atomic(_method_path(out, name, result["task"]), jsonable({**key(result["task"]), **result}))
        done[result["task"]] = result
    results = [done[m] for m in methods]
    if agents:
        _write_references(out, name, [done[f"reference:{a}"] for a in agents])
    report = {
        "settings": _recorded(settings),
        "runs": {t: _runs_of(name, t, args.runs) for t in tasks},
        "seed": args.seed,
        "jobs": args.jobs,
        "computed": [task[0] for task in todo],
        "seconds": time.perf_counter() - started,
        "cpu_seconds": {t: done[t].get("cpu_seconds") for t in tasks},
        "methods": results,
    }
    references = reference_agents(out, name)
    report["references"] = references
    write_json_atomic(out / f"{name}.json", jsonable(report))
    header, rows = table_rows(results, references, settings)
    write_csv(out / f"{name}.csv", header, rows)
    counts = sorted({m["n"] for m in results})
    plot_curves(out / f"{name}.png", results, references, settings, f"{name}: {'/'.join(map(str, counts))} runs")
    print(" | ".join(header))
    for row in rows:
        print(" | ".join(row))
    print(f"\n{len(tasks)} methods and agents ({len(todo)} computed) in {report['seconds']:.0f} s; results in {out}/")
    return 0


#: ``reproduce loca-sizes``: the grids (rows, columns; the reference's among them) and the methods it runs by default
SIZES = ((4, 15), (4, 25), (12, 25), (6, 40), (8, 60))
SIZE_METHODS = ("tabular-q", "dyna-q", "dyna-q+", "prioritized-sweeping", "incremental")
SIZES_NAME = "loca_sizes"


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """``"4x15,6x40"`` (rows x columns) as [(4, 15), (6, 40)]; a ValueError names a bad item."""
    sizes = []
    for item in text.split(","):
        try:
            rows, columns = (int(part) for part in item.lower().split("x"))
        except ValueError:
            raise ValueError(f"size {item!r} is not ROWSxCOLUMNS (e.g. 4x15)") from None
        LoCASettings(width=columns, height=rows)  # refuses a grid LoCA cannot have
        sizes.append((rows, columns))
    if len(set(sizes)) != len(sizes):
        raise ValueError(f"sizes {text!r} name a grid twice")
    return sizes


def size_label(settings: LoCASettings) -> str:
    return f"{settings.height}x{settings.width}"


def run_sized(task: str, settings: LoCASettings, runs: int, seed: int) -> dict[str, Any]:
    """A method of :data:`METHODS` on the grid of ``settings``, labelled with its size."""
    return {"size": size_label(settings), **run_task(task, settings, runs, seed, None)}


def _evaluated_from(settings: LoCASettings) -> str:
    columns = settings.columns
    if columns is None:
        where = "every state"
    else:
        where = f"column {columns[0]}" if len(columns) == 1 else f"columns {columns[0]}-{columns[-1]}"
    return f"{where}, <= {settings.eval_steps} steps"


def size_rows(report: dict[str, Any]) -> list[list[str]]:
    """The table of a ``loca_sizes.json`` report, header first: per grid, its methods' LoCA rows (as in the
    LoCA table, without the Code column) after the grid and where evaluation episodes start."""
    out: list[list[str]] = []
    for entry in report["sizes"]:
        settings = settings_of(entry["settings"])
        header, rows = table_rows(entry["methods"], [], settings)
        grid = f"{settings.height} x {settings.width}"
        out += [[grid, _evaluated_from(settings), row[0], *row[2:]] for row in rows]
    return [["Grid (rows x columns)", "Evaluated from", header[0], *header[2:]], *out]


def run_sizes(args: argparse.Namespace) -> int:
    """``reproduce loca-sizes``: LoCA (the reference's phases) on other grids, every size-dependent value
    following the width; writes ``loca_sizes_runs/<rows>x<columns>/<method>.json`` as each finishes (reused
    by a later call with the same settings, runs and seed), ``loca_sizes.json`` and ``loca_sizes.csv``."""
    methods = args.methods.split(",") if getattr(args, "methods", None) else list(SIZE_METHODS)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        print(f"sb3-incrl reproduce: error: unknown methods {unknown}; allowed: {list(METHODS)}", file=sys.stderr)
        return 2
    if getattr(args, "reference_code", None) is not None:
        print("sb3-incrl reproduce: error: --reference-code runs the reference's 4 x 25 grid only", file=sys.stderr)
        return 2
    try:
        sizes = parse_sizes(args.sizes) if getattr(args, "sizes", None) else list(SIZES)
    except ValueError as err:
        print(f"sb3-incrl reproduce: error: {err}", file=sys.stderr)
        return 2
    base = replace(LOCA, steps=tuple(args.phase_steps)) if getattr(args, "phase_steps", None) else LOCA
    grids = {f"{r}x{c}": replace(base, width=c, height=r) for r, c in sizes}
    runs = DEFAULT_RUNS if args.runs is None else args.runs
    out = args.out if args.out is not None else Path("results") / SIZES_NAME
    started = time.perf_counter()

    def path(grid: str, method: str) -> Path:
        return out / f"{SIZES_NAME}_runs" / grid / f"{method}.json"

    def key(grid: str) -> dict[str, Any]:
        return {"settings": _recorded(grids[grid]), "n": runs, "seed": args.seed}

    tasks = [(grid, m) for grid in grids for m in methods]
    done = {t: saved for t in tasks if (saved := _saved(path(*t), key(t[0]))) is not None}
    todo = [(m, grids[g], runs, args.seed) for m in _order(methods) for g in grids if (g, m) not in done]
    for result in run_tasks(run_sized, todo, args.jobs):
        grid = result["size"]
        path(grid, result["task"]).parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path(grid, result["task"]), jsonable({**key(grid), **result}))
        done[(grid, result["task"])] = result
    report = {
        "runs": runs,
        "seed": args.seed,
        "jobs": args.jobs,
        "computed": [f"{size_label(t[1])}:{t[0]}" for t in todo],
        "seconds": time.perf_counter() - started,
        "sizes": [{"settings": _recorded(s), "methods": [done[(g, m)] for m in methods]} for g, s in grids.items()],
    }
    write_json_atomic(out / f"{SIZES_NAME}.json", jsonable(report))
    header, *rows = size_rows(report)
    write_csv(out / f"{SIZES_NAME}.csv", header, rows)
    print(" | ".join(header))
    for row in rows:
        print(" | ".join(row))
    print(f"\n{len(tasks)} grid-method pairs ({len(todo)} computed) in {report['seconds']:.0f} s; results in {out}/")
    return 0
