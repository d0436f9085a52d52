"""Propagating a change as far as values move: prioritized sweeping from the changed pairs (Moore & Atkeson).

The paper sweeps a fixed m-degree neighbourhood of the drift pairs
(:mod:`sb3_incrl.core.neighbourhood`, :func:`~sb3_incrl.core.sweeping.sweep_in_place`); a detour
longer than m leaves stale values just outside it, and a far reward change needs an m as large
as the distance to the agent. Here there is no radius: Moore & Atkeson's prioritized sweeping
over the newest model, started from the pairs whose record changed.

1. Seed: each changed pair whose expected backup differs from its Q by more than is
   :func:`negligible` is queued, its priority that difference.
2. Back up the top pair (:func:`~sb3_incrl.core.sweeping.expected_backup`), written in place.
3. If that moved V(s) = max_a Q(s, a), each predecessor pair of s (from a kept
   :class:`~sb3_incrl.core.neighbourhood.GraphIndex`) is checked: its backup is computed and, if
   its change is not negligible, it is queued with that change as priority.
4. Until the queue is empty (every pair's Bellman residual negligible: with an absolute theta, Q is
   within theta / (1 - gamma) of the newest model's optimum, given an old Q that was a fixed point
   elsewhere) or ``max_backups`` pairs were written (``converged = False``).

Negligible is below ``theta`` (absolute), or with ``rtol`` below that fraction of the value where
that is smaller, never below ``atol``. An absolute theta stops a change where the values are
small, far from the reward (100 x 0.99^1000 = 4e-3): there the change itself is smaller than
theta while it still decides the greedy route. A change relative to its value keeps its size as
it propagates, so a relative threshold follows it as far as it matters, at any distance.

The cost is the pairs written and their predecessors: a pair whose value does not move is never
written, a state whose value does not move queues nothing, and nothing is allocated or touched in
proportion to |S| x |A| (the queue's marks are the index's ``listed`` marks, cleared entry by
entry, and a popped pair's value is recomputed, so a stale entry costs one backup).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from sb3_incrl.core.model import ModelArrays
from sb3_incrl.core.neighbourhood import GraphIndex, changed_edges, graph_index, leads_to
from sb3_incrl.core.optimism import NO_OPTIMISM, Optimism, optimistic_value
from sb3_incrl.core.qlearning import row_max
from sb3_incrl.core.sweeping import SweepResult, expected_backup
from sb3_incrl.validation import checked_pairs


@nb.njit(cache=True, inline="always")
def heap_push(priority: np.ndarray, pair: np.ndarray, size: int, p: float, x: int) -> tuple[np.ndarray, np.ndarray]:
    """Push ``x`` with priority ``p`` onto the max-heap ``priority[:size]`` / ``pair[:size]`` (grown if full);
    returns the arrays (the caller's size grows by one)."""
    if size == priority.size:
        priority, pair = heap_grown(priority, pair)
    heap_insert(priority, pair, size, p, x)
    return priority, pair


@nb.njit(cache=True, inline="always")
def heap_grown(priority: np.ndarray, pair: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The heap's arrays with twice the room."""
    return (
        np.concatenate((priority, np.empty(priority.size, np.float64))),
        np.concatenate((pair, np.empty(pair.size, np.int64))),
    )


@nb.njit(cache=True, _nrt=False, inline="always")
def heap_insert(priority: np.ndarray, pair: np.ndarray, size: int, p: float, x: int) -> None:
    """Push ``x`` with priority ``p`` onto the max-heap ``priority[:size]`` / ``pair[:size]``, which has room."""
    i = size
    while i > 0:
        parent = (i - 1) // 2
        if priority[parent] >= p:
            break
        priority[i] = priority[parent]
        pair[i] = pair[parent]
        i = parent
    priority[i] = p
    pair[i] = x


@nb.njit(cache=True, inline="always")
def heap_pop(priority: np.ndarray, pair: np.ndarray, size: int) -> int:
    """Remove the top of the max-heap ``priority[:size]`` and return its pair (the caller's size shrinks by one)."""
    top = pair[0]
    size -= 1
    p, x = priority[size], pair[size]
    i = 0
    while True:
        child = 2 * i + 1
        if child >= size:
            break
        if child + 1 < size and priority[child + 1] > priority[child]:
            child += 1
        if priority[child] <= p:
            break
        priority[i] = priority[child]
        pair[i] = pair[child]
        i = child
    if size > 0:
        priority[i] = p
        pair[i] = x
    return top


@nb.njit(cache=True, _nrt=False, inline="always")  # a per-pair leaf: no reference counting
def residual(
    q: np.ndarray, model: ModelArrays, s: int, a: int, gamma: float, opt: Optimism, v: np.ndarray
) -> tuple[float, float]:
    """(value of pair (s, a), |value - Q(s, a)|): its expected backup, or Q(s, a) for a pair the model never
    recorded; raised to its :func:`~sb3_incrl.core.optimism.optimistic_value` where that is larger. The backup
    bootstraps from ``v``'s rows: Q itself, or in a pass that writes nothing, V = max_a Q as a (S, 1) table
    (the same maxima, found once per state instead of once per successor of every pair). The pair comes as
    (s, a): dividing a flat index costs more than the backup in the loops over pairs."""
    value = q[s, a] if model.count[s, a] == 0 else expected_backup(v, model, s, a, gamma)
    value = max(value, optimistic_value(q, model, opt, s, a, gamma))
    return value, abs(value - q[s, a])


@nb.njit(cache=True, _nrt=False, inline="always")  # a per-pair leaf: no reference counting, inlined
def negligible(change: float, value: float, old: float, theta: float, rtol: float, atol: float) -> bool:
    """Whether a backup that moves a value from ``old`` to ``value`` by ``change`` is below the threshold:
    ``theta``, or ``rtol`` x the larger |value| where that is smaller (values far from the reward), never below
    ``atol``. A relative change keeps its size as it propagates (a value and its change both shrink by gamma per
    step), so a relative threshold follows a change as far as it moves a greedy choice, at any distance."""
    return change < max(atol, min(theta, rtol * max(abs(value), abs(old))))


@nb.njit(cache=True, _nrt=False, inline="always")
def check_and_queue(q, model, index, priority, pair, size, x, s, a, gamma, theta, rtol, atol, opt):
    """Compute the backup of flat pair x = (s, a); queue x (marked in ``index.listed``) if its change is not
    :func:`negligible` (the heap has room).

    Returns (heap size, the change left behind: 0 if queued).
    """
    value, change = residual(q, model, s, a, gamma, opt, q)
    if negligible(change, value, q[s, a], theta, rtol, atol):
        return size, change
    index.listed[x] = True
    heap_insert(priority, pair, size, change, x)
    return size + 1, 0.0


@nb.njit(cache=True)
def _propagate(q, model, index, seeds, to, via, gamma, theta, rtol, atol, max_backups, opt):
    """The queue loop (:func:`_queue_seeds`, :func:`_queue_loop`: no allocation, no reference counting), the heap
    grown whenever the next backup could queue more than it has room for; returns (pairs written, backups computed,
    largest residual left, converged)."""
    priority = np.empty(max(16, 2 * seeds.size), np.float64)  # room for every seed
    pair = np.empty(priority.size, np.int64)
    size, computed, left = _queue_seeds(q, model, index, priority, pair, seeds, gamma, theta, rtol, atol, opt)
    written = 0
    while True:
        size, computed, written, left, room = _queue_loop(
            q, model, index, priority, pair, size, to, via, gamma, theta, rtol, atol, max_backups, opt, computed,
            written, left,
        )  # fmt: skip
        if room == 0:
            break
        while priority.size < room:
            priority, pair = heap_grown(priority, pair)
    converged = True
    for i in range(size):  # what the budget left queued; every marked pair is in the heap
        if index.listed[pair[i]]:
            converged = False
            left = max(left, priority[i])
            index.listed[pair[i]] = False  # leave the marks clean for the next search
    return written, computed, left, converged


@nb.njit(cache=True, _nrt=False)
def _queue_seeds(q, model, index, priority, pair, seeds, gamma, theta, rtol, atol, opt):
    """Step 1: each seed not yet queued checked and queued; returns (heap size, backups computed, largest change
    left behind)."""
    size = computed = 0
    left = 0.0
    for x in seeds:
        if not index.listed[x]:
            s, a = x // q.shape[1], x % q.shape[1]
            size, change = check_and_queue(
                q, model, index, priority, pair, size, x, s, a, gamma, theta, rtol, atol, opt
            )
            computed += 1
            left = max(left, change)
    return size, computed, left


@nb.njit(cache=True, _nrt=False, inline="always")
def predecessor_span(index: GraphIndex, to: np.ndarray, s: int) -> tuple[int, int]:
    """Where the candidate predecessors of state ``s`` lie: (lo, n), the index's pairs of s, then the pairs changed
    since it was built (``via[lo:]``, sorted by state in ``to``); n candidates in all."""
    lo = int(np.searchsorted(to, s))
    return lo, int(index.indptr[s + 1] - index.indptr[s]) + int(np.searchsorted(to, s, side="right")) - lo


@nb.njit(cache=True, _nrt=False, inline="always")
def predecessor(index: GraphIndex, via: np.ndarray, s: int, lo: int, k: int) -> int:
    """The k-th candidate predecessor pair of ``s`` (:func:`predecessor_span`); whether it still leads to s is the
    caller's check (``leads_to``)."""
    start, stop = index.indptr[s], index.indptr[s + 1]
    return index.pairs[start + k] if start + k < stop else via[lo + k - (stop - start)]


@nb.njit(cache=True, _nrt=False)
def _queue_loop(
    q, model, index, priority, pair, size, to, via, gamma, theta, rtol, atol, max_backups, opt, computed, written, left
):  # fmt: skip
    """Steps 2-4 until the queue is empty or ``max_backups`` pairs are written, or until the top pair's backup
    could queue more pairs than the heap has room for; returns (heap size, backups computed, pairs written,
    largest change left behind, the room needed: 0 when done)."""
    n_actions = q.shape[1]
    while size > 0 and written < max_backups:
        s = pair[0] // n_actions  # the top pair's state: its backup may queue each of its predecessors
        lo, n = predecessor_span(index, to, s)
        room = size + n
        if room > priority.size:
            return size, computed, written, left, room
        x = heap_pop(priority, pair, size)
        size -= 1
        if not index.listed[x]:  # a stale duplicate of a pair already backed up
            continue
        index.listed[x] = False
        a = x - s * n_actions
        value, change = residual(q, model, s, a, gamma, opt, q)
        computed += 1
        if negligible(change, value, q[s, a], theta, rtol, atol):
            left = max(left, change)
            continue
        before = row_max(q, s)
        q[s, a] = value
        written += 1
        if row_max(q, s) == before:
            continue  # V(s) did not move: no predecessor's backup changed
        for k in range(n):
            p = predecessor(index, via, s, lo, k)
            if index.listed[p]:
                continue
            ps = p // n_actions
            pa = p - ps * n_actions
            if leads_to(model, ps, pa, s):
                size, change = check_and_queue(
                    q, model, index, priority, pair, size, p, ps, pa, gamma, theta, rtol, atol, opt
                )
                computed += 1
                left = max(left, change)
    return size, computed, written, left, 0


@nb.njit(cache=True)
def _propagate_arrays(
    q, raised, count, reward_sum, reward_last, successor, successor_count, successor_terminal, indptr, pairs, reached,
    listed, seeds, lagging, edges, gamma, theta, rtol, atol, max_backups, last, now, kappa, base, cap,
):  # fmt: skip
    """:func:`_propagate` with the model, the index and the optimism passed array by array (numba types a tuple of
    arrays in Python, microseconds a call, and a continual update propagates at many steps); with a non-empty
    ``raised``, ``q`` is propagated without the optimism, then ``raised`` with it. ``lagging``: each table's seeds
    also hold its own lagging pairs (:func:`_lagging_into`, in the same call), else both start from ``seeds``.
    Returns q's (pairs written, backups computed, largest residual left, converged) and the pairs written in
    ``raised``."""
    model = ModelArrays(count, reward_sum, reward_last, successor, successor_count, successor_terminal)
    index = GraphIndex(indptr, pairs, reached, listed)
    opt = Optimism(last, now, kappa, base, cap)
    q_opt = opt if raised.shape[0] == 0 else Optimism(last, 0, 0.0, 0.0, np.inf)  # (kappa 0: no pair is optimistic)
    to, via = changed_edges(model, edges)
    q_seeds = _table_seeds(q, model, index, seeds, lagging, to, via, gamma, theta, rtol, atol, q_opt)
    written, computed, left, converged = _propagate(q, model, index, q_seeds, to, via, gamma, theta, rtol, atol,
                                                    max_backups, q_opt)  # fmt: skip
    if raised.shape[0] == 0:
        return written, computed, left, converged, 0
    raised_seeds = (
        _table_seeds(raised, model, index, seeds, True, to, via, gamma, theta, rtol, atol, opt) if lagging else q_seeds
    )
    more = _propagate(raised, model, index, raised_seeds, to, via, gamma, theta, rtol, atol, max_backups, opt)[0]
    return written, computed, left, converged, more


@nb.njit(cache=True)
def _table_seeds(q, model, index, seeds, lagging, to, via, gamma, theta, rtol, atol, opt):
    """Where the propagation in table ``q`` starts: ``seeds`` (with ``lagging``, also the pairs whose residual in ``q``
    is not negligible) and their states' recorded predecessors (:func:`with_predecessors`)."""
    if lagging:
        seeds = np.concatenate((seeds, _inconsistent(q, model, gamma, theta, rtol, atol, opt)))
    return with_predecessors(model, index, seeds, to, via)


@nb.njit(cache=True)
def with_predecessors(model: ModelArrays, index: GraphIndex, seeds: np.ndarray, to: np.ndarray, via: np.ndarray):
    """The seeds and every recorded pair that leads to a seed's state. A seed's own backup may leave V(s) where
    it is while V(s) has already moved since its predecessors were last backed up: Q-learning's step on a pair
    the record did not hold yet (an untried pair at its initial value, a pair whose outcome changed) moves V(s)
    outside the propagation, which compares V(s) only before and after its own writes."""
    n_actions = model.count.shape[1]
    room = seeds.size
    for x in seeds:
        room += predecessor_span(index, to, x // n_actions)[1]
    out = np.empty(room, np.int64)  # (an array, not a list: numba's lists and np.unique cost microseconds a plan)
    out = out[: _with_predecessors_into(model, index, seeds, to, via, out)]
    out.sort()
    return out[: _dedupe_sorted(out)]


@nb.njit(cache=True, _nrt=False)  # the loop over candidates: no reference counting
def _with_predecessors_into(model, index, seeds, to, via, out) -> int:
    """Write into ``out`` the seeds, then each recorded pair that leads to a seed's state; how many."""
    n_actions = model.count.shape[1]
    for n in range(seeds.size):
        out[n] = seeds[n]
    n = seeds.size
    for x in seeds:
        s = x // n_actions
        lo, span = predecessor_span(index, to, s)
        for k in range(span):
            p = predecessor(index, via, s, lo, k)
            if leads_to(model, p // n_actions, p % n_actions, s):
                out[n] = p
                n += 1
    return n


@nb.njit(cache=True, _nrt=False)
def _dedupe_sorted(a: np.ndarray) -> int:
    """Compact the sorted ``a`` to its distinct values, in place; how many (np.unique without numba's lists)."""
    if a.size == 0:
        return 0
    n = 1
    for i in range(1, a.size):
        if a[i] != a[n - 1]:
            a[n] = a[i]
            n += 1
    return n


#: ``raised`` of :func:`_propagate_arrays` when there is no raised table
NO_RAISED = np.zeros((0, 1))


@nb.njit(cache=True)
def _inconsistent(
    q: np.ndarray, model: ModelArrays, gamma: float, theta: float, rtol: float, atol: float, opt: Optimism
) -> np.ndarray:
    out = np.empty(q.size, np.int64)
    v = np.empty((q.shape[0], 1))
    return out[: _lagging_into(q, model, gamma, theta, rtol, atol, opt, out, v)]


@nb.njit(cache=True, _nrt=False)  # the pass over every pair: no reference counting
def _lagging_into(q, model, gamma, theta, rtol, atol, opt, out, v) -> int:
    """Write into ``out`` the pairs whose residual is not :func:`negligible`; how many. ``v``: room for
    max_a Q, (S, 1)."""
    n = 0
    n_actions = q.shape[1]
    for s in range(q.shape[0]):
        v[s, 0] = row_max(q, s)
    for s in range(q.shape[0]):
        for a in range(n_actions):
            value, change = residual(q, model, s, a, gamma, opt, v)
            if not negligible(change, value, q[s, a], theta, rtol, atol):
                out[n] = s * n_actions + a
                n += 1
    return n


def inconsistent_pairs(
    q: np.ndarray,
    model: ModelArrays,
    gamma: float,
    theta: float,
    rtol: float = np.inf,
    atol: float = 0.0,
    optimism: Optimism = NO_OPTIMISM,
) -> np.ndarray:
    """Flat pairs s * A + a of ``model`` whose expected backup differs from Q by more than is
    :func:`negligible` (``theta``; with ``rtol``, relative to the value where that is smaller, at least ``atol``).

    Q learned by sampled updates (Q-learning's step size, an exploration that stopped visiting a
    region) is not the recorded model's fixed point: away from the learned route its values lag
    the model. A propagation that starts only from the changed pairs leaves those lagging values,
    and a detour through them looks worse than it is; starting from these pairs as well makes Q the
    newest model's values. One compiled pass over the pairs (O(|S| x |A| x K)). With ``optimism``, a pair's
    value is raised to its optimistic value where that is larger (:mod:`sb3_incrl.core.optimism`).
    """
    _check_arguments(q, model, np.zeros(0, np.int64), float(gamma), float(theta), 1)
    _check_tolerances(rtol, atol)
    _check_optimism(optimism, q, gamma)
    return _inconsistent(q, model, float(gamma), float(theta), float(rtol), float(atol), optimism)


def _check_optimism(opt: Optimism, q: np.ndarray, gamma: float) -> None:
    """Refuse an optimism whose arrays the compiled code would read out of bounds, or one it cannot value."""
    if opt.kappa == 0.0:
        return
    if not (isinstance(opt.last, np.ndarray) and opt.last.dtype == np.int64 and opt.last.shape == q.shape):
        raise ValueError(f"optimism.last must be an int64 array of Q's shape {q.shape}")
    if not (0.0 < opt.kappa < np.inf and math.isfinite(opt.base)):
        raise ValueError(f"optimism kappa={opt.kappa!r} must be finite and > 0, base={opt.base!r} finite")
    if not gamma < 1.0:
        raise ValueError(f"optimism needs gamma < 1 (a bonus that stays is worth c / (1 - gamma)), got {gamma!r}")


def _check_tolerances(rtol: float, atol: float) -> None:
    """Refuse a relative threshold that would queue every change (rtol <= 0) or a negative floor."""
    if not rtol > 0.0:
        raise ValueError(f"rtol={rtol!r} must be > 0 (inf: no relative threshold)")
    if not 0.0 <= atol < np.inf:
        raise ValueError(f"atol={atol!r} must be finite and >= 0")


def _check_arguments(q: np.ndarray, model: ModelArrays, changed: np.ndarray, gamma, theta, max_backups) -> np.ndarray:
    """Refuse, before compiled code, what would write out of bounds or never stop."""
    _check_table(q, model, "q")
    changed = checked_pairs(changed, q.size, "changed")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma={gamma!r} must be in [0, 1]")
    if not theta > 0.0:
        raise ValueError(f"theta={theta!r} must be > 0 (the queue takes only changes >= theta)")
    if isinstance(max_backups, bool) or not isinstance(max_backups, (int, np.integer)) or max_backups < 1:
        raise ValueError(f"max_backups={max_backups!r} must be an integer >= 1")
    return changed


def _check_table(q: np.ndarray, model: ModelArrays, name: str) -> None:
    """Refuse a table the compiled code cannot write in place: not C-contiguous float64 of the model's shape."""
    if not isinstance(q, np.ndarray) or q.dtype != np.float64 or q.ndim != 2 or not q.flags.c_contiguous:
        raise TypeError(f"{name} must be a C-contiguous float64 (states, actions) array, got {type(q).__name__}")
    if not q.flags.writeable:
        raise ValueError(f"{name} is read-only: propagate_changes writes it in place")
    if q.shape != model.count.shape:
        raise ValueError(f"{name} is {q.shape} (states, actions), the model {model.count.shape}")


def propagate_changes(
    q: np.ndarray,
    model: ModelArrays,
    changed: np.ndarray,
    gamma: float,
    theta: float,
    max_backups: int,
    index: GraphIndex | None = None,
    since_index: np.ndarray | None = None,
    rtol: float = np.inf,
    atol: float = 0.0,
    optimism: Optimism = NO_OPTIMISM,
    raised: np.ndarray | None = None,
    lagging: bool = False,
    check: bool = True,
) -> SweepResult:
    """Back up, in place on ``q``, every pair whose value the change of the ``changed`` pairs moves by more than is
    :func:`negligible`: ``theta``, or with ``rtol`` that fraction of the value where it is smaller, at least ``atol``.

    ``changed``: flat pair indices s * A + a whose record changed in the newest ``model`` (the drift
    pairs, the pairs the detector replaced). ``index``: the predecessor index of this model or of
    an earlier one, kept across drifts; then ``since_index`` must hold every pair whose successors
    differ from that earlier model (default ``changed``). Without an index, one is built
    (O(|S| x |A|) once). ``max_backups`` bounds the pairs written (``converged = False`` when hit).

    Returns a :class:`~sb3_incrl.core.sweeping.SweepResult`: ``sweeps`` = 1 (one run of the queue,
    0 if nothing was written), ``backups`` the pairs written, ``backups_computed`` every expected
    backup computed (written or checked), ``delta_max`` the largest residual left behind.

    ``raised``: the table an optimistic learner acts on (:mod:`~sb3_incrl.core.optimism`), propagated after ``q``
    from the same pairs in the same compiled call, with ``optimism``; ``q`` is then propagated without it (Q stays
    the record's values). The result is ``q``'s, but for ``backups``, the pairs written in both tables.

    ``lagging``: start also from every pair whose value is not yet the newest model's (:func:`inconsistent_pairs`,
    found in the same compiled call), in each table its own (``raised``'s with the optimism, ``q``'s then without).

    ``check=False`` skips the checks of the arguments (and their conversion: each must already be of the type a
    check gives, the pairs int64, the numbers floats and ints), for a caller that built them itself and plans
    at many steps, where the checks cost more than a small plan (IncrementalAdapt's continual plans: about
    7 us of Python a plan, and a large warehouse plans at one step in six). Arguments the checks would refuse
    may then crash the interpreter, as scipy's ``check_finite=False`` may.
    """
    if check:
        changed = _check_arguments(q, model, changed, float(gamma), float(theta), max_backups)
        _check_tolerances(rtol, atol)
        _check_optimism(optimism, q, gamma)
        if raised is not None:
            _check_table(raised, model, "raised")
        gamma, theta, rtol, atol, max_backups = float(gamma), float(theta), float(rtol), float(atol), int(max_backups)
        optimism = Optimism(optimism.last, int(optimism.now), *(float(x) for x in optimism[2:]))
    if index is None:
        index, since_index = graph_index(model), None
    if check and (index.listed.size != q.size or index.indptr.size != q.shape[0] + 1):
        raise ValueError(f"the index is of a model with {index.indptr.size - 1} states, not {q.shape[0]}")
    edges = (
        changed if since_index is None else checked_pairs(since_index, q.size, "since_index") if check else since_index
    )
    written, computed, left, converged, more = _propagate_arrays(
        q, NO_RAISED if raised is None else raised, *model, *index, changed, bool(lagging), edges, gamma, theta, rtol,
        atol, max_backups, *optimism,
    )  # fmt: skip
    backups = int(written) + int(more)
    return SweepResult(q, int(written > 0), backups, float(left), bool(converged), int(computed))
