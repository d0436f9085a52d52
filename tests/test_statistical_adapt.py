"""IncrementalAdapt(test=ChangeTest()) on SB3's loop: no false drift when stationary, the drift found."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sb3_incrl.envs  # noqa: F401
from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import ChangeTest
from sb3_incrl.envs import DriftSchedule
from sb3_incrl.envs.drift import RewardNoise


def test_reward_noise_is_gaussian_and_repeats_with_the_seed():
    rewards = []
    for _ in range(2):
        env = RewardNoise(gym.make("sb3_incrl/SimpleMaze-v0"), sd=10.0)
        env.reset(seed=4)
        rewards.append([env.step(0)[1] for _ in range(2000)])
    plain = gym.make("sb3_incrl/SimpleMaze-v0")
    plain.reset(seed=4)
    noise = np.array(rewards[0]) - [plain.step(0)[1] for _ in range(2000)]
    assert rewards[0] == rewards[1]
    assert np.std(noise) == pytest.approx(10.0, rel=0.1) and abs(np.mean(noise)) < 1.0
    with pytest.raises(ValueError, match="sd=-1"):
        RewardNoise(gym.make("sb3_incrl/SimpleMaze-v0"), sd=-1)


@pytest.mark.slow
def test_statistical_mode_finds_no_drift_on_stationary_slippery_frozen_lake():
    env = gym.make("FrozenLake-v1", map_name="8x8", is_slippery=True)
    model = TabularQ("TabularPolicy", env, learning_rate=0.1, gamma=0.99, exploration_fraction=0.2, seed=0)
    adapt = IncrementalAdapt(test=ChangeTest(false_alarm_rate=1e-8))
    model.learn(100_000, callback=adapt)
    assert adapt.history == []
    assert model.env_model.n_pairs > 150


@pytest.mark.slow
def test_statistical_mode_finds_the_drift_on_a_noisy_maze_and_replaces_the_record():
    drift_at = 60_000
    env = DriftSchedule(RewardNoise(gym.make("sb3_incrl/SimpleMaze-v0"), sd=10.0),
                        drifts=[{"at_timestep": drift_at, "kind": "add_obstacle", "cell": [7, 4]}])
    model = TabularQ("TabularPolicy", env, learning_rate=0.1, exploration_fraction=0.3, seed=0)
    adapt = IncrementalAdapt(test=ChangeTest(false_alarm_rate=1e-8))
    model.learn(100_000, callback=adapt)
    assert adapt.history, "the obstacle on the learned path was not found"
    assert all(record["timestep"] > drift_at for record in adapt.history)
    maze = env.unwrapped
    below = maze.cell_to_state([8, 4])  # moving up from (8, 4) now bumps into the obstacle
    first = adapt.history[0]["drift_pair_list"][0]
    assert first in ([below, 0], [maze.cell_to_state([7, 3]), 3], [maze.cell_to_state([7, 5]), 2],
                     [maze.cell_to_state([6, 4]), 1])
    s, a = first
    assert model.env_model.reward(s, a) < -50.0  # the record holds the new bumps, not a mix with the old 0
