"""The two opening rules of GQSM compared: the cost of a cascade, and the statistics of
whole ensembles.

Usage: python -m benchmarks.gqsm.opening_rules cascade [--n 1024] [--seed 0]
           [--q-start 0.168] [--dq 1e-3] [--repeats 2] [--pricing 16]
       python -m benchmarks.gqsm.opening_rules ensembles TRACTION_FOLDER STEEPEST_FOLDER

``cascade``: runs one sample to ``q_start`` (not timed), then the next increment from
the same checkpoint with ``opening="traction"`` (the paper's rule) and
``opening="steepest"`` (once for each value of ``--pricing``, the number of tractions it
scores), alternated in one process (reversed order every other repeat) so that all see
the same machine load. Prints, per run, the moves, CPU s, ms per move,
and where the increment ends: W, the axial strain step d eps22 and the contacts lost.
Writes benchmarks/results/opening_cascade_N{n}.json.

``ensembles``: two ensemble folders of the same samples, one run with each rule (for
example ``granular reproduce ... --option opening=steepest`` with the first folder's
``samples/`` linked into it). For every size both hold, over the samples finished in
both (an ensemble folder or an archive, as ``benchmarks.ensembles.cost`` reads them):
moves per sample, the axial strain eps22 reached at the end, the median and mean
of the pooled d eps22, its tail exponent mu (``granular.analysis.scaling.fit_tail``:
maximum likelihood above the KS-chosen x_min, then again for both rules above the larger
of their two x_min), and the two-sample Kolmogorov-Smirnov test (scipy.stats.ks_2samp)
between the rules' pooled dq, d eps22 and contacts-lost distributions. Writes
benchmarks/results/opening_ensembles.json.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from scipy import stats

from benchmarks.common import loaded_gqsm, result_path, work, write_json
from benchmarks.ensembles.cost import finished_runs
from benchmarks.gqsm.cascade import cascade_parser
from granular.analysis.scaling import fit_tail
from granular.drivers.gqsm import GQSMDriver


def cascade(args) -> dict:
    """Time the increment after ``q_start`` with each opening rule, alternated."""
    packing, loading, driver = loaded_gqsm(args.n, args.seed, args.q_start, args.dq)
    saved = driver.checkpoint()
    rules = [("traction", {"opening": "traction"})] + [
        (f"steepest/{p}", {"opening": "steepest", "pricing": p}) for p in args.pricing]
    rows = []
    for rep in range(args.repeats):
        for rule, options in rules if rep % 2 == 0 else rules[::-1]:
            d = GQSMDriver(**options)
            d.reset(packing, loading, 0.0)
            d.restore(saved)
            l2 = float(d.u[-1])
            c0, m0 = time.process_time(), d.moves_done
            evs = list(d.advance(args.q_start + args.dq))
            cpu, moves = time.process_time() - c0, d.moves_done - m0
            rows.append({"opening": rule, "repeat": rep, "moves": moves, "cpu_s": cpu,
                         "ms_per_move": 1e3 * cpu / max(moves, 1), "events": len(evs),
                         "W": work(d), "deps22": (l2 - float(d.u[-1])) / loading.lengths0[1],
                         "lost": sum(len(e.lost) for e in evs)})
            r = rows[-1]
            print(f"{rule:>12s} run {rep}: {moves} moves in {len(evs)} events, {cpu:.1f} CPU s "
                  f"({r['ms_per_move']:.2f} ms per move); W {r['W']:.9f}, d eps22 "
                  f"{r['deps22']:.3e}, {r['lost']} contacts lost", flush=True)
    med = {rule: float(np.median([r["cpu_s"] for r in rows if r["opening"] == rule]))
           for rule, _ in rules}
    print("\nmedian CPU s: " + ", ".join(
        f"{rule} {cpu:.1f} ({med['traction'] / cpu:.2f}x faster than traction)"
        for rule, cpu in med.items()))
    record = {"n": args.n, "seed": args.seed, "q_start": args.q_start, "runs": rows,
              "median_cpu_s": med}
    write_json(result_path(f"opening_cascade_N{args.n}.json"), record)
    return record


def _mean(mean: float, sem: float) -> str:
    """'mean ± sem', or 'mean (1 sample)' where there is no spread to measure (nan)."""
    return f"{mean:.4f} (1 sample)" if np.isnan(sem) else f"{mean:.4f} ± {sem:.4f}"


def ensembles(traction: Path, steepest: Path) -> dict:
    """Compare two ensembles of the same samples, run with the two opening rules."""
    runs = {rule: {key: inc for key, (_, inc) in finished_runs(folder).items()}
            for rule, folder in (("traction", traction), ("steepest", steepest))}
    both = sorted(set(runs["traction"]) & set(runs["steepest"]))
    if not both:
        raise SystemExit("the two folders have no finished sample in common")
    sizes = sorted({n for n, _ in both})
    print("| N | samples | moves per sample, traction / steepest | eps22 at the end, "
          "traction / steepest | mu of d eps22 (tail events), traction / steepest | "
          "mu above a common x_min, traction / steepest (x_min) | KS p: dq | "
          "KS p: d eps22 | KS p: contacts lost |\n|---:|---:|---|---|---|---|---:|---:|---:|")
    table = []
    for n in sizes:
        seeds = [s for m, s in both if m == n]
        data = {rule: [runs[rule][(n, s)] for s in seeds] for rule in runs}
        row = {"n": n, "samples": len(seeds)}
        for rule, logs in data.items():
            moves = np.array([log.columns["iterations"].sum() for log in logs], float)
            final = np.array([log.steps_eps22[-1] if len(log.steps_eps22) else np.nan
                              for log in logs])
            deps22 = np.concatenate([log.columns["deps22"] for log in logs])
            tail = fit_tail(deps22)
            row[rule] = {"moves_mean": float(moves.mean()), "mu": tail.mu,
                         "deps22_median": float(np.median(deps22)),
                         "deps22_mean": float(deps22.mean()),
                         "mu_err": tail.sigma, "tail_events": tail.n_tail, "xmin": tail.xmin,
                         "eps22_mean": float(final.mean()),
                         "eps22_sem": float(final.std(ddof=1) / np.sqrt(len(final)))
                         if len(final) > 1 else float("nan")}
        # the KS-chosen x_min can differ by a decade between the rules: refit both above
        # the larger of the two
        common = max(row["traction"]["xmin"], row["steepest"]["xmin"])
        for rule, logs in data.items():
            tail = fit_tail(np.concatenate([log.columns["deps22"] for log in logs]),
                            xmin=common)
            row[rule].update(mu_common=tail.mu, mu_common_err=tail.sigma,
                             tail_common=tail.n_tail)
        row["xmin_common"] = common
        for col in ("dq", "deps22", "c"):  # c: the contacts lost
            a, b = (np.concatenate([log.columns[col] for log in data[rule]]) for rule in runs)
            res = stats.ks_2samp(a, b)
            row[f"ks_{col}"] = {"D": float(res.statistic), "p": float(res.pvalue),
                                "events": [len(a), len(b)]}
        table.append(row)
        t, s = row["traction"], row["steepest"]
        print(f"| {n} | {len(seeds)} | {t['moves_mean']:.0f} / {s['moves_mean']:.0f} | "
              f"{_mean(t['eps22_mean'], t['eps22_sem'])} / "
              f"{_mean(s['eps22_mean'], s['eps22_sem'])} | "
              f"{t['mu']:.3f} ± {t['mu_err']:.3f} ({t['tail_events']}) / "
              f"{s['mu']:.3f} ± {s['mu_err']:.3f} ({s['tail_events']}) | "
              f"{t['mu_common']:.3f} ± {t['mu_common_err']:.3f} / "
              f"{s['mu_common']:.3f} ± {s['mu_common_err']:.3f} ({common:.2g}) | "
              + " | ".join(f"{row[f'ks_{c}']['p']:.2g} (D {row[f'ks_{c}']['D']:.3f})"
                           for c in ("dq", "deps22", "c")) + " |")
    print("\n| N | median d eps22, traction / steepest | mean d eps22, traction / steepest |"
          "\n|---:|---|---|")
    for row in table:
        t, s = row["traction"], row["steepest"]
        print(f"| {row['n']} | {t['deps22_median']:.3g} / {s['deps22_median']:.3g} | "
              f"{t['deps22_mean']:.3g} / {s['deps22_mean']:.3g} |")
    record = {"traction": traction.name, "steepest": steepest.name, "sizes": table}
    write_json(result_path("opening_ensembles.json"), record)
    return record


def main(argv: list[str] | None = None) -> dict:
    ap = cascade_parser(__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("cascade", "ensembles"))
    ap.add_argument("folders", nargs="*", type=Path,
                    help="ensembles: the traction folder, then the steepest one")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--pricing", type=int, nargs="+", default=[16],
                    help="cascade: the pricing values of the steepest rule to run")
    args = ap.parse_args(argv)
    if args.mode == "cascade":
        return cascade(args)
    if len(args.folders) != 2:
        ap.error("ensembles needs two folders: traction, then steepest")
    return ensembles(*args.folders)


if __name__ == "__main__":
    main()
