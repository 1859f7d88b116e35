"""Exact rigid equilibrium at fixed load by sequential linear programming.

Given a configuration without overlaps and wall forces (F1, F2), find a local
minimum of W(u) = F1 L1 + F2 L2 under h(u) >= 0 (DESIGN section 2):

1. linearise every gap below a margin, h(u + du) ~ h(u) + G du;
2. solve the LP  min grad W . du  s.t.  h + G du >= 0,  |du_k| <= trust  (HiGHS);
   its multipliers are the contact forces f >= 0, and a vertex solution has as
   many tight rows as free unknowns, which is what makes the result isostatic;
3. move u += du. Disc-disc gaps are convex in u and wall gaps linear, so the
   true gaps are never below the linearised ones: no iterate overlaps (up to the
   LP tolerance), and W, linear in u, decreases at every step;
4. when the step is tiny, polish: Newton on h_A(u) = 0 over the force-carrying
   set A (square and non-singular when isostatic), forces f = G_A^-T grad W,
   then move each rattler to the middle of its cage (an LP that maximises its
   smallest gap with the network fixed).

Near the end the LP basis stops changing and each LP step is a Newton step on
h_A = 0, so convergence is quadratic.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.optimize import linprog

from granular import geometry
from granular.errors import ConvergenceError
from granular.statics import network_dofs, rattlers

_HIGHS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


@dataclass
class RigidResult:
    """Outcome of :func:`relax_rigid` (attribute access, ``success`` and ``message``).

    ``u`` (2N + 2,) final configuration; ``i``, ``j`` the force-carrying contacts;
    ``forces`` their normal forces (same units as the loads); ``rattler`` (N,) bool.
    """

    u: np.ndarray
    i: np.ndarray
    j: np.ndarray
    forces: np.ndarray
    rattler: np.ndarray
    iterations: int
    success: bool
    message: str
    history: list[dict[str, float]] = field(default_factory=list)


def lp_step(radii: np.ndarray, u: np.ndarray, grad_w: np.ndarray, trust: float,
            bounds: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                       np.ndarray]:
    """One linearised step: (du, i, j, f) for the LP of the module docstring.

    ``bounds`` (n,) optionally caps |du_k| per unknown (default ``trust`` for all).
    Pairs are all those with gap < 3 trust, wide enough that no pair left out
    can close within the step.
    """
    pos, lengths = geometry.split(u)
    i, j = geometry.find_pairs(radii, pos, lengths, 3.0 * trust + 1e-9)
    h = geometry.gaps(radii, u, i, j)
    g = geometry.rigidity_matrix(radii, u, i, j)
    cap = np.full(len(u), trust) if bounds is None else bounds
    res = linprog(grad_w, A_ub=-g, b_ub=h, bounds=np.stack([-cap, cap], axis=1),
                  method="highs", options=_HIGHS)
    if res.status != 0:
        raise ConvergenceError(f"linear program failed: {res.message}")
    return res.x, i, j, -res.ineqlin.marginals


def newton_close(radii: np.ndarray, u: np.ndarray, i: np.ndarray, j: np.ndarray,
                 dofs: np.ndarray, tol: float = 1e-15, max_iter: int = 30) -> np.ndarray:
    """Solve h_A(u) = 0 for the contacts (i, j) by Newton over the unknowns ``dofs``.

    Each iteration solves the square system G_A[:, dofs] du = -h_A by sparse LU.
    Returns the new configuration; raises ConvergenceError if |h_A| stalls above tol.
    """
    u = u.copy()
    h = geometry.gaps(radii, u, i, j)
    for _ in range(max_iter):
        if np.max(np.abs(h), initial=0.0) <= tol:
            return u
        g = sp.csc_matrix(geometry.rigidity_matrix(radii, u, i, j)[:, dofs])
        try:
            du = spla.splu(g).solve(-h)
        except RuntimeError as exc:
            raise ConvergenceError(f"contact closure: G is singular ({exc})") from None
        u[dofs] += du
        h_new = geometry.gaps(radii, u, i, j)
        if np.max(np.abs(h_new)) >= np.max(np.abs(h)) and np.max(np.abs(h_new)) < 1e-13:
            return u  # round-off floor reached
        h = h_new
    if np.max(np.abs(h)) > 1e-13:
        raise ConvergenceError(f"contact closure stalled at |h| = {np.max(np.abs(h)):.2e}")
    return u


def centre_rattlers(radii: np.ndarray, u: np.ndarray, rattler: np.ndarray,
                    clearance: float = 0.01, passes: int = 4) -> np.ndarray:
    """Move the rattlers, network fixed, to maximise each one's smallest gap (capped).

    LP over (dx_r, dy_r, t_r): maximise sum t_r subject to h + G du >= t_r on the
    pairs of rattler r (half of t_r + t_s for two rattlers), 0 <= t_r <= clearance.
    Convexity of the gaps keeps every pass feasible; a few passes converge.
    """
    idx = np.flatnonzero(rattler)
    if len(idx) == 0:
        return u
    u = u.copy()
    n_r = len(idx)
    col = np.full(len(radii), -1)
    col[idx] = np.arange(n_r)
    step = clearance
    for _ in range(passes):
        pos, lengths = geometry.split(u)
        i, j = geometry.find_pairs(radii, pos, lengths, 3.0 * step + clearance)
        involved = rattler[i] | ((j >= 0) & rattler[np.maximum(j, 0)])
        i, j = i[involved], j[involved]
        h = geometry.gaps(radii, u, i, j)
        g = geometry.rigidity_matrix(radii, u, i, j).tocsc()
        rcols = np.stack([2 * idx, 2 * idx + 1], axis=1).ravel()
        g_r = g[:, rcols]
        # t coefficients: 1 on the rattler side(s), halves for rattler-rattler rows
        ri = col[i]
        rj = np.where(j >= 0, col[np.maximum(j, 0)], -1)
        both = (ri >= 0) & (rj >= 0)
        rows = np.concatenate([np.flatnonzero(ri >= 0), np.flatnonzero(rj >= 0)])
        cols = np.concatenate([ri[ri >= 0], rj[rj >= 0]])
        vals = np.where(both[rows], 0.5, 1.0)
        t_mat = sp.csr_matrix((vals, (rows, cols)), shape=(len(i), n_r))
        a_ub = sp.hstack([-g_r, t_mat]).tocsr()
        c = np.concatenate([np.zeros(2 * n_r), -np.ones(n_r)])
        bounds = [(-step, step)] * (2 * n_r) + [(0.0, clearance)] * n_r
        res = linprog(c, A_ub=a_ub, b_ub=h, bounds=bounds, method="highs", options=_HIGHS)
        if res.status != 0:
            break
        u[rcols] += res.x[: 2 * n_r]
        step *= 0.5
    return u


def relax_rigid(radii: np.ndarray, u: np.ndarray, loads: tuple[float, float], *,
                trust: float = 0.02, step_tol: float = 1e-9, force_tol: float = 1e-9,
                max_iter: int = 500,
                callback: Callable[[int, dict[str, float]], None] | None = None) -> RigidResult:
    """Find an exact isostatic rigid equilibrium under ``loads`` = (F1, F2) from ``u``.

    ``u`` must be free of overlaps. ``trust`` (units of the largest diameter)
    caps each unknown's move per LP; ``step_tol`` is the step size at which the
    Newton polish takes over; contacts with LP force above ``force_tol`` times
    the mean wall force per contact are taken as force-carrying. ``callback(it,
    stats)`` is called after every LP. Never raises on non-convergence: see
    ``success`` and ``message``.
    """
    n = len(radii)
    u = np.array(u, dtype=np.float64)
    grad_w = geometry.load_gradient(n, loads)
    history: list[dict[str, float]] = []
    message = f"no equilibrium within {max_iter} LP steps"
    empty = np.zeros(0, dtype=np.int64)
    for it in range(1, max_iter + 1):
        du, i, j, f = lp_step(radii, u, grad_w, trust)
        u = u + du
        fscale = max(np.abs(loads)) / max(np.sqrt(n), 1.0)
        active = f > force_tol * fscale
        rattler = rattlers(n, i[active], j[active])
        dofs = network_dofs(n, rattler)
        step = float(np.max(np.abs(du[dofs])))
        stats = {"W": float(grad_w @ u), "step": step, "active": int(active.sum()),
                 "unknowns": len(dofs), "trust": trust}
        history.append(stats)
        if callback is not None:
            callback(it, stats)
        if step > step_tol or active.sum() != len(dofs):
            continue
        ia, ja = i[active], j[active]
        try:
            u_closed = newton_close(radii, u, ia, ja, dofs)
        except ConvergenceError as exc:
            message = str(exc)
            continue
        g_a = geometry.rigidity_matrix(radii, u_closed, ia, ja)[:, dofs]
        forces = spla.splu(sp.csc_matrix(g_a.T)).solve(grad_w[dofs])
        if forces.min() <= 0:
            message = f"closed network has a non-compressive force ({forces.min():.3g})"
            continue
        u_closed = centre_rattlers(radii, u_closed, rattler)
        return RigidResult(u_closed, ia, ja, forces, rattler, it, True,
                           f"isostatic equilibrium after {it} LP steps", history)
    return RigidResult(u, empty, empty, np.zeros(0), np.zeros(n, bool), max_iter, False,
                       message, history)
