"""The integrated scheme after detection, Algorithm 3 lines 10-14 (SPEC steps 3-5).

One sequence so that the SB3 callback and the batch engine run the same steps:
newest model -> m-degree neighbourhood -> prioritized sweeping -> fusion
(``sb3_incrl.adapt.updates.Neighbourhood`` runs it; its parameters' defaults live there).
:func:`adapt_in_place` does the steps at the cost of the drift's neighbourhood: the newest model
is written at the detector's pairs only, the neighbourhood search touches only its own pairs
(given a kept :class:`~sb3_incrl.core.neighbourhood.GraphIndex`), and sweeping in place on Q
writes only the neighbourhood's pairs, which is the fusion Q_n itself.
:func:`adapt_q_table` is the same on copies, leaving its arguments as they were.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sb3_incrl.core.detection import DetectionResult
from sb3_incrl.core.model import ModelArrays, update_newest_model, with_more_slots
from sb3_incrl.core.neighbourhood import OUTSIDE, GraphIndex, Neighbourhood, neighbourhood
from sb3_incrl.core.sweeping import SweepResult, sweep_in_place


class Adaptation(NamedTuple):
    """``q`` is Q_n; ``model`` the newest model; ``nei`` the NEI of each pair (OUTSIDE: not in E_dn^m)."""

    q: np.ndarray
    model: ModelArrays
    nei: np.ndarray
    sweep: SweepResult

    @property
    def neighbourhood_pairs(self) -> int:
        return int(np.count_nonzero(self.nei != OUTSIDE))


class LocalAdaptation(NamedTuple):
    """What :func:`adapt_in_place` did: the newest ``model``, E_dn^m as pairs, and the sweep (``sweep.q`` is Q_n)."""

    model: ModelArrays
    neighbourhood: Neighbourhood
    sweep: SweepResult

    @property
    def neighbourhood_pairs(self) -> int:
        return int(self.neighbourhood.pairs.size)


def detector_pairs(detection: DetectionResult) -> np.ndarray:
    """Flat indices of the pairs the detector took (O(pairs) when the detector lists them)."""
    if detection.taken is not None:
        return detection.taken
    return np.flatnonzero(detection.observed.count)


def install_detection(model: ModelArrays, detection: DetectionResult) -> tuple[ModelArrays, np.ndarray, np.ndarray]:
    """The newest model written into ``model`` at the detector's pairs: (the model written, the flat pairs the
    detector took, the flat drift pairs)."""
    taken = detector_pairs(detection)
    model = update_newest_model(model, detection.observed, taken, detection.drift)
    if detection.taken is None:  # a detection that does not list its pairs may mark drift pairs it did not take
        drift_pairs = np.flatnonzero(detection.drift)
    else:
        drift_pairs = taken[detection.drift.reshape(-1)[taken]]
    return model, taken, drift_pairs


def adapt_in_place(
    q: np.ndarray,
    model: ModelArrays,
    detection: DetectionResult,
    m: int,
    gamma: float,
    theta: float,
    max_sweeps: int,
    index: GraphIndex | None = None,
    changed: np.ndarray | None = None,
) -> LocalAdaptation:
    """Q_n into ``q`` and the newest model into ``model`` (both written in place), from what the detector found.

    ``index``: :func:`~sb3_incrl.core.neighbourhood.graph_index` of ``model`` as it was before
    (kept across drifts, so that no step costs O(|S| x |A|)); ``changed``: every pair whose
    successors changed since the index was built, default the detector's pairs. Without an
    index, one is built from the newest model.
    """
    model, taken, drift_pairs = install_detection(model, detection)
    if index is not None and changed is None:
        changed = taken
    found = neighbourhood(model, drift_pairs, m, index, changed)
    sweep = sweep_in_place(q, model, found.pairs, gamma, theta, max_sweeps)
    return LocalAdaptation(model, found, sweep)


def adapt_q_table(
    q_old: np.ndarray,
    original: ModelArrays,
    detection: DetectionResult,
    m: int,
    gamma: float,
    theta: float,
    max_sweeps: int,
) -> Adaptation:
    """Q_n from the old Q, the original model and what the detector-agent found (:func:`adapt_in_place` on copies)."""
    slots = max(original.successor.shape[2], detection.observed.successor.shape[2])
    local = adapt_in_place(q_old.copy(), with_more_slots(original, slots), detection, m, gamma, theta, max_sweeps)
    nei = np.full(q_old.shape, OUTSIDE, np.int64)
    nei.reshape(-1)[local.neighbourhood.pairs] = local.neighbourhood.nei
    return Adaptation(local.sweep.q, local.model, nei, local.sweep)
