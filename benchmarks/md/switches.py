"""The MD engine's run-time switches against the same kernels with the feature compiled out.

Usage: python -m benchmarks.md.switches [--n 4900] [--steps 2000] [--repeats 3]
       [--rounds 2] [--out benchmarks/results/md_switches.json]

The dashpot of the contact law (``damping``) and the mobility of walls 1 and 2
(``walls_mobile``: stress control when mobile, held or driven for strain control) are
fields of the engine, read by the kernels at run time: the MD driver and the relaxations
change them during a run (``set_damping``, ``set_walls_mobile``). This benchmark asks what
a run that does not use them pays for that: it checks out this commit (HEAD) twice in
temporary git worktrees, patches one so that the dashpot and the walls' kicks are
compiled out (``ti.static(False)`` in place of their run-time tests, :data:`PATCHES`),
and times the serial kernel in both, in child processes, alternating, on the workload of
``benchmarks.md.throughput`` (phi = 0.8, k_n = 1e5, no damping, walls held: a run that
uses neither feature). The two must end in the same state bit for bit (a patch that
changed the physics would show there). Prints particle-steps per second of both and
their ratio, and writes the JSON given by ``--out``.
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import base_worktree, command, machine, result_path, run_in_tree, write_json

#: Per switch, (file, run-time test, its compiled-out form) of each place it is tested.
PATCHES = {
    "dashpot": [("granular/kernels/md/forces.py", "        if zeta > 0.0:\n",
                 "        if ti.static(False):   # dashpot compiled out\n"),
                ("granular/kernels/md/forces.py", "        if gamma > 0.0:\n",
                 "        if ti.static(False):   # dashpot compiled out\n")],
    "wall kicks": [("granular/kernels/md/verlet.py", "        if mob & 1:\n",
                    "        if ti.static(False):   # wall kick compiled out\n"),
                   ("granular/kernels/md/verlet.py", "        if mob & 2:\n",
                    "        if ti.static(False):   # wall kick compiled out\n")],
}

#: What a child process runs: the serial engine on the saved workload, timed.
CHILD = r"""
import json, sys, time
import numpy as np
import granular
from granular import kernels
from granular.kernels.md import MDEngine

job = json.loads(sys.argv[1])
kernels.init("cpu", threads=1)
data = np.load(job["workload"])
eng = MDEngine(data["radii"], data["positions"], data["lengths"], k_n=1e5,
               dt=float(data["dt"]), skin=float(data["skin"]), damping=0.0,
               walls_mobile=False, threads=1)
eng.set_state(velocities=data["velocities"])
eng.run(100)
times = []
for _ in range(job["repeats"]):
    t0 = time.process_time()   # CPU of the one thread: less hit by other load than wall time
    eng.run(job["steps"])
    times.append(time.process_time() - t0)
x = eng.state().positions
print(json.dumps({"package": granular.__file__, "best_s": min(times),
                  "digest": x.tobytes().hex()[:64] + str(float(np.sum(x)))}))
"""


def patch_tree(tree: Path, switches: list[str]) -> None:
    """Compile ``switches`` (keys of :data:`PATCHES`) out of the package in ``tree``;
    RuntimeError naming a run-time test that is no longer in its file (update PATCHES
    with the kernels)."""
    for rel, old, new in (p for name in switches for p in PATCHES[name]):
        path = tree / rel
        text = path.read_text()
        if old not in text:
            raise RuntimeError(f"{rel} no longer holds {old.strip()!r}: update PATCHES")
        path.write_text(text.replace(old, new))


#: The kernels timed: label -> the switches compiled out of HEAD.
VARIANTS = {"switches": [], "dashpot out": ["dashpot"], "wall kicks out": ["wall kicks"],
            "both out": ["dashpot", "wall kicks"]}


@contextlib.contextmanager
def trees(labels: list[str]) -> Iterator[dict[str, Path]]:
    """A temporary worktree of HEAD per variant of ``labels`` (:data:`VARIANTS`), patched
    as it says."""
    with contextlib.ExitStack() as stack:
        out = {}
        for label in labels:
            switches = VARIANTS[label]
            out[label] = stack.enter_context(base_worktree("HEAD"))
            patch_tree(out[label], switches)
        yield out


def save_workload(n: int, seed: int, path: Path) -> None:
    """Save the workload of ``benchmarks.md.throughput`` (n discs, rms velocity 0.3) to path."""
    from benchmarks.md.throughput import workload

    radii, pos, lengths, vel, dt, skin = workload(n, seed, 0.3)
    np.savez(path, radii=radii, positions=pos, lengths=lengths, velocities=vel, dt=dt,
             skin=skin)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4900)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per child; the best counts")
    ap.add_argument("--rounds", type=int, default=2, help="children per tree, alternating")
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS)[1:],
                    default=list(VARIANTS)[1:], help="the kernels timed beside 'switches'")
    ap.add_argument("--out", default=str(result_path("md_switches.json")))
    args = ap.parse_args(argv)
    best: dict[str, float] = {}
    digests: set[str] = set()
    with tempfile.TemporaryDirectory() as tmp, trees(["switches", *args.variants]) as paths:
        path = Path(tmp) / "workload.npz"
        save_workload(args.n, args.seed, path)
        job = {"workload": str(path), "steps": args.steps, "repeats": args.repeats}
        for _ in range(args.rounds):
            for label, tree in paths.items():
                res = run_in_tree(CHILD, tree, job)
                best[label] = min(best.get(label, np.inf), res["best_s"])
                digests.add(res["digest"])
    same = len(digests) == 1
    rows = [{"kernel": label, "particle_steps_per_s": args.n * args.steps / best[label],
             "time_over_switches": best[label] / best["switches"]} for label in best]
    print(f"N = {args.n}, {args.steps} steps, serial kernel, best of {args.repeats} x "
          f"{args.rounds}; same final state in every variant: {same}")
    print(f"{'kernel':>15} {'particle-steps/s':>17} {'time / switches':>16}")
    for r in rows:
        print(f"{r['kernel']:>15} {r['particle_steps_per_s']:17.4g} "
              f"{r['time_over_switches']:16.3f}")
    data = {"command": command("benchmarks.md.switches", argv), "machine": machine(),
            "n": args.n, "steps": args.steps, "rows": rows, "same_state": same}
    write_json(args.out, data)
    return data


if __name__ == "__main__":
    main()
