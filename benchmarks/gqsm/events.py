"""GQSM throughput: events per second, CPU time per unit q, and cost per event versus N.

Usage: python -m benchmarks.gqsm.events [--sizes 256 1024 4900] [--q-max 0.2] [--seed 0]
       [--reuse] [--budget-s S] [--in-process] [--out FILE] [--with EARLIER_FILE]

Each size: prepare one sample (not timed), then run the GQSM driver from q = 0
to q_max in increments of 1e-3 and time it. The growth exponent of the cost per
event is the slope of log(time/event) against log(N) (least squares). Prints a
table and writes benchmarks/results/gqsm_events.json (after every size). Each size runs
in a child process that records every event on disk; progress (q, events, moves) is
printed every 30 s, also inside a long event. With ``--budget-s`` the child is ended
after that much wall time of its run, inside an event if need be; the figures cover
the events that ended (status "budget"). ``--in-process`` runs each size in this
process instead (no budget, no progress lines). The growth
exponents with N (events, moves per event, CPU per move and per event) are
fitted over the range of q that every size reached.

``--reuse`` also measures, after every event (outside the timed run), whether
the factorisation of G_A from the previous equilibrium is worth keeping: the
time of a fresh sparse LU plus the force solve, against GMRES on the new
G_A^T f = g preconditioned by the old LU (iterations to a residual of 1e-12
p<d>, time, and how often it converges within 20 iterations).
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla

from benchmarks.common import result_path, results_dir, sample, steps, write_json
from granular.drivers.gqsm import GQSMDriver, sparse_lu
from granular.loading.biaxial import Biaxial


def reuse_trial(driver: GQSMDriver, old_lu: object | None) -> tuple[object, dict | None]:
    """Refactorise G_A at the current equilibrium, and try the old LU instead (GMRES)."""
    g_a = driver.g_matrix(driver.ai, driver.aj)
    rhs = driver.load(driver.q)[0]
    t0 = time.perf_counter()
    lu = sparse_lu(g_a)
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


class Progress:
    """The run's record on disk: every ended event (q, moves, path steps, CPU s and wall s
    so far),
    and every ``every`` s also the moves done inside the event in flight, so a run that is
    stopped from outside leaves its figures behind."""

    def __init__(self, path: Path, driver: GQSMDriver, every: float = 30.0):
        self.path, self.driver, self.every = path, driver, every
        self.per_event: list[tuple[float, int, int, float, float]] = []
        self.q_reached = 0.0
        self.c0, self.t0 = time.process_time(), time.perf_counter()
        self.reuse_cpu = 0.0  # CPU of the reuse trials, taken out of the timing
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)
        self._thread.start()

    def cpu(self) -> float:
        return time.process_time() - self.c0 - self.reuse_cpu

    def write(self, **extra: object) -> None:
        with self._lock:
            data = {"per_event": self.per_event, "q_reached": self.q_reached,
                    "moves_done": self.driver.moves_done, "q_now": self.driver.q,
                    "cpu_s": self.cpu(), "wall_s": time.perf_counter() - self.t0, **extra}
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text(json.dumps(data))
            tmp.replace(self.path)

    def _beat(self) -> None:
        while not self._stop.wait(self.every):
            self.write()

    def stop(self) -> None:
        self._stop.set()


def measure(n: int, seed: int, q_max: float, progress_path: Path, dq: float = 1e-3,
            reuse: bool = False) -> None:
    """Run GQSM on a fresh sample of n discs (q from 0 to q_max in steps of dq), recording
    every event in ``progress_path`` (see :class:`Progress`); the last write holds
    ``status`` and, with ``reuse``, the trials of reusing the previous LU."""
    packing = sample(n, seed)
    loading = Biaxial.on(packing)
    driver = GQSMDriver()
    driver.reset(packing, loading)
    trials: list[dict] = []
    old_lu = sparse_lu(driver.g_matrix(driver.ai, driver.aj)) if reuse else None
    rec = Progress(progress_path, driver)
    rec.write(started=True)
    status = "done"
    try:
        for q in steps(q_max, dq):
            evs = []
            for ev in driver.advance(q):
                evs.append(ev)
                rec.per_event.append((ev.q, ev.iterations, int(ev.diagnostics["path_steps"]),
                                      rec.cpu(), time.perf_counter() - rec.t0))
                rec.q_reached = ev.q
                rec.write()
            rec.q_reached = float(q)
            if reuse and evs:
                c1 = time.process_time()
                old_lu, trial = reuse_trial(driver, old_lu)
                rec.reuse_cpu += time.process_time() - c1
                if trial is not None:
                    trials.append(trial)
    except Exception as exc:  # a benchmark reports failures instead of dying
        status = f"{type(exc).__name__}: {exc}"[:300]
    rec.stop()
    rec.write(status=status, trials=trials)


def run_size(n: int, seed: int, q_max: float, reuse: bool, budget_s: float,
             folder: Path, in_process: bool = False) -> dict:
    """:func:`measure` in a child process, ended after ``budget_s`` s of wall time of its
    run (preparation not counted), inside an event if need be; then the row of figures
    over the events that ended, with the moves of the unfinished one. With
    ``in_process``, :func:`measure` runs in this process, to its end."""
    import multiprocessing

    path = folder / f"gqsm_events_N{n}_s{seed}.progress.json"
    path.unlink(missing_ok=True)
    if in_process:
        measure(n, seed, q_max, path, reuse=reuse)
        data = json.loads(path.read_text())
        return make_row(n, seed, data, data.get("status", "done"))
    child = multiprocessing.get_context("spawn").Process(
        target=measure, args=(n, seed, q_max, path), kwargs={"reuse": reuse})
    child.start()
    status = None
    while child.is_alive():
        child.join(30.0)
        data = json.loads(path.read_text()) if path.exists() else None
        if data is None:
            continue
        print(f"  N = {n}: {data['wall_s']:7.0f} s, q = {data['q_now']:.5f}, "
              f"{len(data['per_event'])} events, {data['moves_done']} moves", flush=True)
        if data["wall_s"] > budget_s and child.is_alive():
            child.terminate()
            child.join()
            status = f"budget ({budget_s:.0f} s wall)"
    data = json.loads(path.read_text()) if path.exists() else {"per_event": [], "q_reached": 0}
    return make_row(n, seed, data, status or data.get("status", f"exit {child.exitcode}"))


def make_row(n: int, seed: int, data: dict, status: str) -> dict:
    """The figures of one run from its progress record (ended events only)."""
    per_event = [tuple(e) for e in data["per_event"]]
    moves = sum(e[1] for e in per_event)
    done = status == "done"
    last = per_event[-1] if per_event else (0.0, 0, 0, 0.0, 0.0)
    cpu = data.get("cpu_s", 0.0) if done else last[3]
    wall = data.get("wall_s", 0.0) if done else last[4]
    events = len(per_event)
    row = {"n": n, "seed": seed, "q_reached": data["q_reached"], "events": events,
           "iterations": moves, "path_steps": sum(e[2] for e in per_event),
           "wall_s": wall, "cpu_s": cpu, "moves_in_flight": data.get("moves_done", 0) - moves,
           "events_per_s": events / wall if wall else 0.0,
           "cpu_per_unit_q_s": cpu / data["q_reached"] if data["q_reached"] else float("nan"),
           "s_per_event": wall / max(events, 1), "cpu_s_per_event": cpu / max(events, 1),
           "cpu_ms_per_move": 1e3 * cpu / max(moves, 1), "status": status,
           "per_event": per_event}
    trials = data.get("trials") or []
    if trials:
        row["reuse"] = {"trials": len(trials),
                        "fresh_ms_median": 1e3 * float(np.median([t["fresh_s"] for t in trials])),
                        "reuse_ms_median": 1e3 * float(np.median([t["reuse_s"] for t in trials])),
                        "iterations_median": float(np.median([t["iterations"] for t in trials])),
                        "converged_fraction": float(np.mean([t["converged"] for t in trials]))}
    return row


def up_to(row: dict, q: float) -> dict:
    """Events, moves and CPU s of ``row`` over the events with q <= ``q``."""
    evs = [e for e in row["per_event"] if e[0] <= q + 1e-12]
    return {"events": len(evs), "moves": sum(e[1] for e in evs),
            "cpu_s": evs[-1][3] if evs else 0.0}


def growth(rows: list[dict], key: str) -> float | None:
    """Least-squares slope of log(per-row ``key``) against log N, or None."""
    ok = [r for r in rows if r.get(key, 0) > 0]
    if len(ok) < 2:
        return None
    return float(np.polyfit(np.log([r["n"] for r in ok]), np.log([r[key] for r in ok]), 1)[0])


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--q-max", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reuse", action="store_true",
                    help="also measure reusing the previous event's LU of G_A")
    ap.add_argument("--out", default="gqsm_events.json", help="file name in benchmarks/results")
    ap.add_argument("--budget-s", type=float, default=float("inf"),
                    help="stop each run after this much wall time (reports q reached)")
    ap.add_argument("--with", dest="earlier", default=None, metavar="FILE",
                    help="also tabulate the rows of an earlier JSON in benchmarks/results "
                         "(sizes run there are not run again)")
    ap.add_argument("--in-process", action="store_true",
                    help="run each size in this process (no budget, no progress lines)")
    args = ap.parse_args(argv)
    out = results_dir()
    rows = json.loads(result_path(args.earlier).read_text())["rows"] if args.earlier else []
    for n in [n for n in args.sizes if n not in {r["n"] for r in rows}]:
        rows.append(run_size(n, args.seed, args.q_max, args.reuse, args.budget_s, out,
                             args.in_process))
        r = rows[-1]
        print(f"N = {n}: q = {r['q_reached']:.4f}, {r['events']} events, {r['cpu_s']:.1f} s CPU "
              f"({r['status']})", flush=True)
        write_json(out / args.out, {"rows": rows})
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
    # growth with N over the range of q that every size reached
    rows.sort(key=lambda r: r["n"])
    q_common = min(r["q_reached"] for r in rows)
    common = [{"n": r["n"], **up_to(r, q_common)} for r in rows]
    for c in common:
        c["cpu_s_per_event"] = c["cpu_s"] / c["events"] if c["events"] else 0.0
        c["moves_per_event"] = c["moves"] / c["events"] if c["events"] else 0.0
        c["cpu_ms_per_move"] = 1e3 * c["cpu_s"] / c["moves"] if c["moves"] else 0.0
    exponents = {k: growth(common, k) for k in ("events", "moves_per_event",
                                                  "cpu_ms_per_move", "cpu_s_per_event")}
    if len(rows) >= 2:
        print(f"over 0 < q <= {q_common:.4f} (reached by every size):")
        print(f"{'N':>6} {'events':>7} {'moves':>7} {'moves/event':>11} {'cpu ms/move':>11} "
              f"{'cpu s/event':>11}")
        for c in common:
            print(f"{c['n']:>6} {c['events']:>7} {c['moves']:>7} {c['moves_per_event']:>11.1f} "
                  f"{c['cpu_ms_per_move']:>11.1f} {c['cpu_s_per_event']:>11.3f}")
        print("growth with N: " + ", ".join(f"{k} N^{v:.2f}" for k, v in exponents.items()
                                            if v is not None))
    record = {"rows": rows, "q_common": q_common, "common": common, "exponents": exponents}
    write_json(out / args.out, record)
    return record

if __name__ == "__main__":
    main()
