"""GridMaze, the table solvers and the registered mazes, checked on the real layouts."""

from __future__ import annotations

import copy
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from sb3_incrl.envs import (
    GridMaze,
    greedy_path,
    reachable_states,
    register_envs,
    shortest_path_lengths,
    value_iteration,
)
from sb3_incrl.envs.grid_maze import ACTION_NAMES, DOWN, LEFT, RIGHT, UP

SMALL = """\
#####
#S..#
#.#.#
#..G#
#####
"""


def _solve(env: GridMaze) -> tuple[int, np.ndarray]:
    """(shortest path length, reachable states) from the env's start."""
    next_state, _, terminal = env.transition_table()
    start = env.cell_to_state(env.start)
    return (
        shortest_path_lengths(next_state, terminal, start),
        reachable_states(next_state, start),
    )


def _free_reachable(env: GridMaze) -> set[tuple[int, int]]:
    _, reachable = _solve(env)
    free = ~env.walls.ravel()
    return {env.state_to_cell(s) for s in np.flatnonzero(free & reachable)}


# ---------------------------------------------------------------- facts of the paper's mazes
def test_maze22_facts() -> None:
    env = gym.make("sb3_incrl/Maze-v0").unwrapped
    assert (env.rows, env.cols) == (22, 22)
    assert env.start == (20, 1) and env.goal == (1, 19)
    length, reachable = _solve(env)
    assert length == 37
    before = _free_reachable(env)
    assert len(before) == int((~env.walls).sum()) == 261  # every free cell is reachable
    env.add_obstacle((13, 10))
    length, _ = _solve(env)
    assert length == 43
    assert before - _free_reachable(env) - {(13, 10)} == {(11, 9), (11, 10), (12, 10)}


def test_maze12_facts() -> None:
    env = gym.make("sb3_incrl/SimpleMaze-v0").unwrapped
    assert (env.rows, env.cols) == (12, 12)
    assert env.start == (10, 5) and env.goal == (9, 1)
    assert _solve(env)[0] == 7
    env.add_obstacle((7, 4))
    env.add_obstacle([8, 4])
    assert _solve(env)[0] == 11


def test_value_iteration_greedy_path_on_maze22() -> None:
    env = GridMaze(layout_file="maze22")
    next_state, reward, terminal = env.transition_table()
    q, v = value_iteration(next_state, reward, terminal, gamma=0.95)
    start = env.cell_to_state(env.start)
    path = greedy_path(next_state, terminal, q, start, max_len=1000)
    assert len(path) - 1 == 37
    assert path[-1] == env.cell_to_state(env.goal)
    actions = q.argmax(axis=1)[path[:-1]]
    rewards = reward[path[:-1], actions]
    assert v[start] == pytest.approx(np.sum(rewards * 0.95 ** np.arange(37)))
    assert v[start] == pytest.approx(100 * 0.95**36)
    np.testing.assert_array_equal(v, q.max(axis=1))


def test_table_solvers_edge_cases() -> None:
    env = GridMaze(layout=SMALL)
    next_state, reward, terminal = env.transition_table()
    start = env.cell_to_state(env.start)
    q, _ = value_iteration(next_state, reward, terminal, gamma=0.9)
    # Down and right both start a 4-step path: the tie goes to the first action, down.
    assert greedy_path(next_state, terminal, q, start, max_len=2) == [6, 11, 16]
    # A bumping policy (all Q equal -> action 0, up into the wall) stays put until max_len.
    assert greedy_path(next_state, terminal, np.zeros_like(q), start, max_len=3) == [6] * 4
    with pytest.raises(RuntimeError, match="did not converge in 2 sweeps"):
        value_iteration(next_state, reward, terminal, gamma=0.9, max_iterations=2)
    with pytest.raises(ValueError, match="gamma must be in"):
        value_iteration(next_state, reward, terminal, gamma=1.5)
    with pytest.raises(ValueError, match="start_state 25 is not a state in 0..24"):
        reachable_states(next_state, 25)
    with pytest.raises(ValueError, match="tables must share the shape"):
        value_iteration(next_state, reward[:-1], terminal, gamma=0.9)
    env.add_obstacle((1, 3))
    env.add_obstacle((3, 1))
    next_state, _, terminal = env.transition_table()
    with pytest.raises(ValueError, match="no terminal transition is reachable from state 6"):
        shortest_path_lengths(next_state, terminal, start)
    assert np.flatnonzero(reachable_states(next_state, start)).tolist() == [6, 7, 11]


# ---------------------------------------------------------------- step, reset and table
def test_step_semantics() -> None:
    env = GridMaze(layout=SMALL)
    with pytest.raises(ResetNeeded):
        env.step(RIGHT)
    obs, info = env.reset(seed=0)
    assert obs == env.cell_to_state((1, 1)) and info == {}
    assert env.step(UP) == (obs, -100.0, False, False, {})  # bump: stays
    assert env.step(np.int64(RIGHT)) == (7, 0.0, False, False, {})
    assert env.step(DOWN) == (7, -100.0, False, False, {})  # obstacle at (2, 2)
    env.step(RIGHT)
    env.step(DOWN)
    assert env.step(DOWN) == (env.cell_to_state(env.goal), 100.0, True, False, {})
    with pytest.raises(ValueError, match=r"action -1 is not in 0..3"):
        env.step(-1)
    assert ACTION_NAMES[LEFT] == "left"


def test_border_without_walls_bumps() -> None:
    env = GridMaze(layout="S.G\n", goal_reward=1.0, wall_reward=-1.0, step_reward=-0.01)
    env.reset()
    assert env.step(LEFT) == (0, -1.0, False, False, {})
    assert env.step(UP) == (0, -1.0, False, False, {})
    assert env.step(RIGHT) == (1, -0.01, False, False, {})
    assert env.step(RIGHT) == (2, 1.0, True, False, {})


def test_transition_table_absorbing_and_copied() -> None:
    env = GridMaze(layout=SMALL)
    next_state, reward, terminal = env.transition_table()
    assert next_state.dtype == np.int64 and reward.dtype == np.float64
    assert terminal.dtype == np.bool_ and next_state.shape == (25, 4)
    for cell in [env.goal, (0, 0), (2, 2)]:
        s = env.cell_to_state(cell)
        assert (next_state[s] == s).all() and (reward[s] == 0).all() and terminal[s].all()
    next_state[:] = 0
    assert env.transition_table()[0][6, RIGHT] == 7


def test_layout_round_trip_and_comments(tmp_path) -> None:
    env = GridMaze(layout_file="maze22")
    assert GridMaze(layout=env.layout).layout == env.layout
    env.add_obstacle((13, 10))
    assert env.layout.splitlines()[13][10] == "#"
    assert GridMaze(layout=env.layout).walls[13, 10]
    path = tmp_path / "small.txt"
    path.write_text("# a comment\n\n" + SMALL)
    from_file = GridMaze(layout_file=path)
    assert from_file.layout == SMALL
    assert GridMaze(layout_file=str(path)).layout == SMALL


def test_walls_are_read_only() -> None:
    env = GridMaze(layout=SMALL)
    with pytest.raises(ValueError):
        env.walls[1, 2] = True


@pytest.mark.parametrize(
    ("layout", "match"),
    [
        ("#####\n#S.G\n#####\n", r"line 2 has 4 columns, expected 5 like line 1"),
        ("# comment\n#S.x#\n#..G#\n", r"line 2, column 4: unknown character 'x' at cell \(0, 3\)"),
        ("#S.S#\n#..G#\n", r"exactly one 'S' \(start\) is required, found 2 "
         r"\(at line 1 column 2, line 1 column 4\)"),
        ("#S..#\n#...#\n", r"exactly one 'G' \(goal\) is required, found 0"),
        ("# only a comment\n\n", "no grid rows"),
    ],
)
def test_bad_layouts(layout: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        GridMaze(layout=layout)


def test_bad_constructor_arguments() -> None:
    with pytest.raises(ValueError, match="exactly one of layout"):
        GridMaze()
    with pytest.raises(ValueError, match="exactly one of layout"):
        GridMaze(layout=SMALL, layout_file="maze12")
    with pytest.raises(ValueError, match=r"'nomaze' is neither a file nor a packaged layout.*"
                                         r"\['maze12', 'maze22', 'warehouse'\]"):
        GridMaze(layout_file="nomaze")
    with pytest.raises(ValueError, match="render_mode 'human' is not supported"):
        GridMaze(layout=SMALL, render_mode="human")


@pytest.mark.parametrize(
    ("method", "arg", "match"),
    [
        ("add_obstacle", (5, 1), r"cell \(5, 1\) is outside the grid; rows 0..4, cols 0..4"),
        ("add_obstacle", (2, 2), r"cell \(2, 2\) is already a wall"),
        ("add_obstacle", (1, 1), r"cell \(1, 1\) is the start"),
        ("add_obstacle", [3, 3], r"cell \(3, 3\) is the goal"),
        ("add_obstacle", (1,), r"cell must be \(row, col\), two ints; got \(1,\)"),
        ("add_obstacle", (1.0, 2), r"two ints"),
        ("add_obstacle", 7, r"two ints; got 7"),
        ("remove_obstacle", (-1, 0), r"cell \(-1, 0\) is outside the grid"),
        ("remove_obstacle", (1, 2), r"cell \(1, 2\) is not a wall"),
        ("remove_obstacle", (0, 2), r"cell \(0, 2\) is on the outer edge.*rows 1..3 and cols 1..3"),
        ("remove_obstacle", (2, 4), r"cell \(2, 4\) is on the outer edge"),
        ("move_goal", (1, 5), r"cell \(1, 5\) is outside the grid"),
        ("move_goal", (2, 2), r"cell \(2, 2\) is a wall"),
        ("move_goal", (1, 1), r"cell \(1, 1\) is the start"),
        ("set_layout", "#S.G#\n", r"new layout is 1 x 5, but it must be 5 x 5"),
        ("set_layout", SMALL.replace("G", "?"), r"unknown character '\?'"),
    ],
)
def test_drift_errors_leave_env_unchanged(method: str, arg, match: str) -> None:
    env = GridMaze(layout=SMALL)
    before = env.layout, env.transition_table()
    with pytest.raises(ValueError, match=match):
        getattr(env, method)(arg)
    assert env.layout == before[0]
    for now, then in zip(env.transition_table(), before[1]):
        np.testing.assert_array_equal(now, then)


def test_drifts_change_dynamics() -> None:
    env = GridMaze(layout=SMALL)
    env.remove_obstacle((2, 2))
    assert _solve(env)[0] == 4
    env.move_goal((1, 3))
    assert env.goal == (1, 3) and _solve(env)[0] == 2
    assert env.layout.splitlines()[3] == "#...#"  # old goal is free
    env.set_layout(SMALL)
    assert env.layout == SMALL
    maze = GridMaze(layout_file="maze12")
    maze.add_obstacle((7, 4))
    maze.set_layout(layout_file="maze12")
    assert not maze.walls[7, 4]


def test_deepcopy_is_independent() -> None:
    env = GridMaze(layout=SMALL)
    env.reset()
    clone = copy.deepcopy(env)
    clone.add_obstacle((1, 2))
    clone.step(RIGHT)
    assert env.layout == SMALL and not env.walls[1, 2]
    assert env.step(RIGHT)[0] == 7  # the original still moves, the clone bumped
    assert clone.layout != SMALL


# ---------------------------------------------------------------- rendering
def test_render_modes() -> None:
    env = GridMaze(layout=SMALL, render_mode="ansi")
    env.reset()
    text = env.render()
    assert text.splitlines()[1] == "#A..#" and "S" not in text
    env = GridMaze(layout=SMALL, render_mode="rgb_array")
    env.reset()
    image = env.render()
    assert image.shape == (60, 60, 3) and image.dtype == np.uint8
    assert tuple(image[18, 18]) == (220, 30, 30)  # agent on the start cell
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert GridMaze(layout=SMALL).render() is None


def test_render_image_draws_path() -> None:
    env = GridMaze(layout=SMALL)
    plain = env.render_image(cell_px=4)
    assert plain.shape == (20, 20, 3) and plain.dtype == np.uint8
    image = env.render_image(path=[(1, 1), (1, 2), env.cell_to_state((1, 3))], cell_px=4)
    path_color = (255, 165, 0)
    assert tuple(image[4 * 1 + 2, 4 * 2 + 2]) == path_color
    assert tuple(image[4 * 1 + 2, 4 * 3 + 2]) == path_color
    assert tuple(image[4 * 1 + 2, 4 * 1 + 2]) != path_color  # start keeps its own color
    assert tuple(image[4 * 2 + 2, 4 * 1 + 2]) == tuple(plain[4 * 2 + 2, 4 * 1 + 2])
    assert tuple(image[0, 0]) == (40, 40, 40) and tuple(image[14, 14]) == (0, 170, 0)
    with pytest.raises(ValueError, match=r"render_image path: cell \(9, 9\) is outside"):
        env.render_image(path=[(9, 9)])
    with pytest.raises(ValueError, match="cell_px must be an int >= 1"):
        env.render_image(cell_px=0)


# ---------------------------------------------------------------- checkers and registration
@pytest.mark.parametrize("layout_file", ["maze22", "maze12"])
@pytest.mark.parametrize("render_mode", [None, "ansi", "rgb_array"])
def test_env_checkers(layout_file: str, render_mode: str | None) -> None:
    with warnings.catch_warnings():
        # Only raised because a bare instance has no spec to re-make other render modes.
        warnings.filterwarnings("ignore", message=".*alternative render modes")
        check_env(GridMaze(layout_file=layout_file, render_mode=render_mode))
    sb3_check_env(GridMaze(layout_file=layout_file, render_mode=render_mode))


@pytest.mark.parametrize("env_id", ["sb3_incrl/Maze-v0", "sb3_incrl/SimpleMaze-v0"])
def test_gym_make(env_id: str) -> None:
    env = gym.make(env_id, render_mode="ansi")
    assert env.spec.max_episode_steps == 10_000
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=1)
    assert obs == env.unwrapped.cell_to_state(env.unwrapped.start)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium warns when an id is registered twice
        register_envs()
    assert env_id in gym.registry


@pytest.mark.slow
def test_module_prefix_make_in_fresh_interpreter() -> None:
    """gymnasium >= 1.0 loads no plugins: the 'module:' prefix imports what registers the ids."""
    code = (
        "import gymnasium as gym\n"
        "env = gym.make('sb3_incrl:sb3_incrl/Maze-v0')\n"
        "print(env.reset()[0], env.unwrapped.goal)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[0] == "441 (1, 19)"
