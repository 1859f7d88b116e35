"""The GQSM driver against its earlier versions, on the same cascade in one process.

Usage: python benchmarks/gqsm_variants.py [--n 1024] [--seed 0] [--q-start 0.168]
       [--dq 1e-3] [--variants fresh-order,exact-tries,no-inflight] [--repeats 2]

Runs one sample to ``q_start`` (not timed), then the next increment (the N = 1024
default holds a cascade of 9469 moves) again and again from the same checkpoint,
alternating the current driver (``main``) with each variant, which re-creates what the
code did before one change:

- ``fresh-order``: COLAMD for every factorisation of G_A, instead of the column order
  kept within an event (:class:`granular.drivers.gqsm.KeptOrdering`);
- ``exact-tries``: the exact push (SLSQP) in every try of the bisection that locates a
  jammed rattler, instead of the linear programs with the exact push confirming the
  last failure (:meth:`granular.drivers.gqsm.GQSMDriver._push_along`);
- ``no-inflight``: no point inside a cascade where it can be checkpointed (each such
  point, every ``resume_every`` moves, starts a fresh column order).

Alternating in one process (in reversed order every other repeat) puts all under the
same machine load. Prints CPU s per move of each run, with its count of exact joint
pushes (SLSQP) and the number and CPU time of the steps that locate a jammed rattler,
and, for each variant, the ratio of
the medians and whether it gives the same events (moves, contacts; q to round-off);
writes benchmarks/results/gqsm_variants.json.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from gqsm_cascade import cascade_parser, loaded_to  # benchmarks/ is on a script's path

from granular.drivers import obstacles
from granular.drivers.gqsm import GQSMDriver, sparse_lu
from granular.drivers.obstacles import Pusher


class FreshOrdering:
    """COLAMD for every factorisation (what the driver did before KeptOrdering)."""

    def __call__(self, m):
        return sparse_lu(m)

    def forget(self) -> None:
        return None


class ExactPusher:
    """A Pusher whose every push runs the exact push where the LPs fail (the bisection
    of jammed rattlers before its tries stopped at the LPs)."""

    def __init__(self, pusher: Pusher):
        self.pusher = pusher

    def push(self, u: np.ndarray, exact: bool = True):
        return self.pusher.push(u, True)


def fresh_order(d: GQSMDriver) -> None:
    d._factorise = FreshOrdering()


def exact_tries(d: GQSMDriver) -> None:
    pusher_of = d._rattler_pusher
    d._rattler_pusher = lambda ri, rj: ExactPusher(pusher_of(ri, rj))


def no_inflight(d: GQSMDriver) -> None:
    d.options["resume_every"] = 2**62


VARIANTS = {"fresh-order": fresh_order, "exact-tries": exact_tries, "no-inflight": no_inflight}


class Counts:
    """Counts of one run: exact joint pushes (SLSQP) and, for the steps that end with a
    jammed rattler (its bisection), their number and CPU time."""

    def __init__(self, d: GQSMDriver):
        self.exact_pushes, self.jams, self.jam_cpu_s = 0, 0, 0.0
        along = d._push_along

        def timed(*args, **kwargs):
            c0 = time.process_time()
            out = along(*args, **kwargs)
            if out[2] >= 0:
                self.jams += 1
                self.jam_cpu_s += time.process_time() - c0
            return out

        d._push_along = timed

    def exact_push(self, *args, **kwargs):
        self.exact_pushes += 1
        return _exact_push(*args, **kwargs)


_exact_push = obstacles.exact_push


def main() -> None:
    ap = cascade_parser(__doc__.splitlines()[0])
    ap.add_argument("--variants", default="fresh-order,exact-tries",
                    help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    variants = [v for v in args.variants.split(",") if v]
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        ap.error(f"unknown variants {unknown}; known: {sorted(VARIANTS)}")
    packing, loading, driver = loaded_to(args.n, args.seed, args.q_start, args.dq)
    saved = driver.checkpoint()
    modes = ["main", *variants]
    rows, events = [], {}
    for rep in range(args.repeats):
        for mode in modes if rep % 2 == 0 else modes[::-1]:  # order effects cancel
            d = GQSMDriver()
            d.reset(packing, loading, 0.0)
            d.restore(saved)
            if mode != "main":
                VARIANTS[mode](d)
            counts = Counts(d)
            obstacles.exact_push = counts.exact_push  # joint_clear looks it up there
            c0, m0 = time.process_time(), d.moves_done
            evs = list(d.advance(args.q_start + args.dq))
            cpu, moves = time.process_time() - c0, d.moves_done - m0
            obstacles.exact_push = _exact_push
            rows.append({"mode": mode, "repeat": rep, "cpu_s": cpu, "moves": moves,
                         "ms_per_move": 1e3 * cpu / max(moves, 1),
                         "exact_pushes": counts.exact_pushes, "jammed_rattlers": counts.jams,
                         "jam_bisection_cpu_s": counts.jam_cpu_s})
            events[mode] = [(e.q, e.iterations, e.lost.tolist(), e.gained.tolist())
                            for e in evs]
            print(f"{mode:>12s} run {rep}: {moves} moves, {cpu:.1f} CPU s, "
                  f"{rows[-1]['ms_per_move']:.2f} ms per move; {counts.jams} jammed "
                  f"rattlers located in {counts.jam_cpu_s:.1f} CPU s, "
                  f"{counts.exact_pushes} exact pushes", flush=True)
    med = {m: float(np.median([r["ms_per_move"] for r in rows if r["mode"] == m]))
           for m in modes}
    print("\n| N | q start | variant | moves | variant ms/move | main ms/move | "
          "main faster by | same events |\n|---:|---:|---|---:|---:|---:|---:|---|")
    summary = {}
    for v in variants:
        same = [a[1:] for a in events[v]] == [b[1:] for b in events["main"]]
        dq_max = max((abs(a[0] - b[0]) for a, b in zip(events[v], events["main"],
                                                        strict=False)), default=0.0)
        moves = next(r["moves"] for r in rows if r["mode"] == v)
        summary[v] = {"ratio": med[v] / med["main"], "same_events": same, "max_dq": dq_max}
        print(f"| {args.n} | {args.q_start:g} | {v} | {moves} | {med[v]:.2f} | "
              f"{med['main']:.2f} | {med[v] / med['main']:.2f}x | "
              f"{'yes' if same else 'no'} (q within {dq_max:.1e}) |")
    out = Path(__file__).parent / "results"
    out.mkdir(exist_ok=True)
    (out / "gqsm_variants.json").write_text(json.dumps(
        {"n": args.n, "seed": args.seed, "q_start": args.q_start, "runs": rows,
         "median_ms_per_move": med, "variants": summary}, indent=1))


if __name__ == "__main__":
    main()
