"""Drift detectors whose cost follows the drift, not the world: online and local.

An extension beyond the paper (its detector is Algorithm 1); measured in docs/scale.md and docs/benchmark.md.

The paper's detector (:mod:`sb3_incrl.core.detection`) walks at random until it has retaken
a fraction rho of *all* recorded pairs, so its cost is a random walk's cover time of the whole
state space. Two detectors here look only where the learner was surprised:

- **online** (:func:`detect_online`): the learner's surprising step *is* the drift pair; the
  detector's model holds that one transition; no extra interaction.
- **local** (:func:`detect_local_on_table`, :func:`detect_local`): a directed detector-agent.
  The neighbourhood to check is every recorded pair whose state lies within ``radius`` steps
  of the surprise on the recorded model (and, as drift pairs turn up, within ``radius`` of
  each of them and of their recorded successors, so that a drift spanning several cells,
  such as a row of new obstacles, is followed along). The agent walks, really
  stepping the table / environment, along routes planned on the newest knowledge (its own
  observations where it has them, the recorded model elsewhere) to the nearest untaken pair
  of the neighbourhood (once inside it, within ``max_route`` steps), takes it, and so on. A step that does not go where the plan said
  (the drift itself) is recorded and the route replanned. It stops when no untaken pair of
  the neighbourhood can be reached (pairs a drift sealed off stay untaken) or when the step
  budget runs out. Pairs whose recorded transition ends the episode are taken last, because
  after them the agent starts over from the start state.

Every step goes through :func:`~sb3_incrl.core.detection.observe_detector_step`, the same
record-and-drift-test rule as the paper's detector. Scratch arrays over the states are
allocated so that pages the search never touches cost nothing (``np.empty``, and
:func:`untouched_zeros` for marks that start at zero), so a search touches memory in
proportion to the states it visits.
"""

from __future__ import annotations

# numba caches compiled code per source file, so a cached caller does not see a change to model.py's drift_test /
# rewards_agree: this file is edited with them (last: the float32 absolute tolerance, REWARD_ATOL)
from typing import NamedTuple

import gymnasium as gym
import numba as nb
import numpy as np

from sb3_incrl.core.detection import NEW_PAIR, DetectionResult, checked_state, checked_step, observe_detector_step
from sb3_incrl.core.model import SLOTS_FULL, ModelArrays, empty_model, untouched_zeros, with_more_slots
from sb3_incrl.core.table import TransitionTable

#: ``plan_route`` found no untaken pair of the neighbourhood within reach
#: the radius of a walk that does not grow the neighbourhood (the route detector's)
NO_GROWTH = -1
NO_ROUTE = -1


class LocalSearch(NamedTuple):
    """Scratch state of the directed detector; ``S`` states.

    ``in_region[s]`` whether s is in the neighbourhood; ``region[:size[0]]`` its states;
    ``stamp`` / ``parent`` / ``parent_action`` / ``depth`` the breadth-first searches' marks
    (a search owns the states whose stamp equals its number, so nothing is ever cleared);
    ``queue`` their queue; ``route`` the actions of the current route; ``taken[:size[1]]`` the
    flat indices s * A + a of the pairs the detector took, in first-visit order;
    ``size = [region size, taken count, search number]``.
    """

    in_region: np.ndarray
    region: np.ndarray
    stamp: np.ndarray
    parent: np.ndarray
    parent_action: np.ndarray
    depth: np.ndarray
    queue: np.ndarray
    route: np.ndarray
    taken: np.ndarray
    size: np.ndarray


def local_search(n_states: int, n_actions: int) -> LocalSearch:
    """Fresh scratch arrays, each :func:`untouched_zeros` (lazily backed: untouched pages are never allocated by
    the OS). Not ``np.empty``: numpy asks for huge pages for arrays of 4 MiB or more, and the first touch of one
    can stall for a compaction (docs/scale.md)."""
    return LocalSearch(
        in_region=untouched_zeros(n_states, np.bool_),
        region=untouched_zeros(n_states, np.int64),
        stamp=untouched_zeros(n_states, np.int64),
        parent=untouched_zeros(n_states, np.int64),
        parent_action=untouched_zeros(n_states, np.int64),
        depth=untouched_zeros(n_states, np.int64),
        queue=untouched_zeros(n_states, np.int64),
        route=untouched_zeros(n_states, np.int64),
        taken=untouched_zeros(n_states * n_actions, np.int64),
        size=np.zeros(3, np.int64),
    )


@nb.njit(cache=True, _nrt=False)  # a per-pair leaf: no reference counting
def predicted_step(original: ModelArrays, observed: ModelArrays, s: int, a: int) -> tuple[int, bool]:
    """Where (s, a) leads by the newest knowledge: the most seen successor and whether it ends the episode.

    The detector's own observation wins over the recorded model; (-1, False) for a pair neither took.
    """
    model = observed if observed.count[s, a] > 0 else original
    if model.count[s, a] == 0:
        return -1, False
    best = 0
    for k in range(1, model.successor.shape[2]):
        if model.successor_count[s, a, k] > model.successor_count[s, a, best]:
            best = k
    return model.successor[s, a, best], model.successor_terminal[s, a, best]


@nb.njit(cache=True)
def _untaken_target(original: ModelArrays, observed: ModelArrays, s: int, terminal: bool) -> int:
    """An action a with (s, a) recorded, not yet taken by the detector, ending the episode iff ``terminal``."""
    for a in range(original.count.shape[1]):
        if original.count[s, a] > 0 and observed.count[s, a] == 0:
            if predicted_step(original, original, s, a)[1] == terminal:
                return a
    return -1


@nb.njit(cache=True, _nrt=False)  # a per-pair leaf: no reference counting
def begin_search(search: LocalSearch, origin: int) -> int:
    """Start a breadth-first search at ``origin`` (queue slot 0, depth 0); returns the search's mark."""
    search.size[2] += 1
    mark = search.size[2]
    search.stamp[origin] = mark
    search.depth[origin] = 0
    search.queue[0] = origin
    return mark


@nb.njit(cache=True)
def trace_route(search: LocalSearch, current: int, goal: int) -> int:
    """The searched route from ``current`` to ``goal`` into ``search.route`` (by the parents); returns its length."""
    length = 0
    x = goal
    while x != current:
        search.route[length] = search.parent_action[x]
        x = search.parent[x]
        length += 1
    search.route[:length] = search.route[:length][::-1].copy()
    return length


@nb.njit(cache=True, _nrt=False)  # a per-pair leaf: no reference counting
def enqueue_successors(
    original: ModelArrays, observed: ModelArrays, search: LocalSearch, x: int, mark: int, tail: int
) -> int:
    """One breadth-first expansion of ``x`` on the predicted steps (terminal ones are not walked through).

    Each new state gets its depth and the step that reached it (``parent``, ``parent_action``:
    the route back, which ``plan_route`` follows); returns the queue's new tail.
    """
    for a in range(original.count.shape[1]):
        y, ends = predicted_step(original, observed, x, a)
        if y >= 0 and not ends and search.stamp[y] != mark:
            search.stamp[y] = mark
            search.depth[y] = search.depth[x] + 1
            search.parent[y] = x
            search.parent_action[y] = a
            search.queue[tail] = y
            tail += 1
    return tail


@nb.njit(cache=True)
def expand_region(original: ModelArrays, search: LocalSearch, centre: int, radius: int) -> None:
    """Add to the neighbourhood every state within ``radius`` steps of ``centre`` on the recorded model."""
    mark = begin_search(search, centre)
    head, tail = 0, 1
    while head < tail:
        x = search.queue[head]
        head += 1
        if not search.in_region[x]:
            search.in_region[x] = True
            search.region[search.size[0]] = x
            search.size[0] += 1
        if search.depth[x] == radius:
            continue
        tail = enqueue_successors(original, original, search, x, mark, tail)


@nb.njit(cache=True)
def plan_route(
    original: ModelArrays, observed: ModelArrays, search: LocalSearch, current: int, max_route: int
) -> tuple[int, int]:
    """Breadth-first on the newest knowledge from ``current`` to the nearest untaken pair of the neighbourhood.

    Returns ``(route length, action to take at its end)``; the route's actions are
    ``search.route[:length]``. A pair that ends the episode is chosen only when no other is in
    reach. Routes longer than ``max_route`` steps are not searched, so that the last search
    (nothing left in reach) costs the neighbourhood's surroundings, not the whole world; the
    drivers lift the limit for the first search after a reset.
    ``(NO_ROUTE, -1)`` when no untaken pair of the neighbourhood can be reached.
    """
    mark = begin_search(search, current)
    head, tail = 0, 1
    goal, goal_action = -1, -1
    fallback, fallback_action = -1, -1
    while head < tail:
        x = search.queue[head]
        head += 1
        if search.in_region[x]:
            goal_action = _untaken_target(original, observed, x, False)
            if goal_action >= 0:
                goal = x
                break
            if fallback < 0:
                fallback_action = _untaken_target(original, observed, x, True)
                if fallback_action >= 0:
                    fallback = x
        if search.depth[x] == max_route:
            continue
        tail = enqueue_successors(original, observed, search, x, mark, tail)
    if goal < 0:
        goal, goal_action = fallback, fallback_action
    if goal < 0:
        return NO_ROUTE, -1
    return trace_route(search, current, goal), goal_action


@nb.njit(cache=True)
def observe_local_step(
    original: ModelArrays,
    observed: ModelArrays,
    drift: np.ndarray,
    search: LocalSearch,
    s: int,
    a: int,
    r: float,
    s_next: int,
    terminal: bool,
    radius: int,
    reward_tolerance: float,
) -> int:
    """One real step of the local detector: the paper's per-step rule, then grow the neighbourhood around a new drift pair.

    It grows around the drift pair's state and around its recorded successors (the changed
    cell, as the model knew it), so that a drift spanning several cells is followed along.

    With ``radius`` = ``NO_GROWTH`` (the route detector's walks) it only lists the pair as taken.
    Returns the code of ``observe_detector_step`` (``SLOTS_FULL``: nothing recorded).
    """
    was_drift = drift[s, a]
    code = observe_detector_step(original, observed, drift, s, a, r, s_next, terminal, reward_tolerance)
    if code == SLOTS_FULL:
        return code
    if observed.count[s, a] == 1:
        search.taken[search.size[1]] = s * original.count.shape[1] + a
        search.size[1] += 1
    if radius != NO_GROWTH and drift[s, a] and not was_drift:
        expand_region(original, search, s, radius)
        for k in range(original.successor.shape[2]):  # the cell that changed, as the model knew it
            if original.successor[s, a, k] >= 0:
                expand_region(original, search, original.successor[s, a, k], radius)
    return code


@nb.njit(cache=True)
def walk_route_on_table(
    table: TransitionTable,
    original: ModelArrays,
    observed: ModelArrays,
    drift: np.ndarray,
    search: LocalSearch,
    current: int,
    length: int,
    radius: int,
    steps: int,
    max_steps: int,
    reward_tolerance: float,
) -> tuple[int, int, bool]:
    """Take the planned actions ``search.route[:length + 1]`` on the table, each step observed, until the route
    is done, a step departs from the prediction, an episode ends (then on from ``table.start``) or ``steps``
    reaches ``max_steps``. Returns (steps, current state, whether an episode ended)."""
    for i in range(length + 1):
        a = search.route[i]
        expected, _ = predicted_step(original, observed, current, a)
        s_next, done = table.next_state[current, a], table.terminal[current, a]
        if (
            observe_local_step(
                original,
                observed,
                drift,
                search,
                current,
                a,
                table.reward[current, a],
                s_next,
                done,
                radius,
                reward_tolerance,
            )
            == SLOTS_FULL
        ):
            raise ValueError("the detector's model has too few successor slots for this table")
        steps += 1
        current = table.start if done else s_next
        if done or s_next != expected or steps >= max_steps:
            return steps, current, done
    return steps, current, False


def walk_route_in_env(
    env: gym.Env,
    original: ModelArrays,
    observed: ModelArrays,
    drift: np.ndarray,
    search: LocalSearch,
    current: int,
    actions: list[int],
    radius: int,
    steps: int,
    max_steps: int,
    reward_tolerance: float,
) -> tuple[int, int, bool, ModelArrays]:
    """:func:`walk_route_on_table` in a gymnasium environment: ``actions`` taken through ``checked_step``; an
    episode that ends (terminated or truncated) goes on from ``env.reset``. Returns the steps so far, the
    state, whether an episode ended, and ``observed`` (a copy with more successor slots if it needed them)."""
    n_states = original.count.shape[0]
    for a in actions:
        expected, _ = predicted_step(original, observed, current, a)
        s_next, r, terminated, truncated = checked_step(env, a, n_states)
        while (
            observe_local_step(
                original, observed, drift, search, current, a, r, s_next, terminated, radius, reward_tolerance
            )
            == SLOTS_FULL
        ):  # a pair with more successors than the model has slots (a slip): nothing was recorded, grow and record
            observed = with_more_slots(observed, 2 * observed.successor.shape[2])
        steps += 1
        current = s_next
        if terminated or truncated:
            return steps, checked_state(env.reset()[0], n_states, "reset state"), True, observed
        if s_next != expected or steps >= max_steps:
            return steps, current, False, observed
    return steps, current, False, observed


@nb.njit(cache=True)
def _local_on_table(table, original, observed, drift, search, current, radius, max_steps, max_route, reward_tolerance):
    n_states = table.next_state.shape[0]
    steps = 0
    episodes = 1
    limit = max_route
    while steps < max_steps:
        length, final = plan_route(original, observed, search, current, limit)
        limit = max_route
        if length == NO_ROUTE:
            return steps, episodes, True
        search.route[length] = final
        steps, current, ended = walk_route_on_table(
            table, original, observed, drift, search, current, length, radius, steps, max_steps, reward_tolerance
        )
        if ended:  # from the start, the way back to the neighbourhood can be long
            episodes += 1
            limit = n_states
    return steps, episodes, False


def _start_search(original: ModelArrays, trigger_states: np.ndarray, radius: int) -> tuple[LocalSearch, np.ndarray]:
    n_states, n_actions = original.count.shape
    trigger_states = np.asarray(trigger_states, dtype=np.int64).reshape(-1)
    if trigger_states.size == 0:
        raise ValueError("trigger_states is empty: give the state(s) where the learner was surprised")
    if trigger_states.min() < 0 or trigger_states.max() >= n_states:
        raise ValueError(f"trigger_states {trigger_states.tolist()} hold states outside [0, {n_states})")
    if isinstance(radius, bool) or not isinstance(radius, (int, np.integer)) or radius < 0:
        raise ValueError(f"radius={radius!r} must be an integer >= 0")
    search = local_search(n_states, n_actions)
    for centre in trigger_states:
        expand_region(original, search, int(centre), int(radius))
    return search, trigger_states


def _check_budget(max_steps: int, reward_tolerance: float, max_route: int) -> None:
    for name, value in (("max_steps", max_steps), ("max_route", max_route)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name}={value!r} must be an integer >= 1")
    if not reward_tolerance >= 0.0:
        raise ValueError(f"reward_tolerance={reward_tolerance!r} must be >= 0")


def _local_result(original, observed, drift, search, steps, episodes, finished) -> DetectionResult:
    """Coverage of the neighbourhood: N_sum its recorded pairs, N_e those the detector took."""
    region = search.region[: search.size[0]]
    recorded = original.count[region] > 0
    covered = int(np.count_nonzero(recorded & (observed.count[region] > 0)))
    n_sum = int(np.count_nonzero(recorded))
    return DetectionResult(
        drift=drift,
        observed=observed,
        steps=int(steps),
        episodes=int(episodes),
        covered=covered,
        n_sum=n_sum,
        coverage=covered / n_sum if n_sum else 1.0,
        reached=bool(finished),
        taken=search.taken[: search.size[1]].copy(),
        region=region.copy(),
    )


def detect_local_on_table(
    table: TransitionTable,
    original: ModelArrays,
    trigger_states: np.ndarray,
    radius: int = 3,
    max_steps: int = 10_000,
    reward_tolerance: float = 0.0,
    start_state: int | None = None,
    max_route: int = 64,
) -> DetectionResult:
    """The directed detector on a deterministic table, starting at ``start_state`` (default: the first trigger state).

    After a transition that ends an episode it goes on from ``table.start``. ``reached``
    says whether the neighbourhood was covered (every pair of it within ``max_route`` steps
    taken) within ``max_steps``; ``region`` lists the neighbourhood's states and ``taken`` the
    pairs taken. A pair reachable only by a longer detour is left untaken (``covered`` shows it).
    """
    _check_budget(max_steps, reward_tolerance, max_route)
    search, trigger_states = _start_search(original, trigger_states, radius)
    n_states, n_actions = original.count.shape
    current = int(trigger_states[0]) if start_state is None else int(start_state)
    if not 0 <= current < n_states:
        raise ValueError(f"start_state={start_state!r} is outside the state range [0, {n_states})")
    if table.next_state.shape != (n_states, n_actions):
        raise ValueError(f"the table is {table.next_state.shape} (states, actions), the model {(n_states, n_actions)}")
    observed = empty_model(n_states, n_actions, original.successor.shape[2])
    drift = np.zeros((n_states, n_actions), np.bool_)
    steps, episodes, finished = _local_on_table(
        table,
        original,
        observed,
        drift,
        search,
        current,
        int(radius),
        int(max_steps),
        int(max_route),
        float(reward_tolerance),
    )
    return _local_result(original, observed, drift, search, steps, episodes, finished)


def detect_local(
    env: gym.Env,
    original: ModelArrays,
    trigger_states: np.ndarray,
    radius: int = 3,
    max_steps: int = 10_000,
    reward_tolerance: float = 0.0,
    seed: int | None = None,
    max_route: int = 64,
) -> DetectionResult:
    """The directed detector in a gymnasium environment (Discrete spaces): it starts where ``env.reset`` puts it.

    The environment cannot be placed at the surprise, so the first route leads from the
    reset state to the neighbourhood; those steps count (they are real interaction). A
    truncated episode (time limit) starts over like a terminal one.
    """
    _check_budget(max_steps, reward_tolerance, max_route)
    search, _ = _start_search(original, trigger_states, radius)
    n_states, n_actions = original.count.shape
    observed = empty_model(n_states, n_actions, original.successor.shape[2])
    drift = np.zeros((n_states, n_actions), np.bool_)
    current = checked_state(env.reset(seed=seed)[0], n_states, "reset state")
    steps, episodes, finished = 0, 1, False
    limit = n_states  # from a reset, the way to the neighbourhood can be long
    while steps < max_steps:
        length, final = plan_route(original, observed, search, current, limit)
        limit = max_route
        if length == NO_ROUTE:
            finished = True
            break
        steps, current, ended, observed = walk_route_in_env(
            env,
            original,
            observed,
            drift,
            search,
            current,
            [*search.route[:length].tolist(), final],
            int(radius),
            steps,
            max_steps,
            float(reward_tolerance),
        )
        if ended:
            episodes += 1
            limit = n_states
    return _local_result(original, observed, drift, search, steps, episodes, finished)


def detect_online(
    original: ModelArrays,
    s: int,
    a: int,
    r: float,
    s_next: int,
    terminal: bool,
    reward_tolerance: float = 0.0,
    scratch: tuple[ModelArrays, np.ndarray] | None = None,
) -> DetectionResult:
    """The learner's surprising step as the detector's only observation: no extra interaction.

    (s, a) is a drift pair if the drift test says its transition departs from the record.
    ``scratch``: an (observed model, drift mask) of the record's shape, empty at (s, a), written
    instead of allocating two (S, A) arrays (what a caller adapting at 10^6 states keeps).
    """
    n_states, n_actions = original.count.shape
    for name, value, high in (("s", s, n_states), ("a", a, n_actions), ("s_next", s_next, n_states)):
        if not 0 <= int(value) < high:
            raise ValueError(f"{name}={value!r} is outside [0, {high})")
    if not np.isfinite(r):
        raise ValueError(f"r={r!r} is not finite")
    if scratch is None:
        observed = empty_model(n_states, n_actions, original.successor.shape[2])
        drift = np.zeros((n_states, n_actions), np.bool_)
    else:
        observed, drift = scratch
    s, a, s_next = int(s), int(a), int(s_next)
    covered = observe_detector_step(
        original, observed, drift, s, a, float(r), s_next, bool(terminal), float(reward_tolerance)
    )
    n_sum = int(original.count[s, a] > 0)
    return DetectionResult(
        drift=drift,
        observed=observed,
        steps=0,
        episodes=0,
        covered=int(covered == NEW_PAIR),
        n_sum=n_sum,
        coverage=1.0,
        reached=True,
        taken=np.array([s * n_actions + a], np.int64),
        region=np.array([s], np.int64),
    )
