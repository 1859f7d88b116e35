"""Preparation of isostatic samples by isotropic compaction (docs/preparation.md).

The protocol, each stage a function of its own:

1. :func:`loose_state` - discs with diameters uniform in [``size_ratio``, 1] (0.5) on
   the sites of a square lattice (random order, random offsets) in a square box at packing
   fraction ``phi0``; no overlaps by construction.
2. :func:`mix` - energy-conserving MD (no damping, walls fixed) from random
   velocities, so that the lattice order is lost.
3. :func:`compact` - walls 1 and 2 mobile under sigma11 = sigma22 = p (F1 = p L2,
   F2 = p L1 updated as the box shrinks), damped MD, then FIRE to a soft
   equilibrium.
4. :func:`rigidify` - the exact rigid equilibrium of
   :func:`granular.rigid.relax_rigid` under the isotropic load of its own final
   lengths, started from the soft state (its first LP is made feasible by the
   trust region of a uniform dilation that would clear the soft overlaps).

:func:`prepare` chains them, checks the result with
:func:`granular.statics.isostaticity` and retries with a fresh stream of the
same seed if the check fails.

**Reduced units.** For rigid frictionless discs nothing but the unit of force depends on
the pressure, so the protocol runs at p = 1 whatever ``p`` is asked for: stiffness,
tolerances and loads are those of p = 1, the geometry of ``prepare(n, seed, p)`` is the
same for every p, bit for bit, and p enters only the packing's metadata and the final
isostaticity check (made under p, forces in units of p<d>); docs/preparation.md.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from granular import geometry
from granular.boundary import PERIODIC, WALLS, check_boundary, wrap
from granular.errors import ConvergenceError, InputError, PreparationError
from granular.packing import Packing
from granular.rigid import LPSolver, relax_rigid
from granular.statics import isostaticity, network_dofs, solve_forces

if TYPE_CHECKING:  # the engine's module loads Taichi: imported where an engine is made
    from granular.kernels.md import MDEngine


@dataclass(frozen=True)
class PrepareOptions:
    """Parameters of the preparation protocol (units: largest diameter, p, disc mass density 1).

    ``phi0`` loose packing fraction; ``size_ratio`` the smallest diameter over the
    largest (diameters uniform in [size_ratio, 1]; 1: monodisperse); ``mixing_time``
    duration of the mixing MD in units of d / v_rms with v_rms = ``mixing_speed``; ``k_n``
    contact stiffness of the compaction MD in units of p; ``damping`` its normal damping ratio;
    ``compaction_tol`` the FIRE force tolerance (units of p<d>) before the rigid
    stage; ``trust`` the LP trust region of the rigid stage; ``max_attempts``
    preparation attempts before giving up. The protocol runs in reduced units (p = 1,
    module docstring), so ``k_n`` and ``compaction_tol`` hold whatever p is asked for.
    """

    phi0: float = 0.40
    size_ratio: float = 0.5
    mixing_time: float = 10.0
    mixing_speed: float = 1.0
    k_n: float = 1e4
    damping: float = 0.5
    compaction_tol: float = 1e-6
    max_md_steps: int = 5_000_000
    trust: float = 0.02
    max_lp_steps: int = 500
    max_attempts: int = 3

    def validate(self) -> None:
        """Raise InputError naming the first option out of range (or of the wrong type)."""
        for name in ("phi0", "size_ratio", "mixing_time", "mixing_speed", "k_n", "damping",
                     "compaction_tol", "trust"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise InputError(f"{name} must be a number, got {v!r}")
            if not np.isfinite(v):
                raise InputError(f"{name} must be finite, got {v}")
        if not 0.05 <= self.phi0 <= 0.45:
            raise InputError(f"phi0 must be in [0.05, 0.45] (lattice start), got {self.phi0}")
        for name in ("mixing_time", "mixing_speed", "k_n", "compaction_tol", "trust"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0.05 <= self.size_ratio <= 1:
            raise InputError(f"size_ratio must be in [0.05, 1] (smallest over largest "
                             f"diameter), got {self.size_ratio}")
        if not 0 <= self.damping <= 10:
            raise InputError(f"damping must be in [0, 10], got {self.damping}")
        for name in ("max_md_steps", "max_lp_steps", "max_attempts"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise InputError(f"{name} must be an integer, got {v!r}")
            if v < 1:
                raise InputError(f"{name} must be at least 1, got {v}")


#: Fewest discs of a periodic sample: the compacted cell, about sqrt(0.55 n) on a side,
#: must keep three MD cell-grid cutoffs 3 (2 R_max + skin) = 3.3 (n >= 20), with room.
PERIODIC_MIN_DISCS = 32


def check_boundary_request(n: int, boundary: object) -> str:
    """``boundary`` if it names a boundary that can hold ``n`` discs, else InputError
    (a periodic cell needs n >= PERIODIC_MIN_DISCS)."""
    boundary = check_boundary(boundary)
    if boundary == PERIODIC and n < PERIODIC_MIN_DISCS:
        raise InputError(f"a periodic cell needs n >= {PERIODIC_MIN_DISCS} discs (its lengths "
                         f"must stay above three MD cutoffs, 3.3 diameters), got n={n}")
    return boundary


def size_ratio_of(metadata: dict) -> float:
    """The ``size_ratio`` a sample was prepared with, from its ``metadata``: that of its
    saved options, 0.5 for a file written before the option existed."""
    return float(metadata.get("options", {}).get("size_ratio", PrepareOptions.size_ratio))


def check_request(n: object, seed: object, p: object) -> tuple[int, int, float]:
    """Validate the arguments of :func:`prepare`; raise InputError before any work."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
        raise InputError(f"n must be an integer number of discs, got {n!r}")
    if n < 2:
        raise InputError(f"n must be at least 2, got {n}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    try:
        p = float(p)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(f"p must be a number, got {p!r}") from None
    if not (np.isfinite(p) and p > 0):
        raise InputError(f"p must be positive and finite, got {p}")
    return int(n), int(seed), p


#: The measured cost of :func:`prepare` (docs/performance.md, "Peak memory per disc" and
#: "Sample preparation"): a fixed 200 MiB, 13 kB more per disc, and 6 s at N = 1024 on
#: one quiet core of the shared machine, growing about as N^1.5.
FIXED_BYTES, BYTES_PER_DISC = 200 * 2**20, 13_000
SECONDS_AT_1024, TIME_EXPONENT = 6.0, 1.5


def estimate_cost(n: int) -> tuple[float, float]:
    """(peak bytes, wall seconds) that :func:`prepare` is expected to take for ``n`` discs.

    bytes = 200 MiB + 13 kB N; seconds = 6 (N / 1024)^1.5, a quiet machine's figure (a
    loaded one takes a few times longer).
    """
    return FIXED_BYTES + BYTES_PER_DISC * n, SECONDS_AT_1024 * (n / 1024) ** TIME_EXPONENT


def available_memory() -> int | None:
    """Bytes of memory this machine can give now: MemAvailable of /proc/meminfo (Linux),
    else the free pages of ``os.sysconf``; None where neither answers."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def check_memory(n: int, available: int | None = None) -> None:
    """Raise InputError when the preparation of ``n`` discs needs more memory than the
    machine holds (``available`` bytes, default :func:`available_memory`)."""
    need = estimate_cost(n)[0]
    have = available_memory() if available is None else available
    if have is not None and need > have:
        raise InputError(f"n = {n} discs: preparing them needs about {need / 1e9:.3g} GB of "
                         f"memory, and this machine has {have / 1e9:.3g} GB available")


def format_cost(n: int) -> str:
    """``"about 0.27 GB of memory and 63 s"``: :func:`estimate_cost` for people."""
    from granular.run_control import format_duration

    need, seconds = estimate_cost(n)
    return f"about {need / 1e9:.2g} GB of memory and {format_duration(seconds)}"


#: The pressure the protocol runs at (reduced units; :func:`prepare` records the p it was
#: asked for): the geometry of a rigid sample does not depend on p.
REDUCED_P = 1.0

#: Particle-steps per kernel launch of the MD stages: about 0.2 s on one core, so that
#: Ctrl-C, which takes effect between launches, stops the preparation promptly.
LAUNCH_PARTICLE_STEPS = 500_000


def run_md(engine: MDEngine, steps: int) -> None:
    """``engine.run(steps)`` in launches of at most LAUNCH_PARTICLE_STEPS / N steps
    (:meth:`~granular.kernels.md.MDEngine.run_in_launches`)."""
    engine.run_in_launches(steps, LAUNCH_PARTICLE_STEPS // engine.n)


def fire_check_every(n: int) -> int:
    """FIRE steps per launch: LAUNCH_PARTICLE_STEPS / N, at least 100. FIRE tests its
    convergence at every step inside the kernel, so this changes no result."""
    return max(100, LAUNCH_PARTICLE_STEPS // n)


def loose_state(n: int, rng: np.random.Generator, phi0: float, size_ratio: float = 0.5
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(radii, positions, lengths) of a loose, overlap-free square sample.

    Diameters uniform in [size_ratio, 1]; box side L = sqrt(sum(pi R^2) / phi0); discs
    on a random permutation of the sites of an m x m lattice (m = ceil(sqrt n)),
    each displaced at random within the room its site leaves.
    """
    radii = 0.5 * rng.uniform(size_ratio, 1.0, n)
    side = float(np.sqrt(np.pi * np.sum(radii**2) / phi0))
    m = int(np.ceil(np.sqrt(n)))
    a = side / m
    if a < 1.0:  # lattice spacing below the largest diameter: widen the box
        side, a = float(m), 1.0
    sites = rng.permutation(m * m)[:n]
    centre = (np.stack([sites % m, sites // m], axis=1) + 0.5) * a
    room = np.maximum(0.5 * a - radii, 0.0)[:, None]
    positions = centre + rng.uniform(-1.0, 1.0, (n, 2)) * room
    return radii, positions, np.array([side, side])


def mix(engine: MDEngine, rng: np.random.Generator, opts: PrepareOptions) -> None:
    """Energy-conserving MD in the fixed box from random velocities of rms ``mixing_speed``."""
    n = engine.n
    v = rng.normal(0.0, opts.mixing_speed / np.sqrt(2.0), (n, 2))
    v -= v.mean(axis=0)
    state = engine.state()
    engine.set_state(positions=state["positions"], velocities=v, lengths=state["lengths"],
                     wall_velocities=np.zeros(2))
    steps = int(np.ceil(opts.mixing_time / (opts.mixing_speed * engine.dt)))
    run_md(engine, steps)


def compact(engine: MDEngine, p: float, opts: PrepareOptions,
            report: Callable[[str, dict], None] | None = None) -> dict[str, float]:
    """Isotropic compaction under p with damped MD then FIRE (``engine`` built with the
    dashpot, when ``opts.damping`` > 0, and the wall kicks compiled in).

    Returns the final residuals, the damped MD ``steps`` and the ``fire_steps``.
    """
    engine.set_damping(opts.damping)
    state = engine.state()
    engine.set_state(positions=state["positions"], velocities=np.zeros_like(state["positions"]),
                     lengths=state["lengths"], wall_velocities=np.zeros(2))
    engine.set_walls_mobile(True)
    force_unit = p * 2.0 * float(np.mean(engine.radii))
    chunk, done = 2000, 0
    while done < opts.max_md_steps:
        lengths = engine.state()["lengths"]
        engine.set_forces(p * lengths[1], p * lengths[0])
        run_md(engine, chunk)
        done += chunk
        res = engine.residuals()
        if report is not None:
            report("compaction", {"steps": done, "L1": float(lengths[0]), **_scalars(res)})
        if res["max_disc_force"] < 0.05 * force_unit and max(res["wall_imbalance"]) < \
                0.05 * force_unit * np.sqrt(engine.n):
            break
    lengths = engine.state()["lengths"]
    fire_steps = 0
    for _ in range(20):  # FIRE at the load of the current lengths, until they stop moving
        engine.set_forces(p * lengths[1], p * lengths[0])
        result = engine.fire(ftol=opts.compaction_tol * force_unit, max_steps=opts.max_md_steps,
                             check_every=fire_check_every(engine.n))
        fire_steps += result.steps
        new = engine.state()["lengths"]
        if report is not None:
            report("relaxation", {"steps": result.steps, "max_force": result.max_force})
        if np.max(np.abs(new - lengths)) < 1e-9 * np.max(new):
            break
        lengths = new
    return {**_scalars(engine.residuals()), "steps": done, "fire_steps": fire_steps}


def rigidify(radii: np.ndarray, positions: np.ndarray, lengths: np.ndarray, p: float,
             opts: PrepareOptions,
             report: Callable[[str, dict], None] | None = None,
             stats: dict | None = None, periodic: bool = False) -> np.ndarray:
    """The exact rigid isostatic equilibrium nearest a soft one; returns u (2N + 2,).

    The soft overlaps are cleared by the dilation u -> (1 + s) u, s = 4 * max
    overlap. That dilation is not applied: it only widens the trust region of the
    first LP (to ``trust + s |u_k|``), which makes the LP feasible from the
    overlapping soft state and lets it pick the least expansion that clears the
    overlaps, so the relaxation starts next to the soft contact network instead
    of a box (1 + s) too large. Then relax with the LP method under F1 = p L2,
    F2 = p L1; repeat with the loads of the new lengths (warm-starting from the
    same LP basis) until the forces of the final network are positive under its
    own isotropic load. ``stats``, if given, receives the numbers of LP steps
    and of simplex pivots. ``periodic``: a periodic cell (minimum-image gaps, the
    LPs of :func:`granular.rigid.relax_rigid` with a pinned disc); the positions are
    wrapped into the cell first.
    """
    if periodic:
        positions = wrap(positions, lengths)[0]
    i, j, shift = geometry.find_contact_pairs(radii, positions, lengths, 0.0, periodic)
    u = np.concatenate([positions.ravel(), lengths])
    h = geometry.gaps(radii, u, i, j, shift)
    s = 4.0 * max(0.0, -float(h.min(initial=0.0))) + 1e-12
    solver = LPSolver(len(radii))
    lp_steps = 0

    def cb(it: int, st: dict) -> None:
        if report is not None:
            report("rigid", {"lp": lp_steps + it, **st})

    for attempt in range(10):
        loads = (p * u[-1], p * u[-2])
        result = relax_rigid(radii, u, loads, trust=opts.trust, max_iter=opts.max_lp_steps,
                             dilation=s if attempt == 0 else 0.0, solver=solver,
                             periodic=periodic, callback=cb)
        lp_steps += result.iterations
        if stats is not None:
            stats["lp_steps"], stats["lp_pivots"] = lp_steps, solver.total_iterations
        if not result.success:
            raise PreparationError(f"rigid stage failed: {result.message}")
        u = result.u
        own = (p * u[-1], p * u[-2])  # the isotropic load of the final box
        if np.allclose(own, loads, rtol=0.0, atol=1e-13 * max(loads)):
            return u
        g = geometry.rigidity_matrix(radii, u, result.i, result.j, shift=result.shift)
        dofs = network_dofs(len(radii), result.rattler, periodic)
        f, _ = solve_forces(g[:, dofs], geometry.load_gradient(len(radii), own)[dofs])
        if f.min() > 0:
            return u
    raise PreparationError("rigid stage: no equilibrium consistent with its own isotropic load")


def prepare(n: int, seed: int = 0, p: float = 1.0, *, options: PrepareOptions | None = None,
            progress: bool = False, arch: str | None = None, stats: dict | None = None,
            boundary: str = WALLS, **overrides: float) -> Packing:
    """An isostatic rigid sample of ``n`` discs compacted under pressure ``p``.

    The compaction runs in reduced units (:data:`REDUCED_P`, p = 1): the geometry is the
    same for every ``p``, which enters the metadata and the isostaticity check only.

    ``boundary`` is ``"walls"``, the box, or ``"periodic"``, a periodic cell: the same
    stages (mixing, isotropic compaction under p of the two cell lengths, the rigid LP
    relaxation with one disc pinned against the translations), and the same check
    (N_c = 2N' in a cell); the positions come wrapped into the cell.

    Deterministic: the same (n, seed, p, options) gives the same packing bit for
    bit on the CPU. Keyword ``overrides`` set fields of :class:`PrepareOptions`.
    ``stats``, if a dict, receives the wall time of each stage of the last
    attempt (``mixing_time``, ``compaction_time``, ``rigid_time``,
    ``check_time``, ``total_time``, in seconds), ``md_steps``, ``fire_steps``,
    ``lp_steps``, ``lp_pivots`` and ``attempts``; timings stay out of the
    packing, which is reproducible.
    Raises InputError on bad arguments or when the machine has too little memory for
    ``n`` discs (:func:`check_memory`; both before any work) and PreparationError
    when ``max_attempts`` attempts all fail the isostaticity check.
    """
    n, seed, p = check_request(n, seed, p)
    periodic = check_boundary_request(n, boundary) == PERIODIC
    unknown = set(overrides) - set(PrepareOptions.__dataclass_fields__)
    if unknown:
        raise InputError(f"unknown preparation option(s): {sorted(unknown)}")
    if options is not None and not isinstance(options, PrepareOptions):
        raise InputError(f"options must be a PrepareOptions, got {type(options).__name__}")
    opts = options or PrepareOptions()
    if overrides:
        from dataclasses import replace

        opts = replace(opts, **overrides)
    opts.validate()
    if stats is not None and not isinstance(stats, dict):
        raise InputError(f"stats must be a dict, got {type(stats).__name__}")
    check_memory(n)
    from granular import kernels

    if arch is not None:
        kernels.init(arch)
    from granular.kernels.md import MDEngine

    times: dict = {} if stats is None else stats
    start = time.perf_counter()
    bar = _progress(progress, n)
    failures = []
    try:
        for attempt, child in enumerate(np.random.SeedSequence(seed).spawn(opts.max_attempts)):
            times["attempts"] = attempt + 1
            clock = time.perf_counter()
            rng = np.random.default_rng(child)
            radii, positions, lengths = loose_state(n, rng, opts.phi0, opts.size_ratio)
            engine = None   # the last attempt's engine gives its kernels back first
            # mixed without damping in a fixed box, then compacted with both compiled in
            engine = MDEngine(radii, positions, lengths, k_n=opts.k_n * REDUCED_P, damping=0.0,
                              walls_mobile=False, boundary=boundary,
                              dashpot=opts.damping > 0, wall_kicks=True)
            bar.stage("mixing", attempt)
            mix(engine, rng, opts)
            clock = _lap(times, "mixing_time", clock)
            bar.stage("compaction", attempt)
            done = compact(engine, REDUCED_P, opts, bar.update)
            times["md_steps"], times["fire_steps"] = done["steps"], done["fire_steps"]
            clock = _lap(times, "compaction_time", clock)
            state = engine.state()
            bar.stage("rigid", attempt)
            try:
                u = rigidify(radii, state["positions"], state["lengths"], REDUCED_P, opts,
                             bar.update, stats=times, periodic=periodic)
            except (PreparationError, ConvergenceError) as exc:
                what = "" if isinstance(exc, PreparationError) else "rigid stage: "
                failures.append(f"attempt {attempt}: {what}{exc}")
                continue
            finally:
                clock = _lap(times, "rigid_time", clock)
            pos = u[:-2].reshape(-1, 2)
            if periodic:
                pos = wrap(pos, u[-2:])[0]
            packing = Packing(radii, pos, u[-2:], {
                "generator": "granular.prepare", "n": n, "seed": seed, "p": p,
                "attempt": attempt, "options": opts.__dict__,
            }, boundary=boundary)
            report = isostaticity(packing, p)
            _lap(times, "check_time", clock)
            if report.isostatic:
                packing.metadata["isostaticity"] = report.as_dict()
                return packing
            failures.append(f"attempt {attempt}: " + "; ".join(report.failures))
    finally:
        times["total_time"] = time.perf_counter() - start
        bar.close()
    raise PreparationError(f"no isostatic sample for n={n}, seed={seed}: " + " | ".join(failures)
                           + _crystal_hint(opts.size_ratio))


#: Above this ``size_ratio`` the discs are nearly equal, and compaction makes crystals.
CRYSTAL_RATIO = 0.9


def _crystal_hint(size_ratio: float) -> str:
    """Why a sample of nearly equal discs fails (docs/preparation.md), or ''."""
    if size_ratio <= CRYSTAL_RATIO:
        return ""
    return (f" (size_ratio = {size_ratio:g}: discs of nearly equal size crystallise into "
            "hyperstatic patches, which have no isostatic rigid equilibrium; samples of "
            f"size_ratio {CRYSTAL_RATIO:g} or less are prepared)")


def _lap(times: dict, name: str, since: float) -> float:
    now = time.perf_counter()
    times[name] = now - since
    return now


class _progress:
    """Stage-wise progress on stderr (tqdm), silent when disabled.

    The statistics after each MD chunk or LP step go to the bar's postfix at most
    every ``interval`` seconds (the MD reports every 2000 steps, far more often
    than anyone can read).
    """

    def __init__(self, enabled: bool, n: int, interval: float = 0.5):
        self.bar = None
        self.interval = interval
        self.shown = -np.inf
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=3, desc=f"prepare N={n}", unit="stage", leave=True,
                            mininterval=interval)
        self.last = ""

    def stage(self, name: str, attempt: int) -> None:
        if self.bar is not None:
            if self.last:
                self.bar.update(1)
            if name == "mixing" and attempt > 0:
                self.bar.reset()
            self.bar.set_description_str(f"{name}" + (f" (retry {attempt})" if attempt else ""))
            self.shown = -np.inf  # show the first statistics of a stage at once
        self.last = name

    def update(self, stage: str, stats: dict) -> None:
        if self.bar is None:
            return
        now = time.monotonic()
        if now - self.shown < self.interval:
            return
        self.shown = now
        self.bar.set_postfix({k: (f"{v:.3g}" if isinstance(v, float) else v)
                              for k, v in list(stats.items())[:4]}, refresh=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.update(self.bar.total - self.bar.n)
            self.bar.close()


def _scalars(res: dict) -> dict[str, float]:
    return {k: float(np.max(v)) for k, v in res.items()}
