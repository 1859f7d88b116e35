"""CPU of successive MD engines and ``prepare`` calls in one process, this tree against a base.

Kernels compile once per process per shape (docs/md.md): an engine made after another
of its shape was collected launches the kernels already compiled. For each tree (a
base commit, checked out in a temporary git worktree, and this one) a fresh child
process makes ``--engines`` engines of N = ``--side``^2 discs one after the other, each
running ``--steps`` steps of damped MD from the same state, then calls ``prepare(--n)``
``--prepares`` times; it reports the CPU seconds of each and a SHA-256 digest of each
engine's final state. The trees run in turn, each once first to fill Taichi's offline
kernel cache, so that both are measured with a warm cache.

Usage::

    .venv/bin/python -m benchmarks.md.engine_reuse --base main
    .venv/bin/python -m benchmarks.md.engine_reuse --base HEAD --engines 2 --prepares 0 --no-warm

Writes ``md_engine_reuse.json`` in the results folder (``benchmarks.common``).
"""

from __future__ import annotations

import argparse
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
from granular.kernels.md import MDEngine
from granular.prepare import prepare

job = json.loads(sys.argv[1])
side = job["side"]
rng = np.random.default_rng(0)
g = (np.arange(side) + 0.5) * 1.0
xx, yy = np.meshgrid(g, g)
pos = np.c_[xx.ravel(), yy.ravel()] + rng.uniform(-0.2, 0.2, (side * side, 2))
radii = rng.uniform(0.3, 0.5, side * side)
vel = rng.normal(0.0, 0.3, pos.shape)
box = np.array([side * 1.0, side * 1.0])
engines, digests, prepares = [], [], []
for _ in range(job["engines"]):
    c0 = time.process_time()
    eng = MDEngine(radii, pos, box, k_n=1e3, damping=0.3, forces=(4 * box[1], 4 * box[0]))
    eng.set_state(velocities=vel)
    eng.run(job["steps"])
    s = eng.state()
    engines.append(time.process_time() - c0)
    h = hashlib.sha256()
    for a in (s.positions, s.velocities, s.lengths, s.wall_velocities):
        h.update(np.ascontiguousarray(a).tobytes())
    digests.append(h.hexdigest())
    del eng
for _ in range(job["prepares"]):
    c0 = time.process_time()
    prepare(job["n"])
    prepares.append(time.process_time() - c0)
print(json.dumps({"engines": engines, "digests": digests, "prepares": prepares,
                  "package": granular.__file__}))
"""


def run_child(tree: Path, job: dict) -> dict:
    """Run :data:`CHILD` on ``job`` with the package of ``tree``; its JSON result."""
    return run_in_tree(CHILD, tree, job)


def measure(trees: dict[str, Path], job: dict, warm: bool = True) -> dict[str, dict]:
    """Each tree's child once to warm the kernel cache (if ``warm``), then once measured."""
    for tree in trees.values() if warm else ():
        run_child(tree, job)
    return {name: run_child(tree, job) for name, tree in trees.items()}


def print_table(results: dict[str, dict]) -> None:
    """CPU s of each engine and each prepare, per tree, and whether the bits agree."""
    print(f"{'tree':>6} {'engine CPU s (1st, 2nd, ...)':>36} {'prepare CPU s':>28}")
    for name, r in results.items():
        eng = " ".join(f"{t:.2f}" for t in r["engines"])
        prep = " ".join(f"{t:.2f}" for t in r["prepares"])
        print(f"{name:>6} {eng:>36} {prep:>28}")
    digests = {d for r in results.values() for d in r["digests"]}
    print(f"same final state in every engine of both trees: {len(digests) == 1}")


def main(argv: list[str] | None = None) -> dict[str, dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="main", help="commit to compare with (default main)")
    ap.add_argument("--side", type=int, default=7, help="engines of side^2 discs")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--engines", type=int, default=3)
    ap.add_argument("--n", type=int, default=64, help="discs of each prepare")
    ap.add_argument("--prepares", type=int, default=3)
    ap.add_argument("--no-warm", action="store_true",
                    help="measure the first run of each tree (the cache as it is)")
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON file (default: benchmarks/results/md_engine_reuse.json)")
    args = ap.parse_args(argv)
    job = {"side": args.side, "steps": args.steps, "engines": args.engines, "n": args.n,
           "prepares": args.prepares}
    with base_worktree(args.base) as base:
        results = measure({"base": base, "this": ROOT}, job, warm=not args.no_warm)
    print_table(results)
    write_json(args.out or result_path("md_engine_reuse.json"),
               {"command": command("benchmarks.md.engine_reuse", argv), "base": args.base,
                "job": job, "machine": machine(), "results": results})
    return results


if __name__ == "__main__":
    main()
