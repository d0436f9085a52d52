"""The physical limit: the exact expected interaction of an agent that already knows the new optimum.

No learner that explores as the protocol says can, on average, beat an agent that acts with
the optimal Q* of the drifted world under the very same exploration schedule: it would have
to guess the new world without touching it. That agent's expected interaction is computed
exactly, not sampled:

- **the behaviour policy** of episode e: epsilon-greedy on Q* with epsilon_e (a uniform action
  with probability epsilon, else the greedy one, ties among the maximal Q* values broken
  uniformly at random, as the learner's ``greedy_action`` does, or by the first maximal action
  with ``ties="first"``; Q* values within ``TIE_RTOL`` of the row's maximum are ties, since
  value iteration leaves equally good actions equal up to rounding), or Boltzmann over
  Q* / temperature_e (softmax). The tie rule changes the limit slightly (docs/benchmark.md);
- **the chain** of that policy over the states reachable from the start, with the
  terminal outcomes absorbing: P[s, s'] = sum_a pi(a | s) P(s' | s, a) over the non-terminal
  outcomes (a deterministic table is one outcome per pair, K = 1; a stochastic one,
  :class:`~sb3_incrl.core.stochastic.StochasticTable`, K successors with their probabilities,
  and Q* is then its value iteration over the expected backups);
- **the expected episode length** t solves (I - P) t = 1 (a linear system, solved directly);
- **the episode cap** H (``Protocol.max_episode_steps``): the capped length is
  E[min(T, H)] = E[T] - E[(T - H)^+]. From any state the chain ends within m = 2 max_s t(s)
  steps with probability >= 1/2 (Markov's inequality), so E[(T - H)^+] <= 2 m 2^(-floor(H / m));
  when that bound is below ``CAP_TOLERANCE`` the cap cannot matter and t(start) is exact to
  within the bound (recorded as ``cap_bound``); otherwise the capped expectation is the
  sum over k < H of P(T > k), computed exactly by pushing the start distribution through
  the sub-stochastic matrix H times.

The limit of a protocol is the sum of the per-episode expectations over its episodes.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from sb3_incrl.core.qlearning import EPSILON_GREEDY, EXPLORATIONS
from sb3_incrl.core.stochastic import StochasticTable, optimal_values
from sb3_incrl.envs import value_iteration
from sb3_incrl.experiments.problems import Tables

#: Q* values this close (relative to the row's largest |Q*|) count as tied
TIE_RTOL = 1e-9
#: how epsilon-greedy breaks ties of Q*: at random (the learner's rule) or by the first maximal action
TIES = ("random", "first")
#: a bound on what the episode cap could remove below which the uncapped length is used
CAP_TOLERANCE = 1e-9


def behaviour_policy(q: np.ndarray, exploration: str, param: float, ties: str = "random") -> np.ndarray:
    """pi[s, a] of the learner's exploration on a fixed Q: epsilon-greedy (greedy ties ``"random"``, as
    the learner breaks them, or ``"first"``: the first maximal action) or softmax (ties share alike)."""
    if exploration not in EXPLORATIONS:
        raise ValueError(f"exploration {exploration!r} is unknown; allowed: {sorted(EXPLORATIONS)}")
    if ties not in TIES:
        raise ValueError(f"ties {ties!r} is unknown; allowed: {list(TIES)}")
    n_actions = q.shape[1]
    top = q.max(axis=1, keepdims=True)
    if EXPLORATIONS[exploration] == EPSILON_GREEDY:
        if not 0.0 <= param <= 1.0:
            raise ValueError(f"epsilon={param!r} must be in [0, 1]")
        tied = q >= top - TIE_RTOL * np.maximum(np.abs(q).max(axis=1, keepdims=True), 1.0)
        if ties == "first":
            tied = np.arange(n_actions) == tied.argmax(axis=1, keepdims=True)
        greedy = tied / tied.sum(axis=1, keepdims=True)
        return param / n_actions + (1.0 - param) * greedy
    if not param > 0.0:
        raise ValueError(f"temperature={param!r} must be > 0")
    weights = np.exp((q - top) / param)
    return weights / weights.sum(axis=1, keepdims=True)


Outcomes = tuple[np.ndarray, np.ndarray, np.ndarray]


def outcomes(tables: Tables | StochasticTable) -> Outcomes:
    """(next_state, probability, terminal) as ``(S, A, K)`` arrays: a deterministic table is K = 1."""
    if isinstance(tables, StochasticTable):
        return tables.next_state, tables.probability, tables.terminal
    return tables.next_state[..., None], np.ones(tables.next_state.shape + (1,)), tables.terminal[..., None]


def reachable_under(world: Outcomes, pi: np.ndarray, start: int) -> np.ndarray:
    """States (sorted) the chain of ``pi`` over ``world`` (:func:`outcomes`) can visit from ``start``
    before an episode ends."""
    next_state, probability, terminal = world
    seen = np.zeros(next_state.shape[0], bool)
    seen[start] = True
    frontier = np.array([start])
    while frontier.size:
        taken = (pi[frontier] > 0)[..., None] & (probability[frontier] > 0) & ~terminal[frontier]
        successors = np.unique(next_state[frontier][taken])
        frontier = successors[~seen[successors]]
        seen[frontier] = True
    return np.flatnonzero(seen)


def chain_matrix(world: Outcomes, pi: np.ndarray, states: np.ndarray) -> np.ndarray:
    """Sub-stochastic P over ``states``: P[s, s'] = sum_a pi(a | s) sum_k p_k(s, a) over the
    non-terminal outcomes k leading to s' (the rest of the mass ends the episode)."""
    next_state, probability, terminal = world
    index = np.full(next_state.shape[0], -1)
    index[states] = np.arange(states.size)
    p = np.zeros((states.size, states.size))
    rows = np.repeat(np.arange(states.size), next_state.shape[1] * next_state.shape[2])
    cols = index[next_state[states]].ravel()
    weight = (pi[states][..., None] * probability[states] * ~terminal[states]).ravel()
    going_on = weight > 0
    np.add.at(p, (rows[going_on], cols[going_on]), weight[going_on])
    return p


class EpisodeExpectation(NamedTuple):
    """Expected steps of one episode from the start (capped at H), and what the cap could have removed."""

    steps: float
    cap_bound: float  # 0.0 when computed with the cap exactly
    exact_cap: bool


def expected_episode_length(
    tables: Tables | StochasticTable, pi: np.ndarray, max_episode_steps: int, states: np.ndarray | None = None
) -> EpisodeExpectation:
    """E[min(T, H)] of the chain of ``pi`` from the start; ValueError if an episode could go on forever.

    ``states``: ``reachable_under(..., pi, ...)`` if known (it depends only on where pi > 0).
    """
    world = outcomes(tables)
    if states is None:
        states = reachable_under(world, pi, tables.start)
    p = chain_matrix(world, pi, states)
    system = np.eye(states.size) - p
    try:
        t = np.linalg.solve(system, np.ones(states.size))
    except np.linalg.LinAlgError:
        t = None
    if t is None or not np.all(np.isfinite(t)) or t.min() < 1.0 - 1e-9:
        raise ValueError("under this policy some reachable state never ends an episode (I - P is singular)")
    start = int(np.searchsorted(states, tables.start))
    m = int(np.ceil(2.0 * t.max()))
    bound = 2.0 * m * 2.0 ** -(max_episode_steps // m)
    if bound < CAP_TOLERANCE:
        return EpisodeExpectation(float(t[start]), float(bound), False)
    return EpisodeExpectation(capped_length(p, start, max_episode_steps), 0.0, True)


def capped_length(p: np.ndarray, start: int, horizon: int) -> float:
    """sum_{k < H} P(T > k) = sum_{k < H} e_start P^k 1 (the start distribution pushed H times)."""
    alive = np.zeros(p.shape[0])
    alive[start] = 1.0
    total = 0.0
    for _ in range(horizon):
        mass = alive.sum()
        if mass == 0.0:
            break
        total += mass
        alive = alive @ p
    return float(total)


class Limit(NamedTuple):
    """The physical limit of a protocol on a drifted world: per-episode expectations and their sum."""

    per_episode: np.ndarray
    total: float
    cap_bound: float  # the largest per-episode bound on what the cap could remove (0: cap computed exactly)
    optimal_steps: float  # the greedy route's length (a stochastic world: the greedy Q* policy's expected length)


def optimal_q(tables: Tables | StochasticTable, gamma: float) -> np.ndarray:
    """Q* of the world by value iteration (a stochastic world: over its successor distributions)."""
    if isinstance(tables, StochasticTable):
        return optimal_values(tables, gamma)[0]
    return value_iteration(tables.next_state, tables.reward, tables.terminal, gamma)[0]


def greedy_expected_steps(
    tables: Tables | StochasticTable, q_star: np.ndarray, max_episode_steps: int, ties: str = "random"
) -> float:
    """Expected (capped) episode length of the greedy policy on ``q_star``: a stochastic world's "optimal route"."""
    return expected_episode_length(
        tables, behaviour_policy(q_star, "epsilon_greedy", 0.0, ties), max_episode_steps
    ).steps


def physical_limit(tables: Tables | StochasticTable, protocol: Any, exploration: str, ties: str = "random") -> Limit:
    """The expected interaction of Q* of ``tables`` under the protocol's post-drift schedule, summed over its episodes.

    ``protocol``: anything with ``gamma``, ``episodes``, an ``int`` ``max_episode_steps`` and ``schedule()``
    (:class:`~sb3_incrl.experiments.engine.Protocol`, or the stochastic problems' protocol for the problem).
    """
    q_star = optimal_q(tables, protocol.gamma)
    world = outcomes(tables)
    params = protocol.schedule(exploration, pretrain=False).values(protocol.episodes)
    distinct, where = np.unique(params, return_inverse=True)
    reachable: dict[bytes, np.ndarray] = {}  # per support of pi: epsilon > 0 all share one
    results = []
    for x in distinct:
        pi = behaviour_policy(q_star, exploration, float(x), ties)
        support = np.packbits(pi > 0).tobytes()
        if support not in reachable:
            reachable[support] = reachable_under(world, pi, tables.start)
        results.append(expected_episode_length(tables, pi, protocol.max_episode_steps, reachable[support]))
    per_episode = np.array([r.steps for r in results])[where]
    if isinstance(tables, StochasticTable):
        optimal_steps = greedy_expected_steps(tables, q_star, protocol.max_episode_steps, ties)
    else:
        optimal_steps = tables.optimal_steps
    return Limit(per_episode, float(per_episode.sum()), max(r.cap_bound for r in results), optimal_steps)
