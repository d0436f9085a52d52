"""The m-degree neighbouring environment E_dn^m, Eq. 6 of the paper.

NEI between a pair (s, a) and a drift pair (s_d, a_d) is the least number of steps from s
to s_d with a first action a: 0 for the drift pair itself, else 1 + the state distance
from a successor of (s, a) to s_d. A breadth-first search backwards from the drift states,
over the model's transition graph, finds every pair with NEI <= m level by level.

Its cost follows the size of the neighbourhood: the predecessor index of the model's graph
(:func:`graph_index`, one linear pass) is built once and kept while the model changes, the
pairs whose successors changed since (the detector's observations) being passed beside it;
the search's marks live in the index and are cleared after each search, entry by entry, so a
search allocates and touches nothing in proportion to |S| x |A|.
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

from sb3_incrl.core.model import ModelArrays

#: NEI of a pair outside the neighbourhood
OUTSIDE = -1


class GraphIndex(NamedTuple):
    """The model's graph reversed, as CSR: ``pairs[indptr[x]:indptr[x + 1]]`` are the pairs p * A + a that led to x
    when it was built; ``reached`` (bool[S]) and ``listed`` (bool[S * A]) are the search's marks, all False between
    searches."""

    indptr: np.ndarray
    pairs: np.ndarray
    reached: np.ndarray
    listed: np.ndarray


class Neighbourhood(NamedTuple):
    """E_dn^m sparsely: flat pair indices p * A + a in sweep order (drift pairs first, then by increasing NEI,
    by index within a degree) and the NEI of each."""

    pairs: np.ndarray
    nei: np.ndarray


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


class PairLog:
    """The flat pairs changed since an index was built, in one growing array: reading them at every new pair
    costs nothing (a list turned into an array there would cost O(pairs) each time)."""

    def __init__(self, pairs: np.ndarray | None = None) -> None:
        self._data = np.empty(16, np.int64)
        self._size = 0
        if pairs is not None:
            self.extend(pairs)

    def extend(self, pairs: np.ndarray) -> None:
        """Append ``pairs`` (doubling the array when full: amortized O(1) a pair)."""
        end = self._size + pairs.size
        if end > self._data.size:
            grown = np.empty(max(end, 2 * self._data.size), np.int64)
            grown[: self._size] = self._data[: self._size]
            self._data = grown
        self._data[self._size : end] = pairs
        self._size = end

    @property
    def pairs(self) -> np.ndarray:
        """The pairs so far (a view: valid until the next ``extend``)."""
        return self._data[: self._size]

    def __len__(self) -> int:
        return self._size


def graph_index(model: ModelArrays) -> GraphIndex:
    """The index of ``model`` (O(|S| x |A|) once); valid for later models given the pairs changed since."""
    indptr, pairs = predecessor_index(model)
    n_states, n_actions = model.count.shape
    return GraphIndex(indptr, pairs, np.zeros(n_states, np.bool_), np.zeros(n_states * n_actions, np.bool_))


@nb.njit(cache=True, _nrt=False, inline="always")  # a per-pair leaf: no reference counting, inlined
def leads_to(model: ModelArrays, s: int, a: int, x: int) -> bool:
    for k in range(model.successor.shape[2]):
        if model.successor[s, a, k] == x:
            return True
    return False


@nb.njit(cache=True)
def changed_edges(model: ModelArrays, changed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(successor, pair) of every edge of the changed pairs in ``model``, sorted by successor."""
    n_actions, slots = model.count.shape[1], model.successor.shape[2]
    to = np.empty(changed.size * slots, np.int64)
    pair = np.empty(changed.size * slots, np.int64)
    n = 0
    for p in changed:
        for k in range(slots):
            x = model.successor[p // n_actions, p % n_actions, k]
            if x >= 0:
                to[n] = x
                pair[n] = p
                n += 1
    order = np.argsort(to[:n], kind="mergesort")
    return to[:n][order], pair[:n][order]


@nb.njit(cache=True, _nrt=False)  # inlined per-pair leaves: no reference counting
def _visit(model, index, nei_of, found, n_found, p, x, level):
    """List pair p (a predecessor of x by the index or the changed edges) at NEI ``level`` if it still leads to x."""
    n_actions = model.count.shape[1]
    if not index.listed[p] and leads_to(model, p // n_actions, p % n_actions, x):
        index.listed[p] = True
        found[n_found] = p
        nei_of[n_found] = level
        return n_found + 1
    return n_found


@nb.njit(cache=True)
def _search(model, index, changed, drift_pairs, m):
    n_actions = model.count.shape[1]
    to, via = changed_edges(model, changed)
    capacity = drift_pairs.size + 16
    found = np.empty(capacity, np.int64)
    nei_of = np.empty(capacity, np.int64)
    frontier = np.empty(drift_pairs.size, np.int64)
    n_found = 0
    size = 0
    for p in drift_pairs:
        if not index.listed[p]:
            index.listed[p] = True
            found[n_found] = p
            nei_of[n_found] = 0
            n_found += 1
        s = p // n_actions
        if not index.reached[s]:
            index.reached[s] = True
            frontier[size] = s
            size += 1
    reached_states = frontier[:size].copy()
    n_reached = size
    for level in range(1, m + 1):  # frontier: states at distance level - 1 from a drift state
        following = np.empty(0, np.int64)
        n_next = 0
        for i in range(size):
            x = frontier[i]
            lo = np.searchsorted(to, x)
            hi = np.searchsorted(to, x, side="right")
            need = n_found + (index.indptr[x + 1] - index.indptr[x]) + (hi - lo)
            if need > found.size:
                grown = max(2 * found.size, need)
                found = np.concatenate((found, np.empty(grown - found.size, np.int64)))
                nei_of = np.concatenate((nei_of, np.empty(grown - nei_of.size, np.int64)))
            start = n_found
            for j in range(index.indptr[x], index.indptr[x + 1]):
                n_found = _visit(model, index, nei_of, found, n_found, index.pairs[j], x, level)
            for j in range(lo, hi):
                n_found = _visit(model, index, nei_of, found, n_found, via[j], x, level)
            for j in range(start, n_found):
                p = found[j] // n_actions
                if not index.reached[p]:
                    index.reached[p] = True
                    if n_next == following.size:
                        following = np.concatenate((following, np.empty(max(16, n_next), np.int64)))
                    following[n_next] = p
                    n_next += 1
        if n_reached + n_next > reached_states.size:
            reached_states = np.concatenate((reached_states, np.empty(n_reached + n_next, np.int64)))
        reached_states[n_reached : n_reached + n_next] = following[:n_next]
        n_reached += n_next
        frontier = following
        size = n_next
        if size == 0:
            break
    for j in range(n_found):  # leave the marks clean for the next search
        index.listed[found[j]] = False
    for j in range(n_reached):
        index.reached[reached_states[j]] = False
    return found[:n_found], nei_of[:n_found]


def neighbourhood(
    model: ModelArrays,
    drift_pairs: np.ndarray,
    m: int,
    index: GraphIndex | None = None,
    changed: np.ndarray | None = None,
) -> Neighbourhood:
    """E_dn^m of the flat ``drift_pairs`` in the newest ``model``, found by touching only its pairs.

    ``index`` is :func:`graph_index` of this model or of an earlier one; then ``changed`` must
    hold (flat) every pair whose successors differ from that earlier model. Without an index,
    one is built (O(|S| x |A|)).
    """
    if index is None:
        index, changed = graph_index(model), None
    changed = np.zeros(0, np.int64) if changed is None else np.asarray(changed, np.int64)
    pairs, nei = _search(model, index, changed, np.asarray(drift_pairs, np.int64), int(m))
    order = np.lexsort((pairs, nei))
    return Neighbourhood(pairs[order], nei[order])


def m_degree_neighbourhood(model: ModelArrays, drift: np.ndarray, m: int) -> np.ndarray:
    """NEI of every pair within degree ``m`` of a drift pair, ``OUTSIDE`` for the others (a dense (S, A) array).

    ``model`` is the newest model (the drift changes transitions too); ``drift`` the
    boolean (S, A) mask of drift pairs. Pairs of the returned array >= 0 form E_dn^m.
    """
    found = neighbourhood(model, np.flatnonzero(drift), m)
    nei = np.full(drift.shape, OUTSIDE, np.int64)
    nei.reshape(-1)[found.pairs] = found.nei
    return nei


def sweep_order(nei: np.ndarray) -> np.ndarray:
    """Flat pair indices of E_dn^m, drift pairs first then by increasing NEI (stable by index)."""
    inside = np.flatnonzero(nei.reshape(-1) != OUTSIDE)
    return inside[np.argsort(nei.reshape(-1)[inside], kind="stable")]
