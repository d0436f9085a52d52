"""propagate_changes: prioritized sweeping from the changed pairs as far as values move.

Worlds start well-learned with a complete model (``model_of_table``, Q* of the old table), so the
exact answer after a change is known: Q* of the new table by value iteration.
"""

from __future__ import annotations

import numpy as np
import pytest

from sb3_incrl.core.model import ModelArrays, empty_model, record_transition
from sb3_incrl.core.neighbourhood import changed_edges, graph_index, neighbourhood
from sb3_incrl.core.propagation import heap_pop, heap_push, inconsistent_pairs, propagate_changes, with_predecessors
from sb3_incrl.core.sweeping import sweep_in_place
from sb3_incrl.core.table import TransitionTable
from sb3_incrl.envs import greedy_path
from sb3_incrl.envs.detour import corridor_with_detour
from sb3_incrl.envs.large import LargeGrid, detour_cell, model_of_table, solve_table
from sb3_incrl.envs.loca import EVAL_COLUMNS, TASK_REWARDS, loca_table

from conftest import drifted_env, table_of

GAMMA, THETA = 0.95, 1e-6


def changed_pairs(old: ModelArrays, new: ModelArrays) -> np.ndarray:
    """Flat pairs whose record differs between two one-slot models (the drift pairs of a complete model)."""
    differs = (old.count != new.count) | (old.reward_sum != new.reward_sum)
    differs |= (old.successor != new.successor).any(axis=2) | (old.successor_terminal != new.successor_terminal).any(
        axis=2
    )
    return np.flatnonzero(differs & (new.count > 0))


class Change:
    """A change of a deterministic world: the old Q*, the newest (complete) model, its changed pairs, the new Q*."""

    def __init__(self, before: TransitionTable, after: TransitionTable, gamma: float = GAMMA) -> None:
        self.before, self.after, self.gamma = before, after, gamma
        self.old_model, self.model = model_of_table(before), model_of_table(after)
        self.changed = changed_pairs(self.old_model, self.model)
        self.q_old = solve_table(before, gamma)[0]
        self.q_star, self.v_star = solve_table(after, gamma)
        self.recorded = self.model.count > 0

    def error(self, q: np.ndarray) -> float:
        """The largest |Q - Q*_new| over the pairs the new model records."""
        return float(np.abs(q - self.q_star)[self.recorded].max())

    def greedy_steps(self, q: np.ndarray, before: bool = False, start: int | None = None) -> int | None:
        """Steps of the first-index greedy route from ``start`` (default: the table's) in the new world (the old
        one if ``before``), None if it does not reach a terminal pair."""
        t = self.before if before else self.after
        path = greedy_path(t.next_state, t.terminal, q, t.start if start is None else start, t.next_state.shape[0])
        return len(path) - 1 if t.terminal[path[-2], q[path[-2]].argmax()] else None

    def optimal_steps(self) -> int:
        steps = self.greedy_steps(self.q_star)
        assert steps is not None
        return steps

    def propagate(self, theta: float = THETA, max_backups: int = 10**7, kept_index: bool = True, check: bool = True):
        q = self.q_old.copy()
        index = graph_index(self.old_model) if kept_index else None
        changed = self.changed.astype(np.int64)
        result = propagate_changes(q, self.model, changed, self.gamma, theta, max_backups, index, check=check)
        return q, result

    def neighbourhood_sweep(self, m: int, theta: float = THETA):
        q = self.q_old.copy()
        found = neighbourhood(self.model, self.changed, m)
        return q, sweep_in_place(q, self.model, found.pairs, self.gamma, theta, 100_000)


@pytest.fixture(scope="module")
def corridor() -> Change:
    return Change(corridor_with_detour(), corridor_with_detour(closed=True))


def loca(task: str, width: int = 25, height: int = 4) -> TransitionTable:
    """LoCA's table under ``task``, started in the first evaluation state (row 0, column 10)."""
    t = loca_table(width, height, TASK_REWARDS[task])
    return TransitionTable(t.next_state, t.reward, t.terminal, EVAL_COLUMNS[0])


@pytest.fixture(scope="module")
def far_reward() -> Change:
    return Change(loca("A"), loca("B"), gamma=0.97)


def test_heap_pops_in_decreasing_priority() -> None:
    rng = np.random.default_rng(0)
    values = rng.random(200)
    priority, pair = np.empty(4), np.empty(4, np.int64)
    for i, p in enumerate(values):
        priority, pair = heap_push(priority, pair, i, p, i)
    popped = [heap_pop(priority, pair, 200 - k) for k in range(200)]
    assert popped == list(np.argsort(-values, kind="stable"))


def test_closed_corridor_is_fixed_where_m_12_leaves_stale_values(corridor: Change) -> None:
    """30 -> 56 steps: m = 12 leaves the corridor's far end pointing at the closed cell (the greedy route loops);
    propagation gives Q* of the new table, and so does m = |S| at the cost of every pair."""
    assert corridor.greedy_steps(corridor.q_old, before=True) == 30 and corridor.optimal_steps() == 56
    bound = THETA / (1 - GAMMA)
    q12, sweep12 = corridor.neighbourhood_sweep(12)
    assert sweep12.converged and corridor.greedy_steps(q12) is None
    stale12 = int(np.count_nonzero(np.abs(q12 - corridor.q_star)[corridor.recorded] > bound))
    assert stale12 > 0
    q, result = corridor.propagate()
    assert result.converged and result.delta_max < THETA
    assert corridor.error(q) <= bound
    assert corridor.greedy_steps(q) == 56
    q_all, sweep_all = corridor.neighbourhood_sweep(corridor.q_old.shape[0])
    assert corridor.greedy_steps(q_all) == 56
    assert result.backups_computed < sweep_all.backups_computed / 2


def test_compute_follows_the_pairs_whose_values_move() -> None:
    """A 101 x 101 maze with loops, an obstacle on its route's bottleneck: a few hundred pairs move out of 40,804;
    propagation computes a handful of backups per moved pair, with the index kept from before the drift."""
    env = LargeGrid(size=101, seed=0, kind="maze")
    before = env.table()
    env.add_obstacle(detour_cell(env))
    change = Change(before, env.table(), gamma=0.99)
    q, result = change.propagate(theta=1e-12)
    moved = int(np.count_nonzero(q != change.q_old))
    assert result.converged and change.error(q) <= 1e-12 / (1 - 0.99)
    assert 0 < moved < q.size / 20
    assert result.backups_computed <= 5 * moved


def test_far_reward_change_is_fixed_where_m_12_leaves_stale_values(far_reward: Change) -> None:
    """LoCA: the right terminal pays 1 instead of 4, so the evaluation states (columns 10-14) now prefer the left
    one; m = 12 around the changed pairs (column 24) does not reach columns 10 and 11, which keep heading right,
    and columns 12-14 inside it are swept against those stale values: every evaluation state is wrong."""
    starts = [row * 25 + col for col in EVAL_COLUMNS for row in range(4)]
    assert [far_reward.greedy_steps(far_reward.q_old, before=True, start=s) for s in starts[:4]] == [15] * 4
    assert [far_reward.greedy_steps(far_reward.q_star, start=s) for s in starts[:4]] == [11] * 4  # to the left
    q12, _ = far_reward.neighbourhood_sweep(12)
    wrong = [s for s in starts if far_reward.greedy_steps(q12, start=s) != far_reward.greedy_steps(far_reward.q_star, start=s)]
    assert wrong == starts
    q, result = far_reward.propagate()
    assert result.converged and far_reward.error(q) <= THETA / (1 - far_reward.gamma)
    for s in starts:
        assert far_reward.greedy_steps(q, start=s) == far_reward.greedy_steps(far_reward.q_star, start=s)


def test_pairs_whose_value_does_not_move_are_never_written(corridor: Change, far_reward: Change) -> None:
    for change in (corridor, far_reward):
        q, result = change.propagate()
        still = np.abs(change.q_star - change.q_old) == 0.0
        assert np.array_equal(q[still], change.q_old[still])
        written = int(np.count_nonzero(q != change.q_old))
        assert 0 < written <= result.backups
        assert np.count_nonzero(still & change.recorded) > 0


def test_a_kept_index_and_a_fresh_one_give_the_same_q(corridor: Change) -> None:
    q_kept, kept = corridor.propagate(kept_index=True)
    q_fresh, fresh = corridor.propagate(kept_index=False)
    assert np.array_equal(q_kept, q_fresh) and kept.backups == fresh.backups


@pytest.mark.parametrize("kept_index", [True, False])
def test_unchecked_arguments_give_the_checked_result(corridor: Change, kept_index: bool) -> None:
    """check=False (a caller's own arrays, as IncrementalAdapt's continual plans pass them) skips only the checks:
    the same Q and counts, and the new Q* reached."""
    (q_checked, checked), (q_unchecked, unchecked) = (
        corridor.propagate(kept_index=kept_index, check=check) for check in (True, False)
    )
    assert np.array_equal(q_checked, q_unchecked) and checked[1:] == unchecked[1:]
    assert checked.backups > 0 and corridor.error(q_unchecked) < 1e-4


def test_the_index_marks_are_left_clean(corridor: Change) -> None:
    index = graph_index(corridor.old_model)
    propagate_changes(corridor.q_old.copy(), corridor.model, corridor.changed, GAMMA, THETA, 50, index)
    assert not index.listed.any() and not index.reached.any()


def test_the_budget_stops_it_unconverged(corridor: Change) -> None:
    q, result = corridor.propagate(max_backups=25)
    assert result.backups == 25 and not result.converged and result.delta_max >= THETA
    assert np.count_nonzero(q != corridor.q_old) <= 25


def test_maze_paper_drift_gives_value_iteration_q() -> None:
    before, after = table_of(drifted_env("sb3_incrl/Maze-v0", cells=[])), table_of(drifted_env("sb3_incrl/Maze-v0"))
    change = Change(TransitionTable(*before), TransitionTable(*after))
    q, result = change.propagate()
    assert result.converged and change.error(q) <= THETA / (1 - GAMMA)
    assert change.greedy_steps(q) == change.optimal_steps() == 43


def test_stochastic_records_reach_the_fixed_point_of_a_full_sweep() -> None:
    """Random two-successor records; some pairs' rewards change: propagating equals sweeping every pair."""
    rng = np.random.default_rng(3)
    n_states, n_actions = 60, 3
    model = empty_model(n_states, n_actions, 2)
    for s in range(n_states):
        for a in range(n_actions):
            for _ in range(int(rng.integers(1, 5))):
                s2 = int(rng.integers(0, n_states)) if rng.random() < 0.5 else (s + a + 1) % n_states
                record_transition(model, s, a, float(rng.normal()), s2, bool(rng.random() < 0.05))
    everything = np.arange(n_states * n_actions)
    q_old = np.zeros((n_states, n_actions))
    sweep_in_place(q_old, model, everything, 0.9, 1e-12, 100_000)
    index = graph_index(model)
    changed = rng.choice(everything, 5, replace=False)
    for p in changed:
        model.reward_sum[p // n_actions, p % n_actions] += 3.0
    q_full = q_old.copy()
    sweep_in_place(q_full, model, everything, 0.9, 1e-12, 100_000)
    q = q_old.copy()
    result = propagate_changes(q, model, changed, 0.9, 1e-9, 10**6, index)
    assert result.converged
    assert np.abs(q - q_full).max() <= 1e-9 / (1 - 0.9)
    assert np.abs(q_full - q_old).max() > 1.0


def test_bad_input_is_refused_before_compiled_code(corridor: Change) -> None:
    q, model, changed = corridor.q_old.copy(), corridor.model, corridor.changed
    with pytest.raises(ValueError, match="outside"):
        propagate_changes(q, model, np.array([q.size]), GAMMA, THETA, 10)
    with pytest.raises(ValueError, match="min -1"):
        propagate_changes(q, model, np.array([3, -1], np.int32), GAMMA, THETA, 10)
    for not_pairs in (np.array([0.5]), np.array([True])):
        with pytest.raises(TypeError, match="flat pair indices"):
            propagate_changes(q, model, not_pairs, GAMMA, THETA, 10)
    with pytest.raises(ValueError, match="theta"):
        propagate_changes(q, model, changed, GAMMA, 0.0, 10)
    with pytest.raises(ValueError, match="gamma"):
        propagate_changes(q, model, changed, 1.5, THETA, 10)
    with pytest.raises(ValueError, match="max_backups"):
        propagate_changes(q, model, changed, GAMMA, THETA, 0)
    with pytest.raises(ValueError, match="states"):
        propagate_changes(q[:-1].copy(), model, changed, GAMMA, THETA, 10)
    with pytest.raises(TypeError, match="float64"):
        propagate_changes(q.astype(np.float32), model, changed, GAMMA, THETA, 10)
    with pytest.raises(ValueError, match="index"):
        propagate_changes(q, model, changed, GAMMA, THETA, 10, graph_index(model_of_table(loca("A"))))
    frozen = q.copy()
    frozen.flags.writeable = False
    with pytest.raises(ValueError, match="read-only"):
        propagate_changes(frozen, model, changed, GAMMA, THETA, 10)
    assert np.array_equal(q, corridor.q_old)


def test_same_input_same_numbers(far_reward: Change) -> None:
    (q1, r1), (q2, r2) = far_reward.propagate(), far_reward.propagate()
    assert np.array_equal(q1, q2) and r1[1:] == r2[1:]


def test_pairs_the_model_never_recorded_are_skipped(corridor: Change) -> None:
    """A wall cell's pairs (count 0: no backup defined) among the changed pairs write nothing, never a NaN."""
    unrecorded = np.flatnonzero(corridor.model.count == 0)[:8]
    q = corridor.q_old.copy()
    result = propagate_changes(q, corridor.model, unrecorded, GAMMA, THETA, 100)
    assert result.converged and result.backups == 0 and np.array_equal(q, corridor.q_old)


def chain(n: int, goal_reward: float) -> TransitionTable:
    """n states in a row, one action: a step right, the last one to the goal (terminal, ``goal_reward``)."""
    next_state = np.minimum(np.arange(n) + 1, n - 1).reshape(n, 1)
    reward = np.zeros((n, 1))
    reward[-1, 0] = goal_reward
    terminal = np.zeros((n, 1), np.bool_)
    terminal[-1, 0] = True
    return TransitionTable(next_state, reward, terminal, 0)


@pytest.mark.parametrize("rtol, reached", [(1e-3, True), (np.inf, False)])
def test_a_relative_threshold_follows_a_change_where_values_are_smaller_than_theta(rtol, reached) -> None:
    """The goal's reward halves at the end of a 1,500-step chain (gamma 0.99): 1,000 steps away the change is
    50 x 0.99^1000 = 2e-3, at the start 1e-5, below theta 1e-3, yet half the value. Relative to the value it
    reaches the start; theta alone stops short of it."""
    n, gamma = 1500, 0.99
    change = Change(chain(n, 100.0), chain(n, 50.0), gamma)
    q = change.q_old.copy()
    result = propagate_changes(q, change.model, change.changed, gamma, 1e-3, 10**6, rtol=rtol, atol=1e-12)
    assert result.converged
    assert np.isclose(q[0, 0], (change.q_star if reached else change.q_old)[0, 0], rtol=1e-9)
    assert result.backups == (n if reached else 1 + int(np.log(1e-3 / 50) / np.log(gamma)))


def test_tolerances_are_checked(corridor: Change) -> None:
    q, model, changed = corridor.q_old.copy(), corridor.model, corridor.changed
    with pytest.raises(ValueError, match="rtol"):
        propagate_changes(q, model, changed, GAMMA, THETA, 10, rtol=0.0)
    with pytest.raises(ValueError, match="atol"):
        propagate_changes(q, model, changed, GAMMA, THETA, 10, rtol=1e-3, atol=-1.0)


def test_a_value_moved_before_the_propagation_reaches_the_predecessors() -> None:
    """Q-learning's step on a pair the record did not hold yet (here: from its initial 4 down to 2) moves V(s)
    outside the propagation; the seed's own backup then leaves V(s) where it is, and the predecessors must still
    be backed up (an optimistic initial value once left Q above its record there, and LoCA's 12 x 25 grid lost
    every evaluation)."""
    model = empty_model(3, 2)
    record_transition(model, 0, 0, 0.0, 1, False)  # 0 -> 1
    record_transition(model, 1, 1, 3.0, 2, True)  # 1 -> the goal, reward 3
    q = np.array([[GAMMA * 4.0, 0.0], [4.0, 3.0], [0.0, 0.0]])  # (1, 0) untried at its initial 4: V(1) = 4
    q[1, 0] = 2.0  # the learner takes (1, 0), Q-learning lowers it; then the record gains it (a dead end)
    record_transition(model, 1, 0, 0.0, 2, True)
    result = propagate_changes(q, model, np.array([1 * 2 + 0]), GAMMA, THETA, 1000)
    assert q[1, 0] == 0.0 and q[1, 1] == 3.0
    assert q[0, 0] == pytest.approx(GAMMA * 3.0)  # V(1) fell from 4 to 3 before the propagation began
    assert result.backups == 2


def test_lagging_seeds_are_the_pairs_q_lags_the_model_at(corridor: Change) -> None:
    """``lagging=True`` starts also from every pair whose value is not the newest model's, found in the same call:
    the same Q as seeding those pairs by hand (``inconsistent_pairs``), and Q* of the new table, where the changed
    pairs alone leave a value Q-learning left behind (here: pairs far from the change, lowered by 1)."""
    lagged = corridor.q_old.copy()
    still = np.abs(corridor.q_star - corridor.q_old).max(axis=1) == 0  # states whose values the change does not move
    successor = corridor.model.successor[:, :, 0]
    away = corridor.recorded & still[:, None] & still[np.maximum(successor, 0)]
    far = np.flatnonzero(away.reshape(-1))[::20][:5]
    assert far.size == 5
    lagged.reshape(-1)[far] -= 1.0
    by_hand, at_once, changed_only = lagged.copy(), lagged.copy(), lagged.copy()
    seeds = np.union1d(corridor.changed, inconsistent_pairs(by_hand, corridor.model, GAMMA, THETA))
    propagate_changes(by_hand, corridor.model, seeds, GAMMA, THETA, 10**7)
    result = propagate_changes(at_once, corridor.model, corridor.changed, GAMMA, THETA, 10**7, lagging=True)
    propagate_changes(changed_only, corridor.model, corridor.changed, GAMMA, THETA, 10**7)
    assert result.converged
    np.testing.assert_array_equal(at_once, by_hand)
    assert corridor.error(at_once) < 1e-4
    assert corridor.error(changed_only) > 0.5  # the lowered pairs away from the change stay lowered


def test_seeds_with_predecessors_are_every_pair_leading_to_a_seed_s_state() -> None:
    """``with_predecessors`` (the seeds of a plan, filled without numba's lists): the seeds and every recorded pair
    that leads to a seed's state, sorted and distinct, as a brute-force scan of the record gives them; with the
    index of an older record and the edges gained since it was built (``changed_edges``), and with repeated
    seeds."""
    rng = np.random.default_rng(3)
    n_states, n_actions = 40, 3
    model = empty_model(n_states, n_actions, slots=3)
    for _ in range(150):
        record_transition(
            model, int(rng.integers(n_states)), int(rng.integers(n_actions)), 0.0, int(rng.integers(n_states)), False
        )
    index = graph_index(model)  # built here; the record then gains edges the index does not hold
    gained = []
    for _ in range(60):
        s, a = int(rng.integers(n_states)), int(rng.integers(n_actions))
        if model.count[s, a] > 0 and (model.successor[s, a] < 0).any():
            record_transition(model, s, a, 0.0, int(rng.integers(n_states)), False)
            gained.append(s * n_actions + a)
    assert len(gained) > 10
    to, via = changed_edges(model, np.array(gained, np.int64))
    seeds = rng.integers(n_states * n_actions, size=25).astype(np.int64)
    seeds = np.concatenate((seeds, seeds[:5]))  # repeated seeds
    leads = (model.successor[:, :, :, None] == (seeds // n_actions)[None, None, None, :]).any(axis=(2, 3))
    expected = np.union1d(seeds, np.flatnonzero(leads.reshape(-1)))
    got = with_predecessors(model, index, seeds, to, via)
    np.testing.assert_array_equal(got, expected)
    assert with_predecessors(model, index, np.zeros(0, np.int64), to, via).size == 0
