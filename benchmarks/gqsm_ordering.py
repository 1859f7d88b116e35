"""SuperLU's column order computed for every factorisation, or kept within an event.

Usage: python benchmarks/gqsm_ordering.py [--n 1024] [--seed 0] [--q-start 0.168]
       [--repeats 2]

Runs one sample to ``q_start`` (not timed), then the next environment step (the
N = 1024 default holds a cascade of 9469 moves) again and again from the same
checkpoint, alternating the two ways of factorising: ``fresh`` (COLAMD for every
factorisation, the code before the kept order) and ``kept``
(:class:`granular.drivers.gqsm.KeptOrdering`, the default). Alternating in one process
puts both under the same machine load. Prints CPU s per move of each run and the ratio
of the medians, checks that both give the same events (moves, q, contacts), and writes
benchmarks/results/gqsm_ordering.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from gqsm_cascade import loaded_to  # benchmarks/ is on the path of a script run from it

from granular.drivers.gqsm import GQSMDriver, sparse_lu


class FreshOrdering:
    """COLAMD for every factorisation (what the driver did before KeptOrdering)."""

    def __call__(self, m):
        return sparse_lu(m)

    def forget(self) -> None:
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q-start", type=float, default=0.168)
    ap.add_argument("--dq", type=float, default=1e-3)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    packing, loading, driver = loaded_to(args.n, args.seed, args.q_start, args.dq)
    saved = driver.checkpoint()
    rows, events = [], {}
    for rep in range(args.repeats):
        for mode in ("fresh", "kept"):
            d = GQSMDriver()
            d.reset(packing, loading, 0.0)
            d.restore(saved)
            if mode == "fresh":
                d._factorise = FreshOrdering()
            c0, m0 = time.process_time(), d.moves_done
            evs = list(d.advance(args.q_start + args.dq))
            cpu, moves = time.process_time() - c0, d.moves_done - m0
            rows.append({"mode": mode, "repeat": rep, "cpu_s": cpu, "moves": moves,
                         "ms_per_move": 1e3 * cpu / max(moves, 1)})
            events[mode] = [(e.q, e.iterations, e.lost.tolist(), e.gained.tolist())
                            for e in evs]
            print(f"{mode:>6s} run {rep}: {moves} moves, {cpu:.1f} CPU s, "
                  f"{rows[-1]['ms_per_move']:.2f} ms per move", flush=True)
    med = {m: float(np.median([r["ms_per_move"] for r in rows if r["mode"] == m]))
           for m in ("fresh", "kept")}
    same = [(a[1], a[2], a[3]) for a in events["fresh"]] == \
        [(b[1], b[2], b[3]) for b in events["kept"]]
    dq_max = max((abs(a[0] - b[0]) for a, b in zip(events["fresh"], events["kept"],
                                                    strict=False)), default=0.0)
    print(f"\n| N | q start | moves | fresh ms/move | kept ms/move | ratio | same events |\n"
          f"|---:|---:|---:|---:|---:|---:|---|\n"
          f"| {args.n} | {args.q_start:g} | {rows[0]['moves']} | {med['fresh']:.2f} | "
          f"{med['kept']:.2f} | {med['fresh'] / med['kept']:.2f}x | "
          f"{'yes' if same else 'no'} (q within {dq_max:.1e}) |")
    out = Path(__file__).parent / "results"
    out.mkdir(exist_ok=True)
    (out / "gqsm_ordering.json").write_text(json.dumps(
        {"n": args.n, "seed": args.seed, "q_start": args.q_start, "runs": rows,
         "median_ms_per_move": med, "same_events": same, "max_dq": dq_max}, indent=1))


if __name__ == "__main__":
    main()
