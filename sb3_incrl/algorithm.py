"""``TabularQ``: one-step tabular Q-learning as a Stable-Baselines3 algorithm.

A thin adapter: SB3 brings the environment handling, callbacks, logging and save/load;
the per-step work (action choice, Q update, model record) is the compiled code of
:mod:`sb3_incrl.core.qlearning`, called once per vectorised step.
"""

from __future__ import annotations

import sys
import time
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import LinearSchedule, safe_mean
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.patch_gym import _patch_env

from sb3_incrl.core.qlearning import EXPLORATIONS, act_batch, learn_batch
from sb3_incrl.core.rng import make_rng
from sb3_incrl.env_model import EnvModel
from sb3_incrl.policy import TabularPolicy
from sb3_incrl.vec_env import TabularVecEnv

SelfTabularQ = TypeVar("SelfTabularQ", bound="TabularQ")


def _check_range(name: str, value: float, low: float, high: float, low_open: bool = False) -> None:
    """Raise ``ValueError`` naming the parameter when ``value`` is outside its range."""
    ok = (low < value if low_open else low <= value) and value <= high
    if not ok:
        bracket = "(" if low_open else "["
        raise ValueError(f"{name}={value!r} is outside the allowed range {bracket}{low}, {high}]")


def _check_discrete(name: str, space: spaces.Space) -> None:
    if not isinstance(space, spaces.Discrete):
        raise ValueError(
            f"TabularQ supports only Discrete observation and action spaces; the {name} space is {space}. "
            "Discretise the environment (e.g. a wrapper mapping observations to an index) first."
        )


class TabularQ(BaseAlgorithm):
    """Tabular one-step Q-learning that records the environment model E(S, A, R, P).

    :param policy: ``"TabularPolicy"`` (or the class).
    :param env: environment with Discrete observation and action spaces (or its gym id).
    :param learning_rate: alpha in (0, 1], a float or an SB3 schedule of the progress remaining.
        0.01 is the paper's value.
    :param gamma: discount in [0, 1]; 0.95 is the paper's value.
    :param exploration: ``"epsilon_greedy"`` or ``"softmax"`` (Boltzmann over Q / temperature).
    :param exploration_fraction: fraction of training over which epsilon (or the temperature)
        moves linearly from its initial to its final value, as in DQN.
    :param exploration_initial_eps: epsilon at the start.
    :param exploration_final_eps: epsilon at the end of the fraction.
    :param exploration_initial_temperature: softmax temperature at the start (> 0). With the
        paper's +-100 rewards, Q-values span tens to a hundred, so temperatures of a few units
        explore while still following large differences.
    :param exploration_final_temperature: softmax temperature at the end of the fraction (> 0).
    :param q_init: initial value of every Q(s, a).
    :param stats_window_size: episodes averaged in ``rollout/*`` logs.
    :param tensorboard_log: folder for TensorBoard logs (None: off).
    :param policy_kwargs: extra arguments for the policy.
    :param verbose: 0 silent, 1 training info.
    :param seed: seed of every random choice (same seed, same Q-table, bit for bit).
    :param device: only ``"cpu"`` (or ``"auto"``, which means CPU): the table lives in RAM.
    :param _init_setup_model: build the table now (SB3 convention).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"TabularPolicy": TabularPolicy}
    policy: TabularPolicy

    def __init__(
        self,
        policy: str | type[TabularPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 0.01,
        gamma: float = 0.95,
        exploration: str = "epsilon_greedy",
        exploration_fraction: float = 0.5,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.05,
        exploration_initial_temperature: float = 10.0,
        exploration_final_temperature: float = 1.0,
        q_init: float = 0.0,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "cpu",
        _init_setup_model: bool = True,
    ) -> None:
        if str(device) not in ("cpu", "auto"):
            raise ValueError(f"device={device!r} is not supported: TabularQ runs on 'cpu' only")
        if exploration not in EXPLORATIONS:
            raise ValueError(f"exploration={exploration!r} is unknown; allowed: {sorted(EXPLORATIONS)}")
        if isinstance(learning_rate, (int, float)):
            _check_range("learning_rate", float(learning_rate), 0.0, 1.0, low_open=True)
        _check_range("gamma", gamma, 0.0, 1.0)
        _check_range("exploration_fraction", exploration_fraction, 0.0, 1.0)
        _check_range("exploration_initial_eps", exploration_initial_eps, 0.0, 1.0)
        _check_range("exploration_final_eps", exploration_final_eps, 0.0, 1.0)
        _check_range("exploration_initial_temperature", exploration_initial_temperature, 0.0, np.inf, low_open=True)
        _check_range("exploration_final_temperature", exploration_final_temperature, 0.0, np.inf, low_open=True)
        super().__init__(
            policy,
            env,
            learning_rate,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device="cpu",
            support_multi_env=True,
            seed=seed,
        )
        if self.env is not None:  # SB3's load() builds the object without an env first
            _check_discrete("observation", self.observation_space)
            _check_discrete("action", self.action_space)
        self.gamma = gamma
        self.exploration = exploration
        self.exploration_fraction = exploration_fraction
        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_final_eps = exploration_final_eps
        self.exploration_initial_temperature = exploration_initial_temperature
        self.exploration_final_temperature = exploration_final_temperature
        self.q_init = q_init
        #: current epsilon or temperature (SB3's name for DQN's epsilon)
        self.exploration_rate = 0.0
        #: steps the detector-agent of IncrementalAdapt took (real interaction, not in num_timesteps)
        self.detector_timesteps = 0
        #: one JSON-able record per drift adapted to (written by IncrementalAdapt, saved with the model)
        self.adaptation_history: list[dict[str, Any]] = []
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(
            self.observation_space, self.action_space, q_init=self.q_init, **self.policy_kwargs
        )
        self.env_model = EnvModel(int(self.observation_space.n), int(self.action_space.n))
        if self.exploration == "epsilon_greedy":
            start, end = self.exploration_initial_eps, self.exploration_final_eps
        else:
            start, end = self.exploration_initial_temperature, self.exploration_final_temperature
        self.exploration_schedule = LinearSchedule(start, end, self.exploration_fraction)
        self.exploration_rate = self.exploration_schedule(1.0)
        self._abs_td_sum = 0.0
        self._n_td = 0

    def set_random_seed(self, seed: int | None = None) -> None:
        """Seed SB3's generators and the compiled code's own stream."""
        super().set_random_seed(seed)
        self._rng = make_rng(seed)

    @property
    def q_table(self) -> np.ndarray:
        """The Q-table as a numpy ``(n_states, n_actions)`` view (writes go to the policy)."""
        return self.policy.q_numpy

    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        """As SB3, but a single env goes into a :class:`TabularVecEnv` (no per-step deep copies)."""
        if not isinstance(env, VecEnv) and isinstance(env.observation_space, spaces.Discrete):
            env = _patch_env(env)
            if monitor_wrapper and not is_wrapped(env, Monitor):
                env = Monitor(env)
            env = TabularVecEnv([lambda: env])
        return BaseAlgorithm._wrap_env(env, verbose, monitor_wrapper)

    def _exploration_code(self) -> int:
        return EXPLORATIONS[self.exploration]

    def learn(
        self: SelfTabularQ,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int | None = 4,
        tb_log_name: str = "TabularQ",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfTabularQ:
        """Q-learning for ``total_timesteps`` environment steps (summed over the VecEnv).

        ``callback.on_step()`` runs after each vectorised step, before the update, with the
        loop's locals ``obs``, ``actions``, ``rewards``, ``new_obs``, ``dones`` and ``infos``
        (as in SB3's off-policy loop, so a callback may still change the table the update uses).
        Logs are dumped every ``log_interval`` episodes.
        """
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        assert self.env is not None and self._last_obs is not None
        env = self.env
        code = self._exploration_code()
        obs = np.asarray(self._last_obs, dtype=np.int64).reshape(-1)
        while self.num_timesteps < total_timesteps:
            self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
            actions = act_batch(self.q_table, obs, code, self.exploration_rate, self._rng)
            new_obs, rewards, dones, infos = env.step(actions)
            new_obs = np.asarray(new_obs, dtype=np.int64)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                break
            any_done = bool(dones.any())
            self._train_step(obs, actions, rewards, new_obs, dones, infos, any_done)
            self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
            if any_done:
                self._update_info_buffer(infos, dones)
                for _ in range(int(dones.sum())):
                    self._episode_num += 1
                    if log_interval is not None and self._episode_num % log_interval == 0:
                        self.dump_logs()
            obs = new_obs
            self._last_obs = new_obs
        callback.on_training_end()
        return self

    def _train_step(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        new_obs: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
        any_done: bool,
    ) -> None:
        """Record the transitions and apply the Q-learning update, for every environment."""
        next_obs = new_obs
        terminals = dones
        if any_done:
            # A finished episode's new_obs is the next episode's first state: bootstrap from the
            # true last state, and only past a time limit (SB3's ``TimeLimit.truncated``).
            next_obs = new_obs.copy()
            terminals = dones.copy()
            for i in np.flatnonzero(dones):
                next_obs[i] = int(infos[i]["terminal_observation"])
                terminals[i] = not infos[i].get("TimeLimit.truncated", False)
        alpha = self.lr_schedule(self._current_progress_remaining)
        abs_td, stopped = learn_batch(
            self.q_table, self.env_model.arrays, obs, actions, rewards, next_obs, terminals, alpha, self.gamma
        )
        start = 0
        while stopped >= 0:  # a pair met more next states than the model has slots: grow, go on
            self.env_model.grow()
            start += stopped
            more, stopped = learn_batch(
                self.q_table, self.env_model.arrays, obs[start:], actions[start:], rewards[start:],
                next_obs[start:], terminals[start:], alpha, self.gamma,
            )
            abs_td += more
        self._abs_td_sum += abs_td
        self._n_td += obs.shape[0]

    def predict(
        self,
        observation: np.ndarray | int,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Greedy actions if ``deterministic``, else the current exploration policy (as DQN)."""
        obs = np.asarray(observation, dtype=np.int64)
        n_states = int(self.observation_space.n)
        if obs.size and (obs.min() < 0 or obs.max() >= n_states):
            raise ValueError(f"observation {observation!r} is outside the state range [0, {n_states})")
        if deterministic:
            return self.policy.predict(obs, state, episode_start, deterministic=True)
        actions = act_batch(self.q_table, obs.reshape(-1), self._exploration_code(), self.exploration_rate, self._rng)
        return (actions[0] if obs.ndim == 0 else actions.reshape(obs.shape)), state

    def dump_logs(self) -> None:
        """Write SB3's rollout/time scalars and the tabular ones (exploration, lr, mean |TD error|)."""
        assert self.ep_info_buffer is not None
        time_elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        fps = int((self.num_timesteps - self._num_timesteps_at_start) / time_elapsed)
        self.logger.record("time/episodes", self._episode_num, exclude="tensorboard")
        if len(self.ep_info_buffer) > 0 and len(self.ep_info_buffer[0]) > 0:
            self.logger.record("rollout/ep_rew_mean", safe_mean([info["r"] for info in self.ep_info_buffer]))
            self.logger.record("rollout/ep_len_mean", safe_mean([info["l"] for info in self.ep_info_buffer]))
        rate_name = "exploration_rate" if self.exploration == "epsilon_greedy" else "temperature"
        self.logger.record(f"rollout/{rate_name}", self.exploration_rate)
        self.logger.record("train/learning_rate", self.lr_schedule(self._current_progress_remaining))
        if self._n_td:
            self.logger.record("train/td_error", self._abs_td_sum / self._n_td)
        self.logger.record("train/model_pairs", self.env_model.n_pairs)
        self.logger.record("time/fps", fps)
        self.logger.record("time/time_elapsed", int(time_elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(step=self.num_timesteps)
        self._abs_td_sum, self._n_td = 0.0, 0

    def _excluded_save_params(self) -> list[str]:
        # The generator is re-created from the seed on load; the model is saved as tensors.
        return [*super()._excluded_save_params(), "_rng", "env_model", "exploration_schedule"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "env_model"], []
