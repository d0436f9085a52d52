"""Drift kinds for gymnasium's own grids (FrozenLake-v1, CliffWalking-v1), for DriftSchedule.

gymnasium's toy-text envs keep their dynamics in a table ``P[s][a] = [(p, s', r, terminated)]``
and have no drift methods. :class:`ToyTextDrifts` adds them: it goes *under*
:class:`~sb3_incrl.envs.drift.DriftSchedule` (``env_wrapper: [sb3_incrl.envs.toy_text.ToyTextDrifts,
sb3_incrl.envs.drift.DriftSchedule: {...}]``) and is the env DriftSchedule changes and
IncrementalAdapt's detector copies: its ``unwrapped`` is itself.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium
import numpy as np
from sb3_incrl.envs.grid_maze import check_cell


class ToyTextDrifts(gymnasium.Wrapper):
    """Give FrozenLake the ``add_hole`` and ``set_slip`` drift kinds and CliffWalking ``add_cliff``."""

    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env)
        inner = env.unwrapped
        if hasattr(inner, "desc") and hasattr(inner, "P"):
            self.drift_kinds: tuple[str, ...] = ("add_hole", "set_slip")
        elif hasattr(inner, "_cliff") and hasattr(inner, "_calculate_transition_prob"):
            self.drift_kinds = ("add_cliff",)
        else:
            raise ValueError(
                f"ToyTextDrifts works with gymnasium's FrozenLake and CliffWalking envs, got {type(inner).__name__}"
            )

    @property
    def unwrapped(self) -> gymnasium.Env:
        """Itself: DriftSchedule calls the drift kinds on ``unwrapped``, IncrementalAdapt copies it."""
        return self

    def __deepcopy__(self, memo: dict[int, Any]) -> ToyTextDrifts:
        """A copy of the toy-text env alone: the wrappers below it (Monitor holds a file) stay out."""
        return ToyTextDrifts(copy.deepcopy(self.env.unwrapped, memo))

    def add_hole(self, cell: Any, reward: float | None = None) -> None:
        """FrozenLake: a frozen cell becomes a hole (the episode ends there with ``reward``).

        ``reward`` defaults to the lowest reward of the env's ``reward_schedule``: the hole
        reward of any schedule that punishes holes. With the default schedule (1, 0, 0) a
        hole pays as much as ice, so no reward changes and IncrementalAdapt cannot see the
        drift: give the env ``reward_schedule: [1, -1, 0]``.
        """
        lake: Any = self.env.unwrapped  # gymnasium's FrozenLakeEnv (its attributes carry no types)
        row, col = check_cell(cell, lake.nrow, lake.ncol, "add_hole")
        if lake.desc[row, col] != b"F":
            raise ValueError(
                f"add_hole: cell ({row}, {col}) is {lake.desc[row, col].decode()!r}; pick a frozen 'F' cell"
            )
        reward = float(min(lake.reward_range)) if reward is None else float(reward)
        hole = row * lake.ncol + col
        lake.desc[row, col] = b"H"
        for s, actions in lake.P.items():
            for a, outcomes in actions.items():
                if s == hole:
                    actions[a] = [(1.0, hole, 0, True)]
                else:
                    actions[a] = [(p, s2, reward, True) if s2 == hole else (p, s2, r, t) for p, s2, r, t in outcomes]

    def set_slip(self, p: float) -> None:
        """FrozenLake: move as intended with probability 1 - p, to each side of it with p / 2
        (gymnasium's ``is_slippery`` is p = 2/3); p = 0 makes the lake deterministic."""
        if isinstance(p, bool) or not isinstance(p, (int, float, np.integer, np.floating)) or not 0.0 <= p <= 1.0:
            raise ValueError(f"set_slip: p={p!r} must be a probability in [0, 1]")
        lake: Any = self.env.unwrapped  # as in add_hole
        n_actions = lake.action_space.n
        for s, actions in lake.P.items():
            # the outcome of moving in each direction: the only entry, or the middle one of a slippery row
            intended = {b: outcomes[len(outcomes) // 2][1:] for b, outcomes in actions.items()}
            if all(len(outcomes) == 1 and outcomes[0][1] == s and outcomes[0][3] for outcomes in actions.values()):
                continue  # a hole or the goal: absorbing
            for a in actions:
                sides = [((a - 1) % n_actions, p / 2), (a, 1.0 - p), ((a + 1) % n_actions, p / 2)]
                actions[a] = [(prob, *intended[b]) for b, prob in sides if prob > 0.0]

    def add_cliff(self, cell: Any) -> None:
        """CliffWalking: a cell becomes cliff (-100 and back to the start, as the others)."""
        walk: Any = self.env.unwrapped  # gymnasium's CliffWalkingEnv (its attributes carry no types)
        rows, cols = walk.shape
        row, col = check_cell(cell, rows, cols, "add_cliff")
        state = row * cols + col
        if walk._cliff[row, col] or state in (walk.start_state_index, walk.nS - 1):
            raise ValueError(f"add_cliff: cell ({row}, {col}) is already cliff, the start or the goal; pick another")
        walk._cliff[row, col] = True
        for s in range(walk.nS):
            position = np.unravel_index(s, walk.shape)
            walk.P[s] = {a: walk._calculate_transition_prob(position, a) for a in range(walk.nA)}
