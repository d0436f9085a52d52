"""``EnvModel``: the environment model E(S, A, R, P) that ``TabularQ`` records while it learns."""

from __future__ import annotations

import numpy as np
import torch as th

from sb3_incrl.core.model import ModelArrays, empty_model, newest_model, with_more_slots


class EnvModel:
    """What the agent has observed of each state-action pair: rewards, successors, terminals.

    The arrays live in :attr:`arrays` (see :class:`~sb3_incrl.core.model.ModelArrays`) and are
    what the compiled algorithm reads; the methods below are the small public API.
    ``state_dict`` / ``load_state_dict`` let SB3's ``save`` / ``load`` store it as tensors
    next to the policy, in SB3's own zip format.
    """

    def __init__(self, n_states: int, n_actions: int, slots: int = 2) -> None:
        if n_states < 1 or n_actions < 1 or slots < 1:
            raise ValueError(f"EnvModel needs n_states, n_actions and slots >= 1, got {n_states}, {n_actions}, {slots}")
        self.arrays = empty_model(n_states, n_actions, slots)

    @property
    def n_states(self) -> int:
        return self.arrays.count.shape[0]

    @property
    def n_actions(self) -> int:
        return self.arrays.count.shape[1]

    @property
    def n_pairs(self) -> int:
        """N_sum of the paper: the number of distinct pairs recorded."""
        return int(np.count_nonzero(self.arrays.count))

    def visited(self) -> np.ndarray:
        """Boolean ``(S, A)`` mask of recorded pairs."""
        return self.arrays.count > 0

    def visited_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """``(states, actions)`` of the recorded pairs, in row-major order."""
        states, actions = np.nonzero(self.arrays.count)
        return states, actions

    def rewards(self) -> np.ndarray:
        """``(S, A)`` recorded mean rewards, NaN for pairs never taken."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.visited(), self.arrays.reward_sum / self.arrays.count, np.nan)

    def reward(self, state: int, action: int) -> float:
        """Recorded mean reward r(s, a); ``KeyError`` if the pair was never taken."""
        count = self.arrays.count[state, action]
        if count == 0:
            raise KeyError(f"pair (state={state}, action={action}) is not in the model")
        return float(self.arrays.reward_sum[state, action] / count)

    def next_state_distribution(self, state: int, action: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(next_states, probabilities, terminal)`` observed for (s, a), by frequency."""
        if self.arrays.count[state, action] == 0:
            raise KeyError(f"pair (state={state}, action={action}) is not in the model")
        used = self.arrays.successor[state, action] >= 0
        counts = self.arrays.successor_count[state, action][used]
        return (
            self.arrays.successor[state, action][used].copy(),
            counts / counts.sum(),
            self.arrays.successor_terminal[state, action][used].copy(),
        )

    def grow(self) -> None:
        """Double the successor slots (called when a pair shows more next states than slots)."""
        self.arrays = with_more_slots(self.arrays, 2 * self.arrays.successor.shape[2])

    def update_from(self, detector: ModelArrays) -> None:
        """Replace the pairs the detector took by its observations (the newest model)."""
        self.arrays = newest_model(self.arrays, detector)

    def forget_pair(self, state: int, action: int) -> None:
        """Drop what was recorded for one pair (its next observation starts it afresh)."""
        for array, empty in zip(self.arrays, empty_model(1, 1, self.arrays.successor.shape[2])):
            array[state, action] = empty[0, 0]

    def state_dict(self) -> dict[str, th.Tensor]:
        return {name: th.from_numpy(np.ascontiguousarray(a)) for name, a in self.arrays._asdict().items()}

    def load_state_dict(self, state_dict: dict[str, th.Tensor], strict: bool = True) -> None:
        """Load arrays saved by :meth:`state_dict`, checked as a whole (they come from a file).

        The (S, A) shape must match this model's, the dtypes and slot shapes :func:`empty_model`'s,
        successors must be states (or -1) and rewards finite: the compiled code indexes with them.
        """
        missing = set(ModelArrays._fields) - set(state_dict)
        if missing:
            raise ValueError(f"environment model state is missing {sorted(missing)}")
        arrays = ModelArrays(*(state_dict[name].numpy().copy() for name in ModelArrays._fields))
        if arrays.count.shape != self.arrays.count.shape:
            raise ValueError(
                f"saved environment model has {arrays.count.shape} (states, actions), "
                f"this environment has {self.arrays.count.shape}"
            )
        self.arrays = checked_arrays(arrays)

    def __repr__(self) -> str:
        return f"EnvModel(states={self.n_states}, actions={self.n_actions}, pairs={self.n_pairs})"


def checked_arrays(arrays: ModelArrays) -> ModelArrays:
    """``arrays`` if they form a model the compiled code can trust (see ``EnvModel.load_state_dict``)."""
    n_states, n_actions = arrays.count.shape
    slots = arrays.successor.shape[2] if arrays.successor.ndim == 3 else 0
    reference = empty_model(n_states, n_actions, max(slots, 1))
    for name, array, expected in zip(ModelArrays._fields, arrays, reference):
        if array.dtype != expected.dtype or array.shape != expected.shape:
            raise ValueError(
                f"environment model array {name!r} is {array.dtype}{list(array.shape)}, "
                f"expected {expected.dtype}{list(expected.shape)}"
            )
    if arrays.successor.size and (arrays.successor.min() < -1 or arrays.successor.max() >= n_states):
        raise ValueError(f"environment model successors must be states in [0, {n_states}) or -1 (empty slot)")
    if not (np.isfinite(arrays.reward_sum).all() and np.isfinite(arrays.reward_last).all()):
        raise ValueError("environment model rewards are not all finite")
    if (arrays.count < 0).any() or (arrays.successor_count < 0).any():
        raise ValueError("environment model counts must be >= 0")
    return arrays
