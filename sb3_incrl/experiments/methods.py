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

A new method is a new entry of :mod:`~sb3_incrl.experiments.registry` (``register_method(Method(...))``
in its module; a scheme is ``surprise.scheme_method(name, label, strategy, at, ...)``), not a branch
here. ``PAPER_METHODS`` are the three of the paper that ``sb3-incrl reproduce`` runs;
``sb3-incrl benchmark`` runs any of ``METHODS``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_incrl.core.model import ModelArrays

# the modules that register methods: every scheme (``surprise``) and the baselines
from sb3_incrl.experiments import baselines, surprise  # noqa: F401
from sb3_incrl.experiments.engine import Protocol, greedy_route, pretrain, run_record, stage_rng
from sb3_incrl.experiments.problems import Problem, Tables
from sb3_incrl.experiments.registry import METHODS, AfterDrift, check_methods

#: the paper's three methods, what ``sb3-incrl reproduce`` runs
PAPER_METHODS = ("without", "with", "incremental")


#: the costs a method's start and its learning may both have: the record holds their sum
COSTS = ("detector_steps", "planning_backups")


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
