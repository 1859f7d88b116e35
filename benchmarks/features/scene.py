"""What a run pays for the features of a scene it does not use.

Usage: python -m benchmarks.features.scene [--n 256] [--seed 0] [--q-max 0.05]
       [--repeats 3] [--out benchmarks/results/scene_features.json]

Two measurements on prepare(n, seed) (walls), GQSM and ASD from q = 0 to ``--q-max`` in
steps of 1e-3 through :class:`~granular.env.BiaxialEnv`:

* **Observers.** The same run with nothing attached, with the event log alone, and with
  the event log and every registered analyser (``increments``, ``fixed_increments``):
  CPU per step of each and its ratio to the bare run, the three alternating
  ``--repeats`` times (the best of each is kept). What an observer costs when it is
  attached is its own work; what it costs when it is not should be nothing.
* **Unknowns.** The unknowns each rigid driver solves for, against the 2N + 2 of every
  disc and wall: only the backbone discs (not rattlers) and the two mobile walls; and,
  for GQSM, how often its rattler pushes run: the path steps of the run against the
  launches of the rattler kernel (``RattlerSweeps.push``) and the joint pushes. A
  rattler costs only when the network runs into it.

The MD kernels' compile-time choices (walls or a periodic cell, one thread or a team)
are measured by ``benchmarks.md.periodic`` and ``benchmarks.md.default_engine``.
Prints two tables and writes the JSON given by ``--out``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import command, machine, result_path, sample, write_json
from benchmarks.gqsm.move_stages import timed

#: The observer sets of the first table, by label.
OBSERVERS = ("none", "event log", "event log + analysers")


def observers_of(label: str, folder: Path) -> list[Any]:
    """Fresh observers of the set ``label`` (:data:`OBSERVERS`); logs go into ``folder``."""
    from granular import analysis
    from granular.io.eventlog import EventLog

    if label == "none":
        return []
    log = EventLog(folder / f"{time.monotonic_ns()}.h5", overwrite=True)
    if label == "event log":
        return [log]
    return [log, *(analysis.get(name)() for name in analysis.available()
                   if name != "eventlog")]


def timed_run(packing: Any, driver: str, observers: list[Any], q_max: float,
              dq: float = 1e-3) -> tuple[float, int, int]:
    """(CPU s, steps, events) of ``driver`` on ``packing`` from 0 to ``q_max`` in steps of
    dq, in a BiaxialEnv with ``observers`` attached (reset not timed)."""
    from granular.env import BiaxialEnv, steps_to

    env = BiaxialEnv(packing, driver=driver, analysers=observers)
    env.reset()
    steps = steps_to(q_max, dq)
    c0 = time.process_time()
    for _ in range(steps):
        *_, terminated, _, _ = env.step(np.array([dq]))
        if terminated:
            break
    cpu = time.process_time() - c0
    env.close()
    return cpu, steps, env.n_events


def observer_table(packing: Any, q_max: float, repeats: int) -> list[dict[str, Any]]:
    """The rows of the observers table: per driver and observer set, the best CPU per
    step over ``repeats`` alternating runs and its ratio to the bare run."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for driver in ("gqsm", "asd"):
            timed_run(packing, driver, [], min(q_max, 2e-3))   # compile and warm up
            best: dict[str, float] = {}
            for _ in range(repeats):
                for label in OBSERVERS:
                    cpu, steps, events = timed_run(packing, driver,
                                                   observers_of(label, Path(tmp)), q_max)
                    best[label] = min(best.get(label, np.inf), cpu / steps)
            for label in OBSERVERS:
                rows.append({"driver": driver, "observers": label, "events": events,
                             "ms_per_step": 1e3 * best[label],
                             "ratio": best[label] / best["none"]})
    return rows


def unknowns_table(packing: Any, q_max: float) -> dict[str, Any]:
    """Unknowns of GQSM and ASD on ``packing`` against 2N + 2, and the rattler pushes of
    a GQSM run to ``q_max`` against its path steps."""
    from granular.drivers import obstacles
    from granular.drivers.asd import ASDDriver
    from granular.drivers.gqsm import GQSMDriver
    from granular.env import BiaxialEnv, steps_to
    from granular.kernels import obstacles as kernel
    from granular.loading.biaxial import Biaxial

    n = packing.n
    out: dict[str, Any] = {"n": n, "all_unknowns": 2 * n + 2}
    for name, cls in (("gqsm", GQSMDriver), ("asd", ASDDriver)):
        drv = cls()
        drv.reset(packing, Biaxial.on(packing))
        out[f"{name}_unknowns"] = int(len(drv.dofs))
    gq = GQSMDriver()
    gq.reset(packing, Biaxial.on(packing))
    out["rattlers"] = int(gq.rattler.sum())
    env = BiaxialEnv(packing, driver=gq)
    env.reset()
    path_steps = moves = 0
    with timed([(kernel.RattlerSweeps, "push", "sweeps"),
                (obstacles, "joint_clear", "joint")]) as (_, counts):
        for _ in range(steps_to(q_max, 1e-3)):
            *_, info = env.step(np.array([1e-3]))
            for ev in info["events"]:
                path_steps += int(ev.diagnostics.get("path_steps", 0))
                moves += int(ev.iterations)
    out.update(moves=moves, path_steps=path_steps, sweep_launches=counts["sweeps"],
               joint_pushes=counts["joint"])
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q-max", type=float, default=0.05)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(result_path("scene_features.json")))
    args = ap.parse_args(argv)
    packing = sample(args.n, args.seed)
    rows = observer_table(packing, args.q_max, args.repeats)
    print(f"observers: N = {args.n} seed {args.seed}, q 0 -> {args.q_max} in steps of 1e-3, "
          f"best of {args.repeats}")
    print(f"{'driver':>6} {'observers':>22} {'events':>6} {'ms/step':>8} {'ratio':>6}")
    for r in rows:
        print(f"{r['driver']:>6} {r['observers']:>22} {r['events']:>6} "
              f"{r['ms_per_step']:8.3f} {r['ratio']:6.3f}")
    unk = unknowns_table(packing, args.q_max)
    print(f"\nunknowns: N = {unk['n']}, {unk['rattlers']} rattlers; every disc and wall "
          f"{unk['all_unknowns']}, GQSM {unk['gqsm_unknowns']}, ASD {unk['asd_unknowns']}")
    print(f"GQSM to q = {args.q_max}: {unk['moves']} moves, {unk['path_steps']} path steps, "
          f"{unk['sweep_launches']} rattler kernel launches, {unk['joint_pushes']} joint pushes")
    data = {"command": command("benchmarks.features.scene", argv), "machine": machine(),
            "observers": rows, "unknowns": unk}
    write_json(args.out, data)
    return data


if __name__ == "__main__":
    main()
