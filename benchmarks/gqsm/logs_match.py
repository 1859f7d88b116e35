"""Do two ensemble folders hold the same GQSM events? Run by run, event by event.

Usage: python -m benchmarks.gqsm.logs_match OLD NEW [--out FILE]

OLD and NEW are ensemble folders (``granular reproduce -o DIR`` writes one as
DIR/ensemble), for instance the quick preset run by a base commit and by this tree::

    git worktree add --detach ../base 3b8b7ca
    PYTHONPATH=../base python -m granular.cli reproduce --preset quick -o ../quick-base
    granular reproduce --preset quick -o ../quick-this
    python -m benchmarks.gqsm.logs_match ../quick-base/ensemble ../quick-this/ensemble

Every GQSM event log of OLD/runs is compared with the one of the same name in NEW/runs
as :func:`benchmarks.gqsm.archive_match.compare` compares a run with its archive (the
same counts, q, dq and d eps22 within 1e-9 relative). Prints the runs that differ and a
summary, and writes benchmarks/results/gqsm_logs_match.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from benchmarks.common import result_path, write_json
from benchmarks.gqsm.archive_match import compare
from granular.io.eventlog import read_eventlog


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = []
    for path in sorted((args.old / "runs").glob("gqsm-*.h5")):
        old = read_eventlog(path).increments()
        new = read_eventlog(args.new / "runs" / path.name).increments()
        rows.append({"run": path.stem, **compare(new, old)})
        if not rows[-1]["all_match"]:
            print(f"{path.stem}: differs from event {rows[-1]['first_mismatch']}")
    same = sum(r["all_match"] for r in rows)
    worst = max((r["max_rel_q"] for r in rows), default=0.0)
    print(f"{same} of {len(rows)} GQSM runs match event by event (q within {worst:.1e} "
          f"relative)")
    out = {"runs": rows, "matching_runs": same}
    write_json(args.out or result_path("gqsm_logs_match.json"), out)
    return out


if __name__ == "__main__":
    main()
