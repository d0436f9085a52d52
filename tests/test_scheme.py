"""The scheme's pure functions on the paper's mazes: detection, neighbourhood, sweeping, fusion."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from sb3_incrl.core.detection import detect_drift, detect_drift_on_table
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.core.model import ModelArrays, newest_model
from sb3_incrl.core.neighbourhood import OUTSIDE, m_degree_neighbourhood, sweep_order
from sb3_incrl.core.rng import make_rng
from sb3_incrl.core.scheme import adapt_q_table
from sb3_incrl.core.sweeping import prioritized_sweeping
from sb3_incrl.envs import reachable_states, value_iteration

from conftest import drifted_env, greedy_steps, pretrained, table_of

MAZE = "sb3_incrl/Maze-v0"
SIMPLE = "sb3_incrl/SimpleMaze-v0"
GAMMA, THETA = 0.95, 0.01
UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
SEEDS = range(10)


def state(cell: tuple[int, int], cols: int = 22) -> int:
    return cell[0] * cols + cell[1]


#: Maze-v0, obstacle at (13, 10): the reachable pairs whose reward changed (0 -> -100)
MAZE_DRIFT_PAIRS = {(state((13, 11)), LEFT), (state((14, 10)), UP)}
#: (12, 10)-down changed too, but (11, 9), (11, 10), (12, 10) are sealed off by the obstacle
SEALED_CELLS = {(11, 9), (11, 10), (12, 10)}


def pairs(mask: np.ndarray) -> set[tuple[int, int]]:
    return {(int(s), int(a)) for s, a in np.argwhere(mask)}


def decision_states(table) -> np.ndarray:
    """States the agent can be in after the drift (reachable, not the absorbing goal)."""
    return reachable_states(table.next_state, table.start) & ~table.terminal.all(axis=1)


def full_detection(driver: str, seed: int = 0):
    """rho = 1 cannot be reached after the drift: the detector runs its whole budget."""
    _, model = pretrained(MAZE)
    env = drifted_env(MAZE)
    table = table_of(env)
    budget = 300_000
    if driver == "table":
        return detect_drift_on_table(
            TransitionTable(*table), model, 1.0, budget, 10_000, 0.0,
            make_rng(seed),
        )
    return detect_drift(env, model, 1.0, budget, 10_000, 0.0, make_rng(seed), seed)


@pytest.fixture(scope="module")
def maze_detection():
    return full_detection("table")


# ---------------------------------------------------------------- drift detection (Algorithm 1)
def test_paper_drift_pairs_are_exactly_the_reachable_changed_pairs(maze_detection) -> None:
    _, model = pretrained(MAZE)
    env = drifted_env(MAZE)
    table = table_of(env)
    old_table = table_of(drifted_env(MAZE, cells=[]))
    changed = pairs((model.count > 0) & (old_table.reward != table.reward))
    reachable = reachable_states(table.next_state, table.start)
    assert {p for p in changed if reachable[p[0]]} == MAZE_DRIFT_PAIRS
    # The others: the sealed (12, 10)-down and the obstacle's own (13, 10)-left (a wall bump before).
    assert changed - MAZE_DRIFT_PAIRS == {(state((12, 10)), DOWN), (state((13, 10)), LEFT)}
    assert pairs(maze_detection.drift) == MAZE_DRIFT_PAIRS
    # rho = 1 is out of reach: the budget stops it, and it reports the reachable share it covered.
    assert {tuple(divmod(int(s), 22)) for s in np.flatnonzero(~reachable & ~env.unwrapped.walls.ravel())} == SEALED_CELLS
    n_reachable = int(np.count_nonzero(model.count[reachable]))
    assert (maze_detection.n_sum, n_reachable) == (1040, 1024)
    assert maze_detection.covered == n_reachable
    assert maze_detection.coverage == pytest.approx(1024 / 1040)
    assert not maze_detection.reached
    assert maze_detection.steps == 300_000


def test_both_detector_drivers_agree_step_for_step(maze_detection) -> None:
    on_env = full_detection("env")
    assert on_env._replace(observed=None, drift=None) == maze_detection._replace(observed=None, drift=None)
    assert np.array_equal(on_env.drift, maze_detection.drift)
    for mine, theirs in zip(on_env.observed, maze_detection.observed):
        assert np.array_equal(mine, theirs)


def test_detector_observations_are_the_new_layout(maze_detection) -> None:
    """The newest model (detector where it went, old record elsewhere) is the new layout on reachable pairs."""
    _, model = pretrained(MAZE)
    table = table_of(drifted_env(MAZE))
    newest = newest_model(model, maze_detection.observed)
    for s in np.flatnonzero(decision_states(table)):
        for a in range(4):
            assert newest.count[s, a] > 0
            assert newest.reward_sum[s, a] / newest.count[s, a] == table.reward[s, a]
            assert newest.successor[s, a, 0] == table.next_state[s, a]
            assert newest.successor[s, a, 1] == -1


@pytest.mark.parametrize("seed", SEEDS)
def test_default_rho_stops_early_and_never_marks_a_wrong_pair(seed: int) -> None:
    _, model = pretrained(MAZE, seed)
    table = table_of(drifted_env(MAZE))
    found = detect_drift_on_table(
        TransitionTable(*table), model, 0.95, 200_000, 10_000, 0.0,
        make_rng(100 + seed),
    )
    assert found.reached and found.coverage >= 0.95 and found.steps < 200_000
    assert (state((14, 10)), UP) in pairs(found.drift) <= MAZE_DRIFT_PAIRS


def test_episode_cap_and_reward_tolerance() -> None:
    _, model = pretrained(MAZE)
    table = table_of(drifted_env(MAZE))

    def detect(tolerance: float, episode_cap: int = 10_000, budget: int = 300_000):
        return detect_drift_on_table(
            TransitionTable(*table), model, 1.0, budget, episode_cap,
            tolerance, make_rng(0),
        )

    short = detect(0.0, episode_cap=100, budget=5_000)
    assert short.steps == 5_000 and short.episodes >= 50
    # The moves into the obstacle now bounce back: a successor drift, whatever the reward tolerance.
    assert pairs(detect(100.0).drift) == MAZE_DRIFT_PAIRS
    # A reward-only drift of -100 on one pair of the route: |-100 - 0| = 100 is not above a
    # tolerance of 100, but it is above 99.9.
    original = table_of(gym.make(MAZE))
    reward = original.reward.copy()
    reward[state((13, 11)), LEFT] -= 100.0
    reward_only = TransitionTable(original.next_state, reward, original.terminal, original.start)

    def detect_reward_only(tolerance: float):
        return detect_drift_on_table(reward_only, model, 1.0, 300_000, 10_000, tolerance, make_rng(0))

    assert not detect_reward_only(100.0).drift.any()
    assert pairs(detect_reward_only(99.9).drift) == {(state((13, 11)), LEFT)}


# ---------------------------------------------------------------- m-degree neighbourhood (Eq. 6)
def brute_force_nei(model: ModelArrays, drift: np.ndarray, m: int) -> np.ndarray:
    """Eq. 6 read literally: NEI = 0 for a drift pair, else 1 + least steps from a successor of
    (s, a) to a drift state (any actions, over the model's graph); kept if <= m."""
    n_states, n_actions = drift.shape
    successors = [
        [set(model.successor[s, a][model.successor_count[s, a] > 0].tolist()) for a in range(n_actions)]
        for s in range(n_states)
    ]
    far = 10**9
    distance = np.full(n_states, far)  # least steps from a state to a drift state (Bellman-Ford)
    distance[np.nonzero(drift)[0]] = 0
    changed = True
    while changed:
        changed = False
        for s in range(n_states):
            for a in range(n_actions):
                for x in successors[s][a]:
                    if distance[x] + 1 < distance[s]:
                        distance[s] = distance[x] + 1
                        changed = True
    nei = np.full((n_states, n_actions), OUTSIDE)
    for s in range(n_states):
        for a in range(n_actions):
            if drift[s, a]:
                nei[s, a] = 0
            elif successors[s][a]:
                value = 1 + min(distance[x] for x in successors[s][a])
                if value <= m:
                    nei[s, a] = value
    return nei


@pytest.mark.parametrize("m, size", [(0, 2), (1, 10), (2, 24), (12, 388)])
def test_neighbourhood_matches_brute_force_nei(maze_detection, m: int, size: int) -> None:
    _, model = pretrained(MAZE)
    newest = newest_model(model, maze_detection.observed)
    nei = m_degree_neighbourhood(newest, maze_detection.drift, m)
    assert np.array_equal(nei, brute_force_nei(newest, maze_detection.drift, m))
    assert np.count_nonzero(nei != OUTSIDE) == size
    assert pairs(nei == 0) == MAZE_DRIFT_PAIRS


def test_sweep_order_is_drift_pairs_then_increasing_nei(maze_detection) -> None:
    _, model = pretrained(MAZE)
    newest = newest_model(model, maze_detection.observed)
    nei = m_degree_neighbourhood(newest, maze_detection.drift, 5)
    order = sweep_order(nei)
    flat = nei.reshape(-1)
    assert sorted(order.tolist()) == np.flatnonzero(flat != OUTSIDE).tolist()
    assert {divmod(int(i), 4) for i in order[:2]} == MAZE_DRIFT_PAIRS
    assert np.all(np.diff(flat[order]) >= 0) and flat[order][-1] == 5


# ---------------------------------------------------------------- prioritized sweeping (Algorithm 2)
def test_one_sweep_is_an_in_place_backup_in_sweep_order(maze_detection) -> None:
    q_old, model = pretrained(MAZE)
    newest = newest_model(model, maze_detection.observed)
    order = sweep_order(m_degree_neighbourhood(newest, maze_detection.drift, 5))

    def gauss_seidel(pairs_in_order: np.ndarray) -> np.ndarray:
        q = q_old.copy()
        for idx in pairs_in_order:
            s, a = divmod(int(idx), 4)
            s_next = newest.successor[s, a, 0]  # deterministic maze: one successor
            bootstrap = 0.0 if newest.successor_terminal[s, a, 0] else GAMMA * q[s_next].max()
            q[s, a] = newest.reward_sum[s, a] / newest.count[s, a] + bootstrap
        return q

    once = prioritized_sweeping(q_old, newest, order, GAMMA, THETA, max_sweeps=1)
    assert np.allclose(once.q, gauss_seidel(order), rtol=0, atol=1e-12)
    assert not np.allclose(once.q, gauss_seidel(order[::-1]), rtol=0, atol=1e-6)  # the order matters
    assert (once.sweeps, once.backups, once.converged) == (1, order.size, False)
    assert np.array_equal(once.q.reshape(-1)[np.setdiff1d(np.arange(q_old.size), order)],
                          q_old.reshape(-1)[np.setdiff1d(np.arange(q_old.size), order)])
    full = prioritized_sweeping(q_old, newest, order, GAMMA, THETA, max_sweeps=10_000)
    assert full.converged and full.delta_max < THETA and full.backups == full.sweeps * order.size
    assert prioritized_sweeping(q_old, newest, order[:0], GAMMA, THETA, 10).sweeps == 0


# ---------------------------------------------------------------- the whole scheme after detection
def bellman_fixed_point(table, q_boundary: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """Synchronous value iteration of the new layout on ``inside`` pairs, ``q_boundary`` fixed elsewhere:
    what sweeping E_dn^m to convergence must give (independent of the sweep order)."""
    q = q_boundary.copy()
    continuation = np.where(table.terminal, 0.0, GAMMA)
    for _ in range(10_000):
        new = np.where(inside, table.reward + continuation * q.max(axis=1)[table.next_state], q_boundary)
        if np.abs(new - q).max() < 1e-10:
            return new
        q = new
    raise AssertionError("no fixed point")


def test_large_m_gives_value_iteration_and_the_new_43_step_path(maze_detection) -> None:
    """With the old layout's exact Q, Q_n is the new layout's Q* (m covers the reachable maze)."""
    _, model = pretrained(MAZE)
    table = table_of(drifted_env(MAZE))
    old = table_of(drifted_env(MAZE, cells=[]))
    q_old, _ = value_iteration(old.next_state, old.reward, old.terminal, GAMMA)
    adaptation = adapt_q_table(q_old, model, maze_detection, m=100, gamma=GAMMA, theta=THETA, max_sweeps=10_000)
    q_star, _ = value_iteration(table.next_state, table.reward, table.terminal, GAMMA)
    states = decision_states(table)
    assert adaptation.sweep.converged
    assert np.abs(adaptation.q[states] - q_star[states]).max() < THETA / (1 - GAMMA)
    assert greedy_steps(adaptation.q, table) == table.optimal_steps == 43
    assert greedy_steps(q_old, table) is None  # the old policy walks into the obstacle for ever
    # Every recorded pair but the two entering the goal (terminal: NEI is infinite) is swept.
    inside = adaptation.nei != OUTSIDE
    assert pairs((model.count > 0) & ~inside) == {(state((2, 19)), UP), (state((1, 20)), LEFT)}


def test_pretrained_q_n_is_the_fixed_point_with_the_old_q_outside(maze_detection) -> None:
    """After the paper's alpha = 0.01 pre-training the old Q is not exact: Q_n is the Bellman fixed
    point of E_dn^m with the old Q at its boundary, it is fused into the old Q, and it is greedy-optimal."""
    q_old, model = pretrained(MAZE)
    table = table_of(drifted_env(MAZE))
    for m in (12, 100):
        adaptation = adapt_q_table(q_old, model, maze_detection, m=m, gamma=GAMMA, theta=THETA, max_sweeps=10_000)
        inside = adaptation.nei != OUTSIDE
        states = decision_states(table)
        expected = bellman_fixed_point(table, q_old, inside & states[:, None])
        assert np.abs(adaptation.q[states] - expected[states]).max() < THETA / (1 - GAMMA)
        assert greedy_steps(adaptation.q, table) == 43
        # Fusion: Q_dn on the neighbourhood, the old Q elsewhere.
        assert np.array_equal(adaptation.q[inside], adaptation.sweep.q[inside])
        assert np.array_equal(adaptation.q[~inside], q_old[~inside])
    # The rarely visited (1, 20)-left was still 66 instead of 100 after pre-training; it is outside
    # every neighbourhood, so its error stays (the only pairs more than theta/(1-gamma) off Q*).
    q_star, _ = value_iteration(table.next_state, table.reward, table.terminal, GAMMA)
    off = pairs((np.abs(adaptation.q - q_star) > THETA / (1 - GAMMA)) & states[:, None])
    assert q_old[state((1, 20)), LEFT] < 90
    assert {s for s, _ in off} <= {state((1, 20)), state((2, 20))}


@pytest.mark.parametrize("env_id, m_fails, m_works", [(MAZE, 8, 10), (SIMPLE, 1, 3)])
def test_degree_needed_for_an_optimal_policy_right_after_adaptation(env_id: str, m_fails: int, m_works: int) -> None:
    """The evidence for the default m = 12 (``IncrementalAdapt``'s docstring), on 10 seeds."""
    table = table_of(drifted_env(env_id))
    for seed in SEEDS:
        q_old, model = pretrained(env_id, seed)
        found = detect_drift_on_table(
            TransitionTable(*table), model, 0.95, 200_000, 10_000, 0.0,
            make_rng(100 + seed),
        )

        def steps(m: int) -> int | None:
            return greedy_steps(adapt_q_table(q_old, model, found, m, GAMMA, THETA, 10_000).q, table)

        assert steps(m_fails) != table.optimal_steps
        assert steps(m_works) == steps(12) == table.optimal_steps
