"""The baselines after the drift, as entries of ``experiments.registry.METHODS``.

Dyna-Q, Dyna-Q+, prioritized sweeping and PRQ-learning start from the same pre-trained Q
and model as the paper's three methods and learn over the protocol's post-drift schedule, each
with its episode function from ``core`` (``planned_episode``, ``prql_episode``): the compiled functions ``sb3_incrl.planners`` runs through
``model.learn``. Every record has the method's compute beside its interaction:
``planning_backups`` (Q-values rewritten from the model) and, for the planners,
``priority_evaluations`` (backups computed only to rank the queue).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_incrl.core.model import ModelArrays, empty_model
from sb3_incrl.core.planning import BACKUPS, EVALUATIONS, Planner, new_planner, planned_episode
from sb3_incrl.core.prql import new_reuse, prql_episode
from sb3_incrl.experiments.registry import AfterDrift, Method, Start, q_learning, register_method, start_from_old


@dataclass(frozen=True)
class Baselines:
    """The baselines' parameters; defaults: the issue's reference (50 full backups per real step).

    ``kappa`` is Dyna-Q+'s bonus weight (the book's 1e-3; ``dyna-q+-scaled`` multiplies it by the problem's
    reward scale, :func:`reward_scale`: 0.1 on the +-100 problems, docs/benchmark.md measures both);
    ``theta`` prioritized sweeping's queue threshold;
    ``psi`` / ``nu`` / ``upsilon`` / ``delta_tau`` PRQ-learning's (see ``sb3_incrl.core.prql``).
    """

    planning_steps: int = 50
    kappa: float = 1e-3
    theta: float = 1e-3
    psi: float = 1.0
    nu: float = 0.99
    upsilon: float = 0.95
    delta_tau: float = 0.05


DEFAULTS = Baselines()


def reward_scale(model: ModelArrays) -> float:
    """The largest |mean reward| of a recorded pair (1 when none is recorded or all pay 0): the problem's reward unit."""
    taken = model.count > 0
    if not taken.any():
        return 1.0
    scale = float(np.abs(model.reward_sum[taken] / model.count[taken]).max())
    return scale if scale > 0.0 else 1.0


def planner_record(planner: Planner) -> dict[str, Any]:
    """The compute a planner did."""
    return {
        "planning_backups": int(planner.counters[BACKUPS]),
        "priority_evaluations": int(planner.counters[EVALUATIONS]),
    }


def planning_learner(plan: str, options: Baselines = DEFAULTS, scaled_kappa: bool = False):
    """The ``learn`` of a planning method (``core.planning.PLAN_METHODS``): Q-learning with its step after
    each real one, planning on the started model (every pair of the pre-trained model known, the queue empty);
    ``scaled_kappa``: Dyna-Q+'s kappa times the pre-trained model's reward scale."""

    def learn(name: str, start: Start, ctx: AfterDrift) -> dict[str, Any]:
        kappa = options.kappa * (reward_scale(ctx.model_old) if scaled_kappa else 1.0)
        planner = new_planner(
            start.model,
            plan,
            options.planning_steps,
            kappa=kappa,
            theta=options.theta,
            tolerance=ctx.protocol.reward_tolerance,
        )
        return {**q_learning(name, start, ctx, planned_episode, planner), **planner_record(planner)}

    return learn


def start_new_task(ctx: AfterDrift) -> Start:
    """PRQ-learning's start: a new Q from 0 and an empty model (a new task, as Fernandez et al. and
    Wang et al. run it); the old Q is reused as a policy, not as values."""
    return Start(np.zeros_like(ctx.q_old), empty_model(*ctx.q_old.shape), {})


def prql_learner(options: Baselines = DEFAULTS):
    """The ``learn`` of PRQ-learning, reusing the old greedy policy (``ctx.q_old``)."""

    def learn(name: str, start: Start, ctx: AfterDrift) -> dict[str, Any]:
        reuse = new_reuse(ctx.q_old, 1, options.psi, options.nu, options.upsilon, 0.0, options.delta_tau)
        return {**q_learning(name, start, ctx, prql_episode, reuse), "reuse_episodes": int(reuse.uses[0])}

    return learn


register_method(
    Method(
        "dyna-q",
        "Dyna-Q",
        start_from_old,
        planning_learner("dyna_q"),
        "Dyna-Q from the old Q and model: 50 full backups of uniformly drawn tried pairs per step",
    )
)
register_method(
    Method(
        "dyna-q+",
        "Dyna-Q+",
        start_from_old,
        planning_learner("dyna_q_plus"),
        "Dyna-Q with the bonus kappa sqrt(tau) on pairs untried for tau steps (kappa = 1e-3)",
    )
)
register_method(
    Method(
        "dyna-q+-scaled",
        "Dyna-Q+ (kappa x reward scale)",
        start_from_old,
        planning_learner("dyna_q_plus", scaled_kappa=True),
        "Dyna-Q+ with the book's kappa in the problem's reward units: 1e-3 x the largest |reward| "
        "(0.1 on the +-100 problems)",
    )
)
register_method(
    Method(
        "prioritized-sweeping",
        "prioritized sweeping",
        start_from_old,
        planning_learner("prioritized_sweeping"),
        "prioritized sweeping from the old Q and model: at most 50 queue pops per step, theta 1e-3",
    )
)
register_method(
    Method(
        "prql",
        "PRQ-learning",
        start_new_task,
        prql_learner(),
        "policy reuse of the old greedy policy while learning a new Q from 0",
    )
)
