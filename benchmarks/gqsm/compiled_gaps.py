"""GQSM's compiled gaps (granular.compiled_gaps): the same bits as numpy on real pair lists,
their cost per evaluation against numpy's, and what compiling them costs.

Usage: python -m benchmarks.gqsm.compiled_gaps [--n 1024] [--seed 0] [--q-max 0.02]
       [--periodic-n 256] [--repeats 2000] [--out benchmarks/results/gqsm_compiled_gaps.json]

* **Same bits on the real lists**: GQSM runs prepare(n, seed) from q = 0 to ``--q-max``
  (and the periodic sample of ``--periodic-n`` discs, ``boundary="periodic"``), with
  every :class:`~granular.geometry.PairGaps` evaluation (the gaps, the gaps with their
  rates, the reach of the ratio test) checked against the numpy formulas as GQSM
  evaluated them before they were compiled: :func:`~granular.geometry.gaps` and
  :func:`~granular.geometry.gap_rates` between walls, |d| - (R_i + R_j) and
  ``gap_rates`` in the cell, and :func:`~granular.drivers.gqsm.path.ratio_test` on those
  arrays. Counts the calls, the pairs and the values that differ in their bits (0).
* **Cost per evaluation**: at the end of the walled run, the network's pair list and the
  near pairs (the candidates' source), each evaluated ``--repeats`` times by PairGaps and
  by the numpy formula (gaps; gaps with rates; the ratio test): microseconds per call.
* **Compilation**: a child process with an empty numba cache (``NUMBA_CACHE_DIR`` a
  temporary folder) evaluates one walled and one periodic list by every entry point
  (the first call compiles); a second child does the same with that cache filled. CPU and
  wall seconds of those first calls, and of ``import numba``.

Prints the figures and writes the JSON given by ``--out``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from benchmarks.common import (
    ROOT,
    command,
    loaded_gqsm,
    machine,
    result_path,
    run_to,
    write_json,
)
from granular import geometry
from granular.drivers.gqsm.path import ratio_test

#: What a child runs: import numba, then the first call of every compiled entry point.
FIRST_CALLS = r"""
import json, time
c0, w0 = time.process_time(), time.perf_counter()
import numba
c1, w1 = time.process_time(), time.perf_counter()
import numpy as np
from granular.geometry import PairGaps
radii, u, du = np.full(3, 0.4), np.array([1.0, 1.0, 2.0, 1.5, 3.0, 1.0, 5.0, 4.0]), np.ones(8)
for i, j, s in (([0, 1, 2], [1, -1, -3], None), ([0, 1], [1, 2], np.zeros((2, 2)))):
    g = PairGaps(radii, np.array(i), np.array(j), s)
    g(u), g.with_rates(u, du), g.closing_reach(u, du, 0.0)
c2, w2 = time.process_time(), time.perf_counter()
print(json.dumps({"import_cpu_s": c1 - c0, "import_wall_s": w1 - w0,
                  "first_calls_cpu_s": c2 - c1, "first_calls_wall_s": w2 - w1}))
"""


def first_calls(cache: Path) -> dict:
    """:data:`FIRST_CALLS` in a child process with the numba cache ``cache``."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", FIRST_CALLS], env=env, cwd=ROOT,
                         capture_output=True, text=True, check=True)
    import json

    return json.loads(out.stdout.strip().splitlines()[-1])


def numpy_gaps(g: geometry.PairGaps, u: np.ndarray) -> np.ndarray:
    """The gaps of PairGaps ``g`` by numpy, as GQSM evaluated them before compiling."""
    if g.shift is None:
        return geometry.gaps(g.radii, u, g.i, g.j)
    d = geometry.branch_vectors(u, g.i, g.j, g.shift)
    return np.hypot(d[:, 0], d[:, 1]) - g.r_sum


def numpy_rates(g: geometry.PairGaps, u: np.ndarray, du: np.ndarray) -> np.ndarray:
    """The rates of ``g`` by numpy (:func:`~granular.geometry.gap_rates`)."""
    return geometry.gap_rates(g.radii, u, g.i, g.j, du, g.shift)


def same_bits(a: np.ndarray, b: np.ndarray) -> int:
    """How many entries of a and b differ in their bits."""
    return int(np.count_nonzero(a.view(np.int64) != b.view(np.int64)))


@contextlib.contextmanager
def checked(tally: dict) -> Iterator[None]:
    """Within the block, every PairGaps evaluation is compared with numpy's (``tally``:
    calls, pairs and differing values per entry point)."""
    cls = geometry.PairGaps
    call, rates, reach = cls.__call__, cls.with_rates, cls.closing_reach

    def count(name: str, pairs: int, differ: int) -> None:
        row = tally.setdefault(name, {"calls": 0, "pairs": 0, "differ": 0})
        row["calls"] += 1
        row["pairs"] += pairs
        row["differ"] += differ

    def checked_call(self, u):
        h = call(self, u)
        count("gaps", self.size, same_bits(h, numpy_gaps(self, u)))
        return h

    def checked_rates(self, u, du):
        h, rate = rates(self, u, du)
        count("gaps with rates", self.size, same_bits(h, numpy_gaps(self, u))
              + same_bits(rate, numpy_rates(self, u, du)))
        return h, rate

    def checked_reach(self, u, du, floor):
        least, touching = reach(self, u, du, floor)
        h, rate = numpy_gaps(self, u), numpy_rates(self, u, du)
        touch = floor > 0
        differ = sum(ratio_test(h, rate, ds, 1e-4, touch) != _cut(least, touching, ds, touch)
                     for ds in (1.0, 1e-3))
        count("ratio test", self.size, int(differ))
        return least, touching

    cls.__call__, cls.with_rates, cls.closing_reach = checked_call, checked_rates, checked_reach
    try:
        yield
    finally:
        cls.__call__, cls.with_rates, cls.closing_reach = call, rates, reach


def _cut(least: float, touching: bool, ds: float, touch: bool) -> float:
    from granular.drivers.gqsm.path import cut_step

    return cut_step(least, touching, ds, 1e-4, touch)


def per_call(f, repeats: int) -> float:
    """CPU microseconds per call of f (best of three batches of ``repeats``)."""
    best = np.inf
    for _ in range(3):
        c0 = time.process_time()
        for _ in range(repeats):
            f()
        best = min(best, (time.process_time() - c0) / repeats)
    return 1e6 * best


def costs(driver, repeats: int) -> list[dict]:
    """PairGaps against numpy on the network and the near pairs of ``driver``: us per call."""
    u = driver.u
    du = np.random.default_rng(0).standard_normal(len(u))
    rows = []
    near = driver._near_pairs()
    for label, (i, j) in (("network", (driver.ai, driver.aj)), ("near pairs", near[:2])):
        g = geometry.PairGaps(driver.radii, i, j)
        row = {"list": label, "pairs": len(i), "setup_us": per_call(
            lambda i=i, j=j: geometry.PairGaps(driver.radii, i, j), repeats)}
        for name, mine, theirs in (
                ("gaps", lambda g=g: g(u), lambda g=g: numpy_gaps(g, u)),
                ("gaps with rates", lambda g=g: g.with_rates(u, du),
                 lambda g=g: (numpy_gaps(g, u), numpy_rates(g, u, du))),
                ("ratio test", lambda g=g: g.closing_reach(u, du, 0.0),
                 lambda g=g: ratio_test(numpy_gaps(g, u), numpy_rates(g, u, du), 1.0, 1e-4,
                                        False))):
            row[f"{name} compiled_us"] = per_call(mine, repeats)
            row[f"{name} numpy_us"] = per_call(theirs, repeats)
        rows.append(row)
    return rows


def periodic_run(n: int, seed: int, q_max: float) -> int:
    """GQSM on the periodic prepare(n, seed) to ``q_max``: its moves."""
    from granular.drivers.gqsm import GQSMDriver
    from granular.loading.biaxial import Biaxial
    from granular.prepare import prepare

    packing = prepare(n, seed, boundary="periodic")
    driver = GQSMDriver()
    driver.reset(packing, Biaxial.on(packing))
    run_to(driver, q_max)
    return driver.moves_done


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q-max", type=float, default=0.02)
    ap.add_argument("--periodic-n", type=int, default=256, help="0: no periodic run")
    ap.add_argument("--repeats", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON file (default: benchmarks/results/gqsm_compiled_gaps.json)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        compile_runs = {"empty cache": first_calls(Path(tmp)),
                        "filled cache": first_calls(Path(tmp))}
    for label, r in compile_runs.items():
        print(f"{label}: import numba {r['import_cpu_s']:.2f} CPU s, first calls of the "
              f"six entry points {r['first_calls_cpu_s']:.2f} CPU s "
              f"({r['first_calls_wall_s']:.2f} s wall)", flush=True)
    tally: dict = {}
    with checked(tally):
        driver = loaded_gqsm(args.n, args.seed)[2]
        run_to(driver, args.q_max)
        moves = {"walls": driver.moves_done}
        if args.periodic_n:
            moves["periodic"] = periodic_run(args.periodic_n, args.seed, args.q_max)
    print(f"moves: {moves}")
    for name, row in tally.items():
        print(f"{name:<16} {row['calls']:7d} calls {row['pairs']:10d} pairs "
              f"{row['differ']:3d} values differ")
    rows = costs(driver, args.repeats)
    for row in rows:
        print(f"{row['list']} ({row['pairs']} pairs): setup {row['setup_us']:.1f} us; "
              + "; ".join(f"{name} {row[f'{name} compiled_us']:.1f} us compiled, "
                          f"{row[f'{name} numpy_us']:.1f} numpy"
                          for name in ("gaps", "gaps with rates", "ratio test")))
    record = {"command": command("benchmarks.gqsm.compiled_gaps", argv), "machine": machine(),
              "load_average": os.getloadavg(), "compile": compile_runs, "moves": moves,
              "checked": tally, "costs": rows}
    write_json(args.out or result_path("gqsm_compiled_gaps.json"), record)
    return record


if __name__ == "__main__":
    main()
