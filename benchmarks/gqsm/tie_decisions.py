"""Which decisions of an archived GQSM run does the tie rule decide? (docs/gqsm.md, "Ties")

Usage: python -m benchmarks.gqsm.tie_decisions [--n 1024] [--seed 2] [--q-max 0.106]
       [--archive results/paper] [--out FILE]

Runs the archived sample again as the paper preset ran it (to ``--q-max``), with every
decision of the tie rule made through its public functions
(:func:`granular.ties.smallest_within`, which the largest traction goes through too,
and :func:`granular.drivers.gqsm.cascade.next_vanishing_force`, the first force to vanish) compared
with the plain argmin/argmax that rounding would pick. (The first gap to close is
decided inside the driver and is not seen here.) Prints
each decision where the two differ, with the keys of both candidates and their relative
difference, and the first event where the run departs from its archive; writes
benchmarks/results/gqsm_tie_decisions.json.
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from benchmarks.common import place_sample, result_path, write_json
from granular import ties
from granular.drivers import gqsm
from granular.ensemble import SampleSpec, run_increments, run_sample
from granular.io.archive import read_archived


@contextlib.contextmanager
def record_ties(log: list[dict]) -> Iterator[None]:
    """Within the block, the tie decisions of GQSM are wrapped so that each one the rule
    changes is logged; restored on exit."""
    smallest = ties.smallest_within

    def smallest_within(key, band):
        k = smallest(key, band)
        key = np.asarray(key, dtype=float)
        if key.size and k != int(np.argmin(key)):
            log.append({"choice": "smallest key", "key": float(key[k]),
                        "rounding_key": float(key.min()), "band": band})
        return k

    vanishing = gqsm.cascade.next_vanishing_force

    def next_vanishing_force(f0, f1, direction, band=0.0, rate_band=0.0):
        k, t = vanishing(f0, f1, direction, band, rate_band)
        k0, t0 = vanishing(f0, f1, direction, 0.0, 0.0)
        if k != k0:
            log.append({"choice": "first force to vanish", "pair": k, "rounding_pair": k0,
                        "t": t, "rounding_t": t0, "rel": abs(t - t0) / max(abs(t0), 1e-300)})
        return k, t

    ties.smallest_within = smallest_within
    gqsm.cascade.next_vanishing_force = next_vanishing_force
    try:
        yield
    finally:
        ties.smallest_within = smallest
        gqsm.cascade.next_vanishing_force = vanishing


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--archive", default="results/paper")
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--q-max", type=float, default=0.106)
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON file (default: benchmarks/results/gqsm_tie_decisions.json)")
    args = ap.parse_args(argv)
    status, old = read_archived(Path(args.archive) / f"gqsm-N{args.n}-s{args.seed}.h5")
    spec = SampleSpec(args.n, args.seed, "gqsm", args.q_max, float(status["dq"]),
                      dict(status.get("driver_options", {})))
    log: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp, record_ties(log):
        place_sample(tmp, spec)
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
    record = {"n": args.n, "seed": args.seed, "q_max": args.q_max, "decisions": log,
              "departs_at": departs}
    write_json(args.out or result_path("gqsm_tie_decisions.json"), record)
    return record


if __name__ == "__main__":
    main()
