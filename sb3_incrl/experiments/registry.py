"""The registry of methods compared after a drift: ``METHODS``, one entry each, with no import of any method module.

Modules that define methods (:mod:`~sb3_incrl.experiments.methods`, ``baselines``, ``surprise``)
import this one and register here, so registration runs one way (no import cycle). An entry
says how a method **starts** after the drift and how it **learns**; a scheme's entry also holds
its :class:`~sb3_incrl.adapt.strategy.Strategy`, the very object ``IncrementalAdapt`` runs
through ``model.learn`` (``experiments.sb3_path``), and when it runs (``at``: ``"drift"``, at the
known change time, or ``"surprise"``, at each step that departs from the model).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from sb3_incrl.adapt.strategy import Strategy
from sb3_incrl.core.model import ModelArrays, empty_model
from sb3_incrl.core.qlearning import q_learning_episode
from sb3_incrl.experiments.engine import Protocol, copy_model, learn_stage, stage_rng
from sb3_incrl.experiments.problems import Tables
from sb3_incrl.validation import check_members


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


def q_learning(
    name: str, start: Start, ctx: AfterDrift, episode: Callable[..., int] = q_learning_episode, learner: Any = None
) -> dict[str, Any]:
    """Q-learning for the protocol's episodes, from ``start`` (in place), on the method's own stream; a planning
    or reuse method passes its ``episode`` and what it carries (``learner``: a planner, PRQL's reuse)."""
    params = ctx.protocol.schedule(ctx.exploration, pretrain=False).values(ctx.protocol.episodes)
    return learn_stage(
        start.q, start.model, ctx.tables, ctx.protocol, ctx.exploration, params, ctx.rng(name), False, episode, learner
    )


def start_from_scratch(ctx: AfterDrift) -> Start:
    """RL without pi*_old: Q = 0 and an empty model."""
    return Start(np.zeros_like(ctx.q_old), empty_model(*ctx.q_old.shape), {})


def start_from_old(ctx: AfterDrift) -> Start:
    """RL with pi*_old: go on from the old Q and model as if nothing had changed."""
    return Start(ctx.q_old.copy(), copy_model(ctx.model_old), {})


@dataclass(frozen=True)
class Method:
    """One method after a drift: its name (key of ``METHODS``, name of its random stream), label, start, learn;
    a scheme's ``strategy`` and when it adapts (``at``: "drift" or "surprise"), None for the others."""

    name: str
    label: str
    start: StartFn
    learn: LearnFn = q_learning
    description: str = ""
    strategy: Strategy | None = None
    at: str | None = None


METHODS: dict[str, Method] = {}


def register_method(method: Method) -> None:
    """Make a method available to ``after_drift`` and ``sb3-incrl benchmark``."""
    METHODS[method.name] = method


register_method(
    Method("without", "RL without pi*_old", start_from_scratch, description="Q-learning from Q = 0 in the new world")
)
register_method(
    Method(
        "with", "RL with pi*_old", start_from_old, description="Q-learning from the old Q, as if nothing had changed"
    )
)

#: labels of methods registered elsewhere (the stochastic problems' methods)
_LABELS: dict[str, str] = {}


def register_label(name: str, label: str) -> None:
    """The label of a method that is not an entry of ``METHODS`` (a stochastic problem's method)."""
    _LABELS.setdefault(name, label)


def method_label(name: str) -> str:
    """What a method's line is called in tables and figures, read from the registry now."""
    if name in METHODS:
        return METHODS[name].label
    if name in _LABELS:
        return _LABELS[name]
    raise ValueError(f"method {name!r} is unknown; allowed: {[*METHODS, *_LABELS]}")


def check_methods(names: Sequence[str]) -> None:
    """ValueError naming the first unknown method and the allowed ones."""
    check_members("method", names, METHODS)
