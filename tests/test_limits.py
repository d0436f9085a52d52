"""The physical limit: exact on chains solved by hand, and what the learner's own code samples."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_incrl.core.model import empty_model
from sb3_incrl.core.qlearning import EXPLORATIONS, run_episodes
from sb3_incrl.core.rng import make_rng
from sb3_incrl.envs import value_iteration
from sb3_incrl.experiments.engine import Protocol
from sb3_incrl.experiments.limits import behaviour_policy, expected_episode_length, physical_limit
from sb3_incrl.experiments.problems import PROBLEMS, Tables

GAMMA = 0.9


def _tables(next_state, reward, terminal, start=0) -> Tables:
    return Tables(np.array(next_state), np.array(reward, float), np.array(terminal), start, 0, 0.0)


def _fork() -> Tables:
    """State 0 forks into 1 or 2 (equally good: a tie of Q*); 1 ends or bumps in place; 2 ends or goes back to 0."""
    return _tables([[1, 2], [1, 1], [2, 0]], [[0, 0], [1, -1], [1, 0]], [[False, False], [True, False], [True, False]])


def _q_star(tables: Tables) -> np.ndarray:
    return value_iteration(tables.next_state, tables.reward, tables.terminal, GAMMA)[0]


def test_a_tie_of_q_star_is_broken_at_random_or_by_the_first_action_as_asked() -> None:
    """By hand, epsilon = 1/2, two actions: t1 = 1 / (1 - eps/2) = 4/3, t2 = 1 + (eps/2) t0;
    random ties: t0 = 1 + t1/2 + t2/2 -> 52/21; first-index: t0 = 1 + 3/4 t1 + 1/4 t2 -> 12/5."""
    tables = _fork()
    q = _q_star(tables)
    assert q[0, 0] == q[0, 1]
    for ties, expected in (("random", 52 / 21), ("first", 12 / 5)):
        pi = behaviour_policy(q, "epsilon_greedy", 0.5, ties)
        result = expected_episode_length(tables, pi, 10_000)
        assert result.steps == pytest.approx(expected, rel=1e-12)
        assert not result.exact_cap and result.cap_bound < 1e-9


def test_the_episode_cap_is_the_truncated_geometric_sum() -> None:
    """One state: action 0 ends, action 1 stays. eps = 1: T is geometric(1/2), E[min(T, 3)] = 1 + 1/2 + 1/4."""
    tables = _tables([[0, 0]], [[1, -1]], [[True, False]])
    pi = behaviour_policy(_q_star(tables), "epsilon_greedy", 1.0)
    capped = expected_episode_length(tables, pi, 3)
    assert capped.exact_cap and capped.steps == pytest.approx(1.75, rel=1e-12)
    assert expected_episode_length(tables, pi, 10_000).steps == pytest.approx(2.0, rel=1e-12)


def test_softmax_is_boltzmann_over_q_star() -> None:
    tables = _tables([[0, 0]], [[1, -1]], [[True, False]])
    q = _q_star(tables)  # Q*(0, 0) = 1, Q*(0, 1) = -1 + 0.9
    p_end = 1.0 / (1.0 + np.exp((q[0, 1] - q[0, 0]) / 0.5))
    result = expected_episode_length(tables, behaviour_policy(q, "softmax", 0.5), 10_000)
    assert result.steps == pytest.approx(1.0 / p_end, rel=1e-12)


def test_a_policy_that_never_ends_is_refused() -> None:
    tables = _tables([[0, 0]], [[0, 0]], [[False, False]])
    with pytest.raises(ValueError, match="never ends an episode"):
        expected_episode_length(tables, behaviour_policy(np.zeros((1, 2)), "epsilon_greedy", 0.1), 100)
    with pytest.raises(ValueError, match="ties 'last' is unknown"):
        behaviour_policy(np.zeros((1, 2)), "epsilon_greedy", 0.1, "last")


@pytest.mark.parametrize("exploration, param", [("epsilon_greedy", 0.3), ("softmax", 8.0)])
def test_the_learners_own_code_acting_with_q_star_samples_the_exact_expectation(exploration: str, param: float) -> None:
    """run_episodes with alpha = 0 acts with Q* and never changes it: its mean episode length over 4000
    episodes is within 4 standard errors of the exact expectation on SimpleMaze-v0 after the drift."""
    tables = PROBLEMS["simple-maze"].tables(True)
    q = _q_star(tables)
    frozen = q.copy()
    steps = run_episodes(q, empty_model(*q.shape), tables.table,
                         EXPLORATIONS[exploration], np.full(4000, param), 0.0, GAMMA, 10_000, make_rng(3))
    np.testing.assert_array_equal(q, frozen)
    exact = expected_episode_length(tables, behaviour_policy(q, exploration, param), 10_000).steps
    se = steps.std(ddof=1) / np.sqrt(steps.size)
    assert exact > tables.optimal_steps + 1  # exploration costs something: the check is not trivial
    assert abs(steps.mean() - exact) < 4 * se, (steps.mean(), exact, se)


def test_the_limit_of_the_protocol_sums_its_episodes() -> None:
    tables = PROBLEMS["simple-maze"].tables(True)
    protocol = Protocol(episodes=1000)
    limit = physical_limit(tables, protocol, "epsilon_greedy")
    assert limit.per_episode.shape == (1000,)
    assert limit.total == pytest.approx(limit.per_episode.sum())
    assert limit.per_episode[-1] == pytest.approx(tables.optimal_steps)  # epsilon = 0 after episode 900
    assert np.all(np.diff(limit.per_episode) <= 1e-9)  # less exploration, shorter episodes
    assert 11_000 < limit.total < 12_000 and limit.cap_bound < 1e-9
    first = physical_limit(tables, protocol, "epsilon_greedy", ties="first")
    assert first.per_episode[-1] == pytest.approx(tables.optimal_steps) and first.total != limit.total
