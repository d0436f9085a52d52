"""``sb3-incrl reproduce loca|loca2``: every method of the package through the LoCA protocol, its table and figure.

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
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

from sb3_incrl.algorithm import TabularQ
from sb3_incrl.callbacks import IncrementalAdapt
from sb3_incrl.experiments.baselines import DEFAULTS as BASELINES
from sb3_incrl.experiments.dispatch import run_tasks
from sb3_incrl.experiments.loca import LOCA, LOCA2, PHASES, LoCASettings, optimal_return, run_loca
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


def _prql_after(model: BaseAlgorithm, callback: BaseCallback | None, settings: LoCASettings):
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


_PLANNING = {"planning_steps": BASELINES.planning_steps}
METHODS: dict[str, LoCAMethod] = {
    "tabular-q": LoCAMethod("TabularQ", _learner(TabularQ)),
    "dyna-q": LoCAMethod("DynaQ", _learner(DynaQ, **_PLANNING)),
    "dyna-q+": LoCAMethod("DynaQPlus", _learner(DynaQPlus, kappa=BASELINES.kappa, **_PLANNING)),
    "prioritized-sweeping": LoCAMethod(
        "PrioritizedSweepingQ", _learner(PrioritizedSweepingQ, theta=BASELINES.theta, **_PLANNING)
    ),
    "prql": LoCAMethod("PRQL (phase 1: TabularQ)", _learner(TabularQ), _prql_after),
    "incremental": LoCAMethod("TabularQ + IncrementalAdapt()", _learner(TabularQ, IncrementalAdapt)),
}


def run_method(name: str, settings: LoCASettings, runs: int, seed: int) -> dict[str, Any]:
    """The protocol for one method of :data:`METHODS`, timed."""
    started, cpu = time.perf_counter(), time.process_time()
    method = METHODS[name]
    result = run_loca(method.make, settings, runs, seed, method.switch)
    timing = {"seconds": time.perf_counter() - started, "cpu_seconds": time.process_time() - cpu}
    return {"method": name, "label": method.label, "n": runs, **timing, **result}


def _cell(mean: float, se: float, digits: int) -> str:
    return f"{mean:,.{digits}f} ± {se:,.{digits}f}"


def reference_agents(out: Path, name: str) -> list[dict[str, Any]]:
    """The reference code's agents measured here (``<out>/<name>_reference.json``, if there)."""
    path = out / f"{name}_reference.json"
    return json.loads(path.read_text())["agents"] if path.exists() else []


def _detector_steps(method: dict[str, Any]) -> str:
    runs = method.get("runs", [])
    return f"{np.mean([r['detector_steps'] for r in runs]):,.0f}" if runs and "detector_steps" in runs[0] else "-"


def table_rows(
    methods: list[dict[str, Any]], references: list[dict[str, Any]], settings: LoCASettings
) -> tuple[list[str], list[list[str]]]:
    """The table: header and rows, the package's methods then the reference agents (LoCA: the regret;
    LoCA2: the last return of each phase and the mean over phase 3, beside an optimal policy's)."""
    everything = [(m, "sb3-incrl") for m in methods] + [(r, "reference") for r in references]
    if settings.metric == "success":
        header = ["Method", "Code", "LoCA regret (± s.e.)", "Runs", "Detector steps per run"]
        rows = [
            [m["label"], code, _cell(m["regret"], m["regret_se"], 0), str(m["n"]), _detector_steps(m)]
            for m, code in everything
        ]
        return header, rows
    header = ["Method", "Code", *(f"Return, end of phase {i + 1}" for i in range(3)), "Mean return, phase 3", "Runs"]
    optimal = [f"{optimal_return(settings, p):.3f}" for p in PHASES]
    rows = [["optimal policy", "exact", *optimal, optimal[-1], "-"]]
    for m, code in everything:
        finals = [_cell(m[p]["final"], m[p]["final_se"], 3) for p in PHASES]
        rows.append([m["label"], code, *finals, _cell(m["test"]["mean"], m["test"]["mean_se"], 3), str(m["n"])])
    return header, rows


def write_csv(path: Path, header: list[str], rows: list[list[str]]) -> None:
    """The table as the docs' table contract wants it: the header row, then the cells as shown."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        writer.writerows(rows)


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
        ax.plot(x / 1000, mean_curve(entry), style, linewidth=1.4, label=entry["label"])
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


def _method_path(out: Path, name: str, method: str) -> Path:
    return out / f"{name}_runs" / f"{method}.json"


def _saved_method(out: Path, name: str, method: str, key: dict[str, Any]) -> dict[str, Any] | None:
    """A method's result saved by an earlier call with the same settings, runs and seed (else None: recompute)."""
    path = _method_path(out, name, method)
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return saved if all(saved.get(k) == v for k, v in key.items()) else None


def run(args: argparse.Namespace) -> int:
    """``reproduce loca|loca2``: every method (or ``--methods``) through the protocol, then JSON, CSV, figure."""
    name = args.problem
    settings = EXPERIMENTS[name]
    if getattr(args, "phase_steps", None):
        settings = replace(settings, steps=tuple(args.phase_steps))
    runs = args.runs if args.runs is not None else 10
    methods = args.methods.split(",") if getattr(args, "methods", None) else list(METHODS)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        print(f"sb3-incrl reproduce: error: unknown methods {unknown}; allowed: {list(METHODS)}", file=sys.stderr)
        return 2
    out = args.out if args.out is not None else Path("results") / name
    (out / f"{name}_runs").mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    key = {"settings": jsonable(asdict(settings)), "n": runs, "seed": args.seed}
    done = {m: saved for m in methods if (saved := _saved_method(out, name, m, key)) is not None}
    todo = [(m, settings, runs, args.seed) for m in methods if m not in done]
    for result in run_tasks(run_method, todo, args.jobs):
        write_json_atomic(_method_path(out, name, result["method"]), jsonable({**key, **result}))
        done[result["method"]] = result
    results = [done[m] for m in methods]
    report = {
        "settings": asdict(settings),
        "runs": runs,
        "seed": args.seed,
        "jobs": args.jobs,
        "computed": [task[0] for task in todo],
        "seconds": time.perf_counter() - started,
        "methods": results,
    }
    write_json_atomic(out / f"{name}.json", jsonable(report))
    references = reference_agents(out, name)
    header, rows = table_rows(results, references, settings)
    write_csv(out / f"{name}.csv", header, rows)
    plot_curves(out / f"{name}.png", results, references, settings, f"{name}: {runs} runs per method")
    print(" | ".join(header))
    for row in rows:
        print(" | ".join(row))
    print(f"\n{len(methods)} methods x {runs} runs in {report['seconds']:.0f} s; results in {out}/")
    return 0
