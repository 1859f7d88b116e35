"""The gaps of a fixed pair list and their rates, as loops compiled by numba.

The arithmetic of :func:`granular.geometry.gaps` and :func:`granular.geometry.gap_rates`
pair by pair, in the same order of operations, so that every value is the same bits:
the distance is ``math.hypot``, which numba calls from the C library as ``np.hypot``
does (``sqrt(dx * dx + dy * dy)`` rounds otherwise), and numba does not fuse a multiply
and an add (no ``fastmath``). One call gathers the coordinates of both discs, takes the
branch vector, its length, the radii and the walls, where numpy makes a dozen passes
over the list. Used by :class:`granular.geometry.PairGaps` (GQSM's Newton residuals and
path steps).

Pairs are (i, j) as in :mod:`granular.geometry`: two discs for j >= 0, disc i and wall
w = -j otherwise (walls 1 at x = L1, 2 at y = L2, 3 at x = 0, 4 at y = 0). A periodic
list has image shifts (n1, n2) per pair and no walls. ``u`` is the configuration
(x_1, y_1, ..., x_N, y_N, L1, L2). Each function compiles on its first call and is kept
in numba's cache (``cache=True``: beside this file, in ``__pycache__``), so a machine
compiles them once.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, error_model="numpy")
def walled_gaps(radii: np.ndarray, u: np.ndarray, i: np.ndarray, j: np.ndarray,
                out: np.ndarray) -> None:
    """out_k = h of pair (i_k, j_k) between walls: |r_i - r_j| - R_i - R_j for two discs,
    L1 - x_i - R_i, L2 - y_i - R_i, x_i - R_i, y_i - R_i for walls 1-4."""
    walls = u.size - 2  # u[walls + a]: L1 (a = 0) or L2 (a = 1)
    for k in range(i.size):
        a, b = i[k], j[k]
        if b >= 0:
            dx = u[2 * a] - u[2 * b]
            dy = u[2 * a + 1] - u[2 * b + 1]
            out[k] = math.hypot(dx, dy) - radii[a] - radii[b]
        else:
            axis = (-b - 1) % 2  # walls 1, 3 bound x; 2, 4 bound y
            x = u[2 * a + axis]
            out[k] = (u[walls + axis] - x if -b <= 2 else x) - radii[a]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def walled_pair(radii: np.ndarray, u: np.ndarray, du: np.ndarray, a: int, b: int
                ) -> tuple[float, float]:
    """(h, dh/ds along u + s du) of one pair (a, b) between walls, as in
    :func:`walled_gaps_rates`."""
    if b >= 0:
        dx = u[2 * a] - u[2 * b]
        dy = u[2 * a + 1] - u[2 * b + 1]
        vx = du[2 * a] - du[2 * b]
        vy = du[2 * a + 1] - du[2 * b + 1]
        norm = math.hypot(dx, dy)
        return norm - radii[a] - radii[b], (dx * vx + dy * vy) / norm
    axis = (-b - 1) % 2
    x, v = u[2 * a + axis], du[2 * a + axis]
    if -b <= 2:
        walls = u.size - 2
        return (u[walls + axis] - x) - radii[a], du[walls + axis] - v
    return x - radii[a], v


@numba.njit(cache=True, nogil=True, error_model="numpy")
def walled_gaps_rates(radii: np.ndarray, u: np.ndarray, du: np.ndarray, i: np.ndarray,
                      j: np.ndarray, h: np.ndarray, rate: np.ndarray) -> None:
    """h as :func:`walled_gaps` and rate_k = dh_k/ds along u + s du at s = 0:
    n_ij . (du_i - du_j) for two discs, dL1 - dx_i, dL2 - dy_i, dx_i, dy_i for walls 1-4."""
    for k in range(i.size):
        h[k], rate[k] = walled_pair(radii, u, du, i[k], j[k])


@numba.njit(cache=True, nogil=True, error_model="numpy")
def walled_reach(radii: np.ndarray, u: np.ndarray, du: np.ndarray, i: np.ndarray,
                 j: np.ndarray, floor: float) -> tuple[float, bool]:
    """(the least h / -rate over the pairs closing (rate < 0) with h > ``floor``, inf if
    none; whether a closing pair has h <= ``floor``), h and rate as in
    :func:`walled_gaps_rates`: a path step's ratio test without its arrays."""
    least, touching = np.inf, False
    for k in range(i.size):
        h, rate = walled_pair(radii, u, du, i[k], j[k])
        if rate < 0.0:
            if h > floor:
                least = min(least, h / -rate)
            elif h <= floor:  # not NaN
                touching = True
    return least, touching


@numba.njit(cache=True, nogil=True, error_model="numpy")
def periodic_gaps(r_sum: np.ndarray, u: np.ndarray, i: np.ndarray, j: np.ndarray,
                  shift: np.ndarray, out: np.ndarray) -> None:
    """out_k = |d| - r_sum_k with d = r_j + (n1 L1, n2 L2) - r_i, (n1, n2) = shift_k:
    disc i and the image of disc j (``r_sum`` = R_i + R_j, summed by the caller)."""
    l1, l2 = u[u.size - 2], u[u.size - 1]
    for k in range(i.size):
        a, b = i[k], j[k]
        dx = u[2 * b] + shift[k, 0] * l1 - u[2 * a]
        dy = u[2 * b + 1] + shift[k, 1] * l2 - u[2 * a + 1]
        out[k] = math.hypot(dx, dy) - r_sum[k]


@numba.njit(cache=True, nogil=True, error_model="numpy")
def periodic_pair(r_sum: float, u: np.ndarray, du: np.ndarray, a: int, b: int, s1: float,
                  s2: float) -> tuple[float, float]:
    """(h, dh/ds along u + s du) of disc a and the image (s1, s2) of disc b, as in
    :func:`periodic_gaps_rates`."""
    n = u.size
    dx = u[2 * b] + s1 * u[n - 2] - u[2 * a]
    dy = u[2 * b + 1] + s2 * u[n - 1] - u[2 * a + 1]
    vx = du[2 * b] + s1 * du[n - 2] - du[2 * a]
    vy = du[2 * b + 1] + s2 * du[n - 1] - du[2 * a + 1]
    norm = math.hypot(dx, dy)
    return norm - r_sum, (dx * vx + dy * vy) / norm


@numba.njit(cache=True, nogil=True, error_model="numpy")
def periodic_gaps_rates(r_sum: np.ndarray, u: np.ndarray, du: np.ndarray, i: np.ndarray,
                        j: np.ndarray, shift: np.ndarray, h: np.ndarray,
                        rate: np.ndarray) -> None:
    """h as :func:`periodic_gaps` and rate_k = d . dd / |d|, dd = du_j + (n1 dL1, n2 dL2)
    - du_i the rate of the branch vector."""
    for k in range(i.size):
        h[k], rate[k] = periodic_pair(r_sum[k], u, du, i[k], j[k], shift[k, 0], shift[k, 1])


@numba.njit(cache=True, nogil=True, error_model="numpy")
def periodic_reach(r_sum: np.ndarray, u: np.ndarray, du: np.ndarray, i: np.ndarray,
                   j: np.ndarray, shift: np.ndarray, floor: float) -> tuple[float, bool]:
    """:func:`walled_reach` of a periodic list (h and rate of :func:`periodic_gaps_rates`)."""
    least, touching = np.inf, False
    for k in range(i.size):
        h, rate = periodic_pair(r_sum[k], u, du, i[k], j[k], shift[k, 0], shift[k, 1])
        if rate < 0.0:
            if h > floor:
                least = min(least, h / -rate)
            elif h <= floor:
                touching = True
    return least, touching
