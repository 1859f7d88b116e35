"""Speed against accuracy: MD over (K_N, tol), GQSM over its path tolerance, and ASD.

Usage: python -m benchmarks.md.tradeoff [--n 64] [--samples 2] [--seed 0] [--q-max 0.2]
       [--dq 1e-3] [--k-n 1e3 1e4 1e5 1e6] [--tol 1e-3 1e-4 1e-5 1e-6]
       [--gqsm-tol 1e-8 1e-10 1e-13] [--plot docs/tradeoff.png]

Every method runs on the same prepared samples from q = 0 to q_max in fixed
increments dq (:func:`granular.compare.run_increments`). The reference is GQSM with
tight path following (newton_tol 1e-13, max_move 0.01). For each setting:

* cost: CPU seconds per unit q (process time, summed over the samples, / (samples q_max));
* KS distance of the pooled Delta eps22 distribution from the reference's
  (scipy.stats.ks_2samp), and the same over the increments with C > 0;
* error of eps22(q) at q = 0.05, 0.1, 0.2: |eps22 - eps22_ref| averaged over the
  samples, eps22 summed from the increments (from each driver's state after reset,
  so MD's reset compression is left out, its elastic part under q is not).

Prints a table, writes benchmarks/results/tradeoff.json and the plot (cost against
error, one curve per method; ``--plot ''``: none; none either when q_max < 0.05, below
the first q of the eps22 errors).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from benchmarks.common import result_path, sample, write_json
from granular.compare import IncrementRecord, ks_tests, run_increments

REFERENCE = "gqsm:newton_tol=1e-13:max_move=0.01"
Q_CHECK = (0.05, 0.1, 0.2)


def eps22_at(rec: IncrementRecord, n_samples: int, dq: float, q: float) -> np.ndarray:
    """eps22(q) of every sample (NaN where the run stopped before q)."""
    d = np.asarray(rec.deps22)
    s = np.asarray(rec.sample)
    k = int(round(q / dq))
    out = np.full(n_samples, np.nan)
    for i in range(n_samples):
        di = d[s == i]
        if len(di) >= k:
            out[i] = float(np.sum(di[:k]))
    return out


def row(method: str, setting: str, rec: IncrementRecord, ref: IncrementRecord,
        n_samples: int, q_max: float, dq: float) -> dict:
    errs = {}
    for q in Q_CHECK:
        if q <= q_max + 1e-12:
            e = np.abs(eps22_at(rec, n_samples, dq, q) - eps22_at(ref, n_samples, dq, q))
            errs[f"err_eps22_{q:g}"] = float(np.nanmean(e)) if np.any(np.isfinite(e)) \
                else math.nan
    ks = ks_tests({"reference": ref, "setting": rec})["setting"]
    return {"method": method, "setting": setting, "spec": rec.label,
            "cpu_s_per_q": rec.cpu_s / (n_samples * q_max), "cpu_s": rec.cpu_s,
            "ks_deps22": ks["deps22_stat"], "ks_rearranging": ks["rearr_stat"],
            "increments": len(rec.deps22), "unconverged": rec.unconverged,
            "failures": len(rec.failures), **errs}


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    err_key = max((k for k in rows[0] if k.startswith("err_eps22_")),
                  key=lambda k: float(k.rsplit("_", 1)[1]))
    for ax, key, label in ((axes[0], "ks_deps22", r"KS distance of $\Delta\varepsilon_{22}$"),
                           (axes[1], err_key, f"|eps22 error| at q = {err_key.rsplit('_', 1)[1]}")):
        groups: dict[str, list[dict]] = {}
        for r in rows:
            name = r["method"] if r["method"] != "md" else f"md K_N={r['k_n']:g}"
            groups.setdefault(name, []).append(r)
        for name, rs in groups.items():
            x = [max(r[key], 1e-12) for r in rs]
            y = [r["cpu_s_per_q"] for r in rs]
            ax.loglog(x, y, "o-" if len(rs) > 1 else "s", label=name)
            if name.startswith("md"):
                for r, xi, yi in zip(rs, x, y, strict=True):
                    ax.annotate(f"{r['tol']:g}", (xi, yi), fontsize=7)
        ax.set_xlabel(label + " vs tight GQSM (0 drawn at 1e-12)")
        ax.set_ylabel("CPU s per unit q")
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--samples", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--q-max", type=float, default=0.2)
    ap.add_argument("--dq", type=float, default=1e-3)
    ap.add_argument("--k-n", type=float, nargs="*", default=[1e3, 1e4, 1e5, 1e6],
                    help="MD stiffnesses (none: no MD runs)")
    ap.add_argument("--tol", type=float, nargs="+", default=[1e-3, 1e-4, 1e-5, 1e-6])
    ap.add_argument("--gqsm-tol", type=float, nargs="+", default=[1e-8, 1e-10, 1e-13],
                    help="GQSM newton_tol values (path closure tolerance on |h|)")
    ap.add_argument("--plot", default="docs/tradeoff.png", help="the figure ('': none)")
    args = ap.parse_args(argv)

    packings = [sample(args.n, args.seed + k) for k in range(args.samples)]
    jobs = [("gqsm", f"newton_tol={t:g}", f"gqsm:newton_tol={t:g}", {"tol": t})
            for t in args.gqsm_tol]
    jobs.append(("asd", "default", "asd", {}))
    jobs += [("md", f"k_n={k:g} tol={t:g}", f"md:k_n={k:g}:tol={t:g}", {"k_n": k, "tol": t})
             for k in args.k_n for t in args.tol]
    load0 = os.getloadavg()
    ref = run_increments(REFERENCE, packings, args.q_max, args.dq)
    rows = []
    for method, setting, spec, extra in tqdm(jobs, desc="tradeoff"):
        rec = run_increments(spec, packings, args.q_max, args.dq)
        rows.append({**row(method, setting, rec, ref, len(packings), args.q_max, args.dq),
                     **extra})
    keys = [k for k in rows[0] if k.startswith("err_eps22_")]
    head = f"{'method':6s} {'setting':22s} {'CPU s/q':>9s} {'KS deps22':>9s} {'KS C>0':>7s} " \
        + " ".join(f"{'err@' + k.rsplit('_', 1)[1]:>10s}" for k in keys) + "  unconv fail"
    print(f"N = {args.n}, {args.samples} samples, dq = {args.dq:g}, q <= {args.q_max:g}; "
          f"reference {REFERENCE}: {ref.cpu_s / (len(packings) * args.q_max):.2f} CPU s/q")
    print(head)
    for r in rows:
        print(f"{r['method']:6s} {r['setting']:22s} {r['cpu_s_per_q']:9.2f} "
              f"{r['ks_deps22']:9.3f} {r['ks_rearranging']:7.3f} "
              + " ".join(f"{r[k]:10.2e}" for k in keys)
              + f"  {r['unconverged']:6d} {r['failures']:4d}")
    title = (f"N = {args.n}, {args.samples} samples, dq = {args.dq:g} to q = {args.q_max:g} "
             f"(reference: {REFERENCE})")
    if args.plot and keys:
        plot(rows, Path(args.plot), title)
        print(f"wrote {args.plot}")
    out = write_json(result_path("tradeoff.json"), {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"), "args": vars(args),
        "load_average": {"start": load0, "end": os.getloadavg()}, "reference": REFERENCE,
        "reference_cpu_s_per_q": ref.cpu_s / (len(packings) * args.q_max), "rows": rows})
    print(f"wrote {out}")
    return rows


if __name__ == "__main__":
    main()
