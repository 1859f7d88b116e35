"""CPU per GQSM move, this engine against a base commit, side by side, and against HiGHS.

Usage: python -m benchmarks.gqsm.move_engine [--base fb26e2e] [--n 1024] [--seed 0]
       [--q-max 0.1] [--dq 1e-3] [--repeats 1] [--stretch-moves 0 [--stretch-n 4900]
       [--stretch-q-start 0.029]] [--out benchmarks/results/gqsm_move_engine.json]

The base commit is checked out in a temporary git worktree (removed at the end). Each
run is a child process with PYTHONPATH set to one of the two trees, so both engines run
the same cascades with the same Python and libraries; the runs alternate (base, this,
base, this, ...) so that a change of the machine's load falls on both. The sample is
prepared once, by this tree, and every child loads it from a file.

* **Loading run** (none with ``--q-max 0``): prepare(n, seed), GQSM from q = 0 to
  ``--q-max`` in steps of dq; CPU of the ``advance`` calls over ``moves_done`` (the
  rattler kernel is compiled before the clock starts). The events (q, contacts lost and
  gained, moves) of the two engines are compared: same counts, q within 1e-9 relative
  ("same"), and bit for bit ("bits": every event's q, box lengths L1, L2 after it (its
  strains) and pairs, and the SHA-256 of u at the end, equal in every run of both trees).
* **Stretch** (``--stretch-moves M``, 0: none): this engine runs prepare(stretch-n, seed)
  to ``--stretch-q-start`` once (not timed) and saves its checkpoint; each engine then
  restores it and runs the next increment for at least M moves (it stops at the first
  resumable point after M, every ``resume_every`` = 500 moves of a cascade). The default
  start is just before the cascade of 2249 moves at q = 0.0297 of the N = 4900 seed-0 run.
* **HiGHS anchor**: the prepared sample's linearised (ASD) LP, minimise g(q) . x subject
  to b + A x >= 0 with a box |x| <= 0.05 <d> on every unknown and the load of q = 0.2,
  solved from scratch by HiGHS's dual simplex (``linprog(method="highs-ds")``): CPU per
  simplex iteration. A move's CPU over it is the move's cost in simplex pivots.

Prints a table and writes the JSON given by ``--out``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import h5py

from benchmarks.common import ROOT, base_worktree, result_path, run_in_tree, sample, write_json

#: Relative difference of q below which two events count as the same.
Q_RTOL = 1e-9

#: What a child process runs: a loading run or a stretch, printing one JSON line.
CHILD = r"""
import hashlib, json, sys, time
import numpy as np
import granular
from granular.drivers.base import InFlight
from granular.drivers.gqsm import GQSMDriver
from granular.drivers.obstacles import Pusher
from granular.loading.biaxial import Biaxial
from granular.packing import Packing

job = json.loads(sys.argv[1])
# compile the rattler kernel before the clock starts (one overlapped pair of two discs)
Pusher(np.array([0.5, 0.5]), np.array([True, False]), np.array([0]), np.array([1])).push(
    np.array([1.0, 1.0, 1.5, 1.0, 3.0, 3.0]))
packing = Packing.load(job["packing"])
loading = Biaxial.on(packing)
driver = GQSMDriver()
driver.reset(packing, loading)
q0, dq, events, exact = 0.0, job["dq"], [], []
if job.get("checkpoint"):
    data = dict(np.load(job["checkpoint"]))
    driver.restore(data)
    q0 = float(data["q"])
m0, c0, stop = driver.moves_done, time.process_time(), False
for k in range(1, int(round((job["q_max"] - q0) / dq)) + 1):
    for item in driver.advance_resumable(q0 + k * dq):
        if isinstance(item, InFlight):
            stop = driver.moves_done - m0 >= job.get("moves", float("inf"))
            if stop:
                break
        else:
            events.append([item.q, len(item.lost), len(item.gained), item.iterations])
            exact.append([item.q, item.lengths.tolist(), item.lost.tolist(),
                          item.gained.tolist()])
    if stop or driver.moves_done - m0 >= job.get("moves", float("inf")):
        break
cpu = time.process_time() - c0
if job.get("save"):
    np.savez(job["save"], **driver.checkpoint())
print(json.dumps({"cpu_s": cpu, "moves": driver.moves_done - m0, "events": events,
                  "exact": exact, "u_sha256": hashlib.sha256(driver.u.tobytes()).hexdigest(),
                  "q": driver.q, "package": granular.__file__}))
"""


def run_child(tree: Path, job: dict) -> dict:
    """Run :data:`CHILD` on ``job`` with the package of ``tree``; its JSON result."""
    return run_in_tree(CHILD, tree, job)


def same_events(a: list, b: list) -> bool:
    """Same number of events, same counts, q within :data:`Q_RTOL` relative."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        if x[1:] != y[1:] or abs(x[0] - y[0]) > Q_RTOL * max(abs(y[0]), 1e-300):
            return False
    return True


def highs_per_iteration(n: int, seed: int, q: float = 0.2, box: float = 0.05) -> dict:
    """CPU ms per dual simplex iteration of HiGHS on the ASD LP of prepare(n, seed).

    The LP: minimise g(q) . x subject to -A x <= b and |x_k| <= box <d> (x the unknowns'
    displacements, A = G(u0), b the gaps at u0), from scratch.
    """
    from scipy.optimize import linprog

    from granular.drivers.asd import ASDDriver
    from granular.loading.biaxial import Biaxial

    packing = sample(n, seed)
    driver = ASDDriver(rattlers="frozen")
    driver.reset(packing, Biaxial.on(packing))
    lp = driver.problem
    half = box * packing.mean_diameter
    c0 = time.process_time()
    res = linprog(driver.grad(q), A_ub=-lp.a, b_ub=lp.b, bounds=(-half, half),
                  method="highs-ds")
    cpu = time.process_time() - c0
    print(f"HiGHS dual simplex, N = {n}: {int(res.nit)} iterations, "
          f"{1e3 * cpu / max(int(res.nit), 1):.3f} ms each", flush=True)
    return {"n": n, "rows": int(lp.a.shape[0]), "unknowns": int(lp.a.shape[1]),
            "iterations": int(res.nit), "cpu_s": cpu, "status": int(res.status),
            "ms_per_iteration": 1e3 * cpu / max(int(res.nit), 1)}


def alternate(trees: dict[str, Path], job: dict, repeats: int) -> dict[str, list[dict]]:
    """Each tree's results on ``job``, ``repeats`` times, base and this alternating."""
    runs: dict[str, list[dict]] = {name: [] for name in trees}
    for r in range(repeats):
        for name, tree in trees.items():
            res = run_child(tree, job)
            runs[name].append(res)
            print(f"  {job['label']} run {r + 1} {name}: {res['moves']} moves, "
                  f"{res['cpu_s']:.1f} CPU s", flush=True)
    return runs


def summary(label: str, runs: dict[str, list[dict]], highs: dict) -> dict:
    """CPU ms per move of each tree (best of its runs), their ratio, ratio to HiGHS."""
    row: dict = {"case": label}
    for name, rs in runs.items():
        row[f"{name}_ms_per_move"] = min(1e3 * r["cpu_s"] / max(r["moves"], 1) for r in rs)
        row[f"{name}_moves"] = rs[0]["moves"]
        row[f"{name}_pivots_per_move"] = row[f"{name}_ms_per_move"] / highs["ms_per_iteration"]
    row["speedup"] = row["base_ms_per_move"] / row["this_ms_per_move"]
    row["same_events"] = all(same_events(r["events"], runs["base"][0]["events"])
                             for rs in runs.values() for r in rs)
    # the same bits: every event's q, box lengths (its strains) and pairs (floats through
    # JSON's repr, which gives each double back exactly) and the final u
    first = runs["base"][0]
    row["identical_bits"] = all(r["exact"] == first["exact"] and r["u_sha256"] == first["u_sha256"]
                                for rs in runs.values() for r in rs)
    row["events"] = len(runs["this"][0]["events"])
    row["highs_ms_per_iteration"] = highs["ms_per_iteration"]
    return row


def print_table(rows: list[dict]) -> None:
    print(f"{'case':<28} {'moves':>6} {'base ms':>8} {'this ms':>8} {'ratio':>6} "
          f"{'HiGHS ms/it':>11} {'base piv':>8} {'this piv':>8} {'same':>5} {'bits':>5}")
    for r in rows:
        print(f"{r['case']:<28} {r['this_moves']:6d} {r['base_ms_per_move']:8.2f} "
              f"{r['this_ms_per_move']:8.2f} {r['speedup']:6.2f} "
              f"{r['highs_ms_per_iteration']:11.3f} {r['base_pivots_per_move']:8.1f} "
              f"{r['this_pivots_per_move']:8.1f} {str(r['same_events']):>5} "
              f"{str(r['identical_bits']):>5}")


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="fb26e2e")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q-max", type=float, default=0.1)
    ap.add_argument("--dq", type=float, default=1e-3)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--stretch-moves", type=int, default=0)
    ap.add_argument("--stretch-n", type=int, default=4900)
    ap.add_argument("--stretch-q-start", type=float, default=0.029)
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON file (default: benchmarks/results/gqsm_move_engine.json)")
    args = ap.parse_args(argv)
    with base_worktree(args.base) as base:
        rows = measure({"base": base, "this": ROOT}, args, base.parent)
    print_table(rows)
    write_json(args.out or result_path("gqsm_move_engine.json"),
               {"base": args.base, "rows": rows})
    return rows


def saved_sample(n: int, seed: int, folder: Path) -> str:
    """prepare(n, seed) by this tree, saved in ``folder`` for the children to load.

    The file is written in the packing schema's version 1 (a walled packing is version 2
    without its ``boundary`` attribute), which base commits from before the periodic
    cells (fb26e2e) read too.
    """
    path = folder / f"sample_N{n}_s{seed}.h5"
    if not path.exists():
        sample(n, seed).save(path)
        with h5py.File(path, "r+") as f:
            f.attrs["schema_version"] = 1
            del f.attrs["boundary"]
    return str(path)


def measure(trees: dict[str, Path], args: argparse.Namespace, tmp: Path) -> list[dict]:
    """The rows of the table: the loading run, and the stretch if asked for."""
    rows = []
    if args.q_max > 0:
        highs = highs_per_iteration(args.n, args.seed)
        label = f"N = {args.n} s{args.seed}, q 0 -> {args.q_max:g}"
        job = {"label": label, "n": args.n, "seed": args.seed, "q_max": args.q_max,
               "dq": args.dq, "packing": saved_sample(args.n, args.seed, tmp)}
        rows.append(summary(label, alternate(trees, job, args.repeats), highs))
    if args.stretch_moves > 0:
        n = args.stretch_n
        saved = str(tmp / "stretch.npz")
        packing = saved_sample(n, args.seed, tmp)
        run_child(trees["this"], {"n": n, "seed": args.seed, "q_max": args.stretch_q_start,
                                  "dq": args.dq, "save": saved, "packing": packing})
        highs_n = highs_per_iteration(n, args.seed)
        label = f"N = {n} s{args.seed}, {args.stretch_moves} moves from q {args.stretch_q_start:g}"
        job = {"label": label, "n": n, "seed": args.seed, "q_max": 1.0, "dq": args.dq,
               "checkpoint": saved, "moves": args.stretch_moves, "packing": packing}
        rows.append(summary(label, alternate(trees, job, args.repeats), highs_n))
    return rows


if __name__ == "__main__":
    main()
