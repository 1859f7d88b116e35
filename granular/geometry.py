"""Gaps, contact pairs and the rigidity matrix G (docs/physics.md, "The system" and "The
periodic cell").

The configuration is u = (x_1, y_1, ..., x_N, y_N, L1, L2), n = 2N + 2 entries.
A pair is (i, j): two discs when j >= 0, disc i and wall w when j = -w, with
walls numbered as in the paper: 1 at x = L1, 2 at y = L2 (both mobile),
3 at x = 0, 4 at y = 0 (fixed). All lengths in units of the largest diameter.

In a periodic cell there are no walls and L1, L2 are the cell lengths. A pair is then
(i, j, shift): disc i and the image of disc j shifted by ``shift = (n1, n2)`` cells,
at r_j + (n1 L1, n2 L2). The functions below take ``shift`` ((m, 2) integers) for a
periodic scene and ``shift=None`` (the default) for the walled box, whose arithmetic
is the same as without the argument.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

#: Wall codes in the second column of a pair.
WALL_X_HI, WALL_Y_HI, WALL_X_LO, WALL_Y_LO = -1, -2, -3, -4

_finders: dict[tuple[int, bool], tuple[int, object]] = {}  # (slots, periodic) -> (epoch, finder)
_compiled = None  # granular.compiled_gaps, imported by the first PairGaps


def find_pairs(radii: np.ndarray, positions: np.ndarray, lengths: np.ndarray,
               margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Every disc-disc and disc-wall pair with gap below ``margin`` (Taichi cell list).

    Returns (i, j) int64 arrays sorted by (i, j); see the module docstring for codes.
    """
    return _finder(len(radii), False).find(radii, positions, lengths, margin)


def find_contact_pairs(radii: np.ndarray, positions: np.ndarray, lengths: np.ndarray,
                       margin: float, periodic: bool
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(i, j, shift) of the pairs with gap below ``margin``: :func:`find_periodic_pairs`
    in a periodic cell, :func:`find_pairs` between walls (shift None)."""
    if periodic:
        return find_periodic_pairs(radii, positions, lengths, margin)
    i, j = find_pairs(radii, positions, lengths, margin)
    return i, j, None


def find_periodic_pairs(radii: np.ndarray, positions: np.ndarray, lengths: np.ndarray,
                        margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every (disc, image of a disc) pair of a periodic cell with gap below ``margin``.

    Returns (i, j, shift): int64 arrays (m,), (m,), (m, 2) sorted by (i, j, n1, n2), with
    h = |r_j + (n1 L1, n2 L2) - r_i| - R_i - R_j < margin for the ``positions`` given
    (they need not lie in the cell: they are wrapped for the search and the shifts
    refer back to them). Each contact appears once: i < j, or i = j (a disc and its own
    image, only in a cell shorter than a diameter plus ``margin``) with (n1, n2) > (0, 0)
    in lexicographic order. Every image within reach is listed, so in a cell shorter
    than twice the reach a pair can appear with two shifts; in a larger cell only the
    minimum image is within reach. The search is the cell list of
    :class:`granular.kernels.cells.PairFinder` with the periodic neighbour cells.
    """
    from granular.boundary import wrap

    wrapped, image = wrap(positions, lengths)
    i, j, shift = _finder(len(radii), True).find(radii, wrapped, lengths, margin)
    if not image.any():  # positions in the cell already (a Packing's): sorted as wanted
        return i, j, shift
    shift = shift + image[i] - image[j]  # r = w + image L: d = w_j - w_i + (s + a_i - a_j) L
    key = np.lexsort((shift[:, 1], shift[:, 0], j, i))
    return i[key], j[key], shift[key]


def _finder(n: int, periodic: bool):
    """The cached :class:`~granular.kernels.cells.PairFinder` of the size class of ``n``
    discs, resized to ``n`` (one finder, and one compilation of its kernels, per class)."""
    from granular import kernels
    from granular.kernels.cells import PairFinder
    from granular.kernels.md.parameters import disc_slots

    kernels.ensure_init()
    key = (disc_slots(n), periodic)
    cached = _finders.get(key)
    if cached is None or cached[0] != kernels.epoch():  # none yet, or Taichi was reset
        cached = _finders[key] = (kernels.epoch(), PairFinder(n, periodic=periodic))
    cached[1].resize(n)
    return cached[1]


def split(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(positions (N, 2), lengths (2,)) views of the configuration vector u."""
    return u[:-2].reshape(-1, 2), u[-2:]


def gaps(radii: np.ndarray, u: np.ndarray, i: np.ndarray, j: np.ndarray,
         shift: np.ndarray | None = None) -> np.ndarray:
    """Gaps h of pairs (i, j) at configuration u.

    h_ij = |r_i - r_j| - R_i - R_j; walls: L1 - x_i - R_i (1), L2 - y_i - R_i (2),
    x_i - R_i (3), y_i - R_i (4). h < 0 is an overlap. Periodic cell (``shift`` given):
    h_ij = |r_j + (n1 L1, n2 L2) - r_i| - R_i - R_j.
    """
    pos, lengths = split(u)
    if shift is not None:
        d = branch_vectors(u, i, j, shift)
        return np.hypot(d[:, 0], d[:, 1]) - np.take(radii, i) - np.take(radii, j)
    disc = j >= 0
    if disc.all():
        return _disc_gaps(radii, pos, i, j)
    h = np.empty(len(i))
    rows = np.flatnonzero(disc)
    h[rows] = _disc_gaps(radii, pos, i[rows], j[rows])
    wall = np.flatnonzero(~disc)
    iw, w = i[wall], -j[wall]
    axis = (w - 1) % 2  # walls 1, 3 bound x; 2, 4 bound y
    x = pos[iw, axis]
    h[wall] = np.where(w <= 2, lengths[axis] - x, x) - radii[iw]
    return h


class PairGaps:
    """:func:`gaps` and :func:`gap_rates` of one fixed pair list (i, j), compiled.

    Newton evaluates the gaps of the same pairs at many configurations, and a path step
    the gaps and rates of its candidates. Each call is one loop over the pairs
    (:mod:`granular.compiled_gaps`, numba) that does the arithmetic of :func:`gaps`
    pair by pair in the same order, ``np.hypot``'s C library ``hypot`` included: the
    same values, bit for bit. Periodic cell (``shift`` given): h = |r_j + (n1 L1, n2 L2)
    - r_i| - (R_i + R_j), the radii summed once. The loops check no index (the pairs are
    the driver's own, valid for u), and setting a list up copies nothing that is already
    a contiguous int64 array.
    """

    def __init__(self, radii: np.ndarray, i: np.ndarray, j: np.ndarray,
                 shift: np.ndarray | None = None):
        global _compiled
        if _compiled is None:  # numba (and its LLVM) only for the drivers that use this
            from granular import compiled_gaps as _compiled
        radii = np.ascontiguousarray(radii, dtype=np.float64)
        # numba compiles a read-only array as a type of its own: one type, one compilation
        self.radii = radii if radii.flags.writeable else radii.copy()
        self.i = np.ascontiguousarray(i, dtype=np.int64)
        self.j = np.ascontiguousarray(j, dtype=np.int64)
        self.size = len(self.i)
        self.shift = None
        if shift is not None:
            self.shift = np.ascontiguousarray(np.asarray(shift, np.float64).reshape(-1, 2))
            self.r_sum = np.take(self.radii, self.i) + np.take(self.radii, self.j)

    def __call__(self, u: np.ndarray) -> np.ndarray:
        """The gaps h of the pairs at configuration u."""
        h = np.empty(self.size)
        if self.shift is None:
            _compiled.walled_gaps(self.radii, u, self.i, self.j, h)
        else:
            _compiled.periodic_gaps(self.r_sum, u, self.i, self.j, self.shift, h)
        return h

    def with_rates(self, u: np.ndarray, du: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the gaps h at u, their rates dh/ds along u + s du at s = 0): ``self(u)`` and
        :func:`gap_rates`, the same values bit for bit, in one loop."""
        h, rate = np.empty(self.size), np.empty(self.size)
        if self.shift is None:
            _compiled.walled_gaps_rates(self.radii, u, du, self.i, self.j, h, rate)
        else:
            _compiled.periodic_gaps_rates(self.r_sum, u, du, self.i, self.j, self.shift, h,
                                          rate)
        return h, rate

    def closing_reach(self, u: np.ndarray, du: np.ndarray, floor: float) -> tuple[float, bool]:
        """(the least h / -rate over the pairs closing along du (rate < 0) with h >
        ``floor``, inf if none; whether a closing pair has h <= ``floor``), h and rate
        those of :meth:`with_rates`, in one loop that keeps neither array."""
        if self.shift is None:
            return _compiled.walled_reach(self.radii, u, du, self.i, self.j, float(floor))
        return _compiled.periodic_reach(self.r_sum, u, du, self.i, self.j, self.shift,
                                        float(floor))


def branch_vectors(u: np.ndarray, i: np.ndarray, j: np.ndarray,
                   shift: np.ndarray) -> np.ndarray:
    """(m, 2) vectors d = r_j + (n1 L1, n2 L2) - r_i from disc i to the image of disc j."""
    pos, lengths = split(u)
    return np.take(pos, j, axis=0) + shift * lengths - np.take(pos, i, axis=0)


def _disc_gaps(radii: np.ndarray, pos: np.ndarray, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    # np.take gathers rows several times faster than pos[i] (Newton's hot loop)
    d = np.take(pos, i, axis=0) - np.take(pos, j, axis=0)
    return np.hypot(d[:, 0], d[:, 1]) - np.take(radii, i) - np.take(radii, j)


def rigidity_matrix(radii: np.ndarray, u: np.ndarray, i: np.ndarray, j: np.ndarray,
                    columns: np.ndarray | None = None,
                    shift: np.ndarray | None = None) -> sp.csr_matrix:
    """G (pairs x n): row c is grad_u h_c.

    Disc pair: dh/dr_i = n_ij, dh/dr_j = -n_ij with n_ij = (r_i - r_j)/|r_i - r_j|.
    Wall 1: dh/dx_i = -1, dh/dL1 = +1; wall 2 likewise with y and L2;
    wall 3: dh/dx_i = +1; wall 4: dh/dy_i = +1.
    Periodic cell (``shift`` given, :func:`periodic_entries`): with e = d / |d| the unit
    vector from disc i to the image of j, dh/dr_i = -e, dh/dr_j = e, dh/dL1 = n1 e_x,
    dh/dL2 = n2 e_y.
    ``columns`` (n,) optionally maps each entry of u to a column of the result
    (-1: left out), which gives G restricted to some unknowns (e.g. the network's)
    without building the whole matrix first.
    """
    return rigidity_csr(*_entries(radii, u, i, j, columns, shift))


def rigidity_csr(cols: np.ndarray, vals: np.ndarray, ncol: int) -> sp.csr_matrix:
    """The CSR matrix of the entries (columns, values, number of columns) of
    :func:`rigidity_entries`: row r holds the slots of row r with a column >= 0, in slot
    order."""
    keep = cols >= 0
    indptr = np.zeros(len(cols) + 1, dtype=np.int64)
    np.cumsum(keep.sum(axis=1), out=indptr[1:])
    return sp.csr_matrix((vals[keep], cols[keep], indptr), shape=(len(cols), ncol))


def rigidity_row(radii: np.ndarray, u: np.ndarray, i: int, j: int,
                 columns: np.ndarray | None = None, size: int | None = None,
                 shift: np.ndarray | None = None) -> np.ndarray:
    """Row (i, j) of :func:`rigidity_matrix` (with ``columns``) as a dense vector.

    One pair by scalar arithmetic, in the order of :func:`rigidity_matrix` (the same
    values). ``size`` is the number of columns (default: as in :func:`rigidity_matrix`).
    Periodic cell: ``shift`` (2,) the image shift (n1, n2) of the pair
    (:func:`periodic_entries`).
    """
    if columns is None:
        columns = np.arange(len(u))
    out = np.zeros(int(columns.max(initial=-1)) + 1 if size is None else size)
    if shift is not None:
        cols, vals = periodic_entries(u, np.array([int(i)]), np.array([int(j)]),
                                      np.asarray(shift, np.int64).reshape(1, 2))
        for c, v in zip(cols[0].tolist(), vals[0].tolist(), strict=True):
            if c >= 0 and columns[c] >= 0:
                out[columns[c]] = v
        return out
    i, j = int(i), int(j)
    if j >= 0:
        d = u[2 * i:2 * i + 2] - u[2 * j:2 * j + 2]
        nrm = d / np.hypot(d[0], d[1])
        cols, vals = (2 * i, 2 * i + 1, 2 * j, 2 * j + 1), (nrm[0], nrm[1], -nrm[0], -nrm[1])
    else:
        axis = (-j - 1) % 2
        mobile = -j <= 2
        cols = (2 * i + axis, len(u) - 2 + axis) if mobile else (2 * i + axis,)
        vals = (-1.0, 1.0) if mobile else (1.0,)
    for c, v in zip(cols, vals, strict=True):
        if columns[c] >= 0:
            out[columns[c]] = v
    return out


def rigidity_rows(radii: np.ndarray, u: np.ndarray, i: np.ndarray, j: np.ndarray,
                  columns: np.ndarray | None = None,
                  shift: np.ndarray | None = None) -> np.ndarray:
    """The rows (i, j) of :func:`rigidity_matrix` as a dense array (for a few pairs)."""
    cols, vals, ncol = _entries(radii, u, i, j, columns, shift)
    out = np.zeros((len(i), ncol))
    r, k = np.nonzero(cols >= 0)
    out[r, cols[r, k]] = vals[r, k]
    return out


def _entries(radii: np.ndarray, u: np.ndarray, i: np.ndarray, j: np.ndarray,
             columns: np.ndarray | None,
             shift: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, int]:
    """The walled or the periodic entries of G's rows (:func:`_rigidity_entries`)."""
    if shift is None:
        return _rigidity_entries(radii, u, i, j, columns)
    cols, vals = periodic_entries(u, i, j, shift)
    return _map_columns(cols, vals, columns, len(u))


def rigidity_entries(radii: np.ndarray, u: np.ndarray, i: np.ndarray, j: np.ndarray,
                     columns: np.ndarray | None = None, shift: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, int]:
    """(columns (m, w), values (m, w), number of columns) of the rows (i, j) of
    :func:`rigidity_matrix`: w = 4 between walls, 6 in a periodic cell, column -1 for a
    slot left out. :func:`rigidity_matrix` keeps the slots with a column >= 0 in
    row-major order, so its CSR data is ``values.ravel()[columns.ravel() >= 0]``."""
    return _entries(radii, u, i, j, columns, shift)


def rigidity_values(u: np.ndarray, i: np.ndarray, j: np.ndarray,
                    shift: np.ndarray | None = None) -> np.ndarray:
    """The values (m, w) of :func:`rigidity_entries` at u, without their columns.

    Between walls (w = 4): a disc pair's slots hold (n_ij, -n_ij), n_ij = (r_i - r_j) /
    |r_i - r_j|, computed as :func:`rigidity_matrix` does (the same values, bit for bit);
    a wall pair's slots 0 and 1 hold -1 and 1 (walls 1 and 2) or 1 and 1 (walls 3 and 4),
    of which only those :func:`rigidity_entries` gives a column are meant (the others are
    left as they come, NaN included). In a periodic cell (w = 6): those of
    :func:`periodic_entries`.
    """
    if shift is not None:
        return periodic_entries(u, i, j, shift)[1]
    disc = j >= 0
    jd = np.where(disc, j, i)
    dx, dy = u.take(2 * i) - u.take(2 * jd), u.take(2 * i + 1) - u.take(2 * jd + 1)
    vals = np.empty((len(i), 4))
    with np.errstate(invalid="ignore", divide="ignore"):  # wall rows: d = 0
        norm = np.hypot(dx, dy)
        np.divide(dx, norm, out=vals[:, 0])
        np.divide(dy, norm, out=vals[:, 1])
    np.negative(vals[:, :2], out=vals[:, 2:])
    wall = np.flatnonzero(~disc)
    if len(wall):
        vals[wall, 0] = np.where(-j[wall] <= 2, -1.0, 1.0)
        vals[wall, 1] = 1.0
    return vals


def periodic_entries(u: np.ndarray, i: np.ndarray, j: np.ndarray,
                     shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(columns (m, 6), values (m, 6)) of G's rows in a periodic cell; column -1: none.

    h = |d| - R_i - R_j with d = r_j + (n1 L1, n2 L2) - r_i, e = d / |d|: the entries are
    -e on (x_i, y_i), +e on (x_j, y_j), n1 e_x on L1 and n2 e_y on L2. A disc and its
    own image (i = j) give only the two length entries (the disc entries cancel).
    """
    nlen = len(u) - 2
    d = branch_vectors(u, i, j, shift)
    e = d / np.hypot(d[:, 0], d[:, 1])[:, None]
    cols = np.stack([2 * i, 2 * i + 1, 2 * j, 2 * j + 1,
                     np.full(len(i), nlen), np.full(len(i), nlen + 1)], axis=1)
    vals = np.concatenate([-e, e, shift * e], axis=1)
    cols[:, 4:] = np.where(shift != 0, cols[:, 4:], -1)
    cols[i == j, :4] = -1
    return cols, vals


def _map_columns(cols: np.ndarray, vals: np.ndarray, columns: np.ndarray | None,
                 n: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Entries with the columns of u mapped through ``columns`` (-1: left out)."""
    if columns is None:
        return cols, vals, n
    cols = np.where(cols >= 0, columns[np.maximum(cols, 0)], -1)
    return cols, vals, int(columns.max(initial=-1)) + 1


def _rigidity_entries(radii: np.ndarray, u: np.ndarray, i: np.ndarray, j: np.ndarray,
                      columns: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, int]:
    """(columns (m, 4), values (m, 4), number of columns) of G's rows; column -1: none."""
    pos, _ = split(u)
    nlen = len(u) - 2
    disc = j >= 0
    jd = np.where(disc, j, i)  # wall rows: any disc, overwritten below
    d = np.take(pos, i, axis=0) - np.take(pos, jd, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):  # wall rows: d = 0
        nrm = d / np.hypot(d[:, 0], d[:, 1])[:, None]
    # a disc pair's entries in this order; np.take gathers rows faster than pos[i]
    cols = np.stack([2 * i, 2 * i + 1, 2 * jd, 2 * jd + 1], axis=1)
    vals = np.concatenate([nrm, -nrm], axis=1)
    wall = np.flatnonzero(~disc)
    w = -j[wall]
    axis = (w - 1) % 2  # walls 1, 3 bound x; 2, 4 bound y
    mobile = w <= 2  # walls 1 and 2 carry a length degree of freedom
    cols[wall, 0] = 2 * i[wall] + axis
    vals[wall, 0] = np.where(mobile, -1.0, 1.0)
    cols[wall, 1] = np.where(mobile, nlen + axis, -1)
    vals[wall, 1] = 1.0
    cols[wall, 2:] = -1
    return _map_columns(cols, vals, columns, len(u))


def gap_rates(radii: np.ndarray, u: np.ndarray, i: np.ndarray, j: np.ndarray,
              du: np.ndarray, shift: np.ndarray | None = None) -> np.ndarray:
    """dh/ds of pairs (i, j) along u + s du at s = 0, i.e. G du without building G.

    Disc pair: n_ij . (du_i - du_j); wall 1: dL1 - dx_i; wall 2: dL2 - dy_i;
    wall 3: dx_i; wall 4: dy_i. Periodic cell (``shift`` given): e . dd with
    dd = du_j + (n1 dL1, n2 dL2) - du_i, the rate of the branch vector d.
    """
    if shift is not None:
        d, dd = branch_vectors(u, i, j, shift), branch_vectors(du, i, j, shift)
        return (d[:, 0] * dd[:, 0] + d[:, 1] * dd[:, 1]) / np.hypot(d[:, 0], d[:, 1])
    pos, _ = split(u)
    dpos, dlen = split(du)
    rate = np.empty(len(i))
    disc = j >= 0
    rows = np.flatnonzero(disc)
    ii, jj = i[rows], j[rows]
    d = np.take(pos, ii, axis=0) - np.take(pos, jj, axis=0)
    dv = np.take(dpos, ii, axis=0) - np.take(dpos, jj, axis=0)
    rate[rows] = (d[:, 0] * dv[:, 0] + d[:, 1] * dv[:, 1]) / np.hypot(d[:, 0], d[:, 1])
    wall = ~disc
    iw, w = i[wall], -j[wall]
    axis = (w - 1) % 2
    x = dpos[iw, axis]
    rate[wall] = np.where(w <= 2, dlen[axis] - x, x)
    return rate


def load_gradient(n_discs: int, forces: tuple[float, float]) -> np.ndarray:
    """grad_u W for W = F1 L1 + F2 L2: zeros on the discs, (F1, F2) on (L1, L2).

    The same in a periodic cell, where L1, L2 are the cell lengths."""
    g = np.zeros(2 * n_discs + 2)
    g[-2:] = forces
    return g


def biaxial_forces(p: float, q: float, lengths0: np.ndarray) -> tuple[float, float]:
    """Wall forces of the biaxial test: F1 = p L2^0, F2 = (p + q) L1^0 (in a periodic
    cell the forces conjugate to the cell lengths, sigma11 = p, sigma22 = p + q)."""
    return float(p * lengths0[1]), float((p + q) * lengths0[0])
