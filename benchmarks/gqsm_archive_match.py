"""Do the archived GQSM runs come out the same today? Event by event, against results/.

Usage: python benchmarks/gqsm_archive_match.py [--archive results/paper] [--sizes 1024]
       [--seeds 0 1 2] [--out FILE]

Each (N, seed) is prepared and run again as the paper preset ran it (q from 0 to its
archived q_max in its dq, the archived driver options) in a temporary ensemble folder,
and its increments are compared with the archived ones: the number of events, and per
event q, dq, d eps22 (relative difference, over the largest |value| of the column), the
contacts lost and gained and the moves. An event "matches" when its counts are equal
and its numbers within 1e-9 relative. Prints a table and writes
benchmarks/results/gqsm_archive_match.json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from granular.ensemble import SampleSpec, run_increments, run_sample
from granular.io.archive import read_archived

TOL = 1e-9
NUMBERS = ("q", "dq", "deps22")
COUNTS = ("c", "gained", "iterations")


def compare(new, old) -> dict:
    """Per-column differences of two SampleIncrements over their common events."""
    k = min(new.n_events, old.n_events)
    out: dict = {"events": new.n_events, "archived": old.n_events}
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
    out["all_match"] = bool(same.all() and new.n_events == old.n_events)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--archive", default="results/paper")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--out", default="benchmarks/results/gqsm_archive_match.json")
    args = ap.parse_args()
    rows = []
    print(f"{'N':>5} {'seed':>4} {'events':>6} {'arch':>5} {'match':>5} {'rel q':>9} "
          f"{'rel de22':>9} {'cpu s':>7} {'arch s':>7}", flush=True)
    for n in args.sizes:
        for seed in args.seeds:
            status, old = read_archived(Path(args.archive) / f"gqsm-N{n}-s{seed}.h5")
            spec = SampleSpec(n, seed, "gqsm", float(status["q_max"]), float(status["dq"]),
                              dict(status.get("driver_options", {})))
            with tempfile.TemporaryDirectory() as tmp:
                done = run_sample(spec, tmp)
                new = run_increments(Path(tmp), spec, done)
            row = {"n": n, "seed": seed, "cpu_s": done.get("cpu_s"),
                   "archived_cpu_s": status.get("cpu_s_total"), **compare(new, old)}
            rows.append(row)
            print(f"{n:5d} {seed:4d} {row['events']:6d} {row['archived']:5d} "
                  f"{row['matching']:5d} {row['max_rel_q']:9.2e} {row['max_rel_deps22']:9.2e} "
                  f"{row['cpu_s']:7.1f} {row['archived_cpu_s']:7.1f}", flush=True)
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).write_text(json.dumps(rows, indent=1))
    print(f"{sum(r['all_match'] for r in rows)} of {len(rows)} runs match event by event")


if __name__ == "__main__":
    main()
