"""IncrementalAdapt's detector modes through ``model.learn``: the paper's maze drifts, unannounced.

    python benchmarks/bench_detectors.py [--problem maze|simple-maze] [--episodes 200] [--seeds 3]
    python benchmarks/bench_detectors.py --episodes 1000 --seeds 5 --publish   # both problems, the docs' table

Each run starts from the authors' pre-training schedule (compiled, on the table), then learns
with TabularQ and IncrementalAdapt(test="exact", detector=...) for ``--episodes`` episodes in the drifted maze
at epsilon 0.1; the drift (the paper's obstacle) is applied before the first episode and is not
announced, so the scheme starts at the learner's first surprise. Rows: adaptations, detector
steps, learning steps, their total (the interaction), and mean steps per episode after the drift
(the optimum is 43 on Maze-v0, 11 on SimpleMaze-v0).

``--publish`` runs both problems and writes every run to
``docs/results/detector_modes/detector_modes.json`` and the table (:func:`table_rows`, the means over the
seeds) to ``docs/results/detector_modes.csv``; ``scripts/tables.py`` writes that CSV from the JSON too.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import sb3_incrl.envs  # noqa: F401  (registers the mazes)
from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt.detectors import DETECTOR_ALIASES
from sb3_incrl.core.model import empty_model
from sb3_incrl.core.qlearning import EPSILON_GREEDY, run_episodes
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.envs import DriftSchedule
from sb3_incrl.experiments.results import publish_results
from stable_baselines3.common.callbacks import BaseCallback

ROOT = Path(__file__).resolve().parent.parent
RAW = ROOT / "docs" / "results" / "detector_modes" / "detector_modes.json"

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
    """One run: adaptations, detector and learning steps, mean steps per episode (first 10, all), seconds."""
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
    return {"adaptations": len(adapt.history), "detector_steps": int(model.detector_timesteps), "learning_steps": int(sum(lengths)),
            "first10": float(np.mean(lengths[:10])), "per_episode": float(np.mean(lengths)),
            "seconds": time.perf_counter() - started}


def table_rows(raw: dict[str, Any]) -> list[list[str]]:
    """The published table (``docs/results/detector_modes.csv``) from the raw runs: means over the seeds."""
    rows = [["problem", "detector", "adaptations", "detector steps", "learning steps", "total interaction",
             "steps/episode, first 10"]]
    for problem in raw["problems"]:
        for detector in raw["detectors"]:
            runs = [r for r in raw["runs"] if r["problem"] == problem and r["detector"] == detector]
            mean = {key: float(np.mean([r[key] for r in runs])) for key in ("adaptations", "detector_steps",
                                                                             "learning_steps", "first10")}
            rows.append([PROBLEMS[problem][0].split("/")[-1], detector, f"{mean['adaptations']:.1f}",
                         f"{mean['detector_steps']:,.0f}", f"{mean['learning_steps']:,.0f}",
                         f"{mean['detector_steps'] + mean['learning_steps']:,.0f}", f"{mean['first10']:.1f}"])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", choices=sorted(PROBLEMS), default="maze")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--publish", action="store_true", help="both problems; write the raw runs and the docs' table")
    args = parser.parse_args()
    problems = sorted(PROBLEMS) if args.publish else [args.problem]
    runs = []
    for problem in problems:
        runs.extend(report(problem, args.episodes, args.seeds))
    if args.publish:
        raw = {"episodes": args.episodes, "seeds": args.seeds, "epsilon": 0.1, "problems": problems,
               "detectors": list(DETECTOR_ALIASES), "runs": runs}
        written = publish_results(RAW, raw, {"detector_modes": table_rows(raw)})
        print("wrote " + ", ".join(str(path.relative_to(ROOT)) for path in written))


def report(problem: str, episodes: int, seeds: int) -> list[dict[str, Any]]:
    """Every detector's runs on one problem (printed: the means over the seeds)."""
    print(f"{PROBLEMS[problem][0]}, paper's drift, {episodes} episodes at epsilon 0.1, mean of {seeds} seeds")
    print(f"{'detector':11} {'adaptations':>11} {'detector steps':>14} {'learning steps':>14} {'total':>9} "
          f"{'steps/ep 1-10':>13} {'steps/ep':>8} {'seconds':>7}")
    runs = []
    for detector in DETECTOR_ALIASES:
        rows = [{"problem": problem, "detector": detector, "seed": seed, **run(problem, detector, seed, episodes)}
                for seed in range(seeds)]
        runs.extend(rows)
        mean = {key: np.mean([row[key] for row in rows]) for key in rows[0] if key not in ("problem", "detector")}
        print(f"{detector:11} {mean['adaptations']:11.1f} {mean['detector_steps']:14.0f} {mean['learning_steps']:14.0f} "
              f"{mean['detector_steps'] + mean['learning_steps']:9.0f} {mean['first10']:13.1f} {mean['per_episode']:8.1f} "
              f"{mean['seconds']:7.1f}")
    return runs


if __name__ == "__main__":
    main()
