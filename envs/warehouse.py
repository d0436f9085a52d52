"""A Kiva-like robotic warehouse: robots carry pods along aisles to picking stations.

The paper's second experiment ("an intelligent warehouse system" with several robots) is
missing from the source text, so the project designs it (``docs/warehouse.md``). The floor
is a grid read from an ASCII layout: storage blocks of pods separated by one-cell aisles,
picking stations in the outer wall. A robot has lifted its pod (its start cell) and must
bring it to its station: a loaded robot cannot drive under other pods, so pods, walls,
closed cells, other stations and the border are obstacles (-100, it stays), entering its
station gives +100 and ends the episode, entering a congested cell costs
``congestion_reward``, any other move ``step_reward`` (0): the conventions of ``GridMaze``.

Robots do not collide in this version: each robot moves alone in the shared layout (the
other robots wait under their pods). A joint state is the way to add collisions later.
"""

from __future__ import annotations

import copy
import os
import re
from collections.abc import Sequence
from typing import Any, NamedTuple, SupportsFloat, cast

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from sb3_incrl.envs.grid_maze import (
    ACTION_NAMES,
    Cell,
    GridMaze,
    check_cell,
    check_cell_px,
    check_render_mode,
    grid_table,
    paint_cells,
    parse_grid,
)

WALL, FLOOR, POD, CLOSED, CONGESTED = "#", ".", "P", "=", "~"
STATIONS = "ABCDEFGHIJKLMNOQRSTUVWXYZ"  # every capital but the pod's P
_LEGEND = (
    "'#' wall, '.' floor, 'P' pod, '=' closed for maintenance, '~' congested floor, "
    "'A'-'Z' but 'P': picking station (in the outer wall)"
)
#: a task line of a layout: ``robot 0: pod (2, 3) -> station A``
_TASK = re.compile(r"robot\s+(\d+)\s*:\s*pod\s*\(\s*(\d+)\s*,\s*(\d+)\s*\)\s*->\s*station\s+(\w)\s*")
_TASK_FORM = "'robot K: pod (ROW, COL) -> station X'"

# Palette of render_image: fixed codes, then two entries (robot, route) per robot colour.
_FLOOR, _WALL, _POD, _STATION, _CLOSED, _CONGESTED = range(6)
_PALETTE_FIXED = [
    (235, 235, 235),  # floor
    (40, 40, 40),  # wall
    (150, 105, 60),  # pod
    (0, 170, 0),  # station
    (120, 120, 120),  # closed for maintenance
    (250, 200, 200),  # congested floor
]
_ROBOT_COLOURS = [(220, 30, 30), (60, 110, 230), (230, 140, 0), (150, 60, 200), (0, 160, 160), (200, 0, 120)]
_PALETTE = np.array(
    _PALETTE_FIXED + [c for rgb in _ROBOT_COLOURS for c in (rgb, tuple((np.array(rgb) + 2 * 235) // 3))],
    dtype=np.uint8,
)


class Task(NamedTuple):
    """A robot's job: the pod it has lifted (its start cell) and the station it serves."""

    pod: Cell
    station: str


def _on_edge(cell: Cell, rows: int, cols: int) -> bool:
    return cell[0] in (0, rows - 1) or cell[1] in (0, cols - 1)


def _is_corner(cell: Cell, rows: int, cols: int) -> bool:
    return cell[0] in (0, rows - 1) and cell[1] in (0, cols - 1)


def parse_warehouse(text: str, source: str) -> tuple[np.ndarray, list[Task]]:
    """(character grid, tasks) of a warehouse layout; errors name the line and column.

    Task lines (``robot K: pod (ROW, COL) -> station X``, robots numbered 0, 1, ... in
    order) may appear anywhere; every other non-comment line is a grid row.
    """
    if not isinstance(text, str):
        raise ValueError(f"{source}: the layout must be a str, got {type(text).__name__}")
    lines = text.splitlines()
    task_lines: list[tuple[int, str]] = []
    for number, line in enumerate(lines, start=1):
        if line.startswith("robot"):
            task_lines.append((number, line))
            lines[number - 1] = "# task"  # a comment for parse_grid: line numbers stay right
    grid, line_numbers = parse_grid(
        "\n".join(lines), source, WALL + FLOOR + POD + CLOSED + CONGESTED + STATIONS, _LEGEND
    )
    rows, cols = grid.shape

    def where(cell: Cell) -> str:
        return f"line {line_numbers[cell[0]]}, column {cell[1] + 1}"

    for r, c in np.argwhere(np.isin(grid, list(STATIONS))).tolist():
        if not _on_edge((r, c), rows, cols) or _is_corner((r, c), rows, cols):
            raise ValueError(
                f"{source}: {where((r, c))}: station {str(grid[r, c])!r} at cell ({r}, {c}) must be in the "
                "outer wall (picking stations are on an edge of the warehouse), not in a corner"
            )
    stations = station_cells(grid)
    if not stations:
        raise ValueError(f"{source}: no picking station: put a letter A-Z (not P) in the outer wall")
    for letter, cells in stations.items():
        if len(cells) > 1:
            raise ValueError(
                f"{source}: station {letter!r} appears {len(cells)} times (at "
                + ", ".join(where(cell) for cell in cells)
                + "); each letter names one station"
            )
    tasks: list[Task] = []
    for number, line in task_lines:
        match = _TASK.fullmatch(line.rstrip())
        if match is None:
            raise ValueError(f"{source}: line {number}: {line.rstrip()!r} is not a task line {_TASK_FORM}")
        robot, row, col, letter = int(match[1]), int(match[2]), int(match[3]), match[4]
        if robot != len(tasks):
            raise ValueError(
                f"{source}: line {number}: robot {robot} should be robot {len(tasks)} "
                "(robots are numbered 0, 1, ... in order)"
            )
        if not (row < rows and col < cols):
            raise ValueError(
                f"{source}: line {number}: robot {robot}'s pod ({row}, {col}) is outside "
                f"the grid; rows 0..{rows - 1}, cols 0..{cols - 1}"
            )
        if grid[row, col] != POD:
            raise ValueError(
                f"{source}: line {number}: robot {robot}'s pod ({row}, {col}) is not in storage: "
                f"{where((row, col))} is {str(grid[row, col])!r}, not a pod 'P'"
            )
        if letter not in stations:
            raise ValueError(
                f"{source}: line {number}: robot {robot}'s station {letter!r} is not in the "
                f"layout; stations: {sorted(stations)}"
            )
        for other, task in enumerate(tasks):
            if task.pod == (row, col):
                raise ValueError(
                    f"{source}: line {number}: robot {robot}'s pod ({row}, {col}) is already robot {other}'s"
                )
        tasks.append(Task((row, col), letter))
    if not tasks:
        raise ValueError(f"{source}: no robot: add task lines {_TASK_FORM}")
    return grid, tasks


def station_cells(grid: np.ndarray) -> dict[str, list[Cell]]:
    """Letter -> cells of each station in a character grid."""
    found: dict[str, list[Cell]] = {}
    for r, c in np.argwhere(np.isin(grid, list(STATIONS))).tolist():
        found.setdefault(str(grid[r, c]), []).append((r, c))
    return found


def robot_walls(grid: np.ndarray, task: Task) -> np.ndarray:
    """bool grid of the cells that block a robot: all but floor, congestion, its own (now
    empty) pod cell and its station."""
    walls = ~np.isin(grid, [FLOOR, CONGESTED])
    walls[task.pod] = False
    walls[station_cells(grid)[task.station][0]] = False
    return walls


def robot_table(
    grid: np.ndarray, task: Task, goal_reward: float, wall_reward: float, step_reward: float, congestion_reward: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(next_state, reward, terminal) of one robot: grid_table plus the congestion cost.

    Entering a congested cell costs ``congestion_reward`` instead of ``step_reward``.
    """
    station = station_cells(grid)[task.station][0]
    walls = robot_walls(grid, task)
    next_state, reward, terminal = grid_table(walls, station, goal_reward, wall_reward, step_reward)
    moved = next_state != np.arange(next_state.shape[0])[:, None]
    congested = (grid == CONGESTED).ravel()[next_state]
    reward = np.where(moved & congested, congestion_reward, reward)
    return next_state, reward, terminal


class Warehouse(gymnasium.Env):
    """One robot's task in a Kiva-like warehouse whose layout can drift.

    ``robot`` picks the task (default 0). With ``task_in_state=False`` (the default) the
    state is the cell ``row * cols + col``: one env per robot, the same tabular problem as a
    maze, so the paper's scheme applies to each robot unchanged. With ``task_in_state=True``
    the state is ``robot * rows * cols + cell``, so that one model can learn every robot's
    task in one table over a VecEnv of all robots (``robot_env_fns``); ``robot=None`` then
    cycles through the robots episode after episode (a detector that covers every task).
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 8}
    observation_space: spaces.Discrete
    drift_kinds = (
        "add_obstacle",
        "remove_obstacle",
        "move_goal",
        "set_layout",
        "leave_pod",
        "close_aisle",
        "move_station",
        "add_congestion",
    )

    def __init__(
        self,
        layout: str | None = None,
        layout_file: str | os.PathLike | None = None,
        robot: int | None = 0,
        task_in_state: bool = False,
        goal_reward: float = 100.0,
        wall_reward: float = -100.0,
        step_reward: float = 0.0,
        congestion_reward: float = -10.0,
        render_mode: str | None = None,
    ) -> None:
        self.render_mode = check_render_mode(render_mode, self.metadata["render_modes"])
        self.goal_reward = float(goal_reward)
        self.wall_reward = float(wall_reward)
        self.step_reward = float(step_reward)
        self.congestion_reward = float(congestion_reward)
        grid, tasks = parse_warehouse(*self._layout_source(layout, layout_file))
        self.rows, self.cols = (int(n) for n in grid.shape)
        self.n_robots = len(tasks)
        if robot is None and not task_in_state:
            raise ValueError(
                "robot=None (cycle through the robots) needs task_in_state=True: "
                "otherwise the robots' tasks would share states"
            )
        if robot is not None and not (
            isinstance(robot, (int, np.integer)) and not isinstance(robot, bool) and 0 <= robot < self.n_robots
        ):
            raise ValueError(
                f"robot {robot!r} is not a robot of this layout; allowed: 0..{self.n_robots - 1}"
                + (" or None" if task_in_state else "")
            )
        self.cycle = robot is None
        self.task_in_state = bool(task_in_state)
        self.robot = 0 if robot is None else int(robot)
        self._episodes = 0
        n_cells = self.rows * self.cols
        self.observation_space = spaces.Discrete(n_cells * (self.n_robots if self.task_in_state else 1))
        self.action_space = spaces.Discrete(len(ACTION_NAMES))
        self._agent: int | None = None  # cell index of the robot, None before reset()
        self._set(grid, tasks)

    # ------------------------------------------------------------------ layout state
    #: (text, source name for error messages) from exactly one of layout or layout_file
    _layout_source = staticmethod(GridMaze._layout_source)

    def _set(self, grid: np.ndarray, tasks: list[Task]) -> None:
        """Install a layout and rebuild every robot's table (step() uses the current robot's)."""
        self._grid = grid
        self._tasks = tasks
        rewards = (self.goal_reward, self.wall_reward, self.step_reward, self.congestion_reward)
        self._tables = [robot_table(grid, task, *rewards) for task in tasks]
        self._lists = [
            [list(zip(n, r, t)) for n, r, t in zip(ns.tolist(), rw.tolist(), te.tolist())]
            for ns, rw, te in self._tables
        ]

    @property
    def tasks(self) -> list[Task]:
        return list(self._tasks)

    @property
    def start(self) -> Cell:
        """The current robot's start: the cell of the pod it lifted."""
        return self._tasks[self.robot].pod

    @property
    def goal(self) -> Cell:
        """The cell of the current robot's station."""
        return self.station_cell(self._tasks[self.robot].station)

    def station_cell(self, station: str) -> Cell:
        cells = station_cells(self._grid).get(station)
        if not cells:
            raise ValueError(f"no station {station!r}; stations: {sorted(station_cells(self._grid))}")
        return cells[0]

    @property
    def grid(self) -> np.ndarray:
        """Read-only character grid (change it via drifts)."""
        view = self._grid.view()
        view.flags.writeable = False
        return view

    @property
    def layout(self) -> str:
        """Current layout as text (grid and task lines), accepted by ``Warehouse(layout=...)``."""
        rows = "".join("".join(row) + "\n" for row in self._grid)
        return rows + "".join(
            f"robot {k}: pod ({t.pod[0]}, {t.pod[1]}) -> station {t.station}\n" for k, t in enumerate(self._tasks)
        )

    @property
    def agent_blocked(self) -> bool:
        """True when a drift blocked the robot's cell (DriftSchedule defers such drifts)."""
        if self._agent is None:
            return False
        return bool(robot_walls(self._grid, self._tasks[self.robot]).flat[self._agent])

    def transition_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of (next_state, reward, terminal): the current robot's, or with
        ``task_in_state`` the block-diagonal table of all robots (block k = robot k)."""
        if not self.task_in_state:
            next_state, reward, terminal = self._tables[self.robot]
            return next_state.copy(), reward.copy(), terminal.copy()
        n_cells = self.rows * self.cols
        next_state = np.concatenate([ns + k * n_cells for k, (ns, _, _) in enumerate(self._tables)])
        reward = np.concatenate([rw for _, rw, _ in self._tables])
        terminal = np.concatenate([te for _, _, te in self._tables])
        return next_state, reward, terminal

    def all_robots_copy(self) -> Warehouse:
        """A copy in the current layout whose episodes cycle through every robot.

        With ``task_in_state`` this is the detector env that lets ``IncrementalAdapt``'s
        detector-agent cover every robot's block of a shared table (its default, a copy of
        the first training env, only ever starts from that env's robot).
        """
        if not self.task_in_state:
            raise ValueError("all_robots_copy needs task_in_state=True: without it the robots share states")
        clone = copy.deepcopy(self)
        clone.cycle, clone._episodes, clone._agent = True, 0, None
        return clone

    # ------------------------------------------------------------------ cells and states
    def _cell(self, cell: Any, what: str) -> Cell:
        return check_cell(cell, self.rows, self.cols, what)

    def _offset(self, robot: int | None) -> int:
        return (self.robot if robot is None else robot) * self.rows * self.cols if self.task_in_state else 0

    def cell_to_state(self, cell: Sequence[int], robot: int | None = None) -> int:
        """State of a cell (for ``robot``, default the current one, when the task is in the state)."""
        row, col = self._cell(cell, "cell_to_state")
        return self._offset(robot) + row * self.cols + col

    def state_to_cell(self, s: int) -> Cell:
        if not (isinstance(s, (int, np.integer)) and 0 <= s < self.observation_space.n):
            raise ValueError(f"state_to_cell: state {s!r} is not an int in 0..{self.observation_space.n - 1}")
        row, col = divmod(int(s) % (self.rows * self.cols), self.cols)
        return row, col

    # ------------------------------------------------------------------ drifts
    def _drifted(self, cells: Sequence[Any], allowed: str, char: str, what: str) -> np.ndarray:
        """A copy of the grid with ``cells`` (each now one of ``allowed``) set to ``char``."""
        if isinstance(cells, (str, bytes)) or not isinstance(cells, (Sequence, np.ndarray)) or len(cells) == 0:
            raise ValueError(f"{what}: cells must be a non-empty list of (row, col), got {cells!r}")
        grid = self._grid.copy()
        for item in cells:
            cell = self._cell(item, what)
            if grid[cell] not in allowed:
                raise ValueError(
                    f"{what}: cell {cell} is {str(grid[cell])!r}; allowed: " + ", ".join(repr(c) for c in allowed)
                )
            grid[cell] = char
        return grid

    def leave_pod(self, cell: Sequence[int]) -> None:
        """A pod left in an aisle: a floor (or congested) cell becomes a pod, an obstacle."""
        self._set(self._drifted([cell], FLOOR + CONGESTED, POD, "leave_pod"), self._tasks)

    def close_aisle(self, cells: Sequence[Sequence[int]]) -> None:
        """An aisle closed for maintenance: several floor (or congested) cells are blocked."""
        self._set(self._drifted(cells, FLOOR + CONGESTED, CLOSED, "close_aisle"), self._tasks)

    def add_obstacle(self, cell: Sequence[int]) -> None:
        """The mazes' drift: one floor cell closed (``close_aisle`` of one cell)."""
        self._set(self._drifted([cell], FLOOR + CONGESTED, CLOSED, "add_obstacle"), self._tasks)

    def add_congestion(self, cells: Sequence[Sequence[int]]) -> None:
        """A congestion zone: floor cells that cost ``congestion_reward`` to enter, still passable."""
        self._set(self._drifted(cells, FLOOR, CONGESTED, "add_congestion"), self._tasks)

    def remove_obstacle(self, cell: Sequence[int]) -> None:
        """Free a pod (not a robot's), a closed cell, a congested cell or an inner wall."""
        cell = self._cell(cell, "remove_obstacle")
        if _on_edge(cell, self.rows, self.cols):
            raise ValueError(
                f"remove_obstacle: cell {cell} is on the outer edge of the grid; only cells with "
                f"rows 1..{self.rows - 2} and cols 1..{self.cols - 2} can be freed"
            )
        for k, task in enumerate(self._tasks):
            if task.pod == cell:
                raise ValueError(f"remove_obstacle: cell {cell} is robot {k}'s pod; pick another cell")
        self._set(self._drifted([cell], WALL + POD + CLOSED + CONGESTED, FLOOR, "remove_obstacle"), self._tasks)

    def move_station(self, station: str, cell: Sequence[int]) -> None:
        """Station ``station`` closes (its cell becomes wall) and reopens at ``cell``, a wall cell
        of the outer edge (not a corner); the robots it served now serve it there."""
        old = self.station_cell(station)
        cell = self._cell(cell, "move_station")
        if (
            self._grid[cell] != WALL
            or not _on_edge(cell, self.rows, self.cols)
            or _is_corner(cell, self.rows, self.cols)
        ):
            raise ValueError(
                f"move_station: cell {cell} is {str(self._grid[cell])!r}; a station opens in a wall "
                "cell '#' of the outer edge, not in a corner"
            )
        grid = self._grid.copy()
        grid[old] = WALL
        grid[cell] = station
        self._set(grid, self._tasks)

    def move_goal(self, cell: Sequence[int]) -> None:
        """The mazes' drift: the current robot's station moves to ``cell`` (``move_station``)."""
        self.move_station(self._tasks[self.robot].station, cell)

    def set_layout(self, layout: str | None = None, layout_file: str | os.PathLike | None = None) -> None:
        """Replace the whole layout; it must keep rows x cols and the number of robots."""
        grid, tasks = parse_warehouse(*self._layout_source(layout, layout_file))
        if grid.shape != (self.rows, self.cols) or len(tasks) != self.n_robots:
            raise ValueError(
                f"set_layout: the new layout is {grid.shape[0]} x {grid.shape[1]} with {len(tasks)} robots, but "
                f"it must be {self.rows} x {self.cols} with {self.n_robots} like the current one "
                "(the observation space is fixed)"
            )
        self._set(grid, tasks)

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        super().reset(seed=seed)
        if self.cycle:
            self.robot = self._episodes % self.n_robots
        self._episodes += 1
        row, col = self.start
        self._agent = row * self.cols + col
        return self._offset(None) + self._agent, {"robot": self.robot}

    def step(self, action: int) -> tuple[int, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._agent is None:
            raise ResetNeeded("call reset() before step()")
        if not 0 <= action < 4:
            raise ValueError(f"action {action!r} is not in 0..3 ({', '.join(ACTION_NAMES)})")
        cell, reward, terminated = self._lists[self.robot][self._agent][action]
        self._agent = cell
        return self._offset(None) + cell, reward, terminated, False, {"robot": self.robot}

    def render(self) -> str | np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None; nothing to render")
            return None
        agent = None if self._agent is None else divmod(self._agent, self.cols)
        if self.render_mode == "ansi":
            grid = self._grid.copy()
            for k, task in enumerate(self._tasks):
                grid[task.pod] = str(k % 10)
            if agent is not None:
                grid[self.start] = FLOOR
                grid[agent] = "@"
            return "".join("".join(row) + "\n" for row in grid)
        codes = self._codes(None)
        if agent is not None:
            codes[self.start] = _FLOOR
            codes[agent] = _robot_code(self.robot)
        return paint_cells(codes, _PALETTE, 12)

    def render_image(
        self, routes: dict[int, Sequence[Sequence[int] | int]] | None = None, cell_px: int = 12
    ) -> np.ndarray:
        """RGB uint8 picture of the layout: pods, stations, each robot on its pod and, for the
        robots in ``routes`` (robot -> cells or states, e.g. from ``greedy_path``), its route."""
        cell_px = check_cell_px(cell_px)
        return paint_cells(self._codes(routes), _PALETTE, cell_px)

    def _codes(self, routes: dict[int, Sequence[Sequence[int] | int]] | None) -> np.ndarray:
        lookup = {WALL: _WALL, FLOOR: _FLOOR, POD: _POD, CLOSED: _CLOSED, CONGESTED: _CONGESTED}
        codes = np.vectorize(lambda ch: lookup.get(ch, _STATION), otypes=[np.int64])(self._grid)
        for k, route in (routes or {}).items():
            if k not in range(self.n_robots):
                raise ValueError(f"render_image routes: robot {k!r} is not in 0..{self.n_robots - 1}")
            for item in route:
                cell = (
                    self.state_to_cell(item)
                    if isinstance(item, (int, np.integer))
                    else self._cell(item, "render_image routes")
                )
                if self._grid[cell] in (FLOOR, CONGESTED):
                    codes[cell] = _robot_code(k) + 1
        for k, task in enumerate(self._tasks):
            codes[task.pod] = _robot_code(k)
        return codes


def _robot_code(robot: int) -> int:
    return len(_PALETTE_FIXED) + 2 * (robot % len(_ROBOT_COLOURS))


def robot_env_fns(env_id: str = "sb3_incrl/Warehouse-v0", **kwargs: Any) -> list:
    """One factory per robot of the layout, for ``DummyVecEnv``: the shared-table setting
    (``task_in_state=True`` is implied, so that the robots' states do not overlap)."""
    kwargs = {**kwargs, "task_in_state": True}
    n_robots = cast(Warehouse, gymnasium.make(env_id, **kwargs).unwrapped).n_robots
    return [lambda k=k: gymnasium.make(env_id, **{**kwargs, "robot": k}) for k in range(n_robots)]
