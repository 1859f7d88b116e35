"""ASD against GQSM: load the same small samples with both drivers and plot the comparison.

Run: python examples/asd_vs_gqsm.py [--n 256] [--samples 2] [--seed 0] [--q-max 0.1] [-o out]
Writes OUT/comparison.png and OUT/comparison.json and prints a summary table.
"""

from __future__ import annotations

import argparse

from granular.compare import compare_drivers
from granular.prepare import prepare


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256, help="discs per sample")
    ap.add_argument("--samples", type=int, default=2, help="number of samples")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first sample")
    ap.add_argument("--q-max", type=float, default=0.1, help="final deviator q/p")
    ap.add_argument("--dq", type=float, default=1e-3, help="step of q")
    ap.add_argument("-o", "--output", default="asd_vs_gqsm", help="output directory")
    args = ap.parse_args()

    packings = [prepare(args.n, seed=args.seed + k) for k in range(args.samples)]
    result = compare_drivers(packings, q_max=args.q_max, dq=args.dq, out_dir=args.output)
    print(result.table())
    print(f"wrote {result.png} and {result.json}")


if __name__ == "__main__":
    main()
