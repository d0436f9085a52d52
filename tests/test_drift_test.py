"""The one drift test (``core.model.drift_test``): float32 against float64 rewards, successor and
termination drifts, records that vary; through ``model.learn`` on a -0.1 step maze and on a new hole."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback

from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import ChangeTest, Neighbourhood
from sb3_incrl.core.model import DEPARTS, SAME, VARIES, drift_test, empty_model, newest_model, record_transition
from sb3_incrl.envs import DriftSchedule
from sb3_incrl.envs.toy_text import ToyTextDrifts

SIMPLE = "sb3_incrl/SimpleMaze-v0"
UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
#: the moves into the two obstacles of the journal's SimpleMaze drift
SIMPLE_DRIFT_PAIRS = {(76, DOWN), (87, RIGHT), (89, LEFT), (99, RIGHT), (101, LEFT), (112, UP)}


def recorded(*steps: tuple[float, int, bool]):
    """A model in which pair (0, 0) was observed with these (reward, next state, terminal) steps."""
    model = empty_model(4, 2)
    for r, s_next, terminal in steps:
        record_transition(model, 0, 0, r, s_next, terminal)
    return model


def test_float32_rewards_match_a_float64_running_mean() -> None:
    model = recorded(*[(-0.1, 1, False)] * 3)
    assert model.reward_sum[0, 0] / 3 == -0.10000000000000002  # the running mean is off in its last bits
    assert drift_test(model, 0, 0, float(np.float32(-0.1)), 1, False, 0.0) == SAME
    assert drift_test(model, 0, 0, -0.1, 1, False, 0.0) == SAME
    assert drift_test(model, 0, 0, -0.1001, 1, False, 0.0) == DEPARTS
    assert drift_test(model, 0, 0, -100.0, 1, False, 0.0) == DEPARTS
    small = recorded(*[(-0.001, 1, False)] * 5)  # the authors' step reward: still told from 0 and -0.002
    assert drift_test(small, 0, 0, float(np.float32(-0.001)), 1, False, 0.0) == SAME
    assert drift_test(small, 0, 0, 0.0, 1, False, 0.0) == DEPARTS
    assert drift_test(small, 0, 0, -0.002, 1, False, 0.0) == DEPARTS
    assert drift_test(model, 1, 0, 5.0, 2, True, 0.0) == SAME  # never recorded: nothing to compare


def test_successor_and_termination_departures() -> None:
    model = recorded((0.0, 1, False), (0.0, 1, False))
    assert drift_test(model, 0, 0, 0.0, 2, False, 0.0) == DEPARTS  # leads elsewhere
    assert drift_test(model, 0, 0, 0.0, 1, True, 0.0) == DEPARTS  # same cell, now ends the episode
    assert drift_test(model, 0, 0, 0.0, 2, False, 1e9) == DEPARTS  # a reward tolerance does not hide it


def test_a_varying_record_is_left_to_the_statistical_test() -> None:
    two_successors = recorded((0.0, 1, False), (0.0, 2, False))
    assert drift_test(two_successors, 0, 0, 0.0, 3, False, 0.0) == VARIES
    noisy = recorded((1.0, 1, False), (-1.0, 1, False), (2.0, 1, False))  # mean 2/3
    assert drift_test(noisy, 0, 0, 1.0, 1, False, 0.0) == VARIES
    assert drift_test(noisy, 0, 0, 1.0, 1, False, 1.5) == VARIES  # within the tolerance of the mean
    assert drift_test(noisy, 0, 0, 50.0, 1, False, 1.5) == DEPARTS


def test_newest_model_replaces_changed_pairs_and_adds_to_unchanged_ones() -> None:
    original = empty_model(3, 1)
    record_transition(original, 0, 0, 0.0, 1, False)
    record_transition(original, 1, 0, 0.0, 2, False)
    detector = empty_model(3, 1)
    record_transition(detector, 0, 0, -1.0, 0, True)  # changed: replaced, not mixed
    record_transition(detector, 1, 0, 0.0, 0, False)  # unchanged pair, a second successor: kept beside the first
    newest = newest_model(original, detector, np.array([[True], [False], [False]]))
    assert newest.count[0, 0] == 1 and newest.reward_last[0, 0] == -1.0 and list(newest.successor[0, 0, :1]) == [0]
    assert newest.successor[0, 0, 1] == -1 and newest.successor_terminal[0, 0, 0]
    assert newest.count[1, 0] == 2 and sorted(newest.successor[1, 0, :2]) == [0, 2]
    assert drift_test(newest, 1, 0, 0.0, 1, False, 0.0) == VARIES
    assert original.count[0, 0] == 1 and original.reward_last[0, 0] == 0.0  # left as it was


def test_step_reward_maze_finds_exactly_the_six_drift_pairs_once() -> None:
    """SimpleMaze with a step reward of -0.1 (float32 through SB3's VecEnv, float64 in the detector)
    and the journal's drift: one adaptation, the 6 moves into the obstacles, no false drift after."""
    model = TabularQ("TabularPolicy", gym.make(SIMPLE, step_reward=-0.1), seed=0, exploration_final_eps=0.0)
    model.learn(60_000)
    drifts = [{"at_episode": 0, "kind": "add_obstacle", "cell": [7, 4]},
              {"at_episode": 0, "kind": "add_obstacle", "cell": [8, 4]}]
    model.set_env(DriftSchedule(gym.make(SIMPLE, step_reward=-0.1), drifts))
    model.exploration_schedule = lambda _: 0.1
    adapt = IncrementalAdapt.paper()
    model.learn(5_000, callback=adapt, reset_num_timesteps=False)
    (record,) = adapt.history
    assert record["drift_pairs"] == 6 and {tuple(p) for p in record["drift_pair_list"]} == SIMPLE_DRIFT_PAIRS
    assert record["coverage_reached"] and record["varying_pairs"] == 0


def test_statistical_test_sees_no_drift_in_a_stationary_slippery_lake() -> None:
    """Where the exact test warns, the statistical one (its default false-alarm rate) stays quiet:
    measured over 100k steps: 0 adaptations on FrozenLake 4x4 and 8x8 (the exact test: 4 and 29)."""
    model = TabularQ("TabularPolicy", gym.make("FrozenLake-v1", is_slippery=True), seed=0)
    adapt = IncrementalAdapt(test=ChangeTest())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.learn(20_000, callback=adapt)
    assert adapt.history == [] and model.detector_timesteps == 0 and model.env_model.n_pairs > 40


def test_stochastic_env_warns_once_pointing_to_the_statistical_test() -> None:
    model = TabularQ("TabularPolicy", gym.make("FrozenLake-v1", is_slippery=True), seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(20_000, callback=IncrementalAdapt.paper())
    messages = [str(w.message) for w in caught if "IncrementalAdapt" in str(w.message)]
    assert len(messages) == 1 and "test=AutoTest() or ChangeTest()" in messages[0]


# ---------------------------------------------------------------- transition drift: a new hole, same reward
def lake() -> gym.Env:
    return ToyTextDrifts(gym.make("FrozenLake-v1", map_name="8x8", is_slippery=False))


def greedy_route(q: np.ndarray, env: gym.Env) -> list[int]:
    """States of the greedy route on the lake's deterministic table, up to the end of the episode."""
    table = env.unwrapped.env.unwrapped.P
    s, route = 0, [0]
    for _ in range(64):
        _, s, _, done = table[s][int(q[s].argmax())][0]
        route.append(s)
        if done:
            break
    return route


class RouteWatch(BaseCallback):
    """After each episode of the drifted lake: does the greedy route reach the goal?"""

    def __init__(self, env: gym.Env, hole: int) -> None:
        super().__init__()
        self.env, self.hole, self.met_at, self.safe_after = env, hole, None, []

    def _on_step(self) -> bool:
        if self.met_at is None and self.locals["dones"][0] and self.locals["infos"][0]["terminal_observation"] == self.hole:
            self.met_at = self.model._episode_num
        if self.met_at is not None and self.locals["dones"][0]:
            route = greedy_route(self.model.q_table, self.env)
            self.safe_after.append(route[-1] == 63 and self.hole not in route)
        return True


@pytest.mark.parametrize("change_test", ["exact", "change"])
@pytest.mark.slow
def test_new_hole_with_the_same_reward_is_found_and_avoided(change_test: str) -> None:
    model = TabularQ("TabularPolicy", lake(), learning_rate=0.1, seed=0, exploration_final_eps=0.0)
    model.learn(60_000)
    route = greedy_route(model.q_table, lake())
    assert route[-1] == 63
    hole = route[len(route) // 2]
    cell = divmod(hole, 8)
    drifted = DriftSchedule(lake(), [{"at_episode": 0, "kind": "add_hole", "cell": list(cell), "reward": 0.0}])
    model.set_env(drifted)
    model.exploration_schedule = lambda _: 0.05
    # the update named: the timing below is the tests' (the default's continual sweep re-plans the route at the start)
    adapt = IncrementalAdapt(test=change_test, update=Neighbourhood(m=None))
    watch = RouteWatch(drifted, hole)
    model.learn(3_000, callback=[adapt, watch], reset_num_timesteps=False)
    first = adapt.history[0]
    if change_test == "exact":  # found at the learner's step into the hole
        (trigger,) = first["trigger"]
        assert trigger["next_state"] == hole and trigger["terminal"] and not trigger["recorded_terminal"]
        assert trigger["reward"] == trigger["recorded"] == 0.0  # the reward did not change
        assert [trigger["state"], trigger["action"]] in first["drift_pair_list"]
    else:  # found at that step too, adapted at the next one (once the model holds it)
        (pair,) = first["drift_pair_list"]
        successors, _, terminal = model.env_model.next_state_distribution(*pair)
        assert (hole, True) in zip(successors.tolist(), terminal.tolist())
    # Safe from the end of the very episode in which the hole was met with the exact test, from the
    # third with the statistical one (it alarms at a later meeting; the issue allows 5), and stays safe.
    assert watch.met_at is not None and True in watch.safe_after
    first_safe = watch.safe_after.index(True)
    assert first_safe == {"exact": 0, "change": 2}[change_test] and all(watch.safe_after[first_safe:])
    print(f"\nhole {cell}: drift pairs {first['drift_pairs']}, detector steps {first['detector_steps']}, "
          f"safe after episodes {watch.safe_after[:6]}, adaptations {len(adapt.history)}")
