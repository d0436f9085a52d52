"""The paper's environments (installed as ``sb3_incrl.envs``); importing it registers them."""

from __future__ import annotations

import gymnasium
from sb3_incrl.envs import loca, sutton_barto
from sb3_incrl.envs.drift import DriftSchedule
from sb3_incrl.envs.grid_maze import GridMaze
from sb3_incrl.envs.tables import (
    greedy_path,
    reachable_states,
    shortest_path_lengths,
    value_iteration,
)
from sb3_incrl.envs.warehouse import Warehouse, robot_env_fns

__all__ = [
    "DriftSchedule",
    "GridMaze",
    "greedy_path",
    "reachable_states",
    "register_envs",
    "robot_env_fns",
    "shortest_path_lengths",
    "value_iteration",
    "Warehouse",
]

_ENTRY_POINT = "sb3_incrl.envs.grid_maze:GridMaze"
# id -> packaged layout; 10_000 steps per episode bounds the random walks of early learning.
_MAZES = {"sb3_incrl/Maze-v0": "maze22", "sb3_incrl/SimpleMaze-v0": "maze12"}
_WAREHOUSES = {"sb3_incrl/Warehouse-v0": "warehouse"}
#: generated large worlds (envs/large.py): kwargs size, seed, kind; routes reach ~2000 steps at size 1000
_LARGE = {"sb3_incrl/LargeGrid-v0": "sb3_incrl.envs.large:LargeGrid"}


def register_envs() -> None:
    """Register the project's envs (mazes, warehouse, LoCA); ids already registered are left alone."""
    entries = [(env_id, layout, _ENTRY_POINT) for env_id, layout in _MAZES.items()]
    entries += [(env_id, layout, "sb3_incrl.envs.warehouse:Warehouse") for env_id, layout in _WAREHOUSES.items()]
    for env_id, entry_point in _LARGE.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point, max_episode_steps=100_000)
    for env_id, layout_file, entry_point in entries:
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point=entry_point,
                kwargs={"layout_file": layout_file},
                max_episode_steps=10_000,
            )
    sutton_barto.register()
    loca.register()


register_envs()
