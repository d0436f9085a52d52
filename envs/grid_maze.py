"""Deterministic grid maze of the paper, with the drifts its experiments apply.

Rewards follow the paper: +100 on entering the goal (the episode ends), -100 when a move
hits a wall, an obstacle or the border (the agent stays), 0 otherwise. The dynamics are a
precomputed table, rebuilt at every drift, so ``step()`` is one list lookup.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium
import numba as nb
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from sb3_incrl.core.stochastic import StochasticTable, stochastic_table

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
ACTION_NAMES = ("up", "down", "left", "right")
# (row, col) displacement of each action, indexed by action.
_MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)], dtype=np.int64)
# the two actions perpendicular to each action (where a slip takes the agent)
_PERPENDICULAR = np.array([(LEFT, RIGHT), (LEFT, RIGHT), (UP, DOWN), (UP, DOWN)], dtype=np.int64)

Cell = tuple[int, int]

_LAYOUT_PACKAGE = "sb3_incrl.envs.layouts"
_CHARS = "'#' wall, '.' free, 'S' start, 'G' goal"

# Palette of render_image, indexed by the codes below.
_FREE, _WALL, _PATH, _START, _GOAL, _AGENT = range(6)
_PALETTE = np.array(
    [
        (235, 235, 235),  # free
        (40, 40, 40),  # wall / obstacle
        (255, 165, 0),  # path
        (60, 110, 230),  # start
        (0, 170, 0),  # goal
        (220, 30, 30),  # agent
    ],
    dtype=np.uint8,
)


def packaged_layouts() -> list[str]:
    """Names accepted as a bare ``layout_file`` (the ``.txt`` files shipped in the package)."""
    root = resources.files(_LAYOUT_PACKAGE)
    return sorted(p.name[:-4] for p in root.iterdir() if p.name.endswith(".txt"))


def read_layout_file(layout_file: str | os.PathLike) -> tuple[str, str]:
    """Return (text, source name); a bare name that is not a file is a packaged layout."""
    name = os.fspath(layout_file)
    bare = isinstance(layout_file, str) and os.sep not in name and "/" not in name
    if bare and not Path(name).is_file():
        resource = resources.files(_LAYOUT_PACKAGE).joinpath(name if name.endswith(".txt") else name + ".txt")
        if not resource.is_file():
            raise ValueError(
                f"layout_file {name!r} is neither a file nor a packaged layout; packaged layouts: {packaged_layouts()}"
            )
        return resource.read_text(encoding="utf-8"), name
    try:
        return Path(name).read_text(encoding="utf-8"), name
    except OSError as err:
        raise ValueError(f"cannot read layout_file {name!r}: {err}") from err


def parse_grid(text: str, source: str, allowed: str, legend: str) -> tuple[np.ndarray, list[int]]:
    """Characters of an ASCII layout as a (rows, cols) array, and each row's line number.

    Comment lines start with '# ' and blank lines are skipped; rows must all have the same
    length and use only ``allowed`` characters (``legend`` describes them in errors).
    Shared by every grid environment so that they all report errors by line and column.
    """
    if not isinstance(text, str):
        raise ValueError(f"{source}: the layout must be a str, got {type(text).__name__}")
    rows: list[str] = []
    line_numbers: list[int] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        # Checked before rstrip: grid rows start with '#' too, only '# ' marks a comment.
        if raw.startswith("# "):
            continue
        line = raw.rstrip()
        if not line:
            continue
        if rows and len(line) != len(rows[0]):
            raise ValueError(
                f"{source}: line {number} has {len(line)} columns, expected {len(rows[0])} "
                f"like line {line_numbers[0]} (rows must all have the same length)"
            )
        for col, char in enumerate(line):
            if char not in allowed:
                raise ValueError(
                    f"{source}: line {number}, column {col + 1}: unknown character {char!r} "
                    f"at cell ({len(rows)}, {col}); allowed: {legend}"
                )
        rows.append(line)
        line_numbers.append(number)
    if not rows:
        raise ValueError(f"{source}: no grid rows (only blank or '# ' comment lines)")
    return np.array([list(row) for row in rows]), line_numbers


def _parse_layout(text: str, source: str) -> tuple[np.ndarray, Cell, Cell]:
    """Parse ASCII text into (walls, start, goal); comment lines start with '# '."""
    grid, line_numbers = parse_grid(text, source, "#.SG", _CHARS)
    for char, what in (("S", "start"), ("G", "goal")):
        found = np.argwhere(grid == char)
        if len(found) != 1:
            where = ", ".join(f"line {line_numbers[r]} column {c + 1}" for r, c in found.tolist())
            raise ValueError(
                f"{source}: exactly one {char!r} ({what}) is required, found {len(found)}"
                + (f" (at {where})" if where else "")
            )
    (start_row, start_col), (goal_row, goal_col) = np.argwhere(grid == "S")[0], np.argwhere(grid == "G")[0]
    return grid == "#", (int(start_row), int(start_col)), (int(goal_row), int(goal_col))


def grid_table(
    walls: np.ndarray, goal: Cell, goal_reward: float, wall_reward: float, step_reward: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(next_state, reward, terminal) of a 4-action grid with state ``row * cols + col``.

    A move into a wall or the border gives ``wall_reward`` and stays; entering ``goal``
    gives ``goal_reward`` and ends the episode. The goal and wall rows are absorbing.
    One compiled pass that writes the three arrays and nothing else: whole-array numpy made
    (S, 4) temporaries, which the allocator kept resident after they were freed (docs/scale.md).
    """
    walls = np.ascontiguousarray(walls, dtype=np.bool_)
    goal_state = int(goal[0]) * walls.shape[1] + int(goal[1])
    return _grid_table(walls, goal_state, float(goal_reward), float(wall_reward), float(step_reward), _MOVES)


@nb.njit(cache=True)
def _grid_table(walls, goal_state, goal_reward, wall_reward, step_reward, moves):
    rows, cols = walls.shape
    n = rows * cols
    next_state = np.empty((n, 4), np.int64)
    reward = np.empty((n, 4), np.float64)
    terminal = np.empty((n, 4), np.bool_)
    for s in range(n):
        r, c = s // cols, s % cols
        absorbing = walls[r, c] or s == goal_state
        for a in range(4):
            tr, tc = r + moves[a, 0], c + moves[a, 1]
            if absorbing:
                next_state[s, a], reward[s, a], terminal[s, a] = s, 0.0, True
            elif tr < 0 or tr >= rows or tc < 0 or tc >= cols or walls[tr, tc]:
                next_state[s, a], reward[s, a], terminal[s, a] = s, wall_reward, False
            else:
                y = tr * cols + tc
                next_state[s, a], terminal[s, a] = y, y == goal_state
                reward[s, a] = goal_reward if y == goal_state else step_reward
    return next_state, reward, terminal


def with_holes_and_doors(
    next_state: np.ndarray,
    reward: np.ndarray,
    terminal: np.ndarray,
    holes: set[int],
    doors: dict[int, int],
    hole_reward: float = 0.0,
) -> None:
    """Add holes (entering one ends the episode with ``hole_reward``) and teleporting doors (entering
    ``door`` puts the agent on ``doors[door]``, with the step's own reward) to a grid table, in place."""
    here = np.arange(next_state.shape[0])[:, None]
    for door, target in doors.items():
        next_state[next_state == door] = target
    for hole in holes:
        into = (next_state == hole) & (here != hole)
        reward[into] = hole_reward
        terminal[into] = True
        next_state[hole], reward[hole], terminal[hole] = hole, 0.0, True


def check_cell(cell: Any, rows: int, cols: int, what: str) -> Cell:
    """Validate a (row, col) given as tuple, list or array of two ints inside a rows x cols grid."""
    try:
        items = tuple(cell)
    except TypeError:
        items = ()
    if len(items) != 2 or not all(
        isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_)) for x in items
    ):
        raise ValueError(f"{what}: cell must be (row, col), two ints; got {cell!r}")
    row, col = int(items[0]), int(items[1])
    if not (0 <= row < rows and 0 <= col < cols):
        raise ValueError(f"{what}: cell ({row}, {col}) is outside the grid; rows 0..{rows - 1}, cols 0..{cols - 1}")
    return row, col


def check_render_mode(render_mode: str | None, modes: Sequence[str]) -> str | None:
    """``render_mode`` when it is None or one of ``modes`` (the env's ``metadata["render_modes"]``)."""
    if render_mode is not None and render_mode not in modes:
        raise ValueError(f"render_mode {render_mode!r} is not supported; allowed: {modes} or None")
    return render_mode


def check_cell_px(cell_px: Any) -> int:
    """``render_image``'s side of a cell in pixels: an int >= 1."""
    if not (isinstance(cell_px, (int, np.integer)) and cell_px >= 1):
        raise ValueError(f"render_image: cell_px must be an int >= 1, got {cell_px!r}")
    return int(cell_px)


def paint_cells(codes: np.ndarray, palette: np.ndarray, cell_px: int) -> np.ndarray:
    """RGB picture of a grid of palette indices, each cell a cell_px x cell_px square."""
    return palette[codes].repeat(cell_px, axis=0).repeat(cell_px, axis=1)


class GridMaze(gymnasium.Env):
    """Deterministic 4-action grid maze whose layout can drift between or during episodes.

    State ``s = row * cols + col``. Wall cells are states too (the observation space is the
    whole grid, so drifts never change it) but are never visited.
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 8}
    drift_kinds: tuple[str, ...] = (
        "add_obstacle",
        "remove_obstacle",
        "move_goal",
        "set_layout",
        "set_slip",
        "add_hole",
        "add_door",
    )

    def __init__(
        self,
        layout: str | None = None,
        layout_file: str | os.PathLike | None = None,
        goal_reward: float = 100.0,
        wall_reward: float = -100.0,
        step_reward: float = 0.0,
        render_mode: str | None = None,
        hole_reward: float = 0.0,
    ) -> None:
        self.render_mode = check_render_mode(render_mode, self.metadata["render_modes"])
        self.goal_reward = float(goal_reward)
        self.wall_reward = float(wall_reward)
        self.step_reward = float(step_reward)
        self.hole_reward = float(hole_reward)
        walls, start, goal = _parse_layout(*self._layout_source(layout, layout_file))
        self.rows, self.cols = (int(n) for n in walls.shape)
        self.observation_space = spaces.Discrete(self.rows * self.cols)
        self.action_space = spaces.Discrete(len(ACTION_NAMES))
        self._agent: int | None = None
        self._slip = 0.0
        self._holes: set[int] = set()
        self._doors: dict[int, int] = {}
        self._set(walls, start, goal)

    # ------------------------------------------------------------------ layout state
    @staticmethod
    def _layout_source(layout: str | None, layout_file: str | os.PathLike | None) -> tuple[str, str]:
        """(text, source name for error messages) from exactly one of the two arguments."""
        if layout is not None and layout_file is None:
            return layout, "layout"
        if layout_file is not None and layout is None:
            return read_layout_file(layout_file)
        raise ValueError("give exactly one of layout (ASCII text) or layout_file")

    def _set(self, walls: np.ndarray, start: Cell, goal: Cell) -> None:
        """Install a layout and rebuild the transition table used by step()."""
        self._walls = walls
        self._start = start
        self._goal = goal
        next_state, reward, terminal = grid_table(walls, goal, self.goal_reward, self.wall_reward, self.step_reward)
        with_holes_and_doors(next_state, reward, terminal, self._holes, self._doors, self.hole_reward)
        self._next_state, self._reward, self._terminal = next_state, reward, terminal
        # Nested Python lists of (s', r, terminal): the fastest lookup from step().
        self._table = [list(zip(n, r, t)) for n, r, t in zip(next_state.tolist(), reward.tolist(), terminal.tolist())]

    @property
    def start(self) -> Cell:
        return self._start

    @property
    def goal(self) -> Cell:
        return self._goal

    @property
    def walls(self) -> np.ndarray:
        """Read-only bool (rows, cols) view: walls and obstacles (change them via drifts)."""
        view = self._walls.view()
        view.flags.writeable = False
        return view

    @property
    def layout(self) -> str:
        """Current layout as ASCII text, accepted by ``GridMaze(layout=...)``."""
        grid = np.where(self._walls, "#", ".")
        grid[self._start] = "S"
        grid[self._goal] = "G"
        return "".join("".join(row) + "\n" for row in grid)

    @property
    def agent_blocked(self) -> bool:
        """True when a drift walled in the agent's cell (DriftSchedule defers such drifts)."""
        return self._agent is not None and bool(self._walls.flat[self._agent])

    def transition_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | StochasticTable:
        """Copies of (next_state int64[S, A], reward float64[S, A], terminal bool[S, A]); with a
        slip (``set_slip``), the stochastic (S, A, 3) :class:`StochasticTable` instead."""
        if self._slip > 0.0:
            return self.stochastic_table()
        return self._next_state.copy(), self._reward.copy(), self._terminal.copy()

    def stochastic_table(self) -> StochasticTable:
        """The dynamics as (S, A, 3) outcomes: the intended move with 1 - slip, each perpendicular one
        with slip / 2 (the batch engine's ``learn_steps`` and ``policy_values`` take it)."""
        moves = np.stack([np.arange(4), _PERPENDICULAR[:, 0], _PERPENDICULAR[:, 1]], axis=1)  # (A, 3) actions
        probability = np.broadcast_to([1.0 - self._slip, self._slip / 2, self._slip / 2], (self.rows * self.cols, 4, 3))
        return stochastic_table(
            self._next_state[:, moves],
            probability,
            self._terminal[:, moves],
            self._reward[:, moves],
            self.cell_to_state(self._start),
        )

    # ------------------------------------------------------------------ cells and states
    def _cell(self, cell: Any, what: str) -> Cell:
        return check_cell(cell, self.rows, self.cols, what)

    def cell_to_state(self, cell: Sequence[int]) -> int:
        row, col = self._cell(cell, "cell_to_state")
        return row * self.cols + col

    def state_to_cell(self, s: int) -> Cell:
        if not (isinstance(s, (int, np.integer)) and 0 <= s < self.rows * self.cols):
            raise ValueError(f"state_to_cell: state {s!r} is not an int in 0..{self.rows * self.cols - 1}")
        row, col = divmod(int(s), self.cols)
        return row, col

    # ------------------------------------------------------------------ drifts
    def add_obstacle(self, cell: Sequence[int]) -> None:
        """Turn a free cell (not the start nor the goal) into an obstacle."""
        cell = self._cell(cell, "add_obstacle")
        if self._walls[cell]:
            raise ValueError(f"add_obstacle: cell {cell} is already a wall; pick a free cell")
        if cell in (self._start, self._goal):
            raise ValueError(
                f"add_obstacle: cell {cell} is the {'start' if cell == self._start else 'goal'}; "
                f"pick a free cell other than start {self._start} and goal {self._goal}"
            )
        walls = self._walls.copy()
        walls[cell] = True
        self._set(walls, self._start, self._goal)

    def remove_obstacle(self, cell: Sequence[int]) -> None:
        """Free a wall or obstacle cell; the outer ring stays, so the maze stays enclosed."""
        cell = self._cell(cell, "remove_obstacle")
        if not self._walls[cell]:
            raise ValueError(f"remove_obstacle: cell {cell} is not a wall; pick a wall or obstacle cell")
        row, col = cell
        if row in (0, self.rows - 1) or col in (0, self.cols - 1):
            raise ValueError(
                f"remove_obstacle: cell {cell} is on the outer edge of the grid; only walls "
                f"with rows 1..{self.rows - 2} and cols 1..{self.cols - 2} can be removed"
            )
        walls = self._walls.copy()
        walls[cell] = False
        self._set(walls, self._start, self._goal)

    def move_goal(self, cell: Sequence[int]) -> None:
        """Move the goal to a free cell other than the start; the old goal becomes free."""
        cell = self._cell(cell, "move_goal")
        if self._walls[cell]:
            raise ValueError(f"move_goal: cell {cell} is a wall; pick a free cell")
        if cell == self._start:
            raise ValueError(f"move_goal: cell {cell} is the start; pick a free cell other than the start")
        self._set(self._walls, self._start, cell)

    def set_layout(self, layout: str | None = None, layout_file: str | os.PathLike | None = None) -> None:
        """Replace the whole layout; it must keep rows x cols (the observation space is fixed)."""
        walls, start, goal = _parse_layout(*self._layout_source(layout, layout_file))
        if walls.shape != (self.rows, self.cols):
            raise ValueError(
                f"set_layout: the new layout is {walls.shape[0]} x {walls.shape[1]}, but it must "
                f"be {self.rows} x {self.cols} like the current one (the observation space is "
                "fixed)"
            )
        self._set(walls, start, goal)

    def set_slip(self, p: float) -> None:
        """Make moves slippery: the intended move with probability 1 - p, each perpendicular one with p / 2."""
        if isinstance(p, bool) or not isinstance(p, (int, float, np.floating, np.integer)) or not 0.0 <= p <= 1.0:
            raise ValueError(f"set_slip: p={p!r} must be a probability in [0, 1]")
        self._slip = float(p)

    @property
    def slip(self) -> float:
        return self._slip

    def add_hole(self, cell: Sequence[int]) -> None:
        """A free cell (not the start nor the goal) becomes a hole: entering it ends the episode with
        ``hole_reward`` (default 0, so a drift that changes no reward on the way in, with step_reward 0, is a
        transition drift)."""
        cell = self._free_cell(cell, "add_hole")
        self._holes.add(self.cell_to_state(cell))
        self._set(self._walls, self._start, self._goal)

    def add_door(self, cell: Sequence[int], to: Sequence[int]) -> None:
        """A free cell becomes a teleporting door: entering it puts the agent on the free cell ``to``."""
        cell, target = self._free_cell(cell, "add_door"), self._free_cell(to, "add_door (to)")
        if cell == target:
            raise ValueError(f"add_door: the door {cell} cannot lead to itself")
        self._doors[self.cell_to_state(cell)] = self.cell_to_state(target)
        self._set(self._walls, self._start, self._goal)

    def _free_cell(self, cell: Any, what: str) -> Cell:
        cell = self._cell(cell, what)
        state = cell[0] * self.cols + cell[1]
        if self._walls[cell] or cell in (self._start, self._goal) or state in self._holes or state in self._doors:
            raise ValueError(f"{what}: cell {cell} is a wall, the start, the goal, a hole or a door; pick a free cell")
        return cell

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        super().reset(seed=seed)
        self._agent = self._start[0] * self.cols + self._start[1]
        return self._agent, {}

    def step(self, action: int) -> tuple[int, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._agent is None:
            raise ResetNeeded("call reset() before step()")
        row = self._table[self._agent]
        if not 0 <= action < 4:
            raise ValueError(f"action {action!r} is not in 0..3 ({', '.join(ACTION_NAMES)})")
        if self._slip > 0.0 and self.np_random.random() < self._slip:
            action = int(_PERPENDICULAR[action, int(self.np_random.random() < 0.5)])
        state, reward, terminated = row[action]
        self._agent = state
        return state, reward, terminated, False, {}

    def render(self) -> str | np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None; nothing to render")
            return None
        if self.render_mode == "ansi":
            lines = self.layout.splitlines()
            if self._agent is not None:
                row, col = self.state_to_cell(self._agent)
                lines[row] = lines[row][:col] + "A" + lines[row][col + 1 :]
            return "\n".join(lines) + "\n"
        codes = self._codes(None)
        if self._agent is not None:
            codes[self.state_to_cell(self._agent)] = _AGENT
        return paint_cells(codes, _PALETTE, 12)

    def render_image(self, path: Sequence[Sequence[int] | int] | None = None, cell_px: int = 12) -> np.ndarray:
        """RGB uint8 (rows*cell_px, cols*cell_px, 3) picture of the maze with an optional path.

        ``path`` holds cells (row, col) or states (ints, as returned by ``greedy_path``).
        """
        cell_px = check_cell_px(cell_px)
        return paint_cells(self._codes(path), _PALETTE, cell_px)

    def _codes(self, path: Sequence[Sequence[int] | int] | None) -> np.ndarray:
        codes = np.where(self._walls, _WALL, _FREE)
        for item in path or ():
            cell = (
                self.state_to_cell(item)
                if isinstance(item, (int, np.integer))
                else self._cell(item, "render_image path")
            )
            codes[cell] = _PATH
        codes[self._start] = _START
        codes[self._goal] = _GOAL
        return codes
