"""Properties that must hold on every world, drift and strategy (hypothesis draws them at random):

- Q stays finite through any drift schedule, whatever the adaptation strategy;
- on a deterministic world whose model is complete, an update that propagates to convergence (the sweep from the
  changed pairs, and the paper's neighbourhood sweep with a degree covering the world) gives the value-iteration
  Q of the newest model;
- the exact test never reports a change on a world that did not change (rewards handed over as float32 included);
- the paper's neighbourhood update leaves Q outside the neighbourhood untouched;
- save -> load -> learn gives the same Q-table, model and exploration as learning on without saving.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from sb3_incrl import IncrementalAdapt, TabularQ
from sb3_incrl.adapt.updates import Remeasure
from sb3_incrl.core.detection import DetectionResult
from sb3_incrl.core.model import DEPARTS, ModelArrays, drift_test, empty_model, record_transition
from sb3_incrl.core.neighbourhood import OUTSIDE
from sb3_incrl.core.propagation import propagate_changes
from sb3_incrl.core.qlearning import EXPLORATIONS
from sb3_incrl.core.scheme import adapt_q_table
from sb3_incrl.envs import value_iteration
from sb3_incrl.envs.drift import DriftSchedule
from sb3_incrl.envs.grid_maze import GridMaze
from stable_baselines3.common.vec_env import DummyVecEnv

#: every example is small: the whole file runs in seconds
FAST = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SLOW_EXAMPLES = settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])


class World(NamedTuple):
    """A deterministic world as tables."""

    next_state: np.ndarray  # int64 (S, A)
    reward: np.ndarray  # float64 (S, A)
    terminal: np.ndarray  # bool (S, A)


#: rewards in [-10, 10] in steps of 0.001 (as the authors' -0.001 step reward: most are not float32 numbers)
REWARDS = st.integers(-10_000, 10_000).map(lambda k: k / 1000)


@st.composite
def worlds(draw: Any, max_states: int = 10) -> World:
    """A random deterministic world: 2-10 states, 1-4 actions, rewards in [-10, 10], some terminal pairs."""
    n_states = draw(st.integers(2, max_states))
    n_actions = draw(st.integers(1, 4))
    shape = (n_states, n_actions)
    flat = n_states * n_actions
    next_state = np.array(draw(st.lists(st.integers(0, n_states - 1), min_size=flat, max_size=flat)), np.int64)
    reward = np.array(draw(st.lists(REWARDS, min_size=flat, max_size=flat)), np.float64)
    terminal = np.array(draw(st.lists(st.booleans(), min_size=flat, max_size=flat)), bool) & (
        np.array(draw(st.lists(st.integers(0, 3), min_size=flat, max_size=flat))) == 0
    )
    return World(next_state.reshape(shape), reward.reshape(shape), terminal.reshape(shape))


@st.composite
def drifted(draw: Any, world: World) -> tuple[World, np.ndarray]:
    """The world after a drift of some pairs (new successor, reward or termination), and the changed pairs (flat)."""
    n_states, n_actions = world.next_state.shape
    pairs = draw(st.lists(st.integers(0, n_states * n_actions - 1), min_size=1, max_size=4, unique=True))
    new = World(world.next_state.copy(), world.reward.copy(), world.terminal.copy())
    for p in pairs:
        s, a = divmod(p, n_actions)
        new.next_state[s, a] = draw(st.integers(0, n_states - 1))
        new.reward[s, a] = draw(REWARDS)
        new.terminal[s, a] = draw(st.booleans())
    return new, np.array(sorted(pairs), np.int64)


def complete_model(world: World, visits: int = 1) -> ModelArrays:
    """The model of every pair of the world, each recorded ``visits`` times."""
    model = empty_model(*world.next_state.shape)
    for s, a in np.ndindex(world.next_state.shape):
        for _ in range(visits):
            record_transition(model, s, a, world.reward[s, a], world.next_state[s, a], world.terminal[s, a])
    return model


def vi_q(world: World, gamma: float) -> np.ndarray:
    return value_iteration(world.next_state, world.reward, world.terminal, gamma, theta=1e-13)[0]


GAMMAS = st.sampled_from([0.0, 0.5, 0.9, 0.95])


# ------------------------------------------------------------------ updates to convergence give value iteration
@FAST
@given(st.data(), GAMMAS)
def test_the_sweep_from_the_changed_pairs_to_convergence_gives_value_iteration_of_the_newest_model(data, gamma) -> None:
    old = data.draw(worlds())
    new, changed = data.draw(drifted(old))
    q = vi_q(old, gamma)
    result = propagate_changes(q, complete_model(new), changed, gamma, theta=1e-12, max_backups=10**7)
    assert result.converged
    np.testing.assert_allclose(q, vi_q(new, gamma), rtol=0, atol=1e-8)


def detection_of(new: World, changed: np.ndarray) -> DetectionResult:
    """What a detector that took every pair of the new world reports: its model, the changed pairs as drift pairs."""
    observed = complete_model(new)
    drift = np.zeros(new.next_state.shape, bool)
    drift.reshape(-1)[changed] = True
    n = drift.size
    return DetectionResult(drift, observed, n, 1, n, n, 1.0, True)


@FAST
@given(st.data(), GAMMAS)
def test_the_paper_update_with_a_neighbourhood_covering_the_world_gives_value_iteration(data, gamma) -> None:
    old = data.draw(worlds())
    new, changed = data.draw(drifted(old))
    n_states = old.next_state.shape[0]
    adaptation = adapt_q_table(
        vi_q(old, gamma), complete_model(old), detection_of(new, changed), n_states, gamma, 1e-12, 10**6
    )
    assert adaptation.sweep.converged
    np.testing.assert_allclose(adaptation.q, vi_q(new, gamma), rtol=0, atol=1e-8)


# ------------------------------------------------------------------ the neighbourhood update is local
@FAST
@given(st.data(), st.integers(0, 3), GAMMAS)
def test_the_paper_update_leaves_q_outside_the_neighbourhood_untouched(data, m, gamma) -> None:
    old = data.draw(worlds())
    new, changed = data.draw(drifted(old))
    shape = old.next_state.shape
    q_old = np.array(data.draw(st.lists(st.floats(-50, 50), min_size=q_size(shape), max_size=q_size(shape))))
    q_old = q_old.reshape(shape)
    adaptation = adapt_q_table(q_old, complete_model(old), detection_of(new, changed), m, gamma, 1e-6, 1000)
    outside = adaptation.nei == OUTSIDE
    np.testing.assert_array_equal(adaptation.q[outside], q_old[outside])
    assert (adaptation.nei.reshape(-1)[changed] == 0).all()  # the drift pairs are the neighbourhood's core
    assert np.isfinite(adaptation.q).all()


def q_size(shape: tuple[int, int]) -> int:
    return shape[0] * shape[1]


# ------------------------------------------------------------------ the exact test on an unchanged world
@FAST
@given(st.data(), st.integers(1, 5))
def test_the_exact_test_never_reports_a_change_on_a_world_that_did_not_change(data, visits) -> None:
    world = data.draw(worlds())
    model = empty_model(*world.next_state.shape)
    pairs = data.draw(st.lists(st.integers(0, world.next_state.size - 1), min_size=1, max_size=30))
    for p in pairs:  # an incomplete record, each pair seen 1..5 times as the learner happened to take it
        s, a = divmod(p, world.next_state.shape[1])
        for _ in range(visits):
            record_transition(model, s, a, world.reward[s, a], world.next_state[s, a], world.terminal[s, a])
    for s, a in np.ndindex(world.next_state.shape):  # every step of the same world, as SB3 hands it over
        for r in (world.reward[s, a], float(np.float32(world.reward[s, a]))):
            verdict = drift_test(model, s, a, r, world.next_state[s, a], world.terminal[s, a], 0.0)
            assert verdict != DEPARTS, (s, a, r, world.reward[s, a])


# ------------------------------------------------------------------ Q stays finite, with every strategy
#: the adaptation strategies of IncrementalAdapt
STRATEGIES: dict[str, Callable[[], dict[str, Any]]] = {
    **{f"exact-{d}": (lambda d=d: {"detector": d}) for d in ("uniform", "local", "none", "route", "local-route")},
    "change": lambda: {"test": "change"},
    "change-remeasure": lambda: {"test": "change", "update": Remeasure()},
}


@st.composite
def layouts(draw: Any) -> str:
    """A random small maze: 2-5 x 2-5 free cells inside a wall, some walls, a start and a goal."""
    rows, cols = draw(st.integers(2, 5)), draw(st.integers(2, 5))
    cells = [[("#" if draw(st.integers(0, 4)) == 0 else ".") for _ in range(cols)] for _ in range(rows)]
    free = [(r, c) for r in range(rows) for c in range(cols)]
    start, goal = draw(st.lists(st.sampled_from(free), min_size=2, max_size=2, unique=True))
    cells[start[0]][start[1]], cells[goal[0]][goal[1]] = "S", "G"
    inner = ["#" + "".join(row) + "#" for row in cells]
    return "\n".join(["#" * (cols + 2), *inner, "#" * (cols + 2)])


@st.composite
def drift_schedules(draw: Any, layout: str) -> list[dict[str, Any]]:
    """1-4 drifts at random steps: obstacles, their removal, slip changes, a moved goal (a reward change)."""
    lines = layout.splitlines()
    cells = [[r, c] for r, line in enumerate(lines) for c, ch in enumerate(line) if ch in ".SG"]
    kinds = st.sampled_from(["add_obstacle", "remove_obstacle", "set_slip", "move_goal"])
    drifts, at = [], 0
    for _ in range(draw(st.integers(1, 4))):
        at += draw(st.integers(1, 150))
        kind = draw(kinds)
        if kind == "set_slip":
            drifts.append({"at_timestep": at, "kind": kind, "p": draw(st.sampled_from([0.0, 0.1, 0.3]))})
        else:
            drifts.append({"at_timestep": at, "kind": kind, "cell": draw(st.sampled_from(cells))})
    return drifts


@SLOW_EXAMPLES
@given(st.data(), st.sampled_from(sorted(STRATEGIES)), st.integers(0, 2**16))
def test_q_stays_finite_through_any_drift_schedule_with_every_strategy(data, strategy, seed) -> None:
    layout = data.draw(layouts())
    try:
        env = DriftSchedule(gym.wrappers.TimeLimit(GridMaze(layout), 200), data.draw(drift_schedules(layout)))
    except ValueError:  # a drift the layout cannot take (an obstacle on the goal, a goal in a wall ...)
        assume(False)
    model = TabularQ("TabularPolicy", DummyVecEnv([lambda: env]), gamma=0.95, seed=seed)
    adapt = IncrementalAdapt(**STRATEGIES[strategy]())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exact test's "varies" on a slippery world: the property is finiteness
        model.learn(800, callback=adapt)
    assert np.isfinite(model.q_table).all()
    assert np.isfinite(model.env_model.arrays.reward_sum).all()


# ------------------------------------------------------------------ save -> load -> learn equals learn
@SLOW_EXAMPLES
@given(layouts(), st.integers(1, 500), st.integers(1, 500), st.integers(0, 2**16), st.sampled_from(sorted(EXPLORATIONS)))
def test_save_load_learn_equals_learn(tmp_path_factory, layout, first, second, seed, exploration) -> None:
    """A loaded model starts a new episode (SB3 keeps no env state in the file), so both continue from a reset."""

    def fresh_env() -> DummyVecEnv:
        return DummyVecEnv([lambda: gym.wrappers.TimeLimit(GridMaze(layout), 100)])

    def fresh() -> TabularQ:
        return TabularQ("TabularPolicy", fresh_env(), gamma=0.9, exploration=exploration, seed=seed)

    straight = fresh().learn(first)
    path = tmp_path_factory.mktemp("model") / "model.zip"
    straight.save(path)
    loaded = TabularQ.load(path, env=fresh_env())
    loaded.learn(second)
    straight.learn(second)
    np.testing.assert_array_equal(loaded.q_table, straight.q_table)
    for got, want in zip(loaded.env_model.arrays, straight.env_model.arrays):
        np.testing.assert_array_equal(got, want)
    assert loaded.exploration_rate == straight.exploration_rate and loaded.num_timesteps == straight.num_timesteps
