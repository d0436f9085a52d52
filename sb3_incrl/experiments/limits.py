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
  Q* / temperature_e (softmax). On Maze-v0 the tie rule matters by 0.3 %: 45,308 steps over the
  protocol with random ties, 45,165 with first-index ties;
- **the chain** of that policy over the states reachable from the start, with the
  terminal pairs absorbing: P[s, s'] = sum of pi(a | s) over the non-terminal pairs leading to s';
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

from typing import NamedTuple

import numpy as np

from sb3_incrl.core.qlearning import EPSILON_GREEDY, EXPLORATIONS
from sb3_incrl.envs import value_iteration
from sb3_incrl.experiments.engine import Protocol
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


def reachable_under(next_state: np.ndarray, terminal: np.ndarray, pi: np.ndarray, start: int) -> np.ndarray:
    """States (sorted) the chain can visit from ``start`` before an episode ends."""
    seen = np.zeros(next_state.shape[0], bool)
    seen[start] = True
    frontier = np.array([start])
    while frontier.size:
        taken = (pi[frontier] > 0) & ~terminal[frontier]
        successors = np.unique(next_state[frontier][taken])
        frontier = successors[~seen[successors]]
        seen[frontier] = True
    return np.flatnonzero(seen)


def chain_matrix(next_state: np.ndarray, terminal: np.ndarray, pi: np.ndarray, states: np.ndarray) -> np.ndarray:
    """Sub-stochastic P over ``states``: the probability of going on to each of them (the rest ends the episode)."""
    index = np.full(next_state.shape[0], -1)
    index[states] = np.arange(states.size)
    p = np.zeros((states.size, states.size))
    rows = np.repeat(np.arange(states.size), next_state.shape[1])
    cols = index[next_state[states]].ravel()
    going_on = ~terminal[states].ravel() & (pi[states].ravel() > 0)
    np.add.at(p, (rows[going_on], cols[going_on]), pi[states].ravel()[going_on])
    return p


class EpisodeExpectation(NamedTuple):
    """Expected steps of one episode from the start (capped at H), and what the cap could have removed."""

    steps: float
    cap_bound: float  # 0.0 when computed with the cap exactly
    exact_cap: bool


def expected_episode_length(tables: Tables, pi: np.ndarray, max_episode_steps: int,
                            states: np.ndarray | None = None) -> EpisodeExpectation:
    """E[min(T, H)] of the chain of ``pi`` from the start; ValueError if an episode could go on forever.

    ``states``: ``reachable_under(..., pi, ...)`` if known (it depends only on where pi > 0).
    """
    if states is None:
        states = reachable_under(tables.next_state, tables.terminal, pi, tables.start)
    p = chain_matrix(tables.next_state, tables.terminal, pi, states)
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
    optimal_steps: int  # the greedy route's length (epsilon = 0)


def physical_limit(tables: Tables, protocol: Protocol, exploration: str, ties: str = "random") -> Limit:
    """The expected interaction of Q* of ``tables`` under the protocol's post-drift schedule, summed over its episodes."""
    q_star, _ = value_iteration(tables.next_state, tables.reward, tables.terminal, protocol.gamma)
    params = protocol.schedule(exploration, pretrain=False).values(protocol.episodes)
    distinct, where = np.unique(params, return_inverse=True)
    reachable: dict[bytes, np.ndarray] = {}  # per support of pi: epsilon > 0 all share one
    results = []
    for x in distinct:
        pi = behaviour_policy(q_star, exploration, float(x), ties)
        support = np.packbits(pi > 0).tobytes()
        if support not in reachable:
            reachable[support] = reachable_under(tables.next_state, tables.terminal, pi, tables.start)
        results.append(expected_episode_length(tables, pi, protocol.max_episode_steps, reachable[support]))
    per_episode = np.array([r.steps for r in results])[where]
    return Limit(per_episode, float(per_episode.sum()), max(r.cap_bound for r in results), tables.optimal_steps)
