"""How the work of GQSM grows with N, measured over the samples of a finished ensemble.

Usage: python -m benchmarks.ensembles.cost FOLDER [--driver gqsm] [--boot 2000]
       [--min-samples 2] [--out ensemble_cost.json]

Reads every finished run of ``driver`` (status "done") in FOLDER, an ensemble folder
(``runs/*.json`` and their event logs or archived copies) or an archive folder
(``granular reproduce --archive``), and tabulates, per N, the means over samples of:
events (with the standard error of their mean, ``± sem``), moves (iterations of GQSM
steps 2-3, the ``iterations`` column), contacts lost, the largest cascade (moves of the
sample's largest event), and the derived ratios moves per event and moves per contact
lost. These counts do not depend on the machine or its load, unlike times. Each
quantity is fitted as a power of N, log(mean) = a + b log N, by least squares over the
sizes, with a 68 % bootstrap interval for b from resampling the samples of each size.
Sizes with fewer than ``--min-samples`` finished samples are tabulated but left out of
the fits (one sample has no spread to resample). CPU seconds
per sample (median and range) and CPU milliseconds per move (pooled over those
samples) are tabulated where the runs recorded them: ``cpu_s_total`` in their status
(every attempt together), or ``cpu_s`` of a run that was not resumed.
Prints a table and writes ``benchmarks/results/ensemble_cost.json``.

    .venv/bin/python -m benchmarks.ensembles.cost paper/ensemble   # the paper preset's folder
    .venv/bin/python -m benchmarks.ensembles.cost results/paper    # its archive
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy import stats

from benchmarks.common import result_path, write_json
from granular.ensemble import SampleSpec, run_increments
from granular.io.archive import read_archived

COLUMNS = ("events", "moves", "lost", "largest")
QUANTITIES = {"moves per event": ("moves", "events"),
              "moves per contact lost": ("moves", "lost"),
              "events": ("events", None), "contacts lost": ("lost", None),
              "largest cascade": ("largest", None)}


def finished_runs(folder: Path, driver: str = "gqsm") -> dict[tuple[int, int], tuple]:
    """(N, seed) -> (status, SampleIncrements) of every run of ``driver`` that is done in
    ``folder``, an ensemble folder or an archive folder."""
    out = {}
    if (folder / "runs").is_dir():
        for status_file in sorted((folder / "runs").glob(f"{driver}-N*-s*.json")):
            if status_file.name.endswith(".progress.json"):
                continue
            status = json.loads(status_file.read_text())
            spec = SampleSpec(int(status["n"]), int(status["seed"]), driver,
                              size_ratio=float(status.get("size_ratio", 0.5)))
            if status.get("status") == "done":
                out[(spec.n, spec.seed)] = (status, run_increments(folder, spec, status))
    else:
        for path in sorted(folder.glob(f"{driver}-N*-s*.h5")):
            status, increments = read_archived(path)
            if status.get("status") == "done":
                out[(int(status["n"]), int(status["seed"]))] = (status, increments)
    return dict(sorted(out.items()))


def sample_counts(folder: Path, driver: str) -> dict[int, dict[str, list[float]]]:
    """Per N, the per-sample counts of :data:`COLUMNS` of the finished runs of ``driver``
    in ``folder``; ``cpu_s`` where recorded, and ``cpu_moves``, the moves of those runs."""
    out: dict[int, dict[str, list[float]]] = {}
    for (n, _), (status, increments) in finished_runs(folder, driver).items():
        moves, lost = increments.iterations, increments.c
        row = out.setdefault(n, {k: [] for k in (*COLUMNS, "cpu_s", "cpu_moves")})
        row["events"].append(float(len(moves)))
        row["moves"].append(float(moves.sum()))
        row["lost"].append(float(lost.sum()))
        row["largest"].append(float(moves.max(initial=0)))
        cpu = status.get("cpu_s_total")  # every attempt at the sample, resumes included
        if cpu is None and not status.get("resumed", False):
            cpu = status.get("cpu_s")
        if cpu is not None:
            row["cpu_s"].append(float(cpu))
            row["cpu_moves"].append(float(moves.sum()))
    return out


def standard_error(values: list[float]) -> float:
    """The standard error of the mean, s / sqrt(n) (s with n - 1); NaN for one value."""
    return float(stats.sem(values)) if len(values) > 1 else float("nan")


def ratio_of_means(row: dict[str, list[float]], num: str, den: str | None,
                   pick: np.ndarray | None = None) -> float:
    """mean(row[num]) / mean(row[den]) over the samples ``pick`` (all by default), the
    ratio of the pooled counts; the mean of row[num] alone when ``den`` is None."""
    x = np.asarray(row[num])
    pick = np.arange(len(x)) if pick is None else pick
    top = float(x[pick].mean())
    return top if den is None else top / float(np.asarray(row[den])[pick].mean())


def growth_exponent(sizes: list[int], values: list[float]) -> float:
    """b of the least-squares fit log(values) = a + b log(sizes)."""
    return float(np.polyfit(np.log(sizes), np.log(values), 1)[0])


def fit_growth(counts: dict[int, dict[str, list[float]]], boot: int, seed: int = 0
               ) -> dict[str, dict[str, float]]:
    """For each quantity of :data:`QUANTITIES`: its growth exponent with N and a 68 % bootstrap
    interval (samples resampled within each size)."""
    sizes = list(counts)
    rng = np.random.default_rng(seed)
    fits = {}
    for name, (num, den) in QUANTITIES.items():
        b = growth_exponent(sizes, [ratio_of_means(counts[n], num, den) for n in sizes])
        draws = []
        for _ in range(boot):
            vals = [ratio_of_means(counts[n], num, den,
                                   rng.integers(0, len(counts[n][num]), len(counts[n][num])))
                    for n in sizes]
            draws.append(growth_exponent(sizes, vals))
        lo, hi = np.percentile(draws, [16, 84])
        fits[name] = {"exponent": b, "lo": float(lo), "hi": float(hi)}
    return fits


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="an ensemble folder (holds runs/) or an archive")
    ap.add_argument("--driver", default="gqsm")
    ap.add_argument("--boot", type=int, default=2000, help="bootstrap resamples")
    ap.add_argument("--min-samples", type=int, default=2,
                    help="sizes with fewer finished samples stay out of the fits")
    ap.add_argument("--out", default="ensemble_cost.json", help="file name in benchmarks/results")
    args = ap.parse_args(argv)
    counts = sample_counts(args.folder, args.driver)
    fitted = {n: row for n, row in counts.items() if len(row["moves"]) >= args.min_samples}
    if len(fitted) < 2:
        raise SystemExit(f"{args.folder}: finished {args.driver} runs of at least two sizes "
                         f"with {args.min_samples} samples each are needed, found "
                         + ", ".join(f"N = {n}: {len(r['moves'])}" for n, r in counts.items()))
    print(f"{'N':>6} {'samples':>7} {'events':>8} {'± sem':>6} {'moves':>9} {'lost':>7} "
          f"{'largest':>8} {'moves/event':>11} {'moves/lost':>10} {'CPU s (runs)':>14} "
          f"{'CPU s range':>13} {'ms/move':>8}")
    rows = []
    for n, row in counts.items():
        mean = {k: float(np.mean(row[k])) for k in COLUMNS}
        sem = {f"{k}_sem": standard_error(row[k]) for k in COLUMNS}
        cpu_s = np.asarray(row["cpu_s"])
        cpu = dict.fromkeys(("cpu_s_median", "cpu_s_min", "cpu_s_max", "cpu_ms_per_move"))
        shown = ("-", "-", "-")
        if cpu_s.size:
            cpu = {"cpu_s_median": float(np.median(cpu_s)), "cpu_s_min": float(cpu_s.min()),
                   "cpu_s_max": float(cpu_s.max()),
                   "cpu_ms_per_move": 1e3 * float(cpu_s.sum()) / sum(row["cpu_moves"])}
            shown = (f"{cpu['cpu_s_median']:.0f} ({cpu_s.size})",
                     f"{cpu['cpu_s_min']:.0f}-{cpu['cpu_s_max']:.0f}",
                     f"{cpu['cpu_ms_per_move']:.2f}")
        print(f"{n:>6} {len(row['moves']):>7} {mean['events']:>8.1f} "
              f"{sem['events_sem']:>6.1f} {mean['moves']:>9.0f} "
              f"{mean['lost']:>7.0f} {mean['largest']:>8.0f} "
              f"{mean['moves'] / mean['events']:>11.1f} {mean['moves'] / mean['lost']:>10.1f} "
              f"{shown[0]:>14} {shown[1]:>13} {shown[2]:>8}")
        rows.append({"n": n, "samples": len(row["moves"]), **mean, **sem, **cpu,
                     "cpu_s_runs": int(cpu_s.size)})
    fits = fit_growth(fitted, args.boot)
    print(f"\ngrowth with N over N = {', '.join(map(str, fitted))} "
          f"(68 % bootstrap interval):")
    for name, fit in fits.items():
        print(f"  {name:<24} N^{fit['exponent']:.2f}  [{fit['lo']:.2f}, {fit['hi']:.2f}]")
    record = {"folder": args.folder.name, "rows": rows, "fitted_sizes": list(fitted),
              "fits": fits}
    write_json(result_path(args.out), record)
    return record


if __name__ == "__main__":
    main()
