"""The linear algebra of G_A in GQSM (docs/gqsm.md): sparse LUs, solves and refinement.

G_A is the rigidity matrix of the network A on its unknowns (square: n' = 2N' + 2
pairs for as many unknowns). The forces solve G_A^T f = g(q), a tangent of the
mechanism of pair k solves a bordered G_A t = e_k, and Newton on h_A(u) = sigma uses
G_A as Jacobian. Here: KLU factorisations (:class:`KluLU`) with an ordering kept across
a cascade (:class:`KeptOrdering`), a row replacement by Sherman-Morrison
(:class:`RowReplaced`), chord Newton (:func:`chord_newton`), iterative refinement
(:func:`refined_solve`), and :class:`NetworkAlgebra`, the part of the driver that
assembles G_A and caches its LU.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
from nbklu import KLUException, KLUSolver32Real

from granular import geometry
from granular.drivers.gqsm.failures import MechanismError
from granular.drivers.gqsm.pairs import pair_keys
from granular.errors import ConvergenceError

#: KLU's pivot tolerance: 1 takes the largest entry of each column (partial pivoting, as
#: SuperLU does by default). KLU's own default, 0.001, prefers the diagonal and leaves
#: residuals about 1000 times larger on G_A (benchmarks/gqsm/linear_algebra.py).
KLU_PIVOT_TOL = 1.0

#: KLU's COLAMD ordering (``Common.ordering``; 0 is AMD on A + A^T, which fills G_A
#: about twice as much).
KLU_COLAMD = 1


class KluLU:
    """KLU factors of the square sparse matrix ``m``: solves with m and m^T.

    KLU (SuiteSparse) permutes m to block triangular form and orders each block by
    COLAMD, or takes the row and column orders ``order`` = (P, Q) of an earlier
    factorisation (:meth:`order`), which skips the ordering; the numeric factorisation
    pivots by columns (:data:`KLU_PIVOT_TOL`). It calls no BLAS, so its round-off does not
    depend on the BLAS kernels a CPU selects. Raises RuntimeError when m is singular.
    """

    def __init__(self, m: sp.spmatrix, order: tuple[np.ndarray, np.ndarray] | None = None):
        m = sp.csc_matrix(m)
        if m.shape[0] != m.shape[1]:
            raise ValueError(f"KLU factorises square matrices, not {m.shape}")
        if not m.has_sorted_indices:
            m.sort_indices()
        n = m.shape[0]
        klu = KLUSolver32Real(singular_as_error=True)
        klu.common.tol = KLU_PIVOT_TOL
        klu.common.ordering = KLU_COLAMD
        indptr, indices = m.indptr.astype(np.int32), m.indices.astype(np.int32)
        try:
            if order is None:
                klu.analyze(n, indptr, indices)
            else:
                klu.analyze_given(n, indptr, indices, order[0], order[1])
            klu.factor(m.data)
        except KLUException as exc:  # its factors are left to KLU (freeing them fails)
            raise RuntimeError(f"KLU could not factorise the matrix ({type(exc).__name__})"
                               ) from None
        self.klu, self.indptr, self.indices, self.shape = klu, indptr, indices, m.shape
        self.nnz = int(klu.numeric.lnz + klu.numeric.unz)

    def close(self) -> None:
        """Free KLU's factors (KLU allocates them outside Python, so a factorisation that
        is not freed stays in memory: a few MB each at N = 1000-5000). Called when the
        object is collected; these factors are unusable after it."""
        klu = self.__dict__.pop("klu", None)
        if klu is not None:
            klu.close()

    def __del__(self) -> None:
        self.close()

    def refactor(self, data: np.ndarray) -> bool:
        """Factorise in place the matrix of the same pattern with entries ``data`` (CSC
        order), with the pivot order of these factors; False (the factors then unusable)
        when a pivot vanishes."""
        try:
            self.klu.refactor(data)
        except KLUException:
            return False
        return True

    def solve(self, b: np.ndarray, trans: str = "N") -> np.ndarray:
        """x with m x = b (trans 'N') or m^T x = b (trans 'T'); b (n,) or (n, k)."""
        b = np.asarray(b, dtype=float)
        if b.ndim == 2 and b.shape[1] == 0:
            return b.copy()
        rows = np.ascontiguousarray(b.T) if b.ndim == 2 else b  # KLU: a batch as rows
        x = self.klu.tsolve(rows) if trans == "T" else self.klu.solve(rows)
        return x.T if b.ndim == 2 else x

    def order(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, Q), the row and column orders of these factors, for a later factorisation."""
        parts = self.klu.extract()
        return parts["P"].astype(np.int32), parts["Q"].astype(np.int32)


def sparse_lu(m: sp.spmatrix) -> KluLU:
    """Sparse LU (:class:`KluLU`) of the square sparse matrix m, ordered afresh."""
    return KluLU(m)


class KeptOrdering:
    """Sparse LUs of a sequence of square matrices on the same unknowns, with one
    ordering kept across them.

    KLU's ordering (block triangular form, COLAMD) costs about as much as the numeric
    factorisation of G_A (four entries per row; benchmarks/gqsm/linear_algebra.py).
    Successive matrices of a GQSM cascade differ by a row or two and by the motion, so
    the row and column orders of one factorisation serve the next ones (the numeric
    factorisation still pivots). The order is computed again when the fill grows past
    ``REFILL`` times the fill it was made for, after :meth:`forget`, or when the number
    of unknowns changes.
    """

    #: Fill growth (entries of L and U over those of the factorisation that made the
    #: order) beyond which the order is computed again.
    REFILL = 1.2

    def __init__(self) -> None:
        self.kept: tuple[np.ndarray, np.ndarray] | None = None  # (P, Q)
        self.fill = 0
        self.generation = 0  # counts the calls of forget()

    def __call__(self, m: sp.spmatrix) -> KluLU:
        """LU (:class:`KluLU`) of the square sparse matrix ``m``."""
        if self.kept is None or len(self.kept[1]) != m.shape[1]:
            lu = KluLU(m)
            self.kept, self.fill = lu.order(), lu.nnz
            return lu
        lu = KluLU(m, self.kept)
        if lu.nnz > self.REFILL * self.fill:
            self.kept = None  # stale: a fresh ordering next time
        return lu

    def forget(self) -> None:
        """Drop the kept order (the unknowns changed, or a new event starts)."""
        self.kept = None
        self.generation += 1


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


def refined_solve(m: sp.spmatrix, ref: Any, b: np.ndarray, x0: np.ndarray, tol: float = 1e-13,
                  iterations: int = 6) -> np.ndarray | None:
    """x with |b - m x|_inf <= ``tol`` by iterative refinement on ``ref``, else None.

    From x = x0, x += ref^-1 (b - m x) at most ``iterations`` times; ``ref`` (anything
    with ``solve``) factorises a matrix near m (the same one at an earlier point).
    """
    x = x0.copy()
    for _ in range(iterations):
        r = b - m @ x
        if float(np.max(np.abs(r))) <= tol:
            return x
        x += ref.solve(r)
    return None


class NetworkAlgebra:
    """G_A of the driver's network, its cached LU, the forces and Newton onto h_A = sigma.

    A part of :class:`~granular.drivers.gqsm.GQSMDriver`: it reads the driver's state
    (``radii``, ``u``, ``ai``, ``aj``, ``ash``, ``dofs``, ``_columns``, ``loading``, ``q``,
    ``options``) and keeps the LU of G_A in ``_lu`` under the key ``_lu_key``, made by the
    driver's :class:`KeptOrdering` ``_factorise``.
    """

    def g_matrix(self, i: np.ndarray, j: np.ndarray, u: np.ndarray | None = None,
                 shift: np.ndarray | None = None) -> sp.csr_matrix:
        """G restricted to the network unknowns, rows (i, j) (image shifts ``shift`` in a
        periodic cell), at u (default current); CSR."""
        u = self.u if u is None else u
        return geometry.rigidity_matrix(self.radii, u, i, j, self._columns, shift=shift)

    def g_row(self, i: int, j: int, shift: np.ndarray | None = None) -> np.ndarray:
        """Row (i, j) (image ``shift`` (2,) in a periodic cell) of G on the network
        unknowns at the current u, dense."""
        return geometry.rigidity_row(self.radii, self.u, i, j, self._columns, len(self.dofs),
                                     shift=shift)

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
        key = (self.ai.tobytes(), self.aj.tobytes(), self.u.tobytes(), self.dofs.tobytes(),
               b"" if self.ash is None else self.ash.tobytes())
        if self._lu_key != key:
            try:
                self._lu = self.chain_lu(self.ai, self.aj, self.ash, self._keys())
            except RuntimeError as exc:
                raise MechanismError(f"the rigidity matrix of the network is singular at "
                                     f"q = {self.q:.6g} ({exc})") from None
            self._lu_key = key
        return self._lu

    def chain_lu(self, i: np.ndarray, j: np.ndarray, shift: np.ndarray | None = None,
                 keys: np.ndarray | None = None) -> Any:
        """The LU of G for the network (i, j, shift), sorted by pair, at the current u, from
        the driver's :class:`~granular.drivers.gqsm.updates.SwapChain` (``_chain``):
        refactorised factors of the chain's first network, or fresh ones. ``keys``: the
        pairs' keys, when the caller has them."""
        return self._chain(
            pair_keys(self.n, i, j, shift) if keys is None else keys, (i, j, shift),
            lambda a, b, s: geometry.rigidity_entries(self.radii, self.u, a, b, self._columns, s),
            lambda a, b, s: geometry.rigidity_values(self.u, a, b, s), self.g_row)

    def forces_at(self, q: float) -> np.ndarray:
        """Forces of the current network solving G_A^T f = g(q)."""
        return self.network_lu().solve(self.load(q)[0], trans="T")

    def newton(self, i: np.ndarray, j: np.ndarray, target: np.ndarray | None = None,
               u: np.ndarray | None = None, lu: Any = None,
               shift: np.ndarray | None = None,
               gaps: geometry.PairGaps | None = None) -> np.ndarray:
        """Solve h_(i,j)(u) = target (default 0) over the network unknowns.

        Square Newton with sparse LU; raises ConvergenceError when it does not
        reach ``newton_tol``. With ``lu`` (a factorisation of G at a nearby
        point) the first iterations reuse it (chord method) while they contract.
        Returns the new configuration (and stores it in ``self.u`` when ``u`` is
        None). ``shift``: the image shifts of the pairs in a periodic cell; ``gaps``: their
        :class:`~granular.geometry.PairGaps`, when the caller has it.
        """
        store = u is None
        target = np.zeros(len(i)) if target is None else target
        gaps = geometry.PairGaps(self.radii, i, j, shift) if gaps is None else gaps
        u = chord_newton(lambda x: gaps(x) - target,
                         lambda x: self.g_matrix(i, j, x, shift), self.u if u is None else u,
                         self.dofs, self.options["newton_tol"], lu, factorise=self._factorise)
        if store:
            self.u = u
        return u
