"""CPU seconds of the test suite, per test file: where `make test`'s time goes.

Runs pytest in a child process with this module as a plugin, which records for each test
the CPU time of its process and of the children it waited for (getrusage), and the wall
time; with pytest-xdist each worker writes its own records. Prints the files by CPU, the
slowest tests, and writes ``test_cpu_by_file.json`` in the results folder.

Usage (from the repository root)::

    .venv/bin/python -m benchmarks.suite.cpu_by_file                      # the whole suite, -n 2
    .venv/bin/python -m benchmarks.suite.cpu_by_file tests/test_statics.py -n 0
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from benchmarks.common import ROOT, command, machine, result_path, write_json

#: Environment variable naming the file prefix the plugin writes its records to.
OUT_ENV = "GRANULAR_CPU_BY_FILE"
_records: list[tuple[str, float, float]] = []


def _cpu() -> float:
    """CPU seconds of this process and of its waited-for children so far."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(
        resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """Plugin hook: the CPU and wall seconds of one test, setup and teardown included."""
    c0, w0 = _cpu(), time.perf_counter()
    yield
    _records.append((item.nodeid, _cpu() - c0, time.perf_counter() - w0))


def pytest_sessionfinish(session):
    """Plugin hook: this process's records to ``$GRANULAR_CPU_BY_FILE.<worker>.json``."""
    prefix = os.environ.get(OUT_ENV)
    if prefix:
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        Path(f"{prefix}.{worker}.json").write_text(json.dumps(_records))


def by_file(records: list) -> list[dict]:
    """Per test file: CPU and wall seconds summed over its tests, and the test count,
    largest CPU first."""
    cpu, wall, count = collections.Counter(), collections.Counter(), collections.Counter()
    for nodeid, c, w in records:
        name = nodeid.split("::")[0]
        cpu[name] += c
        wall[name] += w
        count[name] += 1
    return [{"file": f, "cpu_s": cpu[f], "wall_s": wall[f], "tests": count[f]}
            for f, _ in cpu.most_common()]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pytest_args", nargs="*", default=[],
                    help="arguments for pytest (default: the whole suite on 2 workers)")
    ap.add_argument("-n", dest="workers", default="2", help="pytest-xdist workers (0: none)")
    ap.add_argument("--top", type=int, default=30, help="slowest tests to list")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="cpu_by_file_") as tmp:
        prefix = str(Path(tmp) / "records")
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "benchmarks.suite.cpu_by_file",
               "-p", "no:cacheprovider", *args.pytest_args]
        if args.workers != "0":
            cmd += ["-n", args.workers, "--dist", "loadfile"]
        t0 = time.perf_counter()
        done = subprocess.run(cmd, cwd=ROOT, env={**os.environ, OUT_ENV: prefix},
                              capture_output=True, text=True)
        wall = time.perf_counter() - t0
        records = [r for p in Path(tmp).glob("records.*.json")
                   for r in json.loads(p.read_text())]
    files = by_file(records)
    total = sum(f["cpu_s"] for f in files)
    print(f"{len(records)} tests, {total:.0f} CPU s, {wall:.0f} s wall, pytest exit "
          f"status {done.returncode}")
    print(f"{'CPU s':>8} {'wall s':>8} {'tests':>6}  file")
    for f in files:
        print(f"{f['cpu_s']:>8.1f} {f['wall_s']:>8.1f} {f['tests']:>6}  {f['file']}")
    slowest = sorted(records, key=lambda r: -r[1])[:args.top]
    print(f"\nthe {len(slowest)} tests with the most CPU:")
    for nodeid, c, w in slowest:
        print(f"{c:>8.1f} {w:>8.1f}  {nodeid}")
    out = {"command": command("benchmarks.suite.cpu_by_file", argv), "machine": machine(),
           "date": time.strftime("%Y-%m-%d %H:%M:%S"), "pytest_exit_status": done.returncode,
           "wall_s": wall, "cpu_s": total, "files": files,
           "tests": [{"test": n, "cpu_s": c, "wall_s": w} for n, c, w in records]}
    print(f"wrote {write_json(result_path('test_cpu_by_file.json'), out)}")
    return out


if __name__ == "__main__":
    main()
