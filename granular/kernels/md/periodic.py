"""The periodic cell of the MD engine: scaled coordinates, minimum images, the cell's
equations of motion (docs/md.md, "Periodic cell").

In a periodic cell (``boundary="periodic"``) the field ``x`` holds the scaled
coordinates s_i = (x_i / L1, y_i / L2) (dimensionless; the host reads and writes
real positions x_i = L * s_i, componentwise), and the cell lengths L = (L1, L2) are
the two massive degrees of freedom that the mobile walls are in a box. A homogeneous
change of L then moves every disc affinely with the cell, at no cost. The velocity
v_i of a disc is its peculiar velocity, the part not carried by the cell's deformation.
The equations of motion (Andersen's barostat for a rectangular cell, without its
second-order kinetic couplings) are

    ds_i/dt = v_i / L,                  m_i dv_i/dt = F_i,
    dL_a/dt = V_a,                      M dV_a/dt = F^c_a - F_a   (a = 1, 2),

with F_i the contact forces on disc i, F_a the applied forces (units p times length,
as on the walls: F1 = p L2^0, F2 = (p + q) L1^0 under stress control) and F^c_a =
-dU_el/dL_a at fixed s, the contact push on the length a:

    F^c_a = (1 / L_a) sum_c f_c d_{c,a}^2 / |d_c| = A sigma_aa / L_a,   A = L1 L2,

where d_c is the minimum-image separation of contact c and sigma = (1/A) sum_c f_c
d_c (x) n_c the contact stress (positive in compression). At equilibrium F^c_1 = F_1,
so sigma11 L2 = F1, exactly the balance of wall 1 in a box. These equations conserve
E = sum_i m_i |v_i|^2 / 2 + M |V|^2 / 2 + U_el + F1 L1 + F2 L2 when zeta = 0 (the
walls' energy, with the cell lengths in place of the wall positions): the power of the
contacts on the discs and on the cell, -dU_el/dt = sum_i F_i . v_i + F^c . V, is
exactly what the kinetic terms gain. The terms dropped from Andersen's equations
(-m_i V_a v_ia / L_a on the discs, sum_i m_i v_ia^2 / L_a on the cell) are of second
order in the rates and vanish in the quasi-static limit; without them E is still
conserved. Velocity Verlet integrates them as in a box: half kicks of v and V, the
drift s += dt v / L_d, then L += dt V. L_d stands for the mid-step lengths L_k + dt/2
V_{k+1/2}, which the fused force pass cannot know (V_{k+1/2} needs the F^c that the
pass is summing): every path uses the predictor L_d = L_k + dt/2 (V_{k-1/2} + dt
a_{k-1}), a = (F^c - F) / M on the mobile lengths, made just after L_k (exact for
held or driven lengths, an O(dt^3) error otherwise), which keeps the scheme second
order in dt (tested) and the bits independent of the path and of the batch lengths.
Strain control drives a held length at a given speed (``set_wall_velocity``); the discs
follow the cell affinely.

Minimum image: the separation of discs i and j is d = L * (ds - round(ds)), ds = s_i -
s_j, exact under i <-> j (d_ji = -d_ij bit for bit), which the half lists rely on. The
positions are never wrapped during a run (a wrap would change bits with the rebuild
times); the host wraps them when it makes a packing. The cell grid works in scaled
coordinates with nx = floor(L1 / c) >= 3 cells along x (c >= 2 R_max + skin) and
wrapped neighbour cells, so an engine refuses a cell shorter than three cutoffs, and a
run that compresses it below that stops with a clear error.

Rebuild check: the separation of a pair changes by d' - d = L' (ds' - ds) + (L' - L)
ds, where |ds_a| <= c / L_a <= 1/3 for a listed pair (c the cutoff of the build, L >=
3 c). The lists therefore stay complete while each disc's non-affine move
|L' (s' - s_ref)| is below PERIODIC_MOVE skin = 0.44 skin and each |L'_a - L_ref,a|
below PERIODIC_LENGTH skin = 0.21 skin, whose affine term is at most sqrt(2) 0.21 / 3
= 0.099 skin: 2 (0.44) + 0.099 < 1 skin. The contact push F^c is a sum
of per-disc terms w_i = sum_j f_ij (d_ij (x) d_ij) / |d_ij| (componentwise, each pair
on both discs) summed in ascending i, F^c = (w_1 + ... + w_N) / (2 L), so that every
path (serial, team, parallel) sums the same terms in the same order, as it does the
disc forces.

Kernels are compiled for one boundary (the ``ti.static`` flag ``_periodic`` of the
holder's key), so a box pays nothing for the periodic code and the reverse.
"""

import taichi as ti

from granular.kernels.md.parameters import _WALL_MASS

#: Largest non-affine move of a disc, and change of a cell length, between two list
#: builds in a periodic cell, in units of the skin (see the module docstring).
PERIODIC_MOVE = 0.44
PERIODIC_LENGTH = 0.21


class PeriodicCell:
    """Taichi functions that differ between the box and the periodic cell (``ti.static``
    on ``_periodic``), on the fields of :class:`granular.kernels.md.fields.MDFields`."""

    @ti.func
    def _sep(self, xi, xj, box):
        """Separation r_i - r_j in real units: xi - xj in a box; the minimum image
        L * (ds - round(ds)), ds = xi - xj (scaled), in a periodic cell."""
        d = xi - xj
        if ti.static(self._periodic):
            d = (d - ti.round(d)) * box
        return d

    @ti.func
    def _moved2(self, xi, xref, box) -> ti.f64:
        """Squared move of a disc since the last build: |x - x_ref|^2 in a box; the
        non-affine move |L (s - s_ref)|^2 in a periodic cell."""
        d = xi - xref
        if ti.static(self._periodic):
            d = d * box
        return d.dot(d)

    @ti.func
    def _drift_to(self, xi, vi, dt: ti.f64, box):
        """Position after the drift: x + dt v in a box; s + (dt v) / L in a cell."""
        out = xi + dt * vi
        if ti.static(self._periodic):
            out = xi + (dt * vi) / box
        return out

    @ti.func
    def _cell_index(self, p, nx: ti.i32, ny: ti.i32) -> ti.i32:
        """Cell of scaled position p in an nx x ny grid of the unit cell (wrapped)."""
        ix = ti.cast(ti.floor(p[0] * nx), ti.i32) % nx
        iy = ti.cast(ti.floor(p[1] * ny), ti.i32) % ny
        ix = (ix + nx) % nx
        iy = (iy + ny) % ny
        return iy * nx + ix

    @ti.func
    def _drift_box(self):
        """The lengths a disc drift divides by: L_d in a periodic cell (unused in a box)."""
        out = self.L[None]
        if ti.static(self._periodic):
            out = self.Ld[None]
        return out

    @ti.func
    def _next_drift_box(self, dt: ti.f64):
        """L_d of the next step, just after L_k = L_{k-1} + dt V_{k-1/2}:
        L_d = L_k + dt/2 (V_{k-1/2} + dt a), a = (F^c - F) / M on the mobile lengths
        (0 on held ones), the predictor of the mid-step lengths of step k + 1. Without
        the wall kicks (``_kicks`` False, every length held) a = 0 is not computed: V +
        dt 0 == V, so L_d has the same bits."""
        if ti.static(self._kicks):
            mob = self.mobile[None]
            mk = ti.Vector([ti.cast(mob & 1, ti.f64), ti.cast((mob >> 1) & 1, ti.f64)])
            acc = (self.Fc[None] - self.F_app[None]) * mk / self.par[_WALL_MASS]
            self.Ld[None] = self.L[None] + 0.5 * dt * (self.V[None] + dt * acc)
        else:
            self.Ld[None] = self.L[None] + 0.5 * dt * self.V[None]

    @ti.func
    def _cell_push(self, s, box):
        """F^c = (s1 / L1, s2 / L2) / 2 from the summed per-disc virials s (periodic)."""
        return 0.5 * s / box
