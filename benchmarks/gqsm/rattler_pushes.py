"""Rattler pushes of GQSM: the Taichi sweeps (Pusher) against the numpy reference.

Usage: python -m benchmarks.gqsm.rattler_pushes [--sizes 256 1024] [--q-max 0.06] [--seed 0]
       [--every 1]

Each size: prepare one sample (seed), run GQSM from q = 0 to q_max in increments
of 1e-3 and record every push it asks for (the configuration and the pair list;
``--every k`` keeps one in k). Then time, on the same recorded pushes, in the
same process: the numpy reference (``reference_sweeps``, then ``joint_push``
when overlaps remain: the pushes as they were before the kernel), the kernel
sweeps alone (a :class:`~granular.kernels.obstacles.RattlerSweeps` of each pair list), and
``Pusher.push`` (kernel plus the joint LP) with the Pusher
built beforehand as GQSM does once per pair list; build times separately. Checks
that both give the same status and u (max difference printed), and counts the
detours (kernel pushes handed to the reference: a nearest free point behind a disc). Prints a table
and writes benchmarks/results/rattler_pushes.json.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks.common import loaded_gqsm, result_path, run_to, write_json
from granular.drivers import obstacles
from granular.kernels.obstacles import RattlerSweeps


def record(n: int, seed: int, q_max: float, every: int
           ) -> list[tuple[obstacles.Pusher, np.ndarray]]:
    """(Pusher, u) of every ``every``-th push of a GQSM run on a fresh sample of n discs."""
    calls: list[tuple[obstacles.Pusher, np.ndarray]] = []
    original = obstacles.Pusher.push

    def spy(self: obstacles.Pusher, u: np.ndarray, exact: bool = True
            ) -> tuple[np.ndarray, int]:
        calls.append((self, np.array(u, dtype=np.float64)))
        return original(self, u, exact)

    driver = loaded_gqsm(n, seed)[2]
    obstacles.Pusher.push = spy  # type: ignore[method-assign]
    try:
        run_to(driver, q_max)
    finally:
        obstacles.Pusher.push = original  # type: ignore[method-assign]
    return calls[::every]


def reference_push(p: obstacles.Pusher, u: np.ndarray) -> tuple[np.ndarray, int]:
    """The numpy pushes: reference sweeps, then the joint LP when overlaps remain."""
    v, status = obstacles.reference_sweeps(p.radii, u, p.rattler, p.ri, p.rj, p.max_jump,
                                           p.sweeps)
    if status == obstacles.OVERLAPS_LEFT:
        return obstacles.joint_push(p.radii, v, p.rattler, p.ri, p.rj)
    return v, status


def measure(n: int, seed: int, q_max: float, every: int) -> dict:
    """Time the recorded pushes of one run both ways (seconds per call)."""
    calls = record(n, seed, q_max, every)
    m = len(calls)
    t0 = time.perf_counter()
    ref = [reference_push(p, u) for p, u in calls]
    t_ref = time.perf_counter() - t0
    t0 = time.perf_counter()
    new = [p.push(u) for p, u in calls]
    t_new = time.perf_counter() - t0
    sweeps = {id(p): RattlerSweeps(p.radii, p.rattler, p.ri, p.rj, p.max_jump, p.sweeps)
              for p, _ in calls}  # as each Pusher builds its own
    t0 = time.perf_counter()
    kernel_status = [sweeps[id(p)].push(u)[1] for p, u in calls]
    t_kernel = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref_sweeps = [obstacles.reference_sweeps(p.radii, u, p.rattler, p.ri, p.rj, p.max_jump,
                                             p.sweeps)[1] for p, u in calls]
    t_ref_sweeps = time.perf_counter() - t0
    lists = {id(p): p for p, _ in calls}
    t0 = time.perf_counter()
    for p in lists.values():
        obstacles.Pusher(p.radii, p.rattler, p.ri, p.rj, p.max_jump, p.sweeps)
    t_build = time.perf_counter() - t0
    return {"n": n, "seed": seed, "q_max": q_max, "pushes": m, "pair_lists": len(lists),
            "joint_pushes": ref_sweeps.count(obstacles.OVERLAPS_LEFT),
            "trapped": sum(s >= 0 for _, s in ref),
            "detours": kernel_status.count(obstacles.DETOUR),
            "same_status": all(a[1] == b[1] for a, b in zip(ref, new, strict=True)),
            "max_du": max((float(np.abs(a[0] - b[0]).max()) for a, b in zip(ref, new, strict=True)),
                          default=0.0),
            "ref_us": 1e6 * t_ref / m, "pusher_us": 1e6 * t_new / m,
            "ref_sweeps_us": 1e6 * t_ref_sweeps / m, "kernel_sweeps_us": 1e6 * t_kernel / m,
            "build_us": 1e6 * t_build / max(len(lists), 1)}


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--q-max", type=float, default=0.06)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--every", type=int, default=1)
    args = ap.parse_args(argv)
    rows = []
    print("| N | pushes | pair lists | joint LPs | detours | numpy us/push | Pusher us/push "
          "| ratio | numpy sweeps us | kernel sweeps us | ratio | build us | same status "
          "| max du |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|")
    for n in args.sizes:
        r = measure(n, args.seed, args.q_max, args.every)
        rows.append(r)
        print(f"| {n} | {r['pushes']} | {r['pair_lists']} | {r['joint_pushes']} "
              f"| {r['detours']} | {r['ref_us']:.0f} | {r['pusher_us']:.0f} "
              f"| {r['ref_us'] / r['pusher_us']:.1f}x "
              f"| {r['ref_sweeps_us']:.0f} | {r['kernel_sweeps_us']:.0f} "
              f"| {r['ref_sweeps_us'] / r['kernel_sweeps_us']:.1f}x | {r['build_us']:.0f} "
              f"| {r['same_status']} | {r['max_du']:.2g} |", flush=True)
        write_json(result_path("rattler_pushes.json"), {"rows": rows})
    return rows


if __name__ == "__main__":
    main()
