"""Where a GQSM move's CPU goes, timed without a profiler.

Usage: python benchmarks/gqsm_move_stages.py [--n 1024] [--seed 0] [--q-max 0.08]
       [--out benchmarks/results/gqsm_move_stages.json]

Runs GQSM on prepare(n, seed) from q = 0 to ``--q-max`` in steps of 1e-3 with the
stages in :data:`STAGES` wrapped by CPU timers (``time.process_time``; a few
microseconds per call, against the several times larger overhead of cProfile on these
small calls, which distorts the shares of ``gqsm_cascade.py``). Prints, per stage, its
share of the run's CPU, its CPU per move and its calls per move. Stages nest (the LU is
inside the forces, the solves inside everything), so the shares do not add up to 100 %.
Writes the JSON given by ``--out``.
"""

from __future__ import annotations

import argparse
import collections
import json
import time
from pathlib import Path

import numpy as np

from granular import geometry
from granular.drivers import gqsm, obstacles
from granular.kernels import obstacles as kernel
from granular.loading.biaxial import Biaxial
from granular.prepare import prepare

ROOT = Path(__file__).resolve().parent.parent

#: (owner, attribute, label) of each timed stage.
STAGES = [
    (gqsm.GQSMDriver, "move", "move (step 2: one opening, its path steps)"),
    (gqsm.GQSMDriver, "forces_at", "forces after the move (LU of G_A and a solve)"),
    (gqsm.KeptOrdering, "__call__", "  LU of G_A, its matrix handed over"),
    (gqsm.spla, "splu", "    SuperLU's factorisation"),
    (gqsm.GQSMDriver, "g_matrix", "assembling G_A"),
    (gqsm.PermutedLU, "solve", "SuperLU solves (all callers)"),
    (gqsm.GQSMDriver, "_locate_closure", "locating the closing pair"),
    (gqsm, "chord_newton", "chord Newtons (all callers)"),
    (gqsm.GQSMDriver, "_push_along", "carrying the rattlers"),
    (kernel.RattlerSweeps, "push", "  Taichi sweeps"),
    (obstacles, "joint_clear", "  joint pushes"),
    (obstacles, "least_l1_move", "    their linear programs (HiGHS)"),
    (geometry.PairGaps, "__call__", "gaps of fixed pair lists"),
    (geometry.PairGaps, "__init__", "setting up those pair lists"),
    (gqsm.GQSMDriver, "_candidates", "candidate pairs of a move"),
    (gqsm.GQSMDriver, "_next_move", "choosing the next pair (step 3)"),
    (gqsm.GQSMDriver, "_replace_pair", "swapping the pair in A"),
]


def timed(stages: list) -> tuple[collections.Counter, collections.Counter]:
    """Wrap each stage with a CPU timer; (seconds, calls) by label, filled as it runs."""
    cpu: collections.Counter = collections.Counter()
    calls: collections.Counter = collections.Counter()
    for owner, name, label in stages:
        inner = getattr(owner, name)

        def wrapper(*args, _inner=inner, _label=label, **kwargs):
            c0 = time.process_time()
            try:
                return _inner(*args, **kwargs)
            finally:
                cpu[_label] += time.process_time() - c0
                calls[_label] += 1

        setattr(owner, name, wrapper)
    return cpu, calls


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q-max", type=float, default=0.08)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/gqsm_move_stages.json"))
    args = ap.parse_args()
    # compile the rattler kernel before the clock starts (one overlapped pair of two discs)
    obstacles.Pusher(np.array([0.5, 0.5]), np.array([True, False]), np.array([0]),
                     np.array([1])).push(np.array([1.0, 1.0, 1.5, 1.0, 3.0, 3.0]))
    packing = prepare(args.n, seed=args.seed)
    driver = gqsm.GQSMDriver()
    driver.reset(packing, Biaxial.on(packing))
    cpu, calls = timed(STAGES)
    c0 = time.process_time()
    for k in range(1, int(round(args.q_max / 1e-3)) + 1):
        for _ in driver.advance(k * 1e-3):
            pass
    total = time.process_time() - c0
    moves = max(driver.moves_done, 1)
    print(f"N = {args.n} seed {args.seed}, q 0 -> {args.q_max:g}: {driver.moves_done} moves, "
          f"{total:.1f} CPU s, {1e3 * total / moves:.2f} ms per move")
    rows = []
    for _, _, label in STAGES:
        row = {"stage": label.strip(), "share": cpu[label] / total,
               "ms_per_move": 1e3 * cpu[label] / moves, "calls_per_move": calls[label] / moves}
        rows.append(row)
        print(f"{label:<48} {100 * row['share']:5.1f} %  {row['ms_per_move']:6.3f} ms/move  "
              f"{row['calls_per_move']:6.2f} calls/move")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"n": args.n, "seed": args.seed, "q_max": args.q_max,
                                          "moves": driver.moves_done, "cpu_s": total,
                                          "stages": rows}, indent=1))


if __name__ == "__main__":
    main()
