"""ASD pivots versus HiGHS from scratch: cost per event of the parametric simplex.

Usage: python -m benchmarks.asd.pivots [--sizes 1024 4900] [--q-max 0.2]
       [--q-max-large 0.2] [--samples 5] [--seed 0]

Each size: prepare one sample (not timed), reset the ASD driver on it (timed
apart: the first LU; ``rattlers="frozen"``, so that the LP alone is timed, as
HiGHS solves it: rattler placement adds 20-40 ms per event, see docs/asd.md),
then run it from q = 0 to q_max in one ``advance`` call and time it (wall and
CPU): every pivot is one event. Then re-solve the same LP from scratch with
HiGHS (:func:`granular.drivers.asd.solve_lp_highs`) at the q of K events spread
along the run (midway to the next event, where the optimum is a single vertex)
and time each solve. The ratio is HiGHS ms per solve over ASD ms per event (goal
of issue 4: at least 10 at N = 4900). One more HiGHS solve at
the final q checks that both reach the same objective. GQSM is not re-run (at
N = 1024 it takes about 1.3 CPU s per event); its events/s from
benchmarks/results/gqsm_events.json (``benchmarks.gqsm.events``), when present, are
quoted. Prints a table and writes benchmarks/results/asd_pivots.json.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from benchmarks.common import result_path, sample, write_json
from granular.drivers.asd import ASDDriver, solve_lp_highs
from granular.loading.biaxial import Biaxial


def gqsm_reference() -> dict[int, float]:
    """GQSM events/s per N from an earlier run of benchmarks.gqsm.events, if any."""
    path = result_path("gqsm_events.json")
    if not path.exists():
        return {}
    rows = json.loads(path.read_text()).get("rows", [])
    return {int(r["n"]): float(r["events_per_s"]) for r in rows if r.get("events", 0) > 0}


def measure(n: int, seed: int, q_max: float, samples: int) -> dict:
    """Time one ASD run on a fresh sample of n discs, then HiGHS at K of its events."""
    t0 = time.perf_counter()
    packing = sample(n, seed)
    prepare_s = time.perf_counter() - t0
    loading = Biaxial.on(packing)
    driver = ASDDriver(rattlers="frozen")  # the LP alone: HiGHS places no rattlers
    t0 = time.perf_counter()
    driver.reset(packing, loading)
    reset_s = time.perf_counter() - t0
    m, n_unknowns = driver.problem.a.shape
    qs: list[float] = []
    status = "done"
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        for ev in driver.advance(q_max):
            qs.append(float(ev.q))
    except Exception as exc:  # a benchmark reports failures instead of dying
        status = f"{type(exc).__name__}: {exc}"
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    events = len(qs)
    q_end = float(driver.q)
    objective_asd = float(driver.grad(q_end) @ driver.x)

    picks = np.unique(np.linspace(0, events - 1, min(samples, events)).round().astype(int)) \
        if events else np.zeros(0, dtype=int)
    bounds = qs + [q_end]
    highs = []
    for i in picks:
        q = 0.5 * (bounds[i] + bounds[i + 1])
        t1, c1 = time.perf_counter(), time.process_time()
        sol = solve_lp_highs(driver, q)
        highs.append({"event": int(i), "q": q, "wall_s": time.perf_counter() - t1,
                      "cpu_s": time.process_time() - c1, "success": bool(sol.success)})
    check = solve_lp_highs(driver, q_end)
    objective_highs = float(check.objective)
    scale = max(abs(objective_highs), 1e-300)
    ms_asd = 1e3 * wall / events if events else float("nan")
    ms_highs = 1e3 * float(np.median([h["wall_s"] for h in highs])) if highs else float("nan")
    return {"n": n, "seed": seed, "rows": int(m), "unknowns": int(n_unknowns),
            "prepare_s": prepare_s, "reset_s": reset_s, "q_max": q_max, "q_reached": q_end,
            "events": events, "pivots": int(driver.pivots), "wall_s": wall, "cpu_s": cpu,
            "events_per_s": events / wall if wall else 0.0,
            "cpu_events_per_s": events / cpu if cpu else 0.0,
            "ms_per_event_asd": ms_asd, "ms_per_solve_highs_median": ms_highs,
            "ratio": ms_highs / ms_asd if events else float("nan"),
            "highs_solves": highs,
            "objective_asd": objective_asd, "objective_highs": objective_highs,
            "objective_rel_diff": abs(objective_asd - objective_highs) / scale,
            "status": status}


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 4900])
    ap.add_argument("--q-max", type=float, default=0.2)
    ap.add_argument("--q-max-large", type=float, default=None,
                    help="q_max for N >= 4900 (default: --q-max)")
    ap.add_argument("--samples", type=int, default=5, help="K events re-solved with HiGHS")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rows = []
    for n in args.sizes:
        q_max = args.q_max_large if (n >= 4900 and args.q_max_large is not None) else args.q_max
        rows.append(measure(n, args.seed, q_max, args.samples))
        r = rows[-1]
        print(f"N = {n}: prepared in {r['prepare_s']:.0f} s, {r['events']} events to "
              f"q = {r['q_reached']:.4g} in {r['wall_s']:.2f} s", flush=True)
    gqsm = gqsm_reference()
    print(f"{'N':>6} {'q_max':>6} {'events':>7} {'wall s':>7} {'cpu s':>7} {'ev/s':>8} "
          f"{'cpu ev/s':>8} {'ASD ms':>7} {'HiGHS ms':>9} {'ratio':>7} {'obj diff':>9} "
          f"{'GQSM ev/s':>9}  status")
    for r in rows:
        g = gqsm.get(r["n"])
        print(f"{r['n']:>6} {r['q_reached']:>6.3g} {r['events']:>7} {r['wall_s']:>7.2f} "
              f"{r['cpu_s']:>7.2f} {r['events_per_s']:>8.1f} {r['cpu_events_per_s']:>8.1f} "
              f"{r['ms_per_event_asd']:>7.2f} {r['ms_per_solve_highs_median']:>9.1f} "
              f"{r['ratio']:>7.1f} {r['objective_rel_diff']:>9.1e} "
              f"{(f'{g:.2f}' if g is not None else 'skipped'):>9}  {r['status']}")
    write_json(result_path("asd_pivots.json"),
               {"rows": rows, "gqsm_events_per_s_reference": {str(k): v for k, v in gqsm.items()},
                "goal": "ratio >= 10 at N = 4900"})
    return rows


if __name__ == "__main__":
    main()
