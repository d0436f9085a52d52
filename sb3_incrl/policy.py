"""``TabularPolicy``: a Q-table as an SB3 policy."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy

from sb3_incrl.validation import state_indices


class TabularPolicy(BasePolicy):
    """Greedy policy over a ``(n_states, n_actions)`` Q-table.

    The table is a float64 torch buffer, so SB3's ``save`` / ``load`` and ``state_dict`` treat
    it like any network weight; :attr:`q_numpy` is a numpy view of the same memory that the
    compiled learning code writes in place (no copy, no per-step tensor op).
    """

    q_table: th.Tensor
    observation_space: spaces.Discrete
    action_space: spaces.Discrete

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

    def load_q_table(self, state_dict: Mapping[str, th.Tensor]) -> None:
        """Copy a saved table into :attr:`q_table` in place (the numpy view stays valid), checked first."""
        if set(state_dict) != {"q_table"}:
            raise ValueError(f"the policy's saved state has {sorted(state_dict)}, expected ['q_table']")
        table = state_dict["q_table"]
        if table.shape != self.q_table.shape or table.dtype != th.float64:
            raise ValueError(
                f"the saved Q-table is {table.dtype}{list(table.shape)}, expected torch.float64"
                f"{list(self.q_table.shape)} (states, actions of the saved spaces)"
            )
        if not th.isfinite(table).all():
            raise ValueError("the saved Q-table holds non-finite values")
        with th.no_grad():
            self.q_table.copy_(table)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(q_init=self.q_init)
        return data

    def forward(self, obs: th.Tensor, deterministic: bool = True) -> th.Tensor:
        return self._predict(obs, deterministic)

    def _predict(self, observation: th.Tensor, deterministic: bool = True) -> th.Tensor:
        """Greedy env actions for env observations as a tensor (e.g. an exported policy called directly):
        the same rows and offsets as :meth:`predict`, first index on ties, so that evaluation is repeatable."""
        rows = th.as_tensor(self.state_indices(observation.detach().cpu().numpy()).reshape(-1))
        return self.env_actions(self.q_table[rows].argmax(dim=1))

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray] | int,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Greedy actions straight from the numpy view (no tensor round trip)."""
        states = self.state_indices(observation)
        actions = self.q_numpy[states.reshape(-1)].argmax(axis=1)
        return self.env_actions(actions, states.shape), state

    def state_indices(self, observation: Any, what: str = "observation") -> np.ndarray:
        """Table rows of observations of the env: checked integers, minus the space's ``start``."""
        return state_indices(observation, self.observation_space, what)

    def env_actions(self, indices: np.ndarray, shape: tuple[int, ...] | None = None) -> np.ndarray:
        """Actions for the env from table columns: plus the action space's ``start``, reshaped to
        ``shape`` if given (``()``: one action, a numpy scalar)."""
        start = self.action_space.start
        actions = indices + start if start else indices
        if shape is None:
            return actions
        return actions[0] if shape == () else actions.reshape(shape)
