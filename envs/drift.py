"""Scheduled environment drifts, so that a dynamic environment is one reproducible config.

A drift is a mapping such as ``{"at_episode": 200, "kind": "add_obstacle", "cell": [13, 10]}``
or ``{"at_timestep": 5000, "kind": "move_goal", "cell": [1, 1]}``: ``kind`` names a method of
the unwrapped env listed in its ``drift_kinds``, and the other keys are that method's keyword
arguments. Drifts apply in the order they are listed (a drift waits for the ones before it),
which is the order they are checked in at construction.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from sb3_incrl.jsonio import jsonable

#: the keys that say when a drift applies; the other keys are the drift itself
TRIGGERS = ("at_episode", "at_timestep")


def apply_drift(env: gymnasium.Env, drift: Mapping[str, Any]) -> None:
    """Call the drift's ``kind`` method on ``env`` (an unwrapped env) with the drift's other keys.

    Public so that an env that must follow another's drifts (an eval env) replays them alike.
    """
    kwargs = {k: v for k, v in drift.items() if k not in (*TRIGGERS, "kind")}
    getattr(env, drift["kind"])(**kwargs)


class DriftSchedule(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """Apply drifts to the unwrapped env at given episodes or timesteps.

    An ``at_episode=k`` drift applies in ``reset()`` once k episodes have been completed
    (k=0: before the first one). An ``at_timestep=t`` drift applies right after the t-th
    step (counted over all episodes); if it would wall in the agent (the env's
    ``agent_blocked`` becomes True) it is deferred to the next ``reset()``. The reset/step
    that applies drifts reports them in ``info["drift"]`` (the last one) and
    ``info["drifts"]`` (all of them); ``applied`` keeps the history. The schedule is recorded
    in ``env.spec``, so ``gymnasium.make(env.spec)`` rebuilds the same dynamic environment.
    """

    def __init__(self, env: gymnasium.Env, drifts: Sequence[Mapping[str, Any]]) -> None:
        super().__init__(env)
        kinds = tuple(getattr(env.unwrapped, "drift_kinds", ()))
        if isinstance(drifts, Mapping) or not isinstance(drifts, Sequence):
            raise ValueError(f"drifts must be a list of mappings, got {type(drifts).__name__}")
        self.drifts: list[dict[str, Any]] = [self._validate(i, drift, kinds) for i, drift in enumerate(drifts)]
        self._check_order()
        gymnasium.utils.RecordConstructorArgs.__init__(self, drifts=copy.deepcopy(self.drifts))
        # Fail early: replay the whole schedule on a copy, in the order it will apply.
        trial = copy.deepcopy(env.unwrapped)
        for i, drift in enumerate(self.drifts):
            try:
                apply_drift(trial, drift)
            except (ValueError, TypeError) as err:
                raise ValueError(f"drift {i} {drift}: {err}") from err
        self.applied: list[dict[str, Any]] = []
        self.episode = -1  # index of the current episode (= episodes completed before it)
        self.timestep = 0  # steps taken over all episodes
        self._next = 0  # index in self.drifts of the next drift to apply
        self._deferred = False  # the next drift waits for reset()

    @staticmethod
    def _validate(i: int, drift: Any, kinds: tuple[str, ...]) -> dict[str, Any]:
        if not isinstance(drift, Mapping):
            raise ValueError(f"drift {i}: must be a mapping, got {drift!r}")
        drift = jsonable(drift)
        triggers = [key for key in TRIGGERS if key in drift]
        if len(triggers) != 1:
            raise ValueError(
                f"drift {i} {drift}: give exactly one of at_episode or at_timestep, got {triggers or 'neither'}"
            )
        when = drift[triggers[0]]
        if not isinstance(when, int) or isinstance(when, bool) or when < 0:
            raise ValueError(f"drift {i} {drift}: {triggers[0]} must be a non-negative int, got {when!r}")
        if drift.get("kind") not in kinds:
            raise ValueError(f"drift {i} {drift}: unknown kind {drift.get('kind')!r}; this env allows {list(kinds)}")
        return drift

    def _check_order(self) -> None:
        """Drifts of the same trigger must be listed chronologically (they apply in list order)."""
        for trigger in TRIGGERS:
            last: tuple[int, int] | None = None
            for i, drift in enumerate(self.drifts):
                if trigger not in drift:
                    continue
                if last is not None and drift[trigger] < last[1]:
                    raise ValueError(
                        f"drift {i} ({trigger}={drift[trigger]}) is listed after drift {last[0]} "
                        f"({trigger}={last[1]}); list drifts in the order they happen"
                    )
                last = (i, drift[trigger])

    def _due(self, drift: Mapping[str, Any], in_episode: bool) -> bool:
        if "at_episode" in drift:
            return not in_episode and drift["at_episode"] <= self.episode
        return drift["at_timestep"] <= self.timestep

    def _apply_due(self, in_episode: bool, info: dict[str, Any]) -> None:
        """Apply the due drifts at the head of the queue and report them in info."""
        reported = []
        while self._next < len(self.drifts) and not self._deferred:
            drift = self.drifts[self._next]
            if not self._due(drift, in_episode):
                break
            if in_episode:
                trial = copy.deepcopy(self.env.unwrapped)
                apply_drift(trial, drift)
                if getattr(trial, "agent_blocked", False):
                    self._deferred = True
                    break
            apply_drift(self.env.unwrapped, drift)
            record = {**drift, "episode": self.episode, "timestep": self.timestep}
            self.applied.append(record)
            reported.append(dict(record))
            self._next += 1
        if reported:
            info["drift"] = reported[-1]
            info["drifts"] = reported

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        self.episode += 1
        self._deferred = False
        pending: dict[str, Any] = {}
        self._apply_due(in_episode=False, info=pending)
        obs, info = self.env.reset(seed=seed, options=options)
        return obs, {**info, **pending}

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.timestep += 1
        if self._next < len(self.drifts) and not self._deferred:
            self._apply_due(in_episode=True, info=info)
        return obs, reward, terminated, truncated, info


class RewardNoise(gymnasium.Wrapper):
    """Add Gaussian noise of standard deviation ``sd`` to every reward (noisy rewards: docs/drift_tests.md).

    The noise is drawn from the wrapper's own generator, seeded by ``reset(seed=...)``, so the
    same seed gives the same rewards; ``unwrapped`` (what drifts change) is the inner env's.
    """

    def __init__(self, env: gymnasium.Env, sd: float) -> None:
        super().__init__(env)
        if isinstance(sd, bool) or not isinstance(sd, (int, float)) or not 0.0 <= sd < float("inf"):
            raise ValueError(f"sd={sd!r} must be a finite number >= 0")
        self.sd = float(sd)
        self._noise = np.random.default_rng()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._noise = np.random.default_rng(seed)
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, float(reward) + self.sd * float(self._noise.standard_normal()), terminated, truncated, info
