"""``IncrementalAdapt``: the paper's incremental learning scheme as an SB3 callback."""

from __future__ import annotations

import copy
import os
import time
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_incrl.algorithm import TabularQ
from sb3_incrl.core.change_test import DEFAULT_FALSE_ALARM_RATE, ChangeMonitor
from sb3_incrl.core.detection import DetectionResult, detect_drift, merge_detections
from sb3_incrl.core.local_detection import detect_local, detect_online
from sb3_incrl.core.model import DEPARTS, VARIES, drift_test, empty_model, with_more_slots, worst_verdict
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.route_search import detect_route
from sb3_incrl.core.scheme import CHANGE_TESTS, DETECTORS, SCHEME_DEFAULTS, Adaptation, adapt_q_table
from sb3_incrl.jsonio import write_json_atomic
from sb3_incrl.validation import (
    NON_NEGATIVE,
    POSITIVE,
    UNIT_OPEN_LOW,
    check_choice,
    check_count,
    check_detector_spaces,
    check_number,
)

#: per-episode cap of the detector when the training env has no time limit to copy
DEFAULT_DETECTOR_EPISODE_STEPS = 10_000

DetectorEnv = gym.Env | Callable[[], gym.Env]
#: one vectorised step as the model records it: states, actions, rewards, next states, terminals
Step = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


class IncrementalAdapt(BaseCallback):
    """Adapt a ``TabularQ`` model to a drift of its environment, then let learning go on.

    At every step it puts each step just observed to the drift test against the model's
    record (:func:`~sb3_incrl.core.model.drift_test`: for a deterministic pair, a reward, a
    successor or a termination that departs from it). On a departure (a drift) it runs the
    scheme of the paper: the learner's surprising steps are drift pairs (their observation is
    the newest model of them), and the detector-agent explores a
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
    :param reward_tolerance: rewards within this distance of the record are not a drift (0 for
        the paper's deterministic rewards: they are compared with the last recorded one, up to
        float32 rounding). A pair whose record varies (several successors, or several rewards
        with a tolerance of 0) is not judged by the exact test; a warning says so, once.
    :param change_test: ``"exact"``, the test for deterministic pairs above, or ``"statistical"``
        for stochastic pairs and noisy rewards (:mod:`sb3_incrl.core.change_test`: adaptive CUSUMs
        on each pair's successors and rewards; a changed pair's record is replaced by its new
        outcomes and is the drift pair, found from the learner's own steps, with no detector-agent).
    :param false_alarm_rate: the statistical test's one knob: expected false drifts per step in a
        stationary world (default 1e-8: none measured in 3 x 10 x 10^6 steps, docs/drift_tests.md).
    :param remeasure: for a change that moves every pair at once (a slip change, NS-Gym): at a
        change found by the statistical test, every other pair's record is forgotten and
        re-learned from the new world, with a re-plan each time a pair's new evidence doubles,
        so the sweep never backs up old-world records (faster than continuing and than plain
        adaptation on both slip changes of docs/drift_tests.md). Off: the paper's local
        adaptation, right for a local drift (an obstacle), whose other records stay valid.
    :param detector: what runs after a surprise. ``"uniform"``: the paper's detector-agent
        (random actions until rho of the model's pairs are retaken); ``"local"``: a directed
        detector routed on the model that takes the pairs within ``local_radius`` steps of the
        surprise (and of each drift pair it finds) and stops when they are covered;
        ``"none"``: no detector, the surprising pairs are the drift pairs, swept at once (every
        later surprise adapts again); ``"route"``: as ``"none"``, but when the newest model then knows
        no route from the start to the goal, a detector re-verifies the pairs recorded as blocked
        (self-loops) and the untried ones, nearest first, until a route is known
        (:mod:`sb3_incrl.core.route_search`; no step at all when a route is left); ``"local-route"``:
        the local detector, then the route detector (the benchmark's best on blocking drifts with
        ``local_radius=1``, docs/benchmark.md). The learner's own departing steps are drift pairs in every mode.
    :param local_radius: the ``"local"`` detector's neighbourhood radius, in steps on the model.
    :param notice_key: an info key (e.g. ``"drift"``, which ``DriftSchedule`` sets when it
        applies a drift) that announces a drift: the detector runs at that step, surprise or not.
        :meth:`notify_drift` does the same from code. A notice without a surprise has no place to
        look at, so it runs the uniform detector in every mode.
    :param check_every: run a periodic check every this many learner steps (None: never): the
        uniform detector with a budget of ``check_budget`` steps. It is the only way to find a
        drift that opens a route (a shortcut): it surprises no step the learner takes.
    :param check_budget: detector steps of one periodic check.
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
        rho: float = SCHEME_DEFAULTS.rho,
        m: int = SCHEME_DEFAULTS.m,
        theta: float = SCHEME_DEFAULTS.theta,
        max_sweeps: int = SCHEME_DEFAULTS.max_sweeps,
        max_detector_steps: int = SCHEME_DEFAULTS.max_detector_steps,
        max_detector_episode_steps: int | None = None,
        reward_tolerance: float = SCHEME_DEFAULTS.reward_tolerance,
        change_test: str = SCHEME_DEFAULTS.change_test,
        false_alarm_rate: float | None = None,
        remeasure: bool = False,
        detector: str = SCHEME_DEFAULTS.detector,
        local_radius: int = 3,
        notice_key: str | None = None,
        check_every: int | None = None,
        check_budget: int = 10_000,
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
        self.change_test = check_choice("change_test", change_test, CHANGE_TESTS)
        if false_alarm_rate is not None and change_test == "exact":
            raise ValueError(
                f"false_alarm_rate={false_alarm_rate!r} applies to a statistical change_test, not to 'exact'"
            )
        self.false_alarm_rate = false_alarm_rate
        if not isinstance(remeasure, bool) or (remeasure and change_test != "statistical"):
            raise ValueError(f"remeasure={remeasure!r} must be a bool, and True only with change_test='statistical'")
        self.remeasure = remeasure
        self._monitor = (
            ChangeMonitor(false_alarm_rate or DEFAULT_FALSE_ALARM_RATE, remeasure)
            if change_test == "statistical"
            else None
        )
        self.detector = check_choice("detector", detector, DETECTORS)
        self.local_radius = check_count("local_radius", local_radius, minimum=0)
        if notice_key is not None and not isinstance(notice_key, str):
            raise TypeError(f"notice_key={notice_key!r} must be a string (an info key) or None")
        self.notice_key = notice_key
        self.check_every = check_count("check_every", check_every, allow_none=True)
        self.check_budget = check_count("check_budget", check_budget)
        if detector_env is not None and not (isinstance(detector_env, gym.Env) or callable(detector_env)):
            raise TypeError(f"detector_env={detector_env!r} must be a gymnasium.Env, a callable returning one, or None")
        self.detector_env = detector_env
        self.history_path = history_path
        self.history: list[dict[str, Any]] = []
        self._warned_varies = False
        self._notified = False
        self._next_check = 0

    def _init_callback(self) -> None:
        if not isinstance(self.model, TabularQ):
            raise TypeError(f"IncrementalAdapt works with a TabularQ model, got {type(self.model).__name__}")
        seed = self.model.seed
        self._rng = make_rng(None if seed is None else np.random.SeedSequence([seed, 0x1D5]))
        self._after_reset = True  # the first step of a learn call also reads the reset infos of every env
        if self.check_every is not None:
            self._next_check = self.model.num_timesteps + self.check_every

    def notify_drift(self) -> None:
        """Announce a drift: the detector runs at the next step, whether the learner is surprised or not."""
        self._notified = True

    def _observed_step(self) -> Step:
        """This vectorised step as the model will record it: (s, a, r, s', terminal) per environment."""
        dones = self.locals["dones"]
        next_obs, terminals = self.model.true_successors(self.locals["new_obs"], dones, self.locals["infos"])
        return self.locals["obs"], self.locals["actions"], self.locals["rewards"], next_obs, terminals

    def _on_step(self) -> bool:
        step = self._observed_step()
        if self._monitor is not None:
            return self._statistical_step(step)
        verdict = worst_verdict(self.model.env_model.arrays, *step, self.reward_tolerance)
        if verdict == VARIES:
            self._warn_varies(step)
        if verdict == DEPARTS:
            self.adapt(*step)
        elif self._notified or self._noticed():
            self.adapt(*step, cause="notice")
        elif self.check_every is not None and self.model.num_timesteps >= self._next_check:
            self._next_check = self.model.num_timesteps + self.check_every
            self.adapt(*step, cause="check")
        self._notified = False
        return True

    def _statistical_step(self, step: Step) -> bool:
        """The statistical change test: the pairs it found changed at the last step (their records now
        replaced by their new outcomes) are the drift pairs; no detector-agent (docs/drift_tests.md)."""
        arrays = self.model.env_model.arrays
        drift = self._monitor.flush(arrays)
        if drift is not None:
            started = time.perf_counter()
            detection = DetectionResult(drift, empty_model(*drift.shape, 1), 0, 0, 0, 0, 1.0, True)
            adaptation = adapt_q_table(
                self.model.q_table, arrays, detection, self.m, self.model.gamma, self.theta, self.max_sweeps
            )
            self._install(adaptation, detection)
            record = self._history_record([], detection, adaptation, time.perf_counter() - started)
            record.update(cause=self._monitor.cause)  # "change", or "remeasure": a re-plan while re-measuring
            self._publish(record)
        self.model.env_model.arrays = self._monitor.observe(
            self.model.env_model.arrays, *step, grow=lambda m: with_more_slots(m, 2 * m.successor.shape[2])
        )
        return True

    def _noticed(self) -> bool:
        """Whether this step's infos (or, after an episode end, the next episode's reset info) hold the notice key."""
        if self.notice_key is None:
            return False
        infos = list(self.locals["infos"])
        reset_infos = getattr(self.training_env, "reset_infos", None)
        if reset_infos is not None:
            ended = range(len(reset_infos)) if self._after_reset else np.flatnonzero(self.locals["dones"])
            infos += [reset_infos[i] for i in ended]
        self._after_reset = False
        return any(info.get(self.notice_key) for info in infos)

    def _warn_varies(self, step: Step) -> None:
        """Once: the exact drift test met a pair whose record varies, so it cannot see a drift there."""
        if self._warned_varies:
            return
        self._warned_varies = True
        where = next(
            (
                f" (state {int(s)}, action {int(a)})"
                for s, a, r, s2, t in zip(*step)
                if drift_test(self.model.env_model.arrays, s, a, r, s2, t, self.reward_tolerance) == VARIES
            ),
            "",
        )
        warnings.warn(
            f"IncrementalAdapt: a pair{where} shows several successors or rewards, so the environment is "
            "stochastic or its rewards are noisy there; the exact drift test does not judge such pairs and "
            "may miss a drift on them. Use the statistical test (change_test='statistical', with a "
            "false_alarm_rate) for stochastic environments.",
            stacklevel=2,
        )

    def _make_detector_env(self) -> tuple[gym.Env, bool]:
        """The env the detector explores, and whether this callback made it (and so closes it)."""
        if isinstance(self.detector_env, gym.Env):
            env, made = self.detector_env, False
        elif self.detector_env is not None:
            env, made = self.detector_env(), True
        else:
            env, made = copy.deepcopy(self.training_env.get_attr("unwrapped", [0])[0]), True
        check_detector_spaces(env, self.model.observation_space, self.model.action_space)
        return env, made

    def _episode_cap(self) -> int:
        """The uniform detector's per-episode step cap: the parameter, else the training env's time limit."""
        cap = self.max_detector_episode_steps
        if cap is None:
            spec = self.training_env.get_attr("spec", [0])[0]
            cap = getattr(spec, "max_episode_steps", None) or DEFAULT_DETECTOR_EPISODE_STEPS
        return int(cap)

    def adapt(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminals: np.ndarray,
        cause: str = "surprise",
    ) -> dict[str, Any] | None:
        """Detection, neighbourhood, sweeping and fusion now, for this step; return the history record.

        ``cause`` is what started it (``"surprise"``, ``"notice"`` or ``"check"``); a periodic
        check that finds no drift pair only counts its detector steps and returns None.
        """
        started = time.perf_counter()
        step = (obs, actions, np.asarray(rewards, dtype=np.float64), next_obs, terminals)
        trigger = self._trigger(step)
        detection = self._detect(step, cause)
        if cause == "check" and not detection.drift.any():
            self.model.detector_timesteps += detection.steps
            self.logger.record("incremental/check_steps", detection.steps)
            return None
        adaptation = adapt_q_table(
            self.model.q_table,
            self.model.env_model.arrays,
            detection,
            self.m,
            self.model.gamma,
            self.theta,
            self.max_sweeps,
        )
        self._install(adaptation, detection)
        record = self._history_record(trigger, detection, adaptation, time.perf_counter() - started)
        record.update(cause=cause, detector=self.detector)
        self._publish(record)
        return record

    def _detect(self, step: Step, cause: str) -> DetectionResult:
        """The drift pairs: the learner's surprises, plus what the chosen detector finds around them.

        A notice or a periodic check without a surprise has no place to look at: the uniform
        detector runs (with ``check_budget`` steps for a check).
        """
        surprises = self._surprises(step)
        if surprises is not None and self.detector == "none":
            return surprises
        if surprises is not None and self.detector in ("local", "local-route"):
            states = np.flatnonzero(surprises.drift.any(axis=1))
            surprises = merge_detections(
                surprises,
                self._run_detector(
                    lambda env, arrays, seed: detect_local(
                        env, arrays, states, self.local_radius, self.max_detector_steps, self.reward_tolerance, seed
                    )
                ),
            )
        if surprises is not None and self.detector in ("route", "local-route"):
            known = surprises
            return self._run_detector(
                lambda env, arrays, seed: detect_route(
                    env, arrays, known, self.max_detector_steps, self.reward_tolerance, seed
                )
            )
        if surprises is not None and self.detector == "local":
            return surprises
        budget = self.check_budget if cause == "check" else self.max_detector_steps
        return merge_detections(
            surprises,
            self._run_detector(
                lambda env, arrays, seed: detect_drift(
                    env, arrays, self.rho, budget, self._episode_cap(), self.reward_tolerance, self._rng, seed
                )
            ),
        )

    def _trigger(self, step: Step) -> list[dict[str, Any]]:
        """What the learner saw on each departing pair, beside what the model had recorded."""
        arrays = self.model.env_model.arrays
        return [
            {
                "state": int(s),
                "action": int(a),
                "reward": float(r),
                "recorded": float(arrays.reward_last[s, a]),
                "next_state": int(s2),
                "recorded_next_state": int(arrays.successor[s, a, 0]),
                "terminal": bool(t),
                "recorded_terminal": bool(arrays.successor_terminal[s, a, 0]),
            }
            for s, a, r, s2, t in zip(*step)
            if drift_test(arrays, s, a, r, s2, t, self.reward_tolerance) == DEPARTS
        ]

    def _surprises(self, step: Step) -> DetectionResult | None:
        """The learner's own departing steps as drift pairs, found with no extra interaction (None: none)."""
        arrays, found = self.model.env_model.arrays, None
        for s, a, r, s2, t in zip(*step):
            if drift_test(arrays, s, a, r, s2, t, self.reward_tolerance) == DEPARTS:
                found = merge_detections(found, detect_online(arrays, s, a, r, s2, t, self.reward_tolerance))
        return found

    def _run_detector(self, run: Callable[[gym.Env, Any, int | None], DetectionResult]) -> DetectionResult:
        """A detector in a copy of the new environment (closed afterwards if this callback made it)."""
        env, made = self._make_detector_env()
        seed = None if self.model.seed is None else self.model.seed + len(self.history)
        try:
            return run(env, self.model.env_model.arrays, seed)
        finally:
            if made:
                env.close()

    def _install(self, adaptation: Adaptation, detection: DetectionResult) -> None:
        """Q_n into the policy, the newest model into the record, the detector's steps into the counter."""
        self.model.q_table[:] = adaptation.q
        self.model.env_model.arrays = adaptation.model
        self.model.detector_timesteps += detection.steps
        if detection.varying and not self._warned_varies:
            self._warned_varies = True
            warnings.warn(
                f"IncrementalAdapt: the detector met {detection.varying} pairs whose record shows several "
                "successors or rewards (a stochastic environment or noisy rewards); the exact drift test does "
                "not judge them. Use the statistical test (change_test='statistical', with a false_alarm_rate).",
                stacklevel=3,
            )

    def _history_record(
        self, trigger: list[dict[str, Any]], detection: DetectionResult, adaptation: Adaptation, seconds: float
    ) -> dict[str, Any]:
        drift_states, drift_actions = np.nonzero(detection.drift)
        return {
            "drift": len(self.history) + 1,
            "timestep": int(self.model.num_timesteps),
            "episode": int(self.model._episode_num),
            "trigger": trigger,
            "drift_pairs": int(drift_states.size),
            "drift_pair_list": [[int(s), int(a)] for s, a in zip(drift_states, drift_actions)],
            "neighbourhood_pairs": adaptation.neighbourhood_pairs,
            "detector_steps": detection.steps,
            "detector_episodes": detection.episodes,
            "detector_coverage": detection.coverage,
            "coverage_reached": detection.reached,
            "varying_pairs": detection.varying,
            "sweeps": adaptation.sweep.sweeps,
            "sweep_backups": adaptation.sweep.backups,
            "sweep_delta_max": adaptation.sweep.delta_max,
            "sweep_converged": adaptation.sweep.converged,
            "adapt_seconds": seconds,
        }

    def _publish(self, record: dict[str, Any]) -> None:
        """The record into the history (the callback's and the model's), the log and the history file."""
        self.history.append(record)
        self.model.adaptation_history.append(record)
        self._log(record)
        if self.history_path is not None:
            self.save_history(self.history_path)

    def _log(self, record: dict[str, Any]) -> None:
        """Write the drift's numbers at this timestep, so TensorBoard shows them where it happened."""
        for key in (
            "drift_pairs",
            "neighbourhood_pairs",
            "detector_steps",
            "detector_coverage",
            "sweeps",
            "sweep_backups",
            "sweep_delta_max",
            "adapt_seconds",
        ):
            self.logger.record(f"incremental/{key}", record[key])
        self.logger.record("incremental/drifts", record["drift"])
        self.logger.record("incremental/detector_steps_total", self.model.detector_timesteps)
        self.logger.dump(step=self.model.num_timesteps)
        if self.verbose >= 1:
            print(
                f"IncrementalAdapt: drift {record['drift']} at step {record['timestep']}: "
                f"{record['drift_pairs']} drift pairs, {record['neighbourhood_pairs']} in the neighbourhood, "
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
