"""Stochastic tables in the batch engine, and NS-Gym's worlds as Discrete envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_incrl.core.change_test import empty_stats, threshold
from sb3_incrl.core.model import empty_model
from sb3_incrl.core.qlearning import EPSILON_GREEDY
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.stochastic import (
    STEPS, adapt_after_change, greedy_policy, learn_steps, new_cursor, optimal_values, policy_values,
    stochastic_table, table_from_env,
)
from sb3_incrl.envs.nsgym import NSGymDiscrete, ns_cliff_walking, ns_frozen_lake, slip_change_tables

GAMMA = 0.99


def _fresh(table):
    S, A, K = table.next_state.shape
    return np.zeros((S, A)), empty_model(S, A, K + 2), empty_stats(S, A, K + 2)


def _learn(table, q, model, stats, steps, seed, h=np.inf, adapt=False, target=None, check=1000):
    """Steps of learning; adapts at each alarm when ``adapt``; returns (alarms, first step V >= target or -1)."""
    cursor, rng, alarms, reached = new_cursor(table), make_rng(seed), 0, -1
    while cursor[STEPS] < steps:
        chunk = min(check - cursor[STEPS] % check, steps - cursor[STEPS])
        verdict, s, a = learn_steps(q, model, stats, table, EPSILON_GREEDY, 0.1, 0.1, GAMMA, 200, h, chunk, cursor, rng)
        if verdict:
            alarms += 1
            if adapt:
                adaptation = adapt_after_change(q, model, s, a, 12, GAMMA, 1e-4, 10_000)
                q[:] = adaptation.q
                model = adaptation.model
        if target is not None and cursor[STEPS] % check == 0 and policy_values(table, greedy_policy(q), GAMMA)[table.start] >= target:
            reached = int(cursor[STEPS])
            break
    return alarms, reached


def test_table_from_frozen_lake_merges_repeated_outcomes():
    table = table_from_env(gym.make("FrozenLake-v1", is_slippery=True))
    assert table.next_state.shape == (16, 4, 3) and table.start == 0
    np.testing.assert_allclose(table.probability.sum(axis=2), 1.0)
    # state 0, LEFT: slips left into the border twice (stay) and down once
    outcomes = {int(s): p for s, p in zip(table.next_state[0, 0], table.probability[0, 0]) if p > 0}
    assert outcomes == pytest.approx({0: 2 / 3, 4: 1 / 3})


def test_bad_tables_are_refused_with_the_pair_named():
    ones = np.ones((2, 1, 1))
    with pytest.raises(ValueError, match=r"pair \(1, 0\)"):
        stochastic_table(np.zeros((2, 1, 1)), np.array([[[1.0]], [[0.5]]]), ones, ones, 0)
    with pytest.raises(ValueError, match="outside the state range"):
        stochastic_table(np.zeros((2, 1, 1)), ones, ones, ones, 5)


def test_q_learning_on_slippery_frozen_lake_reaches_the_optimal_value_and_repeats_with_the_seed():
    table = table_from_env(gym.make("FrozenLake-v1", is_slippery=True))
    _, v_star = optimal_values(table, GAMMA)
    runs = []
    for _ in range(2):
        q, model, stats = _fresh(table)
        alarms, _ = _learn(table, q, model, stats, 300_000, seed=0, h=threshold(1e-8))
        runs.append(q)
        assert alarms == 0
        assert model.count.sum() == 300_000
    np.testing.assert_array_equal(runs[0], runs[1])
    value = policy_values(table, greedy_policy(runs[0]), GAMMA)[table.start]
    assert value >= 0.7 * v_star[table.start]  # alpha = 0.1 keeps Q noisy: 0.77 of V* measured
    # the model's successor frequencies estimate P: state 14, RIGHT (slips to 10, 15 = goal, 14)
    frequency = {int(s): n / model.count[14, 2] for s, n in zip(model.successor[14, 2], model.successor_count[14, 2]) if n}
    assert frequency == pytest.approx({10: 1 / 3, 15: 1 / 3, 14: 1 / 3}, abs=0.02)


def test_policy_values_match_value_iteration_for_the_optimal_policy():
    table = table_from_env(gym.make("FrozenLake-v1", map_name="8x8", is_slippery=True))
    q_star, v_star = optimal_values(table, GAMMA)
    np.testing.assert_allclose(policy_values(table, greedy_policy(q_star), GAMMA), v_star, atol=1e-6)


def test_slip_change_through_ns_gym_adapted_beats_continuing_and_scratch():
    before, after = slip_change_tables("frozen_lake", [0.8, 0.1, 0.1], [1 / 3, 1 / 3, 1 / 3])
    np.testing.assert_allclose(sorted(after.probability[9, 1]), [1 / 3, 1 / 3, 1 / 3])
    target = 0.95 * optimal_values(after, GAMMA)[1][after.start]
    h = threshold(1e-8)
    q0, m0, s0 = _fresh(before)
    assert _learn(before, q0, m0, s0, 1_000_000, seed=0, h=h)[0] == 0
    steps = {}
    for name in ("scratch", "continue", "adapted"):
        q, m, st = _fresh(after) if name == "scratch" else (q0.copy(), type(m0)(*(x.copy() for x in m0)),
                                                            type(s0)(*(x.copy() for x in s0)))
        alarms, steps[name] = _learn(after, q, m, st, 1_000_000, seed=1, h=h if name == "adapted" else np.inf,
                                     adapt=name == "adapted", target=target)
        assert steps[name] > 0
    assert steps["adapted"] < steps["continue"] < steps["scratch"]


def test_ns_gym_wrapper_gives_discrete_states_and_a_drift_notice_only_when_p_changes():
    env = ns_frozen_lake(map_name="4x4", slip=[1.0, 0.0, 0.0], changes={3: [0.5, 0.25, 0.25]}, notify_drift=True)
    assert env.observation_space == gym.spaces.Discrete(16)
    state, _ = env.reset(seed=0)
    assert state == 0
    notices = []
    for t in range(12):
        state, _, terminated, truncated, info = env.step(1)
        assert isinstance(state, int)
        notices.append(info.get("drift", False))
        if terminated or truncated:
            env.reset()
    assert notices.count(True) == 1 and notices[3]
    planning = env.get_planning_env()
    assert isinstance(planning, NSGymDiscrete) and planning.observation_space == gym.spaces.Discrete(16)
    assert sorted(planning.transition_table().probability[0, 1]) == pytest.approx([0.25, 0.25, 0.5])


def test_ns_gym_cliff_walking_table_and_bad_wrapping():
    table = ns_cliff_walking(slip=[0.7, 0.1, 0.1, 0.1]).transition_table()
    assert table.next_state.shape[:2] == (48, 4) and table.start == 36
    np.testing.assert_allclose(table.probability.sum(axis=2), 1.0)
    with pytest.raises(ValueError, match="no NS-Gym wrapper"):
        NSGymDiscrete(gym.make("FrozenLake-v1"))


def test_slip_change_problems_build_their_tables_through_ns_gym():
    from sb3_incrl.experiments.problems import SLIP_CHANGES

    for world, old, new in SLIP_CHANGES.values():
        before, after = slip_change_tables(world, old, new)
        assert before.next_state.shape[:2] == after.next_state.shape[:2]  # K: the outcomes each world has
        assert not np.allclose(optimal_values(before, GAMMA)[1], optimal_values(after, GAMMA)[1])
