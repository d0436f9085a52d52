"""DriftSchedule: when drifts apply, what they report, and what is refused up front."""

from __future__ import annotations

import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
import yaml
from gymnasium.envs.registration import EnvSpec
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from sb3_incrl.envs import DriftSchedule, GridMaze, shortest_path_lengths  # registers the mazes
from sb3_incrl.envs.grid_maze import DOWN, LEFT, RIGHT, UP

SMALL = """\
#####
#S..#
#...#
#..G#
#####
"""
START = 6  # cell (1, 1)


def _small(drifts: list[dict]) -> DriftSchedule:
    return DriftSchedule(GridMaze(layout=SMALL), drifts)


def _shortest(env: gym.Env) -> int:
    maze = env.unwrapped
    next_state, _, terminal = maze.transition_table()
    return shortest_path_lengths(next_state, terminal, maze.cell_to_state(maze.start))


def test_episode_drift_applies_exactly_at_episode_k() -> None:
    env = _small([{"at_episode": 2, "kind": "add_obstacle", "cell": [1, 2]}])
    for _ in range(2):
        _, info = env.reset()
        assert "drift" not in info
        assert env.step(RIGHT)[:2] == (7, 0.0)
    _, info = env.reset()
    assert info["drift"] == {
        "at_episode": 2, "kind": "add_obstacle", "cell": [1, 2], "episode": 2, "timestep": 2
    }
    assert info["drifts"] == [info["drift"]]
    assert env.step(RIGHT)[:2] == (START, -100.0)  # the new obstacle bounces the agent
    assert env.applied == [info["drift"]]
    assert "drift" not in env.reset()[1]  # reported once


def test_episode_zero_applies_before_first_episode() -> None:
    env = _small([{"at_episode": 0, "kind": "move_goal", "cell": (1, 2)}])
    _, info = env.reset()
    assert info["drift"]["episode"] == 0 and env.unwrapped.goal == (1, 2)
    assert env.step(RIGHT)[1:3] == (100.0, True)


def test_timestep_drift_applies_right_after_step() -> None:
    env = _small([{"at_timestep": 3, "kind": "add_obstacle", "cell": [2, 2]}])
    env.reset()
    assert "drift" not in env.step(DOWN)[4]  # to (2, 1)
    assert "drift" not in env.step(UP)[4]  # back to (1, 1)
    info = env.step(RIGHT)[4]  # to (1, 2): the third step
    assert info["drift"] == {
        "at_timestep": 3, "kind": "add_obstacle", "cell": [2, 2], "episode": 0, "timestep": 3
    }
    assert env.step(DOWN)[:2] == (7, -100.0)
    assert (env.episode, env.timestep) == (0, 4)


def test_timesteps_count_over_episodes_and_simultaneous_drifts() -> None:
    env = _small([
        {"at_timestep": 5, "kind": "add_obstacle", "cell": [2, 2]},
        {"at_timestep": 5, "kind": "move_goal", "cell": [1, 3]},
    ])
    for _ in range(2):
        env.reset()
        env.step(UP)
        env.step(UP)
    env.reset()
    assert env.applied == []
    info = env.step(LEFT)[4]
    assert [d["kind"] for d in info["drifts"]] == ["add_obstacle", "move_goal"]
    assert info["drift"] == info["drifts"][-1] == env.applied[-1]
    assert all((d["episode"], d["timestep"]) == (2, 5) for d in env.applied)


def test_timestep_drift_on_agent_cell_is_deferred_to_reset() -> None:
    env = _small([
        {"at_timestep": 2, "kind": "add_obstacle", "cell": [1, 2]},
        {"at_timestep": 3, "kind": "move_goal", "cell": [2, 3]},  # waits for the first
    ])
    env.reset()
    env.step(RIGHT)  # to (1, 2)
    info = env.step(UP)[4]  # bump, still on (1, 2) when the drift is due
    assert "drift" not in info and env.applied == []
    assert not env.unwrapped.walls[1, 2]
    assert "drift" not in env.step(LEFT)[4]  # deferred to the reset, not retried
    assert env.step(RIGHT)[:2] == (7, 0.0)
    _, info = env.reset()
    assert [d["kind"] for d in info["drifts"]] == ["add_obstacle", "move_goal"]
    assert info["drifts"][0]["episode"] == 1 and info["drifts"][0]["timestep"] == 4
    assert env.step(RIGHT)[:2] == (START, -100.0)
    assert env.unwrapped.goal == (2, 3)


def test_episode_drift_waits_for_reset_behind_timestep_drift() -> None:
    env = _small([
        {"at_timestep": 1, "kind": "add_obstacle", "cell": [2, 2]},
        {"at_episode": 0, "kind": "add_obstacle", "cell": [1, 3]},
    ])
    env.reset()
    info = env.step(UP)[4]
    assert [d["kind"] for d in info["drifts"]] == ["add_obstacle"]
    assert not env.unwrapped.walls[1, 3]  # episode drifts never apply mid-episode
    _, info = env.reset()
    assert info["drift"]["cell"] == [1, 3] and info["drift"]["episode"] == 1


def test_applied_is_json_and_yaml_config_works() -> None:
    config = yaml.safe_load(
        """
        drifts:
          - {at_episode: 1, kind: add_obstacle, cell: [13, 10]}
          - {at_episode: 2, kind: remove_obstacle, cell: [13, 10]}
        """
    )
    env = DriftSchedule(gym.make("sb3_incrl/Maze-v0"), config["drifts"])
    lengths = []
    for _ in range(3):
        env.reset()
        lengths.append(_shortest(env))
    assert lengths == [37, 43, 37]
    assert json.loads(json.dumps(env.applied)) == env.applied
    numpy_cells = _small([{"at_episode": np.int64(0), "kind": "add_obstacle",
                           "cell": np.array([2, 2])}])
    numpy_cells.reset()
    assert json.loads(json.dumps(numpy_cells.applied))[0]["cell"] == [2, 2]


def test_set_layout_drifts() -> None:
    maze12 = GridMaze(layout_file="maze12").layout
    blocked = GridMaze(layout=maze12)
    blocked.add_obstacle((7, 4))
    blocked.add_obstacle((8, 4))
    env = DriftSchedule(gym.make("sb3_incrl/SimpleMaze-v0"), [
        {"at_episode": 1, "kind": "set_layout", "layout": blocked.layout},
        {"at_episode": 2, "kind": "set_layout", "layout_file": "maze12"},
    ])
    lengths = []
    for _ in range(3):
        env.reset()
        lengths.append(_shortest(env))
    assert lengths == [7, 11, 7]


def test_construction_does_not_touch_env() -> None:
    env = _small([{"at_episode": 3, "kind": "add_obstacle", "cell": [2, 2]}])
    assert env.unwrapped.layout == SMALL and env.applied == []


@pytest.mark.parametrize(
    ("drifts", "match"),
    [
        ([{"at_episode": 1, "kind": "teleport", "cell": [1, 2]}],
         r"drift 0 .*unknown kind 'teleport'; this env allows \['add_obstacle', "
         r"'remove_obstacle', 'move_goal', 'set_layout', 'set_slip', 'add_hole', 'add_door'\]"),
        ([{"at_episode": 1, "cell": [1, 2]}], r"drift 0 .*unknown kind None"),
        ([{"at_episode": 1, "at_timestep": 3, "kind": "add_obstacle", "cell": [1, 2]}],
         r"drift 0 .*exactly one of at_episode or at_timestep, got \['at_episode', "
         r"'at_timestep'\]"),
        ([{"kind": "add_obstacle", "cell": [1, 2]}], r"exactly one of .* got neither"),
        ([{"at_episode": -1, "kind": "add_obstacle", "cell": [1, 2]}],
         r"at_episode must be a non-negative int, got -1"),
        ([{"at_timestep": 2.5, "kind": "add_obstacle", "cell": [1, 2]}],
         r"at_timestep must be a non-negative int, got 2.5"),
        ([{"at_episode": True, "kind": "add_obstacle", "cell": [1, 2]}],
         r"at_episode must be a non-negative int, got True"),
        ([{"at_episode": 1, "kind": "add_obstacle", "cell": [1, 2]},
          {"at_episode": 2, "kind": "add_obstacle", "cell": [1, 2]}],
         r"drift 1 .*cell \(1, 2\) is already a wall"),
        ([{"at_episode": 1, "kind": "add_obstacle", "cell": [7, 2]}],
         r"drift 0 .*cell \(7, 2\) is outside the grid"),
        ([{"at_episode": 1, "kind": "add_obstacle", "cel": [1, 2]}],
         r"drift 0 .*unexpected keyword argument 'cel'"),
        ([{"at_episode": 5, "kind": "add_obstacle", "cell": [1, 2]},
          {"at_episode": 3, "kind": "add_obstacle", "cell": [2, 2]}],
         r"drift 1 \(at_episode=3\) is listed after drift 0 \(at_episode=5\)"),
        ([[1, "add_obstacle"]], r"drift 0: must be a mapping"),
        ({"at_episode": 1, "kind": "add_obstacle", "cell": [1, 2]},
         r"drifts must be a list of mappings, got dict"),
    ],
)
def test_bad_schedules_fail_at_construction(drifts, match: str) -> None:
    maze = GridMaze(layout=SMALL)
    with pytest.raises(ValueError, match=match):
        DriftSchedule(maze, drifts)
    assert maze.layout == SMALL


def test_env_without_drift_kinds() -> None:
    with pytest.raises(ValueError, match=r"unknown kind 'add_obstacle'; this env allows \[\]"):
        DriftSchedule(gym.make("CartPole-v1"), [{"at_episode": 1, "kind": "add_obstacle"}])


@pytest.mark.parametrize(
    ("env_id", "layout_file", "cell"),
    [("sb3_incrl/Maze-v0", "maze22", [13, 10]), ("sb3_incrl/SimpleMaze-v0", "maze12", [7, 4])],
)
def test_checkers_pass_with_wrapper(env_id: str, layout_file: str, cell: list[int]) -> None:
    drifts = [
        {"at_episode": 0, "kind": "add_obstacle", "cell": cell},
        {"at_episode": 2, "kind": "remove_obstacle", "cell": cell},
    ]
    with warnings.catch_warnings():
        # Expected notices: check_env prefers raw envs, and bare instances have no spec.
        warnings.filterwarnings("ignore", message=".*different from the unwrapped")
        warnings.filterwarnings("ignore", message=".*alternative render modes")
        for render_mode in (None, "ansi", "rgb_array"):
            check_env(DriftSchedule(GridMaze(layout_file=layout_file, render_mode=render_mode),
                                    drifts))
        sb3_check_env(DriftSchedule(GridMaze(layout_file=layout_file), drifts))
        made = DriftSchedule(gym.make(env_id, render_mode="ansi"), drifts)
        check_env(made)
        sb3_check_env(made)


def test_schedule_is_recorded_in_spec() -> None:
    drifts = [{"at_episode": 1, "kind": "add_obstacle", "cell": (13, 10)}]
    env = DriftSchedule(gym.make("sb3_incrl/Maze-v0"), drifts)
    remade = gym.make(EnvSpec.from_json(env.spec.to_json()))  # the spec survives JSON
    assert isinstance(remade, DriftSchedule)
    assert remade.drifts == [{"at_episode": 1, "kind": "add_obstacle", "cell": [13, 10]}]
