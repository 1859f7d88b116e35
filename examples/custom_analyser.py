"""A custom analyser: measure the wall stresses from the contact forces after every step.

The analyser sees only what the stepping loop hands it (snapshots and events), never
the driver. After each step it sums the normal forces of the contacts on each wall and
divides by the initial length of that wall: sigma11 = F(wall 1) / L2^0 and
sigma22 = F(wall 2) / L1^0, compression positive. For a rigid quasi-static driver these
must equal the stresses the loading path imposes (biaxial: p and p + q) to round-off,
and the script prints the largest difference. It also draws the staircase eps22(q).

Run: python examples/custom_analyser.py [--n 256] [--seed 0] [--q-max 0.1] [-o out]
Writes OUT/staircase.png.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import granular
from granular.analysis import Analyser


# --8<-- [start:analyser]
class WallStress(Analyser):
    """Wall stresses measured from the contact forces, and eps22, after every step.

    Results (arrays, the reset state first): ``q``, ``eps22``, ``sigma11``, ``sigma22``
    (units of p, compression positive, per initial wall length); ``n_events``, the
    number of rearrangements seen.
    """

    name = "wall-stress"

    def _prepare(self, snapshot):
        self._rows = [self._row(snapshot)]
        self._events = 0

    def _on_event(self, event):
        self._events += 1

    def _on_step(self, record):
        self._rows.append(self._row(record.snapshot))

    def _conclude(self):
        q, eps22, s11, s22 = np.array(self._rows).T
        self.results.update(q=q, eps22=eps22, sigma11=s11, sigma22=s22,
                            n_events=self._events)

    @staticmethod
    def _row(snapshot) -> tuple[float, float, float, float]:
        """(q, eps22, sigma11, sigma22) of one snapshot; walls are j = -1 and j = -2."""
        wall = snapshot.contacts[:, 1]
        l1_0, l2_0 = snapshot.lengths0
        return (snapshot.q, snapshot.strains.eps22,
                float(snapshot.forces[wall == -1].sum()) / l2_0,
                float(snapshot.forces[wall == -2].sum()) / l1_0)
# --8<-- [end:analyser]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256, help="number of discs")
    ap.add_argument("--seed", type=int, default=0, help="sample seed")
    ap.add_argument("--q-max", type=float, default=0.1, help="final deviator q/p")
    ap.add_argument("--dq", type=float, default=1e-3, help="step of q")
    ap.add_argument("--driver", default="gqsm", help="driver name")
    ap.add_argument("-o", "--output", default="custom_analyser", help="output directory")
    args = ap.parse_args()

    packing = granular.prepare(args.n, seed=args.seed)
    stress = WallStress()
    env = granular.BiaxialEnv(packing, driver=args.driver, analysers=[stress])
    env.reset(seed=args.seed)
    for _ in range(int(round(args.q_max / args.dq))):
        _, _, terminated, _, info = env.step(args.dq)
        if terminated:
            print("stopped:", info["failure"])
            break
    path = env.loading
    env.close()  # the analyser concludes here

    r = stress.results
    imposed = np.array([path.wall_forces(q) for q in r.q]) / path.lengths0[::-1]
    err11 = np.abs(r.sigma11 - imposed[:, 0]).max()
    err22 = np.abs(r.sigma22 - imposed[:, 1]).max()
    print(f"{len(r.q) - 1} steps, {r.n_events} events, final q = {r.q[-1]:.3f}, "
          f"eps22 = {r.eps22[-1] + 0.0:.4e}")
    print(f"max |sigma11 - imposed| = {err11:.2e}")
    print(f"max |sigma22 - imposed| = {err22:.2e}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.step(r.eps22, r.q, where="pre")  # q rises at fixed strain, then a jump
    ax.set_xlabel("axial strain eps22")
    ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    ax.set_ylabel("deviator q / p")
    ax.set_title(f"{args.driver}, N = {args.n}: {r.n_events} rearrangements")
    fig.tight_layout()
    fig.savefig(out / "staircase.png", dpi=120)
    print(f"wrote {out / 'staircase.png'}")


if __name__ == "__main__":
    main()
