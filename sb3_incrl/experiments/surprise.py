"""Learning with the timing an agent really has: the drift is noticed when a step surprises the learner.

The batch engine's ``incremental`` method starts the scheme at the drift, as the paper assumes
a known change time (or as an agent told by a notice, e.g. ``DriftSchedule``'s ``info["drift"]``).
Without a notice, ``IncrementalAdapt`` starts it when one of the learner's own steps departs
from the recorded model (``drift_test``). This module is that path over a transition table:
Q-learning steps (the code ``run_episodes`` runs: ``select_action``, ``record_transition``,
``q_update``) until a step departs; then, as the callback does before the step's update, the
surprising step becomes a drift pair (``detect_online``), merged with what the method's
detector finds, the scheme adapts Q and the model, and the step is learned; the episode goes on.
Every later surprise triggers again.

Two methods of ``METHODS`` learn this way, both from the old Q and model (no notice, so no
reason to change anything before a surprise): ``incremental-surprise`` (the paper's uniform
detector, run at each surprise) and ``incremental-online`` (no detector: the surprising step is
the drift pair; no extra interaction).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numba as nb
import numpy as np

from sb3_incrl.core.detection import DetectionResult, detect_drift_on_table, merge_detections
from sb3_incrl.core.local_detection import detect_local_on_table, detect_online
from sb3_incrl.core.model import DEPARTS, SLOTS_FULL, ModelArrays, drift_test, record_transition
from sb3_incrl.core.qlearning import EXPLORATIONS, q_update, select_action
from sb3_incrl.core.route_search import detect_route_on_table
from sb3_incrl.core.scheme import adapt_q_table
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.experiments.engine import greedy_route_is_optimal, stage_record
from sb3_incrl.experiments.methods import AfterDrift, LearnFn, Method, Start, register_method, start_from_old

#: the local detector's neighbourhood radius (``IncrementalAdapt(local_radius=3)``'s default)
LOCAL_RADIUS = 3
#: the radius of the local detector before the route check in ``incremental-local-route``: the pairs entering
#: a changed state are within 1 step of it (the benchmark measured radius 1 cheaper than 2 and 3, as good)
VERIFY_RADIUS = 1
#: ``steps_until_surprise`` outcomes
ENDED = 0
SURPRISED = 1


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
) -> int:
    """Q-learning steps of one episode from state ``s``, its ``t``-th step, until it ends or surprises.

    ENDED: ``step[0]`` = the episode's length. SURPRISED: ``step`` = (t, s, a, s_next, terminal)
    of the first step whose outcome departs from the model; that step is not recorded nor learned.
    """
    next_state, reward, terminal, _ = table
    while t < max_episode_steps:
        a = select_action(q, s, exploration, param, rng)
        s_next, r, done = next_state[s, a], reward[s, a], terminal[s, a]
        if drift_test(model, s, a, r, s_next, done, tolerance) == DEPARTS:
            step[0], step[1], step[2], step[3], step[4] = t, s, a, s_next, done
            return SURPRISED
        if record_transition(model, s, a, r, s_next, done) == SLOTS_FULL:
            raise ValueError("the model has too few successor slots for this table")
        q_update(q, s, a, r, s_next, done, alpha, gamma)
        t += 1
        s = s_next
        if done:
            break
    step[0] = t
    return ENDED


#: what a method's detector finds once the learner is surprised: (model, table, rng, surprise) -> the
#: detection of this drift including ``surprise`` (``detect_online`` of the learner's step); every detector
#: starts from the table's start state, as ``IncrementalAdapt``'s starts from a reset of its copy of the
#: environment (its steps are an episode of their own); None: nothing beyond the surprising step itself
#: (the online scheme, no extra interaction)
Detector = Callable[[ModelArrays, TransitionTable, np.ndarray, DetectionResult], DetectionResult] | None


def learn_on_surprise(
    q: np.ndarray,
    model: ModelArrays,
    table: TransitionTable,
    optimal_return: float,
    exploration: str,
    params: np.ndarray,
    protocol: Any,
    rng: np.ndarray,
    detector: Detector,
    detector_rng: np.ndarray,
) -> dict[str, Any]:
    """Q-learning for ``len(params)`` episodes, adapting at every surprise; the stage's record plus the scheme's."""
    code, p = EXPLORATIONS[exploration], protocol
    steps = np.zeros(params.size, np.int64)
    step = np.zeros(5, np.int64)
    optimal = greedy_route_is_optimal(q, *table, p.gamma, optimal_return)
    first, last_bad = (0, -1) if optimal else (-1, 0)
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
    for e, param in enumerate(params):
        s, t = table.start, 0
        while (
            steps_until_surprise(
                q, model, table, s, t, code, param, p.alpha, p.gamma, p.max_episode_steps, rng, p.reward_tolerance, step
            )
            == SURPRISED
        ):
            t, s, a, s_next, done = (int(x) for x in step)
            model = _adapt(
                q,
                model,
                table,
                (s, a, float(table.reward[s, a]), s_next, bool(done)),
                protocol,
                detector,
                detector_rng,
                scheme,
            )
            if scheme["first_surprise_episode"] < 0:
                scheme["first_surprise_episode"] = e + 1
            record_transition(model, s, a, table.reward[s, a], s_next, bool(done))
            q_update(q, s, a, table.reward[s, a], s_next, bool(done), p.alpha, p.gamma)
            t, s = t + 1, s_next
            if done or t >= p.max_episode_steps:
                step[0] = t
                break
        steps[e] = step[0]
        if greedy_route_is_optimal(q, *table, p.gamma, optimal_return):
            first = e + 1 if first < 0 else first
        else:
            last_bad = e + 1
    record = stage_record(steps, first, last_bad)
    record.update(scheme)
    record["planning_backups"] = scheme["sweep_backups"]
    return record


def _adapt(
    q: np.ndarray,
    model: ModelArrays,
    table: TransitionTable,
    surprise: tuple,
    protocol: Any,
    detector: Detector,
    rng: np.ndarray,
    scheme: dict[str, Any],
) -> ModelArrays:
    """The scheme at a surprise, as ``IncrementalAdapt.adapt``: the step's drift pair merged with the detector's."""
    s, a, r, s_next, done = surprise
    detection = detect_online(model, s, a, r, s_next, done, protocol.reward_tolerance)
    if detector is not None:
        detection = detector(model, table, rng, detection)
    adaptation = adapt_q_table(q, model, detection, protocol.m, protocol.gamma, protocol.theta, protocol.max_sweeps)
    q[:] = adaptation.q
    scheme["adaptations"] += 1
    scheme["detector_steps"] += detection.steps
    scheme["detector_episodes"] += detection.episodes
    scheme["drift_pairs"] += int(np.count_nonzero(detection.drift))
    scheme["neighbourhood_pairs"] += adaptation.neighbourhood_pairs
    scheme["sweeps"] += adaptation.sweep.sweeps
    scheme["sweep_backups"] += adaptation.sweep.backups
    return adaptation.model


def uniform_detector(ctx: AfterDrift) -> Detector:
    """The paper's detector-agent (Algorithm 1) on the new table, started by a surprise."""
    p = ctx.protocol
    return lambda model, table, rng, surprise: merge_detections(
        surprise,
        detect_drift_on_table(table, model, p.rho, p.max_detector_steps, p.max_episode_steps, p.reward_tolerance, rng),
    )


def local_detector(radius: int = LOCAL_RADIUS) -> Callable[[AfterDrift], Detector]:
    """The directed local detector (``core.local_detection``) around the surprising state."""

    def detector(ctx: AfterDrift) -> Detector:
        p = ctx.protocol
        return lambda model, table, rng, surprise: merge_detections(
            surprise,
            detect_local_on_table(
                table,
                model,
                np.flatnonzero(surprise.drift.any(axis=1)),
                radius,
                p.max_detector_steps,
                p.reward_tolerance,
                start_state=table.start,
            ),
        )

    return detector


def route_detector(first: Callable[[AfterDrift], Detector] | None = None) -> Callable[[AfterDrift], Detector]:
    """The route detector (``core.route_search``: blocked and untried pairs re-verified only when no route to the
    goal is known), after ``first``'s detection if given (else right after the surprise)."""

    def detector(ctx: AfterDrift) -> Detector:
        p, before = ctx.protocol, None if first is None else first(ctx)

        def detect(model, table, rng, surprise):
            known = surprise if before is None else before(model, table, rng, surprise)
            return detect_route_on_table(table, model, known, table.start, p.max_detector_steps, p.reward_tolerance)

        return detect

    return detector


def learn_at_surprises(detector: Callable[[AfterDrift], Detector]) -> LearnFn:
    """A method's ``learn``: ``learn_on_surprise`` over the drifted table with ``detector(ctx)``."""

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
            detector(ctx),
            ctx.rng("detector"),
        )

    return learn


register_method(
    Method(
        "incremental-surprise",
        "incremental, detector at each surprise",
        start_from_old,
        learn_at_surprises(uniform_detector),
        description="the paper's scheme (uniform detector) started when the learner's own step departs "
        "from its model, again at every later surprise; no notice of the drift",
    )
)
register_method(
    Method(
        "incremental-online",
        "incremental, no detector (online)",
        start_from_old,
        learn_at_surprises(lambda ctx: None),
        description="the scheme with the learner's surprising step as the drift pair: its neighbourhood "
        "swept at once, again at every new surprise; no extra interaction",
    )
)
register_method(
    Method(
        "incremental-local",
        "incremental, local detector at each surprise",
        start_from_old,
        learn_at_surprises(local_detector()),
        description="the scheme started at a surprise with the directed local detector: the pairs within "
        f"{LOCAL_RADIUS} steps of the surprise (and of every drift pair it finds) retaken",
    )
)
register_method(
    Method(
        "incremental-route",
        "incremental, route detector at each surprise",
        start_from_old,
        learn_at_surprises(route_detector()),
        description="the online scheme, plus, when the newest model knows no route to the goal, blocked "
        "and untried pairs re-verified nearest-first until a route is known",
    )
)
register_method(
    Method(
        "incremental-local-route",
        "incremental, local (radius 1) + route detectors at each surprise",
        start_from_old,
        learn_at_surprises(route_detector(local_detector(VERIFY_RADIUS))),
        description=f"the local detector (radius {VERIFY_RADIUS}) at each surprise, then the route detector "
        "when the newest model knows no route to the goal",
    )
)
