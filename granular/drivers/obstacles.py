"""Rattlers as hard obstacles: least-displacement pushes and the trapped test.

A rattler carries no force, but it occupies space. When the moving network
overlaps a rattler, the rattler goes to the nearest point where it overlaps
nothing (:func:`nearest_free_point`, exact: the free region is the box minus
one exclusion disc of radius R + R_k around each neighbour k, and its nearest
point is a radial projection on one exclusion circle, a projection on one wall
line, or a corner where two of those boundaries cross). Rattlers that push one
another are placed in turn (Gauss-Seidel) until none overlaps. A rattler whose
nearest free point is a jump rather than a push (farther than ``max_jump``) is
trapped: it must join the network.
"""

from __future__ import annotations

import numpy as np

from granular import geometry

#: Extra clearance given to a pushed rattler, so that round-off leaves no overlap.
CLEARANCE = 1e-14
#: Overlap below which a rattler is left where it is (round-off of the network positions).
OVERLAP_TOL = 1e-14


def nearest_free_point(p: np.ndarray, r: float, centres: np.ndarray, radii: np.ndarray,
                       lengths: np.ndarray) -> np.ndarray | None:
    """Nearest point to ``p`` where a disc of radius ``r`` overlaps none of the discs
    (``centres`` (m, 2), ``radii`` (m,)) and lies inside [0, L1] x [0, L2].

    Candidates: p itself; its radial projection on each exclusion circle
    |x - c_k| = r + R_k; its projection on each wall line (x = r, x = L1 - r,
    y = r, y = L2 - r); the crossings of two circles, of a circle and a line, of
    two lines. Returns the nearest feasible candidate, or None if there is none.
    """
    rho = radii + r + CLEARANCE
    lo = np.array([r, r]) + CLEARANCE
    hi = np.asarray(lengths, float) - r - CLEARANCE
    cands = [p]
    d = p - centres
    nd = np.hypot(d[:, 0], d[:, 1])
    nd = np.where(nd > 0, nd, 1.0)
    cands += list(centres + rho[:, None] * d / nd[:, None])
    lines = [(0, lo[0]), (0, hi[0]), (1, lo[1]), (1, hi[1])]
    for axis, val in lines:
        q = p.copy()
        q[axis] = val
        cands.append(q)
    for _, va in lines[:2]:  # corners: an x line and a y line
        for _, vb in lines[2:]:
            cands.append(np.array([va, vb]))
    m = len(radii)
    for k in range(m):
        for k2 in range(k + 1, m):
            cands += _circle_circle(centres[k], rho[k], centres[k2], rho[k2])
        for axis, val in lines:
            cands += _circle_line(centres[k], rho[k], axis, val)
    cands = np.array(cands)
    dist = np.hypot(cands[:, None, 0] - centres[None, :, 0],
                    cands[:, None, 1] - centres[None, :, 1])
    ok = np.all(dist >= (radii + r)[None, :] - 1e-15, axis=1)
    ok &= np.all((cands >= lo - CLEARANCE - 1e-15) & (cands <= hi + CLEARANCE + 1e-15), axis=1)
    if not ok.any():
        return None
    moves = np.hypot(cands[:, 0] - p[0], cands[:, 1] - p[1])
    moves[~ok] = np.inf
    return cands[int(np.argmin(moves))]


def _circle_circle(c1: np.ndarray, r1: float, c2: np.ndarray, r2: float) -> list[np.ndarray]:
    d = c2 - c1
    dist = float(np.hypot(*d))
    if dist == 0 or dist > r1 + r2 or dist < abs(r1 - r2):
        return []
    a = (r1 * r1 - r2 * r2 + dist * dist) / (2 * dist)
    h = np.sqrt(max(r1 * r1 - a * a, 0.0))
    mid = c1 + a * d / dist
    perp = np.array([-d[1], d[0]]) / dist
    return [mid + h * perp, mid - h * perp]


def _circle_line(c: np.ndarray, r: float, axis: int, val: float) -> list[np.ndarray]:
    off = val - c[axis]
    if abs(off) > r:
        return []
    h = np.sqrt(r * r - off * off)
    out = []
    for sgn in (1.0, -1.0):
        q = np.empty(2)
        q[axis] = val
        q[1 - axis] = c[1 - axis] + sgn * h
        out.append(q)
    return out


def push_rattlers(radii: np.ndarray, u: np.ndarray, rattler: np.ndarray, ri: np.ndarray,
                  rj: np.ndarray, max_jump: float = 0.1, sweeps: int = 30
                  ) -> tuple[np.ndarray, int]:
    """Clear every overlap of the pairs (ri, rj) by moving rattlers only.

    Each overlapped rattler goes to its nearest free point with every other body
    fixed; if that needs a jump above ``max_jump`` times its radius, it goes
    where the network bodies alone allow and the rattlers in its way follow in
    the next sweep. Returns (u, trapped): trapped = -1 on success, else the
    index of a rattler that the network bodies alone leave no room for nearby.
    """
    u = u.copy()
    if len(ri) == 0:
        return u, -1
    pos, lengths = geometry.split(u)
    is_r_i = rattler[ri]
    is_r_j = (rj >= 0) & rattler[np.maximum(rj, 0)]
    worst = -1
    for _ in range(sweeps):
        h = geometry.gaps(radii, u, ri, rj)
        bad = h < -OVERLAP_TOL
        if not bad.any():
            return u, -1
        movers = np.unique(np.concatenate([ri[bad & is_r_i], rj[bad & is_r_j]]))
        if len(movers) == 0:
            return u, -1  # overlaps between network bodies are not ours to clear
        for d in movers:
            rows = (ri == d) | (rj == d)
            other = np.where(ri[rows] == d, rj[rows], ri[rows])
            other = other[other >= 0]
            limit = max_jump * radii[d]
            for subset in (other, other[~rattler[other]]):
                p = nearest_free_point(pos[d], radii[d], pos[subset], radii[subset], lengths)
                if p is not None and np.hypot(*(p - pos[d])) <= limit:
                    pos[d] = p
                    break
            else:
                return u, int(d)
            worst = int(d)
    h = geometry.gaps(radii, u, ri, rj)
    return u, (worst if h.min() < -OVERLAP_TOL else -1)


def trapped_cluster(radii: np.ndarray, u: np.ndarray, rattler: np.ndarray, ri: np.ndarray,
                    rj: np.ndarray, seed: int, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """The rattlers jammed together with ``seed`` and the pairs that jam them.

    Starting from rattler ``seed``, follow touching (gap < tol) rattler-rattler
    pairs; return (discs, pair indices into ri/rj of every touching pair that
    involves one of them).
    """
    h = geometry.gaps(radii, u, ri, rj)
    touch = h < tol
    cluster = {int(seed)}
    frontier = [int(seed)]
    while frontier:
        d = frontier.pop()
        for k in np.flatnonzero(touch & ((ri == d) | (rj == d))):
            other = int(rj[k] if ri[k] == d else ri[k])
            if other >= 0 and rattler[other] and other not in cluster:
                cluster.add(other)
                frontier.append(other)
    discs = np.array(sorted(cluster))
    rows = np.flatnonzero(touch & (np.isin(ri, discs) | ((rj >= 0) & np.isin(rj, discs))))
    return discs, rows
