"""Fuzz of TabularQ's boundary, run by ``tests/test_fuzz.py`` in a subprocess (a segfault fails the test).

Each case draws Discrete observation and action spaces (with offsets), a small env that
returns random observations (sometimes outside the space, huge, negative or floats) and
random rewards (sometimes NaN or infinite), and runs ``learn`` then ``predict`` on random
observations. The boundary must refuse exactly the bad values with a ``ValueError`` /
``TypeError`` (``OverflowError`` for Python ints beyond int64) and otherwise learn: the
Q-table must stay finite and every action sent must be in the action space.

    python tests/fuzz_boundary.py CASES SEED
"""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_incrl import TabularQ

BAD_OBSERVATIONS = ("below", "above", "huge", "negative huge", "float", "beyond int64")
BAD_REWARDS = (float("nan"), float("inf"), -float("inf"))
REFUSED = (ValueError, TypeError, OverflowError)


class FuzzEnv(gym.Env):
    """Random walk over random spaces; ``p_bad`` of the steps return a bad observation or reward."""

    def __init__(self, rng: np.random.Generator, p_bad: float) -> None:
        n, start = int(rng.integers(1, 12)), int(rng.integers(-6, 7))
        self.observation_space = spaces.Discrete(n, start=start)
        self.action_space = spaces.Discrete(int(rng.integers(1, 5)), start=int(rng.integers(-3, 4)))
        self.rng, self.p_bad = rng, p_bad
        self.produced_bad = False

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self._observation(), {}

    def step(self, action):
        if not self.action_space.contains(action):
            raise AssertionError(f"invalid action {action!r} sent to {self.action_space}")
        reward = float(self.rng.normal())
        if self.rng.random() < self.p_bad:
            reward = BAD_REWARDS[int(self.rng.integers(len(BAD_REWARDS)))]
            self.produced_bad = True
        return self._observation(), reward, bool(self.rng.random() < 0.1), bool(self.rng.random() < 0.05), {}

    def _observation(self):
        space = self.observation_space
        if self.rng.random() >= self.p_bad:
            return int(space.start + self.rng.integers(space.n))
        self.produced_bad = True
        kind = BAD_OBSERVATIONS[int(self.rng.integers(len(BAD_OBSERVATIONS)))]
        return {"below": space.start - 1, "above": space.start + space.n, "huge": 10**12, "negative huge": -(10**12),
                "float": space.start + 0.5, "beyond int64": 2**64 + 1}[kind]


def random_observation(space: spaces.Discrete, rng: np.random.Generator) -> tuple[object, bool]:
    """(an observation for predict, whether it is valid)."""
    kind = int(rng.integers(4))
    if kind == 0:
        values = space.start + rng.integers(space.n, size=int(rng.integers(1, 4)))
        return values, True
    if kind == 1:
        return int(space.start + rng.integers(space.n)), True
    if kind == 2:
        return int(rng.choice([space.start - 1, space.start + space.n, 10**15, -(10**15)])), False
    return float(space.start) + 0.25, False


def run_case(rng: np.random.Generator) -> str:
    env = FuzzEnv(rng, p_bad=float(rng.choice([0.0, 0.01, 0.05, 0.3])))
    exploration = str(rng.choice(["epsilon_greedy", "softmax"]))
    try:
        model = TabularQ("TabularPolicy", env, exploration=exploration, learning_rate=0.5, seed=int(rng.integers(1000)))
        model.learn(int(rng.integers(1, 80)))
        outcome = "learned"
    except REFUSED:
        outcome = "refused"
        if not env.produced_bad:
            raise AssertionError("learn refused an env that produced only good values") from None
    if outcome == "learned" and env.produced_bad:
        raise AssertionError("learn accepted a bad observation or reward")
    if outcome == "refused" and "model" not in locals():
        return outcome  # the first reset was already bad
    if not np.isfinite(model.q_table).all():
        raise AssertionError("the Q-table holds non-finite values")
    for _ in range(3):
        observation, valid = random_observation(model.observation_space, rng)
        try:
            actions, _ = model.predict(observation, deterministic=bool(rng.integers(2)))
        except REFUSED:
            if valid:
                raise AssertionError(f"predict refused a valid observation {observation!r}") from None
            continue
        if not valid:
            raise AssertionError(f"predict accepted {observation!r} for {model.observation_space}")
        if not all(model.action_space.contains(int(a)) for a in np.atleast_1d(actions)):
            raise AssertionError(f"predict returned {actions!r} outside {model.action_space}")
    return outcome


def main(cases: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    outcomes = [run_case(rng) for _ in range(cases)]
    print(f"{cases} cases: {outcomes.count('learned')} learned, {outcomes.count('refused')} refused")


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]))
