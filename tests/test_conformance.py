"""Conformance: every algorithm behaves as an SB3 algorithm must, under the same small checks.

Each check runs for ``TabularQ``, ``DynaQ``, ``DynaQPlus``, ``PrioritizedSweepingQ`` and ``PRQL`` on
the 12 x 12 simple maze (deterministic), with budgets of a few thousand steps.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import ChangeTest, ExactTest, Local, Neighbourhood, NoDetector, Periodic, Remeasure, Route, Uniform
from sb3_incrl.adapt.updates import Sweep
from sb3_incrl.envs import DriftSchedule
from sb3_incrl.planners import PRQL, DynaQ, DynaQPlus, PrioritizedSweepingQ
from sb3_incrl.vec_env import TabularVecEnv

from conftest import Table, pretrained, table_of

ENV_ID = "sb3_incrl/SimpleMaze-v0"
BUDGET = 3_000
#: the paper's drift of this maze: two cells become obstacles
DRIFT = [{"kind": "add_obstacle", "cell": [7, 4]}, {"kind": "add_obstacle", "cell": [8, 4]}]
#: a second drift, on the optimal route after the first
SECOND_DRIFT = {"kind": "add_obstacle", "cell": [7, 3]}


def old_q_table(env: gym.Env) -> np.ndarray:
    """A fixed 'old task' Q-table for PRQL: a seeded random table of the env's shape."""
    shape = (env.observation_space.n, env.action_space.n)
    return np.random.default_rng(7).normal(size=shape)


#: name -> constructor(env, **TabularQ kwargs); the planners plan 5 steps per real one (small budgets)
ALGORITHMS: dict[str, Callable[..., TabularQ]] = {
    "TabularQ": lambda env, **kw: TabularQ("TabularPolicy", env, **kw),
    "DynaQ": lambda env, **kw: DynaQ("TabularPolicy", env, planning_steps=5, **kw),
    "DynaQPlus": lambda env, **kw: DynaQPlus("TabularPolicy", env, planning_steps=5, kappa=0.01, **kw),
    "PrioritizedSweepingQ": lambda env, **kw: PrioritizedSweepingQ("TabularPolicy", env, planning_steps=5, **kw),
    "PRQL": lambda env, **kw: PRQL("TabularPolicy", env, old_q_table=old_q_table(env), **kw),
}

PLANNERS = ("DynaQ", "DynaQPlus", "PrioritizedSweepingQ")


def make_model(name: str, env: Any = None, **kwargs: Any) -> TabularQ:
    env = gym.make(ENV_ID) if env is None else env
    kwargs = {"learning_rate": 0.1, "exploration_fraction": 0.5, "seed": 3, **kwargs}
    return ALGORITHMS[name](env, **kwargs)


def method_state(model: TabularQ) -> dict[str, Any]:
    """Everything a model carries between steps: Q, the recorded model, exploration, the random
    stream, the counters, and each method's own arrays (planner queue, reuse gains)."""
    state: dict[str, Any] = {
        "q": model.q_table.copy(),
        "exploration_rate": model.exploration_rate,
        "rng": np.array(model._rng).copy(),
        "num_timesteps": model.num_timesteps,
        "episodes": model._episode_num,
        "progress": model._current_progress_remaining,
    }
    state.update({f"model_{name}": np.copy(a) for name, a in model.env_model.arrays._asdict().items()})
    for name, value in vars(model).items():
        if name.startswith(("planner_", "reuse_")) and isinstance(value, np.ndarray):
            state[name] = value.copy()
    return state


def assert_same_state(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


class StopEvery(BaseCallback):
    """Stops ``learn`` at every ``every``-th timestep (a callback returning False, as SB3's stop callbacks do)."""

    def __init__(self, every: int) -> None:
        super().__init__()
        self.every = every

    def _on_step(self) -> bool:
        return self.num_timesteps % self.every != 0


def learn_with_stops(model: TabularQ, total: int, every: int, **learn_kwargs: Any) -> int:
    """``learn`` to ``total`` steps, stopped every ``every`` steps and resumed with
    ``reset_num_timesteps=False``; returns how many times it resumed."""
    stopper = StopEvery(every)
    model.learn(total, callback=stopper, **learn_kwargs)
    resumes = 0
    while model.num_timesteps < total:
        model.learn(total - model.num_timesteps, callback=stopper, reset_num_timesteps=False, **learn_kwargs)
        resumes += 1
    return resumes


def pairs_with_two_successors(model: TabularQ) -> int:
    return int((model.env_model.arrays.successor[..., 1] >= 0).sum())


@pytest.mark.parametrize("name", ALGORITHMS)
def test_stop_and_resume_leaves_the_model_as_an_uninterrupted_run(name: str) -> None:
    straight = make_model(name).learn(BUDGET)
    stopped = make_model(name)
    assert learn_with_stops(stopped, BUDGET, every=577) == 5
    # The maze is deterministic: a resumed run that went on from a stale observation would record
    # a pair with a second successor (a step that never happened).
    assert pairs_with_two_successors(straight) == 0
    assert pairs_with_two_successors(stopped) == 0
    assert_same_state(method_state(stopped), method_state(straight))


class Shifted(gym.Wrapper):
    """The maze with ``Discrete(n, start=obs_start)`` observations and ``Discrete(4, start=action_start)`` actions."""

    def __init__(self, env: gym.Env, obs_start: int, action_start: int) -> None:
        super().__init__(env)
        self.obs_start, self.action_start = obs_start, action_start
        self.observation_space = spaces.Discrete(env.observation_space.n, start=obs_start)
        self.action_space = spaces.Discrete(env.action_space.n, start=action_start)

    def reset(self, **kwargs: Any) -> tuple[int, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        return obs + self.obs_start, info

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(int(action) - self.action_start)
        return obs + self.obs_start, reward, terminated, truncated, info


def assert_records_the_maze(model: TabularQ, table: Table) -> None:
    """Every recorded pair has one successor, the maze's, with its reward and termination."""
    arrays = model.env_model.arrays
    states, actions = np.nonzero(arrays.count)
    assert states.size > 50
    assert pairs_with_two_successors(model) == 0
    np.testing.assert_array_equal(arrays.successor[states, actions, 0], table.next_state[states, actions])
    np.testing.assert_array_equal(arrays.reward_last[states, actions], table.reward[states, actions])
    np.testing.assert_array_equal(arrays.successor_terminal[states, actions, 0], table.terminal[states, actions])


@pytest.mark.parametrize("name", ALGORITHMS)
def test_save_load_round_trip_keeps_predictions_and_exploration(name: str, tmp_path) -> None:
    model = make_model(name, exploration="softmax")
    learn_with_stops(model, 1_500, every=1_000)  # stopped mid-run: the schedule, queue and gains are mid-way
    model.save(tmp_path / "model.zip")
    loaded = type(model).load(tmp_path / "model.zip", env=copy.deepcopy(model.env), force_reset=False)
    assert type(loaded) is type(model)
    assert_same_state(method_state(loaded), method_state(model))
    assert 0.0 < loaded.exploration_rate < 10.0 and loaded.exploration == "softmax"
    every_state = np.arange(model.observation_space.n)
    np.testing.assert_array_equal(
        loaded.predict(every_state, deterministic=True)[0], model.predict(every_state, deterministic=True)[0]
    )
    # The same random stream: the same exploratory actions, then the same learning from here on.
    np.testing.assert_array_equal(loaded.predict(every_state)[0], model.predict(every_state)[0])
    model.learn(500, reset_num_timesteps=False)
    loaded.learn(500, reset_num_timesteps=False)
    assert_same_state(method_state(loaded), method_state(model))


@pytest.mark.parametrize("name", ALGORITHMS)
def test_predict_greedy_and_exploring(name: str) -> None:
    q, _ = pretrained(ENV_ID)
    greedy = make_model(name, exploration_initial_eps=0.0, exploration_final_eps=0.0)
    greedy.q_table[:] = q
    states = np.arange(q.shape[0])
    actions, state = greedy.predict(states, deterministic=True)
    assert state is None and actions.dtype.kind == "i"
    np.testing.assert_array_equal(actions, q.argmax(axis=1))  # first index on ties, every state
    # Exploring with epsilon 0 is greedy too, ties broken at random (as in learning): equal where Q has one best action.
    unique = (q == q.max(axis=1, keepdims=True)).sum(axis=1) == 1
    assert unique.sum() > 20
    np.testing.assert_array_equal(greedy.predict(states)[0][unique], actions[unique])
    action, _ = greedy.predict(int(states[5]), deterministic=True)
    assert np.ndim(action) == 0 and int(action) == int(q[5].argmax())
    exploring = make_model(name, exploration_initial_eps=1.0, exploration_final_eps=1.0)
    exploring.q_table[:] = q
    drawn = np.stack([exploring.predict(states)[0] for _ in range(20)])
    assert set(np.unique(drawn)) == {0, 1, 2, 3}  # epsilon 1: uniform over the four actions
    assert (drawn != q.argmax(axis=1)).mean() == pytest.approx(0.75, abs=0.05)
    np.testing.assert_array_equal(exploring.predict(states, deterministic=True)[0], actions)


@pytest.mark.parametrize("name", ALGORITHMS)
def test_several_envs_record_true_transitions(name: str) -> None:
    vec = make_vec_env(ENV_ID, n_envs=3, seed=0, vec_env_cls=TabularVecEnv)
    model = make_model(name, env=vec, exploration_final_eps=1.0, exploration_initial_eps=1.0)
    model.learn(1_500)
    assert model.num_timesteps == 1_500 and model.n_envs == 3
    assert_records_the_maze(model, table_of(gym.make(ENV_ID)))
    assert int(model.env_model.arrays.count.sum()) == 1_500


@pytest.mark.parametrize("name", ALGORITHMS)
def test_discrete_spaces_with_a_start(name: str, tmp_path) -> None:
    env = Shifted(gym.make(ENV_ID), obs_start=7, action_start=2)
    model = make_model(name, env=env, exploration_final_eps=1.0, exploration_initial_eps=1.0).learn(1_500)
    assert_records_the_maze(model, table_of(gym.make(ENV_ID)))  # 0-based table indices
    obs, _ = env.reset()
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(int(action))
    assert int(action) == int(model.q_table[obs - 7].argmax()) + 2
    with pytest.raises(ValueError, match="outside the state range"):
        model.predict(3)  # below the space's start
    model.save(tmp_path / "shifted.zip")
    loaded = type(model).load(tmp_path / "shifted.zip", env=env)
    assert loaded.observation_space == env.observation_space and loaded.action_space == env.action_space
    assert int(loaded.predict(obs, deterministic=True)[0]) == int(action)


@pytest.mark.parametrize("name", ALGORITHMS)
def test_evaluate_policy_and_eval_callback(name: str, tmp_path) -> None:
    q, _ = pretrained(ENV_ID)
    table = table_of(gym.make(ENV_ID))
    model = make_model(name, exploration_initial_eps=0.1, exploration_final_eps=0.1)
    model.q_table[:] = q
    rewards, lengths = evaluate_policy(model, Monitor(gym.make(ENV_ID)), n_eval_episodes=3, return_episode_rewards=True)
    assert rewards == [100.0] * 3 and lengths == [table.optimal_steps] * 3  # greedy on the pre-trained Q
    evaluation = EvalCallback(
        Monitor(gym.make(ENV_ID)),
        eval_freq=250,
        n_eval_episodes=1,
        best_model_save_path=str(tmp_path),
        log_path=str(tmp_path),
        verbose=0,
    )
    model.learn(1_000, callback=evaluation)
    logged = np.load(tmp_path / "evaluations.npz")
    np.testing.assert_array_equal(logged["timesteps"], [250, 500, 750, 1_000])
    assert logged["results"].shape == (4, 1) and evaluation.best_mean_reward == 100.0
    best = type(model).load(tmp_path / "best_model.zip")  # the first evaluation's model: greedy on Q*
    assert evaluate_policy(best, Monitor(gym.make(ENV_ID)), n_eval_episodes=1) == (100.0, 0.0)


@pytest.mark.parametrize(
    ("make_env", "expected"),
    [
        (lambda: gym.make(ENV_ID).unwrapped, []),
        (lambda: DriftSchedule(gym.make(ENV_ID).unwrapped, [{"at_timestep": 5, **DRIFT[0]}]), []),
        # SB3's own algorithms do not take a start offset (TabularQ does): the checker says so, and only that.
        (lambda: Shifted(gym.make(ENV_ID).unwrapped, 7, 2), ["observation space", "action space"]),
    ],
    ids=["GridMaze", "DriftSchedule", "Discrete-start"],
)
def test_sb3_check_env(make_env: Callable[[], gym.Env], expected: list[str]) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(make_env())
    messages = [str(w.message) for w in caught]
    assert len(messages) == len(expected), messages
    for message, space in zip(messages, expected):
        assert f"Discrete {space}" in message and "non-zero start" in message


#: every adaptation strategy, as the objects IncrementalAdapt runs: name -> a new callback running it
STRATEGIES: dict[str, Callable[[], IncrementalAdapt]] = {
    "paper": IncrementalAdapt.paper,  # ExactTest, Uniform (rho 0.95), Neighbourhood (m 12)
    "default": IncrementalAdapt.default,  # AutoTest, Route(), Sweep(continual=True)
    "local": lambda: IncrementalAdapt(test=ExactTest(), detector=Local(3)),
    "none": lambda: IncrementalAdapt(test=ExactTest(), detector=NoDetector()),
    "route": lambda: IncrementalAdapt(test=ExactTest(), detector=Route()),
    "sweep": lambda: IncrementalAdapt(test=ExactTest(), detector=Local(1) >> Route(), update=Sweep()),
    "periodic": lambda: IncrementalAdapt.paper(check=Periodic(250, Uniform(max_steps=2_000))),
    # the whole neighbourhood: with the default's continual sweep the maze's first change is found after step 300
    "statistical": lambda: IncrementalAdapt(test=ChangeTest(), update=Neighbourhood(m=None)),
    "remeasure": lambda: IncrementalAdapt(test=ChangeTest(), update=Remeasure()),
}
STATISTICAL = ("statistical", "remeasure")


def pretrained_model(name: str, **kwargs: Any) -> TabularQ:
    """An algorithm holding the pre-trained Q and model of the maze, on the maze that drifts at steps 20 and 500."""
    q, arrays = pretrained(ENV_ID)
    drifts = [{"at_timestep": 20, **drift} for drift in DRIFT] + [{"at_timestep": 500, **SECOND_DRIFT}]
    env = DriftSchedule(gym.make(ENV_ID), drifts)
    model = make_model(name, env, exploration_initial_eps=0.1, exploration_final_eps=0.1, **kwargs)
    model.q_table[:] = q
    model.env_model.arrays = arrays
    return model


#: (algorithm, strategy) pairs that apply: the planners keep a pair's newest observation when a step contradicts
#: its record (the book's deterministic model), so the statistical test never sees the evidence of a change
ADAPTING = [
    (name, strategy)
    for name in ALGORITHMS
    for strategy in STRATEGIES
    if not (name in PLANNERS and strategy in STATISTICAL)
]


@pytest.mark.parametrize(("name", "strategy"), ADAPTING)
def test_stop_and_resume_in_an_adaptation(name: str, strategy: str) -> None:
    straight, adapt = pretrained_model(name), STRATEGIES[strategy]()
    straight.learn(1_200, callback=adapt)
    assert adapt.history and adapt.history[0]["timestep"] > 20  # the drift was adapted to
    stopped = pretrained_model(name)
    resumed = STRATEGIES[strategy]()
    stopper = StopEvery(41)
    stopped.learn(1_200, callback=[resumed, stopper])
    while stopped.num_timesteps < 1_200:
        stopped.learn(1_200 - stopped.num_timesteps, callback=[resumed, stopper], reset_num_timesteps=False)
    assert_same_state(method_state(stopped), method_state(straight))
    assert [r["drift_pair_list"] for r in resumed.history] == [r["drift_pair_list"] for r in adapt.history]


class SnapshotEnv(BaseCallback):
    """Keeps a deep copy of the training env as it is at the ``at``-th step (where a checkpoint is written)."""

    def __init__(self, at: int) -> None:
        super().__init__()
        self.at = at
        self.env: Any = None

    def _on_step(self) -> bool:
        if self.n_calls == self.at:
            self.env = copy.deepcopy(self.training_env)
        return True


@pytest.mark.parametrize(("name", "strategy"), ADAPTING)
def test_continuing_from_a_checkpoint_in_an_adaptation(name: str, strategy: str, tmp_path) -> None:
    straight = pretrained_model(name).learn(1_200, callback=STRATEGIES[strategy]())
    checkpointed, snapshot = pretrained_model(name), SnapshotEnv(at=300)
    checkpoints = CheckpointCallback(save_freq=300, save_path=str(tmp_path), name_prefix="ckpt")
    checkpointed.learn(1_200, callback=[STRATEGIES[strategy](), checkpoints, snapshot])
    # Between the first drift (adapted to at step ~22) and the second (step 500).
    resumed = type(straight).load(tmp_path / "ckpt_300_steps.zip", env=snapshot.env, force_reset=False)
    assert resumed.num_timesteps == 300 and len(resumed.adaptation_history) >= 1
    resumed.learn(900, callback=STRATEGIES[strategy](), reset_num_timesteps=False)
    assert_same_state(method_state(resumed), method_state(straight))
