"""MD: soft-contact molecular dynamics under the loading path (docs/md.md).

The rigid sample becomes a soft one: unilateral elastic contacts f = K_N delta
(delta the overlap, K_N = ``k_n`` p; force in units of p times the unit length),
a normal dashpot of damping ratio ``damping``, and walls 1 and 2 of mass M
pushed by the loading path's forces (F1, F2) = ``loading.wall_forces(q)``. The
dynamics is :class:`granular.kernels.md.MDEngine` (Taichi, velocity Verlet,
many steps per launch).

One increment (``advance(q_target)``): set the forces of q_target, integrate
until equilibrium, yield one :class:`Rearrangement`. Equilibrium means, with
the force unit p<d> (p the path's pressure, <d> the mean diameter):

* every disc: |F_i| <= tol p<d> (net force, dashpot included; the velocities are
  then zeroed, so it is the elastic force of the state that is reported);
* every force-controlled wall: |F^c_a - F_a| <= tol p<d>;
* kinetic energy K <= tol U_el (U_el the elastic energy of the contacts). The
  stricter K <= N (tol p<d>)^2 / (2 K_N), an oscillation of force amplitude
  tol p<d> at every disc, is not reachable in practice: rattlers fly free in their
  cages and lose energy only when they hit a neighbour.

It is checked (a Taichi reduction) every ``check_every`` steps, or a quarter of
the steps taken so far in the increment if that is smaller, at least 50. A
budget of ``max_steps`` steps per increment that runs out ends the increment
anyway: the Rearrangement then has ``diagnostics["equilibrium"] = 0.0`` (1.0
otherwise) and the environment answers ``truncated=True`` with the figures in
``info["truncated"]``; the next increment starts from that state.

Force-carrying contacts, with hysteresis so that a weak contact whose force
crosses the resolution tol p<d> of the equilibrium does not flicker: a pair
becomes force-carrying when its elastic force K_N delta exceeds tol p<d>, and
stays so until it no longer overlaps at all. ``lost`` and ``gained`` of a
Rearrangement compare these sets before and after the increment, so C = len(lost)
is the paper's number of contacts lost in one increment.

Strain control (``loading.control == "strain"``): wall 2 is held and driven at
the constant speed that takes L2 to ``loading.wall2_length(q_target)`` in the
time |dq| / ``loading.strain_rate``, then set there exactly and held while the
rest relaxes; wall 1 stays force-controlled. ``diagnostics["F2"]`` is the
measured contact force on wall 2 and ``diagnostics["sigma22"] = F2 / L1^0``, the
stress in the convention of the stress-controlled paths (F2 = (p + q) L1^0).

Periodic samples (``packing.boundary == "periodic"``): the engine runs in the periodic
cell (:mod:`granular.kernels.md.periodic`), the cell lengths L1, L2 taking the place of
walls 1 and 2 under the same forces (stress control) or the same drive of L2 (strain
control); contacts are minimum-image pairs, and the state's positions are wrapped into
the cell. A rigid translation changes no force, and nothing pins it: the result does
not depend on where the sample sits in the cell.

Stopping: the relaxation of one increment, or of the reset, can take minutes (damped
relaxation at N = 1024). Between two batches of MD steps (at most ``check_every``
steps apart) the driver asks the environment's stop request
(:attr:`~granular.drivers.base.Driver.should_stop`); when it answers True the increment is
abandoned whole: the state goes back to the one it started from and
:class:`~granular.errors.StopRequested` is raised, so that nothing half-relaxed is ever
reported or checkpointed, and a run resumed from its last checkpoint repeats that
increment exactly.

Reset: the rigid sample has every contact exactly closed, hence no force;
:meth:`MDDriver.reset` relaxes it under the load of q first (the elastic
compression, about p/K_N in strain, is part of the first increment's strain as
the environment measures it from the rigid lengths L^0).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np

from granular import geometry
from granular.boundary import PERIODIC, WALLS, wrap
from granular.drivers.base import (
    Driver,
    DriverState,
    Rearrangement,
    check_count,
    check_positive,
)
from granular.errors import ConvergenceError, InputError, StopRequested
from granular.loading.base import LoadingPath
from granular.packing import Packing
from granular.tolerances import PACKING_OVERLAP_TOL

#: Fewest steps between two equilibrium checks.
MIN_CHECK = 50
#: Largest soft overlap (in largest diameters) a state may report as its own tolerance.
_MAX_SOFT_OVERLAP = 0.1


class EquilibriumError(ConvergenceError):
    """The soft sample did not reach equilibrium within the step budget (at reset)."""


def pair_set(i: np.ndarray, j: np.ndarray) -> set[tuple[int, int]]:
    """The contact pairs (i, j) as a set of int tuples."""
    return {(int(a), int(b)) for a, b in zip(i, j, strict=True)}


def pairs_array(pairs: set[tuple[int, int]]) -> np.ndarray:
    """A set of pairs as a sorted (k, 2) int64 array."""
    if not pairs:
        return np.zeros((0, 2), dtype=np.int64)
    return np.array(sorted(pairs), dtype=np.int64)


class MDDriver(Driver):
    """Damped soft-contact MD to equilibrium after each increment. Options:

    ``k_n`` contact stiffness in units of p (1e5); ``damping`` normal dashpot ratio
    zeta (0.5); ``dt_factor`` time step in units of sqrt(m_min / K_N) (0.1);
    ``tol`` equilibrium tolerance in units of p<d> (1e-5); ``wall_mass`` mass of
    walls 1 and 2 (None: sum_i m_i / sqrt(N)); ``max_steps`` step budget of one
    increment (2_000_000); ``check_every`` most steps between equilibrium checks
    (2000); ``threads`` CPU threads of the engine (None: its adaptive default);
    ``relax`` how an increment is relaxed: "damped" (the damped dynamics) or "fire"
    (FIRE minimisation of U_el + W on the same engine, no dashpot).
    See ``docs/md.md`` for what each one trades.
    """

    name = "md"
    supports_unloading = True
    boundaries = (WALLS, PERIODIC)
    defaults: dict[str, Any] = {"k_n": 1e5, "damping": 0.5, "dt_factor": 0.1, "tol": 1e-5,
                                "wall_mass": None, "max_steps": 2_000_000,
                                "check_every": 2000, "threads": None, "relax": "fire"}

    def validate_options(self, options: dict[str, Any]) -> None:
        """k_n, dt_factor, tol positive; damping >= 0; wall_mass None or > 0; counts >= 1."""
        for key in ("k_n", "dt_factor", "tol"):
            check_positive("md", key, options[key])
        d = options["damping"]
        if not (isinstance(d, (int, float)) and math.isfinite(d) and d >= 0):
            raise InputError(f"md option damping must be >= 0, got {d!r}")
        if options["wall_mass"] is not None:
            check_positive("md", "wall_mass", options["wall_mass"])
        for key in ("max_steps", "check_every"):
            check_count("md", key, options[key])
        if options["relax"] not in ("damped", "fire"):
            raise InputError(f"md option relax must be 'damped' or 'fire', got "
                             f"{options['relax']!r}")
        if options["threads"] is not None:
            check_count("md", "threads", options["threads"])

    # ------------------------------------------------------------------ set-up
    def reset(self, packing: Packing, loading: LoadingPath, q: float = 0.0) -> None:
        """Build the soft sample from ``packing`` and relax it under the load of ``q``.

        Raises :class:`EquilibriumError` if that takes more than ``max_steps``.
        """
        self._build(packing, loading, q)
        if self.control == "strain":
            self._drive_wall2(float(loading.wall2_length(self.q)), 0.0)
        ok, diag = self._equilibrate()
        if not ok:
            raise EquilibriumError(f"md reset: no equilibrium of the soft sample within "
                                   f"{self.options['max_steps']} steps ({_describe(diag)})")
        self._contacts = pair_set(*self._force_carrying()[1:3])

    def reset_to_restore(self, packing: Packing, loading: LoadingPath) -> None:
        """The engine of ``packing`` under ``loading``, not relaxed: :meth:`restore` puts
        the whole state in (a resumed run skips the reset's relaxation, which can take
        minutes, and goes on bit for bit as from a full reset)."""
        self._build(packing, loading, 0.0)

    def _build(self, packing: Packing, loading: LoadingPath, q: float) -> None:
        """The checks of :meth:`reset`, the soft sample of ``packing`` at rest in a new
        engine under the load of ``q``, and the counters at zero."""
        from granular.kernels.md import MDEngine

        q = self.check_reset(packing, loading, q)
        control = getattr(loading, "control", "stress")
        if control not in ("stress", "strain"):
            raise InputError(f"loading path {loading.name!r} has control {control!r}; the md "
                             "driver follows 'stress' or 'strain'")
        if control == "strain":
            rate = float(loading.strain_rate)
            if not (math.isfinite(rate) and rate > 0):
                raise InputError(f"strain-controlled path {loading.name!r} needs a positive "
                                 f"strain_rate (dq per unit MD time), got {rate!r}")
        opts = self.options
        self.loading = loading
        self.control = control
        self.radii = packing.radii.copy()
        self.n = packing.n
        self.periodic = packing.boundary == PERIODIC
        self.q = float(q)
        self.force_unit = loading.p * packing.mean_diameter
        self.k_n = float(opts["k_n"]) * loading.p
        f1, f2 = loading.wall_forces(self.q)
        self.engine = None   # the last engine gives its kernels back to the pool first
        self.engine = MDEngine(self.radii, packing.positions, packing.lengths, k_n=self.k_n,
                               damping=float(opts["damping"]),
                               dt_factor=float(opts["dt_factor"]), wall_mass=opts["wall_mass"],
                               forces=(f1, f2), walls_mobile=(True, control == "stress"),
                               threads=opts["threads"], boundary=packing.boundary)
        self.steps_total = 0
        self._contacts: set[tuple[int, int]] = set()
        self._cache: tuple[np.ndarray, ...] | None = None

    # ------------------------------------------------------------------ stepping
    def advance(self, q_target: float) -> Iterator[Rearrangement]:
        """Apply the load of ``q_target``, relax, and yield the increment's Rearrangement.

        A zero increment yields nothing. Without equilibrium within the budget the
        Rearrangement still comes, flagged ``diagnostics["equilibrium"] = 0.0``. Where
        a stop request may come (:attr:`should_stop` set), the state is first copied
        (:meth:`checkpoint`, a host copy of the engine's arrays); a request that comes
        during the relaxation restores it and raises StopRequested.
        """
        q_target = self.check_target(q_target)
        if q_target == self.q:
            return
        start = None if self.should_stop is None else self.checkpoint()
        try:
            ok, diag = self._relax_to(q_target)
        except StopRequested:
            self.restore(start)   # abandoned whole: the state the step started from
            raise
        self.q = q_target
        old = self._contacts
        u, i, j, _ = self._force_carrying(old)
        now = pair_set(i, j)
        lost, gained = old - now, now - old
        self._contacts = now
        yield Rearrangement(q=q_target, lengths=u[-2:].copy(), lost=pairs_array(lost),
                            gained=pairs_array(gained), iterations=1,
                            diagnostics={**diag, "equilibrium": 1.0 if ok else 0.0})

    def _relax_to(self, q_target: float) -> tuple[bool, dict[str, float]]:
        """The load of ``q_target`` (strain control: wall 2 driven to its length), then
        :meth:`_equilibrate`; (converged, diagnostics), the drive's steps counted in."""
        eng = self.engine
        f1, f2 = self.loading.wall_forces(q_target)
        drive_steps = 0
        if self.control == "strain":
            eng.set_forces(f1, eng.applied_forces[1])
            duration = abs(q_target - self.q) / float(self.loading.strain_rate)
            drive_steps = self._drive_wall2(float(self.loading.wall2_length(q_target)),
                                            duration)
        else:
            eng.set_forces(f1, f2)
        ok, diag = self._equilibrate()
        diag["steps"] += drive_steps
        return ok, diag

    def _drive_wall2(self, l2_target: float, duration: float) -> int:
        """Move held wall 2 to ``l2_target`` at constant speed over ``duration``; hold it.

        The discs follow dynamically meanwhile; L2 is then set to the target exactly
        (the last step's round-off) and the speed to 0. Returns the steps taken. A stop
        request between two launches (:meth:`check_stop`) raises StopRequested.
        """
        eng = self.engine
        st = eng.state()
        dl = l2_target - float(st.lengths[1])
        nsteps = int(math.ceil(duration / eng.dt - 1e-9)) if duration > 0 else 0
        if nsteps > 0 and dl != 0.0:
            eng.set_wall_velocity(2, dl / (nsteps * eng.dt))
            # Ctrl-C and the stop request between launches
            done = eng.run_in_launches(nsteps, self.options["check_every"], self.should_stop)
            if done < nsteps:
                raise StopRequested(f"md: stopped on request, {done} steps into the drive "
                                    "of wall 2")
            self.steps_total += nsteps
        lengths = eng.state().lengths
        lengths[1] = l2_target
        eng.set_state(lengths=lengths)   # also holds wall 2 still again (V2 = 0)
        return nsteps if dl != 0.0 else 0

    def _equilibrate(self) -> tuple[bool, dict[str, float]]:
        """Damped MD (or FIRE) until the equilibrium criterion holds or the budget is
        spent.

        Returns (converged, diagnostics); on convergence every velocity is set to 0. The
        stop request is asked between two batches (every ``check_every`` steps at most:
        :meth:`check_stop`, FIRE's ``stop``); StopRequested leaves the engine between
        two batches.
        """
        eng = self.engine
        opts = self.options
        self._cache = None
        ftol = float(opts["tol"]) * self.force_unit
        budget, cap = int(opts["max_steps"]), int(opts["check_every"])
        steps = 0
        t_md = 0.0
        if opts["relax"] == "fire":
            fr = eng.fire(ftol, max_steps=budget, check_every=cap, stop=self.should_stop)
            if fr.stopped:
                raise StopRequested(f"md: stopped on request, {fr.steps} FIRE steps into "
                                    "a relaxation")
            steps = fr.steps
            t_md = math.nan   # FIRE's time steps vary
        while True:
            res = eng.residuals()
            imb = np.asarray(res["wall_imbalance"])
            fmax, kin = float(res["max_disc_force"]), float(res["kinetic"])
            ok = eng.forces_balanced(fmax, imb, ftol)
            if ok and kin > 0.0:
                ok = kin <= float(opts["tol"]) * eng.energies()["elastic"]
            finite = math.isfinite(fmax) and math.isfinite(kin)
            if ok or steps >= budget or not finite or opts["relax"] == "fire":
                break
            self.check_stop()
            chunk = min(budget - steps, cap, max(MIN_CHECK, steps // 4))
            eng.run(chunk)
            steps += chunk
            t_md += chunk * eng.dt
        self.steps_total += steps
        if ok and opts["relax"] == "damped":   # FIRE has zeroed them already
            eng.set_state(velocities=np.zeros((self.n, 2)), wall_velocities=np.zeros(2))
        fc = np.asarray(res["wall_forces"], dtype=np.float64)
        l10 = float(self.loading.lengths0[0])
        diag = {"steps": float(steps), "md_time": t_md, "max_force": fmax / self.force_unit,
                "wall1_imbalance": float(imb[0]) / self.force_unit,
                "wall2_imbalance": float(imb[1]) / self.force_unit,
                "kinetic": kin, "F1": float(fc[0]), "F2": float(fc[1]),
                "sigma22": float(fc[1]) / l10 if math.isfinite(l10) else math.nan}
        return ok, diag

    # ------------------------------------------------------------------ state
    def _force_carrying(self, previous: set[tuple[int, int]] | None = None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(u, i, j, f): the configuration and its force-carrying pairs with their forces.

        A pair carries force if K_N delta > tol p<d>, or if it overlaps at all and was
        carrying before (``previous``, default the current set): see the module
        docstring. Cached until the engine's state changes (advance, restore).
        """
        if self._cache is None:
            previous = self._contacts if previous is None else previous
            st = self.engine.state()
            pos = wrap(st.positions, st.lengths)[0] if self.periodic else st.positions
            i, j, shift = geometry.find_contact_pairs(self.radii, pos, st.lengths, 0.0,
                                                      self.periodic)
            u = np.concatenate([pos.ravel(), st.lengths])
            f = -self.k_n * geometry.gaps(self.radii, u, i, j, shift)
            keep = f > float(self.options["tol"]) * self.force_unit
            if previous:
                was = np.array([(int(a), int(b)) in previous for a, b in
                                zip(i, j, strict=True)], dtype=bool)
                keep |= was & (f > 0.0)
            self._cache = (u, i[keep], j[keep], f[keep])
        return self._cache

    def state(self) -> DriverState:
        """Configuration, force-carrying contacts and their elastic forces K_N delta.

        Soft contacts overlap: the state's ``overlap_tol`` is the elastic overlap
        delta = f / K_N of its largest force (at least that of the force threshold
        tol p<d>) in units of the largest diameter, as :class:`Packing` counts it,
        capped at 0.1 so that a state gone wrong still fails validation.
        """
        u, i, j, f = self._force_carrying()
        f_top = max(float(f.max()) if f.size else 0.0,
                    float(self.options["tol"]) * self.force_unit)
        d_max = 2.0 * float(self.radii.max())
        overlap = min(f_top / self.k_n / d_max * (1.0 + 1e-6), _MAX_SOFT_OVERLAP)
        return DriverState(u.copy(), i.copy(), j.copy(), f.copy(), self.q,
                           max(PACKING_OVERLAP_TOL, overlap))

    def checkpoint(self) -> dict[str, np.ndarray]:
        """Positions, velocities, lengths, wall speeds, q and the contact set (and in a
        periodic cell the scaled positions, which restore the state bit for bit)."""
        st = self.engine.state()
        out = {"positions": st.positions, "velocities": st.velocities, "lengths": st.lengths,
               "wall_velocities": st.wall_velocities, "q": np.array(self.q),
               "forces": np.array(self.engine.applied_forces),
               "contacts": pairs_array(self._contacts),
               "steps_total": np.array(self.steps_total, dtype=np.int64)}
        if self.periodic:
            out["scaled_positions"] = self.engine.scaled_positions
        return out

    def restore(self, data: dict[str, np.ndarray]) -> None:
        """Inverse of :meth:`checkpoint` (after ``reset`` with the same packing)."""
        need = {"positions", "velocities", "lengths", "wall_velocities", "q", "forces",
                "contacts"}
        missing = need - set(data)
        if missing:
            raise InputError(f"not an md checkpoint: missing {sorted(missing)}")
        eng = self.engine
        self._cache = None
        if self.periodic and "scaled_positions" in data:
            eng.set_state(scaled_positions=data["scaled_positions"],
                          velocities=data["velocities"], lengths=data["lengths"],
                          wall_velocities=data["wall_velocities"])
        else:
            eng.set_state(positions=data["positions"], velocities=data["velocities"],
                          lengths=data["lengths"], wall_velocities=data["wall_velocities"])
        f = np.asarray(data["forces"], dtype=np.float64)
        eng.set_forces(float(f[0]), float(f[1]))
        self.q = float(np.asarray(data["q"]))
        c = np.asarray(data["contacts"], dtype=np.int64).reshape(-1, 2)
        self._contacts = pair_set(c[:, 0], c[:, 1])
        self.steps_total = int(np.asarray(data.get("steps_total", 0)))


def _describe(diag: dict[str, float]) -> str:
    """A short text of the equilibrium figures of a diagnostics dict."""
    return (f"max disc force {diag['max_force']:.3g} p<d>, wall imbalance "
            f"{diag['wall1_imbalance']:.3g}/{diag['wall2_imbalance']:.3g} p<d>, kinetic "
            f"{diag['kinetic']:.3g}, after {int(diag['steps'])} steps")
