"""The joint pushes' linear programs: HiGHS called directly against scipy's linprog.

Usage: python -m benchmarks.gqsm.joint_push_lp [--n 1024] [--seed 0] [--q-max 0.08]
       [--out benchmarks/results/joint_push_lp.json]

Runs GQSM on prepare(n, seed) from q = 0 to ``--q-max`` in steps of 1e-3 and records
every program that :func:`granular.drivers.obstacles.joint_push` solves (min sum |d|
subject to a d >= -b). Then solves each of them with
:func:`~granular.drivers.obstacles.least_l1_move` (HiGHS through highspy, as the driver
does) and with ``scipy.optimize.linprog(method="highs")`` (the form before), checks that
both give the same d bit for bit (and no solution in the same cases), and prints the
CPU of each over all the programs. Writes the JSON given by ``--out``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from benchmarks.common import loaded_gqsm, result_path, run_to, write_json
from granular.drivers import obstacles


def record(n: int, seed: int, q_max: float) -> tuple[list, int]:
    """The programs (a, b) of the joint pushes of a GQSM run, and its moves."""
    programs = []
    solve = obstacles.least_l1_move

    def recording(a, b):
        programs.append((a.copy(), np.array(b, dtype=float)))
        return solve(a, b)

    obstacles.least_l1_move = recording
    try:
        driver = loaded_gqsm(n, seed)[2]
        run_to(driver, q_max)
    finally:
        obstacles.least_l1_move = solve
    return programs, driver.moves_done


def by_linprog(a: sp.csc_matrix, b: np.ndarray) -> np.ndarray | None:
    """The same program through scipy's linprog, as joint_push solved it before."""
    cols = a.shape[1]
    res = linprog(np.ones(2 * cols), A_ub=sp.hstack([-a, a]).tocsr(), b_ub=b,
                  bounds=(0, None), method="highs")
    return None if res.status != 0 else res.x[:cols] - res.x[cols:]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q-max", type=float, default=0.08)
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON file (default: benchmarks/results/joint_push_lp.json)")
    args = ap.parse_args(argv)
    programs, moves = record(args.n, args.seed, args.q_max)
    out = {"n": args.n, "seed": args.seed, "q_max": args.q_max, "moves": moves,
           "programs": len(programs)}
    answers = {}
    for name, solve in (("highspy", obstacles.least_l1_move), ("linprog", by_linprog)):
        c0 = time.process_time()
        answers[name] = [solve(a, b) for a, b in programs]
        out[f"{name}_cpu_s"] = time.process_time() - c0
    same = sum((x is None and y is None) or (x is not None and y is not None
                                              and np.array_equal(x, y))
               for x, y in zip(answers["highspy"], answers["linprog"], strict=True))
    out["same"] = same
    out["infeasible"] = sum(x is None for x in answers["linprog"])
    print(f"N = {args.n} seed {args.seed}, q 0 -> {args.q_max:g}: {moves} moves, "
          f"{len(programs)} joint-push programs ({out['infeasible']} without a solution)")
    print(f"  HiGHS direct {1e3 * out['highspy_cpu_s']:.0f} ms, linprog "
          f"{1e3 * out['linprog_cpu_s']:.0f} ms "
          f"({out['linprog_cpu_s'] / max(out['highspy_cpu_s'], 1e-9):.1f}x); "
          f"the same answer, bit for bit: {same} of {len(programs)}")
    write_json(args.out or result_path("joint_push_lp.json"), out)
    return out


if __name__ == "__main__":
    main()
