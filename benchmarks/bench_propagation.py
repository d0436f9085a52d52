"""The update after a change: the paper's m-degree neighbourhood (m = 12, m = |S|) against propagate_changes.

    python benchmarks/bench_propagation.py                 # all four worlds (~1-2 min on 2 cores)
    python benchmarks/bench_propagation.py --quick         # without the 10^6-state world

Every world starts well-learned with a complete model: Q* of the old table by value iteration
(``solve_table``) and a record of every pair the agent can act in (``model_of_table``); the change
is written into the model (the newest model), and the changed pairs are the pairs whose record
differs. Then each update runs on a copy of the old Q, with the predecessor index of the old
model built beforehand (kept across drifts, as the callers keep it):

- ``m = 12`` / ``m = |S|``: ``neighbourhood`` of the changed pairs, then ``sweep_in_place`` over it
  until Delta_max < theta (at most ``MAX_SWEEPS`` sweeps);
- ``propagate``: ``propagate_changes`` from the changed pairs, no radius.

Columns: expected backups computed (written or checked), CPU seconds of the update (the fastest of
``REPEATS``, after a warm-up on the first world that compiles every kernel; one run when it takes over
``LONG_RUN``; CPU time, since the machine is shared), the pairs whose value moved in truth (|Q*_new - Q_old| > theta / (1 - gamma)), stale
pairs left (|Q - Q*_new| > theta / (1 - gamma) over the recorded pairs), and whether the first-index
greedy route from the start is optimal (its return is V*(start) of the new table; for LoCA, from every
state of the evaluation columns 10-14, the reference's criterion).

Worlds: the closed corridor with a long detour (30 -> 56 steps, ``envs/detour.py``); LoCA's far reward change
(``sb3_incrl/LoCA-v0``'s tables: the right terminal pays 1 instead of 4, so almost every state's best
action turns to the left terminal); Maze-v0 with the paper's
obstacle; ``LargeGrid-v0`` 1000 x 1000 (a maze with loops, 10^6 states) with an obstacle on its route's
bottleneck (``detour_cell``). Writes ``docs/results/propagation.json`` (raw) and ``propagation.csv`` (the table).
"""

from __future__ import annotations

import argparse
import csv
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import gymnasium as gym
import numpy as np

from sb3_incrl.core.model import ModelArrays
from sb3_incrl.core.neighbourhood import GraphIndex, graph_index, neighbourhood
from sb3_incrl.core.propagation import propagate_changes
from sb3_incrl.core.sweeping import SweepResult, sweep_in_place
from sb3_incrl.core.table import TransitionTable, transition_table
from sb3_incrl.envs.detour import corridor_with_detour
from sb3_incrl.envs.large import LargeGrid, detour_cell, model_of_table, solve_table
from sb3_incrl.envs.loca import EVAL_COLUMNS, TASK_REWARDS, loca_table
from sb3_incrl.experiments.engine import greedy_route_is_optimal
from sb3_incrl.jsonio import write_json_atomic

ROOT = Path(__file__).resolve().parent.parent
MAX_SWEEPS, MAX_BACKUPS, REPEATS = 10_000, 10**9, 3
LONG_RUN = 2.0  # seconds: an update that takes longer is timed once


class World(NamedTuple):
    """A change: the tables before and after, the discount, the threshold theta and the states the greedy
    route is judged from (default: the table's start)."""

    name: str
    before: TransitionTable
    after: TransitionTable
    gamma: float
    theta: float
    starts: tuple[int, ...] = ()


def loca_world() -> World:
    """LoCA (4 x 25): the right terminal pays 1 instead of 4; judged from every state of the evaluation columns."""
    width, height = 25, 4
    starts = tuple(row * width + col for col in EVAL_COLUMNS for row in range(height))
    a, b = (loca_table(width, height, TASK_REWARDS[task]) for task in "AB")
    before = transition_table(a.next_state, a.reward, a.terminal, starts[0])
    after = transition_table(b.next_state, b.reward, b.terminal, starts[0])
    return World("LoCA 4x25, right terminal 4 -> 1", before, after, 0.97, 1e-6, starts)


def maze_world() -> World:
    env = gym.make("sb3_incrl/Maze-v0").unwrapped
    start = env.cell_to_state(env.start)
    before = transition_table(*env.transition_table(), start)
    env.add_obstacle((13, 10))
    return World("Maze-v0, the paper's obstacle", before, transition_table(*env.transition_table(), start), 0.95, 1e-6)


def large_world() -> World:
    env = LargeGrid(size=1000, seed=0, kind="maze")
    before = env.table()
    env.add_obstacle(detour_cell(env))
    return World("LargeGrid 1000x1000 maze, obstacle on the route", before, env.table(), 0.99, 1e-12)


WORLDS: dict[str, Callable[[], World]] = {
    "corridor": lambda: World(
        "closed corridor, detour 30 -> 56", corridor_with_detour(), corridor_with_detour(closed=True), 0.95, 1e-6
    ),
    "loca": loca_world,
    "maze": maze_world,
    "large": large_world,
}


def changed_pairs(old: ModelArrays, new: ModelArrays) -> np.ndarray:
    """Flat pairs the new model records whose record differs from the old one's."""
    differs = (old.count != new.count) | (old.reward_sum != new.reward_sum)
    differs |= (old.successor != new.successor).any(axis=2)
    differs |= (old.successor_terminal != new.successor_terminal).any(axis=2)
    return np.flatnonzero(differs & (new.count > 0))


def neighbourhood_update(m: int) -> Callable[..., SweepResult]:
    def update(q, model, changed, gamma, theta, index: GraphIndex) -> SweepResult:
        found = neighbourhood(model, changed, m, index, changed)
        return sweep_in_place(q, model, found.pairs, gamma, theta, MAX_SWEEPS)

    return update


def propagate_update(q, model, changed, gamma, theta, index: GraphIndex) -> SweepResult:
    return propagate_changes(q, model, changed, gamma, theta, MAX_BACKUPS, index)


def measure(world: World, verbose: bool = True) -> list[dict]:
    """Every update on one world: backups, seconds, stale pairs left, whether the greedy route is optimal."""
    old_model, model = model_of_table(world.before), model_of_table(world.after)
    changed = changed_pairs(old_model, model)
    q_old = solve_table(world.before, world.gamma)[0]
    q_star, v_star = solve_table(world.after, world.gamma)
    index = graph_index(old_model)
    bound = world.theta / (1 - world.gamma)
    recorded = model.count > 0
    moved = int(np.count_nonzero((np.abs(q_star - q_old) > bound) & recorded))
    t = world.after
    rows = []
    updates = {"m = 12": neighbourhood_update(12), "m = |S|": neighbourhood_update(t.next_state.shape[0])}
    updates["propagate"] = propagate_update
    for method, update in updates.items():
        best, repeats = np.inf, 0
        while repeats < REPEATS and (repeats == 0 or best < LONG_RUN):
            q = q_old.copy()
            started = time.process_time()
            result = update(q, model, changed, world.gamma, world.theta, index)
            best, repeats = min(best, time.process_time() - started), repeats + 1
        stale = int(np.count_nonzero((np.abs(q - q_star) > bound) & recorded))
        optimal = all(
            greedy_route_is_optimal(q, t.next_state, t.reward, t.terminal, s, world.gamma, v_star[s])
            for s in world.starts or (t.start,)
        )
        rows.append(
            {
                "world": world.name,
                "states": int(t.next_state.shape[0]),
                "changed_pairs": int(changed.size),
                "moved_pairs": moved,
                "method": method,
                "backups": int(result.backups_computed),
                "pairs_written": int(result.backups),
                "converged": bool(result.converged),
                "seconds": float(best),
                "stale_pairs": stale,
                "greedy_optimal": optimal,
            }
        )
        if verbose:
            print(
                f"{world.name[:44]:44s} {method:9s} backups {result.backups_computed:>12,} {best:9.4f} s "
                f"moved {moved:>7,} stale {stale:>7,} optimal {'yes' if optimal else 'no'}",
                flush=True,
            )
    return rows


HEADER = [
    "World",
    "States",
    "Update",
    "Backups",
    "Seconds",
    "Pairs whose value moves",
    "Stale pairs left",
    "Greedy optimal",
]


def table_rows(rows: list[dict]) -> list[list[str]]:
    return [
        [
            r["world"],
            f"{r['states']:,}",
            r["method"],
            f"{r['backups']:,}",
            f"{r['seconds']:.4f}",
            f"{r['moved_pairs']:,}",
            f"{r['stale_pairs']:,}",
            "yes" if r["greedy_optimal"] else "no",
        ]
        for r in rows
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="leave out the 10^6-state world")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results", help="folder of the results files")
    args = parser.parse_args()
    rows = []
    measure(WORLDS["corridor"](), verbose=False)  # compile every kernel before timing
    for key, build in WORLDS.items():
        if not (args.quick and key == "large"):
            rows += measure(build())
    args.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out / "propagation.json", rows, indent=2)
    with open(args.out / "propagation.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(HEADER)
        writer.writerows(table_rows(rows))
    print(f"wrote {args.out / 'propagation.csv'}")


if __name__ == "__main__":
    main()
