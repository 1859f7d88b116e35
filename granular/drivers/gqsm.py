"""GQSM: the geometric quasi-static method with exact geometry (docs/gqsm.md).

State: a configuration u and a set A of n' = 2N' + 2 pairs (the network's
number of unknowns) whose gaps are held at targets sigma, h_A(u) = sigma. At
an equilibrium every sigma is 0: A is the isostatic contact network. Algorithm:

1. Forces are affine in q on a fixed network: G_A^T f = g(q) = g0 + (q - q0) g1,
   so f(q) = f0 + (q - q0) f1. The next event is the first q' in the direction
   of loading where some f_l(q') = 0. If the target comes first nothing moves.
2. Open l0 (a contact whose force vanished, or the largest traction). With the
   other gaps of A held, the configurations form a curve C with one degree of
   freedom, parametrised by the gap of l0: h_A(u) = sigma + s e_l0 is square
   with Jacobian G_A, tangent du/ds = G_A^-1 e_l0 and slope dW/ds = f_l0 (the
   generalised force of l0, negative for a traction). Each path step: a ratio
   test on the linearised gaps of nearby pairs predicts the first closing, the
   predictor moves along the tangent, Newton brings u back on C.
3. When a gap h_k reaches 0 (located by Newton on A \\ {l0} + {k}, square
   again), k replaces l0 in A. Forces at the fixed load: all compressive gives
   a new equilibrium (back to 1); else open the largest traction (back to 2), or with
   ``opening="steepest"`` the pair whose move lowers W fastest per unit displacement.

The paper's prescription holds every other contact closed during step 2, so a
contact of A can turn tensile on the way and W can reach a minimum along C
before anything closes. We then stop there, keep l0 in A as an open pair with
its gap frozen (sigma_l0 > 0), and carry on with the largest generalised force:
a traction to open, or a frozen open pair whose force is not zero, moved in the
direction that lowers W (if it closes back to 0 it is a contact again). Every
move lowers W, so the sequence ends; generically it ends with every sigma = 0.
This is coordinate descent of W in the gap coordinates, of which the paper's
algorithm is the case where no minimum is met along the way.

A disc whose third contact left A earlier in the cascade keeps two pairs of A:
it carries no force and only follows its neighbours along C. Where those two
contacts become collinear, C turns back with the rest of the network at an
extremum, so W and h_l0 are stationary together and G_A is singular (its
tangent moves only such discs). At a minimum of W that is such a fold, those
discs are released as rattlers (as at the end of a rearrangement); G_A is
regular again and the cascade goes on from its forces, l0 open and frozen.

Rattlers are hard obstacles that never carry force
(:mod:`granular.drivers.obstacles`): after every path step a rattler the network
overlaps is pushed aside by the least displacement; a rattler (or a cluster of
k rattlers) that cannot be cleared is trapped, and joins the network at the
point where it jams, with its 3 (2k + 1) contacts, replacing l0.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from itertools import combinations
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from granular import geometry, ties
from granular.drivers.base import (
    Driver,
    DriverState,
    InFlight,
    Rearrangement,
    check_count,
    check_positive,
)
from granular.drivers.obstacles import Pusher, trapped_cluster
from granular.errors import ConvergenceError, InputError
from granular.loading.base import LoadingPath
from granular.packing import Packing
from granular.statics import network_dofs, rattlers

#: Gap below which a rattler counts as touching (it is pushed, not predicted).
TOUCH_TOL = 1e-10
#: Gap below which a pair counts as jamming a trapped rattler.
RECRUIT_TOL = 1e-9
#: Precision (path parameter, units of the largest diameter) of the point where a
#: rattler jams; far below RECRUIT_TOL, and the recruit's Newton closes it exactly.
TRAP_TOL = 1e-12
#: A second gap below this at a located closure means that pair closed earlier in the step
#: (it was missed because it opened again, or its Newton failed): the step is halved. Gaps
#: between this and -10 newton_tol are two closures at once, an error.
OVERSHOT_GAP = -1e-9
#: A minimum of W along C is a fold moved only by force-free discs when the unit tangent
#: of C moves the other unknowns by less than this (it is ~1e-13 there, O(1) elsewhere).
FOLD_TOL = 1e-8
#: SuperLU options of every factorisation here: supernodes relaxed to 1 column and panels
#: of 1 factorise G_A (about 4 entries per row) 1.3x faster than SuperLU's defaults
#: (relax 10, panel 20) at N = 1024 and 4900, with the same fill and solve time
#: (benchmarks/gqsm_linear_algebra.py).
SPLU_OPTIONS = {"relax": 1, "panel_size": 1}
#: Unless ``max_iterations`` is given, a rearrangement may take this many moves per disc
#: when that is more than the option's default. Only a guard: every move lowers W or is
#: a degenerate pivot guarded against cycling, so a cascade ends. The largest cascade of
#: a sample grows as N^2.39 (4.7, 11.4 and 21.3 moves per disc on average at N = 1024,
#: 1936 and 3025; benchmarks/ensemble_cost.py), and one of N = 4900 passed 50 per disc,
#: so the cap leaves a factor 8 at N = 4900. A cascade this long resumes from inside.
MOVES_PER_DISC = 400
#: Values of the ``opening`` option: which tensile pair step 3 opens (largest traction, as
#: in the paper, or :func:`steepest_opening`).
OPENINGS = ("traction", "steepest")
#: Tensile pairs tried, in order of traction, at each nudge of a failed rearrangement
#: (:meth:`GQSMDriver._rearranging_nudged`).
NUDGE_PAIRS = 8
#: Push attempts allowed in one path step (bisection needs about 2 log2(step / TRAP_TOL)).
MAX_PUSH_TRIES = 400


class MechanismError(ConvergenceError):
    """A rearrangement that cannot be followed (energy stops decreasing, trapped rattler)."""


class LimitError(MechanismError):
    """A rearrangement ran into a bound set by an option (``max_iterations``,
    ``max_path_steps``): never tried again with a nudge of the load."""


class _Overshot(MechanismError):
    """The located closure of a path step is not its first: a shorter step is needed."""


def next_vanishing_force(f0: np.ndarray, f1: np.ndarray, direction: float,
                         band: float = 0.0) -> tuple[int, float]:
    """First contact whose force f0 + t direction f1 reaches 0 for t > 0, and that t.

    Forces that are within ``band`` of 0 when the first one vanishes vanish with it (a
    tie): the smallest position among them is taken (:mod:`granular.ties`), with its own
    t. Returns (-1, inf) when no force decreases along the loading direction.
    """
    rate = direction * f1
    dec = rate < 0
    if not dec.any():
        return -1, np.inf
    t = np.full(len(f0), np.inf)
    t[dec] = np.maximum(f0[dec], 0.0) / -rate[dec]
    t_first = float(t.min())
    at_first = np.where(dec, f0 + t_first * rate, np.inf)  # each force when the first vanishes
    k = int(np.flatnonzero(dec & (at_first <= band))[0]) if band > 0 else int(np.argmin(t))
    return k, float(t[k])


def nudge_ladder(max_nudge: float) -> tuple[float, ...]:
    """The load nudges tried, in turn, on a failed rearrangement: 1e-9, 1e-8, ... (in q)
    up to ``max_nudge``, which ends the ladder; none if ``max_nudge`` is 0."""
    if max_nudge <= 0.0:
        return ()
    steps = [10.0 ** e for e in range(-9, 1) if 10.0 ** e < max_nudge * (1 - 1e-12)]
    return (*steps, max_nudge)


def steepest_opening(drive: np.ndarray, lu: Any, tol: float, pricing: int) -> int:
    """The pair whose move lowers W fastest per unit displacement (steepest edge).

    Moving pair k along C starts along t_k = G_A^-1 e_k (its gap opens by ds, every
    other gap of A holds), so with G_A^T f = g the load energy changes at the rate
    dW/ds = g . t_k = f_k: per unit displacement |du| = |t_k| ds it is -drive_k / |t_k|
    (``drive`` the generalised force of each pair towards lower W, >= 0; ``lu``
    factorises G_A). Among the ``pricing`` largest drives above ``tol`` (ties in pair
    order), returns the k with the largest drive_k / |t_k|.
    """
    live = np.flatnonzero(drive > tol)
    if len(live) > pricing:
        top = ties.ranked_within(drive[live], ties.force_band(drive.max()), pricing)
        live = np.sort(live[top])
    e = np.zeros((len(drive), len(live)))
    e[live, np.arange(len(live))] = 1.0
    rate = drive[live] / np.linalg.norm(lu.solve(e), axis=0)
    return int(live[ties.largest_within(rate, ties.force_band(rate.max()))])


def sparse_lu(m: sp.spmatrix) -> Any:
    """SuperLU factorisation of the square sparse matrix m with :data:`SPLU_OPTIONS`."""
    return spla.splu(sp.csc_matrix(m), **SPLU_OPTIONS)


class PermutedLU:
    """LU of M P (columns permuted: (M P)[:, c] = M[:, perm[c]]) that solves with M.

    M x = b is (M P) y = b with x[perm] = y; M^T f = g is (M P)^T f = g[perm].
    """

    def __init__(self, lu: Any, perm: np.ndarray):
        self.lu, self.perm = lu, perm

    def solve(self, b: np.ndarray, trans: str = "N") -> np.ndarray:
        """x with M x = b (trans 'N') or M^T x = b (trans 'T')."""
        if trans == "T":
            return self.lu.solve(b[self.perm], trans="T")
        x = np.empty_like(b)
        x[self.perm] = self.lu.solve(b)
        return x


class KeptOrdering:
    """Sparse LUs of a sequence of square matrices on the same unknowns, with one column
    order kept across them.

    SuperLU's COLAMD ordering is about a fifth of a factorisation of G_A (four entries
    per row; benchmarks/gqsm_linear_algebra.py). Successive matrices of a GQSM cascade
    differ by a row or two and by the motion, so the column order of one factorisation
    serves the next ones: they are factorised in that order (``permc_spec="NATURAL"``;
    SuperLU still postorders its elimination tree). The order is computed again when the
    fill grows past ``REFILL`` times the fill it was made for, after :meth:`forget`, or
    when the number of unknowns changes.
    """

    #: Fill growth (entries stored by SuperLU over those of the factorisation that made
    #: the order) beyond which the order is computed again.
    REFILL = 1.2

    def __init__(self) -> None:
        self.rank: np.ndarray | None = None  # new column of each old one
        self.perm: np.ndarray | None = None  # old column of each new one
        self.fill = 0

    def __call__(self, m: sp.spmatrix) -> Any:
        """LU-like object (``solve(b, trans)``) of the square sparse matrix ``m``."""
        m = m.tocsr()
        if self.rank is None or len(self.rank) != m.shape[1]:
            lu = sparse_lu(m)
            self.perm, self.rank = np.argsort(lu.perm_c), lu.perm_c.copy()
            self.fill = lu.nnz
            return lu
        mp = sp.csr_matrix((m.data, self.rank[m.indices], m.indptr), shape=m.shape)
        lu = spla.splu(mp.tocsc(), permc_spec="NATURAL", **SPLU_OPTIONS)
        if lu.nnz > self.REFILL * self.fill:
            self.rank = None  # stale: a fresh COLAMD order next time
        return PermutedLU(lu, self.perm)

    def forget(self) -> None:
        """Drop the kept order (the unknowns changed, or a new event starts)."""
        self.rank = None


def chord_newton(residual: Any, jacobian: Any, u: np.ndarray, dofs: np.ndarray, tol: float,
                 lu: Any = None, max_iter: int = 40, factorise: Any = sparse_lu) -> np.ndarray:
    """Solve residual(u) = 0 over the unknowns u[dofs] by Newton with sparse LU.

    ``jacobian(u)`` is the square sparse matrix of d residual / d u[dofs]. A given
    ``lu`` (factorised near u) is reused while each iteration cuts |residual| by
    4 (chord method), then the Jacobian is refactorised by ``factorise``. Stops at
    ``tol`` or at the round-off floor (no progress below 1e3 tol); raises
    ConvergenceError on divergence, a singular Jacobian, or after ``max_iter`` iterations.
    """
    u = u.copy()
    best = np.inf
    for _ in range(max_iter):
        r = residual(u)
        err = float(np.max(np.abs(r), initial=0.0))
        if err <= tol or (err >= best and err < 1e3 * tol):
            return u
        if err > 10 * best or not np.isfinite(err):
            raise ConvergenceError(f"Newton diverged (|h| {best:.2e} -> {err:.2e})")
        if lu is not None and err > 0.25 * best:
            lu = None  # the chord stopped contracting fast: refactorise
        best = min(best, err)
        try:
            fac = lu if lu is not None else factorise(jacobian(u))
        except RuntimeError as exc:
            raise ConvergenceError(f"singular Jacobian in Newton: {exc}") from None
        u[dofs] += fac.solve(-r)
    raise ConvergenceError(f"Newton did not converge (|h| = {err:.2e})")


class RowReplaced:
    """Solves with M' = M with row k replaced by ``new``, from a factorisation of M.

    Sherman-Morrison: M' = M + e_k w^T with w = new - old (old = row k of M), so
    M'^-1 b = y - z (w . y) / (1 + w . z), y = M^-1 b, z = M^-1 e_k. Each solve
    costs one solve with M. ``base`` is anything with ``solve(b)`` (an LU or
    another RowReplaced); ``z`` may be given when the caller has it. When ``base``
    itself replaced row k, z = base.z / base.den needs no solve (M^-1 e_k for such
    an M). Raises ConvergenceError when M' is singular.
    """

    def __init__(self, base: Any, k: int, old: np.ndarray, new: np.ndarray,
                 z: np.ndarray | None = None):
        if z is None and isinstance(base, RowReplaced) and base.k == k:
            z = base.z / base.den
        elif z is None:
            e = np.zeros(len(new))
            e[k] = 1.0
            z = base.solve(e)
        self.base, self.k, self.z = base, k, z
        self.w = np.asarray(new, float) - np.asarray(old, float)
        self.den = 1.0 + float(self.w @ self.z)
        scale = 1.0 + float(np.abs(self.w).sum() * np.abs(self.z).max())
        if not abs(self.den) > 1e-12 * scale:
            raise ConvergenceError("row replacement makes the matrix singular")

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x with M' x = b."""
        y = self.base.solve(b)
        return y - self.z * (float(self.w @ y) / self.den)


def network_digest(ai: np.ndarray, aj: np.ndarray) -> int:
    """A 64-bit digest of the pair list (ai, aj), the same in every process (Python's
    ``hash`` of bytes is salted per process, so it cannot go into a checkpoint)."""
    digest = hashlib.blake2b(ai.tobytes() + aj.tobytes(), digest_size=8).digest()
    return int.from_bytes(digest, "little", signed=True)


@dataclass
class Cascade:
    """Steps 2-3 in progress at fixed load: what a rearrangement carries between moves.

    ``k0`` the pair of A to move next and ``direction`` the sign of its gap's change;
    ``start`` (k, 2) the pairs of A when it began; ``w0`` the load energy then;
    ``iterations``, ``path_steps``, ``minima``, ``fold_releases`` its counters; ``nudge``
    the step of q it was started again with (:meth:`GQSMDriver._rearranging_nudged`);
    ``stuck`` pairs not to move until W decreases; ``seen`` digests of the networks met
    since W last decreased; ``same_q`` events in a row at the same q before it began.
    """

    k0: int
    start: np.ndarray
    w0: float
    same_q: int = 0
    direction: float = 1.0
    iterations: int = 0
    path_steps: int = 0
    minima: int = 0
    fold_releases: int = 0
    nudge: float = 0.0
    stuck: set[tuple[int, int]] = field(default_factory=set)
    seen: set[int] = field(default_factory=set)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The record as checkpoint arrays (keys ``cascade_*``)."""
        return {"cascade_counts": np.array([self.k0, self.same_q, self.iterations,
                                            self.path_steps, self.minima,
                                            self.fold_releases], dtype=np.int64),
                "cascade_values": np.array([self.direction, self.w0, self.nudge]),
                "cascade_start": self.start.copy(),
                "cascade_stuck": np.array(sorted(self.stuck), dtype=np.int64).reshape(-1, 2),
                "cascade_seen": np.array(sorted(self.seen), dtype=np.int64)}

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray]) -> Cascade:
        """Inverse of :meth:`to_arrays`."""
        k0, same_q, iterations, path_steps, minima, folds = (
            int(x) for x in np.asarray(data["cascade_counts"]))
        # (direction, w0, nudge); checkpoints before 2026-12-13 hold no nudge
        direction, w0, nudge = (*(float(x) for x in np.asarray(data["cascade_values"])),
                                0.0)[:3]
        stuck = {(int(a), int(b)) for a, b in np.asarray(data["cascade_stuck"]).reshape(-1, 2)}
        return cls(k0=k0, start=np.asarray(data["cascade_start"], np.int64).reshape(-1, 2),
                   w0=w0, same_q=same_q, direction=direction, iterations=iterations,
                   path_steps=path_steps, minima=minima, fold_releases=folds, stuck=stuck,
                   nudge=nudge,
                   seen={int(x) for x in np.asarray(data["cascade_seen"])})


class GQSMDriver(Driver):
    """Exact-geometry GQSM. Options (lengths in units of the largest diameter):

    ``contact_tol`` gap below which a pair counts as a contact at reset (1e-9);
    ``newton_tol`` closure tolerance on |h| (1e-13); ``force_tol`` forces above
    -force_tol * p<d> count as compressive (1e-12); ``max_move`` largest
    displacement of any disc in one path step (0.05); ``margin`` width of the
    neighbour search for closing pairs (0.2, above 2 sqrt(2) max_move);
    ``max_iterations`` open/close cycles allowed in one rearrangement (100000; when not
    given, :data:`MOVES_PER_DISC` N if that is more);
    ``max_path_steps`` path steps allowed in one opening (100000);
    ``opening`` which tensile pair step 3 opens: ``"traction"`` the largest traction (the
    paper's prescription) or ``"steepest"`` the steepest descent of W per unit
    displacement among the ``pricing`` (16) largest (:func:`steepest_opening`);
    ``resume_every`` moves between two points inside a rearrangement where
    :meth:`advance_resumable` yields :class:`~granular.drivers.base.InFlight` and
    :meth:`checkpoint` can resume (500; each such point starts a fresh column order, as an
    event does); ``max_nudge`` the largest step of q past a degenerate event (several
    forces vanishing at once) with which a failed rearrangement is tried again
    (1e-5; 0: never, :meth:`_rearranging_nudged`).

    ``moves_done`` counts the moves (iterations of steps 2-3) since :meth:`reset`, those
    before a checkpoint included after :meth:`restore`, and ``moves_in_rearrangement``
    those of the rearrangement in progress; both grow inside a long cascade, so another
    thread can report progress from them.
    """

    name = "gqsm"
    defaults: dict[str, Any] = {"contact_tol": 1e-9, "newton_tol": 1e-13, "force_tol": 1e-12,
                                "max_move": 0.05, "margin": 0.2, "max_iterations": 100_000,
                                "max_path_steps": 100_000, "opening": "traction",
                                "pricing": 16, "resume_every": 500, "max_nudge": 1e-5}

    def validate_options(self, options: dict[str, Any]) -> None:
        """Each tolerance finite and positive; margin > 2 sqrt(2) max_move; counts >= 1."""
        for key in ("contact_tol", "newton_tol", "force_tol", "max_move", "margin"):
            check_positive("gqsm", key, options[key])
        if options["margin"] <= 2.0 * np.sqrt(2.0) * options["max_move"]:
            raise InputError("gqsm option margin must exceed 2 sqrt(2) * max_move (a path "
                             "step changes a gap by up to that much)")
        for key in ("max_iterations", "max_path_steps", "pricing", "resume_every"):
            check_count("gqsm", key, options[key])
        nudge = options["max_nudge"]
        if isinstance(nudge, bool) or not isinstance(nudge, (int, float)) or not (
                0.0 <= nudge < np.inf):
            raise InputError(f"gqsm option max_nudge must be a finite number >= 0, got "
                             f"{nudge!r}")
        if options["opening"] not in OPENINGS:
            raise InputError(f"gqsm option opening must be one of {', '.join(OPENINGS)}, "
                             f"got {options['opening']!r}")

    # ------------------------------------------------------------------ set-up
    def reset(self, packing: Packing, loading: LoadingPath, q: float = 0.0) -> None:
        """Take ``packing`` as the isostatic equilibrium under ``loading`` at ``q``."""
        q = self.check_reset(packing, loading, q)
        self.loading = loading
        self.radii = packing.radii.copy()
        self._lu_key: tuple[bytes, ...] | None = None  # G_A depends on the radii too
        self._near: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._pusher: tuple[object, np.ndarray, Pusher] | None = None
        self._factorise = KeptOrdering()
        self._cascade: Cascade | None = None  # the rearrangement in progress
        self.moves_done = 0
        self.n = packing.n
        self.u = packing.dofs.copy()
        self.q = float(q)
        self.force_unit = loading.p * packing.mean_diameter
        tol = self.options["contact_tol"] * 2.0 * float(self.radii.max())
        i, j = geometry.find_pairs(self.radii, packing.positions, packing.lengths, tol)
        rat = rattlers(self.n, i, j)
        keep = ~rat[i] & ((j < 0) | ~rat[np.maximum(j, 0)])
        self._set_network(i[keep], j[keep], rat)
        if len(self.ai) != len(self.dofs):
            raise InputError(f"gqsm needs an isostatic packing: {len(self.ai)} contacts for "
                             f"{len(self.dofs)} unknowns (2N' + 2)")
        try:
            self.newton(self.ai, self.aj)
            f = self.forces_at(self.q)
        except ConvergenceError as exc:  # singular G_A: a mechanism with a self-stress
            raise InputError(f"gqsm needs an isostatic packing: {len(self.ai)} contacts for "
                             f"{len(self.dofs)} unknowns, but {exc}") from None
        if f.min() <= -self.options["force_tol"] * self.force_unit:
            raise InputError(f"packing is not an equilibrium under this load at q = {q}: "
                             f"min force {f.min() / self.force_unit:.3g} p<d>")

    @property
    def moves_in_rearrangement(self) -> int:
        """Moves of the rearrangement in progress, the one under way included (0 between
        rearrangements)."""
        cascade = self._cascade
        return 0 if cascade is None else int(cascade.iterations)

    @property
    def move_cap(self) -> int:
        """Moves allowed in one rearrangement: ``max_iterations`` as given, else the larger
        of its default and :data:`MOVES_PER_DISC` N. (The default itself stays as it was:
        an event log stores the options with their defaults, and a run resumes only with
        the same ones.)"""
        cap = int(self.options["max_iterations"])
        return cap if "max_iterations" in self.given else max(cap, MOVES_PER_DISC * self.n)

    def _set_network(self, i: np.ndarray, j: np.ndarray, rattler: np.ndarray,
                     sigma: np.ndarray | None = None) -> None:
        """Store A (sorted by pair), its gap targets sigma (default 0) and the rattlers."""
        order = np.lexsort((j, i))
        self.ai, self.aj = i[order].astype(np.int64), j[order].astype(np.int64)
        self.sigma = np.zeros(len(i)) if sigma is None else np.asarray(sigma, float)[order]
        self.rattler = rattler.copy()
        self.dofs = network_dofs(self.n, rattler)
        self._factorise.forget()  # called at a start, a recruit or a release: new unknowns
        self._columns = np.full(2 * self.n + 2, -1, dtype=np.int64)
        self._columns[self.dofs] = np.arange(len(self.dofs))

    def _replace_pair(self, k: int, i: int, j: int, sigma: float = 0.0) -> None:
        """Pair k of A becomes (i, j) with gap target ``sigma``; A stays sorted by pair
        (as :meth:`_set_network` sorts it) and the unknowns do not change."""
        n = self.n + 8
        keep = np.ones(len(self.ai), dtype=bool)
        keep[k] = False
        ai, aj, sg = self.ai[keep], self.aj[keep], self.sigma[keep]
        pos = int(np.searchsorted(ai * n + (aj + 4), i * n + (j + 4)))
        self.ai, self.aj = np.insert(ai, pos, i), np.insert(aj, pos, j)
        self.sigma = np.insert(sg, pos, sigma)

    # ------------------------------------------------------------------ linear algebra
    def g_matrix(self, i: np.ndarray, j: np.ndarray, u: np.ndarray | None = None) -> sp.csr_matrix:
        """G restricted to the network unknowns, rows (i, j), at u (default current); CSR."""
        u = self.u if u is None else u
        return geometry.rigidity_matrix(self.radii, u, i, j, self._columns)

    def g_row(self, i: int, j: int) -> np.ndarray:
        """Row (i, j) of G on the network unknowns at the current u, dense."""
        return geometry.rigidity_rows(self.radii, self.u, np.array([i]), np.array([j]),
                                      self._columns)[0]

    def load(self, q: float) -> tuple[np.ndarray, np.ndarray]:
        """(g(q), dg/dq) on the network unknowns."""
        g = geometry.load_gradient(self.n, self.loading.wall_forces(q))[self.dofs]
        g1 = geometry.load_gradient(self.n, self.loading.wall_forces_rate(q))[self.dofs]
        return g, g1

    def network_lu(self) -> Any:
        """Sparse LU of G_A at the current configuration, cached per (A, u, unknowns)
        and dropped by :meth:`reset` (the radii).

        One factorisation serves the forces (G_A^T f = g, solved with trans='T'),
        the first tangent of a move (G_A t = e_k0) and the tie test.
        """
        key = (self.ai.tobytes(), self.aj.tobytes(), self.u.tobytes(), self.dofs.tobytes())
        if self._lu_key != key:
            try:
                self._lu = self._factorise(self.g_matrix(self.ai, self.aj))
            except RuntimeError as exc:
                raise MechanismError(f"the rigidity matrix of the network is singular at "
                                     f"q = {self.q:.6g} ({exc})") from None
            self._lu_key = key
        return self._lu

    def forces_at(self, q: float) -> np.ndarray:
        """Forces of the current network solving G_A^T f = g(q)."""
        return self.network_lu().solve(self.load(q)[0], trans="T")

    def newton(self, i: np.ndarray, j: np.ndarray, target: np.ndarray | None = None,
               u: np.ndarray | None = None, lu: Any = None) -> np.ndarray:
        """Solve h_(i,j)(u) = target (default 0) over the network unknowns.

        Square Newton with sparse LU; raises ConvergenceError when it does not
        reach ``newton_tol``. With ``lu`` (a factorisation of G at a nearby
        point) the first iterations reuse it (chord method) while they contract.
        Returns the new configuration (and stores it in ``self.u`` when ``u`` is
        None).
        """
        store = u is None
        target = np.zeros(len(i)) if target is None else target
        u = chord_newton(lambda x: geometry.gaps(self.radii, x, i, j) - target,
                         lambda x: self.g_matrix(i, j, x), self.u if u is None else u,
                         self.dofs, self.options["newton_tol"], lu, factorise=self._factorise)
        if store:
            self.u = u
        return u

    # ------------------------------------------------------------------ stepping
    def advance(self, q_target: float) -> Iterator[Rearrangement]:
        """Raise (or lower) q to ``q_target``, yielding each rearrangement on the way."""
        for item in self.advance_resumable(q_target):
            if isinstance(item, Rearrangement):
                yield item

    def advance_resumable(self, q_target: float) -> Iterator[Rearrangement | InFlight]:
        """:meth:`advance`, with :class:`~granular.drivers.base.InFlight` every
        ``resume_every`` moves inside a rearrangement. A driver restored from a checkpoint
        taken there first finishes that rearrangement.
        """
        q_target = self.check_target(q_target)
        direction = 1.0 if q_target >= self.q else -1.0
        same_q = 0  # events in a row without any change of q
        if self._cascade is not None:  # restored inside a rearrangement: finish it
            same_q = self._cascade.same_q
            yield from self._rearranging(self._cascade)
        else:
            self._near = None  # searched afresh in every call: a resumed run repeats it
        while True:
            # every event starts from a fresh COLAMD LU, so that its round-off depends on
            # the state alone (a run resumed between two events repeats it bit for bit)
            self._factorise.forget()
            self._lu_key = None
            g, g1 = self.load(self.q)
            lu = self.network_lu()
            f0, f1 = lu.solve(g, trans="T"), lu.solve(g1, trans="T")
            k, t = next_vanishing_force(f0, f1, direction,
                                        self.options["force_tol"] * self.force_unit)
            if k < 0 or t >= abs(q_target - self.q):
                self.q = float(q_target)
                return
            self.q = self.q + direction * t
            same_q = same_q + 1 if t == 0.0 else 0
            if same_q > self.move_cap:
                raise LimitError(f"more than max_iterations = {self.move_cap} events "
                                     f"in a row at q = {self.q:.9g} without any change of q")
            yield from self._rearranging_nudged(k, same_q, q_target, direction)

    def _rearranging_nudged(self, k0: int, same_q: int, q_target: float, direction: float
                            ) -> Iterator[Rearrangement | InFlight]:
        """:meth:`_rearranging` from pair ``k0`` at the current q, retried on a failure.

        Where several forces vanish at the same q (a group of discs whose load goes
        through zero at once), W is flat to first order along each of their openings,
        and the rearrangement may fail (stuck on folds, or a corrector that does not
        converge). If it fails before its first InFlight (other than on a bound of the
        options, :class:`LimitError`), it starts again from the same state with q moved
        on by each nudge of :func:`nudge_ladder` in turn, so that those forces are
        tensile to first order, opening each of the :data:`NUDGE_PAIRS`
        largest tractions there in turn; the record then carries ``load_nudge``. If every
        try fails (or a nudge would pass ``q_target``), the driver is put back in the
        state before the event, at its q, and the first failure is raised.
        """
        start, near = self.checkpoint(), self._near
        first: ConvergenceError | None = None
        for nudge, k in self._tries(k0, start, near, q_target, direction):
            c, flown = self._begin(k, same_q), False
            c.nudge = nudge
            try:
                for item in self._rearranging(c):
                    flown = flown or isinstance(item, InFlight)
                    yield item
                return
            except ConvergenceError as exc:
                if flown or isinstance(exc, LimitError):  # a resumed run could not start
                    raise                                  # this again; a bound is a bound
                self._cascade = None
                first = first or exc
        assert first is not None  # the first try always runs
        self._restore_at(start, near, float(start["q"]))  # the state before the event
        if not nudge:
            raise first
        raise type(first)(f"{first} (tried again with q moved on by up to {nudge:g})"
                          ) from first

    def _tries(self, k0: int, start: dict[str, np.ndarray], near: Any, q_target: float,
               direction: float) -> Iterator[tuple[float, int]]:
        """(nudge, pair to open) of each try of :meth:`_rearranging_nudged`; before each
        try after the first, the driver is restored to ``start`` at the nudged q."""
        yield 0.0, k0
        tol = self.options["force_tol"] * self.force_unit
        for nudge in nudge_ladder(float(self.options["max_nudge"])):
            q = float(start["q"]) + direction * nudge
            if (q - q_target) * direction > 0:
                return
            self._restore_at(start, near, q)
            f = self.forces_at(q)
            tensile = np.flatnonzero(f < -tol)
            top = ties.ranked_within(-f[tensile], ties.force_band(f.min()), NUDGE_PAIRS)
            order = tensile[top].tolist()
            for n, k in enumerate(order):
                if n:  # the try before moved the discs: start again
                    self._restore_at(start, near, q)
                yield nudge, int(k)

    def _restore_at(self, start: dict[str, np.ndarray], near: Any, q: float) -> None:
        """The state ``start`` (a checkpoint between rearrangements), at load q."""
        self.restore(start)
        self._near, self.q = near, q
        self._factorise.forget()

    def rearrange(self, k0: int) -> Rearrangement:
        """Steps 2-3 at fixed load, starting with the opening of pair ``k0`` of A."""
        for item in self._rearranging(self._begin(k0)):
            if isinstance(item, Rearrangement):
                return item
        raise AssertionError("a rearrangement ended without its record")  # pragma: no cover

    def _begin(self, k0: int, same_q: int = 0) -> Cascade:
        """The record of a rearrangement that opens pair ``k0`` of A now."""
        return Cascade(k0=k0, start=np.stack([self.ai, self.aj], axis=1), w0=self._energy(),
                       same_q=same_q)

    def _rearranging(self, c: Cascade) -> Iterator[Rearrangement | InFlight]:
        """Run the rearrangement ``c`` to its end; yield InFlight every ``resume_every``
        moves (after a fresh column order, so a restored run factorises the same way) and
        then its Rearrangement."""
        self._cascade = c
        every = int(self.options["resume_every"])
        while c.k0 >= 0:
            self._one_move(c)
            if c.k0 >= 0 and c.iterations % every == 0:
                self._factorise.forget()
                self._lu_key = None
                yield InFlight(c.iterations)
        self._cascade = None
        yield self._conclude(c)

    def _one_move(self, c: Cascade) -> None:
        """Move pair ``c.k0`` (step 2), update the record, and pick the next move (step 3)."""
        c.iterations += 1
        if c.iterations > self.move_cap:
            raise LimitError(f"rearrangement at q = {self.q:.6g} did not end within "
                                 f"max_iterations = {self.move_cap} moves")
        pair = (int(self.ai[c.k0]), int(self.aj[c.k0]))
        w_before, n_rattlers = self._energy(), int(self.rattler.sum())
        steps, minimum = self.move(c.k0, c.direction)
        self.moves_done += 1
        c.path_steps += steps
        c.minima += minimum
        released = int(self.rattler.sum()) - n_rattlers  # at a fold (_release_at_fold)
        c.fold_releases += released > 0
        if w_before - self._energy() > 1e-14 * abs(w_before) or released > 0:
            c.stuck.clear()
            c.seen.clear()
        elif minimum:
            # stopped at once on a fold of C (W has no lower point along it):
            # do not pick that pair again until something else moves
            c.stuck.add(pair)
        elif not self._resolve_tie(pair):
            # a pair closed at once, or W fell by round-off only (a degenerate
            # pivot): fine, unless the same network comes back, which would cycle
            key = network_digest(self.ai, self.aj)
            if key in c.seen:
                c.stuck.add(pair)
            c.seen.add(key)
        c.k0, c.direction = self._next_move(self.forces_at(self.q), c.stuck)

    def _conclude(self, c: Cascade) -> Rearrangement:
        """The record of the finished rearrangement ``c``, after releasing its rattlers."""
        if c.stuck:
            raise MechanismError(f"rearrangement at q = {self.q:.6g} is stuck on folds of "
                                 f"the mechanism of pairs {sorted(c.stuck)}")
        # discs left with fewer than three pairs carry no force: released as rattlers, they
        # take their pairs along, open ones included (a frozen pair of such a disc has
        # zero force at the minimum of W where its move stopped)
        self._release()
        if np.any(self.sigma != 0):
            raise MechanismError(f"rearrangement at q = {self.q:.6g} ended in a hypostatic "
                                 f"equilibrium ({int(np.sum(self.sigma != 0))} open pairs "
                                 f"with zero force)")
        f = self.forces_at(self.q)
        start = set(zip(c.start[:, 0].tolist(), c.start[:, 1].tolist(), strict=True))
        end = set(zip(self.ai.tolist(), self.aj.tolist(), strict=True))
        lost = np.array(sorted(start - end), dtype=np.int64).reshape(-1, 2)
        gained = np.array(sorted(end - start), dtype=np.int64).reshape(-1, 2)
        return Rearrangement(q=self.q, lengths=self.u[-2:].copy(), lost=lost, gained=gained,
                             iterations=c.iterations,
                             diagnostics={"path_steps": float(c.path_steps),
                                          "energy_minima": float(c.minima),
                                          "fold_releases": float(c.fold_releases),
                                          "dW": self._energy() - c.w0,
                                          "min_force": float(f.min()) / self.force_unit,
                                          **({"load_nudge": c.nudge} if c.nudge else {})})

    def _resolve_tie(self, left: tuple[int, int]) -> bool:
        """``left`` opened and a touching pair closed at once: pick a basis of both.

        With T = A + {left} (one pair more than unknowns) the forces solving
        G_T^T f = g form a line f = (f_A, 0) + lam (w, 1), w = -G_A^-T G_left^T.
        If some lam >= 0 makes every force non-negative, the smallest such lam
        zeroes one pair c of A: A := T - {c} is an equilibrium without any motion
        (a hyperstatic touching set). Returns False if no lam works, or if ``left`` is
        no longer touching (gap above 10 ``newton_tol``): a pair with almost no force
        opens while W falls by round-off only, and put back into A with sigma = 0 it
        would leave u off C by its gap.
        """
        gap = geometry.gaps(self.radii, self.u, np.array([left[0]]), np.array([left[1]]))
        if float(gap[0]) > 10 * self.options["newton_tol"]:
            return False
        g = self.load(self.q)[0]
        lu = self.network_lu()
        f = lu.solve(g, trans="T")
        w = -lu.solve(self.g_row(*left), trans="T")
        tol = self.options["force_tol"] * self.force_unit
        neg = f < -tol
        if np.any(neg & (w <= 0)):
            return False
        lam_lo = float(np.max(-f[neg] / w[neg])) if neg.any() else 0.0
        pos = w < 0
        lam_hi = float(np.min(f[pos] / -w[pos])) if pos.any() else np.inf
        if lam_lo > lam_hi:
            return False
        if not neg.any():
            return False
        ratio = -f[neg] / w[neg]  # the lam that zeroes each tensile pair: the largest leaves
        out = int(np.flatnonzero(neg)[ties.largest_within(ratio, ties.force_band(ratio.max()))])
        self._replace_pair(out, *left, sigma=float(self.sigma[out]))
        return True

    def _next_move(self, f: np.ndarray, stuck: set[tuple[int, int]] = frozenset()
                   ) -> tuple[int, float]:
        """The pair of A with the largest driving force and the direction that lowers W.

        A closed pair (sigma = 0) moves only if tensile (it opens); an open
        (frozen) pair moves either way; pairs in ``stuck`` are skipped. Returns
        (-1, 0) when nothing can move.
        """
        tol = self.options["force_tol"] * self.force_unit
        closed = self.sigma == 0
        drive = np.where(closed, np.maximum(-f, 0.0), np.abs(f))
        for a, b in stuck:
            drive[(self.ai == a) & (self.aj == b)] = 0.0
        k = ties.largest_within(drive, ties.force_band(drive.max()))
        if drive[k] <= tol:
            return -1, 0.0
        if self.options["opening"] == "steepest":
            k = steepest_opening(drive, self.network_lu(), tol, int(self.options["pricing"]))
        return k, (1.0 if f[k] < 0 else -1.0)

    def _energy(self) -> float:
        f1, f2 = self.loading.wall_forces(self.q)
        return float(f1 * self.u[-2] + f2 * self.u[-1])

    def _near_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Every pair with a gap below ``margin`` at the last pair search.

        The list is kept across path steps, moves and events of one :meth:`advance`
        call. A pair left out had h >= margin at the search point u_s; since then each
        coordinate moved by at most delta = max |u - u_s|, and one path step moves it
        by at most ``max_move``, so h changes by at most 2 sqrt(2) (delta + max_move).
        The search is repeated before that bound reaches ``margin``.
        """
        opts = self.options
        reach = opts["margin"] / (2.0 * np.sqrt(2.0)) - opts["max_move"]
        if self._near is None or float(np.max(np.abs(self.u - self._near[0]))) >= reach:
            pos, lengths = geometry.split(self.u)
            self._near = (self.u.copy(), *geometry.find_pairs(self.radii, pos, lengths,
                                                              opts["margin"]))
        return self._near[1], self._near[2]

    def _rattler_pusher(self, ri: np.ndarray, rj: np.ndarray) -> Pusher:
        """The :class:`~granular.drivers.obstacles.Pusher` of the rattler pairs (ri, rj) of
        :meth:`_candidates`, rebuilt only when the pair search or the rattlers change."""
        cached = self._pusher
        if cached is None or cached[0] is not self._near \
                or not np.array_equal(cached[1], self.rattler):
            flags = self.rattler.copy()  # the Pusher keeps these flags: never edited
            cached = self._pusher = (self._near, flags, Pusher(self.radii, flags, ri, rj))
        return cached[2]

    def _candidates(self, with_pair: int = -1
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Near pairs (:meth:`_near_pairs`) not in A (A's pair ``with_pair`` counts as
        not in A): (network i, j) and (rattler-involving i, j)."""
        i, j = self._near_pairs()
        in_a = np.ones(len(self.ai), dtype=bool)
        if with_pair >= 0:
            in_a[with_pair] = False
        key_a = self.ai[in_a] * (self.n + 8) + (self.aj[in_a] + 4)  # sorted, as A is
        key = i * (self.n + 8) + (j + 4)
        pos = np.minimum(np.searchsorted(key_a, key), max(len(key_a) - 1, 0))
        not_a = key_a[pos] != key if len(key_a) else np.ones(len(key), dtype=bool)
        rat = self.rattler[i] | ((j >= 0) & self.rattler[np.maximum(j, 0)])
        net = not_a & ~rat
        return i[net], j[net], i[rat], j[rat]

    # ------------------------------------------------------------------ path following
    def _arc_matrix(self, k0: int, u: np.ndarray, normal: np.ndarray) -> sp.csr_matrix:
        """G_A(u) on the network unknowns with row k0 replaced by normal^T: square, and
        regular at folds of the curve C = {h_c = sigma_c, c in A \\ {k0}} (pseudo-arclength)."""
        g = geometry.rigidity_matrix(self.radii, u, self.ai, self.aj, self._columns)  # CSR
        return sp.vstack([g[:k0], sp.csr_matrix(normal[None, :]), g[k0 + 1:]], format="csr")

    def _arc_point(self, k0: int, u0: np.ndarray, normal: np.ndarray, tau: float,
                   guess: np.ndarray, lu: Any = None) -> np.ndarray:
        """The point of C with normal . (u - u0) = tau (network unknowns), by Newton.

        C is h_c(u) = sigma_c for c in A \\ {k0}; the equations are ordered as A with
        the hyperplane in row k0. ``lu`` (a factorisation of that bordered matrix
        near u0) is reused while it contracts (chord method).
        """
        target = self.sigma

        def residual(x: np.ndarray) -> np.ndarray:
            r = geometry.gaps(self.radii, x, self.ai, self.aj) - target
            r[k0] = normal @ (x - u0)[self.dofs] - tau
            return r

        return chord_newton(residual, lambda x: self._arc_matrix(k0, x, normal), guess,
                            self.dofs, self.options["newton_tol"], lu, factorise=self._factorise)

    def _arc_lu(self, k0: int, m: sp.spmatrix) -> Any:
        """Sparse LU of the bordered matrix ``m`` of pair k0; MechanismError if singular."""
        try:
            return self._factorise(m)
        except RuntimeError as exc:
            raise MechanismError(f"the mechanism of pair {k0} is singular at q = {self.q:.6g} "
                                 f"({exc})") from None

    def _tangent(self, k0: int, u: np.ndarray, previous: np.ndarray) -> tuple[np.ndarray, Any]:
        """Unit tangent of C at u on the side of ``previous``, and the LU it used."""
        lu = self._arc_lu(k0, self._arc_matrix(k0, u, previous))
        rhs = np.zeros(len(self.dofs))
        rhs[k0] = 1.0
        t = lu.solve(rhs)
        return t / np.linalg.norm(t), lu

    def _tangent_update(self, k0: int, u: np.ndarray, previous: np.ndarray, ref: Any,
                        ref_row: np.ndarray) -> tuple[np.ndarray, Any, np.ndarray]:
        """The tangent of :meth:`_tangent` at u, solved by iterative refinement on ``ref``.

        ``ref`` factorises the bordered matrix at an earlier point of the move (its
        row k0 is ``ref_row``); x += ref^-1 (e_k0 - M x) from x = previous. When
        that does not reach a residual of 1e-13 in 6 iterations, M is factorised
        afresh and becomes the reference. Returns (t, reference, its row k0).
        """
        m = self._arc_matrix(k0, u, previous)
        e = np.zeros(len(self.dofs))
        e[k0] = 1.0
        x = previous.copy()
        for _ in range(6):
            r = e - m @ x
            if float(np.max(np.abs(r))) <= 1e-13:
                return x / np.linalg.norm(x), ref, ref_row
            x += ref.solve(r)
        lu = self._arc_lu(k0, m)
        t = lu.solve(e)
        return t / np.linalg.norm(t), lu, previous

    def move(self, k0: int, direction: float) -> tuple[int, int]:
        """Move along C = {h_c = sigma_c, c in A \\ {k0}}, opening (+1) or closing (-1) k0.

        Pseudo-arclength continuation: tangent t from the bordered system
        [G_r; t_prev^T] t = e (so folds of h_k0 along C are crossed), step from
        the ratio test min h_k / (-G_k t) over the approaching candidates
        (network pairs, k0 itself, and network-rattler pairs not yet touching),
        capped so that no disc moves more than ``max_move`` (a tenth of it while
        a rattler is pushed); Newton back onto C on the hyperplane
        t_prev . (u - u_start) = tau. The move ends when a candidate closes (it
        replaces k0 in A; if it is k0 itself, A is unchanged and k0 is a contact
        again), when a rattler jams (it joins A, k0 leaves), or when W reaches a
        minimum along C (k0 stays in A, open, with its gap frozen; force-free discs that
        alone move C there are released).
        Returns (path steps, 1 if it stopped at a minimum).
        """
        opts = self.options
        pair = (int(self.ai[k0]), int(self.aj[k0]))
        g = self.load(self.q)[0]
        e = np.zeros(len(self.ai))
        e[k0] = 1.0
        base = self.network_lu()
        z = base.solve(e)  # G_A^-1 e_k0: the first tangent, and the z of the first step
        t = direction * z
        t /= np.linalg.norm(t)
        row_k0 = self.g_row(self.ai[k0], self.aj[k0])
        ci, cj, ri, rj = self._candidates(with_pair=k0)
        near = self._near
        slope_tol = opts["force_tol"] * self.force_unit
        last = None  # (u_start, normal, tau) of the previous step
        for step in range(1, int(opts["max_path_steps"]) + 1):
            if step == 1:  # the bordered matrix is G_A with one row replaced: no new LU
                lu, lu_row = RowReplaced(base, k0, row_k0, t, z), t
            else:
                t, lu, lu_row = self._tangent_update(k0, self.u, t, lu, lu_row)
            slope = float(g @ t)
            if slope > slope_tol:  # 0 up to round-off at a vanishing force, or a flat C
                if last is None:
                    raise MechanismError(f"moving pair {pair} at q = {self.q:.6g} would raise "
                                         f"the load energy (dW/ds = {slope:.3g})")
                self._stop_at_minimum(k0, *last)
                return step, 1
            v = np.zeros(len(self.u))
            v[self.dofs] = t
            vmax = float(np.max(np.abs(t)))
            ds = opts["max_move"] / vmax
            push_step = 0.1 * opts["max_move"] / vmax
            for pi, pj, touch in ((ci, cj, False), (ri, rj, True)):
                h = geometry.gaps(self.radii, self.u, pi, pj)
                rate = geometry.gap_rates(self.radii, self.u, pi, pj, v)
                closing = rate < 0
                if touch:  # touching rattlers are pushed, not predicted
                    if (closing & (h <= TOUCH_TOL)).any():
                        ds = min(ds, push_step)
                    closing &= h > TOUCH_TOL
                else:
                    closing &= h > 0  # k0 at its start: a closed pair opening
                if closing.any():
                    reach = 1.05 * float(np.min(h[closing] / -rate[closing])) + 1e-15
                    # a rattler ahead limits the step no more than a pushed one does: its
                    # gap, predicted with the rattler fixed, shrinks only geometrically
                    # while it is pushed sideways, which would make steps vanish
                    ds = min(ds, max(reach, push_step) if touch else reach)
            for _ in range(40):  # halve the step until the corrector converges and the
                # first closure in it is located alone
                try:
                    closure = self._predicted_closure(k0, ci, cj, ds, v, t, lu, lu_row)
                except _Overshot:  # another pair closed earlier inside the step
                    ds *= 0.5
                    continue
                if closure is not None:
                    u_new = closure[0]
                    break
                try:
                    u_new = self._arc_point(k0, self.u, t, ds, self.u + ds * v, lu)
                except ConvergenceError:
                    ds *= 0.5
                    continue
                h_new = geometry.gaps(self.radii, u_new, ci, cj)
                if h_new.min(initial=np.inf) < 0.0:
                    try:
                        closure = self._locate_closure(k0, ci, cj, h_new, u_new, t, lu, lu_row)
                    except _Overshot:  # another pair closed earlier inside the step
                        ds *= 0.5
                        continue
                    u_new = closure[0]
                break
            else:
                raise MechanismError(f"moving pair {pair} at q = {self.q:.6g}: the corrector "
                                     f"fails, or two closures stay together, even for steps "
                                     f"of {ds:.2e}")
            tau_new = float(t @ (u_new - self.u)[self.dofs])
            u_start = self.u
            u_reached, tau, trapped = self._push_along(k0, t, tau_new, u_new, ri, rj, lu)
            self.u = u_reached
            last = (u_start, t, tau)
            if trapped >= 0:
                self._recruit(k0, trapped, ri, rj)
                return step, 0
            if closure is not None:
                self.u[self.dofs] = closure[0][self.dofs]
                self._replace_pair(k0, int(closure[1][k0]), int(closure[2][k0]))
                return step, 0
            self._near_pairs()
            if self._near is not near:  # searched again: the candidates change
                ci, cj, ri, rj = self._candidates(with_pair=k0)
                near = self._near
        raise LimitError(f"moving pair {pair} at q = {self.q:.6g}: nothing closed within "
                         f"{opts['max_path_steps']} path steps")

    def _stop_at_minimum(self, k0: int, u0: np.ndarray, normal: np.ndarray,
                         tau_hi: float) -> None:
        """W passed its minimum along C within the last step: go back to it.

        Bisection on the sign of dW/ds over the step's hyperplane parameter;
        rattlers stay where the step left them (the minimum is inside it, where
        they were clear). k0 stays in A with its gap frozen at the minimum; at a fold
        moved by force-free discs alone those become rattlers (:meth:`_release_at_fold`).
        """
        g = self.load(self.q)[0]
        lo, hi = 0.0, tau_hi
        u_lo, u_hi = u0, self.u
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            u_mid = self._arc_point(k0, u0, normal, mid, 0.5 * (u_lo + u_hi))
            t, _ = self._tangent(k0, u_mid, normal)
            if g @ t < 0:
                lo, u_lo = mid, u_mid
            else:
                hi, u_hi = mid, u_mid
            if hi - lo < 1e-13 * max(1.0, tau_hi):
                break
        rattlers_now = self.u.copy()
        self.u = u_lo.copy()
        self.u[self.rattler.repeat(2).nonzero()[0]] = rattlers_now[
            self.rattler.repeat(2).nonzero()[0]]
        gap = float(geometry.gaps(self.radii, self.u, self.ai[k0:k0 + 1], self.aj[k0:k0 + 1])[0])
        self.sigma[k0] = gap if gap > self.options["newton_tol"] else 0.0
        self._release_at_fold(k0, normal)

    def _release_at_fold(self, k0: int, normal: np.ndarray) -> bool:
        """At a minimum of W that is a fold of C moved by force-free discs alone, release them.

        A disc left with fewer than three pairs of A (its third contact left A earlier in
        the cascade) carries no force and only follows its neighbours along C. Where its
        two contacts become collinear, C turns back: the rest of the network reaches an
        extremum there, so W and h_k0 are stationary together and the unit tangent t of C
        moves such discs only (|t| on the other unknowns <= ``FOLD_TOL``). G_A is then
        singular (G_A t = 0) and its forces meaningless. Those discs are rattlers
        (:meth:`_release`, which keeps N_c = 2N' + 2): releasing them removes t from the
        unknowns, and the cascade goes on from the forces of the smaller network. Returns
        True when discs were released.
        """
        loose = rattlers(self.n, self.ai, self.aj) & ~self.rattler
        if not loose.any():
            return False
        t, _ = self._tangent(k0, self.u, normal)
        slaved = np.zeros(2 * self.n + 2, dtype=bool)
        slaved[: 2 * self.n] = loose.repeat(2)
        if float(np.linalg.norm(t[~slaved[self.dofs]])) > FOLD_TOL:
            return False
        self._release()
        return True

    def _predicted_closure(self, k0: int, ci: np.ndarray, cj: np.ndarray, ds: float,
                           v: np.ndarray, t: np.ndarray, lu: Any, lu_row: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The step's closure located from its predictor u + ds v, without the corrector.

        Most steps end with a closure that the ratio test predicted. Then the point of
        C after the step is needed only to see which gaps went negative, and the
        predictor (off C by O(ds^2)) shows the same: :meth:`_locate_closure` starts from
        it and lands on C exactly. Returns None (the caller follows C) when no gap is
        negative at the predictor, when no closure is found from it, or when the one
        found lies beyond the step (t . du > ds). Raises _Overshot as _locate_closure.
        """
        u_pred = self.u + ds * v
        h_pred = geometry.gaps(self.radii, u_pred, ci, cj)
        if not h_pred.min(initial=np.inf) < 0.0:
            return None
        try:
            closure = self._locate_closure(k0, ci, cj, h_pred, u_pred, t, lu, lu_row)
        except _Overshot:
            raise
        except MechanismError:
            return None
        if float(t @ (closure[0] - self.u)[self.dofs]) > ds * (1.0 + 1e-9):
            return None
        return closure

    def _locate_closure(self, k0: int, ci: np.ndarray, cj: np.ndarray, h_new: np.ndarray,
                        u_new: np.ndarray, t: np.ndarray, lu: Any, lu_row: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The first candidate to close in the last step: (u, new A rows i, j).

        For each candidate that went negative, Newton on A \\ {k0} + {k} (square)
        from where the step's chord crosses h_k = 0, else from either end of the
        step; the closure nearest the step start along the
        tangent t comes first. Candidate k0 itself closing leaves A unchanged. ``lu``
        (the step's bordered factorisation, whose row k0 is ``lu_row``) gives each
        square system by a row replacement for the first chord iterations. Raises
        _Overshot when another candidate overlaps the located point by more than
        ``-OVERSHOT_GAP`` (it closed earlier: the caller halves the step), or when k0
        itself, opening from touching at the step's start, is negative again at its end
        (C turned back inside the step), and MechanismError for two closures at once (a second gap
        within that of zero).
        """
        order = np.argsort(h_new)[: max(1, int((h_new < 0.0).sum()))]
        h_start = geometry.gaps(self.radii, self.u, ci[order], cj[order])
        own = (ci[order] == self.ai[k0]) & (cj[order] == self.aj[k0])
        if np.any(own & (h_start <= TOUCH_TOL)):
            v = np.zeros(len(self.u))
            v[self.dofs] = t
            rate = geometry.gap_rates(self.radii, self.u, ci[order][own], cj[order][own], v)
            if float(rate[0]) > 0.0:
                # k0 opening from touching and negative again at the step's end: C turned
                # back inside the step (a fold of h_k0), and k0's closure lies beyond the
                # turn. Newton from the start would return the start itself.
                raise _Overshot
        found = []
        target = self.sigma.copy()
        target[k0] = 0.0
        for c, h0 in zip(order, h_start, strict=True):
            ai, aj = self.ai.copy(), self.aj.copy()
            ai[k0], aj[k0] = ci[c], cj[c]
            row = self.g_row(ci[c], cj[c])
            try:
                swap = RowReplaced(lu, k0, lu_row, row)
            except ConvergenceError:
                swap = None
            # first from where the chord of the step crosses h_c = 0 (Newton then needs
            # about two iterations), then from both ends of the step
            frac = float(np.clip(h0 / (h0 - h_new[c]), 0.0, 1.0)) if h0 > 0 else 0.0
            crossing = self.u.copy()
            crossing[self.dofs] += frac * (u_new - self.u)[self.dofs]
            for start in (crossing, self.u, u_new):
                u = None
                # the chord on the step's factorisation first, plain Newton if it fails
                # or lands behind the step start
                for fac in (swap, None) if swap is not None else (None,):
                    try:
                        u = self.newton(ai, aj, target, start, fac)
                    except ConvergenceError:
                        u = None
                        continue
                    if float(t @ (u - self.u)[self.dofs]) >= -1e-12:
                        break
                if u is None:
                    continue
                travel = float(t @ (u - self.u)[self.dofs])
                if travel < -1e-12:
                    continue  # behind the step start: try the next start
                found.append((travel, c, u, ai, aj))
                break
        if not found:
            raise MechanismError(f"could not locate the closing contact at q = {self.q:.6g}")
        c, u, ai, aj = self._first_closure(found, ci, cj)
        h_all = geometry.gaps(self.radii, u, ci, cj)
        h_all[c] = 0.0
        second = float(h_all.min(initial=0.0))
        if second < OVERSHOT_GAP:
            raise _Overshot(f"a pair closed before the located closure at q = {self.q:.6g} "
                            f"(its gap there {second:.2e})")
        if second < -10 * self.options["newton_tol"]:
            raise MechanismError(f"two contacts closing at once near q = {self.q:.6g} "
                                 f"(second gap {second:.2e})")
        return u, ai, aj

    def _first_closure(self, found: list[tuple[float, int, np.ndarray, np.ndarray, np.ndarray]],
                       ci: np.ndarray, cj: np.ndarray
                       ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """The closure that comes first among ``found`` (travel, candidate, u, A's i, j).

        The smallest travel along the tangent wins. Candidates whose gap is within
        ``newton_tol`` of 0 at that point close there too (a tie, as in a mirror-symmetric
        scene): the first of them in pair order (i, j) is taken (:mod:`granular.ties`),
        and the others are left to the next move (at its point their gaps are within
        the 10 ``newton_tol`` that :meth:`_locate_closure` allows a second closure).
        """
        u = min(found, key=lambda x: x[0])[2]
        cands = np.array([x[1] for x in found])
        h = geometry.gaps(self.radii, u, ci[cands], cj[cands])
        tied = [x for x, hk in zip(found, h, strict=True)
                if abs(hk) <= self.options["newton_tol"]]
        first = min(tied, key=lambda x: (int(ci[x[1]]), int(cj[x[1]])))
        return first[1], first[2], first[3], first[4]

    def _push_along(self, k0: int, t: np.ndarray, tau1: float, u1: np.ndarray,
                    ri: np.ndarray, rj: np.ndarray, lu: Any = None
                    ) -> tuple[np.ndarray, float, int]:
        """Carry the rattlers along the step from the current point to ``u1`` (tau1).

        Tries the whole step first. When the rattlers cannot be cleared, bisects
        the step's hyperplane parameter between the last point that worked (from
        which it goes on, so pushes stay small where they are hard) and the first
        that failed; after each success the failed point is tried again from the
        new, closer start, since a failure from far away may only mean that a push
        was too long. Returns (u, tau reached, trapped): trapped >= 0 names a
        rattler that cannot be cleared even by a further move of ``TRAP_TOL``,
        i.e. it is jammed there (the recruit's Newton then closes its contacts).

        The tries stop at the linear programs of the joint pushes (``exact=False``
        in :meth:`~granular.drivers.obstacles.Pusher.push`: a jammed chain fails there
        at once, where the exact push would run SLSQP to no avail). Only the failure
        that ends the bisection is confirmed by the exact push; if that clears (a chain
        that buckles sideways, which the linearisation cannot see), the bisection goes
        on with exact pushes.
        """
        pusher = self._rattler_pusher(ri, rj)
        exact = False
        u0 = self.u
        u_cur, tau_cur, failed = self.u, 0.0, None
        target, guess = tau1, u1
        u_failed = u1  # the point of C at ``failed`` (at tau1 while nothing failed)
        for _ in range(MAX_PUSH_TRIES):
            if guess is None:  # start Newton on the chord of C across the bracket: once the
                # bracket is short the chord is on C to within newton_tol, and Newton stops
                hi, u_hi = (failed, u_failed) if failed is not None else (tau1, u1)
                chord = u_cur + (target - tau_cur) / (hi - tau_cur) * (u_hi - u_cur)
                try:
                    guess = self._arc_point(k0, u0, t, target, chord, lu)
                except ConvergenceError:  # the step's LU overshot here: plain Newton
                    guess = self._arc_point(k0, u0, t, target, chord)
            u_try = u_cur.copy()
            u_try[self.dofs] = guess[self.dofs]
            point, guess = guess, None
            pushed, trapped = pusher.push(u_try, exact)
            if trapped >= 0 and not exact and abs(target - tau_cur) <= TRAP_TOL:
                exact = True  # the end of the bisection: confirmed by the exact push
                pushed, trapped = pusher.push(u_try, exact)
            if trapped < 0:
                u_cur, tau_cur = pushed, target
                if tau_cur == tau1:
                    return u_cur, tau_cur, -1
                if failed is None or target == failed:
                    failed, target = None, tau1  # the failure was a long push: go on
                    guess = u1
                else:
                    target, guess = failed, u_failed  # try the failed point from closer
                continue
            failed, u_failed = target, point
            if abs(failed - tau_cur) <= TRAP_TOL:
                return u_cur, tau_cur, trapped
            target = 0.5 * (tau_cur + failed)
        raise MechanismError(f"locating a jammed rattler at q = {self.q:.6g} took more than "
                             f"{MAX_PUSH_TRIES} tries (step {tau1:.3g}, reached {tau_cur:.3g})")

    def _recruit(self, k0: int, trapped: int, ri: np.ndarray, rj: np.ndarray) -> None:
        """Rattler ``trapped`` is jammed at the current point: it joins A, k0 leaves.

        It becomes a network disc (two more unknowns) with the three contacts
        that jam it, which with A \\ {k0} is square again; Newton closes them
        exactly. A cluster of k rattlers jammed together joins with its 2k + 1
        contacts.
        """
        discs, touching = trapped_cluster(self.radii, self.u, self.rattler, ri, rj, trapped,
                                          RECRUIT_TOL)
        partner = np.where(ri[touching] == trapped, rj[touching], ri[touching])
        alone = touching[((ri[touching] == trapped) | (rj[touching] == trapped))
                         & ((partner < 0) | ~self.rattler[np.maximum(partner, 0)])]
        if len(alone) == 3:  # caged by network bodies only: it joins alone
            discs, touching = np.array([trapped]), alone
        if len(touching) != 2 * len(discs) + 1:
            discs, touching = self._jammed_subset(trapped, discs, touching, ri, rj)
        if len(touching) != 2 * len(discs) + 1:
            raise MechanismError(f"rattlers {discs.tolist()} trapped with {len(touching)} "
                                 f"contacts (need {2 * len(discs) + 1}) at q = {self.q:.6g}")
        keep = np.ones(len(self.ai), dtype=bool)
        keep[k0] = False
        rattler = self.rattler.copy()
        rattler[discs] = False
        ai = np.concatenate([self.ai[keep], ri[touching]])
        aj = np.concatenate([self.aj[keep], rj[touching]])
        sigma = np.concatenate([self.sigma[keep], np.zeros(len(touching))])
        self._set_network(ai, aj, rattler, sigma)
        self.newton(self.ai, self.aj, self.sigma)

    def _jammed_subset(self, seed: int, discs: np.ndarray, touching: np.ndarray,
                       ri: np.ndarray, rj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Smallest set S of touching rattlers with ``seed`` that is jammed on its own.

        S is jammed when its 2|S| unknowns meet 2|S| + 1 contacts with the
        network, the walls or each other (contacts with rattlers outside S do
        not hold it, since those can still move). Returns (S, its contacts), or
        the inputs unchanged when no subset qualifies.
        """
        others = [int(d) for d in discs if d != seed]
        for size in range(0, min(len(others), 6) + 1):
            for extra in combinations(others, size):
                members = np.array(sorted((seed, *extra)))
                partner_ok = []
                for k in touching:
                    a, b = int(ri[k]), int(rj[k])
                    inside_a, inside_b = a in members, b in members
                    fixed_a = not self.rattler[a]
                    fixed_b = b < 0 or not self.rattler[b]
                    partner_ok.append((inside_a and (inside_b or fixed_b))
                                      or (inside_b and fixed_a))
                rows = touching[np.array(partner_ok, dtype=bool)]
                if len(rows) == 2 * len(members) + 1:
                    return members, rows
        return discs, touching

    def _release(self) -> None:
        """Discs left with fewer than three contacts in A become rattlers again
        (iteratively, as in :func:`granular.statics.rattlers`), with their pairs."""
        loose = rattlers(self.n, self.ai, self.aj) & ~self.rattler
        if not loose.any():
            return
        keep = ~loose[self.ai] & ((self.aj < 0) | ~loose[np.maximum(self.aj, 0)])
        self._set_network(self.ai[keep], self.aj[keep], self.rattler | loose, self.sigma[keep])
        if len(self.ai) != len(self.dofs):
            raise MechanismError(f"releasing rattlers {np.flatnonzero(loose).tolist()} left "
                                 f"{len(self.ai)} contacts for {len(self.dofs)} unknowns at "
                                 f"q = {self.q:.6g}")

    # ------------------------------------------------------------------ snapshots
    def state(self) -> DriverState:
        """Configuration, the contacts of A and their forces at the current q."""
        return DriverState(self.u.copy(), self.ai.copy(), self.aj.copy(), self.forces_at(self.q),
                           self.q)

    def checkpoint(self) -> dict[str, np.ndarray]:
        """u, A, rattlers and q: everything the next step depends on (and ``moves_done``,
        for progress reports). Taken at an
        :class:`~granular.drivers.base.InFlight`, also the rearrangement in progress
        (``cascade_*``) and the pair search it uses (``near_*``)."""
        out = {"u": self.u.copy(), "ai": self.ai.copy(), "aj": self.aj.copy(),
               "rattler": self.rattler.copy(), "sigma": self.sigma.copy(),
               "q": np.array(self.q), "moves_done": np.array(self.moves_done)}
        if self._cascade is not None:
            out.update(self._cascade.to_arrays())
            if self._near is not None:
                out.update({"near_u": self._near[0].copy(), "near_i": self._near[1].copy(),
                            "near_j": self._near[2].copy()})
        return out

    def restore(self, data: dict[str, np.ndarray]) -> None:
        """Inverse of :meth:`checkpoint`."""
        self.u = np.array(data["u"], dtype=np.float64)
        self.q = float(np.asarray(data["q"]))
        self.moves_done = int(np.asarray(data.get("moves_done", 0)))  # absent before 2026-12-13
        self._set_network(np.asarray(data["ai"]), np.asarray(data["aj"]),
                          np.asarray(data["rattler"], dtype=bool), np.asarray(data["sigma"]))
        self._lu_key = None
        self._cascade = Cascade.from_arrays(data) if "cascade_counts" in data else None
        self._near = None
        if self._cascade is not None and "near_u" in data:
            self._near = (np.array(data["near_u"], dtype=np.float64),
                          np.array(data["near_i"], dtype=np.int64),
                          np.array(data["near_j"], dtype=np.int64))
