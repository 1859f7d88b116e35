"""Contact forces of the MD engine: the contact law and the force passes of each path.

f_c = max(0, k_n delta - gamma_c hdot), gamma_c = 2 zeta sqrt(m_eff k_n), on the discs
and walls 1-4 (see :mod:`granular.kernels.md`), or on the discs and the two cell lengths
of a periodic cell (:mod:`granular.kernels.md.periodic`). The serial path walks the half lists
once with Newton's third law (:meth:`ContactForces._forces_half`); the parallel (GPU)
path gathers the force on every disc from its full list
(:meth:`ContactForces._forces_full`). Both sum F_i over the same terms in the same
order, so they give the same bits; the team kernel's pass is in
:mod:`granular.kernels.md.team`.
"""

import taichi as ti

from granular.kernels.md.parameters import _K_N, _MOVE2, _NONFINITE


class ContactForces:
    """Taichi functions of the contact law and the force passes (``ti.static`` on
    ``_serial`` picks the pass; on ``_dashpot`` compiles the dashpot in or out: without
    it zeta is 0 and f = k_n delta), on the fields of
    :class:`granular.kernels.md.fields.MDFields`."""

    @ti.func
    def _contact(self, delta: ti.f64, hdot: ti.f64, gamma: ti.f64) -> ti.f64:
        """f = max(0, k_n delta - gamma hdot) for delta > 0 (k_n delta without the dashpot)."""
        fn = self.par[_K_N] * delta
        if ti.static(self._dashpot):
            if gamma > 0.0:
                fn = ti.max(fn - gamma * hdot, 0.0)
        return fn

    @ti.func
    def _pair(self, d, d2: ti.f64, s: ti.f64, dv, mi: ti.f64, mj: ti.f64, zeta: ti.f64):
        """Force on i from j for d = r_i - r_j, d2 = |d|^2 < s^2 = (R_i + R_j)^2, dv = v_i - v_j.

        f = max(0, k_n (s - |d|) - gamma dv.d/|d|) along d/|d|, evaluated as
        (f / |d|) d with one division. Swapping i and j negates d and dv and gives
        exactly minus the result (the half list relies on it).
        """
        dist = ti.sqrt(d2)
        inv = 1.0 / dist
        gamma = 0.0
        if ti.static(self._dashpot):
            if zeta > 0.0:
                gamma = 2.0 * zeta * ti.sqrt(mi * mj / (mi + mj) * self.par[_K_N])
        return (self._contact(s - dist, dv.dot(d) * inv, gamma) * inv) * d

    @ti.func
    def _pair_sum(self, nbr: ti.template(), i: ti.i32, a0: ti.i32, a1: ti.i32, xi, vi,
                  ri: ti.f64, mi: ti.f64, zeta: ti.f64, fi, wi, box, hi: ti.i32,
                  push: ti.template()):
        """(fi, wi) + the contact forces of list entries a0 <= a < a1 of disc i, in list
        order, and (periodic cell only) their virials F (x) d componentwise.

        ``push``: Newton's third law, facc[j] -= F (and wacc[j] += F (x) d, the same
        term seen from j) for every j < hi (the serial half list pushes to all j: hi = N).
        """
        for a in range(a0, a1):
            j = nbr[i, a]
            d = self._sep(xi, self.x[j], box)
            s = ri + self.rad[j]
            d2 = d.dot(d)
            if d2 < s * s and d2 > 0.0:
                fp = self._pair(d, d2, s, vi - self.v[j], mi, self.mass[j], zeta)
                fi += fp
                if ti.static(self._periodic):
                    wi += fp * d
                if ti.static(push):
                    if j < hi:
                        self.facc[j] = self.facc[j] - fp   # plain, not atomic
                        if ti.static(self._periodic):
                            self.wacc[j] = self.wacc[j] + fp * d
        return fi, wi

    @ti.func
    def _walls(self, xi, vi, ri: ti.f64, mi: ti.f64, zeta: ti.f64, box, wv, flags: ti.i32,
               fi):
        """fi + the wall forces on a disc; returns (F, pushes on walls 1 (x) and 2 (y))."""
        gw = 0.0
        if ti.static(self._dashpot):
            if zeta > 0.0:
                gw = 2.0 * zeta * ti.sqrt(mi * self.par[_K_N])
        wfi = ti.Vector([0.0, 0.0])
        if xi[0] < ri:          # wall 3, x = 0: h = x - R, dh/dx = +1
            fi[0] += self._contact(ri - xi[0], vi[0], gw)
        if xi[1] < ri:          # wall 4, y = 0
            fi[1] += self._contact(ri - xi[1], vi[1], gw)
        if flags & 1:           # wall 1, x = L1: h = L1 - x - R, dh/dx = -1
            h = box[0] - xi[0] - ri
            if h < 0.0:
                wfi[0] = self._contact(-h, wv[0] - vi[0], gw)
                fi[0] -= wfi[0]
        if flags & 2:           # wall 2, y = L2
            h = box[1] - xi[1] - ri
            if h < 0.0:
                wfi[1] = self._contact(-h, wv[1] - vi[1], gw)
                fi[1] -= wfi[1]
        return fi, wfi

    @ti.func
    def _wall_sums(self, wf: ti.template(), out_fc: ti.template()):
        """F^c = sums of the pushes wf over the discs flagged near walls 1, 2 (ascending);
        in a periodic cell, the contact push on L of the virials wf of all discs."""
        s1 = 0.0
        s2 = 0.0
        if ti.static(self._periodic):
            for i in range(self.nd[None]):
                s1 += wf[i][0]
                s2 += wf[i][1]
            out_fc[None] = self._cell_push(ti.Vector([s1, s2]), self.L[None])
        else:
            for a in range(self.wcount[0]):
                s1 += wf[self.wlist[0, a]][0]
            for a in range(self.wcount[1]):
                s2 += wf[self.wlist[1, a]][1]
            out_fc[None] = ti.Vector([s1, s2])

    @ti.func
    def _forces(self, nbr: ti.template(), on: ti.i32, damp: ti.f64, out_f: ti.template(),
                out_wf: ti.template(), out_fc: ti.template(), out_fm: ti.template(),
                kick: ti.template(), dt: ti.f64, drift: ti.i32):
        """Forces of the current state into out_f, out_fc, out_fm (see the two paths).

        ``damp`` multiplies zeta (0: elastic forces only). ``kick`` (compile-time): the
        serial path also applies the second half kick v += dt/2 F/m to each disc as soon
        as its force is complete, and with ``drift`` (serial MD only) the next step's
        first half kick, drift and disc check too.
        """
        if ti.static(self._serial):
            self._forces_half(nbr, on, damp, out_f, out_fc, out_fm, kick, dt, drift)
        else:
            self._forces_full(nbr, on, damp, out_f, out_wf, out_fc, out_fm)

    @ti.func
    def _forces_half(self, nbr: ti.template(), on: ti.i32, damp: ti.f64, out_f: ti.template(),
                     out_fc: ti.template(), out_fm: ti.template(), kick: ti.template(),
                     dt: ti.f64, drift: ti.i32):
        """Serial path: one pass over the half lists (j > i) with Newton's third law.

        Disc i starts from facc[i], the pair forces of every j < i added when j was
        visited (in ascending j), adds its own pairs in ascending j and pushes -F onto
        facc[j]; so F_i is summed over the same terms in the same order as the full-list
        gather, and has the same bits (x - y == x + (-y), and each pair term of j on i is
        exactly minus that of i on j). facc[i] is reset once read, which leaves facc all
        zero for the next pass. The lower-cross entries of the team layout are skipped
        (their pairs are reached from the other disc). Once disc i is visited nothing
        reads its x, v or F any more in this pass, hence the fused kick (and, with
        ``drift``, the fused kick and drift of the next step, which give the bits of
        ``VerletSteps._kick_drift``). Walls 1, 2 are summed in ascending i over the flagged
        discs, as the other paths do over wlist.
        """
        zeta = self.zeta[None] * damp
        box = self.L[None]
        bd = self._drift_box()
        wv = self.V[None]
        thr = self.par[_MOVE2]
        if on:
            fm = 0.0
            s1 = 0.0
            s2 = 0.0
            flag = 0
            for i in range(self.nd[None]):
                vi = self.v[i]
                fi, wfi = self._gathered_force(nbr, i, zeta, box, wv, self.nd[None])
                if ti.static(self._periodic):
                    s1 += wfi[0]
                    s2 += wfi[1]
                else:
                    flags = self.wflag[i]
                    if flags & 1:
                        s1 += wfi[0]
                    if flags & 2:
                        s2 += wfi[1]
                out_f[i] = fi
                fm = ti.max(fm, fi.dot(fi))
                if ti.static(kick):
                    vi = vi + 0.5 * dt * self.minv[i] * fi
                    if drift:           # the next step's kick, drift and check
                        vi, fl = self._kick_drift_disc(i, dt, vi, fi, thr, bd)
                        flag = ti.max(flag, fl)
                    self.v[i] = vi
            out_fm[None] = fm
            if ti.static(self._periodic):
                out_fc[None] = self._cell_push(ti.Vector([s1, s2]), box)
            else:
                out_fc[None] = ti.Vector([s1, s2])
            if flag >= 1:
                self.need[None] = 1
            if flag == 2:
                self.halt[None] = _NONFINITE

    @ti.func
    def _gathered_force(self, nbr: ti.template(), i: ti.i32, zeta: ti.f64, box, wv,
                        upto: ti.i32):
        """(F_i, wall forces on disc i) of the half-list passes: the pushes gathered in
        ``facc[i]`` (then cleared), plus the pairs (i, j) of i's own list with j < upto,
        plus the walls; the one sum that the serial and the team passes share. In a
        periodic cell the second value is the disc's virial w_i (from ``wacc[i]`` and
        its own pairs) and there are no walls."""
        xi = self.x[i]
        vi = self.v[i]
        ri = self.rad[i]
        mi = self.mass[i]
        fi = self.facc[i]
        self.facc[i] = ti.Vector([0.0, 0.0])
        wi = ti.Vector([0.0, 0.0])
        if ti.static(self._periodic):
            wi = self.wacc[i]
            self.wacc[i] = ti.Vector([0.0, 0.0])
        fi, wi = self._pair_sum(nbr, i, self.nbr_lo[i], self.nbr_n[i], xi, vi, ri, mi,
                                zeta, fi, wi, box, upto, True)
        if ti.static(not self._periodic):
            fi, wi = self._walls(xi, vi, ri, mi, zeta, box, wv, self.wflag[i], fi)
        return fi, wi

    @ti.func
    def _forces_full(self, nbr: ti.template(), on: ti.i32, damp: ti.f64,
                     out_f: ti.template(), out_wf: ti.template(), out_fc: ti.template(),
                     out_fm: ti.template()):
        """Parallel path: gather the forces on every disc (full list), sum walls 1, 2 serially.

        Writes F_i to out_f, disc i's push on walls 1, 2 to out_wf, F^c to out_fc,
        max_i |F_i|^2 to out_fm.
        """
        zeta = self.zeta[None] * damp
        box = self.L[None]
        wv = self.V[None]
        if on:
            out_fm[None] = 0.0
        for i in range(self.nd[None]):
            if on:
                xi = self.x[i]
                vi = self.v[i]
                ri = self.rad[i]
                mi = self.mass[i]
                fi, wfi = self._pair_sum(nbr, i, 0, self.nbr_n[i], xi, vi, ri, mi, zeta,
                                         ti.Vector([0.0, 0.0]), ti.Vector([0.0, 0.0]),
                                         box, 0, False)
                if ti.static(not self._periodic):
                    fi, wfi = self._walls(xi, vi, ri, mi, zeta, box, wv, self.wflag[i], fi)
                out_f[i] = fi
                out_wf[i] = wfi
                ti.atomic_max(out_fm[None], fi.dot(fi))
        for _ in range(1):
            if on:
                self._wall_sums(out_wf, out_fc)
