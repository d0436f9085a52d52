"""Generated large worlds: layouts, local table updates, the well-learned start, and TabularQ on 300 x 300."""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback

from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import Neighbourhood, Uniform
from sb3_incrl.envs import greedy_path, reachable_states, shortest_path_lengths, value_iteration
from sb3_incrl.envs.grid_maze import grid_table
from sb3_incrl.envs.large import LargeGrid, detour_cell, model_of_table, route_bottlenecks, solve_table

GAMMA = 0.99


@pytest.mark.parametrize("kind", ["warehouse", "maze"])
@pytest.mark.parametrize("size", [23, 60])
def test_every_free_cell_is_reachable_and_the_start_reaches_the_goal(kind: str, size: int) -> None:
    env = LargeGrid(size=size, seed=1, kind=kind)
    table = env.table()
    free = ~np.asarray(env.walls).ravel()
    assert np.array_equal(reachable_states(table.next_state, table.start) & free, free)
    manhattan = abs(env.goal[0] - env.start[0]) + abs(env.goal[1] - env.start[1])
    assert shortest_path_lengths(table.next_state, table.terminal, table.start) >= manhattan
    assert LargeGrid(size=size, seed=1, kind=kind).layout == env.layout  # same seed, same floor
    assert LargeGrid(size=size, seed=2, kind=kind).layout != env.layout


def test_a_drift_rebuilds_only_the_rows_around_it_and_equals_a_full_rebuild() -> None:
    for kind in ("warehouse", "maze"):
        env = LargeGrid(size=41, seed=3, kind=kind)
        held = env.table()  # a table taken before the drifts stays as it was
        before = held.next_state.copy()
        rng = np.random.default_rng(0)
        free = [tuple(int(x) for x in c) for c in np.argwhere(~np.asarray(env.walls))]
        for i in rng.choice(len(free), 12, replace=False):
            if free[i] not in (env.start, env.goal) and not env.walls[free[i]]:
                env.add_obstacle(free[i])
        env.close_segment((env.goal[0], env.goal[1] - 3), 2, "right")  # right beside the goal
        full = grid_table(np.asarray(env.walls), env.goal, 100.0, -100.0, 0.0)
        assert all(np.array_equal(a, b) for a, b in zip(full, env.transition_table()))
        assert np.array_equal(held.next_state, before)



def test_a_drift_writes_the_table_in_place_only_when_no_table_of_it_is_alive() -> None:
    env = LargeGrid(size=41, seed=3)
    free = [tuple(int(x) for x in c) for c in np.argwhere(~np.asarray(env.walls))][5:9]
    array = env.transition_table()[0]  # a copy: it reads nothing of the env's arrays
    env.add_obstacle(free[0])
    written = env.table()
    assert np.count_nonzero(written.next_state != array) > 0
    row = written.next_state[10:20].T  # a view of a table's view keeps the table's arrays as they are
    kept = row.copy()
    del written
    env.add_obstacle(free[1])
    assert np.array_equal(row, kept)
    del row
    address = env.table().next_state.ctypes.data  # the table dropped at once: nothing but the env reads its arrays
    env.add_obstacle(free[2])
    assert env.table().next_state.ctypes.data == address
    assert env.table().next_state[free[2][0] * 41 + free[2][1]].tolist() == [free[2][0] * 41 + free[2][1]] * 4
    clone = copy.deepcopy(env)
    held = clone.table()
    clone.add_obstacle(free[3])
    assert not np.shares_memory(clone.table().next_state, held.next_state)
    assert np.array_equal(env.transition_table()[0], pickle.loads(pickle.dumps(env)).transition_table()[0])

def test_solve_table_equals_synchronous_value_iteration() -> None:
    env = LargeGrid(size=41, seed=0, kind="maze")
    env.add_obstacle(detour_cell(env))
    table = env.table()
    q, v = solve_table(table, GAMMA)
    q_ref, v_ref = value_iteration(table.next_state, table.reward, table.terminal, GAMMA)
    assert np.allclose(q, q_ref, atol=1e-8) and np.allclose(v, v_ref, atol=1e-8)


def test_a_detour_cell_lengthens_the_route_and_keeps_the_goal_reachable() -> None:
    env = LargeGrid(size=41, seed=0, kind="maze")
    table = env.table()
    before = shortest_path_lengths(table.next_state, table.terminal, table.start)
    assert route_bottlenecks(env).size > 10
    env.add_obstacle(detour_cell(env))
    table = env.table()
    assert shortest_path_lengths(table.next_state, table.terminal, table.start) > before


def test_bad_parameters_are_named() -> None:
    with pytest.raises(ValueError, match="size=1001"):
        LargeGrid(size=1001)
    with pytest.raises(ValueError, match="kind='city'"):
        LargeGrid(kind="city")
    with pytest.raises(ValueError, match="direction"):
        LargeGrid(size=23).close_segment((1, 2), 2, "up")
    with pytest.raises(ValueError, match="drift kinds"):
        LargeGrid(size=23).set_slip(0.1)


def well_learned_agent(env: gym.Env) -> TabularQ:
    """TabularQ started from value iteration's Q and a model of every pair (no pre-training)."""
    table = env.unwrapped.table()
    q, _ = solve_table(table, GAMMA)
    agent = TabularQ("TabularPolicy", env, learning_rate=0.1, gamma=GAMMA, exploration_initial_eps=0.0,
                     exploration_final_eps=0.0, seed=0)
    agent.q_table[:] = q
    agent.env_model.arrays = model_of_table(table)
    return agent


class FirstEpisode(BaseCallback):
    """Records the states of the first episode, then stops learning."""

    def __init__(self) -> None:
        super().__init__()
        self.states: list[int] = []

    def _on_step(self) -> bool:
        self.states.append(int(self.locals["obs"][0]))
        return not self.locals["dones"][0]


def learners_route(size: int) -> list[int]:
    """The greedy learner breaks ties at random: the route its seed takes (the same seed takes it again)."""
    first = FirstEpisode()
    well_learned_agent(gym.make("sb3_incrl/LargeGrid-v0", size=size, seed=0)).learn(10**6, callback=first)
    return first.states


@pytest.fixture(scope="module")
def route_300() -> list[int]:
    return learners_route(300)


def drifted_300(route: list[int]) -> tuple[TabularQ, gym.Env, int]:
    """The well-learned agent on LargeGrid 300 x 300, then an obstacle in the middle of its route; the state before it."""
    env = gym.make("sb3_incrl/LargeGrid-v0", size=300, seed=0)
    agent = well_learned_agent(env)
    at = len(route) // 2
    env.unwrapped.add_obstacle(env.unwrapped.state_to_cell(route[at]))
    return agent, env, route[at - 1]


def test_tabular_q_adapts_online_to_an_obstacle_on_its_route_at_300_x_300(route_300) -> None:
    agent, env, before = drifted_300(route_300)
    table = env.unwrapped.table()
    _, v_new = solve_table(table, GAMMA)
    adapt = IncrementalAdapt(test="exact", detector="none", update=Neighbourhood(m=12, theta=1e-12))
    agent.learn(3_000, callback=adapt)
    first = adapt.history[0]
    (s, a), = first["drift_pair_list"]
    assert s == before and table.next_state[s, a] == s  # the learner's bump into the obstacle
    assert first["detector_steps"] == 0 and agent.detector_timesteps == 0
    assert 0 < first["neighbourhood_pairs"] < 1_000  # a local neighbourhood out of 360,000 pairs
    path = greedy_path(table.next_state, table.terminal, agent.q_table, table.start, 10**6)
    assert len(path) - 1 == shortest_path_lengths(table.next_state, table.terminal, table.start)
    assert np.isclose(100.0 * GAMMA ** (len(path) - 2), v_new[table.start], rtol=1e-9)
    assert agent._episode_num >= 2  # it went on learning, reaching the goal after the drift


def test_incremental_adapt_runs_through_learn_on_300_x_300(route_300) -> None:
    agent, env, before = drifted_300(route_300)
    adapt = IncrementalAdapt(test="exact", detector=Uniform(max_steps=5_000), update=Neighbourhood(theta=1e-12))
    agent.learn(800, callback=adapt)
    trigger = adapt.history[0]["trigger"][0]
    assert (trigger["state"], trigger["reward"], trigger["recorded"]) == (before, -100.0, 0.0)
    assert adapt.history[0]["detector_steps"] == 5_000 and not adapt.history[0]["coverage_reached"]
