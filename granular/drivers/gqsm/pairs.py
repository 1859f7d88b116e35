"""The identity of a pair in GQSM (docs/gqsm.md, "Periodic cells"): (i, j) between walls,
(i, j, n1, n2) in a periodic cell.

Between walls a pair is (i, j), j < 0 a wall code of :mod:`granular.geometry`. In a
periodic cell it is disc i and the image of disc j shifted by (n1, n2) cells: the same
two discs can touch through two images, and those are two contacts. The network, its
candidates, the events and the checkpoints carry the shifts as an (m, 2) int64 array
beside i and j, ``None`` between walls (where every function here does what the walled
code did before periodic cells existed).
"""

from __future__ import annotations

import numpy as np

#: Shifts in a periodic pair are below this in magnitude (keys pack them in 12 bits).
MAX_SHIFT = 2048


def pair_keys(n: int, i: np.ndarray, j: np.ndarray, shift: np.ndarray | None) -> np.ndarray:
    """Integer key of each pair, increasing with (i, j) and then (n1, n2): sorted pairs
    give sorted keys. Walls: i (n + 8) + j + 4 (the walled driver's key)."""
    key = np.asarray(i, np.int64) * (n + 8) + (np.asarray(j, np.int64) + 4)
    if shift is None:
        return key
    s = np.asarray(shift, np.int64).reshape(-1, 2)
    return (key * (2 * MAX_SHIFT) + s[:, 0] + MAX_SHIFT) * (2 * MAX_SHIFT) + s[:, 1] + MAX_SHIFT


def pair_order(i: np.ndarray, j: np.ndarray, shift: np.ndarray | None) -> np.ndarray:
    """The permutation that sorts pairs by (i, j) (and (n1, n2) in a periodic cell)."""
    if shift is None:
        return np.lexsort((j, i))
    return np.lexsort((shift[:, 1], shift[:, 0], j, i))


def pair_rows(i: np.ndarray, j: np.ndarray, shift: np.ndarray | None) -> np.ndarray:
    """(m, 2) rows (i, j) between walls, (m, 4) rows (i, j, n1, n2) in a periodic cell:
    the form of a pair in the events and the checkpoints."""
    cols = [np.asarray(i, np.int64), np.asarray(j, np.int64)]
    if shift is not None:
        cols += [np.asarray(shift[:, 0], np.int64), np.asarray(shift[:, 1], np.int64)]
    return np.stack(cols, axis=1).reshape(-1, len(cols))


def pair_of(ai: np.ndarray, aj: np.ndarray, ash: np.ndarray | None, k: int) -> tuple[int, ...]:
    """Pair k of the lists as a tuple: (i, j), or (i, j, n1, n2) in a periodic cell."""
    if ash is None:
        return int(ai[k]), int(aj[k])
    return int(ai[k]), int(aj[k]), int(ash[k, 0]), int(ash[k, 1])


def split_pair(pair: tuple[int, ...]) -> tuple[int, int, np.ndarray | None]:
    """(i, j, shift (1, 2) or None) of a pair tuple of :func:`pair_of`."""
    if len(pair) == 2:
        return int(pair[0]), int(pair[1]), None
    return int(pair[0]), int(pair[1]), np.array([[pair[2], pair[3]]], dtype=np.int64)


def matches(ai: np.ndarray, aj: np.ndarray, ash: np.ndarray | None,
            pair: tuple[int, ...]) -> np.ndarray:
    """(m,) bool: which pairs of the lists are ``pair`` (a tuple of :func:`pair_of`)."""
    hit = (ai == pair[0]) & (aj == pair[1])
    if ash is not None and len(pair) == 4:
        hit &= (ash[:, 0] == pair[2]) & (ash[:, 1] == pair[3])
    return hit


def take(shift: np.ndarray | None, rows: object) -> np.ndarray | None:
    """``shift[rows]``, or None between walls."""
    return None if shift is None else shift[rows]
