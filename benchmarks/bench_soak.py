"""A long soak: ``model.learn`` for many steps on a maze that drifts every ``--period`` steps.

The world is Maze-v0 (the paper's maze, 22 x 22 cells) with a drift every ``--period`` learner
steps, cycling through the three kinds users meet: an obstacle on the route (the paper's
(13, 10)), a slip change (each move slips to a perpendicular one with p = 0.01, then back to 0),
and a reward change (the goal moves from (1, 19) to (1, 20), then back). Each strategy of
:func:`strategies` (``IncrementalAdapt()``, ``.paper()``, a ``Sweep`` update, ``NoDetector``, the exact
test with no detector, and TabularQ alone) learns through the whole schedule with one ``model.learn``
call (TabularQ, epsilon-greedy with a floor of 0.1), alone or through a ``SubprocVecEnv`` (``--envs 4``).

Every ``--check`` steps the greedy policy's exact value in the current world is compared with
V*(start) (a drift counts as adapted to once the gap is <= 5 %); every period the resident memory
of the process and its workers (now and peak: /proc VmRSS, VmHWM), the adaptation history, the
logger's keys, the model's record and the warnings so far are recorded, and the run so far is saved
(an interrupted run keeps its periods, marked unfinished).

Writes ``docs/results/soak/soak.json`` (every run, per period; a run replaces the earlier one of its
strategy and env count) and the tables ``docs/results/soak.csv``, ``docs/results/soak_drifts.csv`` and
``docs/results/soak_rss.csv`` (:func:`table_rows`, :func:`drift_rows`, :func:`rss_rows`: ``scripts/tables.py``
makes the same from the JSON). Run one
strategy per process, so that each peak RSS is its own. ``--full`` is the issue's size: 10^7 steps, a
drift every 10^6.

    python benchmarks/bench_soak.py --strategies default --envs 1                # 3 x 10^5 steps, a drift every 3 x 10^4
    python benchmarks/bench_soak.py --full --strategies default --envs 1         # 10^7 steps, a drift every 10^6
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import sb3_incrl  # noqa: F401  (registers the environments)
from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import ExactTest, NoDetector, Sweep
from sb3_incrl.core.stochastic import greedy_policy, optimal_values, policy_values
from sb3_incrl.envs.drift import DriftSchedule
from sb3_incrl.jsonio import write_json_atomic, write_text_atomic
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

ENV_ID, GAMMA = "sb3_incrl/Maze-v0", 0.95
#: the slip of the slip drift. With the maze's -100 for a move into a wall, a slip of 0.1 makes V*(start) negative
#: (-28.2): the optimal policy never goes for the goal but hides on two cells where no slip hits a wall, so the
#: goal and obstacle drifts under it changed nothing, and once the slip was undone every learner's Q (negative
#: everywhere) made a two-cell loop of reward 0 its greedy policy (gap 100 %). With 0.01 the goal stays worth
#: reaching in every world of the cycle (V*(start) 3.6 to 15.8; :func:`check_cycle`).
SLIP = 0.01
#: the cycle of drifts (obstacle, slip, reward; then each undone)
CYCLE = (
    {"kind": "add_obstacle", "cell": [13, 10]},
    {"kind": "set_slip", "p": SLIP},
    {"kind": "move_goal", "cell": [1, 20]},
    {"kind": "remove_obstacle", "cell": [13, 10]},
    {"kind": "set_slip", "p": 0.0},
    {"kind": "move_goal", "cell": [1, 19]},
)
#: a drift is adapted to once the greedy policy's value is within this fraction of V*(start)
GAP = 0.05


def strategies() -> dict[str, Callable[[], IncrementalAdapt | None]]:
    """The adaptation strategies soaked: the default, the paper's scheme, the default with the propagation update,
    the default with no detector, and the exact test with no detector (the one that wrote a record per slipping
    step before one change became one record)."""
    return {
        "q-learning": lambda: None,  # TabularQ alone: what learning does without adaptation
        "default": lambda: IncrementalAdapt(),
        "paper": lambda: IncrementalAdapt.paper(),
        "sweep": lambda: IncrementalAdapt(update=Sweep()),
        "no-detector": lambda: IncrementalAdapt(detector=NoDetector()),
        "exact-no-detector": lambda: IncrementalAdapt(test=ExactTest(), detector=NoDetector()),
    }


def check_cycle() -> list[float]:
    """V*(start) in each world of the cycle (after each drift, in order); raises if one is <= 0 (a world where the
    optimal policy does not go for the goal, so that "adapted to" would mean learning to avoid it)."""
    world = gym.make(ENV_ID).unwrapped
    values = []
    for drift in CYCLE:
        kwargs = {k: v for k, v in drift.items() if k != "kind"}
        getattr(world, drift["kind"])(**kwargs)
        table = world.stochastic_table()
        values.append(float(optimal_values(table, GAMMA)[1][table.start]))
    if min(values) <= 0:
        raise ValueError(f"V*(start) after each drift of the cycle: {values}; every one must be > 0")
    return values


def schedule(steps: int, period: int, n_envs: int) -> list[dict[str, Any]]:
    """Drifts at every ``period`` learner steps; each env counts its own steps (1 / n_envs of them)."""
    return [{"at_timestep": k * period // n_envs, **CYCLE[(k - 1) % len(CYCLE)]} for k in range(1, steps // period)]


def make_env(drifts: list[dict[str, Any]]) -> Callable[[], gym.Env]:
    return lambda: DriftSchedule(gym.make(ENV_ID), drifts)


def rss_mib(pids: list[int]) -> tuple[float, float]:
    """(resident memory now, peak resident memory) of the processes together, MiB (Linux /proc: VmRSS, VmHWM)."""
    now = peak = 0
    for pid in pids:
        try:
            fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines())
        except (OSError, ValueError):
            continue
        now += int(fields.get("VmRSS", "0 kB").split()[0])
        peak += int(fields.get("VmHWM", "0 kB").split()[0])
    return now / 1024, peak / 1024


def greedy_gap(world: Any, q: np.ndarray) -> float:
    """(V*(start) - V^greedy(start)) / |V*(start)| in the world as it is now (exact, on its table)."""
    table = world.stochastic_table()
    _, v_star = optimal_values(table, GAMMA)
    v = policy_values(table, greedy_policy(q), GAMMA)
    return float((v_star[table.start] - v[table.start]) / abs(v_star[table.start]))


class Probe(BaseCallback):
    """Measures the soak: the greedy gap every ``check`` steps, memory and sizes every ``period`` steps
    (``on_period`` is called with the run so far, to save it)."""

    def __init__(
        self,
        adapt: IncrementalAdapt | None,
        period: int,
        check: int,
        drifts: int,
        worker_pids: list[int],
        on_period: Callable[[], None],
    ) -> None:
        super().__init__()
        self.adapt, self.period, self.check, self.worker_pids = adapt, period, check, worker_pids
        self.on_period = on_period
        self.drift_at = [k * period for k in range(1, drifts + 1)]
        self.adapted_after: list[int | None] = [None] * drifts
        self.last_gap: list[float | None] = [None] * drifts
        self.gaps: list[tuple[int, float]] = []  # (step, gap) of every check after the first drift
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
        if last is None:
            return
        gap = greedy_gap(self._world(), self.model.q_table)
        self.last_gap[last] = gap
        self.gaps.append((t, round(gap, 4)))
        if self.adapted_after[last] is None and gap <= GAP:
            self.adapted_after[last] = t - self.drift_at[last]

    def _record_period(self, t: int) -> None:
        arrays = self.model.env_model.arrays
        rss, peak = rss_mib([os.getpid(), *self.worker_pids])
        self.periods.append(
            {
                "steps": t,
                "seconds": time.perf_counter() - self.started,
                "rss_mib": rss,
                "peak_rss_mib": peak,
                "history": len(self.adapt.history) if self.adapt is not None else 0,
                "model_history": len(self.model.adaptation_history),
                "logger_keys": len(self.model.logger.name_to_value),
                "model_record_bytes": int(sum(a.nbytes for a in arrays)),
                "ep_info_buffer": len(self.model.ep_info_buffer or ()),
                "warnings": len(self.warnings),
            }
        )
        print(f"  {t:,} steps {self.periods[-1]['seconds']:.0f} s: {self.periods[-1]}", flush=True)
        self.on_period()


def _worker_pids(env: Any) -> list[int]:
    return [p.pid for p in getattr(env, "processes", [])]


def soak(
    name: str, make_adapt: Callable[[], IncrementalAdapt | None], args: argparse.Namespace, n_envs: int, save: Callable
) -> dict:
    """One strategy through the whole schedule: its per-period records and drifts adapted to (``save(result)`` after
    each period, with ``finished`` False until the end)."""
    drifts = schedule(args.steps, args.period, n_envs)
    factories = [make_env(drifts)] * n_envs
    env = SubprocVecEnv(factories) if n_envs > 1 else DummyVecEnv(factories)
    model = TabularQ(
        "TabularPolicy", env, gamma=GAMMA, exploration_fraction=0.02, exploration_final_eps=0.1, seed=args.seed
    )
    adapt = make_adapt()
    probe: Probe

    def result(finished: bool) -> dict[str, Any]:
        return {
            "strategy": name,
            "n_envs": n_envs,
            "target_steps": args.steps,
            "period": args.period,
            "finished": finished,
            "steps": int(model.num_timesteps),
            "seconds": time.perf_counter() - probe.started,
            "drifts": len(drifts),
            "adapted_after": probe.adapted_after,
            "last_gap": probe.last_gap,
            "gaps": probe.gaps,
            "kinds": [d["kind"] for d in drifts],
            "cycle": list(CYCLE),
            "warnings": len(probe.warnings),
            "warning_texts": sorted({str(w.message)[:200] for w in probe.warnings}),
            "history": [
                {k: r[k] for k in ("timestep", "last_timestep", "cause", "drift_pairs", "replans", "merged")}
                for r in (adapt.history if adapt is not None else [])
            ],
            "periods": probe.periods,
        }

    probe = Probe(adapt, args.period, args.check, len(drifts), _worker_pids(env), lambda: save(result(False)))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        probe.warnings = caught
        model.learn(args.steps, callback=[probe] if adapt is None else [adapt, probe])
    env.close()
    final = result(True)
    save(final)
    return final


TABLE_HEADER = (
    "strategy",
    "envs",
    "steps",
    "steps/s",
    "peak RSS after period 1 (MiB)",
    "after period 4 (MiB)",
    "at the end (MiB)",
    "growth from period 1",
    "growth from period 4",
    "drifts adapted to",
    "median steps to adapt",
    "history records",
    "warnings",
)


def _reached(r: dict[str, Any]) -> list[int]:
    """The drifts of a run that happened within the steps it ran (an unfinished run counts only those)."""
    return [k for k in range(r["drifts"]) if (k + 1) * r["period"] < r["steps"]]


#: the commit that made IncrementalAdapt() AutoTest(), Route(), Sweep(continual=True); runs that recorded no
#: cycle were measured before it, with a slip of 0.1
FORMER = "5f3a845"


def _label(r: dict[str, Any]) -> str:
    return r["strategy"] + ("" if "cycle" in r else f" (before {FORMER}, slip 0.1)")


def table_rows(raw: dict[str, Any]) -> list[list[str]]:
    """The soak table (``docs/results/soak.csv``) from ``docs/results/soak/soak.json``."""
    rows = [list(TABLE_HEADER)]
    for r in raw["runs"]:
        reached = _reached(r)
        delays = [r["adapted_after"][k] for k in reached if r["adapted_after"][k] is not None]
        first, last = r["periods"][0], r["periods"][-1]
        fourth = r["periods"][min(3, len(r["periods"]) - 1)]  # after the first obstacle, slip and goal drifts
        steps = f"{r['steps']:,}" + ("" if r["finished"] else f" of {r['target_steps']:,} (stopped)")
        rows.append(
            [
                _label(r),
                str(r["n_envs"]),
                steps,
                f"{last['steps'] / last['seconds']:,.0f}",
                f"{first['peak_rss_mib']:.0f}",
                f"{fourth['peak_rss_mib']:.0f}",
                f"{last['peak_rss_mib']:.0f}",
                f"{100 * (last['peak_rss_mib'] / first['peak_rss_mib'] - 1):+.1f} %",
                f"{100 * (last['peak_rss_mib'] / fourth['peak_rss_mib'] - 1):+.1f} %",
                f"{len(delays)} / {len(reached)}",
                f"{int(np.median(delays)):,}" if delays else "-",
                str(last["history"]),
                str(r["warnings"]),
            ]
        )
    return rows


def drift_rows(raw: dict[str, Any]) -> list[list[str]]:
    """Per drift of each run that recorded its cycle (``docs/results/soak_drifts.csv``): its kind, whether and when the greedy policy came
    within 5 % of V*(start), the gap at the last check before the next drift, and (runs that recorded every check)
    how many checks of the period's second half were within 5 %, and the largest gap there: whether it stayed."""
    header = ["strategy", "envs", "drift", "at step", "kind", "adapted after (steps)", "gap at the last check"]
    rows = [[*header, "checks within 5 % in the period's second half", "largest gap there"]]
    for r in raw["runs"]:
        if "cycle" not in r:  # measured with a slip of 0.1, under which the drifts were degenerate (see SLIP)
            continue
        cycle = r["cycle"]
        for k in _reached(r):
            after, gap = r["adapted_after"][k], r["last_gap"][k]
            # the checks of the drift's second half period (runs that recorded every check)
            start, end = (k + 1) * r["period"], (k + 2) * r["period"]
            late = [g for t, g in r.get("gaps", ()) if start + (end - start) // 2 <= t < end]
            rows.append(
                [
                    _label(r),
                    str(r["n_envs"]),
                    str(k + 1),
                    f"{(k + 1) * r['period']:,}",
                    r["kinds"][k] + (f" {cycle[k % len(cycle)]['p']}" if "slip" in r["kinds"][k] else ""),
                    "no" if after is None else f"{after:,}",
                    "-" if gap is None else f"{100 * gap:.1f} %",
                    f"{sum(g <= GAP for g in late)} / {len(late)}" if late else "-",
                    f"{100 * max(late):.1f} %" if late else "-",
                ]
            )
    return rows


def rss_rows(raw: dict[str, Any]) -> list[list[str]]:
    """Per period of each run of the issue's size (a drift every 10^6 steps or more; ``docs/results/soak_rss.csv``):
    peak and current resident memory, the history, the model's record, the logger's keys and the warnings so far."""
    rows = [
        [
            "strategy",
            "envs",
            "steps",
            "peak RSS (MiB)",
            "RSS now (MiB)",
            "peak RSS vs period 1",
            "history records",
            "model record (KiB)",
            "logger keys",
            "warnings",
        ]
    ]
    for r in raw["runs"]:
        if r["period"] < 1_000_000:
            continue
        first = r["periods"][0]["peak_rss_mib"]
        for p in r["periods"]:
            rows.append(
                [
                    _label(r),
                    str(r["n_envs"]),
                    f"{p['steps']:,}",
                    f"{p['peak_rss_mib']:.1f}",
                    f"{p['rss_mib']:.1f}",
                    f"{100 * (p['peak_rss_mib'] / first - 1):+.1f} %",
                    str(p["history"]),
                    f"{p['model_record_bytes'] / 1024:.0f}",
                    str(p["logger_keys"]),
                    str(p["warnings"]),
                ]
            )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--full", action="store_true", help="the issue's size: 10^7 steps, a drift every 10^6")
    parser.add_argument("--steps", type=int, default=300_000, help="learner steps per strategy (default 3 x 10^5)")
    parser.add_argument("--period", type=int, default=30_000, help="steps between drifts (default 3 x 10^4)")
    parser.add_argument("--check", type=int, default=2_000, help="steps between greedy-gap checks (default 2,000)")
    parser.add_argument("--strategies", default="all", help="comma-separated names of strategies(), or all")
    parser.add_argument("--envs", default="1,4", help="comma-separated env counts (default 1,4: SubprocVecEnv)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("docs/results"), help="where soak.csv and soak/ go")
    parser.add_argument("--fresh", action="store_true", help="drop the runs already in soak/soak.json")
    args = parser.parse_args()
    if args.full:
        args.steps, args.period, args.check = args.steps if args.steps != 300_000 else 10_000_000, 1_000_000, 10_000
    print("V*(start) after each drift of the cycle:", ", ".join(f"{v:.2f}" for v in check_cycle()), flush=True)
    chosen = strategies() if args.strategies == "all" else {n: strategies()[n] for n in args.strategies.split(",")}
    raw_path = args.out / "soak" / "soak.json"
    raw_path.parent.mkdir(parents=True, exist_ok=True)
    runs = [] if args.fresh or not raw_path.is_file() else json.loads(raw_path.read_text())["runs"]
    for n_envs in (int(n) for n in args.envs.split(",")):
        for name, make_adapt in chosen.items():

            def save(result: dict[str, Any], key: tuple[str, int] = (name, n_envs)) -> None:
                kept = [r for r in runs if (r["strategy"], r["n_envs"]) != key]
                runs[:] = [*kept, result]
                write_results(args.out, {"runs": runs})

            print(f"{name}, {n_envs} env(s), {args.steps:,} steps, a drift every {args.period:,}", flush=True)
            result = soak(name, make_adapt, args, n_envs, save)
            print(" | ".join(table_rows({"runs": [result]})[1]), flush=True)


def write_results(out: Path, raw: dict[str, Any]) -> None:
    """The raw runs (``soak/soak.json``) and the two tables made from them (as ``scripts/tables.py`` makes them)."""
    write_json_atomic(out / "soak" / "soak.json", raw, indent=1)
    for name, rows in (("soak", table_rows(raw)), ("soak_drifts", drift_rows(raw)), ("soak_rss", rss_rows(raw))):
        text = io.StringIO(newline="")
        csv.writer(text, lineterminator="\n").writerows(rows)
        write_text_atomic(out / f"{name}.csv", text.getvalue())


if __name__ == "__main__":
    main()
