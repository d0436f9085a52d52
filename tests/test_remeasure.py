"""Re-measuring after a slip change: the records become the new world's only, and Q its optimum."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import ChangeTest, ExactTest, Remeasure
from sb3_incrl.core.change_test import (
    NO_CHANGE, REMEASURED, empty_stats, estimator_window, forget_records, threshold,
)
from sb3_incrl.core.model import empty_model
from sb3_incrl.core.neighbourhood import neighbourhood
from sb3_incrl.core.qlearning import EPSILON_GREEDY
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.stochastic import (
    STEPS, adapt_after_change, greedy_policy, learn_steps, new_cursor, optimal_values, policy_values,
    remeasure_after_change, table_from_env,
)
from sb3_incrl.envs import DriftSchedule
from sb3_incrl.envs.toy_text import ToyTextDrifts

GAMMA = 0.99
H = threshold(1e-8)


def _lake_tables():
    """FrozenLake 4x4, gymnasium's uniform slip, then 0.8 / 0.1 / 0.1 (``set_slip(0.2)``)."""
    env = ToyTextDrifts(gym.make("FrozenLake-v1", is_slippery=True))
    before = table_from_env(env)
    env.set_slip(0.2)
    return before, table_from_env(env)


def _distribution(next_state, weight, s, a):
    """{successor: weight} of pair (s, a) over its slots (weights of a slot repeated are summed)."""
    out: dict[int, float] = {}
    for x, w in zip(next_state[s, a], weight[s, a]):
        if w > 0:
            out[int(x)] = out.get(int(x), 0.0) + float(w)
    total = sum(out.values())
    return {x: w / total for x, w in out.items()}


def _error(model, table, s, a):
    """The largest gap between the record's successor frequencies and the table's probabilities."""
    record = _distribution(model.successor, model.successor_count, s, a)
    return max(abs(record.get(x, 0.0) - p) for x, p in _distribution(table.next_state, table.probability, s, a).items())


def _pretrained(before, seed):
    S, A, K = before.next_state.shape
    q, model, stats = np.zeros((S, A)), empty_model(S, A, K + 2), empty_stats(S, A, K + 2)
    verdict, _, _ = learn_steps(q, model, stats, before, EPSILON_GREEDY, 0.1, 0.1, GAMMA, 100, H, 200_000,
                                new_cursor(before), make_rng(seed))
    assert verdict == NO_CHANGE  # stationary: no false drift
    return q, model, stats


def _after_change(after, q, model, stats, steps, seed, remeasure):
    """Learn on the changed lake; adapt at each alarm (re-measuring or not). Returns (model, changes, re-plan counts)."""
    cursor, rng, changes, replans, measuring = new_cursor(after), make_rng([seed, 1]), [], [], False
    while cursor[STEPS] < steps:
        left = steps - cursor[STEPS]
        verdict, s, a = learn_steps(q, model, stats, after, EPSILON_GREEDY, 0.1, 0.1, GAMMA, 100, H, left, cursor, rng,
                                    False, estimator_window(H) if measuring else 0)
        if verdict == REMEASURED:
            replans.append(int(model.count[s, a]))
        elif verdict != NO_CHANGE:
            changes.append((int(cursor[STEPS]), s, a))
        if verdict != NO_CHANGE and remeasure:
            adaptation = remeasure_after_change(q, model, stats, verdict, s, a, 12, GAMMA, 1e-6, 10_000)
            measuring = True
        elif verdict != NO_CHANGE:
            adaptation = adapt_after_change(q, model, s, a, 12, GAMMA, 1e-6, 10_000)
        if verdict != NO_CHANGE:
            q[:] = adaptation.q
            model = adaptation.model
    return model, changes, replans


def test_forget_records_keeps_the_changed_pair_and_clears_every_other_record():
    before, _ = _lake_tables()
    _, model, stats = _pretrained(before, seed=0)
    kept = (model.count[4, 0], model.successor_count[4, 0].copy())
    keep = np.zeros(model.count.shape, np.bool_)
    keep[4, 0] = True
    forget_records(model, stats, keep)
    assert model.count[4, 0] == kept[0] and np.array_equal(model.successor_count[4, 0], kept[1])
    assert model.count.sum() == kept[0] and (model.successor[~keep] == -1).all()
    assert stats.reward_n.sum() == stats.reward_n[4, 0].sum() and stats.cycle_total[~keep].sum() == 0
    # the sweep can only back up pairs with a record: the neighbourhood of (4, 0) is (4, 0) alone
    assert neighbourhood(model, np.array([4 * 4 + 0]), 12).pairs.tolist() == [16]


def test_remeasured_records_are_the_new_slip_alone_and_q_reaches_the_new_optimum():
    before, after = _lake_tables()
    q_star, v_star = optimal_values(after, GAMMA)
    q, model, stats = _pretrained(before, seed=0)
    steps = 30_000
    model, changes, replans = _after_change(after, q, model, stats, steps, seed=0, remeasure=True)
    assert changes and changes[0][0] < 1000  # the first change found within 1000 steps (155 measured)
    # re-plans at doublings only, up to the test's window (248 measured)
    assert replans and all(n & (n - 1) == 0 and n <= estimator_window(H) for n in replans)
    # no old outcome is left: the records hold at most the steps since the change
    assert model.count.sum() <= steps
    for s, a in [(4, 0), (14, 2), (1, 3)]:  # often-taken pairs: their records estimate the new P
        assert model.count[s, a] >= 1000
        assert _error(model, after, s, a) < 0.03
    assert policy_values(after, greedy_policy(q), GAMMA)[after.start] >= 0.95 * v_star[after.start]  # 0.98 measured
    # a sweep from the re-measured records lands on Q* where they are long (within 0.013 measured)
    swept = adapt_after_change(q, model, after.start, int(q[after.start].argmax()), 12, GAMMA, 1e-8, 100_000).q
    long = model.count >= 300
    assert long.sum() >= 10 and np.abs(swept - q_star)[long].max() < 0.05


def test_without_re_measuring_old_and_new_outcomes_stay_mixed():
    """What the re-measuring removes: an often-taken pair's record still averages both slips."""
    before, after = _lake_tables()
    q, model, stats = _pretrained(before, seed=0)
    model, changes, _ = _after_change(after, q, model, stats, 30_000, seed=0, remeasure=False)
    assert changes
    assert model.count.sum() > 30_000  # pre-change outcomes are still in the records (82 504 measured)
    stale = [(s, a) for s, a in zip(*np.nonzero(model.count >= 100))
             if _error(model, after, s, a) > 0.1]
    assert len(stale) >= 5  # records still mostly the old slip, which a sweep would back up (20 measured)


@pytest.mark.slow
def test_sb3_loop_re_measures_after_a_slip_change():
    drift_at = 60_000
    env = DriftSchedule(ToyTextDrifts(gym.make("FrozenLake-v1", is_slippery=True)),
                        drifts=[{"at_timestep": drift_at, "kind": "set_slip", "p": 0.2}])
    model = TabularQ("TabularPolicy", env, learning_rate=0.1, gamma=GAMMA, exploration_fraction=0.1, seed=0)
    adapt = IncrementalAdapt(test=ChangeTest(), update=Remeasure())
    model.learn(drift_at + 20_000, callback=adapt)
    assert adapt.history and all(record["timestep"] > drift_at for record in adapt.history)
    assert adapt._monitor.remeasuring
    first = adapt.history[0]  # one record per change, its re-plans counted inside it
    assert first["cause"] == "change" and first["replans"] > 50  # re-plans as records double (225 measured)
    assert all(record["cause"] == "change" for record in adapt.history)
    arrays = model.env_model.arrays
    assert arrays.count.sum() <= 20_000  # the records hold the new slip's outcomes alone (19 949 measured)
    after = table_from_env(env.unwrapped)
    s, a = np.unravel_index(np.argmax(arrays.count), arrays.count.shape)
    assert arrays.count[s, a] >= 500  # (4, 0): 8 204 outcomes, frequencies within 0.002 of P measured
    assert _distribution(arrays.successor, arrays.successor_count, s, a) == pytest.approx(
        _distribution(after.next_state, after.probability, s, a), abs=0.05)


def test_remeasure_needs_the_statistical_test():
    with pytest.raises(ValueError, match=r"update=Remeasure\(.*\) re-measures after a statistical change"):
        IncrementalAdapt(test=ExactTest(), update=Remeasure())
    with pytest.raises(TypeError, match="Remeasure\\(plan='yes'\\) takes an update other than Remeasure"):
        Remeasure(plan="yes")
