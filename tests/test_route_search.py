"""The route detector (core.route_search) and the ``incremental-route`` method, on cases checked by hand."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.core.local_detection import detect_online
from sb3_incrl.core.model import empty_model, record_transition
from sb3_incrl.core.route_search import detect_route, detect_route_on_table, goal_reward
from sb3_incrl.core.scheme import adapt_q_table
from sb3_incrl.adapt import Neighbourhood
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.envs import DriftSchedule, value_iteration
from sb3_incrl.envs.grid_maze import GridMaze
from sb3_incrl.envs.sutton_barto import LAYOUTS
from sb3_incrl.experiments.engine import Protocol, pretrain, stage_rng
from sb3_incrl.experiments.methods import after_drift
from sb3_incrl.experiments.problems import PROBLEMS

from conftest import greedy_steps, pretrained, table_of

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
#: a 3 x 4 blocking corridor: the gap at (1, 2) under the goal closes, one opens at (1, 0);
#: the route from S = (2, 2) goes from 3 steps (up, up, right) to 7 (left, left, up, up, right x 3)
BEFORE = "...G\n##.#\n..S.\n"
AFTER = "...G\n.###\n..S.\n"
#: the same corridor with a second gap at (1, 1) that stays open: a detour is left
DETOUR_BEFORE = "...G\n#..#\n..S.\n"
DETOUR_AFTER = "...G\n#.##\n..S.\n"


def state(row: int, col: int) -> int:
    return row * 4 + col


def table(layout: str) -> TransitionTable:
    t = table_of(GridMaze(layout=layout))
    return TransitionTable(t.next_state, t.reward, t.terminal, t.start)


def pretrained_by_hand(layout: str):
    """Q* of the layout and a model holding every pair reachable from the start, each taken once."""
    t = table(layout)
    model = empty_model(*t.next_state.shape)
    seen, frontier = {t.start}, [t.start]
    while frontier:
        s = frontier.pop()
        for a in range(t.next_state.shape[1]):
            s2 = int(t.next_state[s, a])
            record_transition(model, s, a, t.reward[s, a], s2, bool(t.terminal[s, a]))
            if not t.terminal[s, a] and s2 not in seen:
                seen.add(s2)
                frontier.append(s2)
    q, _ = value_iteration(t.next_state, t.reward, t.terminal, 0.95)
    return q, model


def surprise_at(model, t: TransitionTable, s: int, a: int):
    return detect_online(model, s, a, float(t.reward[s, a]), int(t.next_state[s, a]), bool(t.terminal[s, a]))


def test_the_route_detector_finds_the_opened_gap_in_seven_steps_and_the_scheme_ends_optimal() -> None:
    q_old, model = pretrained_by_hand(BEFORE)
    new = table(AFTER)
    s = state(2, 2)
    surprise = surprise_at(model, new, s, UP)  # the learner bumps where the gap was
    assert goal_reward(model) == 100.0
    found = detect_route_on_table(new, model, surprise, s)
    # by hand, nearest-first from (2, 2) over the pairs recorded as bumps, then the untried ones:
    # (2,2) down, left, (2,1) up, (2,1) down, left, (2,0) up -> (1,0) (the opened pair), (1,0) up -> (0,0): route known
    assert found.steps == 7 and found.reached
    assert sorted(zip(*np.nonzero(found.drift))) == [(state(2, 0), UP), (state(2, 2), UP)]
    assert found.observed.successor[state(2, 0), UP, 0] == state(1, 0)
    assert found.observed.count[state(1, 0), UP] == 1  # untried before: the wall cell's move, now taken
    p = Neighbourhood()
    adapted = adapt_q_table(q_old, model, found, p.m, 0.95, p.theta, p.max_sweeps)
    assert greedy_steps(adapted.q, table_of(GridMaze(layout=AFTER))) == 7  # the new optimal route


def test_no_step_when_the_newest_model_still_knows_a_route() -> None:
    q_old, model = pretrained_by_hand(DETOUR_BEFORE)
    new = table(DETOUR_AFTER)
    s = state(2, 2)
    found = detect_route_on_table(new, model, surprise_at(model, new, s, UP), s)
    assert found.steps == 0 and found.episodes == 0 and found.reached
    assert sorted(zip(*np.nonzero(found.drift))) == [(s, UP)]


def test_no_step_without_a_recorded_goal() -> None:
    _, model = pretrained_by_hand(BEFORE)
    model.successor_terminal[:] = False  # a model that never saw an episode end
    new = table(AFTER)
    found = detect_route_on_table(new, model, surprise_at(model, new, state(2, 2), UP), state(2, 2))
    assert found.steps == 0 and not found.reached


def test_the_gym_driver_takes_the_same_steps_as_the_table_driver() -> None:
    _, model = pretrained_by_hand(BEFORE)
    new = table(AFTER)
    # each driver writes on in the surprise's arrays: one surprise each
    on_table = detect_route_on_table(new, model, surprise_at(model, new, state(2, 2), UP), new.start)
    in_env = detect_route(GridMaze(layout=AFTER), model, surprise_at(model, new, state(2, 2), UP), seed=0)
    assert in_env.steps == on_table.steps == 7 and in_env.reached
    np.testing.assert_array_equal(in_env.drift, on_table.drift)
    np.testing.assert_array_equal(in_env.observed.count, on_table.observed.count)
    np.testing.assert_array_equal(in_env.taken, on_table.taken)


def test_bad_inputs_are_refused_before_compiled_code() -> None:
    _, model = pretrained_by_hand(BEFORE)
    new = table(AFTER)
    surprise = surprise_at(model, new, state(2, 2), UP)
    with pytest.raises(ValueError, match="max_steps"):
        detect_route_on_table(new, model, surprise, 0, max_steps=0)
    with pytest.raises(ValueError, match="start_state"):
        detect_route_on_table(new, model, surprise, 99)
    with pytest.raises(ValueError, match="surprise's model"):
        detect_route_on_table(new, model, surprise._replace(observed=empty_model(3, 4)), 0)


def greedy_route_learner_after_the_blocking_drift(at_timestep: int, steps: int):
    """A greedy TabularQ pre-trained on the blocking maze, learning ``steps`` steps through ``model.learn`` with
    ``IncrementalAdapt(test="exact", detector="route")`` while the wall moves at ``at_timestep``: (model, callback, new maze env)."""
    env_id = "sb3_incrl/BlockingMaze-v0"
    q, arrays = pretrained(env_id, 0)
    env = DriftSchedule(gym.make(env_id), [{"at_timestep": at_timestep, "kind": "set_layout",
                                            "layout": LAYOUTS["blocking"][1]}])
    model = TabularQ("TabularPolicy", env, learning_rate=0.01, exploration_initial_eps=0.0,
                     exploration_final_eps=0.0, seed=0)
    model.q_table[:] = q
    model.env_model.arrays = arrays
    adapt = IncrementalAdapt(test="exact", detector="route")
    model.learn(steps, callback=adapt)
    after = gym.make(env_id)
    after.unwrapped.set_layout(LAYOUTS["blocking"][1])
    return model, adapt, after


def test_through_model_learn_the_route_mode_finds_the_left_gap_of_the_blocking_maze() -> None:
    """Sutton & Barto's blocking maze, the drift unannounced: the learner bumps into the closed gap,
    the route detector re-verifies the blocked pairs and finds the opened one; the greedy route is the new 16."""
    model, adapt, after = greedy_route_learner_after_the_blocking_drift(at_timestep=5, steps=200)
    first = adapt.history[0]
    assert first["cause"] == "surprise" and first["detector"] == "route"
    assert 0 < first["detector_steps"] < 100
    assert [4 * 9 + 0, UP] in first["drift_pair_list"]  # (4, 0) up now leads into the opened gap
    assert greedy_steps(model.q_table, table_of(after)) == 16


def test_incremental_route_in_the_engine_is_optimal_after_the_first_surprise_and_costs_nothing_with_a_detour() -> None:
    protocol = Protocol(episodes=30)
    for name, detour in (("blocking-maze", False), ("maze", True)):
        problem = PROBLEMS[name]
        q_old, model_old, _ = pretrain(problem.tables(False), protocol, "epsilon_greedy",
                                       stage_rng(0, 0, "epsilon_greedy", "pretrain"))
        online = after_drift("incremental-online", q_old, model_old, problem.tables(True), protocol,
                             "epsilon_greedy", 0, 0)
        for method in ("incremental-route", "incremental-local-route"):
            record = after_drift(method, q_old, model_old, problem.tables(True), protocol, "epsilon_greedy", 0, 0)
            assert record["first_surprise_episode"] == 1
            assert record["episodes_to_optimal"] == 1, (name, method)  # optimal at the end of the surprise's episode
            if detour and method == "incremental-route":
                assert record["detector_steps"] == 0  # the model knew the detour: the online scheme as is
            elif not detour:
                assert 0 < record["detector_steps"] < 200
                assert record["total_steps"] < online["total_steps"] / 3  # online wanders for the left gap


def test_incremental_local_is_a_benchmark_method_whose_detector_starts_at_the_surprise() -> None:
    protocol = Protocol(episodes=5)
    problem = PROBLEMS["maze"]
    q_old, model_old, _ = pretrain(problem.tables(False), protocol, "epsilon_greedy",
                                   stage_rng(0, 0, "epsilon_greedy", "pretrain"))
    record = after_drift("incremental-local", q_old, model_old, problem.tables(True), protocol, "epsilon_greedy", 0, 0)
    assert record["first_surprise_episode"] == 1 and 0 < record["detector_steps"] < 2_000
    assert record["drift_pairs"] >= 2  # the surprise and the obstacle's other sides the local detector retakes


def test_sb3_and_engine_agree_on_what_the_route_detector_finds_after_the_same_surprise() -> None:
    """The blocking maze, pre-trained, drifted: ``IncrementalAdapt(test="exact", detector="route")`` through ``model.learn``
    (a greedy learner, so its first surprise is the closed gap's pair) and the engine's driver from the
    start state find the same drift pairs with the same detector steps."""
    _, adapt, after = greedy_route_learner_after_the_blocking_drift(at_timestep=1, steps=60)
    _, arrays = pretrained("sb3_incrl/BlockingMaze-v0", 0)
    first = adapt.history[0]
    (trigger,) = first["trigger"]
    new = table_of(after)
    new = TransitionTable(new.next_state, new.reward, new.terminal, new.start)
    surprise = surprise_at(arrays, new, trigger["state"], trigger["action"])
    engine = detect_route_on_table(new, arrays, surprise, new.start)
    assert first["detector_steps"] == engine.steps > 0
    assert first["drift_pair_list"] == [[int(s), int(a)] for s, a in zip(*np.nonzero(engine.drift))]


@pytest.mark.parametrize("before, after", [(BEFORE, AFTER), (DETOUR_BEFORE, DETOUR_AFTER)])
def test_the_learners_q_orders_the_route_check_without_changing_what_the_detector_does(before, after) -> None:
    q_old, model = pretrained_by_hand(before)
    new = table(after)
    found = [
        detect_route_on_table(new, model, surprise_at(model, new, state(2, 2), UP), state(2, 2), q=q)
        for q in (None, q_old, np.zeros_like(q_old))
    ]
    for other in found[1:]:
        assert (other.steps, other.episodes, other.reached) == (found[0].steps, found[0].episodes, found[0].reached)
        np.testing.assert_array_equal(other.taken, found[0].taken)
        np.testing.assert_array_equal(other.drift, found[0].drift)
    with pytest.raises(ValueError, match="q must be"):
        detect_route_on_table(new, model, surprise_at(model, new, state(2, 2), UP), state(2, 2), q=q_old[:-1])
