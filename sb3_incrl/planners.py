"""The baselines as Stable-Baselines3 algorithms: ``DynaQ``, ``DynaQPlus``, ``PrioritizedSweepingQ``, ``PRQL``.

Small subclasses of :class:`~sb3_incrl.algorithm.TabularQ`, used as it is
(``DynaQ("TabularPolicy", env, planning_steps=50).learn(...)``). Each overrides one hook:
the planning methods ``_after_update`` (after TabularQ's own record and Q-learning update, the
compiled ``sb3_incrl.core.planning.plan_batch`` with the method's step), PRQL
``_select_actions`` and ``_after_update`` (``sb3_incrl.core.prql``). The batch engine runs the
same compiled functions (``sb3_incrl.experiments.baselines``), so the same seed gives the same Q.

What a method carries between steps (the planner's queue and counters, PRQL's old Q and gains)
is kept as plain numpy attributes, so ``save`` writes it as JSON and ``load`` reads it back.
"""

from __future__ import annotations

from typing import Any, ClassVar, cast

import numpy as np

from sb3_incrl.algorithm import TabularQ
from sb3_incrl.core.planning import (
    BACKUPS,
    EVALUATIONS,
    PLAN_METHODS,
    Planner,
    index_predecessors,
    new_planner,
    plan_batch,
)
from sb3_incrl.core.prql import Reuse, new_reuse, reuse_actions, reuse_after_step
from sb3_incrl.validation import NON_NEGATIVE, UNIT, check_count, check_number

_PLANNER_ARRAYS = tuple(
    name for name in Planner._fields if name not in ("method", "steps", "kappa", "theta", "tolerance")
)
# _Planning.planner passes them in this order
assert _PLANNER_ARRAYS == (
    "known",
    "position",
    "counters",
    "last_tried",
    "heap_pair",
    "heap_priority",
    "heap_where",
    "indptr",
    "predecessors",
)
_REUSE_ARRAYS = tuple(name for name in Reuse._fields if name not in ("nu", "upsilon", "delta_tau"))


class _Planning(TabularQ):
    """TabularQ with a planning step after each real one; subclasses name the method (``PLAN_METHODS``).

    :param planning_steps: backups per real step (Dyna) or at most that many queue pops (sweeping).
    :param reward_tolerance: a reward within this distance of the record does not contradict it
        (the model keeps only a pair's newest observation when one does).
    """

    plan_method: ClassVar[str]
    planning_steps: int
    # the planner's state (Planner's arrays), None until learn starts or a model is loaded
    planner_known: np.ndarray | None
    planner_position: np.ndarray | None
    planner_counters: np.ndarray | None
    planner_last_tried: np.ndarray | None
    planner_heap_pair: np.ndarray | None
    planner_heap_priority: np.ndarray | None
    planner_heap_where: np.ndarray | None
    planner_indptr: np.ndarray | None
    planner_predecessors: np.ndarray | None

    def __init__(
        self,
        policy: Any,
        env: Any,
        planning_steps: int = 50,
        reward_tolerance: float = 0.0,
        kappa: float = 0.0,
        theta: float = 0.0,
        **kwargs: Any,
    ) -> None:
        self.planning_steps = check_count("planning_steps", planning_steps, minimum=0)
        self.reward_tolerance = check_number("reward_tolerance", reward_tolerance, NON_NEGATIVE)
        self.kappa = check_number("kappa", kappa, NON_NEGATIVE)
        self.theta = check_number("theta", theta, NON_NEGATIVE)
        super().__init__(policy, env, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        for name in _PLANNER_ARRAYS:  # kept when load() restored them
            if not isinstance(getattr(self, f"planner_{name}", None), np.ndarray):
                setattr(self, f"planner_{name}", None)

    def reset_planner(self) -> None:
        """Plan from the current model (every recorded pair known, the queue empty); ``learn`` calls it
        when there is no planner yet, e.g. after ``env_model.arrays`` was set to a pre-trained model."""
        planner = new_planner(
            self.env_model.arrays, self.plan_method, self.planning_steps, self.kappa, self.theta, self.reward_tolerance
        )
        for name in _PLANNER_ARRAYS:
            setattr(self, f"planner_{name}", getattr(planner, name))

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        if self.planner_known is None:  # plan from the model learning starts with (e.g. a pre-trained one)
            self.reset_planner()
        return super()._setup_learn(*args, **kwargs)

    @property
    def planner(self) -> Planner:
        """The planner's state as the compiled code takes it (views of the saved attributes)."""
        if self.planner_known is None:
            self.reset_planner()
        planner = Planner(
            PLAN_METHODS[self.plan_method],
            self.planning_steps,
            self.kappa,
            self.theta,
            self.reward_tolerance,
            # every real step builds this: the attributes by name, not by getattr(f"planner_{name}")
            *cast(
                tuple[np.ndarray, ...],
                (
                    self.planner_known,
                    self.planner_position,
                    self.planner_counters,
                    self.planner_last_tried,
                    self.planner_heap_pair,
                    self.planner_heap_priority,
                    self.planner_heap_where,
                    self.planner_indptr,
                    self.planner_predecessors,
                ),
            ),
        )
        arrays = self.env_model.arrays
        if planner.predecessors.shape[0] < arrays.successor.size:  # the model grew more slots: room for them
            self.planner_predecessors = np.zeros(arrays.successor.size, np.int64)
            planner = planner._replace(predecessors=self.planner_predecessors)
            index_predecessors(planner, arrays)
        return planner

    @property
    def planning_backups(self) -> int:
        """Q-values rewritten from the model so far (the planning compute)."""
        return 0 if self.planner_counters is None else int(self.planner_counters[BACKUPS])

    @property
    def priority_evaluations(self) -> int:
        """Backups computed only to rank pairs in the queue (prioritized sweeping)."""
        return 0 if self.planner_counters is None else int(self.planner_counters[EVALUATIONS])

    def _after_update(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminals: np.ndarray,
        dones: np.ndarray,
    ) -> None:
        plan_batch(
            self.q_table, *self.env_model.arrays, *self.planner, obs, actions, np.asarray(rewards, np.float64), next_obs,
            np.asarray(terminals, np.bool_), self.gamma, self._rng,
        )  # fmt: skip


class DynaQ(_Planning):
    """Tabular Dyna-Q (Sutton & Barto 2018, section 8.2) with full backups over the recorded model.

    After each real step (TabularQ's Q-learning update and model record), ``planning_steps``
    pairs drawn uniformly among those tried are backed up in full from the model. The model keeps
    a pair's newest observation when it contradicts the record (the book's deterministic model),
    so a drift is planned on from its first sight. Other parameters: :class:`~sb3_incrl.TabularQ`'s.
    """

    plan_method = "dyna_q"

    def __init__(
        self, policy: Any, env: Any, planning_steps: int = 50, reward_tolerance: float = 0.0, **kwargs: Any
    ) -> None:
        super().__init__(policy, env, planning_steps, reward_tolerance, **kwargs)


class DynaQPlus(_Planning):
    """Dyna-Q+ (Sutton & Barto 2018, section 8.3): Dyna-Q with an exploration bonus in planning.

    The modelled reward of a pair not tried for tau real steps gets ``kappa * sqrt(tau)``; every
    action of a visited state is planned on, an untried one leading back to the same state with
    reward 0 (the book's footnote), so the bonus draws the agent to routes a drift may have opened.
    """

    plan_method = "dyna_q_plus"

    def __init__(
        self,
        policy: Any,
        env: Any,
        planning_steps: int = 50,
        kappa: float = 1e-3,
        reward_tolerance: float = 0.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(policy, env, planning_steps, reward_tolerance, kappa=kappa, **kwargs)


class PrioritizedSweepingQ(_Planning):
    """Prioritized sweeping (Moore & Atkeson 1993; Sutton & Barto 2018, Figure 8.4), full backups.

    The real pair is queued with priority |backup - Q| when above ``theta``; then up to
    ``planning_steps`` times the top pair is backed up and its predecessors in the model queued.
    """

    plan_method = "prioritized_sweeping"

    def __init__(
        self,
        policy: Any,
        env: Any,
        planning_steps: int = 50,
        theta: float = 1e-3,
        reward_tolerance: float = 0.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(policy, env, planning_steps, reward_tolerance, theta=theta, **kwargs)


class PRQL(TabularQ):
    """PRQ-learning (Fernandez, Garcia & Veloso 2010): learn a new Q, reusing an old policy.

    Each episode picks, by a softmax over the two policies' average gains with temperature tau
    (0, rising by ``delta_tau`` per episode), either the new policy (TabularQ's exploration on the
    new Q) or pi-reuse of the old one: each step the old greedy action with probability psi
    (decayed by ``upsilon`` per step), else the new policy's. psi starts an episode at ``psi``,
    decayed by ``nu`` per episode (Wang et al. 2019's code). See :mod:`sb3_incrl.core.prql`.

    :param old_q_table: the old task's ``(n_states, n_actions)`` Q-table (e.g. a pre-trained
        ``TabularQ``'s ``q_table``); the new Q starts at ``q_init`` as usual.
    """

    # the reuse state (Reuse's arrays)
    reuse_q_old: np.ndarray
    reuse_gains: np.ndarray
    reuse_uses: np.ndarray
    reuse_schedule: np.ndarray
    reuse_reusing: np.ndarray
    reuse_psi: np.ndarray
    reuse_gain: np.ndarray
    reuse_discount: np.ndarray
    reuse_starting: np.ndarray

    def __init__(
        self,
        policy: Any,
        env: Any,
        old_q_table: np.ndarray | None = None,
        psi: float = 1.0,
        nu: float = 0.99,
        upsilon: float = 0.95,
        delta_tau: float = 0.05,
        **kwargs: Any,
    ) -> None:
        self.psi = check_number("psi", psi, UNIT)
        self.nu = check_number("nu", nu, UNIT)
        self.upsilon = check_number("upsilon", upsilon, UNIT)
        self.delta_tau = check_number("delta_tau", delta_tau, NON_NEGATIVE)
        self._old_q_table = old_q_table
        super().__init__(policy, env, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        if isinstance(getattr(self, "reuse_q_old", None), np.ndarray):  # restored by load()
            self._fit_episode_slots()
            return
        shape = (int(self.observation_space.n), int(self.action_space.n))
        old = self.__dict__.pop("_old_q_table", None)
        if old is None:
            raise ValueError(f"PRQL needs old_q_table, the old task's Q-table of shape {shape}")
        old = np.asarray(old, dtype=np.float64)
        if old.shape != shape or not np.all(np.isfinite(old)):
            raise ValueError(f"old_q_table must be a finite array of shape {shape}; got shape {old.shape}")
        reuse = new_reuse(old, self.n_envs, self.psi, self.nu, self.upsilon, 0.0, self.delta_tau)
        for name in _REUSE_ARRAYS:
            setattr(self, f"reuse_{name}", getattr(reuse, name))

    def _fit_episode_slots(self) -> None:
        """A loaded model stepping another number of environments starts fresh episodes in each."""
        if self.reuse_starting.shape[0] != self.n_envs:
            fresh = new_reuse(self.reuse_q_old, self.n_envs)
            for name in ("reusing", "psi", "gain", "discount", "starting"):
                setattr(self, f"reuse_{name}", getattr(fresh, name))

    @property
    def reuse(self) -> Reuse:
        """The reuse state as the compiled code takes it (views of the saved attributes; built twice a step, so
        the attributes by name, not by getattr)."""
        return Reuse(
            self.reuse_q_old, self.nu, self.upsilon, self.delta_tau, self.reuse_gains, self.reuse_uses,
            self.reuse_schedule, self.reuse_reusing, self.reuse_psi, self.reuse_gain, self.reuse_discount,
            self.reuse_starting,
        )  # fmt: skip

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_old_q_table"]

    def _setup_learn(
        self, total_timesteps: int, callback: Any = None, reset_num_timesteps: bool = True, *args: Any, **kwargs: Any
    ) -> Any:
        resets = reset_num_timesteps or self._last_obs is None  # SB3 resets the envs then: new episodes
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, *args, **kwargs)
        if resets:
            self.reuse_starting[:] = True
        return result

    def _select_actions(self, obs: np.ndarray, code: int) -> np.ndarray:
        return reuse_actions(self.q_table, *self.reuse, obs, code, self.exploration_rate, self._rng)

    def _after_update(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminals: np.ndarray,
        dones: np.ndarray,
    ) -> None:
        reuse_after_step(*self.reuse, np.asarray(rewards, np.float64), np.asarray(dones, np.bool_), self.gamma)
