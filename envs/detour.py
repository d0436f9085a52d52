"""A small world where a change moves values far from where it happened: a closed corridor with a long detour.

:func:`corridor_with_detour`: a corridor of ``length`` steps from the start to the goal and a
detour around a block of wall ``depth`` cells deep; closing the corridor's middle cell (:func:`closing`)
makes the only route the detour (30 -> 56 steps by default). Every state up the corridor must learn to
turn back, farther from the closed cell than a fixed neighbourhood of 12 reaches.

The table is a :class:`~sb3_incrl.core.table.TransitionTable` of a :class:`~sb3_incrl.envs.grid_maze.GridMaze` layout.
"""

from __future__ import annotations

import numpy as np
from sb3_incrl.core.stochastic import StochasticTable
from sb3_incrl.core.table import TransitionTable, transition_table
from sb3_incrl.envs.grid_maze import Cell, GridMaze


def corridor_layout(length: int = 30, depth: int = 13) -> str:
    """A ``GridMaze`` layout: the corridor (row 1, ``length`` steps from S to G) and the detour (down ``depth``
    rows, along, up again: ``length + 2 * depth`` steps) around a solid block of wall."""
    if length < 3 or depth < 2:
        raise ValueError(f"length={length!r} must be >= 3 and depth={depth!r} >= 2")
    rows, cols = depth + 3, length + 3
    grid = np.full((rows, cols), "#")
    grid[1, 1 : length + 2] = "."
    grid[depth + 1, 1 : length + 2] = "."
    grid[1 : depth + 2, 1] = "."
    grid[1 : depth + 2, length + 1] = "."
    grid[1, 1], grid[1, length + 1] = "S", "G"
    return "\n".join("".join(row) for row in grid) + "\n"


def closing(length: int = 30) -> Cell:
    """The corridor cell whose closing (an obstacle) leaves only the detour: the middle one."""
    return 1, 1 + length // 2


def corridor_with_detour(
    length: int = 30,
    depth: int = 13,
    closed: bool = False,
    goal_reward: float = 100.0,
    wall_reward: float = -100.0,
    step_reward: float = 0.0,
) -> TransitionTable:
    """The corridor world's table (``GridMaze``'s rewards), its corridor closed at :func:`closing` if ``closed``."""
    env = GridMaze(
        layout=corridor_layout(length, depth), goal_reward=goal_reward, wall_reward=wall_reward, step_reward=step_reward
    )
    if closed:
        env.add_obstacle(closing(length))
    table = env.transition_table()
    assert not isinstance(table, StochasticTable)  # no slip: the deterministic table
    next_state, reward, terminal = table
    return transition_table(next_state, reward, terminal, env.cell_to_state(env.start))
