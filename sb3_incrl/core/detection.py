"""Drift detection, Algorithm 1 of the paper.

A detector-agent explores the new environment with uniformly random actions, episode after
episode. Each pair of the original model E that it takes for the first time counts once
(N_e) and is judged by the drift test (:func:`sb3_incrl.core.model.drift_test`: a reward, a
successor or a termination that departs from the record); a departing pair is a drift pair.
It stops once N_e / N_sum >= rho, tested at the end of an episode as in the paper.

Two drivers share the per-step rule (:func:`observe_detector_step`) and the episode rule
(:func:`detection_goes_on`, :func:`episode_ends`): :func:`detect_drift` steps a gymnasium
environment (what the SB3 callback uses), :func:`detect_drift_on_table` steps a transition
table in compiled code (what the batch engine uses). Both stop at ``max_steps`` so that an
unreachable rho (cells sealed off by the drift) can never loop forever. A pair that shows
more successors than the detector's model has slots grows the model in the gym driver; a
table cannot: it gives each pair one successor, and the table driver's model has a slot for it.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import gymnasium as gym
import numba as nb
import numpy as np

from sb3_incrl.core.model import (
    DEPARTS,
    REWARD_ATOL,
    REWARD_RTOL,
    SLOTS_FULL,
    ModelArrays,
    drift_test,
    empty_model,
    newest_model,
    record_transition,
    with_more_slots,
)
from sb3_incrl.core.qlearning import uniform_action
from sb3_incrl.core.table import TransitionTable

#: ``observe_detector_step`` codes
NEW_PAIR = 1
KNOWN_PAIR = 0
#: a stall rule that lets the paper's detector stop after this many cover times of what it took without a new pair
#: (``stall_window``); the drivers' default is 0 (the paper's rule: rho or the budget), since a hard-to-reach floor
#: (the warehouse) can stall below rho = 0.95
STALL_FACTOR = 10.0


class DetectionResult(NamedTuple):
    """What the detector-agent found.

    ``drift`` marks the drift pairs E_d; ``observed`` is the detector's own model of every
    pair it took (the newest model of those pairs); ``steps`` / ``episodes`` its interaction;
    ``covered`` = N_e, ``n_sum`` = N_sum, ``coverage`` = N_e / N_sum; ``reached`` whether
    coverage >= rho before the step budget ran out (for the local detector: whether its
    neighbourhood was covered). ``taken`` (flat pair indices s * A + a of the pairs the detector
    took) and ``region`` (the states it set out to cover) are given by the detectors of
    :mod:`sb3_incrl.core.local_detection`, so that the newest model can be written in
    O(pairs taken) instead of over every array; None from the paper's detector. ``varying``
    how many of the pairs it judged have a record that varies (several successors or
    rewards), which the exact drift test cannot judge. ``stalled``: the paper's detector stopped because
    its coverage stopped growing (:func:`coverage_stalled`), before rho and before the budget.
    """

    drift: np.ndarray
    observed: ModelArrays
    steps: int
    episodes: int
    covered: int
    n_sum: int
    coverage: float
    reached: bool
    taken: np.ndarray | None = None
    region: np.ndarray | None = None
    varying: int = 0
    stalled: bool = False


@nb.njit(cache=True)
def observe_detector_step(
    original: ModelArrays,
    observed: ModelArrays,
    drift: np.ndarray,
    s: int,
    a: int,
    r: float,
    s_next: int,
    terminal: bool,
    reward_tolerance: float,
) -> int:
    """Algorithm 1, lines 8-16, for one step: record it, count and judge a first visit.

    A pair of E taken for the first time is a drift pair (``drift[s, a]``) when the drift test
    finds it departing from the record. Returns ``NEW_PAIR`` then (N_e += 1), ``KNOWN_PAIR``
    otherwise, or ``SLOTS_FULL`` (nothing recorded) when ``observed`` needs more successor slots.
    """
    first_visit = observed.count[s, a] == 0
    if record_transition(observed, s, a, r, s_next, terminal) == SLOTS_FULL:
        return SLOTS_FULL
    if first_visit and original.count[s, a] > 0:
        if drift_test(original, s, a, r, s_next, terminal, reward_tolerance) == DEPARTS:
            drift[s, a] = True
        return NEW_PAIR
    return KNOWN_PAIR


def varying_pairs(original: ModelArrays, observed: ModelArrays) -> int:
    """Pairs the detector took whose record varies (several successors or rewards): the exact test cannot judge them."""
    several = (
        original.successor[:, :, 1] >= 0 if original.successor.shape[2] > 1 else np.zeros(original.count.shape, bool)
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = original.reward_sum / original.count
    last = original.reward_last
    rewards_vary = np.abs(mean - last) > np.maximum(REWARD_RTOL * np.maximum(np.abs(mean), np.abs(last)), REWARD_ATOL)
    return int(np.count_nonzero((observed.count > 0) & (original.count > 0) & (several | rewards_vary)))


@nb.njit(cache=True)
def coverage_reached(covered: int, n_sum: int, rho: float) -> bool:
    """Algorithm 1, line 20: N_e / N_sum >= rho (an empty model is trivially covered)."""
    return covered >= rho * n_sum


@nb.njit(cache=True)
def detection_goes_on(covered: int, n_sum: int, rho: float, steps: int, max_steps: int) -> bool:
    """Whether the detector starts another episode: coverage not reached and budget left."""
    return not coverage_reached(covered, n_sum, rho) and steps < max_steps


@nb.njit(cache=True)
def stall_window(covered: int, stall_factor: float) -> float:
    """Steps without a new pair after which coverage has stopped growing: ``stall_factor`` times a random
    walk's cover time of the pairs taken so far (c ln c for c pairs, at least 16 pairs' worth), so the wait
    scales with what the detector can reach, not with the model's size. Infinite if ``stall_factor`` <= 0."""
    if stall_factor <= 0.0:
        return np.inf
    c = max(covered, 16)
    return stall_factor * c * np.log(c)


@nb.njit(cache=True)
def coverage_stalled(covered: int, since_new: int, stall_factor: float) -> bool:
    """Whether the detector has gone ``since_new`` steps without a new pair for longer than :func:`stall_window`."""
    return since_new >= stall_window(covered, stall_factor)


@nb.njit(cache=True)
def episode_ends(done: bool, episode_steps: int, max_episode_steps: int, steps: int, max_steps: int) -> bool:
    """Whether the detector's episode ends after this step (the env ended it, or a step cap)."""
    return done or episode_steps >= max_episode_steps or steps >= max_steps


def _start(original: ModelArrays, slots: int) -> tuple[ModelArrays, np.ndarray, int]:
    """The detector's empty model, its drift marks (none yet) and N_sum."""
    n_states, n_actions = original.count.shape
    return (
        empty_model(n_states, n_actions, slots),
        np.zeros((n_states, n_actions), np.bool_),
        int(np.count_nonzero(original.count)),
    )


def _checked_stall_factor(stall_factor: float) -> float:
    if isinstance(stall_factor, bool) or not isinstance(stall_factor, (int, float, np.number)) or stall_factor < 0:
        raise ValueError(f"stall_factor={stall_factor!r} must be a number >= 0 (0: never stop on a stall)")
    return float(stall_factor)


def _result(original, drift, observed, steps, episodes, covered, n_sum, rho, stalled=False) -> DetectionResult:
    return DetectionResult(
        drift=drift,
        observed=observed,
        steps=int(steps),
        episodes=int(episodes),
        covered=int(covered),
        n_sum=int(n_sum),
        coverage=float(covered / n_sum) if n_sum else 1.0,
        reached=bool(coverage_reached(covered, n_sum, rho)),
        varying=varying_pairs(original, observed),
        stalled=stalled and not coverage_reached(covered, n_sum, rho),
    )


def checked_state(value: Any, n_states: int, what: str) -> int:
    """An env's observation as a table index, refused before compiled code if it is not one.

    The detector steps an env the caller chose; an out-of-range state would be an unchecked
    write in the compiled model update, so it is checked here, at the boundary.
    """
    state = int(value)
    if state != value or not 0 <= state < n_states:
        raise ValueError(f"the detector env's {what} {value!r} is not a state of the model [0, {n_states})")
    return state


def checked_step(env: gym.Env, action: int, n_states: int) -> tuple[int, float, bool, bool]:
    """``env.step`` for a detector: (next state, reward, terminated, truncated), with the state and reward checked."""
    s_next, r, terminated, truncated, _ = env.step(action)
    r = float(r)
    if not math.isfinite(r):
        raise ValueError(f"the detector env returned the reward {r} (not finite) for action {action}")
    return checked_state(s_next, n_states, "observation"), r, bool(terminated), bool(truncated)


def detect_drift(
    env: gym.Env,
    original: ModelArrays,
    rho: float,
    max_steps: int,
    max_episode_steps: int,
    reward_tolerance: float,
    rng: np.ndarray,
    seed: int | None = None,
    stall_factor: float = 0.0,
) -> DetectionResult:
    """Run the detector-agent in a gymnasium environment (Discrete spaces, the new layout).

    ``seed`` seeds the environment's first reset; the actions come from ``rng``. It also stops
    when its coverage stops growing (:func:`coverage_stalled`) if ``stall_factor`` > 0 (``STALL_FACTOR``: 10);
    0, the default, is the paper's rule.
    """
    observed, drift, n_sum = _start(original, original.successor.shape[2])
    n_actions = original.count.shape[1]
    covered = steps = episodes = last_new = 0
    stall_factor = _checked_stall_factor(stall_factor)
    while detection_goes_on(covered, n_sum, rho, steps, max_steps) and not coverage_stalled(
        covered, steps - last_new, stall_factor
    ):
        s = checked_state(env.reset(seed=seed if episodes == 0 else None)[0], original.count.shape[0], "reset state")
        episodes += 1
        episode_steps = 0
        while True:
            a = uniform_action(n_actions, rng)
            s_next, r, terminated, truncated = checked_step(env, a, original.count.shape[0])
            code = observe_detector_step(original, observed, drift, s, a, r, s_next, terminated, reward_tolerance)
            while code == SLOTS_FULL:
                observed = with_more_slots(observed, 2 * observed.successor.shape[2])
                code = observe_detector_step(original, observed, drift, s, a, r, s_next, terminated, reward_tolerance)
            covered += code
            steps += 1
            last_new = steps if code == NEW_PAIR else last_new
            episode_steps += 1
            s = s_next
            if episode_ends(
                terminated or truncated, episode_steps, max_episode_steps, steps, max_steps
            ) or coverage_stalled(covered, steps - last_new, stall_factor):
                break
    stalled = bool(coverage_stalled(covered, steps - last_new, stall_factor))
    return _result(original, drift, observed, steps, episodes, covered, n_sum, rho, stalled)


@nb.njit(cache=True)
def _detect_on_table(
    table: TransitionTable,
    original: ModelArrays,
    observed: ModelArrays,
    drift: np.ndarray,
    n_sum: int,
    rho: float,
    max_steps: int,
    max_episode_steps: int,
    reward_tolerance: float,
    rng: np.ndarray,
    stall_factor: float,
) -> tuple[int, int, int, bool]:
    n_actions = table.next_state.shape[1]
    covered = 0
    steps = 0
    episodes = 0
    last_new = 0
    while detection_goes_on(covered, n_sum, rho, steps, max_steps) and not coverage_stalled(
        covered, steps - last_new, stall_factor
    ):
        s = table.start
        episodes += 1
        episode_steps = 0
        while True:
            a = uniform_action(n_actions, rng)
            s_next = table.next_state[s, a]
            done = table.terminal[s, a]
            code = observe_detector_step(
                original, observed, drift, s, a, table.reward[s, a], s_next, done, reward_tolerance
            )
            covered += code
            steps += 1
            if code == NEW_PAIR:
                last_new = steps
            episode_steps += 1
            s = s_next
            if episode_ends(done, episode_steps, max_episode_steps, steps, max_steps) or coverage_stalled(
                covered, steps - last_new, stall_factor
            ):
                break
    return steps, episodes, covered, coverage_stalled(covered, steps - last_new, stall_factor)


def detect_drift_on_table(
    table: TransitionTable,
    original: ModelArrays,
    rho: float,
    max_steps: int,
    max_episode_steps: int,
    reward_tolerance: float,
    rng: np.ndarray,
    stall_factor: float = 0.0,
) -> DetectionResult:
    """The detector-agent on a deterministic transition table (``transition_table()`` of an env); it stops
    as :func:`detect_drift` does."""
    if not isinstance(table, TransitionTable):
        raise TypeError(f"table must be a sb3_incrl.core.table.TransitionTable, got {type(table).__name__}")
    if table.next_state.shape != original.count.shape:
        raise ValueError(f"the table has {table.next_state.shape} (states, actions), the model {original.count.shape}")
    observed, drift, n_sum = _start(original, max(1, original.successor.shape[2]))
    steps, episodes, covered, stalled = _detect_on_table(
        table,
        original,
        observed,
        drift,
        n_sum,
        rho,
        max_steps,
        max_episode_steps,
        reward_tolerance,
        rng,
        _checked_stall_factor(stall_factor),
    )
    return _result(original, drift, observed, steps, episodes, covered, n_sum, rho, bool(stalled))


def merge_detections(first: DetectionResult | None, then: DetectionResult) -> DetectionResult:
    """Two detections of the same drift: the union of their drift pairs and of their observations
    (both saw the new environment), ``then``'s coverage, both interactions. ``first`` None: ``then``."""
    if first is None:
        return then
    taken = None if first.taken is None or then.taken is None else np.union1d(first.taken, then.taken)
    region = None if first.region is None or then.region is None else np.union1d(first.region, then.region)
    return then._replace(
        drift=first.drift | then.drift,
        observed=newest_model(first.observed, then.observed, np.zeros_like(then.drift)),
        steps=first.steps + then.steps,
        episodes=first.episodes + then.episodes,
        taken=taken,
        region=region,
        varying=max(first.varying, then.varying),
    )
