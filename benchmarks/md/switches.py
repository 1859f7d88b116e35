"""What the MD engine's compiled-out features save a run that does not use them.

Usage: python -m benchmarks.md.switches [--base main] [--n 1024 4900] [--steps 1000]
       [--rounds 3] [--alternations 3]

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

All three must end in the same state bit for bit (compiling a feature out changes no
result of a run that does not use it). Prints the table and writes ``md_switches.json``
in the results folder.
"""

from __future__ import annotations

import argparse
import tempfile
import time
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
from benchmarks.md.against_base import CHILD, save_scenes

#: Engine options of this tree's variants (the base takes none: it has no such options).
VARIANTS = {"in": {"dashpot": True, "wall_kicks": True}, "out": {}}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="main", help="the commit to compare against")
    ap.add_argument("--n", type=int, nargs="+", default=[1024, 4900])
    ap.add_argument("--steps", type=int, default=1000, help="steps per timed run")
    ap.add_argument("--rounds", type=int, default=3, help="timed runs per child")
    ap.add_argument("--alternations", type=int, default=3, help="turns of the three engines")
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
    rows = []
    print(f"{'N':>6} {'base us/step':>13} {'in us/step':>11} {'out us/step':>12} "
          f"{'out/base':>9} {'out/in':>7} {'same bits':>10}")
    for n in map(str, args.n):
        best = {k: min(r[n]["cpu_per_step"] for r in v) for k, v in runs.items()}
        same = len({r[n]["digest"] for v in runs.values() for r in v}) == 1
        rows.append({"n": int(n), **{f"{k}_cpu_per_step": v for k, v in best.items()},
                     "out_over_base": best["out"] / best["base"],
                     "out_over_in": best["out"] / best["in"], "same_bits": same})
        print(f"{n:>6} {1e6 * best['base']:>13.1f} {1e6 * best['in']:>11.1f} "
              f"{1e6 * best['out']:>12.1f} {best['out'] / best['base']:>9.3f} "
              f"{best['out'] / best['in']:>7.3f} {str(same):>10}")
    out = {"command": command("benchmarks.md.switches", argv), "machine": machine(),
           "date": time.strftime("%Y-%m-%d %H:%M:%S"), "base": args.base, "rows": rows,
           "runs": runs}
    print(f"wrote {write_json(result_path('md_switches.json'), out)}")
    return out


if __name__ == "__main__":
    main()
