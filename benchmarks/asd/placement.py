"""CPU of the ASD's rattler placement on a jammed stretch, this tree against a base commit.

Usage: python -m benchmarks.asd.placement [--n 4900] [--seed 0] [--q-from 0.178]
       [--q-to 0.18] [--sample PATH] [--base COMMIT]

The placement (``rattlers="place"``) is a function of the network's displacement alone
and never enters the LP (docs/asd.md), so the network's path is that of
``rattlers="frozen"``, which is cheap: each tree (this one and, with ``--base``, the
commit checked out in a temporary git worktree) runs the frozen ASD on the sample from
q = 0 to ``--q-from`` in steps of 1e-3 untimed (and one placement there, which compiles
the Taichi sweeps), then on to ``--q-to`` placing the
rattlers after every pivot as the default does (``ASDDriver._placed_rattlers`` of the
pivot's displacement), and times the placements alone (``time.process_time``). Every
placement (the rattlers' displacements, the deepest overlap and the number jammed) goes
into a SHA-256 digest, which must agree between the trees. ``--sample``: a saved
packing (e.g. ``results/tradeoff/samples/N4900-s0.h5``, the trade study's), else
prepare(n, seed). Prints a table and writes ``asd_placement.json``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from benchmarks.common import (
    ROOT,
    base_worktree,
    command,
    machine,
    result_path,
    run_in_tree,
    write_json,
)

CHILD = r"""
import hashlib, json, sys, time
import numpy as np
import granular
from granular.drivers.asd import ASDDriver
from granular.loading.biaxial import Biaxial
from granular.packing import Packing

job = json.loads(sys.argv[1])
packing = Packing.load(job["sample"])
driver = ASDDriver(rattlers="frozen")
driver.reset(packing, Biaxial.on(packing))
steps = np.arange(1, int(round(job["q_from"] / 1e-3)) + 1) * 1e-3
for q in steps:
    list(driver.advance(float(q)))
driver._placed_rattlers(driver.x)  # untimed: compiles the Taichi sweeps
digest, cpu, pivots, jammed = hashlib.sha256(), 0.0, 0, 0
pivot = driver._pivot

def placed_pivot(*args, **kwargs):
    global cpu, pivots, jammed
    event = pivot(*args, **kwargs)
    c0 = time.process_time()
    du, depth, n_jammed = driver._placed_rattlers(driver.x)
    cpu += time.process_time() - c0
    pivots += 1
    jammed = max(jammed, n_jammed)
    digest.update(np.ascontiguousarray(du).tobytes())
    digest.update(np.float64(depth).tobytes() + np.int64(n_jammed).tobytes())
    return event

driver._pivot = placed_pivot
q = job["q_from"]
while q < job["q_to"] - 1e-12:
    q = min(q + 1e-3, job["q_to"])
    list(driver.advance(float(q)))
print(json.dumps({"package": granular.__file__, "cpu_s": cpu, "pivots": pivots,
                  "jammed": jammed, "digest": digest.hexdigest()}))
"""


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4900)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q-from", type=float, default=0.178)
    ap.add_argument("--q-to", type=float, default=0.18)
    ap.add_argument("--sample", default=None, help="a saved packing (default: prepare)")
    ap.add_argument("--base", default=None, help="a commit to compare against")
    args = ap.parse_args(argv)
    job = {"q_from": args.q_from, "q_to": args.q_to}
    with tempfile.TemporaryDirectory() as tmp:
        if args.sample is None:
            from granular.prepare import prepare

            job["sample"] = str(Path(tmp) / "sample.h5")
            prepare(args.n, seed=args.seed).save(job["sample"])
        else:
            job["sample"] = str(Path(args.sample).resolve())
        rows = []
        if args.base is not None:
            with base_worktree(args.base) as base:
                rows.append({"tree": args.base, **run_in_tree(CHILD, base, job)})
        rows.append({"tree": "this tree", **run_in_tree(CHILD, ROOT, job)})
    job["sample"] = args.sample   # as given (None: prepared), no machine's path
    print(f"N = {args.n} seed {args.seed}, q {args.q_from:g} -> {args.q_to:g}, rattlers placed "
          "after each pivot of the frozen path")
    print(f"{'tree':>12} {'pivots':>7} {'jammed':>7} {'CPU s':>8} {'ms/pivot':>9}  digest")
    for r in rows:
        print(f"{r['tree']:>12} {r['pivots']:>7} {r['jammed']:>7} {r['cpu_s']:>8.2f} "
              f"{1e3 * r['cpu_s'] / max(r['pivots'], 1):>9.2f}  {r['digest'][:16]}")
    if len(rows) == 2:
        same = rows[0]["digest"] == rows[1]["digest"]
        print(f"ratio {rows[0]['cpu_s'] / rows[1]['cpu_s']:.2f}; the same placements: {same}")
    write_json(result_path("asd_placement.json"),
               {"rows": rows, "n": args.n, "seed": args.seed, "job": job, "machine": machine(),
                "command": command("benchmarks.asd.placement", argv)})
    return rows


if __name__ == "__main__":
    main()
