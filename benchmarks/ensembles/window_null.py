"""How biased, and how noisy, are the tests of alpha = beta mu with the paper preset's design?

Usage: python -m benchmarks.ensembles.window_null [--mu 0.486] [--beta 2.04] [--boot 200]
       [--repeats 20] [--samples 51 23 10 2] [--out window_null.json]

`scaling.window_growth` fits g in median(window strain) ~ N^g, which the Lévy argument
predicts to be alpha/mu - beta once a window holds many events. At the paper preset's
sizes a window of Delta q = 1e-2 holds only 5.5 (N = 1024) to 36 (N = 4900) events, so
g can be biased. This benchmark draws synthetic ensembles with the preset's design
(N = 1024, 1936, 3025, 4900 with 51, 23, 10 and 2 samples; events to q = 0.2 as many
as the preset's samples have on average: 111, 229, 385 and 717, which fixes alpha, as
the growth of that count: 1.187), exponential dq, Pareto d eps22 of index mu scaling as
N^-beta, and measures g
with `scaling_analysis(..., window_dq=0.01)`, and alpha - beta mu beside it. Two cases:
beta = alpha / mu (no size effect: both should be 0) and the given beta. For each,
``--repeats`` ensembles: the mean and spread of each estimate over them (its bias and
its true scatter) beside its mean bootstrap error bar, which can be too small with only
2 samples at the largest size. Prints a table and writes
benchmarks/results/window_null.json.
"""

from __future__ import annotations

import argparse

import numpy as np

from benchmarks.common import result_path, write_json
from granular.analysis.increments import SampleIncrements
from granular.analysis.scaling import scaling_analysis

SIZES = (1024, 1936, 3025, 4900)
SAMPLES = (51, 23, 10, 2)
EVENTS = (111, 229, 385, 717)  # mean events per sample to q = 0.2 (ensembles/cost.py)
Q_MAX, WINDOW = 0.2, 0.01


def ensemble(mu: float, beta: float, rng: np.random.Generator,
             samples: tuple[int, ...] = SAMPLES) -> list[SampleIncrements]:
    """Synthetic samples of the preset's design (``samples`` per size) loaded to Q_MAX."""
    out = []
    for n, count, events in zip(SIZES, samples, EVENTS, strict=True):
        mean = Q_MAX / events  # the preset's events at this size
        for k in range(count):
            dq = rng.exponential(mean, 2 * events + 50)
            q = np.cumsum(dq)
            dq, q = dq[q <= Q_MAX], q[q <= Q_MAX]
            de = 1e-6 * (n / 1024) ** -beta * rng.random(len(dq)) ** (-1.0 / mu)
            out.append(SampleIncrements(n, "synthetic", k, {"q": q, "dq": dq, "deps22": de,
                                                            "c": np.ones(len(dq))}))
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mu", type=float, default=0.486)
    ap.add_argument("--beta", type=float, default=2.04)
    ap.add_argument("--boot", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--samples", type=int, nargs=len(SIZES), default=list(SAMPLES),
                    metavar="M", help=f"samples per size of {SIZES} (the preset's: "
                                      f"{' '.join(map(str, SAMPLES))})")
    ap.add_argument("--out", default="window_null.json")
    args = ap.parse_args(argv)
    alpha_events = float(np.polyfit(np.log(SIZES), np.log(EVENTS), 1)[0])
    print(f"events per sample grow as N^{alpha_events:.3f}: alpha of these ensembles")
    rows = []
    rng = np.random.default_rng(args.seed)
    for label, beta in (("no size effect", alpha_events / args.mu), ("given beta", args.beta)):
        expected = {"window_growth": alpha_events / args.mu - beta,
                    "alpha_minus_beta_mu": alpha_events - beta * args.mu}
        got: dict[str, list[tuple[float, float]]] = {k: [] for k in expected}
        for _ in range(args.repeats):
            res = scaling_analysis(ensemble(args.mu, beta, rng, tuple(args.samples)),
                                   n_boot=args.boot,
                                   seed=0, window_dq=WINDOW)
            for k in expected:
                e = getattr(res, k)
                got[k].append((e.value, e.sigma))
        for k, pairs in got.items():
            v, sig = np.array(pairs).T
            row = {"case": label, "beta": beta, "estimate": k, "expected": expected[k],
                   "mean": float(np.mean(v)),
                   "spread": float(np.std(v, ddof=1)) if len(v) > 1 else float("nan"),
                   "mean_bootstrap_sigma": float(np.mean(sig)), "repeats": args.repeats}
            rows.append(row)
            print(f"{label:>15} (beta {beta:.3f}) {k:>20}: expected {expected[k]:+.3f}, mean "
                  f"{row['mean']:+.3f} (bias {row['mean'] - expected[k]:+.3f}), spread over "
                  f"{args.repeats} ensembles {row['spread']:.3f}, mean bootstrap error "
                  f"{row['mean_bootstrap_sigma']:.3f}")
    write_json(result_path(args.out), {"alpha_events": alpha_events, "mu": args.mu,
                                       "rows": rows})
    return rows


if __name__ == "__main__":
    main()
