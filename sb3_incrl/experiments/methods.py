"""The methods compared after a drift: one small entry each in ``METHODS``.

Every method starts from the same pre-trained Q-table and model (left untouched) and learns
for ``Protocol.episodes`` episodes in the drifted layout. An entry says

- how it **starts** after the drift (``start``: a fresh table, the old one, or the scheme's
  adapted one; what starting cost: detector steps, planning backups),
- how it **learns** (``learn``: plain Q-learning, or a planner's loop), and
- what it **records**: every record has ``learning_steps``, ``detector_steps``,
  ``total_steps`` (their sum: the whole interaction with the new world),
  ``planning_backups`` (model backups: the method's compute), ``seconds`` (wall time of
  start + learn), ``episodes_to_optimal`` and the per-episode ``steps``.

A new method is a new entry (e.g. ``register_method(Method("dyna-q", ...))`` in its module or
below), not a branch here. ``PAPER_METHODS`` are the three of the paper that
``sb3-incrl reproduce`` runs; ``sb3-incrl benchmark`` runs any of ``METHODS``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from sb3_incrl.core.model import ModelArrays, empty_model
from sb3_incrl.experiments.engine import (
    Protocol,
    adapt,
    copy_model,
    greedy_route,
    learn_stage,
    pretrain,
    run_record,
    stage_rng,
)
from sb3_incrl.experiments.problems import Problem, Tables


class AfterDrift(NamedTuple):
    """What every method is given once the world has drifted (read-only: copy before changing)."""

    q_old: np.ndarray
    model_old: ModelArrays
    tables: Tables  # the drifted world the method learns in
    protocol: Protocol
    exploration: str
    seed: int
    run_index: int

    def rng(self, stage: str) -> np.ndarray:
        """The random stream of one stage of this method (e.g. its learning, its detector)."""
        return stage_rng(self.seed, self.run_index, self.exploration, stage)


class Start(NamedTuple):
    """Where a method's learning starts: Q-table, model, and what getting there recorded."""

    q: np.ndarray
    model: ModelArrays
    record: dict[str, Any]


#: ``start(ctx)`` -> Start; ``learn(name, start, ctx)`` -> the learning stage's record
StartFn = Callable[[AfterDrift], Start]
LearnFn = Callable[[str, Start, AfterDrift], dict[str, Any]]


def q_learning(name: str, start: Start, ctx: AfterDrift) -> dict[str, Any]:
    """Plain Q-learning for the protocol's episodes, from ``start`` (in place), on the method's own stream."""
    params = ctx.protocol.schedule(ctx.exploration, pretrain=False).values(ctx.protocol.episodes)
    return learn_stage(
        start.q, start.model, ctx.tables, ctx.protocol, ctx.exploration, params, ctx.rng(name), stop_when_optimal=False
    )


@dataclass(frozen=True)
class Method:
    """One method after a drift: its name (key of ``METHODS``, name of its random stream), label, start, learn."""

    name: str
    label: str
    start: StartFn
    learn: LearnFn = q_learning
    description: str = ""


METHODS: dict[str, Method] = {}


def register_method(method: Method) -> None:
    """Make a method available to ``after_drift`` and ``sb3-incrl benchmark``."""
    METHODS[method.name] = method


def start_from_scratch(ctx: AfterDrift) -> Start:
    """RL without pi*_old: Q = 0 and an empty model."""
    return Start(np.zeros_like(ctx.q_old), empty_model(*ctx.q_old.shape), {})


def start_from_old(ctx: AfterDrift) -> Start:
    """RL with pi*_old: go on from the old Q and model as if nothing had changed."""
    return Start(ctx.q_old.copy(), copy_model(ctx.model_old), {})


def start_adapted(ctx: AfterDrift) -> Start:
    """The paper's scheme at the drift (a known change time): detector-agent, neighbourhood, sweep, fusion."""
    q, model, record = adapt(ctx.q_old, ctx.model_old, ctx.tables, ctx.protocol, ctx.rng("detector"))
    return Start(q, model, {**record, "planning_backups": record["sweep_backups"]})


register_method(
    Method("without", "RL without pi*_old", start_from_scratch, description="Q-learning from Q = 0 in the new world")
)
register_method(
    Method(
        "with", "RL with pi*_old", start_from_old, description="Q-learning from the old Q, as if nothing had changed"
    )
)
register_method(
    Method(
        "incremental",
        "incremental learning",
        start_adapted,
        description="the paper's scheme (uniform detector at the drift), then Q-learning",
    )
)

# The baselines register themselves (Dyna-Q, Dyna-Q+, prioritized sweeping, PRQL, replan), here: they
# build on the entries above, and the labels below include them.
# The methods that learn with an agent's timing (the scheme started by a surprise) register themselves.
from sb3_incrl.experiments import baselines, surprise  # noqa: E402, F401

#: the paper's three methods, what ``sb3-incrl reproduce`` runs
PAPER_METHODS = ("without", "with", "incremental")
#: what each method's line is called in tables and figures
METHOD_LABELS = {name: method.label for name, method in METHODS.items()}


#: the costs a method's start and its learning may both have: the record holds their sum
COSTS = ("detector_steps", "planning_backups")


def check_methods(names: Sequence[str]) -> None:
    """ValueError naming the first unknown method and the allowed ones."""
    for name in names:
        if name not in METHODS:
            raise ValueError(f"method {name!r} is unknown; allowed: {list(METHODS)}")


def after_drift(
    method: str,
    q_old: np.ndarray,
    model_old: ModelArrays,
    drifted: Tables,
    protocol: Protocol,
    exploration: str,
    seed: int,
    run_index: int,
) -> dict[str, Any]:
    """One method's learning in the new layout, from the pre-trained ``q_old`` / ``model_old`` (left untouched)."""
    check_methods([method])
    entry = METHODS[method]
    ctx = AfterDrift(q_old, model_old, drifted, protocol, exploration, seed, run_index)
    began = time.perf_counter()
    start = entry.start(ctx)
    record = entry.learn(method, start, ctx)
    seconds = time.perf_counter() - began
    record["route"] = greedy_route(start.q, drifted)
    record.update({k: v for k, v in start.record.items() if k not in COSTS})
    for key in COSTS:  # what starting cost plus what learning cost
        record[key] = int(start.record.get(key, 0)) + int(record.get(key, 0))
    record["total_steps"] = record["learning_steps"] + record["detector_steps"]
    record["seconds"] = seconds
    return record


def run_one(
    problem: Problem,
    protocol: Protocol,
    exploration: str,
    seed: int,
    run_index: int,
    methods: Sequence[str] = PAPER_METHODS,
) -> dict[str, Any]:
    """One run of the protocol (pre-training, drift, each method); JSON-able except the step arrays."""
    check_methods(methods)
    original, drifted = problem.tables(False, protocol.gamma), problem.tables(True, protocol.gamma)
    q_old, model_old, pre = pretrain(
        original, protocol, exploration, stage_rng(seed, run_index, exploration, "pretrain")
    )
    records = {
        method: after_drift(method, q_old, model_old, drifted, protocol, exploration, seed, run_index)
        for method in methods
    }
    return run_record(problem, exploration, seed, run_index, original, drifted, pre, records)
