"""Cell-list neighbour search in Taichi: every disc-disc and disc-wall pair with a small gap.

The box [0, L1] x [0, L2] is cut into square cells of side >= 2 R_max + margin,
so any pair with gap h_ij = |r_i - r_j| - R_i - R_j < margin sits in the same or
in adjacent cells. Binning is a serial counting sort (deterministic order);
the pair search runs in parallel over discs and the result is sorted on the
host, so the output never depends on thread scheduling.

Pairs are returned as integer arrays (i, j) with i < j for disc pairs and
j = -w for disc i against wall w (w = 1: x = L1, 2: y = L2, 3: x = 0, 4: y = 0).

A finder built with ``periodic=True`` searches a periodic cell instead (positions given
in [0, L1) x [0, L2)): the neighbour cells wrap around the cell edges, each carrying the
image shift (n1, n2) of the discs found there, and there are no walls. The pairs are then
(i, j, shift) with gap |r_j + (n1 L1, n2 L2) - r_i| - R_i - R_j < margin, i < j or i = j
with (n1, n2) > (0, 0). A cell side >= 2 R_max + margin makes the 3 x 3 neighbour cells
list every image within reach exactly once, however few cells there are. The periodic
code is behind ``ti.static(periodic)``: a walled finder compiles the walled search alone.

The fields hold a size class of discs (``slots``: every N up to 1024, then each power of
two, :func:`granular.kernels.md.parameters.disc_slots`) and the kernels read N at run
time, so one finder, resized with :meth:`PairFinder.resize`, serves every N of its class
with the kernels it compiled once (Taichi compiles a kernel of a data-oriented object
for that object and the fields it is given, whatever N).
"""


import numpy as np
import taichi as ti

from granular.kernels import ensure_init
from granular.kernels.md.parameters import disc_slots


@ti.data_oriented
class PairFinder:
    """Owns the fields of a cell list for N discs (room for ``slots`` >= N, the size
    class of N); :meth:`find` is the one host call."""

    def __init__(self, n: int, pair_capacity: "int | None" = None, cell_capacity: int = 1024,
                 periodic: bool = False):
        ensure_init()
        self.slots = disc_slots(n)
        self.periodic = bool(periodic)
        self.pos = ti.Vector.field(2, ti.f64, shape=self.slots)
        self.rad = ti.field(ti.f64, shape=self.slots)
        self.cell_of = ti.field(ti.i32, shape=self.slots)
        self.order = ti.field(ti.i32, shape=self.slots)
        self.counter = ti.field(ti.i32, shape=())
        self.count = ti.field(ti.i32, shape=())   # N, read by the kernels at run time
        self._host_pos = np.zeros((self.slots, 2))
        self._host_rad = np.zeros(self.slots)
        self.resize(n)
        self._alloc_cells(cell_capacity)
        self._alloc_pairs(pair_capacity or 8 * self.slots + 64)

    def resize(self, n: int) -> None:
        """Search ``n`` discs from now on (1 <= n <= ``slots``; the kernels stay)."""
        if not 1 <= int(n) <= self.slots:
            raise ValueError(f"PairFinder holds 1 to {self.slots} discs, not {n}")
        self.n = int(n)
        self.count[None] = self.n

    def _alloc_cells(self, capacity: int) -> None:
        self.cell_capacity = int(capacity)
        self.cell_start = ti.field(ti.i32, shape=self.cell_capacity + 1)
        self.cell_fill = ti.field(ti.i32, shape=self.cell_capacity)

    def _alloc_pairs(self, capacity: int) -> None:
        self.pair_capacity = int(capacity)
        self.pairs = ti.Vector.field(2, ti.i32, shape=self.pair_capacity)
        # the image shift of each pair; a walled finder keeps a placeholder it never touches
        self.shifts = ti.Vector.field(2, ti.i32, shape=self.pair_capacity if self.periodic else 1)

    def grid(self, lengths: np.ndarray, cell: float) -> "tuple[int, int]":
        """Cells along x and y for box ``lengths`` and minimal cell side ``cell``."""
        nx = max(1, int(float(lengths[0]) // cell))
        ny = max(1, int(float(lengths[1]) // cell))
        return nx, ny

    def find(self, radii: np.ndarray, positions: np.ndarray, lengths: np.ndarray,
             margin: float) -> "tuple[np.ndarray, ...]":
        """All pairs with gap < ``margin``: (i, j) sorted by (i, j), or for a periodic finder
        (i, j, shift) with shift (m, 2) int64, sorted by (i, j, n1, n2); see the module
        docstring."""
        if len(radii) != self.n:
            raise ValueError(f"PairFinder was built for {self.n} discs, got {len(radii)}")
        self._host_pos[:self.n] = positions   # the slots past N are never read
        self._host_rad[:self.n] = radii
        self.pos.from_numpy(self._host_pos)
        self.rad.from_numpy(self._host_rad)
        cell = 2.0 * float(np.max(radii)) + max(float(margin), 0.0)
        nx, ny = self.grid(lengths, cell)
        if nx * ny > self.cell_capacity:
            self._alloc_cells(2 * nx * ny)
        cx, cy = float(lengths[0]) / nx, float(lengths[1]) / ny
        # The reallocatable fields and the capacity go in as arguments: a kernel bakes the
        # fields and Python ints it reads from ``self`` in at its first compilation, so
        # after a reallocation it would keep writing into the old fields.
        self._bin(self.cell_start, self.cell_fill, nx, ny, cx, cy)
        while True:
            self._search(self.cell_start, self.pairs, self.shifts, self.pair_capacity, nx, ny,
                         cx, cy, float(margin), float(lengths[0]), float(lengths[1]),
                         self.periodic)
            count = int(self.counter[None])
            if count <= self.pair_capacity:
                break
            self._alloc_pairs(int(1.5 * count) + 64)
        pairs = self.pairs.to_numpy()[:count]
        i, j = pairs[:, 0].astype(np.int64), pairs[:, 1].astype(np.int64)
        if not self.periodic:
            key = np.lexsort((j, i))
            return i[key], j[key]
        shift = self.shifts.to_numpy()[:count].astype(np.int64)
        # one int64 key orders by (i, j, n1, n2): the kernel's shifts are in {-1, 0, 1}
        key = np.argsort(((i * self.n + j) * 3 + shift[:, 0] + 1) * 3 + shift[:, 1] + 1)
        return i[key], j[key], shift[key]

    @ti.func
    def cell_index(self, p, nx: ti.i32, ny: ti.i32, cx: ti.f64, cy: ti.f64) -> ti.i32:
        ix = ti.min(ti.max(ti.cast(ti.floor(p[0] / cx), ti.i32), 0), nx - 1)
        iy = ti.min(ti.max(ti.cast(ti.floor(p[1] / cy), ti.i32), 0), ny - 1)
        return iy * nx + ix

    @ti.kernel
    def _bin(self, cell_start: ti.template(), cell_fill: ti.template(), nx: ti.i32, ny: ti.i32,
             cx: ti.f64, cy: ti.f64):
        for c in range(nx * ny):
            cell_fill[c] = 0
        for i in range(self.count[None]):
            self.cell_of[i] = self.cell_index(self.pos[i], nx, ny, cx, cy)
        ti.loop_config(serialize=True)
        for i in range(self.count[None]):
            cell_fill[self.cell_of[i]] += 1
        cell_start[0] = 0
        ti.loop_config(serialize=True)
        for c in range(nx * ny):
            cell_start[c + 1] = cell_start[c] + cell_fill[c]
            cell_fill[c] = 0
        ti.loop_config(serialize=True)
        for i in range(self.count[None]):
            c = self.cell_of[i]
            self.order[cell_start[c] + cell_fill[c]] = i
            cell_fill[c] += 1

    @ti.func
    def _emit(self, pairs: ti.template(), capacity: ti.i32, i: ti.i32, j: ti.i32):
        slot = ti.atomic_add(self.counter[None], 1)
        if slot < capacity:
            pairs[slot] = ti.Vector([i, j])

    @ti.func
    def _emit_image(self, pairs: ti.template(), shifts: ti.template(), capacity: ti.i32,
                    i: ti.i32, j: ti.i32, sx: ti.i32, sy: ti.i32):
        slot = ti.atomic_add(self.counter[None], 1)
        if slot < capacity:
            pairs[slot] = ti.Vector([i, j])
            shifts[slot] = ti.Vector([sx, sy])

    @ti.func
    def _search_images(self, cell_start: ti.template(), pairs: ti.template(),
                       shifts: ti.template(), capacity: ti.i32, i: ti.i32, jx: ti.i32,
                       jy: ti.i32, nx: ti.i32, ny: ti.i32, margin: ti.f64, l1: ti.f64,
                       l2: ti.f64):
        """Disc i against the discs of neighbour cell (jx, jy), wrapped into the cell with
        the image shift (sx, sy) it takes; each contact once (j > i, or j = i with
        (sx, sy) > (0, 0))."""
        sx, sy = 0, 0
        if jx < 0:
            jx, sx = jx + nx, -1
        elif jx >= nx:
            jx, sx = jx - nx, 1
        if jy < 0:
            jy, sy = jy + ny, -1
        elif jy >= ny:
            jy, sy = jy - ny, 1
        p = self.pos[i]
        r = self.rad[i]
        off = ti.Vector([sx * l1, sy * l2])
        own = sx > 0 or (sx == 0 and sy > 0)  # which of a disc's two own images counts
        cc = jy * nx + jx
        for k in range(cell_start[cc], cell_start[cc + 1]):
            j = self.order[k]
            if j > i or (j == i and own):
                gap = (self.pos[j] + off - p).norm() - r - self.rad[j]
                if gap < margin:
                    self._emit_image(pairs, shifts, capacity, i, j, sx, sy)

    @ti.kernel
    def _search(self, cell_start: ti.template(), pairs: ti.template(), shifts: ti.template(),
                capacity: ti.i32, nx: ti.i32, ny: ti.i32, cx: ti.f64, cy: ti.f64,
                margin: ti.f64, l1: ti.f64, l2: ti.f64, periodic: ti.template()):
        self.counter[None] = 0
        for i in range(self.count[None]):
            p = self.pos[i]
            r = self.rad[i]
            c = self.cell_of[i]
            ix, iy = c % nx, c // nx
            for dy in ti.static(range(-1, 2)):
                for dx in ti.static(range(-1, 2)):
                    jx, jy = ix + dx, iy + dy
                    if ti.static(periodic):
                        self._search_images(cell_start, pairs, shifts, capacity, i, jx, jy,
                                            nx, ny, margin, l1, l2)
                    else:
                        if 0 <= jx < nx and 0 <= jy < ny:
                            cc = jy * nx + jx
                            for k in range(cell_start[cc], cell_start[cc + 1]):
                                j = self.order[k]
                                if j > i:
                                    gap = (p - self.pos[j]).norm() - r - self.rad[j]
                                    if gap < margin:
                                        self._emit(pairs, capacity, i, j)
            if ti.static(not periodic):
                if l1 - p[0] - r < margin:
                    self._emit(pairs, capacity, i, -1)
                if l2 - p[1] - r < margin:
                    self._emit(pairs, capacity, i, -2)
                if p[0] - r < margin:
                    self._emit(pairs, capacity, i, -3)
                if p[1] - r < margin:
                    self._emit(pairs, capacity, i, -4)
