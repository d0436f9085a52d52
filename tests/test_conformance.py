"""Conformance: every algorithm behaves as an SB3 algorithm must, under the same small checks.

Each check runs for ``TabularQ``, ``DynaQ``, ``DynaQPlus``, ``PrioritizedSweepingQ`` and ``PRQL`` on
the 12 x 12 simple maze (deterministic), with budgets of a few thousand steps.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback

from sb3_incrl import TabularQ
from sb3_incrl.planners import PRQL, DynaQ, DynaQPlus, PrioritizedSweepingQ

ENV_ID = "sb3_incrl/SimpleMaze-v0"
BUDGET = 3_000


def old_q_table(env: gym.Env) -> np.ndarray:
    """A fixed 'old task' Q-table for PRQL: a seeded random table of the env's shape."""
    shape = (env.observation_space.n, env.action_space.n)
    return np.random.default_rng(7).normal(size=shape)


#: name -> constructor(env, **TabularQ kwargs); the planners plan 5 steps per real one (small budgets)
ALGORITHMS: dict[str, Callable[..., TabularQ]] = {
    "TabularQ": lambda env, **kw: TabularQ("TabularPolicy", env, **kw),
    "DynaQ": lambda env, **kw: DynaQ("TabularPolicy", env, planning_steps=5, **kw),
    "DynaQPlus": lambda env, **kw: DynaQPlus("TabularPolicy", env, planning_steps=5, kappa=0.01, **kw),
    "PrioritizedSweepingQ": lambda env, **kw: PrioritizedSweepingQ("TabularPolicy", env, planning_steps=5, **kw),
    "PRQL": lambda env, **kw: PRQL("TabularPolicy", env, old_q_table=old_q_table(env), **kw),
}


def make_model(name: str, env: Any = None, **kwargs: Any) -> TabularQ:
    env = gym.make(ENV_ID) if env is None else env
    kwargs = {"learning_rate": 0.1, "exploration_fraction": 0.5, "seed": 3, **kwargs}
    return ALGORITHMS[name](env, **kwargs)


def method_state(model: TabularQ) -> dict[str, Any]:
    """Everything a model carries between steps: Q, the recorded model, exploration, the random
    stream, the counters, and each method's own arrays (planner queue, reuse gains)."""
    state: dict[str, Any] = {
        "q": model.q_table.copy(),
        "exploration_rate": model.exploration_rate,
        "rng": np.array(model._rng).copy(),
        "num_timesteps": model.num_timesteps,
        "episodes": model._episode_num,
        "progress": model._current_progress_remaining,
    }
    state.update({f"model_{name}": np.copy(a) for name, a in model.env_model.arrays._asdict().items()})
    for name, value in vars(model).items():
        if name.startswith(("planner_", "reuse_")) and isinstance(value, np.ndarray):
            state[name] = value.copy()
    return state


def assert_same_state(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


class StopEvery(BaseCallback):
    """Stops ``learn`` at every ``every``-th timestep (a callback returning False, as SB3's stop callbacks do)."""

    def __init__(self, every: int) -> None:
        super().__init__()
        self.every = every

    def _on_step(self) -> bool:
        return self.num_timesteps % self.every != 0


def learn_with_stops(model: TabularQ, total: int, every: int, **learn_kwargs: Any) -> int:
    """``learn`` to ``total`` steps, stopped every ``every`` steps and resumed with
    ``reset_num_timesteps=False``; returns how many times it resumed."""
    stopper = StopEvery(every)
    model.learn(total, callback=stopper, **learn_kwargs)
    resumes = 0
    while model.num_timesteps < total:
        model.learn(total - model.num_timesteps, callback=stopper, reset_num_timesteps=False, **learn_kwargs)
        resumes += 1
    return resumes


def pairs_with_two_successors(model: TabularQ) -> int:
    return int((model.env_model.arrays.successor[..., 1] >= 0).sum())


@pytest.mark.parametrize("name", ALGORITHMS)
def test_stop_and_resume_leaves_the_model_as_an_uninterrupted_run(name: str) -> None:
    straight = make_model(name).learn(BUDGET)
    stopped = make_model(name)
    assert learn_with_stops(stopped, BUDGET, every=577) == 5
    # The maze is deterministic: a resumed run that went on from a stale observation would record
    # a pair with a second successor (a step that never happened).
    assert pairs_with_two_successors(straight) == 0
    assert pairs_with_two_successors(stopped) == 0
    assert_same_state(method_state(stopped), method_state(straight))
