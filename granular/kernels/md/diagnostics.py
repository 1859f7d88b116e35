"""Diagnostics of the MD engine: forces, energies and equilibrium residuals on demand.

One launch of :meth:`Diagnostics._evaluate` evaluates the forces of the current state
into fields of their own (``fd``, ``Fcd``, ``diag``), so that a diagnostic never
changes the forces that the next step starts from; with ``prime`` it also rebuilds the
lists and sets those forces (how every run starts).
"""

import math

import numpy as np
import taichi as ti

from granular.kernels.md.parameters import _K_N, _RUNNING, _WALL_MASS


class Diagnostics:
    """Host accessors and the evaluation kernel, on the fields of
    :class:`granular.kernels.md.fields.MDFields`."""

    def _diagnose(self) -> None:
        self._prime("md" if self._primed is None else self._primed)
        self.halt[None] = _RUNNING
        self._evaluate(self._nbr, 0, 1.0)

    def forces(self) -> "tuple[np.ndarray, np.ndarray]":
        """(F (N, 2), F^c (2,)): net disc forces and contact forces on walls 1, 2 (in a
        periodic cell, the contact push F^c_a = A sigma_aa / L_a on the cell lengths).

        Evaluated at the current positions and velocities, dashpot included.
        """
        self._diagnose()
        return self.fd.to_numpy()[: self._n], self.Fcd[None].to_numpy().astype(np.float64)

    def energies(self) -> "dict[str, float]":
        """kinetic (discs + walls), kinetic_walls, elastic U_el, load W, total K + U_el + W."""
        self._diagnose()
        kd, kw, u = (float(self.diag[k]) for k in range(3))
        lengths = self.L[None].to_numpy()
        w = float(np.dot(self.F_app[None].to_numpy(), lengths))
        return {"kinetic": kd + kw, "kinetic_walls": kw, "elastic": u, "load": w,
                "total": kd + kw + u + w}

    def residuals(self) -> "dict[str, object]":
        """Equilibrium measures at the current state (dashpot included).

        max_disc_force: max_i |F_i|; wall_imbalance (2,): |F^c_a - F_a|;
        wall_forces (2,): F^c; kinetic: K (discs + walls).
        """
        self._diagnose()
        fc = self.Fcd[None].to_numpy().astype(np.float64)
        return {"max_disc_force": math.sqrt(float(self.diag[3])),
                "wall_imbalance": np.abs(fc - self.F_app[None].to_numpy()),
                "wall_forces": fc,
                "kinetic": float(self.diag[0]) + float(self.diag[1])}

    @ti.func
    def _evaluate_body(self, nbr: ti.template(), prime: ti.i32, damp: ti.f64):
        """prime = 1: rebuild, forces into f (damp scales zeta); always: diagnostics."""
        if prime and self.halt[None] == _RUNNING:
            self.need[None] = 1
        self._build(nbr, prime and self.halt[None] == _RUNNING)
        on = self.halt[None] == _RUNNING
        self._forces(nbr, on, damp, self.fd, self.wfd, self.Fcd, self.fmax2d, False, 0.0, 0)
        for i in range(self.nd[None]):
            if on and prime:
                self.f[i] = self.fd[i]
                self.wf[i] = self.wfd[i]
        if on and prime:
            self.Fc[None] = self.Fcd[None]
            self.fmax2[None] = self.fmax2d[None]
            self.pending[None] = 0
        kn = self.par[_K_N]
        box = self.L[None]
        if ti.static(self._serial):
            for i in range(self.nd[None]):
                self.e_disc[i] = 0.0
        for i in range(self.nd[None]):
            if on:
                xi = self.x[i]
                ri = self.rad[i]
                e = 0.0
                if ti.static(self._serial):
                    e = self.e_disc[i]   # terms of j < i, as for the forces
                for a in range(self.nbr_lo[i], self.nbr_n[i]):
                    j = nbr[i, a]
                    d = self._sep(xi, self.x[j], box)
                    s = ri + self.rad[j]
                    d2 = d.dot(d)
                    if d2 < s * s:
                        delta = s - ti.sqrt(d2)
                        ek = 0.25 * kn * delta * delta   # each pair counts for both discs
                        e += ek
                        if ti.static(self._serial):
                            self.e_disc[j] += ek
                if ti.static(not self._periodic):
                    hw = ti.Vector([box[0] - xi[0] - ri, box[1] - xi[1] - ri, xi[0] - ri,
                                    xi[1] - ri])   # gaps to walls 1, 2, 3, 4
                    for w in ti.static(range(4)):
                        if hw[w] < 0.0:
                            e += 0.5 * kn * hw[w] * hw[w]
                self.e_disc[i] = e
        for _ in range(1):
            if on:
                kd = 0.0
                u = 0.0
                for i in range(self.nd[None]):
                    kd += 0.5 * self.mass[i] * self.v[i].dot(self.v[i])
                    u += self.e_disc[i]
                self.diag[0] = kd
                self.diag[1] = 0.5 * self.par[_WALL_MASS] * self.V[None].dot(self.V[None])
                self.diag[2] = u
                self.diag[3] = self.fmax2d[None]

    @ti.kernel
    def _evaluate(self, nbr: ti.template(), prime: ti.i32, damp: ti.f64):
        """Prime the step (prime = 1) and fill the diagnostics fd, Fcd, diag."""
        if ti.static(self._serial):
            ti.loop_config(serialize=True)
            for _ in range(1):
                self._evaluate_body(nbr, prime, damp)
        else:
            self._evaluate_body(nbr, prime, damp)
