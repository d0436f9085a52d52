"""``IncrementalAdapt``: incremental adaptation to a drift as an SB3 callback, running a strategy object."""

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

from sb3_incrl.adapt.detectors import Detector, EnvWorld, NoDetector
from sb3_incrl.adapt.strategy import Periodic, Strategy
from sb3_incrl.adapt.tests import AutoTest
from sb3_incrl.adapt.updates import UpdateResult
from sb3_incrl.algorithm import TabularQ
from sb3_incrl.core.change_test import ChangeMonitor
from sb3_incrl.core.detection import DetectionResult, merge_detections
from sb3_incrl.core.entry import StepKernel
from sb3_incrl.core.local_detection import detect_online
from sb3_incrl.core.model import (
    DEPARTS,
    VARIES,
    ModelArrays,
    drift_test,
    empty_model,
    record_varies,
    scratch_model,
    untouched_zeros,
    with_more_slots,
)
from sb3_incrl.core.neighbourhood import GraphIndex, PairLog, graph_index
from sb3_incrl.core.optimism import NO_OPTIMISM, Optimism, bonus_weight, note_steps, optimism_cap, refresh_every
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.step_test import DEPARTED, NEW_EDGES, NOTED, VARIED, judge_and_learn
from sb3_incrl.jsonio import write_json_atomic
from sb3_incrl.validation import check_detector_spaces, checked_pairs

#: per-episode cap of the detector when the training env has no time limit to copy
DEFAULT_DETECTOR_EPISODE_STEPS = 10_000
#: a pair whose record a change wrote and that departs from it again within this many of its own visits keeps
#: producing new outcomes: it is stochastic (a deterministic drift's new outcome stays), and it counts inside
#: that change's record instead of starting a new one
STOCHASTIC_VISITS = 64
#: learner steps a record stays open after its last detection once it is a stochastic change (it holds a
#: stochastic pair, or the change test found it): a detection within them counts inside it
MERGE_WINDOW = 10_000
#: a continual update plans the pairs whose stochastic record the learner moved once this many are queued (one
#: propagation call for a batch of steps: each step moves its pair's mean, mostly by less than theta)
PLAN_BATCH = 32
#: what the per-step call is given for the optimistic update's note when there is none (empty, typed as the real ones)
NO_NOTE = (np.zeros((0, 0)), np.zeros((0, 0), np.int64))

DetectorEnv = gym.Env | Callable[[], gym.Env]
#: one vectorised step as the model records it: states, actions, rewards, next states, terminals
Step = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]

#: the keyword arguments of the former string-and-number API, and the object that now holds each
OLD_KEYWORDS = {
    "rho": "detector=Uniform(rho=...)",
    "max_detector_steps": "detector=Uniform(max_steps=...) / Local(max_steps=...) / Route(max_steps=...)",
    "max_detector_episode_steps": "detector=Uniform(episode_steps=...)",
    "local_radius": "detector=Local(radius=...)",
    "m": "update=Neighbourhood(m=...)",
    "theta": "update=Neighbourhood(theta=...)",
    "max_sweeps": "update=Neighbourhood(max_sweeps=...)",
    "reward_tolerance": "test=ExactTest(reward_tolerance=...) / AutoTest(reward_tolerance=...)",
    "change_test": "test=ExactTest() / ChangeTest() / AutoTest() (or 'exact', 'change', 'auto')",
    "false_alarm_rate": "test=ChangeTest(false_alarm_rate=...) / AutoTest(false_alarm_rate=...)",
    "remeasure": "update=Remeasure()",
    "check_every": "check=Periodic(every=...)",
    "check_budget": "check=Periodic(every, detector=Uniform(max_steps=...))",
}
#: the record keys logged at each adaptation
LOGGED = (
    "drift_pairs",
    "neighbourhood_pairs",
    "detector_steps",
    "detector_coverage",
    "sweeps",
    "sweep_backups",
    "sweep_delta_max",
    "adapt_seconds",
)


def refuse_old_keywords(old: dict[str, Any]) -> None:
    """TypeError naming each keyword of the former API given, and the object that takes it now."""
    if not old:
        return
    lines = [f"{k}={v!r}: {OLD_KEYWORDS.get(k, 'not an argument of IncrementalAdapt')}" for k, v in old.items()]
    raise TypeError(
        "IncrementalAdapt takes strategy objects (sb3_incrl.adapt): test=, detector=, update=, check=; "
        + "; ".join(lines)
    )


class IncrementalAdapt(BaseCallback):
    """Adapt a ``TabularQ`` model to a drift of its environment, then let learning go on.

    At every step, ``test`` judges the steps just observed against the model's record. A step
    that departs from a deterministic record (a surprise) is a drift pair: ``detector`` finds the
    others in a separate copy of the environment, and ``update`` writes the newest model and Q_n
    in place, at the cost of the pairs it touches. A change found by a statistical test is its
    own drift pair (no detector). Learning then continues in the same ``learn`` call, with SB3's
    counters, Monitor statistics and the current episode untouched (the detector never steps the
    training env). ``IncrementalAdapt()`` is :meth:`default`; :meth:`paper` is the paper's scheme.

    :param test: what judges each step (:mod:`sb3_incrl.adapt.tests`): ``ExactTest(reward_tolerance)``,
        ``ChangeTest(false_alarm_rate)``, ``AutoTest(false_alarm_rate, reward_tolerance)``, or an alias
        ``"exact"``, ``"change"``, ``"auto"``. Default: the default strategy's.
    :param detector: what runs after a surprise (:mod:`sb3_incrl.adapt.detectors`): ``Uniform(rho, max_steps,
        episode_steps)``, ``Local(radius, max_steps)``, ``Route(max_steps)``, ``NoDetector()``, a chain
        ``Local(1) >> Route()``, or an alias ``"uniform"``, ``"local"``, ``"route"``, ``"local-route"``,
        ``"none"``. Default: the default strategy's; ``NoDetector()`` with ``ChangeTest``.
    :param update: what writes Q_n and the newest model (:mod:`sb3_incrl.adapt.updates`):
        ``Neighbourhood(m, theta, max_sweeps)``, ``Sweep(theta, max_backups)``, ``Remeasure(plan)``, or an
        alias. Default: the default strategy's.
    :param check: ``Periodic(every, detector)``: a detector run every ``every`` learner steps, the only way
        to find a drift that surprises no step (a route that opens). A check that finds no drift pair
        writes no record.
    :param notice_key: an info key (e.g. ``"drift"``, which ``DriftSchedule`` sets) that announces a drift:
        a detector runs at that step, surprise or not (:meth:`notify_drift` does the same from code). With
        no surprise to look at, it is the strategy's first detector that needs none, else ``Uniform()``. Once
        the change test judges (``AutoTest`` in a world that varies), a notice is not acted on (a warning
        says so, once): the change test finds the changed pairs.
    :param detector_env: the environment the detector explores: an env or a factory called at each drift.
        Default: a deep copy of the first training env's unwrapped env in its current (drifted) layout
        (wrappers such as ``DriftSchedule`` are not copied, so the detector never triggers a drift).
    :param history_path: if given, the history (one record per change) is written there as JSON after
        each new record and at the end of training (it is also kept in ``model.adaptation_history``, which
        ``model.save`` stores).
    :param verbose: 1 prints a line per change.

    One change is one history record. A pair that departs again from the record a change wrote for it within
    ``stochastic_visits`` of its own visits is stochastic: the model keeps both outcomes (so the exact test no
    longer judges it; ``AutoTest`` hands over to the change test), it is re-planned at the next step, and the
    re-plan is counted inside that change's record (``replans``, ``stochastic_pairs``). Such a record, and a
    change the statistical test found, stays open for ``merge_window`` learner steps after its last detection
    (for the statistical test's next detection, for as long as the record has been open if that is longer):
    a surprise or a statistical change within them counts inside it too (``merged``, its pairs added to
    ``drift_pair_list``, its detector steps and sweeps added), so a slip change writes a handful of records,
    not one per slipping step. Records of a deterministic world (an obstacle, a moved goal) are unchanged.

    The detector's steps are real interaction: they are logged (``incremental/detector_steps``), added
    to ``model.detector_timesteps`` and kept in the history, but they do not count in
    ``model.num_timesteps`` (which drives SB3's schedules). The former keyword arguments (``rho``,
    ``m``, ``change_test`` ...) raise a ``TypeError`` naming the object that takes each now.
    """

    model: TabularQ

    def __init__(
        self,
        test: Any = None,
        detector: Any = None,
        update: Any = None,
        check: Any = None,
        notice_key: str | None = None,
        detector_env: DetectorEnv | None = None,
        history_path: str | os.PathLike | None = None,
        verbose: int = 0,
        **old: Any,
    ) -> None:
        refuse_old_keywords(old)
        super().__init__(verbose)
        self.strategy = Strategy.of(test, detector, update, check)
        self._reward_tolerance = self.strategy.test.reward_tolerance  # (the exact test's, read at every step)
        self._continual = self.strategy.update.continual  # (read at every step of the change test)
        if notice_key is not None and not isinstance(notice_key, str):
            raise TypeError(f"notice_key={notice_key!r} must be a string (an info key) or None")
        if notice_key is not None and not self.strategy.test.exact:
            raise ValueError(f"notice_key={notice_key!r} needs a test with an exact part (ExactTest, AutoTest)")
        self.notice_key = notice_key
        if detector_env is not None and not (isinstance(detector_env, gym.Env) or callable(detector_env)):
            raise TypeError(f"detector_env={detector_env!r} must be a gymnasium.Env, a callable returning one, or None")
        if detector_env is not None and isinstance(self.strategy.detector, NoDetector) and not self._explores():
            raise ValueError(f"detector_env={detector_env!r} is never explored: no detector, no notice, no check")
        self.detector_env = detector_env
        self.history_path = history_path
        self.history: list[dict[str, Any]] = []
        self._monitor = self._new_monitor() if not self.strategy.test.exact else None
        self._warned_varies = False
        self._warned_notice = False
        self._notified = False
        self._next_check = 0
        self._changes = 0  # changes adapted to (history records), which seed the detector's env per change
        self._rng = make_rng(None)
        self._attached: TabularQ | None = None  # the model whose adaptation_state this callback keeps
        self._index: GraphIndex | None = None
        self._changed = PairLog()
        self._edges = np.full(1, -1, np.int64)
        self._n_envs = 1  # the training env's number of environments (cached: SB3's ``training_env`` is a call)
        self._runs_last = False  # whether this callback runs last in the current learn and reads no notice
        self._q_table = np.empty((0, 0))  # the model's Q-table during a learn call
        self._observed: ModelArrays | None = None
        self._shown_deterministic = False
        self._drift = np.zeros((0, 0), np.bool_)
        #: the record a change wrote at each of its drift pairs (flat pair -> (record, the pair's count then))
        self._written: dict[int, tuple[dict[str, Any], int]] = {}
        #: stochastic pairs to re-plan at the next step (once the model holds their new outcome), by record
        self._replan: list[tuple[dict[str, Any], int]] = []
        self._new_pairs: list[int] = []  # pairs the record gained at the last step: propagated at the next
        self._moved_pairs: list[int] = []  # pairs whose varying record the learner moved: propagated in batches
        self._swept = False  # whether a continual update has made this model's Q its record's values
        self._stochastic = False  # whether the world has shown a stochastic outcome (Q-learning's samples lag)
        #: an optimistic update's state (``Sweep(optimism=...)``): the table the learner acts on (Q with the bonus;
        #: Q itself stays the record's values), the learner step each pair was last taken at, the learner's steps,
        #: the next refresh of the bonus, the bonus weight and an untried pair's reward
        self._q_plus: np.ndarray | None = None
        self._last: np.ndarray | None = None
        self._clock = 0
        self._next_refresh = 0
        self._bonus_at = 0  # the learner step the bonus was last raised at: it stays as then until the next raise
        self._noted_pairs = np.empty(1, np.int64)  # the pairs a step's note asks to propagate again, then -1
        #: the judgement, called through its compiled entry point (no numba dispatch at every step)
        self._judge_kernel = StepKernel(judge_and_learn, at=6)
        self._kappa = 0.0
        self._base = 0.0
        self._cap = 0.0  # the most an optimistic pair may be worth, as at the last raise
        #: pairs written by a continual update between changes (``Sweep(continual=True)``)
        self.planning_backups = 0

    #: see the class docstring: a pair that departs again within this many of its visits is stochastic
    stochastic_visits = STOCHASTIC_VISITS
    #: see the class docstring: learner steps a stochastic change's record absorbs further detections
    merge_window = MERGE_WINDOW

    @classmethod
    def paper(cls, **kwargs: Any) -> IncrementalAdapt:
        """The paper's scheme: ``ExactTest()``, ``Uniform()`` (rho 0.95), ``Neighbourhood()`` (m 12, theta 0.01)."""
        return cls.of(Strategy.paper(), **kwargs)

    @classmethod
    def default(cls, **kwargs: Any) -> IncrementalAdapt:
        """What ``IncrementalAdapt()`` runs: :data:`sb3_incrl.adapt.strategy.DEFAULT`."""
        return cls.of(Strategy.default(), **kwargs)

    @classmethod
    def of(cls, strategy: Strategy, **kwargs: Any) -> IncrementalAdapt:
        """The callback running ``strategy``; ``kwargs``: the callback's other arguments, or a part of the strategy
        to put in its place (``IncrementalAdapt.paper(check=Periodic(500))``)."""
        parts: dict[str, Any] = {
            "test": strategy.test,
            "detector": strategy.detector,
            "update": strategy.update,
            "check": strategy.check,
        }
        parts.update({name: kwargs.pop(name) for name in list(kwargs) if name in parts})
        return cls(**parts, **kwargs)

    def _explores(self) -> bool:
        return self.notice_key is not None or self.strategy.check is not None

    def _new_monitor(self) -> ChangeMonitor:
        return ChangeMonitor(self.strategy.test.false_alarm_rate, self.strategy.update.remeasures)

    def _init_callback(self) -> None:
        if not isinstance(self.model, TabularQ):
            raise TypeError(f"IncrementalAdapt works with a TabularQ model, got {type(self.model).__name__}")
        arrays = self.model.env_model.arrays
        if not self._keeps_state_of(self.model):
            self._take_up(self.model.current_adaptation_state(), arrays)
        self._after_reset = True  # the first step of a learn call also reads the reset infos of every env
        check, now = self.strategy.check, self.model.num_timesteps
        if check is not None and not now < self._next_check <= now + check.every:  # none yet, or counters reset
            self._next_check = now + check.every
        self._index, self._changed = graph_index(arrays), PairLog()  # kept while the model changes: O(pairs) once
        self._scratch(arrays)
        self._n_envs = self.training_env.num_envs
        self._edges = np.full(self._n_envs, -1, np.int64)
        self._noted_pairs = np.empty(self._n_envs * self.model.q_table.shape[1] + 1, np.int64)
        self._start_optimism(arrays)
        if self.strategy.update.continual and not self._swept:  # Q made the record's values, once per model
            self._plan(None)
            self._swept = True
        if isinstance(self.strategy.test, AutoTest) and self._monitor is None and record_varies(arrays):
            self._monitor = self._new_monitor()

    def _on_training_start(self) -> None:
        # a notice is read at every step, before the update
        self._runs_last = self.model.last_callback is self and self.notice_key is None
        self._q_table = self.model.q_table  # (the policy's view, fixed for the learn call: a property at every step)

    def update_locals(self, locals_: dict[str, Any]) -> None:
        """The loop's locals kept by reference, as :meth:`on_training_start` keeps them, not copied into the
        dict held: SB3's ``update_locals`` updates that dict with itself (``locals()`` of the same frame is one
        dict up to Python 3.12), about 1,900 instructions a step, 2 % of a small world's step. From Python 3.13
        ``locals()`` is a new snapshot at each call; this keeps the newest. No callback is a child of this one."""
        self.locals = locals_

    def state(self) -> dict[str, Any]:
        """What this callback carries from one step to the next, as plain data: the detector's random stream,
        the next periodic check, the changes so far and the change test's statistics. A save of its model
        writes it (``model.adaptation_state``), and an IncrementalAdapt that attaches to the loaded model
        takes it up, so that it goes on as this one would have."""
        return {
            "detector_rng": self._rng,
            "next_check": self._next_check if self.strategy.check is not None else None,
            "changes": self._changes,
            "monitor": None if self._monitor is None else self._monitor.state(),
            "swept": self._swept,
            "new_pairs": list(self._new_pairs),
            "moved_pairs": list(self._moved_pairs),
            "optimism": None
            if self._last is None
            else {
                "behaviour_q": self._q_plus,
                "last": self._last,
                "clock": self._clock,
                "next_refresh": self._next_refresh,
                "bonus_at": self._bonus_at,
                "cap": self._cap,
            },
        }

    def _keeps_state_of(self, model: TabularQ) -> bool:
        return self._attached is model and getattr(model._adaptation_state_of, "__self__", None) is self

    def _take_up(self, state: dict[str, Any], arrays: ModelArrays) -> None:
        """Go on from the model's adaptation state (none: a new stream seeded by the model's seed); the model
        this callback kept before keeps a copy of this callback's state as it is now."""
        if self._attached is not None and getattr(self._attached._adaptation_state_of, "__self__", None) is self:
            self._attached.adaptation_state = copy.deepcopy(self.state())
            self._attached._adaptation_state_of = None
        try:
            rng, seed = state.get("detector_rng"), self.model.seed
            if rng is None:
                self._rng = make_rng(None if seed is None else np.random.SeedSequence([seed, 0x1D5]))
            elif isinstance(rng, np.ndarray) and rng.dtype == np.uint64 and rng.shape == (1,):
                self._rng = rng.copy()
            else:
                raise ValueError(f"detector_rng={rng!r} is not a uint64 array of shape (1,)")
            self._next_check = int(state.get("next_check") or 0)
            self._changes = int(state.get("changes", 0))
            self._swept = bool(state.get("swept", False))
            self._new_pairs = self._pairs_of(state, "new_pairs")
            self._moved_pairs = self._pairs_of(state, "moved_pairs")
            self._take_up_optimism(state.get("optimism"))
            self._monitor = None
            if state.get("monitor") is not None and self.strategy.test.statistical:
                self._monitor = self._new_monitor()
                self._monitor.restore(state["monitor"], arrays)
            elif not self.strategy.test.exact:
                self._monitor = self._new_monitor()
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"IncrementalAdapt: the model's adaptation_state cannot be taken up: {err}") from None
        self._attached = self.model
        self.model._adaptation_state_of = self.state

    def _take_up_optimism(self, saved: Any) -> None:
        """An optimistic update's saved state (none: it starts afresh at the next training start)."""
        self._q_plus, self._last, self._clock, self._next_refresh, self._bonus_at = None, None, 0, 0, 0
        if saved is None or self.strategy.update.optimism == 0:
            return
        last, q_plus, shape = saved["last"], saved["behaviour_q"], self.model.q_table.shape
        if not isinstance(last, np.ndarray) or last.dtype != np.int64 or last.shape != shape:
            raise ValueError(f"optimism.last must be an int64 array of Q's shape {shape}")
        if not isinstance(q_plus, np.ndarray) or q_plus.dtype != np.float64 or q_plus.shape != shape:
            raise ValueError(f"optimism.behaviour_q must be a float64 array of Q's shape {shape}")
        if not np.isfinite(q_plus).all():
            raise ValueError("optimism.behaviour_q holds non-finite values")
        self._clock, self._next_refresh = int(saved["clock"]), int(saved["next_refresh"])
        self._bonus_at, self._cap = int(saved["bonus_at"]), float(saved["cap"])
        if last.size and last.min() < 0:
            raise ValueError(f"optimism.last holds a negative step ({last.min()})")
        self._last, self._q_plus = last.copy(), q_plus.copy()

    def _start_optimism(self, arrays: ModelArrays) -> None:
        """An optimistic update: its wait times and the table the learner acts on (kept, or from now: Q raised by
        the bonus), its bonus weight and an untried pair's reward from the record (each one O(|S| x |A|) pass
        per learn call); the model's behaviour policy acts on that table while this callback learns."""
        if self.strategy.update.optimism == 0:
            return
        if not self.model.gamma < 1:
            raise ValueError(
                f"update={self.strategy.update!r} needs gamma < 1 (an optimistic pair that stays is worth "
                f"c / (1 - gamma)), the model's gamma is {self.model.gamma!r}"
            )
        if self._last is None:
            self._last = np.full(self.model.q_table.shape, self._clock, np.int64)
            self._next_refresh = self._clock + refresh_every(self._last.size)
            self._bonus_at = self._clock
        self._kappa, self._base = bonus_weight(self.strategy.update.optimism, arrays)
        if self._q_plus is None:  # (a kept state keeps its table and the cap of its last raise)
            self._cap = self._bonus_cap()
            self._q_plus = self.model.q_table.copy()
            self._plan_behaviour(None)
        self.model.behaviour_q = self._q_plus

    def _optimism(self) -> Optimism:
        """The optimistic update's bonus as last raised (none without one, or before any reward is recorded): Q
        stays its values between two raises, so a change finds no pair lagging it."""
        if self._last is None or self._kappa == 0.0:
            return NO_OPTIMISM
        return Optimism(self._last, self._bonus_at, self._kappa, self._base, self._cap)

    def _bonus_cap(self) -> float:
        return optimism_cap(self.model.q_table, self._kappa, self.strategy.update.optimism)

    def _note_step(self) -> None:
        """An optimistic update, a step the exact test does not judge: the step's pairs taken now (in one compiled
        call with the record's arrays one by one), then :meth:`_noted`."""
        loc, arrays = self.locals, self.model.env_model.arrays
        assert self._last is not None and self._q_plus is not None
        n = note_steps(self._q_plus, *arrays, self._last, loc["obs"], loc["actions"], self._clock, self.model.gamma,
                       self._noted_pairs)  # fmt: skip
        self._noted(n > 0)

    def _noted(self, asked: bool) -> None:
        """After a step's note: the pairs it ``asked`` to propagate again queued (propagated at this step's plan),
        the clock moved on; every so often the bonus raised where it has grown (one pass over the pairs)."""
        assert self._last is not None
        if asked:
            noted = self._noted_pairs.tolist()  # (a few pairs, then -1: a list search beats np.argmax(noted < 0))
            self._new_pairs.extend(noted[: noted.index(-1)])
        self._clock += self._n_envs
        if self._clock >= self._next_refresh:
            self._next_refresh = self._clock + refresh_every(self._last.size)
            self._bonus_at = self._clock
            if self._kappa == 0.0:  # nothing was recorded when learning started
                self._kappa, self._base = bonus_weight(self.strategy.update.optimism, self.model.env_model.arrays)
            self._cap = self._bonus_cap()
            self._plan_behaviour(None)

    def _pairs_of(self, state: dict[str, Any], key: str) -> list[int]:
        """A saved state's queued pairs, checked (the plans that take them are not)."""
        return checked_pairs(np.asarray(state.get(key, []), np.int64), self.model.q_table.size, key).tolist()

    def notify_drift(self) -> None:
        """Announce a drift: the detector runs at the next step, whether the learner is surprised or not."""
        self._notified = True

    def _observed_step(self) -> Step:
        """This vectorised step as the model will record it: (s, a, r, s', terminal) per environment."""
        loc = self.locals  # (TabularQ.learn finds the true successors once, for the callbacks and the update)
        return loc["obs"], loc["actions"], loc["rewards"], loc["next_obs"], loc["terminals"]

    def _plan(self, pairs: np.ndarray | None) -> None:
        """A continual update between changes: the record's new pairs (None: every lagging pair) propagated, in Q
        and in the table the learner acts on (in one compiled call)."""
        self._keep_consistent(self.model.q_table, pairs, self._q_plus)

    def _plan_behaviour(self, pairs: np.ndarray | None) -> None:
        """An optimistic update: ``pairs`` (None: every pair it lags at) propagated in the table the learner acts
        on, with the bonus as last raised."""
        if self._q_plus is not None:
            self._keep_consistent(self._q_plus, pairs, None)

    def _keep_consistent(self, q: np.ndarray, pairs: np.ndarray | None, raised: np.ndarray | None) -> None:
        """The update's continual plan of ``pairs`` in ``q`` (and ``raised``, if any), on the newest record, the
        kept index and the bonus as last raised; its backups counted. Unchecked (a plan may come at every few
        steps): every argument is this callback's own, its tables and record taken up checked, the pairs written
        by its kernels or a detection's, checked when it arrives (:meth:`_update`)."""
        self.planning_backups += self.strategy.update.keep_consistent(
            q,
            self.model.env_model.arrays,
            self.model.gamma,
            pairs,
            self._index,
            self._changed.pairs,
            self._optimism(),
            raised,
            check=False,
        )

    def _on_step(self) -> bool:
        monitor = self._monitor
        exact = monitor is None  # (the change test, once it judges, judges every later step)
        if monitor is None:  # judged first: an optimistic update's note is made in the same compiled call
            quiet = self._learns_quiet_step()
            step, code = self._judge(self._last is not None, quiet)
            if quiet and not code and not self._new_pairs:
                return True  # learned in the judgement's call, and nothing else was due (_learns_quiet_step)
        elif self._learns_quiet_step() and monitor.idle():
            return self._test_quiet_step()
        elif self._last is not None:
            self._note_step()
        if self._replan:
            self._replan_stochastic()
            if exact:  # judged again on the record the re-plan wrote
                step, code = self._judge(False, False)
        self._plan_queued()
        if not exact:
            if self._notified or (self.notice_key is not None and self._noticed()):
                self._warn_notice()
            self._notified = False
            return self._statistical_step(self._observed_step(), queue=self.strategy.update.continual)
        if code and self._judged(step, code):
            return True
        if self._notified or (self.notice_key is not None and self._noticed()):
            self.adapt(*step, cause="notice")
        elif (check := self._due_check()) is not None:
            self._next_check = self.model.num_timesteps + check.every
            self.adapt(*step, cause="check")
        self._notified = False
        return True

    def _learns_quiet_step(self) -> bool:
        """Whether a step its test finds nothing in may be recorded and learned in the test's call
        (:meth:`~sb3_incrl.algorithm.TabularQ.step_learned`), exactly as the update would after this callback: it
        runs last (no callback runs between it and the update) and none of its own work on Q, the record or the
        raised table is due before the update (queued pairs to plan, a re-plan, the bonus's raise, a notice,
        a check: only the exact test runs one)."""
        return (  # (_plan_due and _due_check inlined: this runs at every step, and a call costs ~0.1 us)
            self._runs_last
            and not self._new_pairs
            and len(self._moved_pairs) < PLAN_BATCH
            and not self._replan
            and (self._last is None or self._clock + self._n_envs < self._next_refresh)
            and not self._notified
            and (
                self._monitor is not None or self.strategy.check is None or self.model.num_timesteps < self._next_check
            )
        )

    def _test_quiet_step(self) -> bool:
        """A step of the change test with nothing due (:meth:`_learns_quiet_step`) and nothing to flush: the
        optimistic update's note, the test and, when neither finds anything, the step's learning, in one compiled
        call (:meth:`~sb3_incrl.core.change_test.ChangeMonitor.observe_quiet`); then, as at any step, the plan of
        the pairs the note asked for and this step's pairs queued (:meth:`_statistical_step`)."""
        model, monitor, loc = self.model, self._monitor, self.locals
        assert monitor is not None  # the change test runs
        behaviour, last = NO_NOTE if self._last is None or self._q_plus is None else (self._q_plus, self._last)
        alpha = model._learning_rate()
        model.env_model.arrays, asked, learned = monitor.observe_quiet(
            model.env_model.arrays, loc["obs"], loc["actions"], loc["rewards"], loc["next_obs"], loc["terminals"],
            _doubled, (behaviour, last, self._clock, self._noted_pairs), self._q_table, alpha, model.gamma,
        )  # fmt: skip
        if learned is not None:
            model.step_learned(alpha, *learned)
        if self._last is not None:
            if asked or self._clock + self._n_envs >= self._next_refresh:
                self._noted(asked > 0)
            else:  # (what _noted does when nothing was asked and no raise is due, without a call at every step)
                self._clock += self._n_envs
        if asked:  # (nothing else makes a plan due: none was before this step, _learns_quiet_step)
            self._plan_queued()
        if self._continual:
            self._queue_tested(monitor)
        return True

    def _plan_queued(self) -> None:
        """The queued pairs planned, if a plan is due (:meth:`_plan_due`): they were recorded after their step's
        callback."""
        if self._plan_due():
            self._plan(np.asarray(self._new_pairs + self._moved_pairs, np.int64))
            self._new_pairs, self._moved_pairs = [], []

    def _queue_tested(self, monitor: ChangeMonitor) -> None:
        """A continual update: the pairs of the step the change test just tested queued for a plan, and its new
        edges told to the index (what :meth:`_queue_moves` and :meth:`_judged` do for the exact test)."""
        self._moved_pairs.extend(monitor.pairs.tolist())
        if monitor.edges[0] >= 0:
            self._new_edges(monitor.edges)

    def _plan_due(self) -> bool:
        """Whether this step plans queued pairs before the update: new pairs of the record, or a batch of moved ones."""
        return bool(self._new_pairs) or len(self._moved_pairs) >= PLAN_BATCH

    def _due_check(self) -> Periodic | None:
        """The periodic check if it runs at this step, else None."""
        check = self.strategy.check
        return check if check is not None and self.model.num_timesteps >= self._next_check else None

    def _judge(self, note: bool, learn: bool) -> tuple[Step, int]:
        """The exact test's judgement of this step (:func:`~sb3_incrl.core.step_test.judge_and_learn`): the step as
        judged and its bits; with ``note``, the optimistic update's note of the step's pairs in the same call,
        then :meth:`_noted`; with ``learn``, a step with no bit recorded and learned in that call too."""
        model, loc = self.model, self.locals
        step = loc["obs"], loc["actions"], loc["rewards"], loc["next_obs"], loc["terminals"]  # (_observed_step)
        behaviour, last = (self._q_plus, self._last) if note else NO_NOTE
        alpha = model._learning_rate() if learn else 0.0
        arrays = model.env_model.arrays
        code, abs_td, stopped = self._judge_kernel.run(arrays, (
            *arrays, *step, self._reward_tolerance, self._edges, behaviour, last, self._clock, model.gamma,
            self._noted_pairs, self._q_table, alpha,
        ))  # fmt: skip
        if learn and not code:
            model.step_learned(alpha, abs_td, stopped)
        if note:
            if code & NOTED or self._clock + self._n_envs >= self._next_refresh:
                self._noted(bool(code & NOTED))
            else:  # (what _noted does when nothing was asked and no raise is due, without a call at every step)
                self._clock += self._n_envs
        return step, code & ~NOTED

    def _judged(self, step: Step, code: int) -> bool:
        """A step that departs, varies or adds an edge: the index told, then the change test (the automatic
        test, once the world shows it varies) or the scheme; whether this step is done with."""
        if code & NEW_EDGES:
            self._new_edges(self._edges)
        if code & DEPARTED and self._written:
            repeats = self._repeats(step)
            if repeats.any():
                code |= VARIED  # the pair's record varies once the model holds this step
                if not self.strategy.test.statistical:
                    step = tuple(x[~repeats] for x in step)
                    if not self._departs(step):
                        code &= ~DEPARTED
        if self.strategy.test.statistical and (code & VARIED or code & DEPARTED and not self._deterministic()):
            self._monitor = self._new_monitor()
            self._shows_stochastic()
            self._statistical_step(step, queue=False)
            return True
        if code & VARIED:
            self._warn_varies(step)
            self._shows_stochastic()
            if self.strategy.update.continual:
                self._queue_moves(step)
        if code & DEPARTED:
            self.adapt(*step)
            self._notified = False
            return True
        return False

    def _queue_moves(self, step: Step) -> None:
        """A continual update in a world that varies: the step's pairs are queued for a plan (recording a step
        moves a varying record's mean, so Q lags it)."""
        n_actions = self.model.q_table.shape[1]
        self._moved_pairs.extend([s * n_actions + a for s, a in zip(step[0].tolist(), step[1].tolist())])

    def _new_edges(self, edges: np.ndarray) -> None:
        """The pairs in ``edges`` (a step's that add an edge to the record, then -1) told to the kept index, and
        queued to be propagated at the next step by a continual update."""
        gained = edges[edges >= 0]
        self._track_edges(gained)
        if self.strategy.update.continual:
            self._new_pairs.extend(gained.tolist())

    def _departs(self, step: Step) -> bool:
        arrays, tolerance = self.model.env_model.arrays, self._tolerance()
        return any(drift_test(arrays, s, a, r, s2, t, tolerance) == DEPARTS for s, a, r, s2, t in zip(*step))

    def _repeats(self, step: Step) -> np.ndarray:
        """Which entries of the step depart again from a record a change wrote less than ``stochastic_visits``
        visits of their pair ago (stochastic pairs): each is counted in that record and queued for a re-plan."""
        arrays, tolerance = self.model.env_model.arrays, self._tolerance()
        n_actions = arrays.count.shape[1]
        repeats = np.zeros(len(step[0]), np.bool_)
        for i, (s, a, r, s2, t) in enumerate(zip(*step)):
            written = self._written.get(int(s) * n_actions + int(a))
            if written is None or drift_test(arrays, s, a, r, s2, t, tolerance) != DEPARTS:
                continue
            record, count = written
            if arrays.count[s, a] - count < self.stochastic_visits:
                repeats[i] = True
                record["stochastic_pairs"] += 1
                record["last_timestep"] = int(self.model.num_timesteps)
                self._replan.append((record, int(s) * n_actions + int(a)))
        if repeats.any():
            self._shows_stochastic()
        return repeats

    def _replan_stochastic(self) -> None:
        """The stochastic pairs found at the last step re-planned on their record (which now holds both outcomes),
        each re-plan counted in its change's record."""
        by_record: dict[int, tuple[dict[str, Any], list[int]]] = {}
        for record, pair in self._replan:
            by_record.setdefault(id(record), (record, []))[1].append(pair)
        self._replan = []
        arrays = self.model.env_model.arrays
        for record, pairs in by_record.values():
            started = time.perf_counter()
            taken = np.unique(np.asarray(pairs, np.int64))
            observed, drift = self._scratch(arrays)  # empty: the record is the model's own
            drift.reshape(-1)[taken] = True
            detection = DetectionResult(drift, observed, 0, 0, 0, 0, 1.0, True, taken=taken)
            result = self._update(detection)
            self._clear_scratch(taken)
            self._count_replan(record, result, time.perf_counter() - started)
            arrays = self.model.env_model.arrays

    def _open_now(self, statistical: bool) -> dict[str, Any] | None:
        """The latest record, if it is a stochastic change whose last detection is within ``merge_window`` steps;
        for a detection of the statistical test, also within as many steps as the record has been open: it finds
        a change's rarely visited pairs ever later, so the gaps between one change's detections grow with its age."""
        if not self.history:
            return None
        last = self.history[-1]
        window = self.merge_window
        if statistical:
            window = max(window, last["last_timestep"] - last["timestep"])
        recent = self.model.num_timesteps - last["last_timestep"] <= window
        return last if last["stochastic"] and recent else None

    def _shows_stochastic(self) -> None:
        """The world just showed a stochastic outcome (a pair departing again, a record that varies, the switch to
        the change test): the latest records, each within ``merge_window`` steps of the next (the last one of now),
        are one stochastic change, merged into the first of them."""
        self._stochastic = True
        if not self.history:
            return
        since, tail = self.model.num_timesteps, []
        for record in reversed(self.history):
            if record["cause"] not in ("surprise", "change") or since - record["last_timestep"] > self.merge_window:
                break
            tail.append(record)
            since = record["timestep"]
        if not tail:
            return
        first, later = tail[-1], tail[-2::-1]
        first["stochastic"] = True
        if not later:
            return
        for record in later:
            self._merge(first, record)
        gone = {id(record) for record in later}
        self.history[:] = [r for r in self.history if id(r) not in gone]
        self.model.adaptation_history[:] = [r for r in self.model.adaptation_history if id(r) not in gone]
        self._changes -= len(later)  # ``first`` is the last record now: the next one is numbered after it
        self._written = {p: (first if id(r) in gone else r, c) for p, (r, c) in self._written.items()}
        self._replan = [(first if id(r) in gone else r, p) for r, p in self._replan]

    def _remember(self, record: dict[str, Any], pairs: list[list[int]]) -> None:
        """The drift pairs a record wrote, with their counts now (a later departure within ``stochastic_visits``
        visits shows a stochastic pair)."""
        arrays = self.model.env_model.arrays
        n_actions = arrays.count.shape[1]
        for s, a in pairs:
            self._written[s * n_actions + a] = (record, int(arrays.count[s, a]))

    def _merge(self, into: dict[str, Any], record: dict[str, Any]) -> None:
        """A detection of the open change counted inside its record: its pairs added, its costs summed."""
        into["merged"] += 1
        into["replans"] += 1 + record["replans"]
        for key in (
            "detector_steps",
            "detector_episodes",
            "varying_pairs",
            "sweeps",
            "sweep_backups",
            "adapt_seconds",
            "stochastic_pairs",
        ):
            into[key] += record[key]
        into["merged"] += record["merged"]
        into["sweep_delta_max"] = record["sweep_delta_max"]
        into["sweep_converged"] = into["sweep_converged"] and record["sweep_converged"]
        into["neighbourhood_pairs"] = max(into["neighbourhood_pairs"], record["neighbourhood_pairs"])
        pairs = sorted({tuple(p) for p in into["drift_pair_list"]} | {tuple(p) for p in record["drift_pair_list"]})
        into["drift_pair_list"] = [list(p) for p in pairs]
        into["drift_pairs"] = len(pairs)
        into["last_timestep"] = max(into["last_timestep"], record["last_timestep"])

    def _deterministic(self) -> bool:
        """AutoTest: whether the record shows enough evidence of a deterministic world (its pairs seen again,
        each time with the outcome recorded, ``min_evidence`` times in all); once shown, it stays shown."""
        if not self._shown_deterministic:
            count = self.model.env_model.arrays.count
            evidence = int(count.sum()) - int(np.count_nonzero(count))
            self._shown_deterministic = evidence >= getattr(self.strategy.test, "min_evidence", 0)
        return self._shown_deterministic

    def _track_edges(self, pairs: np.ndarray) -> None:
        """Pairs that gain a successor the kept index lacks; past an eighth of all pairs, the index is rebuilt."""
        self._changed.extend(pairs)
        if len(self._changed) > max(1024, self.model.q_table.size // 8):
            self._index, self._changed = graph_index(self.model.env_model.arrays), PairLog(pairs)

    def _statistical_step(self, step: Step, queue: bool) -> bool:
        """The statistical change test: the pairs it found changed at the last step (their records now replaced
        by their new outcomes) are the drift pairs, found from the learner's own steps (no detector-agent); then
        this step is tested and, with ``queue`` (a continual update), its pairs and new edges are queued."""
        monitor = self._monitor
        assert monitor is not None  # the change test runs
        drift = monitor.flush(self.model.env_model.arrays)
        change = None if drift is None else self._adapt_to_change(drift)
        self.model.env_model.arrays = monitor.observe(self.model.env_model.arrays, *step, _doubled)
        if queue:
            self._queue_tested(monitor)
        if change is not None:
            self._record_change(monitor.cause, *change)
        return True

    def _adapt_to_change(self, drift: np.ndarray) -> tuple[DetectionResult, UpdateResult, float]:
        """The update at the pairs the change test found changed (an (S, A) mask), timed."""
        started = time.perf_counter()
        arrays = self.model.env_model.arrays
        pairs = np.flatnonzero(drift)
        detection = DetectionResult(drift, _no_observation(arrays), 0, 0, 0, 0, 1.0, True, taken=pairs)
        result = self.strategy.update.apply(self.model.q_table, arrays, detection, self.model.gamma)
        self.model.env_model.arrays = result.model
        self._plan_behaviour(None)
        return detection, result, time.perf_counter() - started

    def _record_change(self, cause: str, detection: DetectionResult, result: UpdateResult, seconds: float) -> None:
        """A change the test found: its pairs told to the kept index (their records replaced: new successors),
        after the step's own new edges, and its history record; a re-plan while re-measuring is counted in its
        change's record."""
        assert detection.taken is not None
        self._track_edges(detection.taken)
        history = self.model.adaptation_history
        if cause == "remeasure" and history and history[-1]["cause"] == "change":
            self._count_replan(history[-1], result, seconds)
            return
        record = self._history_record([], detection, result, seconds)
        record.update(cause=cause, detector="none")
        record["stochastic"] = True  # the change test's changes: stochastic outcomes
        open_record = self._open_now(statistical=True)
        if open_record is not None:
            self._merge(open_record, record)
        else:
            self._publish(record)

    def _warn_notice(self) -> None:
        """Once: a notice came while the change test judges; no detector can tell a drift from chance in a world
        that varies, and forgetting the records at each notice measured worse (docs/nsgym_eval.md), so the
        change test alone finds the changed pairs."""
        if not self._warned_notice:
            self._warned_notice = True
            warnings.warn(
                "IncrementalAdapt: a drift notice came while the change test judges (the world varies): it is not "
                "acted on; the change test finds the changed pairs from the learner's steps",
                stacklevel=2,
            )

    @staticmethod
    def _count_replan(record: dict[str, Any], result: UpdateResult, seconds: float) -> None:
        """A re-plan while re-measuring, added to its change's record."""
        record["replans"] += 1
        record["sweeps"] += result.sweeps
        record["sweep_backups"] += result.backups
        record["sweep_delta_max"] = result.delta_max
        record["sweep_converged"] = record["sweep_converged"] and result.converged
        record["adapt_seconds"] += seconds

    def _noticed(self) -> bool:
        """Whether this step's infos (or, after an episode end, the next episode's reset info) hold the notice key."""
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
        tolerance = self.strategy.test.reward_tolerance
        where = next(
            (
                f" (state {int(s)}, action {int(a)})"
                for s, a, r, s2, t in zip(*step)
                if drift_test(self.model.env_model.arrays, s, a, r, s2, t, tolerance) == VARIES
            ),
            "",
        )
        warnings.warn(
            f"IncrementalAdapt: a pair{where} shows several successors or rewards, so the environment is "
            "stochastic or its rewards are noisy there; the exact drift test does not judge such pairs and "
            "may miss a drift on them. Use test=AutoTest() or ChangeTest() for stochastic environments.",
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
        """The uniform detector's default per-episode step cap: the training env's time limit, else 10 000."""
        spec = self.training_env.get_attr("spec", [0])[0]
        return int(getattr(spec, "max_episode_steps", None) or DEFAULT_DETECTOR_EPISODE_STEPS)

    def adapt(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminals: np.ndarray,
        cause: str = "surprise",
    ) -> dict[str, Any] | None:
        """Detection and update now, for this step; return the history record.

        ``cause`` is what started it (``"surprise"``, ``"notice"`` or ``"check"``); a periodic
        check that finds no drift pair only counts its detector steps and returns None.
        """
        started = time.perf_counter()
        step = (obs, actions, np.asarray(rewards, dtype=np.float64), next_obs, terminals)
        trigger = self._trigger(step)
        surprises = self._surprises(step)
        detector = self._detector_for(surprises, cause)
        detection = detector.detect(self._world(), self.model.env_model.arrays, surprises, self._tolerance())
        if cause == "check" and not detection.drift.any():
            self.model.detector_timesteps += detection.steps
            self.logger.record("incremental/check_steps", detection.steps)
            return None
        result = self._update(detection)
        record = self._history_record(trigger, detection, result, time.perf_counter() - started)
        record.update(cause=cause, detector=str(detector))
        if surprises is not None and surprises.taken is not None:  # a detector writes on in the surprise's arrays
            self._clear_scratch(
                surprises.taken if detection.taken is None else np.union1d(surprises.taken, detection.taken)
            )
        open_record = self._open_now(statistical=False) if cause == "surprise" else None
        if open_record is not None:
            self._merge(open_record, record)
        else:
            self._publish(record)
        self._remember(open_record or record, record["drift_pair_list"])
        if record["varying_pairs"]:  # the detector met pairs whose outcomes vary
            self._shows_stochastic()
        return open_record or record

    def _tolerance(self) -> float:
        return self.strategy.test.reward_tolerance

    def _consistent(self) -> bool:
        """Whether Q is the record's values at every pair: a continual update made it so and keeps it so while
        the world is deterministic and the test exact (a Q-learning step on a deterministic record moves Q to the
        value it has), so an update need not search every pair for values that lag the record."""
        deterministic = not self._stochastic and self._tolerance() == 0.0
        return self.strategy.update.continual and self._swept and deterministic

    def _detector_for(self, surprises: DetectionResult | None, cause: str) -> Detector:
        """The strategy's detector after a surprise; with none to look at, the check's or the notice's."""
        if surprises is not None:
            return self.strategy.detector
        if cause == "check" and self.strategy.check is not None:
            return self.strategy.check.detector
        return self.strategy.notice_detector()

    def _world(self) -> EnvWorld:
        """The detector's world: a copy of the new environment per detector run, seeded per change."""
        seed = None if self.model.seed is None else self.model.seed + self._changes
        return EnvWorld(self._make_detector_env, self._rng, self._episode_cap(), seed, self.model.q_table)

    def _trigger(self, step: Step) -> list[dict[str, Any]]:
        """What the learner saw on each departing pair, beside what the model had recorded."""
        arrays, tolerance = self.model.env_model.arrays, self._tolerance()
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
            if drift_test(arrays, s, a, r, s2, t, tolerance) == DEPARTS
        ]

    def _surprises(self, step: Step) -> DetectionResult | None:
        """The learner's own departing steps as drift pairs, found with no extra interaction (None: none).
        The first is written into the kept scratch arrays (cleared after the update), so no (S, A) array is
        allocated per surprise."""
        arrays, tolerance, found = self.model.env_model.arrays, self._tolerance(), None
        for s, a, r, s2, t in zip(*step):
            if drift_test(arrays, s, a, r, s2, t, tolerance) == DEPARTS:
                scratch = self._scratch(arrays) if found is None else None
                found = merge_detections(found, detect_online(arrays, s, a, r, s2, t, tolerance, scratch))
        return found

    def _scratch(self, arrays: ModelArrays) -> tuple[ModelArrays, np.ndarray]:
        """The (observed model, drift mask) ``detect_online`` writes into, made once for the record's shape."""
        shape = (*arrays.count.shape, arrays.successor.shape[2])
        if self._observed is None or self._observed.successor.shape != shape:
            self._observed, self._drift = scratch_model(*shape), untouched_zeros(shape[:2], np.bool_)
        return self._observed, self._drift

    def _clear_scratch(self, pairs: np.ndarray) -> None:
        """The scratch arrays emptied again at the pairs a detection wrote."""
        if self._observed is None:
            return
        states, actions = np.divmod(pairs, self._drift.shape[1])
        for array, empty in zip(self._observed, empty_model(1, 1, self._observed.successor.shape[2])):
            array[states, actions] = empty[0, 0]
        self._drift[states, actions] = False

    def _update(self, detection: DetectionResult) -> UpdateResult:
        """The update in place on the model's Q and record, with the kept index; the detector's steps counted."""
        taken = detection.taken if detection.taken is not None else np.flatnonzero(detection.observed.count)
        taken = checked_pairs(taken, self.model.q_table.size, "a detection's taken pairs")  # (a user's detector too)
        changed = np.concatenate([self._changed.pairs, taken])
        result = self.strategy.update.apply(
            self.model.q_table,
            self.model.env_model.arrays,
            detection,
            self.model.gamma,
            self._index,
            changed,
            self._consistent(),
        )
        self.model.env_model.arrays = result.model
        self._swept = self._swept and result.converged
        self._track_edges(taken)
        self._plan_behaviour(taken if self._consistent() else None)  # (the index told of the taken pairs' edges)
        self.model.detector_timesteps += detection.steps
        if detection.varying and not self._warned_varies:
            self._warned_varies = True
            warnings.warn(
                f"IncrementalAdapt: the detector met {detection.varying} pairs whose record shows several "
                "successors or rewards (a stochastic environment or noisy rewards); the exact drift test does "
                "not judge them. Use test=AutoTest() or ChangeTest() for stochastic environments.",
                stacklevel=3,
            )
        return result

    def _history_record(
        self, trigger: list[dict[str, Any]], detection: DetectionResult, result: UpdateResult, seconds: float
    ) -> dict[str, Any]:
        drift_pairs = np.flatnonzero(detection.drift) if detection.taken is None else _drift_pairs(detection)
        n_actions = detection.drift.shape[1]
        return {
            "drift": self._changes + 1,
            "timestep": int(self.model.num_timesteps),
            "episode": int(self.model._episode_num),
            "trigger": trigger,
            "drift_pairs": int(drift_pairs.size),
            "drift_pair_list": [[int(p // n_actions), int(p % n_actions)] for p in drift_pairs],
            "neighbourhood_pairs": result.pairs,
            "detector_steps": detection.steps,
            "detector_episodes": detection.episodes,
            "detector_coverage": detection.coverage,
            "coverage_reached": detection.reached,
            "varying_pairs": detection.varying,
            "sweeps": result.sweeps,
            "sweep_backups": result.backups,
            "sweep_delta_max": result.delta_max,
            "sweep_converged": result.converged,
            "replans": 0,
            "merged": 0,
            "stochastic": False,
            "stochastic_pairs": 0,
            "last_timestep": int(self.model.num_timesteps),
            "adapt_seconds": seconds,
            **self.strategy.describe(),
        }

    def _publish(self, record: dict[str, Any]) -> None:
        """The record into the history (the callback's and the model's), the log and the history file."""
        self.history.append(record)
        self.model.adaptation_history.append(record)
        self._changes += 1
        self._log(record)
        if self.history_path is not None:
            self.save_history(self.history_path)

    def _log(self, record: dict[str, Any]) -> None:
        """Write the change's numbers at this timestep, so TensorBoard shows them where it happened."""
        for key in LOGGED:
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
        """Write the history as JSON (atomically: a crash never leaves half a file)."""
        write_json_atomic(path, self.history, indent=2)

    def _on_training_end(self) -> None:
        if self.model.behaviour_q is self._q_plus:  # a learn call without this callback acts on Q again
            self.model.behaviour_q = None
        # rl-zoo3 calls on_training_end twice: writing the same history twice is harmless.
        # (pairs recorded at the last step stay queued, saved with the model, for the next step, as without a stop)
        if self.history_path is not None:
            self.save_history(self.history_path)


def _drift_pairs(detection: DetectionResult) -> np.ndarray:
    """Flat indices of the drift pairs of a detection that lists the pairs it took, in increasing order."""
    assert detection.taken is not None
    taken = np.sort(detection.taken)
    return taken[detection.drift.reshape(-1)[taken]]


def _doubled(arrays: ModelArrays) -> ModelArrays:
    """The record with twice its successor slots (for a step whose new successor finds none free)."""
    return with_more_slots(arrays, 2 * arrays.successor.shape[2])


def _no_observation(arrays: ModelArrays) -> ModelArrays:
    """An empty detector model of the record's shape (the statistical test observes with the learner's steps)."""
    n_states, n_actions = arrays.count.shape
    return empty_model(n_states, n_actions, 1)
