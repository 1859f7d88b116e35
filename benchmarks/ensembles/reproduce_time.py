"""Estimate the wall time of `granular reproduce --preset paper` from a measured fraction.

The paper preset (GQSM on 51 + 23 + 10 + 15 samples of N = 1024 ... 4900 to q = 0.2, MD
on 5 + 2 samples of N = 1024 and 3025) does not fit one sitting on 2 cores, so this
script measures, for each size of ``--sizes`` (default 256 512 1024) and each seed of
``--seeds`` (default 0), on one sample:

* the preparation time (``granular.prepare.prepare``);
* GQSM seconds per unit of q, from q = 0 until ``--min-events`` events (default 30),
  q = 0.2 or ``--max-seconds`` (default 300), in steps of 1e-3;
* MD seconds per unit of q over 0 <= q <= ``--q-frac`` (default 0.01), when a driver
  ``md`` is registered;

then fits log(time) against log N for each of the three, extrapolates to the paper's
sizes, and adds up samples x (preparation + 0.2 x seconds per unit q), divided by the
number of cores (an ensemble of independent samples on a process pool). It assumes the
cost per unit q is the same over 0 <= q <= 0.2 (the increments are equidistributed in q,
but the largest, flow-like events near q = 0.2 may cost more: the estimate is a lower
bound in that sense). Prints a table and writes ``benchmarks/results/reproduce_time.json``.

    .venv/bin/python -m benchmarks.ensembles.reproduce_time          # about 3 minutes
    .venv/bin/python -m benchmarks.ensembles.reproduce_time --sizes 256 512 1024 2048 --seeds 0 1
    .venv/bin/python -m benchmarks.ensembles.reproduce_time --sizes 256 1024 --min-events 10
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from benchmarks.common import result_path, sample, write_json

PAPER_GQSM = {1024: 51, 1936: 23, 3025: 10, 4900: 15}
PAPER_MD = {1024: 5, 3025: 2}
Q_MAX = 0.2


def measure(n: int, q_frac: float, min_events: int, max_s: float, seed: int,
            with_md: bool) -> dict[str, float]:
    """Preparation seconds and seconds per unit q of GQSM (and MD) on one sample.

    GQSM runs in steps of 1e-3 until ``min_events`` events, q = 0.2 or ``max_s``
    seconds, whichever comes first (a fixed q range would hold no event at small N);
    MD runs ``q_frac`` in steps of 1e-3 (one equilibration per step).
    """
    from granular.env import BiaxialEnv

    t0 = time.perf_counter()
    packing = sample(n, seed)  # the first preparation of (n, seed) in this process
    out = {"n": n, "seed": seed, "prepare_s": time.perf_counter() - t0}
    for driver in ("gqsm", "md") if with_md else ("gqsm",):
        env = BiaxialEnv(packing, driver=driver, max_dq=1.1e-3)
        t0 = time.perf_counter()
        env.reset()
        events, q, failure = 0, 0.0, None
        q_end = Q_MAX if driver == "gqsm" else q_frac
        while env.q < q_end - 1e-12:
            _, _, terminated, _, info = env.step(1e-3)
            events += len(info["events"])
            q = env.q
            if terminated:
                failure = info.get("failure")
                break
            if driver == "gqsm" and (events >= min_events
                                     or time.perf_counter() - t0 > max_s):
                break
        dt = time.perf_counter() - t0
        env.close()
        out.update({f"{driver}_s": dt, f"{driver}_q": q, f"{driver}_events": events,
                    f"{driver}_s_per_q": dt / q if q > 0 else float("nan"),
                    f"{driver}_failure": failure or ""})
        print(f"N = {n}: {driver} {dt:.1f} s to q = {q:.4f} ({events} events)"
              + (f", failed: {failure}" if failure else ""), flush=True)
    print(f"N = {n}: prepare {out['prepare_s']:.1f} s", flush=True)
    return out


def power_fit(ns: list[int], ts: list[float]) -> tuple[float, float]:
    """(a, b) of t = a N^b by least squares in log-log (b = 1 with one point)."""
    ns_a, ts_a = np.asarray(ns, float), np.asarray(ts, float)
    ok = np.isfinite(ts_a) & (ts_a > 0)
    if ok.sum() == 1:
        return float(ts_a[ok][0] / ns_a[ok][0]), 1.0
    b, loga = np.polyfit(np.log(ns_a[ok]), np.log(ts_a[ok]), 1)
    return float(np.exp(loga)), float(b)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512, 1024])
    ap.add_argument("--q-frac", type=float, default=0.01, help="q range of the MD runs")
    ap.add_argument("--min-events", type=int, default=30, help="GQSM events per size")
    ap.add_argument("--max-seconds", type=float, default=300, help="GQSM seconds per size")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0],
                    help="one sample per size and seed; the fits use every row")
    ap.add_argument("--cores", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--no-md", action="store_true", help="GQSM alone, no MD estimate")
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON file (default: benchmarks/results/reproduce_time.json)")
    args = ap.parse_args(argv)
    from granular import kernels
    from granular.reproduce import md_available

    kernels.init("cpu")
    with_md = md_available() and not args.no_md
    rows = [measure(n, args.q_frac, args.min_events, args.max_seconds, seed, with_md)
            for n in args.sizes for seed in args.seeds]
    ns = [r["n"] for r in rows]
    fits = {k: power_fit(ns, [r[k] for r in rows])
            for k in ("prepare_s", "gqsm_s_per_q", *(("md_s_per_q",) if with_md else ()))}
    est, total = [], 0.0
    for n, m in PAPER_GQSM.items():
        prep = fits["prepare_s"][0] * n ** fits["prepare_s"][1]
        run = fits["gqsm_s_per_q"][0] * n ** fits["gqsm_s_per_q"][1] * Q_MAX
        est.append({"driver": "gqsm", "n": n, "samples": m, "prepare_s": prep, "run_s": run,
                    "total_s": m * (prep + run)})
    if with_md:
        for n, m in PAPER_MD.items():
            run = fits["md_s_per_q"][0] * n ** fits["md_s_per_q"][1] * Q_MAX
            est.append({"driver": "md", "n": n, "samples": m, "prepare_s": 0.0, "run_s": run,
                        "total_s": m * run})  # MD reuses the GQSM samples
    total = sum(e["total_s"] for e in est)
    print()
    print("| run | N | samples | prepare s/sample | run s/sample | CPU h |")
    print("|---|---:|---:|---:|---:|---:|")
    for e in est:
        print(f"| {e['driver']} | {e['n']} | {e['samples']} | {e['prepare_s']:.0f} | "
              f"{e['run_s']:.0f} | {e['total_s'] / 3600:.1f} |")
    print("\nfits t = a N^b: " + ", ".join(f"{k}: b = {b:.2f}" for k, (a, b) in fits.items()))
    print(f"paper preset: {total / 3600:.1f} CPU hours, {total / 3600 / args.cores:.1f} h wall "
          f"on {args.cores} cores (goal: 3 h)")
    load = os.getloadavg()
    result = {"measured": rows, "fits": {k: {"a": a, "b": b} for k, (a, b) in fits.items()},
              "estimate": est, "total_cpu_s": total, "cores": args.cores,
              "wall_s": total / args.cores, "q_frac": args.q_frac,
              "min_events": args.min_events, "max_seconds": args.max_seconds, "loadavg": load,
              "md": with_md}
    out = write_json(args.out or result_path("reproduce_time.json"), result)
    print(f"wrote {out} (load average during the run: {load[0]:.1f})")
    return result


if __name__ == "__main__":
    main()
