"""Optimism that grows with time on the pairs that may hide a better route (Dyna-Q+'s bonus, restricted).

A sweep that makes Q the recorded model's values is certainty-equivalent: a pair the learner never took
keeps its initial value, and a move recorded as a bump is believed blocked for ever. When the better route
runs through such a pair (an untried move off the learned route, a wall that has opened), nothing draws the
learner back to it; only epsilon's random steps can. Sutton & Barto's Dyna-Q+ adds a bonus
``kappa * sqrt(tau)`` to every pair untried for ``tau`` steps. Here the bonus goes only to the pairs whose
record cannot tell whether a better route lies behind them:

- an **untried** pair at a state the learner has acted from, and
- a pair recorded as a **bump**: one outcome, back to its own state, not terminal (a wall that may have
  opened: what it pays if it has is the usual reward, not the bump's penalty).

Each pays ``base``, the most common reward of the recorded pairs that are not bumps (what a step pays),
plus the bonus; it is valued as staying where it is, if that is worth more than what its record says;
``tau`` is the steps the pair has waited (an untried pair: since its state was first acted from, or since
learning started). While the learned route is worth more than the bonus, nothing changes; the longer a
pair waits, the more it is worth, until the learner goes and tries it. The value is the fixed point of
that self-loop: ``c / (1 - gamma)`` when staying is the state's best choice (``c`` = base + bonus), else,
for an untried pair, ``c + gamma * V_other`` (``V_other`` the state's best other pair; a bump keeps its
record's value until staying wins), and never more than ``cap``, the most the learner has seen the world
pay (the largest of Q's values and of the recorded |rewards|): the bonus grows without bound, and
uncapped, after a long stationary phase every waiting pair would outbid every route (Dyna-Q+'s failure
on LoCA).

Every wall within reach is retried once its bonus outbids the route, which costs steps on every world
whether or not a wall opened; so a bump retried and found still blocked waits ``BUMP_BACKOFF`` times
longer before its next retry (an exploring step into it meanwhile does not shorten that wait).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba as nb
import numpy as np

from sb3_incrl.core.model import ModelArrays, is_bump
from sb3_incrl.core.sweeping import expected_backup


class Optimism(NamedTuple):
    """What the bonus of a pair is computed from: ``last[s, a]``, the learner step from which each pair's
    bonus grows (when it was last taken, or its state first acted from; for a retried bump, later), ``now``
    the learner's step, ``kappa`` the bonus per square root of a step in reward units (0: no optimism),
    ``base`` the reward assumed for an optimistic pair, ``cap`` the most an optimistic pair may be worth."""

    last: np.ndarray
    now: int
    kappa: float
    base: float
    cap: float


#: no optimism: every value is the record's (what the paper's scheme and the batch engine's baselines use)
NO_OPTIMISM = Optimism(np.zeros((1, 1), np.int64), 0, 0.0, 0.0, np.inf)


@nb.njit(cache=True, _nrt=False, inline="always")  # a per-pair leaf: no reference counting, inlined
def acted_from(model: ModelArrays, s: int) -> bool:
    """Whether the learner has taken any action at ``s``."""
    for a in range(model.count.shape[1]):
        if model.count[s, a] > 0:
            return True
    return False


@nb.njit(cache=True, _nrt=False, inline="always")  # a per-pair leaf: no reference counting, inlined
def optimistic_value(q: np.ndarray, model: ModelArrays, opt: Optimism, s: int, a: int, gamma: float) -> float:
    """The pair's value as a self-loop paying its reward plus ``kappa * sqrt(tau)``; -inf where no optimism
    applies (kappa 0, a pair whose record shows where it leads, an untried pair at a state never acted from)."""
    if opt.kappa == 0.0:
        return -np.inf
    n = model.count[s, a]
    untried = n == 0
    if untried:
        if not acted_from(model, s):
            return -np.inf
    elif not is_bump(model, s, a):
        return -np.inf
    c = opt.base + opt.kappa * math.sqrt(max(opt.now - opt.last[s, a], 0))
    other = -np.inf
    for b in range(q.shape[1]):
        if b != a:
            other = max(other, q[s, b])
    stay = c / (1.0 - gamma)
    if stay >= other:
        return min(stay, opt.cap)
    return min(c + gamma * other, opt.cap) if untried else -np.inf


#: a bump retried and found still blocked waits BUMP_BACKOFF times longer than it had before its next retry
BUMP_BACKOFF = 1000


@nb.njit(cache=True, _nrt=False)
def note_pair(q: np.ndarray, model: ModelArrays, last: np.ndarray, s: int, a: int, now: int, gamma: float) -> bool:
    """Pair (s, a) taken at ``now``, before the record holds it; whether the values of s's pairs must be
    propagated again: s is acted from for the first time (its untried pairs start waiting, and become
    optimistic), or the pair is a bump valued above its record by its bonus, which the step has just reset (a
    bump retried waits ``BUMP_BACKOFF`` times the wait it had). Only a bump: any other recorded pair is valued
    by its record alone, and one that stands above it lags a stochastic record's moving mean, which the
    continual plan of moved records follows (asking here would plan at about every other step of such a world)."""
    first = not acted_from(model, s)
    bump = model.count[s, a] > 0 and is_bump(model, s, a)  # (a recorded pair: s was acted from)
    raised = bump and q[s, a] > expected_backup(q, model, s, a, gamma)
    if first:
        for b in range(last.shape[1]):
            last[s, b] = now
    if bump:
        last[s, a] = max(last[s, a], now + (BUMP_BACKOFF - 1) * (now - last[s, a]))
    else:
        last[s, a] = now
    return first or raised


@nb.njit(cache=True, _nrt=False)
def note_taken(
    q: np.ndarray,
    model: ModelArrays,
    last: np.ndarray,
    obs: np.ndarray,
    actions: np.ndarray,
    now: int,
    gamma: float,
    out: np.ndarray,
) -> int:
    """:func:`note_pair` for each environment of a VecEnv step; the pairs of the states to propagate again are
    written to ``out`` (flat s * A + a), then -1 (``out`` holds one more than every pair of the step's states);
    their number returned."""
    n = 0
    n_actions = q.shape[1]
    for i in range(obs.shape[0]):
        s = obs[i]
        if note_pair(q, model, last, s, actions[i], now, gamma):
            for b in range(n_actions):
                out[n] = s * n_actions + b
                n += 1
    out[n] = -1
    return n


@nb.njit(cache=True, _nrt=False)
def note_steps(
    q: np.ndarray,
    count: np.ndarray,
    reward_sum: np.ndarray,
    reward_last: np.ndarray,
    successor: np.ndarray,
    successor_count: np.ndarray,
    successor_terminal: np.ndarray,
    last: np.ndarray,
    obs: np.ndarray,
    actions: np.ndarray,
    now: int,
    gamma: float,
    out: np.ndarray,
) -> int:
    """:func:`note_taken` with the record passed array by array (numba types a tuple of arrays in Python,
    microseconds a call, and this runs at every step the exact test does not judge)."""
    model = ModelArrays(count, reward_sum, reward_last, successor, successor_count, successor_terminal)
    return note_taken(q, model, last, obs, actions, now, gamma, out)


#: an optimistic update raises its pairs' bonus every max(REFRESH_STEPS, pairs / REFRESH_PAIRS) learner steps:
#: each refresh is one pass over the pairs, so its cost per step stays that of REFRESH_PAIRS pairs
REFRESH_STEPS = 100
REFRESH_PAIRS = 50


def refresh_every(n_pairs: int) -> int:
    """Learner steps between two raises of the bonus (each one pass over the ``n_pairs`` pairs)."""
    return max(REFRESH_STEPS, n_pairs // REFRESH_PAIRS)


def optimism_cap(q: np.ndarray, kappa: float, optimism: float) -> float:
    """The most an optimistic pair may be worth: the largest of Q's values and of the recorded |rewards|
    (``kappa / optimism``); 0 while kappa is (nothing recorded: no optimism). One pass over Q."""
    return max(float(q.max()), kappa / optimism) if kappa else 0.0


@nb.njit(cache=True)
def bump_pairs(model: ModelArrays) -> np.ndarray:
    """bool[S, A]: the recorded pairs whose record is a bump (:func:`~sb3_incrl.core.model.is_bump`)."""
    n_states, n_actions = model.count.shape
    out = np.zeros((n_states, n_actions), np.bool_)
    for s in range(n_states):
        for a in range(n_actions):
            out[s, a] = model.count[s, a] > 0 and is_bump(model, s, a)
    return out


def bonus_weight(optimism: float, model: ModelArrays) -> tuple[float, float]:
    """(kappa in reward units: ``optimism`` x the largest recorded |reward|, the most common reward of the recorded
    pairs that are not bumps, what a step pays: what an optimistic pair is assumed to pay); (0, 0) before anything is
    recorded. Bumps are left out of that count: in a corridor maze about half the pairs are walls, and a count over
    every pair could make the bump's penalty the "usual" reward (the bonus then outgrows it only after ~10^5 steps).
    Only bumps recorded: the most common of theirs. One pass over the pairs."""
    seen = model.count > 0
    if not seen.any():
        return 0.0, 0.0
    rewards = model.reward_sum[seen] / model.count[seen]
    moves = seen & ~bump_pairs(model)
    usual = model.reward_sum[moves] / model.count[moves] if moves.any() else rewards
    values, counts = np.unique(np.round(usual, 9), return_counts=True)
    return optimism * float(np.abs(rewards).max()), float(values[np.argmax(counts)])
