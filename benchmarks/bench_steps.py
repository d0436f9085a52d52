"""Steps per second of TabularQ.learn next to a plain loop and a naive torch SB3-style loop.

The project's targets: ``TabularQ.learn`` >= 2x the naive torch implementation and >= 0.6x the
plain gymnasium loop. The three learners run the same Q-learning (constant epsilon, same
alpha and gamma) on the same environment, side by side in one process, their repeats
interleaved, each timed in CPU seconds of this (single-threaded) process: so the ratios
hold even on a machine shared with other jobs. Each figure is the best of ``--repeats`` runs.

    python benchmarks/bench_steps.py [--steps 100000] [--repeats 3] [--publish]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_incrl  # noqa: F401  (registers the mazes)
from sb3_incrl import TabularQ, TabularVecEnv
from sb3_incrl.experiments.results import publish_table

ROOT = Path(__file__).resolve().parent.parent

EPSILON, ALPHA, GAMMA = 0.2, 0.1, 0.95
ENVS = {
    "FrozenLake-v1 8x8": ("FrozenLake-v1", {"map_name": "8x8", "is_slippery": False}),
    "Maze-v0": ("sb3_incrl/Maze-v0", {}),
}


def _learn(env: gym.Env | DummyVecEnv, steps: int) -> None:
    model = TabularQ(
        "TabularPolicy", env, learning_rate=ALPHA, gamma=GAMMA,
        exploration_initial_eps=EPSILON, exploration_final_eps=EPSILON, seed=0,
    )
    model.learn(steps, log_interval=None)


def tabular_q(env_id: str, env_kwargs: dict, steps: int) -> None:
    """The project's algorithm given a gym env, as users do: SB3's loop over a TabularVecEnv."""
    _learn(gym.make(env_id, **env_kwargs), steps)


def tabular_q_dummy(env_id: str, env_kwargs: dict, steps: int) -> None:
    """The same over SB3's stock DummyVecEnv (``make_vec_env``), which deep-copies every step."""
    _learn(make_vec_env(env_id, n_envs=1, env_kwargs=env_kwargs, seed=0), steps)


def plain_loop(env_id: str, env_kwargs: dict, steps: int) -> None:
    """What a user writes by hand: gymnasium env, numpy table, no SB3."""
    env = gym.make(env_id, **env_kwargs)
    n_actions = env.action_space.n
    q = np.zeros((env.observation_space.n, n_actions))
    rng = np.random.default_rng(0)
    s, _ = env.reset(seed=0)
    for _ in range(steps):
        if rng.random() < EPSILON:
            a = int(rng.integers(n_actions))
        else:
            row = q[s]
            a = int(rng.choice(np.flatnonzero(row == row.max())))
        s2, r, terminated, truncated, _ = env.step(a)
        target = r if terminated else r + GAMMA * q[s2].max()
        q[s, a] += ALPHA * (target - q[s, a])
        s = s2
        if terminated or truncated:
            s, _ = env.reset()


def naive_torch(env_id: str, env_kwargs: dict, steps: int) -> None:
    """An SB3-style loop over the same VecEnv as TabularQ's row, the table a torch tensor."""
    env = make_vec_env(env_id, n_envs=1, env_kwargs=env_kwargs, seed=0, vec_env_cls=TabularVecEnv)
    q = torch.zeros((env.observation_space.n, env.action_space.n), dtype=torch.float64)
    generator = torch.Generator().manual_seed(0)
    obs = torch.as_tensor(env.reset(), dtype=torch.long)
    for _ in range(steps):
        row = q[obs[0]]
        if torch.rand(1, generator=generator).item() < EPSILON:
            action = torch.randint(q.shape[1], (1,), generator=generator)
        else:
            best = torch.nonzero(row == row.max()).flatten()
            action = best[torch.randint(best.numel(), (1,), generator=generator)]
        new_obs, rewards, dones, infos = env.step(action.numpy())
        new_obs = torch.as_tensor(new_obs, dtype=torch.long)
        next_state = new_obs[0]
        if dones[0]:
            next_state = torch.as_tensor(int(infos[0]["terminal_observation"]))
        bootstrap = 0.0 if dones[0] and not infos[0].get("TimeLimit.truncated", False) else 1.0
        target = float(rewards[0]) + GAMMA * bootstrap * q[next_state].max()
        q[obs[0], action[0]] += ALPHA * (target - q[obs[0], action[0]])
        obs = new_obs


LEARNERS: dict[str, Callable[[str, dict, int], None]] = {
    "TabularQ.learn": tabular_q,
    "TabularQ.learn (DummyVecEnv)": tabular_q_dummy,
    "plain gymnasium loop (numpy)": plain_loop,
    "naive SB3-style (torch)": naive_torch,
}


def steps_per_second(env_id: str, env_kwargs: dict, steps: int, repeats: int) -> dict[str, float]:
    """Best rate of each learner, in steps per CPU second; repeats go round the learners in turn."""
    best = dict.fromkeys(LEARNERS, float("inf"))
    for _ in range(repeats):
        for name, learner in LEARNERS.items():
            begin = time.process_time()
            learner(env_id, env_kwargs, steps)
            best[name] = min(best[name], time.process_time() - begin)
    return {name: steps / seconds for name, seconds in best.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--publish", action="store_true", help="write docs/results/steps_per_second.csv")
    args = parser.parse_args()
    tabular_q("sb3_incrl/Maze-v0", {}, 1000)  # compile (numba cache) outside the timings
    torch.set_num_threads(1)
    print(f"{args.steps} steps, best of {args.repeats}, steps per CPU second, epsilon {EPSILON}, alpha {ALPHA}\n")
    rows = [["environment", *LEARNERS, "TabularQ / plain", "TabularQ / torch"]]
    for name, (env_id, env_kwargs) in ENVS.items():
        rates = steps_per_second(env_id, env_kwargs, args.steps, args.repeats)
        ours = rates["TabularQ.learn"]
        rows.append([name, *(f"{rate:,.0f}/s" for rate in rates.values()),
                     f"{ours / rates['plain gymnasium loop (numpy)']:.2f}x", f"{ours / rates['naive SB3-style (torch)']:.2f}x"])
        print(" | ".join(rows[-1]), flush=True)
    if args.publish:
        print(f"wrote {publish_table('steps_per_second', rows, ROOT / 'docs' / 'results')}; "
              "python scripts/tables.py publishes it")


if __name__ == "__main__":
    main()
