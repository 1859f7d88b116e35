"""LAMMPS reference for the soft-disc MD throughput (particle-steps per second).

A benchmark script can time our Taichi MD engine and, in the same run, LAMMPS
on the *same* workload, and print the ratio::

    from benchmarks.md import lammps_ref
    if lammps_ref.available():
        radii, pos, lengths = lammps_ref.dense_configuration(4900, seed=0)
        dt = 0.1 * (np.pi * radii.min() ** 2 / 1e5) ** 0.5
        ref = lammps_ref.lammps_throughput(radii, pos, lengths, dt=dt, nsteps=2000)
        print(ref["particle_steps_per_s"])

Run as ``python -m benchmarks.md.lammps_ref --n 1024 4900 --ranks 1 2``, it prints a
small table.

Workload, matched to docs/md.md
-------------------------------
* ``dimension 2``, ``atom_style sphere``, ``fix enforce2d``, ``comm_modify vel
  yes``; box [0, L1] x [0, L2] with ``boundary f f p`` (z is a dummy periodic
  slab of thickness 1).
* Masses m_i = pi R_i^2 (areal density 1). ``atom_style sphere`` in this
  version turns the data file's density column into 4/3 pi R^3 rho even with
  ``dimension 2``, so the masses are reset after reading with ``set group all
  density/disc 1.0`` (m = pi R^2 rho); the script then compares the total
  mass with sum(pi R_i^2) and stops ("MASS CHECK FAILED", RuntimeError here)
  if they differ.
* Contacts: linear (Hookean) normal spring k_n * overlap plus normal viscous
  damping F = -m_eff * damping * v_n (``damping`` in 1/time, default 0), no
  tangential force, no friction, no gravity. The default pair style is
  ``pair_style gran/hooke k_n 0.0 damping 0.0 0.0 0`` (Kt = 0, gamma_t = 0,
  xmu = 0, dampflag = 0): the tangential force is capped at xmu * F_n = 0 and
  no shear history is kept. ``pair="granular"`` selects the general style
  instead: ``pair_coeff * * hooke k_n damping tangential linear_nohistory 0 0
  damping mass_velocity`` (same forces, a slower code path).
* Walls: four *fixed* planes x = 0, x = L1, y = 0, y = L2 through ``fix
  wall/gran`` with the same normal model (m_eff = m_i). Our MD moves walls 1
  and 2; for a throughput comparison fixed walls are enough (two extra
  degrees of freedom out of 2N).
* Integration: velocity Verlet, ``fix nve`` (translations only; the torques
  are identically zero without tangential force, so rotations do not matter).
* Neighbour list: ``neighbor <skin> bin`` with skin = 0.1 * largest diameter by
  default, ``neigh_modify delay 0 every 1 check yes``.
* Timing: a short untimed warm-up run, then ``run nsteps``; the figure is the
  second run's "Loop time of X on P procs for S steps with N atoms" (setup,
  data reading and the first neighbour build are excluded). One MPI rank per
  process, ``OMP_NUM_THREADS=1``.

Caveats: from the configuration of :func:`dense_configuration` at rest the
discs barely move, so the timed run may rebuild the neighbour list zero
times; pass ``velocities`` (e.g. rms 0.3) to include rebuilds (~5 per 1000
steps, 10-20 % slower). On a machine shared with other jobs, timings with
ranks > 1 jump by up to 10x; use ``repeats=3`` (fastest run counts).

Tested with the Debian 12 package, LAMMPS 29 Sep 2021 - Update 2
(``lmp`` binary, built with MPI and the GRANULAR package)::

    apt-get update && apt-get install -y lammps   # also pulls openmpi-bin

``mpirun`` (OpenMPI or MPICH) is used for ranks > 1; as root OpenMPI needs
``--allow-run-as-root``, which is added automatically.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

#: Binaries tried in this order.
LAMMPS_BINARIES = ("lmp", "lmp_serial", "lmp_mpi", "lammps")
#: Pair styles this module knows how to write.
PAIR_STYLES = ("gran/hooke", "granular")

_LOOP_RE = re.compile(
    r"Loop time of\s+(\S+)\s+on\s+(\d+)\s+procs\s+for\s+(\d+)\s+steps\s+with\s+(\d+)\s+atoms")
_BUILDS_RE = re.compile(r"Neighbor list builds\s*=\s*(\d+)")
_VERSION_RE = re.compile(r"^LAMMPS \((.+)\)\s*$", re.MULTILINE)


def _find_lammps() -> str | None:
    env = os.environ.get("LAMMPS_BINARY")
    if env and shutil.which(env):
        return shutil.which(env)
    for name in LAMMPS_BINARIES:
        path = shutil.which(name)
        if path:
            return path
    return None


def _find_mpirun() -> str | None:
    for name in ("mpirun", "mpiexec"):
        path = shutil.which(name)
        if path:
            return path
    return None


def available() -> bool:
    """True when a LAMMPS binary is on PATH (or named by $LAMMPS_BINARY)."""
    return _find_lammps() is not None


def _mpi_prefix(ranks: int) -> list[str]:
    mpirun = _find_mpirun()
    if mpirun is None:
        raise RuntimeError(f"ranks={ranks} needs mpirun or mpiexec, none found on PATH")
    try:
        banner = subprocess.run([mpirun, "--version"], capture_output=True, text=True,
                                timeout=30).stdout + ""
    except (OSError, subprocess.SubprocessError):
        banner = ""
    cmd = [mpirun, "-np", str(ranks)]
    if "Open MPI" in banner or "OpenRTE" in banner:
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            cmd.append("--allow-run-as-root")
        cmd += ["--oversubscribe", "--bind-to", "none"]
    return cmd


def _write_data(path: Path, radii: np.ndarray, positions: np.ndarray,
                lengths: np.ndarray) -> None:
    n = len(radii)
    lines = [
        "granular benchmark: frictionless discs (masses reset by the input script)",
        "",
        f"{n} atoms",
        "1 atom types",
        "",
        f"0.0 {lengths[0]:.17g} xlo xhi",
        f"0.0 {lengths[1]:.17g} ylo yhi",
        "-0.5 0.5 zlo zhi",
        "",
        "Atoms # sphere",
        "",
    ]
    # atom-ID atom-type diameter density x y z
    body = [f"{i + 1} 1 {2.0 * r:.17g} 1.0 {x:.17g} {y:.17g} 0.0"
            for i, (r, (x, y)) in enumerate(zip(radii, positions, strict=True))]
    path.write_text("\n".join(lines + body) + "\n")


def _write_velocities(path: Path, velocities: np.ndarray) -> None:
    body = [f"{i + 1} {vx:.17g} {vy:.17g} 0.0 0.0 0.0 0.0"
            for i, (vx, vy) in enumerate(velocities)]
    with path.open("a") as fh:
        fh.write("\nVelocities\n\n" + "\n".join(body) + "\n")


def _input_script(*, lengths: np.ndarray, k_n: float, damping: float, dt: float,
                  nsteps: int, warmup: int, skin: float, pair: str, total_mass: float,
                  thermo_every: int, repeats: int) -> str:
    l1, l2 = (f"{v:.17g}" for v in lengths)
    if pair == "gran/hooke":
        pair_lines = [f"pair_style gran/hooke {k_n:.17g} 0.0 {damping:.17g} 0.0 0.0 0",
                      "pair_coeff * *"]
        wall_model = f"hooke {k_n:.17g} 0.0 {damping:.17g} 0.0 0.0 0"
    elif pair == "granular":
        model = (f"hooke {k_n:.17g} {damping:.17g} tangential linear_nohistory 0.0 0.0 "
                 "damping mass_velocity")
        pair_lines = ["pair_style granular", f"pair_coeff * * {model}"]
        wall_model = f"granular {model}"
    else:
        raise ValueError(f"pair must be one of {PAIR_STYLES}, got {pair!r}")
    lines = [
        "# generated by benchmarks/md/lammps_ref.py",
        "units lj",
        "dimension 2",
        "boundary f f p",
        "atom_style sphere",
        "atom_modify map array",
        "comm_modify vel yes",
        "newton off",
        "read_data data.bench",
        "set group all density/disc 1.0",
        "variable mtot equal mass(all)",
        f'if "$(abs(v_mtot - {total_mass:.17g})) > $(1e-9 * {total_mass:.17g})" then &',
        f'  "print \'MASS CHECK FAILED: $(v_mtot) != {total_mass:.17g}\'" "quit 3"',
        *pair_lines,
        f"neighbor {skin:.17g} bin",
        "neigh_modify delay 0 every 1 check yes",
        "fix integ all nve",
        f"fix wx all wall/gran {wall_model} xplane 0.0 {l1}",
        f"fix wy all wall/gran {wall_model} yplane 0.0 {l2}",
        "fix twod all enforce2d",
        f"timestep {dt:.17g}",
        "thermo_style custom step atoms ke",
        "thermo_modify norm no lost error flush yes",
        f"thermo {thermo_every}",
        f"run {warmup}",
        *[f"run {nsteps}"] * repeats,
    ]
    return "\n".join(lines) + "\n"


def _parse_thermo(text: str) -> list[tuple[int, float]]:
    """(step, kinetic energy) rows of every thermo block."""
    rows: list[tuple[int, float]] = []
    in_block = False
    for line in text.splitlines():
        parts = line.split()
        if parts[:2] == ["Step", "Atoms"]:
            in_block = True
            continue
        if in_block:
            if len(parts) == 3 and parts[0].lstrip("-").isdigit():
                try:
                    rows.append((int(parts[0]), float(parts[2])))
                except ValueError:
                    rows.append((int(parts[0]), math.nan))
            else:
                in_block = False
    return rows


def _checked_scene(radii, positions, lengths):
    """(radii (N,), positions (N, 2), lengths (2,)) as float arrays, every centre in the
    box [0, L1] x [0, L2]; ValueError otherwise."""
    radii = np.asarray(radii, dtype=np.float64).reshape(-1)
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    lengths = np.asarray(lengths, dtype=np.float64).reshape(-1)
    if positions.shape[0] != radii.shape[0] or lengths.shape != (2,):
        raise ValueError("need radii (N,), positions (N, 2) and lengths (L1, L2)")
    if np.any(positions < 0.0) or np.any(positions > lengths[None, :]):
        raise ValueError("every disc centre must lie inside the box [0, L1] x [0, L2]")
    return radii, positions, lengths


def _timings(out: str, script: Path, *, n: int, repeats: int, warmup: int,
             pair: str) -> dict:
    """The result of :func:`lammps_throughput` from LAMMPS's output ``out`` (the fastest
    of the last ``repeats`` timed runs) and its input ``script``."""
    loops = _LOOP_RE.findall(out)
    builds = _BUILDS_RE.findall(out)
    if len(loops) < 1 + repeats or len(builds) != len(loops):
        raise RuntimeError("missing timing lines for the timed runs in LAMMPS output\n"
                           + _tail(out))
    timed = loops[-repeats:]
    best = min(range(repeats), key=lambda k: float(timed[k][0]))
    loop_time, procs, steps, atoms = timed[best]
    loop_time_s, steps, atoms = float(loop_time), int(steps), int(atoms)
    if atoms != n:
        raise RuntimeError(f"LAMMPS ended with {atoms} atoms, expected {n}\n" + _tail(out))
    thermo = [ke for step, ke in _parse_thermo(out) if step >= warmup]
    if not thermo or not all(math.isfinite(ke) for ke in thermo):
        raise RuntimeError("kinetic energy is not finite in LAMMPS output\n" + _tail(out))
    match = _VERSION_RE.search(out)
    version = match.group(1) if match else "unknown"
    lines = script.read_text().splitlines()
    pair_line = next((ln.strip() for ln in lines if ln.startswith("pair_style")), pair)
    if pair == "granular":
        pair_line += "; " + next(ln.strip() for ln in lines if ln.startswith("pair_coeff"))
    return {
        "n": n,
        "ranks": int(procs),
        "steps": steps,
        "loop_time_s": loop_time_s,
        "particle_steps_per_s": n * steps / loop_time_s if loop_time_s > 0 else math.inf,
        "lammps_version": version,
        "pair_style": pair_line,
        "ke_first": thermo[0],
        "ke_last": thermo[-1],
        "ke_max": max(thermo),
        "neighbor_builds": int(builds[len(builds) - repeats + best]),
        "loop_times_s": [float(t[0]) for t in timed],
    }


def lammps_throughput(radii, positions, lengths, *, k_n: float = 1e5, dt: float,
                      nsteps: int, ranks: int = 1, damping: float = 0.0, workdir=None,
                      velocities=None, pair: str = "gran/hooke", skin: float | None = None,
                      warmup: int = 100, repeats: int = 1,
                      timeout: float = 1800.0) -> dict | None:
    """Time ``nsteps`` LAMMPS MD steps of the disc packing; None if LAMMPS is missing.

    ``radii`` (N,), ``positions`` (N, 2) in the box [0, L1] x [0, L2] with
    ``lengths = (L1, L2)``. ``damping`` is the normal viscous coefficient
    gamma_n in 1/time (force -m_eff gamma_n v_n). ``velocities`` (N, 2)
    defaults to zero. ``workdir`` keeps the data file, input script and log
    there (a temporary directory otherwise). ``skin`` defaults to 0.1 times
    the largest diameter. ``warmup`` untimed steps run first. With
    ``repeats`` > 1 the timed ``run nsteps`` is issued that many times in the
    same LAMMPS process (the state carries on) and the fastest is reported:
    use it on a shared machine, where other load only ever slows a run down.

    Returns ``{"n", "ranks", "steps", "loop_time_s", "particle_steps_per_s",
    "lammps_version", "pair_style", "ke_first", "ke_last", "ke_max",
    "neighbor_builds", "loop_times_s"}`` where the kinetic energies are those LAMMPS printed
    during the timed runs, ``neighbor_builds`` counts the list rebuilds of the
    reported run and ``loop_times_s`` lists every timed run.
    Raises RuntimeError (with the end of LAMMPS's output) when LAMMPS fails,
    no timing line is found or the kinetic energy is not finite.
    """
    lmp = _find_lammps()
    if lmp is None:
        return None
    radii, positions, lengths = _checked_scene(radii, positions, lengths)
    if nsteps < 1 or ranks < 1 or repeats < 1 or warmup < 0 or dt <= 0:
        raise ValueError("need nsteps >= 1, ranks >= 1, repeats >= 1, warmup >= 0, dt > 0")
    if pair not in PAIR_STYLES:
        raise ValueError(f"pair must be one of {PAIR_STYLES}, got {pair!r}")
    n = len(radii)
    if skin is None:
        skin = 0.1 * 2.0 * float(radii.max())
    total_mass = float(np.sum(np.pi * radii**2))

    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="lammps_ref_")
        wdir = Path(tmp.name)
    else:
        wdir = Path(workdir)
        wdir.mkdir(parents=True, exist_ok=True)
    try:
        _write_data(wdir / "data.bench", radii, positions, lengths)
        if velocities is not None:
            vel = np.asarray(velocities, dtype=np.float64).reshape(n, 2)
            _write_velocities(wdir / "data.bench", vel)
        thermo_every = max(1, nsteps // 10)
        (wdir / "in.bench").write_text(_input_script(
            lengths=lengths, k_n=k_n, damping=damping, dt=dt, nsteps=int(nsteps),
            warmup=int(warmup), skin=skin, pair=pair, total_mass=total_mass,
            thermo_every=thermo_every, repeats=int(repeats)))
        cmd = [lmp, "-in", "in.bench", "-log", "log.lammps", "-nocite"]
        if ranks > 1:
            cmd = _mpi_prefix(ranks) + cmd
        env = dict(os.environ, OMP_NUM_THREADS="1")
        try:
            proc = subprocess.run(cmd, cwd=wdir, env=env, capture_output=True, text=True,
                                  timeout=timeout)
        except subprocess.TimeoutExpired as exc:
            out = (exc.stdout or "") if isinstance(exc.stdout, str) else ""
            raise RuntimeError(f"LAMMPS timed out after {timeout} s: {' '.join(cmd)}\n"
                               + _tail(out)) from None
        out = proc.stdout + ("\n" + proc.stderr if proc.stderr else "")
        if proc.returncode != 0 or "MASS CHECK FAILED" in out:
            raise RuntimeError(f"LAMMPS failed (exit {proc.returncode}): {' '.join(cmd)}\n"
                               + _tail(out))
        return _timings(out, wdir / "in.bench", n=n, repeats=repeats, warmup=warmup,
                        pair=pair)
    finally:
        if tmp is not None:
            tmp.cleanup()


def _tail(text: str, lines: int = 30) -> str:
    return "\n".join(text.strip().splitlines()[-lines:])


def dense_configuration(n: int, seed: int = 0, *, phi: float = 0.8,
                        overlap: float = 5e-5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A dense, slightly overlapping disc packing, built without the granular MD.

    Diameters are uniform in [0.5, 1]. Two stages, both plain numpy/scipy:

    1. sequential deposition (:func:`deposit`): a non-overlapping pile at a
       packing fraction of about 0.76;
    2. the pile and its box are scaled affinely to packing fraction ``phi``
       and the harmonic overlap energy is minimised (FIRE) until no disc-disc
       or disc-wall overlap exceeds ``overlap`` (largest diameter = 1).

    Below jamming (phi ~ 0.84) stage 2 converges in a few hundred steps; the
    result has many contacts with overlaps in (0, ``overlap``], zero
    velocities and forces of order k_n * ``overlap``, so an MD run started on
    it stays calm. Deterministic for a given ``seed``.

    Returns ``(radii (N,), positions (N, 2), lengths (2,))``.
    """
    radii, pos, lengths = deposit(n, seed)
    scale = math.sqrt(packing_fraction(radii, lengths) / phi)
    pos, lengths = pos * scale, lengths * scale
    return radii, _fire_relax(radii, pos, lengths, overlap), lengths


def _fire_relax(radii: np.ndarray, pos: np.ndarray, lengths: np.ndarray, tol: float,
                max_iter: int = 50_000) -> np.ndarray:
    """Minimise 1/2 sum(overlap^2) by FIRE until the largest overlap is below ``tol``."""
    from scipy.spatial import cKDTree

    n = len(radii)
    pos = pos.copy()
    vel = np.zeros_like(pos)
    margin = 0.2 * float(radii.max())
    ref = pos.copy()
    pairs = cKDTree(pos).query_pairs(2.0 * float(radii.max()) + margin, output_type="ndarray")
    dt, dt_max, alpha, n_pos = 0.05, 0.2, 0.1, 0
    for _ in range(max_iter):
        if np.max(np.abs(pos - ref)) > 0.25 * margin:
            ref = pos.copy()
            pairs = cKDTree(pos).query_pairs(2.0 * float(radii.max()) + margin,
                                             output_type="ndarray")
        i, j = pairs[:, 0], pairs[:, 1]
        d = pos[i] - pos[j]
        dist = np.hypot(d[:, 0], d[:, 1])
        ov = radii[i] + radii[j] - dist
        hit = ov > 0
        lo = radii[:, None] - pos
        hi = pos + radii[:, None] - lengths[None, :]
        worst = max(float(ov.max(initial=0.0)), float(lo.max()), float(hi.max()))
        if worst < tol:
            return pos
        fn = (ov[hit] / dist[hit])[:, None] * d[hit]
        force = np.clip(lo, 0.0, None) - np.clip(hi, 0.0, None)
        for k in (0, 1):
            force[:, k] += (np.bincount(i[hit], fn[:, k], minlength=n)
                            - np.bincount(j[hit], fn[:, k], minlength=n))
        if np.sum(force * vel) > 0.0:
            vel = (1.0 - alpha) * vel + alpha * force * (
                np.linalg.norm(vel) / max(float(np.linalg.norm(force)), 1e-300))
            n_pos += 1
            if n_pos > 5:
                dt, alpha = min(1.1 * dt, dt_max), 0.99 * alpha
        else:
            vel[:] = 0.0
            dt, alpha, n_pos = 0.5 * dt, 0.1, 0
        vel += dt * force
        pos += dt * vel
    raise RuntimeError(f"overlap relaxation did not converge (largest overlap {worst:.3g}); "
                       "is phi above jamming?")


def deposit(n: int, seed: int = 0, *, aspect: float = 1.0, window: float = 2.0,
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A non-overlapping pile of n discs (diameters uniform in [0.5, 1]), phi ~ 0.76.

    Discs are deposited one by one in sweeps that go back and forth between
    the side walls: each disc falls to the lowest point of the pile within a
    window of ``window`` largest diameters ahead of the previous disc. About
    15 % extra discs are deposited and the n lowest kept, so the top is nearly
    flat; the box height is the top of the highest kept disc, its width is
    chosen so that height / width is about ``aspect``.
    """
    rng = np.random.default_rng(seed)
    m = int(math.ceil(1.15 * n)) + 16
    radii = rng.uniform(0.25, 0.5, size=m)
    rmax = float(radii.max())
    l1 = math.sqrt(float(np.sum(np.pi * radii[:n] ** 2)) / (0.76 * aspect))
    ncx = max(1, int(l1 / (2.0 * rmax)))
    cell = l1 / ncx
    columns: list[list[int]] = [[] for _ in range(ncx)]  # disc ids, in placement order
    cells: dict[tuple[int, int], list[int]] = {}
    pos = np.zeros((m, 2))
    x_prev = r_prev = 0.0
    step = +1.0
    width = 2.0 * rmax * window
    for i in range(m):
        r = radii[i]
        if i == 0:
            lo = r
        else:
            lo = x_prev + step * 0.5 * (r_prev + r)
            if not r <= lo <= l1 - r:  # turn round at the side wall
                step = -step
                lo = min(max(lo, r), l1 - r)
        hi = min(max(lo + step * width, r), l1 - r)
        xs = np.linspace(lo, hi, int(24 * window)) if hi != lo else np.array([lo])
        a, b = min(xs[0], xs[-1]), max(xs[0], xs[-1])
        cx_lo = max(0, int((a - r - rmax) / cell))
        cx_hi = min(ncx - 1, int((b + r + rmax) / cell))
        # the most recently placed discs of a column are the top of the pile there;
        # fall back to every disc of the columns if the landing point overlaps one
        recent = [j for cx in range(cx_lo, cx_hi + 1) for j in columns[cx][-24:]]
        x, y = _land(xs, r, recent, radii, pos)
        if _overlaps(x, y, r, cells, cell, radii, pos):
            every = [j for cx in range(cx_lo, cx_hi + 1) for j in columns[cx]]
            x, y = _land(xs, r, every, radii, pos)
        pos[i] = x, y
        x_prev, r_prev = x, r
        cx = min(ncx - 1, int(x / cell))
        columns[cx].append(i)
        cells.setdefault((cx, int(y / cell)), []).append(i)
    keep = np.sort(np.argsort(pos[:, 1] + radii, kind="stable")[:n])
    radii, pos = radii[keep], pos[keep]
    return radii, pos, np.array([l1, float(np.max(pos[:, 1] + radii))])


def _land(xs: np.ndarray, r: float, cand: list[int], radii: np.ndarray,
          pos: np.ndarray) -> tuple[float, float]:
    """Lowest rest point over the abscissae ``xs`` of a disc dropped on ``cand``."""
    y = np.full(xs.shape, r)
    if cand:
        cj = np.asarray(cand)
        dx = xs[:, None] - pos[cj, 0][None, :]
        reach = (radii[cj] + r)[None, :]
        lift = np.where(np.abs(dx) < reach,
                        pos[cj, 1][None, :] + np.sqrt(np.maximum(reach**2 - dx**2, 0.0)),
                        -np.inf)
        y = np.maximum(y, lift.max(axis=1))
    k = int(np.argmin(y))
    return float(xs[k]), float(y[k])


def _overlaps(x: float, y: float, r: float, cells: dict[tuple[int, int], list[int]],
              cell: float, radii: np.ndarray, pos: np.ndarray) -> bool:
    cx, cy = int(x / cell), int(y / cell)
    near = [j for a in (cx - 1, cx, cx + 1) for b in (cy - 1, cy, cy + 1)
            for j in cells.get((a, b), ())]
    if not near:
        return False
    nj = np.asarray(near)
    d = np.hypot(pos[nj, 0] - x, pos[nj, 1] - y)
    return bool(np.any(d < (radii[nj] + r) * (1.0 - 1e-12)))


def max_overlap(radii: np.ndarray, positions: np.ndarray, lengths: np.ndarray) -> float:
    """Largest disc-disc or disc-wall overlap (0 if none)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(positions)
    pairs = tree.query_pairs(2.0 * float(radii.max()), output_type="ndarray")
    worst = 0.0
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        d = np.linalg.norm(positions[i] - positions[j], axis=1)
        worst = max(worst, float(np.max(radii[i] + radii[j] - d)))
    walls = np.concatenate([radii - positions[:, 0], radii - positions[:, 1],
                            positions[:, 0] + radii - lengths[0],
                            positions[:, 1] + radii - lengths[1]])
    return max(worst, float(walls.max()), 0.0)


def packing_fraction(radii: np.ndarray, lengths: np.ndarray) -> float:
    return float(np.sum(np.pi * radii**2) / (lengths[0] * lengths[1]))


def main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1024, 4900])
    ap.add_argument("--ranks", type=int, nargs="+", default=[1])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--pair", choices=PAIR_STYLES, default="gran/hooke")
    ap.add_argument("--k-n", type=float, default=1e5)
    ap.add_argument("--damping", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs; the fastest counts")
    ap.add_argument("--vrms", type=float, default=0.0,
                    help="random initial velocities of this rms per component (default 0)")
    args = ap.parse_args(argv)
    if not available():
        print("LAMMPS not found (apt-get install -y lammps)")
        return
    for n in args.n:
        radii, pos, lengths = dense_configuration(n, args.seed)
        dt = 0.1 * math.sqrt(np.pi * radii.min() ** 2 / args.k_n)
        print(f"N={n}: phi={packing_fraction(radii, lengths):.3f} "
              f"max overlap={max_overlap(radii, pos, lengths):.2e} dt={dt:.3e}")
        vel = None
        if args.vrms > 0:
            vel = np.random.default_rng(args.seed).normal(0.0, args.vrms, size=(n, 2))
        for ranks in args.ranks:
            res = lammps_throughput(radii, pos, lengths, k_n=args.k_n, dt=dt,
                                    nsteps=args.steps, ranks=ranks, damping=args.damping,
                                    pair=args.pair, velocities=vel, repeats=args.repeats)
            print(f"  ranks={ranks} steps={res['steps']} loop={res['loop_time_s']:.3f} s "
                  f"-> {res['particle_steps_per_s']:.3e} particle-steps/s "
                  f"(KE first/max/last {res['ke_first']:.2e}/{res['ke_max']:.2e}/"
                  f"{res['ke_last']:.2e}; {res['neighbor_builds']} list builds; "
                  f"LAMMPS {res['lammps_version']})")


if __name__ == "__main__":
    main()
