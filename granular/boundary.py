"""The boundary of a scene: four walls, or a periodic cell (docs/physics.md, "The periodic
cell").

``"walls"`` is the box of the paper, ``[0, L1] x [0, L2]`` with walls 1 and 2 mobile.
``"periodic"`` is a rectangular cell of lengths ``L1, L2`` repeated in both directions:
a disc at ``r`` has images at ``r + (n1 L1, n2 L2)`` for all integers ``n1, n2``, and
the cell lengths are the two unknowns that the walls' positions are in the box. This
module holds the names, their check, and the wrap of positions into the cell; it has no
physics beyond that arithmetic.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from granular.errors import InputError

WALLS = "walls"
PERIODIC = "periodic"
#: The boundaries a scene can have; the first is the default.
BOUNDARIES = (WALLS, PERIODIC)


def check_boundary(value: Any, what: str = "boundary") -> str:
    """``value`` if it names a boundary (``"walls"`` or ``"periodic"``), else InputError."""
    if not isinstance(value, str) or value not in BOUNDARIES:
        raise InputError(f"{what} must be one of {list(BOUNDARIES)}, got {value!r}")
    return value


def not_yet_supported(component: str) -> InputError:
    """The error that a component not yet built for periodic cells raises (to ``raise``)."""
    return InputError(f"periodic cells are not yet supported by {component}; "
                      "use a packing with boundary='walls'")


def wrap(positions: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wrapped (N, 2) float64, image (N, 2) int64) with positions ~ wrapped + image * L.

    ``wrapped`` lies in [0, L1) x [0, L2): x - L floor(x / L), where a result that rounds
    up to L itself is put at 0 (it was within one rounding of the cell edge). A
    coordinate already in [0, L) keeps its bits. ``image`` counts the cell lengths
    removed, so an integer image shift found between wrapped positions converts back to
    the given ones (:func:`granular.geometry.find_periodic_pairs`).
    """
    pos = np.asarray(positions, dtype=np.float64)
    lengths = np.asarray(lengths, dtype=np.float64)
    image = np.floor(pos / lengths).astype(np.int64)
    inside = image == 0
    wrapped = np.where(inside, pos, pos - image * lengths)
    edge = wrapped >= lengths  # rounded up onto the far edge
    wrapped = np.where(edge, 0.0, np.maximum(wrapped, 0.0))
    image = image + edge
    return wrapped, image
