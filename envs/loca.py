"""The LoCA domain (van Seijen et al., NeurIPS 2020; Wan et al., ICML 2022) as a gymnasium env.

A ``height x width`` grid (4 x 25 in the papers) with a terminal on each side: moving left out
of column 0 enters the left terminal, moving right out of the last column the right one. In
the last column, moving left does nothing: a one-way passage before the right terminal, so
an agent that wanders in there can only leave by the right terminal. Task A pays 2 left and
4 right, task B 2 left and 1 right: only the reward of the right terminal changes (a local
change), yet the optimal action changes in almost every state (a global effect).

States are ``row * width + column`` and actions 0 up, 1 right, 2 down, 3 left, as in the
reference ``domain.py``. With probability ``stochasticity`` the intended action is replaced
by a uniformly random one (LoCA2 uses 0.25).

The protocol's phases differ in their task and where episodes start:

========== ====== =========================================
phase      task   episodes start in
========== ====== =========================================
train      A      every state (phase 1: pre-training)
transition B      the last column (phase 2: the local change is seen)
test       B      every state (phase 3: task B everywhere)
eval       B      ``eval_columns`` (the evaluation episodes)
========== ====== =========================================

Choose a phase with ``reset(options={"phase": ...})`` or ``set_phase`` (for a VecEnv:
``env_method("set_phase", ...)``); it holds for every later episode. The option ``task``
overrides the phase's task and ``state`` starts the episode in that state.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple, SupportsFloat

import gymnasium
import numpy as np
from gymnasium import spaces

UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3
ACTION_NAMES = ("up", "right", "down", "left")
#: each phase's task
PHASE_TASKS = {"train": "A", "transition": "B", "test": "B", "eval": "B"}
#: the reference's rewards as (left terminal, right terminal)
TASK_REWARDS = {"A": (2.0, 4.0), "B": (2.0, 1.0)}
#: the reference's grid (columns, rows)
REFERENCE_WIDTH, REFERENCE_HEIGHT = 25, 4
#: the reference's evaluation columns (LoCA; LoCA2 evaluates from every state: ``eval_columns=None``)
EVAL_COLUMNS = (10, 11, 12, 13, 14)
#: the reference's episode cap while learning
MAX_EPISODE_STEPS = 100


class LoCATable(NamedTuple):
    """The deterministic outcome of each intended action under one task, all ``(S, A)``:
    ``next_state`` (the state itself on a terminal pair), ``reward``, ``terminal`` and
    ``side`` (-1 left terminal, +1 right terminal, 0 none)."""

    next_state: np.ndarray
    reward: np.ndarray
    terminal: np.ndarray
    side: np.ndarray


def check_size(name: str, value: Any, least: int) -> int:
    """``value`` as an int, or a ValueError naming ``name`` and ``value`` unless it is an integer >= ``least``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
        raise ValueError(f"{name}={value!r} must be an integer >= {least}")
    return int(value)


def _check_rewards(task: str, rewards: Any) -> tuple[float, float]:
    try:
        left, right = (float(r) for r in rewards)
    except (TypeError, ValueError):
        raise ValueError(f"rewards of task {task}={rewards!r} must be two numbers (left, right)") from None
    if not (np.isfinite(left) and np.isfinite(right)):
        raise ValueError(f"rewards of task {task}={rewards!r} must be finite")
    return left, right


def check_columns(name: str, columns: Any, width: int) -> tuple[int, ...] | None:
    """``None`` (every column) or a non-empty tuple of columns in ``0..width-1``."""
    if columns is None:
        return None
    cols = tuple(columns)
    if not cols or any(isinstance(c, bool) or not isinstance(c, (int, np.integer)) or not 0 <= c < width for c in cols):
        raise ValueError(f"{name}={columns!r} must be None (every column) or columns in 0..{width - 1}")
    return tuple(int(c) for c in cols)


def middle_columns(width: int) -> tuple[int, ...]:
    """The reference's evaluation band at any width: columns ``2 * width // 5`` to ``3 * width // 5 - 1``
    (10-14 of 25, the middle fifth), at least one column."""
    width = check_size("width", width, 2)
    start = 2 * width // 5
    return tuple(range(start, max(3 * width // 5, start + 1)))


def loca_table(width: int, height: int, rewards: tuple[float, float]) -> LoCATable:
    """The grid's deterministic dynamics with (left, right) terminal ``rewards`` (the reference's ``_take_det_action``)."""
    n = width * height
    state = np.arange(n)
    row, col = state // width, state % width
    next_row = np.stack([np.maximum(row - 1, 0), row, np.minimum(row + 1, height - 1), row], axis=1)
    # right moves one column (the last column's right move is the terminal); left stays in the last column
    next_col = np.stack([col, np.minimum(col + 1, width - 1), col, np.where(col == width - 1, col, col - 1)], axis=1)
    side = np.zeros((n, 4), np.int64)
    side[col == width - 1, RIGHT] = 1
    side[col == 0, LEFT] = -1
    terminal = side != 0
    next_state = np.where(terminal, state[:, None], next_row * width + np.maximum(next_col, 0))
    reward = np.where(side < 0, rewards[0], np.where(side > 0, rewards[1], 0.0))
    return LoCATable(next_state.astype(np.int64), reward.astype(np.float64), terminal, side)


class LoCA(gymnasium.Env):
    """The LoCA grid: two terminals, a one-way passage before the right one, task A or B.

    :param width: columns (25 in the papers).
    :param height: rows (4).
    :param rewards_a: task A's (left, right) terminal rewards; (2, 4) in the papers.
    :param rewards_b: task B's (left, right) terminal rewards; (2, 1).
    :param stochasticity: probability in [0, 1] that a uniformly random action replaces the
        intended one (0 in LoCA, 0.25 in LoCA2).
    :param eval_columns: the columns evaluation episodes start in (10-14 in LoCA; None: every column, as LoCA2).
    :param transition_columns: the columns phase 2 starts in (None: the last column, as both papers).
    :param phase: the phase the env starts in (see the module's table).
    :param render_mode: ``"ansi"`` or None.
    """

    metadata = {"render_modes": ["ansi"]}

    def __init__(
        self,
        width: int = 25,
        height: int = 4,
        rewards_a: Sequence[float] = TASK_REWARDS["A"],
        rewards_b: Sequence[float] = TASK_REWARDS["B"],
        stochasticity: float = 0.0,
        eval_columns: Sequence[int] | None = EVAL_COLUMNS,
        transition_columns: Sequence[int] | None = None,
        phase: str = "train",
        render_mode: str | None = None,
    ) -> None:
        self.width = check_size("width", width, 2)
        self.height = check_size("height", height, 1)
        if isinstance(stochasticity, bool) or not isinstance(stochasticity, (int, float, np.number)):
            raise ValueError(f"stochasticity={stochasticity!r} must be a probability in [0, 1]")
        if not 0.0 <= float(stochasticity) <= 1.0:
            raise ValueError(f"stochasticity={stochasticity!r} must be a probability in [0, 1]")
        if render_mode not in (None, "ansi"):
            raise ValueError(f"render_mode={render_mode!r}; allowed: None, 'ansi'")
        self.stochasticity = float(stochasticity)
        self.render_mode = render_mode
        self.rewards = {"A": _check_rewards("A", rewards_a), "B": _check_rewards("B", rewards_b)}
        self._tables = {task: loca_table(self.width, self.height, r) for task, r in self.rewards.items()}
        last = (self.width - 1,)
        self.phase_columns: dict[str, tuple[int, ...] | None] = {
            "train": None,
            "transition": check_columns("transition_columns", transition_columns, self.width) or last,
            "test": None,
            "eval": check_columns("eval_columns", eval_columns, self.width),
        }
        self.observation_space = spaces.Discrete(self.width * self.height)
        self.action_space = spaces.Discrete(4)
        self.phase = "train"
        self.task = "A"
        self.set_phase(phase)
        self._state: int | None = None

    # ------------------------------------------------------------------ phases and tables
    def set_phase(self, phase: str, task: str | None = None) -> None:
        """Every later episode follows ``phase``'s start distribution and task (or ``task``, "A" or "B")."""
        if phase not in PHASE_TASKS:
            raise ValueError(f"phase={phase!r} is unknown; allowed: {sorted(PHASE_TASKS)}")
        task = PHASE_TASKS[phase] if task is None else task
        if task not in TASK_REWARDS:
            raise ValueError(f"task={task!r} is unknown; allowed: 'A', 'B'")
        self.phase, self.task = phase, task

    def start_states(self, phase: str | None = None) -> np.ndarray:
        """The states an episode of ``phase`` (default: the current one) starts in, uniformly."""
        phase = self.phase if phase is None else phase
        if phase not in PHASE_TASKS:
            raise ValueError(f"phase={phase!r} is unknown; allowed: {sorted(PHASE_TASKS)}")
        columns = self.phase_columns[phase]
        if columns is None:
            return np.arange(self.width * self.height)
        return np.array([row * self.width + col for col in columns for row in range(self.height)])

    def table(self, task: str | None = None) -> LoCATable:
        """Copies of the deterministic outcome of each intended action under ``task`` (default: the current one)."""
        task = self.task if task is None else task
        if task not in self._tables:
            raise ValueError(f"task={task!r} is unknown; allowed: 'A', 'B'")
        return LoCATable(*(array.copy() for array in self._tables[task]))

    def transition_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(next_state, reward, terminal) of the current task (the intended action's outcome)."""
        table = self.table()
        return table.next_state, table.reward, table.terminal

    def outcome_probabilities(self) -> np.ndarray:
        """float64 ``(A, A)``: the probability that intended action a (row) is carried out as b (column)."""
        p = self.stochasticity
        return np.full((4, 4), p / 4) + np.eye(4) * (1.0 - p)

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        """A new episode; options ``phase`` and ``task`` (kept for later episodes) and ``state`` (this episode's start)."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"phase", "task", "state"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; allowed: 'phase', 'task', 'state'")
        if "phase" in options or "task" in options:
            self.set_phase(options.get("phase", self.phase), options.get("task"))
        if "state" in options:
            state = options["state"]
            if not self.observation_space.contains(state) or isinstance(state, bool):
                raise ValueError(f"state={state!r} is not a state in 0..{self.width * self.height - 1}")
            self._state = int(state)
        else:
            starts = self.start_states()
            self._state = int(starts[self.np_random.integers(starts.size)])
        return self._state, {}

    def step(self, action: int) -> tuple[int, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        if not (isinstance(action, (int, np.integer)) and 0 <= action < 4):  # spaces.Discrete.contains costs more
            raise ValueError(f"action {action!r} is not in 0..3 ({', '.join(ACTION_NAMES)})")
        if self.stochasticity > 0.0 and self.np_random.random() < self.stochasticity:
            action = int(self.np_random.integers(4))
        table = self._tables[self.task]
        s = self._state
        terminated = bool(table.terminal[s, action])
        info = {"terminal": ("left" if table.side[s, action] < 0 else "right")} if terminated else {}
        self._state = int(table.next_state[s, action])
        return self._state, float(table.reward[s, action]), terminated, False, info

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        cells = np.full((self.height, self.width), ".")
        if self._state is not None:
            cells[self._state // self.width, self._state % self.width] = "A"
        left, right = self.rewards[self.task]
        return "\n".join(f"{left:g}|" + "".join(row) + f"|{right:g}" for row in cells) + "\n"


def register() -> None:
    """Register ``sb3_incrl/LoCA-v0`` (episodes cut at 100 steps, as the reference's learning phases)."""
    if "sb3_incrl/LoCA-v0" not in gymnasium.registry:
        gymnasium.register(
            id="sb3_incrl/LoCA-v0", entry_point="sb3_incrl.envs.loca:LoCA", max_episode_steps=MAX_EPISODE_STEPS
        )
