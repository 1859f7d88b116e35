"""Exact rigid equilibrium at fixed load by sequential linear programming.

Given a configuration and wall forces (F1, F2), find a local minimum of
W(u) = F1 L1 + F2 L2 under h(u) >= 0 (docs/physics.md, "Rigid equilibrium"):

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

The start may overlap (a soft MD packing) if a dilation u -> (1 + s) u clears
every overlap: the gaps are positively homogeneous of degree 1 in u (discs and
walls alike), so their linearisation is exact along du = s u, and the first LP,
whose bounds are widened to trust + s |u_k|, contains that feasible point. From
its solution on, step 3 holds as above.

Periodic cell (``periodic=True``, docs/physics.md, "The periodic cell"): the pairs are
those with the images of the discs, each with its image shift (kept relative to the
unwrapped positions of u, which the steps move continuously); the gaps are convex in u
there too. One network disc is pinned in every LP (zero bounds), which removes the two
translation modes; the polish pins the first non-rattler.

Speed: the LPs of successive steps differ little (same unknowns, nearly the same
pairs and coefficients), so one HiGHS model (:class:`LPSolver`, through
``highspy``) is kept over the steps and each LP is warm-started from the
previous optimal basis, mapped row by row through the pair keys (i, j): primal
simplex then needs tens to hundreds of pivots instead of tens of thousands, and
the first LP is solved by interior point with crossover. None of this changes
what is solved, only how fast. ``warm_start=False`` solves every LP from
scratch with scipy's ``linprog`` (the reference the tests compare with).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.optimize import linprog

from granular import geometry
from granular.errors import ConvergenceError
from granular.statics import network_dofs, rattlers

try:
    import highspy as _hs
except ImportError:  # pragma: no cover - highspy is a declared dependency
    _hs = None

#: HiGHS tolerances of every LP (scipy's linprog and the warm-started highspy model).
_HIGHS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}
#: Options of the warm-started model: tight tolerances, one thread, fixed seed, no
#: presolve (it would discard the basis), crossover after interior point, silent.
_HIGHS_WARM = {**_HIGHS, "output_flag": False, "threads": 1, "random_seed": 0,
               "presolve": "off", "run_crossover": "on", "simplex_dual_edge_weight_strategy": 1}


@dataclass
class RigidResult:
    """Outcome of :func:`relax_rigid` (attribute access, ``success`` and ``message``).

    ``u`` (2N + 2,) final configuration; ``i``, ``j`` the force-carrying contacts;
    ``forces`` their normal forces (same units as the loads); ``rattler`` (N,) bool;
    ``shift`` (N_c, 2) the contacts' image shifts in a periodic cell (None with walls),
    relative to the positions of ``u`` (not wrapped into the cell).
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
    shift: np.ndarray | None = None


class LPSolver:
    """One HiGHS model reused across the SLP steps, each LP warm-started from the last basis.

    The unknowns (the 2N + 2 entries of du) are the same at every step; the rows
    are the candidate pairs, which change a little as the pair list is refreshed.
    Row statuses are carried over by pair key (i, j), new rows start basic (the
    gap is not tight), columns keep their statuses. The basis is handed over as
    *alien*, so HiGHS repairs it when a tight row left the list or the new
    coefficients make it singular.

    Which simplex: after a step the old optimal basis is nearly primal feasible
    (its tight rows are tight again up to second order) but typically has some
    contacts whose force changed sign; primal simplex repairs those with few
    pivots, while dual simplex first enters a dual phase 1 that scrambles the
    primal side (at N = 4900: ~2000 dual pivots per LP against ~100 primal).
    The first LP has no basis to start from: interior point (IPX) with
    crossover to a vertex solves it about ten times faster than a cold simplex
    at N = 4900. Single-threaded, fixed random seed, no presolve: the same LPs
    give the same answers bit for bit.
    """

    def __init__(self, n_discs: int):
        self.n_discs = n_discs
        self.highs = new_highs(_HIGHS_WARM)
        self.keys = np.zeros(0, dtype=np.int64)
        self.row_status: np.ndarray | None = None
        self.col_status: np.ndarray | None = None
        #: simplex pivots of the last solve (0 for the interior-point one), their total,
        #: and the number of LPs solved
        self.last_iterations = 0
        self.total_iterations = 0
        self.solves = 0

    def key(self, i: np.ndarray, j: np.ndarray, shift: np.ndarray | None = None) -> np.ndarray:
        """Integer key of each pair, increasing with (i, j) (and the image shift (n1, n2),
        |n| < 2048, in a periodic cell): sorted pairs give sorted keys."""
        key = i.astype(np.int64) * (self.n_discs + 5) + (j.astype(np.int64) + 4)
        if shift is None:
            return key
        return (key * 4096 + shift[:, 0] + 2048) * 4096 + shift[:, 1] + 2048

    def solve(self, cost: np.ndarray, a_ub: sp.spmatrix, b_ub: np.ndarray,
              cap: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) of  min cost . x  s.t.  a_ub x <= b_ub, -cap <= x <= cap.

        ``y`` are the row duals (<= 0 for these rows at a minimum); ``keys``
        (sorted, one per row) identify the rows from one call to the next.
        """
        h = self.highs
        m, n = a_ub.shape
        a = sp.csr_matrix(a_ub)
        a.sort_indices()
        lp = _hs.HighsLp()
        lp.num_col_, lp.num_row_ = n, m
        lp.col_cost_ = np.asarray(cost, np.float64)
        lp.col_lower_ = -np.asarray(cap, np.float64)
        lp.col_upper_ = np.asarray(cap, np.float64)
        lp.row_lower_ = np.full(m, -np.inf)
        lp.row_upper_ = np.asarray(b_ub, np.float64)
        lp.a_matrix_.format_ = _hs.MatrixFormat.kRowwise
        lp.a_matrix_.num_col_, lp.a_matrix_.num_row_ = n, m
        lp.a_matrix_.start_ = a.indptr.astype(np.int32)
        lp.a_matrix_.index_ = a.indices.astype(np.int32)
        lp.a_matrix_.value_ = a.data.astype(np.float64)
        if h.passModel(lp) != _hs.HighsStatus.kOk:
            raise ConvergenceError("HiGHS refused the linear program")
        keys = np.asarray(keys, np.int64)
        warm = self.col_status is not None and len(self.col_status) == n
        if warm:
            rows = np.full(m, _BASIC, dtype=np.int8)
            if len(self.keys):
                pos = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
                found = self.keys[pos] == keys
                rows[found] = self.row_status[pos[found]]
            warm = self._set_basis(self.col_status, rows)
        if warm:
            h.setOptionValue("solver", "simplex")
            h.setOptionValue("simplex_strategy", _PRIMAL)
        else:
            h.setOptionValue("solver", "ipm")
        h.run()
        if h.getModelStatus() != _hs.HighsModelStatus.kOptimal:
            # a start that went wrong should not decide: once more from scratch, dual simplex
            h.clearSolver()
            h.setOptionValue("solver", "simplex")
            h.setOptionValue("simplex_strategy", _DUAL)
            h.run()
        status = h.getModelStatus()
        if status != _hs.HighsModelStatus.kOptimal:
            raise ConvergenceError(f"linear program failed: {h.modelStatusToString(status)}")
        sol = h.getSolution()
        basis = h.getBasis()
        if not basis.valid:
            raise ConvergenceError("HiGHS returned no basis (crossover failed?)")
        self.col_status = np.fromiter((int(s) for s in basis.col_status), np.int8, n)
        self.row_status = np.fromiter((int(s) for s in basis.row_status), np.int8, m)
        self.keys = keys
        self.last_iterations = int(h.getInfo().simplex_iteration_count)
        self.total_iterations += self.last_iterations
        self.solves += 1
        return np.array(sol.col_value), np.array(sol.row_dual)

    def _set_basis(self, cols: np.ndarray, rows: np.ndarray) -> bool:
        basis = _hs.HighsBasis()
        basis.col_status = [_STATUS[s] for s in cols.tolist()]
        basis.row_status = [_STATUS[s] for s in rows.tolist()]
        basis.valid = True
        basis.alien = True
        if self.highs.setBasis(basis) == _hs.HighsStatus.kError:
            self.highs.clearSolver()
            return False
        return True


def new_highs(options: Mapping[str, Any]) -> Any:
    """A fresh HiGHS object with ``options`` set (every HiGHS model of granular is made
    here, each with ``threads`` 1: HiGHS's thread pool is shared by the process)."""
    if _hs is None:
        raise ImportError("granular.rigid needs highspy (pip install 'highspy>=1.7')")
    # the pybind11 class itself (highspy >= 1.7: _core, older: highs_bindings); the
    # Python subclass prints a banner on stdout when the first one is built
    core = getattr(_hs, "_core", None) or getattr(_hs, "highs_bindings", None)
    h = getattr(core, "_Highs", _hs.Highs)()
    for name, value in options.items():
        h.setOptionValue(name, value)
    return h


if _hs is not None:
    _STATUS = {int(s): s for s in _hs.HighsBasisStatus.__members__.values()}
    _BASIC = int(_hs.HighsBasisStatus.kBasic)
_DUAL, _PRIMAL = 1, 4  # HiGHS simplex_strategy values


def lp_step(radii: np.ndarray, u: np.ndarray, grad_w: np.ndarray, trust: float,
            bounds: np.ndarray | None = None, solver: LPSolver | None = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One linearised step: (du, i, j, f) for the LP of the module docstring.

    ``bounds`` (n,) optionally caps |du_k| per unknown (default ``trust`` for all).
    Pairs are all those with gap < 3 trust, wide enough that no pair left out
    can close within the step. With ``solver`` (an :class:`LPSolver`) the LP is
    warm-started from that solver's previous basis; without, it is solved from
    scratch by scipy's ``linprog`` (HiGHS too: the reference the tests compare to).
    Rows are ``-G du <= h``, so the forces are minus the row duals.
    """
    du, i, j, _, f = _lp_step(radii, u, grad_w, trust, bounds, solver, False)
    return du, i, j, f


def periodic_lp_step(radii: np.ndarray, u: np.ndarray, grad_w: np.ndarray, trust: float,
                     bounds: np.ndarray | None = None, solver: LPSolver | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`lp_step` in a periodic cell: (du, i, j, shift, f), the pairs those of
    :func:`granular.geometry.find_periodic_pairs`. Pin a disc by zero ``bounds`` on its
    two coordinates, or the LP has two translation modes."""
    return _lp_step(radii, u, grad_w, trust, bounds, solver, True)


def _pairs(radii: np.ndarray, u: np.ndarray, margin: float, periodic: bool
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(i, j, shift) with gap < ``margin`` at u; shift None with walls."""
    pos, lengths = geometry.split(u)
    return geometry.find_contact_pairs(radii, pos, lengths, margin, periodic)


def _lp_step(radii: np.ndarray, u: np.ndarray, grad_w: np.ndarray, trust: float,
             bounds: np.ndarray | None, solver: LPSolver | None, periodic: bool
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """(du, i, j, shift, f) of one LP step (:func:`lp_step`, :func:`periodic_lp_step`)."""
    cap = np.full(len(u), trust) if bounds is None else np.asarray(bounds, np.float64)
    i, j, shift = _pairs(radii, u, 3.0 * float(cap.max()) + 1e-9, periodic)
    h = geometry.gaps(radii, u, i, j, shift)
    if bounds is not None:  # keep the pairs that can close within their own bounds
        n_discs = len(radii)
        reach = np.maximum(cap[0:-2:2], cap[1:-2:2])
        other = np.zeros(len(i))
        disc = j >= 0
        other[disc] = reach[j[disc]]
        other[j == -1], other[j == -2] = cap[2 * n_discs], cap[2 * n_discs + 1]
        if shift is not None:  # an image moves with the cell lengths too
            other += np.abs(shift) @ cap[2 * n_discs:]
        keep = h < 1.5 * (reach[i] + other) + 1e-9
        i, j, h = i[keep], j[keep], h[keep]
        shift = None if shift is None else shift[keep]
    g = geometry.rigidity_matrix(radii, u, i, j, shift=shift)
    if solver is not None:
        x, y = solver.solve(grad_w, -g, h, cap, solver.key(i, j, shift))
        return x, i, j, shift, -y
    res = linprog(grad_w, A_ub=-g, b_ub=h, bounds=np.stack([-cap, cap], axis=1),
                  method="highs", options=_HIGHS)
    if res.status != 0:
        raise ConvergenceError(f"linear program failed: {res.message}")
    return res.x, i, j, shift, -res.ineqlin.marginals


def newton_close(radii: np.ndarray, u: np.ndarray, i: np.ndarray, j: np.ndarray,
                 dofs: np.ndarray, tol: float = 1e-15, max_iter: int = 30,
                 shift: np.ndarray | None = None) -> np.ndarray:
    """Solve h_A(u) = 0 for the contacts (i, j) by Newton over the unknowns ``dofs``.

    Each iteration solves the square system G_A[:, dofs] du = -h_A by sparse LU.
    ``shift``: the image shifts of the contacts in a periodic cell (None with walls).
    Returns the new configuration; raises ConvergenceError if |h_A| stalls above tol.
    """
    u = u.copy()
    h = geometry.gaps(radii, u, i, j, shift)
    for _ in range(max_iter):
        if np.max(np.abs(h), initial=0.0) <= tol:
            return u
        g = sp.csc_matrix(geometry.rigidity_matrix(radii, u, i, j, shift=shift)[:, dofs])
        try:
            du = spla.splu(g).solve(-h)
        except RuntimeError as exc:
            raise ConvergenceError(f"contact closure: G is singular ({exc})") from None
        u[dofs] += du
        h_new = geometry.gaps(radii, u, i, j, shift)
        if np.max(np.abs(h_new)) >= np.max(np.abs(h)) and np.max(np.abs(h_new)) < 1e-13:
            return u  # round-off floor reached
        h = h_new
    if np.max(np.abs(h)) > 1e-13:
        raise ConvergenceError(f"contact closure stalled at |h| = {np.max(np.abs(h)):.2e}")
    return u


def centre_rattlers(radii: np.ndarray, u: np.ndarray, rattler: np.ndarray,
                    clearance: float = 0.01, passes: int = 4,
                    periodic: bool = False) -> np.ndarray:
    """Move the rattlers, network fixed, to maximise each one's smallest gap (capped).

    LP over (dx_r, dy_r, t_r): maximise sum t_r subject to h + G du >= t_r on the
    pairs of rattler r (half of t_r + t_s for two rattlers), 0 <= t_r <= clearance.
    Convexity of the gaps keeps every pass feasible; a few passes converge.
    ``periodic``: the pairs are those of a periodic cell (with the images).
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
        i, j, shift = _pairs(radii, u, 3.0 * step + clearance, periodic)
        involved = rattler[i] | ((j >= 0) & rattler[np.maximum(j, 0)])
        i, j = i[involved], j[involved]
        shift = None if shift is None else shift[involved]
        h = geometry.gaps(radii, u, i, j, shift)
        g = geometry.rigidity_matrix(radii, u, i, j, shift=shift).tocsc()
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
                max_iter: int = 500, dilation: float = 0.0, warm_start: bool = True,
                solver: LPSolver | None = None, periodic: bool = False,
                callback: Callable[[int, dict[str, float]], None] | None = None) -> RigidResult:
    """Find an exact isostatic rigid equilibrium under ``loads`` = (F1, F2) from ``u``.

    ``u`` must be free of overlaps, or (``dilation`` = s > 0) such that
    (1 + s) u is: the first LP then has bounds ``trust + s |u_k|`` (module
    docstring). ``trust`` (units of the largest diameter) caps each unknown's
    move per LP; ``step_tol`` is the step size at which the Newton polish takes
    over; contacts with LP force above ``force_tol`` times the mean wall force
    per contact are taken as force-carrying. The LPs are warm-started through
    ``solver`` (a new :class:`LPSolver` when None; pass one to carry its basis
    over several calls), or solved from scratch by scipy when ``warm_start`` is
    False. ``periodic``: u is a periodic cell (module docstring); the LPs pin the
    first non-rattler of the previous step (disc 0 at first), and a step after which
    that disc is a rattler does not end the search. ``callback(it, stats)`` is called
    after every LP. Never raises on non-convergence: see ``success`` and ``message``.
    """
    n = len(radii)
    u = np.array(u, dtype=np.float64)
    grad_w = geometry.load_gradient(n, loads)
    history: list[dict[str, float]] = []
    message = f"no equilibrium within {max_iter} LP steps"
    empty = np.zeros(0, dtype=np.int64)
    if solver is None and warm_start:
        solver = LPSolver(n)
    first = trust + dilation * np.abs(u) if dilation > 0 else None
    pin = 0  # periodic cell: the disc the LPs hold in place
    for it in range(1, max_iter + 1):
        bounds = first if it == 1 else None
        if periodic:
            bounds = np.full(len(u), trust) if bounds is None else bounds.copy()
            bounds[2 * pin:2 * pin + 2] = 0.0
        du, i, j, shift, f = _lp_step(radii, u, grad_w, trust, bounds, solver, periodic)
        u = u + du
        fscale = max(np.abs(loads)) / max(np.sqrt(n), 1.0)
        active = f > force_tol * fscale
        rattler = rattlers(n, i[active], j[active])
        dofs = network_dofs(n, rattler, periodic)
        step = float(np.max(np.abs(du[dofs])))
        stats = {"W": float(grad_w @ u), "step": step, "active": int(active.sum()),
                 "unknowns": len(dofs), "trust": trust}
        history.append(stats)
        if callback is not None:
            callback(it, stats)
        if periodic and rattler[pin] and not rattler.all():
            pin = int(np.flatnonzero(~rattler)[0])  # the LPs must hold a network disc
            continue
        if step > step_tol or active.sum() != len(dofs):
            continue
        ia, ja = i[active], j[active]
        sa = None if shift is None else shift[active]
        try:
            u_closed = newton_close(radii, u, ia, ja, dofs, shift=sa)
        except ConvergenceError as exc:
            message = str(exc)
            continue
        g_a = geometry.rigidity_matrix(radii, u_closed, ia, ja, shift=sa)[:, dofs]
        forces = spla.splu(sp.csc_matrix(g_a.T)).solve(grad_w[dofs])
        if forces.min() <= 0:
            message = f"closed network has a non-compressive force ({forces.min():.3g})"
            continue
        u_closed = centre_rattlers(radii, u_closed, rattler, periodic=periodic)
        return RigidResult(u_closed, ia, ja, forces, rattler, it, True,
                           f"isostatic equilibrium after {it} LP steps", history, sa)
    return RigidResult(u, empty, empty, np.zeros(0), np.zeros(n, bool), max_iter, False,
                       message, history, None if not periodic else np.zeros((0, 2), np.int64))
