"""The integrated scheme after detection, Algorithm 3 lines 10-14 (SPEC steps 3-5), and its defaults.

One function so that the SB3 callback and the batch engine run the same sequence:
newest model -> m-degree neighbourhood -> prioritized sweeping -> fusion. The defaults live
here, in core, so that the engine's protocol and ``IncrementalAdapt`` read the same numbers
without the engine importing the SB3 callback (and torch).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sb3_incrl.core.detection import DetectionResult
from sb3_incrl.core.fusion import fuse_q_tables
from sb3_incrl.core.model import ModelArrays, newest_model
from sb3_incrl.core.neighbourhood import OUTSIDE, m_degree_neighbourhood, sweep_order
from sb3_incrl.core.sweeping import SweepResult, prioritized_sweeping


class SchemeDefaults(NamedTuple):
    """The scheme's parameters by default; ``IncrementalAdapt``'s docstring says why each is what it is."""

    rho: float = 0.95
    m: int = 12
    theta: float = 0.01
    max_sweeps: int = 10_000
    max_detector_steps: int = 200_000
    reward_tolerance: float = 0.0
    change_test: str = "exact"


SCHEME_DEFAULTS = SchemeDefaults()


#: the drift tests a user can choose: "exact" is :func:`sb3_incrl.core.model.drift_test` (deterministic
#: pairs); "statistical" is :mod:`sb3_incrl.core.change_test` (stochastic pairs and noisy rewards)
CHANGE_TESTS = ("exact", "statistical")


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
    model = newest_model(original, detection.observed, detection.drift)
    nei = m_degree_neighbourhood(model, detection.drift, m)
    sweep = prioritized_sweeping(q_old, model, sweep_order(nei), gamma, theta, max_sweeps)
    return Adaptation(fuse_q_tables(q_old, sweep.q, nei), model, nei, sweep)
