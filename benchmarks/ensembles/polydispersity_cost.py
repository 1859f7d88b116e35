"""What the polydispersity preset costs: prepare and GQSM per diameter distribution.

Usage: python -m benchmarks.ensembles.polydispersity_cost [--sizes 1024]
       [--seeds 0 1] [--diameters 0.5,1 0.8,1 0.25,1] [--q-max 0.2]
       [--archive results/paper] [--out polydispersity_cost.json] [--prepare-only]

For each distribution, size and seed: prepares the sample (wall and CPU seconds, MD
steps), measures its packing fraction, bond order (the fraction of discs with
|psi6| > 0.7, granular.analysis.order) and rattlers (their fraction of the discs and
their mean diameter over the sample's, granular.statics.force_network), and (unless
``--prepare-only``) runs GQSM on it from q = 0 to ``--q-max``
(``granular.ensemble.run_sample``: CPU seconds, events, moves). The default
distribution, (0.5, 1), is the baseline measured in the same run.

Projection to the preset: the archive of the paper preset (``--archive``, diameters
(0.5, 1), q to 0.2, the preset's sizes and more) gives the mean CPU of a sample per
size, and its mean moves to ``--q-max`` and to 0.2. A distribution's CPU per sample is
the archive's times its mean GQSM CPU over the baseline's, both measured here at the
largest size run (with ``--q-max 0.2``, the whole run; a smaller ``--q-max`` assumes
the same share of the work before it). The preset's projected cost is the sum over
its sizes of sample count times that CPU per sample.
Prints a table and writes ``benchmarks/results/polydispersity_cost.json``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import command, machine, result_path, write_json
from granular.analysis.order import bond_order
from granular.cli import parse_diameters
from granular.ensemble import SampleSpec, run_increments, run_sample, sample_path
from granular.io.archive import read_archived
from granular.prepare import prepare
from granular.reproduce import PRESETS
from granular.statics import force_network

MODULE = "benchmarks.ensembles.polydispersity_cost"


def measure(n: int, seed: int, size_ratio: float, q_max: float, run: bool = True) -> dict:
    """Prepare (n, seed) with diameters uniform in [size_ratio, 1], then (with ``run``) run
    GQSM on it to ``q_max``."""
    spec = SampleSpec(n, seed, "gqsm", q_max, 1e-3, size_ratio=size_ratio)
    stats: dict = {}
    t0, c0 = time.perf_counter(), time.process_time()
    packing = prepare(n, seed=seed, size_ratio=size_ratio, stats=stats)
    prep_wall, prep_cpu = time.perf_counter() - t0, time.process_time() - c0
    order = bond_order(packing)
    phi = float(np.pi * np.sum(packing.radii ** 2) / np.prod(packing.lengths))
    rattler = force_network(packing, (1.0, 1.0)).rattler
    prepared = {"n": n, "seed": seed, "size_ratio": size_ratio, "phi": phi,
                "ordered_fraction": order.ordered_fraction, "mean_abs_psi6": order.mean_abs,
                "rattler_fraction": float(rattler.mean()),
                "rattler_diameter": float(packing.radii[rattler].mean() / packing.radii.mean())
                if rattler.any() else float("nan"),
                "prepare_wall_s": prep_wall, "prepare_cpu_s": prep_cpu,
                "md_steps": stats.get("md_steps"), "fire_steps": stats.get("fire_steps"),
                "attempts": stats.get("attempts")}
    if not run:
        return prepared
    with tempfile.TemporaryDirectory() as tmp:
        path = sample_path(Path(tmp), spec)
        path.parent.mkdir(parents=True)
        packing.save(path)
        status = run_sample(spec, tmp)
        inc = run_increments(Path(tmp), spec, status)
    moves = int(np.sum(inc.columns["iterations"]))
    return {**prepared, "status": status["status"],
            "gqsm_cpu_s": float(status["cpu_s"]), "events": int(status["events"]),
            "moves": moves,
            "ms_per_move": 1e3 * float(status["cpu_s"]) / moves if moves else float("nan")}


def archive_ratios(archive: Path, q_max: float) -> dict[int, dict]:
    """Per size of the archive: samples, mean moves to q = 0.2 and to ``q_max``, their
    ratio, and the median and total CPU seconds per sample (``cpu_s_total``)."""
    by: dict[int, dict[str, list]] = {}
    for path in sorted(archive.glob("gqsm-N*-s*.h5")):
        status, inc = read_archived(path)
        if status.get("status") != "done":
            continue
        row = by.setdefault(int(status["n"]), {"all": [], "early": [], "cpu": []})
        it, q = inc.columns["iterations"], inc.columns["q"]
        row["all"].append(float(np.sum(it)))
        row["early"].append(float(np.sum(it[q <= q_max * (1 + 1e-12)])))
        if status.get("cpu_s_total") is not None:
            row["cpu"].append(float(status["cpu_s_total"]))
    return {n: {"samples": len(r["all"]), "moves": float(np.mean(r["all"])),
                "moves_early": float(np.mean(r["early"])),
                "ratio": float(np.mean(r["all"]) / max(np.mean(r["early"]), 1.0)),
                "cpu_s_median": float(np.median(r["cpu"])) if r["cpu"] else float("nan"),
                "cpu_s_mean": float(np.mean(r["cpu"])) if r["cpu"] else float("nan")}
            for n, r in sorted(by.items())}


def project(rows: list[dict], ref: dict[int, dict], baseline: float) -> dict:
    """Projected CPU hours of the polydispersity preset per distribution (module
    docstring): the archive's mean CPU per sample of each size times the distribution's
    mean CPU over the baseline's, measured here at the largest size run (``cpu_h``); and
    times its mean moves over the archive's (``cpu_h_by_archive_moves``: the archive's
    mean is over all its samples of that size, the baseline's over the few run here)."""
    preset = PRESETS["polydispersity"]
    top = max(r["n"] for r in rows)

    def mean(d: float, key: str) -> float:
        return float(np.mean([r[key] for r in rows if r["size_ratio"] == d and r["n"] == top]))

    out = {}
    base_moves = mean(baseline, "moves")
    for d in sorted({r["size_ratio"] for r in rows}):
        factor = mean(d, "gqsm_cpu_s") / mean(baseline, "gqsm_cpu_s")
        per = {str(n): {"samples": count, "cpu_s_per_sample": ref[n]["cpu_s_mean"] * factor}
               for n, count in zip(preset.sizes, preset.samples, strict=True) if n in ref}
        mine = [r for r in rows if r["size_ratio"] == d and r["n"] == top]
        moves, cpu = sum(r["moves"] for r in mine), sum(r["gqsm_cpu_s"] for r in mine)
        key = f"{d:g},1"
        out[key] = {
            "n": top, "cpu_factor": factor,
            "moves_factor": mean(d, "moves") / base_moves if base_moves else float("nan"),
            "mean_cpu_s": mean(d, "gqsm_cpu_s"), "mean_moves": mean(d, "moves"),
            "mean_events": mean(d, "events"), "ms_per_move": 1e3 * cpu / max(moves, 1),
            "sizes": per, "cpu_h": sum(v["samples"] * v["cpu_s_per_sample"]
                                       for v in per.values()) / 3600,
            # the same scaled by the mean moves over the archive's (all its samples)
            "archive_moves_factor": mean(d, "moves") / ref[top]["moves"] if top in ref
            else float("nan")}
        out[key]["cpu_h_by_archive_moves"] = (out[key]["cpu_h"] / factor
                                              * out[key]["archive_moves_factor"])
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1024])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--diameters", nargs="+", default=["0.5,1", "0.8,1", "0.25,1"])
    ap.add_argument("--q-max", type=float, default=0.2)
    ap.add_argument("--archive", type=Path, default=Path("results/paper"))
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--prepare-only", action="store_true",
                    help="prepare and measure the samples, run no GQSM, project nothing")
    args = ap.parse_args(argv)
    out = args.out or result_path("polydispersity_cost.json")
    dists = [parse_diameters(d) for d in args.diameters]
    ref = archive_ratios(args.archive, args.q_max) if args.archive.is_dir() else {}
    rows: list[dict] = []
    print(f"{'diameters':>10} {'N':>5} {'seed':>4} {'phi':>6} {'psi6>0.7':>8} {'rattlers':>8} "
          f"{'d_r/<d>':>7} {'prep s':>7} "
          f"{'GQSM cpu s':>10} {'events':>6} {'moves':>6} {'ms/move':>7}", flush=True)
    for seed in args.seeds:  # every distribution's first seed first: a stop leaves all
        for n in args.sizes:
            for d in dists:
                r = measure(n, seed, d, args.q_max, run=not args.prepare_only)
                rows.append(r)
                line = (f"{d:g},1".rjust(10) + f" {n:5d} {seed:4d} {r['phi']:6.4f} "
                        f"{r['ordered_fraction']:8.3f} {r['rattler_fraction']:8.3f} "
                        f"{r['rattler_diameter']:7.3f} {r['prepare_wall_s']:7.1f}")
                if not args.prepare_only:
                    line += (f" {r['gqsm_cpu_s']:10.1f} {r['events']:6d} {r['moves']:6d} "
                             f"{r['ms_per_move']:7.2f}")
                print(line, flush=True)
                write_json(out, {"command": command(MODULE, argv), "machine": machine(),
                                 "q_max": args.q_max, "rows": rows, "archive": ref})
    baseline = 0.5 if 0.5 in dists else dists[0]
    projection = project(rows, ref, baseline) if ref and not args.prepare_only else {}
    for d, p in projection.items():
        print(f"diameters {d}, N = {p['n']}: mean {p['mean_cpu_s']:.1f} CPU s, "
              f"{p['mean_moves']:.0f} moves, {p['mean_events']:.0f} events to q = "
              f"{args.q_max:g} ({p['cpu_factor']:.2f} x the baseline's CPU, "
              f"{p['moves_factor']:.2f} x its moves; {p['ms_per_move']:.2f} ms/move pooled); "
              f"projected preset: {p['cpu_h']:.2f} CPU h, {p['cpu_h_by_archive_moves']:.2f} "
              "with moves against the archive's", flush=True)
    write_json(out, {"command": command(MODULE, argv), "machine": machine(),
                     "q_max": args.q_max, "rows": rows, "archive": ref,
                     "projection": projection})
    return {"rows": rows, "projection": projection}


if __name__ == "__main__":
    main()
