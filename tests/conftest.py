"""Shared helpers: the paper's mazes, their drifts, fast pre-training on their tables, and a benchmark run's summary."""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import NamedTuple

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

import sb3_incrl  # noqa: F401  (registers the environments)
from sb3_incrl.cli import main
from sb3_incrl.core.model import ModelArrays, empty_model
from sb3_incrl.core.qlearning import EPSILON_GREEDY, run_episodes
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.envs import greedy_path, shortest_path_lengths

#: the paper's drift of each maze: cells that become obstacles
PAPER_DRIFTS = {"sb3_incrl/Maze-v0": [(13, 10)], "sb3_incrl/SimpleMaze-v0": [(7, 4), (8, 4)]}

#: pre-training schedule of the authors' code: epsilon 1 for 300 episodes, then to 0 over 600
PRETRAIN_EPSILONS = np.concatenate([np.ones(300), np.linspace(1.0, 0.0, 600), np.zeros(300)])


class Table(NamedTuple):
    next_state: np.ndarray
    reward: np.ndarray
    terminal: np.ndarray
    start: int

    @property
    def optimal_steps(self) -> int:
        return shortest_path_lengths(self.next_state, self.terminal, self.start)


def table_of(env: gym.Env) -> Table:
    u = env.unwrapped
    return Table(*u.transition_table(), u.cell_to_state(u.start))


def drifted_env(env_id: str, cells=None) -> gym.Env:
    env = gym.make(env_id)
    for cell in PAPER_DRIFTS[env_id] if cells is None else cells:
        env.unwrapped.add_obstacle(cell)
    return env


def greedy_steps(q: np.ndarray, table: Table, max_len: int = 500) -> int | None:
    """Steps of the greedy path from the start to a terminal pair, None if it never ends."""
    path = greedy_path(table.next_state, table.terminal, q, table.start, max_len)
    steps = len(path) - 1
    ended = table.terminal[path[-2], q[path[-2]].argmax()]
    return steps if ended else None


@functools.lru_cache(maxsize=None)
def _pretrained(env_id: str, seed: int, alpha: float) -> tuple[np.ndarray, ModelArrays]:
    table = table_of(gym.make(env_id))
    q = np.zeros(table.next_state.shape)
    model = empty_model(*q.shape)
    run_episodes(q, model, TransitionTable(*table), EPSILON_GREEDY,
                 PRETRAIN_EPSILONS, alpha, 0.95, 10_000, make_rng(seed))
    assert greedy_steps(q, table) == table.optimal_steps, "pre-training did not reach the optimal path"
    return q, model


def pretrained(env_id: str, seed: int = 0, alpha: float = 0.01) -> tuple[np.ndarray, ModelArrays]:
    """Q and model after the authors' pre-training schedule, on the compiled episode loop
    (the very code TabularQ runs per step), so tests need not spend minutes in the VecEnv loop.
    Returns fresh copies."""
    q, model = _pretrained(env_id, seed, alpha)
    return q.copy(), ModelArrays(*(a.copy() for a in model))


class StopOnOptimalPath(BaseCallback):
    """Stops ``learn`` once the greedy path is optimal; checks at episode ends and every ``every`` steps."""

    def __init__(self, table: Table, every: int = 500) -> None:
        super().__init__()
        self.table = table
        self.every = every
        self.reached_at: int | None = None

    def _on_step(self) -> bool:
        if not (self.locals["dones"].any() or self.n_calls % self.every == 0):
            return True
        if greedy_steps(self.model.q_table, self.table) == self.table.optimal_steps:
            self.reached_at = self.num_timesteps
            return False
        return True


def benchmark_summary(args: list[str], out: Path, *extra: str) -> dict:
    """``sb3-incrl benchmark`` with ``args`` and ``extra`` into ``out``: its summary, with the runs computed and
    resumed of ``timing.json``."""
    assert main([*args, *extra, "--out", str(out)]) == 0
    with open(out / "summary.json") as handle:
        summary = json.load(handle)
    timing = json.loads((out / "timing.json").read_text())
    return {**summary, "computed_runs": timing["computed"]["runs"], "resumed_runs": timing["resumed"]["runs"]}
