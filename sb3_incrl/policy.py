"""``TabularPolicy``: a Q-table as an SB3 policy."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy


class TabularPolicy(BasePolicy):
    """Greedy policy over a ``(n_states, n_actions)`` Q-table.

    The table is a float64 torch buffer, so SB3's ``save`` / ``load`` and ``state_dict`` treat
    it like any network weight; :attr:`q_numpy` is a numpy view of the same memory that the
    compiled learning code writes in place (no copy, no per-step tensor op).
    """

    q_table: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Discrete,
        action_space: spaces.Discrete,
        lr_schedule: Any = None,
        q_init: float = 0.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(observation_space, action_space, **kwargs)
        self.q_init = float(q_init)
        table = th.full((int(observation_space.n), int(action_space.n)), self.q_init, dtype=th.float64)
        self.register_buffer("q_table", table)
        self._q_view = table.numpy()

    @property
    def q_numpy(self) -> np.ndarray:
        """Numpy view sharing memory with :attr:`q_table` (``load_state_dict`` copies in place)."""
        return self._q_view

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(q_init=self.q_init)
        return data

    def forward(self, obs: th.Tensor, deterministic: bool = True) -> th.Tensor:
        return self._predict(obs, deterministic)

    def _predict(self, observation: th.Tensor, deterministic: bool = True) -> th.Tensor:
        """Greedy actions (first index on ties, so that evaluation is repeatable)."""
        return self.q_table[observation.long().reshape(-1)].argmax(dim=1)

    def predict(
        self,
        observation: np.ndarray | int,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Greedy actions straight from the numpy view (no tensor round trip)."""
        obs = np.asarray(observation, dtype=np.int64)
        actions = self.q_numpy[obs.reshape(-1)].argmax(axis=1)
        if obs.ndim == 0:
            return actions[0], state
        return actions.reshape(obs.shape), state
