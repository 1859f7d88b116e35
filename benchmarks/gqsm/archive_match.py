"""Do the archived GQSM runs come out the same today? Event by event, against results/.

Usage: python -m benchmarks.gqsm.archive_match [--archive results/paper] [--sizes 1024]
       [--seeds 0 1 2] [--q-max Q] [--out FILE]

Each (N, seed) is prepared and run again as the paper preset ran it (q from 0 to its
archived q_max in its dq, the archived driver options; to ``--q-max`` if given, against
the archived events up to it) in a temporary ensemble folder,
and its increments are compared with the archived ones: the number of events, and per
event q, dq, d eps22 (relative difference, over the largest |value| of the column), the
contacts lost and gained and the moves. An event "matches" when its counts are equal
and its numbers within 1e-9 relative. Prints a table and writes
benchmarks/results/gqsm_archive_match.json.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.common import place_sample, result_path, write_json
from granular.ensemble import SampleSpec, run_increments, run_sample
from granular.io.archive import read_archived

TOL = 1e-9
NUMBERS = ("q", "dq", "deps22")
COUNTS = ("c", "gained", "iterations")


def compare(new, old, archived: int | None = None) -> dict:
    """Per-column differences of two SampleIncrements over their common events;
    ``archived``: how many of ``old``'s events to compare (all by default)."""
    archived = old.n_events if archived is None else archived
    k = min(new.n_events, archived)
    out: dict = {"events": new.n_events, "archived": archived}
    for name in NUMBERS:
        a, b = new.columns[name][:k], old.columns[name][:k]
        scale = max(float(np.abs(b).max(initial=0.0)), 1e-300)
        out[f"max_rel_{name}"] = float(np.abs(a - b).max(initial=0.0)) / scale
    same = np.ones(k, dtype=bool)
    for name in COUNTS:
        same &= new.columns[name][:k] == old.columns[name][:k]
    for name in NUMBERS:
        b = old.columns[name][:k]
        scale = max(float(np.abs(b).max(initial=0.0)), 1e-300)
        same &= np.abs(new.columns[name][:k] - b) <= TOL * scale
    out["matching"] = int(same.sum())
    out["first_mismatch"] = int(np.flatnonzero(~same)[0]) if (~same).any() else -1
    out["all_match"] = bool(same.all() and new.n_events == archived)
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--archive", default="results/paper")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--q-max", type=float, default=None,
                    help="rerun to this q only (default: each run's archived q_max)")
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON file (default: benchmarks/results/gqsm_archive_match.json)")
    args = ap.parse_args(argv)
    out = args.out or result_path("gqsm_archive_match.json")
    rows = []
    print(f"{'N':>5} {'seed':>4} {'events':>6} {'arch':>5} {'match':>5} {'rel q':>9} "
          f"{'rel de22':>9} {'cpu s':>7} {'arch s':>7}", flush=True)
    for n in args.sizes:
        for seed in args.seeds:
            status, old = read_archived(Path(args.archive) / f"gqsm-N{n}-s{seed}.h5")
            q_max = float(status["q_max"]) if args.q_max is None else args.q_max
            spec = SampleSpec(n, seed, "gqsm", q_max, float(status["dq"]),
                              dict(status.get("driver_options", {})))
            with tempfile.TemporaryDirectory() as tmp:
                place_sample(tmp, spec)
                done = run_sample(spec, tmp)
                new = run_increments(Path(tmp), spec, done)
            archived = int((old.columns["q"] <= q_max * (1 + 1e-12)).sum())
            row = {"n": n, "seed": seed, "q_max": q_max, "cpu_s": done.get("cpu_s"),
                   "archived_cpu_s": status.get("cpu_s_total"),
                   **compare(new, old, archived)}
            rows.append(row)
            print(f"{n:5d} {seed:4d} {row['events']:6d} {row['archived']:5d} "
                  f"{row['matching']:5d} {row['max_rel_q']:9.2e} {row['max_rel_deps22']:9.2e} "
                  f"{row['cpu_s'] or 0:7.1f} {row['archived_cpu_s'] or 0:7.1f}", flush=True)
            write_json(out, rows)
    print(f"{sum(r['all_match'] for r in rows)} of {len(rows)} runs match event by event")
    return rows


if __name__ == "__main__":
    main()
