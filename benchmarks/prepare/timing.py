"""Wall time of granular.prepare, split into its stages (issue 2 goals: N = 1024 in
under 30 s, N = 4900 in under 3 min, on 2 cores).

    python -m benchmarks.prepare.timing                    # N = 1024 and 4900, seed 0
    python -m benchmarks.prepare.timing --sizes 256 1024 --seeds 0 1
    python -m benchmarks.prepare.timing --sizes 1024 --option k_n=1e5

Each run is a fresh process (so every size pays the same Taichi start-up and
kernel compilation, as a user of ``granular prepare`` does; ``--in-process`` runs them
in this process instead, which has paid them before); the stage timings
come from ``prepare(..., stats=...)``: "MD" is loose state + mixing +
compaction (FIRE included), "rigid" the LP relaxation with its Newton polish
and the rattler centring, "check" the final isostaticity report. Prints a
table and writes JSON to benchmarks/results/prepare_time.json (git-ignored).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

from benchmarks.common import (
    RESULT_TAG,
    child_result,
    command,
    option_overrides,
    result_path,
    run_child_module,
    write_json,
)


def one_run(n: int, seed: int, overrides: dict) -> dict:
    """prepare(n, seed, **overrides) in this process: the wall time of each stage and the
    isostaticity report (``startup_s``: importing granular and starting Taichi here)."""
    t0 = time.perf_counter()
    from granular import kernels

    kernels.init("cpu")
    from granular.prepare import prepare

    stats: dict = {}
    t1 = time.perf_counter()
    pk = prepare(n, seed, stats=stats, **overrides)
    t2 = time.perf_counter()
    rep = pk.metadata["isostaticity"]
    return {
        "n": n, "seed": seed, "options": overrides, "wall_s": t2 - t1, "startup_s": t1 - t0,
        "md_s": stats["mixing_time"] + stats["compaction_time"],
        "rigid_s": stats["rigid_time"], "check_s": stats["check_time"],
        "mixing_s": stats["mixing_time"], "compaction_s": stats["compaction_time"],
        "md_steps": stats["md_steps"], "fire_steps": stats["fire_steps"],
        "lp_steps": stats["lp_steps"], "lp_pivots": stats["lp_pivots"],
        "attempts": stats["attempts"], "isostatic": rep["isostatic"],
        "n_prime": rep["n_prime"], "n_contacts": rep["n_contacts"],
        "packing_fraction": rep["packing_fraction"], "force_residual": rep["force_residual"],
        "max_overlap": rep["max_overlap"], "max_abs_gap": rep["max_abs_gap"],
    }


def run_one(n: int, seed: int, overrides: dict, in_process: bool = False) -> dict:
    """:func:`one_run` in a fresh interpreter (in this one with ``in_process``)."""
    t0 = time.perf_counter()
    if in_process:
        return {**one_run(n, seed, overrides), "process_s": time.perf_counter() - t0}
    proc = run_child_module("benchmarks.prepare.timing", "--child", [n, seed, overrides])
    if proc.returncode != 0:
        raise RuntimeError(f"prepare({n}, {seed}) failed:\n{proc.stderr[-3000:]}")
    out = child_result(proc.stdout)
    out["process_s"] = time.perf_counter() - t0
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 4900],
                    help="numbers of discs (default: 1024 4900)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds (default: 0)")
    ap.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                    help="a PrepareOptions override, e.g. k_n=1e5 (repeatable)")
    ap.add_argument("--output", type=Path, default=None,
                    help="JSON file to write (default: benchmarks/results/prepare_time.json)")
    ap.add_argument("--in-process", action="store_true",
                    help="every run in this process, not a fresh one each")
    ap.add_argument("--child", help=argparse.SUPPRESS)  # a child: one run, as JSON
    args = ap.parse_args(argv)
    if args.child:
        print(RESULT_TAG + json.dumps(one_run(*json.loads(args.child))))
        return 0
    try:
        overrides = option_overrides(args.option)
    except ValueError as exc:
        ap.error(str(exc))

    rows = []
    head = (f"{'N':>6} {'seed':>4} {'total s':>8} {'MD s':>7} {'rigid s':>8} {'check s':>8} "
            f"{'LP':>4} {'MD steps':>9} {'phi':>7} {'iso':>4}")
    print(head)
    print("-" * len(head))
    for n in args.sizes:
        for seed in args.seeds:
            r = run_one(n, seed, overrides, args.in_process)
            rows.append(r)
            print(f"{n:>6} {seed:>4} {r['wall_s']:>8.1f} {r['md_s']:>7.1f} {r['rigid_s']:>8.2f} "
                  f"{r['check_s']:>8.2f} {r['lp_steps']:>4} {r['md_steps'] + r['fire_steps']:>9} "
                  f"{r['packing_fraction']:>7.4f} {'yes' if r['isostatic'] else 'NO':>4}",
                  flush=True)
    import highspy
    import numpy
    import scipy

    record = {
        "benchmark": "prepare_time",
        "command": command("benchmarks.prepare.timing", argv),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "processor": platform.processor(), "python": platform.python_version()},
        "versions": {"numpy": numpy.__version__, "scipy": scipy.__version__,
                     "highspy": _version("highspy", highspy), "taichi": _version("taichi")},
        "goals_s": {"1024": 30, "4900": 180},
        "runs": rows,
    }
    out = write_json(args.output or result_path("prepare_time.json"), record)
    print(f"wrote {out}")
    return 0


def _version(name: str, module=None) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return getattr(module, "__version__", "?")


if __name__ == "__main__":
    sys.exit(main())
