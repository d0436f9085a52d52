"""The scheme's methods over a transition table: adapting at the drift, or at each step that surprises the learner.

The batch engine's ``incremental`` method starts the scheme at the drift, as the paper assumes
a known change time (or as an agent told by a notice, e.g. ``DriftSchedule``'s ``info["drift"]``):
:func:`adapt_at_drift`. Without a notice, ``IncrementalAdapt`` starts it when one of the
learner's own steps departs from the recorded model (``drift_test``): :func:`learn_on_surprise`
is that path over a transition table. Q-learning steps (the code ``run_episodes`` runs:
``select_action``, ``record_transition``, ``q_update``) until a step departs; then, as the
callback does before the step's update, the surprising step becomes a drift pair
(``detect_online``), the strategy's detector finds the others and its update writes Q and the
model in place; the step is learned; the episode goes on. Every later surprise triggers again.

Every scheme method is registered here by :func:`scheme_method` from a
:class:`~sb3_incrl.adapt.strategy.Strategy`: the same object ``IncrementalAdapt`` runs through
``model.learn`` (``experiments.sb3_path``).
"""

from __future__ import annotations

from typing import Any

import numba as nb
import numpy as np

from sb3_incrl.adapt.detectors import Local, NoDetector, Route, TableWorld, Uniform
from sb3_incrl.adapt.strategy import DEFAULT, Strategy
from sb3_incrl.adapt.tests import ExactTest
from sb3_incrl.adapt.updates import Neighbourhood, UpdateResult
from sb3_incrl.core.detection import DetectionResult
from sb3_incrl.core.local_detection import detect_online
from sb3_incrl.core.model import DEPARTS, SLOTS_FULL, ModelArrays, drift_test, record_transition
from sb3_incrl.core.neighbourhood import PairLog, graph_index
from sb3_incrl.core.optimism import NO_OPTIMISM, Optimism, bonus_weight, note_pair, optimism_cap, refresh_every
from sb3_incrl.core.qlearning import EXPLORATIONS, q_update, select_action
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.experiments.engine import OptimalTracker, copy_model, greedy_route_is_optimal, stage_record
from sb3_incrl.experiments.registry import (
    AfterDrift,
    LearnFn,
    Method,
    Start,
    StartFn,
    q_learning,
    register_method,
    start_from_old,
)

#: ``steps_until_surprise`` outcomes
ENDED = 0
SURPRISED = 1
NEW_PAIR = 2
REFRESH = 3

# numba caches compiled code per source file, so a cached caller does not see a change to optimism.py's note_pair:
# this file is edited with it (last: note_pair's "raised" asked only of a bump)


@nb.njit(cache=True)
def steps_until_surprise(
    q: np.ndarray,
    model: ModelArrays,
    table: TransitionTable,
    s: int,
    t: int,
    exploration: int,
    param: float,
    alpha: float,
    gamma: float,
    max_episode_steps: int,
    rng: np.ndarray,
    tolerance: float,
    step: np.ndarray,
    stop_at_new: bool,
    behaviour: np.ndarray,
    last: np.ndarray,
    clock: np.ndarray,
    refresh_at: int,
) -> int:
    """Q-learning steps of one episode from state ``s``, its ``t``-th step, until it ends or surprises.

    ENDED: ``step[0]`` = the episode's length. SURPRISED: ``step`` = (t, s, a, s_next, terminal)
    of the first step whose outcome departs from the model; that step is not recorded nor learned.
    NEW_PAIR (only with ``stop_at_new``): ``step`` as for SURPRISED, of a step that took a pair the
    model had never recorded; that step is recorded and learned. The learner acts on ``behaviour`` (Q, or with
    an optimistic update Q raised by its bonus); with ``refresh_at >= 0`` (an optimistic update), each step
    taken is noted in ``last`` at the learner's step ``clock[0]``, and REFRESH returns (``step`` = (t, s))
    before the step at which ``clock[0]`` reaches ``refresh_at``.
    """
    next_state, reward, terminal, _ = table
    while t < max_episode_steps:
        if 0 <= refresh_at <= clock[0]:
            step[0], step[1] = t, s
            return REFRESH
        a = select_action(behaviour, s, exploration, param, rng)
        s_next, r, done = next_state[s, a], reward[s, a], terminal[s, a]
        if drift_test(model, s, a, r, s_next, done, tolerance) == DEPARTS:
            step[0], step[1], step[2], step[3], step[4] = t, s, a, s_next, done
            return SURPRISED
        new = model.count[s, a] == 0
        if refresh_at >= 0:  # a state acted from for the first time, or a pair valued by its bonus: propagate
            new = note_pair(behaviour, model, last, s, a, clock[0], gamma) or new
            clock[0] += 1
        if record_transition(model, s, a, r, s_next, done) == SLOTS_FULL:
            raise ValueError("the model has too few successor slots for this table")
        q_update(q, s, a, r, s_next, done, alpha, gamma)
        if new and stop_at_new:
            step[0], step[1], step[2], step[3], step[4] = t, s, a, s_next, done
            return NEW_PAIR
        t += 1
        s = s_next
        if done:
            break
    step[0] = t
    return ENDED


def check_table_strategy(strategy: Strategy) -> None:
    """The batch engine steps deterministic tables with the exact test: on them ``AutoTest`` is the exact test
    (no record ever varies; its evidence is checked at each surprise), ``ChangeTest`` is refused."""
    if not strategy.test.exact:
        raise ValueError(
            f"the batch engine steps deterministic tables with the exact test; test={strategy.test!r} runs "
            "through model.learn only"
        )


def check_evidence(model: ModelArrays, strategy: Strategy) -> None:
    """``AutoTest`` at a surprise on a table: the record must show the evidence of a deterministic world that
    makes it exact (through ``model.learn`` it would hand the run to the change test, which the engine lacks)."""
    needed = getattr(strategy.test, "min_evidence", 0)
    if needed and int(model.count.sum()) - int(np.count_nonzero(model.count)) < needed:
        raise ValueError(
            f"test={strategy.test!r}: the record shows less evidence of a deterministic world than {needed} "
            "repeated outcomes, so the step would go to the change test, which the batch engine does not run"
        )


def scheme_record(detection: DetectionResult, result: UpdateResult) -> dict[str, Any]:
    """What one adaptation records (the keys ``IncrementalAdapt``'s history has too)."""
    return {
        "detector_steps": detection.steps,
        "detector_episodes": detection.episodes,
        "detector_coverage": detection.coverage,
        "coverage_reached": detection.reached,
        "drift_pairs": int(np.count_nonzero(detection.drift)),
        "neighbourhood_pairs": result.pairs,
        "sweeps": result.sweeps,
        "sweep_backups": result.backups,
        "sweep_converged": result.converged,
    }


def adapt_at_drift(
    q: np.ndarray, model: ModelArrays, world: TableWorld, strategy: Strategy, gamma: float
) -> tuple[ModelArrays, dict[str, Any]]:
    """The scheme at a known change time (no surprise to look at), in place on ``q`` and ``model``:
    (the model written, the record)."""
    detection = strategy.notice_detector().detect(world, model, None, strategy.test.reward_tolerance)
    result = strategy.update.apply(q, model, detection, gamma)
    return result.model, scheme_record(detection, result)


def learn_on_surprise(
    q: np.ndarray,
    model: ModelArrays,
    table: TransitionTable,
    optimal_return: float,
    exploration: str,
    params: np.ndarray,
    protocol: Any,
    rng: np.ndarray,
    strategy: Strategy,
    detector_rng: np.ndarray,
) -> dict[str, Any]:
    """Q-learning for ``len(params)`` episodes, adapting at every surprise; the stage's record plus the scheme's."""
    check_table_strategy(strategy)
    code, p, tolerance = EXPLORATIONS[exploration], protocol, strategy.test.reward_tolerance
    world = TableWorld(table, detector_rng, p.max_episode_steps, q)
    steps = np.zeros(params.size, np.int64)
    step = np.zeros(5, np.int64)
    tracker = OptimalTracker(greedy_route_is_optimal(q, *table, p.gamma, optimal_return))
    scheme = {
        "adaptations": 0,
        "detector_steps": 0,
        "detector_episodes": 0,
        "drift_pairs": 0,
        "neighbourhood_pairs": 0,
        "sweeps": 0,
        "sweep_backups": 0,
        "first_surprise_episode": -1,
    }
    continual = strategy.update.continual
    index, changed = graph_index(model), PairLog()
    bonus = _Bonus(strategy, model, q)
    if continual:  # as IncrementalAdapt when learning starts: Q made the record's values
        scheme["sweep_backups"] += strategy.update.keep_consistent(q, model, p.gamma, None, index, changed.pairs)
        scheme["sweep_backups"] += bonus.plan(q, model, p.gamma, None, index, changed.pairs)
    for e, param in enumerate(params):
        s, t = table.start, 0
        while True:
            outcome = steps_until_surprise(
                q,
                model,
                table,
                s,
                t,
                code,
                param,
                p.alpha,
                p.gamma,
                p.max_episode_steps,
                rng,
                tolerance,
                step,
                continual,
                bonus.behaviour,
                bonus.last,
                bonus.clock,
                bonus.refresh_at,
            )
            if outcome == ENDED:
                break
            if outcome == REFRESH:  # the bonus raised where it has grown, before the step
                t, s = int(step[0]), int(step[1])
                scheme["sweep_backups"] += bonus.refresh(q, model, p.gamma, index, changed.pairs)
                continue
            t, s, a, s_next, done = (int(x) for x in step)
            if outcome == NEW_PAIR:  # recorded and learned: its value propagated before the next action
                n_actions = q.shape[1]  # with optimism, every pair of s (its bonus reset, or s newly acted from)
                pair = np.arange(s * n_actions, (s + 1) * n_actions) if bonus.on else np.array([s * n_actions + a])
                changed.extend(pair)
                scheme["sweep_backups"] += strategy.update.keep_consistent(
                    q, model, p.gamma, pair, index, changed.pairs, bonus.now(), bonus.raised()
                )
            else:
                surprise = (s, a, float(table.reward[s, a]), s_next, bool(done))
                if bonus.on:  # the surprising step is taken now, though not recorded yet
                    note_pair(bonus.behaviour, model, bonus.last, s, a, int(bonus.clock[0]), p.gamma)
                    bonus.clock[0] += 1
                model = _adapt(q, model, world, surprise, strategy, p.gamma, scheme)
                index, changed = graph_index(model), PairLog()
                scheme["sweep_backups"] += bonus.plan(q, model, p.gamma, None, index, changed.pairs)
                if scheme["first_surprise_episode"] < 0:
                    scheme["first_surprise_episode"] = e + 1
                record_transition(model, s, a, table.reward[s, a], s_next, bool(done))
                q_update(q, s, a, table.reward[s, a], s_next, bool(done), p.alpha, p.gamma)
                changed.extend(np.array([s * q.shape[1] + a], np.int64))
            t, s = t + 1, s_next
            if done or t >= p.max_episode_steps:
                step[0] = t
                break
        steps[e] = step[0]
        tracker.after_episode(e + 1, greedy_route_is_optimal(q, *table, p.gamma, optimal_return))
    record = stage_record(steps, tracker.first, tracker.last_bad)
    record.update(scheme)
    record["planning_backups"] = scheme["sweep_backups"]
    return record


class _Bonus:
    """An optimistic update's state in the engine, as ``IncrementalAdapt`` keeps it: the table the learner acts
    on (Q itself without optimism), each pair's last step, the learner's steps, the next refresh (-1: no
    optimism), the bonus weight and an untried pair's reward."""

    def __init__(self, strategy: Strategy, model: ModelArrays, q: np.ndarray) -> None:
        self.strategy = strategy
        optimistic = strategy.update.optimism > 0
        self.behaviour = q.copy() if optimistic else q
        self.last = np.zeros(q.shape, np.int64) if optimistic else NO_OPTIMISM.last
        self.clock = np.zeros(1, np.int64)
        self.refresh_at = refresh_every(self.last.size) if optimistic else -1
        self.at = 0  # the learner step the bonus was last raised at
        self.kappa, self.base = bonus_weight(strategy.update.optimism, model) if optimistic else (0.0, 0.0)
        self.cap = optimism_cap(q, self.kappa, strategy.update.optimism)

    @property
    def on(self) -> bool:
        return self.refresh_at >= 0

    def raised(self) -> np.ndarray | None:
        """The table the learner acts on when it is not Q itself (an optimistic update), else None."""
        return self.behaviour if self.on else None

    def now(self) -> Optimism:
        if not self.on or self.kappa == 0.0:
            return NO_OPTIMISM
        return Optimism(self.last, self.at, self.kappa, self.base, self.cap)

    def plan(self, q: np.ndarray, model: ModelArrays, gamma: float, pairs: Any, index: Any, changed: Any) -> int:
        """``pairs`` (None: every pair it lags at) propagated in the table the learner acts on; the pairs written.
        (``q``: Q, whose changes it follows.)"""
        if not self.on:
            return 0
        return self.strategy.update.keep_consistent(self.behaviour, model, gamma, pairs, index, changed, self.now())

    def refresh(self, q: np.ndarray, model: ModelArrays, gamma: float, index: Any, changed: np.ndarray) -> int:
        """The bonus raised over every pair (one pass); the pairs written."""
        self.at = int(self.clock[0])
        self.refresh_at = self.at + refresh_every(self.last.size)
        if self.kappa == 0.0:
            self.kappa, self.base = bonus_weight(self.strategy.update.optimism, model)
        self.cap = optimism_cap(q, self.kappa, self.strategy.update.optimism)
        return self.plan(q, model, gamma, None, index, changed)


def _adapt(
    q: np.ndarray,
    model: ModelArrays,
    world: TableWorld,
    surprise: tuple,
    strategy: Strategy,
    gamma: float,
    scheme: dict[str, Any],
) -> ModelArrays:
    """The scheme at a surprise, as ``IncrementalAdapt.adapt``: the step's drift pair, the strategy's detector
    after it, its update in place; returns the model written."""
    s, a, r, s_next, done = surprise
    tolerance = strategy.test.reward_tolerance
    check_evidence(model, strategy)
    detection = strategy.detector.detect(
        world, model, detect_online(model, s, a, r, s_next, done, tolerance), tolerance
    )
    result = strategy.update.apply(q, model, detection, gamma)
    scheme["adaptations"] += 1
    for key, value in scheme_record(detection, result).items():
        if key in scheme and key != "first_surprise_episode":
            scheme[key] += value
    return result.model


def start_at_drift(strategy: Strategy) -> StartFn:
    """A method's ``start``: the strategy at the drift on copies of the old Q and model (the detector's stream)."""
    check_table_strategy(strategy)
    if strategy.update.continual:
        raise ValueError(
            f"update={strategy.update!r} plans between changes, which a method that adapts once at the drift and "
            "then runs plain Q-learning would ignore: run it at each surprise (at='surprise')"
        )

    def start(ctx: AfterDrift) -> Start:
        q, model = ctx.q_old.copy(), copy_model(ctx.model_old)
        world = TableWorld(ctx.tables.table, ctx.rng("detector"), ctx.protocol.max_episode_steps)
        model, record = adapt_at_drift(q, model, world, strategy, ctx.protocol.gamma)
        return Start(q, model, {**record, "planning_backups": record["sweep_backups"]})

    return start


def learn_at_surprises(strategy: Strategy) -> LearnFn:
    """A method's ``learn``: ``learn_on_surprise`` over the drifted table with ``strategy``."""
    check_table_strategy(strategy)

    def learn(name: str, start: Start, ctx: AfterDrift) -> dict[str, Any]:
        params = ctx.protocol.schedule(ctx.exploration, pretrain=False).values(ctx.protocol.episodes)
        return learn_on_surprise(
            start.q,
            start.model,
            ctx.tables.table,
            ctx.tables.optimal_return,
            ctx.exploration,
            params,
            ctx.protocol,
            ctx.rng(name),
            strategy,
            ctx.rng("detector"),
        )

    return learn


def scheme_method(name: str, label: str, strategy: Strategy, at: str, description: str) -> Method:
    """The registry entry of a scheme: at the drift (then Q-learning) or at each surprise, from ``strategy``."""
    if at == "drift":
        return Method(name, label, start_at_drift(strategy), q_learning, description, strategy, at)
    if at == "surprise":
        return Method(name, label, start_from_old, learn_at_surprises(strategy), description, strategy, at)
    raise ValueError(f"at={at!r} is unknown; allowed: ['drift', 'surprise']")


PAPER = Strategy.paper()

for _method in (
    scheme_method(
        "incremental",
        "incremental learning",
        PAPER,
        "drift",
        "the paper's scheme (uniform detector at the drift), then Q-learning",
    ),
    scheme_method(
        "replan",
        "replan (m = infinity)",
        Strategy(ExactTest(), Uniform(), Neighbourhood(m=None)),
        "drift",
        "the paper's detector at the drift, then sweeps over every pair that can reach it",
    ),
    scheme_method(
        "incremental-surprise",
        "incremental, detector at each surprise",
        PAPER,
        "surprise",
        "the paper's scheme (uniform detector) started when the learner's own step departs "
        "from its model, again at every later surprise; no notice of the drift",
    ),
    scheme_method(
        "incremental-online",
        "incremental, no detector (online)",
        Strategy(ExactTest(), NoDetector(), Neighbourhood()),
        "surprise",
        "the scheme with the learner's surprising step as the drift pair: its neighbourhood "
        "swept at once, again at every new surprise; no extra interaction",
    ),
    scheme_method(
        "incremental-local",
        "incremental, local detector at each surprise",
        Strategy(ExactTest(), Local(3), Neighbourhood()),
        "surprise",
        "the scheme started at a surprise with the directed local detector: the pairs within "
        "3 steps of the surprise (and of every drift pair it finds) retaken",
    ),
    scheme_method(
        "incremental-route",
        "incremental, route detector at each surprise",
        Strategy(ExactTest(), Route(), Neighbourhood()),
        "surprise",
        "the online scheme, plus, when the newest model knows no route to the goal, blocked "
        "and untried pairs re-verified nearest-first until a route is known",
    ),
    scheme_method(
        "incremental-local-route",
        "incremental, local (radius 1) + route detectors at each surprise",
        Strategy(ExactTest(), Local(1) >> Route(), Neighbourhood()),
        "surprise",
        "the local detector (radius 1) at each surprise, then the route detector "
        "when the newest model knows no route to the goal",
    ),
    scheme_method(
        "incremental-default",
        "IncrementalAdapt() (the default strategy)",
        DEFAULT,
        "surprise",
        "the default strategy (sb3_incrl.adapt.strategy.DEFAULT) at each surprise",
    ),
):
    register_method(_method)
