"""One seed between walls and in a periodic cell: packing, isostatic count, staircase.

Prepares the sample of one seed twice, in the box with four walls (the paper's) and in a
periodic cell, loads both biaxially with GQSM and prints, for each boundary, the
packing fraction, the isostatic count (N_c = 2N' + 2 in the box, 2N' in the cell: the
cell has no walls but two free lengths and two translations), the rearrangements, the
final strain and the check of the final state. Walls order and loosen the discs near
them, so a small box packs looser than the cell (docs/results.md, "The bulk preset").

Run: python examples/cell_vs_box.py [--n 256] [--seed 0] [--q-max 0.1] [-o out]
Writes OUT/cell_vs_box.png (the two staircases eps22(q)).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import granular


def staircase(packing: granular.Packing, q_max: float, dq: float,
              seed: int) -> tuple[np.ndarray, np.ndarray, int, granular.Packing]:
    """GQSM from q = 0 to ``q_max`` in steps ``dq``: (q, eps22) after each step (the
    reset state first), the number of events and the final state."""
    env = granular.BiaxialEnv(packing, driver="gqsm")
    obs, _ = env.reset(seed=seed)
    rows = [(float(obs["q"]), float(obs["eps22"]))]
    for _ in range(int(round(q_max / dq))):
        obs, _, terminated, _, info = env.step(dq)
        rows.append((float(obs["q"]), float(obs["eps22"])))
        if terminated:
            print("  stopped:", info.get("failure"))
            break
    final, events = env.packing, env.n_events
    env.close()
    q, eps22 = np.array(rows).T
    return q, eps22, events, final


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256, help="number of discs")
    ap.add_argument("--seed", type=int, default=0, help="sample seed")
    ap.add_argument("--q-max", type=float, default=0.1, help="final deviator q/p")
    ap.add_argument("--dq", type=float, default=1e-3, help="step of q")
    ap.add_argument("-o", "--output", default="cell_vs_box", help="output directory")
    args = ap.parse_args()

    curves = {}
    for boundary in ("walls", "periodic"):
        packing = granular.prepare(args.n, seed=args.seed, boundary=boundary)
        start = granular.isostaticity(packing, p=1.0)
        print(f"{boundary}: packing fraction {start.packing_fraction:.4f}, "
              f"N' = {start.n_prime}, N_c = {start.n_contacts}, "
              f"{start.count_rule} = {start.n_required}")
        q, eps22, events, final = staircase(packing, args.q_max, args.dq, args.seed)
        end = granular.isostaticity(final, p=1.0, q=float(q[-1]), lengths0=packing.lengths)
        print(f"  {events} events, final q = {q[-1]:.3f}, eps22 = {eps22[-1] + 0.0:.4e}; "
              f"final state isostatic: {'yes' if end.isostatic else 'no'} "
              f"(N' = {end.n_prime}, N_c = {end.n_contacts}, {end.count_rule} = {end.n_required}, "
              f"force residual {end.force_residual:.1e} p<d>)")
        curves[boundary] = (q, eps22, events)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for boundary, (q, eps22, events) in curves.items():
        ax.step(eps22, q, where="pre", label=f"{boundary}: {events} events")
    ax.set_xlabel("axial strain eps22")
    ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    ax.set_ylabel("deviator q / p")
    ax.set_title(f"GQSM, N = {args.n}, seed {args.seed}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "cell_vs_box.png", dpi=120)
    print(f"wrote {out / 'cell_vs_box.png'}")


if __name__ == "__main__":
    main()
