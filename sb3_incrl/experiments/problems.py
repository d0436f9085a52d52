"""The experiments' problems: an environment and the drift applied to it.

A problem is a name, a gymnasium id whose unwrapped env exposes ``transition_table()`` and a
``start`` (a state, or a cell the env maps with ``cell_to_state``), and a list of drifts in
``DriftSchedule``'s form without the trigger (``{"kind": "add_obstacle", "cell": [13, 10]}``:
``kind`` names a method of the unwrapped env). The engine reads the two tables, the SB3 path
steps the two environments, so a new problem (e.g. a warehouse) only needs registering here.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

import sb3_incrl.envs  # noqa: F401  (registers the mazes)
from sb3_incrl.envs import shortest_path_lengths


class Tables(NamedTuple):
    """A deterministic layout: transition table, start state and the optimal episode length."""

    next_state: np.ndarray
    reward: np.ndarray
    terminal: np.ndarray
    start: int
    optimal_steps: int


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
        limit = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
        env = gym.make(self.env_id, **limit, **self.env_kwargs)
        if drifted:
            for drift in self.drifts:
                kwargs = {k: v for k, v in drift.items() if k != "kind"}
                getattr(env.unwrapped, drift["kind"])(**kwargs)
        return env

    def tables(self, drifted: bool) -> Tables:
        """The layout's transition table, start state and optimal episode length.

        Cached per process (building the env costs ~20 ms, a maze run ~150 ms); callers
        only read the arrays.
        """
        key = (repr(self), drifted)
        if key not in _TABLES:
            env = self.make_env(drifted).unwrapped
            next_state, reward, terminal = env.transition_table()
            start = start_state(env)
            _TABLES[key] = Tables(next_state, reward, terminal, start, shortest_path_lengths(next_state, terminal, start))
        return _TABLES[key]


_TABLES: dict[tuple[str, bool], Tables] = {}


def start_state(env: gym.Env) -> int:
    """The start as a state index (GridMaze gives a cell, other envs may give the state)."""
    start = env.start
    return int(env.cell_to_state(start)) if isinstance(start, tuple) else int(start)


PROBLEMS: dict[str, Problem] = {}


def register_problem(problem: Problem) -> None:
    """Make a problem available to the engine and to ``sb3-incrl reproduce``."""
    PROBLEMS[problem.name] = problem


register_problem(Problem(
    name="maze",
    env_id="sb3_incrl/Maze-v0",
    drifts=({"kind": "add_obstacle", "cell": [13, 10]},),
    description="22x22 maze of the paper; cell (13, 10) (the paper's 1-based (14, 11)) becomes an obstacle",
))
register_problem(Problem(
    name="simple-maze",
    env_id="sb3_incrl/SimpleMaze-v0",
    drifts=({"kind": "add_obstacle", "cell": [7, 4]}, {"kind": "add_obstacle", "cell": [8, 4]}),
    description="12x12 maze of the journal version; cells (7, 4) and (8, 4) become obstacles",
))
