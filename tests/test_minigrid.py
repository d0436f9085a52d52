"""MiniGrid worlds as tabular envs: the table is MiniGrid's own stepping, DistShift1 -> DistShift2
adapts faster than the old policy and than learning from scratch, and the constant goal reward
makes a stationary run free of false drifts (MiniGrid's step-count reward is not)."""

from __future__ import annotations

import importlib.util
import pathlib

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("minigrid", reason="the 'minigrid' extra is not installed")
from sb3_incrl import IncrementalAdapt, TabularQ  # noqa: E402
from sb3_incrl.adapt import Uniform  # noqa: E402
from sb3_incrl.envs.minigrid import MiniGridTabular  # noqa: E402

EXAMPLE = pathlib.Path(__file__).resolve().parent.parent / "examples" / "minigrid_distshift.py"
_spec = importlib.util.spec_from_file_location("minigrid_distshift", EXAMPLE)
example = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(example)


def test_steps_follow_minigrid_exactly() -> None:
    world = gym.make("MiniGrid-DistShift1-v0").unwrapped
    env = MiniGridTabular("MiniGrid-DistShift1-v0")
    rng = np.random.default_rng(0)
    for _ in range(30):
        world.reset(seed=0)
        state, _ = env.reset()
        for _ in range(world.max_steps):
            action = int(rng.integers(3))
            _, reward, terminated, truncated, _ = world.step(action)
            state, table_reward, table_terminated, table_truncated, _ = env.step(action)
            assert state == env.state_of(world.agent_pos, world.agent_dir)
            assert (terminated, truncated) == (table_terminated, table_truncated)
            assert table_reward == (1.0 if reward > 0 else -1.0 if terminated else 0.0)  # constant goal, lava -1
            if terminated or truncated:
                break
    assert env.goal_steps() == 13
    env.switch_world("MiniGrid-DistShift2-v0")  # the second lava strip moves from row 2 to row 5
    assert env.goal_steps() == 11


@pytest.mark.slow
def test_distshift_adapts_faster_than_old_policy_and_scratch() -> None:
    budget = 15_000
    for seed in range(3):
        steps, detector = example.after_drift(seed, budget, adapt=True)
        old, _ = example.after_drift(seed, budget, adapt=False)
        scratch = example.from_scratch(seed, budget)
        assert steps is not None and 0 < detector <= 50_000
        assert steps < min(budget if old is None else old, budget if scratch is None else scratch), (seed, steps, old, scratch)


@pytest.mark.parametrize(("goal_reward", "false_drifts"), [(1.0, False), (None, True)])
def test_constant_goal_reward_gives_no_false_drift(goal_reward, false_drifts) -> None:
    env = MiniGridTabular("MiniGrid-DistShift1-v0", goal_reward=goal_reward)
    model = TabularQ("TabularPolicy", env, seed=0, **example.HYPERPARAMS)
    adapt = IncrementalAdapt(test="exact", detector=Uniform(rho=0.8, max_steps=1000), update="neighbourhood")
    model.learn(10_000, callback=adapt)
    assert (len(adapt.history) > 0) == false_drifts  # stationary world: every adaptation is a false drift


def test_bad_arguments_are_named() -> None:
    with pytest.raises(ValueError, match=r"actions=\['forward', 'pickup'\]"):
        MiniGridTabular(actions=("forward", "pickup"))
    with pytest.raises(ValueError, match="is not a MiniGrid env"):
        MiniGridTabular("FrozenLake-v1")
    env = MiniGridTabular()
    with pytest.raises(ValueError, match="MiniGrid-Empty-5x5-v0.* is 5x5, this world is 9x7"):
        env.switch_world("MiniGrid-Empty-5x5-v0")
    with pytest.raises(ValueError, match="needs a constant goal_reward"):
        MiniGridTabular(goal_reward=None).transition_table()
