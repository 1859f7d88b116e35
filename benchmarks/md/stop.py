"""How soon an MD increment stops on request, and what being ready to stop costs it.

Usage: python -m benchmarks.md.stop [--sizes 1024] [--seed 0] [--dq 1e-3] [--polls 30]

Each size: one prepared sample, the MD driver reset with FIRE (quick) and then set to
damped relaxation (``relax="damped"``, the slow one that motivated the check), one
increment of ``dq`` taken. The next increment is then started with a stop request that
answers True at its ``--polls``-th poll; timed: the seconds from that answer to the
StopRequested caught by the caller (the driver puts its state back in between), the
seconds per batch of ``check_every`` MD steps (the most a request waits before it is
polled; the batches grow from 50 steps to ``check_every`` = 2000 over the first ~20
polls, and ``worst_wait_s`` is ``check_every`` steps at the increment's mean speed), and
the host copy of the state the driver takes at the start of each increment when a stop
can come (:meth:`MDDriver.checkpoint`, the median of 20), against the
increment's own time. Prints a table and writes ``md_stop.json`` in the results folder.
"""

from __future__ import annotations

import argparse
import statistics
import time

from benchmarks.common import command, machine, result_path, sample, write_json
from granular.drivers.md import MDDriver
from granular.errors import StopRequested
from granular.loading.biaxial import Biaxial


def measure(n: int, seed: int, dq: float, polls: int) -> dict:
    """The figures of one size (see the module)."""
    packing = sample(n, seed)
    driver = MDDriver()
    driver.reset(packing, Biaxial.on(packing))
    driver.options["relax"] = "damped"       # the increments relax by damped dynamics
    t0 = time.perf_counter()
    steps0 = driver.steps_total
    list(driver.advance(dq))
    step_s = time.perf_counter() - t0
    step_md = driver.steps_total - steps0
    copies = []
    for _ in range(20):
        c0 = time.perf_counter()
        driver.checkpoint()
        copies.append(time.perf_counter() - c0)
    eng, seen, answered = driver.engine, [], {}

    def stop() -> bool:
        seen.append((time.perf_counter(), eng.steps_done))
        if len(seen) == polls:
            answered["at"] = time.perf_counter()
            return True
        return False

    driver.should_stop = stop
    first = eng.steps_done
    try:
        list(driver.advance(2 * dq))
        raise AssertionError("the increment ended before the stop request")
    except StopRequested:
        latency = time.perf_counter() - answered["at"]
    batches = [(b[0] - a[0], b[1] - a[1]) for a, b in zip(seen, seen[1:], strict=False)]
    per_batch = max(s for s, _ in batches) if batches else float("nan")
    return {"n": n, "seed": seed, "dq": dq, "increment_s": step_s, "increment_md_steps": step_md,
            "copy_s": statistics.median(copies), "copy_share": statistics.median(copies) / step_s,
            "stop_latency_s": latency, "batch_s_max": per_batch,
            "batch_steps_max": max((k for _, k in batches), default=0),
            "steps_after_answer": eng.steps_done - seen[-1][1],
            "steps_into_increment": seen[-1][1] - first,
            "check_every": int(driver.options["check_every"]),
            "worst_wait_s": step_s / step_md * int(driver.options["check_every"])}


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dq", type=float, default=1e-3)
    ap.add_argument("--polls", type=int, default=30)
    args = ap.parse_args(argv)
    rows = [measure(n, args.seed, args.dq, args.polls) for n in args.sizes]
    print("| N | increment (s, MD steps) | state copy (ms, share) | longest batch (s, steps) | "
          "check_every steps (s) | stop answered -> caller (s) | steps after the answer |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['n']} | {r['increment_s']:.2f}, {r['increment_md_steps']} | "
              f"{1e3 * r['copy_s']:.2f}, {100 * r['copy_share']:.3f} % | "
              f"{r['batch_s_max']:.3f}, {r['batch_steps_max']} | {r['worst_wait_s']:.3f} | "
              f"{r['stop_latency_s']:.4f} | "
              f"{r['steps_after_answer']} |")
    write_json(result_path("md_stop.json"), {"command": command("benchmarks.md.stop", argv),
                                             "machine": machine(), "rows": rows})
    return rows


if __name__ == "__main__":
    main()
