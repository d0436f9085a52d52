"""Quickstart: TabularQ learns Maze-v0, the paper's obstacle appears, IncrementalAdapt adapts."""

import gymnasium as gym

import sb3_incrl  # noqa: F401  (registers sb3_incrl/Maze-v0 and sb3_incrl/SimpleMaze-v0)
from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.envs import DriftSchedule, greedy_path

# The paper's drift: after 300k steps an obstacle appears at cell (13, 10).
env = DriftSchedule(gym.make("sb3_incrl/Maze-v0"),
                    drifts=[{"at_timestep": 300_000, "kind": "add_obstacle", "cell": [13, 10]}])
model = TabularQ("TabularPolicy", env, learning_rate=0.1, exploration_fraction=0.3, seed=0)
adapt = IncrementalAdapt()            # the default strategy: IncrementalAdapt.default()
model.learn(310_000, callback=adapt)

maze = env.unwrapped
next_state, _, terminal = maze.transition_table()
path = greedy_path(next_state, terminal, model.q_table, maze.cell_to_state(maze.start), 1000)
print("greedy path after the drift:", len(path) - 1, "steps")       # 43, the new optimum
record = adapt.history[0]
print("drift pairs (state, action):", record["drift_pair_list"], "| detector steps:", record["detector_steps"])
