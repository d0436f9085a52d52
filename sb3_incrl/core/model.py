"""The recorded environment model E(S, A, R, P) as plain arrays (lines 1-11 of the paper's Algorithm 3).

The model is a tuple of arrays so that the very same compiled functions serve the SB3
adapter (one call per environment step) and the batch engine (whole episodes in one call).
Successors are stored sparsely, in ``K`` slots per pair: tabular mazes are deterministic
(one successor) and even slippery grids have a handful, so a dense ``S x A x S`` count
array would waste memory quadratically in the number of states.
"""

from __future__ import annotations

import mmap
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

    count: np.ndarray  # type: ignore[assignment]  # the field shadows tuple.count, which no code here calls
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


#: below this many bytes :func:`untouched_zeros` is ``np.zeros`` (clearing it costs less than a mapping)
UNTOUCHED_MIN_BYTES = 1 << 16


def untouched_zeros(shape: int | tuple[int, ...], dtype: type) -> np.ndarray:
    """Zeros that cost memory only where written: from ``UNTOUCHED_MIN_BYTES`` on, an anonymous memory mapping,
    whose pages the OS provides, zeroed, when first touched. ``np.zeros`` gives that only when the C allocator
    maps the array afresh (one it serves from its heap, below its mmap threshold, which each large array freed
    raises, is cleared in full), and numpy asks for huge pages for arrays of 4 MiB or more, whose first touch
    can stall for a compaction (docs/scale.md)."""
    size = int(np.prod(shape))
    nbytes = size * np.dtype(dtype).itemsize
    if nbytes < UNTOUCHED_MIN_BYTES or not hasattr(mmap, "MAP_PRIVATE"):  # (Windows: no such mapping)
        return np.zeros(shape, dtype)
    # private: a read maps the shared zero page (no memory), and a forked child's writes stay its own
    mapping = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    return np.frombuffer(mapping, dtype, count=size).reshape(shape)


def scratch_model(n_states: int, n_actions: int, slots: int) -> ModelArrays:
    """An empty model that a detector writes a few pairs into and that is kept between detections: its zero arrays
    :func:`untouched_zeros` (memory only at the pages written), its counts read once now, so that the pages a
    search reads later are mapped (to the OS's shared zero page, which costs no memory), not a fault each."""
    shape = (n_states, n_actions)
    model = ModelArrays(
        count=untouched_zeros(shape, np.int64),
        reward_sum=untouched_zeros(shape, np.float64),
        reward_last=untouched_zeros(shape, np.float64),
        successor=np.full(shape + (slots,), -1, np.int64),
        successor_count=untouched_zeros(shape + (slots,), np.int64),
        successor_terminal=untouched_zeros(shape + (slots,), np.bool_),
    )
    model.count.max()  # the read that maps the pages
    return model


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
def record_transition(model: ModelArrays, s: int, a: int, r: float, s_next: int, terminal: bool) -> int:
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


@nb.njit(cache=True, _nrt=False, inline="always")  # a per-pair leaf: no reference counting, inlined
def is_bump(model: ModelArrays, s: int, a: int) -> bool:
    """Whether the pair's record is one non-terminal outcome back to ``s`` (a move that blocked: into a wall).
    Slots fill in order (:func:`record_transition`), so an empty second slot means a single outcome."""
    single = model.successor.shape[2] == 1 or model.successor[s, a, 1] < 0
    return single and model.successor[s, a, 0] == s and not model.successor_terminal[s, a, 0]


#: ``drift_test`` verdicts, ordered so that the worst of several steps is their maximum
SAME = 0  #: the step agrees with the record (or the pair was never recorded: nothing to compare)
VARIES = 1  #: the record itself varies (several successors, or several rewards): the exact test cannot judge
DEPARTS = 2  #: a deterministic record departs from the step: a drift pair

#: relative precision of reward comparisons. SB3's VecEnv hands rewards over as float32 while the
#: detector and the engine record float64, and a running mean of equal rewards is off in its last
#: bits (three -0.1 average to -0.10000000000000002): float32 keeps ~6e-8 relative, 1e-6 leaves margin
#: and still tells the authors' step reward -0.001 from 0 or from -0.002.
REWARD_RTOL = 1e-6
#: absolute precision of reward comparisons: float32's smallest normal number, 2^-126 ~ 1.18e-38. Below it a
#: float32 keeps a few bits or none (1e-44 is handed over as 9.8e-45, 1e-46 as 0, and 0 on a flush-to-zero
#: CPU), so rewards that differ by less cannot be told apart after SB3's hand-over: they agree.
REWARD_ATOL = float(np.finfo(np.float32).tiny)
# (numba caches compiled code per file: the compiled callers of drift_test in step_test.py, detection.py,
# local_detection.py and route_search.py must be edited with it, or a cached copy keeps the old comparison)


@nb.njit(cache=True)
def rewards_agree(x: float, y: float, tolerance: float) -> bool:
    """Whether two rewards are the same up to ``tolerance`` plus float32 rounding (``REWARD_RTOL`` relative,
    ``REWARD_ATOL`` absolute: below float32's normal range)."""
    return abs(x - y) <= tolerance + max(REWARD_RTOL * max(abs(x), abs(y)), REWARD_ATOL)


@nb.njit(cache=True)
def mean_reward(model: ModelArrays, s: int, a: int) -> float:
    """The recorded reward r(s, a): the mean of the observations."""
    return model.reward_sum[s, a] / model.count[s, a]


@nb.njit(cache=True)
def drift_test(model: ModelArrays, s: int, a: int, r: float, s_next: int, terminal: bool, tolerance: float) -> int:
    """The drift test of one observed step against the model's record of (s, a): SAME, VARIES or DEPARTS.

    The one test the callback's online check and every detector call. For a deterministic
    record (one successor, equal rewards) the step departs when its successor or termination
    differs (a transition drift: a new hole ends the episode with the same reward) or its
    reward differs from the last recorded one beyond ``tolerance`` and float32 rounding. A
    record that varies is left to the statistical test (``ChangeTest``, ``AutoTest``) unless
    a ``tolerance`` > 0 was given for noisy rewards: then the reward is compared with the mean.
    """
    if model.count[s, a] == 0:
        return SAME
    if model.successor.shape[2] > 1 and model.successor[s, a, 1] >= 0:
        return VARIES
    if model.successor[s, a, 0] != s_next or model.successor_terminal[s, a, 0] != terminal:
        return DEPARTS
    last = model.reward_last[s, a]
    mean = mean_reward(model, s, a)
    if not rewards_agree(mean, last, 0.0):
        if tolerance > 0.0 and not rewards_agree(r, mean, tolerance):
            return DEPARTS
        return VARIES
    return SAME if rewards_agree(r, last, tolerance) else DEPARTS


@nb.njit(cache=True)
def record_varies(model: ModelArrays) -> bool:
    """Whether any pair of the record shows several successors, or a mean reward that differs from its last one
    (``np.isclose`` with ``REWARD_RTOL``, ``REWARD_ATOL``): the world is stochastic. One compiled pass, with
    no (S, A) temporaries."""
    n_states, n_actions = model.count.shape
    for s in range(n_states):
        for a in range(n_actions):
            n = model.count[s, a]
            if n == 0:
                continue
            if model.successor.shape[2] > 1 and model.successor[s, a, 1] >= 0:
                return True
            last = model.reward_last[s, a]
            if not abs(model.reward_sum[s, a] / n - last) <= REWARD_ATOL + REWARD_RTOL * abs(last):
                return True
    return False


@nb.njit(cache=True)
def worst_verdict(
    model: ModelArrays,
    obs: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    next_obs: np.ndarray,
    terminals: np.ndarray,
    tolerance: float,
) -> int:
    """The largest ``drift_test`` verdict over one vectorised step (one entry per environment)."""
    worst = SAME
    for i in range(obs.shape[0]):
        worst = max(worst, drift_test(model, obs[i], actions[i], rewards[i], next_obs[i], terminals[i], tolerance))
    return worst


@nb.njit(cache=True)
def _union_size(model: ModelArrays, other: ModelArrays, s: int, a: int) -> int:
    """Distinct (successor, terminal) outcomes of (s, a) in the two records together."""
    size = 0
    for k in range(model.successor.shape[2]):
        size += model.successor[s, a, k] >= 0
    for j in range(other.successor.shape[2]):
        x = other.successor[s, a, j]
        if x < 0:
            continue
        known = False
        for k in range(model.successor.shape[2]):
            if model.successor[s, a, k] == x and model.successor_terminal[s, a, k] == other.successor_terminal[s, a, j]:
                known = True
        size += not known
    return size


@nb.njit(cache=True)
def _slots_needed(original: ModelArrays, detector: ModelArrays, replaced: np.ndarray, pairs: np.ndarray) -> int:
    needed = max(original.successor.shape[2], detector.successor.shape[2])
    n_actions = original.count.shape[1]
    for p in pairs:
        s, a = p // n_actions, p % n_actions
        if detector.count[s, a] > 0 and not replaced[s, a]:
            needed = max(needed, _union_size(original, detector, s, a))
    return needed


@nb.njit(cache=True)
def _add_records(into: ModelArrays, detector: ModelArrays, replaced: np.ndarray, pairs: np.ndarray) -> None:
    """Write the detector's record of each of the flat ``pairs`` it took: instead of ``into``'s where ``replaced``,
    else added to it."""
    n_actions = into.count.shape[1]
    for p in pairs:
        s, a = p // n_actions, p % n_actions
        if detector.count[s, a] == 0:
            continue
        if replaced[s, a]:
            into.count[s, a] = 0
            into.reward_sum[s, a] = 0.0
            into.successor[s, a, :] = -1
            into.successor_count[s, a, :] = 0
            into.successor_terminal[s, a, :] = False
        into.count[s, a] += detector.count[s, a]
        into.reward_sum[s, a] += detector.reward_sum[s, a]
        into.reward_last[s, a] = detector.reward_last[s, a]
        for j in range(detector.successor.shape[2]):
            x = detector.successor[s, a, j]
            if x < 0:
                continue
            for k in range(into.successor.shape[2]):
                if into.successor[s, a, k] == -1:
                    into.successor[s, a, k] = x
                    into.successor_terminal[s, a, k] = detector.successor_terminal[s, a, j]
                if (
                    into.successor[s, a, k] == x
                    and into.successor_terminal[s, a, k] == detector.successor_terminal[s, a, j]
                ):
                    into.successor_count[s, a, k] += detector.successor_count[s, a, j]
                    break


def newest_model(original: ModelArrays, detector: ModelArrays, changed: np.ndarray | None = None) -> ModelArrays:
    """The newest model of every pair (what Algorithm 2 sweeps with), a new model; ``original`` is left as it is.

    A changed pair (``changed``, the drift pairs; default: every pair the detector took) gets the
    detector's record instead of the old one, never a mix of old and new dynamics; a pair the
    detector took and found unchanged adds the detector's observations to its record, so that
    the evidence of a stochastic pair (several successors) is kept; the others keep the original.
    """
    replaced = detector.count > 0 if changed is None else np.asarray(changed, np.bool_)
    pairs = np.flatnonzero(detector.count)
    grown = with_more_slots(original, int(_slots_needed(original, detector, replaced, pairs)))
    _add_records(grown, detector, replaced, pairs)
    return grown


def update_newest_model(
    model: ModelArrays, detector: ModelArrays, pairs: np.ndarray, changed: np.ndarray
) -> ModelArrays:
    """:func:`newest_model` in O(len(pairs)), written into ``model`` itself: ``pairs`` are the flat indices
    s * A + a of the pairs the detector took, ``changed`` the (S, A) mask of drift pairs.

    Only when a pair needs more successor slots than ``model`` has is a grown copy written
    instead; returns the model written.
    """
    pairs = np.asarray(pairs, np.int64)
    replaced = np.asarray(changed, np.bool_)
    needed = int(_slots_needed(model, detector, replaced, pairs))
    if needed > model.successor.shape[2]:
        model = with_more_slots(model, needed)
    _add_records(model, detector, replaced, pairs)
    return model
