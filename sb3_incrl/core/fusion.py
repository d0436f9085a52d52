"""Fusion of Q-tables, Algorithm 3 line 14 of the paper (SPEC step 5)."""

from __future__ import annotations

import numpy as np

from sb3_incrl.core.neighbourhood import OUTSIDE


def fuse_q_tables(q_old: np.ndarray, q_dn: np.ndarray, nei: np.ndarray) -> np.ndarray:
    """Q_n = Q_dn on the neighbourhood E_dn^m (``nei`` != OUTSIDE), the old Q elsewhere."""
    return np.where(nei != OUTSIDE, q_dn, q_old)
