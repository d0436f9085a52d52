"""The experiments' problems: an environment and the drift applied to it.

A problem is a name, a gymnasium id whose unwrapped env exposes ``transition_table()`` and a
``start`` (a state, or a cell the env maps with ``cell_to_state``), and a list of drifts in
``DriftSchedule``'s form without the trigger (``{"kind": "add_obstacle", "cell": [13, 10]}``:
``kind`` names a method of the unwrapped env). The engine reads the two tables, the SB3 path
steps the two environments, so a new problem only needs registering here.

An experiment (what ``sb3-incrl reproduce NAME`` runs) is a group of problems in parts: the
maze is one part of one problem; the warehouse is one part per drift type, each holding one
problem per robot the drift affects, and its results are averaged over a part's problems.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

import sb3_incrl.envs  # noqa: F401  (registers the mazes and the warehouse)
from sb3_incrl.core.stochastic import StochasticTable
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.envs import greedy_path, sutton_barto, value_iteration
from sb3_incrl.envs.drift import apply_drift

#: the paper's discount factor, ``Protocol.gamma``'s default
GAMMA = 0.95


class Tables(NamedTuple):
    """A deterministic layout: transition table, start state and what an optimal route is worth.

    ``optimal_return`` is V*(start) by value iteration; ``optimal_steps`` is the length of the
    value-optimal route (first-index argmax of Q*), the reference line of the figures. The
    greedy route is judged by its return, not its length: a pure reward change (a congestion
    zone) leaves the shortest route as short as before but no longer optimal.
    """

    next_state: np.ndarray
    reward: np.ndarray
    terminal: np.ndarray
    start: int
    optimal_steps: int
    optimal_return: float

    @property
    def table(self) -> TransitionTable:
        """The transition table alone, the argument of the compiled drivers."""
        return TransitionTable(self.next_state, self.reward, self.terminal, self.start)


def optimal_route(
    next_state: np.ndarray, reward: np.ndarray, terminal: np.ndarray, start: int, gamma: float
) -> tuple[int, float]:
    """(steps of the value-optimal route from ``start``, V*(start)); ValueError if that route never ends."""
    q_star, v_star = value_iteration(next_state, reward, terminal, gamma)
    path = greedy_path(next_state, terminal, q_star, start, next_state.shape[0])
    last = path[-2] if len(path) > 1 else start
    if not terminal[last, int(np.argmax(q_star[last]))]:
        raise ValueError(f"the value-optimal route from state {start} never ends an episode (V* = {v_star[start]:g})")
    return len(path) - 1, float(v_star[start])


@dataclass(frozen=True)
class Problem:
    """An environment (gym id) and the drift the experiment applies to it."""

    name: str
    env_id: str
    drifts: tuple[Mapping[str, Any], ...]
    description: str = ""
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)

    def make_env(self, drifted: bool, max_episode_steps: int | None = None) -> gym.Env:
        """The environment (with its registered wrappers) in the original or drifted layout."""
        limit: dict[str, Any] = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
        env = gym.make(self.env_id, **limit, **self.env_kwargs)
        if drifted:
            for drift in self.drifts:
                apply_drift(env.unwrapped, drift)
        return env

    def tables(self, drifted: bool, gamma: float = GAMMA) -> Tables:
        """The layout's transition table, start state and optimal route (for discount ``gamma``).

        Cached per process (building the env and solving it is a noticeable share of a maze
        run); callers only read the arrays.
        """
        key = (repr(self), drifted, float(gamma))
        if key not in _TABLES:
            env: Any = self.make_env(drifted).unwrapped  # a world of ours: GridMaze, LargeGrid, Warehouse
            next_state, reward, terminal = env.transition_table()
            start = start_state(env)
            steps, value = optimal_route(next_state, reward, terminal, start, gamma)
            _TABLES[key] = Tables(next_state, reward, terminal, start, steps, value)
        return _TABLES[key]


_TABLES: dict[tuple[str, bool, float], Tables] = {}


def start_state(env: Any) -> int:
    """The start as a state index (GridMaze gives a cell, other envs may give the state)."""
    start = env.start
    return int(env.cell_to_state(start)) if isinstance(start, tuple) else int(start)


@dataclass(frozen=True)
class Experiment:
    """What ``sb3-incrl reproduce NAME`` runs: parts (e.g. drift types), each a group of problems.

    Results are averaged over a part's problems and runs; a part is one figure (one panel per
    exploration when there are several parts). ``route_pictures``: the env has
    ``render_image(routes={k: path})`` (the warehouse), so the routes before and after the
    drift are drawn too.
    """

    name: str
    parts: Mapping[str, tuple[Problem, ...]]
    description: str = ""
    route_pictures: bool = False

    @property
    def problems(self) -> tuple[Problem, ...]:
        return tuple(p for problems in self.parts.values() for p in problems)

    @property
    def single(self) -> bool:
        """One problem: results keep the maze's flat layout (``runs/<exploration>/``, one summary)."""
        return len(self.problems) == 1


PROBLEMS: dict[str, Problem] = {}
EXPERIMENTS: dict[str, Experiment] = {}


def register_problem(problem: Problem) -> None:
    """Make a problem available to the engine and, as an experiment of its own, to ``sb3-incrl reproduce``."""
    PROBLEMS[problem.name] = problem
    register_experiment(Experiment(problem.name, {problem.name: (problem,)}, problem.description))


def register_experiment(experiment: Experiment) -> None:
    """Make a group of problems available to ``sb3-incrl reproduce``."""
    for problem in experiment.problems:
        PROBLEMS[problem.name] = problem
    EXPERIMENTS[experiment.name] = experiment


register_problem(
    Problem(
        name="maze",
        env_id="sb3_incrl/Maze-v0",
        drifts=({"kind": "add_obstacle", "cell": [13, 10]},),
        description="22x22 maze of the paper; cell (13, 10) (the paper's 1-based (14, 11)) becomes an obstacle",
    )
)
register_problem(
    Problem(
        name="simple-maze",
        env_id="sb3_incrl/SimpleMaze-v0",
        drifts=({"kind": "add_obstacle", "cell": [7, 4]}, {"kind": "add_obstacle", "cell": [8, 4]}),
        description="12x12 maze of the journal version; cells (7, 4) and (8, 4) become obstacles",
    )
)
register_problem(
    Problem(
        name="maze-hole",
        env_id="sb3_incrl/Maze-v0",
        drifts=({"kind": "add_hole", "cell": [13, 10]},),
        description="22x22 maze of the paper; cell (13, 10) becomes a hole: entering it ends the episode with reward 0, "
        "the reward of a free cell, so only the transition changes (issue 11)",
    )
)
#: Sutton & Barto's mazes with the paper's reward scale (what the protocol's temperatures are
#: set for, and a bump that costs something), and with the book's rewards (+1 goal, 0 else: the
#: drift changes only where a move leads)
_PAPER_REWARDS = {"goal_reward": 100.0, "wall_reward": -100.0, "step_reward": 0.0}
for _maze, _what in (
    ("blocking", "the right gap closes, a longer route opens on the left"),
    ("shortcut", "a shortcut opens on the right; the old route stays open"),
):
    for _suffix, _rewards, _which in (
        ("", _PAPER_REWARDS, "the paper's rewards +-100"),
        ("-book", sutton_barto.BOOK_REWARDS, "the book's rewards +1 goal, 0 else"),
    ):
        register_problem(
            Problem(
                name=f"{_maze}-maze{_suffix}",
                env_id=f"sb3_incrl/{_maze.capitalize()}Maze-v0",
                drifts=tuple(sutton_barto.DRIFTS[_maze]),
                description=f"Sutton & Barto's {_maze} maze (6x9, {_which}): {_what}",
                env_kwargs=_rewards,
            )
        )

#: the warehouse experiment's drift of each type (docs/warehouse.md): (drift, robots whose optimal return it changes)
WAREHOUSE_DRIFTS: dict[str, tuple[dict[str, Any], tuple[int, ...]]] = {
    "pod": ({"kind": "leave_pod", "cell": [7, 6]}, (0, 1, 2)),
    "aisle": ({"kind": "close_aisle", "cells": [[8, 11], [9, 11], [10, 11], [11, 11]]}, (0, 1, 3)),
    "station": ({"kind": "move_station", "station": "C", "cell": [12, 16]}, (0, 1)),
    "congestion": ({"kind": "add_congestion", "cells": [[r, c] for r in (10, 11) for c in (10, 11, 12)]}, (0, 1, 3)),
}
register_experiment(
    Experiment(
        name="warehouse",
        parts={
            part: tuple(
                Problem(
                    name=f"warehouse-{part}-r{robot}",
                    env_id="sb3_incrl/Warehouse-v0",
                    drifts=(drift,),
                    env_kwargs={"robot": robot},
                    description=f"Warehouse-v0, robot {robot}: {drift['kind']}",
                )
                for robot in robots
            )
            for part, (drift, robots) in WAREHOUSE_DRIFTS.items()
        },
        description="Kiva-like warehouse (docs/warehouse.md): one drift of each type, over the robots it affects",
        route_pictures=True,
    )
)

#: stochastic problems for the batch engine's stochastic loop (``sb3_incrl.core.stochastic``):
#: name -> (NS-Gym world, slip before, slip after); ``sb3_incrl.envs.nsgym.slip_change_tables(*entry)`` gives
#: the (S, A, K) tables before and after NS-Gym makes the change (needs the ``nsgym`` extra)
SLIP_CHANGES: dict[str, tuple[str, tuple[float, ...], tuple[float, ...]]] = {
    "ns-frozenlake-8x8-slip": ("frozen_lake", (0.8, 0.1, 0.1), (1 / 3, 1 / 3, 1 / 3)),
    "ns-cliffwalking-slip": ("cliff_walking", (1.0, 0.0, 0.0, 0.0), (0.7, 0.1, 0.1, 0.1)),
}
#: each world's episode cap: gymnasium's FrozenLake8x8-v1 (200); CliffWalking has none in gymnasium,
#: ``ns_cliff_walking``'s default (1000)
EPISODE_CAPS = {"frozen_lake": 200, "cliff_walking": 1000}


@dataclass(frozen=True)
class StochasticProblem:
    """A stochastic world whose slip distribution NS-Gym changes: ``slip_before`` -> ``slip_after``.

    Its tables are ``(S, A, K)`` :class:`~sb3_incrl.core.stochastic.StochasticTable` s; the
    benchmark runs it with the stochastic methods (``sb3_incrl.experiments.stochastic_methods``).
    """

    name: str
    world: str  # a key of ``sb3_incrl.envs.nsgym.WORLDS``
    slip_before: tuple[float, ...]
    slip_after: tuple[float, ...]
    max_episode_steps: int
    description: str = ""

    def tables(self, drifted: bool) -> StochasticTable:
        """The world before or after the slip change, made by NS-Gym (cached per process)."""
        key = repr(self)
        if key not in _STOCHASTIC_TABLES:
            from sb3_incrl.envs.nsgym import slip_change_tables  # the optional nsgym extra

            _STOCHASTIC_TABLES[key] = slip_change_tables(self.world, self.slip_before, self.slip_after)
        return _STOCHASTIC_TABLES[key][int(drifted)]


_STOCHASTIC_TABLES: dict[str, tuple[StochasticTable, StochasticTable]] = {}
STOCHASTIC_PROBLEMS: dict[str, StochasticProblem] = {}


def register_stochastic_problem(problem: StochasticProblem) -> None:
    """Make a stochastic problem available to ``sb3-incrl benchmark`` (not to ``reproduce``: the paper's protocol is
    deterministic)."""
    if problem.name in PROBLEMS:
        raise ValueError(f"problem {problem.name!r} is already a deterministic problem")
    STOCHASTIC_PROBLEMS[problem.name] = problem


for _name, (_world, _old, _new) in SLIP_CHANGES.items():
    register_stochastic_problem(
        StochasticProblem(
            name=_name,
            world=_world,
            slip_before=_old,
            slip_after=_new,
            max_episode_steps=EPISODE_CAPS[_world],
            description=f"NS-Gym's {_world.replace('_', ' ')}: the slip distribution "
            f"{'/'.join(f'{p:.2g}' for p in _old)} becomes {'/'.join(f'{p:.2g}' for p in _new)}",
        )
    )
