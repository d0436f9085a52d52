"""Sutton & Barto's blocking maze and shortcut maze (Reinforcement Learning, 2nd ed., Example 8.2 / 8.3).

Both are 6 x 9 grids (``GridMaze`` layouts, no outer wall: the border blocks) with the start
at the bottom, cell (5, 3), and the goal in the top-right corner, cell (0, 8), separated by a
barrier in row 3:

- **blocking maze** (Fig. 8.4): the barrier spans columns 0-7, so the short route passes it on
  the right (10 steps); after 1000 steps the barrier moves to columns 1-8, the right gap
  closes and the only route is the longer one on the left (16 steps);
- **shortcut maze** (Fig. 8.5): the barrier spans columns 1-8, the route passes it on the left
  (16 steps); after 3000 steps the right end of the barrier opens, a shortcut (10 steps) that
  a learner following its old route never bumps into.

Rewards are the book's by default: +1 on entering the goal (the episode ends), 0 otherwise,
also for a move into the barrier or the border (the agent stays); pass ``goal_reward``,
``wall_reward``, ``step_reward`` for others (e.g. the paper's +-100). The changes are drift
lists in ``DriftSchedule``'s form (``set_layout``, since a border cell opens or closes):
``DRIFTS[name]``; ``gym.make(id, scheduled=True)`` builds the env with its schedule applied.
"""

from __future__ import annotations

from typing import Any

import gymnasium
from sb3_incrl.envs.drift import DriftSchedule
from sb3_incrl.envs.grid_maze import GridMaze


def _layout(barrier: str) -> str:
    """The 6 x 9 maze with ``barrier`` as row 3 (start (5, 3), goal (0, 8))."""
    return "\n".join(["........G", ".........", ".........", barrier, ".........", "...S....."]) + "\n"


#: the layouts of each maze before and after its change
LAYOUTS: dict[str, tuple[str, str]] = {
    "blocking": (_layout("########."), _layout(".########")),
    "shortcut": (_layout(".########"), _layout(".#######.")),
}
#: the step after which each maze changes (the book's figures)
CHANGE_AT = {"blocking": 1000, "shortcut": 3000}
#: each maze's drifts in ``DriftSchedule``'s form
DRIFTS: dict[str, list[dict[str, Any]]] = {
    name: [{"at_timestep": CHANGE_AT[name], "kind": "set_layout", "layout": after}]
    for name, (_, after) in LAYOUTS.items()
}
#: gym id -> maze
IDS = {"sb3_incrl/BlockingMaze-v0": "blocking", "sb3_incrl/ShortcutMaze-v0": "shortcut"}

#: the book's rewards
BOOK_REWARDS = {"goal_reward": 1.0, "wall_reward": 0.0, "step_reward": 0.0}


def make_maze(maze: str, scheduled: bool = False, **kwargs: Any) -> gymnasium.Env:
    """The ``maze`` ("blocking" or "shortcut") before its change; with ``scheduled``, inside a
    ``DriftSchedule`` that changes it after ``CHANGE_AT[maze]`` steps. ``kwargs`` go to ``GridMaze``."""
    if maze not in LAYOUTS:
        raise ValueError(f"maze {maze!r} is unknown; allowed: {sorted(LAYOUTS)}")
    env = GridMaze(layout=LAYOUTS[maze][0], **{**BOOK_REWARDS, **kwargs})
    return DriftSchedule(env, DRIFTS[maze]) if scheduled else env


def register() -> None:
    """Register the two mazes with gymnasium (ids already registered are left alone)."""
    for env_id, maze in IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point="sb3_incrl.envs.sutton_barto:make_maze",
                kwargs={"maze": maze},
                max_episode_steps=10_000,
            )
