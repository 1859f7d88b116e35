"""GQSM's CPU per move on a periodic sample against the walled one of the same N and seed.

Usage: python -m benchmarks.gqsm.periodic [--sizes 256 1024] [--seeds 0] [--q-max 0.05]
       [--dq 1e-3] [--out benchmarks/results/gqsm_periodic.json]

For each size and seed, ``prepare(n, seed)`` (the box) and ``prepare(n, seed,
boundary="periodic")`` (the cell) are loaded biaxially by GQSM from q = 0 to ``--q-max``
in steps of ``--dq``; the CPU of the run (``time.process_time``, the preparation left
out, the Taichi rattler kernel compiled before the clock starts) is divided by its moves
(openings of a pair, steps 2-3 of docs/gqsm.md). Also timed: the rattler pushes (the
walled :class:`~granular.drivers.obstacles.Pusher` and, in the cell, the
:class:`~granular.drivers.image_obstacles.ImagePusher` around it) and the pair searches.
Prints a table with the ratio cell / box of the CPU per move, per seed and pooled over
the seeds (total CPU over total moves), and writes the JSON. The two samples are
different packings, so their cascades differ: the ratio compares the cost of a move,
not of a run, and a run with few moves per event weighs the fixed cost of each event
(a fresh LU of G_A, the pair search) more.
"""

from __future__ import annotations

import argparse
import contextlib
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from benchmarks.common import command, machine, result_path, run_to, write_json
from benchmarks.gqsm.move_stages import compile_rattler_kernel, timed
from granular import geometry
from granular.drivers import gqsm, image_obstacles, obstacles

#: (owner, attribute, label) of the stages timed inside each run.
STAGES = [
    (obstacles.Pusher, "push", "rattler pushes (walled pusher)"),
    (image_obstacles.ImagePusher, "push", "  the cell's unwrapped pushes around it"),
    (geometry, "find_contact_pairs", "pair searches"),
    (gqsm.KluLU, "__init__", "LU factorisations"),
    (gqsm.KluLU, "refactor", "LU refactorisations"),
    (gqsm.KluLU, "solve", "LU solves"),
    (gqsm.linalg, "chord_newton", "chord Newtons"),
    (gqsm.GQSMDriver, "g_matrix", "assembling G_A"),
]


@contextlib.contextmanager
def lu_fill() -> Iterator[list[int]]:
    """Within the block, the entries KLU stores (L + U) of each fresh factorisation of
    granular.drivers.gqsm, appended to the yielded list as they are made."""
    fills: list[int] = []
    inner = gqsm.KluLU.__init__

    def counted(self: Any, *args: Any, **kwargs: Any) -> None:
        inner(self, *args, **kwargs)
        fills.append(int(self.nnz))

    gqsm.KluLU.__init__ = counted
    try:
        yield fills
    finally:
        gqsm.KluLU.__init__ = inner


def one(n: int, seed: int, boundary: str, q_max: float, dq: float) -> dict:
    """GQSM on the prepared sample of (n, seed, boundary) to ``q_max``: its figures."""
    from granular.drivers.gqsm import GQSMDriver
    from granular.loading.biaxial import Biaxial
    from granular.prepare import prepare

    pk = prepare(n, seed, boundary=boundary)
    driver = GQSMDriver()
    driver.reset(pk, Biaxial.on(pk))
    with lu_fill() as fills, timed(STAGES) as (cpu, calls):
        c0 = time.process_time()
        events = run_to(driver, q_max, dq)
        total = time.process_time() - c0
    moves = max(driver.moves_done, 1)
    return {"n": n, "seed": seed, "boundary": boundary, "q_max": q_max,
            "events": len(events), "moves": driver.moves_done, "cpu_s": total,
            "ms_per_move": 1e3 * total / moves,
            "network": int(len(driver.ai)),
            "lu_fill_mean": float(sum(fills) / max(len(fills), 1)),
            "stages_ms_per_move": {label.strip(): 1e3 * cpu[label] / moves
                                   for _, _, label in STAGES},
            "stage_calls": {label.strip(): calls[label] for _, _, label in STAGES}}


def main(argv: list[str] | None = None) -> dict:
    """Run, print the table, write the JSON; return the record."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--q-max", type=float, default=0.05)
    ap.add_argument("--dq", type=float, default=1e-3)
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON file (default: benchmarks/results/gqsm_periodic.json)")
    args = ap.parse_args(argv)
    compile_rattler_kernel()  # before any clock starts
    rows, ratios = [], []
    print(f"{'N':>5} {'seed':>4} {'boundary':>9} {'events':>6} {'moves':>6} {'CPU s':>7}"
          f" {'ms/move':>8} {'pushes':>7} {'search':>7} {'LU':>6} {'solve':>6}"
          f" {'LUs/mv':>6} {'LU nnz/row':>10}")
    for n in args.sizes:
        for seed in args.seeds:
            pair = [one(n, seed, b, args.q_max, args.dq) for b in ("walls", "periodic")]
            for r in pair:
                st = r["stages_ms_per_move"]
                print(f"{r['n']:>5} {r['seed']:>4} {r['boundary']:>9} {r['events']:>6}"
                      f" {r['moves']:>6} {r['cpu_s']:>7.2f} {r['ms_per_move']:>8.2f}"
                      f" {st['rattler pushes (walled pusher)']:>7.2f}"
                      f" {st['pair searches']:>7.2f}"
                      f" {st['LU factorisations'] + st['LU refactorisations']:>6.2f}"
                      f" {st['LU solves']:>6.2f}"
                      f" {r['stage_calls']['LU factorisations'] / max(r['moves'], 1):>6.2f}"
                      f" {r['lu_fill_mean'] / max(r['network'], 1):>10.1f}")
            ratio = pair[1]["ms_per_move"] / pair[0]["ms_per_move"]
            ratios.append({"n": n, "seed": seed, "ratio": ratio})
            print(f"{'':>5} {'':>4} {'cell/box':>9} {'':>6} {'':>6} {'':>7} {ratio:>8.2f}")
            rows += pair
    pooled = []
    for n in args.sizes:  # all seeds together: total CPU over total moves
        per = {b: [r for r in rows if r["n"] == n and r["boundary"] == b]
               for b in ("walls", "periodic")}
        ms = {b: 1e3 * sum(r["cpu_s"] for r in per[b]) / max(sum(r["moves"] for r in per[b]), 1)
              for b in per}
        pooled.append({"n": n, "seeds": len(args.seeds), "walls_ms_per_move": ms["walls"],
                       "periodic_ms_per_move": ms["periodic"],
                       "ratio": ms["periodic"] / ms["walls"]})
        print(f"N = {n}, {len(args.seeds)} seeds pooled: {ms['walls']:.2f} ms/move (box), "
              f"{ms['periodic']:.2f} (cell), cell/box {ms['periodic'] / ms['walls']:.2f}")
    record = {"command": command("benchmarks.gqsm.periodic", argv), "machine": machine(),
              "q_max": args.q_max, "dq": args.dq, "rows": rows, "ratios": ratios,
              "pooled": pooled}
    path = write_json(args.out or result_path("gqsm_periodic.json"), record)
    print(f"wrote {path}")
    return record


if __name__ == "__main__":
    main()
