"""How close are the candidates of GQSM's decisions? The margin of each choice of the
pair to open, against the tie band of docs/gqsm.md ("Ties").

Usage: python -m benchmarks.gqsm.decision_margins [--n 1024] [--seed 0] [--q-max 0.2]
       [--out FILE]

Runs GQSM on a prepared sample (q from 0 to q_max in steps of 1e-3) and, at every force
solve of the driver (:meth:`~granular.drivers.gqsm.GQSMDriver.forces_at`: after each move,
and where a rearrangement starts or is tried again) that leaves a traction to open,
records the gap between the two largest drives (the tractions of closed pairs, |f| of
frozen open ones: what step 3 ranks) over the largest |force|. Prints the share of
decisions above several margins, the smallest margin, and how many fell inside the tie
band (``ties.FORCE_RTOL``); writes benchmarks/results/gqsm_decision_margins.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from benchmarks.common import result_path, run_to, sample, write_json
from granular import ties
from granular.drivers.gqsm import GQSMDriver
from granular.loading.biaxial import Biaxial


class MarginRecorder(GQSMDriver):
    """GQSM that records, at each force solve, the margin of the choice of the pair to
    move: (largest drive - second largest) / max |f|."""

    margins: list[float]

    def forces_at(self, q: float) -> np.ndarray:
        f = super().forces_at(q)
        closed = self.sigma == 0
        drive = np.sort(np.where(closed, np.maximum(-f, 0.0), np.abs(f)))
        scale = float(np.abs(f).max(initial=0.0))
        if len(drive) > 1 and drive[-1] > self.options["force_tol"] * self.force_unit:
            self.margins.append(float(drive[-1] - drive[-2]) / scale)
        return f


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q-max", type=float, default=0.2)
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON file (default: benchmarks/results/gqsm_decision_margins.json)")
    args = ap.parse_args(argv)
    pk = sample(args.n, args.seed)
    d = MarginRecorder()
    d.margins = []
    d.reset(pk, Biaxial.on(pk))
    run_to(d, args.q_max)
    m = np.array(d.margins)
    out = {"n": args.n, "seed": args.seed, "q_max": args.q_max, "moves": d.moves_done,
           "decisions": len(m), "smallest_margin": float(m.min(initial=np.inf)),
           "median_margin": float(np.median(m)) if len(m) else None,
           "inside_tie_band": int((m <= ties.FORCE_RTOL).sum())}
    for t in (1e-3, 1e-6, 1e-9, 1e-12):
        out[f"share_above_{t:g}"] = float((m > t).mean()) if len(m) else None
    print(f"N = {args.n} seed {args.seed}, q 0 -> {args.q_max}: {d.moves_done} moves, "
          f"{len(m)} decisions")
    if len(m):
        print(f"{'margin >':>10} {'share':>8}")
        for t in (1e-3, 1e-6, 1e-9, 1e-12):
            print(f"{t:10.0e} {out[f'share_above_{t:g}']:8.4%}")
        print(f"smallest {out['smallest_margin']:.3e}, median {out['median_margin']:.3e}, "
              f"inside the tie band ({ties.FORCE_RTOL:g}): {out['inside_tie_band']}")
    write_json(args.out or result_path("gqsm_decision_margins.json"), out)
    return out


if __name__ == "__main__":
    main()
