"""The MD engine: one set of Taichi fields and the kernels of every path, composed.

:class:`_MDKernels` takes its fields and accessors from
:class:`~granular.kernels.md.fields.MDFields`, its Taichi functions from the modules
of :mod:`granular.kernels.md` (neighbour lists, contact forces, Verlet steps, the team
kernel, FIRE, diagnostics), and adds the batch loop that chooses the kernel of each
launch. Python crosses into Taichi once per batch of steps on the CPU (once per step
on a GPU, reading back every 1000 steps).

Kernels compile once per process per size class. Taichi compiles the kernels of a
data-oriented object for that object, with the Python values they read and the shapes of
its fields built in; so the object that owns the fields and kernels, a kernel holder
(:class:`_MDKernels`), reads only its key from Python (:data:`_Key`: the disc slots of
its size class, the serial or parallel path, the team size, the cell slots, the
boundary, the features compiled in) and N, the list capacity and every physical
parameter from its fields. The public :class:`MDEngine` is a handle: it takes a free
holder of its key from a pool of this process (or makes one), clears and loads it
exactly as a new one would be, reads and writes every attribute on it, and gives it
back to the pool when it is garbage collected. A new engine of any N of a size class
and feature set seen before then launches kernels already compiled, and runs the same
trajectory, bit for bit, as in a fresh process.

Features a scene does not use are compiled out: the dashpot (``_dashpot``, in when the
engine starts with damping > 0) and the kicks of walls 1 and 2 (``_kicks``, in when a
wall starts mobile), chosen at construction (or asked for: ``dashpot=True``,
``wall_kicks=True``). Only the feature sets that runs ask for are compiled, at most
four per size class. What they save is measured by ``benchmarks.md.switches``
(docs/architecture.md, "Features a run does not use").

Size classes rather than kernels taking ndarray arguments (which Taichi compiles once
per element type and dimension, whatever the shape): the fields stay where every kernel
reads them, with no argument lists of ~40 arrays to thread through each function and
pay for at each launch; the price is memory for up to twice N discs (about 330 bytes per
disc slot) and one compilation per size class.
"""

import weakref
from collections.abc import Callable

import numpy as np
import taichi as ti

from granular.boundary import PERIODIC, check_boundary
from granular.errors import GranularError, InputError
from granular.kernels import ensure_init, epoch, is_gpu
from granular.kernels.md.diagnostics import Diagnostics
from granular.kernels.md.fields import MDFields
from granular.kernels.md.forces import ContactForces
from granular.kernels.md.neighbours import NeighbourLists
from granular.kernels.md.parameters import (
    _CELL_SMALL,
    _CONVERGED,
    _NONFINITE,
    _OVERFLOW,
    _RUNNING,
    DT_FACTOR,
    NEIGHBOUR_CAPACITY,
    SKIN,
    disc_slots,
)
from granular.kernels.md.periodic import PeriodicCell
from granular.kernels.md.policy import _cpu_threads, _TeamPolicy, team_size
from granular.kernels.md.relaxation import FireRelaxation
from granular.kernels.md.state import _check_cell, _features, _Setup, _setup
from granular.kernels.md.team import TeamKernels
from granular.kernels.md.verlet import VerletSteps

#: What fixes the shapes of a holder's fields and its compile-time branches:
#: (disc slots, serial path, team threads, cell slots, periodic cell, dashpot compiled
#: in, wall kicks compiled in).
_Key = tuple[int, bool, int, int, bool, bool, bool]

_pool: dict = {"epoch": -1, "free": {}}   # the Taichi epoch, free holders by key


def _cell_slots(cells: int, discs: int) -> int:
    """Cells a holder of ``discs`` disc slots allocates for a grid of at most ``cells``
    cells: the next power of two, and at least 8 ``discs`` (a packing of that many discs
    asks for about 2 per disc, a gas at a fifth of its density about 9), so that the boxes of
    one size class share a holder."""
    return max(8 * discs, 1 << max(4, int(cells - 1).bit_length()))


def _take(key: _Key) -> "_MDKernels":
    """A free holder of ``key`` from the pool, or a new one (the pool is emptied when
    Taichi was initialised again: the fields of older holders are gone)."""
    if _pool["epoch"] != epoch():
        _pool["epoch"], _pool["free"] = epoch(), {}
    free = _pool["free"].get(key)
    return free.pop() if free else _MDKernels(key)


def _give_back(key: _Key, holder: "_MDKernels", since: int) -> None:
    """Return ``holder`` (made under Taichi epoch ``since``) to the pool."""
    if since == _pool["epoch"] == epoch():
        _pool["free"].setdefault(key, []).append(holder)


def pooled_holders() -> "dict[_Key, int]":
    """Free kernel holders in the pool, by key (for tests and diagnostics)."""
    return {k: len(v) for k, v in _pool["free"].items() if v}


@ti.data_oriented
class _MDKernels(MDFields, Diagnostics, FireRelaxation, TeamKernels, VerletSteps,
                 ContactForces, NeighbourLists, PeriodicCell):
    """The fields and kernels of one key (size class, path, team, cells, boundary,
    features) and the batch loop; see the module.

    Made once per key (and per engine alive at the same time); :meth:`_start` loads
    an engine's state and parameters into it, new or reused.
    """

    def __init__(self, key: _Key):
        self._key = key
        (self._slots, self._serial, self._team, cell_slots, self._periodic, self._dashpot,
         self._kicks) = key
        self._alloc_fields(cell_slots)
        self._used = False

    def _start(self, setup: _Setup, cells: int, capacity: int,
               forces: "tuple[float, float]", damping: float,
               walls_mobile: "bool | tuple[bool, bool]", adaptive: bool) -> None:
        """Load an engine into the holder: every field as first allocated (zero; a reused
        holder is cleared, which compiles one kernel at its first reuse), then the state
        at rest, the loading and the parameters; the host-side state anew."""
        if self._used:   # new fields are zero already
            self._clear()
        self._used = True
        self._n = setup.n
        self._k_n = setup.k_n
        self._dt = setup.dt
        self._t_stiff = setup.t_stiff   # shortest time scale of the contacts
        self._skin = setup.skin
        self._wall_mass = setup.wall_mass
        self._team_fallbacks = 0   # batches the team could not gather for (one thread ran)
        self._team_gave_up = 0     # batches an adaptive team left early (too much spinning)
        self._policy = _TeamPolicy(adaptive=adaptive)
        self._alloc_neighbours(capacity)
        self._load(setup, cells, forces, damping, walls_mobile)
        self._primed: str | None = None   # force mode of self.f: None, "md" or "fire"

    def _check_halt(self, code: int) -> None:
        if code == _NONFINITE:
            raise GranularError("MD state became non-finite (time step too large for k_n "
                                f"and masses? dt = {self._dt:g})")
        if code == _CELL_SMALL:
            raise GranularError("the periodic cell became shorter than three cell-grid "
                                "cutoffs 3 (2 R_max + skin) along an axis, lengths "
                                f"{self.L[None].to_numpy().tolist()}")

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
        self._set_drift_box()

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

    def run_in_launches(self, nsteps: int, launch: int,
                        stop: "Callable[[], bool] | None" = None) -> int:
        """:meth:`run` of ``nsteps`` steps in launches of at most ``launch`` steps: the same
        trajectory bit for bit, with Python (and Ctrl-C) given control between launches,
        where ``stop()``, when given, is asked: True ends the run there. Returns the steps
        taken (fewer than ``nsteps`` only when stopped)."""
        launch, nsteps = max(1, int(launch)), int(nsteps)
        for start in range(0, nsteps, launch):
            if start and stop is not None and stop():
                return start
            self.run(min(launch, nsteps - start))
        return max(nsteps, 0)


class MDEngine(_MDKernels):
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
    ``boundary``: ``"walls"`` (the box, walls 3 and 4 at x = 0, y = 0) or ``"periodic"``
    (a periodic cell of lengths L1, L2, each at least 3 (2 R_max + skin); L is then the
    pair of massive degrees of freedom that walls 1, 2 are in the box, and every option
    that names a wall names a cell length; see :mod:`granular.kernels.md.periodic`).
    ``threads``: CPU threads of the MD batches of the serial path (>= 2: the team
    kernel, 1: the one-thread kernel), at most Taichi's ``cpu_max_num_threads`` and the
    CPU count; default (None) :func:`team_size` threads, used adaptively (see
    :mod:`granular.kernels.md.policy`). Results do not depend on it, bit for bit.
    ``dashpot``, ``wall_kicks``: compile the dashpot, and the equations of motion of
    walls 1 and 2 (of the cell lengths), into the kernels; by default each is compiled
    in only when the scene starts with it (``damping`` > 0, a mobile wall), and an
    engine without it refuses ``set_damping`` (> 0) or ``set_walls_mobile`` (True) with
    an InputError: pass True to change them later. Compiled out, a feature costs
    nothing, and runs that do not use it give the same bits either way.

    The engine works on a pooled kernel holder (see :mod:`granular.kernels.md.engine`):
    an engine of a size class already made in the process (any N up to 1024, then
    between powers of two) compiles nothing.
    """

    def __init__(self, radii: np.ndarray, positions: np.ndarray, lengths: np.ndarray, *,
                 k_n: float = 1e5, damping: float = 0.0, dt: "float | None" = None,
                 dt_factor: float = DT_FACTOR, wall_mass: "float | None" = None,
                 forces: "tuple[float, float]" = (0.0, 0.0),
                 walls_mobile: "bool | tuple[bool, bool]" = True,
                 skin: float = SKIN, neighbour_capacity: int = NEIGHBOUR_CAPACITY,
                 serial: "bool | None" = None, threads: "int | None" = None,
                 boundary: str = "walls", dashpot: "bool | None" = None,
                 wall_kicks: "bool | None" = None):
        periodic = check_boundary(boundary) == PERIODIC
        setup = _setup(radii, positions, lengths, k_n=k_n, damping=damping, dt=dt,
                       dt_factor=dt_factor, wall_mass=wall_mass, skin=skin)
        features = _features(damping, walls_mobile, dashpot, wall_kicks)
        if periodic:
            _check_cell(setup.lengths, 2.0 * float(setup.radii.max()) + setup.skin)
        ensure_init()
        n = setup.n
        serial = (not is_gpu()) if serial is None else bool(serial)
        if threads is not None and not (isinstance(threads, (int, np.integer)) and threads >= 1):
            raise InputError(f"threads must be an integer >= 1, got {threads!r}")
        team = 1
        if serial:
            team = team_size(n) if threads is None else min(int(threads), _cpu_threads())
            team = max(1, min(team, n))
        # Cell grid capacity: four times the cells of the initial box (room for the box to
        # double along each axis); beyond that the kernel coarsens the grid instead.
        cell = 2.0 * float(setup.radii.max()) + setup.skin
        box = setup.lengths
        cells = 4 * max(1, int(box[0] // cell)) * max(1, int(box[1] // cell)) + 16
        slots = disc_slots(n)
        key = (slots, serial, team, _cell_slots(cells, slots), periodic, *features)
        holder = _take(key)
        holder._start(setup, cells, max(1, int(neighbour_capacity)), forces, damping,
                      walls_mobile, adaptive=threads is None)
        object.__setattr__(self, "_holder", holder)
        weakref.finalize(self, _give_back, key, holder, epoch()).atexit = False

    def __getattribute__(self, name: str) -> object:
        if name == "_holder" or name.startswith("__"):
            return object.__getattribute__(self, name)
        return getattr(object.__getattribute__(self, "_holder"), name)

    def __setattr__(self, name: str, value: object) -> None:
        setattr(object.__getattribute__(self, "_holder"), name, value)

    def __delattr__(self, name: str) -> None:
        delattr(object.__getattribute__(self, "_holder"), name)
