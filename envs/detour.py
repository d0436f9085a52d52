"""Two small worlds where a change moves values far from where it happened (issue 17).

- :func:`corridor_with_detour`: a corridor of ``length`` steps from the start to the goal and a
  detour around a block of wall ``depth`` cells deep; :data:`closing` the corridor's middle cell
  makes the only route the detour (30 -> 56 steps by default). Every state up the corridor must
  learn to turn back, farther from the closed cell than a fixed neighbourhood of 12 reaches.
- :func:`two_terminals`: an open grid with two terminal cells (LoCA-style, van Seijen et al.
  2020): T1 in the top-right corner pays ``t1_reward``, T2 in the top-left one ``t2_reward``;
  :func:`two_terminals` with ``t1_reward`` lowered is the far reward change: the states between
  the two now prefer T2, up to the grid's width away from the changed pairs.

Both are deterministic tables (:class:`~sb3_incrl.core.table.TransitionTable`) built with whole-array
numpy operations; the corridor is also a :class:`~sb3_incrl.envs.grid_maze.GridMaze` layout.
"""

from __future__ import annotations

import numpy as np
from sb3_incrl.core.table import TransitionTable, transition_table
from sb3_incrl.envs.grid_maze import Cell, GridMaze, grid_table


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


def corridor_with_detour(length: int = 30, depth: int = 13, closed: bool = False, **rewards: float) -> TransitionTable:
    """The corridor world's table (``GridMaze`` rewards: +100 goal, -100 bump by default), its corridor
    closed at :func:`closing` if ``closed``."""
    env = GridMaze(layout=corridor_layout(length, depth), **rewards)
    if closed:
        env.add_obstacle(closing(length))
    next_state, reward, terminal = env.transition_table()
    return transition_table(next_state, reward, terminal, env.cell_to_state(env.start))


def two_terminals(
    rows: int = 5, cols: int = 40, t1_reward: float = 4.0, t2_reward: float = 2.0, start: Cell | None = None
) -> TransitionTable:
    """An open ``rows`` x ``cols`` grid: entering T1 (0, cols - 1) pays ``t1_reward``, T2 (0, 0) ``t2_reward``,
    both end the episode; every other step and bump pays 0. ``start`` defaults to the bottom row's cell a quarter
    of the way from T2 (a state that prefers T1 at 4 and T2 once T1 pays 1, for gamma = 0.97)."""
    if rows < 1 or cols < 3:
        raise ValueError(f"rows={rows!r} must be >= 1 and cols={cols!r} >= 3")
    walls = np.zeros((rows, cols), np.bool_)
    next_state, reward, terminal = grid_table(walls, (0, cols - 1), t1_reward, 0.0, 0.0)
    t2 = 0
    here = np.arange(rows * cols)[:, None]
    into = (next_state == t2) & (here != t2)
    reward[into], terminal[into] = t2_reward, True
    next_state[t2], reward[t2], terminal[t2] = t2, 0.0, True
    row, col = (rows - 1, cols // 4) if start is None else start
    return transition_table(next_state, reward, terminal, row * cols + col)
