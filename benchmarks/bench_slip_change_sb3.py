"""On SB3's loop: steps until the greedy policy is within 5 % of the new optimum after a slip change.

The counterpart of ``bench_slip_change.py`` through ``TabularQ.learn`` and ``IncrementalAdapt``:
gymnasium's FrozenLake 8x8 with ``ToyTextDrifts.set_slip`` (p = 2/3 is gymnasium's uniform slip,
p = 0.2 is 0.8 / 0.1 / 0.1), epsilon 0.1, alpha 0.1, gamma 0.99, ``--pretrain`` steps with the
statistical change test (a false drift there stops the run), then the slip changes and three
runs learn on from the same Q and model: continue (no callback), adapted
(``IncrementalAdapt(test=ChangeTest())``) and re-measured (``update=Remeasure()``). theta is
1e-4 (the rewards are 0 / 1). The greedy value is evaluated exactly on the new P every 1000
steps. Prints a table per change; run ``python benchmarks/bench_slip_change_sb3.py [--seeds 5] [--publish]``
(``--publish``: the steps per seed to ``docs/results/slip_change_sb3/slip_change_sb3.json`` and the two tables,
:func:`up_rows` and :func:`down_rows`, to ``docs/results/slip_change_sb3_up.csv`` / ``_down.csv``, which
``scripts/tables.py`` also writes from the JSON).
"""

from __future__ import annotations

import argparse
import time
from fractions import Fraction
from pathlib import Path
from typing import Any

import gymnasium as gym
from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import ChangeTest, Neighbourhood, Remeasure
from sb3_incrl.core.model import ModelArrays
from sb3_incrl.core.stochastic import StochasticTable, greedy_policy, optimal_values, policy_values, table_from_env
from sb3_incrl.envs.toy_text import ToyTextDrifts
from sb3_incrl.experiments.results import publish_results
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from bench_slip_change import print_table, summary_rows

ROOT = Path(__file__).resolve().parent.parent
RAW = ROOT / "docs" / "results" / "slip_change_sb3" / "slip_change_sb3.json"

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


def compare(old: float, new: float, seeds: int, pretrain: int, budget: int) -> dict[str, list[int]]:
    """One table: steps to 95 % of V* per method over the seeds (the budget when not reached); printed, and the
    steps per method and seed returned."""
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
    print_table(title(old, new), steps, budget)
    return steps


def title(old: float, new: float) -> str:
    """A table's title: the slip change, p as ``set_slip`` takes it (a decimal, or a fraction such as 2/3)."""

    def said(p: float) -> str:
        fraction = Fraction(p).limit_denominator(10)
        return f"{p:g}" if 10 % fraction.denominator == 0 else str(fraction)

    return f"SB3 loop, slip p {said(old)} -> {said(new)}"


def change_rows(raw: dict[str, Any], old: float, new: float) -> list[list[str]]:
    """The table of one change from the raw steps, header first."""
    (change,) = [c for c in raw["changes"] if (c["old"], c["new"]) == (old, new)]
    return summary_rows(title(old, new), change["steps"], raw["budget"])


def up_rows(raw: dict[str, Any]) -> list[list[str]]:
    """``docs/results/slip_change_sb3_up.csv``: towards the uniform slip (p 0.2 -> 2/3)."""
    return change_rows(raw, PEAKED, UNIFORM)


def down_rows(raw: dict[str, Any]) -> list[list[str]]:
    """``docs/results/slip_change_sb3_down.csv``: from the uniform slip (p 2/3 -> 0.2)."""
    return change_rows(raw, UNIFORM, PEAKED)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--pretrain", type=int, default=300_000)
    parser.add_argument("--budget", type=int, default=100_000)
    parser.add_argument("--publish", action="store_true", help="write the raw steps and the docs' two tables")
    args = parser.parse_args()
    changes = [{"old": old, "new": new, "steps": compare(old, new, args.seeds, args.pretrain, args.budget)}
               for old, new in ((PEAKED, UNIFORM), (UNIFORM, PEAKED))]
    if args.publish:
        raw = {"seeds": args.seeds, "pretrain": args.pretrain, "budget": args.budget, "changes": changes}
        written = publish_results(RAW, raw, {"slip_change_sb3_up": up_rows(raw), "slip_change_sb3_down": down_rows(raw)})
        print("wrote " + ", ".join(str(path.relative_to(ROOT)) for path in written))


if __name__ == "__main__":
    main()
