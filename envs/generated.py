"""Random grid worlds from a seed, and the drifts the generated benchmark applies to them.

A :class:`World` is a :class:`~sb3_incrl.envs.grid_maze.GridMaze` layout (walls, start, goal)
with holes and a step reward, drawn from a seed by a family (:data:`FAMILIES`): mazes with
loops, corridor mazes, open rooms with obstacles, warehouse floors, FrozenLake-style lakes,
cliff worlds. A drift kind (:data:`DRIFTS`) places one change on a world where it matters,
found from the world's shortest routes: an obstacle on a cell every shortest route passes (the
one with the shortest or the longest detour), a closed corridor, a removed wall that opens a
shorter route, a moved goal, a hole on the route, a slip change. The changes are GridMaze drift
kinds in :class:`~sb3_incrl.envs.drift.DriftSchedule`'s form (without the trigger).

Every instance is checked by value iteration (:func:`check_instance`): before and after the
drift an optimal route reaches the goal (never a hole), and the old optimal policy is no longer
optimal after it, so every instance measures an adaptation.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import gymnasium
import numpy as np
from gymnasium.wrappers import TimeLimit
from sb3_incrl.core.stochastic import StochasticTable, from_deterministic, optimal_values, policy_values
from sb3_incrl.envs.drift import apply_drift
from sb3_incrl.envs.grid_maze import Cell, GridMaze
from sb3_incrl.envs.large import bottleneck_states, corner_cells, grid_distances, maze_walls, warehouse_walls
from sb3_incrl.envs.tables import greedy_path

#: the discount the instances are checked with (the paper's, ``experiments.problems.GAMMA``)
GAMMA = 0.95
#: a stochastic world's policy is optimal when it is within this fraction of V*(start); the old one must not be
STOCHASTIC_RTOL = 0.01


@dataclass(frozen=True)
class World:
    """A generated grid world: GridMaze ``layout`` text, ``holes`` (cells ending an episode with ``hole_reward``)
    and ``step_reward``."""

    family: str
    seed: int
    layout: str
    holes: tuple[Cell, ...] = ()
    step_reward: float = 0.0
    hole_reward: float = 0.0

    def make_env(
        self, changes: Sequence[Mapping[str, Any]] = (), max_episode_steps: int | None = None
    ) -> gymnasium.Env:
        """The world as a GridMaze with its holes, then ``changes`` applied (a drifted world), under a TimeLimit."""
        env = GridMaze(layout=self.layout, step_reward=self.step_reward, hole_reward=self.hole_reward)
        for cell in self.holes:
            env.add_hole(cell)
        for change in changes:
            apply_drift(env, change)
        return env if max_episode_steps is None else TimeLimit(env, max_episode_steps)


@dataclass(frozen=True)
class Instance:
    """A world and one drift placed on it: ``changes`` turn the pre-training world into the drifted one."""

    world: World
    drift: str
    changes: tuple[Mapping[str, Any], ...] = field(default_factory=tuple)

    @property
    def name(self) -> str:
        return f"{self.world.family}/{self.drift}/{self.world.seed}"

    @property
    def stochastic(self) -> bool:
        return any(change["kind"] == "set_slip" for change in self.changes)

    def make_env(self, drifted: bool, max_episode_steps: int | None = None) -> gymnasium.Env:
        return self.world.make_env(self.changes if drifted else (), max_episode_steps)

    def tables(self, drifted: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray] | StochasticTable:
        """The exact dynamics: (next_state, reward, terminal), or a StochasticTable when the world slips."""
        world: Any = self.make_env(drifted).unwrapped  # a GridMaze (gymnasium types it as Env)
        return world.transition_table()

    def start_state(self) -> int:
        env: Any = self.make_env(False).unwrapped  # a GridMaze
        return env.cell_to_state(env.start)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able description (the results files name each instance by it)."""
        return {
            "name": self.name,
            "family": self.world.family,
            "seed": self.world.seed,
            "drift": self.drift,
            "layout": self.world.layout,
            "holes": [list(cell) for cell in self.world.holes],
            "step_reward": self.world.step_reward,
            "hole_reward": self.world.hole_reward,
            "changes": [dict(change) for change in self.changes],
        }


class Grid(NamedTuple):
    """What a family draws: walls, start, goal and holes."""

    walls: np.ndarray
    start: Cell
    goal: Cell
    holes: tuple[Cell, ...] = ()

    @property
    def blocked(self) -> np.ndarray:
        """Cells a route to the goal cannot use: walls and holes."""
        blocked = self.walls.copy()
        for cell in self.holes:
            blocked[cell] = True
        return blocked


def layout_text(walls: np.ndarray, start: Cell, goal: Cell) -> str:
    """GridMaze layout text of a walls array with its start and goal."""
    grid = np.where(walls, "#", ".")
    grid[start], grid[goal] = "S", "G"
    return "".join("".join(row) + "\n" for row in grid)


def grid_of(world: World) -> Grid:
    env: Any = world.make_env().unwrapped  # a GridMaze
    return Grid(np.asarray(env.walls).copy(), env.start, env.goal, world.holes)


# ---------------------------------------------------------------------------------------- families
def loop_maze(rng: np.random.Generator) -> Grid:
    """A 15 x 15 binary-tree maze with 15 % of its inner walls knocked down (envs.large's maze)."""
    walls = maze_walls(15, rng, 0.15)
    return Grid(walls, *corner_cells(walls, "maze"))


def corridor_maze(rng: np.random.Generator) -> Grid:
    """A 15 x 15 depth-first (recursive backtracker) maze: long winding corridors, then 6 % of the inner
    walls between rooms knocked down so that a closed corridor has a (long) detour."""
    n, size = 7, 15
    walls = np.ones((size, size), np.bool_)
    seen = np.zeros((n, n), np.bool_)
    stack = [(n - 1, 0)]
    seen[n - 1, 0] = True
    walls[2 * (n - 1) + 1, 1] = False
    while stack:
        r, c = stack[-1]
        options = [(r + dr, c + dc) for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))]
        options = [(a, b) for a, b in options if 0 <= a < n and 0 <= b < n and not seen[a, b]]
        if not options:
            stack.pop()
            continue
        a, b = options[int(rng.integers(len(options)))]
        seen[a, b] = True
        walls[2 * a + 1, 2 * b + 1] = False
        walls[r + a + 1, c + b + 1] = False  # the wall cell between the two rooms
        stack.append((a, b))
    rows, cols = np.ogrid[:size, :size]
    inner = (rows > 0) & (rows < size - 1) & (cols > 0) & (cols < size - 1)
    between_rooms = inner & ((rows % 2 == 1) ^ (cols % 2 == 1))
    walls &= ~(between_rooms & (rng.random((size, size)) < 0.06))
    return Grid(walls, (2 * n - 1, 1), (1, 2 * n - 1))


def open_rooms(rng: np.random.Generator) -> Grid:
    """A 12 x 12 room (walled border) with 20 % of its inner cells obstacles; start bottom-left, goal top-right."""
    size = 12
    walls = rng.random((size, size)) < 0.2
    walls[[0, -1], :] = True
    walls[:, [0, -1]] = True
    start, goal = (size - 2, 1), (1, size - 2)
    walls[start] = walls[goal] = False
    return Grid(walls, start, goal)


def warehouse_floor(rng: np.random.Generator) -> Grid:
    """A 17 x 17 warehouse floor (envs.large's: shelves two rows deep, aisle rows, a cross aisle every 11 columns,
    8 % of shelf cells open); a robot starts at the left of an aisle row and delivers to the right of the next one."""
    walls = warehouse_walls(17, rng, 0.08)
    row = int(rng.choice(np.arange(1, 14, 3)[:-1]))
    return Grid(walls, (row, int(rng.integers(1, 5))), (row + 3, int(rng.integers(11, 16))))


def frozen_lake(rng: np.random.Generator) -> Grid:
    """An 8 x 8 FrozenLake-style lake (no walls: the border bumps), 15 % of its cells holes; start and goal in
    opposite corners."""
    size = 8
    walls = np.zeros((size, size), np.bool_)
    start, goal = (0, 0), (size - 1, size - 1)
    holes = np.argwhere(rng.random((size, size)) < 0.15)
    return Grid(walls, start, goal, tuple((int(r), int(c)) for r, c in holes if (r, c) not in (start, goal)))


def cliff_world(rng: np.random.Generator) -> Grid:
    """CliffWalking-style: 4-6 rows x 10-14 columns, -1 per step (the family's step reward), the bottom row
    between start and goal a cliff of holes (-100 and the episode ends: with 0, a hole would pay more than
    any walk, and the learner would jump), and 5 % of the other cells holes."""
    rows, cols = int(rng.integers(4, 7)), int(rng.integers(10, 15))
    walls = np.zeros((rows, cols), np.bool_)
    start, goal = (rows - 1, 0), (rows - 1, cols - 1)
    holes = {(rows - 1, c) for c in range(1, cols - 1)}
    holes |= {(int(r), int(c)) for r, c in np.argwhere(rng.random((rows - 1, cols)) < 0.05)}
    return Grid(walls, start, goal, tuple(sorted(holes)))


class Family(NamedTuple):
    """How a family draws a grid, its step reward, and the drift kinds the benchmark places on it."""

    draw: Callable[[np.random.Generator], Grid]
    step_reward: float
    drifts: tuple[str, ...]
    description: str
    #: what entering a hole pays (the episode ends): 0 in a lake, CliffWalking's -100 at a cliff
    hole_reward: float = 0.0


FAMILIES: dict[str, Family] = {
    "loop-maze": Family(loop_maze, 0.0, ("block-short", "block-long", "goal-moved"), "15x15 maze with loops"),
    "corridor-maze": Family(
        corridor_maze, 0.0, ("corridor-closed", "block-long", "route-opened"), "15x15 corridor maze"
    ),
    "rooms": Family(open_rooms, 0.0, ("block-short", "goal-moved"), "12x12 room with obstacles"),
    "warehouse": Family(warehouse_floor, 0.0, ("block-short", "route-opened"), "17x17 warehouse floor"),
    "lake": Family(frozen_lake, 0.0, ("hole-on-route", "slip-change"), "8x8 FrozenLake-style lake"),
    "cliff": Family(cliff_world, -1.0, ("hole-on-route",), "cliff world, -1 per step, -100 into the cliff", -100.0),
}


def _rng(*keys: str | int) -> np.random.Generator:
    return np.random.default_rng([zlib.crc32(k.encode()) if isinstance(k, str) else int(k) for k in keys])


def generate(family: str, seed: int) -> World | None:
    """The world of ``family`` drawn from ``seed``; None when the draw leaves the goal unreachable."""
    if family not in FAMILIES:
        raise ValueError(f"family {family!r} is unknown; allowed: {', '.join(FAMILIES)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed={seed!r} must be an int >= 0")
    grid = FAMILIES[family].draw(_rng(family, int(seed)))
    if _distance(grid.blocked, grid.start, grid.goal) < 0:
        return None
    kind = FAMILIES[family]
    layout = layout_text(grid.walls, grid.start, grid.goal)
    return World(family, int(seed), layout, grid.holes, kind.step_reward, kind.hole_reward)


# ---------------------------------------------------------------------------------------- drifts
def _distance(blocked: np.ndarray, start: Cell, goal: Cell) -> int:
    """Shortest route length from start to goal around the blocked cells (-1: unreachable)."""
    return int(grid_distances(blocked, *start)[goal[0] * blocked.shape[1] + goal[1]])


def _cell(state: int, cols: int) -> list[int]:
    return [int(state // cols), int(state % cols)]


def detours(grid: Grid) -> list[tuple[int, int]]:
    """(state, route length with an obstacle there) for each route bottleneck whose closing keeps the goal reachable."""
    blocked = grid.blocked
    found = []
    for state in bottleneck_states(blocked, grid.start, grid.goal):
        cell = divmod(int(state), blocked.shape[1])
        blocked[cell] = True
        length = _distance(blocked, grid.start, grid.goal)
        blocked[cell] = False
        if length >= 0:
            found.append((int(state), length))
    return found


def block_short(grid: Grid, rng: np.random.Generator) -> list[dict[str, Any]] | None:
    """An obstacle on the route cell whose detour is shortest (at most 6 steps longer)."""
    best = _distance(grid.blocked, grid.start, grid.goal)
    options = [(length, state) for state, length in detours(grid) if length - best <= 6]
    if not options:
        return None
    return [{"kind": "add_obstacle", "cell": _cell(min(options)[1], grid.walls.shape[1])}]


def _longest_detour(grid: Grid) -> tuple[int, int] | None:
    """(state, length) of the bottleneck with the longest detour, if it is at least 10 steps longer."""
    best = _distance(grid.blocked, grid.start, grid.goal)
    options = [(length, state) for state, length in detours(grid) if length - best >= 10]
    return (max(options)[1], max(options)[0]) if options else None


def block_long(grid: Grid, rng: np.random.Generator) -> list[dict[str, Any]] | None:
    """An obstacle on the route cell whose detour is longest (at least 10 steps longer)."""
    found = _longest_detour(grid)
    return None if found is None else [{"kind": "add_obstacle", "cell": _cell(found[0], grid.walls.shape[1])}]


def _free_neighbours(blocked: np.ndarray, state: int) -> int:
    r, c = divmod(state, blocked.shape[1])
    cells = [(r + dr, c + dc) for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))]
    return sum(0 <= a < blocked.shape[0] and 0 <= b < blocked.shape[1] and not blocked[a, b] for a, b in cells)


def corridor_closed(grid: Grid, rng: np.random.Generator) -> list[dict[str, Any]] | None:
    """The whole corridor (consecutive route bottlenecks with two open neighbours each) around the cell with the
    longest detour closed, at least 3 cells."""
    found = _longest_detour(grid)
    if found is None:
        return None
    blocked, cols = grid.blocked, grid.walls.shape[1]
    route = [int(s) for s in bottleneck_states(blocked, grid.start, grid.goal)]
    at = route.index(found[0])

    def in_corridor(i: int) -> bool:
        return 0 <= i < len(route) and _free_neighbours(blocked, route[i]) == 2

    def adjacent(i: int, j: int) -> bool:
        (a, b), (c, d) = divmod(route[i], cols), divmod(route[j], cols)
        return abs(a - c) + abs(b - d) == 1

    low = high = at
    while in_corridor(low - 1) and adjacent(low - 1, low):
        low -= 1
    while in_corridor(high + 1) and adjacent(high, high + 1):
        high += 1
    if high - low + 1 < 3:
        return None
    return [{"kind": "add_obstacle", "cell": _cell(route[i], cols)} for i in range(low, high + 1)]


def route_opened(grid: Grid, rng: np.random.Generator) -> list[dict[str, Any]] | None:
    """The inner wall whose removal shortens the route most (by at least 2 steps: routes on a grid differ by
    an even number of steps) removed."""
    blocked = grid.blocked
    rows, cols = blocked.shape
    best = _distance(blocked, grid.start, grid.goal)
    big = rows * cols * 4
    ds = grid_distances(blocked, *grid.start).reshape(rows, cols)
    dg = grid_distances(blocked, *grid.goal).reshape(rows, cols)
    ds, dg = np.where(ds < 0, big, ds), np.where(dg < 0, big, dg)
    pad_s, pad_g = np.pad(ds, 1, constant_values=big), np.pad(dg, 1, constant_values=big)
    shifts = [(0, 1), (2, 1), (1, 0), (1, 2)]
    near_s = np.min([pad_s[a : a + rows, b : b + cols] for a, b in shifts], axis=0)
    near_g = np.min([pad_g[a : a + rows, b : b + cols] for a, b in shifts], axis=0)
    through = near_s + near_g + 2  # the shortest route entering and leaving the cell (a loop never wins)
    inner = np.zeros_like(blocked)
    inner[1:-1, 1:-1] = True
    candidates = inner & grid.walls & (through <= best - 2)
    if not candidates.any():
        return None
    cell = np.unravel_index(int(np.argmin(np.where(candidates, through, big))), (rows, cols))
    return [{"kind": "remove_obstacle", "cell": [int(cell[0]), int(cell[1])]}]


def goal_moved(grid: Grid, rng: np.random.Generator) -> list[dict[str, Any]] | None:
    """The goal moved to a random free cell at least half the route's length from it and 4 steps from the start."""
    blocked = grid.blocked
    best = _distance(blocked, grid.start, grid.goal)
    ds, dg = grid_distances(blocked, *grid.start), grid_distances(blocked, *grid.goal)
    options = np.flatnonzero((ds >= 4) & (dg >= max(best // 2, 2)))
    if options.size == 0:
        return None
    return [{"kind": "move_goal", "cell": _cell(int(rng.choice(options)), blocked.shape[1])}]


def hole_on_route(grid: Grid, rng: np.random.Generator) -> list[dict[str, Any]] | None:
    """A hole on the route bottleneck nearest the middle of the route whose detour keeps the goal reachable."""
    options = detours(grid)
    if not options:
        return None
    middle = len(bottleneck_states(grid.blocked, grid.start, grid.goal)) // 2
    route = [int(s) for s in bottleneck_states(grid.blocked, grid.start, grid.goal)]
    state = min(options, key=lambda o: abs(route.index(o[0]) - middle))[0]
    return [{"kind": "add_hole", "cell": _cell(state, grid.walls.shape[1])}]


def slip_change(grid: Grid, rng: np.random.Generator) -> list[dict[str, Any]] | None:
    """The deterministic world becomes slippery: each move slips to either side with probability 0.2 in all."""
    return [{"kind": "set_slip", "p": 0.2}]


DRIFTS: dict[str, Callable[[Grid, np.random.Generator], list[dict[str, Any]] | None]] = {
    "block-short": block_short,
    "block-long": block_long,
    "corridor-closed": corridor_closed,
    "route-opened": route_opened,
    "goal-moved": goal_moved,
    "hole-on-route": hole_on_route,
    "slip-change": slip_change,
}


def place(world: World, drift: str, gamma: float = GAMMA) -> Instance | None:
    """``drift`` placed on ``world``: None when the world has no place for it or the checks fail."""
    if drift not in DRIFTS:
        raise ValueError(f"drift {drift!r} is unknown; allowed: {', '.join(DRIFTS)}")
    changes = DRIFTS[drift](grid_of(world), _rng(world.family, world.seed, drift))
    if changes is None:
        return None
    instance = Instance(world, drift, tuple(changes))
    return instance if check_instance(instance, gamma) else None


def instances(family: str, drift: str, seeds: Sequence[int], n: int, gamma: float = GAMMA) -> list[Instance]:
    """The first ``n`` (or fewer, if the seeds run out) instances of ``family`` with ``drift`` placed, over
    ``seeds`` in order: seeds whose world has no place for the drift are skipped."""
    if family not in FAMILIES:
        raise ValueError(f"family {family!r} is unknown; allowed: {', '.join(FAMILIES)}")
    if drift not in FAMILIES[family].drifts:
        raise ValueError(f"drift {drift!r} is not placed on {family}; its drifts: {', '.join(FAMILIES[family].drifts)}")
    found: list[Instance] = []
    for seed in seeds:
        world = generate(family, seed)
        instance = None if world is None else place(world, drift, gamma)
        if instance is not None:
            found.append(instance)
            if len(found) == n:
                break
    return found


# ---------------------------------------------------------------------------------------- checks
def goal_state(instance: Instance, drifted: bool) -> int:
    env: Any = instance.make_env(drifted).unwrapped  # a GridMaze
    return env.cell_to_state(env.goal)


def check_instance(instance: Instance, gamma: float = GAMMA) -> bool:
    """Value iteration before and after the drift: an optimal route reaches the goal both times, and the old
    optimal policy is not optimal after the drift (it returns less than V*(start) of the drifted world; a
    stochastic world: more than STOCHASTIC_RTOL less)."""
    start = instance.start_state()
    solved = []
    for drifted in (False, True):
        table = exact_table(instance, drifted)
        q, v = optimal_values(table, gamma)
        if not instance.stochastic and greedy_path(
            table.next_state[..., 0], table.terminal[..., 0], q, start, q.shape[0]
        )[-1] != goal_state(instance, drifted):
            return False
        if not v[start] > 0.0:
            return False
        solved.append((q, v[start], table))
    (q_old, _, _), (_, v_new, new_table) = solved
    value = policy_values(new_table, q_old.argmax(axis=1), gamma)[start]
    rtol = STOCHASTIC_RTOL if instance.stochastic else 1e-6
    return bool(value < v_new - rtol * abs(v_new))


def exact_table(instance: Instance, drifted: bool) -> StochasticTable:
    """The world's exact dynamics as (S, A, K) outcomes (a deterministic world: K = 1)."""
    tables = instance.tables(drifted)
    if isinstance(tables, StochasticTable):
        return tables
    return from_deterministic(*tables, instance.start_state())
