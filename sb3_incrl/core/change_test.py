"""The statistical change test of each pair's recent outcomes against its record (issue 11).

Stochastic pairs (slippery grids) and noisy rewards cannot be judged by comparing one step
with the record. Each pair instead runs two adaptive CUSUM tests (Page 1954, with the
non-anticipating plug-in alternative of Lorden & Pollak 2005) on the outcomes it gives:

* **successors**: the null predicts the next slot (successor and termination) by the pair's
  record, Chinese-restaurant smoothed (``N_k / (N + 1)``, a new successor ``1 / (N + 1)``);
  the alternative by the outcomes since the CUSUM last restarted (its *cycle*), shrunk with
  weight 1 to the uniform over the recorded successors and "a new one";
* **rewards**, per successor slot (r(s, a, s') is what a slip does not change): Hawkins'
  self-starting test (1987). With a Gaussian reward the studentized recursive residual
  ``T = (r - mean) / (sd * sqrt(1 + 1/n))`` of the n previous rewards is exactly Student-t
  with n - 1 degrees of freedom and independent of the past, whatever the unknown mean and
  spread; the alternative is the t shifted by the cycle's mean residual. A record of equal
  rewards is deterministic: a different reward after two equal ones is a change for sure.

Both are likelihood-ratio CUSUMs ``W = max(0, W + log q(x)/p(x))`` with a predictable q
(estimated from the last ``estimator_window(h)`` outcomes of the cycle), so each cycle's
likelihood ratio is a non-negative martingale under "no change" and, by Ville's
inequality, reaches ``e^h`` with probability at most ``e^-h``. A step starts at most one cycle
per test, so the expected number of false alarms per step is at most ``2 e^-h``: the user
gives that rate (``false_alarm_rate``) and ``h = log(2 / false_alarm_rate)``, no tolerances.
(For rewards the bound is exact under Gaussian noise; for successors it holds as the record
grows, since the record then estimates the null; ``benchmarks/bench_false_drift.py`` measures it.)

On an alarm the pair's record is *replaced* by the cycle's outcomes (the outcomes since the
estimated change), not averaged with the old ones: :func:`replace_record`.

The statistics live in :class:`ChangeStats`, beside the model (no kernel that takes a
``ModelArrays`` changes); the slots match the model's successor slots.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba as nb
import numpy as np

from sb3_incrl.core.model import ModelArrays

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


class ChangeStats(NamedTuple):
    """What the change test keeps per pair ``(S, A)`` and per successor slot ``(S, A, K)``.

    Successor test: ``successor_cusum`` W, ``cycle_total`` / ``cycle_count`` the outcomes of
    the current cycle per slot. Reward test, per slot: the record's reward stream (``reward_n``,
    Welford ``reward_mean`` / ``reward_m2``, ``reward_first`` and ``reward_varied``: whether
    two rewards ever differed), ``reward_cusum`` W and the cycle's ``cycle_rewards``,
    ``cycle_reward_sum`` / ``cycle_reward_sq`` (of the rewards) and ``cycle_residual_sum``
    (of the residuals T, for the alternative's shift).
    """

    successor_cusum: np.ndarray
    cycle_total: np.ndarray
    cycle_count: np.ndarray
    reward_n: np.ndarray
    reward_mean: np.ndarray
    reward_m2: np.ndarray
    reward_first: np.ndarray
    reward_varied: np.ndarray
    reward_cusum: np.ndarray
    cycle_rewards: np.ndarray
    cycle_reward_sum: np.ndarray
    cycle_reward_sq: np.ndarray
    cycle_residual_sum: np.ndarray


def empty_stats(n_states: int, n_actions: int, slots: int) -> ChangeStats:
    """Statistics of a model in which no pair was taken yet."""
    pair, slot = (n_states, n_actions), (n_states, n_actions, slots)
    return ChangeStats(
        successor_cusum=np.zeros(pair), cycle_total=np.zeros(pair, np.int64), cycle_count=np.zeros(slot, np.int64),
        reward_n=np.zeros(slot, np.int64), reward_mean=np.zeros(slot), reward_m2=np.zeros(slot),
        reward_first=np.zeros(slot), reward_varied=np.zeros(slot, np.bool_), reward_cusum=np.zeros(slot),
        cycle_rewards=np.zeros(slot, np.int64), cycle_reward_sum=np.zeros(slot), cycle_reward_sq=np.zeros(slot),
        cycle_residual_sum=np.zeros(slot),
    )


def stats_for(model: ModelArrays) -> ChangeStats:
    """Statistics for an existing record: the successor test reads the model's counts; the reward
    streams start empty (the model keeps one mean per pair, not per slot), so the reward test
    starts itself from the next rewards."""
    return empty_stats(*model.successor.shape)


def with_more_stat_slots(stats: ChangeStats, slots: int) -> ChangeStats:
    """A copy of ``stats`` with ``slots`` successor slots (grow it with the model)."""
    n_states, n_actions, k = stats.cycle_count.shape
    grown = empty_stats(n_states, n_actions, slots)
    for old, new in zip(stats, grown):
        if old.ndim == 3:
            new[:, :, :k] = old
        else:
            new[:] = old
    return grown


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
def reward_log_ratio(stats: ChangeStats, s: int, a: int, k: int, r: float) -> tuple[float, float, bool]:
    """(log q/p of reward ``r`` in slot ``k``, its residual T, whether a deterministic record departs).

    Fewer than two rewards recorded (or a new slot) give no evidence: the test is self-starting.
    """
    n = stats.reward_n[s, a, k]
    if n == 0:
        return 0.0, 0.0, False
    if not stats.reward_varied[s, a, k]:
        departs = r != stats.reward_first[s, a, k] and n >= 2
        return 0.0, 0.0, departs
    if n < 2:
        return 0.0, 0.0, False
    sd = math.sqrt(stats.reward_m2[s, a, k] / (n - 1))
    if sd == 0.0:  # rewards that differed by less than rounding: nothing to judge by
        return 0.0, 0.0, False
    residual = (r - stats.reward_mean[s, a, k]) / (sd * math.sqrt(1.0 + 1.0 / n))
    shift = stats.cycle_residual_sum[s, a, k] / (stats.cycle_rewards[s, a, k] + 1.0)
    dof = float(n - 1)
    return _log_t(residual - shift, dof) - _log_t(residual, dof), residual, False


@nb.njit(cache=True, _nrt=False)
def _add_reward(stats: ChangeStats, s: int, a: int, k: int, r: float) -> None:
    """Welford's update of slot k's reward stream."""
    n = stats.reward_n[s, a, k]
    if n == 0:
        stats.reward_first[s, a, k] = r
    elif r != stats.reward_first[s, a, k]:
        stats.reward_varied[s, a, k] = True
    n += 1
    delta = r - stats.reward_mean[s, a, k]
    stats.reward_mean[s, a, k] += delta / n
    stats.reward_m2[s, a, k] += delta * (r - stats.reward_mean[s, a, k])
    stats.reward_n[s, a, k] = n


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
    window = estimator_window(h)
    w = stats.successor_cusum[s, a] + successor_log_ratio(model, stats, s, a, k)
    if w <= 0.0 or stats.cycle_total[s, a] >= window:  # the estimate restarts at this outcome
        stats.cycle_count[s, a, :] = 0
        stats.cycle_total[s, a] = 0
    stats.successor_cusum[s, a] = max(w, 0.0)
    if w >= h:
        verdict = SUCCESSOR_CHANGE
    stats.cycle_count[s, a, k] += 1
    stats.cycle_total[s, a] += 1

    log_ratio, residual, departs = reward_log_ratio(stats, s, a, k, r)
    w = stats.reward_cusum[s, a, k] + log_ratio
    if w <= 0.0 or departs or stats.cycle_rewards[s, a, k] >= window:  # (departs: from this reward alone)
        stats.reward_cusum[s, a, k] = max(w, 0.0) if not departs else 0.0
        stats.cycle_rewards[s, a, k] = 0
        stats.cycle_reward_sum[s, a, k] = 0.0
        stats.cycle_reward_sq[s, a, k] = 0.0
        stats.cycle_residual_sum[s, a, k] = 0.0
    else:
        stats.reward_cusum[s, a, k] = w
    if departs or w >= h:
        verdict = REWARD_CHANGE
    stats.cycle_rewards[s, a, k] += 1
    stats.cycle_reward_sum[s, a, k] += r
    stats.cycle_reward_sq[s, a, k] += r * r
    stats.cycle_residual_sum[s, a, k] += residual
    _add_reward(stats, s, a, k, r)
    return verdict


@nb.njit(cache=True, _nrt=False)
def _restart_reward_stream(stats: ChangeStats, s: int, a: int, k: int) -> None:
    """Slot k's reward stream becomes its cycle's rewards alone."""
    n = stats.cycle_rewards[s, a, k]
    mean = stats.cycle_reward_sum[s, a, k] / n
    stats.reward_n[s, a, k] = n
    stats.reward_mean[s, a, k] = mean
    stats.reward_m2[s, a, k] = max(stats.cycle_reward_sq[s, a, k] - n * mean * mean, 0.0)
    stats.reward_first[s, a, k] = mean
    stats.reward_varied[s, a, k] = stats.reward_m2[s, a, k] > 0.0
    stats.reward_cusum[s, a, k] = 0.0
    stats.cycle_residual_sum[s, a, k] = 0.0


@nb.njit(cache=True, _nrt=False)
def replace_record(model: ModelArrays, stats: ChangeStats, s: int, a: int, verdict: int, s_next: int,
                   terminal: bool) -> None:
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


#: the default of ``false_alarm_rate``: no false drift in 3 x 10 x 10^6 stationary steps measured
#: (slippery FrozenLake 8x8, noisy Maze-v0; docs/drift_tests.md)
DEFAULT_FALSE_ALARM_RATE = 1e-8


@nb.njit(cache=True)
def change_test_batch(model: ModelArrays, stats: ChangeStats, obs: np.ndarray, actions: np.ndarray,
                      rewards: np.ndarray, next_obs: np.ndarray, terminals: np.ndarray, h: float,
                      verdicts: np.ndarray) -> int:
    """``change_test`` for each environment of a vectorised step (before the model records it).

    Writes the verdicts; returns -1, or the index of the first environment whose new successor
    finds no free slot (from there on nothing is tested: grow the model and the statistics, go on).
    """
    for i in range(obs.shape[0]):
        if successor_slot(model, obs[i], actions[i], next_obs[i], terminals[i]) < 0:
            return i
        verdicts[i] = change_test(model, stats, obs[i], actions[i], rewards[i], next_obs[i], terminals[i], h)
    return -1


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
        self._pending: list[tuple[int, int, int, int, bool]] = []
        self._last_pairs: tuple[np.ndarray, np.ndarray] | None = None
        #: why the last mask :meth:`flush` returned was given: "change" (found by the test) or "remeasure"
        self.cause = "change"

    def flush(self, model: ModelArrays) -> np.ndarray | None:
        """Replace the records of the pairs found changed at the last step (re-measuring: forget the
        others'); the (S, A) mask of the pairs to adapt at, or None."""
        drift = np.zeros(model.count.shape, np.bool_)
        for s, a, verdict, s_next, terminal in self._pending:
            replace_record(model, self._fit(model), s, a, verdict, s_next, terminal)
            drift[s, a] = True
        self._pending.clear()
        self.cause = "change" if drift.any() else "remeasure"
        if drift.any() and self.remeasure:
            forget_records(model, self._fit(model), drift)
            self.remeasuring = True
        elif self.remeasuring and self._last_pairs is not None:
            until = estimator_window(self.h)
            for s, a in zip(*self._last_pairs):
                drift[s, a] = evidence_doubled(model, s, a, until)
        self._last_pairs = None
        return drift if drift.any() else None

    def observe(self, model: ModelArrays, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
                next_obs: np.ndarray, terminals: np.ndarray, grow) -> ModelArrays:
        """Test one vectorised step; ``grow(model) -> model`` makes room for new successors. Returns the model."""
        obs, actions = np.asarray(obs, np.int64), np.asarray(actions, np.int64)
        rewards, next_obs = np.asarray(rewards, np.float64), np.asarray(next_obs, np.int64)
        terminals = np.asarray(terminals, np.bool_)
        verdicts = np.zeros(obs.shape[0], np.int64)
        start = 0
        while True:
            full = change_test_batch(model, self._fit(model), obs[start:], actions[start:], rewards[start:],
                                     next_obs[start:], terminals[start:], self.h, verdicts[start:])
            if full < 0:
                break
            start += full
            model = grow(model)
        self._last_pairs = (obs, actions)
        for i in np.flatnonzero(verdicts):
            self._pending.append((int(obs[i]), int(actions[i]), int(verdicts[i]), int(next_obs[i]), bool(terminals[i])))
        return model

    def _fit(self, model: ModelArrays) -> ChangeStats:
        """The statistics, made or grown to the model's shape."""
        if self.stats is None or self.stats.cycle_count.shape[:2] != model.count.shape:
            self.stats = stats_for(model)
        elif self.stats.cycle_count.shape[2] < model.successor.shape[2]:
            self.stats = with_more_stat_slots(self.stats, model.successor.shape[2])
        return self.stats
