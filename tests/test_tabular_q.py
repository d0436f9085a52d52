"""TabularQ as an SB3 algorithm: learning, the recorded model, save/load, errors, logging."""

from __future__ import annotations

import glob

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CheckpointCallback,
    EvalCallback,
    ProgressBarCallback,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_incrl import TabularQ
from sb3_incrl.envs import GridMaze, value_iteration

from conftest import greedy_steps, table_of

#: Maze-v0 learned in 300k steps (alpha 0.1, exploration annealed over the first half), as the quickstart does before its drift.
MAZE_BUDGET = 300_000


def frozen_lake(**kwargs) -> gym.Env:
    return gym.make("FrozenLake-v1", map_name="8x8", is_slippery=False, **kwargs)


@pytest.mark.parametrize("exploration", ["epsilon_greedy", "softmax"])
@pytest.mark.slow
def test_learns_the_optimal_37_step_path_on_maze(exploration: str) -> None:
    env = gym.make("sb3_incrl/Maze-v0")
    model = TabularQ("TabularPolicy", env, learning_rate=0.1, exploration=exploration, seed=1)
    model.learn(MAZE_BUDGET)
    table = table_of(env)
    assert greedy_steps(model.q_table, table) == 37
    # Along its greedy path, every action is one of value iteration's optimal actions.
    q_star, _ = value_iteration(table.next_state, table.reward, table.terminal, gamma=0.95)
    state = table.start
    for _ in range(37):
        action = int(model.q_table[state].argmax())
        assert q_star[state, action] == pytest.approx(q_star[state].max())
        state = int(table.next_state[state, action])


@pytest.mark.slow
def test_solves_frozen_lake_8x8() -> None:
    model = TabularQ("TabularPolicy", frozen_lake(), learning_rate=0.1, seed=0)
    model.learn(60_000)
    mean_reward, _ = evaluate_policy(model, frozen_lake(), n_eval_episodes=10, warn=False)
    assert mean_reward == 1.0


def test_several_envs_share_one_table_and_learn() -> None:
    vec = make_vec_env("FrozenLake-v1", n_envs=4, seed=0, env_kwargs={"map_name": "8x8", "is_slippery": False})
    model = TabularQ("TabularPolicy", vec, learning_rate=0.1, seed=0)
    model.learn(80_000)
    assert model.num_timesteps >= 80_000
    assert evaluate_policy(model, frozen_lake(), n_eval_episodes=5, warn=False)[0] == 1.0


def test_model_records_the_environment_exactly() -> None:
    env = gym.make("sb3_incrl/SimpleMaze-v0")
    model = TabularQ("TabularPolicy", env, learning_rate=0.1, seed=0).learn(20_000)
    table = table_of(env)
    states, actions = model.env_model.visited_pairs()
    assert model.env_model.n_pairs == states.size > 100
    for s, a in zip(states, actions):
        assert model.env_model.reward(s, a) == table.reward[s, a]
        nxt, prob, term = model.env_model.next_state_distribution(s, a)
        assert nxt.tolist() == [table.next_state[s, a]] and prob.tolist() == [1.0]
        assert term.tolist() == [table.terminal[s, a]]
    assert model.env_model.arrays.count.sum() == model.num_timesteps
    with pytest.raises(KeyError, match="not in the model"):
        unvisited = np.argwhere(~model.env_model.visited())[0]
        model.env_model.reward(*unvisited)


def test_stochastic_successors_grow_the_model() -> None:
    env = gym.make("FrozenLake-v1", map_name="4x4", is_slippery=True)
    model = TabularQ("TabularPolicy", env, learning_rate=0.1, seed=0).learn(20_000)
    assert model.env_model.arrays.successor.shape[2] >= 3
    _, prob, _ = model.env_model.next_state_distribution(0, 1)  # down from the corner: 3 outcomes
    assert prob.size == 3 and prob.sum() == pytest.approx(1.0)
    assert np.all(np.abs(prob - 1 / 3) < 0.1)


def _single_step_table_model(layout: str, max_episode_steps: int | None) -> TabularQ:
    env = GridMaze(layout=layout)
    if max_episode_steps is not None:
        env = gym.wrappers.TimeLimit(env, max_episode_steps)
    return TabularQ("TabularPolicy", env, learning_rate=0.5, gamma=0.9,
                    exploration_initial_eps=0.0, exploration_final_eps=0.0, seed=0)


def test_truncation_bootstraps_from_the_terminal_observation() -> None:
    model = _single_step_table_model("#####\n#S.G#\n#####", max_episode_steps=1)
    u = model.env.envs[0].unwrapped
    start, middle = u.cell_to_state((1, 1)), u.cell_to_state((1, 2))
    model.q_table[start, 3] = 1.0  # greedy: right
    model.q_table[middle] = 50.0
    model.learn(1)
    # truncated, not terminal: bootstrap from the true last state (the middle cell), not the reset one
    assert model.q_table[start, 3] == pytest.approx(1.0 + 0.5 * (0.0 + 0.9 * 50.0 - 1.0))


def test_termination_does_not_bootstrap() -> None:
    model = _single_step_table_model("####\n#SG#\n####", max_episode_steps=None)
    u = model.env.envs[0].unwrapped
    start, goal = u.cell_to_state((1, 1)), u.cell_to_state((1, 2))
    model.q_table[start, 3] = 1.0
    model.q_table[goal] = 50.0
    model.learn(1)
    assert model.q_table[start, 3] == pytest.approx(1.0 + 0.5 * (100.0 - 1.0))


def test_greedy_ties_are_broken_at_random() -> None:
    # With Q = 0 and no exploration, a first-index argmax would only ever go "up" (a wall).
    env = gym.make("sb3_incrl/SimpleMaze-v0")
    model = TabularQ("TabularPolicy", env, exploration_initial_eps=0.0, exploration_final_eps=0.0, seed=0)
    model.learn(2_000)
    assert model.env_model.n_pairs > 20


def test_same_seed_same_table_bit_for_bit() -> None:
    tables = []
    for seed in (3, 3, 4):
        model = TabularQ("TabularPolicy", gym.make("sb3_incrl/SimpleMaze-v0"), learning_rate=0.1, seed=seed)
        model.learn(10_000)
        tables.append(model.q_table.copy())
    assert np.array_equal(tables[0], tables[1])
    assert not np.array_equal(tables[0], tables[2])


def test_save_load_round_trip(tmp_path) -> None:
    env = gym.make("sb3_incrl/SimpleMaze-v0")
    model = TabularQ("TabularPolicy", env, learning_rate=0.1, exploration="softmax", seed=0).learn(5_000)
    model.adaptation_history.append({"drift": 1, "drift_pair_list": [[1, 2]]})
    model.save(tmp_path / "model.zip")
    loaded = TabularQ.load(tmp_path / "model.zip", env=env)
    assert np.array_equal(loaded.q_table, model.q_table)
    for name, array in model.env_model.arrays._asdict().items():
        assert np.array_equal(getattr(loaded.env_model.arrays, name), array), name
    assert loaded.adaptation_history == model.adaptation_history
    assert loaded.exploration == "softmax" and loaded.num_timesteps == model.num_timesteps
    loaded.learn(1_000, reset_num_timesteps=False)  # the loaded table is live
    assert not np.array_equal(loaded.q_table, model.q_table)


def test_load_into_a_wrong_size_env_fails_clearly(tmp_path) -> None:
    model = TabularQ("TabularPolicy", gym.make("sb3_incrl/SimpleMaze-v0"), seed=0)
    model.save(tmp_path / "model.zip")
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        TabularQ.load(tmp_path / "model.zip", env=gym.make("sb3_incrl/Maze-v0"))
    assert (tmp_path / "model.zip").stat().st_size > 0  # nothing lost


class _Recorder(BaseCallback):
    def _on_step(self) -> bool:
        self.keys = {k for k in ("obs", "actions", "rewards", "new_obs", "dones", "infos") if k in self.locals}
        return True


def test_sb3_callbacks_and_locals(tmp_path) -> None:
    env = frozen_lake()
    recorder = _Recorder()
    stop = StopTrainingOnRewardThreshold(reward_threshold=1.0)
    callbacks = [
        recorder,
        EvalCallback(frozen_lake(), eval_freq=2_000, n_eval_episodes=2, best_model_save_path=str(tmp_path),
                     callback_on_new_best=stop, verbose=0),
        CheckpointCallback(save_freq=5_000, save_path=str(tmp_path / "ckpt")),
        ProgressBarCallback(),
    ]
    model = TabularQ("TabularPolicy", env, learning_rate=0.1, seed=0).learn(100_000, callback=callbacks)
    assert recorder.keys == {"obs", "actions", "rewards", "new_obs", "dones", "infos"}
    assert model.num_timesteps < 100_000  # stopped once evaluation reached reward 1
    assert (tmp_path / "best_model.zip").exists() and glob.glob(str(tmp_path / "ckpt" / "*.zip"))


def test_tensorboard_event_file_has_rollout_ep_len_mean(tmp_path) -> None:
    model = TabularQ("TabularPolicy", frozen_lake(), learning_rate=0.1, seed=0, tensorboard_log=str(tmp_path))
    model.learn(5_000, log_interval=1)
    (events,) = glob.glob(str(tmp_path / "TabularQ_1" / "events.out.tfevents.*"))
    tags = EventAccumulator(events).Reload().Tags()["scalars"]
    for tag in ("rollout/ep_len_mean", "rollout/exploration_rate", "train/learning_rate", "train/td_error", "time/fps"):
        assert tag in tags


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"learning_rate": 0.0}, r"learning_rate=0.0 is outside the allowed range \(0.0, 1.0\]"),
        ({"learning_rate": 1.5}, r"learning_rate=1.5 is outside"),
        ({"gamma": -0.1}, r"gamma=-0.1 is outside the allowed range \[0.0, 1.0\]"),
        ({"gamma": 1.01}, r"gamma=1.01 is outside"),
        ({"exploration_initial_eps": -0.2}, r"exploration_initial_eps=-0.2 is outside"),
        ({"exploration_final_eps": -1e-3}, r"exploration_final_eps=-0.001 is outside"),
        ({"exploration_initial_temperature": 0.0}, r"exploration_initial_temperature=0.0 is outside"),
        ({"exploration_final_temperature": -1.0}, r"exploration_final_temperature=-1.0 is outside"),
        ({"exploration": "ucb"}, r"exploration='ucb' is unknown; allowed: \['epsilon_greedy', 'softmax'\]"),
        ({"device": "cuda"}, r"device='cuda' is not supported"),
    ],
)
def test_bad_hyperparameters_are_refused(kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        TabularQ("TabularPolicy", frozen_lake(), **kwargs)


@pytest.mark.parametrize(
    "env_id_or_env",
    ["CartPole-v1", "Pendulum-v1", "Blackjack-v1"],
)
def test_non_discrete_spaces_are_refused(env_id_or_env) -> None:
    env = gym.make(env_id_or_env)
    with pytest.raises(ValueError, match=r"supports only Discrete observation and action spaces; the .* space is"):
        TabularQ("TabularPolicy", env)


class _SpacesEnv(gym.Env):
    def __init__(self, observation_space: spaces.Space) -> None:
        self.observation_space = observation_space
        self.action_space = spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, True, False, {}


@pytest.mark.parametrize(
    "space",
    [spaces.MultiDiscrete([3, 3]), spaces.Dict({"a": spaces.Discrete(2)}), spaces.Tuple((spaces.Discrete(2),))],
)
def test_structured_observation_spaces_are_refused(space) -> None:
    with pytest.raises(ValueError, match="the observation space is"):
        TabularQ("TabularPolicy", _SpacesEnv(space))


def test_predict_follows_sb3_conventions() -> None:
    model = TabularQ("TabularPolicy", frozen_lake(), seed=0)
    model.q_table[5, 2] = 1.0
    action, state = model.predict(5, deterministic=True)
    assert action == 2 and state is None
    actions, _ = model.predict(np.array([5, 5]), deterministic=True)
    assert actions.tolist() == [2, 2]
    with pytest.raises(ValueError, match=r"observation 64 is outside the state range \[0, 64\)"):
        model.predict(64)


def test_tabular_vec_env_steps_like_dummy_vec_env() -> None:
    """Same observations, rewards, dones and infos as SB3's DummyVecEnv, infos not aliased."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_incrl import TabularVecEnv

    def make() -> gym.Env:
        return gym.make("sb3_incrl/SimpleMaze-v0", max_episode_steps=15)

    ours, stock = TabularVecEnv([make, make]), DummyVecEnv([make, make])
    assert np.array_equal(ours.reset(), stock.reset())
    actions = np.random.default_rng(0).integers(4, size=(200, 2))
    seen: list[dict] = []
    for step_actions in actions:
        a, b = ours.step(step_actions), stock.step(step_actions)
        for x, y in zip(a[:3], b[:3]):
            assert np.array_equal(x, y)
        assert a[3] == b[3]
        seen.append(a[3][0])
    assert sum(info.get("TimeLimit.truncated", False) for info in seen) >= 5
    assert len({id(info) for info in seen}) == len(seen)


def test_single_env_is_wrapped_in_tabular_vec_env() -> None:
    from stable_baselines3.common.monitor import Monitor

    from sb3_incrl import TabularVecEnv

    model = TabularQ("TabularPolicy", gym.make("sb3_incrl/SimpleMaze-v0"))
    assert isinstance(model.get_env(), TabularVecEnv)
    assert isinstance(model.get_env().envs[0], Monitor)
    with pytest.raises(ValueError, match="Discrete observation space"):
        TabularVecEnv([lambda: gym.make("CartPole-v1")])


def test_a_deep_copy_of_the_model_keeps_shallow_info_copies() -> None:
    # copy.deepcopy(model) (LoCA's shared phase 1) once turned the info buffer into a plain list, so that
    # every later step deep-copied its infos in DummyVecEnv.step_wait
    import copy

    model = TabularQ("TabularPolicy", gym.make("sb3_incrl/SimpleMaze-v0"), seed=0)
    model.learn(20)
    clone = copy.deepcopy(model)
    assert type(clone.get_env().buf_infos) is type(model.get_env().buf_infos)
    clone.learn(20, reset_num_timesteps=False)
