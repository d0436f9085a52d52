"""Warehouse-v0: layout parsing, dynamics, drifts, rendering, checkers, and the scheme on every drift type."""

from __future__ import annotations

import copy
import functools
import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from sb3_incrl import IncrementalAdapt, TabularQ, TabularVecEnv
from sb3_incrl.core.detection import detect_drift_on_table
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.core.model import ModelArrays, empty_model
from sb3_incrl.core.qlearning import EPSILON_GREEDY, run_episodes
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.scheme import adapt_q_table
from sb3_incrl.envs import DriftSchedule, Warehouse, greedy_path, robot_env_fns, shortest_path_lengths, value_iteration
from sb3_incrl.envs.grid_maze import DOWN, LEFT, RIGHT, UP

from conftest import PRETRAIN_EPSILONS

ENV_ID = "sb3_incrl/Warehouse-v0"
GAMMA, ALPHA = 0.95, 0.01  # the paper's
SEEDS = range(10)
#: post-drift exploration of every method: the engine's default schedule, epsilon 0.1 -> 0 over 900 episodes
POST_EPSILONS = 0.1 * (1.0 - np.minimum(np.arange(1000) / 900, 1.0))
MOVES = {UP: (-1, 0), DOWN: (1, 0), LEFT: (0, -1), RIGHT: (0, 1)}
#: the experiment's drift of each type, and the robots whose optimal return it changes
DRIFTS = {
    "pod left in aisle": ("leave_pod", {"cell": [7, 6]}, [0, 1, 2]),
    "aisle closed": ("close_aisle", {"cells": [[8, 11], [9, 11], [10, 11], [11, 11]]}, [0, 1, 3]),
    "station moved": ("move_station", {"station": "C", "cell": [12, 16]}, [0, 1]),
    "congestion": ("add_congestion", {"cells": [[r, c] for r in (10, 11) for c in (10, 11, 12)]}, [0, 1, 3]),
}

SMALL = """\
# a 2-robot toy: robot 0 under the pod at (1, 2), robot 1 under (2, 2)
#####A#
#..P..#
#.PP.~#
#.....#
##B####
robot 0: pod (1, 3) -> station A
robot 1: pod (2, 2) -> station B
"""


def drifted(robot: int, drift: str, **kwargs) -> Warehouse:
    kind, args, _ = DRIFTS[drift]
    env = Warehouse(layout_file="warehouse", robot=robot, **kwargs)
    getattr(env, kind)(**args)
    return env


def table_and_start(env: Warehouse) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    return (*env.transition_table(), env.cell_to_state(env.start))


def route_return(q: np.ndarray, table: tuple, max_len: int = 300) -> float | None:
    """Discounted return of the greedy route (first-index argmax, as TabularPolicy acts); None if it never ends."""
    next_state, reward, terminal, start = table
    path = greedy_path(next_state, terminal, q, start, max_len)
    actions = q.argmax(axis=1)[path[:-1]]
    if not terminal[path[-2], actions[-1]]:
        return None
    return float(np.sum(reward[path[:-1], actions] * GAMMA ** np.arange(len(actions))))


def optimal_value(table: tuple) -> float:
    """V*(start) by value iteration on the table."""
    return float(value_iteration(*table[:3], gamma=GAMMA)[1][table[3]])


def route_is_optimal(q: np.ndarray, table: tuple, v_star: float) -> bool:
    """Optimal by value, not by length: a congestion zone keeps the shortest route but makes it worse."""
    ret = route_return(q, table)
    return ret is not None and abs(ret - v_star) < 1e-6


@functools.lru_cache(maxsize=None)
def _pretrained(robot: int, seed: int) -> tuple[np.ndarray, ModelArrays]:
    table = table_and_start(Warehouse(layout_file="warehouse", robot=robot))
    q = np.zeros(table[0].shape)
    model = empty_model(*q.shape)
    run_episodes(q, model, TransitionTable(*table), EPSILON_GREEDY, PRETRAIN_EPSILONS, ALPHA, GAMMA, 10_000, make_rng(seed))
    return q, model


def pretrained(robot: int, seed: int) -> tuple[np.ndarray, ModelArrays]:
    """Q and model after conftest's pre-training schedule on the compiled core (fresh copies)."""
    q, model = _pretrained(robot, seed)
    return q.copy(), ModelArrays(*(a.copy() for a in model))


def entries(env: Warehouse, cells: list, robot: int, include_inner: bool) -> set[tuple[int, int]]:
    """Pairs (s, a) whose move enters one of ``cells`` from a cell the robot may stand on,
    worked out from the geometry (not from the env's table)."""
    targets = {tuple(c) for c in cells}
    task = env.tasks[robot]
    pairs = set()
    for row, col in targets:
        for action, (dr, dc) in MOVES.items():
            source = (row - dr, col - dc)
            standable = env.grid[source] in ".~" or source == task.pod
            if standable and (include_inner or source not in targets):
                pairs.add((env.cell_to_state(source), action))
    return pairs


def expected_drift_pairs(robot: int, drift: str) -> set[tuple[int, int]]:
    """The pairs whose reward the drift changes and that a detector can still take."""
    kind, args, _ = DRIFTS[drift]
    env = Warehouse(layout_file="warehouse", robot=robot)
    if kind == "leave_pod":
        return entries(env, [args["cell"]], robot, include_inner=False)
    if kind == "close_aisle":
        return entries(env, args["cells"], robot, include_inner=False)
    if kind == "add_congestion":
        return entries(env, args["cells"], robot, include_inner=True)
    if env.tasks[robot].station != args["station"]:
        return set()
    # the closed station's entry (+100 -> -100) and the new one's (-100 -> +100)
    old, new = env.station_cell("C"), tuple(args["cell"])
    return {(env.cell_to_state((cell[0] - 1, cell[1])), DOWN) for cell in (old, new)}


# ---------------------------------------------------------------- the packaged layout
def test_layout_facts() -> None:
    env = gym.make(ENV_ID).unwrapped
    assert (env.rows, env.cols, env.n_robots) == (13, 18, 4)
    assert [tuple(t) for t in env.tasks] == [((6, 3), "C"), ((8, 4), "C"), ((2, 8), "A"), ((3, 14), "B")]
    assert [env.station_cell(s) for s in "ABC"] == [(12, 3), (12, 9), (12, 14)]
    assert int((env.grid == "P").sum()) == 72  # 9 blocks of 2 x 4
    lengths = []
    for robot in range(4):
        next_state, _, terminal, start = table_and_start(Warehouse(layout_file="warehouse", robot=robot))
        lengths.append(shortest_path_lengths(next_state, terminal, start))
    assert lengths == [17, 16, 17, 14]
    assert Warehouse(layout=env.layout).layout == env.layout


@pytest.mark.parametrize("drift", DRIFTS)
def test_each_drift_changes_the_optimal_return_of_its_robots(drift: str) -> None:
    changed = []
    for robot in range(4):
        before = value_iteration(*Warehouse(layout_file="warehouse", robot=robot).transition_table(), gamma=GAMMA)
        after = value_iteration(*drifted(robot, drift).transition_table(), gamma=GAMMA)
        env = Warehouse(layout_file="warehouse", robot=robot)
        s = env.cell_to_state(env.start)
        if abs(before[1][s] - after[1][s]) > 1e-9:
            changed.append(robot)
    assert changed == DRIFTS[drift][2]


def test_congestion_is_a_pure_reward_change() -> None:
    before = Warehouse(layout_file="warehouse", robot=0).transition_table()
    env = drifted(0, "congestion")
    after = env.transition_table()
    np.testing.assert_array_equal(before[0], after[0])
    np.testing.assert_array_equal(before[2], after[2])
    changed = {(int(s), int(a)) for s, a in zip(*np.nonzero(before[1] != after[1]))}
    assert changed == entries(Warehouse(layout_file="warehouse"), DRIFTS["congestion"][1]["cells"], 0, True)
    assert {float(after[1][s, a]) for s, a in changed} == {-10.0}
    # the shortest route is as short as before, but no longer optimal: the optimum detours by 4 steps
    assert shortest_path_lengths(after[0], after[2], env.cell_to_state(env.start)) == 17
    assert value_iteration(*after, gamma=GAMMA)[1][env.cell_to_state(env.start)] == pytest.approx(100 * GAMMA**20)


# ---------------------------------------------------------------- dynamics
def test_step_semantics() -> None:
    env = Warehouse(layout=SMALL, robot=0)
    with pytest.raises(gym.error.ResetNeeded):
        env.step(UP)
    obs, info = env.reset(seed=0)
    assert obs == env.cell_to_state((1, 3)) and info == {"robot": 0}
    assert env.step(DOWN) == (obs, -100.0, False, False, {"robot": 0})  # a pod: stays
    assert env.step(LEFT)[:2] == (env.cell_to_state((1, 2)), 0.0)
    assert env.step(RIGHT)[:2] == (obs, 0.0)  # back into its own (now empty) pod cell
    env.step(RIGHT)
    assert env.step(RIGHT)[:3] == (env.cell_to_state((1, 5)), 0.0, False)
    assert env.step(DOWN)[:2] == (env.cell_to_state((2, 5)), -10.0)  # congested: passable, costs
    assert env.step(RIGHT)[:2] == (env.cell_to_state((2, 5)), -100.0)  # wall bump in the zone
    env.step(UP)
    assert env.step(UP)[:3] == (env.cell_to_state((0, 5)), 100.0, True)
    other = Warehouse(layout=SMALL, robot=1)
    other.reset()
    assert other.step(RIGHT)[:2] == (other.cell_to_state((2, 2)), -100.0)  # a pod
    other.step(UP)
    assert other.step(RIGHT)[:2] == (other.cell_to_state((1, 2)), -100.0)  # robot 0's pod blocks robot 1
    _, reward, _ = other.transition_table()
    assert reward[other.cell_to_state((1, 5)), UP] == -100.0  # station A is a wall for robot 1
    with pytest.raises(ValueError, match=r"action 4 is not in 0..3"):
        env.step(4)


def test_task_in_state_shares_one_table() -> None:
    env = Warehouse(layout=SMALL, robot=1, task_in_state=True)
    n = env.rows * env.cols
    assert env.observation_space.n == 2 * n
    assert env.reset()[0] == n + env.cell_to_state((2, 2), robot=0)
    next_state, reward, terminal = env.transition_table()
    for robot in range(2):
        alone = Warehouse(layout=SMALL, robot=robot).transition_table()
        block = slice(robot * n, (robot + 1) * n)
        np.testing.assert_array_equal(next_state[block], alone[0] + robot * n)
        np.testing.assert_array_equal(reward[block], alone[1])
        np.testing.assert_array_equal(terminal[block], alone[2])
    assert env.state_to_cell(n + 9) == (1, 2)
    cycling = env.all_robots_copy()
    assert [cycling.reset()[1]["robot"] for _ in range(5)] == [0, 1, 0, 1, 0]
    assert env.reset()[1]["robot"] == 1  # the original keeps its robot
    with pytest.raises(ValueError, match="robot=None .* needs task_in_state=True"):
        Warehouse(layout=SMALL, robot=None)
    with pytest.raises(ValueError, match="all_robots_copy needs task_in_state=True"):
        Warehouse(layout=SMALL).all_robots_copy()


# ---------------------------------------------------------------- layout errors
GRID = "#####A#\n#..P..#\n#.PP..#\n#.....#\n##B####\n"


@pytest.mark.parametrize(
    ("layout", "match"),
    [
        (GRID.replace("#.....#", "#....#") + "robot 0: pod (1, 3) -> station A\n",
         r"line 4 has 6 columns, expected 7 like line 1"),
        ("# c\n" + GRID.replace("#.PP..#", "#.PP.?#") + "robot 0: pod (1, 3) -> station A\n",
         r"line 4, column 6: unknown character '\?' at cell \(2, 5\)"),
        (GRID.replace("A", "#").replace("B", "#") + "robot 0: pod (1, 3) -> station A\n", "no picking station"),
        (GRID + "robot 0: pod (1, 2) -> station A\n",
         r"line 6: robot 0's pod \(1, 2\) is not in storage: line 2, column 3 is '.', not a pod 'P'"),
        (GRID + "robot 0: pod (1, 3) -> station A\nrobot 1: pod (3, 1) -> station B\n",
         r"line 7: robot 1's pod \(3, 1\) is not in storage: line 4, column 2 is '.'"),
        (GRID.replace("#.PP..#", "#.PPA.#").replace("#####A#", "#######") + "robot 0: pod (1, 3) -> station A\n",
         r"line 3, column 5: station 'A' at cell \(2, 4\) must be in the outer wall"),
        ("A" + GRID[1:] + "robot 0: pod (1, 3) -> station A\n", r"station 'A' at cell \(0, 0\) .* not in a corner"),
        (GRID.replace("##B", "#AB") + "robot 0: pod (1, 3) -> station A\n", r"station 'A' appears 2 times"),
        (GRID + "robot 0: pod (1, 3) -> station C\n", r"line 6: robot 0's station 'C' is not in the layout"),
        (GRID + "robot 0: pod 1 3 -> A\n", r"line 6: 'robot 0: pod 1 3 -> A' is not a task line"),
        (GRID + "robot 1: pod (1, 3) -> station A\n", r"line 6: robot 1 should be robot 0"),
        (GRID + "robot 0: pod (1, 3) -> station A\nrobot 1: pod (1, 3) -> station B\n",
         r"line 7: robot 1's pod \(1, 3\) is already robot 0's"),
        (GRID + "robot 0: pod (9, 3) -> station A\n", r"robot 0's pod \(9, 3\) is outside the grid"),
        (GRID, "no robot"),
    ],
)
def test_bad_layouts(layout: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Warehouse(layout=layout)


def test_bad_constructor_arguments() -> None:
    with pytest.raises(ValueError, match="exactly one of layout"):
        Warehouse()
    with pytest.raises(ValueError, match=r"robot 4 is not a robot of this layout; allowed: 0..3$"):
        Warehouse(layout_file="warehouse", robot=4)
    with pytest.raises(ValueError, match=r"robot True is not a robot"):
        Warehouse(layout_file="warehouse", robot=True)
    with pytest.raises(ValueError, match="'nowarehouse' is neither a file nor a packaged layout"):
        Warehouse(layout_file="nowarehouse")
    with pytest.raises(ValueError, match="render_mode 'human' is not supported"):
        Warehouse(layout=SMALL, render_mode="human")


# ---------------------------------------------------------------- drifts
@pytest.mark.parametrize(
    ("method", "kwargs", "match"),
    [
        ("leave_pod", {"cell": (1, 3)}, r"leave_pod: cell \(1, 3\) is 'P'; allowed: '\.', '~'"),
        ("leave_pod", {"cell": (5, 1)}, r"cell \(5, 1\) is outside the grid"),
        ("close_aisle", {"cells": [(3, 1), (3, 2), (0, 0)]}, r"close_aisle: cell \(0, 0\) is '#'"),
        ("close_aisle", {"cells": []}, r"cells must be a non-empty list"),
        ("close_aisle", {"cells": (3, 1)}, r"cell must be \(row, col\), two ints; got 3"),
        ("add_congestion", {"cells": [(3, 3), (2, 5)]}, r"add_congestion: cell \(2, 5\) is '~'; allowed: '\.'"),
        ("add_obstacle", {"cell": (1, 3)}, r"add_obstacle: cell \(1, 3\) is 'P'"),
        ("remove_obstacle", {"cell": (1, 3)}, r"cell \(1, 3\) is robot 0's pod"),
        ("remove_obstacle", {"cell": (0, 2)}, r"cell \(0, 2\) is on the outer edge"),
        ("remove_obstacle", {"cell": (3, 3)}, r"remove_obstacle: cell \(3, 3\) is '\.'"),
        ("move_station", {"station": "Z", "cell": (0, 2)}, r"no station 'Z'; stations: \['A', 'B'\]"),
        ("move_station", {"station": "A", "cell": (1, 1)}, r"cell \(1, 1\) is '\.'; a station opens in a wall"),
        ("move_station", {"station": "A", "cell": (0, 0)}, r"cell \(0, 0\) is '#'; .* not in a corner"),
        ("move_station", {"station": "A", "cell": (4, 2)}, r"cell \(4, 2\) is 'B'"),
        ("set_layout", {"layout": SMALL.replace("robot 1: pod (2, 2) -> station B\n", "")},
         r"with 1 robots, but it must be 5 x 7 with 2"),
        ("set_layout", {"layout": SMALL.replace("#.....#", "#....x#")}, r"unknown character 'x'"),
    ],
)
def test_drift_errors_leave_env_unchanged(method: str, kwargs: dict, match: str) -> None:
    env = Warehouse(layout=SMALL)
    before = env.layout, env.transition_table()
    with pytest.raises(ValueError, match=match):
        getattr(env, method)(**kwargs)
    assert env.layout == before[0]
    for now, then in zip(env.transition_table(), before[1]):
        np.testing.assert_array_equal(now, then)


def test_drifts_change_the_layout() -> None:
    env = Warehouse(layout=SMALL)
    env.leave_pod((3, 3))
    env.close_aisle([(3, 1), (3, 2)])
    env.add_congestion([(1, 4)])
    env.add_obstacle((2, 5))  # a congested cell may be closed too
    env.move_station("A", (0, 2))
    assert env.layout.splitlines()[:5] == ["##A####", "#..P~.#", "#.PP.=#", "#==P..#", "##B####"]
    assert env.goal == (0, 2)
    env.remove_obstacle((3, 3))
    env.remove_obstacle((1, 4))
    env.move_goal((4, 3))
    assert env.layout.splitlines()[:5] == ["#######", "#..P..#", "#.PP.=#", "#==...#", "##BA###"]
    env.set_layout(SMALL)
    assert env.layout.splitlines()[:5] == SMALL.splitlines()[1:6]
    clone = copy.deepcopy(env)
    clone.leave_pod((3, 3))
    assert env.grid[3, 3] == "." and clone.grid[3, 3] == "P"
    with pytest.raises(ValueError):
        env.grid[3, 3] = "P"


def test_drift_schedule_applies_warehouse_drifts() -> None:
    kind, args, _ = DRIFTS["aisle closed"]
    drifts = [{"at_timestep": 3, "kind": "leave_pod", "cell": [1, 6]},
              {"at_episode": 1, "kind": kind, **args}]
    env = DriftSchedule(gym.make(ENV_ID, robot=2), drifts)
    env.reset(seed=0)
    for action in (UP, LEFT, LEFT):  # (2, 8) -> (1, 8) -> (1, 7) -> (1, 6)
        env.step(action)
    assert env.unwrapped.grid[1, 6] == "."  # the pod would land on the robot: deferred to reset
    _, info = env.reset()
    assert [d["kind"] for d in info["drifts"]] == ["leave_pod", "close_aisle"]
    assert env.unwrapped.grid[1, 6] == "P" and (env.unwrapped.grid[8:12, 11] == "=").all()
    json.dumps(env.applied)
    remade = gym.make(env.spec)
    assert remade.unwrapped.layout == Warehouse(layout_file="warehouse").layout  # drifts wait for resets
    with pytest.raises(ValueError, match=r"drift 0 .*close_aisle: cell \(0, 0\) is '#'"):
        DriftSchedule(gym.make(ENV_ID), [{"at_episode": 0, "kind": "close_aisle", "cells": [[0, 0]]}])


# ---------------------------------------------------------------- rendering, checkers, registration
def test_render_modes() -> None:
    env = Warehouse(layout=SMALL, robot=0, render_mode="ansi")
    env.reset()
    env.step(LEFT)
    assert env.render().splitlines()[:3] == ["#####A#", "#.@...#", "#.1P.~#"]
    env = Warehouse(layout=SMALL, robot=1, render_mode="rgb_array")
    env.reset()
    image = env.render()
    assert image.shape == (60, 84, 3) and image.dtype == np.uint8
    assert tuple(image[2 * 12 + 6, 2 * 12 + 6]) == (60, 110, 230)  # robot 1 on its start
    assert tuple(image[1 * 12 + 6, 3 * 12 + 6]) == (220, 30, 30)  # robot 0 waits under its pod
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert Warehouse(layout=SMALL).render() is None


def test_render_image_draws_pods_stations_robots_and_routes() -> None:
    env = Warehouse(layout=SMALL)
    env.add_congestion([(3, 4)])
    env.close_aisle([(3, 1)])
    routes = {0: [(1, 3), env.cell_to_state((1, 4)), (1, 5)], 1: [(3, 2), (3, 3)]}
    image = env.render_image(routes=routes, cell_px=4)
    assert image.shape == (20, 28, 3)
    colour = {cell: tuple(image[4 * cell[0] + 2, 4 * cell[1] + 2]) for cell in np.ndindex(5, 7)}
    assert colour[(0, 0)] == (40, 40, 40) and colour[(0, 5)] == (0, 170, 0) and colour[(4, 2)] == (0, 170, 0)
    assert colour[(2, 3)] == (150, 105, 60)  # a pod
    assert colour[(3, 1)] == (120, 120, 120) and colour[(2, 5)] == (250, 200, 200)
    assert colour[(1, 3)] == (220, 30, 30) and colour[(2, 2)] == (60, 110, 230)  # robots on their pods
    assert colour[(1, 4)] == colour[(1, 5)] == (230, 166, 166)  # robot 0's route, a light red
    assert colour[(3, 2)] == colour[(3, 3)] == (176, 193, 233)  # robot 1's, a light blue
    assert colour[(3, 5)] == (235, 235, 235)
    with pytest.raises(ValueError, match=r"robot 2 is not in 0..1"):
        env.render_image(routes={2: []})
    with pytest.raises(ValueError, match=r"render_image routes: cell \(9, 9\) is outside"):
        env.render_image(routes={0: [(9, 9)]})


@pytest.mark.parametrize("task_in_state", [False, True])
@pytest.mark.parametrize("render_mode", [None, "ansi", "rgb_array"])
def test_env_checkers(task_in_state: bool, render_mode: str | None) -> None:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*alternative render modes")
        check_env(Warehouse(layout_file="warehouse", robot=3, task_in_state=task_in_state, render_mode=render_mode))
    sb3_check_env(Warehouse(layout_file="warehouse", robot=3, task_in_state=task_in_state, render_mode=render_mode))


def test_gym_make_and_one_env_per_robot() -> None:
    env = gym.make(ENV_ID, robot=1)
    assert env.spec.max_episode_steps == 10_000
    check_env(env.unwrapped)
    assert env.reset(seed=0)[0] == 8 * 18 + 4
    vec = TabularVecEnv(robot_env_fns(ENV_ID))
    assert vec.num_envs == 4 and vec.observation_space.n == 4 * 13 * 18
    assert vec.reset().tolist() == [k * 234 + r * 18 + c for k, (r, c) in enumerate([(6, 3), (8, 4), (2, 8), (3, 14)])]


# ---------------------------------------------------------------- learning: pre-training and drifts
@pytest.mark.parametrize("robot", range(4))
def test_pretrained_greedy_route_is_optimal(robot: int) -> None:
    table = table_and_start(Warehouse(layout_file="warehouse", robot=robot))
    q_star, v_star = value_iteration(*table[:3], gamma=GAMMA)
    for seed in SEEDS:
        q, _ = pretrained(robot, seed)
        assert route_return(q, table) == pytest.approx(v_star[table[3]], abs=1e-9)
        # every greedy action is one of value iteration's optimal actions
        path = greedy_path(table[0], table[2], q, table[3], 300)
        for s in path[:-1]:
            assert q_star[s, q[s].argmax()] == pytest.approx(q_star[s].max())


def detect(robot: int, drift: str, seed: int, rho: float, model: ModelArrays):
    table = table_and_start(drifted(robot, drift))
    return detect_drift_on_table(TransitionTable(*table), model, rho, 200_000, 10_000, 0.0,
                                 make_rng(np.random.SeedSequence([seed, robot, 7])))


@pytest.mark.parametrize("drift", DRIFTS)
def test_detector_finds_the_changed_pairs(drift: str) -> None:
    found_share = []
    for robot in DRIFTS[drift][2]:
        expected = expected_drift_pairs(robot, drift)
        assert expected, "every affected robot has changed pairs"
        for seed in SEEDS[:5]:
            _, model = pretrained(robot, seed)
            known = {pair for pair in expected if model.count[pair] > 0}
            assert known == expected  # pre-training's random walk took every one of them
            # with rho = 1 the detector spends its whole budget: it finds exactly the changed pairs
            full = detect(robot, drift, seed, 1.0, model)
            assert {(int(s), int(a)) for s, a in zip(*np.nonzero(full.drift))} == expected
            # with the default rho = 0.95 it stops early: no false pair, most of the changed ones
            early = detect(robot, drift, seed, 0.95, model)
            pairs = {(int(s), int(a)) for s, a in zip(*np.nonzero(early.drift))}
            assert pairs <= expected and early.reached and early.steps <= full.steps
            found_share.append(len(pairs) / len(expected))
    assert np.mean(found_share) >= 0.8, found_share


def episodes_and_steps_to_optimal(q: np.ndarray, model: ModelArrays, table: tuple, v_star: float, seed: int
                                  ) -> tuple[int, int, bool]:
    """Q-learning episode by episode (compiled core) until the greedy route is optimal, at most 1000
    episodes: (episodes, steps, reached); unreached runs count the steps spent, a lower bound."""
    rng = make_rng(np.random.SeedSequence([seed, 11]))
    steps = 0
    for episode in range(POST_EPSILONS.size):
        if route_is_optimal(q, table, v_star):
            return episode, steps, True
        steps += int(run_episodes(q, model, TransitionTable(*table), EPSILON_GREEDY, POST_EPSILONS[episode:episode + 1], ALPHA,
                                  GAMMA, 10_000, rng)[0])
    return len(POST_EPSILONS), steps, route_is_optimal(q, table, v_star)


def compare(drift: str) -> dict[str, dict[str, float]]:
    """Mean episodes and interaction steps (detector steps included) to an optimal route, per method."""
    runs: dict[str, list[tuple[int, int, bool]]] = {"without": [], "with": [], "incremental": []}
    for robot in DRIFTS[drift][2]:
        table = table_and_start(drifted(robot, drift))
        v_star = optimal_value(table)
        for seed in SEEDS:
            q_old, model_old = pretrained(robot, seed)
            assert not route_is_optimal(q_old, table, v_star)
            runs["without"].append(episodes_and_steps_to_optimal(np.zeros_like(q_old), empty_model(*q_old.shape),
                                                                 table, v_star, seed))
            runs["with"].append(episodes_and_steps_to_optimal(q_old.copy(), pretrained(robot, seed)[1], table,
                                                              v_star, seed))
            detection = detect(robot, drift, seed, 0.95, model_old)
            adaptation = adapt_q_table(q_old, model_old, detection, 12, GAMMA, 0.01, 10_000)
            episodes, steps, reached = episodes_and_steps_to_optimal(adaptation.q, adaptation.model, table, v_star,
                                                                     seed)
            runs["incremental"].append((episodes, steps + detection.steps, reached))
    return {
        method: {"episodes": float(np.mean([r[0] for r in rs])), "steps": float(np.mean([r[1] for r in rs])),
                 "unreached": sum(not r[2] for r in rs)}
        for method, rs in runs.items()
    }


@pytest.mark.parametrize("drift", DRIFTS)
def test_incremental_finds_the_new_optimal_routes_sooner(drift: str) -> None:
    result = compare(drift)
    inc = result["incremental"]
    ratios = {m: inc["steps"] / result[m]["steps"] for m in ("without", "with")}
    print(f"\n{drift}: " + "; ".join(
        f"{m}: {r['episodes']:.1f} episodes, {r['steps']:.0f} steps, {r['unreached']} unreached"
        for m, r in result.items()) + f"; step ratios incremental/direct {ratios}")
    assert inc["unreached"] == 0
    # steps to an optimal route, the detector's included; measured: 0.18-0.61 of RL without pi*_old,
    # 0.05-0.31 of RL with pi*_old (table in docs/warehouse.md)
    assert ratios["without"] < 0.75 and ratios["with"] < 0.45, result
    # episodes after the drift: measured 0-2.8 against at least 28
    assert inc["episodes"] < 0.25 * min(result["without"]["episodes"], result["with"]["episodes"]), result


def test_tabular_q_with_incremental_adapt_on_a_shared_table() -> None:
    """One TabularQ over a VecEnv of the four robots (task in the state) adapts to a pod left in an
    aisle during model.learn: the detector cycles through the robots, so every robot's block is swept."""
    kind, args, _ = DRIFTS["pod left in aisle"]
    fns = [lambda k=k: DriftSchedule(gym.make(ENV_ID, robot=k, task_in_state=True),
                                     [{"at_episode": 0, "kind": kind, **args}]) for k in range(4)]
    vec = TabularVecEnv(fns)
    shared = Warehouse(layout_file="warehouse", task_in_state=True)
    n = shared.rows * shared.cols
    model = TabularQ("TabularPolicy", vec, learning_rate=ALPHA, exploration_initial_eps=0.0,
                     exploration_final_eps=0.0, seed=0)
    arrays = model.env_model.arrays
    for robot in range(4):  # the pre-trained per-robot tables, placed in the robot's block
        q, one = pretrained(robot, 0)
        model.q_table[robot * n:(robot + 1) * n] = q
        for name, whole, part in zip(ModelArrays._fields, arrays, one):
            block = part.copy()
            if name == "successor":
                block[block >= 0] += robot * n
            whole[robot * n:(robot + 1) * n] = block
    callback = IncrementalAdapt.paper(detector_env=lambda: vec.get_attr("unwrapped", [0])[0].all_robots_copy())
    model.learn(2_000, callback=callback)
    assert len(callback.history) == 1
    record = callback.history[0]
    blocks = {s // n for s, _ in record["drift_pair_list"]}
    # the pod blocks every robot's entries into (7, 6), robot 3's too (its optimal route avoids it)
    assert blocks == set(range(4))
    drifted_shared = vec.get_attr("unwrapped", [0])[0]
    next_state, reward, terminal = drifted_shared.transition_table()
    for robot in range(4):
        table = (next_state, reward, terminal, drifted_shared.cell_to_state(drifted_shared.tasks[robot].pod, robot))
        assert route_is_optimal(model.q_table, table, optimal_value(table)), robot
