"""``IncrementalAdapt``: the paper's incremental learning scheme as an SB3 callback."""

from __future__ import annotations

import copy
import os
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_incrl.algorithm import TabularQ
from sb3_incrl.core.detection import detect_drift
from sb3_incrl.core.model import any_reward_differs, reward_differs
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.scheme import adapt_q_table
from sb3_incrl.jsonio import write_json_atomic
from sb3_incrl.validation import (
    NON_NEGATIVE,
    POSITIVE,
    UNIT_OPEN_LOW,
    check_count,
    check_detector_spaces,
    check_number,
)

#: per-episode cap of the detector when the training env has no time limit to copy
DEFAULT_DETECTOR_EPISODE_STEPS = 10_000

DetectorEnv = gym.Env | Callable[[], gym.Env]


class IncrementalAdapt(BaseCallback):
    """Adapt a ``TabularQ`` model to a drift of its environment, then let learning go on.

    At every step it compares the rewards just observed with the model's record. When one
    differs (a drift), it runs the scheme of the paper: the detector-agent explores a
    separate copy of the environment with random actions (drift detection, Algorithm 1), the
    m-degree neighbourhood of the drift pairs is found (Eq. 6), swept (Algorithm 2) and fused
    into the Q-table (Algorithm 3); the model's record takes the detector's observations.
    Learning then continues from Q_n in the same ``learn`` call, with SB3's counters, Monitor
    statistics and the current episode untouched (the training env is *not* reset: the
    detector never steps it).

    Defaults (measured on both mazes with the batch engine, 10 seeds each; see README):

    :param rho: coverage threshold N_e / N_sum in (0, 1]. 0.95 leaves room for the pairs a
        drift seals off (1.3 % of Maze-v0's pairs with the paper's obstacle), which no
        detector can ever take again.
    :param m: neighbourhood degree. On Maze-v0 with the paper's drift, after the paper's
        alpha = 0.01 pre-training, the greedy policy is optimal right after adaptation for
        m >= 10 and not for m <= 8 (10 of 10 seeds each); on SimpleMaze-v0 m = 1 fails and
        m >= 2 works. 12 keeps a margin of two degrees and sweeps 388 pairs, 37 % of the 1040
        pairs Maze-v0's model records. A second obstacle placed on the new 43-step path needs
        far more (m = 30 in tests/test_incremental.py): old values just outside the
        neighbourhood are then too high, a limit of the scheme, not of this code.
    :param theta: sweep threshold on Delta_max; with rewards of +-100, 0.01 is 1e-4 of the
        reward scale, far below the gaps between actions' values.
    :param max_sweeps: cap on the sweeps (reported as ``sweep_converged = False`` when hit).
    :param max_detector_steps: budget of detector steps for one drift.
    :param max_detector_episode_steps: step cap of one detector episode; default: the
        training env's time limit, else 10 000.
    :param reward_tolerance: rewards within this distance of the record are not a drift
        (0 for the paper's deterministic rewards; raise it for noisy ones).
    :param detector_env: the environment the detector explores: an env or a factory called
        at each drift. Default: a deep copy of the first training env's unwrapped env in its
        current (drifted) layout, taken through ``VecEnv.get_attr("unwrapped")`` (with a
        ``SubprocVecEnv`` that is already a pickled copy). Wrappers such as
        ``DriftSchedule`` are not copied, so the detector never triggers a drift itself.
    :param history_path: if given, the per-drift history is written there as JSON after each
        drift (it is also kept in ``model.adaptation_history``, which ``model.save`` stores).
    :param verbose: 1 prints a line per drift.

    The detector's steps are real interaction with the environment: they are logged
    (``incremental/detector_steps``), added to ``model.detector_timesteps`` and kept in the
    history, but they do not count in ``model.num_timesteps`` (which drives SB3's schedules).
    """

    def __init__(
        self,
        rho: float = 0.95,
        m: int = 12,
        theta: float = 0.01,
        max_sweeps: int = 10_000,
        max_detector_steps: int = 200_000,
        max_detector_episode_steps: int | None = None,
        reward_tolerance: float = 0.0,
        detector_env: DetectorEnv | None = None,
        history_path: str | os.PathLike | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        self.rho = check_number("rho", rho, UNIT_OPEN_LOW)
        self.m = check_count("m", m, minimum=0)
        self.theta = check_number("theta", theta, POSITIVE)
        self.max_sweeps = check_count("max_sweeps", max_sweeps)
        self.max_detector_steps = check_count("max_detector_steps", max_detector_steps)
        self.max_detector_episode_steps = check_count(
            "max_detector_episode_steps", max_detector_episode_steps, allow_none=True
        )
        self.reward_tolerance = check_number("reward_tolerance", reward_tolerance, NON_NEGATIVE)
        if detector_env is not None and not (isinstance(detector_env, gym.Env) or callable(detector_env)):
            raise TypeError(
                f"detector_env={detector_env!r} must be a gymnasium.Env, a callable returning one, or None"
            )
        self.detector_env = detector_env
        self.history_path = history_path
        self.history: list[dict[str, Any]] = []

    def _init_callback(self) -> None:
        if not isinstance(self.model, TabularQ):
            raise TypeError(f"IncrementalAdapt works with a TabularQ model, got {type(self.model).__name__}")
        seed = self.model.seed
        self._rng = make_rng(None if seed is None else np.random.SeedSequence([seed, 0x1D5]))

    def _on_step(self) -> bool:
        obs, actions, rewards = self.locals["obs"], self.locals["actions"], self.locals["rewards"]
        if any_reward_differs(self.model.env_model.arrays, obs, actions, rewards, self.reward_tolerance):
            self.adapt(obs, actions, np.asarray(rewards, dtype=np.float64))
        return True

    def _make_detector_env(self) -> tuple[gym.Env, int]:
        """The env the detector explores and its per-episode step cap."""
        if isinstance(self.detector_env, gym.Env):
            env = self.detector_env
        elif self.detector_env is not None:
            env = self.detector_env()
        else:
            env = copy.deepcopy(self.training_env.get_attr("unwrapped", [0])[0])
        check_detector_spaces(env, self.model.observation_space, self.model.action_space)
        cap = self.max_detector_episode_steps
        if cap is None:
            spec = self.training_env.get_attr("spec", [0])[0]
            cap = getattr(spec, "max_episode_steps", None) or DEFAULT_DETECTOR_EPISODE_STEPS
        return env, int(cap)

    def adapt(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> dict[str, Any]:
        """Run detection, neighbourhood, sweeping and fusion now; return the history record."""
        model = self.model
        started = time.perf_counter()
        record_model = model.env_model.arrays
        trigger = [
            {"state": int(s), "action": int(a), "reward": float(r),
             "recorded": float(record_model.reward_sum[s, a] / record_model.count[s, a])}
            for s, a, r in zip(obs, actions, rewards)
            if reward_differs(record_model, s, a, r, self.reward_tolerance)
        ]
        env, episode_cap = self._make_detector_env()
        seed = None if model.seed is None else model.seed + len(self.history)
        detection = detect_drift(
            env, record_model, self.rho, self.max_detector_steps, episode_cap, self.reward_tolerance, self._rng, seed
        )
        adaptation = adapt_q_table(
            model.q_table, record_model, detection, self.m, model.gamma, self.theta, self.max_sweeps
        )
        model.q_table[:] = adaptation.q
        model.env_model.arrays = adaptation.model
        for item in trigger:  # a trigger pair the detector missed starts afresh with this step
            if reward_differs(adaptation.model, item["state"], item["action"], item["reward"], self.reward_tolerance):
                model.env_model.forget_pair(item["state"], item["action"])
        model.detector_timesteps += detection.steps
        drift_states, drift_actions = np.nonzero(detection.drift)
        record = {
            "drift": len(self.history) + 1,
            "timestep": int(model.num_timesteps),
            "episode": int(model._episode_num),
            "trigger": trigger,
            "drift_pairs": [[int(s), int(a)] for s, a in zip(drift_states, drift_actions)],
            "n_drift_pairs": int(drift_states.size),
            "neighbourhood_pairs": adaptation.neighbourhood_pairs,
            "detector_steps": detection.steps,
            "detector_episodes": detection.episodes,
            "detector_coverage": detection.coverage,
            "coverage_reached": detection.reached,
            "sweeps": adaptation.sweep.sweeps,
            "sweep_backups": adaptation.sweep.backups,
            "sweep_delta_max": adaptation.sweep.delta_max,
            "sweep_converged": adaptation.sweep.converged,
            "adapt_seconds": time.perf_counter() - started,
        }
        self.history.append(record)
        model.adaptation_history.append(record)
        self._log(record)
        if self.history_path is not None:
            self.save_history(self.history_path)
        return record

    def _log(self, record: dict[str, Any]) -> None:
        """Write the drift's numbers at this timestep, so TensorBoard shows them where it happened."""
        for key in ("n_drift_pairs", "neighbourhood_pairs", "detector_steps", "detector_coverage",
                    "sweeps", "sweep_backups", "sweep_delta_max", "adapt_seconds"):
            name = "drift_pairs" if key == "n_drift_pairs" else key
            self.logger.record(f"incremental/{name}", record[key])
        self.logger.record("incremental/drifts", record["drift"])
        self.logger.record("incremental/detector_steps_total", self.model.detector_timesteps)
        self.logger.dump(step=self.model.num_timesteps)
        if self.verbose >= 1:
            print(
                f"IncrementalAdapt: drift {record['drift']} at step {record['timestep']}: "
                f"{record['n_drift_pairs']} drift pairs, {record['neighbourhood_pairs']} in the neighbourhood, "
                f"{record['detector_steps']} detector steps (coverage {record['detector_coverage']:.3f}), "
                f"{record['sweeps']} sweeps, {record['adapt_seconds']:.3f} s"
            )

    def save_history(self, path: str | os.PathLike) -> None:
        """Write the per-drift history as JSON (atomically: a crash never leaves half a file)."""
        write_json_atomic(path, self.history, indent=2)

    def _on_training_end(self) -> None:
        # rl-zoo3 calls on_training_end twice: writing the same history twice is harmless.
        if self.history_path is not None:
            self.save_history(self.history_path)
