"""The Taichi fields of the MD engine and their host-side accessors.

:class:`MDFields` allocates one set of fields for N discs, the two walls and the team
of CPU threads, and holds everything that reads or writes them from Python: the state
(:meth:`MDFields.state`, :meth:`MDFields.set_state`), the loading (applied forces,
mobile or driven walls, damping) and read-only properties. The kernels that work on
the fields are in the sibling modules; :class:`granular.kernels.md.MDEngine` composes
them.
"""

import math

import numpy as np
import taichi as ti
from taichi.lang.field import Field
from taichi.lang.matrix import MatrixField

from granular.errors import InputError
from granular.kernels.md.parameters import (
    _CELL_MIN,
    _HALF_SKIN,
    _K_N,
    _MOVE2,
    _NPAR,
    _SKIN,
    _WALL_MASS,
    list_slots,
)
from granular.kernels.md.periodic import PERIODIC_LENGTH, PERIODIC_MOVE
from granular.kernels.md.state import MDState, _as_array, _check_cell, _mobile_bits, _Setup


class MDFields:
    """Fields and accessors of an engine of ``self._n`` discs (see the module docstring).

    The kernel holder sets ``_slots`` (discs the fields hold, at least N) and ``_team``
    (threads of the team kernel) before :meth:`_alloc_fields`, and ``_n``, ``_dt``,
    ``_k_n``, ``_skin``, ``_wall_mass``, ``_serial``, ``_primed``, ``_dashpot``, ``_kicks``
    that the accessors read.
    What the kernels read of the engine is in fields, set by :meth:`_load`: N in ``nd``,
    the neighbour slots in use per disc in ``ncap``, the physical parameters in ``par``
    (slots in :mod:`granular.kernels.md.parameters`), the grid's cells in ``ncells``; so
    kernels compiled for one engine serve every later engine of the same size class
    (every N up to ``_slots``), whatever its list capacity.
    """

    def _alloc_fields(self, cell_slots: int) -> None:
        """Allocate every field but the neighbour list; ``cell_slots`` cells at most."""
        n = self._slots
        self.par = ti.field(ti.f64, shape=_NPAR)
        self.nd = ti.field(ti.i32, shape=())               # N, the discs in use
        self.ncap = ti.field(ti.i32, shape=())             # list entries per disc in use
        self.ncells = ti.field(ti.i32, shape=())           # cells of the grid, at most
        self.x = ti.Vector.field(2, ti.f64, shape=n)
        self.v = ti.Vector.field(2, ti.f64, shape=n)
        self.f = ti.Vector.field(2, ti.f64, shape=n)       # forces of the last step
        self.fd = ti.Vector.field(2, ti.f64, shape=n)      # forces of the diagnostics
        self.wf = ti.Vector.field(2, ti.f64, shape=n)      # disc i on walls 1 (x), 2 (y)
        self.wfd = ti.Vector.field(2, ti.f64, shape=n)
        self.x_ref = ti.Vector.field(2, ti.f64, shape=n)   # positions at the last build
        self.rad = ti.field(ti.f64, shape=n)
        self.mass = ti.field(ti.f64, shape=n)
        self.minv = ti.field(ti.f64, shape=n)              # 1 / m_i
        self.e_disc = ti.field(ti.f64, shape=n)            # per-disc diagnostics scratch
        self.facc = ti.Vector.field(2, ti.f64, shape=n)    # serial: pair forces of j < i
        self.wacc = ti.Vector.field(2, ti.f64, shape=n)    # periodic: virials of j < i
        self.nbr_n = ti.field(ti.i32, shape=n)
        self.nbr_lo = ti.field(ti.i32, shape=n)            # lower-cross entries (team)
        self.wflag = ti.field(ti.i32, shape=n)             # bit 0: wall 1, bit 1: wall 2
        self.cell_of = ti.field(ti.i32, shape=n)
        self.order = ti.field(ti.i32, shape=n)
        self.cell_start = ti.field(ti.i32, shape=cell_slots + 1)
        self.cell_fill = ti.field(ti.i32, shape=cell_slots)
        self.wlist = ti.field(ti.i32, shape=(2, n))        # discs flagged near walls 1, 2
        self.wcount = ti.field(ti.i32, shape=2)
        self.L = ti.Vector.field(2, ti.f64, shape=())
        self.V = ti.Vector.field(2, ti.f64, shape=())
        self.L_ref = ti.Vector.field(2, ti.f64, shape=())
        self.Ld = ti.Vector.field(2, ti.f64, shape=())      # periodic: drift lengths
        self.F_app = ti.Vector.field(2, ti.f64, shape=())
        self.Fc = ti.Vector.field(2, ti.f64, shape=())     # contact forces on walls 1, 2
        self.Fcd = ti.Vector.field(2, ti.f64, shape=())
        self.fmax2 = ti.field(ti.f64, shape=())            # max_i |F_i|^2, last step
        self.fmax2d = ti.field(ti.f64, shape=())
        self.zeta = ti.field(ti.f64, shape=())
        self.mobile = ti.field(ti.i32, shape=())
        self.halt = ti.field(ti.i32, shape=())
        self.need = ti.field(ti.i32, shape=())              # rebuild the list this step
        self.pending = ti.field(ti.i32, shape=())           # drift done, forces not yet
        self.max_count = ti.field(ti.i32, shape=())
        self.nsteps = ti.field(ti.i64, shape=())
        self.nrebuilds = ti.field(ti.i64, shape=())
        self.diag = ti.field(ti.f64, shape=4)               # K_discs, K_walls, U_el, |F|max^2
        self.fire_sums = ti.Vector.field(3, ti.f64, shape=())   # F.v, v.v, F.F
        self.fire_dt = ti.field(ti.f64, shape=())
        self.fire_alpha = ti.field(ti.f64, shape=())
        self.fire_npos = ti.field(ti.i32, shape=())
        # team kernel: barrier counter, rendezvous (arrivals, verdict), steps done,
        # per-thread flags (rebuild 1 / non-finite 2) and max |F|^2
        self.bar = ti.field(ti.i64, shape=())
        self.sync = ti.field(ti.i32, shape=2)
        self.team_done = ti.field(ti.i32, shape=())
        self.tflag = ti.field(ti.i32, shape=self._team)
        self.tfm = ti.field(ti.f64, shape=self._team)
        self.tspin = ti.field(ti.i64, shape=self._team)    # spins in barriers so far
        by_shape: dict[tuple, list] = {(): []}   # every field so far, by shape
        for v in vars(self).values():
            if isinstance(v, Field):
                by_shape.setdefault(tuple(v.shape), []).append(v)
        self._cleared_shapes = list(by_shape)
        self._cleared = list(by_shape.values())
        self._nbr_lists: dict[int, object] = {}   # neighbour lists by row length, kept

    def _alloc_neighbours(self, capacity: int) -> None:
        """Use ``capacity`` neighbour slots per disc (``ncap``), in a list field whose
        rows hold :func:`list_slots` (``capacity``) entries, all zero.

        Each row length has one list field, made on first use and kept: the kernels take
        it as a template argument and read the capacity in use from ``ncap``, so a list
        that grows within its rows, or a later engine of this holder, reuses the kernels
        compiled for that field.
        """
        slots = list_slots(capacity)
        nbr = self._nbr_lists.get(slots)
        if nbr is None:
            nbr = self._nbr_lists[slots] = ti.field(ti.i32, shape=(self._slots, slots))
        nbr.fill(0)   # new too: the fill kernel is compiled once per list, not per engine
        self._nbr = nbr
        self._capacity = capacity
        self.ncap[None] = capacity

    def _grow(self) -> None:
        """Enlarge the neighbour capacity after an overflow (a new list field, and its
        kernels, only when it passes the rows of the present one: :func:`list_slots`)."""
        need = int(self.max_count[None])
        self._alloc_neighbours(max(need + 4, int(1.5 * self._capacity)))
        self.need[None] = 1

    @ti.kernel
    def _clear(self):
        """Zero every field but the neighbour lists, as they are when first allocated."""
        for fld in ti.static(self._cleared[0]):   # 0-d fields
            self._zero(fld, None)
        for k in ti.static(range(1, len(self._cleared))):   # one loop per shape
            for idx in ti.grouped(ti.ndrange(*self._cleared_shapes[k])):
                for fld in ti.static(self._cleared[k]):
                    self._zero(fld, idx)

    @ti.func
    def _zero(self, fld: ti.template(), idx: ti.template()):
        if ti.static(isinstance(fld, MatrixField)):
            fld[idx] = ti.Vector.zero(fld.dtype, fld.n)
        else:
            fld[idx] = 0

    def _load(self, setup: _Setup, cells: int, forces: "tuple[float, float]", damping: float,
              walls_mobile: "bool | tuple[bool, bool]") -> None:
        """Fill the fields with a state at rest, the loading and the physical parameters
        (from :func:`_setup`; ``cells``: the most cells of the grid)."""
        skin = setup.skin
        par = np.zeros(_NPAR)
        par[_K_N], par[_SKIN] = setup.k_n, skin
        move, length = 0.5 * skin, 0.5 * skin   # a disc's move, a length's change
        if self._periodic:   # see granular.kernels.md.periodic, "Rebuild check"
            move, length = PERIODIC_MOVE * skin, PERIODIC_LENGTH * skin
        par[_HALF_SKIN], par[_MOVE2], par[_WALL_MASS] = length, move**2, setup.wall_mass
        par[_CELL_MIN] = 2.0 * float(setup.radii.max()) + skin
        self.par.from_numpy(par)
        self.nd[None] = self._n
        self.ncells[None] = int(cells)
        self.rad.from_numpy(self._padded(setup.radii))
        self.mass.from_numpy(self._padded(setup.mass))
        self.minv.from_numpy(self._padded(1.0 / setup.mass))
        self.x.from_numpy(self._padded(self._to_field(setup.positions, setup.lengths)))
        self.v.fill(0.0)
        self.L[None] = setup.lengths.tolist()
        self.V[None] = [0.0, 0.0]
        self.F_app[None] = [float(forces[0]), float(forces[1])]
        self.zeta[None] = float(damping)
        self.mobile[None] = _mobile_bits(walls_mobile)

    def _padded(self, values: np.ndarray) -> np.ndarray:
        """Per-disc ``values`` (N, ...) followed by zeros up to the fields' ``_slots`` rows
        (the kernels never read past N)."""
        out = np.zeros((self._slots,) + values.shape[1:], dtype=np.float64)
        out[: self._n] = values
        return out

    def _to_field(self, positions: np.ndarray, lengths: np.ndarray) -> np.ndarray:
        """What the field ``x`` holds for real ``positions``: themselves in a box, the
        scaled coordinates positions / L in a periodic cell."""
        return positions / lengths if self._periodic else positions

    def _positions(self) -> np.ndarray:
        """Real positions (N, 2) from the field ``x`` (L * s in a periodic cell)."""
        x = self.x.to_numpy()[: self._n]
        return x * self.L[None].to_numpy().astype(np.float64) if self._periodic else x

    def state(self) -> MDState:
        """Copy the state to the host (see :class:`MDState`); in a periodic cell the
        positions are L * s, not wrapped into the cell."""
        return MDState(self._positions(), self.v.to_numpy()[: self._n],
                       self.L[None].to_numpy().astype(np.float64),
                       self.V[None].to_numpy().astype(np.float64))

    def set_state(self, state: "MDState | None" = None, *,
                  positions: "np.ndarray | None" = None,
                  velocities: "np.ndarray | None" = None,
                  lengths: "np.ndarray | None" = None,
                  wall_velocities: "np.ndarray | None" = None,
                  scaled_positions: "np.ndarray | None" = None) -> None:
        """Replace any part of the state (an :class:`MDState`, or arrays by keyword).

        The neighbour list is rebuilt before the next step. In a periodic cell, new
        lengths alone keep the real positions (not the scaled ones), and
        ``scaled_positions`` (N, 2) sets s = x / L itself, bit for bit, in place of
        ``positions`` (:attr:`scaled_positions` gives them: a state saved that way is
        restored exactly).
        """
        if state is not None:
            positions = state.positions if positions is None else positions
            velocities = state.velocities if velocities is None else velocities
            lengths = state.lengths if lengths is None else lengths
            wall_velocities = state.wall_velocities if wall_velocities is None \
                else wall_velocities
        n = self._n
        if scaled_positions is not None:
            if not self._periodic:
                raise InputError("scaled_positions are for a periodic cell; the box takes "
                                 "positions")
            if positions is not None:
                raise InputError("give positions or scaled_positions, not both")
            scaled = _as_array("scaled_positions", scaled_positions, (n, 2))
        elif self._periodic and positions is None and lengths is not None:
            positions = self._positions()
        if velocities is not None:
            self.v.from_numpy(self._padded(_as_array("velocities", velocities, (n, 2))))
        if lengths is not None:
            box = _as_array("lengths", lengths, (2,))
            if np.any(box <= 0):
                raise InputError(f"lengths must be positive, got {box}")
            if self._periodic:
                _check_cell(box, float(self.par[_CELL_MIN]))
            self.L[None] = box.tolist()
        if scaled_positions is not None:
            self.x.from_numpy(self._padded(scaled))
        elif positions is not None:
            pos = _as_array("positions", positions, (n, 2))
            self.x.from_numpy(self._padded(
                self._to_field(pos, self.L[None].to_numpy().astype(np.float64))))
        if wall_velocities is not None:
            self.V[None] = _as_array("wall_velocities", wall_velocities, (2,)).tolist()
        self._hold_walls()
        self.pending[None] = 0
        self.need[None] = 1
        self._primed = None

    def set_forces(self, f1: float, f2: float) -> None:
        """Set the applied wall forces F1, F2 (inward, units p times length)."""
        self.F_app[None] = [float(f1), float(f2)]

    def set_walls_mobile(self, mobile: "bool | tuple[bool, bool]") -> None:
        """Let walls 1, 2 move under F1, F2 (True) or hold them (False, V set to 0).

        A pair of bools (wall 1, wall 2) sets each wall on its own.
        """
        bits = _mobile_bits(mobile)
        if bits and not self._kicks:
            raise InputError("this engine was built with its walls held and the wall kicks "
                             "compiled out: build it with wall_kicks=True (or a mobile "
                             "wall) to let walls move")
        self.mobile[None] = bits
        self._hold_walls()

    def set_wall_velocity(self, wall: int, velocity: float) -> None:
        """Drive held wall ``wall`` (1 or 2) at ``velocity`` (dL/dt) from now on.

        The wall then moves kinematically, L += dt V each step, whatever the forces on
        it (which ``residuals`` still measures); 0 stops it. Mobile walls refuse.
        """
        if wall not in (1, 2):
            raise InputError(f"wall must be 1 or 2, got {wall!r}")
        if not math.isfinite(velocity):
            raise InputError(f"velocity must be finite, got {velocity}")
        if self.mobile_walls[wall - 1]:
            raise InputError(f"wall {wall} is mobile (force-controlled); hold it first")
        v = self.V[None].to_numpy().astype(np.float64)
        v[wall - 1] = float(velocity)
        self.V[None] = v.tolist()
        self._set_drift_box()
        if self._primed == "md":   # the dashpot forces of self.f changed with V
            self._primed = None

    def _hold_walls(self) -> None:
        """Zero the velocity of every wall that is not mobile."""
        v = self.V[None].to_numpy().astype(np.float64)
        v[~np.array(self.mobile_walls)] = 0.0
        self.V[None] = v.tolist()
        self._set_drift_box()

    def _set_drift_box(self) -> None:
        """Periodic cell: the drift lengths of the next step from the state,
        L_d = L + dt/2 (V + dt/2 a), a = (F^c - F) / M on the mobile lengths (the exact
        mid-step lengths when the forces F^c are those of the state)."""
        if not self._periodic:
            return
        mob = np.array(self.mobile_walls, dtype=np.float64)
        acc = (self.Fc[None].to_numpy() - self.F_app[None].to_numpy()) * mob / self._wall_mass
        v = self.V[None].to_numpy().astype(np.float64)
        self.Ld[None] = (self.L[None].to_numpy() + 0.5 * self._dt * (v + 0.5 * self._dt * acc)
                         ).tolist()

    def set_damping(self, damping: float) -> None:
        """Set the dashpot ratio zeta (>= 0)."""
        if not (math.isfinite(damping) and damping >= 0):
            raise InputError(f"damping must be >= 0, got {damping}")
        if damping > 0 and not self._dashpot:
            raise InputError("this engine was built without damping and the dashpot "
                             "compiled out: build it with dashpot=True (or damping > 0) "
                             "to set damping later")
        self.zeta[None] = float(damping)
        if self._primed == "md":
            self._primed = None

    def _zero_velocities(self) -> None:
        self.v.fill(0.0)
        self.V[None] = [0.0, 0.0]

    @property
    def dt(self) -> float:
        """MD time step (units sqrt(m / p) with m of unit surface density)."""
        return self._dt

    @property
    def n(self) -> int:
        """Number of discs N."""
        return self._n

    @property
    def steps_done(self) -> int:
        """Velocity-Verlet steps taken so far, MD and FIRE together."""
        return int(self.nsteps[None])

    @property
    def rebuilds(self) -> int:
        """Neighbour-list builds so far (the first one included)."""
        return int(self.nrebuilds[None])

    @property
    def scaled_positions(self) -> np.ndarray:
        """Periodic cell: the scaled coordinates s = x / L (N, 2) the engine integrates
        (a copy); InputError in a box."""
        if not self._periodic:
            raise InputError("a box has no scaled positions")
        return self.x.to_numpy()[: self._n]

    @property
    def boundary(self) -> str:
        """``"walls"`` (the box) or ``"periodic"`` (the periodic cell)."""
        return "periodic" if self._periodic else "walls"

    @property
    def radii(self) -> np.ndarray:
        """Disc radii (N,), float64 (a copy)."""
        return self.rad.to_numpy()[: self._n]

    @property
    def k_n(self) -> float:
        """Contact stiffness k_n."""
        return self._k_n

    @property
    def damping(self) -> float:
        """Dashpot ratio zeta."""
        return float(self.zeta[None])

    @property
    def features(self) -> "dict[str, bool]":
        """What the kernels compile in: ``dashpot`` and ``wall_kicks`` (see
        :class:`~granular.kernels.md.MDEngine`)."""
        return {"dashpot": self._dashpot, "wall_kicks": self._kicks}

    @property
    def wall_mass(self) -> float:
        """Mass M of each mobile wall."""
        return self._wall_mass

    @property
    def skin(self) -> float:
        """Verlet skin."""
        return self._skin

    @property
    def walls_mobile(self) -> bool:
        """Whether walls 1 and 2 move under their forces (either of them)."""
        return bool(self.mobile[None])

    @property
    def mobile_walls(self) -> "tuple[bool, bool]":
        """(wall 1 mobile, wall 2 mobile)."""
        m = int(self.mobile[None])
        return bool(m & 1), bool(m & 2)

    @property
    def applied_forces(self) -> "tuple[float, float]":
        """(F1, F2)."""
        f = self.F_app[None]
        return float(f[0]), float(f[1])

    @property
    def neighbour_capacity(self) -> int:
        """Current neighbour slots per disc (grows on overflow)."""
        return self._capacity

    @property
    def threads(self) -> int:
        """CPU threads of the MD batches (1: the one-thread serial kernel)."""
        return self._team

    @property
    def serial(self) -> bool:
        """True when a batch of steps is one kernel with a serial step loop."""
        return self._serial

    @property
    def team_early_exits(self) -> int:
        """Team launches of the default (adaptive) engine that left before their last
        step because the team had fallen behind what the serial kernel would have taken
        (:mod:`granular.kernels.md.policy`), since the engine was made."""
        return self._team_gave_up

    @property
    def team_launches(self) -> "list":
        """The batch launches of a CPU team engine, oldest first (the latest 10 000), as
        :class:`granular.kernels.md.policy.TeamLaunch` records: team kernel or not,
        steps asked and done, seconds, and the policy's choice after each."""
        return list(self._policy.history)
