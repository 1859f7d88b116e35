"""What the MD engine's compiled-out features save a run that does not use them.

Usage: python -m benchmarks.md.switches [--base main] [--n 1024 4900] [--steps 1000]
       [--rounds 3] [--alternations 3] [--pairs 20]

An engine compiles the dashpot in only when it starts with damping > 0, and the kicks of
walls 1 and 2 only when a wall starts mobile (``dashpot=True``, ``wall_kicks=True`` ask
for them). The run of :mod:`benchmarks.md.against_base` (the dense packing, k_n = 1e5,
no damping, walls held, one thread) is such a run. It is timed with three engines, each
in a fresh child process of :data:`benchmarks.md.against_base.CHILD`, alternating, CPU
time, the fewest seconds of each kept:

* ``base``: the engine of a base commit (``--base``, a temporary git worktree), whose
  kernels test the damping and the walls' mobility at run time;
* ``in``: this tree's engine with both features compiled in (the run-time tests, as an
  engine that will damp or free its walls later has them);
* ``out``: this tree's engine as the run builds it, both compiled out.

Then one child times ``in`` and ``out`` side by side (:data:`PAIRED`): ``--pairs``
turns of ``--steps`` steps each, the median of the per-turn ratios out / in kept, a
figure that the machine's other work moves less than the fewest seconds of separate
children. All must end in the same state bit for bit (compiling a feature out changes no
result of a run that does not use it). Prints the table and writes ``md_switches.json``
in the results folder.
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
from benchmarks.md.against_base import CHILD, save_scenes

#: Engine options of this tree's variants (the base takes none: it has no such options).
VARIANTS = {"in": {"dashpot": True, "wall_kicks": True}, "out": {}}

#: The paired timing: both variants' engines in one child, on the scene and start of
#: :data:`~benchmarks.md.against_base.CHILD`, taking turns at every run of ``steps``
#: steps (the order swapped each pair), so that both meet the same load.
PAIRED = r"""
import hashlib, json, sys, time
import numpy as np
import granular
from granular.kernels.md import MDEngine

job = json.loads(sys.argv[1])
out = {"package": granular.__file__, "runs": {}}
for n in job["n"]:
    d = np.load(job["scenes"][str(n)])
    engines = {}
    for name, options in job["variants"].items():
        eng = MDEngine(d["radii"], d["positions"], d["lengths"], k_n=1e5,
                       walls_mobile=False, threads=1, **options)
        eng.set_state(velocities=np.random.default_rng(0).normal(0.0, 0.3, (n, 2)))
        eng.run(100)
        engines[name] = eng
    cpu = {name: [] for name in engines}
    for k in range(job["pairs"]):
        for name in (list(engines) if k % 2 == 0 else list(engines)[::-1]):
            c0 = time.process_time()
            engines[name].run(job["steps"])
            cpu[name].append(time.process_time() - c0)
    digests = {}
    for name, eng in engines.items():
        s = eng.state()
        h = hashlib.sha256()
        for a in (s.positions, s.velocities, s.lengths, s.wall_velocities):
            h.update(np.ascontiguousarray(a).tobytes())
        digests[name] = h.hexdigest()
    out["runs"][str(n)] = {"cpu": cpu, "digests": digests}
print(json.dumps(out))
"""


def paired_ratio(run: dict) -> float:
    """Median over the pairs of a :data:`PAIRED` run of CPU out / CPU in."""
    return float(np.median(np.array(run["cpu"]["out"]) / np.array(run["cpu"]["in"])))


def row(runs: dict[str, list], paired: dict, n: int) -> dict:
    """The table's row of N = ``n``: from the children's ``runs`` by engine, the fewest
    CPU seconds per step of each engine and their ratios; from the ``paired`` run, the
    median ratio out / in (:func:`paired_ratio`); and whether the two variants ended in
    the same bits in the paired run and every engine in the same bits in the others."""
    key = str(n)
    best = {k: min(r[key]["cpu_per_step"] for r in v) for k, v in runs.items()}
    same = (len({r[key]["digest"] for v in runs.values() for r in v}) == 1
            and len(set(paired["digests"].values())) == 1)
    return {"n": n, **{f"{k}_cpu_per_step": v for k, v in best.items()},
            "out_over_base": best["out"] / best["base"], "out_over_in": best["out"] / best["in"],
            "paired_out_over_in": paired_ratio(paired), "same_bits": same}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="main", help="the commit to compare against")
    ap.add_argument("--n", type=int, nargs="+", default=[1024, 4900])
    ap.add_argument("--steps", type=int, default=1000, help="steps per timed run")
    ap.add_argument("--rounds", type=int, default=3, help="timed runs per child")
    ap.add_argument("--alternations", type=int, default=3, help="turns of the three engines")
    ap.add_argument("--pairs", type=int, default=20, help="turns of in and out in the paired "
                    "child")
    args = ap.parse_args(argv)
    runs: dict[str, list] = {"base": [], **{k: [] for k in VARIANTS}}
    with tempfile.TemporaryDirectory(prefix="md_switches_") as tmp, \
            base_worktree(args.base) as base:
        job = {"n": args.n, "steps": args.steps, "rounds": args.rounds,
               "scenes": save_scenes(args.n, Path(tmp))}
        for turn in range(args.alternations):
            runs["base"].append(run_in_tree(CHILD, base, job)["runs"])
            for name, options in VARIANTS.items():
                runs[name].append(run_in_tree(CHILD, ROOT, {**job, "engine": options})["runs"])
            print(f"turn {turn + 1} done", flush=True)
        paired = run_in_tree(PAIRED, ROOT, {**job, "variants": VARIANTS,
                                             "pairs": args.pairs})["runs"]
    rows = [row(runs, paired[str(n)], n) for n in args.n]
    print(f"{'N':>6} {'base us/step':>13} {'in us/step':>11} {'out us/step':>12} "
          f"{'out/base':>9} {'out/in':>7} {'paired out/in':>14} {'same bits':>10}")
    for r in rows:
        print(f"{r['n']:>6} {1e6 * r['base_cpu_per_step']:>13.1f} "
              f"{1e6 * r['in_cpu_per_step']:>11.1f} {1e6 * r['out_cpu_per_step']:>12.1f} "
              f"{r['out_over_base']:>9.3f} {r['out_over_in']:>7.3f} "
              f"{r['paired_out_over_in']:>14.3f} {str(r['same_bits']):>10}")
    out = {"command": command("benchmarks.md.switches", argv), "machine": machine(),
           "date": time.strftime("%Y-%m-%d %H:%M:%S"), "base": args.base, "rows": rows,
           "runs": runs, "paired": paired}
    print(f"wrote {write_json(result_path('md_switches.json'), out)}")
    return out


if __name__ == "__main__":
    main()
