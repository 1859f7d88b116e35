"""Ties decided by a fixed rule, not by rounding (docs/gqsm.md, "Ties").

A driver chooses among candidates by a key: the largest traction, the first force to
vanish, the first gap to close. Two candidates whose keys are equal in exact arithmetic
(a mirror-symmetric scene) come out of the floating-point arithmetic with keys that
differ in their last bits, and which one wins then depends on the CPU (AVX-512 or AVX2
kernels, another BLAS). So a decision takes every candidate whose key lies within a
stated band of the best one, and among those the one that comes first in a fixed order:
the smallest position, where positions follow the pairs sorted by (i, j).

The bands are a few orders of magnitude above the round-off of the keys and far below
the margins of generic decisions (the measured margins of a GQSM run are in
docs/gqsm.md), so they change no generic decision.
"""

from __future__ import annotations

import numpy as np

#: Relative band of a tie between forces (or ratios of forces): keys within this
#: fraction of the best key's magnitude are tied. A force solve is accurate to about
#: 1e-13 relative; no decision of a measured GQSM run had a margin below 1e-9.
FORCE_RTOL = 1e-10


def smallest_within(key: np.ndarray, band: float) -> int:
    """Position of the decision min(key), ties by position.

    Candidates c with key[c] <= min(key) + band are tied; the smallest such position
    wins. Returns -1 for an empty key.
    """
    key = np.asarray(key, dtype=float)
    if key.size == 0:
        return -1
    return int(np.flatnonzero(key <= key.min() + band)[0])


def largest_within(key: np.ndarray, band: float) -> int:
    """Position of the decision max(key), ties by position (key >= max(key) - band)."""
    return smallest_within(-np.asarray(key, dtype=float), band)


def ranked_within(key: np.ndarray, band: float, count: int) -> list[int]:
    """Up to ``count`` positions in decreasing key, each picked by :func:`largest_within`
    among those not yet picked (a greedy ranking that is the same on every CPU)."""
    key = np.asarray(key, dtype=float).copy()
    out: list[int] = []
    for _ in range(min(count, key.size)):
        k = largest_within(key, band)
        out.append(k)
        key[k] = -np.inf
    return out


def idle(force: np.ndarray, rate: np.ndarray, band: float, rate_band: float) -> np.ndarray:
    """Mask of the idle contacts: |f| <= band and |df/dq| <= rate_band.

    On a fixed network the forces are affine in the load, f(q) = f0 + (q - q0) df/dq,
    so a contact whose force and rate are both zero carries no force at any q: a
    structural zero (a disc held by two collinear contacts and no load, a force-free
    cluster). Round-off leaves such a pair at +-1e-17 with a rate of either sign,
    which would decide by the CPU whether its force "vanishes" now. An idle contact
    starts no event; it stays in the network and leaves only through a later move that
    loads it.
    """
    return (np.abs(force) <= band) & (np.abs(rate) <= rate_band)


def force_band(scale: float) -> float:
    """The tie band of forces of magnitude ``scale``: :data:`FORCE_RTOL` scale."""
    return FORCE_RTOL * abs(float(scale))
