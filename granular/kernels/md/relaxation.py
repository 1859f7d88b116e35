"""Relaxation of the MD engine to a static equilibrium: FIRE and damped MD.

FIRE (Bitzek et al., PRL 97, 170201, 2006) runs on the velocity-Verlet steps of
:mod:`granular.kernels.md.verlet` with the true masses and no dashpot, the velocity
mixing done by :meth:`FireRelaxation._fire_update` after each step, in the same
launch; :meth:`FireRelaxation.relax` instead runs damped MD until the forces balance.
"""

import math
from collections.abc import Callable

import numpy as np
import taichi as ti

from granular.errors import InputError
from granular.kernels.md.parameters import (
    _CONVERGED,
    FIRE_ALPHA0,
    FIRE_DT_MAX,
    FIRE_F_ALPHA,
    FIRE_F_DEC,
    FIRE_F_INC,
    FIRE_N_MIN,
)
from granular.kernels.md.state import RelaxResult


class FireRelaxation:
    """FIRE and damped relaxation of an engine (the host loops and the FIRE update),
    on the fields of :class:`granular.kernels.md.fields.MDFields`."""

    def relax(self, ftol: float, max_steps: int = 1_000_000, check_every: int = 2000
              ) -> RelaxResult:
        """Damped MD until ``residuals()`` meet ``ftol`` (walls too, when mobile).

        Checks every ``check_every`` steps; returns a :class:`RelaxResult`.
        """
        steps = 0
        while True:
            res = self.residuals()
            conv = self.forces_balanced(res["max_disc_force"], res["wall_imbalance"], ftol)
            if conv or steps >= max_steps:
                break
            chunk = min(int(check_every), int(max_steps) - steps)
            self.run(chunk)
            steps += chunk
        msg = "converged" if conv else f"no equilibrium within {max_steps} steps"
        return RelaxResult(conv, steps, res["max_disc_force"], res["wall_imbalance"], msg)

    def forces_balanced(self, fmax: float, imbalance: np.ndarray, ftol: float) -> bool:
        """max_i |F_i| = ``fmax`` <= ftol and |F^c_a - F_a| <= ftol for each mobile wall a."""
        mob = np.array(self.mobile_walls)
        return fmax <= ftol and bool(np.all(imbalance[mob] <= ftol))

    def fire(self, ftol: float, max_steps: int = 200_000, *, dt_max: "float | None" = None,
             check_every: int = 5000,
             callback: "Callable[[RelaxResult], bool | None] | None" = None,
             stop: "Callable[[], bool] | None" = None) -> RelaxResult:
        """Minimise U_el + W over disc positions and (if mobile) L1, L2 with FIRE.

        FIRE (Bitzek et al. 2006, N_min = 5, f_inc = 1.1, f_dec = 0.5, alpha0 = 0.1,
        f_alpha = 0.99) on velocity Verlet with the true masses and no dashpot; starts at
        min(dt, dt_max), capped by ``dt_max`` (default 0.7 sqrt(m_min / k_n), i.e. 7 MD
        steps at the default dt_factor). Stops when max_i |F_i| <= ftol and each
        mobile wall has |F^c_a - F_a| <= ftol (absolute forces, units p), or after
        ``max_steps``. Python sees the run every ``check_every`` steps, and then calls
        ``stop()`` (a request to end: no field is read for it) and
        ``callback(partial_result)``; a true return of either stops, unconverged, with
        ``stopped`` set. On convergence all velocities are set to 0, so the state is a
        static equilibrium.
        """
        ftol = float(ftol)
        dt_max = FIRE_DT_MAX * self._t_stiff if dt_max is None else float(dt_max)
        if not (math.isfinite(dt_max) and dt_max > 0):
            raise InputError(f"dt_max must be finite and positive, got {dt_max}")
        self._prime("fire")
        self.fire_dt[None] = min(self._dt, dt_max)
        self.fire_alpha[None] = FIRE_ALPHA0
        self.fire_npos[None] = 0
        steps = 0
        conv = self.forces_balanced(*self._last_residual(), ftol)
        stopped = False
        while not conv and steps < max_steps and not stopped:
            done, conv = self._advance(True, min(int(check_every), int(max_steps) - steps),
                                       ftol, dt_max)
            steps += done
            if stop is not None and not conv and stop():
                stopped = True
            elif callback is not None and not conv:
                fmax, imb = self._last_residual()
                stopped = bool(callback(RelaxResult(False, steps, fmax, imb, "running")))
        fmax, imb = self._last_residual()
        if conv:
            self._zero_velocities()
            self._primed = None   # the dashpot forces of self.f changed with v
            msg = "converged"
        elif stopped:
            msg = "stopped on request"
        else:
            msg = f"no equilibrium within {max_steps} steps"
        return RelaxResult(conv, steps, fmax, imb, msg, stopped)

    def _last_residual(self) -> "tuple[float, np.ndarray]":
        """(max_i |F_i|, |F^c - F|) of the last force evaluation of the current mode."""
        imb = np.abs(self.Fc[None].to_numpy() - self.F_app[None].to_numpy())
        return math.sqrt(float(self.fmax2[None])), imb

    @ti.func
    def _fire_update(self, on: ti.i32, ftol: ti.f64, dt_max: ti.f64):
        """FIRE after a velocity-Verlet step: P = F.v, mixing, step and alpha adaptation.

        v <- (1 - alpha) v + alpha |v| F/|F| if P > 0 (dt grows after N_min such steps),
        else v <- 0, dt <- f_dec dt, alpha <- alpha0. Norms run over every degree of
        freedom, the mobile walls with F = F^c - F_applied. Sets halt = converged when
        max_i |F_i| <= ftol and the mobile walls balance to ftol.
        """
        mob = self.mobile[None]
        p = 0.0
        vv = 0.0
        ff = 0.0
        if ti.static(not self._serial):
            if on:
                self.fire_sums[None] = ti.Vector([0.0, 0.0, 0.0])
        for i in range(self.nd[None]):
            if on:
                fi = self.f[i]
                vi = self.v[i]
                if ti.static(self._serial):
                    p += fi.dot(vi)
                    vv += vi.dot(vi)
                    ff += fi.dot(fi)
                else:
                    self.fire_sums[None] += ti.Vector([fi.dot(vi), vi.dot(vi), fi.dot(fi)])
        c1 = 0.0   # P <= 0: v = 0
        c2 = 0.0
        fw = self.Fc[None] - self.F_app[None]
        if on:
            if ti.static(not self._serial):
                sums = self.fire_sums[None]
                p = sums[0]
                vv = sums[1]
                ff = sums[2]
            if ti.static(self._kicks):   # no wall is ever mobile without them
                if mob:
                    mk = ti.Vector([ti.cast(mob & 1, ti.f64), ti.cast((mob >> 1) & 1, ti.f64)])
                    fw = fw * mk     # only mobile walls take part (x 1.0: the same bits)
                    vw = self.V[None] * mk
                    p += fw.dot(vw)
                    vv += vw.dot(vw)
                    ff += fw.dot(fw)
            alpha = self.fire_alpha[None]
            if p > 0.0:
                c1 = 1.0 - alpha
                if ff > 0.0:
                    c2 = alpha * ti.sqrt(vv / ff)
                if self.fire_npos[None] > FIRE_N_MIN:
                    self.fire_dt[None] = ti.min(self.fire_dt[None] * FIRE_F_INC, dt_max)
                    self.fire_alpha[None] = alpha * FIRE_F_ALPHA
                self.fire_npos[None] += 1
            else:
                self.fire_dt[None] *= FIRE_F_DEC
                self.fire_alpha[None] = FIRE_ALPHA0
                self.fire_npos[None] = 0
        for i in range(self.nd[None]):
            if on:
                self.v[i] = c1 * self.v[i] + c2 * self.f[i]
        if on:
            ok = self.fmax2[None] <= ftol * ftol
            if ti.static(self._kicks):
                if mob & 1:
                    self.V[None][0] = c1 * self.V[None][0] + c2 * fw[0]
                if mob & 2:
                    self.V[None][1] = c1 * self.V[None][1] + c2 * fw[1]
                imb = ti.abs(fw)   # 0 for walls that are not mobile
                if mob:
                    ok = ok and ti.max(imb[0], imb[1]) <= ftol
            if ok:
                self.halt[None] = _CONVERGED
