"""Which decisions of an archived GQSM run does the tie rule decide? (docs/gqsm.md, "Ties")

Usage: python benchmarks/gqsm_tie_decisions.py [--n 1024] [--seed 2] [--q-max 0.106]
       [--archive results/paper] [--out FILE]

Runs the archived sample again as the paper preset ran it (to ``--q-max``), with every
decision of the tie rule (:mod:`granular.ties`, the first force to vanish, the first
gap to close) compared with the plain argmin/argmax that rounding would pick. Prints
each decision where the two differ, with the keys of both candidates and their relative
difference, and the first event where the run departs from its archive; writes
benchmarks/results/gqsm_tie_decisions.json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from granular import ties
from granular.drivers import gqsm
from granular.ensemble import SampleSpec, run_increments, run_sample
from granular.io.archive import read_archived


def record_ties(log: list[dict]) -> None:
    """Wrap the tie decisions of GQSM so that each one the rule changes is logged."""
    smallest = ties.smallest_within

    def smallest_within(key, band):
        k = smallest(key, band)
        key = np.asarray(key, dtype=float)
        if key.size and k != int(np.argmin(key)):
            log.append({"choice": "smallest key", "key": float(key[k]),
                        "rounding_key": float(key.min()), "band": band})
        return k

    vanishing = gqsm.next_vanishing_force

    def next_vanishing_force(f0, f1, direction, band=0.0):
        k, t = vanishing(f0, f1, direction, band)
        k0, t0 = vanishing(f0, f1, direction, 0.0)
        if k != k0:
            log.append({"choice": "first force to vanish", "pair": k, "rounding_pair": k0,
                        "t": t, "rounding_t": t0, "rel": abs(t - t0) / abs(t0)})
        return k, t

    first_closure = gqsm.GQSMDriver._first_closure

    def _first_closure(self, found, ci, cj):
        out = first_closure(self, found, ci, cj)
        best = min(found, key=lambda x: x[0])
        if out[0] != best[1]:
            log.append({"choice": "first gap to close", "q": self.q, "pair": int(out[0]),
                        "rounding_pair": int(best[1])})
        return out

    ties.smallest_within = smallest_within
    gqsm.next_vanishing_force = next_vanishing_force
    gqsm.GQSMDriver._first_closure = _first_closure


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--archive", default="results/paper")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--q-max", type=float, default=0.106)
    ap.add_argument("--out", default="benchmarks/results/gqsm_tie_decisions.json")
    args = ap.parse_args()
    status, old = read_archived(Path(args.archive) / f"gqsm-N{args.n}-s{args.seed}.h5")
    spec = SampleSpec(args.n, args.seed, "gqsm", args.q_max, float(status["dq"]),
                      dict(status.get("driver_options", {})))
    log: list[dict] = []
    record_ties(log)
    with tempfile.TemporaryDirectory() as tmp:
        new = run_increments(Path(tmp), spec, run_sample(spec, tmp))
    k = min(new.n_events, old.n_events)
    same = np.ones(k, dtype=bool)
    for name in ("q", "deps22"):
        a, b = new.columns[name][:k], old.columns[name][:k]
        same &= np.abs(a - b) <= 1e-9 * max(float(np.abs(b).max(initial=0.0)), 1e-300)
    same &= new.columns["c"][:k] == old.columns["c"][:k]
    departs = int(np.flatnonzero(~same)[0]) if (~same).any() else -1
    for rec in log:
        print(rec)
    rel = [r["rel"] for r in log if "rel" in r]
    print(f"{len(log)} decisions changed by the tie rule to q = {args.q_max}"
          + (f"; largest relative difference of the tied keys {max(rel):.2g}" if rel else "")
          + (f"; the run departs from its archive at event {departs + 1}" if departs >= 0
             else "; every event matches the archive"))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"n": args.n, "seed": args.seed, "q_max": args.q_max,
                                          "decisions": log, "departs_at": departs}, indent=1))


if __name__ == "__main__":
    main()
