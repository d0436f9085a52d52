"""The sparse neighbourhood search against a brute-force NEI, with a fresh and with a kept (stale) index."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_incrl.core.model import ModelArrays, empty_model, record_transition, update_newest_model
from sb3_incrl.core.neighbourhood import OUTSIDE, PairLog, graph_index, m_degree_neighbourhood, neighbourhood


def random_model(rng: np.random.Generator, n_states: int = 40, n_actions: int = 3) -> ModelArrays:
    """Random recorded pairs, one or two successors each, some pairs never taken."""
    model = empty_model(n_states, n_actions, slots=2)
    for s in range(n_states):
        for a in range(n_actions):
            if rng.random() < 0.8:
                for x in rng.choice(n_states, size=rng.integers(1, 3), replace=False):
                    record_transition(model, s, a, 0.0, int(x), bool(rng.random() < 0.05))
    return model


def brute_force_nei(model: ModelArrays, drift: np.ndarray, m: int) -> np.ndarray:
    """Eq. 6 from its definition: distances to the drift states by relaxation until nothing changes."""
    n_states, n_actions = drift.shape
    big = 10**9
    dist = np.where(drift.any(axis=1), 0, big)
    succ = model.successor
    while True:
        via = np.where(succ >= 0, dist[np.maximum(succ, 0)], big).min(axis=(1, 2)) + 1
        new = np.minimum(dist, via)
        if np.array_equal(new, dist):
            break
        dist = new
    pair = np.where(succ >= 0, dist[np.maximum(succ, 0)], big).min(axis=2) + 1
    pair = np.where(drift, 0, pair)
    return np.where(pair <= m, pair, OUTSIDE)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("m", [0, 1, 3, 40])
def test_sparse_search_equals_the_definition(seed: int, m: int) -> None:
    rng = np.random.default_rng(seed)
    model = random_model(rng)
    drift = (rng.random(model.count.shape) < 0.04) & (model.count > 0)
    expected = brute_force_nei(model, drift, m)
    assert np.array_equal(m_degree_neighbourhood(model, drift, m), expected)
    found = neighbourhood(model, np.flatnonzero(drift), m)
    assert np.all(np.diff(found.nei) >= 0)  # sweep order: drift pairs first, then by degree
    assert sorted(found.pairs.tolist()) == np.flatnonzero(expected != OUTSIDE).tolist()


@pytest.mark.parametrize("seed", range(6))
def test_a_kept_index_with_the_changed_pairs_gives_the_fresh_result(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    before = random_model(rng)
    index = graph_index(before)
    detector = random_model(rng)  # what a detector saw of some pairs: other successors
    changed = np.flatnonzero((rng.random(before.count.shape) < 0.2) & (detector.count > 0))
    replaced = np.zeros(before.count.shape, np.bool_)
    replaced.reshape(-1)[changed] = True  # these pairs now lead elsewhere
    after = update_newest_model(ModelArrays(*(a.copy() for a in before)), detector, changed, replaced)
    drift_pairs = np.unique(np.concatenate([changed[:3], rng.choice(before.count.size, 2)]))
    fresh = neighbourhood(after, drift_pairs, 4)
    kept = neighbourhood(after, drift_pairs, 4, index, changed)
    assert np.array_equal(fresh.pairs, kept.pairs) and np.array_equal(fresh.nei, kept.nei)
    assert fresh.pairs.size > drift_pairs.size  # the search did reach beyond the drift pairs
    assert not index.reached.any() and not index.listed.any()  # marks left clean for the next search


def test_pair_log_keeps_every_pair_in_order_as_it_grows():
    log, expected = PairLog(np.array([7, 3], np.int64)), [7, 3]
    for chunk in (np.arange(10), np.array([], np.int64), np.arange(100, 140), np.array([5])):
        log.extend(chunk.astype(np.int64))
        expected += chunk.tolist()
    assert len(log) == 53
    assert log.pairs.tolist() == expected
    assert log.pairs.dtype == np.int64
