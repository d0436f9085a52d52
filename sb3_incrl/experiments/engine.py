"""The batch engine: the paper's maze protocol over transition tables, compiled.

One run is: pre-train Q-learning from Q = 0 in the original layout (a fixed number of
episodes, then until the greedy route is optimal, i.e. its return is V*(start)); apply the
drift; then learn for ``Protocol.episodes`` episodes in the new layout with each method
(``sb3_incrl.experiments.methods``). The per-step work is
``sb3_incrl.core.qlearning.run_episodes`` (the code ``TabularQ`` runs, compiled once), the
scheme is a strategy object of :mod:`sb3_incrl.adapt` (what ``IncrementalAdapt`` runs,
``experiments.surprise``): this module only sequences them, seeds them and records what happened. Runs are independent, so
:mod:`sb3_incrl.experiments.dispatch` spreads them over processes.
"""

from __future__ import annotations

import zlib
from dataclasses import asdict, dataclass
from typing import Any

import numba as nb
import numpy as np

from sb3_incrl.core.model import ModelArrays, empty_model
from sb3_incrl.core.qlearning import EXPLORATIONS, q_learning_episode
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.envs import greedy_path
from sb3_incrl.experiments.problems import GAMMA, Problem, Tables
from sb3_incrl.validation import NON_NEGATIVE, UNIT, UNIT_OPEN_LOW, check_count, check_number

#: random streams of a run: one per stage, so that a method's numbers do not depend on another's
#: (the paper's methods keep these codes; any other stage name, e.g. a newer method's, is hashed)
STAGES = ("pretrain", "without", "with", "incremental", "detector")


@dataclass(frozen=True)
class Schedule:
    """An exploration parameter per episode: linear from ``start`` to ``end`` over ``episodes``, then ``end``."""

    start: float
    end: float
    episodes: int

    def values(self, n: int) -> np.ndarray:
        ramp = np.arange(n) / max(self.episodes, 1)
        return self.start + (self.end - self.start) * np.minimum(ramp, 1.0)


@dataclass(frozen=True)
class Protocol:
    """Every parameter of a run; ``docs/protocol.md`` says why each default is what it is.

    Pre-training runs ``pretrain_episodes`` episodes (so that the old Q is well learned, as
    after the paper's "the optimal path is learned"), then goes on at the schedule's final
    value until the greedy route (first-index argmax, as ``TabularPolicy`` acts) is optimal
    (its discounted return is V*(start)), or ``pretrain_max_episodes`` in all. The post-drift
    schedule is the same for the three methods. The scheme's parameters live on its strategy objects
    (``experiments.surprise``); ``reward_tolerance`` is the planners'.
    """

    episodes: int = 1000
    pretrain_episodes: int = 5000
    pretrain_max_episodes: int = 20_000
    pretrain_epsilon: Schedule = Schedule(1.0, 0.1, 900)
    pretrain_temperature: Schedule = Schedule(10.0, 0.3, 900)
    epsilon: Schedule = Schedule(0.1, 0.0, 900)
    temperature: Schedule = Schedule(0.3, 0.05, 900)
    alpha: float = 0.01
    gamma: float = GAMMA
    max_episode_steps: int = 10_000
    reward_tolerance: float = 0.0

    def __post_init__(self) -> None:
        for name in ("episodes", "pretrain_max_episodes", "max_episode_steps"):
            check_count(name, getattr(self, name))
        check_count("pretrain_episodes", self.pretrain_episodes, minimum=0)
        for name, allowed in (("alpha", UNIT_OPEN_LOW), ("gamma", UNIT), ("reward_tolerance", NON_NEGATIVE)):
            check_number(name, getattr(self, name), allowed)
        if not self.pretrain_episodes <= self.pretrain_max_episodes:
            raise ValueError(
                f"pretrain_episodes={self.pretrain_episodes!r} must be in [0, pretrain_max_episodes="
                f"{self.pretrain_max_episodes}]"
            )

    def schedule(self, exploration: str, pretrain: bool) -> Schedule:
        """The exploration schedule of a stage (epsilon or softmax temperature)."""
        if exploration not in EXPLORATIONS:
            raise ValueError(f"exploration {exploration!r} is unknown; allowed: {sorted(EXPLORATIONS)}")
        if exploration == "epsilon_greedy":
            return self.pretrain_epsilon if pretrain else self.epsilon
        return self.pretrain_temperature if pretrain else self.temperature

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def stage_seed(seed: int, run_index: int, exploration: str, stage: str) -> np.random.SeedSequence:
    """The seed of one stage of one run: same arguments, same numbers; stages independent."""
    if stage not in STAGES:
        return np.random.SeedSequence([seed, run_index, EXPLORATIONS[exploration], zlib.crc32(stage.encode())])
    code = EXPLORATIONS[exploration] * len(STAGES) + STAGES.index(stage)
    return np.random.SeedSequence([seed, run_index, code])


def stage_rng(seed: int, run_index: int, exploration: str, stage: str) -> np.ndarray:
    """The random stream of one stage of one run."""
    return make_rng(stage_seed(seed, run_index, exploration, stage))


#: relative tolerance of "the greedy route's return is V*(start)" (value iteration converges to ~1e-9)
RETURN_RTOL = 1e-6


@nb.njit(cache=True, _nrt=False)  # no allocation; see sb3_incrl.core.qlearning on _nrt
def greedy_route_return(
    q: np.ndarray, next_state: np.ndarray, reward: np.ndarray, terminal: np.ndarray, start: int, gamma: float
) -> float:
    """Discounted return of the greedy route (first-index argmax) from ``start``, -inf if it never ends.

    A deterministic route longer than the number of states has visited a state twice, so it loops.
    """
    s = start
    value = 0.0
    discount = 1.0
    for _ in range(next_state.shape[0]):
        a = 0
        for b in range(1, q.shape[1]):
            if q[s, b] > q[s, a]:
                a = b
        value += discount * reward[s, a]
        if terminal[s, a]:
            return value
        discount *= gamma
        s = next_state[s, a]
    return -np.inf


@nb.njit(cache=True, _nrt=False)
def greedy_route_is_optimal(
    q: np.ndarray,
    next_state: np.ndarray,
    reward: np.ndarray,
    terminal: np.ndarray,
    start: int,
    gamma: float,
    optimal_return: float,
) -> bool:
    """Whether the greedy route's return is V*(start): judged by value, not length (a congestion
    zone keeps the shortest route as short, but makes it worse)."""
    value = greedy_route_return(q, next_state, reward, terminal, start, gamma)
    return abs(value - optimal_return) <= RETURN_RTOL * abs(optimal_return) + 1e-12


def greedy_route(q: np.ndarray, tables: Tables) -> list[int]:
    """States of the greedy route from the start (at most one step per state: a longer one loops)."""
    return greedy_path(tables.next_state, tables.terminal, q, tables.start, tables.next_state.shape[0])


def learn_tracked(
    q: np.ndarray,
    model: ModelArrays,
    table: TransitionTable,
    exploration: int,
    params: np.ndarray,
    alpha: float,
    gamma: float,
    max_episode_steps: int,
    rng: np.ndarray,
    optimal_return: float,
    stop_when_optimal: bool,
    episode=q_learning_episode,
    learner=None,
) -> tuple[np.ndarray, int, int]:
    """``episode`` after ``episode``, checking after each whether the greedy route is optimal.

    ``episode(q, model, table, exploration, params[e], alpha, gamma, max_episode_steps, rng, learner)``
    runs one episode of a method and returns its steps (``q_learning_episode``, ``planned_episode``,
    ``prql_episode``); ``learner`` is what that method carries between steps.
    Returns (steps of each episode run, first k such that the greedy route is optimal after k
    episodes, last k such that it is not; -1 when there is none), k = 0 being before learning.
    With ``stop_when_optimal`` it stops at the first optimal greedy path (pre-training).

    A Python loop over compiled episodes: numba's cache cannot key a function on a function argument
    across processes, and compiling the loop per process and method takes seconds, more than the
    loop's per-episode overhead costs (docs/design.md).
    """
    n = params.shape[0]
    steps = np.zeros(n, np.int64)
    next_state, reward, terminal, start = table
    tracker = OptimalTracker(greedy_route_is_optimal(q, next_state, reward, terminal, start, gamma, optimal_return))
    if tracker.first == 0 and stop_when_optimal:
        return steps[:0], tracker.first, tracker.last_bad
    for e in range(n):
        steps[e] = episode(
            q, model, table, exploration, float(params[e]), alpha, gamma, max_episode_steps, rng, learner
        )
        optimal = greedy_route_is_optimal(q, next_state, reward, terminal, start, gamma, optimal_return)
        if tracker.after_episode(e + 1, optimal) and stop_when_optimal:
            return steps[: e + 1], tracker.first, tracker.last_bad
    return steps, tracker.first, tracker.last_bad


class OptimalTracker:
    """When the greedy policy first became optimal and when it last was not, counted in episodes
    (0: before learning, -1: never): what a stage records as ``episodes_to_optimal`` and
    ``episodes_to_stable_optimal`` (:func:`stage_record`)."""

    def __init__(self, optimal_at_start: bool) -> None:
        self.first, self.last_bad = (0, -1) if optimal_at_start else (-1, 0)

    def after_episode(self, episodes: int, optimal: bool) -> bool:
        """The check after ``episodes`` episodes; True the first time the policy is optimal."""
        if not optimal:
            self.last_bad = episodes
            return False
        if self.first >= 0:
            return False
        self.first = episodes
        return True


def learn_stage(
    q: np.ndarray,
    model: ModelArrays,
    tables: Tables,
    protocol: Protocol,
    exploration: str,
    params: np.ndarray,
    rng: np.ndarray,
    stop_when_optimal: bool,
    episode=q_learning_episode,
    learner=None,
) -> dict[str, Any]:
    """One stage of learning (in place on ``q`` and ``model``) with a method's ``episode``, and what it records."""
    steps, first, last_bad = learn_tracked(
        q,
        model,
        tables.table,
        EXPLORATIONS[exploration],
        params,
        protocol.alpha,
        protocol.gamma,
        protocol.max_episode_steps,
        rng,
        tables.optimal_return,
        stop_when_optimal,
        episode,
        learner,
    )
    return stage_record(steps, first, last_bad)


def stage_record(steps: np.ndarray, first: int, last_bad: int) -> dict[str, Any]:
    """What a stage records, from its episodes' steps and ``learn_tracked``'s first / last_bad."""
    n = int(steps.size)
    return {
        "steps": steps,
        "episodes": n,
        "learning_steps": int(steps.sum()),
        "optimal_at_start": first == 0,
        "episodes_to_optimal": int(first),
        # stays optimal from then on; -1: not optimal after the last episode
        "episodes_to_stable_optimal": -1 if last_bad == n else int(last_bad + 1),
    }


def pretrain(
    tables: Tables, protocol: Protocol, exploration: str, rng: np.ndarray
) -> tuple[np.ndarray, ModelArrays, dict[str, Any]]:
    """Q-learning from Q = 0 in the original layout: ``pretrain_episodes``, then on until the greedy path is optimal."""
    n_states, n_actions = tables.next_state.shape
    q = np.zeros((n_states, n_actions))
    model = empty_model(n_states, n_actions)
    params = protocol.schedule(exploration, pretrain=True).values(protocol.pretrain_max_episodes)
    fixed = protocol.pretrain_episodes
    first = learn_stage(q, model, tables, protocol, exploration, params[:fixed], rng, stop_when_optimal=False)
    steps = first["steps"]
    if first["episodes_to_stable_optimal"] < 0:
        rest = learn_stage(q, model, tables, protocol, exploration, params[fixed:], rng, stop_when_optimal=True)
        steps = np.concatenate([steps, rest["steps"]])
    record = {
        "steps": steps,
        "episodes": int(steps.size),
        "learning_steps": int(steps.sum()),
        "optimal": bool(
            greedy_route_is_optimal(
                q,
                tables.next_state,
                tables.reward,
                tables.terminal,
                tables.start,
                protocol.gamma,
                tables.optimal_return,
            )
        ),
        "route": greedy_route(q, tables),
    }
    return q, model, record


def copy_model(model: ModelArrays) -> ModelArrays:
    """An independent copy (each method learns on its own copy of the pre-trained model)."""
    return ModelArrays(*(a.copy() for a in model))


def run_record(
    problem: Problem,
    exploration: str,
    seed: int,
    run_index: int,
    original: Tables,
    drifted: Tables,
    pretrained: dict[str, Any],
    methods: dict[str, dict[str, Any]],
) -> dict[str, Any]:
    """The record of one run, the same for the batch engine and the SB3 path."""
    return {
        "problem": problem.name,
        "exploration": exploration,
        "seed": int(seed),
        "run": int(run_index),
        "optimal_steps": {"original": original.optimal_steps, "drifted": drifted.optimal_steps},
        "optimal_return": {"original": original.optimal_return, "drifted": drifted.optimal_return},
        "pretrain": pretrained,
        "methods": methods,
    }
