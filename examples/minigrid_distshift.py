"""MiniGrid DistShift1 -> DistShift2 with TabularQ + IncrementalAdapt (extra: minigrid).

Learn DistShift1 for 20k steps, then the second lava strip moves (DistShift2: a shorter
route opens and row 5 turns to lava). Counts the learning steps after the drift until the
greedy route is the new optimum (11 steps), for incremental learning, the old policy
without adaptation, and learning DistShift2 from scratch; prints one row per seed.

    python examples/minigrid_distshift.py [SEEDS] [BUDGET]
"""

from __future__ import annotations

import sys

from stable_baselines3.common.callbacks import BaseCallback

from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt import Neighbourhood, Uniform
from sb3_incrl.envs import DriftSchedule, greedy_path
from sb3_incrl.envs.minigrid import MiniGridTabular

DRIFT_AT = 20_000
DRIFT = {"at_timestep": DRIFT_AT, "kind": "switch_world", "env_id": "MiniGrid-DistShift2-v0"}
HYPERPARAMS = {"learning_rate": 0.5, "gamma": 0.95, "exploration_fraction": 0.5, "exploration_final_eps": 0.1}


def greedy_route_steps(q, world: MiniGridTabular) -> int | None:
    """Steps of the greedy route from the start if it reaches the goal, else None."""
    next_state, reward, terminal = world.transition_table()
    path = greedy_path(next_state, terminal, q, world.start_state, 4 * world.observation_space.n)
    last = path[-2]
    action = int(q[last].argmax())
    return len(path) - 1 if terminal[last, action] and reward[last, action] == world.goal_reward else None


class StepsToOptimal(BaseCallback):
    """Stops learning once the greedy route is optimal in the DistShift2 layout; records when."""

    def __init__(self, after: int, every: int = 20) -> None:
        super().__init__()
        self.after, self.every, self.steps = after, every, None

    def _on_step(self) -> bool:
        if self.num_timesteps <= self.after or self.num_timesteps % self.every:
            return True
        world = self.training_env.envs[0].unwrapped
        if world.env_id == DRIFT["env_id"] and greedy_route_steps(self.model.q_table, world) == world.goal_steps():
            self.steps = self.num_timesteps - self.after
            return False
        return True


def after_drift(seed: int, budget: int, adapt: bool) -> tuple[int | None, int]:
    """(learning steps after the drift to the optimal route or None, detector steps)."""
    env = DriftSchedule(MiniGridTabular("MiniGrid-DistShift1-v0"), [DRIFT])
    model = TabularQ("TabularPolicy", env, seed=seed, **HYPERPARAMS)
    stop = StepsToOptimal(DRIFT_AT)
    strategy = {"test": "exact", "detector": Uniform(rho=0.8, max_steps=50_000), "update": Neighbourhood(m=20)}
    callbacks = [IncrementalAdapt(**strategy)] if adapt else []
    model.learn(DRIFT_AT + budget, callback=[*callbacks, stop])
    return stop.steps, model.detector_timesteps


def from_scratch(seed: int, budget: int) -> int | None:
    model = TabularQ("TabularPolicy", MiniGridTabular("MiniGrid-DistShift2-v0"), seed=seed, **HYPERPARAMS)
    stop = StepsToOptimal(0)
    model.learn(budget, callback=[stop])
    return stop.steps


def main(seeds: int = 5, budget: int = 60_000) -> None:
    print("| seed | incremental: learning steps | + detector steps | old policy | from scratch |")
    print("|---:|---:|---:|---:|---:|")
    never = f"> {budget:,}"
    for seed in range(seeds):
        steps, detector = after_drift(seed, budget, adapt=True)
        old, _ = after_drift(seed, budget, adapt=False)
        scratch = from_scratch(seed, budget)
        cells = [steps, detector, old, scratch]
        print(f"| {seed} | " + " | ".join(never if c is None else f"{c:,}" for c in cells) + " |")


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:3]))
