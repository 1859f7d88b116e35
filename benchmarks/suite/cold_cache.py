"""What a first run pays for compiling the MD kernels: this tree against a base, each
process with Taichi's offline kernel cache empty (a fresh folder in
``$TI_OFFLINE_CACHE_FILE_PATH``), as on a new user's first ``make test``.

Two measurements per tree (a base commit, checked out in a temporary git worktree, and
this one), the trees one after the other:

* engines: one child process makes an MD engine for each ``--sizes`` N in turn (a
  jittered square lattice, 300 damped MD steps, 300 FIRE steps, the energies), then
  the same again with a second engine of that N (the first one released); it counts
  the Taichi kernels instantiated (``Kernel.materialize`` of a new template key: with
  an empty cache each one is compiled) and the CPU seconds of each engine, and a
  SHA-256 digest of each final state (the trees must agree bit for bit);
* tests: ``pytest -n 0`` on ``--tests`` in one child process, the CPU seconds of each
  file (the plugin of :mod:`benchmarks.suite.cpu_by_file`).

Usage (from the repository root)::

    .venv/bin/python -m benchmarks.suite.cold_cache --base main
    .venv/bin/python -m benchmarks.suite.cold_cache --base main --no-tests --sizes 64 100

Prints a table per measurement and writes ``cold_cache.json`` in the results folder.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import (
    ROOT,
    base_worktree,
    command,
    machine,
    result_path,
    run_in_tree,
    write_json,
)
from benchmarks.suite.cpu_by_file import OUT_ENV

#: The test files that make MD engines (directly, or through prepare and the MD driver).
MD_TESTS = ["tests/test_md.py", "tests/test_md_periodic.py", "tests/test_md_policy.py",
            "tests/test_md_driver.py", "tests/test_md_driver_periodic.py",
            "tests/test_prepare.py", "tests/test_prepare_periodic.py"]

CHILD = r"""
import hashlib, json, sys, time
import numpy as np
from taichi.lang import kernel_impl

counts = {"kernels": 0}
_materialize = kernel_impl.Kernel.materialize

def materialize(self, key=None, args=None, arg_features=None):
    if key is None or key not in self.compiled_kernels:
        counts["kernels"] += 1
    return _materialize(self, key, args, arg_features)

kernel_impl.Kernel.materialize = materialize
import granular
from granular.kernels.md import MDEngine

job = json.loads(sys.argv[1])

def scene(n):
    rng = np.random.default_rng(n)
    side = int(np.ceil(np.sqrt(n)))
    g = np.arange(side) + 0.5
    sites = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)[:n]
    return (rng.uniform(0.3, 0.5, n), sites + rng.uniform(-0.2, 0.2, (n, 2)),
            np.array([side * 1.0, side * 1.0]), rng.normal(0.0, 0.3, (n, 2)))

def one(n):
    radii, pos, box, vel = scene(n)
    k0, c0 = counts["kernels"], time.process_time()
    eng = MDEngine(radii, pos, box, k_n=1e3, damping=0.3, forces=(4 * box[1], 4 * box[0]))
    eng.set_state(velocities=vel)
    eng.run(300)
    eng.fire(1e-9, max_steps=300)
    eng.energies()
    s = eng.state()
    h = hashlib.sha256()
    for a in (s.positions, s.velocities, s.lengths, s.wall_velocities):
        h.update(np.ascontiguousarray(a).tobytes())
    return {"n": n, "cpu_s": time.process_time() - c0, "kernels": counts["kernels"] - k0,
            "digest": h.hexdigest()}

runs = []
for n in job["sizes"]:
    runs.append(dict(one(n), engine="first"))
for n in job["sizes"]:
    runs.append(dict(one(n), engine="second"))
print(json.dumps({"runs": runs, "package": granular.__file__}))
"""


def fresh_cache_env(tree: Path, cache: str) -> dict:
    """The environment of a child: ``tree``'s package first on the path, an empty cache."""
    return dict(os.environ, PYTHONPATH=str(tree), TI_OFFLINE_CACHE_FILE_PATH=cache)


def engines(tree: Path, sizes: list[int]) -> dict:
    """:data:`CHILD` in ``tree`` with an empty kernel cache; its JSON result."""
    with tempfile.TemporaryDirectory(prefix="ticache_") as cache:
        return run_in_tree(CHILD, tree, {"sizes": sizes},
                           env={"TI_OFFLINE_CACHE_FILE_PATH": cache})


def tests(tree: Path, files: list[str]) -> dict:
    """CPU seconds per test file of one ``pytest -n 0`` process in ``tree``, empty cache."""
    with tempfile.TemporaryDirectory(prefix="ticache_") as cache, \
            tempfile.TemporaryDirectory(prefix="records_") as rec:
        env = dict(fresh_cache_env(tree, cache), **{OUT_ENV: str(Path(rec) / "records")})
        env["PYTHONPATH"] = os.pathsep.join([str(tree), str(ROOT)])   # the plugin
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", "0", "-p",
                               "benchmarks.suite.cpu_by_file", "-p", "no:cacheprovider",
                               *files], cwd=tree, env=env, capture_output=True, text=True,
                              check=False)
        wall = time.perf_counter() - t0
        records = [r for p in Path(rec).glob("records.*.json")
                   for r in json.loads(p.read_text())]
    cpu: collections.Counter = collections.Counter()
    for nodeid, c, _ in records:
        cpu[nodeid.split("::")[0]] += c
    tail = done.stdout.strip().splitlines()[-1:] or [""]
    return {"files": dict(cpu), "cpu_s": sum(cpu.values()), "wall_s": wall,
            "tests": len(records), "exit_status": done.returncode, "summary": tail[0],
            "slowest": sorted(([n, c] for n, c, _ in records), key=lambda r: -r[1])[:5]}


def print_engines(results: dict[str, dict], sizes: list[int]) -> None:
    print("engines, empty kernel cache: CPU s (kernels instantiated) of the first and "
          "the second engine of each N, in one process")
    names = list(results)
    print(f"{'N':>6} " + " ".join(f"{nm + ' 1st':>16} {nm + ' 2nd':>16}" for nm in names))
    for n in sizes:
        cells = []
        for nm in names:
            for which in ("first", "second"):
                r = next(r for r in results[nm]["runs"] if r["n"] == n and r["engine"] == which)
                cells.append(f"{r['cpu_s']:>10.2f} ({r['kernels']:>3})")
        print(f"{n:>6} " + " ".join(cells))
    for nm in names:
        runs = results[nm]["runs"]
        print(f"{nm}: {sum(r['cpu_s'] for r in runs):.1f} CPU s, "
              f"{sum(r['kernels'] for r in runs)} kernels in all")
    same = all(len({r["digest"] for nm in names for r in results[nm]["runs"]
                    if r["n"] == n}) == 1 for n in sizes)
    print(f"final states bit for bit the same in every engine of each N: {same}")


def print_tests(results: dict[str, dict]) -> None:
    names = list(results)
    print("\ntests, empty kernel cache, one pytest process: CPU s per file")
    print(f"{'file':<40} " + " ".join(f"{nm:>10}" for nm in names))
    files = sorted({f for r in results.values() for f in r["files"]})
    for f in files:
        print(f"{f:<40} " + " ".join(f"{results[nm]['files'].get(f, 0.0):>10.1f}"
                                     for nm in names))
    print(f"{'sum':<40} " + " ".join(f"{results[nm]['cpu_s']:>10.1f}" for nm in names))
    for nm in names:
        print(f"{nm}: {results[nm]['summary']} (wall {results[nm]['wall_s']:.0f} s)")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="main", help="the commit to compare against")
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 100, 144, 256])
    ap.add_argument("--tests", nargs="*", default=MD_TESTS, help="test files to time")
    ap.add_argument("--no-tests", action="store_true", help="only the engines")
    args = ap.parse_args(argv)
    out: dict = {"command": command("benchmarks.suite.cold_cache", argv),
                 "machine": machine(), "date": time.strftime("%Y-%m-%d %H:%M:%S"),
                 "base": args.base, "sizes": args.sizes, "engines": {}, "tests": {}}
    with base_worktree(args.base) as base:
        trees = {"base": base, "this": ROOT}
        for name, tree in trees.items():
            out["engines"][name] = engines(tree, args.sizes)
        print_engines(out["engines"], args.sizes)
        if not args.no_tests:
            for name, tree in trees.items():
                out["tests"][name] = tests(tree, args.tests)
            print_tests(out["tests"])
    print(f"wrote {write_json(result_path('cold_cache.json'), out)}")
    return out


if __name__ == "__main__":
    main()
