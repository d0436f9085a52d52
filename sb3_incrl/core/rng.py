"""A small seeded random stream that compiled code reads at no call cost.

numpy's ``Generator`` works inside numba, but boxing it at each call from Python costs more
than a whole environment step (docs/design.md). The stream is therefore SplitMix64 over a
one-element ``uint64`` array: the state travels as a plain array, and numpy's
``SeedSequence`` turns any seed (or none) into that state, so seeding keeps numpy's rules.
"""

from __future__ import annotations

import numba as nb
import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_TO_UNIT = 1.0 / 9007199254740992.0  # 2**-53


def make_rng(seed: int | np.random.SeedSequence | None) -> np.ndarray:
    """The state of a new stream; the same seed gives the same stream."""
    sequence = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return sequence.generate_state(1, np.uint64)


@nb.njit(cache=True)
def random_uniform(rng: np.ndarray) -> float:
    """Next number of the stream, uniform in [0, 1)."""
    rng[0] += _GOLDEN
    z = rng[0]
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)) * _TO_UNIT
