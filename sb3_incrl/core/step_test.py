"""The per-step judgement ``IncrementalAdapt`` makes of one vectorised step, in one compiled call.

For each environment's step: the exact drift test's verdict against the record
(:func:`~sb3_incrl.core.model.drift_test`), and whether it adds an edge to the model's graph (a successor the record lacks), so that a kept
predecessor index (:class:`~sb3_incrl.core.neighbourhood.GraphIndex`) knows the pairs that changed.
A step it finds nothing in is recorded and learned in the same call (:func:`judge_and_learn`), so that
such a step costs one compiled call, not two. The model's arrays are passed one by one: numba types a
tuple of arrays in Python, several microseconds a call, and this runs at every step.
"""

from __future__ import annotations

# numba caches compiled code per source file, so a cached caller does not see a change to model.py's drift_test /
# rewards_agree, to optimism.py's note_taken or to qlearning.py's learn_batch: this file is edited with them (last:
# an episode's last step judged once, with its true last state)
import numba as nb
import numpy as np

from sb3_incrl.core.model import DEPARTS, VARIES, ModelArrays, drift_test
from sb3_incrl.core.optimism import note_taken
from sb3_incrl.core.qlearning import learn_batch

#: bits of :func:`judge_steps`' result: a step departs, meets a record that varies, adds an edge; the note asks for
#: pairs to be propagated again
DEPARTED, VARIED, NEW_EDGES, NOTED = 1, 2, 4, 8


@nb.njit(cache=True, _nrt=False)
def adds_edge(model: ModelArrays, s: int, a: int, s_next: int) -> bool:
    """Whether recording a step of (s, a) to ``s_next`` adds an edge: no slot of the record holds ``s_next``."""
    for k in range(model.successor.shape[2]):
        x = model.successor[s, a, k]
        if x == s_next:
            return False
        if x < 0:
            return True
    return True


@nb.njit(cache=True, _nrt=False, inline="always")  # called at every step: no reference counting (and inlined)
def judge_steps(
    count: np.ndarray,
    reward_sum: np.ndarray,
    reward_last: np.ndarray,
    successor: np.ndarray,
    successor_count: np.ndarray,
    successor_terminal: np.ndarray,
    obs: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    next_obs: np.ndarray,
    terminals: np.ndarray,
    tolerance: float,
    edges: np.ndarray,
) -> int:
    """The bits above for one vectorised step as the model records it (an episode's last step with its true last
    state, not the next episode's first); ``edges`` gets the flat pairs that add an edge, then -1."""
    model = ModelArrays(count, reward_sum, reward_last, successor, successor_count, successor_terminal)
    code = 0
    for i in range(obs.shape[0]):
        verdict = drift_test(model, obs[i], actions[i], rewards[i], next_obs[i], terminals[i], tolerance)
        if verdict == VARIES:
            code |= VARIED
        elif verdict == DEPARTS:
            code |= DEPARTED
    if new_edges(model, obs, actions, next_obs, edges):
        code |= NEW_EDGES
    return code


@nb.njit(cache=True, _nrt=False)  # called at every step: no reference counting
def judge_and_learn(
    count: np.ndarray,
    reward_sum: np.ndarray,
    reward_last: np.ndarray,
    successor: np.ndarray,
    successor_count: np.ndarray,
    successor_terminal: np.ndarray,
    obs: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    next_obs: np.ndarray,
    terminals: np.ndarray,
    tolerance: float,
    edges: np.ndarray,
    behaviour: np.ndarray,
    last: np.ndarray,
    now: int,
    gamma: float,
    noted: np.ndarray,
    q: np.ndarray,
    alpha: float,
) -> tuple[int, float, int]:
    """A step's per-step work in one compiled call (each array a call passes costs about 0.1 us to unbox, so one
    call that passes the record once beats three; flags too cost a slot each, so an empty ``behaviour`` and a zero
    ``alpha`` say "no note", "no learning"): the optimistic update's note of the step's pairs as taken at learner
    step ``now`` (:func:`~sb3_incrl.core.optimism.note_taken` on the table the learner acts on, ``behaviour``,
    and ``last``; the pairs to propagate again written to ``noted``, then -1); the exact test's judgement
    (:func:`judge_steps`); and, with ``alpha`` > 0, a step it finds nothing in (no
    bit set) recorded and learned with ``alpha`` as ``TabularQ``'s update would
    (:func:`~sb3_incrl.core.qlearning.learn_batch`). Returns (the bits, with ``NOTED`` if the note asked for
    pairs; then, if the step was learned, its sum of |TD error| and first environment that did not fit, else
    (0, -1))."""
    model = ModelArrays(count, reward_sum, reward_last, successor, successor_count, successor_terminal)
    code = 0
    if behaviour.size > 0 and note_taken(behaviour, model, last, obs, actions, now, gamma, noted) > 0:
        code = NOTED
    code |= judge_steps(
        count, reward_sum, reward_last, successor, successor_count, successor_terminal, obs, actions, rewards,
        next_obs, terminals, tolerance, edges,
    )  # fmt: skip
    if alpha > 0.0 and code == 0:
        abs_td, stopped = learn_batch(q, model, obs, actions, rewards, next_obs, terminals, alpha, gamma)
        return code, abs_td, stopped
    return code, 0.0, -1


@nb.njit(cache=True, _nrt=False)
def new_edges(model: ModelArrays, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, edges: np.ndarray) -> int:
    """Write into ``edges`` the flat pairs of the steps that add an edge (:func:`adds_edge`), then -1; how many."""
    n_actions = model.count.shape[1]
    n_edges = 0
    for i in range(obs.shape[0]):
        if adds_edge(model, obs[i], actions[i], next_obs[i]):
            edges[n_edges] = obs[i] * n_actions + actions[i]
            n_edges += 1
    for j in range(n_edges, edges.shape[0]):
        edges[j] = -1
    return n_edges
