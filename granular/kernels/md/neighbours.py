"""Neighbour lists of the MD engine: the rebuild check, the cell grid and the Verlet lists.

A Verlet list per disc holds the discs j with |r_i - r_j| < R_i + R_j + skin, sorted by
j, plus flags for walls 1 and 2 within the skin (none in a periodic cell, where j runs
over minimum images and the grid wraps: :mod:`granular.kernels.md.periodic`); it is
rebuilt, with a counting sort of the discs into cells of side >= 2 R_max + skin,
whenever a disc or a wall has moved more than skin/2 since the last build (see
:mod:`granular.kernels.md`). The parallel (GPU) path keeps full lists; the CPU paths
keep half lists, j > i, in the layout of the team kernel (the entries j below the
thread's block first).
"""

import taichi as ti

from granular.kernels.md.parameters import (
    _CELL_MIN,
    _CELL_SMALL,
    _HALF_SKIN,
    _MOVE2,
    _NONFINITE,
    _OVERFLOW,
    _SKIN,
)


class NeighbourLists:
    """Taichi functions that build the lists in the fields of
    :class:`granular.kernels.md.fields.MDFields` (``_serial``, ``_team`` compile-time)."""

    @ti.func
    def _check(self, on: ti.i32):
        """Ask for a rebuild if a disc (parallel path; the serial one checks while it
        drifts) or a wall moved > skin/2; halt on non-finite data."""
        if ti.static(not self._serial):
            thr = self.par[_MOVE2]
            box = self.L[None]
            for i in range(self.nd[None]):
                if on:
                    d2 = self._moved2(self.x[i], self.x_ref[i], box)
                    if not d2 <= thr:
                        ti.atomic_max(self.need[None], 1)
                        if not d2 < 1e300:
                            ti.atomic_max(self.halt[None], _NONFINITE)
        if on:
            dl = ti.abs(self.L[None] - self.L_ref[None])
            if not ti.max(dl[0], dl[1]) <= self.par[_HALF_SKIN]:
                self.need[None] = 1
                if not ti.max(dl[0], dl[1]) < 1e300:
                    self.halt[None] = _NONFINITE

    @ti.func
    def _cell(self, p, nx: ti.i32, ny: ti.i32, cx: ti.f64, cy: ti.f64) -> ti.i32:
        """Cell of position p: clamped to the border cells in a box; wrapped (scaled p)
        in a periodic cell."""
        k = 0
        if ti.static(self._periodic):
            k = self._cell_index(p, nx, ny)
        else:
            fx = ti.min(ti.max(p[0] / cx, -1.0), nx + 1.0)
            fy = ti.min(ti.max(p[1] / cy, -1.0), ny + 1.0)
            ix = ti.min(ti.max(ti.cast(ti.floor(fx), ti.i32), 0), nx - 1)
            iy = ti.min(ti.max(ti.cast(ti.floor(fy), ti.i32), 0), ny - 1)
            k = iy * nx + ix
        return k

    @ti.func
    def _grid(self):
        """(nx, ny, cx, cy) of the cell grid for the current box.

        Cells have side >= 2 R_max + skin (coarser if the grid would exceed its
        capacity); discs outside the box go to the border cells, which keeps every
        pair within the cutoff in adjacent cells.
        """
        ncap = self.ncells[None]
        box = self.L[None]
        lx = ti.max(box[0], 1e-12)
        ly = ti.max(box[1], 1e-12)
        c = ti.max(self.par[_CELL_MIN], ti.sqrt(lx * ly / ncap) * (1.0 + 1e-12))
        nx = ti.max(1, ti.cast(ti.min(lx / c, 1.0 * ncap), ti.i32))
        ny = ti.max(1, ti.min(ti.cast(ti.min(ly / c, 1.0 * ncap), ti.i32), ncap // nx))
        cx = lx / nx
        cy = ly / ny
        if ti.static(self._periodic):   # cells of the unit cell of scaled coordinates
            cx = 1.0 / nx
            cy = 1.0 / ny
            if nx < 3 or ny < 3:
                self.halt[None] = _CELL_SMALL
        return nx, ny, cx, cy

    @ti.func
    def _cells(self, on: ti.i32):
        """Counting sort of the discs into the cells: cell_of, cell_start, order."""
        nx, ny, cx, cy = self._grid()
        for k in range(nx * ny):
            if on:
                self.cell_fill[k] = 0
        for i in range(self.nd[None]):
            if on:
                k = self._cell(self.x[i], nx, ny, cx, cy)
                self.cell_of[i] = k
                ti.atomic_add(self.cell_fill[k], 1)
        for _ in range(1):
            if on:
                self.cell_start[0] = 0
                for k in range(nx * ny):
                    self.cell_start[k + 1] = self.cell_start[k] + self.cell_fill[k]
                    self.cell_fill[k] = 0
        for i in range(self.nd[None]):
            if on:
                k = self.cell_of[i]
                self.order[self.cell_start[k] + ti.atomic_add(self.cell_fill[k], 1)] = i

    @ti.func
    def _lists(self, nbr: ti.template(), on: ti.i32, lo: ti.i32, hi: ti.i32):
        """Verlet lists of discs lo <= i < hi from the 3x3 cells around each (after _cells).

        Parallel path: every j != i. Serial path: the half list j > i, preceded by the
        j < lo ("lower cross" entries, nbr_lo[i] of them) for the team kernel, where
        [lo, hi) is the block of one thread. Each list is sorted by j, which fixes every
        summation order. Also sets the wall flags and x_ref of these discs; an overflow
        raises the halt flag and records the count needed.
        """
        cap = self.ncap[None]
        nx, ny, _, _ = self._grid()
        box = self.L[None]
        cut = self.par[_SKIN]
        for i in range(lo, hi):
            if on:
                p = self.x[i]
                r = self.rad[i]
                k = self.cell_of[i]
                ix = k % nx
                iy = k // nx
                cnt = 0
                nlo = 0
                for q in range(9):   # a run-time loop: 9x less code to compile than unrolled
                    jx = ix + q % 3 - 1
                    jy = iy + q // 3 - 1
                    if ti.static(self._periodic):   # wrapped cells (nx, ny >= 3)
                        jx = (jx + nx) % nx
                        jy = (jy + ny) % ny
                    if 0 <= jx < nx and 0 <= jy < ny:
                        kk = jy * nx + jx
                        for s in range(self.cell_start[kk], self.cell_start[kk + 1]):
                            j = self.order[s]
                            keep = j != i
                            if ti.static(self._serial):
                                keep = j > i or j < lo
                            if keep:
                                d = self._sep(p, self.x[j], box)
                                rc = r + self.rad[j] + cut
                                if d.dot(d) < rc * rc:
                                    if cnt < cap:
                                        nbr[i, cnt] = j
                                    cnt += 1
                                    if j < lo:
                                        nlo += 1
                if cnt > cap:
                    ti.atomic_max(self.halt[None], _OVERFLOW)
                    ti.atomic_max(self.max_count[None], cnt)
                m = ti.min(cnt, cap)
                self.nbr_n[i] = m
                self.nbr_lo[i] = ti.min(nlo, m)
                for a in range(1, m):   # insertion sort: a fixed summation order
                    key = nbr[i, a]
                    b = a - 1
                    while b >= 0:
                        if nbr[i, b] > key:
                            nbr[i, b + 1] = nbr[i, b]
                            b -= 1
                        else:
                            break
                    nbr[i, b + 1] = key
                flags = 0
                if ti.static(not self._periodic):
                    if box[0] - p[0] - r < cut:
                        flags |= 1
                    if box[1] - p[1] - r < cut:
                        flags |= 2
                self.wflag[i] = flags
                self.x_ref[i] = p

    @ti.func
    def _wall_lists(self, on: ti.i32):
        """Lists of the discs flagged near walls 1, 2 (ascending); closes a build."""
        for _ in range(1):
            if on:
                n1 = 0
                n2 = 0
                for i in range(self.nd[None]):
                    if self.wflag[i] & 1:
                        self.wlist[0, n1] = i
                        n1 += 1
                    if self.wflag[i] & 2:
                        self.wlist[1, n2] = i
                        n2 += 1
                self.wcount[0] = n1
                self.wcount[1] = n2
                self.L_ref[None] = self.L[None]
                self.nrebuilds[None] += 1
                self.need[None] = 0

    @ti.func
    def _build(self, nbr: ti.template(), on: ti.i32):
        """Rebuild the Verlet lists with a cell grid (counting sort, then 3x3 cells).

        The lists have the layout of the team kernel whatever kernel builds them.
        """
        self._cells(on)
        if ti.static(self._team > 1):
            for t in range(self._team):
                self._lists(nbr, on, self._block(t), self._block(t + 1))
        else:
            self._lists(nbr, on, 0, self.nd[None])
        self._wall_lists(on)

    @ti.func
    def _block(self, t: ti.i32) -> ti.i32:
        """First disc of block t of the team kernel (t = team: N)."""
        return (t * self.nd[None]) // self._team
