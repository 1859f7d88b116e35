"""ASD with rattlers placed after each pivot (the default) against rattlers frozen at u0:
the CPU of a run and whether the increments are the same.

Usage: python -m benchmarks.asd.rattler_modes [--sizes 1024 1936] [--seed 0]
       [--q-max 0.2] [--dq 1e-3]

Each size: prepare one sample (not timed), then run the ASD through BiaxialEnv from
q = 0 to q_max in steps of dq, once with ``rattlers="place"`` and once with
``rattlers="frozen"``, timing each run (CPU and wall, reset included). Rattlers are not
rows of the ASD's LP (docs/asd.md), so both runs must give the same events (q, d eps11,
d eps22) and the same eps22 after every step, bit for bit; the table says whether they
do. Prints a table and writes benchmarks/results/asd_rattler_modes.json; the ratio of
the CPU is the figure that ``granular reproduce --driver asd --option rattlers=frozen``
relies on (docs/results.md).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks.common import command, machine, result_path, sample, steps, write_json
from granular.env import BiaxialEnv

MODES = ("place", "frozen")


def run(packing, mode: str, q_max: float, dq: float) -> dict:
    """One ASD run in ``mode``: its events, eps22 after each step, CPU and wall time."""
    t0, c0 = time.perf_counter(), time.process_time()
    env = BiaxialEnv(packing, driver="asd", driver_options={"rattlers": mode},
                     max_dq=max(dq, q_max))
    env.reset()
    events, eps22, failure = [], [], None
    for target in steps(q_max, dq):
        obs, _, terminated, _, info = env.step(target - env.q)
        events += [(e.q, e.deps11, e.deps22) for e in info["events"]]
        if terminated:
            failure = str(info.get("failure"))
            break
        eps22.append(float(obs["eps22"]))
    env.close()
    return {"events": np.array(events), "eps22": np.array(eps22), "failure": failure,
            "cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - t0}


def measure(n: int, seed: int, q_max: float, dq: float) -> dict:
    """Both modes on prepare(n, seed); the row of the table."""
    packing = sample(n, seed)
    runs = {mode: run(packing, mode, q_max, dq) for mode in MODES}
    p, f = runs["place"], runs["frozen"]
    same = (p["failure"] is None and f["failure"] is None
            and np.array_equal(p["events"], f["events"]) and np.array_equal(p["eps22"], f["eps22"]))
    return {"n": n, "seed": seed, "q_max": q_max, "dq": dq, "events": int(len(f["events"])),
            "same_increments": bool(same),
            **{f"{m}_{k}": runs[m][k] for m in MODES for k in ("cpu_s", "wall_s", "failure")},
            "cpu_ratio": p["cpu_s"] / f["cpu_s"] if f["cpu_s"] > 0 else float("nan")}


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024, 1936])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q-max", type=float, default=0.2)
    ap.add_argument("--dq", type=float, default=1e-3)
    args = ap.parse_args(argv)
    rows = [measure(n, args.seed, args.q_max, args.dq) for n in args.sizes]
    print(f"{'N':>6} {'seed':>4} {'events':>7} {'place CPU s':>11} {'frozen CPU s':>12} "
          f"{'ratio':>6}  same increments")
    for r in rows:
        print(f"{r['n']:>6} {r['seed']:>4} {r['events']:>7} {r['place_cpu_s']:>11.2f} "
              f"{r['frozen_cpu_s']:>12.2f} {r['cpu_ratio']:>6.1f}  {r['same_increments']}")
    write_json(result_path("asd_rattler_modes.json"),
               {"rows": rows, "machine": machine(),
                "command": command("benchmarks.asd.rattler_modes", argv)})
    return rows


if __name__ == "__main__":
    main()
