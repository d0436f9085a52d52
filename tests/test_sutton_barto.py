"""Sutton & Barto's blocking and shortcut mazes: the book's layouts, change times, rewards and optimal routes."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_incrl.envs import greedy_path, value_iteration
from sb3_incrl.envs.grid_maze import DOWN
from sb3_incrl.envs.sutton_barto import CHANGE_AT, LAYOUTS, make_maze
from sb3_incrl.experiments.problems import PROBLEMS

GAMMA = 0.95


def _route_length(env) -> int:
    next_state, reward, terminal = env.transition_table()
    q, v = value_iteration(next_state, reward, terminal, GAMMA)
    start = env.cell_to_state(env.start)
    path = greedy_path(next_state, terminal, q, start, 100)
    assert v[start] == pytest.approx(GAMMA ** (len(path) - 2))  # +1 at the goal, 0 on the way
    return len(path) - 1


@pytest.mark.parametrize("maze, env_id, before, after", [
    ("blocking", "sb3_incrl/BlockingMaze-v0", 10, 16),  # the right gap closes: round the left end
    ("shortcut", "sb3_incrl/ShortcutMaze-v0", 16, 10),  # the right end opens: a shortcut
])
def test_optimal_routes_before_and_after_the_change(maze: str, env_id: str, before: int, after: int) -> None:
    env = gym.make(env_id).unwrapped
    assert (env.rows, env.cols, env.start, env.goal) == (6, 9, (5, 3), (0, 8))
    assert _route_length(env) == before
    changed = gym.make(env_id, scheduled=True)
    changed.reset(seed=0)
    assert env.layout == LAYOUTS[maze][0]
    for t in range(1, CHANGE_AT[maze] + 1):
        _, reward, terminated, _, info = changed.step(DOWN)  # bumps into the border: 0, stays at the start
        assert reward == 0.0 and not terminated
        assert ("drift" in info) == (t == CHANGE_AT[maze])  # the book's change time
    assert changed.unwrapped.layout == LAYOUTS[maze][1] and _route_length(changed.unwrapped) == after


def test_the_book_rewards_and_the_papers_on_request() -> None:
    env = make_maze("blocking")
    next_state, reward, terminal = env.transition_table()
    assert sorted(np.unique(reward[~env.walls.ravel()])) == [0.0, 1.0]
    paper = make_maze("blocking", goal_reward=100.0, wall_reward=-100.0)
    assert sorted(np.unique(paper.transition_table()[1][~paper.walls.ravel()])) == [-100.0, 0.0, 100.0]
    with pytest.raises(ValueError, match="maze 'blocked' is unknown; allowed: \\['blocking', 'shortcut'\\]"):
        make_maze("blocked")


def test_the_shortcut_leaves_the_old_route_unchanged_the_blocking_drift_cuts_it() -> None:
    """Why the shortcut is hard: no pair of the old optimal route changes, so following it shows nothing."""
    for name, cut in (("shortcut-maze", False), ("blocking-maze", True), ("shortcut-maze-book", False),
                      ("blocking-maze-book", True)):
        old, new = PROBLEMS[name].tables(False, GAMMA), PROBLEMS[name].tables(True, GAMMA)
        q, _ = value_iteration(old.next_state, old.reward, old.terminal, GAMMA)
        route = greedy_path(old.next_state, old.terminal, q, old.start, 100)
        pairs = [(s, int(q[s].argmax())) for s in route[:-1]]
        changed = [p for p in pairs if old.next_state[p] != new.next_state[p] or old.terminal[p] != new.terminal[p]]
        assert bool(changed) == cut, (name, changed)
        assert (old.optimal_steps, new.optimal_steps) == ((10, 16) if cut else (16, 10))
