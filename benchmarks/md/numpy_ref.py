"""Vectorised numpy baseline of the soft-disc MD (a reference for benchmarks only).

The same workload as :class:`granular.kernels.md.MDEngine` with walls held still:
velocity Verlet (kick dt/2, drift dt, forces, kick dt/2), unilateral Hookean normal
contacts ``f = max(0, k_n delta - gamma hdot)`` with ``gamma = 2 zeta sqrt(m_eff k_n)``
between discs and against the four walls x = 0, x = L1, y = 0, y = L2 (m_eff = m_i
there), masses m_i = pi R_i^2, no rotations.

Neighbours: a half list of the pairs with |r_i - r_j| < R_i + R_j + skin, found with
``scipy.spatial.cKDTree.query_pairs`` and rebuilt as soon as a disc has moved more
than skin/2 since the last build (so no contact can be missed). Pair forces are
scattered with ``np.bincount``. Nothing here is used by the package itself.

    python -m benchmarks.md.numpy_ref --n 1024 4900 --steps 200
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.spatial import cKDTree


class NumpyMD:
    """Soft-disc MD in a fixed box, all-numpy; ``run(nsteps)`` advances the state."""

    def __init__(self, radii, positions, lengths, *, k_n: float = 1e5, dt: float,
                 damping: float = 0.0, skin: float = 0.1, velocities=None):
        self.r = np.asarray(radii, dtype=np.float64).copy()
        self.x = np.asarray(positions, dtype=np.float64).copy()
        self.lengths = np.asarray(lengths, dtype=np.float64).copy()
        n = len(self.r)
        self.v = (np.zeros((n, 2)) if velocities is None
                  else np.asarray(velocities, dtype=np.float64).copy())
        self.m = np.pi * self.r**2
        self.k_n, self.dt, self.zeta, self.skin = float(k_n), float(dt), float(damping), skin
        self.rebuilds = 0
        self._build()
        self.f = self._forces()

    @property
    def n(self) -> int:
        return len(self.r)

    def _build(self) -> None:
        cut = 2.0 * float(self.r.max()) + self.skin
        pairs = cKDTree(self.x).query_pairs(cut, output_type="ndarray")
        i, j = pairs[:, 0], pairs[:, 1]
        d = self.x[i] - self.x[j]
        rc = self.r[i] + self.r[j] + self.skin
        keep = np.einsum("ij,ij->i", d, d) < rc * rc
        self.pi, self.pj = i[keep], j[keep]
        self.psum = self.r[self.pi] + self.r[self.pj]
        mi, mj = self.m[self.pi], self.m[self.pj]
        self.pgamma = 2.0 * self.zeta * np.sqrt(mi * mj / (mi + mj) * self.k_n)
        self.wgamma = 2.0 * self.zeta * np.sqrt(self.m * self.k_n)
        self.x_ref = self.x.copy()
        self.rebuilds += 1

    def _forces(self) -> np.ndarray:
        n, kn = self.n, self.k_n
        i, j = self.pi, self.pj
        d = self.x[i] - self.x[j]
        d2 = np.einsum("ij,ij->i", d, d)
        hit = d2 < self.psum * self.psum
        i, j, d = i[hit], j[hit], d[hit]
        dist = np.sqrt(d2[hit])
        nrm = d / dist[:, None]
        fn = kn * (self.psum[hit] - dist)
        if self.zeta > 0.0:
            hdot = np.einsum("ij,ij->i", self.v[i] - self.v[j], nrm)
            fn = np.maximum(fn - self.pgamma[hit] * hdot, 0.0)
        fp = fn[:, None] * nrm
        f = np.empty((n, 2))
        for k in (0, 1):
            f[:, k] = (np.bincount(i, fp[:, k], minlength=n)
                       - np.bincount(j, fp[:, k], minlength=n))
        # walls: x = 0, y = 0 push along +axis; x = L1, y = L2 along -axis
        lo = self.r[:, None] - self.x                       # overlaps with walls 3, 4
        hi = self.x + self.r[:, None] - self.lengths[None, :]  # with walls 1, 2
        flo = kn * np.clip(lo, 0.0, None)
        fhi = kn * np.clip(hi, 0.0, None)
        if self.zeta > 0.0:
            g = self.wgamma[:, None]
            flo = np.where(lo > 0, np.maximum(flo - g * self.v, 0.0), 0.0)
            fhi = np.where(hi > 0, np.maximum(fhi + g * self.v, 0.0), 0.0)
        return f + flo - fhi

    def run(self, nsteps: int) -> None:
        dt = self.dt
        half = 0.5 * dt / self.m[:, None]
        thr = (0.5 * self.skin) ** 2
        for _ in range(int(nsteps)):
            self.v += half * self.f
            self.x += dt * self.v
            dx = self.x - self.x_ref
            if np.einsum("ij,ij->i", dx, dx).max() > thr:
                self._build()
            self.f = self._forces()
            self.v += half * self.f

    def kinetic_energy(self) -> float:
        return 0.5 * float(np.sum(self.m[:, None] * self.v**2))


def timed_runs(engine, steps: int, repeats: int) -> tuple[list[float], list[int]]:
    """Wall times and neighbour-list rebuilds of ``repeats`` runs of ``steps`` steps.

    ``engine`` needs ``run(steps)`` and a ``rebuilds`` counter (ours and the numpy
    baseline both have them); the state carries on from one run to the next.
    """
    times, builds = [], []
    for _ in range(repeats):
        b0 = engine.rebuilds
        t0 = time.perf_counter()
        engine.run(steps)
        times.append(time.perf_counter() - t0)
        builds.append(engine.rebuilds - b0)
    return times, builds


def numpy_throughput(radii, positions, lengths, *, k_n: float = 1e5, dt: float,
                     nsteps: int, velocities=None, skin: float | None = None,
                     warmup: int = 20, repeats: int = 1) -> dict:
    """Time ``nsteps`` steps of :class:`NumpyMD` (fastest of ``repeats``, state carries on)."""
    if skin is None:
        skin = 0.1 * 2.0 * float(np.max(radii))
    md = NumpyMD(radii, positions, lengths, k_n=k_n, dt=dt, skin=skin,
                 velocities=velocities)
    md.run(warmup)
    times, builds = timed_runs(md, nsteps, repeats)
    best = int(np.argmin(times))
    return {"n": md.n, "steps": int(nsteps), "loop_time_s": times[best],
            "loop_times_s": times, "neighbor_builds": builds[best],
            "particle_steps_per_s": md.n * nsteps / times[best],
            "ke_last": md.kinetic_energy()}


def main(argv: list[str] | None = None) -> list[dict]:
    """Throughput of this baseline alone on the workload of :mod:`benchmarks.md.throughput`
    (dense packing, k_n = 1e5, rms velocity 0.3): one line per N."""
    import argparse

    from benchmarks.md import lammps_ref

    ap = argparse.ArgumentParser(description="numpy MD baseline: particle-steps per second")
    ap.add_argument("--n", type=int, nargs="+", default=[1024, 4900])
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args(argv)
    rows = []
    for n in args.n:
        radii, pos, lengths = lammps_ref.dense_configuration(n, 0)
        dt = 0.1 * math.sqrt(np.pi * radii.min() ** 2 / 1e5)
        vel = np.random.default_rng(0).normal(0.0, 0.3, size=(n, 2))
        res = numpy_throughput(radii, pos, lengths, dt=dt, nsteps=args.steps, velocities=vel)
        rows.append(res)
        print(n, f"{res['particle_steps_per_s']:.3e}", res["neighbor_builds"])
    return rows


if __name__ == "__main__":
    main()
