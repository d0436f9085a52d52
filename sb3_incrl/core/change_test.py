"""The statistical change test of each pair's recent outcomes against its record.

An extension beyond the paper, whose Algorithm 1 compares one reward with the record: why and how
it is tested, docs/drift_tests.md.

Stochastic pairs (slippery grids) and noisy rewards cannot be judged by comparing one step
with the record. Each pair instead runs two adaptive CUSUM tests (Page 1954, with the
non-anticipating plug-in alternative of Lorden & Pollak 2005) on the outcomes it gives:

* **successors**: the null predicts the next slot (successor and termination) by the pair's
  record, Chinese-restaurant smoothed (``N_k / (N + 1)``, a new successor ``1 / (N + 1)``);
  the alternative by the outcomes since the CUSUM last restarted (its *cycle*), shrunk with
  weight 1 to the uniform over the recorded successors and "a new one";
* **rewards**, per successor slot (r(s, a, s') is what a slip does not change), in two modes.
  While the slot's rewards take at most ``REWARD_VALUES`` distinct values (a deterministic
  reward, or a discrete mixture such as CliffWalking's start, reached both by a wall bump at -1
  and by the cliff at -100) they are *categorical*, tested exactly as the successors are: a
  Chinese-restaurant null over the recorded values against the cycle's plug-in. Once more values
  come (continuous noise) Hawkins' self-starting test (1987): with a Gaussian reward the
  studentized recursive residual ``T = (r - mean) / (sd * sqrt(1 + 1/n))`` of the n previous
  rewards is exactly Student-t with n - 1 degrees of freedom and independent of the past,
  whatever the unknown mean and spread; the alternative is the t shifted by the cycle's mean
  residual.

Both are likelihood-ratio CUSUMs ``W = max(0, W + log q(x)/p(x))`` with a predictable q
(estimated from the last ``estimator_window(h)`` outcomes of the cycle), so each cycle's
likelihood ratio is a non-negative martingale under "no change" and, by Ville's
inequality, reaches ``e^h`` with probability at most ``e^-h``. A step starts at most one cycle
per test, so the expected number of false alarms per step is at most ``2 e^-h``: the user
gives that rate (``false_alarm_rate``) and ``h = log(2 / false_alarm_rate)``, no tolerances.
(For rewards the bound is exact under Gaussian noise; for successors it holds as the record
grows, since the record then estimates the null, and so it does for categorical rewards;
``benchmarks/bench_false_drift.py`` measures it.)

On an alarm the pair's record is *replaced* by the cycle's outcomes (the outcomes since the
estimated change), not averaged with the old ones: :func:`replace_record`.

The statistics live in :class:`ChangeStats`, beside the model (no kernel that takes a
``ModelArrays`` changes); the slots match the model's successor slots.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import numba as nb
import numpy as np

from sb3_incrl.core.entry import StepKernel
from sb3_incrl.core.model import ModelArrays
from sb3_incrl.core.optimism import note_taken
from sb3_incrl.core.qlearning import learn_batch

# numba caches per file: edit this file with new_edges, note_taken and learn_batch
from sb3_incrl.core.step_test import new_edges

#: no change found in this step
NO_CHANGE = 0
#: the successor distribution of the pair changed
SUCCESSOR_CHANGE = 1
#: the reward of one successor slot changed
REWARD_CHANGE = 2
#: not a change: a pair being re-measured after one doubled its fresh evidence (re-plan)
REMEASURED = 3

#: concentration of the Chinese-restaurant null and of the alternative's shrinkage (a non-informative 1)
_ALPHA = 1.0
#: distinct rewards a slot may take and stay categorical (two: a deterministic reward and one
#: mixture of two events, CliffWalking's wall and cliff); a slot with more is judged by Hawkins' test
REWARD_VALUES = 2


class ChangeStats(NamedTuple):
    """What the change test keeps per pair ``(S, A)`` and per successor slot ``(S, A, K)``.

    Successor test: ``successor_cusum`` W, ``cycle_total`` / ``cycle_count`` the outcomes of
    the current cycle per slot. Reward test, per slot: the record's reward stream (``reward_n``,
    Welford ``reward_mean`` / ``reward_m2``; its distinct values ``reward_values`` with their
    counts ``reward_value_n``, (S, A, K, REWARD_VALUES), filled from the front; ``reward_varied``:
    it took more values than that, Hawkins' test judges it), ``reward_cusum`` W and the cycle's
    ``cycle_rewards``, ``cycle_value_n`` (per value), ``cycle_reward_sum`` / ``cycle_reward_sq``
    (of the rewards) and ``cycle_residual_sum`` (of the residuals T, for the alternative's shift).
    """

    successor_cusum: np.ndarray
    cycle_total: np.ndarray
    cycle_count: np.ndarray
    reward_n: np.ndarray
    reward_mean: np.ndarray
    reward_m2: np.ndarray
    reward_values: np.ndarray
    reward_value_n: np.ndarray
    reward_varied: np.ndarray
    reward_cusum: np.ndarray
    cycle_rewards: np.ndarray
    cycle_value_n: np.ndarray
    cycle_reward_sum: np.ndarray
    cycle_reward_sq: np.ndarray
    cycle_residual_sum: np.ndarray


class StatsBlocks(NamedTuple):
    """The arrays a :class:`ChangeStats` is made of (:func:`stats_of`): the statistics of one dtype and shape stacked
    in one block, so that a compiled call passes 7 arrays, not 15 (numba unboxes each argument, about 0.1 us, and
    the change test runs at every step)."""

    successor_cusum: np.ndarray  # (S, A) float
    cycle_total: np.ndarray  # (S, A) int
    slot_counts: np.ndarray  # (3, S, A, K) int: cycle_count, reward_n, cycle_rewards
    slot_sums: np.ndarray  # (6, S, A, K) float: reward_{mean,m2,cusum}, cycle_{reward_sum,reward_sq,residual_sum}
    reward_varied: np.ndarray  # (S, A, K) bool
    reward_values: np.ndarray  # (S, A, K, REWARD_VALUES) float
    value_counts: np.ndarray  # (2, S, A, K, REWARD_VALUES) int: reward_value_n, cycle_value_n


def empty_blocks(n_states: int, n_actions: int, slots: int) -> StatsBlocks:
    """The blocks of statistics of a model in which no pair was taken yet."""
    pair, slot = (n_states, n_actions), (n_states, n_actions, slots)
    value = (*slot, REWARD_VALUES)
    return StatsBlocks(
        np.zeros(pair),
        np.zeros(pair, np.int64),
        np.zeros((3, *slot), np.int64),
        np.zeros((6, *slot)),
        np.zeros(slot, np.bool_),
        np.zeros(value),
        np.zeros((2, *value), np.int64),
    )


@nb.njit(cache=True, inline="always")  # inlined: a compiled caller takes the blocks and views them at no cost
def stats_of(
    successor_cusum: np.ndarray,
    cycle_total: np.ndarray,
    slot_counts: np.ndarray,
    slot_sums: np.ndarray,
    reward_varied: np.ndarray,
    reward_values: np.ndarray,
    value_counts: np.ndarray,
) -> ChangeStats:
    """The statistics as views of their blocks (:class:`StatsBlocks`, passed one by one)."""
    return ChangeStats(
        successor_cusum,
        cycle_total,
        slot_counts[0],
        slot_counts[1],
        slot_sums[0],
        slot_sums[1],
        reward_values,
        value_counts[0],
        reward_varied,
        slot_sums[2],
        slot_counts[2],
        value_counts[1],
        slot_sums[3],
        slot_sums[4],
        slot_sums[5],
    )


def empty_stats(n_states: int, n_actions: int, slots: int) -> ChangeStats:
    """Statistics of a model in which no pair was taken yet (views of their :func:`empty_blocks`)."""
    return stats_of(*empty_blocks(n_states, n_actions, slots))


def with_more_stat_slots(stats: ChangeStats, slots: int) -> StatsBlocks:
    """The blocks of a copy of ``stats`` with ``slots`` successor slots (grow it with the model)."""
    n_states, n_actions, k = stats.cycle_count.shape
    blocks = empty_blocks(n_states, n_actions, slots)
    for old, new in zip(stats, stats_of(*blocks)):
        if old.ndim >= 3:  # per slot (S, A, K) or per slot and value (S, A, K, REWARD_VALUES)
            new[:, :, :k] = old
        else:
            new[:] = old
    return blocks


def threshold(false_alarm_rate: float) -> float:
    """The CUSUM threshold h with at most ``false_alarm_rate`` expected false alarms per step (two tests)."""
    if not 0.0 < false_alarm_rate < 1.0:
        raise ValueError(f"false_alarm_rate={false_alarm_rate!r} must be in (0, 1) (false alarms per step)")
    return math.log(2.0 / false_alarm_rate)


@nb.njit(cache=True, _nrt=False)
def estimator_window(h: float) -> int:
    """How many recent outcomes the alternative is estimated from (and a changed record keeps).

    Any estimate from past outcomes keeps the false-alarm bound, so the window only sets the
    power: a cycle as long as the record would make the alternative a copy of the null (a new
    successor after 10^4 equal ones would then count for nothing). 4 h outcomes let a change
    of 0.25 nats per outcome reach h within the window.
    """
    return max(16, int(4.0 * h))


@nb.njit(cache=True, _nrt=False)
def successor_slot(model: ModelArrays, s: int, a: int, s_next: int, terminal: bool) -> int:
    """The slot an outcome takes in the record (its own, else the first free one), -1 when full."""
    for k in range(model.successor.shape[2]):
        occupant = model.successor[s, a, k]
        if occupant == -1 or (occupant == s_next and model.successor_terminal[s, a, k] == terminal):
            return k
    return -1


@nb.njit(cache=True, _nrt=False)
def successor_log_ratio(model: ModelArrays, stats: ChangeStats, s: int, a: int, k: int) -> float:
    """log q(k) / p(k): the cycle's predictive against the record's, for the outcome in slot ``k``.

    The alternative is the cycle's counts shrunk to the uniform over the recorded successors and
    "a new one", so that a new successor of a long deterministic record is strong evidence at once.
    """
    n = model.count[s, a]
    kinds = 1
    for j in range(model.successor.shape[2]):
        if model.successor_count[s, a, j] > 0:
            kinds += 1
    n_k = model.successor_count[s, a, k] if model.successor[s, a, k] >= 0 else 0
    null = (n_k if n_k > 0 else _ALPHA) / (n + _ALPHA)
    c = stats.cycle_total[s, a]
    alternative = (stats.cycle_count[s, a, k] + _ALPHA / kinds) / (c + _ALPHA)
    return math.log(alternative / null)


@nb.njit(cache=True, _nrt=False)
def _log_t(x: float, dof: float) -> float:
    """log of the Student-t density up to its constant (the constants cancel in a ratio)."""
    return -0.5 * (dof + 1.0) * math.log1p(x * x / dof)


@nb.njit(cache=True, _nrt=False)
def value_index(stats: ChangeStats, s: int, a: int, k: int, r: float) -> int:
    """The position of reward ``r`` among slot k's recorded values (its own, else the first free one), -1 when full."""
    for j in range(REWARD_VALUES):
        if stats.reward_value_n[s, a, k, j] == 0 or stats.reward_values[s, a, k, j] == r:
            return j
    return -1


@nb.njit(cache=True, _nrt=False)
def categorical_log_ratio(stats: ChangeStats, s: int, a: int, k: int, j: int) -> float:
    """log q/p of the reward at value position ``j`` (-1: a value beyond the room), as for successors.

    The null is the record's Chinese-restaurant predictive (``N_j / (N + 1)``, a value never seen
    ``1 / (N + 1)``); the alternative the cycle's counts shrunk to the uniform over the recorded
    values and "a new one". A deterministic reward that changes thus gains ~log(N / 2) per visit
    (a record of 1000 equal rewards: found at the 4th visit of the new one), never at once.
    """
    n = stats.reward_n[s, a, k]
    kinds = 1
    for i in range(REWARD_VALUES):
        if stats.reward_value_n[s, a, k, i] > 0:
            kinds += 1
    n_j = stats.reward_value_n[s, a, k, j] if j >= 0 else 0
    null = (n_j if n_j > 0 else _ALPHA) / (n + _ALPHA)
    cycle_j = stats.cycle_value_n[s, a, k, j] if j >= 0 else 0
    alternative = (cycle_j + _ALPHA / kinds) / (stats.cycle_rewards[s, a, k] + _ALPHA)
    return math.log(alternative / null)


@nb.njit(cache=True, _nrt=False)
def reward_log_ratio(stats: ChangeStats, s: int, a: int, k: int, r: float, j: int) -> tuple[float, float]:
    """(log q/p of reward ``r`` in slot ``k``, its residual T for Hawkins' test, 0 while categorical).

    The first reward of a slot gives no evidence: the test is self-starting.
    """
    n = stats.reward_n[s, a, k]
    if n == 0:
        return 0.0, 0.0
    if not stats.reward_varied[s, a, k]:
        return categorical_log_ratio(stats, s, a, k, j), 0.0
    if n < 2:
        return 0.0, 0.0
    sd = math.sqrt(stats.reward_m2[s, a, k] / (n - 1))
    if sd == 0.0:  # rewards that differed by less than rounding: nothing to judge by
        return 0.0, 0.0
    residual = (r - stats.reward_mean[s, a, k]) / (sd * math.sqrt(1.0 + 1.0 / n))
    shift = stats.cycle_residual_sum[s, a, k] / (stats.cycle_rewards[s, a, k] + 1.0)
    dof = float(n - 1)
    return _log_t(residual - shift, dof) - _log_t(residual, dof), residual


@nb.njit(cache=True, _nrt=False)
def _add_reward(stats: ChangeStats, s: int, a: int, k: int, r: float, j: int) -> None:
    """Welford's update of slot k's reward stream, and its value counts while it is categorical."""
    if j >= 0:
        stats.reward_values[s, a, k, j] = r
        stats.reward_value_n[s, a, k, j] += 1
    else:
        stats.reward_varied[s, a, k] = True
    n = stats.reward_n[s, a, k] + 1
    delta = r - stats.reward_mean[s, a, k]
    stats.reward_mean[s, a, k] += delta / n
    stats.reward_m2[s, a, k] += delta * (r - stats.reward_mean[s, a, k])
    stats.reward_n[s, a, k] = n


@nb.njit(cache=True, _nrt=False)
def _restart_reward_cycle(stats: ChangeStats, s: int, a: int, k: int) -> None:
    """Slot k's reward cycle starts again, empty."""
    stats.cycle_rewards[s, a, k] = 0
    stats.cycle_value_n[s, a, k, :] = 0
    stats.cycle_reward_sum[s, a, k] = 0.0
    stats.cycle_reward_sq[s, a, k] = 0.0
    stats.cycle_residual_sum[s, a, k] = 0.0


@nb.njit(cache=True, _nrt=False)
def _reward_test(stats: ChangeStats, s: int, a: int, k: int, r: float, h: float) -> bool:
    """One step of slot k's reward CUSUM (before the reward is recorded); whether it alarms.

    The cycle restarts when W falls to 0 or fills the window. A categorical cycle starts *after*
    the outcome that brought W to 0 (it favoured the record, and the cycle is what replaces the
    record at an alarm); Hawkins' cycle starts with it (a t shifted by an empty cycle's 0 would
    never leave 0).
    """
    j = value_index(stats, s, a, k, r)
    categorical = not stats.reward_varied[s, a, k]
    log_ratio, residual = reward_log_ratio(stats, s, a, k, r, j)
    w = stats.reward_cusum[s, a, k] + log_ratio
    stats.reward_cusum[s, a, k] = max(w, 0.0)
    if w <= 0.0 or stats.cycle_rewards[s, a, k] >= estimator_window(h):
        _restart_reward_cycle(stats, s, a, k)
    if w > 0.0 or not categorical:
        stats.cycle_rewards[s, a, k] += 1
        stats.cycle_reward_sum[s, a, k] += r
        stats.cycle_reward_sq[s, a, k] += r * r
        stats.cycle_residual_sum[s, a, k] += residual
        if categorical and j >= 0:
            stats.cycle_value_n[s, a, k, j] += 1
    _add_reward(stats, s, a, k, r, j)
    return w >= h


@nb.njit(cache=True, _nrt=False)
def change_test(
    model: ModelArrays, stats: ChangeStats, s: int, a: int, r: float, s_next: int, terminal: bool, h: float
) -> int:
    """One step of both CUSUMs for an outcome of (s, a), before the model records it.

    Returns ``NO_CHANGE``, ``SUCCESSOR_CHANGE`` or ``REWARD_CHANGE``; on a change, call
    :func:`replace_record` once the model has recorded the step. The caller makes sure the
    model has a free slot for a new successor (``successor_slot`` >= 0), as for recording.
    """
    k = successor_slot(model, s, a, s_next, terminal)
    verdict = NO_CHANGE
    w = stats.successor_cusum[s, a] + successor_log_ratio(model, stats, s, a, k)
    if w <= 0.0 or stats.cycle_total[s, a] >= estimator_window(h):  # the estimate restarts at this outcome
        stats.cycle_count[s, a, :] = 0
        stats.cycle_total[s, a] = 0
    stats.successor_cusum[s, a] = max(w, 0.0)
    if w >= h:
        verdict = SUCCESSOR_CHANGE
    stats.cycle_count[s, a, k] += 1
    stats.cycle_total[s, a] += 1
    if _reward_test(stats, s, a, k, r, h):
        verdict = REWARD_CHANGE
    return verdict


@nb.njit(cache=True, _nrt=False)
def _restart_reward_stream(stats: ChangeStats, s: int, a: int, k: int) -> None:
    """Slot k's reward stream becomes its cycle's rewards alone (its values too, while categorical)."""
    n = stats.cycle_rewards[s, a, k]
    mean = stats.cycle_reward_sum[s, a, k] / n
    stats.reward_n[s, a, k] = n
    stats.reward_mean[s, a, k] = mean
    stats.reward_m2[s, a, k] = max(stats.cycle_reward_sq[s, a, k] - n * mean * mean, 0.0)
    if not stats.reward_varied[s, a, k]:
        kept = 0
        for j in range(REWARD_VALUES):  # the cycle's values, moved to the front
            if stats.cycle_value_n[s, a, k, j] > 0:
                stats.reward_values[s, a, k, kept] = stats.reward_values[s, a, k, j]
                stats.reward_value_n[s, a, k, kept] = stats.cycle_value_n[s, a, k, j]
                kept += 1
        stats.reward_value_n[s, a, k, kept:] = 0
    elif stats.reward_m2[s, a, k] == 0.0:  # a noisy reward that became deterministic: categorical again
        stats.reward_varied[s, a, k] = False
        stats.reward_values[s, a, k, 0] = mean
        stats.reward_value_n[s, a, k, 0] = n
        stats.reward_value_n[s, a, k, 1:] = 0
    stats.reward_cusum[s, a, k] = 0.0
    stats.cycle_residual_sum[s, a, k] = 0.0


@nb.njit(cache=True, _nrt=False)
def replace_record(
    model: ModelArrays, stats: ChangeStats, s: int, a: int, verdict: int, s_next: int, terminal: bool
) -> None:
    """Replace the record of a changed pair by its cycle's outcomes (the step that alarmed included).

    A successor change: the slot counts become the cycle's; a reward change: the slot's
    rewards and count become its cycle's. The pair's mean reward is rebuilt from the slots'
    reward means weighted by their new counts (the old pair mean for a slot whose stream is
    empty); the successor test restarts. Slots left with no count stay in place (so that
    slot indices never move) and weigh nothing in the sweep.
    """
    if verdict == SUCCESSOR_CHANGE:
        for j in range(model.successor.shape[2]):
            model.successor_count[s, a, j] = stats.cycle_count[s, a, j]
    else:
        k = successor_slot(model, s, a, s_next, terminal)
        model.successor_count[s, a, k] = min(model.successor_count[s, a, k], stats.cycle_rewards[s, a, k])
        _restart_reward_stream(stats, s, a, k)
    old_mean = model.reward_sum[s, a] / model.count[s, a]
    total = 0
    reward_sum = 0.0
    for j in range(model.successor.shape[2]):
        n_j = model.successor_count[s, a, j]
        total += n_j
        reward_sum += n_j * (stats.reward_mean[s, a, j] if stats.reward_n[s, a, j] > 0 else old_mean)
    model.count[s, a] = total
    model.reward_sum[s, a] = reward_sum
    stats.successor_cusum[s, a] = 0.0
    stats.cycle_count[s, a, :] = 0
    stats.cycle_total[s, a] = 0


def forget_records(model: ModelArrays, stats: ChangeStats, keep: np.ndarray) -> None:
    """After a change is found, every pair's record is suspect: clear all but ``keep``'s, to re-measure them.

    A slip changes every pair at once, and a record the test has not yet flagged still holds
    the old world: backing it up would pull Q back to the old values. Each pair is re-learned
    from its next outcomes and, until it has one, is not backed up (the neighbourhood only
    reaches pairs with a record). ``keep``, an (S, A) mask, holds the pairs found changed,
    whose records the test already replaced by their new outcomes.
    """
    suspect = ~np.asarray(keep, np.bool_)
    for array in (*model, *stats):
        array[suspect] = 0
    model.successor[suspect] = -1


@nb.njit(cache=True, _nrt=False)
def evidence_doubled(model: ModelArrays, s: int, a: int, measure_until: int) -> bool:
    """Whether the step just recorded made (s, a)'s count a power of two no larger than ``measure_until``."""
    n = model.count[s, a]
    return 0 < n <= measure_until and n & (n - 1) == 0


#: the default of ``false_alarm_rate``: no false drift in 4 x 10 x 10^6 stationary steps measured
#: (slippery FrozenLake 8x8 and CliffWalking 4x12, noisy Maze-v0; docs/drift_tests.md)
DEFAULT_FALSE_ALARM_RATE = 1e-8


@nb.njit(cache=True, _nrt=False)  # called at every step: an entry without reference counting is cheaper to call
def change_test_batch(
    count: np.ndarray,
    reward_sum: np.ndarray,
    reward_last: np.ndarray,
    successor: np.ndarray,
    successor_count: np.ndarray,
    successor_terminal: np.ndarray,
    successor_cusum: np.ndarray,
    cycle_total: np.ndarray,
    slot_counts: np.ndarray,
    slot_sums: np.ndarray,
    reward_varied: np.ndarray,
    reward_values: np.ndarray,
    value_counts: np.ndarray,
    obs: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    next_obs: np.ndarray,
    terminals: np.ndarray,
    h: float,
    start: int,
    verdicts: np.ndarray,
    edges: np.ndarray,
    pairs: np.ndarray,
) -> int:
    """``change_test`` for environments ``start`` on of a vectorised step (before the model records it), the
    step's new edges into ``edges`` (:func:`~sb3_incrl.core.step_test.new_edges`) and the flat pair s * A + a of
    each environment's step into ``pairs``, in one call.

    The model's arrays, then the statistics' blocks, are passed one by one (``*model, *blocks``,
    :class:`StatsBlocks`): numba types a tuple of arrays in Python, microseconds a call, and this runs at every
    step. Writes the verdicts; returns -1, or the index of the first environment whose new successor finds no
    free slot (from there on nothing is tested: grow the model and the statistics, go on from there).
    """
    model = ModelArrays(count, reward_sum, reward_last, successor, successor_count, successor_terminal)
    stats = stats_of(successor_cusum, cycle_total, slot_counts, slot_sums, reward_varied, reward_values, value_counts)
    new_edges(model, obs, actions, next_obs, edges)
    for i in range(obs.shape[0]):
        pairs[i] = obs[i] * count.shape[1] + actions[i]
    for i in range(start, obs.shape[0]):
        if successor_slot(model, obs[i], actions[i], next_obs[i], terminals[i]) < 0:
            return i
        r = np.float64(rewards[i])  # a float32 reward (SB3's VecEnv) tested as the float64 it is
        verdicts[i] = change_test(model, stats, obs[i], actions[i], r, next_obs[i], terminals[i], h)
    return -1


@nb.njit(cache=True, _nrt=False)  # called at every step: no reference counting
def note_test_and_learn(
    count: np.ndarray,
    reward_sum: np.ndarray,
    reward_last: np.ndarray,
    successor: np.ndarray,
    successor_count: np.ndarray,
    successor_terminal: np.ndarray,
    successor_cusum: np.ndarray,
    cycle_total: np.ndarray,
    slot_counts: np.ndarray,
    slot_sums: np.ndarray,
    reward_varied: np.ndarray,
    reward_values: np.ndarray,
    value_counts: np.ndarray,
    obs: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    next_obs: np.ndarray,
    terminals: np.ndarray,
    h: float,
    verdicts: np.ndarray,
    edges: np.ndarray,
    pairs: np.ndarray,
    behaviour: np.ndarray,
    last: np.ndarray,
    now: int,
    gamma: float,
    noted: np.ndarray,
    q: np.ndarray,
    alpha: float,
) -> tuple[int, int, int, bool, float, int]:
    """A step's per-step work under the change test in one compiled call (each array a call passes costs about
    0.1 us to unbox: one call that passes the record once beats three): the optimistic update's note of the step's
    pairs as taken at learner step ``now`` (:func:`~sb3_incrl.core.optimism.note_taken` on the table the learner
    acts on, ``behaviour``, and ``last``; the pairs to propagate again written to ``noted``; an empty
    ``behaviour``: no note); :func:`change_test_batch` from the first environment; and, with ``alpha`` > 0, a step
    in which neither finds anything (no pair to propagate, no verdict, no new edge, a slot for every successor)
    recorded and learned with ``alpha`` as ``TabularQ``'s update would (:func:`~sb3_incrl.core.qlearning.
    learn_batch`). Returns (the pairs the note asked for, the first environment without a free slot or -1, the
    alarms (verdicts other than ``NO_CHANGE``; 0 while a slot is missing), whether the step was learned, then its sum
    of |TD error| and first environment that did not fit, or (0, -1))."""
    model = ModelArrays(count, reward_sum, reward_last, successor, successor_count, successor_terminal)
    asked = 0
    if behaviour.size > 0:
        asked = note_taken(behaviour, model, last, obs, actions, now, gamma, noted)
    full = change_test_batch(
        count, reward_sum, reward_last, successor, successor_count, successor_terminal, successor_cusum, cycle_total,
        slot_counts, slot_sums, reward_varied, reward_values, value_counts, obs, actions, rewards, next_obs, terminals,
        h, 0, verdicts, edges, pairs,
    )  # fmt: skip
    alarms = 0
    for i in range(verdicts.shape[0] if full < 0 else 0):
        alarms += verdicts[i] != NO_CHANGE
    if alpha == 0.0 or asked > 0 or full >= 0 or alarms > 0 or edges[0] >= 0:
        return asked, full, alarms, False, 0.0, -1
    abs_td, stopped = learn_batch(q, model, obs, actions, rewards, next_obs, terminals, alpha, gamma)
    return asked, full, 0, True, abs_td, stopped


class ChangeMonitor:
    """The statistical change test over a learner's steps, for a callback that sees each step
    *before* the model records it (SB3's ``on_step``): a changed pair's record is replaced at
    the next call, once the model holds the step that alarmed.

    ``remeasure``: at a change every other record is forgotten (:func:`forget_records`) and,
    from then on, a pair whose new evidence doubles (:func:`evidence_doubled`, up to the test's
    window) is handed back as a drift pair too, to re-plan from new-world records (what
    ``learn_steps(..., measure_until)`` does in the batch engine).
    """

    def __init__(self, false_alarm_rate: float = DEFAULT_FALSE_ALARM_RATE, remeasure: bool = False) -> None:
        self.h = threshold(false_alarm_rate)
        self.remeasure = remeasure
        self.remeasuring = False
        self.stats: ChangeStats | None = None
        #: the statistics as views of their blocks, and the blocks (what the compiled calls take; :meth:`_fit`)
        self._packed: tuple[ChangeStats, StatsBlocks] | None = None
        self._pending: list[tuple[int, int, int, int, bool]] = []
        self._last_pairs: tuple[np.ndarray, np.ndarray] | None = None
        #: what the last :meth:`observe` wrote, per environment: the flat pairs of the steps that add an edge to
        #: the record (then -1), and the flat pair s * A + a of each step (kept vectors: it runs at every step)
        self.edges = np.empty(0, np.int64)
        self.pairs = np.empty(0, np.int64)
        self._verdicts = np.empty(0, np.int64)
        self._fitted: ModelArrays | None = None  # the model _fit last checked
        #: a quiet step's kernel, through its compiled entry point (no numba dispatch at every step; the statistics'
        #: blocks and the vectors above are each of one type)
        self._quiet_kernel = StepKernel(note_test_and_learn, at=13)
        #: why the last mask :meth:`flush` returned was given: "change" (found by the test) or "remeasure"
        self.cause = "change"

    def flush(self, model: ModelArrays) -> np.ndarray | None:
        """Replace the records of the pairs found changed at the last step (re-measuring: forget the
        others'); the (S, A) mask of the pairs to adapt at, or None. A step with nothing to flush allocates
        nothing (this runs at every step)."""
        if self.idle():
            self.cause, self._last_pairs = "remeasure", None
            return None
        drift = np.zeros(model.count.shape, np.bool_)
        for s, a, verdict, s_next, terminal in self._pending:
            replace_record(model, self._fit(model)[0], s, a, verdict, s_next, terminal)
            drift[s, a] = True
        self._pending.clear()
        self.cause = "change" if drift.any() else "remeasure"
        if drift.any() and self.remeasure:
            forget_records(model, self._fit(model)[0], drift)
            self.remeasuring = True
        elif self.remeasuring and self._last_pairs is not None:
            until = estimator_window(self.h)
            for s, a in zip(*self._last_pairs):
                drift[s, a] = evidence_doubled(model, s, a, until)
        self._last_pairs = None
        return drift if drift.any() else None

    def idle(self) -> bool:
        """Whether :meth:`flush` has nothing to replace or re-measure at this step (nothing found changed at the
        last step, not re-measuring): then a step may be tested by :meth:`observe_quiet`."""
        return not self._pending and not (self.remeasuring and self._last_pairs is not None)

    def observe(
        self,
        model: ModelArrays,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminals: np.ndarray,
        grow: Callable[[ModelArrays], ModelArrays],
    ) -> ModelArrays:
        """Test one vectorised step (``obs``, ``actions``, ``next_obs``: int64 table indices, ``terminals`` bool,
        as ``TabularQ.learn`` has them), and write :attr:`edges` and :attr:`pairs` in the same compiled call;
        ``grow(model) -> model`` makes room for new successors. Returns the model."""
        self._room(obs.shape[0])
        return self._tested(model, obs, actions, rewards, next_obs, terminals, grow, 0)

    def observe_quiet(
        self,
        model: ModelArrays,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminals: np.ndarray,
        grow: Callable[[ModelArrays], ModelArrays],
        note: tuple[np.ndarray, np.ndarray, int, np.ndarray],
        q: np.ndarray,
        alpha: float,
        gamma: float,
    ) -> tuple[ModelArrays, int, tuple[float, int] | None]:
        """:meth:`flush` and :meth:`observe` of a step while the monitor is :meth:`idle`, in one compiled call
        (:func:`note_test_and_learn`) with the optimistic update's ``note`` (the table the learner acts on, its
        ``last`` steps, the learner step, room for the pairs it asks for; an empty table: no note) and, when the
        step holds nothing for the note or the test, its recording and learning in ``q`` with ``alpha`` (0: not
        learned). Returns (the model, how many pairs the note asked for, the learned step's (sum of |TD error|,
        first environment that did not fit) or None: the caller's update learns it)."""
        if not self.idle():  # a step after an alarm flushes first: its record is replaced before the next test
            raise RuntimeError("observe_quiet() needs an idle monitor (idle()); flush() and observe() this step")
        self.cause = "remeasure"  # (what flush() sets when idle; _pend sets the last pairs)
        if self._verdicts.shape[0] != obs.shape[0]:
            self._room(obs.shape[0])
        packed, (behaviour, last, now, noted) = self._packed, note
        if model is not self._fitted or packed is None or packed[0] is not self.stats:  # (_fit's fast case inlined)
            packed = self._fit(model)
        blocks = packed[1]
        asked, full, alarms, learned, abs_td, stopped = self._quiet_kernel.run(model, (
            *model, *blocks, obs, actions, rewards, next_obs, terminals, self.h, self._verdicts, self.edges,
            self.pairs, behaviour, last, now, gamma, noted, q, alpha,
        ))  # fmt: skip
        if full >= 0:
            return self._tested(grow(model), obs, actions, rewards, next_obs, terminals, grow, full), asked, None
        if alarms:
            self._pend(obs, actions, next_obs, terminals, alarms)
        else:  # (_pend's whole work without alarms, at nearly every step)
            self._last_pairs = (obs, actions)
        return model, asked, (abs_td, stopped) if learned else None

    def _room(self, n: int) -> None:
        """Per-environment vectors for a step of ``n`` environments (kept: this runs at every step)."""
        if self._verdicts.shape[0] != n:
            self._verdicts, self.edges, self.pairs = (np.empty(n, np.int64) for _ in range(3))

    def _tested(
        self,
        model: ModelArrays,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminals: np.ndarray,
        grow: Callable[[ModelArrays], ModelArrays],
        start: int,
    ) -> ModelArrays:
        """The step tested from environment ``start`` on, the model grown whenever a successor finds no free slot;
        its verdicts pending. Returns the model."""
        verdicts, edges, pairs = self._verdicts, self.edges, self.pairs  # every entry written below
        while True:
            blocks = self._fit(model)[1]
            full = change_test_batch(
                *model, *blocks, obs, actions, rewards, next_obs, terminals, self.h, start, verdicts, edges, pairs
            )
            if full < 0:
                break
            start = full
            model = grow(model)
        self._pend(obs, actions, next_obs, terminals, int(np.count_nonzero(verdicts)))
        return model

    def _pend(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, terminals: np.ndarray, alarms: int
    ) -> None:
        """The step's ``alarms`` (its verdicts) kept until the model holds the step (:meth:`flush` replaces their
        records)."""
        self._last_pairs = (obs, actions)
        verdicts = self._verdicts
        if alarms:
            for i in np.flatnonzero(verdicts):
                self._pending.append(
                    (int(obs[i]), int(actions[i]), int(verdicts[i]), int(next_obs[i]), bool(terminals[i]))
                )

    def state(self) -> dict[str, Any]:
        """What the monitor carries from one step to the next, as plain data (lists and arrays)."""
        return {
            "remeasuring": self.remeasuring,
            "cause": self.cause,
            "pending": [list(p) for p in self._pending],
            "last_pairs": None if self._last_pairs is None else list(self._last_pairs),
            "stats": None if self.stats is None else self.stats._asdict(),
        }

    def restore(self, state: Mapping[str, Any], model: ModelArrays) -> None:
        """Go on from a :meth:`state` (copied), checked against ``model``: ``ValueError`` naming what does not fit."""
        n_states, n_actions = model.count.shape
        pending = [tuple(int(x) for x in p) for p in state["pending"]]
        for s, a, verdict, s_next, _ in pending:
            if not (0 <= s < n_states and 0 <= a < n_actions and -1 <= s_next < n_states and 0 < verdict <= 3):
                raise ValueError(f"a pending change {(s, a, verdict, s_next)} outside a model of {model.count.shape}")
        last = state["last_pairs"]
        if last is not None:
            last = tuple(np.array(x, np.int64) for x in last)
            if len(last) != 2 or last[0].shape != last[1].shape or last[0].ndim != 1:
                raise ValueError("the last pairs are not two equal-length vectors of states and actions")
            if ((last[0] < 0) | (last[0] >= n_states) | (last[1] < 0) | (last[1] >= n_actions)).any():
                raise ValueError(f"a last pair outside a model of {model.count.shape}")
        self.remeasuring, self.cause = bool(state["remeasuring"]), str(state["cause"])
        self._pending = [(s, a, v, s2, bool(t)) for s, a, v, s2, t in pending]
        self._last_pairs = last
        self.stats = None
        if state["stats"] is not None:
            self._keep(_checked_stats(state["stats"]))

    def _fit(self, model: ModelArrays) -> tuple[ChangeStats, StatsBlocks]:
        """The statistics, made or grown to the model's shape, and the blocks they are views of (what the compiled
        calls take; statistics set from outside are copied into blocks). Checked once per model and statistics
        objects: a record's arrays never change shape, and this runs at every step."""
        packed, stats = self._packed, self.stats
        if model is self._fitted and packed is not None and packed[0] is stats:
            return packed
        slots = model.successor.shape[2]
        if stats is None or stats.cycle_count.shape[:2] != model.count.shape:
            # for an existing record too: the successor test reads the model's counts, and the reward streams
            # start empty (the model keeps one mean per pair, not per slot), to start from the next rewards
            self._keep(empty_blocks(*model.successor.shape))
        elif packed is None or packed[0] is not stats or stats.cycle_count.shape[2] < slots:
            self._keep(with_more_stat_slots(stats, max(slots, stats.cycle_count.shape[2])))
        self._fitted = model
        assert self._packed is not None  # (kept above, or already the statistics' own)
        return self._packed

    def _keep(self, blocks: StatsBlocks) -> None:
        """Statistics from now on: views of ``blocks``."""
        self._packed = (stats_of(*blocks), blocks)
        self.stats = self._packed[0]


def _checked_stats(saved: Mapping[str, Any]) -> StatsBlocks:
    """Saved statistics copied into blocks of their own; ``ValueError`` unless every array has the dtype and shape
    of statistics of that size (compiled code reads them unchecked)."""
    if set(saved) != set(ChangeStats._fields):
        raise ValueError(f"change statistics with fields {sorted(saved)}, expected {sorted(ChangeStats._fields)}")
    count = np.asarray(saved["cycle_count"])
    if count.ndim != 3:
        raise ValueError(f"change statistics of shape {count.shape}, expected (states, actions, slots)")
    blocks = empty_blocks(*count.shape)
    for name, like in zip(ChangeStats._fields, stats_of(*blocks)):
        array = saved[name]
        if not isinstance(array, np.ndarray) or array.dtype != like.dtype or array.shape != like.shape:
            raise ValueError(f"change statistic {name!r} is not a {like.dtype} array of shape {like.shape}")
        like[...] = array
    return blocks
