"""On SB3's loop: steps until the greedy policy is within 5 % of the new optimum after a slip change.

The counterpart of ``bench_slip_change.py`` through ``TabularQ.learn`` and ``IncrementalAdapt``:
gymnasium's FrozenLake 8x8 with ``ToyTextDrifts.set_slip`` (p = 2/3 is gymnasium's uniform slip,
p = 0.2 is 0.8 / 0.1 / 0.1), epsilon 0.1, alpha 0.1, gamma 0.99, ``--pretrain`` steps with the
statistical change test (a false drift there stops the run), then the slip changes and three
runs learn on from the same Q and model: continue (no callback), adapted
(``IncrementalAdapt(test=ChangeTest())``) and re-measured (``update=Remeasure()``). theta is
1e-4 (the rewards are 0 / 1). The greedy value is evaluated exactly on the new P every 1000
steps. Prints a table per change; run ``python benchmarks/bench_slip_change_sb3.py [--seeds 5]``.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from bench_slip_change import print_table
from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import ChangeTest, Neighbourhood, Remeasure
from sb3_incrl.core.model import ModelArrays
from sb3_incrl.core.stochastic import StochasticTable, greedy_policy, optimal_values, policy_values, table_from_env
from sb3_incrl.envs.toy_text import ToyTextDrifts

GAMMA, THETA, CHECK = 0.99, 1e-4, 1000
UNIFORM, PEAKED = 2 / 3, 0.2


class StopAtTarget(BaseCallback):
    """Stops learning at the first check at which V^greedy(start) on ``table`` reaches ``target``."""

    def __init__(self, table: StochasticTable, target: float, start: int) -> None:
        super().__init__()
        self.table, self.target, self.start = table, target, start
        self.reached: int | None = None

    def _on_step(self) -> bool:
        steps = self.model.num_timesteps - self.start
        if steps % CHECK == 0:
            value = policy_values(self.table, greedy_policy(self.model.q_table), GAMMA)[self.table.start]
            if value >= self.target:
                self.reached = steps
                return False
        return True


def compare(old: float, new: float, seeds: int, pretrain: int, budget: int) -> None:
    """One table: steps to 95 % of V* per method over the seeds (the budget when not reached)."""
    steps: dict[str, list[int]] = {"continue": [], "adapted": [], "re-measured": []}
    plan = Neighbourhood(theta=THETA)
    for seed in range(seeds):
        env = ToyTextDrifts(gym.make("FrozenLake-v1", map_name="8x8", is_slippery=True, max_episode_steps=200))
        env.set_slip(old)
        model = TabularQ("TabularPolicy", env, learning_rate=0.1, gamma=GAMMA, exploration_initial_eps=0.1,
                         exploration_final_eps=0.1, seed=seed)
        pre = IncrementalAdapt(test=ChangeTest(), update=Neighbourhood(theta=THETA))
        model.learn(pretrain, callback=pre)
        if pre.history:
            raise RuntimeError(f"seed {seed}: {len(pre.history)} false drifts in the stationary pre-training")
        env.set_slip(new)
        table = table_from_env(env)
        target = 0.95 * optimal_values(table, GAMMA)[1][table.start]
        q0, arrays0 = model.q_table.copy(), model.env_model.arrays
        for name in steps:
            model.q_table[:] = q0
            model.env_model.arrays = ModelArrays(*(x.copy() for x in arrays0))
            stop = StopAtTarget(table, target, model.num_timesteps)
            adapt = [] if name == "continue" else [
                IncrementalAdapt(test=ChangeTest(), update=plan if name == "adapted" else Remeasure(plan))]
            started = time.perf_counter()
            model.learn(budget, callback=CallbackList(adapt + [stop]), reset_num_timesteps=False)
            steps[name].append(budget if stop.reached is None else stop.reached)
            print(f"seed {seed} {name}: {steps[name][-1]:,} steps ({time.perf_counter() - started:.1f} s)", flush=True)
    print_table(f"SB3 loop, slip p {old:.2g} -> {new:.2g}", steps)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--pretrain", type=int, default=300_000)
    parser.add_argument("--budget", type=int, default=100_000)
    args = parser.parse_args()
    for old, new in ((PEAKED, UNIFORM), (UNIFORM, PEAKED)):
        compare(old, new, args.seeds, args.pretrain, args.budget)


if __name__ == "__main__":
    main()
