"""MD throughput (particle-steps per second): our Taichi engine, numpy and LAMMPS.

Workload (issue 2, docs/md.md): the dense packing of
:func:`benchmarks.md.lammps_ref.dense_configuration` (phi = 0.8, diameters uniform in [0.5, 1]),
k_n = 1e5, no friction, no damping, four walls held still, dt = 0.1 sqrt(m_min / k_n),
Verlet skin 0.1 (largest diameter 1). Every engine starts from the SAME positions and
the SAME random velocities (rms ``--vrms`` per component, default 0.3, so that every
engine rebuilds its neighbour lists during the timed runs), runs ``--warmup`` untimed
steps (compilation included), then ``--repeats`` timed runs of ``--steps`` steps each
(the state carries on); the fastest run counts, since other load on a shared machine
only ever slows a run down.

Engines:

* ``ours``: :class:`granular.kernels.md.MDEngine` on the CPU, in a fresh process per
  thread count t (``granular.kernels.init("cpu", threads=t)``, ``MDEngine(...,
  threads=t)``): ONE kernel launch per batch of steps; t = 1 is the serial kernel
  (half neighbour lists, one thread), t >= 2 the team kernel (t threads in one
  launch, spin barriers between the phases of a step), same bits.
* ``ours-auto`` (2 threads): the default ``MDEngine(threads=None)``, which times the
  team and the serial kernel on short launches of its own batches, runs the faster and
  times the other again now and then (it is given 4 x 400 steps before the timed runs).
  With ``--busy K`` our engine is timed again with K other processes spinning, and a
  last table sets the default beside its two kernels on the idle and the busy machine.
* ``ours-par``: the one-launch-per-step parallel path (``serial=False``, the GPU
  design) on the CPU, for reference.
* ``numpy``: :mod:`benchmarks.md.numpy_ref` (cKDTree half list rebuilt with the same skin).
* ``lammps``: :func:`benchmarks.md.lammps_ref.lammps_throughput` with 1 and 2 MPI ranks and the pair
  styles ``gran/hooke`` (the reference of the ratios) and ``granular``, both
  frictionless Hookean, when LAMMPS is installed (``apt-get install -y lammps``);
  skipped otherwise.

Usage::

    .venv/bin/python -m benchmarks.md.throughput            # N = 1024 4900 20000
    .venv/bin/python -m benchmarks.md.throughput --n 1024 --steps 500 --repeats 1

``--in-process`` times our engine in this process instead of a fresh one per
configuration (the thread count of Taichi is then whatever this process started with).

Prints a table with the ratios ours / LAMMPS at equal cores and ours / numpy and the
goal of issue 2 (N >= 4900: ours >= LAMMPS at equal cores, our best configuration
per core count), and writes ``benchmarks/results/md_throughput.json`` (with the load
average before and after: on a shared machine every 2-core figure depends on it).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import ROOT, command, machine, result_path, write_json
from benchmarks.md import lammps_ref, numpy_ref

K_N = 1e5


def workload(n: int, seed: int, vrms: float):
    """(radii, positions, lengths, velocities, dt, skin) of the benchmark at size n."""
    radii, pos, lengths = lammps_ref.dense_configuration(n, seed)
    vel = np.random.default_rng(seed).normal(0.0, vrms, size=(n, 2))
    dt = 0.1 * math.sqrt(math.pi * float(radii.min()) ** 2 / K_N)
    skin = 0.1 * 2.0 * float(radii.max())
    return radii, pos, lengths, vel, dt, skin


# ----------------------------------------------------------------------------- ours


#: Our engine's configurations: MDEngine keywords per mode (t: the thread count).
MODES = {
    "ours": lambda t: {"threads": t},             # t = 1: serial kernel, t >= 2: team
    "ours-auto": lambda t: {"threads": None},     # the default: team or serial, by timing
    "ours-par": lambda t: {"serial": False},      # one parallel launch per step
}


def _ours_worker(path: str, mode: str, threads: int, steps: int, warmup: int,
                 repeats: int) -> dict:
    """Time MDEngine in this process (called in a subprocess per configuration)."""
    from granular import kernels
    from granular.kernels.md import TEAM_MIN_STEPS, MDEngine

    kernels.init("cpu", threads=threads)
    data = np.load(path)
    eng = MDEngine(data["radii"], data["positions"], data["lengths"], k_n=K_N,
                   dt=float(data["dt"]), skin=float(data["skin"]), damping=0.0,
                   walls_mobile=False, **MODES[mode](threads))
    eng.set_state(velocities=data["velocities"])
    eng.run(warmup)
    if mode == "ours-auto":   # let the engine time both kernels before the timed runs
        for _ in range(4):
            eng.run(2 * TEAM_MIN_STEPS)
    times, builds = numpy_ref.timed_runs(eng, steps, repeats)
    best = int(np.argmin(times))
    n = eng.n
    return {"n": n, "threads": threads, "mode": mode, "steps": steps,
            "loop_time_s": times[best], "loop_times_s": times,
            "particle_steps_per_s": n * steps / times[best],
            "neighbor_builds": builds[best],
            "ke_last": float(eng.energies()["kinetic"]),
            "neighbour_capacity": eng.neighbour_capacity,
            "team_threads": eng.threads}


def ours_throughput(path: str, mode: str, threads: int, steps: int, warmup: int,
                    repeats: int, in_process: bool = False) -> dict:
    """:func:`_ours_worker` in a fresh process (its Taichi started with ``threads``), or
    in this one with ``in_process``."""
    if in_process:
        return _ours_worker(path, mode, threads, steps, warmup, repeats)
    cmd = [sys.executable, "-m", "benchmarks.md.throughput", "--worker", path, "--mode", mode,
           "--threads", str(threads), "--steps", str(steps), "--warmup", str(warmup),
           "--repeats", str(repeats)]
    env = dict(os.environ, GRANULAR_ARCH="cpu")
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=3600, cwd=ROOT)
    if out.returncode != 0:
        raise RuntimeError(f"worker failed: {' '.join(cmd)}\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


@contextlib.contextmanager
def busy_cores(count: int):
    """``count`` other processes spinning on the CPU for the duration (a busy machine)."""
    spin = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
            for _ in range(count)]
    try:
        yield
    finally:
        for p in spin:
            p.kill()
            p.wait()


def default_engine_table(rows: list[dict], rate) -> list[dict]:
    """Per (N, busy cores): the default engine's throughput beside its serial and team
    kernels', with auto / max(serial, team) and auto / serial (the goals: >= 0.9 of the
    faster kernel on an idle machine, never below the serial kernel on a busy one)."""
    out = []
    for n, busy in sorted({(r["n"], r.get("busy", 0)) for r in rows if r["engine"] in MODES}):
        serial, team = rate("ours", n, 1, busy=busy), rate("ours", n, 2, busy=busy)
        auto = rate("ours-auto", n, 2, busy=busy)
        if auto is None or serial is None:
            continue
        best = max(x for x in (serial, team) if x is not None)
        out.append({"n": n, "busy": busy, "serial": serial, "team": team, "auto": auto,
                    "auto_over_best": auto / best, "auto_over_serial": auto / serial})
    return out


# ----------------------------------------------------------------------------- main


def _fmt(x: float | None, spec: str = ".3e") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, spec)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1024, 4900, 20000])
    ap.add_argument("--steps", type=int, default=2000, help="timed steps per run")
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs; the fastest counts")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--vrms", type=float, default=0.3)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--pair", choices=lammps_ref.PAIR_STYLES, nargs="+",
                    default=["gran/hooke", "granular"],
                    help="LAMMPS pair styles; the ratios use the first (the fastest)")
    ap.add_argument("--modes", nargs="+", choices=list(MODES), default=list(MODES),
                    help="our configurations to time (see the module docstring)")
    ap.add_argument("--busy", type=int, nargs="+", default=[0],
                    help="time our engine with this many other processes spinning (a "
                         "busy machine); LAMMPS and numpy run on the idle machine only")
    ap.add_argument("--no-numpy", action="store_true")
    ap.add_argument("--no-lammps", action="store_true")
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON file (default: benchmarks/results/md_throughput.json)")
    ap.add_argument("--in-process", action="store_true",
                    help="time our engine in this process, not a fresh one per configuration")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--mode", choices=list(MODES), help=argparse.SUPPRESS)
    return ap


def _time_ours(args, path: str, n: int) -> list[dict]:
    """Our engine's rows at size n: every mode, thread count and busy count."""
    rows = []
    for busy in args.busy:
        with busy_cores(busy):
            for mode in args.modes:
                for t in args.threads:
                    if mode == "ours-auto" and t == 1:
                        continue   # the same as ours with one thread
                    r = ours_throughput(path, mode, t, args.steps, args.warmup,
                                        args.repeats, args.in_process)
                    rows.append({"engine": mode, "cores": t, "busy": busy, **r})
                    print(f"  {mode:<9} {t} thr  {r['particle_steps_per_s']:.3e}"
                          f"{f'  ({busy} cores kept busy)' if busy else ''}", flush=True)
    return rows


def _time_peers(args, work: tuple, have_lammps: bool) -> list[dict]:
    """numpy's and LAMMPS's rows on the same workload (the idle machine)."""
    radii, pos, lengths, vel, dt, skin = work
    rows = []
    if not args.no_numpy:
        r = numpy_ref.numpy_throughput(radii, pos, lengths, k_n=K_N, dt=dt,
                                      nsteps=args.steps, velocities=vel, skin=skin,
                                      warmup=args.warmup, repeats=args.repeats)
        rows.append({"engine": "numpy", "cores": 1, **r})
        print(f"  numpy    1 thr  {r['particle_steps_per_s']:.3e}", flush=True)
    if have_lammps:
        for pair in args.pair:
            for ranks in args.ranks:
                r = lammps_ref.lammps_throughput(
                    radii, pos, lengths, k_n=K_N, dt=dt, nsteps=args.steps,
                    ranks=ranks, velocities=vel, pair=pair, skin=skin,
                    warmup=args.warmup, repeats=args.repeats)
                rows.append({"engine": "lammps", "pair": pair, "cores": ranks, **r})
                print(f"  lammps   {ranks} rank {r['particle_steps_per_s']:.3e} "
                      f"({pair})", flush=True)
    return rows


def _measure(args, have_lammps: bool) -> tuple[list[dict], list[dict]]:
    """(runs, sizes): every engine timed at every size of ``args.n``."""
    rows: list[dict] = []
    sizes: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="md_throughput_") as tmp:
        for n in args.n:
            work = workload(n, args.seed, args.vrms)
            radii, pos, lengths, vel, dt, skin = work
            path = os.path.join(tmp, f"work_{n}.npz")
            np.savez(path, radii=radii, positions=pos, lengths=lengths, velocities=vel,
                     dt=dt, skin=skin)
            sizes.append({"n": n, "dt": dt, "skin": skin, "lengths": lengths.tolist(),
                          "packing_fraction": lammps_ref.packing_fraction(radii, lengths),
                          "max_overlap": lammps_ref.max_overlap(radii, pos, lengths)})
            print(f"N = {n}: dt = {dt:.4e}, phi = {sizes[-1]['packing_fraction']:.3f}, "
                  f"{args.steps} steps x {args.repeats}", flush=True)
            rows += _time_ours(args, path, n)
            rows += _time_peers(args, work, have_lammps)
    return rows, sizes


def _rate_of(rows: list[dict]):
    """rate(engine, n, cores=None, pair=None, busy=0): the particle-steps/s of the first
    matching row, or None."""
    def rate(engine: str, n: int, cores: int | None = None, pair: str | None = None,
             busy: int = 0) -> float | None:
        for r in rows:
            if (r["engine"] == engine and r["n"] == n and cores in (None, r["cores"])
                    and pair in (None, r.get("pair")) and r.get("busy", 0) == busy):
                return r["particle_steps_per_s"]
        return None
    return rate


def ratio_table(rows: list[dict], rate, pairs: list[str], have_lammps: bool) -> list[dict]:
    """Our idle-machine rows with ours / LAMMPS (per pair style, at equal cores) and
    ours / numpy."""
    ref_pair, others = pairs[0], pairs[1:]
    table = []
    for r in rows:
        if r["engine"] not in MODES or r.get("busy"):
            continue  # the busy rows are in the default engine's table
        ours = r["particle_steps_per_s"]
        lmp = rate("lammps", r["n"], r["cores"], ref_pair) if have_lammps else None
        npy = rate("numpy", r["n"])
        row = {"n": r["n"], "engine": r["engine"], "cores": r["cores"], "ours": ours,
               "lammps": lmp, "lammps_pair": ref_pair if lmp else None, "numpy": npy,
               "ours_over_lammps": ours / lmp if lmp else None,
               "ours_over_numpy": ours / npy if npy else None}
        for pair in others:
            other = rate("lammps", r["n"], r["cores"], pair) if have_lammps else None
            row[f"lammps_{pair}"] = other
            row[f"ours_over_lammps_{pair}"] = ours / other if other else None
        table.append(row)
    return table


def _print_tables(args, rows: list[dict], table: list[dict], default_rows: list[dict]):
    ref_pair, others = args.pair[0], args.pair[1:]
    print()
    print(f"particle-steps/s (fastest of {args.repeats} runs of {args.steps} steps); "
          f"LAMMPS = pair_style {ref_pair}")
    head = (f"{'N':>6} {'engine':>9} {'cores':>5} {'ours':>10} {'LAMMPS':>10} "
            f"{'numpy':>10} {'ours/LAMMPS':>11} {'ours/numpy':>10}")
    head += "".join(f" {'LAMMPS ' + p:>18} {'ours/that':>9}" for p in others)
    print(head)
    print("-" * len(head))
    for t in table:
        line = (f"{t['n']:>6} {t['engine']:>9} {t['cores']:>5} {_fmt(t['ours'])} "
                f"{_fmt(t['lammps']):>10} {_fmt(t['numpy']):>10} "
                f"{_fmt(t['ours_over_lammps'], '.2f'):>11} "
                f"{_fmt(t['ours_over_numpy'], '.1f'):>10}")
        for p in others:
            line += (f" {_fmt(t[f'lammps_{p}']):>18} "
                     f"{_fmt(t[f'ours_over_lammps_{p}'], '.2f'):>9}")
        print(line)
    print()
    print("neighbour-list builds per timed run / kinetic energy at the end:")
    for r in rows:
        extra = f" ({r['pair']})" if "pair" in r else ""
        print(f"  N={r['n']:>6} {r['engine']:>8} {r['cores']} cores: "
              f"{r.get('neighbor_builds')} builds, KE {_fmt(r.get('ke_last'), '.4g')}{extra}")
    if default_rows:
        print()
        print("the default engine (ours-auto) against its two kernels (ours, 1 and 2 threads):")
        print(f"{'N':>6} {'busy':>4} {'serial':>10} {'team':>10} {'auto':>10} "
              f"{'auto/best':>9} {'auto/serial':>11}")
        for d in default_rows:
            print(f"{d['n']:>6} {d['busy']:>4} {_fmt(d['serial'])} {_fmt(d['team'])} "
                  f"{_fmt(d['auto'])} {_fmt(d['auto_over_best'], '.2f'):>9} "
                  f"{_fmt(d['auto_over_serial'], '.2f'):>11}")


def goal_rows(table: list[dict]) -> list[dict]:
    """The goal of issue 2: at N >= 4900, ours >= LAMMPS at equal cores; per (N, cores)
    our best configuration counts ("ours" with t threads, or the default "ours-auto")."""
    goal = []
    for n in sorted({t["n"] for t in table if t["n"] >= 4900}):
        for cores in sorted({t["cores"] for t in table}):
            cands = [t for t in table if t["n"] == n and t["cores"] == cores
                     and t["engine"] in ("ours", "ours-auto") and t["ours_over_lammps"]]
            if cands:
                best = max(cands, key=lambda t: t["ours_over_lammps"])
                goal.append({"n": n, "cores": cores, "engine": best["engine"],
                             "ours_over_lammps": best["ours_over_lammps"]})
    return goal


def main(argv: list[str] | None = None) -> dict:
    args = _parser().parse_args(argv)
    if args.worker:
        print(json.dumps(_ours_worker(args.worker, args.mode, args.threads[0], args.steps,
                                      args.warmup, args.repeats)))
        return {}

    load0 = list(os.getloadavg())
    have_lammps = lammps_ref.available() and not args.no_lammps
    if not have_lammps and not args.no_lammps:
        print("LAMMPS not found: skipped (apt-get install -y lammps)")
    rows, sizes = _measure(args, have_lammps)
    rate = _rate_of(rows)
    default_rows = default_engine_table(rows, rate)
    table = ratio_table(rows, rate, args.pair, have_lammps)
    _print_tables(args, rows, table, default_rows)
    lammps_info = None
    if have_lammps:
        lammps_info = {"version": next(r["lammps_version"] for r in rows
                                       if r["engine"] == "lammps"),
                       "pair_styles": sorted({r["pair_style"] for r in rows
                                              if r["engine"] == "lammps"})}
    goal = goal_rows(table)
    result = {
        "command": command("benchmarks.md.throughput", argv),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": machine(),
        "load_average": {"start": load0, "end": list(os.getloadavg())},
        "lammps": lammps_info,
        "settings": {"k_n": K_N, "steps": args.steps, "warmup": args.warmup,
                     "repeats": args.repeats, "seed": args.seed, "vrms": args.vrms,
                     "walls": "four, fixed", "damping": 0.0, "pairs": args.pair},
        "sizes": sizes,
        "runs": rows,
        "table": table,
        "default_engine": default_rows,
        "goal": goal,
        "goal_met": all(g["ours_over_lammps"] >= 1.0 for g in goal) if goal else None,
    }
    if goal:
        print("\ngoal (N >= 4900, ours >= LAMMPS at equal cores): "
              + ", ".join(f"N={g['n']} {g['cores']} core(s) {g['ours_over_lammps']:.2f} "
                          f"({g['engine']})" for g in goal)
              + (" -> met" if result["goal_met"] else " -> NOT met"))
    out = write_json(args.out or result_path("md_throughput.json"), result)
    print(f"\nwrote {out}")
    return result


if __name__ == "__main__":
    main()
