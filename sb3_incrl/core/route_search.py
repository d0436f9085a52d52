"""Re-verifying what blocks when a drift leaves no known route to the goal.

An extension beyond the paper (whose Algorithm 1 compares rewards only): docs/benchmark.md measures it.

A drift can close the route *and* open another one (Sutton & Barto's blocking maze: the right
gap closes, one opens on the left). The learner's own surprise shows the closed pair, but its
model still records the opened pair as blocked (a bump seen hundreds of times before the drift,
never tried since: its Q-value says it costs a bump), so after the sweep the newest model knows
no route to the goal and the learner wanders until exploration happens to retry that one pair.

The route detector (:func:`detect_route_on_table`, :func:`detect_route`) runs only then: if
the newest knowledge (the surprise and the detector's own steps over the recorded model) has no
route from the start to a goal transition (a terminal transition paying the best terminal
reward the model recorded), it re-verifies *candidates* nearest-first: pairs recorded before
the surprise whose record blocks (a deterministic self-loop: the move stayed where it was) and
pairs never tried, i.e. R-max's optimism, bounded to those pairs. It walks to the nearest
candidate along the newest knowledge, takes it, and stops as soon as a route to the goal is
known again (or no candidate is reachable, or the step budget runs out). A drift that leaves a
route (an obstacle with a detour) costs nothing: no step is taken.

Every step goes through :func:`~sb3_incrl.core.detection.observe_detector_step` (the same
record-and-drift-test rule as every detector); the routes are the local detector's
breadth-first searches and walks (:mod:`sb3_incrl.core.local_detection`) with another target.
"""

from __future__ import annotations

# numba caches compiled code per source file, so a cached caller does not see a change to model.py's drift_test /
# rewards_agree: this file is edited with them (last: the float32 absolute tolerance, REWARD_ATOL)
import gymnasium as gym
import numba as nb
import numpy as np

from sb3_incrl.core.detection import DetectionResult, checked_state
from sb3_incrl.core.local_detection import (
    NO_GROWTH,
    NO_ROUTE,
    LocalSearch,
    begin_search,
    enqueue_successors,
    local_search,
    predicted_step,
    trace_route,
    walk_route_in_env,
    walk_route_on_table,
)
from sb3_incrl.core.model import ModelArrays, is_bump, with_more_slots
from sb3_incrl.core.propagation import heap_pop, heap_push
from sb3_incrl.core.qlearning import row_max
from sb3_incrl.core.table import TransitionTable


def goal_reward(model: ModelArrays) -> float:
    """The best reward of a recorded terminal transition (-inf if the model recorded none): what "the goal" pays."""
    pairs = np.flatnonzero(model.successor_terminal) // model.successor_terminal.shape[2]
    return float(_goal_reward(model, pairs))


@nb.njit(cache=True)
def _goal_reward(model: ModelArrays, pairs: np.ndarray) -> float:
    """The best mean reward over the flat ``pairs`` the model recorded (a pair with several terminal slots
    listed once per slot). The caller finds the terminal marks with ``np.flatnonzero``, which scans them
    several times faster than a compiled loop over every pair's slots."""
    best = -np.inf
    n_actions = model.count.shape[1]
    for p in pairs:
        s, a = p // n_actions, p % n_actions
        if model.count[s, a] > 0:
            best = max(best, model.reward_sum[s, a] / model.count[s, a])
    return best


@nb.njit(cache=True, _nrt=False)  # a per-pair leaf: no reference counting
def newest_reward(original: ModelArrays, observed: ModelArrays, s: int, a: int) -> float:
    """The pair's mean reward by the newest knowledge (the detector's observation wins)."""
    model = observed if observed.count[s, a] > 0 else original
    return model.reward_sum[s, a] / model.count[s, a]


@nb.njit(cache=True, _nrt=False)  # a per-pair leaf: no reference counting
def is_candidate(original: ModelArrays, observed: ModelArrays, s: int, a: int) -> bool:
    """A pair to re-verify: not taken since the surprise, and either never tried or recorded as a
    deterministic self-loop (it blocked: the move stayed in ``s``)."""
    if observed.count[s, a] > 0:
        return False
    return original.count[s, a] == 0 or is_bump(original, s, a)


#: ``nearest_pair``'s targets: a transition to the goal, or a pair to re-verify
GOAL_TRANSITION, CANDIDATE = 0, 1


@nb.njit(cache=True, _nrt=False)  # a per-pair leaf: no reference counting
def is_target(
    original: ModelArrays, observed: ModelArrays, x: int, a: int, target: int, goal: float, tolerance: float
) -> bool:
    """Whether (x, a) is a ``target`` pair: a terminal transition paying >= ``goal`` by the newest knowledge
    (GOAL_TRANSITION), or a pair to re-verify (CANDIDATE, :func:`is_candidate`)."""
    if target == CANDIDATE:
        return is_candidate(original, observed, x, a)
    y, ends = predicted_step(original, observed, x, a)
    return y >= 0 and ends and newest_reward(original, observed, x, a) >= goal - tolerance


@nb.njit(cache=True)
def nearest_pair(
    original: ModelArrays,
    observed: ModelArrays,
    search: LocalSearch,
    start: int,
    target: int,
    goal: float,
    tolerance: float,
) -> tuple[int, int]:
    """Breadth-first on the newest knowledge from ``start`` to the nearest state with a ``target`` pair:
    ``(state, action)``, the search tree left in ``search`` for :func:`trace_route`; ``(-1, -1)`` if none."""
    mark = begin_search(search, start)
    head, tail = 0, 1
    while head < tail:
        x = search.queue[head]
        head += 1
        for a in range(original.count.shape[1]):
            if is_target(original, observed, x, a, target, goal, tolerance):
                return x, a
        tail = enqueue_successors(original, observed, search, x, mark, tail)
    return -1, -1


@nb.njit(cache=True, _nrt=False)  # a per-state leaf: no reference counting
def _insert_state(slots: np.ndarray, x: int) -> bool:
    """Put state ``x`` into the open-addressing set ``slots`` (-1: empty; a power-of-two size, never full);
    whether it was not there yet."""
    mask = slots.size - 1
    i = (x * 0x9E3779B1) & mask  # a multiplicative hash; the product may wrap, the mask keeps it an index
    while slots[i] >= 0:
        if slots[i] == x:
            return False
        i = (i + 1) & mask
    slots[i] = x
    return True


@nb.njit(cache=True)
def add_state(slots: np.ndarray, size: int, x: int) -> tuple[np.ndarray, int, bool]:
    """Add ``x`` to the state set ``slots`` holding ``size`` states (rebuilt twice as large at half full):
    (the slots, the new size, whether ``x`` was new)."""
    if 2 * (size + 1) > slots.size:
        grown = np.full(2 * slots.size, -1, np.int64)
        for y in slots:
            if y >= 0:
                _insert_state(grown, y)
        slots = grown
    new = _insert_state(slots, x)
    return slots, size + new, new


@nb.njit(cache=True)
def knows_goal_route(
    original: ModelArrays,
    observed: ModelArrays,
    search: LocalSearch,
    q: np.ndarray,
    start: int,
    goal: float,
    tolerance: float,
) -> bool:
    """Whether the newest knowledge has a route from ``start`` to a terminal transition paying >= ``goal``.

    A best-first search, the state of the highest value max_a Q first (``q`` of shape (0, A): breadth-first
    in ``search``): the answer is the same either way (every reachable state is searched before a no), but
    with the learner's Q it walks the learned route and searches only around a drift on it, not the whole
    model. Its marks are a set of the states it searched (:func:`add_state`), not ``search``'s |S| stamps:
    at 10^6 states, first touching the pages of a fresh |S| array costs more than the search (docs/scale.md)."""
    if q.shape[0] == 0:
        return nearest_pair(original, observed, search, start, GOAL_TRANSITION, goal, tolerance)[0] >= 0
    seen, n_seen, _ = add_state(np.full(64, -1, np.int64), 0, start)
    priority = np.empty(64, np.float64)
    state = np.empty(64, np.int64)
    priority, state = heap_push(priority, state, 0, row_max(q, start), start)
    size = 1
    while size > 0:
        x = heap_pop(priority, state, size)
        size -= 1
        for a in range(original.count.shape[1]):
            if is_target(original, observed, x, a, GOAL_TRANSITION, goal, tolerance):
                return True
            y, ends = predicted_step(original, observed, x, a)
            if y >= 0 and not ends:
                seen, n_seen, new = add_state(seen, n_seen, y)
                if new:
                    priority, state = heap_push(priority, state, size, row_max(q, y), y)
                    size += 1
    return False


@nb.njit(cache=True)
def plan_to_candidate(
    original: ModelArrays, observed: ModelArrays, search: LocalSearch, current: int
) -> tuple[int, int]:
    """Breadth-first on the newest knowledge from ``current`` to the nearest state with a candidate pair.

    Returns ``(route length, candidate action)``, the route in ``search.route[:length]``;
    ``(NO_ROUTE, -1)`` when no candidate can be reached.
    """
    x, a = nearest_pair(original, observed, search, current, CANDIDATE, 0.0, 0.0)
    if x < 0:
        return NO_ROUTE, -1
    return trace_route(search, current, x), a


@nb.njit(cache=True)
def _route_on_table(table, original, observed, drift, search, q, current, goal, max_steps, reward_tolerance):
    steps, episodes = 0, 1
    found = knows_goal_route(original, observed, search, q, table.start, goal, reward_tolerance)
    while not found and steps < max_steps:
        length, final = plan_to_candidate(original, observed, search, current)
        if length == NO_ROUTE:
            break
        search.route[length] = final
        steps, current, ended = walk_route_on_table(
            table, original, observed, drift, search, current, length, NO_GROWTH, steps, max_steps, reward_tolerance
        )
        episodes += ended
        found = knows_goal_route(original, observed, search, q, table.start, goal, reward_tolerance)
    return steps, episodes, found


def _start_route_search(
    original: ModelArrays, surprise: DetectionResult, max_steps: int, q: np.ndarray | None
) -> tuple[ModelArrays, np.ndarray, LocalSearch, np.ndarray]:
    """The detector's knowledge seeded with the surprise: its observation and drift marks, written on in place
    (a copy only when the observation has fewer successor slots than the record), its taken pairs, and the Q
    that orders the route check (shape (0, A) for none)."""
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps={max_steps!r} must be an integer >= 1")
    if surprise.observed.count.shape != original.count.shape:
        raise ValueError(
            f"the surprise's model is {surprise.observed.count.shape} (states, actions), "
            f"the recorded model {original.count.shape}"
        )
    if q is not None and (not isinstance(q, np.ndarray) or q.dtype != np.float64 or q.shape != original.count.shape):
        raise ValueError(f"q must be a float64 array of the model's shape {original.count.shape}, or None")
    observed = surprise.observed
    if observed.successor.shape[2] < original.successor.shape[2]:
        observed = with_more_slots(observed, original.successor.shape[2])
    search = local_search(*original.count.shape)
    taken = np.flatnonzero(observed.count) if surprise.taken is None else np.asarray(surprise.taken, np.int64)
    search.taken[: taken.size] = taken
    search.size[1] = taken.size
    order = np.zeros((0, original.count.shape[1])) if q is None else q
    return observed, surprise.drift, search, order


def _route_result(surprise: DetectionResult, observed, drift, search, steps, episodes, found) -> DetectionResult:
    """The surprise's detection with the route detector's steps and observations added (``reached``: a route is known)."""
    taken = search.taken[: search.size[1]].copy()
    return surprise._replace(
        drift=drift,
        observed=observed,
        steps=surprise.steps + int(steps),
        episodes=surprise.episodes + int(episodes),
        reached=bool(found),
        taken=taken,
        covered=int(taken.size),
        n_sum=int(taken.size),
        coverage=1.0,
    )


def detect_route_on_table(
    table: TransitionTable,
    original: ModelArrays,
    surprise: DetectionResult,
    start_state: int,
    max_steps: int = 10_000,
    reward_tolerance: float = 0.0,
    q: np.ndarray | None = None,
) -> DetectionResult:
    """The route detector on a deterministic table, from ``start_state`` (where the learner is after the surprise).

    ``surprise`` is the learner's own detection (``detect_online``); the result is it plus what
    the detector found, written into the surprise's arrays. No step is taken when the newest
    knowledge already has a route from ``table.start`` to the goal, or when the model recorded no
    terminal transition at all. ``q``: the learner's Q, which orders the route check (the same
    answer, at the cost of the pairs around the learned route).
    """
    n_states, n_actions = original.count.shape
    if table.next_state.shape != (n_states, n_actions):
        raise ValueError(f"the table is {table.next_state.shape} (states, actions), the model {(n_states, n_actions)}")
    if not 0 <= int(start_state) < n_states:
        raise ValueError(f"start_state={start_state!r} is outside the state range [0, {n_states})")
    observed, drift, search, order = _start_route_search(original, surprise, max_steps, q)
    goal = goal_reward(original)
    if goal == -np.inf:
        return _route_result(surprise, observed, drift, search, 0, 0, False)
    steps, episodes, found = _route_on_table(
        table, original, observed, drift, search, order, int(start_state), goal, int(max_steps), float(reward_tolerance)
    )
    return _route_result(surprise, observed, drift, search, steps, episodes if steps else 0, found)


def detect_route(
    env: gym.Env,
    original: ModelArrays,
    surprise: DetectionResult,
    max_steps: int = 10_000,
    reward_tolerance: float = 0.0,
    seed: int | None = None,
    q: np.ndarray | None = None,
) -> DetectionResult:
    """The route detector in a gymnasium environment (Discrete spaces), started where ``env.reset`` puts it.

    The same rule as :func:`detect_route_on_table`; the route is judged from the reset state
    (a reset is not a step: a drift that leaves a route costs nothing here either).
    """
    n_states = original.count.shape[0]
    observed, drift, search, order = _start_route_search(original, surprise, max_steps, q)
    goal = goal_reward(original)
    if goal == -np.inf:
        return _route_result(surprise, observed, drift, search, 0, 0, False)
    start = checked_state(env.reset(seed=seed)[0], n_states, "reset state")
    current, steps, episodes, tolerance = start, 0, 1, float(reward_tolerance)
    found = knows_goal_route(original, observed, search, order, start, goal, tolerance)
    while not found and steps < max_steps:
        length, final = plan_to_candidate(original, observed, search, current)
        if length == NO_ROUTE:
            break
        steps, current, ended, observed = walk_route_in_env(
            env,
            original,
            observed,
            drift,
            search,
            current,
            [*search.route[:length].tolist(), final],
            NO_GROWTH,
            steps,
            max_steps,
            tolerance,
        )
        episodes += ended
        found = knows_goal_route(original, observed, search, order, start, goal, tolerance)
    return _route_result(surprise, observed, drift, search, steps, episodes if steps else 0, found)
