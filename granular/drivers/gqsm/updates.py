"""Factors of G_A updated across the moves of a cascade (docs/performance.md, "The cost
of one move").

A move changes G_A in two ways: every row moves with the discs, and one row (the pair
that opened) is replaced by another (the pair that closed). :class:`SwapChain` keeps the
KLU factors of the network A0 that began a chain and serves the networks A that follow
from them: the matrix G_A0(u) of A0's pairs at the current u has A0's pattern, so KLU
refactorises it with the pivot order it already has (no ordering, no pivot search); the
pairs swapped since A0 enter as a Woodbury correction (:class:`Swapped`). After
:data:`SwapChain.MAX_SWAPS` swaps, on new unknowns, or after the ordering is forgotten
(every event start and checkpoint, :meth:`~granular.drivers.gqsm.linalg.KeptOrdering.forget`),
G_A is factorised afresh and begins a new chain. The first solve of each kind on updated
factors is checked by its residual; one that misses :data:`RESIDUAL_TOL` is redone on
fresh factors, which then serve that G_A.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import scipy.sparse as sp

from granular import geometry
from granular.drivers.gqsm.linalg import KeptOrdering, KluLU

#: Largest residual |b - M x|_inf of a solve on updated factors, relative to
#: |M|_inf |x|_inf + |b|_inf, before the solve is redone on fresh factors of G_A.
RESIDUAL_TOL = 1e-12


class Swapped:
    """Solves with M = B + E W^T: the matrix B of ``base`` (its KLU factors) with the rows
    ``rows`` replaced, W[:, c] = new row c - old row c, E = [e_rows].

    Woodbury: M^-1 b = y - Z C^-1 (W^T y) with y = B^-1 b, Z = B^-1 E, C = I + W^T Z,
    and M^-T g = v - V C^-T v[rows] with v = B^-T g, V = B^-T W (C^T = I + V[rows]). Z
    and V cost one solve per swapped row each, made on first use. ``order`` maps the rows
    of M to those of G_A (M = G_A[order]); ``rows_b`` and ``cols_b`` are B as CSR and as
    the CSR of B^T (for the residual checks).
    """

    def __init__(self, base: KluLU, rows_b: sp.csr_matrix, cols_b: sp.csr_matrix,
                 rows: np.ndarray, w: np.ndarray, order: np.ndarray):
        self.base, self.rows_b, self.cols_b = base, rows_b, cols_b
        self.rows, self.w, self.order = rows, w, order
        self.z: np.ndarray | None = None  # B^-1 E
        self.v: np.ndarray | None = None  # B^-T W
        self.inv: dict[str, np.ndarray] = {}  # C^-1 ('N') and C^-T ('T')
        row_sums = np.add.reduceat(np.abs(rows_b.data), rows_b.indptr[:-1])
        self.scale = float(row_sums.max()) + float(np.abs(w).sum(axis=0).max(initial=0.0))

    def _apply(self, x: np.ndarray, trans: str) -> np.ndarray:
        """M x (trans 'N') or M^T x."""
        if trans == "T":
            return self.cols_b @ x + self.w @ x[self.rows]
        out = self.rows_b @ x
        out[self.rows] += self.w.T @ x
        return out

    def _solve_m(self, b: np.ndarray, trans: str) -> np.ndarray:
        """x with M x = b or M^T x = b, by Woodbury on the base factors."""
        m = len(self.rows)
        if trans == "T":
            if self.v is None:
                self.v = self.base.solve(self.w, "T")
                self.inv["T"] = np.linalg.inv(np.eye(m) + self.v[self.rows])
            v = self.base.solve(b, "T")
            return v - self.v @ (self.inv["T"] @ v[self.rows])
        if self.z is None:
            e = np.zeros((len(b), m))
            e[self.rows, np.arange(m)] = 1.0
            self.z = self.base.solve(e)
            self.inv["N"] = np.linalg.inv(np.eye(m) + self.w.T @ self.z)
        y = self.base.solve(b)
        return y - self.z @ (self.inv["N"] @ (self.w.T @ y))

    def solve(self, b: np.ndarray, trans: str = "N", check: bool = True) -> np.ndarray | None:
        """x with G_A x = b (trans 'N') or G_A^T x = b ('T'), b one vector; with ``check``,
        None when the residual misses :data:`RESIDUAL_TOL`."""
        if trans == "T":  # G_A^T f = M^T f[order]: solve for y = f[order]
            rhs = b
            sol = self._solve_m(b, "T")
            x = np.empty_like(sol)
            x[self.order] = sol
        else:  # G_A x = b is M x = b[order]
            rhs = b[self.order]
            x = sol = self._solve_m(rhs, "N")
        if not check:
            return x
        err = np.abs(self._apply(sol, trans) - rhs).max()
        size = self.scale * np.abs(sol).max() + np.abs(rhs).max()
        return x if err <= RESIDUAL_TOL * size else None


class ChainLU:
    """The LU of one G_A handed out by :class:`SwapChain`: solves on its updated factors,
    the first one of each kind (with G_A and with G_A^T) checked by its residual; where a
    check fails, this G_A is factorised afresh (``fresh()``, once) and solved on that. A
    solve after the chain moved on to another G_A raises (its factors are gone)."""

    def __init__(self, chain: SwapChain, swapped: Swapped, fresh: Callable[[], KluLU]):
        self.chain, self.swapped, self._fresh = chain, swapped, fresh
        self.version = chain.version
        self.lu: KluLU | None = None
        self.checked: set[str] = set()

    def solve(self, b: np.ndarray, trans: str = "N") -> np.ndarray:
        """x with G_A x = b (trans 'N') or G_A^T x = b (trans 'T'); b (n,) or (n, k)."""
        if self.lu is None:
            if self.chain.version != self.version:
                raise RuntimeError("these factors were refactorised for another G_A")
            b = np.asarray(b, dtype=float)
            if b.ndim == 2:
                return np.stack([self.solve(c, trans) for c in b.T], axis=1) \
                    if b.shape[1] else b.copy()
            x = self.swapped.solve(b, trans, check=trans not in self.checked)
            if x is not None:
                self.checked.add(trans)
                return x
            self.lu = self._fresh()
            self.chain.misses += 1
        return self.lu.solve(b, trans)


class KeptPattern:
    """The CSR and CSC data of G_A0(u) for the fixed pairs of A0, gathered from G's entry
    values (:func:`granular.geometry.rigidity_values`) without assembling a matrix.

    :func:`granular.geometry.rigidity_matrix` keeps slot s of row r of the (m, w) entry
    arrays where its column is >= 0, in row-major order, so its CSR data is
    ``values.ravel()[csr]`` with ``csr`` = flatnonzero(columns.ravel() >= 0), and the CSC
    data of the same matrix (KLU's order) ``values.ravel()[csr[to_csc]]``, ``to_csc`` the
    CSR position of each CSC entry. ``g`` is that CSR matrix and ``cols`` its columns.
    """

    def __init__(self, g: sp.csr_matrix, cols: np.ndarray):
        self.indices, self.indptr, self.shape = g.indices, g.indptr, g.shape
        self.csr = np.flatnonzero(cols.ravel() >= 0)
        position = sp.csr_matrix((np.arange(g.nnz, dtype=float), g.indices, g.indptr),
                                 shape=g.shape)
        self.csc = self.csr[position.tocsc().data.astype(np.int64)]

    def data(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(CSR data, CSC data) of the matrix whose entry values are ``values`` (m, w)."""
        flat = values.ravel()
        return flat[self.csr], flat[self.csc]

    def rows(self, data: np.ndarray) -> sp.csr_matrix:
        """The CSR matrix of this pattern with the CSR data ``data``."""
        return sp.csr_matrix((data, self.indices, self.indptr), shape=self.shape)


class SwapChain:
    """LUs of G_A for the networks of a cascade, from the factors of the network that
    began the chain (module docstring). ``factorise`` (a
    :class:`~granular.drivers.gqsm.linalg.KeptOrdering`) makes the fresh ones; its
    :meth:`~granular.drivers.gqsm.linalg.KeptOrdering.forget` ends the chain."""

    #: Pairs swapped since the chain began beyond which G_A is factorised afresh: each
    #: swap adds two solves per refactorisation (Z and V of :class:`Swapped`), one
    #: refactorisation costs a fifth (N = 1024) to a half (N = 4900) of a fresh
    #: factorisation (benchmarks/gqsm/linear_algebra.py); 6 or 10 measure the same.
    MAX_SWAPS = 3

    def __init__(self, factorise: KeptOrdering):
        self.factorise = factorise
        self.base: KluLU | None = None
        self.generation = -1
        self.keys0 = np.zeros(0, dtype=np.int64)
        self.pairs0: tuple[Any, ...] = ()
        self.pattern: KeptPattern | None = None  # G_A0's CSR and CSC data orders
        self.version = 0
        self.refactors = self.fresh = self.misses = 0

    def __call__(self, keys: np.ndarray, pairs: tuple[Any, ...],
                 entries_of: Callable[..., tuple[np.ndarray, np.ndarray, int]],
                 values_of: Callable[..., np.ndarray],
                 row_of: Callable[..., np.ndarray]) -> Any:
        """An LU-like object (``solve(b, trans)``) of G_A for the network whose sorted
        pair keys are ``keys`` and whose pair arrays are ``pairs`` = (i, j, shift);
        ``entries_of(i, j, shift)`` gives the entries of such rows of the rigidity matrix
        at the current u (:func:`granular.geometry.rigidity_entries`), ``values_of`` their
        values alone (:func:`granular.geometry.rigidity_values`), ``row_of(i, j, shift)``
        one row, dense."""
        self.version += 1
        if self.base is not None and self.generation == self.factorise.generation \
                and len(keys) == len(self.keys0):
            position = np.searchsorted(keys, self.keys0)  # where each pair of A0 sits in A
            kept = keys[np.minimum(position, len(keys) - 1)] == self.keys0
            gone = np.flatnonzero(~kept)
            if len(gone) <= self.MAX_SWAPS:
                updated = self._updated(keys, pairs, position, kept, entries_of, values_of,
                                        row_of)
                if updated is not None:
                    return updated
        return self._begin(keys, pairs, entries_of)

    def _begin(self, keys: np.ndarray, pairs: tuple[Any, ...],
               entries_of: Callable[..., tuple[np.ndarray, np.ndarray, int]]) -> KluLU:
        """Fresh factors of G_A, which begin a new chain."""
        cols, vals, ncol = entries_of(*pairs)
        g = geometry.rigidity_csr(cols, vals, ncol)
        self.base = self.factorise(g)
        self.generation = self.factorise.generation
        self.keys0, self.pairs0 = keys.copy(), tuple(
            None if p is None else p.copy() for p in pairs)
        self.pattern = KeptPattern(g, cols)
        self.fresh += 1
        return self.base

    def _updated(self, keys: np.ndarray, pairs: tuple[Any, ...], position: np.ndarray,
                 kept: np.ndarray, entries_of: Callable[..., tuple[np.ndarray, np.ndarray, int]],
                 values_of: Callable[..., np.ndarray],
                 row_of: Callable[..., np.ndarray]) -> ChainLU | None:
        """G_A from the chain's factors, refactorised at the current u; None when the
        refactorisation fails. ``position``: where each pair of A0 sits (or would sit) in
        A's sorted keys ``keys``; ``kept``: which of them are still in A."""
        data_rows, data = self.pattern.data(values_of(*self.pairs0))
        if not self.base.refactor(data):
            return None
        self.refactors += 1
        g0 = self.pattern.rows(data_rows)
        cols_b = sp.csr_matrix((data, self.base.indices, self.base.indptr), shape=g0.shape)
        gone = np.flatnonzero(~kept)
        fresh = np.ones(len(keys), dtype=bool)  # the pairs of A not in A0
        fresh[position[kept]] = False
        new = np.flatnonzero(fresh)
        # M = G_A0(u) with the rows of the pairs gone replaced by the new pairs (in key
        # order): the rows of M are those of G_A in the order `order`
        order = np.empty(len(keys), dtype=np.int64)
        order[kept] = position[kept]
        order[gone] = new
        i, j, shift = pairs
        w = np.zeros((len(keys), len(gone)))
        for c, (r, k) in enumerate(zip(gone.tolist(), new.tolist(), strict=True)):
            w[:, c] = row_of(i[k], j[k], None if shift is None else shift[k])
            w[g0.indices[g0.indptr[r]:g0.indptr[r + 1]], c] -= g0.data[
                g0.indptr[r]:g0.indptr[r + 1]]
        swapped = Swapped(self.base, g0, cols_b, gone, w, order)
        return ChainLU(self, swapped,
                       lambda: self.factorise(geometry.rigidity_csr(*entries_of(*pairs))))
