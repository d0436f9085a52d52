"""NS-Gym's non-stationary toy-text worlds as plain Discrete environments (``pip install -e .[nsgym]``).

NS-Gym (Keplinger et al., NeurIPS 2025 Datasets & Benchmarks) wraps FrozenLake, CliffWalking
and Bridge so that their slip distribution ``P`` changes on a schedule. Its observations are
a ``Dict`` (``state``, ``env_change``, ``delta_change``, ``relative_time``); ``TabularQ`` needs
the ``Discrete`` state. :class:`NSGymDiscrete` gives it, and:

* ``notify_drift=True``: NS-Gym's change notification becomes the drift notice
  ``info["drift"] = True`` that ``IncrementalAdapt`` listens to (only when the slip
  distribution really changed: NS-Gym's step-wise update keeps flagging once its values run out);
* ``global_time=True``: NS-Gym's clock (``t``, which restarts every episode) counts the steps of
  the whole run, so a scheduler's event at t = 300 000 is a drift after 300 000 training steps;
* ``get_planning_env()``: NS-Gym's copy of the current MDP, as a Discrete env (usable as
  ``IncrementalAdapt(detector_env=...)``; NS-Gym gives the *current* P only with
  ``delta_change_notification``, otherwise the initial one);
* ``transition_table()``: the current ``P`` as a :class:`~sb3_incrl.core.stochastic.StochasticTable`.

:func:`ns_frozen_lake` and :func:`ns_cliff_walking` build the usual slip-change scenario.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, SupportsFloat

import gymnasium
from sb3_incrl.core.stochastic import StochasticTable, table_from_env

try:
    import ns_gym
    from ns_gym.schedulers import DiscreteScheduler
    from ns_gym.update_functions import DistributionStepWiseUpdate
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise ImportError("sb3_incrl.envs.nsgym needs NS-Gym: pip install -e .[nsgym]") from err


def _ns_wrapper(env: gymnasium.Env) -> ns_gym.base.NSWrapper:
    """The NS-Gym wrapper in ``env``'s wrapper chain."""
    layer = env
    while not isinstance(layer, ns_gym.base.NSWrapper):
        if not isinstance(layer, gymnasium.Wrapper):
            raise ValueError(f"{env} holds no NS-Gym wrapper (NSFrozenLakeWrapper, NSCliffWalkingWrapper, ...)")
        layer = layer.env
    return layer


class NSGymDiscrete(gymnasium.Wrapper):
    """An NS-Gym env whose observation is the Discrete ``state`` of NS-Gym's Dict observation."""

    def __init__(self, env: gymnasium.Env, notify_drift: bool = False, global_time: bool = False) -> None:
        super().__init__(env)
        self.ns = _ns_wrapper(env)
        space = env.observation_space
        if not (isinstance(space, gymnasium.spaces.Dict) and isinstance(space.get("state"), gymnasium.spaces.Discrete)):
            raise ValueError(f"expected NS-Gym's Dict observation with a Discrete 'state', got {space}")
        if notify_drift and not self.ns.change_notification:
            raise ValueError("notify_drift=True needs the NS-Gym wrapper built with change_notification=True")
        if global_time and not self.ns.persistent_params:
            raise ValueError(
                "global_time=True needs the NS-Gym wrapper built with persistent_params=True "
                "(otherwise NS-Gym restores the initial P at every reset)"
            )
        self.observation_space = space["state"]
        self.notify_drift = bool(notify_drift)
        self.global_time = bool(global_time)
        self.timestep = 0
        self._slip = list(self.ns.transition_prob)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        if self.global_time:
            self.ns.t = self.timestep
        return int(obs["state"]), info

    def step(self, action: Any) -> tuple[int, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.timestep += 1
        slip = list(self.ns.transition_prob)
        if self.notify_drift and any(obs["env_change"].values()) and slip != self._slip:
            info["drift"] = True
        self._slip = slip
        return int(obs["state"]), reward, terminated, truncated, info

    def get_planning_env(self) -> NSGymDiscrete:
        """NS-Gym's planning copy of the current MDP (frozen: it does not drift), as a Discrete env."""
        return NSGymDiscrete(self.ns.get_planning_env())

    def transition_table(self, reward_sd: float = 0.0) -> StochasticTable:
        """The current ``P`` as an (S, A, K) table, for the batch engine and exact evaluation."""
        return table_from_env(self.ns, reward_sd)


def _slip_update(changes: Mapping[int, Sequence[float]]) -> DistributionStepWiseUpdate:
    """NS-Gym's update function that sets the slip distribution to ``changes[t]`` at each time t."""
    times = sorted(int(t) for t in changes)
    if not times or times[0] < 1:
        raise ValueError(f"changes must map times >= 1 to slip distributions, got {dict(changes)!r}")
    return DistributionStepWiseUpdate(DiscreteScheduler(set(times)), [list(map(float, changes[t])) for t in times])


def _time_limit(max_episode_steps: int | None) -> dict[str, Any]:
    """``gymnasium.make``'s keyword for the time limit: none when ``max_episode_steps`` is None."""
    return {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}


def _slip_changing(
    wrapper: Callable[..., ns_gym.base.NSWrapper],
    base: gymnasium.Env,
    slip: Sequence[float],
    changes: Mapping[int, Sequence[float]] | None,
    notify_drift: bool,
) -> NSGymDiscrete:
    """NS-Gym's ``wrapper`` around ``base`` with the slip distribution ``slip``, ``changes[t]`` after t steps of
    the whole run (``global_time``; no change without ``changes``), NS-Gym's notification as the drift notice
    when ``notify_drift``."""
    env = wrapper(
        base,
        {"P": _slip_update(changes or {10**18: slip})},
        change_notification=notify_drift,
        delta_change_notification=notify_drift,
        initial_prob_dist=list(slip),
        persistent_params=True,
    )
    return NSGymDiscrete(env, notify_drift=notify_drift, global_time=True)


def ns_frozen_lake(
    map_name: str = "8x8",
    slip: Sequence[float] = (1 / 3, 1 / 3, 1 / 3),
    changes: Mapping[int, Sequence[float]] | None = None,
    notify_drift: bool = False,
    max_episode_steps: int | None = None,
) -> NSGymDiscrete:
    """NS-Gym's FrozenLake whose slip distribution (intended, right of it, left of it) is ``slip``
    and becomes ``changes[t]`` after t steps of the whole run (``global_time``)."""
    base = gymnasium.make("FrozenLake-v1", map_name=map_name, is_slippery=False, **_time_limit(max_episode_steps))
    return _slip_changing(ns_gym.wrappers.NSFrozenLakeWrapper, base, slip, changes, notify_drift)


def ns_cliff_walking(
    slip: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    changes: Mapping[int, Sequence[float]] | None = None,
    notify_drift: bool = False,
    max_episode_steps: int | None = 1000,
) -> NSGymDiscrete:
    """NS-Gym's CliffWalking whose slip distribution (intended, right, left, back) becomes ``changes[t]``."""
    base = gymnasium.make("CliffWalking-v1", **_time_limit(max_episode_steps))
    return _slip_changing(ns_gym.wrappers.NSCliffWalkingWrapper, base, slip, changes, notify_drift)


#: NS-Gym's builders by world name, for :func:`slip_change_tables`
WORLDS: dict[str, Callable[..., NSGymDiscrete]] = {"frozen_lake": ns_frozen_lake, "cliff_walking": ns_cliff_walking}


def slip_change_tables(
    world: str, old: Sequence[float], new: Sequence[float], **kwargs: Any
) -> tuple[StochasticTable, StochasticTable]:
    """The tables of an NS-Gym world before and after its slip distribution changes from ``old`` to
    ``new``, the change made by NS-Gym itself (its step-wise update, at its first step)."""
    if world not in WORLDS:
        raise ValueError(f"world {world!r} is unknown; allowed: {sorted(WORLDS)}")
    env = WORLDS[world](slip=old, changes={1: new}, **kwargs)
    env.reset(seed=0)
    before = env.transition_table()
    env.step(0)
    env.step(0)  # the event at t applies to the steps after t steps
    return before, env.transition_table()
