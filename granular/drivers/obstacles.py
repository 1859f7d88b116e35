"""Rattlers as hard obstacles: least-displacement pushes and the trapped test.

A rattler carries no force, but it occupies space. When the moving network
overlaps a rattler, the rattler goes to the nearest point where it overlaps
nothing (:func:`nearest_free_point`, exact: the free region is the box minus
one exclusion disc of radius R + R_k around each neighbour k, and its nearest
point is a radial projection on one exclusion circle, a projection on one wall
line, or a corner where two of those boundaries cross). Rattlers that push one
another are placed in turn (Gauss-Seidel), and chains that this does not clear
are pushed jointly (:func:`joint_clear`). A push is a straight move that goes no
deeper into a network disc than its start (:func:`passes_through`): where the nearest
free point lies behind a disc (a rattler closing a gate narrower than itself), the
rattler goes to the nearest free point such a move reaches
(:func:`nearest_reachable_point`). Chains are pushed jointly first by a small linear
program on all of them (:func:`joint_push`, the gaps linearised); where that has no
solution, each cluster of overlapped rattlers alone, by its linear program,
else by the exact joint push (:func:`exact_push`)

    min sum_i |d_i|^2  over the movers' displacements d_i,
    subject to h_c(u + d) >= t_c on every pair c of a mover (t_c ~ RATTLER_CLEARANCE),

with the exact gaps h (SLSQP), which clears what the linearisation cannot see:
a nearly straight chain squeezed by an overlap delta has no first-order
clearing move, but buckles sideways by ~sqrt(delta R). A rattler whose nearest
reachable free point is a jump rather than a push (farther than ``max_jump``), or a
cluster that none of these clear (moves within ``max_jump`` radii, no overlap
beyond RATTLER_OVERLAP_TOL), is trapped: it must join the network. The trapped rattler
named is one of that cluster, not of a deeper but clearable overlap elsewhere.

Two implementations of the sweeps: :func:`nearest_free_point` and
:func:`reference_sweeps` are the readable numpy reference (the tests' oracle);
:class:`Pusher` (and :func:`push_rattlers`, its one-off form) runs them in one
launch of the Taichi kernel :mod:`granular.kernels.obstacles`, which follows the
reference candidate for candidate and agrees with it to round-off; where a nearest
free point is not reachable (rare), the kernel stops with :data:`DETOUR` and the push
is redone by the reference.
"""

from __future__ import annotations

from functools import lru_cache

import highspy
import numpy as np
import scipy.sparse as sp
from scipy.optimize import minimize

from granular import geometry
from granular.errors import InputError
from granular.rigid import new_highs
from granular.tolerances import (
    CLEAR,
    DETOUR,
    OVERLAPS_LEFT,
    RATTLER_CLEARANCE,
    RATTLER_OVERLAP_TOL,
)


def nearest_free_point(p: np.ndarray, r: float, centres: np.ndarray, radii: np.ndarray,
                       lengths: np.ndarray) -> np.ndarray | None:
    """Nearest point to ``p`` where a disc of radius ``r`` overlaps none of the discs
    (``centres`` (m, 2), ``radii`` (m,)) and lies inside [0, L1] x [0, L2].

    Candidates: p itself; its radial projection on each exclusion circle
    |x - c_k| = r + R_k; its projection on each wall line (x = r, x = L1 - r,
    y = r, y = L2 - r); the crossings of two circles, of a circle and a line, of
    two lines. Returns the nearest feasible candidate, or None if there is none.
    The numpy reference; ``_nearest`` in :mod:`granular.kernels.obstacles` is its
    compiled twin (same candidates, order and tolerances).
    """
    rho, lo, hi, d, nd = _frame(p, r, centres, radii, lengths)
    quick = _deepest_projection(p, r, centres, radii, rho, d, nd, lo, hi)
    if quick is not None:
        return quick
    return _nearest_of(p, r, _boundary_points(p, centres, rho, d, nd, lo, hi), centres, radii,
                       lo, hi)


def _frame(p: np.ndarray, r: float, centres: np.ndarray, radii: np.ndarray,
           lengths: np.ndarray) -> tuple[np.ndarray, ...]:
    """(rho, lo, hi, d, nd) of a disc of radius r at p: exclusion radii R_k + r +
    RATTLER_CLEARANCE, the box [lo, hi] its centre may take, d = p - c_k and |d| (1 where 0)."""
    d = p - centres
    nd = np.hypot(d[:, 0], d[:, 1])
    return (radii + r + RATTLER_CLEARANCE, np.array([r, r]) + RATTLER_CLEARANCE,
            np.asarray(lengths, float) - r - RATTLER_CLEARANCE, d, np.where(nd > 0, nd, 1.0))


def nearest_reachable_point(p: np.ndarray, r: float, centres: np.ndarray, radii: np.ndarray,
                            lengths: np.ndarray) -> np.ndarray | None:
    """Nearest free point (as :func:`nearest_free_point`) that a straight push from ``p``
    reaches, i.e. for which :func:`passes_through` is False: a disc in a gate narrower
    than itself cannot jump through a gate disc to the free space behind it.

    When the nearest free point is reachable, it is the answer. Otherwise the answer is
    a candidate of :func:`nearest_free_point` or a point where an edge of the region a
    straight push reaches meets a boundary of the free region: these edges are rays from
    p, tangent to an exclusion circle |x - c_k| = R_k + r that p is outside, or
    perpendicular to p - c_k where p is inside it (the push may not go deeper).
    """
    q = nearest_free_point(p, r, centres, radii, lengths)
    if q is None or not passes_through(p, q, centres, radii, r):
        return q
    return _reachable_search(p, r, centres, radii, lengths)


def _reachable_search(p: np.ndarray, r: float, centres: np.ndarray, radii: np.ndarray,
                      lengths: np.ndarray) -> np.ndarray | None:
    """The full search of :func:`nearest_reachable_point`, for a p whose nearest free
    point the caller already found to pass through a disc."""
    rho, lo, hi, d, nd = _frame(p, r, centres, radii, lengths)
    cands = np.concatenate([_boundary_points(p, centres, rho, d, nd, lo, hi),
                            _ray_points(p, centres, radii + r, rho, nd, lo, hi)])
    keep = ~moves_pass_through(p, cands, centres, radii, r)
    return _nearest_of(p, r, cands[keep], centres, radii, lo, hi)


def passes_through(p: np.ndarray, p_new: np.ndarray, centres: np.ndarray, radii: np.ndarray,
                   r: float) -> bool:
    """True if the straight move p -> p_new of a disc of radius r goes deeper into one of
    the discs (``centres``, ``radii``) than it is at p (:func:`moves_pass_through` of one
    move)."""
    return bool(moves_pass_through(p, np.reshape(p_new, (1, 2)), centres, radii, r)[0])


def moves_pass_through(p: np.ndarray, ends: np.ndarray, centres: np.ndarray,
                       radii: np.ndarray, r: float) -> np.ndarray:
    """(k,) bool: for each end point of ``ends`` (k, 2), whether the straight move p -> end
    of a disc of radius r goes deeper into one of the discs (``centres``, ``radii``) than
    it is at p.

    With s = end - p, the point of the move nearest centre c_k is x = p + t s,
    t = clip((c_k - p) . s / (s . s), 0, 1); the move passes through disc k when
    R_k + r - |x - c_k| > max(R_k + r - |p - c_k|, 0) + RATTLER_OVERLAP_TOL. A move of
    length 0 passes through nothing. Each move's arithmetic is that of a move alone.
    """
    ends = np.asarray(ends, np.float64)
    sx, sy = ends[:, :1] - p[0], ends[:, 1:] - p[1]  # (k, 1)
    ss = sx * sx + sy * sy
    if len(radii) == 0:
        return np.zeros(len(ends), dtype=bool)
    cx, cy = centres[:, 0], centres[:, 1]
    with np.errstate(invalid="ignore", divide="ignore"):  # moves of length 0: masked
        t = np.clip(((cx - p[0]) * sx + (cy - p[1]) * sy) / ss, 0.0, 1.0)
    reach = radii + r
    depth = reach - np.hypot(p[0] + t * sx - cx, p[1] + t * sy - cy)
    start = reach - np.hypot(p[0] - cx, p[1] - cy)
    return (ss[:, 0] > 0) & np.any(depth > np.maximum(start, 0.0) + RATTLER_OVERLAP_TOL,
                                   axis=1)


def _boundary_points(p: np.ndarray, centres: np.ndarray, rho: np.ndarray, d: np.ndarray,
                     nd: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The candidates of :func:`nearest_free_point` (m, 2), in its order: p, the radial
    projections on the exclusion circles (radii ``rho``), the wall projections and
    corners, the crossings of two circles, of a circle and a wall line."""
    parts = [p[None, :], centres + rho[:, None] * d / nd[:, None],
             np.array([[lo[0], p[1]], [hi[0], p[1]], [p[0], lo[1]], [p[0], hi[1]],
                       [lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])]
    # crossings of two exclusion circles
    k1, k2 = _pairs_of(len(rho))
    dc = centres[k2] - centres[k1]
    dist = np.hypot(dc[:, 0], dc[:, 1])
    ok = (dist > 0) & (dist <= rho[k1] + rho[k2]) & (dist >= np.abs(rho[k1] - rho[k2]))
    if ok.any():
        k1, k2, dc, dist = k1[ok], k2[ok], dc[ok], dist[ok]
        along = (rho[k1] ** 2 - rho[k2] ** 2 + dist**2) / (2 * dist)
        h = np.sqrt(np.maximum(rho[k1] ** 2 - along**2, 0.0))
        mid = centres[k1] + (along / dist)[:, None] * dc
        perp = np.stack([-dc[:, 1], dc[:, 0]], axis=1) / dist[:, None]
        parts += [mid + h[:, None] * perp, mid - h[:, None] * perp]
    # crossings of an exclusion circle and a wall line
    for axis, val in ((0, lo[0]), (0, hi[0]), (1, lo[1]), (1, hi[1])):
        off = val - centres[:, axis]
        ok = np.abs(off) <= rho
        if ok.any():
            h = np.sqrt(rho[ok] ** 2 - off[ok] ** 2)
            for sgn in (1.0, -1.0):
                q = np.empty((int(ok.sum()), 2))
                q[:, axis] = val
                q[:, 1 - axis] = centres[ok, 1 - axis] + sgn * h
                parts.append(q)
    return np.concatenate(parts)


def _ray_points(p: np.ndarray, centres: np.ndarray, reach: np.ndarray, rho: np.ndarray,
                nd: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Where the edges of the region a straight push from p reaches cross the exclusion
    circles (radii ``rho``) and the wall lines: rays p + t e, t > 0, with e tangent to
    each circle of radius ``reach`` that p is outside (angle +-asin(reach/|c - p|)
    from c - p) or perpendicular to c - p for each that p is inside."""
    half = np.where(nd > reach, np.arcsin(np.minimum(reach / nd, 1.0)), 0.5 * np.pi)
    base = np.arctan2(centres[:, 1] - p[1], centres[:, 0] - p[0])
    ang = np.concatenate([base + half, base - half])
    e = np.stack([np.cos(ang), np.sin(ang)], axis=1)  # (rays, 2)
    # circle j: |p + t e - c_j| = rho_j  ->  t = b +- sqrt(b^2 - |p - c_j|^2 + rho_j^2)
    b = e @ (centres - p).T  # (rays, m)
    disc = b * b - nd[None, :] ** 2 + rho[None, :] ** 2
    root = np.sqrt(np.maximum(disc, 0.0))
    ts = [np.where(disc >= 0, b + root, -1.0), np.where(disc >= 0, b - root, -1.0)]
    for axis in (0, 1):  # wall lines x_axis = lo, hi
        with np.errstate(divide="ignore", invalid="ignore"):
            for val in (lo[axis], hi[axis]):
                ts.append(((val - p[axis]) / e[:, axis])[:, None])
    t = np.concatenate(ts, axis=1)
    hit = np.isfinite(t) & (t > 0)
    return p + t[hit][:, None] * np.broadcast_to(e[:, None, :], (*t.shape, 2))[hit]


def _nearest_of(p: np.ndarray, r: float, cands: np.ndarray, centres: np.ndarray,
                radii: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """The candidate nearest p among those free of the discs and inside [lo, hi]
    (the first of equal distances), or None."""
    if len(cands) == 0:
        return None
    dist = np.hypot(cands[:, None, 0] - centres[None, :, 0],
                    cands[:, None, 1] - centres[None, :, 1])
    ok = np.all(dist >= (radii + r)[None, :] - 1e-15, axis=1)
    ok &= np.all((cands >= lo - RATTLER_CLEARANCE - 1e-15)
                 & (cands <= hi + RATTLER_CLEARANCE + 1e-15), axis=1)
    if not ok.any():
        return None
    moves = np.hypot(cands[:, 0] - p[0], cands[:, 1] - p[1])
    moves[~ok] = np.inf
    return cands[int(np.argmin(moves))]


def _deepest_projection(p: np.ndarray, r: float, centres: np.ndarray, radii: np.ndarray,
                        rho: np.ndarray, d: np.ndarray, nd: np.ndarray, lo: np.ndarray,
                        hi: np.ndarray) -> np.ndarray | None:
    """The nearest free point when a bound on it is attained by one candidate, else None.

    Every free point lies outside each exclusion circle and inside each wall
    line, so its distance from p is at least the depth of the deepest violated
    boundary (rho_k - |p - c_k| for a circle, the overshoot for a wall). The
    projection of p onto that boundary attains the bound: when it is free it is
    the nearest free point, the same candidate :func:`nearest_free_point` would
    pick among all of them. Otherwise the distance to the outside of the union
    of two exclusion discs (the deepest and the one its projection enters) is a
    bound too, attained by a projection or a crossing point; when that point is
    free it is the answer. None sends the caller to the full enumeration.
    """
    depth = rho - nd
    walls = np.concatenate([lo - p, p - hi])
    kw = int(np.argmax(walls))
    k = int(np.argmax(depth)) if len(depth) else -1
    deepest = depth[k] if k >= 0 else -np.inf
    if max(deepest, walls[kw]) <= 0.0:  # p may be free: then it is its own nearest point
        dist = np.hypot(p[0] - centres[:, 0], p[1] - centres[:, 1])
        return p.copy() if _is_free(p, dist, radii, r, lo, hi) else None
    if deepest >= walls[kw]:
        cand = centres[k] + rho[k] * d[k] / nd[k]
    else:
        cand = p.copy()
        cand[kw % 2] = lo[kw] if kw < 2 else hi[kw - 2]
    dist = np.hypot(cand[0] - centres[:, 0], cand[1] - centres[:, 1])
    if _is_free(cand, dist, radii, r, lo, hi):
        return cand
    if deepest < walls[kw]:
        return None
    # second try: the nearest point outside the union of the exclusion discs of k
    # and of the disc k2 that its projection enters (a lower bound again): the
    # projection on circle k2 if it lies outside disc k, or a crossing of the two
    excess = radii + r - dist
    k2 = int(np.argmax(excess))
    if excess[k2] <= 1e-15:
        return None  # the projection is blocked by a wall only
    cands = []
    proj2 = centres[k2] + rho[k2] * d[k2] / nd[k2]
    if np.hypot(proj2[0] - centres[k, 0], proj2[1] - centres[k, 1]) >= rho[k]:
        cands.append(proj2)
    a1, a2 = min(k, k2), max(k, k2)
    dc = centres[a2] - centres[a1]
    sep = float(np.hypot(dc[0], dc[1]))
    if 0.0 < sep <= rho[a1] + rho[a2] and sep >= abs(rho[a1] - rho[a2]):
        # x * x, not x ** 2: on scalars ** calls pow, which may differ from the exact
        # square that the array formulas of nearest_free_point (and the kernel) use
        along = (rho[a1] * rho[a1] - rho[a2] * rho[a2] + sep * sep) / (2 * sep)
        h = np.sqrt(max(rho[a1] * rho[a1] - along * along, 0.0))
        mid = centres[a1] + (along / sep) * dc
        perp = np.array([-dc[1], dc[0]]) / sep
        cands += [mid + h * perp, mid - h * perp]
    if not cands:
        return None
    pts = np.array(cands)
    best = pts[int(np.argmin(np.hypot(pts[:, 0] - p[0], pts[:, 1] - p[1])))]
    dist = np.hypot(best[0] - centres[:, 0], best[1] - centres[:, 1])
    return best if _is_free(best, dist, radii, r, lo, hi) else None


def _is_free(c: np.ndarray, dist: np.ndarray, radii: np.ndarray, r: float, lo: np.ndarray,
             hi: np.ndarray) -> bool:
    """Point c (distances ``dist`` to the centres) overlaps no disc and is inside the box,
    with the tolerances of :func:`nearest_free_point`."""
    inside = np.all((c >= lo - RATTLER_CLEARANCE - 1e-15) & (c <= hi + RATTLER_CLEARANCE + 1e-15))
    return bool(inside and np.all(dist >= radii + r - 1e-15))


@lru_cache(maxsize=64)
def _pairs_of(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs k1 < k2 of m items (cached: called for every pushed rattler)."""
    return np.triu_indices(m, 1)


class Pusher:
    """The pushes of :func:`push_rattlers` for one pair list, reusable across configurations.

    Built once per (``radii``, ``rattler``, ``ri``, ``rj``): the per-rattler
    neighbour lists are packed then, and each :meth:`push` is one launch of the
    Taichi kernel :class:`granular.kernels.obstacles.RattlerSweeps` (the
    compiled twin of :func:`reference_sweeps`, same results to round-off), plus
    :func:`joint_clear` when the sweeps leave overlaps.
    """

    def __init__(self, radii: np.ndarray, rattler: np.ndarray, ri: np.ndarray, rj: np.ndarray,
                 max_jump: float = 0.1, sweeps: int = 8):
        from granular.kernels.obstacles import RattlerSweeps

        self.radii = np.ascontiguousarray(radii, np.float64)
        self.rattler = np.asarray(rattler, bool)
        self.ri, self.rj = np.asarray(ri), np.asarray(rj)
        if len(self.rattler) != len(self.radii) or len(self.ri) != len(self.rj):
            raise InputError(f"Pusher: {len(self.radii)} radii, {len(self.rattler)} rattler "
                             f"flags, {len(self.ri)} and {len(self.rj)} pair indices")
        self.max_jump, self.sweeps = float(max_jump), int(sweeps)
        self._sweeps = RattlerSweeps(self.radii, self.rattler, self.ri, self.rj, self.max_jump,
                                     self.sweeps)

    def push(self, u: np.ndarray, exact: bool = True) -> tuple[np.ndarray, int]:
        """Clear the overlaps of the pairs at configuration u (not modified).

        Returns (u after the pushes, trapped) exactly as :func:`push_rattlers`.
        ``exact=False`` stops at the linear programs of :func:`joint_clear`: a trapped
        result is then only "no linearised clearing move", and clears that it reports
        are final (cheaper where chains are jammed, as in the tries of a bisection).
        """
        if len(u) != 2 * len(self.radii) + 2:
            raise InputError(f"Pusher: u has {len(u)} entries, expected "
                             f"{2 * len(self.radii) + 2}")
        v, status = self._sweeps.push(u)
        if status == DETOUR:  # rare: the reference searches the points a push reaches
            v, status = reference_sweeps(self.radii, u, self.rattler, self.ri, self.rj,
                                         self.max_jump, self.sweeps)
        if status == OVERLAPS_LEFT:
            return joint_clear(self.radii, v, self.rattler, self.ri, self.rj, self.max_jump,
                               exact)
        return v, status


def push_rattlers(radii: np.ndarray, u: np.ndarray, rattler: np.ndarray, ri: np.ndarray,
                  rj: np.ndarray, max_jump: float = 0.1, sweeps: int = 8
                  ) -> tuple[np.ndarray, int]:
    """Clear every overlap of the pairs (ri, rj) by moving rattlers only.

    Each overlapped rattler goes to its nearest free point with every other body
    fixed (Gauss-Seidel sweeps); if that needs a jump above ``max_jump`` times
    its radius or passes through a network disc, it goes to the nearest point that
    the network bodies alone allow and a straight push reaches, and the rattlers in
    its way follow in the next sweep. Rattlers that still overlap after
    ``sweeps`` (chains pushing one another) are moved jointly by
    :func:`joint_clear`. Returns (u, trapped): trapped = -1 on success, else the
    index of a rattler for which no nearby clearing move exists. One-off form of
    :class:`Pusher` (build that once to push many configurations with the same pairs).
    """
    return Pusher(radii, rattler, ri, rj, max_jump, sweeps).push(u)


def reference_sweeps(radii: np.ndarray, u: np.ndarray, rattler: np.ndarray, ri: np.ndarray,
                     rj: np.ndarray, max_jump: float = 0.1, sweeps: int = 8
                     ) -> tuple[np.ndarray, int]:
    """The Gauss-Seidel sweeps of :func:`push_rattlers` in numpy: the readable reference
    of the Taichi kernel (tests compare the two; production uses the kernel).

    Returns (u, status): status -1 all clear, d >= 0 rattler d trapped, or
    OVERLAPS_LEFT (-2) when overlaps remain after ``sweeps`` (then
    :func:`joint_clear` takes over).
    """
    u = np.array(u, dtype=np.float64)
    if len(ri) == 0:
        return u, CLEAR
    pos, lengths = geometry.split(u)
    is_r_i = rattler[ri]
    is_r_j = (rj >= 0) & rattler[np.maximum(rj, 0)]
    for _ in range(sweeps):
        h = geometry.gaps(radii, u, ri, rj)
        bad = h < -RATTLER_OVERLAP_TOL
        if not bad.any():
            return u, CLEAR
        movers = np.unique(np.concatenate([ri[bad & is_r_i], rj[bad & is_r_j]]))
        if len(movers) == 0:
            return u, CLEAR  # overlaps between network bodies are not ours to clear
        for d in movers:
            rows = (ri == d) | (rj == d)
            other = np.where(ri[rows] == d, rj[rows], ri[rows])
            other = other[other >= 0]
            net = other[~rattler[other]]
            limit = max_jump * radii[d]
            p = nearest_free_point(pos[d], radii[d], pos[other], radii[other], lengths)
            if p is None or np.hypot(*(p - pos[d])) > limit or passes_through(
                    pos[d], p, pos[net], radii[net], radii[d]):
                p = nearest_free_point(pos[d], radii[d], pos[net], radii[net], lengths)
                if p is None or np.hypot(*(p - pos[d])) > limit:
                    return u, int(d)
                if passes_through(pos[d], p, pos[net], radii[net], radii[d]):  # a detour
                    p = _reachable_search(pos[d], radii[d], pos[net], radii[net], lengths)
                    if p is None or np.hypot(*(p - pos[d])) > limit:
                        return u, int(d)
            pos[d] = p
    return u, OVERLAPS_LEFT


#: Options of the HiGHS models of :func:`highs_lp`: those that scipy's
#: ``linprog(method="highs")`` sets (presolve on, dual simplex where it picks a simplex),
#: so that both give the same vertex, silent, and one thread, as every HiGHS model of the
#: package (HiGHS's thread pool is global: the first model to run sets its size, and a
#: later model that asks for another size fails).
_LP_OPTIONS = {"output_flag": False, "log_to_console": False, "presolve": "on",
               "simplex_strategy": 1, "highs_debug_level": 0, "threads": 1}


def highs_lp(cost: np.ndarray, a: sp.csc_matrix, b: np.ndarray, lower: np.ndarray,
             upper: np.ndarray) -> np.ndarray | None:
    """The x of least cost . x with a x <= b and lower <= x <= upper, or None when HiGHS
    finds no optimum.

    The program that ``scipy.optimize.linprog(cost, A_ub=a, b_ub=b, bounds=(lower,
    upper), method="highs")`` solves, with the same options, passed to HiGHS (highspy) as
    arrays without linprog's input checks (three to four times HiGHS's own time on
    programs of a few unknowns). ``a`` (m, n) CSC with sorted indices; ``b`` (m,) finite;
    ``lower``, ``upper`` (n,), +-inf for no bound. A fresh HiGHS object per call: the
    answer depends on the program alone.
    """
    m, n = a.shape
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = n, m
    lp.col_cost_ = np.asarray(cost, np.float64)
    lp.col_lower_ = np.where(np.isfinite(lower), lower, -highspy.kHighsInf)
    lp.col_upper_ = np.where(np.isfinite(upper), upper, highspy.kHighsInf)
    lp.row_lower_ = np.full(m, -highspy.kHighsInf)
    lp.row_upper_ = np.asarray(b, np.float64)
    mat = lp.a_matrix_
    mat.format_ = highspy.MatrixFormat.kColwise
    mat.num_col_, mat.num_row_ = n, m
    mat.start_, mat.index_, mat.value_ = a.indptr, a.indices, a.data
    h = new_highs(_LP_OPTIONS)
    h.passModel(lp)
    h.run()
    if h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
        return None
    return np.asarray(h.getSolution().col_value)


def least_l1_move(a: sp.csc_matrix, b: np.ndarray) -> np.ndarray | None:
    """The d of least sum |d_k| with a d >= -b, or None when there is none.

    The linear program min 1 . (p + m) subject to -a p + a m <= b, p, m >= 0, with
    d = p - m (:func:`highs_lp`: the program of ``scipy.optimize.linprog(ones,
    A_ub=[-a, a], b_ub=b, method="highs")``). ``a`` (m, n) CSC with sorted indices,
    ``b`` (m,) finite.
    """
    n = a.shape[1]
    both = sp.csc_matrix((np.concatenate([-a.data, a.data]),
                          np.concatenate([a.indices, a.indices]),
                          np.concatenate([a.indptr[:-1], a.indptr + a.nnz])),
                         shape=(a.shape[0], 2 * n))
    x = highs_lp(np.ones(2 * n), both, b, np.zeros(2 * n), np.full(2 * n, np.inf))
    return None if x is None else x[:n] - x[n:]


def joint_push(radii: np.ndarray, u: np.ndarray, rattler: np.ndarray, ri: np.ndarray,
               rj: np.ndarray, passes: int = 6) -> tuple[np.ndarray, int]:
    """Move all overlapped rattlers and the rattlers they touch at once (an LP).

    Minimise sum |d| subject to h + G d >= 0 on every pair of a mover, other
    bodies fixed; solved in units of the deepest overlap (the program is
    homogeneous) so that HiGHS's tolerances do not swallow overlaps of 1e-13,
    and linearised again on each pass. Returns (u, trapped) as push_rattlers.
    """
    u = u.copy()
    for _ in range(passes):
        h = geometry.gaps(radii, u, ri, rj)
        bad = h < -RATTLER_OVERLAP_TOL
        if not bad.any():
            return u, CLEAR
        m = _movers(h, bad, ri, rj, rattler, 2.0 * float(-h[bad].min()))
        rows = np.flatnonzero(np.isin(ri, m) | np.isin(rj, m))
        cols = np.stack([2 * m, 2 * m + 1], axis=1).ravel()
        a = geometry.rigidity_matrix(radii, u, ri[rows], rj[rows]).tocsc()[:, cols]
        b = h[rows] + 0.5 * RATTLER_OVERLAP_TOL
        scale = float(-b.min())
        a.sort_indices()
        d = least_l1_move(a, np.minimum(b / scale, 1e4))
        if d is None:
            return u, _deepest_rattler(h, rows, ri, rj, rattler)
        u[cols] += scale * d
    h = geometry.gaps(radii, u, ri, rj)
    if h.min() < -RATTLER_OVERLAP_TOL:
        return u, _deepest_rattler(h, np.arange(len(h)), ri, rj, rattler)
    return u, CLEAR


def _movers(h: np.ndarray, bad: np.ndarray, ri: np.ndarray, rj: np.ndarray,
            rattler: np.ndarray, band: float) -> np.ndarray:
    """The rattlers of the ``bad`` pairs and, in turn, every rattler within gap ``band``
    of one of them (sorted indices): the discs a joint push moves."""
    is_r_i = rattler[ri]
    is_r_j = (rj >= 0) & rattler[np.maximum(rj, 0)]
    movers = set(ri[bad & is_r_i].tolist()) | set(rj[bad & is_r_j].tolist())
    near = h < band
    while True:  # take along every rattler touching a mover
        m = np.array(sorted(movers))
        touch = near & (np.isin(ri, m) | np.isin(rj, m))
        grown = movers | set(ri[touch & is_r_i].tolist()) | set(rj[touch & is_r_j].tolist())
        if grown == movers:
            return m
        movers = grown


def exact_push(radii: np.ndarray, u: np.ndarray, rattler: np.ndarray, ri: np.ndarray,
               rj: np.ndarray, max_jump: float = 0.1) -> np.ndarray | None:
    """The least joint move of the overlapped rattlers with the exact gaps (an NLP).

    Minimise sum_i |d_i|^2 over the displacements d_i of the movers (the
    overlapped rattlers and the rattlers near them) subject to
    h_c(u + d) >= t_c on every pair c of a mover, network discs, walls and box
    fixed; t_c = RATTLER_CLEARANCE on overlapped pairs, on the others h_c(u)
    clipped to [-RATTLER_OVERLAP_TOL / 2, RATTLER_CLEARANCE] (no pair is asked to
    open beyond the clearance, nor allowed to close beyond the target of
    :func:`joint_push`). Solved by SLSQP
    in units of s = sqrt(delta R) (delta the deepest overlap, R the largest mover
    radius: the scale of a sideways buckle) for displacements and gaps alike, so
    that the constraint gradients are the rows of
    :func:`granular.geometry.rigidity_matrix` at u + d. A straight chain is
    first-order degenerate (no first-order clearing move), so the starts are then
    the deterministic perpendicular patterns of :func:`_buckle_starts`; without
    such a degeneracy there is no start (:func:`_starts`: the linear program was
    conclusive) and the result is None. The least accepted result wins. Returns u + d, or
    None when no start gives a result that meets the targets to RATTLER_OVERLAP_TOL / 10,
    with every pair of a rattler clear to RATTLER_OVERLAP_TOL and each mover within
    ``max_jump`` times its radius.
    """
    h = geometry.gaps(radii, u, ri, rj)
    bad = h < -RATTLER_OVERLAP_TOL
    if not bad.any():
        return u.copy()
    of_rattler = rattler[ri] | ((rj >= 0) & rattler[np.maximum(rj, 0)])
    delta = float(-h[bad].min()) + RATTLER_CLEARANCE
    first = _movers(h, bad, ri, rj, rattler, 2.0 * delta)
    s = float(np.sqrt(delta * radii[first].max()))
    m = _movers(h, bad, ri, rj, rattler, 4.0 * s)
    reach = max_jump * radii[m]
    rows = np.flatnonzero((np.isin(ri, m) | np.isin(rj, m)) & (h < 2.0 * reach.max()))
    cols = np.stack([2 * m, 2 * m + 1], axis=1).ravel()
    target = np.where(h[rows] < -RATTLER_OVERLAP_TOL, RATTLER_CLEARANCE,
                      np.clip(h[rows], -0.5 * RATTLER_OVERLAP_TOL, RATTLER_CLEARANCE))
    slot = np.full(len(radii) + 1, len(m))  # slot of each disc in m; the rest (and walls) fixed
    slot[m] = np.arange(len(m))
    si, sj = slot[ri[rows]], slot[np.where(rj[rows] >= 0, rj[rows], len(radii))]
    pos, _ = geometry.split(u)
    wall = rj[rows] < 0
    axis = (-rj[rows] - 1) % 2
    sign = np.where(-rj[rows] <= 2, -1.0, 1.0)  # dh/dx_i of walls 1, 2 (far) and 3, 4 (near)
    base = np.where(wall[:, None], 1.0, pos[ri[rows]] - pos[np.maximum(rj[rows], 0)])
    norm = np.hypot(base[:, 0], base[:, 1])
    bx, by, slack = base[:, 0].copy(), base[:, 1].copy(), h[rows] - target
    si_w, axis_w, sign_w = si[wall], axis[wall], sign[wall]
    dd = np.zeros((len(m) + 1, 2))  # the movers' displacements, and a zero row for the rest

    def cons(x: np.ndarray) -> np.ndarray:
        """(h(u + s x) - t) / s, the increment of each disc gap computed without
        cancellation: |b + e| - |b| = (2 b.e + |e|^2) / (|b + e| + |b|)."""
        dd[:-1] = s * x.reshape(-1, 2)
        ex, ey = dd[si, 0] - dd[sj, 0], dd[si, 1] - dd[sj, 1]
        inc = (2.0 * (bx * ex + by * ey) + ex * ex + ey * ey) / (np.hypot(bx + ex, by + ey) + norm)
        inc[wall] = sign_w * dd[si_w, axis_w]
        return (slack + inc) / s

    def jac(x: np.ndarray) -> np.ndarray:
        """d cons / dx: the rows of
        :func:`granular.geometry.rigidity_matrix` at u + s x, movers' columns (dense:
        disc rows +-n_ij with n_ij the unit vector from j to i, wall rows the sign)."""
        dd[:-1] = s * x.reshape(-1, 2)
        b = base + dd[si] - dd[sj]
        n = b / np.hypot(b[:, 0], b[:, 1])[:, None]
        g = np.zeros((len(rows), len(m) + 1, 2))
        r = np.arange(len(rows))
        g[r, si] = np.where(wall[:, None], 0.0, n)
        g[r, sj] = np.where(wall[:, None], 0.0, -n)
        g[r[wall], si[wall], axis[wall]] = sign[wall]
        return g[:, :-1].reshape(len(rows), -1)

    best, best_f = None, np.inf
    for x0 in _starts(radii, u, h, ri, rj, m, 4.0 * s, max_jump):
        res = minimize(lambda x: (x @ x, 2.0 * x), x0, jac=True, method="SLSQP",
                       constraints=[{"type": "ineq", "fun": cons, "jac": jac}],
                       options={"maxiter": 100, "ftol": 1e-12})
        v = u.copy()
        v[cols] += s * res.x
        moved = s * np.hypot(res.x[0::2], res.x[1::2])
        # its own targets met (to a tenth of RATTLER_OVERLAP_TOL: a jammed cluster must not pass by
        # spreading its overlap over its contacts), and no pair of a rattler overlapped
        met = cons(res.x).min() >= -0.1 * RATTLER_OVERLAP_TOL / s
        clear = geometry.gaps(radii, v, ri, rj)[of_rattler].min(initial=0.0) >= -RATTLER_OVERLAP_TOL
        if met and clear and np.all(moved <= reach) and res.x @ res.x < best_f:
            best, best_f = v, float(res.x @ res.x)
    return best


def _starts(radii: np.ndarray, u: np.ndarray, h: np.ndarray, ri: np.ndarray, rj: np.ndarray,
            m: np.ndarray, band: float, max_jump: float) -> list[np.ndarray]:
    """The starts of :func:`exact_push`: the buckles of :func:`_buckle_starts` where the
    contacts (gap < ``band``) of the movers ``m`` are first-order degenerate, else none.

    Degenerate: the smallest singular value sigma of their rigidity matrix (unit
    rows, the movers' columns) is below ``max_jump``. Otherwise every move d
    closes some contact at first order by at least about sigma |d| / sqrt(rows),
    which the second-order opening, at most ~|d|^2 / R <= max_jump |d| within
    reach, does not make up: the linear program (which failed) was conclusive.
    """
    rows = np.flatnonzero((np.isin(ri, m) | np.isin(rj, m)) & (h < band))
    cols = np.stack([2 * m, 2 * m + 1], axis=1).ravel()
    g = geometry.rigidity_matrix(radii, u, ri[rows], rj[rows]).tocsc()[:, cols].toarray()
    if len(rows) >= len(cols) and np.linalg.svd(g, compute_uv=False).min() >= max_jump:
        return []
    return _buckle_starts(radii, u, h, ri, rj, m, band)


def _buckle_starts(radii: np.ndarray, u: np.ndarray, h: np.ndarray, ri: np.ndarray,
                   rj: np.ndarray, m: np.ndarray, band: float) -> list[np.ndarray]:
    """Deterministic symmetry-breaking starts of :func:`exact_push` (units of s).

    Each mover i gets p_i, the unit vector perpendicular to the principal axis
    of its contact normals n (largest eigenvector of sum n n^T over its pairs
    with gap < ``band``), oriented along p, the perpendicular of the cluster's
    principal axis a (sign fixed by its components). The starts are +-p_i on
    every mover (an arch) and +-(-1)^k p_i with k the mover's rank along a (a
    zigzag, the least buckle of a straight chain between fixed ends).
    """
    pos, _ = geometry.split(u)
    g = geometry.rigidity_matrix(radii, u, ri, rj).tocsr()
    tensors = np.zeros((len(m), 2, 2))
    for k, d in enumerate(m):
        rows = np.flatnonzero(((ri == d) | (rj == d)) & (h < band))
        n = g[rows][:, [2 * d, 2 * d + 1]].toarray()
        tensors[k] = n.T @ n
    a = np.linalg.eigh(tensors.sum(axis=0))[1][:, -1]
    p = np.array([-a[1], a[0]])
    p = p if (p[0], p[1]) > (0.0, 0.0) else -p
    perp = np.empty((len(m), 2))
    for k in range(len(m)):
        ak = np.linalg.eigh(tensors[k])[1][:, -1]
        pk = np.array([-ak[1], ak[0]])
        perp[k] = pk if pk @ p >= 0 else -pk
    rank = np.argsort(np.argsort(pos[m] @ a, kind="stable"), kind="stable")
    zig = perp * np.where(rank % 2 == 0, 1.0, -1.0)[:, None]
    starts = [perp.ravel(), -perp.ravel()]
    if len(m) > 1:
        starts += [zig.ravel(), -zig.ravel()]
    return starts


def joint_clear(radii: np.ndarray, u: np.ndarray, rattler: np.ndarray, ri: np.ndarray,
                rj: np.ndarray, max_jump: float = 0.1, exact: bool = True
                ) -> tuple[np.ndarray, int]:
    """What follows sweeps that left overlaps: (u, trapped) as :func:`push_rattlers`.

    First :func:`joint_push` (the linearised LP) on all the overlapped rattlers
    at once. Where that reports trapped, each cluster of them (rattlers linked
    by gaps below 4 s, :func:`exact_push`'s scale) is taken alone, deepest
    overlap first: its LP, else (if ``exact``) its :func:`exact_push`; the first
    cluster that neither clears names the trapped rattler (its deepest overlap), so
    that an unjammed cluster with a deeper overlap elsewhere is not blamed for it.
    """
    v, trapped = joint_push(radii, u, rattler, ri, rj)
    if trapped < 0:
        return v, trapped
    w = u.copy()
    for c in _clusters(radii, w, rattler, ri, rj):
        own = np.isin(ri, c) | np.isin(rj, c)
        sub = np.zeros_like(rattler)
        sub[c] = True
        w, lp = joint_push(radii, w, sub, ri[own], rj[own])
        if lp >= 0:
            moved = exact_push(radii, w, sub, ri[own], rj[own], max_jump) if exact else None
            if moved is None:
                return v, lp
            w = moved
    h = geometry.gaps(radii, w, ri, rj)
    of_rattler = rattler[ri] | ((rj >= 0) & rattler[np.maximum(rj, 0)])
    if h[of_rattler].min(initial=0.0) < -RATTLER_OVERLAP_TOL:
        return v, trapped
    return w, -1


def _clusters(radii: np.ndarray, u: np.ndarray, rattler: np.ndarray, ri: np.ndarray,
              rj: np.ndarray) -> list[np.ndarray]:
    """The overlapped rattlers (pairs of a rattler with h < -RATTLER_OVERLAP_TOL) grouped by
    :func:`_movers` with band 4 sqrt(delta R_max) (delta the deepest overlap),
    clusters in order of their deepest overlap."""
    h = geometry.gaps(radii, u, ri, rj)
    of_rattler = rattler[ri] | ((rj >= 0) & rattler[np.maximum(rj, 0)])
    bad = (h < -RATTLER_OVERLAP_TOL) & of_rattler
    if not bad.any():
        return []
    band = 4.0 * float(np.sqrt((RATTLER_CLEARANCE - h[bad].min()) * radii[rattler].max()))
    out: list[np.ndarray] = []
    seen: set[int] = set()
    for k in np.flatnonzero(bad)[np.argsort(h[bad], kind="stable")]:
        if int(ri[k]) in seen or int(rj[k]) in seen:
            continue
        one = np.zeros(len(h), bool)
        one[k] = True
        c = _movers(h, one, ri, rj, rattler, band)
        seen |= set(c.tolist())
        out.append(c)
    return out


def _deepest_rattler(h: np.ndarray, rows: np.ndarray, ri: np.ndarray, rj: np.ndarray,
                     rattler: np.ndarray) -> int:
    """The rattler of the most overlapped pair among ``rows``."""
    k = rows[np.argmin(h[rows])]
    return int(ri[k] if rattler[ri[k]] else rj[k])


def trapped_cluster(radii: np.ndarray, u: np.ndarray, rattler: np.ndarray, ri: np.ndarray,
                    rj: np.ndarray, seed: int, tol: float, shift: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The rattlers jammed together with ``seed`` and the pairs that jam them.

    Starting from rattler ``seed``, follow touching (gap < tol) rattler-rattler
    pairs; return (discs, pair indices into ri/rj of every touching pair that
    involves one of them). ``shift``: the image shifts of the pairs in a periodic cell.
    """
    h = geometry.gaps(radii, u, ri, rj, shift)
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
