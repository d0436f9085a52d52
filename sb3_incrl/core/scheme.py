"""The integrated scheme after detection, Algorithm 3 lines 10-14 (SPEC steps 3-5).

One function so that the SB3 callback and the batch engine run the same sequence:
newest model -> m-degree neighbourhood -> prioritized sweeping -> fusion.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sb3_incrl.core.detection import DetectionResult
from sb3_incrl.core.fusion import fuse_q_tables
from sb3_incrl.core.model import ModelArrays, newest_model
from sb3_incrl.core.neighbourhood import OUTSIDE, m_degree_neighbourhood, sweep_order
from sb3_incrl.core.sweeping import SweepResult, prioritized_sweeping


class Adaptation(NamedTuple):
    """``q`` is Q_n; ``model`` the newest model; ``nei`` the NEI of each pair (OUTSIDE: not in E_dn^m)."""

    q: np.ndarray
    model: ModelArrays
    nei: np.ndarray
    sweep: SweepResult

    @property
    def neighbourhood_pairs(self) -> int:
        return int(np.count_nonzero(self.nei != OUTSIDE))


def adapt_q_table(
    q_old: np.ndarray,
    original: ModelArrays,
    detection: DetectionResult,
    m: int,
    gamma: float,
    theta: float,
    max_sweeps: int,
) -> Adaptation:
    """Q_n from the old Q, the original model and what the detector-agent found."""
    model = newest_model(original, detection.observed)
    nei = m_degree_neighbourhood(model, detection.drift, m)
    sweep = prioritized_sweeping(q_old, model, sweep_order(nei), gamma, theta, max_sweeps)
    return Adaptation(fuse_q_tables(q_old, sweep.q, nei), model, nei, sweep)
