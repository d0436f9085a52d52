"""``TabularQ``: one-step tabular Q-learning as a Stable-Baselines3 algorithm.

A thin adapter: SB3 brings the environment handling, callbacks, logging and save/load;
the per-step work (action choice, Q update, model record) is the compiled code of
:mod:`sb3_incrl.core.qlearning`, called once per vectorised step.
"""

from __future__ import annotations

import io
import math
import pathlib
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any, ClassVar, NamedTuple, TypeVar, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common import utils as sb3_utils
from stable_baselines3.common.base_class import BaseAlgorithm, maybe_make_env
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ProgressBarCallback
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import save_to_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import check_for_correct_spaces, safe_mean
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.patch_gym import _patch_env

from sb3_incrl.core.qlearning import EXPLORATIONS, act_batch, learn_batch_arrays
from sb3_incrl.core.rng import make_rng
from sb3_incrl.env_model import EnvModel
from sb3_incrl.model_file import file_name, read_model_zip, restore, to_json_data
from sb3_incrl.policy import TabularPolicy
from sb3_incrl.validation import (
    ANY_FINITE,
    POSITIVE,
    UNIT,
    UNIT_OPEN_LOW,
    Interval,
    check_choice,
    check_discrete,
    check_finite_rewards,
    check_number,
    is_number,
)
from sb3_incrl.vec_env import TabularVecEnv

SelfTabularQ = TypeVar("SelfTabularQ", bound="TabularQ")


def last_callback(callback: BaseCallback) -> BaseCallback:
    """The callback that runs last at each step: a ``CallbackList``'s last, the progress bar aside (it only
    draws), looked for inside nested lists."""
    while isinstance(callback, CallbackList):
        working = [c for c in callback.callbacks if not isinstance(c, ProgressBarCallback)]
        if not working:
            return callback
        callback = working[-1]
    return callback


#: the allowed range of each numeric hyperparameter (checked at construction and on load)
HYPERPARAMETER_RANGES: dict[str, Interval] = {
    "gamma": UNIT,
    "exploration_fraction": UNIT,
    "exploration_initial_eps": UNIT,
    "exploration_final_eps": UNIT,
    "exploration_initial_temperature": POSITIVE,
    "exploration_final_temperature": POSITIVE,
    "q_init": ANY_FINITE,
}


def checked_hyperparameters(values: Mapping[str, Any]) -> dict[str, Any]:
    """The hyperparameters as floats (and the exploration name), each checked against its range."""
    checked: dict[str, Any] = {
        name: check_number(name, values[name], HYPERPARAMETER_RANGES[name]) for name in HYPERPARAMETER_RANGES
    }
    checked["exploration"] = check_choice("exploration", values["exploration"], EXPLORATIONS)
    return checked


def is_constant_schedule(schedule: Schedule) -> bool:
    """Whether ``schedule`` is SB3's schedule of a float (``FloatSchedule(ConstantSchedule(x))``, SB3 >= 2.6): its
    value never changes. (Any other callable, or an older SB3's closure, is asked at every step.)"""
    constant = getattr(sb3_utils, "ConstantSchedule", None)
    wrapper = getattr(sb3_utils, "FloatSchedule", None)
    return (
        constant is not None
        and wrapper is not None
        and type(schedule) is wrapper
        and type(getattr(schedule, "value_schedule", None)) is constant
    )


def check_learning_rate(learning_rate: Any) -> None:
    """A learning rate is a number in (0, 1] or a schedule (a callable, checked each time it is evaluated)."""
    if callable(learning_rate):
        return
    if not is_number(learning_rate):
        raise TypeError(
            f"learning_rate={learning_rate!r} must be a number in {UNIT_OPEN_LOW} or a schedule "
            f"(a callable of the progress remaining), not a {type(learning_rate).__name__}"
        )
    check_number("learning_rate", learning_rate, UNIT_OPEN_LOW)


class ExplorationSchedule(NamedTuple):
    """Epsilon or temperature, linear from ``start`` to ``end`` over the first ``fraction`` of training.

    As SB3's ``LinearSchedule``, but ``fraction = 0`` means the final value at once (SB3's
    divides by it), and its parameters are all it is: nothing to pickle.
    """

    start: float
    end: float
    fraction: float

    def __call__(self, progress_remaining: float) -> float:
        elapsed = 1.0 - progress_remaining
        if elapsed >= self.fraction:
            return self.end
        return self.start + elapsed * (self.end - self.start) / self.fraction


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
    observation_space: spaces.Discrete
    action_space: spaces.Discrete
    #: a table the behaviour policy acts on instead of Q while a callback learns with it (IncrementalAdapt's
    #: optimism: Q raised where a better route may hide), None: Q; never saved (the callback's state holds it)
    behaviour_q: np.ndarray | None = None
    # the hyperparameters, set from checked_hyperparameters
    gamma: float
    exploration: str
    exploration_fraction: float
    exploration_initial_eps: float
    exploration_final_eps: float
    exploration_initial_temperature: float
    exploration_final_temperature: float
    q_init: float

    def __init__(
        self,
        policy: str | type[TabularPolicy],
        env: GymEnv | str | None,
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
        hyperparameters = self._checked_arguments(locals())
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
        self._check_spaces()
        self.__dict__.update(hyperparameters)
        self._init_counters()
        if _init_setup_model:
            self._setup_model()

    @staticmethod
    def _checked_arguments(arguments: Mapping[str, Any]) -> dict[str, Any]:
        """Check every argument before SB3 sees one; return the hyperparameters TabularQ keeps."""
        if str(arguments["device"]) not in ("cpu", "auto"):
            raise ValueError(f"device={arguments['device']!r} is not supported: TabularQ runs on 'cpu' only")
        check_learning_rate(arguments["learning_rate"])
        return checked_hyperparameters(arguments)

    def _check_spaces(self) -> None:
        """Discrete spaces only (SB3's ``load`` builds the object without an env first: nothing to check)."""
        if self.env is not None:
            check_discrete("observation", self.observation_space)
            check_discrete("action", self.action_space)

    def _init_counters(self) -> None:
        """What TabularQ counts besides SB3's timesteps and episodes."""
        #: current epsilon or temperature (SB3's name for DQN's epsilon)
        self.exploration_rate = 0.0
        #: steps the detector-agent of IncrementalAdapt took (real interaction, not in num_timesteps)
        self.detector_timesteps = 0
        #: one JSON-able record per drift adapted to (written by IncrementalAdapt, saved with the model)
        self.adaptation_history: list[dict[str, Any]] = []
        #: the adaptation callback's state between steps (detector stream, next check, change statistics) as
        #: plain data: written by a save, taken up by the IncrementalAdapt that attaches next
        self.adaptation_state: dict[str, Any] = {}
        #: the attached IncrementalAdapt's ``state`` (not saved): what a save writes as ``adaptation_state``
        self._adaptation_state_of: Callable[[], dict[str, Any]] | None = None
        #: saves a callback asked for during the current step, written once the step is learned
        self._saves_after_step: list[tuple[Any, ...]] | None = None
        #: the callback that runs last at each step of the current ``learn``: the one that may record and learn a
        #: step in its own compiled call (no callback runs between it and the update), see :meth:`step_learned`
        self.last_callback: BaseCallback | None = None
        #: (alpha, sum of |TD error|, first environment that did not fit) of the step that callback learned
        self._learned: tuple[float, float, int] | None = None
        #: (a constant learning-rate schedule, its checked value): alpha at every step without calling it
        self._constant_rate: tuple[Schedule | None, float] = (None, 0.0)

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
        self.exploration_schedule: ExplorationSchedule | Callable[[float], float] = ExplorationSchedule(
            start, end, self.exploration_fraction
        )
        self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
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
            single = _patch_env(env)
            if monitor_wrapper and not is_wrapped(single, Monitor):
                single = Monitor(single)
            env = TabularVecEnv([lambda: single])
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
        (as in SB3's off-policy loop, so a callback may still change the table the update uses),
        and ``next_obs``, ``terminals``: the step's next states and terminals as the model records
        them (:meth:`true_successors`), found once for the callbacks and the update.
        A callback returning False stops ``learn`` after that step's update, so that
        ``learn(..., reset_num_timesteps=False)`` resumes from where the env is.
        ``obs``, ``actions`` and ``new_obs`` are table indices (0-based: for a
        ``Discrete(n, start=k)`` space, the env's value minus k; ``env_actions`` is what the
        env was sent). Observations that are not integers of the space and non-finite rewards
        are refused here, before any compiled code sees them.
        Logs are dumped every ``log_interval`` episodes.
        """
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        self.last_callback, self._learned = last_callback(callback), None
        try:
            callback.on_training_start(locals(), globals())
            assert self.env is not None and self._last_obs is not None
            env = self.env
            code = self._exploration_code()
            obs = self.policy.state_indices(self._last_obs).reshape(-1)
            while self.num_timesteps < total_timesteps:
                self.exploration_rate = self.exploration_schedule(self._current_progress_remaining)
                actions = self._select_actions(obs, code)
                env_actions = self.policy.env_actions(actions)
                env_obs, rewards, dones, infos = env.step(env_actions)
                new_obs = self.policy.state_indices(env_obs)
                check_finite_rewards(rewards, obs, actions, self.num_timesteps + 1)
                self.num_timesteps += env.num_envs
                any_done = bool(np.count_nonzero(dones))  # (a C count: ndarray.any() is a ufunc reduction, ~1 us)
                next_obs, terminals = self.true_successors(new_obs, dones, infos) if any_done else (new_obs, dones)
                callback.update_locals(locals())
                self._saves_after_step = []
                try:
                    continue_training = callback.on_step()
                    self._finish_step(obs, actions, rewards, next_obs, terminals, dones, infos, any_done, log_interval)
                    obs = new_obs
                    self._last_obs = cast(np.ndarray, env_obs)
                finally:
                    saves, self._saves_after_step = self._saves_after_step, None
                for args in saves:
                    self.save(*args)
                if not continue_training:
                    break
        finally:  # (the chain holds the loop's locals and globals: not kept past learn, nor copied with the model)
            self.last_callback, self._learned = None, None
        callback.on_training_end()
        return self

    def _finish_step(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminals: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
        any_done: bool,
        log_interval: int | None,
    ) -> None:
        """Record and learn the step just taken, then count its finished episodes.

        This runs even when a callback stopped training at this step: the env has already moved
        to ``new_obs``, so a later ``learn(..., reset_num_timesteps=False)`` goes on from there
        with the step recorded, exactly as an uninterrupted run would (skipping it would leave
        ``_last_obs`` behind the env and record a transition that never happened).
        """
        self._train_step(obs, actions, rewards, next_obs, terminals, dones)
        self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
        if any_done:
            self._update_info_buffer(infos, dones)
            for _ in range(np.count_nonzero(dones)):
                self._episode_num += 1
                if log_interval is not None and self._episode_num % log_interval == 0:
                    self.dump_logs()

    def _train_step(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminals: np.ndarray,
        dones: np.ndarray,
    ) -> None:
        """Record the transitions (next states and terminals as :meth:`true_successors` gives them) and apply the
        Q-learning update, for every environment (unless the last callback did, :meth:`step_learned`)."""
        learned, self._learned = self._learned, None
        if learned is None:
            alpha = self._learning_rate()
            abs_td, stopped = learn_batch_arrays(
                self.q_table, *self.env_model.arrays, obs, actions, rewards, next_obs, terminals, alpha, self.gamma
            )
        else:
            alpha, abs_td, stopped = learned
        start = 0
        while stopped >= 0:  # a pair met more next states than the model has slots: grow, go on
            self.env_model.grow()
            start += stopped
            more, stopped = learn_batch_arrays(
                self.q_table,
                *self.env_model.arrays,
                obs[start:],
                actions[start:],
                rewards[start:],
                next_obs[start:],
                terminals[start:],
                alpha,
                self.gamma,
            )
            abs_td += more
        if not math.isfinite(abs_td):  # finite rewards so large that Q overflowed (e.g. 1e308)
            self._refuse_non_finite_q(obs, actions, rewards)
        self._abs_td_sum += abs_td
        self._n_td += obs.shape[0]
        self._after_update(obs, actions, rewards, next_obs, terminals, dones)

    def step_learned(self, alpha: float, abs_td: float, stopped: int) -> None:
        """The last callback (:attr:`last_callback`) recorded and learned this step with ``alpha`` (the learning
        rate now, ``_learning_rate()``) in its own compiled call, as the update would have: the update takes
        its result (sum of |TD error|, first environment that did not fit the model or -1) instead. Saves one
        compiled call a step: IncrementalAdapt judges a step against the record, and a quiet step is learned in
        the same call."""
        self._learned = (alpha, abs_td, stopped)

    def _select_actions(self, obs: np.ndarray, code: int) -> np.ndarray:
        """The behaviour policy's actions for one VecEnv step (a hook: policy reuse chooses otherwise), on
        :attr:`behaviour_q` when a callback set one."""
        table = self.q_table if self.behaviour_q is None else self.behaviour_q
        return act_batch(table, obs, code, self.exploration_rate, self._rng)

    def _after_update(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminals: np.ndarray,
        dones: np.ndarray,
    ) -> None:
        """Called after each step's record and update with the true transitions (a hook for planning methods)."""

    def true_successors(
        self, new_obs: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]
    ) -> tuple[np.ndarray, np.ndarray]:
        """(next state, terminal) of each environment's step, as the model records it.

        A finished episode's ``new_obs`` is the next episode's first state: the true last state
        is ``terminal_observation``, and the step ends the episode unless a time limit cut it
        (SB3's ``TimeLimit.truncated``): only then does Q-learning bootstrap. ``IncrementalAdapt``
        puts the same (s', terminal) to the drift test.
        """
        if not np.count_nonzero(dones):  # (a fast C count: ndarray.any() costs a ufunc reduction, at every step)
            return new_obs, dones
        next_obs = new_obs.copy()
        terminals = dones.copy()
        for i in np.flatnonzero(dones):
            next_obs[i] = self.policy.state_indices(infos[i]["terminal_observation"], "terminal observation")
            terminals[i] = not infos[i].get("TimeLimit.truncated", False)
        return next_obs, terminals

    def _refuse_non_finite_q(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        """Name the step, state and action whose update left Q non-finite."""
        bad = int(np.flatnonzero(~np.isfinite(self.q_table[obs, actions]))[0])
        raise ValueError(
            f"Q(state index {int(obs[bad])}, action index {int(actions[bad])}) became "
            f"{self.q_table[obs[bad], actions[bad]]} at step {self.num_timesteps} (env {bad}, reward "
            f"{float(rewards[bad])!r}): the rewards are too large for float64 Q-values"
        )

    def _learning_rate(self) -> float:
        """alpha now: the schedule's value, refused unless in (0, 1] (NaN or 5.0 would poison the table). A constant
        rate (SB3's schedule of a float) is checked once and then read back: it is asked for at every step, and
        SB3's two nested schedule calls cost about 0.4 us."""
        schedule = self.lr_schedule
        if schedule is self._constant_rate[0]:
            return self._constant_rate[1]
        alpha = schedule(self._current_progress_remaining)
        if not 0.0 < alpha <= 1.0:
            raise ValueError(
                f"the learning_rate schedule returned {alpha!r} at progress_remaining="
                f"{self._current_progress_remaining:.6g} (timestep {self.num_timesteps}); allowed: {UNIT_OPEN_LOW}"
            )
        if is_constant_schedule(schedule):
            self._constant_rate = (schedule, alpha)
        return alpha

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray] | int,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Greedy actions if ``deterministic``, else the current exploration policy (as DQN).

        ``observation`` must hold integers of the observation space (checked, as in ``learn``).
        """
        if deterministic:
            return self.policy.predict(observation, state, episode_start, deterministic=True)
        states = self.policy.state_indices(observation)
        actions = act_batch(
            self.q_table, states.reshape(-1), self._exploration_code(), self.exploration_rate, self._rng
        )
        return self.policy.env_actions(actions, states.shape), state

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
        # Rebuilt on load from what is saved (the seed's stream is saved as its state array).
        return [
            *super()._excluded_save_params(),
            "lr_schedule",
            "exploration_schedule",
            "_saves_after_step",
            "_adaptation_state_of",
            "behaviour_q",
            "last_callback",
            "_learned",
            "_constant_rate",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "env_model"], []

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """Save in SB3's zip format, every attribute as plain JSON (nothing pickled; see :meth:`load`).

        A space or a known schedule (SB3's and rl-zoo3's linear and constant ones) is written
        as its parameters; an attribute JSON cannot hold is left out with a warning. Called by a
        callback during ``learn`` (SB3's ``CheckpointCallback``, ``EvalCallback``'s best model), the
        file is written once that step is recorded and learned: callbacks run before the update,
        when the env is a step ahead of ``_last_obs``, and a file written then would resume from
        a state the env has already left.
        """
        if self._saves_after_step is not None:
            self._saves_after_step.append((path, exclude, include))
            return
        self.adaptation_state = self.current_adaptation_state()
        excluded = set(exclude or ()) | set(self._excluded_save_params()) | set(self._get_torch_save_params()[0])
        excluded -= set(include or ())
        attributes = {name: value for name, value in self.__dict__.items() if name not in excluded}
        data = to_json_data(attributes, self._current_progress_remaining)
        save_to_zip_file(path, data=data, params=self.get_parameters(), pytorch_variables=None)

    def current_adaptation_state(self) -> dict[str, Any]:
        """The adaptation callback's state as it is now (the attached callback's, else the saved one)."""
        return self.adaptation_state if self._adaptation_state_of is None else self._adaptation_state_of()

    @classmethod
    def load(
        cls: type[SelfTabularQ],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        trust: bool = False,
        **kwargs: Any,
    ) -> SelfTabularQ:
        """Load a model saved by :meth:`save`, without unpickling anything.

        As SB3's ``load`` (``env``, ``custom_objects``, ``force_reset``, ``kwargs`` replacing
        attributes), except that a file whose data needs cloudpickle (a model saved by SB3's
        own ``save``, an older sb3-incrl, or a crafted file: unpickling runs the file's code)
        is refused unless ``trust=True``. Every malformed file (not a zip, a DQN/PPO zip, no
        ``policy.pth``, corrupted JSON, tables of the wrong size) raises
        :class:`~sb3_incrl.model_file.ModelFileError` naming the file. The exploration rate,
        schedule position and random stream are restored as saved.
        """
        where = file_name(path)
        data, params = read_model_zip(path, trust=trust, custom_objects=custom_objects)
        restore(where, lambda: cls._check_saved_spaces(data))
        if isinstance(env, str):  # a gym id, as the constructor takes
            env = maybe_make_env(env, data.get("verbose", 0))
        if env is not None:
            env = cls._wrap_env(env, data.get("verbose", 0))
            check_for_correct_spaces(env, data["observation_space"], data["action_space"])
            if force_reset:
                data["_last_obs"] = None
            data["n_envs"] = env.num_envs
        model = cls(policy=data["policy_class"], env=env, device=device, _init_setup_model=False)
        model.__dict__.update(data)
        model.__dict__.update(kwargs)
        restore(where, lambda: model._setup_loaded(params))
        return model

    @staticmethod
    def _check_saved_spaces(data: Mapping[str, Any]) -> None:
        check_discrete("saved observation", data["observation_space"])
        check_discrete("saved action", data["action_space"])
        if not (isinstance(data["policy_class"], type) and issubclass(data["policy_class"], TabularPolicy)):
            raise ValueError(f"the saved policy class {data['policy_class']!r} is not a TabularPolicy")

    def _setup_loaded(self, params: Mapping[str, Mapping[str, th.Tensor]]) -> None:
        """Check the loaded hyperparameters, build the table, put the saved tables and state in place."""
        self.__dict__.update(checked_hyperparameters(self.__dict__))
        if not (callable(self.learning_rate) or is_number(self.learning_rate)):  # its value is checked when used
            raise ValueError(f"learning_rate={self.learning_rate!r} is neither a number nor a schedule")
        saved_rate, saved_rng = self.exploration_rate, self.__dict__.get("_rng")
        self._setup_model()
        self.policy.load_q_table(params["policy"])
        self.env_model.load_state_dict(dict(params["env_model"]))
        self.exploration_rate = check_number("exploration_rate", saved_rate)
        if isinstance(saved_rng, np.ndarray) and saved_rng.dtype == np.uint64 and saved_rng.shape == (1,):
            self._rng = saved_rng
