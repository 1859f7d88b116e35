"""ASD: the approximation of small displacements (docs/asd.md), by parametric simplex.

Every gap of the candidate pairs (gap below ``cutoff`` at the reference
configuration u0, the state given to :meth:`ASDDriver.reset`) is frozen at first
order in the displacement du = u - u0:

    h(u0 + du) ~ b + A du,    b = h(u0),  A = G(u0) on the network unknowns.

Equilibrium at load parameter q is then the linear program

    minimise g(q) . du   subject to   b + A du >= 0,

with g(q) = grad_u W = (0, ..., 0, F1(q), F2(q)). Its KKT conditions are the
rigid equilibrium of docs/physics.md with the frozen matrix: g = A^T f, f >= 0,
f (b + A du) = 0. A vertex of the feasible set is a basis B of n' rows (n' the
number of network unknowns) with A_B square and regular; there du_B solves
A_B du = -b_B and the forces are f_B = A_B^-T g(q). At the reference, B is the
isostatic contact set of the packing (its gaps are set to exactly 0), du = 0,
and f_B > 0: the packing itself is the optimum.

Parametric simplex in q. On a fixed basis du does not depend on q (nothing
moves between events: the ASD strain is a staircase) and the forces are affine,
f(q) = f(q_b) + (q - q_b) A_B^-T g'(q). An event happens at the first q* in the
direction of loading where a force f_l reaches 0: row l is released and du
moves along d = A_B^-1 e_l (every other basis gap stays closed, gap l opens at
unit rate; the load energy is flat along d at q* and decreases beyond it). The
ratio test on the linearised gaps of the non-basic rows, t_k = s_k / (-A_k d)
for A_k d < 0, names the first row k to close; B := B - l + k. That is one
pivot, one event: exactly one contact lost and one gained, no iteration. In the
new basis f_k starts from 0 and grows in the direction of loading, so the same
pivot read backwards is the next event on unloading: the map q -> du is
single-valued and unloading retraces loading.

Ties (two forces vanishing at the same q, two gaps closing at the same t)
are degenerate: they are flagged in the event's diagnostics, broken by the
smallest row index (Bland's rule, which rules out cycling), never looped on.

Linear algebra: one sparse LU of A_B (SuperLU through scipy), updated between
refactorisations by product-form (Sherman-Morrison) etas, one per pivot, and
refactorised every ``refactor_every`` pivots or when a pivot is small. The LP
is never solved from scratch; :func:`solve_lp_highs` does that, with HiGHS, as
the independent check.

Rattlers of the reference (discs with fewer than three contacts at u0, removed
iteratively) are neither unknowns nor rows of the LP: they carry no force. After
each pivot every rattler is placed at a point free of overlap with the network,
the walls and the other rattlers, found from its reference position carried by the
box's deformation (:func:`affine_positions`) by
:func:`granular.drivers.obstacles.push_rattlers` (so its position is a function
of the network's, and unloading brings it back to u0). A rattler whose cage the
linearised network has shrunk below its size is jammed: it goes to its point of
least overlap, which the state declares (``overlap_tol``) and the events report
(option ``rattlers = "strict"``: ASDError, the driver left at its last event).
A network disc that loses its load later (the three
forces of a three-contact disc vanish together) stays an unknown: it rides a
vertex of its cage on two idle basis rows and can be pushed, or jam and carry
force again. See docs/asd.md for why.

Periodic samples (docs/asd.md, "Periodic cells"): the rows are the pairs (i, j, n1, n2)
of disc i and the image of disc j (``pair_shift`` beside the LP's ``i``, ``j``), the
first non-rattler disc is pinned (``N_c = 2N'``), the events' pairs are (1, 4) rows
(i, j, n1, n2), and the rattlers are placed by the unwrapped pushes of
:class:`granular.drivers.image_obstacles.ImagePusher`.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.optimize import linprog

from granular import geometry
from granular.boundary import PERIODIC, WALLS
from granular.drivers.base import (
    Driver,
    DriverState,
    Rearrangement,
    check_count,
    check_positive,
)
from granular.drivers.image_obstacles import ImagePusher
from granular.drivers.obstacles import highs_lp, push_rattlers
from granular.errors import ConvergenceError, InputError
from granular.loading.base import LoadingPath
from granular.packing import Packing
from granular.statics import network_dofs, rattlers, refuse_spanning_chain
from granular.tolerances import PACKING_OVERLAP_TOL, RATTLER_OVERLAP_TOL

#: HiGHS tolerances of the cross-check (the same as :mod:`granular.rigid`).
HIGHS_OPTIONS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}
#: A pivot |A_k d| below this fraction of |A_k| |d| forces a refactorisation.
SMALL_PIVOT = 1e-6
#: Version of the layout of :meth:`ASDDriver.checkpoint`.
CHECKPOINT_VERSION = 2


class ASDError(ConvergenceError):
    """The parametric simplex cannot go on (unbounded LP, singular basis, pivot guard)."""


# ---------------------------------------------------------------------- the LP
@dataclass(frozen=True)
class LinearProgram:
    """The frozen LP of the ASD: minimise g(q) . x subject to b + A x >= 0.

    ``a`` (m, n') csr float64 rows of G(u0) on the unknowns; ``b`` (m,) gaps at
    u0 (reference contacts exactly 0); ``i``, ``j`` (m,) int64 pair codes of the
    rows (sorted by (i, j)); ``g0`` (n',) the load gradient at ``q0`` and ``g1``
    (n',) its rate dg/dq, so g(q) = g0 + (q - q0) g1; ``dofs`` (n',) indices of
    the unknowns in u; ``n_dof`` the length 2N + 2 of u.
    """

    a: sp.csr_matrix
    b: np.ndarray
    i: np.ndarray
    j: np.ndarray
    g0: np.ndarray
    g1: np.ndarray
    q0: float
    dofs: np.ndarray
    n_dof: int

    def grad(self, q: float) -> np.ndarray:
        """(n',) g(q) = g0 + (q - q0) g1."""
        return self.g0 + (float(q) - self.q0) * self.g1

    def as_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (``a`` as csr data/indices/indptr) that :func:`solve_lp_highs` takes."""
        return {"a_data": self.a.data.copy(), "a_indices": self.a.indices.copy(),
                "a_indptr": self.a.indptr.copy(), "a_shape": np.array(self.a.shape),
                "b": self.b.copy(), "i": self.i.copy(), "j": self.j.copy(),
                "g0": self.g0.copy(), "g1": self.g1.copy(), "q0": np.array(self.q0),
                "dofs": self.dofs.copy(), "n_dof": np.array(self.n_dof)}

    @classmethod
    def from_arrays(cls, data: Mapping[str, Any]) -> LinearProgram:
        """Inverse of :meth:`as_arrays`; also takes ``a`` as any scipy sparse or dense matrix
        (then only ``a``, ``b``, ``g0``, ``g1`` are required)."""
        try:
            if "a" in data:
                a = sp.csr_matrix(data["a"], dtype=np.float64)
            else:
                a = sp.csr_matrix((np.asarray(data["a_data"], float), np.asarray(
                    data["a_indices"]), np.asarray(data["a_indptr"])),
                    shape=tuple(int(s) for s in np.asarray(data["a_shape"])))
            b = np.asarray(data["b"], dtype=np.float64)
            g0 = np.asarray(data["g0"], dtype=np.float64)
            g1 = np.asarray(data["g1"], dtype=np.float64)
        except KeyError as exc:
            raise InputError(f"LP arrays need 'a' (or a_data/a_indices/a_indptr/a_shape), "
                             f"'b', 'g0' and 'g1'; missing {exc}") from None
        m, n = a.shape
        if b.shape != (m,) or g0.shape != (n,) or g1.shape != (n,):
            raise InputError(f"LP arrays do not fit: a {a.shape}, b {b.shape}, g0 {g0.shape}, "
                             f"g1 {g1.shape}")
        dofs = np.asarray(data.get("dofs", np.arange(n)), dtype=np.int64)
        return cls(a, b, np.asarray(data.get("i", np.full(m, -1)), dtype=np.int64),
                   np.asarray(data.get("j", np.full(m, -1)), dtype=np.int64), g0, g1,
                   float(np.asarray(data.get("q0", 0.0))), dofs,
                   int(np.asarray(data.get("n_dof", n))))


@dataclass
class LPSolution:
    """Result of :func:`solve_lp_highs` (scipy ``OptimizeResult`` style).

    ``x`` (n',) the optimal displacement of the unknowns; ``du`` (n_dof,) the same
    scattered into u (zero on rattlers); ``objective`` g(q) . x; ``forces`` (m,)
    the multipliers f >= 0 of the rows; ``slack`` (m,) linearised gaps b + A x;
    ``active`` sorted row indices with slack <= ``active_tol``; ``success``,
    ``status`` and ``message`` from HiGHS.
    """

    x: np.ndarray
    du: np.ndarray
    objective: float
    forces: np.ndarray
    slack: np.ndarray
    active: np.ndarray
    success: bool
    status: int
    message: str


def solve_lp_highs(source: ASDDriver | LinearProgram | Mapping[str, Any], q: float,
                   active_tol: float = 1e-9) -> LPSolution:
    """Solve the ASD linear program at ``q`` from scratch with HiGHS (the cross-check).

    ``source`` is an :class:`ASDDriver` after ``reset`` (its LP, and the load
    g(q) from its loading path), a :class:`LinearProgram`, or the arrays of
    :meth:`LinearProgram.as_arrays`. Calls ``scipy.optimize.linprog(method="highs")``
    on min g . x s.t. -A x <= b with free x. An unbounded or infeasible LP gives
    ``success = False`` with HiGHS's message and NaN arrays.
    """
    if isinstance(source, ASDDriver):
        if not hasattr(source, "problem"):
            raise InputError("solve_lp_highs needs an ASDDriver after reset()")
        lp = source.problem
        g = source.grad(q)
    else:
        lp = source if isinstance(source, LinearProgram) else LinearProgram.from_arrays(source)
        g = lp.grad(q)
    m, n = lp.a.shape
    res = linprog(g, A_ub=-lp.a, b_ub=lp.b, bounds=[(None, None)] * n, method="highs",
                  options=dict(HIGHS_OPTIONS))
    if res.status != 0 or res.x is None:
        nan = np.full(n, np.nan)
        return LPSolution(nan, np.full(lp.n_dof, np.nan), float("nan"), np.full(m, np.nan),
                          np.full(m, np.nan), np.zeros(0, dtype=np.int64), False,
                          int(res.status), str(res.message))
    x = np.asarray(res.x, dtype=np.float64)
    du = np.zeros(lp.n_dof)
    du[lp.dofs] = x
    slack = lp.b + lp.a @ x
    forces = -np.asarray(res.ineqlin.marginals, dtype=np.float64)
    return LPSolution(x, du, float(g @ x), forces, slack,
                      np.flatnonzero(slack <= active_tol).astype(np.int64), True,
                      int(res.status), str(res.message))


# ---------------------------------------------------------------------- the basis
class _Basis:
    """A_B as one sparse LU plus product-form etas: solves with A_B and A_B^T.

    Replacing the row at position p by row k of A is A_B' = A_B + e_p w^T with
    w = a_k - a_l; with d = A_B^-1 e_p (the pivot's direction, already known) and
    den = 1 + w . d (Sherman-Morrison), A_B'^-1 = (I - d w^T / den) A_B^-1 and
    A_B'^-T = A_B^-T (I - w d^T / den). Etas apply in order (forward) or in
    reverse (transpose). Everything is deterministic, so replaying the same
    pivots from the same factorised basis rebuilds the same bits.
    """

    def __init__(self, a: sp.csr_matrix, rows: np.ndarray, refactor_every: int):
        self.a = a
        self.refactor_every = int(refactor_every)
        self.rows = np.array(rows, dtype=np.int64)
        self.factorise()

    def factorise(self) -> None:
        """Fresh SuperLU of A_B; drops the etas. ASDError if A_B is singular."""
        try:
            self.lu = spla.splu(sp.csc_matrix(self.a[self.rows]))
        except RuntimeError as exc:
            raise ASDError(f"singular basis ({len(self.rows)} rows): {exc}") from None
        self.base_rows = self.rows.copy()
        self.etas: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (d/den, w)
        self.eta_pos: list[int] = []
        self.eta_rows: list[int] = []

    def row(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(column indices, values) of row k of A."""
        s, e = self.a.indptr[k], self.a.indptr[k + 1]
        return self.a.indices[s:e], self.a.data[s:e]

    def solve(self, y: np.ndarray) -> np.ndarray:
        """z with A_B z = y (y of shape (n',))."""
        z = self.lu.solve(np.ascontiguousarray(y, dtype=np.float64))
        for dd, widx, wval in self.etas:
            z -= dd * np.dot(wval, z[widx])
        return z

    def solve_t(self, y: np.ndarray) -> np.ndarray:
        """z with A_B^T z = y (y of shape (n',) or (n', k))."""
        y = np.array(y, dtype=np.float64)
        for dd, widx, wval in reversed(self.etas):
            c = dd @ y
            y[widx] -= np.multiply.outer(wval, c) if y.ndim == 2 else wval * c
        return self.lu.solve(y, trans="T")

    def replace(self, p: int, k: int, d: np.ndarray) -> bool:
        """Row k enters at position p (d = A_B^-1 e_p). Returns True if refactorised."""
        ik, vk = self.row(k)
        il, vl = self.row(int(self.rows[p]))
        widx, inv = np.unique(np.concatenate([ik, il]), return_inverse=True)
        wval = np.bincount(inv, weights=np.concatenate([vk, -vl]), minlength=len(widx))
        den = 1.0 + float(np.dot(wval, d[widx]))
        self.rows[p] = k
        scale = float(np.linalg.norm(vk)) * float(np.max(np.abs(d)))
        if (len(self.etas) + 1 >= self.refactor_every or not np.isfinite(den)
                or abs(den) <= SMALL_PIVOT * scale):
            self.factorise()
            return True
        self.etas.append((d / den, widx, wval))
        self.eta_pos.append(int(p))
        self.eta_rows.append(int(k))
        return False

    def replay(self, base_rows: np.ndarray, eta_pos: np.ndarray, eta_rows: np.ndarray) -> None:
        """Rebuild the state left by :meth:`factorise` at ``base_rows`` then these pivots."""
        self.rows = np.array(base_rows, dtype=np.int64)
        self.factorise()
        for p, k in zip(eta_pos.tolist(), eta_rows.tolist(), strict=True):
            e = np.zeros(len(self.rows))
            e[p] = 1.0
            if self.replace(p, k, self.solve(e)):
                raise InputError("checkpoint eta history does not match this basis")


# ---------------------------------------------------------------------- rattlers
def affine_positions(u0: np.ndarray, lengths: np.ndarray, dofs: np.ndarray) -> np.ndarray:
    """The coordinates ``dofs`` of u0 carried by the box's deformation to ``lengths``:
    x = x0 L1 / L1_0, y = y0 L2 / L2_0 (the walls x = 0 and y = 0 stay, so the box maps
    onto the box; in a periodic cell the cell onto the cell). A rattler's start in the
    placement: its cage moves with the network, which follows the box on average."""
    axis = dofs % 2
    return u0[dofs] * (np.asarray(lengths, np.float64)[axis] / u0[-2:][axis])


def least_overlap_point(radii: np.ndarray, u: np.ndarray, r: int, other: np.ndarray,
                        jump: float, passes: int = 4,
                        shift: np.ndarray | None = None) -> np.ndarray:
    """u with disc ``r`` moved to the point of least overlap with its neighbours.

    ``other`` (k,) the neighbours' codes (discs >= 0, walls < 0); in a periodic cell
    ``shift`` (k, 2) the image of each neighbour seen from r (r - other pairs). Linearised
    max-min: maximise s subject to h_k + n_k . d >= s for the discs (n_k the unit
    vector from k to r), h_w + G_w d >= 0 for the walls (exact: walls stay
    respected), |d_x|, |d_y| <= jump R_r; re-linearised ``passes`` times (HiGHS through
    :func:`~granular.drivers.obstacles.highs_lp`, deterministic). The deepest overlap
    left is -s (unit length).
    """
    u = u.copy()
    if shift is not None:  # a periodic cell: every (neighbour, image) once, no walls
        keys = np.unique(np.column_stack([other, shift]), axis=0)
        discs, shift, walls = keys[:, 0], keys[:, 1:], np.zeros(0, np.int64)
    else:
        discs = np.unique(other[other >= 0])
        walls = np.unique(other[other < 0])
    ri = np.concatenate([np.full(len(discs), r), np.full(len(walls), r)]).astype(np.int64)
    rj = np.concatenate([discs, walls]).astype(np.int64)
    if len(rj) == 0:
        return u
    cols = np.array([2 * r, 2 * r + 1])
    columns = np.full(len(u), -1, dtype=np.int64)
    columns[cols] = (0, 1)
    step = jump * float(radii[r])
    soft = np.concatenate([np.ones(len(discs)), np.zeros(len(walls))])
    for _ in range(passes):
        h = geometry.gaps(radii, u, ri, rj, shift)
        a = geometry.rigidity_rows(radii, u, ri, rj, columns, shift=shift)
        # variables (d_x, d_y, s): -a d + soft s <= h
        x = highs_lp(np.array([0.0, 0.0, -1.0]), sp.csc_matrix(np.column_stack([-a, soft])),
                     h, np.array([-step, -step, -np.inf]), np.array([step, step, np.inf]))
        if x is None:
            break
        move = x[:2]
        u[cols] += move
        if np.max(np.abs(move)) <= 1e-14:
            break
    return u


# ---------------------------------------------------------------------- the driver
class ASDDriver(Driver):
    """The approximation of small displacements by parametric simplex (see module docs).

    Options (lengths in units of the largest diameter d_max, forces of p<d>):

    ``cutoff`` (0.1) pairs with gap below it at u0 are the candidate rows; a pair
    farther apart can never close (the approximation ignores it);
    ``contact_tol`` (1e-9) gap below which a pair of u0 is a contact;
    ``force_tol`` (1e-12) the reference forces must exceed -force_tol;
    ``rate_tol`` (1e-12) a row closes in the ratio test only if A_k d < -rate_tol |d|;
    ``tie_tol`` (1e-11) two vanishing forces closer in q (units of p), or two closings
    closer in displacement, count as a tie (flagged ``degenerate``);
    ``idle_tol`` (1e-10) a basis row whose force (units of p<d>) and force rate dF/dq
    (units of <d>) are both below it
    is idle (structurally unloaded, e.g. a disc left with two basis rows) and never
    leaves on the force test;
    ``max_pivots`` (1000000) pivots allowed in one :meth:`advance` call;
    ``refactor_every`` (32) pivots between fresh LU factorisations (1: every pivot);
    ``rattlers`` ("place") "place": after each pivot every rattler of the reference
    goes to a free point near its reference position (docs/asd.md); "frozen": they
    stay at u0 and the network may pass through them (the state may then overlap);
    ``rattler_jump`` (0.5) largest move of a placed rattler from its reference
    position, in units of its radius; a rattler needing more is trapped (ASDError).
    """

    name = "asd"
    boundaries = (WALLS, PERIODIC)
    image_shifts = True
    defaults: dict[str, Any] = {"cutoff": 0.1, "contact_tol": 1e-9, "force_tol": 1e-12,
                                "rate_tol": 1e-12, "tie_tol": 1e-11, "idle_tol": 1e-10,
                                "max_pivots": 1_000_000,
                                "refactor_every": 32, "rattlers": "place",
                                "rattler_jump": 0.5}

    def validate_options(self, options: dict[str, Any]) -> None:
        """Tolerances and cutoff positive and finite, cutoff > contact_tol, counts >= 1."""
        for key in ("cutoff", "contact_tol", "force_tol", "rate_tol", "tie_tol", "idle_tol"):
            check_positive("asd", key, options[key])
        if options["cutoff"] <= options["contact_tol"]:
            raise InputError(f"asd option cutoff ({options['cutoff']}) must exceed "
                             f"contact_tol ({options['contact_tol']})")
        for key in ("max_pivots", "refactor_every"):
            check_count("asd", key, options[key])
        check_positive("asd", "rattler_jump", options["rattler_jump"])
        if options["rattlers"] not in ("place", "strict", "frozen"):
            raise InputError(f"asd option rattlers must be 'place', 'strict' or 'frozen', got "
                             f"{options['rattlers']!r}")

    # ------------------------------------------------------------------ set-up
    def reset(self, packing: Packing, loading: LoadingPath, q: float = 0.0) -> None:
        """Freeze the LP at u0 = ``packing.dofs``; start on its contact basis at ``q``.

        InputError if the packing overlaps, is not isostatic (contacts != 2N' + 2
        or a singular contact matrix), or is not an equilibrium under ``loading``
        at ``q`` (a force below -force_tol p<d>).
        """
        q = self.check_reset(packing, loading, q)
        opts = self.options
        self.loading = loading
        self.radii = packing.radii.copy()
        self.n = packing.n
        self.u0 = packing.dofs.copy()
        self.dmax = 2.0 * float(self.radii.max())
        self.force_unit = loading.p * packing.mean_diameter
        q = float(q)
        if not np.isfinite(q):
            raise InputError(f"q must be finite, got {q}")
        self.periodic = packing.periodic
        pi, pj, ps = geometry.find_contact_pairs(self.radii, packing.positions, packing.lengths,
                                                 opts["cutoff"] * self.dmax, self.periodic)
        if ps is not None and np.any(pi == pj):
            raise InputError("asd: a disc meets its own image within the cutoff (periodic "
                             f"cell lengths {packing.lengths.tolist()})")
        h = geometry.gaps(self.radii, self.u0, pi, pj, ps)
        tol = opts["contact_tol"] * self.dmax
        contact = h < tol
        if len(h) and h.min() < -tol:
            c = int(np.argmin(h))
            raise InputError(f"packing overlaps: pair ({pi[c]}, {pj[c]}) has gap {h[c]:.3g}")
        rat = rattlers(self.n, pi[contact], pj[contact])
        refuse_spanning_chain("asd", self.n, pi[contact], pj[contact],
                              None if ps is None else ps[contact], rat)
        dofs = network_dofs(self.n, rat, self.periodic)
        a_all = geometry.rigidity_matrix(self.radii, self.u0, pi, pj,
                                         shift=ps).tocsc()[:, dofs].tocsr()
        touches = rat[pi] | ((pj >= 0) & rat[np.maximum(pj, 0)])
        live = np.diff(a_all.indptr) > 0  # rows that involve an unknown at all
        rows = live & ~touches  # the LP: network-network and network-wall pairs
        watch = live & touches  # network-rattler pairs: watched, not enforced
        b = np.where(contact, 0.0, h)
        g0, g1 = self._load_vectors(q, dofs)
        self.problem = LinearProgram(a_all[rows], b[rows], pi[rows].astype(np.int64),
                                     pj[rows].astype(np.int64), g0, g1, q, dofs,
                                     len(self.u0))
        self.watch_a, self.watch_b = a_all[watch], b[watch]
        #: (m, 2) image shifts of the LP's rows in a periodic cell, None between walls
        self.pair_shift = None if ps is None else ps[rows].astype(np.int64)
        self.rattler = rat
        self.dofs = dofs
        self.rattler_dofs = np.flatnonzero(rat.repeat(2)).astype(np.int64)
        self.r_du = np.zeros(len(self.rattler_dofs))  # rattler displacements from u0
        self.rattler_depth = 0.0
        self.jammed = 0
        basis = np.flatnonzero((contact & ~touches)[rows]).astype(np.int64)
        if len(basis) != len(dofs):
            rule = "2N', one disc pinned" if self.periodic else "2N' + 2"
            raise InputError(f"asd needs an isostatic packing: {len(basis)} contacts for "
                             f"{len(dofs)} unknowns ({rule})")
        try:
            self.basis = _Basis(self.problem.a, basis, opts["refactor_every"])
        except ASDError as exc:
            raise InputError(f"asd needs an isostatic packing: {exc}") from None
        self.x = np.zeros(len(dofs))
        self.q = q
        self.pivots = 0
        self._at_basis(q)
        f = self.basis.solve_t(self.grad(q))
        if f.min() <= -opts["force_tol"] * self.force_unit:
            raise InputError(f"packing is not an equilibrium under this load at q = {q}: "
                             f"min force {f.min() / self.force_unit:.3g} p<d>")

    def _load_vectors(self, q: float, dofs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(g(q), dg/dq) on the unknowns, from the loading path."""
        g = geometry.load_gradient(self.n, self.loading.wall_forces(q))[dofs]
        g1 = geometry.load_gradient(self.n, self.loading.wall_forces_rate(q))[dofs]
        return g, g1

    def grad(self, q: float) -> np.ndarray:
        """(n',) g(q) = grad W on the unknowns (from the loading path, not extrapolated)."""
        return self._load_vectors(float(q), self.dofs)[0]

    def _at_basis(self, q_base: float) -> None:
        """Slacks and the affine forces of the current basis, anchored at q_base.

        A basis row whose force and force rate both vanish (to ``idle_tol``) is
        idle: it carries no force at any q on this basis. That is structural:
        a disc held by only two basis rows and no load (after the three forces of
        a three-contact disc vanished together) has both forces zero. Such a disc
        rattles at a vertex of its cage; its rows stay in the basis (closed, zero
        force) and leave only through a later pivot that loads them again.
        """
        self.q_base = float(q_base)
        self.slack = self.problem.b + self.problem.a @ self.x
        f = self.basis.solve_t(np.stack(self._load_vectors(self.q_base, self.dofs), axis=1))
        self.f_base, self.f_rate = f[:, 0].copy(), f[:, 1].copy()
        tol = self.options["idle_tol"] * self.force_unit
        rate_tol = tol / self.loading.p   # dF/dq is a length: units of <d>
        self.idle = (np.abs(self.f_base) <= tol) & (np.abs(self.f_rate) <= rate_tol)

    # ------------------------------------------------------------------ stepping
    def advance(self, q_target: float) -> Iterator[Rearrangement]:
        """Carry q to ``q_target`` (up or down), yielding one event per pivot, in order."""
        q_target = self.check_target(q_target)
        direction = 1.0 if q_target >= self.q else -1.0
        start, pivots = self.q, 0
        while q_target != self.q:
            p, q_star, margin, tie = self._next_leaving(direction)
            if p < 0 or direction * (q_star - q_target) >= 0:
                self.q = q_target
                return
            pivots += 1
            if pivots > self.options["max_pivots"]:
                raise ASDError(f"more than max_pivots = {self.options['max_pivots']} pivots "
                               f"between q = {start:.9g} and q = {q_target:.9g} (stopped at "
                               f"q = {self.q:.9g}); take smaller steps or raise max_pivots")
            yield self._pivot(p, q_star, margin, tie)

    def _next_leaving(self, direction: float) -> tuple[int, float, float, bool]:
        """Basis position whose force vanishes first in ``direction`` from the current q.

        Returns (position or -1, q*, gap in q to the runner-up or -1, tie flag).
        A force that is already (round-off) negative and decreasing vanishes at
        the current q. Idle rows (:meth:`_at_basis`) take no part.
        """
        rate = direction * self.f_rate
        dec = np.flatnonzero((rate < 0) & ~self.idle)
        if len(dec) == 0:
            return -1, np.inf, -1.0, False
        qs = self.q_base - self.f_base[dec] / self.f_rate[dec]
        ahead = direction * (qs - self.q)
        ahead = np.maximum(ahead, 0.0)
        first = float(ahead.min())
        tied = dec[ahead <= first + self.options["tie_tol"] * self.loading.p]
        rows = self.basis.rows[tied]
        p = int(tied[np.argmin(rows)])  # Bland: the smallest row index among ties
        others = np.sort(ahead)
        margin = float(others[1] - others[0]) if len(others) > 1 else -1.0
        return p, self.q + direction * first, margin, len(tied) > 1

    def _pivot(self, p: int, q_star: float, leave_margin: float,
               leave_tie: bool) -> Rearrangement:
        """Release the row at basis position p at q*, let the ratio test pick the entering."""
        lp, basis, opts = self.problem, self.basis, self.options
        saved = self.checkpoint() if self._placing else None
        l_row = int(basis.rows[p])
        q_prev = self.q_base
        self.q = float(q_star)
        f_star = self.f_base + (self.q - self.q_base) * self.f_rate
        e = np.zeros(len(basis.rows))
        e[p] = 1.0
        d = basis.solve(e)
        dnorm = float(np.max(np.abs(d)))
        r = lp.a @ d
        r[basis.rows] = 0.0
        closing = np.flatnonzero(r < -opts["rate_tol"] * dnorm)
        if len(closing) == 0:
            raise ASDError(f"LP unbounded at q = {self.q:.9g}: releasing pair "
                           f"({lp.i[l_row]}, {lp.j[l_row]}) meets no candidate pair "
                           f"within cutoff = {opts['cutoff']} d_max; raise cutoff")
        t = np.maximum(self.slack[closing], 0.0) / -r[closing]
        t_min = float(t.min())
        tied = closing[(t - t_min) * dnorm <= opts["tie_tol"] * self.dmax]
        k = int(tied.min())  # Bland: the smallest row index among ties
        ts = np.sort(t)
        enter_margin = float(ts[1] - ts[0]) * dnorm / self.dmax if len(ts) > 1 else -1.0
        x_old, was_idle = self.x, self.idle
        refactorised = basis.replace(p, k, d)
        self.x = basis.solve(-lp.b[basis.rows])
        self.pivots += 1
        self._at_basis(self.q)
        if saved is not None:
            try:
                self.r_du, self.rattler_depth, self.jammed = self._placed_rattlers(self.x)
            except ASDError:
                self.restore(saved)  # back to the last event, then report
                raise
        g = self.grad(self.q)
        keep = (np.arange(len(f_star)) != p) & ~was_idle
        disc = self.dofs < 2 * self.n
        residual = float(np.max(np.abs(self.slack[basis.rows])))
        ghost = 0.0  # how deep the network is in the rattlers at u0 (linearised)
        if self.watch_b.size:
            ghost = max(0.0, -float(np.min(self.watch_b + self.watch_a @ self.x)))
        if not self._placing:
            self.rattler_depth = ghost
        overlap = self.rattler_depth
        push = self.r_du
        u = self.u
        diagnostics = {
            "step": t_min * dnorm / self.dmax,
            "opening": float(self.slack[l_row]) / self.dmax,
            "pivot": float(r[k]),
            "dW": float(g @ (self.x - x_old)),
            "objective": float(g @ self.x),
            "min_force": float(f_star[keep].min()) / self.force_unit if keep.any() else 0.0,
            "leave_margin": leave_margin,
            "enter_margin": enter_margin,
            "degenerate": float(leave_tie or len(tied) > 1 or t_min == 0.0),
            "same_q": float(self.q == q_prev),
            "idle": float(np.count_nonzero(self.idle)),
            "idle_noise": float(np.max(np.abs(self.f_base[self.idle]), initial=0.0))
            / self.force_unit,
            "residual": residual / self.dmax,
            "max_displacement": float(np.max(np.abs(self.x[disc]), initial=0.0)) / self.dmax,
            "rattler_overlap": overlap / self.dmax,
            "rattler_ghost": ghost / self.dmax,
            "rattlers_jammed": float(self.jammed),
            "rattler_push": float(np.max(np.hypot(push[0::2], push[1::2]), initial=0.0))
            / self.dmax,
            "refactorised": float(refactorised),
            "pivots": float(self.pivots),
        }
        return Rearrangement(q=self.q, lengths=u[-2:].copy(), lost=self._pair_row(l_row),
                             gained=self._pair_row(k), iterations=1, diagnostics=diagnostics)

    def _pair_row(self, row: int) -> np.ndarray:
        """(1, 2) [[i, j]] of LP row ``row``; (1, 4) [[i, j, n1, n2]] in a periodic cell."""
        pair = [self.problem.i[row], self.problem.j[row]]
        if self.pair_shift is not None:
            pair += [*self.pair_shift[row]]
        return np.array([pair], dtype=np.int64)

    # ------------------------------------------------------------------ rattlers
    @property
    def _placing(self) -> bool:
        """True when rattlers exist and are placed (option ``rattlers = "place"``)."""
        return self.options["rattlers"] != "frozen" and len(self.rattler_dofs) > 0

    def _rattler_pairs(self, u: np.ndarray, margin: float
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Pairs (i, j, shift) within gap ``margin`` at u that involve a rattler of the
        reference (shift None between walls)."""
        pos, lengths = geometry.split(u)
        i, j, s = geometry.find_contact_pairs(self.radii, pos, lengths, margin, self.periodic)
        mine = self.rattler[i] | ((j >= 0) & self.rattler[np.maximum(j, 0)])
        return i[mine], j[mine], None if s is None else s[mine]

    def _placed_rattlers(self, x: np.ndarray) -> tuple[np.ndarray, float, int]:
        """Rattler displacements from u0 for the network at u0 + x.

        Returns (displacements on the rattler coordinates, depth, jammed). Every
        rattler starts from its reference position carried by the box's deformation
        (:func:`affine_positions`: its cage moves with the network, near a mobile wall
        by more than a rattler's size at large q); those the network, the walls
        or one another overlap go to their nearest free point
        (:func:`~granular.drivers.obstacles.push_rattlers`: Gauss-Seidel, then a
        joint LP push for chains), a move of at most ``rattler_jump`` times the
        rattler's radius. A rattler for which no such point exists is jammed: the
        linearised network has shrunk its cage below its size. With ``rattlers =
        "strict"`` that is an ASDError; with "place" the rattler goes to the point
        of least overlap (:func:`least_overlap_point`, inside the box) and is then
        held there while the others are placed. ``depth`` is the deepest rattler
        overlap left (unit length): <= 5e-13 unless a rattler is jammed. Checked by
        a fresh pair search at margin 0. Deterministic, and a function of x alone:
        at x = 0 every rattler is at u0.
        """
        u = self.u0.copy()
        u[self.dofs] += x
        u[self.rattler_dofs] = affine_positions(self.u0, u[-2:], self.rattler_dofs)
        jump = float(self.options["rattler_jump"])
        reach = self.options["cutoff"] * self.dmax + 2.0 * jump * float(self.radii.max())
        i, j, s = self._rattler_pairs(u, reach)
        if geometry.gaps(self.radii, u, i, j, s).min(initial=0.0) >= -RATTLER_OVERLAP_TOL:
            return u[self.rattler_dofs] - self.u0[self.rattler_dofs], 0.0, 0  # all free there
        movable = self.rattler.copy()
        jammed: list[int] = []
        while True:
            keep = movable[i] | ((j >= 0) & movable[np.maximum(j, 0)])  # pairs it may clear
            placed, trapped = self._push(u, movable, i[keep], j[keep],
                                         None if s is None else s[keep], jump)
            if trapped < 0:
                break
            h = geometry.gaps(self.radii, u, i, j, s)
            near = (i == trapped) | (j == trapped)
            if self.options["rattlers"] == "strict" or len(jammed) >= len(self.rattler_dofs):
                least = float(h[near].min(initial=np.inf)) / self.dmax
                raise ASDError(f"rattler {trapped} cannot be placed at q = {self.q:.9g}: its "
                               f"least gap where the box carries it is {least:.3g} d_max "
                               f"(negative: an overlap) and no free point lies within "
                               f"rattler_jump = {jump} of its radius (its cage has shrunk "
                               f"below its size: the ASD is not valid this far)")
            rows = np.flatnonzero(near)
            other = np.where(i[rows] == trapped, j[rows], i[rows])
            seen = None if s is None else np.where((i[rows] == trapped)[:, None], s[rows],
                                                   -s[rows])  # images seen from the rattler
            u = least_overlap_point(self.radii, u, int(trapped), other, jump, shift=seen)
            movable[trapped] = False
            jammed.append(int(trapped))
        i, j, s = self._rattler_pairs(placed, 0.0)
        h = geometry.gaps(self.radii, placed, i, j, s)
        free = movable[i] | ((j >= 0) & movable[np.maximum(j, 0)])
        free &= ~np.isin(i, jammed) & ~np.isin(j, jammed)
        if h[free].min(initial=0.0) < -RATTLER_OVERLAP_TOL or (
                (j < 0) & (h < -RATTLER_OVERLAP_TOL)).any():
            k = int(np.argmin(np.where(free | (j < 0), h, np.inf)))
            raise ASDError(f"rattlers could not be cleared at q = {self.q:.9g}: pair "
                           f"({i[k]}, {j[k]}) overlaps by {-h[k]:.3g}")
        depth = max(0.0, -float(h.min(initial=0.0)))
        return placed[self.rattler_dofs] - self.u0[self.rattler_dofs], depth, len(jammed)

    def _push(self, u: np.ndarray, movable: np.ndarray, i: np.ndarray, j: np.ndarray,
              s: np.ndarray | None, jump: float) -> tuple[np.ndarray, int]:
        """:func:`~granular.drivers.obstacles.push_rattlers` of the pairs (i, j), or in a
        periodic cell (image shifts ``s``) the unwrapped pushes of
        :class:`~granular.drivers.image_obstacles.ImagePusher`."""
        if s is None:
            return push_rattlers(self.radii, u, movable, i, j, max_jump=jump)
        try:
            pusher = ImagePusher(self.radii, movable, i, j, s, max_jump=jump)
        except ConvergenceError as exc:  # a rattler cluster winding around the cell
            raise ASDError(f"{exc} at q = {self.q:.9g}") from None
        return pusher.push(u)

    # ------------------------------------------------------------------ snapshots
    @property
    def u(self) -> np.ndarray:
        """(2N + 2,) the configuration: u0 + du on the network, rattlers as placed."""
        return self.u0 + self.du

    @property
    def du(self) -> np.ndarray:
        """(2N + 2,) the displacement from the reference (rattlers: as placed)."""
        du = np.zeros(len(self.u0))
        du[self.dofs] = self.x
        du[self.rattler_dofs] = self.r_du
        return du

    @property
    def active_rows(self) -> np.ndarray:
        """Sorted row indices of the LP (into ``problem``) of the current basis."""
        return np.sort(self.basis.rows)

    def uncovered_gap(self) -> float:
        """Smallest exact gap at u0 + du among network pairs that are not LP rows (/ d_max).

        Those pairs were farther apart than ``cutoff`` at u0, so the ASD cannot see
        them; a negative value means the network now overlaps one of them and the
        cutoff was too small for the displacements reached. Pairs with a rattler
        are left out (see ``rattler_overlap``). One pair search at the current u.
        """
        pos, lengths = geometry.split(self.u)
        i, j, s = geometry.find_contact_pairs(self.radii, pos, lengths,
                                              self.options["cutoff"] * self.dmax, self.periodic)
        lp, base = self.problem, self.n + 8  # pair key i * base + (j + 4) is unique
        key, lp_key = i * base + (j + 4), lp.i * base + (lp.j + 4)
        if s is not None:  # and the image: (key * 4096 + n1 + 2048) * 4096 + n2 + 2048
            key = (key * 4096 + s[:, 0] + 2048) * 4096 + s[:, 1] + 2048
            ps = self.pair_shift
            lp_key = (lp_key * 4096 + ps[:, 0] + 2048) * 4096 + ps[:, 1] + 2048
        fresh = ~np.isin(key, lp_key)
        fresh &= ~self.rattler[i] & ((j < 0) | ~self.rattler[np.maximum(j, 0)])
        h = geometry.gaps(self.radii, self.u, i[fresh], j[fresh], None if s is None else s[fresh])
        return float(h.min(initial=np.inf)) / self.dmax

    def forces_at(self, q: float) -> np.ndarray:
        """Forces of the current basis at q, in the order of :attr:`active_rows`."""
        f = self.basis.solve_t(self.grad(q))
        return f[np.argsort(self.basis.rows)]

    def state(self) -> DriverState:
        """u0 + du (rattlers placed), the basis pairs sorted by (i, j) and their forces at
        the current q."""
        rows = self.active_rows
        return DriverState(self.u, self.problem.i[rows].copy(), self.problem.j[rows].copy(),
                           self.forces_at(self.q), self.q, self.overlap_tol)

    @property
    def overlap_tol(self) -> float:
        """The largest overlap the state may show (units of d_max, as :class:`Packing`),
        declared in :meth:`state`: the package default unless a jammed rattler (option
        "place") or a frozen one (option "frozen", linearised depth, an upper bound)
        overlaps the network."""
        return max(PACKING_OVERLAP_TOL, 1.000001 * self.rattler_depth / self.dmax)

    def checkpoint(self) -> dict[str, np.ndarray]:
        """Arrays only: the basis (by position), the LU history since the last
        factorisation, du (rattlers included), q, the anchor q_base and the pivot count."""
        b = self.basis
        return {"version": np.array(CHECKPOINT_VERSION, dtype=np.int64),
                "n_rows": np.array(self.problem.a.shape[0], dtype=np.int64),
                "basis": b.rows.copy(), "base_basis": b.base_rows.copy(),
                "eta_pos": np.array(b.eta_pos, dtype=np.int64),
                "eta_rows": np.array(b.eta_rows, dtype=np.int64),
                "du": self.du, "q": np.array(self.q), "q_base": np.array(self.q_base),
                "pivots": np.array(self.pivots, dtype=np.int64),
                "rattler_depth": np.array(self.rattler_depth),
                "jammed": np.array(self.jammed, dtype=np.int64)}

    def restore(self, data: dict[str, np.ndarray]) -> None:
        """Inverse of :meth:`checkpoint`, after ``reset`` with the same packing, loading and
        options; the run then continues bit for bit."""
        try:
            n_rows = int(np.asarray(data["n_rows"]))
            rows = np.asarray(data["basis"], dtype=np.int64)
            base = np.asarray(data["base_basis"], dtype=np.int64)
            eta_pos = np.asarray(data["eta_pos"], dtype=np.int64).reshape(-1)
            eta_rows = np.asarray(data["eta_rows"], dtype=np.int64).reshape(-1)
            du = np.asarray(data["du"], dtype=np.float64)
            q, q_base = float(np.asarray(data["q"])), float(np.asarray(data["q_base"]))
            pivots = int(np.asarray(data["pivots"]))
        except KeyError as exc:
            raise InputError(f"asd checkpoint lacks {exc}") from None
        version = int(np.asarray(data.get("version", CHECKPOINT_VERSION)))
        if version not in (1, CHECKPOINT_VERSION):
            raise InputError(f"asd checkpoint version {version}, this driver reads "
                             f"{CHECKPOINT_VERSION}")
        m, n = self.problem.a.shape
        if (n_rows != m or rows.shape != (n,) or base.shape != (n,) or du.shape != self.u0.shape
                or len(eta_pos) != len(eta_rows) or rows.min() < 0 or rows.max() >= m):
            raise InputError("asd checkpoint does not fit this sample and options "
                             f"({n_rows} rows, basis {rows.shape} for {m} rows, {n} unknowns)")
        self.basis.replay(base, eta_pos, eta_rows)
        if not np.array_equal(self.basis.rows, rows):
            raise InputError("asd checkpoint basis and its eta history disagree")
        self.x = du[self.dofs].copy()
        self.q = q
        self.pivots = pivots
        self._at_basis(q_base)
        self.r_du = du[self.rattler_dofs].copy()
        self.rattler_depth = float(np.asarray(data.get("rattler_depth", 0.0)))
        self.jammed = int(np.asarray(data.get("jammed", 0)))
        if version == 1 and self._placing:  # layout 1 kept rattlers at u0: place them
            self.r_du, self.rattler_depth, self.jammed = self._placed_rattlers(self.x)
