"""Soft-contact molecular dynamics of frictionless discs in the biaxial box (Taichi).

Units: the largest diameter is 1, the pressure p is 1, the surface density is 1,
so disc i has mass m_i = pi R_i^2. Walls follow :mod:`granular.geometry`: 3 (x = 0)
and 4 (y = 0) are fixed; 1 (x = L1) and 2 (y = L2) are bodies of mass M with one
coordinate each (L1, L2), velocities (V1, V2), pushed inward by applied forces F1, F2.

Contact law (unilateral, normal only). For a contact c with gap h_c < 0 (gaps as in
:func:`granular.geometry.gaps`), overlap delta = -h_c and gap rate hdot = dh_c/dt:

    f_c = max(0, k_n delta - gamma_c hdot),  gamma_c = 2 zeta sqrt(m_eff k_n),

with m_eff = m_i m_j / (m_i + m_j) for two discs and m_eff = m_i against a wall;
zeta is the ``damping`` ratio. The force on every degree of freedom u is
f_c dh_c/du: disc i is pushed along n_ij = (r_i - r_j)/|r_i - r_j|, wall 1 receives
+f_c along +x. The clip at 0 is deliberate: the dashpot may lower a contact force
but never makes it attractive (a unilateral contact cannot pull). It only removes
energy: with the clip active, dE/dt = -k_n delta hdot < 0. For zeta = 0 the clip
never acts and E = K + U_el + W is conserved, with

    K = sum_i m_i |v_i|^2 / 2 + M (V1^2 + V2^2) / 2,  U_el = sum_c k_n delta_c^2 / 2,
    W = F1 L1 + F2 L2,

and the wall equations M dV_a/dt = F^c_a - F_a (F^c_a: sum of contact forces on wall a).

Integration is velocity Verlet (kick dt/2, drift dt, forces, kick dt/2); the dashpot
sees the half-step velocities. The automatic step is

    dt = dt_factor sqrt(m_min / k_n),  m_min = min(min_i m_i, M / sqrt(N)),

dt_factor = 0.1 by default: the shortest binary contact, of duration
pi sqrt(m_eff / k_n) >= 2.2 sqrt(m_min / k_n), spans >= 22 steps, and the largest
omega dt in a packing stays near 0.3, far below the Verlet limit 2. The term
M / sqrt(N) accounts for a wall touching about sqrt(N) discs at once.

Neighbours: a Verlet list per disc holds every j != i with |r_i - r_j| < R_i + R_j
+ skin (a full list: each pair force is computed twice, once per disc, always in
ascending j), plus flags for walls 1 and 2 within ``skin``. Walls 3 and 4 are checked
for every disc at every step. The list is rebuilt inside the kernel, with a cell grid,
whenever a disc has moved more than skin/2 or a wall more than skin/2 since the last
build; then no contact can be missing. A disc with more neighbours than the capacity
stops the run; the capacity grows and the step is redone from where it stopped.

Determinism: no floating-point atomics on the CPU path. Disc forces are gathered over
sorted lists, wall forces and every energy are summed in serial loops, so the same
input gives the same bits for any thread count. Since non-contacting list entries add
nothing, the bits do not depend on the skin, the list capacity or when lists are
rebuilt either (exactly so only with ``fast_math=False``; Taichi's default fast math
lets differently compiled kernels differ in the last bits). The parallel path gives
the same MD bits; its FIRE sums F.v, |v|^2, |F|^2 use float atomics, so FIRE there
is reproducible only to round-off.

Launch strategy: on the CPU a whole batch of steps is ONE kernel whose outer step
loop is serialised, so every particle loop inside runs on one thread. A step is
~20 offloaded tasks; launched one step at a time they cost ~450 us per step at
N = 1024 on a 2-core CPU, against ~30 us per step for the serial batch (~460 against
~155 us at N = 4900). On a GPU (``granular.kernels.is_gpu()``) a
serial loop would waste the device, so every step is one launch of a kernel whose
particle loops are parallel, with Python calling it in a loop and reading back once
per 1000 steps. The choice is a ``ti.static`` flag fixed at construction
(``serial=None`` picks it; ``serial=False`` on a many-core CPU is worth a try at
large N).
"""

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import taichi as ti

from granular.errors import GranularError, InputError
from granular.kernels import ensure_init, is_gpu

#: Automatic time step factor: dt = DT_FACTOR sqrt(m_min / k_n).
DT_FACTOR = 0.1
#: Default Verlet skin, in units of the largest diameter.
SKIN = 0.1
#: Default neighbours stored per disc before the list grows.
NEIGHBOUR_CAPACITY = 24
#: FIRE parameters of Bitzek et al., PRL 97, 170201 (2006).
FIRE_N_MIN, FIRE_F_INC, FIRE_F_DEC, FIRE_ALPHA0, FIRE_F_ALPHA = 5, 1.1, 0.5, 0.1, 0.99
#: Default FIRE maximal step, in units of sqrt(m_min / k_n) (7 automatic MD steps). Stiff
#: local modes have omega up to ~2.5-3.5 sqrt(k_n / m_min), and Verlet needs omega dt < 2:
#: Bitzek's 10 MD steps sat at that limit and stalled FIRE at N = 4900.
FIRE_DT_MAX = 0.7

# Codes of the halt flag that stops a batch of steps early.
_RUNNING, _OVERFLOW, _CONVERGED, _NONFINITE = 0, 1, 2, 3


@dataclass(frozen=True)
class MDState:
    """Host copy of the dynamical state; fields also read as ``state["positions"]``.

    positions (N, 2), velocities (N, 2), lengths (2,) = (L1, L2),
    wall_velocities (2,) = (V1, V2); all float64.
    """

    positions: np.ndarray
    velocities: np.ndarray
    lengths: np.ndarray
    wall_velocities: np.ndarray

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self.__dataclass_fields__:
            raise KeyError(key)
        return getattr(self, key)

    def keys(self) -> "tuple[str, ...]":
        """Field names, so that ``dict(state)`` and ``set_state(**state)`` work."""
        return tuple(self.__dataclass_fields__)


@dataclass(frozen=True)
class RelaxResult:
    """Outcome of :meth:`MDEngine.fire` or :meth:`MDEngine.relax`.

    ``converged``: max disc force <= ftol and (mobile walls) wall imbalance <= ftol;
    ``steps``: steps taken by this call; ``max_force``: max_i |F_i|;
    ``wall_imbalance`` (2,): |F^c_a - F_a| for walls 1 and 2.
    """

    converged: bool
    steps: int
    max_force: float
    wall_imbalance: np.ndarray
    message: str

    @property
    def success(self) -> bool:
        """Alias of ``converged`` (scipy ``OptimizeResult`` spelling)."""
        return self.converged


def _as_array(name: str, value: object, shape: "tuple[int, ...]") -> np.ndarray:
    arr = np.array(value, dtype=np.float64, copy=True)
    if arr.shape != shape:
        raise InputError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite")
    return arr


@ti.data_oriented
class MDEngine:
    """Soft-disc MD and FIRE in the biaxial box; see the module docstring for the physics.

    ``radii`` (N,), ``positions`` (N, 2), ``lengths`` (2,) start the state at rest.
    ``k_n``: contact stiffness (units p); ``damping``: zeta (0 conserves energy);
    ``dt``: explicit time step (else automatic, ``dt_factor``); ``wall_mass``: M of
    walls 1 and 2 (default sum_i m_i / sqrt(N), the mass of about one row of discs);
    ``forces``: (F1, F2); ``walls_mobile``: False holds the walls still;
    ``skin``: Verlet skin; ``neighbour_capacity``: initial list length per disc;
    ``serial``: one kernel per batch (default on CPU) or one per step (default on GPU).
    """

    def __init__(self, radii: np.ndarray, positions: np.ndarray, lengths: np.ndarray, *,
                 k_n: float = 1e5, damping: float = 0.0, dt: "float | None" = None,
                 dt_factor: float = DT_FACTOR, wall_mass: "float | None" = None,
                 forces: "tuple[float, float]" = (0.0, 0.0), walls_mobile: bool = True,
                 skin: float = SKIN, neighbour_capacity: int = NEIGHBOUR_CAPACITY,
                 serial: "bool | None" = None):
        ensure_init()
        rad = np.array(radii, dtype=np.float64, copy=True)
        if rad.ndim != 1 or len(rad) == 0:
            raise InputError(f"radii must have shape (N,) with N >= 1, got {rad.shape}")
        if not np.all(np.isfinite(rad)) or np.any(rad <= 0):
            raise InputError("radii must be finite and positive")
        n = len(rad)
        pos = _as_array("positions", positions, (n, 2))
        box = _as_array("lengths", lengths, (2,))
        if np.any(box <= 0):
            raise InputError(f"lengths must be positive, got {box}")
        for name, val in (("k_n", k_n), ("dt_factor", dt_factor), ("skin", skin)):
            if not (math.isfinite(val) and val > 0):
                raise InputError(f"{name} must be finite and positive, got {val}")
        if not (math.isfinite(damping) and damping >= 0):
            raise InputError(f"damping must be >= 0, got {damping}")
        mass = np.pi * rad**2
        if wall_mass is None:
            wall_mass = float(mass.sum() / math.sqrt(n))
        if not (math.isfinite(wall_mass) and wall_mass > 0):
            raise InputError(f"wall_mass must be positive, got {wall_mass}")
        m_min = min(float(mass.min()), wall_mass / math.sqrt(n))
        if dt is None:
            dt = dt_factor * math.sqrt(m_min / k_n)
        if not (math.isfinite(dt) and dt > 0):
            raise InputError(f"dt must be finite and positive, got {dt}")

        self._n = n
        self._k_n = float(k_n)
        self._dt = float(dt)
        self._t_stiff = math.sqrt(m_min / k_n)   # shortest time scale of the contacts
        self._skin = float(skin)
        self._wall_mass = float(wall_mass)
        self._serial = (not is_gpu()) if serial is None else bool(serial)
        self._rmax = float(rad.max())
        # Cell grid capacity: four times the cells of the initial box (room for the box to
        # double along each axis); beyond that the kernel coarsens the grid instead.
        cell = 2.0 * self._rmax + self._skin
        self._cell_capacity = 4 * max(1, int(box[0] // cell)) * max(1, int(box[1] // cell)) + 16

        self.x = ti.Vector.field(2, ti.f64, shape=n)
        self.v = ti.Vector.field(2, ti.f64, shape=n)
        self.f = ti.Vector.field(2, ti.f64, shape=n)       # forces of the last step
        self.fd = ti.Vector.field(2, ti.f64, shape=n)      # forces of the diagnostics
        self.wf = ti.Vector.field(2, ti.f64, shape=n)      # disc i on walls 1 (x), 2 (y)
        self.wfd = ti.Vector.field(2, ti.f64, shape=n)
        self.x_ref = ti.Vector.field(2, ti.f64, shape=n)   # positions at the last build
        self.rad = ti.field(ti.f64, shape=n)
        self.mass = ti.field(ti.f64, shape=n)
        self.e_disc = ti.field(ti.f64, shape=n)            # per-disc diagnostics scratch
        self.nbr_n = ti.field(ti.i32, shape=n)
        self.wflag = ti.field(ti.i32, shape=n)             # bit 0: wall 1, bit 1: wall 2
        self.cell_of = ti.field(ti.i32, shape=n)
        self.order = ti.field(ti.i32, shape=n)
        self.cell_start = ti.field(ti.i32, shape=self._cell_capacity + 1)
        self.cell_fill = ti.field(ti.i32, shape=self._cell_capacity)
        self.wlist = ti.field(ti.i32, shape=(2, n))        # discs flagged near walls 1, 2
        self.wcount = ti.field(ti.i32, shape=2)
        self.L = ti.Vector.field(2, ti.f64, shape=())
        self.V = ti.Vector.field(2, ti.f64, shape=())
        self.L_ref = ti.Vector.field(2, ti.f64, shape=())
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
        self._nbr_tree = None   # SNode tree of the neighbour list (rebuilt on growth)
        self._alloc_neighbours(max(1, int(neighbour_capacity)))

        self.rad.from_numpy(rad)
        self.mass.from_numpy(mass)
        self.x.from_numpy(pos)
        self.v.fill(0.0)
        self.L[None] = box.tolist()
        self.V[None] = [0.0, 0.0]
        self.F_app[None] = [float(forces[0]), float(forces[1])]
        self.zeta[None] = float(damping)
        self.mobile[None] = int(bool(walls_mobile))
        self._primed: str | None = None   # force mode of self.f: None, "md" or "fire"

    # ------------------------------------------------------------------ host side

    def _alloc_neighbours(self, capacity: int) -> None:
        if self._nbr_tree is not None:
            self._nbr_tree.destroy()
        fb = ti.FieldsBuilder()
        self._nbr = ti.field(ti.i32)
        fb.dense(ti.ij, (self._n, capacity)).place(self._nbr)
        self._nbr_tree = fb.finalize()
        self._capacity = capacity

    def _grow(self) -> None:
        """Enlarge the neighbour capacity after an overflow (kernels take it as template)."""
        need = int(self.max_count[None])
        self._alloc_neighbours(max(need + 4, int(1.5 * self._capacity)))
        self.need[None] = 1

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
            if self._serial:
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

    def relax(self, ftol: float, max_steps: int = 1_000_000, check_every: int = 2000
              ) -> RelaxResult:
        """Damped MD until :meth:`residuals` meet ``ftol`` (walls too, when mobile).

        Checks every ``check_every`` steps; returns a :class:`RelaxResult`.
        """
        steps = 0
        while True:
            res = self.residuals()
            conv = self._converged(res["max_disc_force"], res["wall_imbalance"], ftol)
            if conv or steps >= max_steps:
                break
            chunk = min(int(check_every), int(max_steps) - steps)
            self.run(chunk)
            steps += chunk
        msg = "converged" if conv else f"no equilibrium within {max_steps} steps"
        return RelaxResult(conv, steps, res["max_disc_force"], res["wall_imbalance"], msg)

    def _converged(self, fmax: float, imbalance: np.ndarray, ftol: float) -> bool:
        return fmax <= ftol and (not self.walls_mobile or bool(np.all(imbalance <= ftol)))

    def fire(self, ftol: float, max_steps: int = 200_000, *, dt_max: "float | None" = None,
             check_every: int = 5000,
             callback: "Callable[[RelaxResult], bool | None] | None" = None) -> RelaxResult:
        """Minimise U_el + W over disc positions and (if mobile) L1, L2 with FIRE.

        FIRE (Bitzek et al. 2006, N_min = 5, f_inc = 1.1, f_dec = 0.5, alpha0 = 0.1,
        f_alpha = 0.99) on velocity Verlet with the true masses and no dashpot; starts at
        min(dt, dt_max), capped by ``dt_max`` (default 0.7 sqrt(m_min / k_n), i.e. 7 MD
        steps at the default dt_factor). Stops when max_i |F_i| <= ftol and each
        mobile wall has |F^c_a - F_a| <= ftol (absolute forces, units p), or after
        ``max_steps``. Python sees the run every ``check_every`` steps, and then calls
        ``callback(partial_result)``; a true return stops. On convergence all velocities
        are set to 0, so the state is a static equilibrium.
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
        conv = self._converged(*self._last_residual(), ftol)
        stopped = False
        while not conv and steps < max_steps and not stopped:
            done, conv = self._advance(True, min(int(check_every), int(max_steps) - steps),
                                       ftol, dt_max)
            steps += done
            if callback is not None and not conv:
                fmax, imb = self._last_residual()
                stopped = bool(callback(RelaxResult(False, steps, fmax, imb, "running")))
        fmax, imb = self._last_residual()
        if conv:
            self._zero_velocities()
            self._primed = None   # the dashpot forces of self.f changed with v
            msg = "converged"
        elif stopped:
            msg = "stopped by callback"
        else:
            msg = f"no equilibrium within {max_steps} steps"
        return RelaxResult(conv, steps, fmax, imb, msg)

    def _last_residual(self) -> "tuple[float, np.ndarray]":
        """(max_i |F_i|, |F^c - F|) of the last force evaluation of the current mode."""
        imb = np.abs(self.Fc[None].to_numpy() - self.F_app[None].to_numpy())
        return math.sqrt(float(self.fmax2[None])), imb

    def state(self) -> MDState:
        """Copy the state to the host (see :class:`MDState`)."""
        return MDState(self.x.to_numpy(), self.v.to_numpy(),
                       self.L[None].to_numpy().astype(np.float64),
                       self.V[None].to_numpy().astype(np.float64))

    def set_state(self, state: "MDState | None" = None, *,
                  positions: "np.ndarray | None" = None,
                  velocities: "np.ndarray | None" = None,
                  lengths: "np.ndarray | None" = None,
                  wall_velocities: "np.ndarray | None" = None) -> None:
        """Replace any part of the state (an :class:`MDState`, or arrays by keyword).

        The neighbour list is rebuilt before the next step.
        """
        if state is not None:
            positions = state.positions if positions is None else positions
            velocities = state.velocities if velocities is None else velocities
            lengths = state.lengths if lengths is None else lengths
            wall_velocities = state.wall_velocities if wall_velocities is None \
                else wall_velocities
        n = self._n
        if positions is not None:
            self.x.from_numpy(_as_array("positions", positions, (n, 2)))
        if velocities is not None:
            self.v.from_numpy(_as_array("velocities", velocities, (n, 2)))
        if lengths is not None:
            box = _as_array("lengths", lengths, (2,))
            if np.any(box <= 0):
                raise InputError(f"lengths must be positive, got {box}")
            self.L[None] = box.tolist()
        if wall_velocities is not None:
            self.V[None] = _as_array("wall_velocities", wall_velocities, (2,)).tolist()
        if not self.walls_mobile:
            self.V[None] = [0.0, 0.0]
        self.pending[None] = 0
        self.need[None] = 1
        self._primed = None

    def set_forces(self, f1: float, f2: float) -> None:
        """Set the applied wall forces F1, F2 (inward, units p times length)."""
        self.F_app[None] = [float(f1), float(f2)]

    def set_walls_mobile(self, mobile: bool) -> None:
        """Let walls 1, 2 move under F1, F2 (True) or hold them (False, V set to 0)."""
        self.mobile[None] = int(bool(mobile))
        if not mobile:
            self.V[None] = [0.0, 0.0]

    def set_damping(self, damping: float) -> None:
        """Set the dashpot ratio zeta (>= 0)."""
        if not (math.isfinite(damping) and damping >= 0):
            raise InputError(f"damping must be >= 0, got {damping}")
        self.zeta[None] = float(damping)
        if self._primed == "md":
            self._primed = None

    def _zero_velocities(self) -> None:
        self.v.fill(0.0)
        self.V[None] = [0.0, 0.0]

    def _diagnose(self) -> None:
        self._prime("md" if self._primed is None else self._primed)
        self.halt[None] = _RUNNING
        self._evaluate(self._nbr, 0, 1.0)

    def forces(self) -> "tuple[np.ndarray, np.ndarray]":
        """(F (N, 2), F^c (2,)): net disc forces and contact forces on walls 1, 2.

        Evaluated at the current positions and velocities, dashpot included.
        """
        self._diagnose()
        return self.fd.to_numpy(), self.Fcd[None].to_numpy().astype(np.float64)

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
    def radii(self) -> np.ndarray:
        """Disc radii (N,), float64 (a copy)."""
        return self.rad.to_numpy()

    @property
    def k_n(self) -> float:
        """Contact stiffness k_n."""
        return self._k_n

    @property
    def damping(self) -> float:
        """Dashpot ratio zeta."""
        return float(self.zeta[None])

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
        """Whether walls 1 and 2 move."""
        return bool(self.mobile[None])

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
    def serial(self) -> bool:
        """True when a batch of steps is one kernel with a serial step loop."""
        return self._serial

    # ------------------------------------------------------------------ Taichi funcs

    @ti.func
    def _kick(self, dt: ti.f64, on: ti.i32):
        """v += dt/2 F/m for discs; V += dt/2 (F^c - F)/M for mobile walls."""
        for i in range(self._n):
            if on:
                self.v[i] += 0.5 * dt / self.mass[i] * self.f[i]
        if on and self.mobile[None]:
            self.V[None] += 0.5 * dt / self._wall_mass * (self.Fc[None] - self.F_app[None])

    @ti.func
    def _kick_drift(self, dt: ti.f64, on: ti.i32):
        """First half kick then drift x += dt v, L += dt V."""
        for i in range(self._n):
            if on:
                vi = self.v[i] + 0.5 * dt / self.mass[i] * self.f[i]
                self.v[i] = vi
                self.x[i] += dt * vi
        if on and self.mobile[None]:
            self.V[None] += 0.5 * dt / self._wall_mass * (self.Fc[None] - self.F_app[None])
            self.L[None] += dt * self.V[None]

    @ti.func
    def _check(self, on: ti.i32):
        """Ask for a rebuild if a disc or a wall moved > skin/2; halt on non-finite data."""
        thr = (0.5 * self._skin) ** 2
        for i in range(self._n):
            if on:
                d = self.x[i] - self.x_ref[i]
                d2 = d.dot(d)
                if not d2 <= thr:
                    ti.atomic_max(self.need[None], 1)
                    if not d2 < 1e300:
                        ti.atomic_max(self.halt[None], _NONFINITE)
        if on:
            dl = ti.abs(self.L[None] - self.L_ref[None])
            if not ti.max(dl[0], dl[1]) <= 0.5 * self._skin:
                self.need[None] = 1
                if not ti.max(dl[0], dl[1]) < 1e300:
                    self.halt[None] = _NONFINITE

    @ti.func
    def _cell(self, p, nx: ti.i32, ny: ti.i32, cx: ti.f64, cy: ti.f64) -> ti.i32:
        fx = ti.min(ti.max(p[0] / cx, -1.0), nx + 1.0)
        fy = ti.min(ti.max(p[1] / cy, -1.0), ny + 1.0)
        ix = ti.min(ti.max(ti.cast(ti.floor(fx), ti.i32), 0), nx - 1)
        iy = ti.min(ti.max(ti.cast(ti.floor(fy), ti.i32), 0), ny - 1)
        return iy * nx + ix

    @ti.func
    def _build(self, nbr: ti.template(), on: ti.i32):
        """Rebuild the Verlet lists with a cell grid (counting sort, then 3x3 cells).

        Cells have side >= 2 R_max + skin (coarser if the grid would exceed its
        capacity); discs outside the box go to the border cells, which keeps every
        pair within the cutoff in adjacent cells. Each list is sorted by j.
        """
        cap = nbr.shape[1]
        ncap = self._cell_capacity
        box = self.L[None]
        lx = ti.max(box[0], 1e-12)
        ly = ti.max(box[1], 1e-12)
        c = ti.max(2.0 * self._rmax + self._skin, ti.sqrt(lx * ly / ncap) * (1.0 + 1e-12))
        nx = ti.max(1, ti.cast(ti.min(lx / c, 1.0 * ncap), ti.i32))
        ny = ti.max(1, ti.min(ti.cast(ti.min(ly / c, 1.0 * ncap), ti.i32), ncap // nx))
        cx = lx / nx
        cy = ly / ny
        cut = self._skin
        for k in range(nx * ny):
            if on:
                self.cell_fill[k] = 0
        for i in range(self._n):
            if on:
                k = self._cell(self.x[i], nx, ny, cx, cy)
                self.cell_of[i] = k
                ti.atomic_add(self.cell_fill[k], 1)
        for _ in range(1):
            if on:
                self.cell_start[0] = 0
                for k in range(nx * ny):
                    self.cell_start[k + 1] = self.cell_start[k] + self.cell_fill[k]
                    self.cell_fill[k] = 0
        for i in range(self._n):
            if on:
                k = self.cell_of[i]
                self.order[self.cell_start[k] + ti.atomic_add(self.cell_fill[k], 1)] = i
        for i in range(self._n):
            if on:
                p = self.x[i]
                r = self.rad[i]
                k = self.cell_of[i]
                ix = k % nx
                iy = k // nx
                cnt = 0
                for q in range(9):   # a run-time loop: 9x less code to compile than unrolled
                    jx = ix + q % 3 - 1
                    jy = iy + q // 3 - 1
                    if 0 <= jx < nx and 0 <= jy < ny:
                        kk = jy * nx + jx
                        for s in range(self.cell_start[kk], self.cell_start[kk + 1]):
                            j = self.order[s]
                            if j != i:
                                d = p - self.x[j]
                                rc = r + self.rad[j] + cut
                                if d.dot(d) < rc * rc:
                                    if cnt < cap:
                                        nbr[i, cnt] = j
                                    cnt += 1
                if cnt > cap:
                    ti.atomic_max(self.halt[None], _OVERFLOW)
                    ti.atomic_max(self.max_count[None], cnt)
                m = ti.min(cnt, cap)
                self.nbr_n[i] = m
                for a in range(1, m):   # insertion sort: a fixed summation order
                    key = nbr[i, a]
                    b = a - 1
                    while b >= 0:
                        if nbr[i, b] > key:
                            nbr[i, b + 1] = nbr[i, b]
                            b -= 1
                        else:
                            break
                    nbr[i, b + 1] = key
                flags = 0
                if box[0] - p[0] - r < cut:
                    flags |= 1
                if box[1] - p[1] - r < cut:
                    flags |= 2
                self.wflag[i] = flags
                self.x_ref[i] = p
        for _ in range(1):
            if on:
                n1 = 0
                n2 = 0
                for i in range(self._n):
                    if self.wflag[i] & 1:
                        self.wlist[0, n1] = i
                        n1 += 1
                    if self.wflag[i] & 2:
                        self.wlist[1, n2] = i
                        n2 += 1
                self.wcount[0] = n1
                self.wcount[1] = n2
                self.L_ref[None] = box
                self.nrebuilds[None] += 1
                self.need[None] = 0

    @ti.func
    def _contact(self, delta: ti.f64, hdot: ti.f64, gamma: ti.f64) -> ti.f64:
        """f = max(0, k_n delta - gamma hdot) for delta > 0."""
        fn = self._k_n * delta
        if gamma > 0.0:
            fn = ti.max(fn - gamma * hdot, 0.0)
        return fn

    @ti.func
    def _forces(self, nbr: ti.template(), on: ti.i32, damp: ti.f64, out_f: ti.template(),
                out_wf: ti.template(), out_fc: ti.template(), out_fm: ti.template()):
        """Gather the contact forces on every disc, then sum walls 1, 2 serially.

        ``damp`` multiplies zeta (0: elastic forces only). Writes F_i to out_f,
        disc i's push on walls 1, 2 to out_wf, F^c to out_fc, max_i |F_i|^2 to out_fm.
        """
        zeta = self.zeta[None] * damp
        kn = self._k_n
        box = self.L[None]
        wv = self.V[None]
        fm = 0.0
        if ti.static(not self._serial):
            if on:
                out_fm[None] = 0.0
        for i in range(self._n):
            if on:
                xi = self.x[i]
                vi = self.v[i]
                ri = self.rad[i]
                mi = self.mass[i]
                fi = ti.Vector([0.0, 0.0])
                for a in range(self.nbr_n[i]):
                    j = nbr[i, a]
                    d = xi - self.x[j]
                    s = ri + self.rad[j]
                    d2 = d.dot(d)
                    if d2 < s * s and d2 > 0.0:
                        dist = ti.sqrt(d2)
                        nrm = d / dist
                        gamma = 0.0
                        if zeta > 0.0:
                            mj = self.mass[j]
                            gamma = 2.0 * zeta * ti.sqrt(mi * mj / (mi + mj) * kn)
                        fi += self._contact(s - dist, (vi - self.v[j]).dot(nrm), gamma) * nrm
                gw = 0.0
                if zeta > 0.0:
                    gw = 2.0 * zeta * ti.sqrt(mi * kn)
                wfi = ti.Vector([0.0, 0.0])
                if xi[0] < ri:          # wall 3, x = 0: h = x - R, dh/dx = +1
                    fi[0] += self._contact(ri - xi[0], vi[0], gw)
                if xi[1] < ri:          # wall 4, y = 0
                    fi[1] += self._contact(ri - xi[1], vi[1], gw)
                flags = self.wflag[i]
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
                out_f[i] = fi
                out_wf[i] = wfi
                if ti.static(self._serial):
                    fm = ti.max(fm, fi.dot(fi))
                else:
                    ti.atomic_max(out_fm[None], fi.dot(fi))
        for _ in range(1):
            if on:
                if ti.static(self._serial):
                    out_fm[None] = fm
                s1 = 0.0
                s2 = 0.0
                for a in range(self.wcount[0]):
                    s1 += out_wf[self.wlist[0, a]][0]
                for a in range(self.wcount[1]):
                    s2 += out_wf[self.wlist[1, a]][1]
                out_fc[None] = ti.Vector([s1, s2])

    @ti.func
    def _md_step(self, nbr: ti.template(), dt: ti.f64, damp: ti.f64):
        """One velocity-Verlet step; resumes after the drift if the last one overflowed."""
        go = self.halt[None] == _RUNNING and self.pending[None] == 0
        self._kick_drift(dt, go)
        if go:
            self.pending[None] = 1
        self._check(self.halt[None] == _RUNNING)
        self._build(nbr, self.need[None] == 1 and self.halt[None] == _RUNNING)
        on = self.halt[None] == _RUNNING
        self._forces(nbr, on, damp, self.f, self.wf, self.Fc, self.fmax2)
        self._kick(dt, on)
        if on:
            self.pending[None] = 0
            self.nsteps[None] += 1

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
        for i in range(self._n):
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
            if mob:
                p += fw.dot(self.V[None])
                vv += self.V[None].dot(self.V[None])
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
        for i in range(self._n):
            if on:
                self.v[i] = c1 * self.v[i] + c2 * self.f[i]
        if on:
            if mob:
                self.V[None] = c1 * self.V[None] + c2 * fw
            imb = ti.abs(fw)
            ok = self.fmax2[None] <= ftol * ftol
            if mob:
                ok = ok and ti.max(imb[0], imb[1]) <= ftol
            if ok:
                self.halt[None] = _CONVERGED

    @ti.func
    def _step(self, nbr: ti.template(), fire: ti.i32, dt: ti.f64, ftol: ti.f64,
              dt_max: ti.f64):
        """One MD step (fire = 0: dt, dashpot) or FIRE step (fire = 1: fire_dt, no dashpot)."""
        h = dt
        if fire:
            h = self.fire_dt[None]
        self._md_step(nbr, h, 1.0 - fire)
        self._fire_update(fire and self.halt[None] == _RUNNING, ftol, dt_max)

    @ti.func
    def _evaluate_body(self, nbr: ti.template(), prime: ti.i32, damp: ti.f64):
        """prime = 1: rebuild, forces into f (damp scales zeta); always: diagnostics."""
        if prime and self.halt[None] == _RUNNING:
            self.need[None] = 1
        self._build(nbr, prime and self.halt[None] == _RUNNING)
        on = self.halt[None] == _RUNNING
        self._forces(nbr, on, damp, self.fd, self.wfd, self.Fcd, self.fmax2d)
        for i in range(self._n):
            if on and prime:
                self.f[i] = self.fd[i]
                self.wf[i] = self.wfd[i]
        if on and prime:
            self.Fc[None] = self.Fcd[None]
            self.fmax2[None] = self.fmax2d[None]
            self.pending[None] = 0
        kn = self._k_n
        box = self.L[None]
        for i in range(self._n):
            if on:
                xi = self.x[i]
                ri = self.rad[i]
                e = 0.0
                for a in range(self.nbr_n[i]):
                    j = nbr[i, a]
                    d = xi - self.x[j]
                    s = ri + self.rad[j]
                    d2 = d.dot(d)
                    if d2 < s * s:
                        delta = s - ti.sqrt(d2)
                        e += 0.25 * kn * delta * delta   # each pair is seen from both discs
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
                for i in range(self._n):
                    kd += 0.5 * self.mass[i] * self.v[i].dot(self.v[i])
                    u += self.e_disc[i]
                self.diag[0] = kd
                self.diag[1] = 0.5 * self._wall_mass * self.V[None].dot(self.V[None])
                self.diag[2] = u
                self.diag[3] = self.fmax2d[None]

    # ------------------------------------------------------------------ kernels

    @ti.kernel
    def _advance_serial(self, nbr: ti.template(), nsteps: ti.i32, fire: ti.i32, dt: ti.f64,
                        ftol: ti.f64, dt_max: ti.f64) -> ti.i32:
        """``nsteps`` steps in one serial loop; stops early on any halt code."""
        done = 0
        ti.loop_config(serialize=True)
        for _ in range(nsteps):
            self._step(nbr, fire, dt, ftol, dt_max)
            code = self.halt[None]
            if code == _OVERFLOW or code == _NONFINITE:
                break
            done += 1
            if code == _CONVERGED:
                break
        return done

    @ti.kernel
    def _advance_step(self, nbr: ti.template(), fire: ti.i32, dt: ti.f64, ftol: ti.f64,
                      dt_max: ti.f64):
        """One step with parallel particle loops (GPU); a no-op once halted."""
        self._step(nbr, fire, dt, ftol, dt_max)

    @ti.kernel
    def _evaluate(self, nbr: ti.template(), prime: ti.i32, damp: ti.f64):
        """Prime the step (prime = 1) and fill the diagnostics fd, Fcd, diag."""
        if ti.static(self._serial):
            ti.loop_config(serialize=True)
            for _ in range(1):
                self._evaluate_body(nbr, prime, damp)
        else:
            self._evaluate_body(nbr, prime, damp)


__all__ = ["DT_FACTOR", "MDEngine", "MDState", "RelaxResult"]
