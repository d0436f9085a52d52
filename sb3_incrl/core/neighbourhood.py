"""The m-degree neighbouring environment E_dn^m, Eq. 6 of the paper (SPEC step 3).

NEI between a pair (s, a) and a drift pair (s_d, a_d) is the least number of steps from s
to s_d with a first action a: 0 for the drift pair itself, else 1 + the state distance
from a successor of (s, a) to s_d. A breadth-first search backwards from the drift states,
over the model's transition graph, finds every pair with NEI <= m level by level, so its
cost follows the size of the neighbourhood (plus one linear pass that indexes the
predecessors), never |S| x |drift pairs|.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from sb3_incrl.core.model import ModelArrays

#: NEI of a pair outside the neighbourhood
OUTSIDE = -1


@nb.njit(cache=True)
def predecessor_index(model: ModelArrays) -> tuple[np.ndarray, np.ndarray]:
    """CSR index of the model's graph reversed: for state x, the pairs p*A + a leading to x."""
    n_states, n_actions, slots = model.successor.shape
    indptr = np.zeros(n_states + 1, np.int64)
    for s in range(n_states):
        for a in range(n_actions):
            for k in range(slots):
                x = model.successor[s, a, k]
                if x >= 0:
                    indptr[x + 1] += 1
    for x in range(n_states):
        indptr[x + 1] += indptr[x]
    fill = indptr[:-1].copy()
    pairs = np.empty(indptr[-1], np.int64)
    for s in range(n_states):
        for a in range(n_actions):
            for k in range(slots):
                x = model.successor[s, a, k]
                if x >= 0:
                    pairs[fill[x]] = s * n_actions + a
                    fill[x] += 1
    return indptr, pairs


@nb.njit(cache=True)
def m_degree_neighbourhood(model: ModelArrays, drift: np.ndarray, m: int) -> np.ndarray:
    """NEI of every pair within degree ``m`` of a drift pair, ``OUTSIDE`` for the others.

    ``model`` is the newest model (the drift changes transitions too); ``drift`` the
    boolean (S, A) mask of drift pairs. Pairs of the returned array >= 0 form E_dn^m.
    """
    n_states, n_actions = drift.shape
    nei = np.full((n_states, n_actions), OUTSIDE, np.int64)
    reached = np.zeros(n_states, np.bool_)
    frontier = np.empty(n_states, np.int64)
    size = 0
    for s in range(n_states):
        for a in range(n_actions):
            if drift[s, a]:
                nei[s, a] = 0
                if not reached[s]:
                    reached[s] = True
                    frontier[size] = s
                    size += 1
    if m == 0 or size == 0:
        return nei
    indptr, pairs = predecessor_index(model)
    following = np.empty(n_states, np.int64)
    for level in range(m):  # frontier: states at distance `level` from a drift state
        n_next = 0
        for i in range(size):
            x = frontier[i]
            for j in range(indptr[x], indptr[x + 1]):
                p = pairs[j] // n_actions
                a = pairs[j] % n_actions
                if nei[p, a] == OUTSIDE:
                    nei[p, a] = level + 1
                if not reached[p]:
                    reached[p] = True
                    following[n_next] = p
                    n_next += 1
        frontier, following = following, frontier
        size = n_next
        if size == 0:
            break
    return nei


def sweep_order(nei: np.ndarray) -> np.ndarray:
    """Flat pair indices of E_dn^m, drift pairs first then by increasing NEI (stable by index)."""
    inside = np.flatnonzero(nei.reshape(-1) != OUTSIDE)
    return inside[np.argsort(nei.reshape(-1)[inside], kind="stable")]
