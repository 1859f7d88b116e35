"""Pair search cost: the walled cell list against the periodic one, on the same discs.

Workload: the isostatic samples of the tests at N = 1024 and 4900
(``tests/data/n1024_s26.h5``, ``n4900_s1.h5``, prepared by ``granular prepare``), whose
discs lie in the box and so also form a valid periodic cell of the same lengths; for
another N, discs with radii uniform in [0.25, 0.5] on a jittered square lattice of
spacing 1.1. The same arrays go to both searches. Each search is called once untimed
(compilation, allocation), then ``--repeats`` times ``--calls`` calls; the fastest
repeat counts, since other load on a shared machine only ever slows a run down.
Margins: 1e-9 d_max (the contact search of the statics) and 0.3 (a neighbourhood as the
drivers watch). The periodic search also wraps the positions on the host
(:func:`granular.geometry.find_periodic_pairs`).

``--walled-only`` times the walled search alone, with whatever ``granular`` the Python
running the script imports: run it (from this checkout's root) with another checkout's
environment to compare the walled kernel of two versions on the same machine.

Usage::

    .venv/bin/python -m benchmarks.geometry.pair_search                   # N = 1024 4900
    .venv/bin/python -m benchmarks.geometry.pair_search --sizes 1024 --walled-only

Prints a table (wall and CPU microseconds per call, periodic / walled ratios) and writes
``benchmarks/results/pair_search.json`` (``--json`` to choose the file).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

from benchmarks.common import ROOT, result_path, write_json

MARGINS = (1e-9, 0.3)


SAMPLES = {1024: "n1024_s26.h5", 4900: "n4900_s1.h5"}


def scene(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(radii, positions, lengths): a test sample of n discs, else a jittered lattice."""
    if n in SAMPLES:
        from granular import Packing

        pk = Packing.load(ROOT / "tests" / "data" / SAMPLES[n])
        return pk.radii, pk.positions, pk.lengths
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    cells = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n]
    pos = (cells + 0.5) * 1.1 + rng.uniform(-0.04, 0.04, size=(n, 2))
    return rng.uniform(0.25, 0.5, size=n), pos, np.array([side * 1.1, side * 1.1])


def best_time(call, calls: int, repeats: int) -> tuple[float, float]:
    """(wall, CPU) seconds per call, each the fastest over ``repeats`` runs of ``calls``
    calls after one warm-up call. CPU time (every thread of the process) is what to read
    on a loaded machine: other jobs stretch the wall time, not the work."""
    call()
    wall = cpu = np.inf
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(calls):
            call()
        wall = min(wall, (time.perf_counter() - t0) / calls)
        cpu = min(cpu, (time.process_time() - c0) / calls)
    return wall, cpu


def measure(n: int, calls: int, repeats: int, walled_only: bool) -> list[dict]:
    """One row per margin: pairs found and microseconds per call, walled and periodic."""
    from granular import geometry

    radii, pos, lengths = scene(n)
    rows = []
    for margin in MARGINS:
        walled = geometry.find_pairs(radii, pos, lengths, margin)
        wall, cpu = best_time(lambda m=margin: geometry.find_pairs(radii, pos, lengths, m),
                              calls, repeats)
        row = {"n": n, "margin": margin, "walled_pairs": len(walled[0]),
               "walled_us": 1e6 * wall, "walled_cpu_us": 1e6 * cpu}
        if not walled_only:
            images = geometry.find_periodic_pairs(radii, pos, lengths, margin)
            wall, cpu = best_time(lambda m=margin: geometry.find_periodic_pairs(
                radii, pos, lengths, m), calls, repeats)
            row.update(periodic_pairs=len(images[0]), periodic_us=1e6 * wall,
                       periodic_cpu_us=1e6 * cpu, ratio=wall * 1e6 / row["walled_us"],
                       cpu_ratio=cpu * 1e6 / row["walled_cpu_us"])
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 4900])
    ap.add_argument("--calls", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--walled-only", action="store_true")
    ap.add_argument("--json", type=Path, default=None,
                    help="JSON file (default: benchmarks/results/pair_search.json)")
    args = ap.parse_args(argv)
    from granular import kernels

    kernels.init("cpu")
    load0 = os.getloadavg()
    rows = [r for n in args.sizes for r in measure(n, args.calls, args.repeats,
                                                   args.walled_only)]
    print("| N | margin | walled pairs | walled us/call (CPU) | periodic pairs "
          "| periodic us/call (CPU) | periodic / walled (CPU) |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        tail = ("| - | - | - |" if args.walled_only else
                f"| {r['periodic_pairs']} | {r['periodic_us']:.0f} "
                f"({r['periodic_cpu_us']:.0f}) | {r['ratio']:.2f} ({r['cpu_ratio']:.2f}) |")
        print(f"| {r['n']} | {r['margin']:g} | {r['walled_pairs']} | {r['walled_us']:.0f} "
              f"({r['walled_cpu_us']:.0f}) " + tail)
    out = write_json(args.json or result_path("pair_search.json"), {
        "rows": rows, "calls": args.calls, "repeats": args.repeats,
        "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
        "load_before": load0, "load_after": os.getloadavg()})
    print(f"wrote {out}")
    return rows


if __name__ == "__main__":
    main()
