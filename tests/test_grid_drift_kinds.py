"""GridMaze's slip, hole and door drift kinds, and the stochastic table a slip gives."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import sb3_incrl.envs  # noqa: F401
from sb3_incrl.core.stochastic import StochasticTable, optimal_values
from sb3_incrl.envs import DriftSchedule, value_iteration
from sb3_incrl.envs.grid_maze import DOWN, RIGHT, UP, GridMaze


def _maze():
    return gym.make("sb3_incrl/SimpleMaze-v0").unwrapped


def test_slip_gives_the_perpendicular_moves_in_the_table_and_in_step():
    maze = _maze()
    maze.set_slip(0.2)
    table = maze.transition_table()
    assert isinstance(table, StochasticTable) and table.next_state.shape == (144, 4, 3)
    s = maze.cell_to_state([5, 5])
    outcomes = dict(zip(table.next_state[s, UP].tolist(), table.probability[s, UP].tolist()))
    assert outcomes == pytest.approx({maze.cell_to_state([4, 5]): 0.8, maze.cell_to_state([5, 4]): 0.1,
                                      maze.cell_to_state([5, 6]): 0.1})
    counts: dict[int, int] = {}
    for i in range(3000):
        maze.reset(seed=i)
        maze._agent = s
        nxt = maze.step(UP)[0]
        counts[nxt] = counts.get(nxt, 0) + 1
    assert counts[maze.cell_to_state([4, 5])] / 3000 == pytest.approx(0.8, abs=0.03)
    assert counts[maze.cell_to_state([5, 4])] / 3000 == pytest.approx(0.1, abs=0.02)


def test_no_slip_keeps_the_deterministic_table_and_the_stochastic_one_agrees():
    maze = _maze()
    next_state, reward, terminal = maze.transition_table()
    q_det, _ = value_iteration(next_state, reward, terminal, 0.95)
    q_sto, _ = optimal_values(maze.stochastic_table(), 0.95)
    np.testing.assert_allclose(q_sto, q_det, atol=1e-6)


def test_a_hole_ends_the_episode_with_reward_zero_and_a_door_teleports():
    maze = _maze()
    hole, door, target = [8, 5], [8, 8], [2, 2]
    maze.add_hole(hole)
    maze.add_door(door, target)
    next_state, reward, terminal = maze.transition_table()
    above_hole, left_of_door = maze.cell_to_state([7, 5]), maze.cell_to_state([8, 7])
    assert (next_state[above_hole, DOWN], reward[above_hole, DOWN], terminal[above_hole, DOWN]) == (
        maze.cell_to_state(hole), 0.0, True)
    assert (next_state[left_of_door, RIGHT], terminal[left_of_door, RIGHT]) == (maze.cell_to_state(target), False)
    maze.reset(seed=0)
    maze._agent = above_hole
    assert maze.step(DOWN)[1:3] == (0.0, True)


def test_a_cliff_of_the_generated_family_costs_minus_100():
    from sb3_incrl.envs.generated import FAMILIES, generate

    world = generate("cliff", 100_000)
    assert FAMILIES["cliff"].hole_reward == world.hole_reward == -100.0
    env = world.make_env()
    next_state, reward, terminal = env.unwrapped.transition_table()
    start = env.unwrapped.cell_to_state(env.unwrapped.start)
    assert (reward[start, RIGHT], terminal[start, RIGHT]) == (-100.0, True)  # the first cliff cell
    assert GridMaze(layout="S.G\n", hole_reward=-5.0).hole_reward == -5.0


@pytest.mark.slow  # 100,000 learning steps
@pytest.mark.parametrize("hole_reward, optimal", [(0.0, False), (-100.0, True)])
def test_a_cliff_paying_0_is_jumped_into_and_one_paying_minus_100_is_learned_around(hole_reward, optimal):
    """At -1 per step, a cliff of holes paying 0 is worth more to a learner than any walk it knows, so it learns to
    jump (the generated cliff family's pre-training never became optimal); at CliffWalking's -100 it learns the
    optimal route along the cliff."""
    from sb3_incrl import TabularQ
    from sb3_incrl.envs.generated import generate
    from sb3_incrl.experiments.generated import Instance, Settings, optimality_check

    world = generate("cliff", 100_000)
    world = type(world)(world.family, world.seed, world.layout, world.holes, world.step_reward, hole_reward)
    settings = Settings()
    model = TabularQ("TabularPolicy", world.make_env((), settings.episode_steps), learning_rate=settings.alpha,
                     gamma=settings.gamma, exploration_fraction=settings.pretrain_fraction, seed=0)
    model.learn(100_000)
    assert optimality_check(Instance(world, "none"), settings.gamma)(model.q_table) == optimal


def test_drift_kinds_apply_through_drift_schedule_and_bad_values_are_refused():
    env = DriftSchedule(gym.make("sb3_incrl/SimpleMaze-v0"), drifts=[{"at_episode": 1, "kind": "set_slip", "p": 0.3}])
    env.reset(seed=0)
    env.reset()
    assert env.unwrapped.slip == 0.3
    maze = _maze()
    with pytest.raises(ValueError, match=r"p=1.5 must be a probability"):
        maze.set_slip(1.5)
    with pytest.raises(ValueError, match="pick a free cell"):
        maze.add_hole(list(maze.start))
    with pytest.raises(ValueError, match="cannot lead to itself"):
        maze.add_door([5, 5], [5, 5])


def test_frozen_lake_set_slip_matches_gymnasiums_slippery_lake_and_can_be_undone():
    from sb3_incrl.core.stochastic import table_from_env
    from sb3_incrl.envs.toy_text import ToyTextDrifts

    lake = ToyTextDrifts(gym.make("FrozenLake-v1", map_name="8x8", is_slippery=False))
    deterministic = table_from_env(lake)
    lake.set_slip(2 / 3)
    slippery, reference = table_from_env(lake), table_from_env(gym.make("FrozenLake-v1", map_name="8x8"))
    np.testing.assert_allclose(slippery.probability, reference.probability)
    np.testing.assert_array_equal(slippery.next_state, reference.next_state)
    lake.set_slip(0.0)
    np.testing.assert_array_equal(table_from_env(lake).next_state, deterministic.next_state)
    with pytest.raises(ValueError, match="must be a probability"):
        lake.set_slip(-0.1)
