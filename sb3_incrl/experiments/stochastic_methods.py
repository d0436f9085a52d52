"""The methods after a slip change in a stochastic world: one small entry each in ``STOCHASTIC_METHODS``.

The protocol of a stochastic problem (``docs/benchmark.md``, "Stochastic problems"), the one of
``benchmarks/bench_slip_change.py``: epsilon-greedy with a constant epsilon (the slip keeps
exploring; a schedule decaying to 0 would make "optimal" a property of the schedule), alpha
0.1, gamma 0.99, the world's episode cap.

- **pre-training** in the original world from Q = 0, with the change test on every step and the
  scheme on each alarm (the incremental learner, so the record and the test's statistics are the
  ones it would have): ``pretrain_steps``, then on until the greedy policy is within 5 % of
  V*(start) of the original world, or ``pretrain_max_steps`` in all (whole episodes);
- **the slip change**, made by NS-Gym (``StochasticProblem.tables``);
- each method learns ``episodes`` episodes in the new world from its start (below), on its own
  random stream; after every episode its greedy policy (first-index argmax) is evaluated
  exactly on the true new P (``policy_values``): it is **optimal** when its value at the start
  is within ``optimal_rtol`` (5 %) of the new V*(start).

Every step goes through ``sb3_incrl.core.stochastic.learn_steps`` (``select_action``,
``q_update``, ``record_transition`` and the change test, as ``model.learn``), and an alarm
through ``adapt_after_change``: the same functions as ``bench_slip_change.py``. The planners
of :mod:`sb3_incrl.experiments.baselines` step a deterministic table and are refused here.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any, cast

import numpy as np

from sb3_incrl.adapt.updates import Neighbourhood
from sb3_incrl.core.change_test import (
    DEFAULT_FALSE_ALARM_RATE,
    REMEASURED,
    ChangeStats,
    empty_stats,
    estimator_window,
    threshold,
)
from sb3_incrl.core.model import ModelArrays, empty_model
from sb3_incrl.core.qlearning import EXPLORATIONS
from sb3_incrl.core.stochastic import (
    EPISODES,
    STEPS,
    StochasticTable,
    adapt_after_change,
    greedy_policy,
    learn_steps,
    new_cursor,
    optimal_values,
    policy_values,
    remeasure_after_change,
)
from sb3_incrl.experiments.engine import OptimalTracker, Schedule, copy_model, stage_record, stage_rng
from sb3_incrl.experiments.limits import greedy_expected_steps
from sb3_incrl.experiments.problems import StochasticProblem
from sb3_incrl.experiments.registry import register_label
from sb3_incrl.validation import POSITIVE, UNIT, UNIT_OPEN_LOW, check_count, check_members, check_number

#: the explorations of the stochastic protocol (a softmax temperature would depend on each world's reward scale)
STOCHASTIC_EXPLORATIONS = ("epsilon_greedy",)


@dataclass(frozen=True)
class StochasticProtocol:
    """Every parameter of a run on a stochastic problem (the module docstring says what each stage does).

    ``max_episode_steps`` None: the problem's own cap (``StochasticProblem.max_episode_steps``,
    set by :meth:`for_problem`). ``m``, ``theta``, ``max_sweeps``: the scheme on an alarm, as
    ``bench_slip_change.py`` (theta on FrozenLake's 0..1 value scale).
    """

    episodes: int = 5000
    pretrain_steps: int = 200_000
    pretrain_max_steps: int = 1_000_000
    epsilon: float = 0.1
    alpha: float = 0.1
    gamma: float = 0.99
    max_episode_steps: int | None = None
    false_alarm_rate: float = DEFAULT_FALSE_ALARM_RATE
    m: int = cast(int, Neighbourhood.m)  # the neighbourhood's default degree, 12 (None, all pairs, is not offered here)
    theta: float = 1e-4
    max_sweeps: int = Neighbourhood.max_sweeps
    optimal_rtol: float = 0.05

    def __post_init__(self) -> None:
        for name in ("episodes", "pretrain_max_steps", "max_sweeps"):
            check_count(name, getattr(self, name))
        check_count("pretrain_steps", self.pretrain_steps, minimum=0)
        check_count("m", self.m, minimum=0)
        if self.max_episode_steps is not None:
            check_count("max_episode_steps", self.max_episode_steps)
        for name, allowed in (
            ("epsilon", UNIT),
            ("alpha", UNIT_OPEN_LOW),
            ("gamma", UNIT_OPEN_LOW),
            ("false_alarm_rate", UNIT_OPEN_LOW),
            ("theta", POSITIVE),
            ("optimal_rtol", UNIT),
        ):
            check_number(name, getattr(self, name), allowed)
        if self.gamma >= 1.0:
            raise ValueError(f"gamma={self.gamma!r} must be < 1 (the greedy policy is judged by its discounted value)")
        if not self.pretrain_steps <= self.pretrain_max_steps:
            raise ValueError(
                f"pretrain_steps={self.pretrain_steps!r} must be in [0, pretrain_max_steps={self.pretrain_max_steps}]"
            )

    def schedule(self, exploration: str, pretrain: bool = False) -> Schedule:
        """The exploration per episode: epsilon, constant (the same in both stages)."""
        check_exploration(exploration)
        return Schedule(self.epsilon, self.epsilon, 1)

    def for_problem(self, problem: StochasticProblem) -> StochasticProtocol:
        """This protocol with the problem's episode cap when none is given."""
        if self.max_episode_steps is not None:
            return self
        return replace(self, max_episode_steps=problem.max_episode_steps)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def check_exploration(exploration: str) -> None:
    """ValueError unless the stochastic protocol runs ``exploration``."""
    if exploration not in STOCHASTIC_EXPLORATIONS:
        raise ValueError(
            f"exploration {exploration!r} is not run on stochastic problems; allowed: "
            f"{list(STOCHASTIC_EXPLORATIONS)} (a softmax temperature depends on each world's reward scale)"
        )


@dataclass
class Learner:
    """What a method learns with: Q, its model and the change test's statistics (``h`` its threshold,
    inf: no test), and ``m``: on an alarm, sweep the m-neighbourhood of the changed pair (None: do not adapt).

    ``remeasure``: at a change every other record is forgotten and re-measured, with a re-plan each
    time a pair's new evidence doubles (``remeasure_after_change``, ``learn_steps(..., measure_until)``);
    ``measuring`` once that started.
    """

    q: np.ndarray
    model: ModelArrays
    stats: ChangeStats
    h: float
    m: int | None
    remeasure: bool = False
    measuring: bool = False
    alarms: int = 0
    replans: int = 0
    backups: int = 0


def on_alarm(learner: Learner, verdict: int, s: int, a: int, protocol: StochasticProtocol) -> None:
    """The change test flagged (s, a) (its record already replaced), or a re-measured pair's evidence doubled
    (``REMEASURED``): the scheme, if the method adapts."""
    if verdict == REMEASURED:
        learner.replans += 1
    else:
        learner.alarms += 1
    if learner.m is None:
        return
    if learner.remeasure:
        adaptation = remeasure_after_change(
            learner.q,
            learner.model,
            learner.stats,
            verdict,
            s,
            a,
            learner.m,
            protocol.gamma,
            protocol.theta,
            protocol.max_sweeps,
        )
        learner.measuring = True
    else:
        adaptation = adapt_after_change(
            learner.q, learner.model, s, a, learner.m, protocol.gamma, protocol.theta, protocol.max_sweeps
        )
    learner.q[:] = adaptation.q
    learner.model = adaptation.model
    learner.backups += adaptation.sweep.backups


def learn_episode(
    learner: Learner,
    table: StochasticTable,
    protocol: StochasticProtocol,
    exploration: str,
    param: float,
    cursor: np.ndarray,
    rng: np.ndarray,
) -> int:
    """One whole episode from ``cursor`` (at the start), the change test and the scheme at each alarm; its steps."""
    episodes, steps = cursor[EPISODES], cursor[STEPS]
    while cursor[EPISODES] == episodes:
        until = estimator_window(learner.h) if learner.measuring else 0
        verdict, s, a = learn_steps(
            learner.q,
            learner.model,
            learner.stats,
            table,
            EXPLORATIONS[exploration],
            param,
            protocol.alpha,
            protocol.gamma,
            protocol.max_episode_steps,
            learner.h,
            protocol.max_episode_steps,
            cursor,
            rng,
            True,
            until,
        )
        if verdict:
            on_alarm(learner, verdict, s, a, protocol)
    return int(cursor[STEPS] - steps)


class GreedyCheck:
    """Whether the greedy policy's exact value at the start is within ``rtol`` of V*(start).

    Evaluated with ``policy_values`` on the true table; the verdict is kept while the greedy
    policy stays the same (most episodes change no argmax), so that the check costs ~nothing then.
    """

    def __init__(self, table: StochasticTable, gamma: float, optimal_return: float, rtol: float) -> None:
        self.table, self.gamma = table, gamma
        self.target = optimal_return - rtol * abs(optimal_return)
        self._policy: np.ndarray | None = None
        self.value = float("nan")

    def __call__(self, q: np.ndarray) -> bool:
        policy = greedy_policy(q)
        if self._policy is None or not np.array_equal(policy, self._policy):
            self._policy = policy
            self.value = float(policy_values(self.table, policy, self.gamma)[self.table.start])
        return self.value >= self.target


def learn_episodes(
    learner: Learner,
    table: StochasticTable,
    protocol: StochasticProtocol,
    exploration: str,
    params: np.ndarray,
    rng: np.ndarray,
    optimal: GreedyCheck,
) -> tuple[np.ndarray, int, int]:
    """``learn_episode`` for each of ``params``, the greedy policy checked after each: (steps of each
    episode, first k with an optimal greedy policy after k episodes, last k without; -1: none), as
    ``engine.learn_tracked``."""
    steps = np.zeros(params.size, np.int64)
    cursor = new_cursor(table)
    tracker = OptimalTracker(optimal(learner.q))
    for e in range(params.size):
        steps[e] = learn_episode(learner, table, protocol, exploration, float(params[e]), cursor, rng)
        tracker.after_episode(e + 1, optimal(learner.q))
    return steps, tracker.first, tracker.last_bad


class Pretrained:
    """The pre-trained learner's Q, model and statistics (read-only: each method copies what it uses)."""

    def __init__(self, learner: Learner, record: dict[str, Any]) -> None:
        self.q, self.model, self.stats, self.record = learner.q, learner.model, learner.stats, record

    def copy(self, h: float, m: int | None, remeasure: bool = False) -> Learner:
        return Learner(
            self.q.copy(), copy_model(self.model), ChangeStats(*(x.copy() for x in self.stats)), h, m, remeasure
        )


def pretrain(
    table: StochasticTable, protocol: StochasticProtocol, exploration: str, rng: np.ndarray, slots: int
) -> Pretrained:
    """From Q = 0 in the original world: ``pretrain_steps``, then until the greedy policy is optimal (within
    ``optimal_rtol``) or ``pretrain_max_steps``, whole episodes, with the change test and the scheme on."""
    n_states, n_actions, _ = table.next_state.shape
    learner = Learner(
        np.zeros((n_states, n_actions)),
        empty_model(n_states, n_actions, slots),
        empty_stats(n_states, n_actions, slots),
        threshold(protocol.false_alarm_rate),
        protocol.m,
    )
    optimal = GreedyCheck(
        table, protocol.gamma, float(optimal_values(table, protocol.gamma)[1][table.start]), protocol.optimal_rtol
    )
    param = float(protocol.schedule(exploration, pretrain=True).start)
    cursor = new_cursor(table)
    while cursor[STEPS] < protocol.pretrain_max_steps:
        learn_episode(learner, table, protocol, exploration, param, cursor, rng)
        if cursor[STEPS] >= protocol.pretrain_steps and optimal(learner.q):
            break
    record = {
        "episodes": int(cursor[EPISODES]),
        "learning_steps": int(cursor[STEPS]),
        "optimal": optimal(learner.q),
        "value": optimal.value,
        "false_changes": learner.alarms,
        "planning_backups": learner.backups,
    }
    return Pretrained(learner, record)


@dataclass(frozen=True)
class StochasticMethod:
    """One method after the slip change: its name (its random stream's too), label, and where it starts."""

    name: str
    label: str
    start: Callable[[Pretrained, StochasticProtocol, int], Learner]  # (pre-trained, protocol, slots) -> learner
    description: str = ""


STOCHASTIC_METHODS: dict[str, StochasticMethod] = {}


def register_stochastic_method(method: StochasticMethod) -> None:
    """Make a method available to ``sb3-incrl benchmark`` on the stochastic problems (its label to the figures)."""
    STOCHASTIC_METHODS[method.name] = method
    register_label(method.name, method.label)


def start_from_scratch(pre: Pretrained, protocol: StochasticProtocol, slots: int) -> Learner:
    n_states, n_actions = pre.q.shape
    return Learner(
        np.zeros_like(pre.q),
        empty_model(n_states, n_actions, slots),
        empty_stats(n_states, n_actions, slots),
        np.inf,
        None,
    )


def start_from_old(pre: Pretrained, protocol: StochasticProtocol, slots: int) -> Learner:
    return pre.copy(np.inf, None)


def start_adapting(pre: Pretrained, protocol: StochasticProtocol, slots: int) -> Learner:
    return pre.copy(threshold(protocol.false_alarm_rate), protocol.m)


def start_remeasuring(pre: Pretrained, protocol: StochasticProtocol, slots: int) -> Learner:
    return pre.copy(threshold(protocol.false_alarm_rate), protocol.m, remeasure=True)


def start_replanning(pre: Pretrained, protocol: StochasticProtocol, slots: int) -> Learner:
    return pre.copy(threshold(protocol.false_alarm_rate), pre.q.shape[0])


register_stochastic_method(
    StochasticMethod("without", "RL without pi*_old", start_from_scratch, "Q-learning from Q = 0 in the new world")
)
register_stochastic_method(
    StochasticMethod("with", "RL with pi*_old", start_from_old, "Q-learning from the old Q and model, no change test")
)
register_stochastic_method(
    StochasticMethod(
        "incremental",
        "incremental learning",
        start_adapting,
        "the old Q; the change test on every step, each flagged pair's m-neighbourhood swept (adapt_after_change)",
    )
)
register_stochastic_method(
    StochasticMethod(
        "incremental-remeasure",
        "incremental learning, re-measured",
        start_remeasuring,
        "as incremental, but at a change every other record is forgotten and re-measured, re-planning each time a "
        "pair's new evidence doubles (remeasure_after_change)",
    )
)
register_stochastic_method(
    StochasticMethod(
        "replan",
        "replan after each change",
        start_replanning,
        "as incremental with m = the number of states: every pair that can reach the flagged one is swept",
    )
)


def check_stochastic_methods(methods: Sequence[str], problem: str = "a stochastic problem") -> None:
    """ValueError naming the first method that cannot run on a stochastic problem, and the ones that can."""
    refusal = (
        f"cannot run on {problem} (a stochastic problem: successor distributions, while it steps a deterministic table)"
    )
    check_members("method", methods, STOCHASTIC_METHODS, refusal)


def after_change(
    method: str,
    pre: Pretrained,
    table: StochasticTable,
    protocol: StochasticProtocol,
    exploration: str,
    seed: int,
    run_index: int,
    slots: int,
    optimal_return: float,
) -> dict[str, Any]:
    """One method's ``episodes`` in the changed world from the pre-trained learner (left untouched)."""
    began = time.perf_counter()
    learner = STOCHASTIC_METHODS[method].start(pre, protocol, slots)
    optimal = GreedyCheck(table, protocol.gamma, optimal_return, protocol.optimal_rtol)
    params = protocol.schedule(exploration).values(protocol.episodes)
    steps, first, last_bad = learn_episodes(
        learner, table, protocol, exploration, params, stage_rng(seed, run_index, exploration, method), optimal
    )
    record = stage_record(steps, first, last_bad)
    record.update(
        {
            "detector_steps": 0,
            "total_steps": record["learning_steps"],
            "planning_backups": learner.backups,
            "changes_found": learner.alarms,
            "replans": learner.replans,
            "value": optimal.value,
            "seconds": time.perf_counter() - began,
        }
    )
    return record


def run_one_stochastic(
    problem: StochasticProblem,
    protocol: StochasticProtocol,
    exploration: str,
    seed: int,
    run_index: int,
    methods: Sequence[str] = ("without", "with", "incremental"),
) -> dict[str, Any]:
    """One run: pre-training, NS-Gym's slip change, each method; the record ``sb3-incrl benchmark`` saves."""
    check_stochastic_methods(methods, repr(problem.name))
    check_exploration(exploration)
    protocol = protocol.for_problem(problem)
    original, changed = problem.tables(False), problem.tables(True)
    slots = original.next_state.shape[2] + changed.next_state.shape[2]  # every successor of both worlds
    pre = pretrain(original, protocol, exploration, stage_rng(seed, run_index, exploration, "pretrain"), slots)
    worlds = {"original": original, "drifted": changed}
    cap = problem.max_episode_steps if protocol.max_episode_steps is None else protocol.max_episode_steps
    q_star = {k: optimal_values(t, protocol.gamma) for k, t in worlds.items()}
    v_star = {k: float(q_star[k][1][t.start]) for k, t in worlds.items()}
    records = {
        m: after_change(m, pre, changed, protocol, exploration, seed, run_index, slots, v_star["drifted"])
        for m in methods
    }
    return {
        "problem": problem.name,
        "exploration": exploration,
        "seed": int(seed),
        "run": int(run_index),
        "optimal_steps": {k: greedy_expected_steps(t, q_star[k][0], cap) for k, t in worlds.items()},
        "optimal_return": v_star,
        "pretrain": pre.record,
        "methods": records,
    }
