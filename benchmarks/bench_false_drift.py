"""False drifts of the statistical change test in stationary worlds, and the drift it must find.

Runs Q-learning (epsilon 0.1, alpha 0.1) in the batch engine (``learn_steps``: the per-step
functions of ``TabularQ.learn`` plus ``change_test``) and counts the change test's alarms:

* slippery FrozenLake 8x8 (gymnasium's P), stationary, ``--steps`` steps per seed;
* NS-Gym's CliffWalking 4x12 with a stationary slip 0.7/0.1/0.1/0.1 (the start is reached both by
  a wall bump paying -1 and by the cliff paying -100: one successor, two rewards), stationary;
* Maze-v0 with Gaussian reward noise (sd 10 on the +-100 scale), stationary;
* Maze-v0 with the same noise and the paper's drift (obstacle at (13, 10)): a learner that
  knows the old optimum (Q = Q* of the old maze, so that it walks the path the obstacle cuts)
  learns ``--steps`` stationary steps, then the drift: whether it is found (an alarm on a pair
  whose outcome the obstacle changed) and how many steps after the drift.

Prints one table row per world and false-alarm rate; run ``python benchmarks/bench_false_drift.py [--publish]``
(``--publish``: every world's counts to ``docs/results/false_drift/false_drift.json`` and the table,
:func:`table_rows`, to ``docs/results/false_drift.csv``, which ``scripts/tables.py`` also writes from the JSON).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import sb3_incrl.envs  # noqa: F401  (registers Maze-v0)
from sb3_incrl.core.change_test import DEFAULT_FALSE_ALARM_RATE, empty_stats, threshold
from sb3_incrl.core.model import empty_model
from sb3_incrl.core.qlearning import EPSILON_GREEDY
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.stochastic import (
    StochasticTable,
    from_deterministic,
    learn_steps,
    new_cursor,
    optimal_values,
    table_from_env,
)
from sb3_incrl.experiments.results import publish_results

ROOT = Path(__file__).resolve().parent.parent
RAW = ROOT / "docs" / "results" / "false_drift" / "false_drift.json"
DRIFT_WORLD = "Maze-v0 sd 10, from Q*, + paper's drift"
DRIFT_STEPS = 200_000
HEADER = ["world", "false_alarm_rate", "seeds", "steps per seed", "false drifts per seed", "drift found",
          "steps to find (mean)", "s"]

ALPHA, EPSILON = 0.1, 0.1


def frozen_lake() -> tuple[StochasticTable, float, int]:
    return table_from_env(gym.make("FrozenLake-v1", map_name="8x8", is_slippery=True)), 0.99, 200


def cliff_walking() -> tuple[StochasticTable, float, int]:
    from sb3_incrl.envs.nsgym import slip_change_tables  # needs the nsgym extra

    slip = (0.7, 0.1, 0.1, 0.1)
    return slip_change_tables("cliff_walking", slip, slip)[1], 0.99, 1000


def maze(drifted: bool) -> tuple[StochasticTable, float, int]:
    env = gym.make("sb3_incrl/Maze-v0").unwrapped
    if drifted:
        env.add_obstacle([13, 10])
    next_state, reward, terminal = env.transition_table()
    return from_deterministic(next_state, reward, terminal, env.cell_to_state(env.start), reward_sd=10.0), 0.95, 10_000


def alarms(table, gamma, episode_steps, h, steps, seed, q=None, model=None, stats=None):
    """Alarms (state, action, step) of ``steps`` steps of learning; q / model / stats are updated in place."""
    found = []
    cursor = new_cursor(table)
    rng = make_rng(seed)
    while cursor[3] < steps:
        verdict, s, a = learn_steps(q, model, stats, table, EPSILON_GREEDY, EPSILON, ALPHA, gamma, episode_steps, h,
                                    steps - cursor[3], cursor, rng)
        if verdict:
            found.append((s, a, int(cursor[3])))
    return found


def fresh(table):
    S, A, K = table.next_state.shape
    return np.zeros((S, A)), empty_model(S, A, K + 2), empty_stats(S, A, K + 2)


def table_rows(raw: dict[str, Any]) -> list[list[str]]:
    """The published table (``docs/results/false_drift.csv``) from the raw counts, header first."""
    rows = [HEADER]
    for r in raw["rows"]:
        row = [r["world"], f"{r['rate']:g}", str(len(r["counts"])), f"{r['steps']:,}", str(r["counts"]), "", "",
               f"{r['seconds']:.0f}"]
        if "found" in r:  # the drift: found in how many seeds, and how many steps after it (mean over those)
            row[3] += f" then {r['drift_steps']:,}"
            row[4] += " before the drift"
            row[5] = f"{sum(r['found'])}/{len(r['found'])}"
            row[6] = f"{np.mean(r['delays']):,.0f}" if r["delays"] else "-"
        rows.append(row)
    return rows


def measure(rates: list[float], seeds: int, steps: int) -> list[dict[str, Any]]:
    """Every world's false drifts per seed at each rate (and the drift row's finds), printed as table rows."""
    out: list[dict[str, Any]] = []

    def show(record: dict[str, Any]) -> None:
        out.append(record)
        print("| " + " | ".join(table_rows({"rows": [record]})[1]) + " |", flush=True)

    print("| " + " | ".join(HEADER) + " |")
    print("|---|---:|---:|---:|---|---|---:|---:|")
    for rate in rates:
        h = threshold(rate)
        worlds = (("slippery FrozenLake 8x8", frozen_lake), ("slippery CliffWalking 4x12", cliff_walking),
                  ("Maze-v0, reward sd 10", lambda: maze(False)))
        for name, build in worlds:
            table, gamma, cap = build()
            started = time.perf_counter()
            counts = [len(alarms(table, gamma, cap, h, steps, seed, *fresh(table))) for seed in range(seeds)]
            show({"world": name, "rate": rate, "steps": steps, "counts": counts,
                  "seconds": time.perf_counter() - started})
        before, gamma, cap = maze(False)
        after, _, _ = maze(True)
        changed = (after.next_state != before.next_state) | (after.reward != before.reward)
        found, delays, false_before = [], [], []
        started = time.perf_counter()
        for seed in range(seeds):
            q, model, stats = fresh(before)
            q[:] = optimal_values(before, gamma)[0]
            false_before.append(len(alarms(before, gamma, cap, h, steps, seed, q, model, stats)))
            hits = alarms(after, gamma, cap, h, DRIFT_STEPS, seed + 1000, q, model, stats)
            true_hits = [step for s, a, step in hits if changed[s, a].any()]
            found.append(bool(true_hits))
            if true_hits:
                delays.append(true_hits[0])
        show({"world": DRIFT_WORLD, "rate": rate, "steps": steps, "counts": false_before, "drift_steps": DRIFT_STEPS,
              "found": found, "delays": delays, "seconds": time.perf_counter() - started})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--rates", type=float, nargs="+", default=[1e-6, DEFAULT_FALSE_ALARM_RATE])
    parser.add_argument("--publish", action="store_true", help="write the raw counts and the docs' table")
    args = parser.parse_args()
    raw = {"epsilon": EPSILON, "alpha": ALPHA, "rows": measure(args.rates, args.seeds, args.steps)}
    if args.publish:
        written = publish_results(RAW, raw, {"false_drift": table_rows(raw)})
        print("wrote " + ", ".join(str(path.relative_to(ROOT)) for path in written))


if __name__ == "__main__":
    main()
