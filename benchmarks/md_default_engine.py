"""The default MD engine against its two kernels, side by side in one process.

Three engines on the same workload as ``md_throughput.py`` (dense packing, k_n = 1e5,
walls held still, the same initial velocities) live in ONE process with two Taichi
threads: the serial kernel (``MDEngine(threads=1)``), the team kernel
(``threads=2``) and the default (``threads=None``, which times both kernels on its own
launches and keeps the faster, ``granular.kernels.md``). They run in turn, ``--rounds``
rounds of ``--steps`` steps each, the order rotating every round, so that all three see
the same machine within seconds of each other; on a shared or virtual machine, whose
speed moves between processes by up to 2x, this is the only fair comparison.

Per round it prints particle-steps per second of each engine and the ratios
default / faster kernel and default / serial kernel; the summary takes the median over
the rounds after the first ``--settle`` (the default's first launches time both kernels)
and the ratio of total times over the same rounds. The goals (docs/performance.md):
on an idle machine the default reaches at least 0.9 of the faster kernel; with the
cores kept busy (``--busy K`` spinning processes) it does not fall below the serial one.

Usage::

    .venv/bin/python benchmarks/md_default_engine.py --n 4900 20000 --busy 0 1
    .venv/bin/python benchmarks/md_default_engine.py --n 1024 --rounds 2 --steps 200  # smoke

Writes ``benchmarks/results/md_default_engine.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import md_throughput  # noqa: E402

RESULTS = HERE / "results" / "md_default_engine.json"
ENGINES = {"serial": 1, "team": 2, "default": None}   # MDEngine's ``threads``


def _worker(n: int, seed: int, vrms: float, steps: int, rounds: int, warmup: int) -> dict:
    """Time the three engines in this process, in turn (called in a subprocess)."""
    from granular import kernels
    from granular.kernels.md import MDEngine

    kernels.init("cpu", threads=2)
    radii, pos, lengths, vel, dt, skin = md_throughput.workload(n, seed, vrms)
    engines = {}
    for name, threads in ENGINES.items():
        eng = MDEngine(radii, pos, lengths, k_n=md_throughput.K_N, dt=dt, skin=skin,
                       damping=0.0, walls_mobile=False, threads=threads)
        eng.set_state(velocities=vel)
        eng.run(warmup)
        engines[name] = eng
    names = list(engines)
    rate: dict[str, list[float]] = {name: [] for name in names}
    for k in range(rounds):
        for name in names[k % 3:] + names[:k % 3]:
            t0 = time.perf_counter()
            engines[name].run(steps)
            rate[name].append(n * steps / (time.perf_counter() - t0))
    return {"n": n, "steps": steps, "rounds": rounds, "rates": rate,
            "team_threads": engines["default"].threads}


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
    ap.add_argument("--out", type=Path, default=RESULTS)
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
            cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(n),
                   "--steps", str(args.steps), "--rounds", str(args.rounds),
                   "--warmup", str(args.warmup), "--seed", str(args.seed),
                   "--vrms", str(args.vrms)]
            with md_throughput.busy_cores(busy):
                out = subprocess.run(cmd, capture_output=True, text=True, timeout=3600,
                                     env=dict(os.environ, GRANULAR_ARCH="cpu"))
            if out.returncode != 0:
                raise RuntimeError(f"worker failed: {' '.join(cmd)}\n{out.stderr[-3000:]}")
            r = json.loads(out.stdout.strip().splitlines()[-1])
            r.update(busy=busy, **summarise(r["rates"], args.settle))
            rows.append(r)
            print(f"N = {n}, {busy} cores kept busy, {args.rounds} rounds of {args.steps} "
                  "steps (particle-steps/s):")
            print(f"  {'round':>5} {'serial':>10} {'team':>10} {'default':>10} "
                  f"{'def/best':>8} {'def/serial':>10}")
            for k, (s, t, d) in enumerate(zip(*(r["rates"][e] for e in ENGINES), strict=True)):
                print(f"  {k:>5} {s:>10.3e} {t:>10.3e} {d:>10.3e} {d / max(s, t):>8.2f} "
                      f"{d / s:>10.2f}")
            m = r["median_rate"]
            print(f"  {'median':>5} {m['serial']:>10.3e} {m['team']:>10.3e} "
                  f"{m['default']:>10.3e} {r['default_over_best']:>8.2f} "
                  f"{r['default_over_serial']:>10.2f}   (rounds {args.settle}..; totals: "
                  f"{r['total_default_over_best']:.2f}, {r['total_default_over_serial']:.2f})",
                  flush=True)
    print("\ngoals: idle, default/best >= 0.9; busy, default/serial >= 1.0 (medians)")
    for r in rows:
        goal = "default/best" if r["busy"] == 0 else "default/serial"
        value = r["default_over_best"] if r["busy"] == 0 else r["default_over_serial"]
        ok = value >= (0.9 if r["busy"] == 0 else 1.0)
        print(f"  N = {r['n']:>6}, busy {r['busy']}: {goal} = {value:.2f} -> "
              f"{'met' if ok else 'NOT met'}")
    result = {"command": "python benchmarks/md_default_engine.py " + " ".join(
                  sys.argv[1:] if argv is None else argv),
              "date": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": md_throughput._machine(),
              "load_average": {"start": load0, "end": list(os.getloadavg())},
              "settings": vars(args) | {"out": str(args.out)}, "runs": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
