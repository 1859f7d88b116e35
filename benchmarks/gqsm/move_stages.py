"""Where a GQSM move's CPU goes, timed without a profiler.

Usage: python -m benchmarks.gqsm.move_stages [--n 1024] [--seed 0] [--q-max 0.08]
       [--out benchmarks/results/gqsm_move_stages.json]

Runs GQSM on prepare(n, seed) from q = 0 to ``--q-max`` in steps of 1e-3 with the
stages in :data:`STAGES` wrapped by CPU timers (``time.process_time``; a few
microseconds per call, against the several times larger overhead of cProfile on these
small calls, which distorts the shares of ``benchmarks.gqsm.cascade``). Prints, per
stage, its share of the run's CPU, its CPU per move and its calls per move. Stages nest
(the LU is inside the forces, the solves inside everything), so the shares do not add
up to 100 %. Only public functions and methods are timed (the wrappers are removed
again at the end); the driver's private steps (locating the closing pair as a whole,
carrying the rattlers as a whole, the candidate pairs, step 3) show through the public
calls inside them: the chord Newtons, the Taichi sweeps, the joint pushes, the gaps.
Writes the JSON given by ``--out``.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from benchmarks.common import loaded_gqsm, result_path, run_to, write_json
from granular import geometry
from granular.drivers import gqsm, obstacles
from granular.kernels import obstacles as kernel

#: (owner, attribute, label) of each timed stage.
STAGES = [
    (gqsm.GQSMDriver, "move", "move (step 2: one opening, its path steps)"),
    (gqsm.GQSMDriver, "forces_at", "forces after the move (LU of G_A and a solve)"),
    (gqsm.updates.SwapChain, "__call__", "  LU of G_A, fresh or updated across moves"),
    (gqsm.KeptOrdering, "__call__", "    fresh LUs (every caller), matrix handed over"),
    (gqsm.KluLU, "__init__", "      KLU's factorisation (with its ordering)"),
    (gqsm.KluLU, "refactor", "    KLU's refactorisations (updated LUs)"),
    (geometry, "rigidity_entries", "G_A's entries for a fresh LU"),
    (geometry, "rigidity_values", "G_A's values for a refactorisation"),
    (gqsm.KluLU, "solve", "KLU solves (all callers)"),
    (gqsm.linalg, "chord_newton", "chord Newtons (all callers)"),
    (kernel.RattlerSweeps, "push", "Taichi sweeps of the rattlers"),
    (obstacles, "joint_clear", "joint pushes of the rattlers"),
    (obstacles, "least_l1_move", "  their linear programs (HiGHS)"),
    (geometry.PairGaps, "__call__", "gaps of fixed pair lists"),
    (geometry.PairGaps, "closing_reach", "a step's ratio test (candidate gaps, rates)"),
    (geometry.PairGaps, "__init__", "setting up those pair lists"),
]


def compile_rattler_kernel() -> None:
    """Compile the Taichi rattler sweeps once (two discs, one overlapped pair), so that a
    timed run that follows does not pay for it."""
    obstacles.Pusher(np.array([0.5, 0.5]), np.array([True, False]), np.array([0]),
                     np.array([1])).push(np.array([1.0, 1.0, 1.5, 1.0, 3.0, 3.0]))


@contextlib.contextmanager
def timed(stages: list) -> Iterator[tuple[collections.Counter, collections.Counter]]:
    """Within the block, each stage is wrapped with a CPU timer; yields (seconds, calls)
    by label, filled as it runs. The stages are restored on exit."""
    cpu: collections.Counter = collections.Counter()
    calls: collections.Counter = collections.Counter()
    # what each owner holds itself (None: the method is inherited, as GQSMDriver's
    # methods are from the parts of granular.drivers.gqsm)
    saved = [(owner, name, vars(owner).get(name)) for owner, name, _ in stages]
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
    try:
        yield cpu, calls
    finally:
        for owner, name, original in saved:
            if original is None:
                delattr(owner, name)
            else:
                setattr(owner, name, original)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q-max", type=float, default=0.08)
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON file (default: benchmarks/results/gqsm_move_stages.json)")
    args = ap.parse_args(argv)
    compile_rattler_kernel()  # before the clock starts
    driver = loaded_gqsm(args.n, args.seed)[2]
    with timed(STAGES) as (cpu, calls):
        c0 = time.process_time()
        run_to(driver, args.q_max)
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
    record = {"n": args.n, "seed": args.seed, "q_max": args.q_max,
              "moves": driver.moves_done, "cpu_s": total, "stages": rows}
    write_json(args.out or result_path("gqsm_move_stages.json"), record)
    return record


if __name__ == "__main__":
    main()
