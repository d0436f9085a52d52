"""The LoCA protocol and regret (van Seijen et al. 2020) and LoCA2's (Wan et al. 2022), through ``model.learn``.

Three phases on ``sb3_incrl/LoCA-v0``, each one ``model.learn(steps, callback, reset_num_timesteps=False)``
of the same model and the same callback, so any SB3 learner and any callback (``IncrementalAdapt``)
runs it unchanged:

1. ``train``: task A, episodes from every state;
2. ``transition``: task B, episodes from the last column only (the agent sees the local change);
3. ``test``: task B, episodes from every state.

Every ``eval_every`` steps (counted after that step's update, as the reference) the greedy policy
(random ties) runs ``eval_episodes`` episodes of at most ``eval_max_steps`` steps. LoCA evaluates
phase 3 only: the score is the fraction of episodes from columns 10-14 that end in the better
terminal of task B, and the **LoCA regret** is the sum over the evaluations of
``(1 - fraction) * eval_every``. LoCA2 evaluates all three phases (also before their first step)
by the discounted return from every state, with stochasticity 0.25.

As the reference (``main.py``), phase 1 is run once per method and each run repeats phases 2 and 3
from a copy of the model (and callback) it left: the runs differ by phases 2-3's random streams.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, cast

import gymnasium as gym
import numba as nb
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from sb3_incrl.algorithm import TabularQ
from sb3_incrl.core.qlearning import greedy_action, uniform_action
from sb3_incrl.core.rng import make_rng, random_uniform
from sb3_incrl.envs.loca import (
    MAX_EPISODE_STEPS,
    REFERENCE_HEIGHT,
    REFERENCE_WIDTH,
    LoCA,
    check_columns,
    check_size,
    middle_columns,
)

PHASES = ("train", "transition", "test")


#: ``LoCASettings.eval_columns``'s default: the middle fifth of the width (:func:`middle_columns`)
MIDDLE = "middle"


def scaled_to_width(reference: int, width: int) -> int:
    """``reference`` (a step count of the 25-column grid) in proportion to ``width``, rounded, at least 1."""
    return max(1, (2 * reference * width + REFERENCE_WIDTH) // (2 * REFERENCE_WIDTH))


def _check_count(name: str, value: Any) -> None:
    if value is not None:
        check_size(name, value, 1)


@dataclass(frozen=True)
class LoCASettings:
    """One LoCA experiment (defaults: the reference ``LoCA_tabular/main.py``).

    ``width`` x ``height`` is the grid (the reference's 25 x 4). What depends on the width follows it
    unless given: ``eval_columns`` ``"middle"`` are the middle fifth of the columns (10-14 of 25; None:
    every state, LoCA2), ``eval_max_steps`` None is 40 steps per 25 columns (evaluation episodes),
    ``max_episode_steps`` None is 100 per 25 columns (learning episodes). ``dataclasses.replace`` with
    another width keeps them following; the resolved values are :attr:`columns`, :attr:`eval_steps`,
    :attr:`episode_steps` (and :meth:`resolved`, what results files record).

    ``metric`` is ``"success"`` (fraction ending in the better terminal; LoCA) or ``"return"``
    (discounted return; LoCA2). ``evaluated`` are the phases evaluated; ``eval_at_start`` adds an
    evaluation before a phase's first step and drops the one after its last (LoCA2's schedule).
    The phases' ``steps`` do not follow the size.
    """

    width: int = REFERENCE_WIDTH
    height: int = REFERENCE_HEIGHT
    stochasticity: float = 0.0
    steps: tuple[int, int, int] = (1_000_000, 50_000, 100_000)
    gamma: float = 0.97
    eval_every: int = 500
    eval_episodes: int = 10
    eval_max_steps: int | None = None
    eval_columns: tuple[int, ...] | str | None = MIDDLE
    max_episode_steps: int | None = None
    metric: str = "success"
    evaluated: tuple[str, ...] = ("test",)
    eval_at_start: bool = False
    shared_pretraining: bool = True
    q_init: float = 4.0

    def __post_init__(self) -> None:
        check_size("width", self.width, 2)
        check_size("height", self.height, 1)
        if isinstance(self.eval_columns, str):
            if self.eval_columns != MIDDLE:
                raise ValueError(f"eval_columns={self.eval_columns!r}; allowed: {MIDDLE!r}, None or columns")
        else:
            check_columns("eval_columns", self.eval_columns, self.width)
        _check_count("eval_max_steps", self.eval_max_steps)
        _check_count("max_episode_steps", self.max_episode_steps)
        if self.metric not in ("success", "return"):
            raise ValueError(f"metric={self.metric!r}; allowed: 'success', 'return'")
        if len(self.steps) != 3 or any(int(s) < 1 for s in self.steps):
            raise ValueError(f"steps={self.steps!r} must be three positive step counts (phases 1, 2, 3)")
        if self.eval_every < 1 or any(s % self.eval_every for s, p in zip(self.steps, PHASES) if p in self.evaluated):
            raise ValueError(f"eval_every={self.eval_every!r} must divide the steps of every evaluated phase")
        if not set(self.evaluated) <= set(PHASES):
            raise ValueError(f"evaluated={self.evaluated!r}; allowed phases: {PHASES}")

    @property
    def columns(self) -> tuple[int, ...] | None:
        """The columns evaluation episodes start in (None: every state)."""
        if isinstance(self.eval_columns, str):
            return middle_columns(self.width)
        return None if self.eval_columns is None else tuple(int(c) for c in self.eval_columns)

    @property
    def eval_steps(self) -> int:
        """The cap of an evaluation episode."""
        return scaled_to_width(40, self.width) if self.eval_max_steps is None else int(self.eval_max_steps)

    @property
    def episode_steps(self) -> int:
        """The cap of a learning episode."""
        return (
            scaled_to_width(MAX_EPISODE_STEPS, self.width) if self.max_episode_steps is None else self.max_episode_steps
        )

    def resolved(self) -> LoCASettings:
        """The same experiment with every size-dependent value explicit."""
        return replace(
            self, eval_columns=self.columns, eval_max_steps=self.eval_steps, max_episode_steps=self.episode_steps
        )

    def evaluation_points(self, phase: str) -> tuple[int, ...]:
        """The numbers of updates after which ``phase`` is evaluated."""
        if phase not in self.evaluated:
            return ()
        steps = self.steps[PHASES.index(phase)]
        first = 0 if self.eval_at_start else self.eval_every
        return tuple(range(first, steps - self.eval_every + 1 if self.eval_at_start else steps + 1, self.eval_every))

    def env(self) -> gym.Env:
        """``sb3_incrl/LoCA-v0`` with these settings' size, stochasticity, evaluation columns and episode cap."""
        return gym.make(
            "sb3_incrl/LoCA-v0",
            width=self.width,
            height=self.height,
            stochasticity=self.stochasticity,
            eval_columns=self.columns,
            max_episode_steps=self.episode_steps,
            disable_env_checker=True,  # checked by tests/test_loca_env.py; a wrapper less per step
        )


LOCA = LoCASettings()
LOCA2 = LoCASettings(
    stochasticity=0.25,
    steps=(100_000, 50_000, 50_000),
    eval_episodes=100,
    eval_columns=None,
    metric="return",
    evaluated=PHASES,
    eval_at_start=True,
    shared_pretraining=False,
    q_init=8.0,
)


@nb.njit(cache=True)
def greedy_episodes_return(
    q: np.ndarray,
    next_state: np.ndarray,
    reward: np.ndarray,
    terminal: np.ndarray,
    stochasticity: float,
    starts: np.ndarray,
    episodes: int,
    max_steps: int,
    gamma: float,
    rng: np.ndarray,
) -> float:
    """Mean discounted return of ``episodes`` greedy episodes (random ties) from uniform ``starts``,
    each cut after ``max_steps``; with probability ``stochasticity`` a uniform action replaces the greedy one."""
    total = 0.0
    for _ in range(episodes):
        s = starts[min(int(random_uniform(rng) * starts.shape[0]), starts.shape[0] - 1)]
        discount = 1.0
        for _ in range(max_steps):
            a = greedy_action(q[s], rng)
            if stochasticity > 0.0 and random_uniform(rng) < stochasticity:
                a = uniform_action(q.shape[1], rng)
            total += discount * reward[s, a]
            discount *= gamma
            if terminal[s, a]:
                break
            s = next_state[s, a]
    return total / episodes


def loca_of(env: gym.Env) -> LoCA:
    """The LoCA domain inside ``env``'s wrappers."""
    return cast(LoCA, env.unwrapped)


def evaluation_rewards(env: gym.Env, metric: str) -> np.ndarray:
    """The rewards an evaluation scores: the current task's (``return``) or 1 for entering the
    terminal of the task's larger reward and 0 elsewhere (``success``, the reference's eval mode)."""
    loca = loca_of(env)
    table = loca.table()
    if metric == "return":
        return table.reward
    left, right = loca.rewards[loca.task]
    return (table.side == (1 if right > left else -1)).astype(np.float64)


def evaluate(q: np.ndarray, env: gym.Env, settings: LoCASettings, rng: np.ndarray) -> float:
    """One evaluation of the greedy policy of ``q`` in ``env``'s current task (see :class:`LoCASettings`)."""
    loca = loca_of(env)
    table = loca.table()
    gamma = settings.gamma if settings.metric == "return" else 1.0
    return greedy_episodes_return(
        np.ascontiguousarray(q, dtype=np.float64),
        table.next_state,
        evaluation_rewards(env, settings.metric),
        table.terminal,
        loca.stochasticity,
        loca.start_states("eval" if settings.columns is not None else "train"),
        settings.eval_episodes,
        settings.eval_steps,
        gamma,
        rng,
    )


class LoCAEvaluation(BaseCallback):
    """Evaluates ``model.q_table`` at the protocol's points of the phase in ``phase`` (set before each learn).

    ``TabularQ`` calls callbacks before a step's update, so the evaluation after update k runs at
    step k + 1 (or at the end of ``learn`` for the last one). It goes first in the callback list:
    the method's own callback acts on step k + 1 after it.
    """

    def __init__(self, settings: LoCASettings, env: gym.Env, seed: int | np.random.SeedSequence | None) -> None:
        super().__init__()
        self.settings = settings
        self.eval_env = env
        self.rng = make_rng(seed)
        self.phase = PHASES[0]
        self.scores: dict[str, list[float]] = {p: [] for p in PHASES}
        self._points: set[int] = set()
        self._calls = 0

    def _evaluate_if_due(self, updates: int) -> None:
        if updates in self._points:
            loca_of(self.eval_env).set_phase(self.phase)
            q = cast(TabularQ, self.model).q_table
            self.scores[self.phase].append(evaluate(q, self.eval_env, self.settings, self.rng))

    def _on_training_start(self) -> None:
        self._points = set(self.settings.evaluation_points(self.phase))
        self._calls = 0
        self._evaluate_if_due(0)

    def _on_step(self) -> bool:
        self._calls += 1  # call k comes after k - 1 updates
        if self._calls > 1:
            self._evaluate_if_due(self._calls - 1)
        return True

    def _on_training_end(self) -> None:
        if self._calls > 0:
            self._evaluate_if_due(self._calls)


def learn_phase(model: BaseAlgorithm, callbacks: CallbackList, phase: str, settings: LoCASettings) -> None:
    """Phase ``phase`` as one ``model.learn(steps, callbacks, reset_num_timesteps=False)``.

    The env takes the phase's task and start states; ``_last_obs = None`` makes SB3's ``learn``
    reset it, so the phase starts with a new episode (as every phase of the reference).
    """
    env = model.get_env()
    assert env is not None
    env.env_method("set_phase", phase)
    evaluation = callbacks.callbacks[0]
    assert isinstance(evaluation, LoCAEvaluation)
    evaluation.phase = phase
    model._last_obs = None  # noqa: SLF001  (SB3's own trigger for a reset in learn)
    model.learn(settings.steps[PHASES.index(phase)], callback=callbacks, reset_num_timesteps=False)


def loca_regret(scores: Any, eval_every: int) -> float:
    """sum over the evaluations of (1 - fraction in the better terminal) x ``eval_every``."""
    return float(np.sum(1.0 - np.asarray(scores, dtype=np.float64)) * eval_every)


#: ``make(env, settings, seed)``: the model learning in ``env`` and its callback (or None)
Factory = Callable[[gym.Env, LoCASettings, int], tuple[BaseAlgorithm, BaseCallback | None]]
#: ``switch(model, callback, settings)``: what continues after phase 1 (a transfer method's new learner)
Switch = Callable[[BaseAlgorithm, BaseCallback | None, LoCASettings], tuple[BaseAlgorithm, BaseCallback | None]]


def _seed(sequence: np.random.SeedSequence) -> int:
    return int(sequence.generate_state(1)[0] % (2**31))


def _callbacks(evaluation: LoCAEvaluation, callback: BaseCallback | None) -> CallbackList:
    return CallbackList([evaluation] if callback is None else [evaluation, callback])


def _copy(
    learner: tuple[BaseAlgorithm, BaseCallback | None, LoCAEvaluation],
) -> tuple[BaseAlgorithm, BaseCallback | None, LoCAEvaluation]:
    """A deep copy of (model, callback, evaluation). SB3 hands callbacks the loop's ``locals`` and
    ``globals`` (modules: no deep copy) again at every ``learn``: they are dropped first."""
    for callback in learner[1:]:
        if callback is not None:
            callback.locals, callback.globals = {}, {}
    return copy.deepcopy(learner)


def _pretrain(
    make: Factory, settings: LoCASettings, stream: np.random.SeedSequence, switch: Switch | None
) -> tuple[BaseAlgorithm, BaseCallback | None, LoCAEvaluation]:
    """Phase 1 of a new learner (then ``switch``'s learner, if any), with its evaluation callback."""
    model, callback = make(settings.env(), settings, _seed(stream))
    evaluation = LoCAEvaluation(settings, settings.env(), stream)
    learn_phase(model, _callbacks(evaluation, callback), "train", settings)
    if switch is not None:
        model, callback = switch(model, callback, settings)
    return model, callback, evaluation


def run_loca(
    make: Factory,
    settings: LoCASettings = LOCA,
    runs: int = 10,
    seed: int = 0,
    switch: Switch | None = None,
) -> dict[str, Any]:
    """The protocol for the learner ``make`` builds: per run, the evaluation scores of each phase,
    the LoCA regret (when phase 3 is scored by success) and the steps an adaptation callback's detector took."""
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ValueError(f"runs={runs!r} must be a positive integer")
    shared_stream, *run_streams = np.random.SeedSequence(seed).spawn(runs + 1)
    shared: tuple[BaseAlgorithm, BaseCallback | None, LoCAEvaluation] | None = None
    records = []
    for run_stream in run_streams:
        pre_stream, post_stream = run_stream.spawn(2)
        if not settings.shared_pretraining:
            shared = _pretrain(make, settings, pre_stream, switch)
        elif shared is None:
            shared = _pretrain(make, settings, shared_stream, switch)
        model, callback, evaluation = _copy(shared) if settings.shared_pretraining else shared
        run_seed = _seed(post_stream)
        model.set_random_seed(run_seed)
        env = model.get_env()
        assert env is not None
        env.seed(run_seed)
        evaluation.rng = make_rng(post_stream)
        detector_before = int(getattr(model, "detector_timesteps", 0))
        callbacks = _callbacks(evaluation, callback)
        for phase in PHASES[1:]:
            learn_phase(model, callbacks, phase, settings)
        record: dict[str, Any] = {"scores": {p: list(v) for p, v in evaluation.scores.items()}}
        record["detector_steps"] = int(getattr(model, "detector_timesteps", 0)) - detector_before
        if settings.metric == "success":
            record["regret"] = loca_regret(evaluation.scores["test"], settings.eval_every)
        records.append(record)
    return {"runs": records, **summary(records)}


def standard_error(values: Any) -> float:
    """The reference's standard error: the population standard deviation over sqrt(runs)."""
    values = np.asarray(values, dtype=np.float64)
    return float(values.std() / math.sqrt(values.size))


def summary(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and standard error of the regret (if any) and of each phase's last and mean score."""
    out: dict[str, Any] = {}
    if "regret" in records[0]:
        regrets = [r["regret"] for r in records]
        out.update(regret=float(np.mean(regrets)), regret_se=standard_error(regrets))
    for phase in PHASES:
        scores = [r["scores"][phase] for r in records]
        if scores[0]:
            final, mean = [s[-1] for s in scores], [float(np.mean(s)) for s in scores]
            out[phase] = {
                "final": float(np.mean(final)),
                "final_se": standard_error(final),
                "mean": float(np.mean(mean)),
                "mean_se": standard_error(mean),
            }
    return out


def optimal_return(settings: LoCASettings, phase: str) -> float:
    """The expected score of an optimal policy (random ties) in ``phase``'s task over the evaluation
    episodes: value iteration on the exact stochastic model, then ``eval_max_steps`` steps of it."""
    env = settings.env()
    loca = loca_of(env)
    loca.set_phase(phase)
    table, outcome = loca.table(), loca.outcome_probabilities()
    gamma = settings.gamma if settings.metric == "return" else 1.0
    v = np.zeros(table.next_state.shape[0])
    for _ in range(10_000):  # Q*(s, a) = sum_b outcome[a, b] (r(s, b) + gamma_true V(s'_b)), to convergence
        q = (table.reward + settings.gamma * np.where(table.terminal, 0.0, v[table.next_state])) @ outcome.T
        v_new = q.max(axis=1)
        if np.abs(v_new - v).max() < 1e-13:
            break
        v = v_new
    best = np.isclose(q, q.max(axis=1, keepdims=True), rtol=0.0, atol=1e-12)
    policy = best / best.sum(axis=1, keepdims=True)  # pi(a | s), ties shared
    scored = evaluation_rewards(env, settings.metric)
    step_value = np.zeros_like(v)  # expected score of the remaining k steps, k = 0 .. eval_max_steps
    for _ in range(settings.eval_steps):
        per_action = (scored + gamma * np.where(table.terminal, 0.0, step_value[table.next_state])) @ outcome.T
        step_value = (policy * per_action).sum(axis=1)
    start = loca.start_states("eval" if settings.columns is not None else "train")
    return float(step_value[start].mean())
