"""Gauss-Seidel rattler pushes in one Taichi kernel (the compiled twin of the numpy reference).

:class:`RattlerSweeps` runs the sweeps of
:func:`granular.drivers.obstacles.reference_sweeps` in a single serial kernel
launch: per sweep, the gaps h of every pair (i, j) (as
:func:`granular.geometry.gaps`: disc pairs |r_i - r_j| - R_i - R_j, walls j = -1..-4),
then every rattler of a pair with h < -RATTLER_OVERLAP_TOL, in increasing index, goes
to its nearest free point among its neighbours (Gauss-Seidel: it sees the moves
made before it), the network-only neighbours if that is farther than
``max_jump`` R or the straight move there passes deeper into a network disc than
its start (``passes_through``). The nearest free point is that of
:func:`granular.drivers.obstacles.nearest_free_point`, candidate for candidate
(the bound of its quick path, then p, radial projections, wall projections and
corners, circle-circle and circle-line crossings, in the same order, the first
of equal moves winning) with the same formulas and tolerances, and with
distances computed as glibc's hypot does (:func:`_hypot`): on glibc the two
agree bit for bit.

The pair list and its per-rattler neighbour lists (CSR, neighbours in pair
order) are packed once into one int32 array; a push is then one launch (two
array arguments, no scalars: each argument adds ~2-9 us to Taichi's ~25 us
launch overhead) that writes the new u and a status: -1 all clear, d >= 0
rattler d has no free point within reach (trapped), -2 overlaps remain after
the sweeps, -3 (``DETOUR``) a network-only nearest free point within reach lies behind
a network disc: the caller then redoes the push with the numpy reference, which
searches the nearest point a straight move reaches. The kernel is serial (one thread):
a push touches a few rattlers.
"""

import numpy as np
import taichi as ti

from granular.kernels import ensure_init
from granular.tolerances import (
    CLEAR,
    DETOUR,
    OVERLAPS_LEFT,
    RATTLER_CLEARANCE,
    RATTLER_OVERLAP_TOL,
)

# The int array's header: its length and where the status goes.
_HEADER, _STATUS = 6, 5

_INF = 1e300


class RattlerSweeps:
    """The sweeps for one pair list (``ri``, ``rj``) of one set of rattlers.

    Built once per pair list (numpy, O(pairs)); :meth:`push` is one kernel launch
    with two array arguments (each argument costs ~9 us of launch overhead):

    * a float64 buffer: u (2N + 2), the radii (N), ``max_jump``;
    * an int32 array: a header (pairs, slots, neighbour entries, sweeps, N,
      status), then pair i, pair j, slot of i, slot of j (the rattler's row in
      the neighbour lists, -1 for a network body or a wall), the disc of each
      slot (increasing), CSR starts, neighbour disc, neighbour is a rattler,
      mover flags (scratch).
    """

    def __init__(self, radii: np.ndarray, rattler: np.ndarray, ri: np.ndarray, rj: np.ndarray,
                 max_jump: float, sweeps: int):
        ensure_init()
        ri = np.asarray(ri, np.int64)
        rj = np.asarray(rj, np.int64)
        rattler = np.asarray(rattler, bool)
        radii = np.asarray(radii, np.float64)
        n, p = len(radii), len(ri)
        is_r_i = rattler[ri]
        is_r_j = (rj >= 0) & rattler[np.maximum(rj, 0)]
        discs = np.unique(np.concatenate([ri[is_r_i], rj[is_r_j]]))
        slot_of = np.full(n, -1, np.int64)
        slot_of[discs] = np.arange(len(discs))
        si = np.where(is_r_i, slot_of[ri], -1)
        sj = np.where(is_r_j, slot_of[np.maximum(rj, 0)], -1)
        # neighbour entries (owner slot, other disc) in pair order, walls left out
        rows = np.arange(p)
        a = is_r_i & (rj >= 0)
        owner = np.concatenate([si[a], sj[is_r_j]])
        other = np.concatenate([rj[a], ri[is_r_j]])
        order = np.lexsort((np.concatenate([rows[a], rows[is_r_j]]), owner))
        owner, other = owner[order], other[order]
        start = np.searchsorted(owner, np.arange(len(discs) + 1))
        header = [p, len(discs), len(other), int(sweeps), n, CLEAR]
        self.n_pairs, self.nu = p, 2 * n + 2
        self.ints = np.concatenate([header, ri, rj, si, sj, discs, start, other,
                                    rattler[other], np.zeros(len(discs))]).astype(np.int32)
        self.buf = np.concatenate([np.zeros(self.nu), radii, [float(max_jump)]])

    def push(self, u: np.ndarray) -> "tuple[np.ndarray, int]":
        """(u after the sweeps, status: CLEAR, a trapped rattler's index, or OVERLAPS_LEFT)."""
        if self.n_pairs == 0:
            return np.array(u, dtype=np.float64), CLEAR
        self.buf[: self.nu] = u
        _sweep(self.buf, self.ints)
        return self.buf[: self.nu].copy(), int(self.ints[_STATUS])


@ti.kernel
def _sweep(f: ti.types.ndarray(dtype=ti.f64, ndim=1),
           ints: ti.types.ndarray(dtype=ti.i32, ndim=1)):
    ti.loop_config(serialize=True)
    for _ in range(1):
        n_pairs, n_slots, n_edges, sweeps, n = ints[0], ints[1], ints[2], ints[3], ints[4]
        o_pi = _HEADER
        o_pj, o_si, o_disc = o_pi + n_pairs, o_pi + 2 * n_pairs, o_pi + 4 * n_pairs
        o_start = o_disc + n_slots
        o_other = o_start + n_slots + 1
        o_isr = o_other + n_edges
        o_flag = o_isr + n_edges
        nu = 2 * n + 2
        o_rad = nu
        max_jump = f[nu + n]
        l1, l2 = f[nu - 2], f[nu - 1]
        status = OVERLAPS_LEFT
        done = 0
        for _s in range(sweeps):
            if done == 0:
                for q in range(n_slots):
                    ints[o_flag + q] = 0
                nbad, nmov = 0, 0
                for c in range(n_pairs):
                    i, j = ints[o_pi + c], ints[o_pj + c]
                    h = 0.0
                    if j >= 0:
                        dx, dy = f[2 * i] - f[2 * j], f[2 * i + 1] - f[2 * j + 1]
                        h = _hypot(dx, dy) - f[o_rad + i] - f[o_rad + j]
                    elif j == -1:
                        h = (l1 - f[2 * i]) - f[o_rad + i]
                    elif j == -2:
                        h = (l2 - f[2 * i + 1]) - f[o_rad + i]
                    elif j == -3:
                        h = f[2 * i] - f[o_rad + i]
                    else:
                        h = f[2 * i + 1] - f[o_rad + i]
                    if h < -RATTLER_OVERLAP_TOL:
                        nbad += 1
                        for side in ti.static(range(2)):
                            q = ints[o_si + side * n_pairs + c]
                            if q >= 0:
                                nmov += 1
                                ints[o_flag + q] = 1
                if nbad == 0 or nmov == 0:
                    status = CLEAR
                    done = 1
                for q in range(n_slots):
                    if done == 0 and ints[o_flag + q] == 1:
                        d = ints[o_disc + q]
                        s0, s1 = ints[o_start + q], ints[o_start + q + 1]
                        has_rattler = 0
                        for e in range(s0, s1):
                            has_rattler += ints[o_isr + e]
                        limit = max_jump * f[o_rad + d]
                        # 0 placed, 1 trapped, 2 a detour (the nearest point is behind a body)
                        outcome = 1
                        for net_only in range(2):
                            if outcome == 1 and (net_only == 0 or has_rattler > 0):
                                res = _nearest(f, o_rad, ints, d, s0, s1, o_other, o_isr,
                                               net_only, l1, l2)
                                if res[0] > 0.5:
                                    mx, my = res[1] - f[2 * d], res[2] - f[2 * d + 1]
                                    if _hypot(mx, my) <= limit:
                                        if _passes_through(f, o_rad, ints, d, s0, s1, o_other,
                                                           o_isr, res[1], res[2]) == 0:
                                            f[2 * d], f[2 * d + 1] = res[1], res[2]
                                            outcome = 0
                                        elif net_only == 1 or has_rattler == 0:
                                            outcome = 2
                        if outcome == 1:
                            status = d
                            done = 1
                        elif outcome == 2:
                            status = DETOUR
                            done = 1
        ints[_STATUS] = status


@ti.func
def _passes_through(f: ti.template(), o_rad, ints: ti.template(), d, s0, s1, o_other,
                    o_isr, nx, ny):
    """1 if the straight move of rattler d to (nx, ny) goes deeper into a network
    neighbour than it is at its start (``passes_through``, the same formulas)."""
    px, py = f[2 * d], f[2 * d + 1]
    r = f[o_rad + d]
    sx, sy = nx - px, ny - py
    ss = sx * sx + sy * sy
    through = 0
    if ss > 0:
        for e in range(s0, s1):
            if ints[o_isr + e] == 0:
                k = ints[o_other + e]
                cx, cy = f[2 * k], f[2 * k + 1]
                t = ti.min(ti.max(((cx - px) * sx + (cy - py) * sy) / ss, 0.0), 1.0)
                reach = f[o_rad + k] + r
                depth = reach - _hypot(px + t * sx - cx, py + t * sy - cy)
                start = reach - _hypot(px - cx, py - cy)
                if depth > ti.max(start, 0.0) + RATTLER_OVERLAP_TOL:
                    through = 1
    return through


@ti.func
def _free(f: ti.template(), o_rad, ints: ti.template(), cx, cy, r,
          lo, hi0, hi1, s0, s1, o_other, o_isr, net_only):
    """1 if a disc of radius r at (cx, cy) overlaps no neighbour and is inside the box."""
    free = 1
    if not (cx >= lo - RATTLER_CLEARANCE - 1e-15 and cy >= lo - RATTLER_CLEARANCE - 1e-15
            and cx <= hi0 + RATTLER_CLEARANCE + 1e-15 and cy <= hi1 + RATTLER_CLEARANCE + 1e-15):
        free = 0
    for e in range(s0, s1):
        if net_only == 0 or ints[o_isr + e] == 0:
            k = ints[o_other + e]
            dx, dy = cx - f[2 * k], cy - f[2 * k + 1]
            if _hypot(dx, dy) < f[o_rad + k] + r - 1e-15:
                free = 0
    return free


@ti.func
def _nearest(f: ti.template(), o_rad, ints: ti.template(), d, s0, s1,
             o_other, o_isr, net_only, l1, l2):
    """(found, x, y): the nearest free point of rattler d (``nearest_free_point``): the
    quick path (:func:`_nearest_quick`), else every candidate (:func:`_nearest_full`)."""
    px, py = f[2 * d], f[2 * d + 1]
    r = f[o_rad + d]
    lo = r + RATTLER_CLEARANCE
    hi0 = l1 - r - RATTLER_CLEARANCE
    hi1 = l2 - r - RATTLER_CLEARANCE
    found, bx, by, full = _nearest_quick(f, o_rad, ints, px, py, r, lo, hi0, hi1, s0, s1,
                                         o_other, o_isr, net_only)
    if full == 1:
        found, bx, by = _nearest_full(f, o_rad, ints, px, py, r, lo, hi0, hi1, s0, s1,
                                      o_other, o_isr, net_only)
    return ti.Vector([ti.cast(found, ti.f64), bx, by])


@ti.func
def _nearest_quick(f: ti.template(), o_rad, ints: ti.template(), px, py, r, lo, hi0, hi1,
                   s0, s1, o_other, o_isr, net_only):
    """(found, x, y, full): the quick path of ``nearest_free_point``, the projection of
    p = (px, py) on its deepest violated boundary (and, for a disc, the second try of
    :func:`_second_try`); full = 1 when the full enumeration must decide."""
    found, bx, by = 0, px, py
    full = 1
    kb = -1
    deepest = -_INF
    for e in range(s0, s1):
        if net_only == 0 or ints[o_isr + e] == 0:
            k = ints[o_other + e]
            dx, dy = px - f[2 * k], py - f[2 * k + 1]
            nd = _hypot(dx, dy)
            if not nd > 0:
                nd = 1.0
            depth = f[o_rad + k] + r + RATTLER_CLEARANCE - nd
            if kb < 0 or depth > deepest:
                kb, deepest = e, depth
    kw, wall_depth = 0, lo - px
    if lo - py > wall_depth:
        kw, wall_depth = 1, lo - py
    if px - hi0 > wall_depth:
        kw, wall_depth = 2, px - hi0
    if py - hi1 > wall_depth:
        kw, wall_depth = 3, py - hi1
    if ti.max(deepest, wall_depth) <= 0.0:
        if _free(f, o_rad, ints, px, py, r, lo, hi0, hi1, s0, s1, o_other, o_isr,
                 net_only) == 1:
            found, bx, by, full = 1, px, py, 0
    else:
        cx, cy = px, py
        if deepest >= wall_depth:
            cx, cy = _projection(f, o_rad, ints[o_other + kb], px, py, r)
        elif kw == 0:
            cx = lo
        elif kw == 1:
            cy = lo
        elif kw == 2:
            cx = hi0
        else:
            cy = hi1
        if _free(f, o_rad, ints, cx, cy, r, lo, hi0, hi1, s0, s1, o_other, o_isr,
                 net_only) == 1:
            found, bx, by, full = 1, cx, cy, 0
        elif deepest >= wall_depth:
            ok, tx, ty = _second_try(f, o_rad, ints, px, py, r, cx, cy, kb, lo, hi0, hi1,
                                     s0, s1, o_other, o_isr, net_only)
            if ok == 1:
                found, bx, by, full = 1, tx, ty, 0
    return found, bx, by, full


@ti.func
def _second_try(f: ti.template(), o_rad, ints: ti.template(), px, py, r, cx, cy, kb,
                lo, hi0, hi1, s0, s1, o_other, o_isr, net_only):
    """(ok, x, y): the quick path's second try, on the union of the exclusion discs of
    entry kb and of the one that its projection (cx, cy) enters most (k2): the nearest
    of the projection on k2 outside kb and the two crossings of the circles, if free."""
    ok, tx, ty = 0, px, py
    k = ints[o_other + kb]
    e2 = -1
    excess = -_INF
    for e in range(s0, s1):
        if net_only == 0 or ints[o_isr + e] == 0:
            kk = ints[o_other + e]
            dx, dy = cx - f[2 * kk], cy - f[2 * kk + 1]
            ex = f[o_rad + kk] + r - _hypot(dx, dy)
            if e2 < 0 or ex > excess:
                e2, excess = e, ex
    if excess > 1e-15:
        k2 = ints[o_other + e2]
        tm, tn = _INF, 0
        qx, qy = _projection(f, o_rad, k2, px, py, r)
        rho_k = f[o_rad + k] + r + RATTLER_CLEARANCE
        dx, dy = qx - f[2 * k], qy - f[2 * k + 1]
        if _hypot(dx, dy) >= rho_k:
            mx, my = qx - px, qy - py
            tx, ty, tm, tn = qx, qy, _hypot(mx, my), 1
        # the circle first in the neighbour list is the first of the crossing
        a1, a2 = k, k2
        if e2 < kb:
            a1, a2 = k2, k
        for sg in range(2):
            hit, qx, qy = _crossing(f, o_rad, a1, a2, r, sg)
            if hit == 1:
                mx, my = qx - px, qy - py
                mv = _hypot(mx, my)
                if tn == 0 or mv < tm:
                    tx, ty, tm, tn = qx, qy, mv, 1
        if tn == 1 and _free(f, o_rad, ints, tx, ty, r, lo, hi0, hi1, s0, s1,
                             o_other, o_isr, net_only) == 1:
            ok = 1
    return ok, tx, ty


@ti.func
def _nearest_full(f: ti.template(), o_rad, ints: ti.template(), px, py, r, lo, hi0, hi1,
                  s0, s1, o_other, o_isr, net_only):
    """(found, x, y): the full enumeration of ``nearest_free_point``, its candidates in
    its order: p, the radial projections, the wall projections and corners, the
    crossings of two exclusion circles (every + point, then every - point) and those of
    a circle and a wall line (:func:`_wall_crossings`); the nearest free one wins."""
    found, bx, by = 0, px, py
    best = _INF
    if _free(f, o_rad, ints, px, py, r, lo, hi0, hi1, s0, s1, o_other, o_isr,
             net_only) == 1:
        found, bx, by, best = 1, px, py, 0.0
    for e in range(s0, s1):
        if net_only == 0 or ints[o_isr + e] == 0:
            qx, qy = _projection(f, o_rad, ints[o_other + e], px, py, r)
            found, bx, by, best = _offer(f, o_rad, ints, qx, qy, px, py, r, lo,
                                         hi0, hi1, s0, s1, o_other, o_isr,
                                         net_only, found, bx, by, best)
    for w in range(8):
        qx, qy = px, py
        if w == 0:
            qx = lo
        elif w == 1:
            qx = hi0
        elif w == 2:
            qy = lo
        elif w == 3:
            qy = hi1
        elif w == 4:
            qx, qy = lo, lo
        elif w == 5:
            qx, qy = lo, hi1
        elif w == 6:
            qx, qy = hi0, lo
        else:
            qx, qy = hi0, hi1
        found, bx, by, best = _offer(f, o_rad, ints, qx, qy, px, py, r, lo, hi0,
                                     hi1, s0, s1, o_other, o_isr, net_only, found,
                                     bx, by, best)
    for sg in range(2):
        for e1 in range(s0, s1):
            if net_only == 0 or ints[o_isr + e1] == 0:
                for e2 in range(e1 + 1, s1):
                    if net_only == 0 or ints[o_isr + e2] == 0:
                        ok, qx, qy = _crossing(f, o_rad, ints[o_other + e1],
                                               ints[o_other + e2], r, sg)
                        if ok == 1:
                            found, bx, by, best = _offer(
                                f, o_rad, ints, qx, qy, px, py, r, lo, hi0, hi1, s0,
                                s1, o_other, o_isr, net_only, found, bx, by, best)
    found, bx, by, best = _wall_crossings(f, o_rad, ints, px, py, r, lo, hi0, hi1, s0, s1,
                                          o_other, o_isr, net_only, found, bx, by, best)
    return found, bx, by


@ti.func
def _wall_crossings(f: ti.template(), o_rad, ints: ti.template(), px, py, r, lo, hi0,
                    hi1, s0, s1, o_other, o_isr, net_only, found, bx, by, best):
    """The last candidates of :func:`_nearest_full`: the crossings of each exclusion
    circle with the wall lines x = lo, x = hi0, y = lo, y = hi1 (+ then - point);
    returns (found, x, y, best) as :func:`_offer` does."""
    ok, x, y, b = found, bx, by, best
    for w in range(4):
        axis = w // 2
        val = lo
        if w == 1:
            val = hi0
        elif w == 3:
            val = hi1
        for sg in range(2):
            sgn = 1.0 - 2.0 * sg
            for e in range(s0, s1):
                if net_only == 0 or ints[o_isr + e] == 0:
                    k = ints[o_other + e]
                    rho = f[o_rad + k] + r + RATTLER_CLEARANCE
                    off = val - f[2 * k + axis]
                    if ti.abs(off) <= rho:
                        h = ti.sqrt(rho * rho - off * off)
                        qx, qy = val, f[2 * k + 1] + sgn * h
                        if axis == 1:
                            qx, qy = f[2 * k] + sgn * h, val
                        ok, x, y, b = _offer(f, o_rad, ints, qx, qy, px, py, r, lo, hi0,
                                             hi1, s0, s1, o_other, o_isr, net_only, ok, x,
                                             y, b)
    return ok, x, y, b


@ti.func
def _offer(f: ti.template(), o_rad, ints: ti.template(), qx, qy, px,
           py, r, lo, hi0, hi1, s0, s1, o_other, o_isr, net_only, found, bx, by, best):
    """Keep candidate q if it is free and strictly nearer to p than the best so far."""
    mx, my = qx - px, qy - py
    mv = _hypot(mx, my)
    ok, x, y, b = found, bx, by, best
    if mv < best or found == 0:
        if _free(f, o_rad, ints, qx, qy, r, lo, hi0, hi1, s0, s1, o_other, o_isr,
                 net_only) == 1:
            ok, x, y, b = 1, qx, qy, mv
    return ok, x, y, b


@ti.func
def _projection(f: ti.template(), o_rad, k, px, py, r):
    """Radial projection of p on the exclusion circle of disc k, |x - c_k| = R_k + r + C."""
    dx, dy = px - f[2 * k], py - f[2 * k + 1]
    nd = _hypot(dx, dy)
    if not nd > 0:
        nd = 1.0
    rho = f[o_rad + k] + r + RATTLER_CLEARANCE
    return f[2 * k] + rho * dx / nd, f[2 * k + 1] + rho * dy / nd


@ti.func
def _crossing(f: ti.template(), o_rad, k1, k2, r, sg):
    """(ok, x, y): crossing + (sg = 0) or - (sg = 1) of the exclusion circles k1 < k2."""
    rho1 = f[o_rad + k1] + r + RATTLER_CLEARANCE
    rho2 = f[o_rad + k2] + r + RATTLER_CLEARANCE
    dcx, dcy = f[2 * k2] - f[2 * k1], f[2 * k2 + 1] - f[2 * k1 + 1]
    dist = _hypot(dcx, dcy)
    ok, qx, qy = 0, 0.0, 0.0
    if dist > 0 and dist <= rho1 + rho2 and dist >= ti.abs(rho1 - rho2):
        along = (rho1 * rho1 - rho2 * rho2 + dist * dist) / (2 * dist)
        h = ti.sqrt(ti.max(rho1 * rho1 - along * along, 0.0))
        mx = f[2 * k1] + (along / dist) * dcx
        my = f[2 * k1 + 1] + (along / dist) * dcy
        ex, ey = -dcy / dist, dcx / dist
        ok = 1
        if sg == 0:
            qx, qy = mx + h * ex, my + h * ey
        else:
            qx, qy = mx - h * ex, my - h * ey
    return ok, qx, qy


@ti.func
def _hypot(x, y):
    """sqrt(x^2 + y^2) as glibc's hypot computes it (the non-FMA path: the square root
    of the rounded sum, corrected by its residual), so that distances agree bit for bit
    with numpy's ``np.hypot`` on glibc (checked on 6e6 random pairs); within 1 ulp of
    it elsewhere. For ay <= 2^-54 ax the result is ax + ay."""
    ax, ay = ti.abs(x), ti.abs(y)
    if ay > ax:
        ax, ay = ay, ax
    h = ax + ay
    if not ay <= ax * 2.0**-54:
        h = ti.sqrt(ax * ax + ay * ay)
        t1, t2 = 0.0, 0.0
        if h <= 2.0 * ay:
            delta = h - ay
            t1 = ax * (2.0 * delta - ax)
            t2 = (delta - 2.0 * (ax - ay)) * delta
        else:
            delta = h - ax
            t1 = 2.0 * delta * (ax - 2.0 * ay)
            t2 = (4.0 * delta - ay) * ay + delta * delta
        h -= (t1 + t2) / (2.0 * h)
    return h
