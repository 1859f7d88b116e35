"""MD cost of the periodic cell against the box (particle-steps per second).

Workload: the dense packing of :func:`benchmarks.md.lammps_ref.dense_configuration`
(phi = 0.8, diameters uniform in [0.5, 1]), k_n = 1e5, no damping, the walls (box) or
the cell lengths (periodic cell) held, dt = 0.1 sqrt(m_min / k_n), skin 0.1 of the
largest diameter, the same random velocities (rms ``--vrms``, default 0.3, so that both
rebuild their lists during the timed runs). The same positions serve both boundaries: a
disc inside the box is at least R_i + R_j from every image of a disc across its edges.
Each boundary gets an engine of its own, ``--warmup`` untimed steps (compilation
included), then ``--repeats`` timed runs of ``--steps`` steps, the two boundaries taking
turns so that a change in the machine's load touches both; the fastest run counts.
The engine is the serial kernel (``threads=1``, the CPU default for one thread) unless
``--threads`` names another count (>= 2: the team kernel); ``--parallel`` times the
one-launch-per-step path (``serial=False``) instead.

Goal (docs/md.md): periodic within 1.3x of the box's cost per particle-step at N = 1024
and 4900.

Usage::

    .venv/bin/python -m benchmarks.md.periodic              # N = 1024 4900
    .venv/bin/python -m benchmarks.md.periodic --n 1024 --steps 500 --repeats 2

Prints a table and writes ``benchmarks/results/md_periodic.json``.
"""

from __future__ import annotations

import argparse
import time

from benchmarks.common import command, machine, result_path, write_json
from benchmarks.md.throughput import K_N, workload

GOAL = 1.3


def time_boundaries(n: int, steps: int, warmup: int, repeats: int, vrms: float,
                    engine_kw: dict) -> dict:
    """Best wall time of ``steps`` steps for each boundary at size ``n``, interleaved."""
    from granular.kernels.md import MDEngine

    radii, pos, lengths, vel, dt, skin = workload(n, 0, vrms)
    engines = {}
    for boundary in ("walls", "periodic"):
        eng = MDEngine(radii, pos, lengths, k_n=K_N, dt=dt, skin=skin, damping=0.0,
                       walls_mobile=False, boundary=boundary, **engine_kw)
        eng.set_state(velocities=vel)
        eng.run(warmup)
        engines[boundary] = eng
    best = {b: float("inf") for b in engines}
    builds = {b: 0 for b in engines}
    for _ in range(repeats):
        for b, eng in engines.items():
            b0 = eng.rebuilds
            t0 = time.perf_counter()
            eng.run(steps)
            best[b] = min(best[b], time.perf_counter() - t0)
            builds[b] = eng.rebuilds - b0
    rates = {b: n * steps / t for b, t in best.items()}
    return {"n": n, "steps": steps, "best_time_s": best, "rebuilds_last_run": builds,
            "particle_steps_per_s": rates,
            "cost_ratio_periodic_over_walls": rates["walls"] / rates["periodic"]}


def main(argv: list[str] | None = None) -> list[dict]:
    """Run the benchmark, print the table, write the JSON; return the rows."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1024, 4900])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--vrms", type=float, default=0.3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--parallel", action="store_true")
    args = ap.parse_args(argv)
    engine_kw = {"serial": False} if args.parallel else {"threads": args.threads}
    rows = [time_boundaries(n, args.steps, args.warmup, args.repeats, args.vrms, engine_kw)
            for n in args.n]
    print(f"{'N':>6} {'walls p-steps/s':>16} {'periodic p-steps/s':>19} {'cost ratio':>11}"
          f" {'goal <= 1.3':>12}")
    for r in rows:
        rate = r["particle_steps_per_s"]
        ratio = r["cost_ratio_periodic_over_walls"]
        print(f"{r['n']:>6} {rate['walls']:>16.3e} {rate['periodic']:>19.3e} {ratio:>11.2f}"
              f" {'met' if ratio <= GOAL else 'missed':>12}")
    path = write_json(result_path("md_periodic.json"),
                      {"command": command("benchmarks.md.periodic", argv),
                       "engine": engine_kw, "goal_ratio": GOAL, "machine": machine(),
                       "rows": rows})
    print(f"wrote {path}")
    return rows


if __name__ == "__main__":
    main()
