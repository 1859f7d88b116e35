"""GQSM against MD at fixed increments of q (the paper's last figure), MD at two dampings.

Run: python examples/gqsm_vs_md.py [--n 64] [--samples 1] [--seed 1] [--q-max 0.1]
     [--dq 1e-3] [-o out] [--drivers SPEC ...]
Each increment Delta q gives a strain increment Delta eps22 and a fraction C/N of
contacts lost; the PDFs of both are compared with a two-sample KS test against
the first driver (GQSM). The paper's claim: MD gives the same distributions, and
its dynamical parameters (here the dashpot of the damped relaxation) do not
matter. Writes OUT/increments.png and OUT/increments.json, prints a table.
"""

from __future__ import annotations

import argparse

from granular.compare import compare_increments
from granular.prepare import prepare

#: GQSM, MD relaxed by FIRE (the default), and damped MD with two dashpot ratios.
DRIVERS = ("gqsm", "md", "md:relax=damped:damping=0.5:tol=1e-4",
           "md:relax=damped:damping=2:tol=1e-4")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64, help="discs per sample")
    ap.add_argument("--samples", type=int, default=1, help="number of samples")
    ap.add_argument("--seed", type=int, default=1, help="seed of the first sample")
    ap.add_argument("--q-max", type=float, default=0.1, help="final deviator q/p")
    ap.add_argument("--dq", type=float, default=1e-3, help="fixed increment of q")
    ap.add_argument("--drivers", nargs="+", default=list(DRIVERS),
                    help="driver specs NAME[:KEY=VALUE...]; the first is the KS reference")
    ap.add_argument("-o", "--output", default="gqsm_vs_md", help="output directory")
    args = ap.parse_args()

    packings = [prepare(args.n, seed=args.seed + k, progress=False)
                for k in range(args.samples)]
    study = compare_increments(packings, drivers=args.drivers, q_max=args.q_max, dq=args.dq,
                               out_dir=args.output)
    print(f"N = {args.n}, {args.samples} sample(s), dq = {args.dq:g} up to q = {args.q_max:g}")
    print(study.table())
    print(f"wrote {study.png} and {study.json}")


if __name__ == "__main__":
    main()
