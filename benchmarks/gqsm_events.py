"""GQSM throughput: events per second, CPU time per unit q, and cost per event versus N.

Usage: python benchmarks/gqsm_events.py [--sizes 256 1024 4900] [--q-max 0.2] [--seed 0]

Each size: prepare one sample (not timed), then run the GQSM driver from q = 0
to q_max in increments of 1e-3 and time it. The growth exponent of the cost per
event is the slope of log(time/event) against log(N) (least squares). Prints a
table and writes benchmarks/results/gqsm_events.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from granular.drivers.gqsm import GQSMDriver
from granular.loading.biaxial import Biaxial
from granular.prepare import prepare


def measure(n: int, seed: int, q_max: float, dq: float = 1e-3) -> dict:
    """Time one GQSM run on a fresh sample of n discs."""
    packing = prepare(n, seed=seed)
    loading = Biaxial(1.0)
    loading.reset(packing.lengths)
    driver = GQSMDriver()
    driver.reset(packing, loading)
    events, iterations, status = 0, 0, "done"
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        for q in np.arange(1, int(round(q_max / dq)) + 1) * dq:
            for ev in driver.advance(q):
                events += 1
                iterations += ev.iterations
    except Exception as exc:  # a benchmark reports failures instead of dying
        status = f"{type(exc).__name__}: {exc}"
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"n": n, "seed": seed, "q_reached": driver.q, "events": events,
            "iterations": iterations, "wall_s": wall, "cpu_s": cpu,
            "events_per_s": events / wall if wall else 0.0,
            "cpu_per_unit_q_s": cpu / driver.q if driver.q else float("nan"),
            "s_per_event": wall / max(events, 1), "status": status}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--q-max", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rows = [measure(n, args.seed, args.q_max) for n in args.sizes]
    print(f"{'N':>6} {'events':>7} {'iter':>7} {'wall s':>8} {'events/s':>9} "
          f"{'cpu s/q':>9} {'s/event':>9}  status")
    for r in rows:
        print(f"{r['n']:>6} {r['events']:>7} {r['iterations']:>7} {r['wall_s']:>8.1f} "
              f"{r['events_per_s']:>9.2f} {r['cpu_per_unit_q_s']:>9.1f} "
              f"{r['s_per_event']:>9.3f}  {r['status']}")
    ok = [r for r in rows if r["events"] > 0]
    exponent = None
    if len(ok) >= 2:
        exponent = float(np.polyfit(np.log([r["n"] for r in ok]),
                                    np.log([r["s_per_event"] for r in ok]), 1)[0])
        print(f"cost per event grows as N^{exponent:.2f}")
    out = Path(__file__).parent / "results"
    out.mkdir(exist_ok=True)
    (out / "gqsm_events.json").write_text(json.dumps({"rows": rows, "exponent": exponent},
                                                     indent=2))


if __name__ == "__main__":
    main()
