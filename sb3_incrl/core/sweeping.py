"""Prioritized sweeping of the drift environment, Algorithm 2 of the paper."""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

from sb3_incrl.core.model import ModelArrays
from sb3_incrl.core.qlearning import row_max


class SweepResult(NamedTuple):
    """``q`` is Q_dn on the swept pairs and the old Q elsewhere; ``converged`` is Delta_max < theta.

    ``backups`` counts the pairs written; ``backups_computed`` every expected backup computed, written
    or only checked (:func:`~sb3_incrl.core.propagation.propagate_changes` checks predecessors it
    does not write; a sweep computes what it writes).
    """

    q: np.ndarray
    sweeps: int
    backups: int
    delta_max: float
    converged: bool
    backups_computed: int = 0


@nb.njit(cache=True, _nrt=False, inline="always")  # a per-pair leaf: no reference counting, inlined
def expected_backup(q: np.ndarray, model: ModelArrays, s: int, a: int, gamma: float) -> float:
    """sum_s' p(s'|s,a) [r(s,a) + gamma max_a' Q(s',a')], with no bootstrap past a terminal s'."""
    total = model.count[s, a]
    value = model.reward_sum[s, a] / total
    for k in range(model.successor.shape[2]):
        n = model.successor_count[s, a, k]
        if n > 0 and not model.successor_terminal[s, a, k]:
            value += gamma * (n / total) * row_max(q, model.successor[s, a, k])
    return value


@nb.njit(cache=True, _nrt=False)  # inlined per-pair leaves: no reference counting
def _sweep(q, model, order, gamma, theta, max_sweeps):
    n_actions = q.shape[1]
    sweeps = 0
    delta_max = np.inf
    while sweeps < max_sweeps and delta_max >= theta:
        delta_max = 0.0
        for idx in order:
            s = idx // n_actions
            a = idx % n_actions
            new = expected_backup(q, model, s, a, gamma)
            delta_max = max(delta_max, abs(new - q[s, a]))
            q[s, a] = new
        sweeps += 1
    return sweeps, delta_max


def sweep_in_place(
    q: np.ndarray, model: ModelArrays, order: np.ndarray, gamma: float, theta: float, max_sweeps: int
) -> SweepResult:
    """Sweeps over ``order`` (E_dn^m by increasing NEI) until Delta_max < theta, writing into ``q`` itself.

    Only the pairs of ``order`` are written, and every other pair is read as it was: the
    table left behind is Q_dn on the neighbourhood and the old Q elsewhere, i.e. already the
    fusion Q_n of Algorithm 3 (line 14), at a cost of O(pairs swept), never a copy of Q.
    ``max_sweeps`` bounds the work; the result says whether theta was met.
    """
    if order.size == 0:
        return SweepResult(q, 0, 0, 0.0, True, 0)
    sweeps, delta_max = _sweep(q, model, order, gamma, theta, max_sweeps)
    backups = int(sweeps * order.size)
    return SweepResult(q, int(sweeps), backups, float(delta_max), bool(delta_max < theta), backups)


def prioritized_sweeping(
    q_old: np.ndarray, model: ModelArrays, order: np.ndarray, gamma: float, theta: float, max_sweeps: int
) -> SweepResult:
    """:func:`sweep_in_place` on a copy of the old Q (which is left as it was)."""
    return sweep_in_place(q_old.copy(), model, order, gamma, theta, max_sweeps)
