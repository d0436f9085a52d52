"""The paper's environments (installed as ``sb3_incrl.envs``); importing it registers them."""

from __future__ import annotations

import gymnasium

from sb3_incrl.envs.drift import DriftSchedule
from sb3_incrl.envs.grid_maze import GridMaze
from sb3_incrl.envs.tables import (
    greedy_path,
    reachable_states,
    shortest_path_lengths,
    value_iteration,
)

__all__ = [
    "DriftSchedule",
    "GridMaze",
    "greedy_path",
    "reachable_states",
    "register_envs",
    "shortest_path_lengths",
    "value_iteration",
]

_ENTRY_POINT = "sb3_incrl.envs.grid_maze:GridMaze"
# id -> packaged layout; 10_000 steps per episode bounds the random walks of early learning.
_MAZES = {"sb3_incrl/Maze-v0": "maze22", "sb3_incrl/SimpleMaze-v0": "maze12"}


def register_envs() -> None:
    """Register the mazes with gymnasium; ids already registered are left alone."""
    for env_id, layout_file in _MAZES.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point=_ENTRY_POINT,
                kwargs={"layout_file": layout_file},
                max_episode_steps=10_000,
            )


register_envs()
