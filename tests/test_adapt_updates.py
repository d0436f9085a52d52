"""The update objects through ``model.learn``: ``Sweep`` (as far as values move) where ``Neighbourhood(m=12)`` is not
enough, in place on the model's own Q and record."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import ExactTest, Neighbourhood, NoDetector, Sweep
from sb3_incrl.core.propagation import inconsistent_pairs
from sb3_incrl.envs import DriftSchedule, greedy_path
from sb3_incrl.envs.detour import closing, corridor_layout, corridor_with_detour
from sb3_incrl.envs.grid_maze import GridMaze
from sb3_incrl.envs.large import model_of_table, solve_table

from conftest import pretrained

GAMMA = 0.95


def greedy_steps(q: np.ndarray, closed: bool) -> int | None:
    t = corridor_with_detour(closed=closed)
    path = greedy_path(t.next_state, t.terminal, q, t.start, t.next_state.shape[0])
    return len(path) - 1 if t.terminal[path[-2], q[path[-2]].argmax()] else None


def corridor_learner() -> TabularQ:
    """Q* and a complete model of the open corridor (30 steps); the corridor closes at the first step, unannounced."""
    env = DriftSchedule(
        gym.wrappers.TimeLimit(GridMaze(layout=corridor_layout()), 2_000),
        [{"at_timestep": 1, "kind": "add_obstacle", "cell": list(closing())}],
    )
    model = TabularQ("TabularPolicy", env, gamma=GAMMA, exploration_initial_eps=0.0, exploration_final_eps=0.0, seed=0)
    table = corridor_with_detour()
    model.q_table[:] = solve_table(table, GAMMA)[0]
    model.env_model.arrays = model_of_table(table)
    return model


@pytest.mark.parametrize(
    "update, steps",
    [  # the Sweep case takes ~50 s from a cold numba cache: CI's slow tier
        pytest.param(Sweep(theta=1e-6), 56, marks=pytest.mark.slow),
        (Neighbourhood(m=12, theta=1e-6), None),
    ],
)
def test_a_closed_corridor_is_adapted_to_by_propagation_not_by_a_radius_of_12(update, steps) -> None:
    model = corridor_learner()
    q_before = model.q_table
    adapt = IncrementalAdapt(test=ExactTest(), detector=NoDetector(), update=update)
    model.learn(20, callback=adapt)
    (record,) = adapt.history  # the learner's bump into the closed cell: one change, one record
    assert record["cause"] == "surprise" and record["update"] == str(update)
    assert np.shares_memory(model.q_table, q_before)  # written in place
    assert greedy_steps(model.q_table, closed=True) == steps  # the 56-step detour; m = 12 leaves it looping
    assert greedy_steps(solve_table(corridor_with_detour(closed=True), GAMMA)[0], closed=True) == 56


def model_table(arrays, like):
    """The deterministic table the recorded model says (unrecorded pairs as ``like`` has them)."""
    known = arrays.count > 0
    next_state = np.where(known, arrays.successor[..., 0], like.next_state)
    reward = np.where(known, arrays.reward_last, like.reward)
    terminal = np.where(known, arrays.successor_terminal[..., 0], like.terminal)
    return like._replace(next_state=next_state, reward=reward, terminal=terminal)


def lagging_learner() -> TabularQ:
    """The corridor learner whose detour values lag its model (zero, as an exploration that stopped visiting the
    detour leaves them): Q is no longer the model's fixed point away from the route."""
    model = corridor_learner()
    table = corridor_with_detour()
    on_route = set(greedy_path(table.next_state, table.terminal, model.q_table, table.start, table.next_state.shape[0]))
    lagging = [s for s in range(model.q_table.shape[0]) if s not in on_route]
    model.q_table[lagging] = 0.0
    return model


@pytest.mark.parametrize("seeds, steps", [("model", 56), ("changed", None)])
def test_a_sweep_from_the_model_repairs_values_that_lag_it(seeds, steps) -> None:
    model = lagging_learner()
    adapt = IncrementalAdapt(test=ExactTest(), detector=NoDetector(), update=Sweep(theta=1e-6, seeds=seeds))
    model.learn(20, callback=adapt)
    assert greedy_steps(model.q_table, closed=True) == steps  # from the changed pairs only, the zeros stay
    if seeds == "model":  # Q is the newest model's values: value iteration's Q wherever the model is not stale
        closed = corridor_with_detour(closed=True)
        q_model = solve_table(model_table(model.env_model.arrays, closed), GAMMA)[0]
        known = model.env_model.arrays.count > 0
        assert np.abs(model.q_table - q_model)[known].max() < 1e-6 / (1 - GAMMA)


def test_sweep_seeds_are_checked() -> None:
    with pytest.raises(ValueError, match=r"seeds='all'.*\['model', 'changed'\]"):
        Sweep(seeds="all")
    with pytest.raises(ValueError, match="rtol"):
        Sweep(rtol=0.0)
    with pytest.raises(ValueError, match="atol"):
        Sweep(atol=-1e-12)
    assert Sweep(rtol=float("inf")).rtol == float("inf")  # theta alone


@pytest.mark.parametrize("continual", [True, False])
def test_a_continual_sweep_keeps_q_the_records_values_between_changes(continual) -> None:
    """A learner that explores a maze from an empty record: with ``continual=True`` every pair it records is
    propagated, so after ``learn`` no recorded pair's value lags the record (Q-learning alone leaves dozens)."""
    env = gym.wrappers.TimeLimit(GridMaze(layout=corridor_layout()), 200)
    model = TabularQ("TabularPolicy", env, gamma=GAMMA, exploration_initial_eps=1.0, exploration_final_eps=1.0, seed=3)
    adapt = IncrementalAdapt(test=ExactTest(), detector=NoDetector(), update=Sweep(theta=1e-6, continual=continual))
    model.learn(3_000, callback=adapt)
    arrays = model.env_model.arrays
    lagging = inconsistent_pairs(model.q_table, arrays, GAMMA, 1e-4)
    assert model.env_model.n_pairs > 120 and not adapt.history  # a stationary maze, explored
    if continual:
        assert lagging.size == 0 and adapt.planning_backups > 0
    else:
        assert lagging.size > 30 and adapt.planning_backups == 0


def record_optimum(arrays, gamma: float, iterations: int = 2_000) -> np.ndarray:
    """Q* of the recorded model by plain value iteration in numpy (unrecorded pairs kept at 0)."""
    count = np.maximum(arrays.count, 1)[..., None]
    p = arrays.successor_count / count
    bootstrap = np.where(arrays.successor_terminal | (arrays.successor < 0), 0.0, p)
    q = np.zeros(arrays.count.shape)
    for _ in range(iterations):
        q = arrays.reward_sum / count[..., 0] + gamma * (bootstrap * q.max(1)[np.maximum(arrays.successor, 0)]).sum(-1)
    return np.where(arrays.count > 0, q, 0.0)


@pytest.mark.parametrize("continual", [True, False])
def test_a_continual_sweep_keeps_q_the_records_values_in_a_stochastic_world(continual) -> None:
    """Slippery FrozenLake: ``AutoTest`` hands over to the change test, whose records vary; each step moves its
    pair's mean, so a continual sweep plans the pairs the learner moved (in batches) and Q stays the record's
    values, where Q-learning alone is tenths away from them."""
    env = gym.make("FrozenLake-v1", map_name="4x4", is_slippery=True)
    model = TabularQ("TabularPolicy", env, gamma=GAMMA, exploration_fraction=0.2, seed=1)
    adapt = IncrementalAdapt(update=Sweep(continual=continual))
    model.learn(20_000, callback=adapt)
    arrays = model.env_model.arrays
    gap = np.abs(model.q_table - record_optimum(arrays, GAMMA))[arrays.count > 0].max()
    assert adapt._monitor is not None and not adapt.history  # statistical from the first varying record, no alarm
    if continual:
        assert gap < 0.02 and adapt.planning_backups > 10_000
    else:
        assert gap > 0.2 and adapt.planning_backups == 0


def test_a_continual_sweep_makes_a_loaded_q_the_records_values_before_the_first_step() -> None:
    model = lagging_learner()
    assert inconsistent_pairs(model.q_table, model.env_model.arrays, GAMMA, 1e-4).size > 50
    adapt = IncrementalAdapt(detector=NoDetector(), update=Sweep(theta=1e-6, continual=True))
    adapt.init_callback(model)  # what learn does before its first step
    q_star = solve_table(corridor_with_detour(), GAMMA)[0]  # the loaded record is the open corridor, complete
    assert np.abs(model.q_table - q_star).max() < 1e-6 / (1 - GAMMA) and adapt.planning_backups > 50


def test_a_method_adapting_once_at_the_drift_refuses_a_continual_update() -> None:
    from sb3_incrl.adapt import AutoTest, Route, Strategy
    from sb3_incrl.experiments.surprise import scheme_method

    with pytest.raises(ValueError, match=r"plans between changes.*at='surprise'"):
        scheme_method("x", "x", Strategy(AutoTest(), Route(), Sweep(continual=True)), "drift", "")



class SearchingAdapt(IncrementalAdapt):
    """``IncrementalAdapt()`` that searches every pair for lagging values at each change (the pass it skips)."""

    def _consistent(self) -> bool:
        return False


def test_a_continual_sweep_adapts_as_if_it_searched_every_pair_for_lagging_values() -> None:
    """On a deterministic world the continual sweep keeps Q the record's values, so at a change no pair is searched
    for values that lag the record (a pass over every pair): the Q and records left are those of the search."""
    runs = []
    for make in (IncrementalAdapt, SearchingAdapt):
        q, arrays = pretrained("sb3_incrl/SimpleMaze-v0")
        drifts = [{"at_timestep": 20, "kind": "add_obstacle", "cell": [7, 4]}]
        drifts += [{"at_timestep": 500, "kind": "add_obstacle", "cell": [7, 3]}]
        env = DriftSchedule(gym.make("sb3_incrl/SimpleMaze-v0"), drifts)
        model = TabularQ("TabularPolicy", env, exploration_initial_eps=0.1, exploration_final_eps=0.1, seed=0)
        model.q_table[:] = q
        model.env_model.arrays = arrays
        adapt = make()
        model.learn(1_500, callback=adapt)
        runs.append((model.q_table, [(r["timestep"], r["sweep_backups"]) for r in adapt.history], adapt))
    (q_skip, history_skip, skipping), (q_search, history_search, _) = runs
    assert len(history_skip) >= 2 and skipping._consistent()  # it skipped the search at every change
    assert history_skip == history_search and np.array_equal(q_skip, q_search)
