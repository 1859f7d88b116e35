"""The MD engine: one set of Taichi fields and the kernels of every path, composed.

:class:`MDEngine` takes its fields and accessors from
:class:`~granular.kernels.md.fields.MDFields`, its Taichi functions from the modules
of :mod:`granular.kernels.md` (neighbour lists, contact forces, Verlet steps, the team
kernel, FIRE, diagnostics), and adds the construction and the batch loop that chooses
the kernel of each launch. Python crosses into Taichi once per batch of steps on the
CPU (once per step on a GPU, reading back every 1000 steps).
"""

import numpy as np
import taichi as ti

from granular.errors import GranularError, InputError
from granular.kernels import ensure_init, is_gpu
from granular.kernels.md.diagnostics import Diagnostics
from granular.kernels.md.fields import MDFields
from granular.kernels.md.forces import ContactForces
from granular.kernels.md.neighbours import NeighbourLists
from granular.kernels.md.parameters import (
    _CONVERGED,
    _NONFINITE,
    _OVERFLOW,
    _RUNNING,
    DT_FACTOR,
    NEIGHBOUR_CAPACITY,
    SKIN,
)
from granular.kernels.md.policy import _cpu_threads, _TeamPolicy, team_size
from granular.kernels.md.relaxation import FireRelaxation
from granular.kernels.md.state import _setup
from granular.kernels.md.team import TeamKernels
from granular.kernels.md.verlet import VerletSteps


@ti.data_oriented
class MDEngine(MDFields, Diagnostics, FireRelaxation, TeamKernels, VerletSteps,
               ContactForces, NeighbourLists):
    """Soft-disc MD and FIRE in the biaxial box; the physics is in :mod:`granular.kernels.md`.

    ``radii`` (N,), ``positions`` (N, 2), ``lengths`` (2,) start the state at rest.
    ``k_n``: contact stiffness (units p); ``damping``: zeta (0 conserves energy);
    ``dt``: explicit time step (else automatic, ``dt_factor``); ``wall_mass``: M of
    walls 1 and 2 (default sum_i m_i / sqrt(N), the mass of about one row of discs);
    ``forces``: (F1, F2); ``walls_mobile``: False holds the walls still, a pair of
    bools (wall 1, wall 2) chooses per wall (a held wall can be driven at a given
    speed, :meth:`set_wall_velocity`);
    ``skin``: Verlet skin; ``neighbour_capacity``: initial list length per disc;
    ``serial``: one kernel per batch (default on CPU) or one per step (default on GPU).
    ``threads``: CPU threads of the MD batches of the serial path (>= 2: the team
    kernel, 1: the one-thread kernel), at most Taichi's ``cpu_max_num_threads`` and the
    CPU count; default (None) :func:`team_size` threads, used adaptively (see
    :mod:`granular.kernels.md.policy`). Results do not depend on it, bit for bit.
    """

    def __init__(self, radii: np.ndarray, positions: np.ndarray, lengths: np.ndarray, *,
                 k_n: float = 1e5, damping: float = 0.0, dt: "float | None" = None,
                 dt_factor: float = DT_FACTOR, wall_mass: "float | None" = None,
                 forces: "tuple[float, float]" = (0.0, 0.0),
                 walls_mobile: "bool | tuple[bool, bool]" = True,
                 skin: float = SKIN, neighbour_capacity: int = NEIGHBOUR_CAPACITY,
                 serial: "bool | None" = None, threads: "int | None" = None):
        ensure_init()
        setup = _setup(radii, positions, lengths, k_n=k_n, damping=damping, dt=dt,
                       dt_factor=dt_factor, wall_mass=wall_mass, skin=skin)
        n = setup.n
        self._n = n
        self._k_n = setup.k_n
        self._dt = setup.dt
        self._t_stiff = setup.t_stiff   # shortest time scale of the contacts
        self._skin = setup.skin
        self._wall_mass = setup.wall_mass
        self._serial = (not is_gpu()) if serial is None else bool(serial)
        if threads is not None and not (isinstance(threads, (int, np.integer)) and threads >= 1):
            raise InputError(f"threads must be an integer >= 1, got {threads!r}")
        self._team = 1
        if self._serial:
            self._team = team_size(n) if threads is None else min(int(threads), _cpu_threads())
            self._team = max(1, min(self._team, n))
        self._team_fallbacks = 0   # batches the team could not gather for (one thread ran)
        self._team_gave_up = 0     # batches an adaptive team left early (too much spinning)
        self._policy = _TeamPolicy(adaptive=threads is None)
        self._rmax = float(setup.radii.max())
        # Cell grid capacity: four times the cells of the initial box (room for the box to
        # double along each axis); beyond that the kernel coarsens the grid instead.
        cell = 2.0 * self._rmax + self._skin
        box = setup.lengths
        self._cell_capacity = 4 * max(1, int(box[0] // cell)) * max(1, int(box[1] // cell)) + 16
        self._alloc_fields(max(1, int(neighbour_capacity)))
        self._load(setup, forces, damping, walls_mobile)
        self._primed: str | None = None   # force mode of self.f: None, "md" or "fire"

    def _check_halt(self, code: int) -> None:
        if code == _NONFINITE:
            raise GranularError("MD state became non-finite (time step too large for k_n "
                                f"and masses? dt = {self._dt:g})")

    def _prime(self, mode: str) -> None:
        """Build the list and evaluate forces of ``mode`` (md: with dashpot, fire: without)."""
        if self._primed == mode:
            return
        while True:
            self.halt[None] = _RUNNING
            self._evaluate(self._nbr, 1, 1.0 if mode == "md" else 0.0)
            code = int(self.halt[None])
            if code != _OVERFLOW:
                break
            self._grow()
        self._check_halt(code)
        self._primed = mode

    def _advance(self, fire: bool, nsteps: int, ftol: float = 0.0, dt_max: float = 0.0
                 ) -> "tuple[int, bool]":
        """Take up to ``nsteps`` MD or FIRE steps; return (steps taken, FIRE converged).

        CPU: one kernel launch per batch. GPU: one launch per step, with a read-back
        every 1000 steps. A neighbour overflow grows the lists and resumes the step.
        """
        left = nsteps
        while left > 0:
            self.halt[None] = _RUNNING
            if self._team > 1 and not fire:
                done = self._advance_team_batch(left)
            elif self._serial:
                done = int(self._advance_serial(self._nbr, left, int(fire), self._dt, ftol,
                                                dt_max))
            else:
                start = int(self.nsteps[None])
                for _ in range(min(left, 1000)):
                    self._advance_step(self._nbr, int(fire), self._dt, ftol, dt_max)
                done = int(self.nsteps[None]) - start
            left -= done
            code = int(self.halt[None])
            self._check_halt(code)
            if code == _OVERFLOW:
                self._grow()
            elif code == _CONVERGED:
                return nsteps - left, True
        return nsteps - left, False

    def run(self, nsteps: int) -> None:
        """Advance ``nsteps`` velocity-Verlet steps of damped MD (one launch on CPU)."""
        nsteps = int(nsteps)
        if nsteps < 0:
            raise InputError(f"nsteps must be >= 0, got {nsteps}")
        self._prime("md")
        self._advance(False, nsteps)

    def run_in_launches(self, nsteps: int, launch: int) -> None:
        """:meth:`run` of ``nsteps`` steps in launches of at most ``launch`` steps: the same
        trajectory bit for bit, with Python (and Ctrl-C) given control between launches."""
        launch = max(1, int(launch))
        for start in range(0, int(nsteps), launch):
            self.run(min(launch, int(nsteps) - start))
