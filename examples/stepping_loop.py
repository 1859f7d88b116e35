"""A user stepping loop: prepare a small sample, load it biaxially with GQSM, print the staircase.

Run: python examples/stepping_loop.py [--n 256] [--seed 0] [--q-max 0.2]
With the defaults the sample rearranges about thirty times; a sample of 64 discs may
not rearrange at all before q = 0.2.
"""

from __future__ import annotations

import argparse

import granular


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256, help="number of discs")
    ap.add_argument("--seed", type=int, default=0, help="sample seed")
    ap.add_argument("--q-max", type=float, default=0.2, help="final deviator q/p")
    args = ap.parse_args()

    packing = granular.prepare(args.n, seed=args.seed)
    print(granular.isostaticity(packing, p=1.0))
    env = granular.BiaxialEnv(packing, driver="gqsm")
    obs, info = env.reset(seed=args.seed)
    steps = int(round(args.q_max / 1e-3))
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(1e-3)
        for event in info["events"]:
            print(f"q = {event.q:.5f}  d eps22 = {event.deps22:+.3e}  "
                  f"lost {len(event.lost)}  gained {len(event.gained)}")
        if terminated:
            print("stopped:", info.get("failure"))
            break
    print(f"final q = {float(obs['q']):.3f}, eps22 = {float(obs['eps22']) + 0.0:.4e}, "
          f"{env.n_events} events")
    if env.n_events == 0:
        print("no rearrangement yet: the sample is still in its first equilibrium (raise "
              "--q-max, or --n)")
    env.close()


if __name__ == "__main__":
    main()
