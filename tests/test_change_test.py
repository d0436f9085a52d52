"""The statistical change test: no alarm on stationary streams, alarms on real changes, records replaced."""

from __future__ import annotations

import numba as nb
import numpy as np
import pytest

from sb3_incrl.core.change_test import (
    NO_CHANGE, REWARD_CHANGE, SUCCESSOR_CHANGE, change_test, empty_stats, replace_record, threshold,
)
from sb3_incrl.core.model import empty_model, record_transition
from sb3_incrl.core.qlearning import EPSILON_GREEDY
from sb3_incrl.core.rng import make_rng, random_uniform
from sb3_incrl.core.stochastic import gaussian, learn_steps, new_cursor, stochastic_table

H = threshold(1e-8)


@nb.njit
def _stream(model, stats, probs, reward_mean, reward_sd, n, h, rng):
    """One pair's outcomes: successor k with probs[k], reward reward_mean[k] + noise; returns the first alarm."""
    for i in range(n):
        u = random_uniform(rng)
        k = 0
        while u >= probs[k] and k < probs.shape[0] - 1:
            u -= probs[k]
            k += 1
        r = reward_mean[k] + reward_sd * gaussian(rng)
        verdict = change_test(model, stats, 0, 0, r, k, False, h)
        record_transition(model, 0, 0, r, k, False)
        if verdict != NO_CHANGE:
            replace_record(model, stats, 0, 0, verdict, k, False)
            return i, verdict
    return -1, NO_CHANGE


def _pair(slots=6):
    return empty_model(1, 1, slots), empty_stats(1, 1, slots)


def test_threshold_follows_the_false_alarm_rate_and_refuses_bad_rates():
    assert threshold(2e-6) == pytest.approx(np.log(1e6))
    for bad in (0.0, 1.0, -1e-3):
        with pytest.raises(ValueError, match="false_alarm_rate"):
            threshold(bad)


@pytest.mark.parametrize("probs", [[1 / 3, 1 / 3, 1 / 3], [0.9, 0.05, 0.05], [1.0]])
@pytest.mark.slow
def test_no_alarm_on_a_stationary_pair(probs):
    model, stats = _pair()
    step, verdict = _stream(model, stats, np.array(probs), np.array([0.0, 1.0, -1.0]), 10.0, 200_000, H, make_rng(3))
    assert (step, verdict) == (-1, NO_CHANGE)
    assert model.count[0, 0] == 200_000


def test_slip_change_is_found_and_the_record_replaced_by_the_new_outcomes():
    model, stats = _pair()
    _stream(model, stats, np.array([1 / 3, 1 / 3, 1 / 3]), np.zeros(3), 0.0, 5000, H, make_rng(0))
    step, verdict = _stream(model, stats, np.array([0.8, 0.1, 0.1]), np.zeros(3), 0.0, 5000, H, make_rng(1))
    assert verdict == SUCCESSOR_CHANGE and 0 <= step < 200
    frequencies = model.successor_count[0, 0, :3] / model.count[0, 0]
    assert model.count[0, 0] <= step + 1  # only outcomes after the change remain
    assert frequencies[0] > 0.6  # the new distribution, not a mix with the old 1/3


def test_a_new_successor_of_a_deterministic_record_is_found_within_a_few_outcomes():
    model, stats = _pair()
    _stream(model, stats, np.array([1.0, 0.0]), np.zeros(2), 0.0, 1000, H, make_rng(0))
    step, verdict = _stream(model, stats, np.array([0.0, 1.0]), np.zeros(2), 0.0, 100, H, make_rng(1))
    assert verdict == SUCCESSOR_CHANGE and step <= 4


def test_noisy_reward_shift_is_found_and_its_mean_replaced():
    model, stats = _pair()
    _stream(model, stats, np.array([1.0]), np.array([0.0]), 10.0, 2000, H, make_rng(0))
    step, verdict = _stream(model, stats, np.array([1.0]), np.array([-100.0]), 10.0, 100, H, make_rng(1))
    assert verdict == REWARD_CHANGE and step <= 3
    assert model.reward_sum[0, 0] / model.count[0, 0] < -60.0  # the new rewards only, not averaged with 2000 old


def test_deterministic_reward_change_is_found_at_the_fourth_visit_and_equal_rewards_never_are():
    model, stats = _pair()
    step, _ = _stream(model, stats, np.array([1.0]), np.array([-0.1]), 0.0, 1000, H, make_rng(0))
    assert step == -1
    step, verdict = _stream(model, stats, np.array([1.0]), np.array([-0.2]), 0.0, 10, H, make_rng(0))
    # ~log(1000 / 2) nats a visit: 6.2, 6.5, 6.0, 5.6 reach h = 19.1 at the 4th (step 3)
    assert (step, verdict) == (3, REWARD_CHANGE)
    assert model.count[0, 0] == 4 and model.reward_sum[0, 0] == pytest.approx(-0.8)  # the new rewards alone


def _two_reward_world(bump_reward: float):
    """State 0 (start), action 0: back to 0 paying -1 (p 0.65) or -100 (p 0.05, CliffWalking's cliff:
    the same successor as the bump), or the terminal 1 (p 0.3); action 1: the terminal 1 paying ``bump_reward``."""
    next_state = np.array([[[0, 0, 1], [1, 1, 1]], [[1, 1, 1], [1, 1, 1]]])
    probability = np.array([[[0.65, 0.05, 0.3], [1.0, 0.0, 0.0]], [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    terminal = np.array([[[False, False, True], [True, True, True]], [[True] * 3, [True] * 3]])
    reward = np.array([[[-1.0, -100.0, 0.0], [bump_reward, 0.0, 0.0]], [[0.0] * 3, [0.0] * 3]])
    return stochastic_table(next_state, probability, terminal, reward, start=0)


@pytest.mark.slow
def test_a_two_reward_successor_is_no_change_and_a_deterministic_reward_change_is_found_in_a_few_visits():
    table = _two_reward_world(-1.0)
    q, model, stats = np.zeros((2, 2)), empty_model(2, 2, 4), empty_stats(2, 2, 4)
    cursor, rng = new_cursor(table), make_rng(3)  # (the rule "equal rewards are deterministic" alarmed here)
    # actions at random: (0, 0) is taken ~5 x 10^4 times, its successor 0 pays -1 or -100 at random
    assert learn_steps(q, model, stats, table, EPSILON_GREEDY, 1.0, 0.1, 0.9, 100, H, 100_000, cursor, rng) \
        == (NO_CHANGE, -1, -1)
    k = int(np.flatnonzero((model.successor[0, 0] == 0) & ~model.successor_terminal[0, 0])[0])
    values, counts = stats.reward_values[0, 0, k], stats.reward_value_n[0, 0, k]
    assert model.count[0, 0] > 45_000 and not stats.reward_varied[0, 0, k] and sorted(values) == [-100.0, -1.0]
    assert counts[values == -100.0][0] / counts.sum() == pytest.approx(1 / 14, abs=0.01)
    start = cursor[3]  # greedy from here: every step takes (0, 1) (Q(0, 1) ~ -1 > Q(0, 0) ~ -11)
    verdict, s, a = learn_steps(q, model, stats, _two_reward_world(-5.0), EPSILON_GREEDY, 0.0, 0.1, 0.9, 100, H,
                                100, cursor, rng)
    assert (verdict, s, a) == (REWARD_CHANGE, 0, 1) and cursor[3] - start <= 3
    assert model.reward_sum[0, 1] / model.count[0, 1] == pytest.approx(-5.0)


def test_change_monitor_replaces_the_record_once_the_model_holds_the_step_and_grows_slots():
    from sb3_incrl.core.change_test import ChangeMonitor
    from sb3_incrl.core.model import with_more_slots

    monitor = ChangeMonitor(1e-8)
    model = empty_model(2, 1, 1)
    grown = []

    def grow(m):
        grown.append(m.successor.shape[2])
        return with_more_slots(m, 2 * m.successor.shape[2])

    def step(s_next):
        nonlocal model
        args = (np.array([0]), np.array([0]), np.array([0.0]), np.array([s_next]), np.array([False]))
        drift = monitor.flush(model)
        model = monitor.observe(model, *args, grow)
        assert record_transition(model, 0, 0, 0.0, s_next, False) >= 0  # what TabularQ does after the callback
        return drift

    assert all(step(0) is None for _ in range(500))
    found = [i for i in range(20) if step(1) is not None]
    assert grown == [1] and len(found) == 1 and found[0] <= 5
    assert model.successor_count[0, 0, 1] == 20  # every new outcome, and of the 500 old ones only the cycle's
    assert model.successor_count[0, 0, 0] <= 3
    assert model.count[0, 0] == model.successor_count[0, 0].sum()


def test_change_monitor_tests_a_float32_reward_as_the_float64_it_is_and_writes_the_step_pairs_and_edges():
    """SB3's VecEnv hands float32 rewards: the test must see them widened, not squared in float32."""
    from sb3_incrl.core.change_test import ChangeMonitor
    from sb3_incrl.core.model import with_more_slots

    rng = np.random.default_rng(0)
    rewards = (rng.normal(0.3, 1.0, 300)).astype(np.float32)
    runs = []
    for dtype in (np.float32, np.float64):
        monitor, model = ChangeMonitor(1e-8), empty_model(3, 2, 2)
        seen = []
        for i, r in enumerate(rewards):
            s_next = i % 3
            step = (np.array([0, 1]), np.array([1, 0]), np.array([r, 1.0], dtype), np.array([s_next, 2]),
                    np.array([False, True]))
            monitor.flush(model)
            model = monitor.observe(model, *step, lambda m: with_more_slots(m, 2 * m.successor.shape[2]))
            seen.append(monitor.edges.tolist())
            assert monitor.pairs.tolist() == [1, 2]  # s * A + a of each environment's step
            for s, a, rr, s2, t in zip(*step):
                assert record_transition(model, s, a, float(rr), s2, t) >= 0
        runs.append((monitor.stats, seen))
    (stats32, seen32), (stats64, seen64) = runs
    assert all(np.array_equal(x, y) for x, y in zip(stats32, stats64))
    assert stats64.cycle_reward_sq[0, 1].sum() > 0.0
    assert seen32 == seen64 and seen64[:4] == [[1, 2], [1, -1], [1, -1], [-1, -1]]  # (0, 1) to 0, 1, 2; (1, 0) to 2
    assert model.successor.shape[2] == 4  # the third successor of (0, 1) grew the record
