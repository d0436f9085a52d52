"""IncrementalAdapt's detector modes and its timing beside a surprise: a notice, an info key, a periodic check."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import ChangeTest, ExactTest, Local, Neighbourhood, NoDetector, Periodic, Remeasure, Route, Uniform
from sb3_incrl.envs import DriftSchedule

from conftest import greedy_steps, pretrained, table_of

MAZE = "sb3_incrl/Maze-v0"
SIMPLE = "sb3_incrl/SimpleMaze-v0"
OBSTACLE = {"kind": "add_obstacle", "cell": [13, 10]}
#: removing this obstacle of SimpleMaze opens a 5-step route beside the learned 7-step one
SHORTCUT = {"kind": "remove_obstacle", "cell": [9, 3]}


def pretrained_model(env: gym.Env, env_id: str, epsilon: float, seed: int = 0) -> TabularQ:
    q, arrays = pretrained(env_id, seed)
    model = TabularQ("TabularPolicy", env, learning_rate=0.01, exploration_initial_eps=epsilon,
                     exploration_final_eps=epsilon, seed=seed)
    model.q_table[:] = q
    model.env_model.arrays = arrays
    return model


def after(env_id: str, drift: dict):
    env = gym.make(env_id)
    getattr(env.unwrapped, drift["kind"])(drift["cell"])
    return table_of(env)


@pytest.mark.parametrize("detector", ["uniform", "local", "none", "route", "local-route"])
def test_each_detector_mode_adapts_to_an_unannounced_drift(detector: str) -> None:
    env = DriftSchedule(gym.make(MAZE), [{"at_timestep": 10, **OBSTACLE}])
    model = pretrained_model(env, MAZE, epsilon=0.1)
    adapt = IncrementalAdapt(test="exact", detector=detector, update="neighbourhood")
    model.learn(3_000, callback=adapt)
    first = adapt.history[0]
    assert first["cause"] == "surprise" and first["detector"] == detector and first["timestep"] > 10
    (trigger,) = first["trigger"]
    assert [trigger["state"], trigger["action"]] in first["drift_pair_list"]
    assert greedy_steps(model.q_table, after(MAZE, OBSTACLE)) == 43  # the new optimal route
    steps = first["detector_steps"]
    if detector == "uniform":
        assert steps > 10_000 and first["coverage_reached"]
    elif detector in ("local", "local-route"):  # the route check after it takes no step: the detour is known
        assert 0 < steps < 2_000 and first["coverage_reached"]
    else:
        assert steps == 0 and model.detector_timesteps == 0
    assert len(adapt.history) <= 2  # at most the other move into the obstacle, once


def shortcut_run(epsilon: float, steps: int, **kwargs) -> tuple[TabularQ, IncrementalAdapt]:
    """A greedy learner on SimpleMaze; the shortcut opens after 20 steps; it never surprises the learner."""
    env = DriftSchedule(gym.make(SIMPLE), [{"at_timestep": 20, **SHORTCUT}])
    model = pretrained_model(env, SIMPLE, epsilon)
    adapt = IncrementalAdapt.paper(**kwargs)
    model.learn(steps, callback=adapt)
    return model, adapt


def test_a_shortcut_is_never_found_without_a_notice_or_a_check() -> None:
    model, adapt = shortcut_run(0.0, 2_000)
    assert adapt.history == [] and model.detector_timesteps == 0
    assert greedy_steps(model.q_table, after(SIMPLE, SHORTCUT)) == 7


def test_info_key_announces_the_drift_at_its_step() -> None:
    model, adapt = shortcut_run(0.0, 200, notice_key="drift")  # DriftSchedule sets info["drift"]
    (record,) = adapt.history
    assert record["cause"] == "notice" and record["timestep"] == 20 and record["trigger"] == []
    assert {tuple(p) for p in record["drift_pair_list"]} <= {(99, 1), (110, 3), (112, 2)} and record["drift_pairs"]
    assert greedy_steps(model.q_table, after(SIMPLE, SHORTCUT)) == 5


def test_notify_drift_runs_the_detector_at_the_next_step() -> None:
    env = gym.make(SIMPLE)
    model = pretrained_model(env, SIMPLE, 0.0)
    adapt = IncrementalAdapt.paper()
    model.learn(100, callback=adapt)
    assert adapt.history == []
    env.unwrapped.remove_obstacle(SHORTCUT["cell"])
    adapt.notify_drift()
    model.learn(100, callback=adapt, reset_num_timesteps=False)
    (record,) = adapt.history
    assert record["cause"] == "notice" and record["timestep"] == 101
    assert greedy_steps(model.q_table, after(SIMPLE, SHORTCUT)) == 5


def lake_after_a_notice(notice: bool) -> tuple[IncrementalAdapt, TabularQ]:
    """A learner of the slippery 4x4 lake (the automatic test turns statistical), put on the deterministic lake and
    learning 500 steps, told of the drift or not."""
    model = TabularQ("TabularPolicy", gym.make("FrozenLake-v1", map_name="4x4", is_slippery=True), gamma=0.95,
                     exploration_fraction=0.2, seed=1)
    adapt = IncrementalAdapt()
    model.learn(20_000, callback=adapt)
    assert adapt._monitor is not None and adapt.history == []
    model.set_env(gym.make("FrozenLake-v1", map_name="4x4", is_slippery=False))
    if notice:
        adapt.notify_drift()
    model.learn(500, callback=adapt, reset_num_timesteps=False)
    return adapt, model


def test_a_notice_while_the_change_test_judges_is_not_acted_on_and_says_so() -> None:
    """A stochastic world: no detector can tell a drift from chance, so the change test alone finds the change;
    the notice leaves the run as it would be without it, with one warning."""
    with pytest.warns(UserWarning, match="notice came while the change test judges"):
        adapt, model = lake_after_a_notice(notice=True)
    quiet, unnotified = lake_after_a_notice(notice=False)
    assert [r["cause"] for r in adapt.history] == [r["cause"] for r in quiet.history] == ["change"]
    assert np.array_equal(model.q_table, unnotified.q_table)


def test_periodic_check_finds_a_shortcut_within_its_budget() -> None:
    model, adapt = shortcut_run(0.0, 2_000, check=Periodic(500, Uniform(max_steps=5_000)))
    (record,) = adapt.history
    assert record["cause"] == "check" and record["timestep"] == 500 and record["detector_steps"] <= 5_000
    assert greedy_steps(model.q_table, after(SIMPLE, SHORTCUT)) == 5
    # the later checks find nothing: they cost their steps and write no record
    assert model.detector_timesteps > record["detector_steps"]


@pytest.mark.parametrize("kwargs, match", [
    ({"detector": "random"}, r"detector='random' is unknown; allowed: \['local', 'local-route', 'none', 'route', 'uniform'\]"),
    ({"detector": {"local": {"radius": -1}}}, r"radius=-1 must be an integer >= 0"),
    ({"test": "bayes"}, r"test='bayes' is unknown"),
    ({"test": ChangeTest(), "detector": Uniform()}, r"detector=Uniform\(.*\) would never run with test=ChangeTest"),
    ({"test": ExactTest(), "update": Remeasure()}, r"update=Remeasure\(.*\) re-measures after a statistical change"),
    ({"test": ChangeTest(), "check": Periodic(500)}, r"check=Periodic\(.*\) needs a test with an exact part"),
    ({"test": ChangeTest(), "notice_key": "drift"}, r"notice_key='drift' needs a test with an exact part"),
    ({"detector": NoDetector(), "detector_env": gym.make(SIMPLE)}, r"detector_env=.* is never explored"),
])
def test_invalid_strategies_are_refused(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        IncrementalAdapt(**kwargs)


@pytest.mark.parametrize("make, match", [
    (lambda: Periodic(0), r"every=0 must be an integer >= 1"),
    (lambda: Periodic(500, Local(1)), r"needs a detector that needs no surprise"),
    (lambda: Local(radius=-1), r"radius=-1 must be an integer >= 0"),
    (lambda: Route(max_steps=0), r"max_steps=0 must be an integer >= 1"),
    (lambda: Uniform(stall_factor=-1), r"stall_factor=-1.0 is outside the allowed range"),
    (lambda: ChangeTest(false_alarm_rate=1.0), r"false_alarm_rate=1.0 must be in \(0, 1\)"),
    (lambda: Neighbourhood(m=-2), r"m=-2 must be an integer >= 0 or None"),
])
def test_invalid_strategy_objects_are_refused(make, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make()
    with pytest.raises(TypeError, match=r"a detector chain takes detectors other than NoDetector"):
        Local(1) >> NoDetector()
