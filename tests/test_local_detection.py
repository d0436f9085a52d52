"""The online and local (directed) detectors on small tables traced by hand, and on Maze-v0."""

from __future__ import annotations

import os

import numpy as np
import pytest

from sb3_incrl.core.local_detection import detect_local, detect_local_on_table, detect_online
from sb3_incrl.core.model import ModelArrays, empty_model, scratch_model, untouched_zeros
from sb3_incrl.envs import GridMaze
from sb3_incrl.envs.large import model_of_table

from conftest import drifted_env, pretrained, table_of
from sb3_incrl.core.table import transition_table

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
#: a corridor on top, a loop below; the goal ends the top corridor
LOOP = """\
#######
#S...G#
#.###.#
#.....#
#######
"""


def cell(row: int, col: int) -> int:
    return row * 7 + col


@pytest.fixture()
def loop_world():
    """The recorded model of every pair of LOOP, and the env after an obstacle closes (1, 3)."""
    env = GridMaze(layout=LOOP)
    model = model_of_table(transition_table(*env.transition_table(), env.cell_to_state(env.start)))
    env.add_obstacle((1, 3))
    return env, model


def test_model_of_table_records_every_pair_the_agent_can_act_in(loop_world) -> None:
    _, model = loop_world
    acting = {cell(1, c) for c in range(1, 5)} | {cell(2, 1), cell(2, 5)} | {cell(3, c) for c in range(1, 6)}
    assert set(np.flatnonzero(model.count.any(axis=1))) == acting  # not the goal, not the walls
    assert model.count[cell(1, 4), RIGHT] == 1 and model.successor_terminal[cell(1, 4), RIGHT, 0]
    assert model.reward_sum[cell(1, 1), UP] == -100.0 and model.successor[cell(1, 1), DOWN, 0] == cell(2, 1)


def test_local_detector_on_a_table_covers_the_reachable_neighbourhood(loop_world) -> None:
    env, model = loop_world
    table = transition_table(*env.transition_table(), env.cell_to_state(env.start))
    # The learner bumped into the new obstacle going right from (1, 2).
    found = detect_local_on_table(table, model, np.array([cell(1, 2)]), radius=1)
    # Traced by hand: at (1, 2) up, down (bumps), left; at (1, 1) up, down to (2, 1), back up,
    # left (bump), right to (1, 2); right (the drift), which adds the ball around (1, 3), the
    # cell that changed. (1, 3) and (1, 4) are sealed off (behind the obstacle and the goal).
    assert found.steps == 9 and found.episodes == 1 and found.reached
    assert set(map(tuple, np.argwhere(found.drift))) == {(cell(1, 2), RIGHT)}
    assert sorted(found.region.tolist()) == [cell(1, 1), cell(1, 2), cell(1, 3), cell(1, 4)]
    assert (found.n_sum, found.covered) == (16, 8)  # the pairs of (1, 3) and (1, 4) cannot be taken any more
    assert found.taken.tolist()[:3] == [cell(1, 2) * 4 + UP, cell(1, 2) * 4 + DOWN, cell(1, 2) * 4 + LEFT]
    assert found.observed.successor[cell(1, 2), RIGHT, 0] == cell(1, 2)  # the bounce is the newest model


def test_local_detector_in_a_gym_env_walks_from_the_reset_state(loop_world) -> None:
    env, model = loop_world
    found = detect_local(env, model, np.array([cell(1, 2)]), radius=1, seed=0)
    # From the start (1, 1): up, down, up, left, right; at (1, 2) up, down, left; right, right (the drift).
    assert found.steps == 10 and found.reached
    assert set(map(tuple, np.argwhere(found.drift))) == {(cell(1, 2), RIGHT)}
    assert (found.n_sum, found.covered) == (16, 8)


def test_local_detector_stops_at_its_budget(loop_world) -> None:
    env, model = loop_world
    table = transition_table(*env.transition_table(), env.cell_to_state(env.start))
    found = detect_local_on_table(table, model, np.array([cell(1, 2)]), radius=1, max_steps=4)
    assert found.steps == 4 and not found.reached and not found.drift.any()


ROOM = """\
#######
#S....#
#.....#
#....G#
#######
"""


def test_local_detector_follows_drift_pairs_beyond_its_radius() -> None:
    """Two new obstacles side by side: each drift pair found widens the neighbourhood around it."""
    env = GridMaze(layout=ROOM)
    model = model_of_table(transition_table(*env.transition_table(), env.cell_to_state(env.start)))
    env.add_obstacle((2, 2))
    env.add_obstacle((2, 3))
    table = transition_table(*env.transition_table(), env.cell_to_state(env.start))
    found = detect_local_on_table(table, model, np.array([cell(2, 1)]), radius=1)
    into_obstacles = {(cell(2, 1), RIGHT), (cell(1, 2), DOWN), (cell(3, 2), UP),
                      (cell(1, 3), DOWN), (cell(3, 3), UP), (cell(2, 4), LEFT)}
    assert set(map(tuple, np.argwhere(found.drift))) == into_obstacles  # radius 1 alone reaches only the first
    assert found.reached and (found.n_sum, found.covered) == (52, 44)  # all but the obstacles' 8 pairs
    assert cell(1, 5) not in found.region.tolist()  # nor did it cover more than it needed
    assert found.steps == 57  # deterministic: no random numbers in the directed detector


def test_online_detector_takes_the_learners_step_as_the_drift_pair(loop_world) -> None:
    _, model = loop_world
    found = detect_online(model, cell(1, 2), RIGHT, -100.0, cell(1, 2), False)
    assert set(map(tuple, np.argwhere(found.drift))) == {(cell(1, 2), RIGHT)}
    assert (found.steps, found.covered, found.n_sum, found.taken.tolist()) == (0, 1, 1, [cell(1, 2) * 4 + RIGHT])
    assert found.observed.count.sum() == 1 and found.observed.reward_sum[cell(1, 2), RIGHT] == -100.0
    unchanged = detect_online(model, cell(1, 1), UP, -100.0, cell(1, 1), False)
    assert not unchanged.drift.any()


def test_bad_input_is_named() -> None:
    model = model_of_table(transition_table(*GridMaze(layout=LOOP).transition_table(), cell(1, 1)))
    with pytest.raises(ValueError, match="a=7"):
        detect_online(model, 8, 7, 0.0, 8, False)
    table = transition_table(*GridMaze(layout=LOOP).transition_table(), cell(1, 1))
    with pytest.raises(ValueError, match="radius"):
        detect_local_on_table(table, model, np.array([8]), radius=-1)
    with pytest.raises(ValueError, match="trigger_states"):
        detect_local_on_table(table, model, np.array([99]))


def test_local_detector_finds_the_papers_drift_on_maze_v0_in_a_few_steps() -> None:
    """The paper's detector needs ~28k steps here; the local one, started where the learner bumped, under 100."""
    _, model = pretrained("sb3_incrl/Maze-v0")
    table = transition_table(*table_of(drifted_env("sb3_incrl/Maze-v0")))
    found = detect_local_on_table(table, model, np.array([13 * 22 + 11]), radius=3)
    assert set(map(tuple, np.argwhere(found.drift))) == {(13 * 22 + 11, LEFT), (14 * 22 + 10, UP)}
    assert found.reached and found.steps == 81


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_scratch_arrays_are_zeros_private_to_a_forked_child_and_equal_an_empty_model() -> None:
    scratch, empty = scratch_model(50_000, 4, 1), empty_model(50_000, 4, 1)
    for name, a, b in zip(ModelArrays._fields, scratch, empty):
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), name
    marks = untouched_zeros(200_000, np.int64)  # 1.6 MB: a mapping, not np.zeros
    assert marks.base is not None and marks.flags.writeable and not marks.any()
    assert untouched_zeros(10, np.bool_).base is None  # below UNTOUCHED_MIN_BYTES: np.zeros
    child = os.fork()
    if child == 0:  # the child writes, then leaves without running the parent's cleanup
        marks[:] = 7
        scratch.count[:] = 7
        os._exit(0)
    _, status = os.waitpid(child, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    assert not marks.any() and not scratch.count.any()
