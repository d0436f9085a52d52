"""A deterministic world as arrays: what the compiled drivers (learning, detection, planning) step.

One small NamedTuple instead of four positional arguments, so that a call can never swap
``start`` with an episode cap or ``reward`` with ``terminal``; numba passes it like
:class:`~sb3_incrl.core.model.ModelArrays`. ``transition_table()`` of the project's envs
gives the first three arrays.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class TransitionTable(NamedTuple):
    """``next_state[s, a]`` (int64), ``reward[s, a]`` (float64), ``terminal[s, a]`` (bool), all ``(S, A)``;
    ``start`` the state every episode starts from."""

    next_state: np.ndarray
    reward: np.ndarray
    terminal: np.ndarray
    start: int


def transition_table(next_state: np.ndarray, reward: np.ndarray, terminal: np.ndarray, start: int) -> TransitionTable:
    """Check shapes, types and ranges once, at the boundary, so that the kernels can trust the table."""
    next_state = np.ascontiguousarray(next_state, dtype=np.int64)
    reward = np.ascontiguousarray(reward, dtype=np.float64)
    terminal = np.ascontiguousarray(terminal, dtype=np.bool_)
    if next_state.ndim != 2 or reward.shape != next_state.shape or terminal.shape != next_state.shape:
        raise ValueError(
            f"next_state, reward and terminal must share one (states, actions) shape; got "
            f"{next_state.shape}, {reward.shape}, {terminal.shape}"
        )
    n_states = next_state.shape[0]
    if next_state.size and (next_state.min() < 0 or next_state.max() >= n_states):
        raise ValueError(
            f"next_state holds states outside [0, {n_states}): min {next_state.min()}, max {next_state.max()}"
        )
    if not np.all(np.isfinite(reward)):
        bad = np.argwhere(~np.isfinite(reward))[0]
        raise ValueError(f"reward[{bad[0]}, {bad[1]}] = {reward[tuple(bad)]} is not finite")
    start = int(start)
    if not 0 <= start < n_states:
        raise ValueError(f"start={start} is outside the state range [0, {n_states})")
    return TransitionTable(next_state, reward, terminal, start)
