"""MD driver throughput: increments per second and particle-steps per second versus N.

Usage: python -m benchmarks.md.driver [--sizes 1024 3025] [--q-max 0.2] [--dq 1e-3]
       [--seed 0] [--option KEY=VALUE ...]

Each size: prepare one sample (not timed), reset the MD driver (timed apart),
then step q from 0 to q_max in increments dq with a progress bar and time it.
A run shorter than q = 0.2 is extrapolated linearly to the 200 increments of the
paper's protocol (flagged in the output: the late increments rearrange more and
cost more, so it is a lower bound). Prints a table and writes
benchmarks/results/md_driver.json.
"""

from __future__ import annotations

import argparse
import math
import os
import time

from tqdm.auto import tqdm

from benchmarks.common import command, machine, result_path, sample, write_json
from granular.drivers.md import MDDriver
from granular.loading.biaxial import Biaxial
from granular.registry import parse_spec


def measure(n: int, seed: int, q_max: float, dq: float, options: dict) -> dict:
    """Time one MD run on a fresh sample of n discs."""
    packing = sample(n, seed)
    loading = Biaxial.on(packing)
    driver = MDDriver(**options)
    t0 = time.perf_counter()
    driver.reset(packing, loading)
    reset_s = time.perf_counter() - t0
    steps0 = driver.steps_total
    count = max(1, math.ceil(q_max / dq - 1e-9))
    lost = unconverged = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for k in tqdm(range(1, count + 1), desc=f"md N={n}", leave=False):
        for r in driver.advance(min(k * dq, q_max)):
            lost += len(r.lost)
            unconverged += r.diagnostics["equilibrium"] == 0.0
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    steps = driver.steps_total - steps0
    per_200 = wall / count * 200
    return {"n": n, "seed": seed, "q_reached": driver.q, "increments": count,
            "reset_s": reset_s, "wall_s": wall, "cpu_s": cpu, "steps": steps,
            "steps_per_increment": steps / count, "increments_per_s": count / wall,
            "particle_steps_per_s": n * steps / wall, "lost_contacts": lost,
            "unconverged": unconverged, "wall_s_200_increments": per_200,
            "extrapolated": count < 200, "options": {**driver.options}}


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 3025])
    ap.add_argument("--q-max", type=float, default=0.2)
    ap.add_argument("--dq", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                    help="MD driver option (VALUE as JSON when it parses)")
    args = ap.parse_args(argv)
    options = parse_spec(":".join(["md", *args.option]))[2]
    load0 = os.getloadavg()
    rows = [measure(n, args.seed, args.q_max, args.dq, options) for n in args.sizes]
    print(f"{'N':>6} {'incr':>5} {'steps/incr':>10} {'incr/s':>8} {'particle-steps/s':>17} "
          f"{'reset s':>8} {'200 incr s':>11} {'lost':>6} {'unconv':>6}")
    for r in rows:
        note = " (extrapolated)" if r["extrapolated"] else ""
        print(f"{r['n']:>6} {r['increments']:>5} {r['steps_per_increment']:>10.0f} "
              f"{r['increments_per_s']:>8.2f} {r['particle_steps_per_s']:>17.3e} "
              f"{r['reset_s']:>8.1f} {r['wall_s_200_increments']:>11.1f} "
              f"{r['lost_contacts']:>6} {r['unconverged']:>6}{note}")
    out = write_json(result_path("md_driver.json"), {
        "command": command("benchmarks.md.driver", argv),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": machine(),
        "load_average": {"start": load0, "end": os.getloadavg()}, "rows": rows})
    print(f"wrote {out}")
    return rows


if __name__ == "__main__":
    main()
