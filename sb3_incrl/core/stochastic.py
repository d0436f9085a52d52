"""Stochastic worlds in the batch engine: successor distributions as ``(S, A, K)`` arrays.

A :class:`StochasticTable` holds, for each pair, K outcomes (next state, probability,
terminal flag, reward) and an optional Gaussian reward noise. :func:`learn_steps` runs
Q-learning over it in compiled code with the very functions ``TabularQ.learn`` runs per step
(``select_action``, ``q_update``, ``record_transition``) plus the statistical change test of
:mod:`sb3_incrl.core.change_test`, sampling successors from the project's seeded stream.
Builders take gymnasium toy-text ``P`` dicts (FrozenLake, CliffWalking, NS-Gym's planning
env) or a deterministic table; :func:`optimal_values` / :func:`policy_values` evaluate
policies exactly on the true table.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numba as nb
import numpy as np

from sb3_incrl.core.change_test import (
    NO_CHANGE,
    REMEASURED,
    ChangeStats,
    change_test,
    evidence_doubled,
    forget_records,
    replace_record,
)
from sb3_incrl.core.detection import DetectionResult
from sb3_incrl.core.model import SLOTS_FULL, ModelArrays, empty_model, record_transition
from sb3_incrl.core.qlearning import q_update, select_action
from sb3_incrl.core.rng import random_uniform
from sb3_incrl.core.scheme import Adaptation, adapt_q_table


class StochasticTable(NamedTuple):
    """``next_state`` int64, ``probability`` float64, ``terminal`` bool, ``reward`` float64, all
    ``(S, A, K)`` (unused outcomes have probability 0); ``start`` the first state of every episode;
    ``reward_sd`` the sd of Gaussian noise added to every reward (0: none)."""

    next_state: np.ndarray
    probability: np.ndarray
    terminal: np.ndarray
    reward: np.ndarray
    start: int
    reward_sd: float


def stochastic_table(
    next_state: Any, probability: Any, terminal: Any, reward: Any, start: int, reward_sd: float = 0.0
) -> StochasticTable:
    """Check shapes, ranges and that each pair's probabilities sum to 1, once, before any kernel."""
    next_state = np.ascontiguousarray(next_state, dtype=np.int64)
    probability = np.ascontiguousarray(probability, dtype=np.float64)
    terminal = np.ascontiguousarray(terminal, dtype=np.bool_)
    reward = np.ascontiguousarray(reward, dtype=np.float64)
    if next_state.ndim != 3 or any(x.shape != next_state.shape for x in (probability, terminal, reward)):
        raise ValueError(
            "next_state, probability, terminal and reward must share one (states, actions, outcomes) shape; got "
            f"{next_state.shape}, {probability.shape}, {terminal.shape}, {reward.shape}"
        )
    n_states = next_state.shape[0]
    if next_state.min() < 0 or next_state.max() >= n_states:
        raise ValueError(
            f"next_state holds states outside [0, {n_states}): min {next_state.min()}, max {next_state.max()}"
        )
    if probability.min() < 0.0 or not np.allclose(probability.sum(axis=2), 1.0, atol=1e-9):
        bad = np.argwhere(~np.isclose(probability.sum(axis=2), 1.0, atol=1e-9) | (probability < 0).any(axis=2))[0]
        raise ValueError(
            f"the outcome probabilities of pair {tuple(int(x) for x in bad)} must be >= 0 and sum to 1, "
            f"got {probability[tuple(bad)].tolist()}"
        )
    if not np.all(np.isfinite(reward)):
        raise ValueError(f"reward holds non-finite values at {np.argwhere(~np.isfinite(reward))[0].tolist()}")
    if not (math.isfinite(reward_sd) and reward_sd >= 0.0):
        raise ValueError(f"reward_sd={reward_sd!r} must be a finite number >= 0")
    start = int(start)
    if not 0 <= start < n_states:
        raise ValueError(f"start={start} is outside the state range [0, {n_states})")
    return StochasticTable(next_state, probability, terminal, reward, start, float(reward_sd))


def from_deterministic(
    next_state: np.ndarray, reward: np.ndarray, terminal: np.ndarray, start: int, reward_sd: float = 0.0
) -> StochasticTable:
    """A deterministic ``(S, A)`` table (``transition_table()`` of the project's envs) as K = 1 outcomes."""
    next_state = np.asarray(next_state)
    return stochastic_table(
        next_state[..., None],
        np.ones(next_state.shape + (1,)),
        np.asarray(terminal)[..., None],
        np.asarray(reward)[..., None],
        start,
        reward_sd,
    )


def table_from_p(p: Mapping[int, Mapping[int, list]], start: int, reward_sd: float = 0.0) -> StochasticTable:
    """From a toy-text ``P[s][a] = [(probability, next_state, reward, terminated), ...]``.

    Outcomes with the same next state, termination and reward are merged (FrozenLake lists a
    slip into a border twice); outcomes of probability 0 are dropped.
    """
    n_states, n_actions = len(p), len(p[0])
    merged: list[list[dict[tuple[int, bool, float], float]]] = []
    for s in range(n_states):
        row = []
        for a in range(n_actions):
            outcomes: dict[tuple[int, bool, float], float] = {}
            for prob, s_next, r, done in p[s][a]:
                if prob > 0.0:
                    key = (int(s_next), bool(done), float(r))
                    outcomes[key] = outcomes.get(key, 0.0) + float(prob)
            row.append(outcomes)
        merged.append(row)
    k = max(len(outcomes) for row in merged for outcomes in row)
    shape = (n_states, n_actions, k)
    next_state, probability = np.zeros(shape, np.int64), np.zeros(shape)
    terminal, reward = np.zeros(shape, np.bool_), np.zeros(shape)
    for s, row in enumerate(merged):
        for a, outcomes in enumerate(row):
            next_state[s, a, :] = s
            for j, ((s_next, done, r), prob) in enumerate(outcomes.items()):
                next_state[s, a, j], terminal[s, a, j], reward[s, a, j], probability[s, a, j] = s_next, done, r, prob
    return stochastic_table(next_state, probability, terminal, reward, start, reward_sd)


def table_from_env(env: Any, reward_sd: float = 0.0) -> StochasticTable:
    """From a toy-text env's current ``P`` (gymnasium's FrozenLake / CliffWalking, or NS-Gym's
    wrappers and their ``get_planning_env()``); the start is the env's start state."""
    inner = env.unwrapped
    while not hasattr(inner, "P") and hasattr(inner, "env"):  # a wrapper that is its own unwrapped (ToyTextDrifts)
        inner = inner.env.unwrapped
    if not hasattr(inner, "P"):
        raise ValueError(
            f"{type(inner).__name__} has no toy-text transition dict P; give a FrozenLake or CliffWalking env"
        )
    if hasattr(inner, "start_state_index"):
        start = int(inner.start_state_index)
    else:
        start = int(np.argmax(inner.initial_state_distrib))
    return table_from_p(inner.P, start, reward_sd)


@nb.njit(cache=True, _nrt=False)
def sample_outcome(table: StochasticTable, s: int, a: int, rng: np.ndarray) -> int:
    """The index of the outcome (s, a) leads to, drawn with the table's probabilities."""
    u = random_uniform(rng)
    last = 0
    for k in range(table.probability.shape[2]):
        p = table.probability[s, a, k]
        if p > 0.0:
            last = k
            if u < p:
                return k
            u -= p
    return last  # rounding left u just above the total


@nb.njit(cache=True, _nrt=False)
def gaussian(rng: np.ndarray) -> float:
    """A standard normal number from the stream (Box-Muller)."""
    u = 1.0 - random_uniform(rng)  # in (0, 1]
    return math.sqrt(-2.0 * math.log(u)) * math.cos(2.0 * math.pi * random_uniform(rng))


#: ``cursor`` entries of :func:`learn_steps`: state, step within the episode, episodes ended, steps taken
STATE, EPISODE_STEP, EPISODES, STEPS = range(4)


def new_cursor(table: StochasticTable) -> np.ndarray:
    """Where :func:`learn_steps` starts: the table's start, no step taken."""
    return np.array([table.start, 0, 0, 0], np.int64)


@nb.njit(cache=True)
def learn_steps(
    q: np.ndarray,
    model: ModelArrays,
    stats: ChangeStats,
    table: StochasticTable,
    exploration: int,
    param: float,
    alpha: float,
    gamma: float,
    max_episode_steps: int,
    h: float,
    n_steps: int,
    cursor: np.ndarray,
    rng: np.ndarray,
    stop_at_episode_end: bool = False,
    measure_until: int = 0,
) -> tuple[int, int, int]:
    """Q-learning for ``n_steps`` steps over a stochastic table, with the change test on each step.

    Continues from ``cursor`` (updated in place), so a run can be cut into calls (to change the
    exploration, evaluate the policy, or adapt). Stops right after a step whose change test
    alarms, the pair's record already replaced: returns (verdict, state, action) of that step,
    ``(NO_CHANGE, -1, -1)`` when the steps ran out. ``h = inf`` learns without the test.
    ``stop_at_episode_end``: also stop when an episode ends (``(NO_CHANGE, -1, -1)``, the cursor at
    the start), so that a caller can work episode by episode (an exploration schedule per episode).

    ``measure_until`` > 0 while the records are re-measured (after :func:`remeasure_after_change`):
    also stops after a step that doubles a pair's new evidence (its count reaches a power of
    two, up to ``measure_until``), returning ``(REMEASURED, state, action)``, to re-plan from the
    records then: the doubling rule of UCRL2 (Jaksch, Ortner & Auer 2010), at most
    log2(measure_until) + 1 re-plans per pair (if that step also ended an episode, the cursor
    is at the start).
    """
    for _ in range(n_steps):
        s = cursor[STATE]
        a = select_action(q, s, exploration, param, rng)
        k = sample_outcome(table, s, a, rng)
        s_next = table.next_state[s, a, k]
        done = table.terminal[s, a, k]
        r = table.reward[s, a, k]
        if table.reward_sd > 0.0:
            r += table.reward_sd * gaussian(rng)
        verdict = change_test(model, stats, s, a, r, s_next, done, h) if h < np.inf else NO_CHANGE
        if record_transition(model, s, a, r, s_next, done) == SLOTS_FULL:
            raise ValueError("the model has too few successor slots for this table")
        if verdict != NO_CHANGE:
            replace_record(model, stats, s, a, verdict, s_next, done)
        q_update(q, s, a, r, s_next, done, alpha, gamma)
        cursor[STEPS] += 1
        cursor[EPISODE_STEP] += 1
        if done or cursor[EPISODE_STEP] >= max_episode_steps:
            cursor[STATE] = table.start
            cursor[EPISODE_STEP] = 0
            cursor[EPISODES] += 1
        else:
            cursor[STATE] = s_next
        if verdict != NO_CHANGE:
            return verdict, s, a
        if evidence_doubled(model, s, a, measure_until):
            return REMEASURED, s, a
        if stop_at_episode_end and cursor[EPISODE_STEP] == 0:
            return NO_CHANGE, -1, -1
    return NO_CHANGE, -1, -1


def _backup(table: StochasticTable, v: np.ndarray, gamma: float) -> np.ndarray:
    """Q(s, a) = sum_k p_k (r_k + gamma V(s'_k)), no bootstrap past a terminal outcome."""
    continuation = np.where(table.terminal, 0.0, gamma)
    return (table.probability * (table.reward + continuation * v[table.next_state])).sum(axis=2)


def optimal_values(
    table: StochasticTable, gamma: float, theta: float = 1e-10, max_iterations: int = 1_000_000
) -> tuple[np.ndarray, np.ndarray]:
    """(Q*[S, A], V*[S]) by value iteration on the true table (expected rewards: the noise averages out)."""
    v = np.zeros(table.next_state.shape[0])
    for _ in range(max_iterations):
        q = _backup(table, v, gamma)
        v_new = q.max(axis=1)
        if np.abs(v_new - v).max() < theta:
            return q, v_new
        v = v_new
    raise RuntimeError(f"value iteration did not converge in {max_iterations} sweeps")


def policy_values(table: StochasticTable, policy: np.ndarray, gamma: float) -> np.ndarray:
    """V^pi[S] of a deterministic policy (an action per state), exactly: (I - gamma P_pi) V = R_pi."""
    states = np.arange(table.next_state.shape[0])
    prob, nxt = table.probability[states, policy], table.next_state[states, policy]
    go_on = prob * np.where(table.terminal[states, policy], 0.0, 1.0)
    transition = np.zeros((states.size, states.size))
    np.add.at(transition, (np.repeat(states, nxt.shape[1]), nxt.ravel()), go_on.ravel())
    expected_reward = (prob * table.reward[states, policy]).sum(axis=1)
    return np.linalg.solve(np.eye(states.size) - gamma * transition, expected_reward)


def greedy_policy(q: np.ndarray) -> np.ndarray:
    """First-index argmax of Q per state (how ``TabularPolicy`` acts deterministically)."""
    return np.asarray(q).argmax(axis=1)


def adapt_after_change(
    q: np.ndarray, model: ModelArrays, s: int, a: int, m: int, gamma: float, theta: float, max_sweeps: int
) -> Adaptation:
    """The scheme after the change test flagged (s, a): its record is already the new one, so the
    pair is the drift pair, found from the learner's own steps (no detector-agent); its m-degree
    neighbourhood is swept on the model and fused into Q."""
    drift = np.zeros(q.shape, np.bool_)
    drift[s, a] = True
    found = DetectionResult(drift, empty_model(q.shape[0], q.shape[1], 1), 0, 0, 0, 0, 1.0, True)
    return adapt_q_table(q, model, found, m, gamma, theta, max_sweeps)


def remeasure_after_change(
    q: np.ndarray,
    model: ModelArrays,
    stats: ChangeStats,
    verdict: int,
    s: int,
    a: int,
    m: int,
    gamma: float,
    theta: float,
    max_sweeps: int,
) -> Adaptation:
    """:func:`adapt_after_change` that re-measures: after a change found at (s, a) (not a
    ``REMEASURED`` re-plan) every other pair's record is forgotten first (``forget_records``),
    so the sweep backs up only records of the new world; learn on with ``learn_steps(...,
    measure_until=estimator_window(h))``."""
    if verdict != REMEASURED:
        keep = np.zeros(model.count.shape, np.bool_)
        keep[s, a] = True
        forget_records(model, stats, keep)
    return adapt_after_change(q, model, s, a, m, gamma, theta, max_sweeps)
