"""GQSM throughput: events per second, CPU time per unit q, and cost per event versus N.

Usage: python benchmarks/gqsm_events.py [--sizes 256 1024 4900] [--q-max 0.2] [--seed 0]
       [--reuse] [--budget-s S]

Each size: prepare one sample (not timed), then run the GQSM driver from q = 0
to q_max in increments of 1e-3 and time it. The growth exponent of the cost per
event is the slope of log(time/event) against log(N) (least squares). Prints a
table and writes benchmarks/results/gqsm_events.json (after every size). With
``--budget-s`` a run stops at the first event past that much wall time and
reports the q it reached (status "budget"), so CPU time per unit q stays meaningful.

``--reuse`` also measures, after every event (outside the timed run), whether
the factorisation of G_A from the previous equilibrium is worth keeping: the
time of a fresh sparse LU plus the force solve, against GMRES on the new
G_A^T f = g preconditioned by the old LU (iterations to a residual of 1e-12
p<d>, time, and how often it converges within 20 iterations).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla

from granular.drivers.gqsm import GQSMDriver
from granular.loading.biaxial import Biaxial
from granular.prepare import prepare


def reuse_trial(driver: GQSMDriver, old_lu: object | None) -> tuple[object, dict | None]:
    """Refactorise G_A at the current equilibrium, and try the old LU instead (GMRES)."""
    g_a = driver.g_matrix(driver.ai, driver.aj)
    rhs = driver.load(driver.q)[0]
    t0 = time.perf_counter()
    lu = spla.splu(g_a)
    f = lu.solve(rhs, trans="T")
    t_fresh = time.perf_counter() - t0
    if old_lu is None or old_lu.shape != g_a.shape:
        return lu, None
    gt = g_a.T.tocsr()
    tol = 1e-12 * driver.force_unit
    prec = spla.LinearOperator(gt.shape, matvec=lambda x: old_lu.solve(x, trans="T"))
    count = [0]

    def tick(_):
        count[0] += 1

    t0 = time.perf_counter()
    x, _ = spla.gmres(gt, rhs, M=prec, rtol=tol / np.linalg.norm(rhs), atol=0.0, restart=20,
                      maxiter=1, callback=tick, callback_type="pr_norm")
    t_reuse = time.perf_counter() - t0
    resid = float(np.max(np.abs(gt @ x - rhs)))
    return lu, {"fresh_s": t_fresh, "reuse_s": t_reuse, "iterations": count[0],
                "converged": resid <= 10 * tol, "force_diff": float(np.max(np.abs(x - f)))}


def measure(n: int, seed: int, q_max: float, dq: float = 1e-3, reuse: bool = False,
            budget_s: float = float("inf")) -> dict:
    """Time one GQSM run on a fresh sample of n discs."""
    packing = prepare(n, seed=seed)
    loading = Biaxial(1.0)
    loading.reset(packing.lengths)
    driver = GQSMDriver()
    driver.reset(packing, loading)
    events, iterations, steps, status = 0, 0, 0, "done"
    trials: list[dict] = []
    old_lu = spla.splu(driver.g_matrix(driver.ai, driver.aj)) if reuse else None
    wall = cpu = q_reached = 0.0
    try:
        for q in np.arange(1, int(round(q_max / dq)) + 1) * dq:
            t0, c0 = time.perf_counter(), time.process_time()
            evs = []
            for ev in driver.advance(q):   # the budget is checked after every event
                evs.append(ev)
                q_reached = ev.q
                if wall + time.perf_counter() - t0 > budget_s:
                    break
            else:
                q_reached = q
            wall += time.perf_counter() - t0
            cpu += time.process_time() - c0
            for ev in evs:
                events += 1
                iterations += ev.iterations
                steps += int(ev.diagnostics["path_steps"])
            if reuse and evs:
                old_lu, trial = reuse_trial(driver, old_lu)
                if trial is not None:
                    trials.append(trial)
            if wall > budget_s:
                status = f"budget ({budget_s:.0f} s wall)"
                break
    except Exception as exc:  # a benchmark reports failures instead of dying
        status = f"{type(exc).__name__}: {exc}"
    row = {"n": n, "seed": seed, "q_reached": q_reached, "events": events,
           "iterations": iterations, "path_steps": steps, "wall_s": wall, "cpu_s": cpu,
           "events_per_s": events / wall if wall else 0.0,
           "cpu_per_unit_q_s": cpu / q_reached if q_reached else float("nan"),
           "s_per_event": wall / max(events, 1), "cpu_s_per_event": cpu / max(events, 1),
           "status": status}
    if trials:
        row["reuse"] = {"trials": len(trials),
                        "fresh_ms_median": 1e3 * float(np.median([t["fresh_s"] for t in trials])),
                        "reuse_ms_median": 1e3 * float(np.median([t["reuse_s"] for t in trials])),
                        "iterations_median": float(np.median([t["iterations"] for t in trials])),
                        "converged_fraction": float(np.mean([t["converged"] for t in trials]))}
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--q-max", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reuse", action="store_true",
                    help="also measure reusing the previous event's LU of G_A")
    ap.add_argument("--out", default="gqsm_events.json", help="file name in benchmarks/results")
    ap.add_argument("--budget-s", type=float, default=float("inf"),
                    help="stop each run after this much wall time (reports q reached)")
    args = ap.parse_args()
    out = Path(__file__).parent / "results"
    out.mkdir(exist_ok=True)
    rows = []
    for n in args.sizes:
        rows.append(measure(n, args.seed, args.q_max, reuse=args.reuse, budget_s=args.budget_s))
        r = rows[-1]
        print(f"N = {n}: q = {r['q_reached']:.4f}, {r['events']} events, {r['cpu_s']:.1f} s CPU "
              f"({r['status']})", flush=True)
        (out / args.out).write_text(json.dumps({"rows": rows}, indent=2))
    print(f"{'N':>6} {'q':>6} {'events':>7} {'moves':>7} {'steps':>7} {'wall s':>8} {'cpu s':>8} "
          f"{'events/s':>9} {'cpu s/q':>9} {'cpu s/event':>11}  status")
    for r in rows:
        print(f"{r['n']:>6} {r['q_reached']:>6.3f} {r['events']:>7} {r['iterations']:>7} "
              f"{r['path_steps']:>7} "
              f"{r['wall_s']:>8.1f} {r['cpu_s']:>8.1f} {r['events_per_s']:>9.2f} "
              f"{r['cpu_per_unit_q_s']:>9.1f} {r['cpu_s_per_event']:>11.3f}  {r['status']}")
    for r in rows:
        if "reuse" in r:
            u = r["reuse"]
            print(f"N = {r['n']}: fresh LU + solve {u['fresh_ms_median']:.2f} ms, old LU + "
                  f"GMRES {u['reuse_ms_median']:.2f} ms ({u['iterations_median']:.0f} "
                  f"iterations, converged {100 * u['converged_fraction']:.0f}%) over "
                  f"{u['trials']} events")
    ok = [r for r in rows if r["events"] > 0]
    exponent = None
    if len(ok) >= 2:
        exponent = float(np.polyfit(np.log([r["n"] for r in ok]),
                                    np.log([r["cpu_s_per_event"] for r in ok]), 1)[0])
        print(f"CPU cost per event grows as N^{exponent:.2f}")
    (out / args.out).write_text(json.dumps({"rows": rows, "exponent": exponent}, indent=2))


if __name__ == "__main__":
    main()
