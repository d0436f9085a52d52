"""One change is one history record (a slip change, with the exact test and with AutoTest), the history stays
bounded over a long run, and a reward below float32's normal range is no drift."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import AutoTest, ExactTest, NoDetector, Sweep
from sb3_incrl.callbacks import record_varies
from sb3_incrl.core.detection import varying_pairs
from sb3_incrl.core.model import DEPARTS, SAME, VARIES, drift_test, empty_model, record_transition
from sb3_incrl.envs import DriftSchedule
from sb3_incrl.envs.toy_text import ToyTextDrifts

SLIP_AT = 4_000

STRATEGIES = {
    # before one change was one record, a slip change wrote one record per slipping step: 10,906 in 4 x 10^4 steps
    "exact, no detector": lambda: IncrementalAdapt(test=ExactTest(), detector=NoDetector()),
    "exact, local-route": lambda: IncrementalAdapt(test=ExactTest()),  # 60 records before
    "paper": IncrementalAdapt.paper,  # 5 records before
    "auto (the default)": IncrementalAdapt,  # 9 records before
    "auto, no detector": lambda: IncrementalAdapt(test=AutoTest(), detector=NoDetector()),  # 10,906 before
}


def slip_change(adapt: IncrementalAdapt, after: int, seed: int = 0) -> TabularQ:
    """A deterministic 4x4 FrozenLake learned for SLIP_AT steps, then slippery (p = 0.2) for ``after`` steps."""
    env = DriftSchedule(
        ToyTextDrifts(gym.make("FrozenLake-v1", is_slippery=False)),
        drifts=[{"at_timestep": SLIP_AT, "kind": "set_slip", "p": 0.2}],
    )
    model = TabularQ("TabularPolicy", env, learning_rate=0.1, gamma=0.95, exploration_fraction=0.1, seed=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the exact test's one warning about a stochastic pair
        model.learn(SLIP_AT + after, callback=adapt)
    return model


@pytest.mark.parametrize("name", list(STRATEGIES))
def test_a_slip_change_is_one_record_with_its_replans_inside(name: str) -> None:
    adapt = STRATEGIES[name]()
    model = slip_change(adapt, 8_000)
    history = adapt.history
    assert 1 <= len(history) <= 2  # 1 measured for every strategy and seeds 0-2
    first = history[0]
    assert first["timestep"] > SLIP_AT and first["stochastic"]
    assert first["merged"] + first["stochastic_pairs"] >= 1  # what would have been further records counts inside
    assert first["drift_pairs"] == len(first["drift_pair_list"]) >= 1
    assert [r["drift"] for r in history] == list(range(1, len(history) + 1))
    assert model.adaptation_history == history
    assert np.isfinite(model.q_table).all()


def test_the_change_tests_later_detections_of_a_change_stay_inside_its_record() -> None:
    # the test finds a change's rarely visited pairs ever later: gaps longer than merge_window, but shorter than the
    # record has been open, still count inside it (with a 500-step window: 3 records before, measured); the sweep
    # without optimism, whose learner visits the pairs this run was measured on (the mechanism is the update's own)
    adapt = IncrementalAdapt(test=AutoTest(), detector=NoDetector(), update=Sweep(continual=True))
    adapt.merge_window = 500
    slip_change(adapt, 8_000)
    assert len(adapt.history) <= 2
    first = adapt.history[0]
    assert first["stochastic"] and first["merged"] >= 1
    assert first["last_timestep"] - first["timestep"] > adapt.merge_window


def test_the_exact_test_counts_a_slipping_pair_inside_its_change() -> None:
    adapt = STRATEGIES["exact, no detector"]()
    slip_change(adapt, 8_000)
    (record,) = adapt.history
    # every pair that slipped again is in the record, re-planned inside it (41 pairs, 78 re-plans measured)
    assert record["drift_pairs"] >= 10 and record["stochastic_pairs"] >= 10
    assert record["replans"] >= record["merged"] + record["stochastic_pairs"] - 1


@pytest.mark.parametrize("name", ["exact, no detector", "auto (the default)"])
def test_the_history_stays_bounded_over_a_long_run(name: str) -> None:
    adapt = STRATEGIES[name]()
    model = slip_change(adapt, 6_000)
    early = len(adapt.history)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model.learn(24_000, callback=adapt, reset_num_timesteps=False)
    assert len(adapt.history) <= early + 1  # five times the steps: no new record (measured), at most one
    assert len(adapt.history) <= 2


def test_a_deterministic_drift_keeps_its_own_record() -> None:
    """Obstacle-like drifts are untouched by the merging: a deterministic world's record is no stochastic change."""
    env = gym.make("FrozenLake-v1", is_slippery=False)
    model = TabularQ("TabularPolicy", env, learning_rate=0.1, gamma=0.95, exploration_fraction=0.1, seed=0)
    adapt = IncrementalAdapt(test=ExactTest(), detector=NoDetector())
    model.learn(3_000, callback=adapt)
    arrays = model.env_model.arrays
    s, a = np.argwhere(arrays.count > 20)[0]
    arrays.reward_sum[s, a] = arrays.count[s, a] * 0.5  # the pair's reward "was" 0.5: the next visit departs
    arrays.reward_last[s, a] = 0.5
    model.learn(3_000, callback=adapt, reset_num_timesteps=False)
    (record,) = adapt.history
    assert record["drift_pair_list"] == [[int(s), int(a)]]
    assert not record["stochastic"] and record["merged"] == record["stochastic_pairs"] == record["replans"] == 0


# ------------------------------------------------------------- rewards below float32's normal range
@pytest.mark.parametrize("r", [1e-39, 1e-44, 1e-46, -3e-40, 2e-45])
def test_a_reward_below_float32_normal_range_agrees_with_its_float32_hand_over(r: float) -> None:
    handed_over = float(np.float32(r))  # what SB3's VecEnv gives the callback: 9.8e-45 for 1e-44, 0 for 1e-46
    model = empty_model(1, 1, 2)
    for _ in range(3):
        record_transition(model, 0, 0, r, 0, False)  # a record in float64 (the detector's, the engine's)
    assert drift_test(model, 0, 0, handed_over, 0, False, 0.0) == SAME
    assert drift_test(model, 0, 0, r, 1, False, 0.0) == DEPARTS  # a successor change is still a drift
    record_transition(model, 0, 0, handed_over, 0, False)  # the learner's own record, mixed with the detector's
    assert drift_test(model, 0, 0, handed_over, 0, False, 0.0) == SAME
    assert not record_varies(model)
    observed = empty_model(1, 1, 2)
    record_transition(observed, 0, 0, r, 0, False)
    assert varying_pairs(model, observed) == 0


def test_rewards_above_float32_normal_range_are_still_told_apart() -> None:
    model = empty_model(1, 1, 2)
    record_transition(model, 0, 0, 0.0, 0, False)
    assert drift_test(model, 0, 0, 1e-37, 0, False, 0.0) == DEPARTS
    record_transition(model, 0, 0, 1e-37, 0, False)
    assert drift_test(model, 0, 0, 0.0, 0, False, 0.0) == VARIES


def test_a_tiny_step_reward_recorded_in_float64_is_no_drift_through_learn() -> None:
    """The learner's steps come as float32 (9.8e-45 for a step reward of 1e-44); records written in float64 (as
    the detector writes them) agree with them: no drift, no warning (before: a drift at every recorded pair)."""
    r = 1e-44
    env = gym.make("sb3_incrl/SimpleMaze-v0", step_reward=r)
    model = TabularQ("TabularPolicy", env, gamma=0.95, seed=0)
    model.learn(1_000)
    arrays = model.env_model.arrays
    stepped = (arrays.count > 0) & (arrays.reward_last != 0) & (np.abs(arrays.reward_last) < 1e-30)
    assert stepped.sum() > 20 and (arrays.reward_last[stepped] == np.float32(r)).all()
    arrays.reward_sum[stepped] = arrays.count[stepped] * r  # as the detector records them: float64
    arrays.reward_last[stepped] = r
    for adapt in (IncrementalAdapt(test=ExactTest(), detector=NoDetector()), IncrementalAdapt()):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            model.learn(2_000, callback=adapt, reset_num_timesteps=False)
        assert adapt.history == [] and adapt._monitor is None
