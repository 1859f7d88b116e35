"""Velocity-Verlet steps of the MD engine and the kernels of the serial and GPU paths.

A step is kick dt/2, drift dt, the rebuild check (and rebuild), forces, kick dt/2
(see :mod:`granular.kernels.md`). On the CPU a batch of steps is one launch of
:meth:`VerletSteps._advance_serial`, whose step loop is serialised (and whose force
pass fuses the second half kick and the next step's kick and drift); on a GPU each step
is one launch of :meth:`VerletSteps._advance_step`, with parallel particle loops. The
choice is the compile-time flag ``_serial``. FIRE steps go through the same functions
(:mod:`granular.kernels.md.relaxation`).
"""

import taichi as ti

from granular.kernels.md.parameters import (
    _CELL_SMALL,
    _CONVERGED,
    _MOVE2,
    _NONFINITE,
    _OVERFLOW,
    _RUNNING,
    _WALL_MASS,
)


class VerletSteps:
    """Taichi functions and kernels of the serial and parallel steps, on the fields of
    :class:`granular.kernels.md.fields.MDFields`."""

    @ti.func
    def _kick(self, dt: ti.f64, on: ti.i32):
        """v += dt/2 F/m for discs (parallel path; the serial one kicks in _forces_half);
        V += dt/2 (F^c - F)/M for mobile walls."""
        if ti.static(not self._serial):
            for i in range(self.nd[None]):
                if on:
                    self.v[i] += 0.5 * dt * self.minv[i] * self.f[i]
        if on:
            self._wall_kick(dt)

    @ti.func
    def _wall_kick(self, dt: ti.f64):
        """V_a += dt/2 (F^c_a - F_a)/M for each mobile wall a (bit a-1 of ``mobile``).

        A wall that is not mobile keeps its velocity: 0 (held) or the one given by
        ``set_wall_velocity`` (driven kinematically). An engine built with its walls held
        (``_kicks`` False: no wall is ever mobile) has no kick compiled in.
        """
        if ti.static(self._kicks):
            mob = self.mobile[None]
            c = 0.5 * dt / self.par[_WALL_MASS]
            d = self.Fc[None] - self.F_app[None]
            if mob & 1:
                self.V[None][0] += c * d[0]
            if mob & 2:
                self.V[None][1] += c * d[1]

    @ti.func
    def _wall_kick_drift(self, dt: ti.f64):
        """The walls' half kick (mobile ones) and drift L += dt V (V = 0 for held walls);
        in a periodic cell also the drift lengths of the next step
        (:meth:`~granular.kernels.md.periodic.PeriodicCell._next_drift_box`)."""
        self._wall_kick(dt)
        self.L[None] += dt * self.V[None]
        if ti.static(self._periodic):
            self._next_drift_box(dt)

    @ti.func
    def _kick_drift_disc(self, i: ti.i32, dt: ti.f64, vi, fi, thr: ti.f64, box):
        """Half kick v + dt/2 F/m and drift of disc i (x written); returns (v, flag).

        flag: 0, 1 if the disc moved more than sqrt(thr) since the last build, 2 if its
        position is not finite. Every path kicks and drifts through this function.
        ``box``: the drift lengths of the step (periodic cell: s += dt v / L_d).
        """
        vi = vi + 0.5 * dt * self.minv[i] * fi
        xi = self._drift_to(self.x[i], vi, dt, box)
        self.x[i] = xi
        d2 = self._moved2(xi, self.x_ref[i], box)
        flag = 0
        if not d2 <= thr:
            flag = 1
            if not d2 < 1e300:
                flag = 2
        return vi, flag

    @ti.func
    def _kick_drift(self, dt: ti.f64, on: ti.i32):
        """First half kick then drift x += dt v, L += dt V (serial: with the disc check)."""
        thr = self.par[_MOVE2]
        box = self._drift_box()
        if ti.static(self._serial):
            if on:
                flag = 0
                for i in range(self.nd[None]):
                    vi, fl = self._kick_drift_disc(i, dt, self.v[i], self.f[i], thr, box)
                    self.v[i] = vi
                    flag = ti.max(flag, fl)
                if flag >= 1:
                    self.need[None] = 1
                if flag == 2:
                    self.halt[None] = _NONFINITE
        else:
            for i in range(self.nd[None]):
                if on:
                    vi, _ = self._kick_drift_disc(i, dt, self.v[i], self.f[i], thr, box)
                    self.v[i] = vi
        if on:
            self._wall_kick_drift(dt)

    @ti.func
    def _md_step(self, nbr: ti.template(), dt: ti.f64, damp: ti.f64, drift: ti.i32):
        """One velocity-Verlet step; resumes after the drift if the last one overflowed.

        ``drift`` (serial path): also take the first half kick and drift of the next
        step (discs in the force pass, walls here), leaving it pending; the next call
        then starts at the rebuild check, exactly as after an overflow.
        """
        go = self.halt[None] == _RUNNING and self.pending[None] == 0
        self._kick_drift(dt, go)
        if go:
            self.pending[None] = 1
        self._check(self.halt[None] == _RUNNING)
        self._build(nbr, self.need[None] == 1 and self.halt[None] == _RUNNING)
        on = self.halt[None] == _RUNNING
        self._forces(nbr, on, damp, self.f, self.wf, self.Fc, self.fmax2, True, dt, drift)
        self._kick(dt, on)
        if on:
            self.pending[None] = 0
            self.nsteps[None] += 1
        if ti.static(self._serial):
            if on and drift:
                self.pending[None] = 1
                self._wall_kick_drift(dt)   # as in _kick_drift

    @ti.func
    def _step(self, nbr: ti.template(), fire: ti.i32, dt: ti.f64, ftol: ti.f64,
              dt_max: ti.f64, more: ti.i32):
        """One MD step (fire = 0: dt, dashpot) or FIRE step (fire = 1: fire_dt, no dashpot).

        ``more``: another step of the same batch follows (serial MD fuses into it).
        """
        h = dt
        if fire:
            h = self.fire_dt[None]
        self._md_step(nbr, h, 1.0 - fire, more and not fire)
        self._fire_update(fire and self.halt[None] == _RUNNING, ftol, dt_max)

    @ti.kernel
    def _advance_serial(self, nbr: ti.template(), nsteps: ti.i32, fire: ti.i32, dt: ti.f64,
                        ftol: ti.f64, dt_max: ti.f64) -> ti.i32:
        """``nsteps`` steps in one serial loop; stops early on any halt code."""
        done = 0
        ti.loop_config(serialize=True)
        for k in range(nsteps):
            self._step(nbr, fire, dt, ftol, dt_max, k + 1 < nsteps)
            code = self.halt[None]
            if code == _OVERFLOW or code == _NONFINITE or code == _CELL_SMALL:
                break
            done += 1
            if code == _CONVERGED:
                break
        return done

    @ti.kernel
    def _advance_step(self, nbr: ti.template(), fire: ti.i32, dt: ti.f64, ftol: ti.f64,
                      dt_max: ti.f64):
        """One step with parallel particle loops (GPU); a no-op once halted."""
        self._step(nbr, fire, dt, ftol, dt_max, 0)
