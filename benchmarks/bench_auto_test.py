"""The automatic change test, ``IncrementalAdapt()``'s default, through ``model.learn``: three questions.

    python benchmarks/bench_auto_test.py [--seeds 3] [--steps 1000000]

1. **No false-drift storm**: stationary slippery FrozenLake 8x8 (gymnasium's P), a fresh
   ``TabularQ`` (alpha 0.1, gamma 0.99, epsilon from 1 to 0.05 over the first 20 %), ``--steps``
   steps with ``IncrementalAdapt()``: how many changes it records (every one is false).
2. **A deterministic drift found at once**: Maze-v0 pre-trained (the authors' schedule), the
   paper's obstacle put on the route before the first step, unannounced, epsilon 0.1: the step of
   the first record with ``IncrementalAdapt()`` against the exact test's (found at the learner's
   first step into the obstacle), from the same start and seed.
3. **A slip change adapted to**: NS-Gym's FrozenLake 8x8, deterministic (slip 1 / 0 / 0) for
   ``--pretrain`` steps, then uniform (1/3 each), ``IncrementalAdapt()`` throughout (epsilon 0.1):
   the greedy policy's exact value at the start on the new P over V*(start), after ``--after`` steps,
   and the changes recorded (one record per change, re-plans inside it).

Writes ``docs/results/auto_test.csv`` (the table) and ``.json`` (per seed).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import gymnasium as gym
import numpy as np

import sb3_incrl.envs  # noqa: F401  (registers Maze-v0)
from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import ExactTest
from sb3_incrl.core.model import ModelArrays, empty_model
from sb3_incrl.core.qlearning import EPSILON_GREEDY, run_episodes
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.core.stochastic import greedy_policy, optimal_values, policy_values, table_from_env
from sb3_incrl.envs import DriftSchedule
from sb3_incrl.jsonio import write_json_atomic

ROOT = Path(__file__).resolve().parent.parent
PRETRAIN = np.concatenate([np.ones(300), np.linspace(1.0, 0.0, 600), np.zeros(300)])


def stationary_lake(seed: int, steps: int) -> dict:
    env = gym.make("FrozenLake-v1", map_name="8x8", is_slippery=True)
    model = TabularQ("TabularPolicy", env, learning_rate=0.1, gamma=0.99, exploration_fraction=0.2, seed=seed)
    adapt = IncrementalAdapt()
    model.learn(steps, callback=adapt)
    return {"seed": seed, "steps": steps, "false_changes": len(adapt.history),
            "statistical": adapt._monitor is not None}


def maze_drift(seed: int) -> dict:
    """The step of the first record with ``IncrementalAdapt()`` and with the exact test, from the same start."""
    env_id = "sb3_incrl/Maze-v0"
    u = gym.make(env_id).unwrapped
    next_state, reward, terminal = u.transition_table()
    q, arrays = np.zeros(next_state.shape), empty_model(*next_state.shape)
    run_episodes(q, arrays, TransitionTable(next_state, reward, terminal, u.cell_to_state(u.start)), EPSILON_GREEDY,
                 PRETRAIN, 0.01, 0.95, 10_000, make_rng(seed))
    found = {}
    for name, adapt in (("auto", IncrementalAdapt()), ("exact", IncrementalAdapt(test=ExactTest()))):
        env = DriftSchedule(gym.make(env_id), [{"at_episode": 0, "kind": "add_obstacle", "cell": [13, 10]}])
        model = TabularQ("TabularPolicy", env, learning_rate=0.01, exploration_initial_eps=0.1,
                         exploration_final_eps=0.1, seed=seed)
        model.q_table[:] = q
        model.env_model.arrays = ModelArrays(*(x.copy() for x in arrays))
        model.learn(3_000, callback=adapt)
        found[name] = adapt.history[0]["timestep"] if adapt.history else None
    return {"seed": seed, "found_at": found}


def slip_change(seed: int, pretrain: int, after: int) -> dict:
    from sb3_incrl.envs.nsgym import ns_frozen_lake  # needs the nsgym extra

    uniform = [1 / 3, 1 / 3, 1 / 3]
    env = ns_frozen_lake(slip=[1.0, 0.0, 0.0], changes={pretrain: uniform}, max_episode_steps=200)
    model = TabularQ("TabularPolicy", env, learning_rate=0.1, gamma=0.99, exploration_initial_eps=0.1,
                     exploration_final_eps=0.1, seed=seed)
    adapt = IncrementalAdapt()
    model.learn(pretrain + after, callback=adapt)
    table = table_from_env(ns_frozen_lake(slip=uniform))
    v_star = optimal_values(table, 0.99)[1][table.start]
    value = policy_values(table, greedy_policy(model.q_table), 0.99)[table.start]
    return {"seed": seed, "pretrain": pretrain, "after": after, "value_ratio": float(value / v_star),
            "changes": len(adapt.history),
            "changes_before": sum(r["timestep"] <= pretrain for r in adapt.history),
            "replans": sum(r["replans"] for r in adapt.history)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--pretrain", type=int, default=100_000)
    parser.add_argument("--after", type=int, default=200_000)
    parser.add_argument("--only", choices=["lake", "maze", "slip"], nargs="+", default=["lake", "maze", "slip"])
    args = parser.parse_args()
    out = ROOT / "docs" / "results"
    previous = out / "auto_test.json"
    raw: dict = json.loads(previous.read_text()) if previous.is_file() else {}  # --only: the others kept
    raw.pop("args", None)
    if "lake" in args.only:
        raw["stationary_lake"] = [stationary_lake(seed, args.steps) for seed in range(args.seeds)]
        print(raw["stationary_lake"], flush=True)
    if "maze" in args.only:
        raw["maze_drift"] = [maze_drift(seed) for seed in range(args.seeds)]
        print(raw["maze_drift"], flush=True)
    if "slip" in args.only:
        raw["slip_change"] = [slip_change(seed, args.pretrain, args.after) for seed in range(args.seeds)]
        print(raw["slip_change"], flush=True)
    rows = [["question", "world", "seeds", "result"]]
    if "stationary_lake" in raw:
        false = [r["false_changes"] for r in raw["stationary_lake"]]
        rows.append(["no false-drift storm", "slippery FrozenLake 8x8, stationary, "
                     f"{raw['stationary_lake'][0]['steps']:,} steps",
                     str(len(false)), f"false changes per run: {false}"])
    if "maze_drift" in raw:
        found = [(r["found_at"]["auto"], r["found_at"]["exact"]) for r in raw["maze_drift"]]
        rows.append(["deterministic drift found at once", "Maze-v0, the paper's obstacle, unannounced",
                     str(len(found)), f"step of the first record (automatic, exact test): {found}"])
    if "slip_change" in raw:
        ratios = [round(r["value_ratio"], 3) for r in raw["slip_change"]]
        changes = [r["changes"] for r in raw["slip_change"]]
        first = raw["slip_change"][0]
        rows.append(["slip change adapted to", f"NS-Gym FrozenLake 8x8, slip 1/0/0 -> uniform after "
                     f"{first['pretrain']:,} steps, {first['after']:,} after", str(len(ratios)),
                     f"greedy value / V*: {ratios}; records: {changes}"])
    print("\n".join(" | ".join(row) for row in rows))
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "auto_test.json", raw)
    with open(out / "auto_test.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)


if __name__ == "__main__":
    main()
