"""Anatomy of one GQSM cascade: what its moves are and where their time goes.

Usage: python -m benchmarks.gqsm.cascade [--n 1024] [--seed 0] [--q-start 0.168] [--dq 1e-3]
       [--no-profile [--budget-s S]]

Prepares the sample (prepare(n, seed)), runs GQSM to ``q_start`` in steps of dq (not
timed), then runs the next increment under cProfile and classifies every move:
``swap`` (l0 opens, another pair closes in its place), ``recloses`` (l0 closes back),
``recruit`` (a jammed rattler joins the network), ``minimum`` (W reached a minimum
along the mechanism) and ``zero travel`` (a degenerate pivot). Prints the events,
the move counts, how often each pair was opened, the quantiles of the drop of W per
move (over |W|: how far the moves are from degenerate), the profile's largest self
times and the cumulative time of the stages in ``STAGES``; writes
benchmarks/results/gqsm_cascade.json. The default is the largest
cascade of the N = 1024 seed-0 run (q = 0.168, 9469 moves; about 2 minutes).
``--no-profile`` times the increment without the profiler (CPU s, ms per move) and
counts the sparse LU factorisations and solves per move, by calling function; it
prints the cascade's progress every 30 s, and ``--budget-s`` ends the process after
that much CPU time in the increment (for the giant cascades of large samples).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import cProfile
import io
import os
import pstats
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from benchmarks.common import loaded_gqsm, result_path, work, write_json
from granular.drivers.gqsm import GQSMDriver, KluLU


def classify(driver: GQSMDriver) -> tuple[collections.Counter, collections.Counter, list]:
    """Wrap ``driver.move`` so that every move is classified; returns the counters and
    the list of W decreases (filled as the driver runs)."""
    kinds: collections.Counter = collections.Counter()
    opened: collections.Counter = collections.Counter()
    drops: list[float] = []
    move = driver.move

    def classified(k0: int, direction: float) -> tuple[int, int]:
        pair = (int(driver.ai[k0]), int(driver.aj[k0]))
        n_a, w0, u0 = len(driver.ai), work(driver), driver.u.copy()
        out = move(k0, direction)
        if out[1]:
            kind = "minimum"
        elif len(driver.ai) != n_a:
            kind = "recruit"
        elif pair in set(zip(driver.ai.tolist(), driver.aj.tolist(), strict=True)):
            kind = "recloses"
        elif float(np.max(np.abs(driver.u - u0))) < 1e-12:
            kind = "zero travel"
        else:
            kind = "swap"
        kinds[kind] += 1
        opened[pair] += 1
        drops.append(w0 - work(driver))
        return out

    driver.move = classified  # type: ignore[method-assign]
    return kinds, opened, drops


#: Stages of a move whose cumulative time the profile reports (module.function: what).
STAGES = {
    "linalg.forces_at": "the forces after each move (the LU of G_A and its solve)",
    "closure._locate_closure": "locating the closing pair (chord Newtons)",
    "rattlers._push_along": "carrying the rattlers along each path step",
    "obstacles.joint_clear": "  of which the joint LPs and exact pushes",
    "geometry.gaps": "gap evaluations (all callers)",
    "geometry.rigidity_matrix": "assembling G (all callers)",
}


@contextlib.contextmanager
def count_solves() -> Iterator[collections.Counter]:
    """Within the block, GQSM's KLU factorisations (fresh ones and refactorisations, both
    under "LU") and its solves, the latter by the two calling functions above them."""
    counts: collections.Counter = collections.Counter()
    init, refactor, solve = KluLU.__init__, KluLU.refactor, KluLU.solve

    def counted_init(self: KluLU, *args: object, **kwargs: object) -> None:
        counts["LU"] += 1
        init(self, *args, **kwargs)

    def counted_refactor(self: KluLU, data: np.ndarray) -> bool:
        counts["LU"] += 1
        return refactor(self, data)

    def counted_solve(self: KluLU, b: np.ndarray, trans: str = "N") -> np.ndarray:
        frame, names = sys._getframe(1), []
        while frame is not None and len(names) < 2:  # the two callers above the solves
            if frame.f_code.co_name != "solve":
                names.append(frame.f_code.co_name)
            frame = frame.f_back
        counts["solve in " + " < ".join(names)] += 1
        return solve(self, b, trans)

    KluLU.__init__, KluLU.refactor, KluLU.solve = counted_init, counted_refactor, counted_solve
    try:
        yield counts
    finally:
        KluLU.__init__, KluLU.refactor, KluLU.solve = init, refactor, solve


def watch(driver: GQSMDriver, m0: int, c0: float, budget_s: float | None,
          done: threading.Event) -> None:
    """Every 30 s until ``done`` print the cascade's progress (moves, CPU, W, network size,
    rattlers); past ``budget_s`` CPU seconds end the process (a cascade cannot be
    interrupted from inside: it is one call of the driver)."""
    while not done.wait(30.0):
        cpu = time.process_time() - c0
        print(f"  in the increment: {driver.moves_done - m0} moves, CPU {cpu:.0f} s, "
              f"W {work(driver):.12g}, |A| {len(driver.ai)}, "
              f"rattlers {int(driver.rattler.sum())}", flush=True)
        if budget_s is not None and cpu >= budget_s:
            print(f"budget of {budget_s:.0f} CPU s reached inside the increment", flush=True)
            os._exit(0)


def cascade_parser(description: str) -> argparse.ArgumentParser:
    """A parser with the options that pick the increment after
    :func:`benchmarks.common.loaded_gqsm`: --n, --seed,
    --q-start (default: the largest cascade of the N = 1024 seed-0 run) and --dq."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q-start", type=float, default=0.168)
    ap.add_argument("--dq", type=float, default=1e-3)
    return ap


def main(argv: list[str] | None = None) -> dict:
    ap = cascade_parser(__doc__.splitlines()[0])
    ap.add_argument("--no-profile", action="store_true",
                    help="time without the profiler, count LUs and solves per move")
    ap.add_argument("--budget-s", type=float, default=None,
                    help="with --no-profile: end the process after this much CPU time in "
                         "the increment, reporting how far the cascade got")
    args = ap.parse_args(argv)
    _, _, driver = loaded_gqsm(args.n, args.seed, args.q_start, args.dq)
    if args.no_profile:
        m0, c0, done = driver.moves_done, time.process_time(), threading.Event()
        threading.Thread(target=watch, args=(driver, m0, c0, args.budget_s, done),
                         daemon=True).start()
        with count_solves() as counts:
            events = list(driver.advance(args.q_start + args.dq))
        done.set()
        cpu, moves = time.process_time() - c0, driver.moves_done - m0
        print(f"{len(events)} events, {moves} moves, CPU {cpu:.1f} s, "
              f"{1e3 * cpu / max(moves, 1):.2f} ms per move; per move:")
        for name, k in counts.most_common():
            print(f"  {k / max(moves, 1):6.2f}  {name}")
        return {"events": len(events), "moves": moves, "cpu_s": cpu, "per_move": dict(counts)}
    kinds, opened, drops = classify(driver)
    prof = cProfile.Profile()
    c0 = time.process_time()
    prof.enable()
    events = list(driver.advance(args.q_start + args.dq))
    prof.disable()
    cpu = time.process_time() - c0
    counts = np.array(sorted(opened.values(), reverse=True))
    stream = io.StringIO()
    stats = pstats.Stats(prof, stream=stream).sort_stats("tottime")
    total = sum(v[2] for v in stats.stats.values())  # type: ignore[attr-defined]
    top = sorted(((v[2], f"{Path(k[0]).name}:{k[2]}") for k, v in
                  stats.stats.items()), reverse=True)[:12]  # type: ignore[attr-defined]
    for ev in events:
        print(f"event at q = {ev.q:.6f}: {ev.iterations} moves, {len(ev.lost)} contacts lost, "
              f"{len(ev.gained)} gained")
    print(f"CPU {cpu:.1f} s (without the profiler's overhead about half of that)")
    print("moves:", dict(kinds))
    print(f"pairs opened: {len(opened)} distinct, the busiest {counts[:5].tolist()} times, "
          f"{int((counts == 1).sum())} once; moves with W not lowered: "
          f"{int((np.asarray(drops) <= 0).sum())}")
    w_scale = abs(work(driver))
    rel = np.asarray(drops) / w_scale
    drop_q = {f"{int(100 * k)} %": float(np.quantile(rel, k)) for k in (0.01, 0.1, 0.5, 0.9)}
    print("drop of W per move, over |W| at the end: "
          + ", ".join(f"{k} quantile {v:.2e}" for k, v in drop_q.items()))
    print("largest self times (share of the profiled time):")
    for t, name in top:
        print(f"  {100 * t / total:5.1f} %  {name}")
    stages = {}
    for (path, _, func), v in stats.stats.items():  # type: ignore[attr-defined]
        key = f"{Path(path).stem}.{func}"
        if key in STAGES:
            stages[key] = stages.get(key, 0.0) + v[3]
    print("stages, cumulative (share of the profiled time; they nest):")
    for key in STAGES:
        print(f"  {100 * stages.get(key, 0.0) / total:5.1f} %  {key}: {STAGES[key]}")
    record = {
        "n": args.n, "seed": args.seed, "q_start": args.q_start, "cpu_s": cpu,
        "w_drop_over_w": drop_q,
        "events": [{"q": e.q, "moves": e.iterations, "lost": len(e.lost),
                    "gained": len(e.gained)} for e in events],
        "kinds": dict(kinds), "distinct_pairs": len(opened), "busiest": counts[:10].tolist(),
        "self_time_share": {name: t / total for t, name in top}}
    write_json(result_path("gqsm_cascade.json"), record)
    return record


if __name__ == "__main__":
    main()
