"""Model-based baselines after each real step: Dyna-Q, Dyna-Q+ and prioritized sweeping, compiled.

The methods users would pick instead of the paper's scheme (Sutton & Barto 2018, ch. 8):

- **Dyna-Q** (S&B section 8.2): after each real step, ``steps`` backups of pairs drawn uniformly
  among the pairs tried so far. Each is a *full* backup over the recorded model (S&B section
  8.5's expected update, step size 1): exact in a deterministic world, and what the issue's
  reference implementation ran ("full model backups, uniform pairs").
- **Dyna-Q+** (S&B section 8.3): the same backups, with the bonus ``kappa * sqrt(tau)`` on the
  modelled reward of a pair not tried for ``tau`` real steps; pairs drawn among *all* actions of
  the states visited, an untried action modelled as in the book's footnote (it leads back to the
  same state with reward 0).
- **Prioritized sweeping** (Moore & Atkeson 1993; S&B Figure 8.4): the real pair is queued with
  priority ``|backup - Q|`` if above ``theta``; then up to ``steps`` times, the top pair is backed
  up and each of its predecessors (the model's graph reversed, by
  :func:`~sb3_incrl.core.neighbourhood.predecessor_index`) is queued with its own priority.

The model follows the newest observation: a pair whose record the real step contradicts (another
successor or reward) keeps only that step (:func:`keep_newest`), which is the book's deterministic
model ``Model(S, A) <- R, S'``. Without it the counts of the pre-drift world outweigh the first
sight of the new one for thousands of visits, and every backup would restore the old values.
In a stochastic world this makes the backup a sample backup over the last outcome (a statistical
test of the record, ``core.change_test``, would keep the distribution: not wired in yet).

Each method's step is one small function with the same signature (``dyna_q_step``,
``dyna_q_plus_step``, ``sweeping_step``), picked by the planner's ``method`` code in the episode
loop (:func:`planned_episode`, what the batch engine runs) and in :func:`plan_batch` (what
``sb3_incrl.planners`` calls after ``TabularQ``'s own update): both run the same compiled
functions in the same order.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba as nb
import numpy as np

from sb3_incrl.core.model import ModelArrays
from sb3_incrl.core.neighbourhood import predecessor_index
from sb3_incrl.core.qlearning import row_max, select_action, table_step
from sb3_incrl.core.rng import random_uniform
from sb3_incrl.core.sweeping import expected_backup
from sb3_incrl.core.table import TransitionTable

#: indices of ``Planner.counters``
N_KNOWN, CLOCK, BACKUPS, EVALUATIONS, HEAP_SIZE = 0, 1, 2, 3, 4
#: ``Planner.method`` codes, by the name the SB3 classes and the engine use
PLAN_METHODS = {"dyna_q": 0, "dyna_q_plus": 1, "prioritized_sweeping": 2}
DYNA_Q, DYNA_Q_PLUS, PRIORITIZED_SWEEPING = 0, 1, 2


class Planner(NamedTuple):
    """What a planning method carries from step to step, as arrays (numba passes it like ``ModelArrays``).

    ``method`` is the step after each real one (``PLAN_METHODS``); ``steps`` backups per real step,
    ``kappa`` the Dyna-Q+ bonus, ``theta`` the prioritized-sweeping threshold, ``tolerance`` how far a
    reward may move before it contradicts the record.
    ``known`` lists the pairs (flat ``s * A + a``) the Dyna methods draw from, ``position`` where
    each pair is in it (-1: not yet); ``counters`` holds [pairs known, real steps, backups, priority
    evaluations, queue size]; ``last_tried[s, a]`` the real step of the pair's last try (Dyna-Q+).
    The queue is a binary max-heap (``heap_pair``, ``heap_priority``, ``heap_where[pair]`` = slot
    or -1); ``indptr`` / ``predecessors`` the model's graph reversed, with room for every slot.
    """

    method: int
    steps: int
    kappa: float
    theta: float
    tolerance: float
    known: np.ndarray
    position: np.ndarray
    counters: np.ndarray
    last_tried: np.ndarray
    heap_pair: np.ndarray
    heap_priority: np.ndarray
    heap_where: np.ndarray
    indptr: np.ndarray
    predecessors: np.ndarray


def new_planner(
    model: ModelArrays, method: str, steps: int, kappa: float = 0.0, theta: float = 0.0, tolerance: float = 0.0
) -> Planner:
    """A ``method`` planner over ``model`` (e.g. the pre-trained one): every recorded pair is known (for
    Dyna-Q+ every action of a visited state, not only those tried), the queue empty."""
    n_states, n_actions, slots = model.successor.shape
    n_pairs = n_states * n_actions
    planner = Planner(
        method=PLAN_METHODS[method],
        steps=int(steps),
        kappa=float(kappa),
        theta=float(theta),
        tolerance=float(tolerance),
        known=np.zeros(n_pairs, np.int64),
        position=np.full(n_pairs, -1, np.int64),
        counters=np.zeros(5, np.int64),
        last_tried=np.zeros((n_states, n_actions), np.int64),
        heap_pair=np.zeros(n_pairs, np.int64),
        heap_priority=np.zeros(n_pairs, np.float64),
        heap_where=np.full(n_pairs, -1, np.int64),
        indptr=np.zeros(n_states + 1, np.int64),
        predecessors=np.zeros(n_pairs * slots, np.int64),
    )
    visited = model.count > 0
    if method == "dyna_q_plus":
        visited = np.repeat(visited.any(axis=1, keepdims=True), n_actions, axis=1)
    know_pairs(planner, np.flatnonzero(visited))
    index_predecessors(planner, model)
    return planner


@nb.njit(cache=True, _nrt=False)
def know_pairs(planner: Planner, pairs: np.ndarray) -> None:
    """:func:`know_pair` for each of ``pairs``, in order (one compiled call: a planner over a large pre-trained
    model knows millions of pairs)."""
    for pair in pairs:
        know_pair(planner, pair)


@nb.njit(cache=True, _nrt=False)
def know_pair(planner: Planner, pair: int) -> None:
    """Add a pair to the ones the Dyna methods draw from (once)."""
    if planner.position[pair] < 0:
        planner.position[pair] = planner.counters[N_KNOWN]
        planner.known[planner.counters[N_KNOWN]] = pair
        planner.counters[N_KNOWN] += 1


@nb.njit(cache=True)
def index_predecessors(planner: Planner, model: ModelArrays) -> None:
    """Refresh the reversed graph from the model (after the real step added an edge)."""
    indptr, pairs = predecessor_index(model)
    if pairs.shape[0] > planner.predecessors.shape[0]:
        raise ValueError("the model has more successor slots than the planner was made for: make a new planner")
    planner.indptr[:] = indptr
    planner.predecessors[: pairs.shape[0]] = pairs


@nb.njit(cache=True, _nrt=False)
def keep_newest(model: ModelArrays, s: int, a: int, r: float, s_next: int, terminal: bool, tolerance: float) -> bool:
    """After the real step was recorded: if the pair's record holds anything else (another successor, or a
    reward more than ``tolerance`` away), keep only this step. Returns whether the step's edge is new."""
    slots = model.successor.shape[2]
    k = 0
    for j in range(slots):
        if model.successor[s, a, j] == s_next and model.successor_terminal[s, a, j] == terminal:
            k = j
    contradicted = (
        model.successor_count[s, a, k] != model.count[s, a]
        or abs(model.reward_sum[s, a] / model.count[s, a] - r) > tolerance
    )
    if contradicted:
        for j in range(slots):
            model.successor[s, a, j] = -1
            model.successor_count[s, a, j] = 0
            model.successor_terminal[s, a, j] = False
        model.successor[s, a, 0] = s_next
        model.successor_terminal[s, a, 0] = terminal
        model.successor_count[s, a, 0] = 1
        model.count[s, a] = 1
        model.reward_sum[s, a] = r
        return True
    return model.successor_count[s, a, k] == 1


@nb.njit(cache=True, _nrt=False)
def random_known_pair(planner: Planner, rng: np.ndarray) -> int:
    """A pair drawn uniformly among the known ones."""
    n = planner.counters[N_KNOWN]
    return planner.known[min(int(random_uniform(rng) * n), n - 1)]


@nb.njit(cache=True, _nrt=False)  # inlined per-pair leaves: no reference counting
def bonus_backup(q: np.ndarray, model: ModelArrays, s: int, a: int, gamma: float, bonus: float) -> float:
    """The full backup with ``bonus`` on the modelled reward; an untried pair returns to ``s`` with reward 0."""
    if model.count[s, a] == 0:
        return bonus + gamma * row_max(q, s)
    return expected_backup(q, model, s, a, gamma) + bonus


@nb.njit(cache=True, _nrt=False)  # inlined per-pair leaves: no reference counting
def dyna_q_step(
    q: np.ndarray, model: ModelArrays, planner: Planner, s: int, a: int, new_edge: bool, gamma: float, rng: np.ndarray
) -> None:
    """Dyna-Q's planning after the real step (s, a): ``steps`` full backups of uniformly drawn tried pairs."""
    know_pair(planner, s * q.shape[1] + a)
    for _ in range(planner.steps):
        pair = random_known_pair(planner, rng)
        q[pair // q.shape[1], pair % q.shape[1]] = expected_backup(
            q, model, pair // q.shape[1], pair % q.shape[1], gamma
        )
    planner.counters[BACKUPS] += planner.steps


@nb.njit(cache=True, _nrt=False)  # inlined per-pair leaves: no reference counting
def dyna_q_plus_step(
    q: np.ndarray, model: ModelArrays, planner: Planner, s: int, a: int, new_edge: bool, gamma: float, rng: np.ndarray
) -> None:
    """Dyna-Q+'s planning after the real step (s, a): as Dyna-Q over every action of the visited states,
    each backup with the bonus ``kappa * sqrt(tau)``, tau = real steps since the pair was last tried."""
    n_actions = q.shape[1]
    planner.last_tried[s, a] = planner.counters[CLOCK]
    for b in range(n_actions):
        know_pair(planner, s * n_actions + b)
    for _ in range(planner.steps):
        pair = random_known_pair(planner, rng)
        p, b = pair // n_actions, pair % n_actions
        tau = planner.counters[CLOCK] - planner.last_tried[p, b]
        q[p, b] = bonus_backup(q, model, p, b, gamma, planner.kappa * math.sqrt(tau))
    planner.counters[BACKUPS] += planner.steps


@nb.njit(cache=True, _nrt=False)
def heap_swap(planner: Planner, i: int, j: int) -> None:
    pair_i, pair_j = planner.heap_pair[i], planner.heap_pair[j]
    planner.heap_pair[i], planner.heap_pair[j] = pair_j, pair_i
    planner.heap_priority[i], planner.heap_priority[j] = planner.heap_priority[j], planner.heap_priority[i]
    planner.heap_where[pair_j] = i
    planner.heap_where[pair_i] = j


@nb.njit(cache=True, _nrt=False)
def queue_pair(planner: Planner, pair: int, priority: float) -> None:
    """Insert a pair with ``priority``, or raise its priority if it is queued lower (max-heap, sift up)."""
    i = planner.heap_where[pair]
    if i < 0:
        i = planner.counters[HEAP_SIZE]
        planner.counters[HEAP_SIZE] += 1
        planner.heap_pair[i] = pair
        planner.heap_where[pair] = i
    elif priority <= planner.heap_priority[i]:
        return
    planner.heap_priority[i] = priority
    while i > 0 and planner.heap_priority[(i - 1) // 2] < planner.heap_priority[i]:
        heap_swap(planner, i, (i - 1) // 2)
        i = (i - 1) // 2


@nb.njit(cache=True, _nrt=False)
def pop_top_pair(planner: Planner) -> int:
    """Remove and return the queued pair of highest priority (the queue must not be empty)."""
    top = planner.heap_pair[0]
    last = planner.counters[HEAP_SIZE] - 1
    heap_swap(planner, 0, last)
    planner.heap_where[top] = -1
    planner.counters[HEAP_SIZE] = last
    i = 0
    while True:
        child = 2 * i + 1
        if child >= last:
            break
        if child + 1 < last and planner.heap_priority[child + 1] > planner.heap_priority[child]:
            child += 1
        if planner.heap_priority[child] <= planner.heap_priority[i]:
            break
        heap_swap(planner, i, child)
        i = child
    return top


@nb.njit(cache=True, _nrt=False)  # inlined per-pair leaves: no reference counting
def queue_if_urgent(q: np.ndarray, model: ModelArrays, planner: Planner, s: int, a: int, gamma: float) -> None:
    """Queue (s, a) if its backup would move Q(s, a) by more than ``theta``."""
    planner.counters[EVALUATIONS] += 1
    priority = abs(expected_backup(q, model, s, a, gamma) - q[s, a])
    if priority > planner.theta:
        queue_pair(planner, s * q.shape[1] + a, priority)


@nb.njit(cache=True, _nrt=False)
def sweeping_step(
    q: np.ndarray, model: ModelArrays, planner: Planner, s: int, a: int, new_edge: bool, gamma: float, rng: np.ndarray
) -> None:
    """Prioritized sweeping after the real step (s, a): queue it, then back up the top pair ``steps`` times,
    queueing the predecessors of each backed-up state (S&B Figure 8.4, full backups)."""
    n_actions = q.shape[1]
    if new_edge:
        index_predecessors(planner, model)
    queue_if_urgent(q, model, planner, s, a, gamma)
    for _ in range(planner.steps):
        if planner.counters[HEAP_SIZE] == 0:
            break
        pair = pop_top_pair(planner)
        x = pair // n_actions
        q[x, pair % n_actions] = expected_backup(q, model, x, pair % n_actions, gamma)
        planner.counters[BACKUPS] += 1
        for j in range(planner.indptr[x], planner.indptr[x + 1]):
            p = planner.predecessors[j]
            queue_if_urgent(q, model, planner, p // n_actions, p % n_actions, gamma)


@nb.njit(cache=True, _nrt=False)
def plan_step(
    q: np.ndarray, model: ModelArrays, planner: Planner, s: int, a: int, new_edge: bool, gamma: float, rng: np.ndarray
) -> None:
    """The planner's method after the real step (s, a). A code, not a function argument: numba's cache cannot
    key a compiled function on a function argument across processes."""
    if planner.method == DYNA_Q:
        dyna_q_step(q, model, planner, s, a, new_edge, gamma, rng)
    elif planner.method == DYNA_Q_PLUS:
        dyna_q_plus_step(q, model, planner, s, a, new_edge, gamma, rng)
    else:
        sweeping_step(q, model, planner, s, a, new_edge, gamma, rng)


@nb.njit(cache=True, _nrt=False)
def after_real_step(
    q: np.ndarray,
    model: ModelArrays,
    planner: Planner,
    s: int,
    a: int,
    r: float,
    s_next: int,
    terminal: bool,
    gamma: float,
    rng: np.ndarray,
) -> None:
    """What every planning method does after the recorded, learned real step: the model keeps the newest
    observation, the real-step clock ticks, then the method's step (told whether the edge is new)."""
    new_edge = keep_newest(model, s, a, r, s_next, terminal, planner.tolerance)
    planner.counters[CLOCK] += 1
    plan_step(q, model, planner, s, a, new_edge, gamma, rng)


@nb.njit(cache=True, _nrt=False)
def plan_batch(
    q, count, reward_sum, reward_last, successor, successor_count, successor_terminal, method, steps, kappa, theta,
    tolerance, known, position, counters, last_tried, heap_pair, heap_priority, heap_where, indptr, predecessors, obs,
    actions, rewards, next_obs, terminals, gamma, rng,
):  # fmt: skip
    """``after_real_step`` for each environment of a VecEnv step (after ``learn_batch`` recorded and learned it),
    with the record and the planner passed field by field (``*model, *planner``): numba types a named tuple in
    Python at every call, about 1 us for the record's and 2 us for the planner's, and this runs at every step."""
    model = ModelArrays(count, reward_sum, reward_last, successor, successor_count, successor_terminal)
    planner = Planner(method, steps, kappa, theta, tolerance, known, position, counters, last_tried, heap_pair,
                      heap_priority, heap_where, indptr, predecessors)  # fmt: skip
    for i in range(obs.shape[0]):
        after_real_step(q, model, planner, obs[i], actions[i], rewards[i], next_obs[i], terminals[i], gamma, rng)


@nb.njit(cache=True)
def planned_episode(
    q: np.ndarray,
    model: ModelArrays,
    table: TransitionTable,
    exploration: int,
    param: float,
    alpha: float,
    gamma: float,
    max_episode_steps: int,
    rng: np.ndarray,
    planner: Planner,
) -> int:
    """One episode of Q-learning over ``table`` with the planner's step after each real one; returns its steps.

    The step is ``TabularQ``'s (``select_action``, then ``table_step``: record, ``q_update``) then
    ``after_real_step``, as ``sb3_incrl.planners`` runs it through SB3.
    """
    s = table.start
    for t in range(max_episode_steps):
        a = select_action(q, s, exploration, param, rng)
        s_next, r, done = table_step(q, model, table, s, a, alpha, gamma)
        after_real_step(q, model, planner, s, a, r, s_next, done, gamma, rng)
        s = s_next
        if done:
            return t + 1
    return max_episode_steps
