"""Exact solutions over deterministic transition tables (next_state, reward, terminal).

They give the ground truth the learners are compared with (optimal Q, minimal episode
length, cells a drift cut off), so they work on the tables alone, for any environment.
"""

from __future__ import annotations

import numpy as np


def _check(next_state: np.ndarray, *others: np.ndarray) -> np.ndarray:
    """Validate shapes and state indices; return next_state as an int64 array."""
    next_state = np.asarray(next_state)
    if next_state.ndim != 2 or not np.issubdtype(next_state.dtype, np.integer):
        raise ValueError(
            f"next_state must be an int [S, A] array, got {next_state.dtype} with shape {next_state.shape}"
        )
    n_states = next_state.shape[0]
    if next_state.size and (next_state.min() < 0 or next_state.max() >= n_states):
        raise ValueError(f"next_state values must be states in 0..{n_states - 1}")
    for other in others:
        if np.shape(other) != next_state.shape:
            raise ValueError(f"tables must share the shape {next_state.shape}, got {np.shape(other)}")
    return next_state.astype(np.int64, copy=False)


def _check_state(state: int, n_states: int) -> int:
    if not (isinstance(state, (int, np.integer)) and 0 <= state < n_states):
        raise ValueError(f"start_state {state!r} is not a state in 0..{n_states - 1}")
    return int(state)


def value_iteration(
    next_state: np.ndarray,
    reward: np.ndarray,
    terminal: np.ndarray,
    gamma: float,
    theta: float = 1e-10,
    max_iterations: int = 100_000,
) -> tuple[np.ndarray, np.ndarray]:
    """Optimal (Q[S, A], V[S]) of a deterministic table by synchronous Bellman sweeps.

    A terminal pair backs up its reward only. Stops when no V changes by theta or more;
    raises RuntimeError if that takes more than max_iterations sweeps.
    """
    next_state = _check(next_state, reward, terminal)
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
    if max_iterations < 1:
        raise ValueError(f"max_iterations must be >= 1, got {max_iterations!r}")
    reward = np.asarray(reward, dtype=np.float64)
    continuation = np.where(np.asarray(terminal, dtype=bool), 0.0, float(gamma))
    v = np.zeros(next_state.shape[0])
    for _ in range(max_iterations):
        q = reward + continuation * v[next_state]
        v_new = q.max(axis=1)
        delta = np.abs(v_new - v).max(initial=0.0)
        v = v_new
        if delta < theta:
            return q, v
    raise RuntimeError(f"value_iteration did not converge in {max_iterations} sweeps (last change {delta:g})")


def greedy_path(
    next_state: np.ndarray,
    terminal: np.ndarray,
    q: np.ndarray,
    start_state: int,
    max_len: int,
) -> list[int]:
    """States visited from start_state following argmax Q (first index on ties).

    Stops after a terminal pair or after max_len steps, so ``len(path) - 1`` is the number
    of steps taken and ``path[-1]`` the state reached.
    """
    next_state = _check(next_state, terminal, q)
    terminal = np.asarray(terminal, dtype=bool)
    state = _check_state(start_state, next_state.shape[0])
    greedy = np.asarray(q).argmax(axis=1)
    path = [state]
    for _ in range(max_len):
        action = greedy[state]
        path.append(int(next_state[state, action]))
        if terminal[state, action]:
            break
        state = path[-1]
    return path


def shortest_path_lengths(next_state: np.ndarray, terminal: np.ndarray, start_state: int) -> int:
    """Least number of steps from start_state to the end of an episode (a terminal pair).

    On a maze this is the length of the optimal path to the goal, the floor of the
    steps-per-episode curves. Raises ValueError if no terminal pair is reachable.
    """
    next_state = _check(next_state, terminal)
    terminal = np.asarray(terminal, dtype=bool)
    start = _check_state(start_state, next_state.shape[0])
    seen = np.zeros(next_state.shape[0], dtype=bool)
    seen[start] = True
    frontier = np.array([start])
    steps = 0
    while frontier.size:
        steps += 1
        if terminal[frontier].any():
            return steps
        successors = np.unique(next_state[frontier][~terminal[frontier]])
        frontier = successors[~seen[successors]]
        seen[frontier] = True
    raise ValueError(f"no terminal transition is reachable from state {start}")


def reachable_states(next_state: np.ndarray, start_state: int) -> np.ndarray:
    """bool[S]: states reachable from start_state by any sequence of actions."""
    next_state = _check(next_state)
    start = _check_state(start_state, next_state.shape[0])
    seen = np.zeros(next_state.shape[0], dtype=bool)
    seen[start] = True
    frontier = np.array([start])
    while frontier.size:
        successors = np.unique(next_state[frontier])
        frontier = successors[~seen[successors]]
        seen[frontier] = True
    return seen
