"""Peak memory per disc of `prepare` and of one step of each driver (issue 8, item 5).

    python -m benchmarks.memory.peak                     # N = 1024 4900 20000, seed 0
    python -m benchmarks.memory.peak --sizes 1024 --dq 1e-4
    python -m benchmarks.memory.peak --sizes 20000 --drivers gqsm
    python -m benchmarks.memory.peak --sizes 1024 --option mixing_time=2

Every measurement is a fresh interpreter, so that its peak resident set size
(``getrusage(RUSAGE_SELF).ru_maxrss``, the high-water mark the kernel keeps, which
counts numpy, scipy, HiGHS and Taichi alike) belongs to one phase only:

- ``prepare``: baseline = RSS after importing granular and initialising Taichi on
  the CPU; then ``prepare(N, seed)``; the packing is saved for the driver phases.
- ``<driver>``: baseline = RSS after the imports, Taichi and loading the packing;
  then ``driver.reset(packing, biaxial)`` and one ``advance(dq)``.

The figure per disc is (peak - baseline) / N, in bytes; the table also gives the
peak itself (what must fit in the machine's memory) and, with two sizes or more, the
marginal cost per disc, the slope of the peak between the two largest sizes (the
fixed costs of the libraries cancel in it). Prints a table and writes
benchmarks/results/memory.json (git-ignored); packings are cached in
benchmarks/results/ as memory_N<N>_seed<seed>.h5. ``--in-process`` runs every phase in
this process instead (a check that the phases run: the peaks are then the process's,
not the phase's).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

from benchmarks.common import (
    RESULT_TAG,
    child_result,
    command,
    machine,
    option_overrides,
    result_path,
    run_child_module,
    write_json,
)


def rss_kib() -> int:
    """This process's resident set size now (VmRSS, KiB)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def peak_kib() -> int:
    """This process's peak resident set size so far (ru_maxrss, KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def phase(mode: str, n: int, seed: int, path: str, dq: float,
          overrides: dict | None = None) -> dict:
    """One phase (``prepare`` or a driver name) in this process: its wall time, peak and
    baseline RSS (see the module's docstring); ``overrides``: PrepareOptions of prepare."""
    from granular import kernels

    kernels.init("cpu")
    from granular.packing import Packing

    out: dict = {"mode": mode, "n": n, "seed": seed}
    if mode == "prepare":
        from granular.prepare import prepare

        base = rss_kib()
        t0 = time.perf_counter()
        stats: dict = {}
        pk = prepare(n, seed, stats=stats, **(overrides or {}))
        out["wall_s"] = time.perf_counter() - t0
        out["peak_kib"] = peak_kib()
        out["isostatic"] = bool(pk.metadata["isostaticity"]["isostatic"])
        out["attempts"] = stats["attempts"]
        pk.save(path)
    else:
        from granular import drivers
        from granular.loading.biaxial import Biaxial

        pk = Packing.load(path)
        loading = Biaxial.on(pk)
        driver = drivers.get(mode)()
        base = rss_kib()
        t0 = time.perf_counter()
        driver.reset(pk, loading)
        out["reset_s"] = time.perf_counter() - t0
        out["events"] = sum(1 for _ in driver.advance(dq))
        out["q"] = float(driver.state().q)
        out["wall_s"] = time.perf_counter() - t0
        out["peak_kib"] = peak_kib()
    out["baseline_kib"] = base
    return out


def run_one(mode: str, n: int, seed: int, path: Path, dq: float,
            in_process: bool = False, overrides: dict | None = None) -> dict:
    """One :func:`phase` in a fresh interpreter (or in this one with ``in_process``);
    its figures as a dict (or the failure)."""
    t0 = time.perf_counter()
    if in_process:
        out = phase(mode, n, seed, str(path), dq, overrides)
    else:
        proc = run_child_module("benchmarks.memory.peak", "--phase",
                                [mode, n, seed, str(path), dq, overrides])
        if proc.returncode != 0:
            tail = proc.stderr.strip().splitlines()[-1:] or [f"exit status {proc.returncode}"]
            return {"mode": mode, "n": n, "seed": seed, "status": tail[0],
                    "process_s": time.perf_counter() - t0}
        out = child_result(proc.stdout)
    out["status"] = "ok"
    out["process_s"] = time.perf_counter() - t0
    out["peak_mib"] = out["peak_kib"] / 1024
    out["bytes_per_disc"] = 1024 * (out["peak_kib"] - out["baseline_kib"]) / n
    return out


def marginal_per_disc(rows: list[dict]) -> dict[str, float]:
    """Slope of the peak RSS against N between the two largest sizes of each phase (bytes)."""
    out = {}
    for mode in dict.fromkeys(r["mode"] for r in rows):
        ok = sorted((r["n"], r["peak_kib"]) for r in rows if r["mode"] == mode
                    and r["status"] == "ok")
        if len(ok) >= 2 and ok[-1][0] > ok[-2][0]:
            (n0, p0), (n1, p1) = ok[-2], ok[-1]
            out[mode] = 1024 * (p1 - p0) / (n1 - n0)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 4900, 20000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dq", type=float, default=1e-4, help="the driver step (default 1e-4)")
    ap.add_argument("--drivers", nargs="+", default=None,
                    help="driver names (default: every registered driver)")
    ap.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                    help="a PrepareOptions override of the prepare phase (repeatable)")
    ap.add_argument("--output", type=Path, default=None,
                    help="JSON file (default: benchmarks/results/memory.json)")
    ap.add_argument("--in-process", action="store_true",
                    help="every phase in this process (the peaks are then the process's)")
    ap.add_argument("--phase", help=argparse.SUPPRESS)  # a child: one phase, as JSON
    args = ap.parse_args(argv)
    if args.phase:
        print(RESULT_TAG + json.dumps(phase(*json.loads(args.phase))))
        return 0
    try:
        overrides = option_overrides(args.option)
    except ValueError as exc:
        ap.error(str(exc))
    if args.drivers is None:
        from granular import drivers

        args.drivers = drivers.available()
    rows = []
    head = (f"{'N':>6} {'phase':>8} {'peak MiB':>9} {'base MiB':>9} {'B/disc':>8} "
            f"{'wall s':>8}  status")
    print(head)
    print("-" * len(head))
    for n in args.sizes:
        path = result_path(f"memory_N{n}_seed{args.seed}.h5")
        # prepare always runs: its peak is one of the figures (the file is rewritten)
        for mode in ["prepare", *args.drivers]:
            r = run_one(mode, n, args.seed, path, args.dq, args.in_process, overrides)
            rows.append(r)
            if r["status"] != "ok":
                print(f"{n:>6} {mode:>8} {'':>9} {'':>9} {'':>8} {r['process_s']:>8.1f}  "
                      f"{r['status']}", flush=True)
                if mode == "prepare":
                    break
                continue
            print(f"{n:>6} {mode:>8} {r['peak_mib']:>9.0f} {r['baseline_kib'] / 1024:>9.0f} "
                  f"{r['bytes_per_disc']:>8.0f} {r['wall_s']:>8.1f}  ok", flush=True)
    marginal = marginal_per_disc(rows)
    for mode, b in marginal.items():
        print(f"marginal {mode}: {b:.0f} bytes per disc")
    record = {
        "benchmark": "memory",
        "command": command("benchmarks.memory.peak", argv),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": machine(),
        "in_process": args.in_process,
        "dq": args.dq,
        "rows": rows,
        "marginal_bytes_per_disc": marginal,
    }
    out = write_json(args.output or result_path("memory.json"), record)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
