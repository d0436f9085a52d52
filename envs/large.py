"""Generated large grid worlds (up to 1000 x 1000 cells) and a well-learned start without pre-training.

``sb3_incrl/LargeGrid-v0`` takes ``size`` (the grid is size x size cells, walls included)
and ``seed``, and ``kind``:

- ``"warehouse"``: a floor of storage shelves two cells deep, one-cell aisles between the
  shelf rows and a cross aisle every 11 columns; the seed opens ``gap`` of the shelf cells
  (gaps robots can pass), so that routes are not all Manhattan-equal.
- ``"maze"``: a binary-tree maze (every cell opens north or east, so every cell is reachable)
  whose seed then knocks down a fraction ``loops`` of the remaining inner walls: a maze with
  loops, where a blocked corridor has a real detour.

The warehouse's start is its top-left free cell and its goal the bottom-right one, the maze's
start its bottom-left room and its goal the top-right one; rewards follow
:class:`~sb3_incrl.envs.grid_maze.GridMaze` (+100 goal, -100 bump, 0 otherwise), whose drifts
(``add_obstacle``, ``remove_obstacle``, ...) apply, plus :meth:`LargeGrid.close_segment`
(a run of cells closed at once: a closed aisle segment). Layouts and tables are built with
whole-array numpy operations, never a Python loop over cells.

Starting well-learned without millions of episodes: :func:`solve_table` gives the optimal Q
of the true table (value iteration, compiled, Gauss-Seidel in backward breadth-first order
from the terminal pairs) and :func:`model_of_table` a recorded model of every pair the agent
can take (each pair seen once, as if pre-training had visited every reachable pair). That is
what a long pre-training converges to; it is not what a finite one records.
"""

from __future__ import annotations

import weakref
from typing import Any, SupportsFloat

import numba as nb
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from sb3_incrl.core.model import ModelArrays
from sb3_incrl.core.table import TransitionTable, transition_table
from sb3_incrl.envs.grid_maze import ACTION_NAMES, Cell, GridMaze, check_render_mode, grid_table

KINDS = ("warehouse", "maze")
MAX_SIZE = 1000
#: spacing of the warehouse's cross aisles and shelf rows (two shelf rows, one aisle row)
AISLE_EVERY_COLS, AISLE_EVERY_ROWS = 11, 3


def warehouse_walls(size: int, rng: np.random.Generator, gap: float) -> np.ndarray:
    """Border, shelves two rows deep between aisle rows, a cross aisle every 11 columns; ``gap`` of shelves open.

    Every open shelf cell touches an aisle row; below the last aisle row is wall, so the goal
    (the last free cell) is that row's right end.
    """
    r, c = np.ogrid[:size, :size]
    walls = (r % AISLE_EVERY_ROWS != 1) & (c % AISLE_EVERY_COLS != 1)
    walls &= rng.random((size, size)) >= gap
    last_aisle = 1 + (size - 3) // AISLE_EVERY_ROWS * AISLE_EVERY_ROWS
    walls[last_aisle + 1 :, :] = True
    walls[[0, -1], :] = True
    walls[:, [0, -1]] = True
    return walls


def maze_walls(size: int, rng: np.random.Generator, loops: float) -> np.ndarray:
    """A binary-tree maze on the odd cells (each opens north or east), then ``loops`` of the inner walls removed."""
    n = (size - 1) // 2  # rooms per side, at odd coordinates 1, 3, ..., 2n - 1
    walls = np.ones((size, size), np.bool_)
    rooms = np.arange(n) * 2 + 1
    walls[np.ix_(rooms, rooms)] = False
    north = rng.random((n, n)) < 0.5
    north[0, :] = False  # the top row can only open east
    north[:, -1] = True  # the right column can only open north
    north[0, -1] = False  # the top-right room opens neither way
    ri, ci = np.nonzero(north)
    walls[rooms[ri] - 1, rooms[ci]] = False
    ri, ci = np.nonzero(~north)
    east = ci < n - 1
    walls[rooms[ri[east]], rooms[ci[east]] + 1] = False
    inner = np.zeros((size, size), np.bool_)
    inner[1 : 2 * n, 1 : 2 * n] = True
    r, c = np.ogrid[:size, :size]
    between_rooms = inner & ((r % 2 == 1) ^ (c % 2 == 1))  # a wall cell separating two rooms
    walls &= ~(between_rooms & (rng.random((size, size)) < loops))
    return walls


def corner_cells(walls: np.ndarray, kind: str) -> tuple[Cell, Cell]:
    """(start, goal): warehouse: the first and the last free cell in row-major order; maze: the bottom-left and the
    top-right room (a binary-tree maze's routes to its top-right corner wind through the whole maze, whereas
    between the other two corners they run along its open top row and right column)."""
    free = np.flatnonzero(~walls.ravel())
    cols = walls.shape[1]
    if kind == "maze":
        last_room = 2 * ((cols - 1) // 2) - 1
        return (last_room, 1), (1, last_room)
    return divmod(int(free[0]), cols), divmod(int(free[-1]), cols)


class LargeGrid(GridMaze):
    """A generated ``size`` x ``size`` grid world; the dynamics are arrays (no per-cell Python objects).

    :param size: cells per side, 5..1000 (border walls included).
    :param seed: the layout's seed (the same seed, the same floor).
    :param kind: ``"warehouse"`` or ``"maze"``.
    :param gap: warehouse: fraction of shelf cells left open, in [0, 1).
    :param loops: maze: fraction of the inner walls between rooms knocked down, in [0, 1].
    """

    drift_kinds = ("add_obstacle", "remove_obstacle", "move_goal", "set_layout", "close_segment")

    def __init__(
        self,
        size: int = 100,
        seed: int = 0,
        kind: str = "warehouse",
        gap: float = 0.05,
        loops: float = 0.1,
        goal_reward: float = 100.0,
        wall_reward: float = -100.0,
        step_reward: float = 0.0,
        render_mode: str | None = None,
    ) -> None:
        if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not 5 <= size <= MAX_SIZE:
            raise ValueError(f"size={size!r} must be an integer in 5..{MAX_SIZE}")
        if kind not in KINDS:
            raise ValueError(f"kind={kind!r} is not one of {KINDS}")
        if not 0.0 <= gap < 1.0:
            raise ValueError(f"gap={gap!r} must be in [0, 1)")
        if not 0.0 <= loops <= 1.0:
            raise ValueError(f"loops={loops!r} must be in [0, 1]")
        self.render_mode = check_render_mode(render_mode, self.metadata["render_modes"])
        self.goal_reward, self.wall_reward, self.step_reward = (
            float(goal_reward),
            float(wall_reward),
            float(step_reward),
        )
        rng = np.random.default_rng(seed)
        walls = warehouse_walls(size, rng, gap) if kind == "warehouse" else maze_walls(size, rng, loops)
        self.kind = kind
        self.rows = self.cols = int(size)
        self.observation_space = spaces.Discrete(self.rows * self.cols)
        self.action_space = spaces.Discrete(len(ACTION_NAMES))
        self._agent = None
        self._slip, self._holes, self._doors = 0.0, set(), {}  # GridMaze's other drift kinds stay off here
        self._set(walls, *corner_cells(walls, kind))

    def _set(self, walls: np.ndarray, start: Cell, goal: Cell) -> None:
        """Install a layout; the table stays numpy arrays (a million cells as Python lists would cost GBs).

        A drift that keeps the goal rebuilds only the rows around the cells it changed: in the
        arrays themselves when no :meth:`table` of them is alive, else on copies (that table
        keeps the dynamics of when it was taken).
        """
        previous = getattr(self, "_walls", None)
        if previous is not None and goal == self._goal:
            changed = np.argwhere(previous != walls)
            tables = (self._next_state, self._reward, self._terminal)
            if any(view() is not None for view in self._views):
                tables = tuple(array.copy() for array in tables)
            for row, col in changed:
                self._rebuild_around(walls, goal, tables, int(row), int(col))
        else:
            tables = grid_table(walls, goal, self.goal_reward, self.wall_reward, self.step_reward)
        self._walls, self._start, self._goal = walls, start, goal
        self._next_state, self._reward, self._terminal = tables
        self._views: list[weakref.ref] = []

    def _rebuild_around(self, walls: np.ndarray, goal: Cell, tables: tuple, row: int, col: int) -> None:
        """Rows of the cells within one step of (row, col), from ``grid_table`` of a window around them.

        The window reaches 3 cells beyond those rows, so their moves never see its edge, and
        the goal is given as the window's corner when it lies outside (no row within reach of
        the changed cell can enter that corner).
        """
        top, left = max(row - 4, 0), max(col - 4, 0)
        window = walls[top : row + 5, left : col + 5]
        inside_goal = top <= goal[0] < top + window.shape[0] and left <= goal[1] < left + window.shape[1]
        local_goal = (goal[0] - top, goal[1] - left) if inside_goal else (0, 0)
        local = grid_table(window, local_goal, self.goal_reward, self.wall_reward, self.step_reward)
        w_rows, w_cols = window.shape
        for r, c in ((row, col), (row - 1, col), (row + 1, col), (row, col - 1), (row, col + 1)):
            if 0 <= r < self.rows and 0 <= c < self.cols:
                here = (r - top) * w_cols + (c - left)
                lr, lc = np.divmod(local[0][here], w_cols)
                tables[0][r * self.cols + c] = (lr + top) * self.cols + lc + left
                tables[1][r * self.cols + c] = local[1][here]
                tables[2][r * self.cols + c] = local[2][here]

    def table(self) -> TransitionTable:
        """The current dynamics as a :class:`~sb3_incrl.core.table.TransitionTable` of read-only views, not copies.

        While such a view (or any view of one) is alive, a drift writes new arrays and never
        these, so the views stay the table of the moment they were taken; with none alive, a
        drift writes the arrays in place (at 10^6 cells a copy is 68 MB).
        """
        views = [_read_only_view(array) for array in (self._next_state, self._reward, self._terminal)]
        self._views = [view for view in self._views if view() is not None] + [weakref.ref(view) for view in views]
        next_state, reward, terminal = views
        return transition_table(next_state, reward, terminal, self.cell_to_state(self._start))

    def __getstate__(self) -> dict[str, Any]:
        """Copied and pickled without the weak references to live tables (a copy's arrays are its own; they
        cannot be pickled)."""
        return {**self.__dict__, "_views": []}

    def close_segment(self, cell: Any, length: int, direction: str = "right") -> None:
        """Close ``length`` cells from ``cell`` going ``direction`` ("right" or "down"); walls on the way stay."""
        row, col = self._cell(cell, "close_segment")
        if direction not in ("right", "down"):
            raise ValueError(f"close_segment: direction={direction!r} must be 'right' or 'down'")
        if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or length < 1:
            raise ValueError(f"close_segment: length={length!r} must be an integer >= 1")
        cells = [(row, col + i) if direction == "right" else (row + i, col) for i in range(int(length))]
        for closed in cells:
            self._cell(closed, "close_segment")
            if closed in (self._start, self._goal):
                raise ValueError(f"close_segment: cell {closed} is the start or the goal; pick another segment")
        walls = self._walls.copy()
        for closed in cells:
            walls[closed] = True
        self._set(walls, self._start, self._goal)

    def _unsupported(self, *args: Any, **kwargs: Any) -> None:
        raise ValueError(
            f"LargeGrid supports the drift kinds {self.drift_kinds}; slips, holes and doors are GridMaze's"
        )

    set_slip = add_hole = add_door = _unsupported

    def step(self, action: int) -> tuple[int, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._agent is None:
            raise ResetNeeded("call reset() before step()")
        if not 0 <= action < 4:
            raise ValueError(f"action {action!r} is not in 0..3 ({', '.join(ACTION_NAMES)})")
        s = self._agent
        self._agent = int(self._next_state[s, action])
        return self._agent, float(self._reward[s, action]), bool(self._terminal[s, action]), False, {}


def _read_only_view(array: np.ndarray) -> np.ndarray:
    """A read-only view of ``array`` that every view of it keeps alive: its base is a memoryview (``array.data``),
    where numpy stops collapsing a view's base to the array that owns the data, so a slice or reshape of it has
    it as base and a weak reference to it tells whether anything still reads the array through a table."""
    view = np.asarray(array.data)
    view.flags.writeable = False
    return view


@nb.njit(cache=True)
def _decision_states(next_state: np.ndarray, terminal: np.ndarray, start: int) -> np.ndarray:
    """States reached from ``start`` through transitions that do not end the episode (where the agent acts)."""
    n_states, n_actions = next_state.shape
    seen = np.zeros(n_states, np.bool_)
    queue = np.empty(n_states, np.int64)
    seen[start] = True
    queue[0] = start
    head, tail = 0, 1
    while head < tail:
        s = queue[head]
        head += 1
        for a in range(n_actions):
            x = next_state[s, a]
            if not terminal[s, a] and not seen[x]:
                seen[x] = True
                queue[tail] = x
                tail += 1
    return seen


def model_of_table(table: TransitionTable) -> ModelArrays:
    """A recorded model holding every pair of every state the agent can act in, each seen once (one slot)."""
    acting = _decision_states(table.next_state, table.terminal, table.start)
    shape = table.next_state.shape
    seen = np.broadcast_to(acting[:, None], shape)
    return ModelArrays(
        count=seen.astype(np.int64),
        reward_sum=np.where(seen, table.reward, 0.0),
        reward_last=np.where(seen, table.reward, 0.0),
        successor=np.where(seen, table.next_state, -1)[:, :, None],
        successor_count=seen.astype(np.int64)[:, :, None],
        successor_terminal=(seen & table.terminal)[:, :, None],
    )


@nb.njit(cache=True)
def _backward_order(next_state: np.ndarray, terminal: np.ndarray) -> np.ndarray:
    """States by breadth-first distance backwards from the pairs that end an episode (others after)."""
    n_states, n_actions = next_state.shape
    indptr = np.zeros(n_states + 1, np.int64)
    for s in range(n_states):
        for a in range(n_actions):
            indptr[next_state[s, a] + 1] += 1
    for x in range(n_states):
        indptr[x + 1] += indptr[x]
    fill = indptr[:-1].copy()
    preds = np.empty(indptr[-1], np.int64)
    for s in range(n_states):
        for a in range(n_actions):
            preds[fill[next_state[s, a]]] = s
            fill[next_state[s, a]] += 1
    order = np.empty(n_states, np.int64)
    placed = np.zeros(n_states, np.bool_)
    tail = 0
    for s in range(n_states):
        for a in range(n_actions):
            if terminal[s, a] and not placed[s]:
                placed[s] = True
                order[tail] = s
                tail += 1
    head = 0
    while head < tail:
        x = order[head]
        head += 1
        for j in range(indptr[x], indptr[x + 1]):
            p = preds[j]
            if not placed[p]:
                placed[p] = True
                order[tail] = p
                tail += 1
    for s in range(n_states):
        if not placed[s]:
            order[tail] = s
            tail += 1
    return order


@nb.njit(cache=True)
def _gauss_seidel(next_state, reward, terminal, gamma, theta, max_sweeps, order, q, v):
    n_actions = next_state.shape[1]
    for sweep in range(max_sweeps):
        delta = 0.0
        for s in order:
            best = -np.inf
            for a in range(n_actions):
                value = reward[s, a]
                if not terminal[s, a]:
                    value += gamma * v[next_state[s, a]]
                q[s, a] = value
                best = max(best, value)
            delta = max(delta, abs(best - v[s]))
            v[s] = best
        if delta < theta:
            return sweep + 1
    return -1


def solve_table(
    table: TransitionTable, gamma: float, theta: float = 1e-10, max_sweeps: int = 100_000
) -> tuple[np.ndarray, np.ndarray]:
    """Optimal ``(Q[S, A], V[S])`` of a deterministic table: value iteration, Gauss-Seidel, compiled.

    Sweeping states in backward breadth-first order from the terminal pairs makes a
    shortest-route world converge in a handful of sweeps instead of one per step of its
    longest route (the synchronous :func:`~sb3_incrl.envs.tables.value_iteration`). Stops when
    no V changes by ``theta`` or more; raises RuntimeError after ``max_sweeps``.
    """
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma={gamma!r} must be in [0, 1)")
    n_states, n_actions = table.next_state.shape
    q = np.zeros((n_states, n_actions))
    v = np.zeros(n_states)
    order = _backward_order(table.next_state, table.terminal)
    if (
        _gauss_seidel(
            table.next_state, table.reward, table.terminal, float(gamma), float(theta), int(max_sweeps), order, q, v
        )
        < 0
    ):
        raise RuntimeError(f"solve_table did not converge in {max_sweeps} sweeps")
    return q, v


@nb.njit(cache=True)
def grid_distances(walls: np.ndarray, row: int, col: int) -> np.ndarray:
    """Steps from (row, col) to every free cell by 4-neighbour moves (-1: unreachable); moves are symmetric on a grid."""
    rows, cols = walls.shape
    dist = np.full(rows * cols, -1, np.int64)
    queue = np.empty(rows * cols, np.int64)
    dist[row * cols + col] = 0
    queue[0] = row * cols + col
    head, tail = 0, 1
    while head < tail:
        s = queue[head]
        head += 1
        r, c = s // cols, s % cols
        for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nr, nc = r + dr, c + dc
            if 0 <= nr < rows and 0 <= nc < cols and not walls[nr, nc] and dist[nr * cols + nc] < 0:
                dist[nr * cols + nc] = dist[s] + 1
                queue[tail] = nr * cols + nc
                tail += 1
    return dist


def route_bottlenecks(env: LargeGrid) -> np.ndarray:
    """States every shortest route from the start to the goal passes (an obstacle there makes the route longer);
    ordered by distance from the start, the start and goal left out (:func:`bottleneck_states` of its walls)."""
    return bottleneck_states(np.asarray(env.walls), env.start, env.goal)


def bottleneck_states(blocked: np.ndarray, start: Cell, goal: Cell) -> np.ndarray:
    """States (``row * cols + col``) every shortest route from ``start`` to ``goal`` around the ``blocked`` cells passes.

    A cell is on a shortest route when its distances from the start and to the goal add up to
    the optimum; it is a bottleneck when it is the only such cell at its distance from the
    start. Ordered by distance from the start; the start and goal are left out.
    """
    from_start = grid_distances(blocked, *start)
    to_goal = grid_distances(blocked, *goal)
    best = from_start[goal[0] * blocked.shape[1] + goal[1]]
    on_route = np.flatnonzero((from_start >= 0) & (to_goal >= 0) & (from_start + to_goal == best))
    depth = from_start[on_route]
    unique = np.bincount(depth, minlength=best + 1)[depth] == 1
    cells = on_route[unique & (depth > 0) & (depth < best)]
    return cells[np.argsort(from_start[cells])]


def detour_cell(env: LargeGrid) -> Cell:
    """The route bottleneck nearest the middle of the route whose closing leaves the goal reachable: an obstacle
    there forces a real detour (tried outwards from the middle, one breadth-first search per candidate)."""
    cells = route_bottlenecks(env)
    walls = np.asarray(env.walls).copy()
    middle = cells.size // 2
    for i in sorted(range(cells.size), key=lambda i: abs(i - middle)):
        cell = env.state_to_cell(int(cells[i]))
        walls[cell] = True
        reachable = grid_distances(walls, *env.start)[env.cell_to_state(env.goal)] >= 0
        walls[cell] = False
        if reachable:
            return cell
    raise ValueError("every bottleneck of the route is a cut: no obstacle on it leaves the goal reachable")
