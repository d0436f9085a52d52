"""One-step Q-learning with epsilon-greedy or softmax exploration (the paper's Eq. 4 and
lines 1-11 of its Algorithm 3), compiled.

Every function here works on numpy arrays and a random stream of :mod:`sb3_incrl.core.rng`
(its state is an array, updated in place, so one seeded stream drives both the SB3 adapter
and the batch engine). ``TabularQ`` calls ``act_batch`` / ``learn_batch_arrays`` once per vectorised
environment step; the batch engine calls ``run_episodes`` for whole runs: both end in the
same ``select_action``, ``q_update`` and ``record_transition``.

The per-step leaf functions are compiled with ``_nrt=False``: they never allocate, and with
numba's reference counting on, every call that passes an array costs a pair of atomic
incref/decref that numba cannot prune across branches (numba issue #2350). The leaves of a
step are also inlined by numba itself (``inline="always"``): LLVM declines to inline them into
``run_episodes``' long loop. What each choice costs: docs/reproduce.md (Speed) and docs/design.md.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from sb3_incrl.core.model import SLOTS_FULL, ModelArrays, record_transition
from sb3_incrl.core.rng import random_uniform
from sb3_incrl.core.table import TransitionTable

EPSILON_GREEDY = 0
SOFTMAX = 1
#: Exploration names accepted by the public API, mapped to the compiled codes.
EXPLORATIONS = {"epsilon_greedy": EPSILON_GREEDY, "softmax": SOFTMAX}


@nb.njit(cache=True, _nrt=False)
def uniform_action(n_actions: int, rng: np.ndarray) -> int:
    """A uniformly random action (the detector-agent's and epsilon's choice)."""
    return min(int(random_uniform(rng) * n_actions), n_actions - 1)


@nb.njit(cache=True, _nrt=False, inline="always")
def greedy_action(q_row: np.ndarray, rng: np.ndarray) -> int:
    """argmax of ``q_row`` with ties broken uniformly at random.

    A first-index argmax never leaves the corner of a maze while Q is all zeros.
    A random number is drawn only when there is a tie.
    """
    best = q_row[0]
    n_best = 1
    for a in range(1, q_row.shape[0]):
        if q_row[a] > best:
            best = q_row[a]
            n_best = 1
        elif q_row[a] == best:
            n_best += 1
    if n_best == 1:
        for a in range(q_row.shape[0]):
            if q_row[a] == best:
                return a
    pick = min(int(random_uniform(rng) * n_best), n_best - 1)
    for a in range(q_row.shape[0]):
        if q_row[a] == best:
            if pick == 0:
                return a
            pick -= 1
    return 0  # unreachable: the loop always returns


@nb.njit(cache=True, _nrt=False)
def softmax_action(q_row: np.ndarray, temperature: float, rng: np.ndarray) -> int:
    """Boltzmann choice, p(a) proportional to exp(Q(s, a) / temperature).

    One pass (weighted reservoir sampling: keep action a with probability w_a / sum of the
    weights so far), so each weight's exp is computed once: exp dominates the step's cost.
    """
    top = q_row[0]
    for a in range(1, q_row.shape[0]):
        top = max(top, q_row[a])
    total = 0.0
    choice = 0
    for a in range(q_row.shape[0]):
        weight = math.exp((q_row[a] - top) / temperature)
        total += weight
        if random_uniform(rng) * total < weight:
            choice = a
    return choice


@nb.njit(cache=True, _nrt=False, inline="always")
def select_action(q: np.ndarray, s: int, exploration: int, param: float, rng: np.ndarray) -> int:
    """The behaviour policy: epsilon-greedy (``param`` = epsilon) or softmax (``param`` = temperature)."""
    if exploration == EPSILON_GREEDY:
        if random_uniform(rng) < param:
            return uniform_action(q.shape[1], rng)
        return greedy_action(q[s], rng)
    return softmax_action(q[s], param, rng)


@nb.njit(cache=True, _nrt=False, inline="always")
def row_max(q: np.ndarray, s: int) -> float:
    """max_a Q(s, a) as a plain loop (numba's ``q[s].max()`` costs ~45 ns a call, a loop ~1 ns)."""
    best = q[s, 0]
    for a in range(1, q.shape[1]):
        best = max(best, q[s, a])
    return best


@nb.njit(cache=True, _nrt=False, inline="always")
def q_update(q: np.ndarray, s: int, a: int, r: float, s_next: int, terminal: bool, alpha: float, gamma: float) -> float:
    """Q(s,a) += alpha (r + gamma max Q(s',.) - Q(s,a)), no bootstrap past a terminal s'; returns the TD error."""
    target = r if terminal else r + gamma * row_max(q, s_next)
    td = target - q[s, a]
    q[s, a] += alpha * td
    return td


@nb.njit(cache=True, _nrt=False)
def actions_into(
    actions: np.ndarray, q: np.ndarray, obs: np.ndarray, exploration: int, param: float, rng: np.ndarray
) -> None:
    """The loop of ``act_batch``, apart for the reason ``episodes_into`` is (the inlined row view)."""
    for i in range(obs.shape[0]):
        actions[i] = select_action(q, obs[i], exploration, param, rng)


@nb.njit(cache=True)
def act_batch(q: np.ndarray, obs: np.ndarray, exploration: int, param: float, rng: np.ndarray) -> np.ndarray:
    """``select_action`` for each environment of a VecEnv step."""
    actions = np.empty(obs.shape[0], np.int64)
    actions_into(actions, q, obs, exploration, param, rng)
    return actions


@nb.njit(cache=True, _nrt=False, inline="always")
def learn_batch(
    q: np.ndarray,
    model: ModelArrays,
    obs: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    next_obs: np.ndarray,
    terminals: np.ndarray,
    alpha: float,
    gamma: float,
) -> tuple[float, int]:
    """Record and learn from one VecEnv step, environment by environment, in order.

    Returns (sum of |TD error|, index of the first environment whose transition did not
    fit the model's successor slots, or -1). Environments from that index on are left
    untouched so that the caller can grow the model and call again on the rest. ``TabularQ``'s
    update calls it; the adaptation callback's per-step call inlines it, to learn a quiet step
    itself (:func:`~sb3_incrl.core.step_test.judge_and_learn`).
    """
    abs_td = 0.0
    for i in range(obs.shape[0]):
        if record_transition(model, obs[i], actions[i], rewards[i], next_obs[i], terminals[i]) == SLOTS_FULL:
            return abs_td, i
        abs_td += abs(q_update(q, obs[i], actions[i], rewards[i], next_obs[i], terminals[i], alpha, gamma))
    return abs_td, -1


@nb.njit(cache=True, _nrt=False)
def learn_batch_arrays(
    q, count, reward_sum, reward_last, successor, successor_count, successor_terminal, obs, actions, rewards, next_obs,
    terminals, alpha, gamma,
):  # fmt: skip
    """:func:`learn_batch` called from Python, the record passed field by field (``*model``): numba types a named
    tuple in Python at every call (about 0.8 us), and ``TabularQ``'s update calls this at every step."""
    model = ModelArrays(count, reward_sum, reward_last, successor, successor_count, successor_terminal)
    return learn_batch(q, model, obs, actions, rewards, next_obs, terminals, alpha, gamma)


@nb.njit(cache=True)
def table_step(
    q: np.ndarray, model: ModelArrays, table: TransitionTable, s: int, a: int, alpha: float, gamma: float
) -> tuple[int, float, bool]:
    """One real step over a table, recorded and learned as ``learn_batch`` does: (s', r, terminal)."""
    s_next = table.next_state[s, a]
    r = table.reward[s, a]
    done = table.terminal[s, a]
    if record_transition(model, s, a, r, s_next, done) == SLOTS_FULL:
        raise ValueError("the model has too few successor slots for this table")
    q_update(q, s, a, r, s_next, done, alpha, gamma)
    return s_next, r, done


@nb.njit(cache=True, _nrt=False)
def episodes_into(
    steps: np.ndarray,
    q: np.ndarray,
    model: ModelArrays,
    table: TransitionTable,
    exploration: int,
    params: np.ndarray,
    alpha: float,
    gamma: float,
    max_episode_steps: int,
    rng: np.ndarray,
) -> None:
    """The loop of ``run_episodes``; writes the steps of episode ``e`` to ``steps[e]``.

    Compiled apart, with ``_nrt=False``, so that the inlined ``select_action``'s row view
    costs no reference counting. States and actions travel as ``uint64``: numba wraps every
    signed index around (a compare and an add per dimension of every access), never an
    unsigned one. The shape check up front also lets LLVM share one ``s * A`` among all the
    arrays instead of one multiply each (the speed of each step, against ``benchmarks/bench_engine.py``'s
    C loop: docs/reproduce.md, Speed).
    """
    next_state, reward, terminal, start = table
    if not 0 <= start < q.shape[0]:
        raise ValueError("start must be a state of the Q-table (0 <= start < number of states)")
    pairs = q.shape
    with_slots = (pairs[0], pairs[1], model.successor.shape[2])
    if not (
        next_state.shape == pairs
        and reward.shape == pairs
        and terminal.shape == pairs
        and model.count.shape == pairs
        and model.reward_sum.shape == pairs
        and model.reward_last.shape == pairs
        and model.successor.shape == with_slots
        and model.successor_count.shape == with_slots
        and model.successor_terminal.shape == with_slots
    ):
        raise ValueError("the tables and the model must have the (states, actions) shape of the Q-table")
    for e in range(params.shape[0]):
        s = np.uint64(start)
        for t in range(max_episode_steps):
            a = np.uint64(select_action(q, s, exploration, params[e], rng))
            s_next = next_state[s, a]
            done = terminal[s, a]
            if record_transition(model, s, a, reward[s, a], s_next, done) == SLOTS_FULL:
                raise ValueError("the model has too few successor slots for this table")
            s_next = np.uint64(s_next)
            q_update(q, s, a, reward[s, a], s_next, done, alpha, gamma)
            s = s_next
            if done:
                steps[e] = t + 1
                break
        else:
            steps[e] = max_episode_steps


@nb.njit(cache=True)
def run_episodes(
    q: np.ndarray,
    model: ModelArrays,
    table: TransitionTable,
    exploration: int,
    params: np.ndarray,
    alpha: float,
    gamma: float,
    max_episode_steps: int,
    rng: np.ndarray,
) -> np.ndarray:
    """Q-learning over a deterministic transition table, one episode per entry of ``params``.

    ``table`` is a :class:`~sb3_incrl.core.table.TransitionTable`; ``params[e]`` is the exploration
    parameter of episode ``e`` (a per-episode schedule).
    Episodes start at ``start``, end at a terminal transition or after ``max_episode_steps``
    (then truncated: the last step still bootstraps). Returns the steps of each episode.
    A deterministic table needs one successor slot per pair and layout the model has seen;
    ``next_state`` must hold states of ``q`` (0 <= state < S), as the tables built here do.
    """
    steps = np.zeros(params.shape[0], np.int64)
    episodes_into(steps, q, model, table, exploration, params, alpha, gamma, max_episode_steps, rng)
    return steps


@nb.njit(cache=True)
def q_learning_episode(
    q: np.ndarray,
    model: ModelArrays,
    table: TransitionTable,
    exploration: int,
    param: float,
    alpha: float,
    gamma: float,
    max_episode_steps: int,
    rng: np.ndarray,
    learner,
) -> int:
    """One episode of ``run_episodes`` in the signature every method's episode shares (``learner``, what
    a method carries between steps, is unused: plain Q-learning carries nothing)."""
    return run_episodes(q, model, table, exploration, np.full(1, param), alpha, gamma, max_episode_steps, rng)[0]
