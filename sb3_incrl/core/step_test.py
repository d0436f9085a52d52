"""The per-step judgement ``IncrementalAdapt`` makes of one vectorised step, in one compiled call.

For each environment's step: the exact drift test's verdict against the record
(:func:`~sb3_incrl.core.model.drift_test`), and whether it adds an edge to the model's graph (a successor the record lacks), so that a kept
predecessor index (:class:`~sb3_incrl.core.neighbourhood.GraphIndex`) knows the pairs that changed.
The model's arrays are passed one by one: numba types a tuple of arrays in Python, several
microseconds a call, and this runs at every step.
"""

from __future__ import annotations

# numba caches compiled code per source file, so a cached caller does not see a change to model.py's drift_test /
# rewards_agree or to optimism.py's note_taken: this file is edited with them (last: the float32 absolute
# tolerance, REWARD_ATOL; the optimistic update's note folded into the judgement)
import numba as nb
import numpy as np

from sb3_incrl.core.model import DEPARTS, VARIES, ModelArrays, drift_test
from sb3_incrl.core.optimism import note_taken

#: bits of :func:`judge_steps`' result: a step departs, meets a record that varies, adds an edge; an episode
#: ended (nothing judged); the note asks for pairs to be propagated again
DEPARTED, VARIED, NEW_EDGES, ENDED, NOTED = 1, 2, 4, 8, 16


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
    stop_at_end: bool,
    edges: np.ndarray,
) -> int:
    """The bits above for one vectorised step; ``edges`` gets the flat pairs that add an edge, then -1.

    ``stop_at_end``: return ``ENDED`` at once if a step ended an episode (``terminals`` are then
    ``dones``, whose next observations are the next episode's: judge again with the true ones).
    """
    model = ModelArrays(count, reward_sum, reward_last, successor, successor_count, successor_terminal)
    if stop_at_end:
        for i in range(obs.shape[0]):
            if terminals[i]:
                return ENDED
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
def note_and_judge(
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
    stop_at_end: bool,
    edges: np.ndarray,
    behaviour: np.ndarray,
    last: np.ndarray,
    now: int,
    gamma: float,
    noted: np.ndarray,
) -> int:
    """An optimistic update's step in one compiled call: the step's pairs noted as taken at learner step ``now``
    (:func:`~sb3_incrl.core.optimism.note_taken` on the table the learner acts on, ``behaviour``, and ``last``;
    the pairs to propagate again written to ``noted``, then -1), then :func:`judge_steps`; its bits, with
    ``NOTED`` if the note asked for pairs."""
    model = ModelArrays(count, reward_sum, reward_last, successor, successor_count, successor_terminal)
    code = NOTED if note_taken(behaviour, model, last, obs, actions, now, gamma, noted) > 0 else 0
    return code | judge_steps(
        count, reward_sum, reward_last, successor, successor_count, successor_terminal, obs, actions, rewards,
        next_obs, terminals, tolerance, stop_at_end, edges,
    )  # fmt: skip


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
