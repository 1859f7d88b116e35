"""CPU seconds per MD step of this tree against a base commit, the trees alternating.

The workload of :mod:`benchmarks.md.throughput` (the dense packing of
:func:`benchmarks.md.lammps_ref.dense_configuration`, k_n = 1e5, walls held, no damping,
random velocities of rms 0.3, seed 0) on the one-thread kernel (``threads=1``): for
each tree (a base commit, checked out in a temporary git worktree, and this one) a fresh
child process runs 100 untimed steps (compilation included), then ``--rounds`` timed
runs of ``--steps`` steps, the state carrying on, and keeps the fewest CPU seconds
(``time.process_time``, which the machine's other work moves less than wall time).
The trees take turns ``--alternations`` times; the fewest CPU seconds of each tree
count, and the SHA-256 digests of the final states must agree. A job's ``engine``
entry, if any, adds options to the child's engine (:mod:`benchmarks.md.switches` uses it).

Usage::

    .venv/bin/python -m benchmarks.md.against_base --base main
    .venv/bin/python -m benchmarks.md.against_base --base main --n 4900 --alternations 1

Prints the table and writes ``md_against_base.json`` in the results folder.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import (
    ROOT,
    base_worktree,
    command,
    machine,
    result_path,
    run_in_tree,
    write_json,
)
from benchmarks.md.lammps_ref import dense_configuration

CHILD = r"""
import hashlib, json, sys, time
import numpy as np
import granular
from granular.kernels.md import MDEngine

job = json.loads(sys.argv[1])
out = {"package": granular.__file__, "runs": {}}
for n in job["n"]:
    d = np.load(job["scenes"][str(n)])
    eng = MDEngine(d["radii"], d["positions"], d["lengths"], k_n=1e5, walls_mobile=False,
                   threads=1, **job.get("engine", {}))
    eng.set_state(velocities=np.random.default_rng(0).normal(0.0, 0.3, (n, 2)))
    eng.run(100)
    cpu = []
    for _ in range(job["rounds"]):
        c0 = time.process_time()
        eng.run(job["steps"])
        cpu.append(time.process_time() - c0)
    s = eng.state()
    h = hashlib.sha256()
    for a in (s.positions, s.velocities, s.lengths, s.wall_velocities):
        h.update(np.ascontiguousarray(a).tobytes())
    out["runs"][str(n)] = {"cpu_per_step": min(cpu) / job["steps"], "cpu": cpu,
                           "digest": h.hexdigest()}
print(json.dumps(out))
"""


def save_scenes(sizes: list[int], folder: Path) -> dict[str, str]:
    """Write the dense configuration of each N of ``sizes`` (seed 0) to ``folder``; the
    paths by str(N), as :data:`CHILD`'s job takes them."""
    scenes = {}
    for n in sizes:
        radii, positions, lengths = dense_configuration(n, seed=0)
        scenes[str(n)] = str(folder / f"scene_{n}.npz")
        np.savez(scenes[str(n)], radii=radii, positions=positions, lengths=lengths)
    return scenes


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="main", help="the commit to compare against")
    ap.add_argument("--n", type=int, nargs="+", default=[4900, 20000])
    ap.add_argument("--steps", type=int, default=1000, help="steps per timed run")
    ap.add_argument("--rounds", type=int, default=5, help="timed runs per child")
    ap.add_argument("--alternations", type=int, default=3, help="turns of the two trees")
    args = ap.parse_args(argv)
    runs: dict[str, list] = {"base": [], "this": []}
    with tempfile.TemporaryDirectory(prefix="md_against_base_") as tmp, \
            base_worktree(args.base) as base:
        scenes = save_scenes(args.n, Path(tmp))
        job = {"n": args.n, "steps": args.steps, "rounds": args.rounds, "scenes": scenes}
        for turn in range(args.alternations):
            for name, tree in (("base", base), ("this", ROOT)):
                runs[name].append(run_in_tree(CHILD, tree, job)["runs"])
                print(f"turn {turn + 1}: {name} done", flush=True)
    rows = []
    print(f"{'N':>6} {'base us/step':>13} {'this us/step':>13} {'speed this/base':>16} "
          f"{'same bits':>10}")
    for n in map(str, args.n):
        best = {k: min(r[n]["cpu_per_step"] for r in v) for k, v in runs.items()}
        same = len({r[n]["digest"] for v in runs.values() for r in v}) == 1
        rows.append({"n": int(n), "base_cpu_per_step": best["base"],
                     "this_cpu_per_step": best["this"],
                     "speed_ratio": best["base"] / best["this"], "same_bits": same})
        print(f"{n:>6} {1e6 * best['base']:>13.1f} {1e6 * best['this']:>13.1f} "
              f"{best['base'] / best['this']:>16.3f} {str(same):>10}")
    out = {"command": command("benchmarks.md.against_base", argv), "machine": machine(),
           "date": time.strftime("%Y-%m-%d %H:%M:%S"), "base": args.base, "rows": rows,
           "runs": runs}
    print(f"wrote {write_json(result_path('md_against_base.json'), out)}")
    return out


if __name__ == "__main__":
    main()
