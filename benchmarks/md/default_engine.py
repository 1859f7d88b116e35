"""The default MD engine against its two kernels, side by side in one process.

Three engines on the same workload as ``md_throughput.py`` (dense packing, k_n = 1e5,
walls held still, the same initial velocities) live in ONE process with two Taichi
threads: the serial kernel (``MDEngine(threads=1)``), the team kernel
(``threads=2``) and the default (``threads=None``, which times both kernels on its own
launches and keeps the faster, ``granular.kernels.md``). They run in turn, ``--rounds``
rounds of ``--steps`` steps each, the order rotating every round, so that all three see
the same machine within seconds of each other; on a shared or virtual machine, whose
speed moves between processes by up to 2x, this is the only fair comparison.

Per round it prints particle-steps per second of each engine, the ratios
default / faster kernel and default / serial kernel, how many of the default's team
launches left early (``MDEngine.team_early_exits``: the team had fallen behind what the
serial kernel would have taken, and the launch counts as a slow timing of the team) and
the share of the default's steps the team kernel took; ``--trace`` adds each of the
default's launches (``MDEngine.team_launches``: kernel, steps asked and done, time, the
policy's choice after it). The summary takes the median over the rounds after the first
``--settle`` (the default's first launches time both kernels) and the ratio of total
times over the same rounds. The load average before and after each run is printed
beside it (on a shared machine, other work moves every figure). The goals (docs/performance.md):
on an idle machine the default reaches at least 0.9 of the faster kernel; with the
cores kept busy (``--busy K`` spinning processes) it does not fall below the serial one.

Usage::

    .venv/bin/python -m benchmarks.md.default_engine --n 4900 20000 --busy 0 1
    .venv/bin/python -m benchmarks.md.default_engine --n 4900 --rounds 2 --steps 200
    .venv/bin/python -m benchmarks.md.default_engine --n 20000 --trace

Writes ``md_default_engine.json`` in the results folder (``benchmarks.common``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np

from benchmarks.common import ROOT, command, machine, result_path, write_json
from benchmarks.md import throughput

ENGINES = {"serial": 1, "team": 2, "default": None}   # MDEngine's ``threads``


def _worker(n: int, seed: int, vrms: float, steps: int, rounds: int, warmup: int) -> dict:
    """Time the three engines in this process, in turn (called in a subprocess)."""
    from granular import kernels
    from granular.kernels.md import MDEngine
    from granular.kernels.md.team import spin_seconds

    kernels.init("cpu", threads=2)
    radii, pos, lengths, vel, dt, skin = throughput.workload(n, seed, vrms)
    engines = {}
    for name, threads in ENGINES.items():
        eng = MDEngine(radii, pos, lengths, k_n=throughput.K_N, dt=dt, skin=skin,
                       damping=0.0, walls_mobile=False, threads=threads)
        eng.set_state(velocities=vel)
        eng.run(warmup)
        engines[name] = eng
    names = list(engines)
    rate: dict[str, list[float]] = {name: [] for name in names}
    exits = []    # the default's team launches left early, per round
    trace = []    # the default's launches, per round
    default = engines["default"]
    for k in range(rounds):
        before, seen = default.team_early_exits, len(default.team_launches)
        for name in names[k % 3:] + names[:k % 3]:
            t0 = time.perf_counter()
            engines[name].run(steps)
            rate[name].append(n * steps / (time.perf_counter() - t0))
        exits.append(default.team_early_exits - before)
        trace.append([list(r) for r in default.team_launches[seen:]])
    states = [e.state() for e in engines.values()]
    same = all(np.array_equal(getattr(a, k), getattr(b, k)) for a in states[:1]
               for b in states[1:] for k in a.keys())
    return {"n": n, "steps": steps, "rounds": rounds, "rates": rate, "early_exits": exits,
            "launches": trace, "team_threads": default.threads, "same_bits": bool(same),
            "spin_seconds": spin_seconds()}


def summarise(rates: dict[str, list[float]], settle: int) -> dict:
    """Medians over the rounds after ``settle`` of each engine's rate and of the ratios
    default / max(serial, team) and default / serial per round; ``total`` ratios from
    the summed times of those rounds (time = 1 / rate per particle-step)."""
    keep = {k: v[settle:] or v for k, v in rates.items()}
    per_round_best = [d / max(s, t) for d, s, t in
                      zip(keep["default"], keep["serial"], keep["team"], strict=True)]
    per_round_serial = [d / s for d, s in zip(keep["default"], keep["serial"], strict=True)]
    total = {k: len(v) / sum(1.0 / r for r in v) for k, v in keep.items()}
    return {
        "median_rate": {k: statistics.median(v) for k, v in keep.items()},
        "default_over_best": statistics.median(per_round_best),
        "default_over_serial": statistics.median(per_round_serial),
        "total_default_over_best": total["default"] / max(total["serial"], total["team"]),
        "total_default_over_serial": total["default"] / total["serial"],
        "rounds_counted": len(per_round_best),
    }


def _timed(n: int, args: argparse.Namespace) -> dict:
    """:func:`_worker` in a fresh process (or in this one with ``--in-process``)."""
    if args.in_process:
        return _worker(n, args.seed, args.vrms, args.steps, args.rounds, args.warmup)
    cmd = [sys.executable, "-m", "benchmarks.md.default_engine", "--worker", str(n),
           "--steps", str(args.steps), "--rounds", str(args.rounds),
           "--warmup", str(args.warmup), "--seed", str(args.seed), "--vrms", str(args.vrms)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=3600, cwd=ROOT,
                         env=dict(os.environ, GRANULAR_ARCH="cpu"))
    if out.returncode != 0:
        raise RuntimeError(f"worker failed: {' '.join(cmd)}\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def team_share(launches: list[list]) -> float:
    """Fraction of the steps of ``launches`` ([team, asked, done, seconds, chosen] each)
    that the team kernel took."""
    steps = sum(r[2] for r in launches)
    return sum(r[2] for r in launches if r[0]) / steps if steps else 0.0


def _print_run(r: dict, args: argparse.Namespace) -> None:
    """The table of one run: per round the rates, the ratios, the default's early team
    exits and share of steps on the team; with ``--trace`` each of its launches."""
    load = ", ".join(f"{x:.1f}" for x in r["load_average"][:1] + r["load_average"][3:4])
    print(f"N = {r['n']}, {r['busy']} cores kept busy, {args.rounds} rounds of "
          f"{args.steps} steps (particle-steps/s; load average {load} before, after; "
          f"a spin {r['spin_seconds'] * 1e9:.1f} ns):")
    print(f"  {'round':>5} {'serial':>10} {'team':>10} {'default':>10} "
          f"{'def/best':>8} {'def/serial':>10} {'early exits':>11} {'on team':>7}")
    for k, (s, t, d) in enumerate(zip(*(r["rates"][e] for e in ENGINES), strict=True)):
        print(f"  {k:>5} {s:>10.3e} {t:>10.3e} {d:>10.3e} {d / max(s, t):>8.2f} "
              f"{d / s:>10.2f} {r['early_exits'][k]:>11} {team_share(r['launches'][k]):>7.2f}")
        if args.trace:
            for team, asked, done, seconds, chosen in r["launches"][k]:
                choice = {True: "team", False: "serial", None: "settling"}[chosen]
                print(f"        {'team' if team else 'serial':>6} {done:>6} of {asked:>6} "
                      f"steps {seconds * 1e3:8.2f} ms {seconds / max(done, 1) * 1e6:8.1f} "
                      f"us/step -> {choice}")
    m = r["median_rate"]
    print(f"  {'median':>5} {m['serial']:>10.3e} {m['team']:>10.3e} "
          f"{m['default']:>10.3e} {r['default_over_best']:>8.2f} "
          f"{r['default_over_serial']:>10.2f}   (rounds {args.settle}..; totals: "
          f"{r['total_default_over_best']:.2f}, {r['total_default_over_serial']:.2f})",
          flush=True)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[4900, 20000])
    ap.add_argument("--steps", type=int, default=2000, help="steps per engine per round")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--settle", type=int, default=1,
                    help="first rounds left out of the summary (the default's first timings)")
    ap.add_argument("--warmup", type=int, default=100, help="untimed steps (compilation)")
    ap.add_argument("--busy", type=int, nargs="+", default=[0],
                    help="other processes kept spinning while the engines run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--vrms", type=float, default=0.3)
    ap.add_argument("--in-process", action="store_true",
                    help="time in this process (no --busy processes; for a quick check)")
    ap.add_argument("--trace", action="store_true",
                    help="print each launch of the default engine: kernel, steps asked "
                         "and done, time, and the policy's choice after it")
    ap.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(_worker(args.worker, args.seed, args.vrms, args.steps, args.rounds,
                                 args.warmup)))
        return {}

    rows = []
    load0 = list(os.getloadavg())
    for n in args.n:
        for busy in args.busy:
            before = list(os.getloadavg())
            with throughput.busy_cores(busy):
                r = _timed(n, args)
            r.update(busy=busy, load_average=before + list(os.getloadavg()),
                     **summarise(r["rates"], args.settle))
            rows.append(r)
            _print_run(r, args)
    print("same bits in all three engines: "
          + ", ".join(f"N = {r['n']} busy {r['busy']}: {r['same_bits']}" for r in rows))
    print("\ngoals: idle, default/best >= 0.9; busy, default/serial >= 1.0 (medians)")
    for r in rows:
        goal = "default/best" if r["busy"] == 0 else "default/serial"
        value = r["default_over_best"] if r["busy"] == 0 else r["default_over_serial"]
        ok = value >= (0.9 if r["busy"] == 0 else 1.0)
        print(f"  N = {r['n']:>6}, busy {r['busy']}: {goal} = {value:.2f} -> "
              f"{'met' if ok else 'NOT met'}")
    result = {"command": command("benchmarks.md.default_engine", argv),
              "date": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": machine(),
              "load_average": {"start": load0, "end": list(os.getloadavg())},
              "settings": vars(args), "runs": rows}
    out = write_json(result_path("md_default_engine.json"), result)
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
