"""Strain control against stress control on one sample, with the MD driver.

Stress control (the biaxial path): the deviator q rises in steps of dq and the strain
eps22 responds; the curve is a staircase. Strain control (the ``strain-rate`` plugin):
wall 2 is moved inward at a constant rate in steps of eps22, the packing relaxes after
each move, and the stress on wall 2 is measured, q = sigma22 - p. Combe & Roux (2000)
remark that the second curve is far noisier: between two equilibria that can be far
apart, the contact network does not consistently resist any given stress, so the
measured stress drops at every rearrangement. Both curves go on one plot, eps22 on the
horizontal axis.

Noise is measured by the total variation of q along the curve over its net rise,
sum |Delta q| / (q_end - q_start): exactly 1 for a curve that never goes down (stress
control, by construction), above 1 for every stress drop.

Run: python examples/strain_rate.py [--n 64] [--seed 1] [--q-max 0.1] [-o out]
Needs the MD driver (``md``) and the plugin ``plugins/granular-strainrate``.
Writes OUT/strain_rate.png and prints a summary.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from granular_strainrate import StrainRate, wall2_stress

import granular
from granular import drivers


def roughness(q: np.ndarray) -> float:
    """Total variation of q over its net change: 1 for a monotone curve."""
    return float(np.abs(np.diff(q)).sum() / abs(q[-1] - q[0]))


def stress_controlled(packing, q_max: float, dq: float, options: dict) -> dict:
    """MD under the biaxial path: q imposed, eps22 and the measured sigma22 after each step."""
    env = granular.BiaxialEnv(packing, driver="md", driver_options=options, max_dq=dq * 1.001)
    obs, _ = env.reset(seed=0)
    rows = [(0.0, float(obs["eps22"]), measured(env))]
    for _ in range(int(round(q_max / dq))):
        obs, _, terminated, truncated, info = env.step(dq)
        if terminated or truncated:
            raise SystemExit(f"stress-controlled MD stopped: {info.get('failure', info)}")
        rows.append((float(obs["q"]), float(obs["eps22"]), measured(env)))
    env.close()
    q, eps22, sigma22 = np.array(rows).T
    return {"q": q, "eps22": eps22, "sigma22": sigma22}


def strain_controlled(packing, eps_max: float, steps: int, rate: float, options: dict) -> dict:
    """MD under the strain-rate path: eps22 imposed, sigma22 measured after each move."""
    path = StrainRate(p=1.0, strain_rate=rate)
    d_eps = eps_max / steps
    env = granular.BiaxialEnv(packing, driver="md", loading=path, driver_options=options,
                              max_dq=d_eps * 1.001)
    obs, _ = env.reset(seed=0)
    rows = [(float(obs["eps22"]), measured(env))]
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(d_eps)
        if terminated or truncated:
            raise SystemExit(f"strain-controlled MD stopped: {info.get('failure', info)}")
        rows.append((float(obs["eps22"]), measured(env)))
    env.close()
    imposed = d_eps * np.arange(steps + 1)  # q is the imposed eps22
    eps22, sigma22 = np.array(rows).T
    return {"eps22": eps22, "sigma22": sigma22, "imposed": imposed, "q": sigma22 - path.p}


def measured(env) -> float:
    """sigma22 = (sum of the contact forces on wall 2) / L1^0 in the driver's state."""
    st = env.driver.state()
    return wall2_stress(st.i, st.j, st.forces, env.lengths0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64, help="number of discs")
    ap.add_argument("--seed", type=int, default=1, help="sample seed")
    ap.add_argument("--q-max", type=float, default=0.1, help="final q/p of the stress run")
    ap.add_argument("--dq", type=float, default=1e-3, help="step of q (stress control)")
    ap.add_argument("--strain-steps", type=int, default=200,
                    help="steps of eps22 up to the stress run's final strain")
    ap.add_argument("--strain-rate", type=float, default=0.01,
                    help="d eps22 / dt while wall 2 moves (per unit MD time)")
    ap.add_argument("-o", "--output", default="strain_rate", help="output directory")
    args = ap.parse_args()
    if "md" not in drivers.available():
        raise SystemExit("this example needs the MD driver `md`, which is not registered")

    packing = granular.prepare(args.n, seed=args.seed)
    options = {"k_n": 1e5, "tol": 1e-5}
    stress = stress_controlled(packing, args.q_max, args.dq, options)
    eps_max = float(stress["eps22"][-1])
    if not eps_max > 0:
        raise SystemExit(f"the stress-controlled run did not compress (eps22 = {eps_max}); "
                         "raise --q-max")
    strain = strain_controlled(packing, eps_max, args.strain_steps, args.strain_rate, options)

    follow = np.abs(strain["eps22"] - strain["imposed"]).max()
    balance = np.abs(stress["sigma22"] - (1.0 + stress["q"])).max()
    drops = int((np.diff(strain["q"]) < 0).sum())
    print(f"N = {args.n}, seed {args.seed}: eps22 from 0 to {eps_max:.4e}")
    print(f"stress control: {len(stress['q']) - 1} steps of dq = {args.dq:g}, "
          f"roughness {roughness(stress['q']):.3f}, "
          f"max |sigma22 measured - (p + q)| = {balance:.2e}")
    print(f"strain control: {args.strain_steps} steps of d eps22 = "
          f"{eps_max / args.strain_steps:.3e} at rate {args.strain_rate:g}, "
          f"roughness {roughness(strain['q']):.3f}, {drops} stress drops, "
          f"max |eps22 - imposed| = {follow:.2e}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(strain["eps22"], strain["q"], lw=0.8, color="tab:red",
            label="strain control: q measured on wall 2")
    ax.step(stress["eps22"], stress["q"], where="pre", lw=1.5, color="tab:blue",
            label="stress control: q imposed")
    ax.set_xlabel("axial strain eps22")
    ax.set_ylabel("deviator q / p")
    ax.set_title(f"MD, N = {args.n}, the same sample")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "strain_rate.png", dpi=120)
    print(f"wrote {out / 'strain_rate.png'}")


if __name__ == "__main__":
    main()
