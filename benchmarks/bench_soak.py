"""A long soak: ``model.learn`` for many steps on a maze that drifts every ``--period`` steps.

The world is Maze-v0 (the paper's maze, 22 x 22 cells) with a drift every ``--period`` learner
steps, cycling through the three kinds users meet: an obstacle on the route (the paper's
(13, 10)), a slip change (each move slips to a perpendicular one with p = 0.1, then back to 0),
and a reward change (the goal moves from (1, 19) to (1, 20), then back). Each adaptation strategy of
``IncrementalAdapt`` learns through the whole schedule with one ``model.learn`` call
(TabularQ, epsilon-greedy with a floor of 0.1), alone and through a ``SubprocVecEnv`` of 4 envs.

Every ``--check`` steps the greedy policy's exact value in the current world is compared with
V*(start) (a drift counts as adapted to once the gap is <= 5 %); every period the process's
resident memory (current and peak, workers included), the adaptation history, the logger's
keys, the model's record and the warnings so far are recorded. Flat memory means: the peak
RSS at the last period within 10 % of the first's.

Prints one table row per strategy and env count and writes ``docs/results/soak.csv`` (the table)
and ``docs/results/soak.json`` (per period). ``--full`` is the issue's size: 10^7 steps, a drift
every 10^6; the default is 3 x 10^5 steps with a drift every 3 x 10^4 (the same ten drifts in
1/33 of the steps: what fits a shared machine, docs/reliability.md gives the measured speed).

    python benchmarks/bench_soak.py                 # 3 x 10^5 steps per strategy and env count
    python benchmarks/bench_soak.py --full          # 10^7 steps per strategy and env count
"""

from __future__ import annotations

import argparse
import csv
import io
import os
import resource
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import sb3_incrl  # noqa: F401  (registers the environments)
from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt.updates import Remeasure
from sb3_incrl.core.stochastic import greedy_policy, optimal_values, policy_values
from sb3_incrl.envs.drift import DriftSchedule
from sb3_incrl.jsonio import write_json_atomic, write_text_atomic
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

ENV_ID, GAMMA = "sb3_incrl/Maze-v0", 0.95
#: the cycle of drifts (obstacle, slip, reward; then each undone)
CYCLE = (
    {"kind": "add_obstacle", "cell": [13, 10]},
    {"kind": "set_slip", "p": 0.1},
    {"kind": "move_goal", "cell": [1, 20]},
    {"kind": "remove_obstacle", "cell": [13, 10]},
    {"kind": "set_slip", "p": 0.0},
    {"kind": "move_goal", "cell": [1, 19]},
)
#: a drift is adapted to once the greedy policy's value is within this fraction of V*(start)
GAP = 0.05


def strategies() -> dict[str, Callable[[], IncrementalAdapt]]:
    """Every adaptation strategy of ``IncrementalAdapt`` (its detectors with the exact test, and the
    statistical test alone and with re-measuring)."""
    exact = {
        f"exact-{detector}": (lambda d=detector: IncrementalAdapt(detector=d))
        for detector in ("uniform", "local", "none", "route", "local-route")
    }
    return {
        **exact,
        "statistical": lambda: IncrementalAdapt(test="change"),
        "statistical-remeasure": lambda: IncrementalAdapt(test="change", update=Remeasure()),
    }


def schedule(steps: int, period: int, n_envs: int) -> list[dict[str, Any]]:
    """Drifts at every ``period`` learner steps; each env counts its own steps (1 / n_envs of them)."""
    return [
        {"at_timestep": k * period // n_envs, **CYCLE[(k - 1) % len(CYCLE)]} for k in range(1, steps // period)
    ]


def make_env(drifts: list[dict[str, Any]]) -> Callable[[], gym.Env]:
    return lambda: DriftSchedule(gym.make(ENV_ID), drifts)


def rss_mib(pids: list[int]) -> float:
    """Resident memory of the processes, MiB (Linux /proc)."""
    pages = 0
    for pid in pids:
        try:
            pages += int(Path(f"/proc/{pid}/statm").read_text().split()[1])
        except OSError:
            pass
    return pages * resource.getpagesize() / 2**20


def greedy_gap(world: Any, q: np.ndarray) -> float:
    """(V*(start) - V^greedy(start)) / |V*(start)| in the world as it is now (exact, on its table)."""
    table = world.stochastic_table()
    _, v_star = optimal_values(table, GAMMA)
    v = policy_values(table, greedy_policy(q), GAMMA)
    return float((v_star[table.start] - v[table.start]) / abs(v_star[table.start]))


class Probe(BaseCallback):
    """Measures the soak: the greedy gap every ``check`` steps, memory and sizes every ``period`` steps."""

    def __init__(self, adapt: IncrementalAdapt, period: int, check: int, drifts: int, worker_pids: list[int]):
        super().__init__()
        self.adapt, self.period, self.check, self.worker_pids = adapt, period, check, worker_pids
        self.drift_at = [k * period for k in range(1, drifts + 1)]
        self.adapted_after: list[int | None] = [None] * drifts
        self.periods: list[dict[str, Any]] = []
        self.warnings: list[warnings.WarningMessage] = []
        self.started = time.perf_counter()

    def _world(self) -> Any:
        return self.training_env.get_attr("unwrapped", indices=[0])[0]

    def _on_step(self) -> bool:
        t = self.num_timesteps
        n = self.training_env.num_envs
        if t % self.check < n:
            self._check_gap(t)
        if t % self.period < n:
            self._record_period(t)
        return True

    def _check_gap(self, t: int) -> None:
        last = max((k for k, at in enumerate(self.drift_at) if at <= t), default=None)
        if last is None or self.adapted_after[last] is not None:
            return
        if greedy_gap(self._world(), self.model.q_table) <= GAP:
            self.adapted_after[last] = t - self.drift_at[last]

    def _record_period(self, t: int) -> None:
        arrays = self.model.env_model.arrays
        self.periods.append(
            {
                "steps": t,
                "seconds": time.perf_counter() - self.started,
                "rss_mib": rss_mib([os.getpid(), *self.worker_pids]),
                "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "history": len(self.adapt.history),
                "model_history": len(self.model.adaptation_history),
                "logger_keys": len(self.model.logger.name_to_value),
                "model_record_bytes": int(sum(a.nbytes for a in arrays)),
                "ep_info_buffer": len(self.model.ep_info_buffer or ()),
                "warnings": len(self.warnings),
            }
        )


def _worker_pids(env: Any) -> list[int]:
    return [p.pid for p in getattr(env, "processes", [])]


def soak(name: str, make_adapt: Callable[[], IncrementalAdapt], args: argparse.Namespace, n_envs: int) -> dict:
    """One strategy through the whole schedule: its per-period records and drifts adapted to."""
    drifts = schedule(args.steps, args.period, n_envs)
    factories = [make_env(drifts)] * n_envs
    env = SubprocVecEnv(factories) if n_envs > 1 else DummyVecEnv(factories)
    model = TabularQ(
        "TabularPolicy", env, gamma=GAMMA, exploration_fraction=0.02, exploration_final_eps=0.1, seed=args.seed
    )
    adapt = make_adapt()
    probe = Probe(adapt, args.period, args.check, len(drifts), _worker_pids(env))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        probe.warnings = caught
        model.learn(args.steps, callback=[adapt, probe])
    env.close()
    delays = [d for d in probe.adapted_after if d is not None]
    rss = [p["rss_mib"] for p in probe.periods]
    return {
        "strategy": name,
        "n_envs": n_envs,
        "steps": model.num_timesteps,
        "seconds": time.perf_counter() - probe.started,
        "drifts": len(drifts),
        "adapted": len(delays),
        "adapted_after": probe.adapted_after,
        "kinds": [d["kind"] for d in drifts],
        "rss_first_mib": rss[0],
        "rss_last_mib": rss[-1],
        "rss_growth": rss[-1] / rss[0] - 1,
        "warnings": len(probe.warnings),
        "warning_texts": sorted({str(w.message)[:200] for w in probe.warnings}),
        "periods": probe.periods,
    }


TABLE_HEADER = (
    "strategy",
    "envs",
    "steps",
    "steps/s",
    "RSS at period 1 (MiB)",
    "RSS at the end (MiB)",
    "growth",
    "drifts adapted to",
    "median steps to adapt",
    "history records",
    "warnings",
)


def table_row(r: dict[str, Any]) -> list[str]:
    delays = [d for d in r["adapted_after"] if d is not None]
    last = r["periods"][-1]
    return [
        r["strategy"],
        str(r["n_envs"]),
        f"{r['steps']:,}",
        f"{r['steps'] / r['seconds']:,.0f}",
        f"{r['rss_first_mib']:.0f}",
        f"{r['rss_last_mib']:.0f}",
        f"{100 * r['rss_growth']:+.1f} %",
        f"{r['adapted']} / {r['drifts']}",
        f"{int(np.median(delays)):,}" if delays else "-",
        str(last["history"]),
        str(r["warnings"]),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--full", action="store_true", help="the issue's size: 10^7 steps, a drift every 10^6")
    parser.add_argument("--steps", type=int, default=300_000, help="learner steps per strategy (default 3 x 10^5)")
    parser.add_argument("--period", type=int, default=30_000, help="steps between drifts (default 3 x 10^4)")
    parser.add_argument("--check", type=int, default=2_000, help="steps between greedy-gap checks (default 2,000)")
    parser.add_argument("--strategies", default="all", help="comma-separated names of strategies(), or all")
    parser.add_argument("--envs", default="1,4", help="comma-separated env counts (default 1,4: SubprocVecEnv)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("docs/results"), help="where soak.csv/json go")
    args = parser.parse_args()
    if args.full:
        args.steps, args.period, args.check = 10_000_000, 1_000_000, 10_000
    chosen = strategies() if args.strategies == "all" else {n: strategies()[n] for n in args.strategies.split(",")}
    rows, raw = [], []
    args.out.mkdir(parents=True, exist_ok=True)
    for n_envs in (int(n) for n in args.envs.split(",")):
        for name, make_adapt in chosen.items():
            result = soak(name, make_adapt, args, n_envs)
            raw.append(result)
            rows.append(table_row(result))
            print(" | ".join(rows[-1]), flush=True)
            write_results(args, rows, raw)  # after each run: an interrupted soak keeps its finished rows


def write_results(args: argparse.Namespace, rows: list[list[str]], raw: list[dict[str, Any]]) -> None:
    text = io.StringIO(newline="")
    csv.writer(text).writerows([TABLE_HEADER, *rows])
    write_text_atomic(args.out / "soak.csv", text.getvalue())
    write_json_atomic(args.out / "soak.json", {"steps": args.steps, "period": args.period, "runs": raw})


if __name__ == "__main__":
    main()
