"""IncrementalAdapt's detector modes through ``model.learn``: the paper's maze drifts, unannounced.

    python benchmarks/bench_detectors.py [--problem maze|simple-maze] [--episodes 200] [--seeds 3]

Each run starts from the authors' pre-training schedule (compiled, on the table), then learns
with TabularQ and IncrementalAdapt(test="exact", detector=...) for ``--episodes`` episodes in the drifted maze
at epsilon 0.1; the drift (the paper's obstacle) is applied before the first episode and is not
announced, so the scheme starts at the learner's first surprise. Rows: adaptations, detector
steps, learning steps, their total (the interaction), and mean steps per episode after the drift
(the optimum is 43 on Maze-v0, 11 on SimpleMaze-v0).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

import sb3_incrl.envs  # noqa: F401  (registers the mazes)
from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.core.model import empty_model
from sb3_incrl.core.qlearning import EPSILON_GREEDY, run_episodes
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.adapt.detectors import DETECTOR_ALIASES
from sb3_incrl.envs import DriftSchedule

#: the paper's drift of each maze (the journal version's for SimpleMaze), applied before the first episode
PROBLEMS = {
    "maze": ("sb3_incrl/Maze-v0", [{"at_episode": 0, "kind": "add_obstacle", "cell": [13, 10]}]),
    "simple-maze": ("sb3_incrl/SimpleMaze-v0", [{"at_episode": 0, "kind": "add_obstacle", "cell": [7, 4]},
                                                {"at_episode": 0, "kind": "add_obstacle", "cell": [8, 4]}]),
}
#: the authors' pre-training schedule: epsilon 1 for 300 episodes, then to 0 over 600
PRETRAIN = np.concatenate([np.ones(300), np.linspace(1.0, 0.0, 600), np.zeros(300)])


class StopAfter(BaseCallback):
    def __init__(self, episodes: int) -> None:
        super().__init__()
        self.episodes = episodes

    def _on_step(self) -> bool:
        return self.model._episode_num < self.episodes


def run(problem: str, detector: str, seed: int, episodes: int) -> dict[str, float]:
    env_id, drifts = PROBLEMS[problem]
    env = gym.make(env_id).unwrapped
    next_state, reward, terminal = env.transition_table()
    q = np.zeros(next_state.shape)
    arrays = empty_model(*q.shape)
    run_episodes(q, arrays, TransitionTable(next_state, reward, terminal, env.cell_to_state(env.start)), EPSILON_GREEDY, PRETRAIN,
                 0.01, 0.95, 10_000, make_rng(seed))
    model = TabularQ("TabularPolicy", DriftSchedule(gym.make(env_id), drifts), learning_rate=0.01,
                     exploration_initial_eps=0.1, exploration_final_eps=0.1, seed=seed)
    model.q_table[:] = q
    model.env_model.arrays = arrays
    adapt = IncrementalAdapt(test="exact", detector=detector, update="neighbourhood")
    started = time.perf_counter()
    model.learn(10**8, callback=[adapt, StopAfter(episodes)])
    lengths = model.get_env().envs[0].get_episode_lengths()
    return {"adaptations": len(adapt.history), "detector": model.detector_timesteps, "learning": sum(lengths),
            "first10": float(np.mean(lengths[:10])), "per_episode": float(np.mean(lengths)),
            "seconds": time.perf_counter() - started}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", choices=sorted(PROBLEMS), default="maze")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args()
    print(f"{PROBLEMS[args.problem][0]}, paper's drift, {args.episodes} episodes at epsilon 0.1, mean of {args.seeds} seeds")
    print(f"{'detector':9} {'adaptations':>11} {'detector steps':>14} {'learning steps':>14} {'total':>9} "
          f"{'steps/ep 1-10':>13} {'steps/ep':>8} {'seconds':>7}")
    for detector in DETECTOR_ALIASES:
        rows = [run(args.problem, detector, seed, args.episodes) for seed in range(args.seeds)]
        mean = {key: np.mean([row[key] for row in rows]) for key in rows[0]}
        print(f"{detector:9} {mean['adaptations']:11.1f} {mean['detector']:14.0f} {mean['learning']:14.0f} "
              f"{mean['detector'] + mean['learning']:9.0f} {mean['first10']:13.1f} {mean['per_episode']:8.1f} "
              f"{mean['seconds']:7.1f}")


if __name__ == "__main__":
    main()
