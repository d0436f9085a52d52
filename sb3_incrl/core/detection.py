"""Drift detection, Algorithm 1 of the paper (SPEC step 2).

A detector-agent explores the new environment with uniformly random actions, episode after
episode. Each pair of the original model E that it takes for the first time counts once
(N_e); if the reward it observes there differs from the recorded one, the pair is a drift
pair. It stops once N_e / N_sum >= rho, tested at the end of an episode as in the paper.

Two drivers share the per-step rule (:func:`observe_detector_step`) and the stopping rule
(:func:`coverage_reached`): :func:`detect_drift` steps a gymnasium environment (what the SB3
callback uses), :func:`detect_drift_on_table` steps a transition table in compiled code
(what the batch engine uses). Both also stop at ``max_steps`` so that an unreachable rho
(cells sealed off by the drift) can never loop forever.
"""

from __future__ import annotations

from typing import NamedTuple

import gymnasium as gym
import numba as nb
import numpy as np

from sb3_incrl.core.model import SLOTS_FULL, ModelArrays, empty_model, reward_differs, record_transition, with_more_slots
from sb3_incrl.core.qlearning import uniform_action

#: ``observe_detector_step`` codes
NEW_PAIR = 1
KNOWN_PAIR = 0


class DetectionResult(NamedTuple):
    """What the detector-agent found.

    ``drift`` marks the drift pairs E_d; ``observed`` is the detector's own model of every
    pair it took (the newest model of those pairs); ``steps`` / ``episodes`` its interaction;
    ``covered`` = N_e, ``n_sum`` = N_sum, ``coverage`` = N_e / N_sum; ``reached`` whether
    coverage >= rho before the step budget ran out (for the local detector: whether its
    neighbourhood was covered). ``taken`` (flat pair indices s * A + a of the pairs the detector
    took) and ``region`` (the states it set out to cover) are given by the detectors of
    :mod:`sb3_incrl.core.local_detection`, so that the newest model can be written in
    O(pairs taken) instead of over every array; None from the paper's detector.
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
    """Algorithm 1, lines 8-16, for one step: record it, count and compare a first visit.

    Returns ``NEW_PAIR`` when (s, a) is in E and taken for the first time (N_e += 1),
    ``KNOWN_PAIR`` otherwise, or ``SLOTS_FULL`` (nothing recorded) when ``observed`` needs
    more successor slots.
    """
    first_visit = observed.count[s, a] == 0
    if record_transition(observed, s, a, r, s_next, terminal) == SLOTS_FULL:
        return SLOTS_FULL
    if first_visit and original.count[s, a] > 0:
        if reward_differs(original, s, a, r, reward_tolerance):
            drift[s, a] = True
        return NEW_PAIR
    return KNOWN_PAIR


@nb.njit(cache=True)
def coverage_reached(covered: int, n_sum: int, rho: float) -> bool:
    """Algorithm 1, line 20: N_e / N_sum >= rho (an empty model is trivially covered)."""
    return covered >= rho * n_sum


def _result(drift, observed, steps, episodes, covered, n_sum, rho) -> DetectionResult:
    return DetectionResult(
        drift=drift,
        observed=observed,
        steps=int(steps),
        episodes=int(episodes),
        covered=int(covered),
        n_sum=int(n_sum),
        coverage=float(covered / n_sum) if n_sum else 1.0,
        reached=bool(coverage_reached(covered, n_sum, rho)),
    )


def detect_drift(
    env: gym.Env,
    original: ModelArrays,
    rho: float,
    max_steps: int,
    max_episode_steps: int,
    reward_tolerance: float,
    rng: np.ndarray,
    seed: int | None = None,
) -> DetectionResult:
    """Run the detector-agent in a gymnasium environment (Discrete spaces, the new layout).

    ``seed`` seeds the environment's first reset; the actions come from ``rng``.
    """
    n_states, n_actions = original.count.shape
    observed = empty_model(n_states, n_actions, original.successor.shape[2])
    drift = np.zeros((n_states, n_actions), np.bool_)
    n_sum = int(np.count_nonzero(original.count))
    covered = steps = episodes = 0
    while not coverage_reached(covered, n_sum, rho) and steps < max_steps:
        s, _ = env.reset(seed=seed if episodes == 0 else None)
        s = int(s)
        episodes += 1
        for _ in range(max_episode_steps):
            a = uniform_action(n_actions, rng)
            s_next, r, terminated, truncated, _ = env.step(a)
            s_next = int(s_next)
            code = observe_detector_step(original, observed, drift, s, a, float(r), s_next, terminated, reward_tolerance)
            while code == SLOTS_FULL:
                observed = with_more_slots(observed, 2 * observed.successor.shape[2])
                code = observe_detector_step(original, observed, drift, s, a, float(r), s_next, terminated, reward_tolerance)
            covered += code
            steps += 1
            s = s_next
            if terminated or truncated or steps >= max_steps:
                break
    return _result(drift, observed, steps, episodes, covered, n_sum, rho)


@nb.njit(cache=True)
def _detect_on_table(
    next_state, reward, terminal, start, original, observed, drift, n_sum, rho, max_steps, max_episode_steps,
    reward_tolerance, rng,
):
    n_actions = next_state.shape[1]
    covered = 0
    steps = 0
    episodes = 0
    while not coverage_reached(covered, n_sum, rho) and steps < max_steps:
        s = start
        episodes += 1
        for _ in range(max_episode_steps):
            a = uniform_action(n_actions, rng)
            s_next = next_state[s, a]
            done = terminal[s, a]
            code = observe_detector_step(original, observed, drift, s, a, reward[s, a], s_next, done, reward_tolerance)
            if code == SLOTS_FULL:
                raise ValueError("the detector's model has too few successor slots for this table")
            covered += code
            steps += 1
            s = s_next
            if done or steps >= max_steps:
                break
    return steps, episodes, covered


def detect_drift_on_table(
    next_state: np.ndarray,
    reward: np.ndarray,
    terminal: np.ndarray,
    start: int,
    original: ModelArrays,
    rho: float,
    max_steps: int,
    max_episode_steps: int,
    reward_tolerance: float,
    rng: np.ndarray,
) -> DetectionResult:
    """The detector-agent on a deterministic transition table (``transition_table()`` of an env)."""
    n_states, n_actions = original.count.shape
    observed = empty_model(n_states, n_actions, original.successor.shape[2])
    drift = np.zeros((n_states, n_actions), np.bool_)
    n_sum = int(np.count_nonzero(original.count))
    steps, episodes, covered = _detect_on_table(
        next_state, reward, terminal, start, original, observed, drift, n_sum, rho, max_steps, max_episode_steps,
        reward_tolerance, rng,
    )
    return _result(drift, observed, steps, episodes, covered, n_sum, rho)
