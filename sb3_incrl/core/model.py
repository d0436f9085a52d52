"""The recorded environment model E(S, A, R, P) as plain arrays (SPEC step 1).

The model is a tuple of arrays so that the very same compiled functions serve the SB3
adapter (one call per environment step) and the batch engine (whole episodes in one call).
Successors are stored sparsely, in ``K`` slots per pair: tabular mazes are deterministic
(one successor) and even slippery grids have a handful, so a dense ``S x A x S`` count
array would waste memory quadratically in the number of states.
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

#: ``record_transition`` returns this when a pair has more distinct successors than slots.
SLOTS_FULL = -1


class ModelArrays(NamedTuple):
    """The arrays of an environment model; ``S`` states, ``A`` actions, ``K`` successor slots.

    ``count[s, a]`` times the pair was taken; ``reward_sum`` / ``reward_last`` the rewards it
    gave; ``successor[s, a, k]`` the k-th distinct next state seen (-1: empty slot),
    ``successor_count`` how often, ``successor_terminal`` whether that transition ended the
    episode (a terminal transition is never bootstrapped).
    """

    count: np.ndarray
    reward_sum: np.ndarray
    reward_last: np.ndarray
    successor: np.ndarray
    successor_count: np.ndarray
    successor_terminal: np.ndarray


def empty_model(n_states: int, n_actions: int, slots: int = 2) -> ModelArrays:
    """A model in which no pair has been visited yet."""
    shape = (n_states, n_actions)
    return ModelArrays(
        count=np.zeros(shape, np.int64),
        reward_sum=np.zeros(shape, np.float64),
        reward_last=np.zeros(shape, np.float64),
        successor=np.full(shape + (slots,), -1, np.int64),
        successor_count=np.zeros(shape + (slots,), np.int64),
        successor_terminal=np.zeros(shape + (slots,), np.bool_),
    )


def with_more_slots(model: ModelArrays, slots: int) -> ModelArrays:
    """A copy of ``model`` with ``slots`` successor slots (>= the current number)."""
    grown = empty_model(model.count.shape[0], model.count.shape[1], slots)
    k = model.successor.shape[2]
    grown.count[:] = model.count
    grown.reward_sum[:] = model.reward_sum
    grown.reward_last[:] = model.reward_last
    grown.successor[:, :, :k] = model.successor
    grown.successor_count[:, :, :k] = model.successor_count
    grown.successor_terminal[:, :, :k] = model.successor_terminal
    return grown


@nb.njit(cache=True, _nrt=False)  # no allocation; see sb3_incrl.core.qlearning on _nrt
def record_transition(
    model: ModelArrays, s: int, a: int, r: float, s_next: int, terminal: bool
) -> int:
    """Add one observed transition to the model; return its slot, or ``SLOTS_FULL``.

    On ``SLOTS_FULL`` nothing is written, so the caller can grow the model and record again.
    """
    slots = model.successor.shape[2]
    for k in range(slots):
        occupant = model.successor[s, a, k]
        if occupant == s_next and model.successor_terminal[s, a, k] == terminal:
            break
        if occupant == -1:
            model.successor[s, a, k] = s_next
            model.successor_terminal[s, a, k] = terminal
            break
    else:
        return SLOTS_FULL
    model.count[s, a] += 1
    model.reward_sum[s, a] += r
    model.reward_last[s, a] = r
    model.successor_count[s, a, k] += 1
    return k


@nb.njit(cache=True)
def mean_reward(model: ModelArrays, s: int, a: int) -> float:
    """The recorded reward r(s, a) (mean of the observations; exact for deterministic rewards)."""
    return model.reward_sum[s, a] / model.count[s, a]


@nb.njit(cache=True)
def reward_differs(model: ModelArrays, s: int, a: int, r: float, tolerance: float) -> bool:
    """Whether reward ``r`` observed for a recorded pair departs from the model (a drift sign)."""
    return model.count[s, a] > 0 and abs(r - mean_reward(model, s, a)) > tolerance


@nb.njit(cache=True)
def any_reward_differs(
    model: ModelArrays, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, tolerance: float
) -> bool:
    """``reward_differs`` over one vectorised step (one entry per environment)."""
    for i in range(obs.shape[0]):
        if reward_differs(model, obs[i], actions[i], rewards[i], tolerance):
            return True
    return False


def newest_model(original: ModelArrays, detector: ModelArrays) -> ModelArrays:
    """The detector's observations where it has them, the original model elsewhere (SPEC step 4)."""
    slots = max(original.successor.shape[2], detector.successor.shape[2])
    original = with_more_slots(original, slots)
    detector = with_more_slots(detector, slots)
    seen = detector.count > 0
    return ModelArrays(*(np.where(seen.reshape(seen.shape + (1,) * (o.ndim - 2)), d, o)
                         for o, d in zip(original, detector)))
