"""Soft-contact molecular dynamics of frictionless discs in the biaxial box (Taichi),
or in a periodic cell (:mod:`granular.kernels.md.periodic`).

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
for strain control), and the contact force on it is only measured. The dashpot and the
walls' equations of motion are compiled into an engine's kernels only when its scene
starts with them (damping > 0, a mobile wall) or asks for them (``dashpot=True``,
``wall_kicks=True``); see :class:`MDEngine`.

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
  team that has fallen TEAM_SLACK_SECONDS behind what the serial kernel would have
  taken for its steps (counted in the spins of its barriers) leaves its batch early:
  spinning threads lose badly, by 10-100x, on cores that other programs keep busy.
  Explicit ``threads`` always use the team.

On a GPU (``granular.kernels.is_gpu()``) a serial loop would waste the device, so
every step is one launch of a kernel whose particle loops are parallel, with Python
calling it in a loop and reading back once per 1000 steps. The choice is a
``ti.static`` flag fixed at construction (``serial=None`` picks it).

Compilation. Taichi compiles the kernels of an object for that object, with the Python
values they read and the shapes of the fields built in. So the kernels read only the
fields' shapes and the compile-time branches from Python (the path, the team size) and
everything else at run time from fields: N (``nd``), the neighbour-list capacity in use
(``ncap``), every physical parameter (k_n, skin, wall mass, R_max). The fields hold a
size class of discs (:func:`~granular.kernels.md.parameters.disc_slots`: every N up to
1024, then each power of two; the kernels never touch the slots past N) and rows of
neighbour slots that grow by powers of two
(:func:`~granular.kernels.md.parameters.list_slots`), and the object that owns the
fields and kernels, a kernel holder, is pooled per process: an :class:`MDEngine` takes
a free holder of its size class (or makes one), loads it exactly as a new one, and
gives it back when it is garbage collected. Kernels compile once per process per size
class, whatever N and the list capacity within it; a reused holder gives the same bits
as a new one (see :mod:`granular.kernels.md.engine`).

The package, one concern per module (each reads alone; :class:`MDEngine` composes them):

* :mod:`~granular.kernels.md.parameters`: the numerical defaults (dt factor, skin,
  list capacity, FIRE) and the halt codes;
* :mod:`~granular.kernels.md.state`: :class:`MDState`, :class:`RelaxResult` and the
  checks of the engine's inputs;
* :mod:`~granular.kernels.md.fields`: the Taichi fields and their host accessors;
* :mod:`~granular.kernels.md.neighbours`: the rebuild check, cell grid and Verlet lists;
* :mod:`~granular.kernels.md.forces`: the contact law and the force pass of each path;
* :mod:`~granular.kernels.md.periodic`: the periodic cell (``boundary="periodic"``):
  scaled coordinates, minimum images, the cell lengths' equations of motion;
* :mod:`~granular.kernels.md.verlet`: the steps and the serial and GPU kernels;
* :mod:`~granular.kernels.md.team`: the team kernel;
* :mod:`~granular.kernels.md.policy`: :func:`team_size` and the adaptive choice between
  the team and the one-thread kernel (host side);
* :mod:`~granular.kernels.md.relaxation`: FIRE and damped relaxation;
* :mod:`~granular.kernels.md.diagnostics`: forces, energies and residuals on demand;
* :mod:`~granular.kernels.md.engine`: the kernel holder, its pool, the batch loop and
  :class:`MDEngine`, a handle on a pooled holder.
"""

from granular.kernels.md.engine import MDEngine
from granular.kernels.md.parameters import (
    DT_FACTOR,
    FIRE_ALPHA0,
    FIRE_DT_MAX,
    FIRE_F_ALPHA,
    FIRE_F_DEC,
    FIRE_F_INC,
    FIRE_N_MIN,
    NEIGHBOUR_CAPACITY,
    SKIN,
)
from granular.kernels.md.policy import (
    TEAM_MAX_LAUNCH,
    TEAM_MAX_THREADS,
    TEAM_MIN_DISCS,
    TEAM_MIN_STEPS,
    TEAM_PROBE_RATIO,
    TEAM_SLACK_SECONDS,
    team_size,
)
from granular.kernels.md.policy import _cpu_threads as _cpu_threads
from granular.kernels.md.policy import _TeamPolicy as _TeamPolicy
from granular.kernels.md.state import MDState, RelaxResult

__all__ = ["DT_FACTOR", "FIRE_ALPHA0", "FIRE_DT_MAX", "FIRE_F_ALPHA", "FIRE_F_DEC",
           "FIRE_F_INC", "FIRE_N_MIN", "NEIGHBOUR_CAPACITY", "SKIN", "TEAM_MAX_LAUNCH",
           "TEAM_MAX_THREADS", "TEAM_MIN_DISCS", "TEAM_MIN_STEPS", "TEAM_PROBE_RATIO",
           "TEAM_SLACK_SECONDS", "MDEngine", "MDState", "RelaxResult", "team_size"]
