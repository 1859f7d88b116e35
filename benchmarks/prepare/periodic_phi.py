"""Packing fraction of prepared samples: the periodic cell against the box.

For each size and seed, ``prepare(n, seed)`` in the box and ``prepare(n, seed,
boundary="periodic")`` in the periodic cell (same diameters, uniform in [0.5, 1], same
protocol); prints phi = sum(pi R^2) / (L1 L2) of each, the isostaticity verdict, the
contact count against 2N' + 2 (box) or 2N' (cell), the rattlers' fraction of the discs,
the fraction of discs with |psi6| > 0.7 (granular.analysis.order) and the preparation
time, and writes ``benchmarks/results/prepare_periodic_phi.json``. Wall layers lower phi
in the box; the cell has none.

Usage::

    .venv/bin/python -m benchmarks.prepare.periodic_phi --sizes 64 128 256 --seeds 0 1 2
    .venv/bin/python -m benchmarks.prepare.periodic_phi --sizes 1024 1936 3025 4900 --seeds 0 1
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks.common import command, machine, result_path, write_json


def one(n: int, seed: int, boundary: str) -> dict:
    """Prepare one sample and report its packing fraction, isostatic counts, rattlers and
    bond order."""
    from granular.analysis.order import bond_order
    from granular.prepare import prepare
    from granular.statics import isostaticity

    t0 = time.perf_counter()
    pk = prepare(n, seed, boundary=boundary)
    elapsed = time.perf_counter() - t0
    rep = isostaticity(pk, 1.0)
    return {"n": n, "seed": seed, "boundary": boundary,
            "phi": float(np.pi * np.sum(pk.radii**2) / np.prod(pk.lengths)),
            "isostatic": bool(rep.isostatic), "n_contacts": rep.n_contacts,
            "n_required": rep.n_required, "n_rattlers": rep.n_rattlers,
            "rattler_fraction": rep.n_rattlers / n,
            "ordered_fraction": bond_order(pk).ordered_fraction, "time_s": elapsed}


def main(argv: list[str] | None = None) -> list[dict]:
    """Run, print the table, write the JSON; return the rows."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 256])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args(argv)
    rows = [one(n, s, b) for n in args.sizes for s in args.seeds
            for b in ("walls", "periodic")]
    print(f"{'N':>5} {'seed':>4} {'boundary':>9} {'phi':>7} {'N_c':>5} {'needed':>6}"
          f" {'isostatic':>9} {'rattlers':>8} {'ordered':>7} {'time s':>7}")
    for r in rows:
        print(f"{r['n']:>5} {r['seed']:>4} {r['boundary']:>9} {r['phi']:>7.4f}"
              f" {r['n_contacts']:>5} {r['n_required']:>6} {str(r['isostatic']):>9}"
              f" {r['rattler_fraction']:>8.3f} {r['ordered_fraction']:>7.3f}"
              f" {r['time_s']:>7.1f}")
    for n in args.sizes:
        for b in ("walls", "periodic"):
            mine = [r for r in rows if r["n"] == n and r["boundary"] == b]
            print(f"N = {n} {b}: over {len(mine)} seeds, mean phi "
                  f"{np.mean([r['phi'] for r in mine]):.4f}, rattlers "
                  f"{np.mean([r['rattler_fraction'] for r in mine]):.3f}, ordered "
                  f"{np.mean([r['ordered_fraction'] for r in mine]):.3f}")
    path = write_json(result_path("prepare_periodic_phi.json"),
                      {"command": command("benchmarks.prepare.periodic_phi", argv),
                       "machine": machine(), "rows": rows})
    print(f"wrote {path}")
    return rows


if __name__ == "__main__":
    main()
