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
A wall can be held instead (``walls_mobile`` per wall): it then keeps its velocity,
0 or a speed set by :meth:`MDEngine.set_wall_velocity` (a kinematically driven wall,
for strain control), and the contact force on it is only measured.

Integration is velocity Verlet (kick dt/2, drift dt, forces, kick dt/2); the dashpot
sees the half-step velocities. The automatic step is

    dt = dt_factor sqrt(m_min / k_n),  m_min = min(min_i m_i, M / sqrt(N)),

dt_factor = 0.1 by default: the shortest binary contact, of duration
pi sqrt(m_eff / k_n) >= 2.2 sqrt(m_min / k_n), spans >= 22 steps, and the largest
omega dt in a packing stays near 0.3, far below the Verlet limit 2. The term
M / sqrt(N) accounts for a wall touching about sqrt(N) discs at once.

Neighbours: a Verlet list per disc holds the discs j with |r_i - r_j| < R_i + R_j
+ skin, plus flags for walls 1 and 2 within ``skin``; walls 3 and 4 are checked for
every disc at every step. The list is rebuilt inside the kernel, with a cell grid,
whenever a disc has moved more than skin/2 or a wall more than skin/2 since the last
build; then no contact can be missing. A disc with more neighbours than the capacity
stops the run; the capacity grows and the step is redone from where it stopped. The
parallel path (GPU) keeps full lists, every j != i, and each disc gathers its force.
The CPU paths keep half lists, j > i, and visit the discs in ascending order with
Newton's third law (disc i adds F_ij, pushes -F_ij onto j): half the pair work, and
F_i still sums the same terms in the same order, ascending j, as the gather (a pair
term seen from j is exactly minus the one seen from i, and x - y == x + (-y)), so
every path gives the same bits. A pair force costs one square root and one division:
(f / |d|) d, f = max(0, k_n (s - |d|) - gamma (dv.d) / |d|).

Determinism: no floating-point atomics on the CPU paths. Disc forces are summed in
ascending j, wall forces and every energy in ascending i in serial loops, so the same
input gives the same bits for any thread count. Since non-contacting list entries add
nothing, the bits do not depend on the skin, the list capacity or when lists are
rebuilt either (exactly so only with ``fast_math=False``; Taichi's default fast math
lets differently compiled kernels differ in the last bits). The parallel path gives
the same MD bits; its FIRE sums F.v, |v|^2, |F|^2 use float atomics, so FIRE there
is reproducible only to round-off.

Launch strategy. A step is ~20 particle loops; launched as separate parallel tasks one
step at a time they cost ~450 us per step at N = 1024 on a 2-core CPU (an empty
launch alone costs 12-50 us), far more than the work. On the CPU a whole batch of
steps is therefore ONE kernel launch, in one of two forms:

* the serial kernel: the outer step loop is serialised, every particle loop inside
  runs on one thread. A step is two passes over the discs: kick, drift and the
  rebuild check; then the forces, with the second half kick of each disc fused in
  (and, inside a batch, the next step's kick and drift: once disc i is visited,
  nothing reads it again in the pass). FIRE always runs here.
* the team kernel (``threads`` >= 2, MD only): the outer loop has one task per thread
  (a 512-iteration split each, so that Taichi hands each to its own worker), and the
  threads share the batch: thread t owns the discs of block t, [t N/T, (t+1) N/T).
  Its lists put first the neighbours below its block (gathered, not pushed: no thread
  writes another block's forces), then j > i, pushed only inside the block, so F_i
  sums the same terms in the same order as in the serial kernel. Per step: forces of
  each block, a spin barrier (seq_cst atomics), thread 0 sums and moves the walls
  while every thread kicks and drifts its block, a barrier; a rebuild adds the cell
  sort (thread 0) and the lists of each block. A barrier costs ~1-2.5 us. Thread 0
  waits a bounded time for the others at the start; if one is missing the batch runs
  on the serial kernel instead. The default team (``threads=None``, see
  :func:`team_size`) is adaptive: batches shorter than TEAM_MIN_STEPS, and all
  batches while the serial kernel measures faster, run on the serial kernel, and a
  team whose threads spin too long in the barriers leaves its batch early (the
  serial kernel finishes it): spinning threads lose badly, by 10-100x, on cores that
  other programs keep busy. Explicit ``threads`` always use the team.

On a GPU (``granular.kernels.is_gpu()``) a serial loop would waste the device, so
every step is one launch of a kernel whose particle loops are parallel, with Python
calling it in a loop and reading back once per 1000 steps. The choice is a
``ti.static`` flag fixed at construction (``serial=None`` picks it).
"""

import math
import os
import statistics
import time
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
#: Default neighbours stored per disc before the list grows (a 64-byte row; half lists
#: in dense packings hold <= 8).
NEIGHBOUR_CAPACITY = 16
#: FIRE parameters of Bitzek et al., PRL 97, 170201 (2006).
FIRE_N_MIN, FIRE_F_INC, FIRE_F_DEC, FIRE_ALPHA0, FIRE_F_ALPHA = 5, 1.1, 0.5, 0.1, 0.99
#: Default FIRE maximal step, in units of sqrt(m_min / k_n) (7 automatic MD steps). Stiff
#: local modes have omega up to ~2.5-3.5 sqrt(k_n / m_min), and Verlet needs omega dt < 2:
#: Bitzek's 10 MD steps sat at that limit and stalled FIRE at N = 4900.
FIRE_DT_MAX = 0.7

#: Discs per thread below which MD batches keep to one thread by default: the team
#: kernel's two barriers per step cost ~1-2 us, a step ~10 ns per disc and thread.
TEAM_MIN_DISCS = 2048
#: Most threads a default team uses (teams were measured with 2 threads only; larger
#: ones, asked for explicitly, follow the same scheme).
TEAM_MAX_THREADS = 2
#: Default (adaptive) teams: batches shorter than this run on one thread; each kernel is
#: timed on launches of this many steps (:class:`_TeamPolicy`).
TEAM_MIN_STEPS = 200
#: The slower kernel is timed again once the faster one has worked this many times as
#: long as that timing took (probing costs at most 1/20 of the time) ...
TEAM_PROBE_RATIO = 20
#: ... and twice as many after each probe that confirms the choice, up to this ratio
#: (back to TEAM_PROBE_RATIO when a probe changes it).
TEAM_PROBE_RATIO_MAX = 320
#: Timings of each kernel before the policy settles; a kernel's cost is the median of
#: its last TEAM_TIMINGS timings, so that one slow launch (a thread woken late, the
#: machine's other work) does not decide.
TEAM_SETTLE = 2
TEAM_TIMINGS = 3
#: Longest launch of the chosen kernel (so that a long batch is probed as it runs).
TEAM_MAX_LAUNCH = 20_000

# Codes of the halt flag that stops a batch of steps early.
_RUNNING, _OVERFLOW, _CONVERGED, _NONFINITE = 0, 1, 2, 3
# Team kernel: iterations per task of its outer loop (Taichi's CPU block size for a loop
# this short, so that each task, one thread of the team, is a separate split); spins
# thread 0 waits for the others before it leaves the batch to the one-thread kernel;
# what thread 0 adds to the arrival count to close it.
_TEAM_SPLIT = 512
_TEAM_WAIT = 2_000_000
_TEAM_CLOSED = 1 << 20
# Adaptive teams give up once their threads have spun in barriers more than N / 16
# per step (at ~50 ns a spin, about a quarter of a step's work) plus ~1e6 spins
# (~50 ms: wake-up and the odd preemption).
_TEAM_SPINS_PER_DISC = 16
_TEAM_SLACK = 1_000_000


def _cpu_threads() -> int:
    """Threads a team can have: Taichi's ``cpu_max_num_threads``, at most the CPU count.

    Taichi 1.7's thread pool has no more workers than logical CPUs, whatever
    ``cpu_max_num_threads`` says; a bigger team would never gather.
    """
    from taichi.lang import impl

    return max(1, min(int(impl.current_cfg().cpu_max_num_threads), os.cpu_count() or 1))


def team_size(n: int) -> int:
    """Default threads of the MD batches for N discs on the CPU (1: the serial kernel).

    min(Taichi's CPU threads, TEAM_MAX_THREADS, N // TEAM_MIN_DISCS), at least 1.
    """
    ensure_init()
    return max(1, min(_cpu_threads(), TEAM_MAX_THREADS, int(n) // TEAM_MIN_DISCS))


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


def _mobile_bits(mobile: object) -> int:
    """Bit mask of the mobile walls (bit 0: wall 1, bit 1: wall 2) from a bool or a pair."""
    if isinstance(mobile, (bool, np.bool_, int, np.integer)):
        return 3 if mobile else 0
    try:
        m1, m2 = mobile
    except (TypeError, ValueError):
        raise InputError(f"walls_mobile must be a bool or a pair of bools, got {mobile!r}"
                         ) from None
    return int(bool(m1)) | (int(bool(m2)) << 1)


def _as_array(name: str, value: object, shape: "tuple[int, ...]") -> np.ndarray:
    arr = np.array(value, dtype=np.float64, copy=True)
    if arr.shape != shape:
        raise InputError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite")
    return arr


class _TeamPolicy:
    """Per MD launch, the team kernel or the one-thread kernel, and how many steps.

    With explicit ``threads`` (``adaptive=False``) always the team, for the whole batch.
    Otherwise batches of fewer than TEAM_MIN_STEPS steps run on one thread. Longer ones
    first time each kernel, in turn, TEAM_SETTLE times on launches of TEAM_MIN_STEPS
    steps (each kernel's first launch, which compiles it, is not counted), then run on
    the one whose cost, the median seconds per step of its last TEAM_TIMINGS timings, is
    lower (the team on a tie). The other kernel is timed again on one launch of
    TEAM_MIN_STEPS steps once the work done since its last timing exceeds ``ratio``
    times what that timing took: ``ratio`` starts at TEAM_PROBE_RATIO, doubles after
    each probe that leaves the choice as it was, up to TEAM_PROBE_RATIO_MAX, and starts
    again when a probe changes it. So probing costs at most 1 / TEAM_PROBE_RATIO of the
    time, far less on a machine that stays the same, and the choice follows the
    machine within seconds when its cores fill or free up. Launches of the chosen
    kernel are at most TEAM_MAX_LAUNCH steps long, so that a long batch is probed too.
    A team that spins too long in its barriers (a busy machine) leaves its launch early
    (:meth:`MDEngine._team_steps`), which bounds the cost of a bad probe.
    Host side only: the bits are the same whichever kernel runs.
    """

    def __init__(self, adaptive: bool):
        self.adaptive = adaptive
        self.timings: dict[bool, list[float]] = {True: [], False: []}  # s per step
        self.launches = {True: 0, False: 0}
        self.ratio = TEAM_PROBE_RATIO
        self.work_since_probe = 0.0  # seconds on the chosen kernel since the last probe
        self.probe_seconds = 0.0     # what the last probe took

    def best(self) -> "bool | None":
        """The kernel chosen now (True: the team), None before both are timed enough."""
        if min(len(t) for t in self.timings.values()) < TEAM_SETTLE:
            return None
        cost = {k: statistics.median(t[-TEAM_TIMINGS:]) for k, t in self.timings.items()}
        return cost[True] <= cost[False]

    def choose(self, nsteps: int) -> tuple[bool, int]:
        """(team kernel?, steps of this launch) for a batch of ``nsteps`` steps left."""
        if not self.adaptive:
            return True, nsteps
        if nsteps < TEAM_MIN_STEPS:
            return False, nsteps
        best = self.best()
        if best is None:   # settling: the kernel with fewer timings, the team on a tie
            team = len(self.timings[True]) <= len(self.timings[False])
            return team, TEAM_MIN_STEPS
        if self.work_since_probe >= self.ratio * self.probe_seconds:
            return not best, TEAM_MIN_STEPS
        return best, min(nsteps, TEAM_MAX_LAUNCH)

    def record(self, team: bool, steps: int, seconds: float) -> None:
        """Time of a launch of the ``team`` (or one-thread) kernel that took ``steps``
        steps (a team that gave up early, few steps in many seconds, counts too)."""
        self.launches[team] += 1
        if self.launches[team] == 1 or not self.adaptive:
            return
        before = self.best()
        self.timings[team] = (self.timings[team] + [seconds / max(steps, 1)])[-TEAM_TIMINGS:]
        if before == team:
            self.work_since_probe += seconds
            return
        self.work_since_probe, self.probe_seconds = 0.0, seconds   # a probe, or settling
        if before is not None:
            same = self.best() == before
            self.ratio = min(2 * self.ratio, TEAM_PROBE_RATIO_MAX) if same else TEAM_PROBE_RATIO


@ti.data_oriented
class MDEngine:
    """Soft-disc MD and FIRE in the biaxial box; see the module docstring for the physics.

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
    CPU count; default (None) :func:`team_size` threads, used adaptively (see the
    module docstring). Results do not depend on it, bit for bit.
    """

    def __init__(self, radii: np.ndarray, positions: np.ndarray, lengths: np.ndarray, *,
                 k_n: float = 1e5, damping: float = 0.0, dt: "float | None" = None,
                 dt_factor: float = DT_FACTOR, wall_mass: "float | None" = None,
                 forces: "tuple[float, float]" = (0.0, 0.0),
                 walls_mobile: "bool | tuple[bool, bool]" = True,
                 skin: float = SKIN, neighbour_capacity: int = NEIGHBOUR_CAPACITY,
                 serial: "bool | None" = None, threads: "int | None" = None):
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
        if threads is not None and not (isinstance(threads, (int, np.integer)) and threads >= 1):
            raise InputError(f"threads must be an integer >= 1, got {threads!r}")
        self._team = 1
        if self._serial:
            self._team = team_size(n) if threads is None else min(int(threads), _cpu_threads())
            self._team = max(1, min(self._team, n))
        self._team_fallbacks = 0   # batches the team could not gather for (one thread ran)
        self._team_gave_up = 0     # batches an adaptive team left early (too much spinning)
        self._policy = _TeamPolicy(adaptive=threads is None)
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
        self.minv = ti.field(ti.f64, shape=n)              # 1 / m_i
        self.e_disc = ti.field(ti.f64, shape=n)            # per-disc diagnostics scratch
        self.facc = ti.Vector.field(2, ti.f64, shape=n)    # serial: pair forces of j < i
        self.nbr_n = ti.field(ti.i32, shape=n)
        self.nbr_lo = ti.field(ti.i32, shape=n)            # lower-cross entries (team)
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
        # team kernel: barrier counter, rendezvous (arrivals, verdict), steps done,
        # per-thread flags (rebuild 1 / non-finite 2) and max |F|^2
        self.bar = ti.field(ti.i64, shape=())
        self.sync = ti.field(ti.i32, shape=2)
        self.team_done = ti.field(ti.i32, shape=())
        self.tflag = ti.field(ti.i32, shape=self._team)
        self.tfm = ti.field(ti.f64, shape=self._team)
        self.tspin = ti.field(ti.i64, shape=self._team)    # spins in barriers so far
        self._nbr_tree = None   # SNode tree of the neighbour list (rebuilt on growth)
        self._alloc_neighbours(max(1, int(neighbour_capacity)))

        self.rad.from_numpy(rad)
        self.mass.from_numpy(mass)
        self.minv.from_numpy(1.0 / mass)
        self.x.from_numpy(pos)
        self.v.fill(0.0)
        self.L[None] = box.tolist()
        self.V[None] = [0.0, 0.0]
        self.F_app[None] = [float(forces[0]), float(forces[1])]
        self.zeta[None] = float(damping)
        self.mobile[None] = _mobile_bits(walls_mobile)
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

    def _advance_team_batch(self, nsteps: int) -> int:
        """Up to ``nsteps`` MD steps with the team kernel or the one-thread kernel.

        The choice is :class:`_TeamPolicy`'s; the bits are the same either way. A team
        launch whose threads do not all turn up takes no step, and the batch then runs
        on one thread.
        """
        team, nsteps = self._policy.choose(nsteps)
        t0 = time.perf_counter()
        done = -1
        if team:
            self.bar[None] = 0
            self.sync.fill(0)
            self.team_done[None] = -1
            budget = 0
            if self._policy.adaptive:
                budget = max(1, self._n // _TEAM_SPINS_PER_DISC)
            self._advance_team(self._nbr, nsteps, self._dt, budget, _TEAM_SLACK)
            done = int(self.team_done[None])
            if done < 0:
                self._team_fallbacks += 1
            elif done < nsteps and int(self.halt[None]) == _RUNNING:
                self._team_gave_up += 1
        if done < 0:
            done = int(self._advance_serial(self._nbr, nsteps, 0, self._dt, 0.0, 0.0))
        self._policy.record(team, done, time.perf_counter() - t0)
        return done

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

    def relax(self, ftol: float, max_steps: int = 1_000_000, check_every: int = 2000
              ) -> RelaxResult:
        """Damped MD until :meth:`residuals` meet ``ftol`` (walls too, when mobile).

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
        conv = self.forces_balanced(*self._last_residual(), ftol)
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
        self.mobile[None] = _mobile_bits(mobile)
        self._hold_walls()

    def set_wall_velocity(self, wall: int, velocity: float) -> None:
        """Drive held wall ``wall`` (1 or 2) at ``velocity`` (dL/dt) from now on.

        The wall then moves kinematically, L += dt V each step, whatever the forces on
        it (which :meth:`residuals` still measures); 0 stops it. Mobile walls refuse.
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

    def _hold_walls(self) -> None:
        """Zero the velocity of every wall that is not mobile."""
        v = self.V[None].to_numpy().astype(np.float64)
        v[~np.array(self.mobile_walls)] = 0.0
        self.V[None] = v.tolist()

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

    # ------------------------------------------------------------------ Taichi funcs

    @ti.func
    def _kick(self, dt: ti.f64, on: ti.i32):
        """v += dt/2 F/m for discs (parallel path; the serial one kicks in _forces_half);
        V += dt/2 (F^c - F)/M for mobile walls."""
        if ti.static(not self._serial):
            for i in range(self._n):
                if on:
                    self.v[i] += 0.5 * dt * self.minv[i] * self.f[i]
        if on:
            self._wall_kick(dt)

    @ti.func
    def _wall_kick(self, dt: ti.f64):
        """V_a += dt/2 (F^c_a - F_a)/M for each mobile wall a (bit a-1 of ``mobile``).

        A wall that is not mobile keeps its velocity: 0 (held) or the one given by
        :meth:`set_wall_velocity` (driven kinematically).
        """
        mob = self.mobile[None]
        c = 0.5 * dt / self._wall_mass
        d = self.Fc[None] - self.F_app[None]
        if mob & 1:
            self.V[None][0] += c * d[0]
        if mob & 2:
            self.V[None][1] += c * d[1]

    @ti.func
    def _wall_kick_drift(self, dt: ti.f64):
        """The walls' half kick (mobile ones) and drift L += dt V (V = 0 for held walls)."""
        self._wall_kick(dt)
        self.L[None] += dt * self.V[None]

    @ti.func
    def _kick_drift_disc(self, i: ti.i32, dt: ti.f64, vi, fi, thr: ti.f64):
        """Half kick v + dt/2 F/m and drift of disc i (x written); returns (v, flag).

        flag: 0, 1 if the disc moved more than sqrt(thr) since the last build, 2 if its
        position is not finite. Every path kicks and drifts through this function.
        """
        vi = vi + 0.5 * dt * self.minv[i] * fi
        xi = self.x[i] + dt * vi
        self.x[i] = xi
        d = xi - self.x_ref[i]
        d2 = d.dot(d)
        flag = 0
        if not d2 <= thr:
            flag = 1
            if not d2 < 1e300:
                flag = 2
        return vi, flag

    @ti.func
    def _kick_drift(self, dt: ti.f64, on: ti.i32):
        """First half kick then drift x += dt v, L += dt V (serial: with the disc check)."""
        thr = (0.5 * self._skin) ** 2
        if ti.static(self._serial):
            if on:
                flag = 0
                for i in range(self._n):
                    vi, fl = self._kick_drift_disc(i, dt, self.v[i], self.f[i], thr)
                    self.v[i] = vi
                    flag = ti.max(flag, fl)
                if flag >= 1:
                    self.need[None] = 1
                if flag == 2:
                    self.halt[None] = _NONFINITE
        else:
            for i in range(self._n):
                if on:
                    vi, _ = self._kick_drift_disc(i, dt, self.v[i], self.f[i], thr)
                    self.v[i] = vi
        if on:
            self._wall_kick_drift(dt)

    @ti.func
    def _check(self, on: ti.i32):
        """Ask for a rebuild if a disc (parallel path; the serial one checks while it
        drifts) or a wall moved > skin/2; halt on non-finite data."""
        if ti.static(not self._serial):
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
    def _grid(self):
        """(nx, ny, cx, cy) of the cell grid for the current box.

        Cells have side >= 2 R_max + skin (coarser if the grid would exceed its
        capacity); discs outside the box go to the border cells, which keeps every
        pair within the cutoff in adjacent cells.
        """
        ncap = self._cell_capacity
        box = self.L[None]
        lx = ti.max(box[0], 1e-12)
        ly = ti.max(box[1], 1e-12)
        c = ti.max(2.0 * self._rmax + self._skin, ti.sqrt(lx * ly / ncap) * (1.0 + 1e-12))
        nx = ti.max(1, ti.cast(ti.min(lx / c, 1.0 * ncap), ti.i32))
        ny = ti.max(1, ti.min(ti.cast(ti.min(ly / c, 1.0 * ncap), ti.i32), ncap // nx))
        return nx, ny, lx / nx, ly / ny

    @ti.func
    def _cells(self, on: ti.i32):
        """Counting sort of the discs into the cells: cell_of, cell_start, order."""
        nx, ny, cx, cy = self._grid()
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

    @ti.func
    def _lists(self, nbr: ti.template(), on: ti.i32, lo: ti.i32, hi: ti.i32):
        """Verlet lists of discs lo <= i < hi from the 3x3 cells around each (after _cells).

        Parallel path: every j != i. Serial path: the half list j > i, preceded by the
        j < lo ("lower cross" entries, nbr_lo[i] of them) for the team kernel, where
        [lo, hi) is the block of one thread. Each list is sorted by j, which fixes every
        summation order. Also sets the wall flags and x_ref of these discs; an overflow
        raises the halt flag and records the count needed.
        """
        cap = nbr.shape[1]
        nx, ny, _, _ = self._grid()
        box = self.L[None]
        cut = self._skin
        for i in range(lo, hi):
            if on:
                p = self.x[i]
                r = self.rad[i]
                k = self.cell_of[i]
                ix = k % nx
                iy = k // nx
                cnt = 0
                nlo = 0
                for q in range(9):   # a run-time loop: 9x less code to compile than unrolled
                    jx = ix + q % 3 - 1
                    jy = iy + q // 3 - 1
                    if 0 <= jx < nx and 0 <= jy < ny:
                        kk = jy * nx + jx
                        for s in range(self.cell_start[kk], self.cell_start[kk + 1]):
                            j = self.order[s]
                            keep = j != i
                            if ti.static(self._serial):
                                keep = j > i or j < lo
                            if keep:
                                d = p - self.x[j]
                                rc = r + self.rad[j] + cut
                                if d.dot(d) < rc * rc:
                                    if cnt < cap:
                                        nbr[i, cnt] = j
                                    cnt += 1
                                    if j < lo:
                                        nlo += 1
                if cnt > cap:
                    ti.atomic_max(self.halt[None], _OVERFLOW)
                    ti.atomic_max(self.max_count[None], cnt)
                m = ti.min(cnt, cap)
                self.nbr_n[i] = m
                self.nbr_lo[i] = ti.min(nlo, m)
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

    @ti.func
    def _wall_lists(self, on: ti.i32):
        """Lists of the discs flagged near walls 1, 2 (ascending); closes a build."""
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
                self.L_ref[None] = self.L[None]
                self.nrebuilds[None] += 1
                self.need[None] = 0

    @ti.func
    def _build(self, nbr: ti.template(), on: ti.i32):
        """Rebuild the Verlet lists with a cell grid (counting sort, then 3x3 cells).

        The lists have the layout of the team kernel whatever kernel builds them.
        """
        self._cells(on)
        if ti.static(self._team > 1):
            for t in range(self._team):
                self._lists(nbr, on, self._block(t), self._block(t + 1))
        else:
            self._lists(nbr, on, 0, self._n)
        self._wall_lists(on)

    @ti.func
    def _block(self, t: ti.i32) -> ti.i32:
        """First disc of block t of the team kernel (t = team: N)."""
        return (t * self._n) // self._team

    @ti.func
    def _contact(self, delta: ti.f64, hdot: ti.f64, gamma: ti.f64) -> ti.f64:
        """f = max(0, k_n delta - gamma hdot) for delta > 0."""
        fn = self._k_n * delta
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
        if zeta > 0.0:
            gamma = 2.0 * zeta * ti.sqrt(mi * mj / (mi + mj) * self._k_n)
        return (self._contact(s - dist, dv.dot(d) * inv, gamma) * inv) * d

    @ti.func
    def _pair_sum(self, nbr: ti.template(), i: ti.i32, a0: ti.i32, a1: ti.i32, xi, vi,
                  ri: ti.f64, mi: ti.f64, zeta: ti.f64, fi, hi: ti.i32, push: ti.template()):
        """fi + the contact forces of list entries a0 <= a < a1 of disc i, in list order.

        ``push``: Newton's third law, facc[j] -= F for every j < hi (the serial half
        list pushes to all j: hi = N).
        """
        for a in range(a0, a1):
            j = nbr[i, a]
            d = xi - self.x[j]
            s = ri + self.rad[j]
            d2 = d.dot(d)
            if d2 < s * s and d2 > 0.0:
                fp = self._pair(d, d2, s, vi - self.v[j], mi, self.mass[j], zeta)
                fi += fp
                if ti.static(push):
                    if j < hi:
                        self.facc[j] = self.facc[j] - fp   # plain, not atomic
        return fi

    @ti.func
    def _walls(self, xi, vi, ri: ti.f64, mi: ti.f64, zeta: ti.f64, box, wv, flags: ti.i32,
               fi):
        """fi + the wall forces on a disc; returns (F, pushes on walls 1 (x) and 2 (y))."""
        gw = 0.0
        if zeta > 0.0:
            gw = 2.0 * zeta * ti.sqrt(mi * self._k_n)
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
        :meth:`_kick_drift`). Walls 1, 2 are summed in ascending i over the flagged discs,
        as the other paths do over wlist.
        """
        zeta = self.zeta[None] * damp
        box = self.L[None]
        wv = self.V[None]
        thr = (0.5 * self._skin) ** 2
        if on:
            fm = 0.0
            s1 = 0.0
            s2 = 0.0
            flag = 0
            for i in range(self._n):
                xi = self.x[i]
                vi = self.v[i]
                ri = self.rad[i]
                mi = self.mass[i]
                fi = self.facc[i]
                self.facc[i] = ti.Vector([0.0, 0.0])
                fi = self._pair_sum(nbr, i, self.nbr_lo[i], self.nbr_n[i], xi, vi, ri, mi,
                                    zeta, fi, self._n, True)
                flags = self.wflag[i]
                fi, wfi = self._walls(xi, vi, ri, mi, zeta, box, wv, flags, fi)
                if flags & 1:
                    s1 += wfi[0]
                if flags & 2:
                    s2 += wfi[1]
                out_f[i] = fi
                fm = ti.max(fm, fi.dot(fi))
                if ti.static(kick):
                    vi = vi + 0.5 * dt * self.minv[i] * fi
                    if drift:           # the next step's kick, drift and check
                        vi, fl = self._kick_drift_disc(i, dt, vi, fi, thr)
                        flag = ti.max(flag, fl)
                    self.v[i] = vi
            out_fm[None] = fm
            out_fc[None] = ti.Vector([s1, s2])
            if flag >= 1:
                self.need[None] = 1
            if flag == 2:
                self.halt[None] = _NONFINITE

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
        for i in range(self._n):
            if on:
                xi = self.x[i]
                vi = self.v[i]
                ri = self.rad[i]
                mi = self.mass[i]
                fi = self._pair_sum(nbr, i, 0, self.nbr_n[i], xi, vi, ri, mi, zeta,
                                    ti.Vector([0.0, 0.0]), 0, False)
                fi, wfi = self._walls(xi, vi, ri, mi, zeta, box, wv, self.wflag[i], fi)
                out_f[i] = fi
                out_wf[i] = wfi
                ti.atomic_max(out_fm[None], fi.dot(fi))
        for _ in range(1):
            if on:
                self._wall_sums(out_wf, out_fc)

    @ti.func
    def _wall_sums(self, wf: ti.template(), out_fc: ti.template()):
        """F^c = sums of the pushes wf over the discs flagged near walls 1, 2 (ascending)."""
        s1 = 0.0
        s2 = 0.0
        for a in range(self.wcount[0]):
            s1 += wf[self.wlist[0, a]][0]
        for a in range(self.wcount[1]):
            s2 += wf[self.wlist[1, a]][1]
        out_fc[None] = ti.Vector([s1, s2])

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
        for i in range(self._n):
            if on:
                self.v[i] = c1 * self.v[i] + c2 * self.f[i]
        if on:
            if mob & 1:
                self.V[None][0] = c1 * self.V[None][0] + c2 * fw[0]
            if mob & 2:
                self.V[None][1] = c1 * self.V[None][1] + c2 * fw[1]
            imb = ti.abs(fw)   # 0 for walls that are not mobile
            ok = self.fmax2[None] <= ftol * ftol
            if mob:
                ok = ok and ti.max(imb[0], imb[1]) <= ftol
            if ok:
                self.halt[None] = _CONVERGED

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

    @ti.func
    def _evaluate_body(self, nbr: ti.template(), prime: ti.i32, damp: ti.f64):
        """prime = 1: rebuild, forces into f (damp scales zeta); always: diagnostics."""
        if prime and self.halt[None] == _RUNNING:
            self.need[None] = 1
        self._build(nbr, prime and self.halt[None] == _RUNNING)
        on = self.halt[None] == _RUNNING
        self._forces(nbr, on, damp, self.fd, self.wfd, self.Fcd, self.fmax2d, False, 0.0, 0)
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
        if ti.static(self._serial):
            for i in range(self._n):
                self.e_disc[i] = 0.0
        for i in range(self._n):
            if on:
                xi = self.x[i]
                ri = self.rad[i]
                e = 0.0
                if ti.static(self._serial):
                    e = self.e_disc[i]   # terms of j < i, as for the forces
                for a in range(self.nbr_lo[i], self.nbr_n[i]):
                    j = nbr[i, a]
                    d = xi - self.x[j]
                    s = ri + self.rad[j]
                    d2 = d.dot(d)
                    if d2 < s * s:
                        delta = s - ti.sqrt(d2)
                        ek = 0.25 * kn * delta * delta   # each pair counts for both discs
                        e += ek
                        if ti.static(self._serial):
                            self.e_disc[j] += ek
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

    # ------------------------------------------------------------------ team kernel

    @ti.func
    def _barrier(self, b: ti.i64) -> ti.i64:
        """Spin until every thread of the team has reached barrier number b (1, 2, ...).

        bar counts arrivals; seq_cst atomics order every plain load and store around
        them, and all threads pass the same barriers in the same order. Returns the
        spins it waited.
        """
        ti.atomic_add(self.bar[None], 1)
        target = b * self._team
        seen = ti.atomic_max(self.bar[None], -1)
        spins = ti.cast(0, ti.i64)
        while seen < target:
            seen = ti.atomic_max(self.bar[None], -1)
            spins += 1
        return spins

    @ti.func
    def _team_forces(self, nbr: ti.template(), t: ti.i32, lo: ti.i32, hi: ti.i32):
        """Forces on discs lo <= i < hi (block t) into f, wf; max |F|^2 into tfm[t].

        Gives the bits of :meth:`_forces_half`: F_i sums its terms in ascending j, those
        of j < lo (the lower-cross entries, gathered first into facc[i]: no other thread
        writes facc[i]), then j in [lo, i) (pushed onto facc[i] in ascending j), then
        j > i (its own list; only j < hi are pushed, the next blocks gather theirs).
        """
        zeta = self.zeta[None]
        box = self.L[None]
        wv = self.V[None]
        for i in range(lo, hi):
            nl = self.nbr_lo[i]
            if nl > 0:
                self.facc[i] = self._pair_sum(nbr, i, 0, nl, self.x[i], self.v[i],
                                              self.rad[i], self.mass[i], zeta, self.facc[i],
                                              hi, False)
        fm = 0.0
        for i in range(lo, hi):
            xi = self.x[i]
            vi = self.v[i]
            ri = self.rad[i]
            mi = self.mass[i]
            fi = self.facc[i]
            self.facc[i] = ti.Vector([0.0, 0.0])
            fi = self._pair_sum(nbr, i, self.nbr_lo[i], self.nbr_n[i], xi, vi, ri, mi, zeta,
                                fi, hi, True)
            fi, wfi = self._walls(xi, vi, ri, mi, zeta, box, wv, self.wflag[i], fi)
            self.f[i] = fi
            self.wf[i] = wfi
            fm = ti.max(fm, fi.dot(fi))
        self.tfm[t] = fm

    @ti.func
    def _team_kick(self, t: ti.i32, lo: ti.i32, hi: ti.i32, dt: ti.f64, more: ti.i32):
        """Second half kick of block t and, if ``more``, the next step's kick and drift."""
        thr = (0.5 * self._skin) ** 2
        flag = 0
        for i in range(lo, hi):
            fi = self.f[i]
            vi = self.v[i] + 0.5 * dt * self.minv[i] * fi
            if more:
                vi, fl = self._kick_drift_disc(i, dt, vi, fi, thr)
                flag = ti.max(flag, fl)
            self.v[i] = vi
        self.tflag[t] = flag

    @ti.func
    def _team_walls(self, dt: ti.f64, more: ti.i32):
        """Thread 0 after the forces: F^c, max |F|^2, the walls' kick (and next drift)."""
        self._wall_sums(self.wf, self.Fc)
        fm = 0.0
        for u in range(self._team):
            fm = ti.max(fm, self.tfm[u])
        self.fmax2[None] = fm
        self._wall_kick(dt)
        self.nsteps[None] += 1
        self.pending[None] = 0
        if more:
            self.pending[None] = 1
            self._wall_kick_drift(dt)

    @ti.func
    def _team_steps(self, nbr: ti.template(), t: ti.i32, nsteps: ti.i32, dt: ti.f64,
                    pend: ti.i32, need0: ti.i32, budget: ti.i64, slack: ti.i64):
        """The MD steps of thread t of the team (see the module docstring).

        Per step: every thread takes the same rebuild decision from the flags of all;
        a rebuild is the cell sort (thread 0), a barrier, the lists of each block and
        a barrier (an overflow stops every thread there, the step pending); then the
        forces of each block, a barrier, thread 0 sums the walls and moves them while
        every thread kicks and drifts its block, and a barrier. ``pend``, ``need0``:
        pending and need as the batch started. With ``budget`` > 0 the team gives up
        after the step where the spins of all threads (as of their last barriers)
        exceed ``slack + budget * steps``: the batch ends there, the state complete,
        and the host goes on with the serial kernel.
        """
        lo = self._block(t)
        hi = self._block(t + 1)
        thr = (0.5 * self._skin) ** 2
        b = ti.cast(0, ti.i64)
        need_host = need0
        flag0 = 0
        if pend == 0:           # the first step's kick and drift
            for i in range(lo, hi):
                vi, fl = self._kick_drift_disc(i, dt, self.v[i], self.f[i], thr)
                self.v[i] = vi
                flag0 = ti.max(flag0, fl)
            if t == 0:
                self.pending[None] = 1
                self._wall_kick_drift(dt)
        self.tflag[t] = flag0
        b += 1
        spins = self._barrier(b)
        done = 0
        for k in range(nsteps):
            flag = 0
            for u in range(self._team):
                flag = ti.max(flag, self.tflag[u])
            need = need_host
            if flag >= 1:
                need = 1
            dl = ti.abs(self.L[None] - self.L_ref[None])
            if not ti.max(dl[0], dl[1]) <= 0.5 * self._skin:
                need = 1
                if not ti.max(dl[0], dl[1]) < 1e300:
                    flag = 2
            if flag == 2:
                if t == 0:
                    self.halt[None] = _NONFINITE
                break
            if need:
                if t == 0:
                    self._cells(1)
                b += 1
                spins += self._barrier(b)
                self._lists(nbr, 1, lo, hi)
                b += 1
                spins += self._barrier(b)
                if self.halt[None] == _OVERFLOW:
                    break
                if t == 0:
                    self._wall_lists(1)
                need_host = 0
            self._team_forces(nbr, t, lo, hi)
            self.tspin[t] = spins
            b += 1
            spins += self._barrier(b)
            more = 0
            if k + 1 < nsteps:
                more = 1
            if budget > 0:
                total = ti.cast(0, ti.i64)
                for u in range(self._team):
                    total += self.tspin[u]
                if total > slack + budget * (k + 1):
                    more = 0
            if t == 0:
                self._team_walls(dt, more)
            self._team_kick(t, lo, hi, dt, more)
            done += 1
            if not more:
                break
            b += 1
            spins += self._barrier(b)
        if t == 0:
            self.need[None] = need_host
            self.team_done[None] = done

    @ti.func
    def _team_body(self, nbr: ti.template(), t: ti.i32, nsteps: ti.i32, dt: ti.f64,
                   budget: ti.i64, slack: ti.i64):
        """Thread t: read the batch's start state, meet the others, run the steps.

        Thread 0 waits up to _TEAM_WAIT spins for the other threads, then closes the
        arrival count: if one is missing (Taichi gave the team fewer threads, or the
        machine is busy), nobody steps and team_done stays -1 for the host to run the
        batch on one thread instead.
        """
        pend = self.pending[None]   # read before arriving: thread 0 changes them after
        need0 = self.need[None]
        verdict = 0
        if t == 0:
            spins = 0
            seen = ti.atomic_max(self.sync[0], -1)
            while seen < self._team - 1 and spins < _TEAM_WAIT:
                seen = ti.atomic_max(self.sync[0], -1)
                spins += 1
            old = ti.atomic_add(self.sync[0], _TEAM_CLOSED)
            verdict = 2
            if old == self._team - 1:
                verdict = 1
            ti.atomic_max(self.sync[1], verdict)
        else:
            ti.atomic_add(self.sync[0], 1)
            verdict = ti.atomic_max(self.sync[1], 0)
            while verdict == 0:
                verdict = ti.atomic_max(self.sync[1], 0)
        if verdict == 1:
            self._team_steps(nbr, t, nsteps, dt, pend, need0, budget, slack)

    # ------------------------------------------------------------------ kernels

    @ti.kernel
    def _advance_serial(self, nbr: ti.template(), nsteps: ti.i32, fire: ti.i32, dt: ti.f64,
                        ftol: ti.f64, dt_max: ti.f64) -> ti.i32:
        """``nsteps`` steps in one serial loop; stops early on any halt code."""
        done = 0
        ti.loop_config(serialize=True)
        for k in range(nsteps):
            self._step(nbr, fire, dt, ftol, dt_max, k + 1 < nsteps)
            code = self.halt[None]
            if code == _OVERFLOW or code == _NONFINITE:
                break
            done += 1
            if code == _CONVERGED:
                break
        return done

    @ti.kernel
    def _advance_team(self, nbr: ti.template(), nsteps: ti.i32, dt: ti.f64, budget: ti.i64,
                      slack: ti.i64):
        """``nsteps`` MD steps on the team's threads, one task (a 512-iteration split of
        the outer loop) per thread; see :meth:`_team_body`."""
        ti.loop_config(block_dim=_TEAM_SPLIT)
        for q in range(self._team * _TEAM_SPLIT):
            if q % _TEAM_SPLIT == 0:
                self._team_body(nbr, q // _TEAM_SPLIT, nsteps, dt, budget, slack)

    @ti.kernel
    def _advance_step(self, nbr: ti.template(), fire: ti.i32, dt: ti.f64, ftol: ti.f64,
                      dt_max: ti.f64):
        """One step with parallel particle loops (GPU); a no-op once halted."""
        self._step(nbr, fire, dt, ftol, dt_max, 0)

    @ti.kernel
    def _evaluate(self, nbr: ti.template(), prime: ti.i32, damp: ti.f64):
        """Prime the step (prime = 1) and fill the diagnostics fd, Fcd, diag."""
        if ti.static(self._serial):
            ti.loop_config(serialize=True)
            for _ in range(1):
                self._evaluate_body(nbr, prime, damp)
        else:
            self._evaluate_body(nbr, prime, damp)


__all__ = ["DT_FACTOR", "MDEngine", "MDState", "RelaxResult", "team_size"]
