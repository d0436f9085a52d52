"""The protocol of :mod:`~sb3_incrl.experiments.engine` through Stable-Baselines3 (``--engine sb3``).

Each stage is a ``TabularQ`` model (or a planner class, or ``PRQL``) learning with
``model.learn`` in a gymnasium environment; the scheme's methods add the ``IncrementalAdapt``
callback, which adapts when a step first departs from the model (so, unlike the batch engine's
``incremental`` and ``replan``, the steps until the drift is noticed are in the first episode). Slow (a VecEnv step per environment step), it exists to
check the batch engine: the records have the same keys, and ``tests/test_engine.py`` compares
the learning curves.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_incrl.algorithm import TabularQ
from sb3_incrl.callbacks import IncrementalAdapt
from sb3_incrl.core.model import ModelArrays
from sb3_incrl.experiments.baselines import DEFAULTS as BASELINES
from sb3_incrl.experiments.baselines import reward_scale
from sb3_incrl.experiments.engine import (
    OptimalTracker,
    Protocol,
    copy_model,
    greedy_route,
    greedy_route_is_optimal,
    run_record,
    stage_record,
    stage_seed,
)
from sb3_incrl.experiments.methods import PAPER_METHODS
from sb3_incrl.experiments.problems import Problem, Tables
from sb3_incrl.experiments.registry import METHODS
from sb3_incrl.planners import PRQL, DynaQ, DynaQPlus, PrioritizedSweepingQ


class EpisodeTracker(BaseCallback):
    """Per-episode exploration schedule, steps per episode, greedy-path checks (``engine.OptimalTracker``),
    and when to stop.

    TabularQ calls callbacks before the update of the step, so an episode's greedy check is
    done at the next step (or at the end of training), once its last update is in the table.
    Stops at the first check with at least ``min_episodes`` episodes and an optimal greedy
    path when ``stop_when_optimal``, and after ``max_episodes`` in any case.
    """

    model: TabularQ

    def __init__(
        self,
        tables: Tables,
        gamma: float,
        params: np.ndarray,
        min_episodes: int,
        max_episodes: int,
        stop_when_optimal: bool,
    ) -> None:
        super().__init__()
        self.tables = tables
        self.gamma = gamma
        self.params = params
        self.min_episodes = min_episodes
        self.max_episodes = max_episodes
        self.stop_when_optimal = stop_when_optimal
        self.steps: list[int] = []
        self.tracker = OptimalTracker(False)
        self._current = 0
        self._pending = False

    def optimal(self) -> bool:
        t = self.tables
        return bool(
            greedy_route_is_optimal(
                self.model.q_table, t.next_state, t.reward, t.terminal, t.start, self.gamma, t.optimal_return
            )
        )

    def _exploration(self, _progress_remaining: float) -> float:
        return float(self.params[min(len(self.steps), len(self.params) - 1)])

    def _on_training_start(self) -> None:
        self.model.exploration_schedule = self._exploration
        self.tracker = OptimalTracker(self.optimal())

    def _check(self) -> bool:
        """Greedy check after the episode just finished; False when learning should stop."""
        self._pending = False
        n = len(self.steps)
        optimal = self.optimal()
        self.tracker.after_episode(n, optimal)
        if self.stop_when_optimal and optimal and n >= self.min_episodes:
            return False
        return n < self.max_episodes

    def _on_step(self) -> bool:
        if self._pending and not self._check():
            return False
        self._current += 1
        if self.locals["dones"][0]:
            self.steps.append(self._current)
            self._current = 0
            self._pending = True
        return True

    def _on_training_end(self) -> None:
        if self._pending:
            self._check()

    def record(self) -> dict[str, Any]:
        record = stage_record(np.array(self.steps, np.int64), self.tracker.first, self.tracker.last_bad)
        record["route"] = greedy_route(self.model.q_table, self.tables)
        return record


def _model(
    problem: Problem,
    protocol: Protocol,
    exploration: str,
    drifted: bool,
    seed: np.random.SeedSequence,
    cls: type[TabularQ] = TabularQ,
    **kwargs: Any,
) -> TabularQ:
    env = problem.make_env(drifted, max_episode_steps=protocol.max_episode_steps)
    return cls(
        "TabularPolicy",
        env,
        learning_rate=protocol.alpha,
        gamma=protocol.gamma,
        exploration=exploration,
        seed=int(seed.generate_state(1)[0]),
        **kwargs,
    )


def _learn(
    model: TabularQ, problem: Problem, protocol: Protocol, exploration: str, drifted: bool, extra: list[BaseCallback]
) -> EpisodeTracker:
    """One stage through ``model.learn``, tracked: the pre-training (``drifted`` False: until the greedy path is
    optimal, after at least the protocol's pre-training episodes) or the episodes after the drift."""
    if drifted:
        episodes, most = protocol.episodes, protocol.episodes
    else:
        episodes, most = protocol.pretrain_episodes, protocol.pretrain_max_episodes
    params = protocol.schedule(exploration, pretrain=not drifted).values(most)
    tracker = EpisodeTracker(
        problem.tables(drifted, protocol.gamma), protocol.gamma, params, episodes, most, stop_when_optimal=not drifted
    )
    model.learn(most * protocol.max_episode_steps + 1, callback=[tracker, *extra])
    return tracker


def pretrain_sb3(
    problem: Problem, protocol: Protocol, exploration: str, seed: int, run_index: int
) -> tuple[np.ndarray, ModelArrays, dict[str, Any]]:
    """The engine's ``pretrain`` through ``model.learn``: (old Q, old model, record)."""
    model = _model(problem, protocol, exploration, False, stage_seed(seed, run_index, exploration, "pretrain"))
    tracker = _learn(model, problem, protocol, exploration, False, [])
    record = tracker.record()
    pre = {
        "steps": record["steps"],
        "episodes": record["episodes"],
        "learning_steps": record["learning_steps"],
        "optimal": tracker.optimal(),
        "route": record["route"],
    }
    return model.q_table.copy(), copy_model(model.env_model.arrays), pre


#: the engine's planning baselines as the SB3 classes a user passes to ``model.learn``
PLANNERS: dict[str, type[TabularQ]] = {
    "dyna-q": DynaQ,
    "dyna-q+": DynaQPlus,
    "dyna-q+-scaled": DynaQPlus,
    "prioritized-sweeping": PrioritizedSweepingQ,
}


def scheme_methods() -> tuple[str, ...]:
    """The registry's scheme methods (each runs its strategy object through ``IncrementalAdapt``; the callback
    adapts at the first surprise, so ``incremental`` / ``replan``, which the engine starts at the drift, see the
    same drift a few steps later)."""
    return tuple(name for name, method in METHODS.items() if method.strategy is not None)


#: every method ``after_drift_sb3`` runs
SB3_METHODS = (*PAPER_METHODS, *(m for m in scheme_methods() if m not in PAPER_METHODS), *PLANNERS, "prql")


def _planner_options(method: str, protocol: Protocol, model_old: ModelArrays) -> dict[str, Any]:
    """The baselines' parameters (``experiments.baselines.DEFAULTS``; ``dyna-q+-scaled``: kappa in the old
    model's reward units, as the engine sets it) as the SB3 class takes them."""
    cls = PLANNERS[method]
    options = {"planning_steps": BASELINES.planning_steps, "reward_tolerance": protocol.reward_tolerance}
    if cls is DynaQPlus:
        options["kappa"] = BASELINES.kappa * (reward_scale(model_old) if method == "dyna-q+-scaled" else 1.0)
    if cls is PrioritizedSweepingQ:
        options["theta"] = BASELINES.theta
    return options


def _scheme_record(history: list[dict[str, Any]], between_changes: int = 0) -> dict[str, Any]:
    """What the engine records of the scheme, from ``model.adaptation_history`` and the backups a continual
    update wrote between changes."""
    first = history[0] if history else {}
    backups = int(sum(h["sweep_backups"] for h in history)) + int(between_changes)
    return {
        "detector_episodes": int(sum(h["detector_episodes"] for h in history)),
        "detector_coverage": float(first.get("detector_coverage", 0.0)),
        "coverage_reached": bool(first.get("coverage_reached", False)),
        "drift_pairs": int(first.get("drift_pairs", 0)),
        "neighbourhood_pairs": int(first.get("neighbourhood_pairs", 0)),
        "sweeps": int(sum(h["sweeps"] for h in history)),
        "sweep_backups": backups,
        "planning_backups": backups,
        "sweep_converged": all(h["sweep_converged"] for h in history),
        "adaptations": len(history),
    }


def after_drift_sb3(
    method: str,
    q_old: np.ndarray,
    model_old: ModelArrays,
    problem: Problem,
    protocol: Protocol,
    exploration: str,
    seed: int,
    run_index: int,
) -> dict[str, Any]:
    """The engine's ``after_drift`` through ``model.learn``: ``TabularQ`` (with ``IncrementalAdapt`` for the
    scheme's methods), a planner class, or ``PRQL``; the same record keys as the engine's."""
    if method not in SB3_METHODS:
        raise ValueError(f"method {method!r} has no SB3 path; allowed: {list(SB3_METHODS)}")
    stage = stage_seed(seed, run_index, exploration, method)
    cls: type[TabularQ] = TabularQ
    options: dict[str, Any] = {}
    if method in PLANNERS:
        cls, options = PLANNERS[method], _planner_options(method, protocol, model_old)
    elif method == "prql":
        cls = PRQL
        options = {
            "old_q_table": q_old,
            "psi": BASELINES.psi,
            "nu": BASELINES.nu,
            "upsilon": BASELINES.upsilon,
            "delta_tau": BASELINES.delta_tau,
        }
    model = _model(problem, protocol, exploration, True, stage, cls, **options)
    if method not in ("without", "prql"):  # PRQL learns a new Q, reusing the old one as a policy
        model.q_table[:] = q_old
        model.env_model.arrays = copy_model(model_old)
    strategy = METHODS[method].strategy
    adapt = None if strategy is None else IncrementalAdapt.of(strategy)
    extra: list[BaseCallback] = [] if adapt is None else [adapt]
    tracker = _learn(model, problem, protocol, exploration, True, extra)
    record = tracker.record()
    record["detector_steps"] = int(model.detector_timesteps)
    if adapt is not None:  # a continual update's backups between changes count as the engine counts them
        record.update(_scheme_record(model.adaptation_history, adapt.planning_backups))
    if isinstance(model, DynaQ | DynaQPlus | PrioritizedSweepingQ):  # the methods of PLANNERS
        record.update(planning_backups=model.planning_backups, priority_evaluations=model.priority_evaluations)
    record["total_steps"] = record["learning_steps"] + record["detector_steps"]
    return record


def run_one_sb3(problem: Problem, protocol: Protocol, exploration: str, seed: int, run_index: int) -> dict[str, Any]:
    """One run of the protocol through SB3; the same record as ``methods.run_one``."""
    q_old, model_old, pre = pretrain_sb3(problem, protocol, exploration, seed, run_index)
    methods = {
        method: after_drift_sb3(method, q_old, model_old, problem, protocol, exploration, seed, run_index)
        for method in PAPER_METHODS
    }
    return run_record(
        problem,
        exploration,
        seed,
        run_index,
        problem.tables(False, protocol.gamma),
        problem.tables(True, protocol.gamma),
        pre,
        methods,
    )
