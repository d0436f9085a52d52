"""What ``IncrementalAdapt`` adds to ``TabularQ.learn``'s per-step cost, measured in one run.

    python benchmarks/bench_callback.py [--steps 20000] [--repeats 15]

Worlds: the paper's Maze-v0, a 100 x 100 ``LargeGrid`` warehouse and the first held-out instance of two
generated families (``sb3-incrl benchmark --suite generated``: a corridor maze, rooms), all deterministic and
stationary, the learner started well-learned (Q and model of the true table) and acting
epsilon-greedy (0.1), so every step is judged and none departs: this is the callback's cost on
every step of a run, not the cost of an adaptation. And the stationary slippery FrozenLake 8x8,
learned for 100,000 steps first, where the default's automatic test is the statistical change test
(and its continual sweep plans the varying records); the paper's exact test is not run there, the default
without its continual sweep (``update=Sweep()``) is, to part the change test's cost from the sweep's. Per world,
``--repeats`` rounds of (each variant on its own copy of the well-learned model, as in one long run): plain
``learn``, ``learn`` with ``IncrementalAdapt()`` (the default strategy), with ``IncrementalAdapt.paper()``, and for
scale the peers that plan at every step (``DynaQ``, ``DynaQPlus``, ``PrioritizedSweepingQ`` with the benchmarks'
50 planning steps, started from the same Q and model), timed in CPU time. A variant's overhead is the median over
the rounds of its time over plain ``learn``'s in the same round, minus 1: the rounds are interleaved, so a slower
spell of the shared machine slows both sides of a ratio, where the fastest rounds of two variants may come from
different spells. Beside it, the work, free of the machine's noise: the Q-values written from the model per step
over every round (the peers' planning; the default's continual plans, which now and then propagate a wall's raised
bonus far, so a round that meets one is slower). Writes
``docs/results/callback_overhead.csv`` (the table) and ``.json`` (every round's time).
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

import sb3_incrl.envs  # noqa: F401  (registers the worlds)
from sb3_incrl import DynaQ, DynaQPlus, IncrementalAdapt, PrioritizedSweepingQ, TabularQ
from sb3_incrl.adapt import Sweep
from sb3_incrl.envs.generated import instances
from sb3_incrl.envs.large import LargeGrid, model_of_table, solve_table
from sb3_incrl.experiments.generated import SETS, Settings
from sb3_incrl.jsonio import write_json_atomic

ROOT = Path(__file__).resolve().parent.parent
GAMMA = 0.95
class DoNothing(BaseCallback):
    """SB3's share: a callback that does nothing (its locals update and on_step are paid by any callback)."""

    history: list = []

    def _on_step(self) -> bool:
        return True


VARIANTS = {
    "TabularQ.learn": lambda: [],
    "+ a callback doing nothing": lambda: [DoNothing()],
    "+ IncrementalAdapt()": lambda: [IncrementalAdapt()],
    "+ IncrementalAdapt.paper()": lambda: [IncrementalAdapt.paper()],
    "+ IncrementalAdapt(update=Sweep())": lambda: [IncrementalAdapt(update=Sweep())],
}


#: the peers that plan at every real step, as the benchmarks run them (``BASELINES.planning_steps``: 50)
PEERS = {
    "DynaQ.learn (50 planning steps)": DynaQ,
    "DynaQPlus.learn (50 planning steps)": DynaQPlus,
    "PrioritizedSweepingQ.learn (50 planning steps)": PrioritizedSweepingQ,
}


#: a stochastic world: its record varies, so IncrementalAdapt()'s automatic test is the change test there
SLIPPERY = "FrozenLake 8x8, slippery"
#: the default without its continual sweep (``Sweep(continual=True)``): in the slippery lake, the change test's share
NO_SWEEP = "+ IncrementalAdapt(update=Sweep())"
#: generated worlds (family, a drift placed on it): the world before the drift, the held-out set's first instance
GENERATED = {"generated corridor maze": ("corridor-maze", "block-long"), "generated rooms": ("rooms", "block-short")}
#: what runs on each world: the paper's exact test would take the slippery lake's outcomes for drifts; a continual
#: sweep plans nothing in a deterministic world that does not change
WORLD_VARIANTS = {
    **{name: [v for v in VARIANTS if v != NO_SWEEP] for name in ("Maze-v0", "LargeGrid 100 x 100", *GENERATED)},
    SLIPPERY: [v for v in VARIANTS if v != "+ IncrementalAdapt.paper()"],
}


def world(name: str) -> gym.Env:
    if name == "Maze-v0":
        return gym.make("sb3_incrl/Maze-v0")
    if name == SLIPPERY:
        return gym.make("FrozenLake-v1", map_name="8x8", is_slippery=True)
    if name in GENERATED:
        instance = instances(*GENERATED[name], SETS["held-out"][0], 1)[0]
        return instance.make_env(False, Settings().episode_steps)
    return gym.wrappers.TimeLimit(LargeGrid(size=100, seed=0), 10_000)


def well_learned(name: str) -> TabularQ:
    """A TabularQ on the world with Q* and a model of every pair (the slippery lake: after 100,000 steps of
    learning with IncrementalAdapt()), acting epsilon-greedy (0.1)."""
    env = world(name)
    model = TabularQ("TabularPolicy", env, gamma=GAMMA, exploration_initial_eps=0.1, exploration_final_eps=0.1,
                     seed=0)
    if name == SLIPPERY:
        model.learn(100_000, callback=IncrementalAdapt())
        return model
    table = env.unwrapped.table() if name == "LargeGrid 100 x 100" else None
    if table is None:  # a GridMaze
        from sb3_incrl.core.table import TransitionTable

        u = env.unwrapped
        table = TransitionTable(*u.transition_table(), u.cell_to_state(u.start))
    q, _ = solve_table(table, GAMMA)
    model.q_table[:] = q
    model.env_model.arrays = model_of_table(table)
    return model


def copy_of(name: str, model: TabularQ, cls: type[TabularQ] = TabularQ) -> TabularQ:
    """A ``cls`` learner on its own copy of world ``name``, with the Q of ``model`` and a copy of its model."""
    peer = cls("TabularPolicy", world(name), gamma=GAMMA, exploration_initial_eps=0.1, exploration_final_eps=0.1, seed=0)
    peer.q_table[:] = model.q_table
    peer.env_model.arrays = type(model.env_model.arrays)(*(x.copy() for x in model.env_model.arrays))
    return peer


def backups_so_far(model: TabularQ, callbacks: list) -> int:
    """Q-values written from the model: a planner's own count, or the callbacks' plans between changes."""
    return int(getattr(model, "planning_backups", 0)) + sum(int(getattr(c, "planning_backups", 0)) for c in callbacks)


def seconds_per_step(model: TabularQ, make_callbacks, steps: int) -> tuple[float, int]:
    """(CPU seconds per step, Q-values written from the model) of ``steps`` steps of ``learn``."""
    callbacks = make_callbacks()
    before = backups_so_far(model, callbacks)
    started = time.process_time()  # CPU time: on a shared machine, waiting for a core is not a cost
    model.learn(steps, callback=callbacks, reset_num_timesteps=False)
    elapsed = time.process_time() - started
    assert all(not c.history for c in callbacks), "a stationary world raised a drift"
    return elapsed / steps, backups_so_far(model, callbacks) - before


def measure(name: str, steps: int, repeats: int) -> tuple[dict[str, list[float]], dict[str, float]]:
    """Each round's seconds per step of each variant and peer, and their backups per step over every round. Each
    learns on its own copy of the well-learned model, so that what a callback carries from one round to the next
    (the default's optimism: the waits of its pairs) is its own, as in one long run, and not reset by another
    variant's callback in between."""
    model = well_learned(name)
    variants = {variant: VARIANTS[variant] for variant in WORLD_VARIANTS[name]}
    learners = {variant: copy_of(name, model) for variant in variants}
    peers = {label: copy_of(name, model, cls) for label, cls in PEERS.items()}
    for variant, make in variants.items():  # warm-up: compile and load every kernel once
        seconds_per_step(learners[variant], make, 2_000)
    for peer in peers.values():
        seconds_per_step(peer, list, 2_000)
    runs = {**{variant: (learners[variant], make) for variant, make in variants.items()},
            **{label: (peer, list) for label, peer in peers.items()}}  # fmt: skip
    rounds: dict[str, list[float]] = {label: [] for label in runs}
    backups = dict.fromkeys(runs, 0)
    for _ in range(repeats):
        for label, (learner, make) in runs.items():
            seconds, written = seconds_per_step(learner, make, steps)
            rounds[label].append(seconds)
            backups[label] += written
    return rounds, {label: n / (repeats * steps) for label, n in backups.items()}


def median_overhead(times: list[float], plain: list[float]) -> float:
    """The median over rounds of a round's time over plain ``learn``'s in the same round, minus 1: the two ran
    seconds apart, so a slower spell of the shared machine slows both."""
    return float(np.median(np.asarray(times) / np.asarray(plain))) - 1.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    raw, rows = {}, [["world", "learn", "us per step (median round)", "overhead (median)", "backups per step"]]
    for name in WORLD_VARIANTS:
        rounds, backups = measure(name, args.steps, args.repeats)
        raw[name] = {"seconds": rounds, "backups_per_step": backups}
        plain = rounds["TabularQ.learn"]
        for variant, times in rounds.items():
            overhead = "" if variant == "TabularQ.learn" else f"{100 * median_overhead(times, plain):+.1f} %"
            rows.append([name, variant, f"{1e6 * float(np.median(times)):.2f}", overhead, f"{backups[variant]:.2f}"])
    for row in rows:
        print(" | ".join(row))
    out = ROOT / "docs" / "results"
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "callback_overhead.json", {"steps": args.steps, "repeats": args.repeats, "worlds": raw})
    with open(out / "callback_overhead.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)


if __name__ == "__main__":
    main()
