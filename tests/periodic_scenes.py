"""Periodic test scenes: a triangular lattice, and an isostatic cell made by sequential LP.

The sequential LP here is written for the tests alone (scipy's ``linprog``, HiGHS), from
the geometry functions: min grad W . du subject to h + G du >= 0 on every pair within
reach and |du_k| <= trust, disc 0 pinned. Disc-disc gaps are convex in u (the branch
vector is linear in the positions and the cell lengths), so the linearised gaps bound
the true ones from below and no iterate overlaps; W = F1 L1 + F2 L2 decreases at every
step. At the end Newton closes the force-carrying contacts exactly. Its result is an
independent check of the package's statics: the LP's multipliers are the contact forces.
"""

import numpy as np
from scipy.optimize import linprog

from granular import geometry
from granular.boundary import wrap
from granular.packing import Packing
from granular.statics import rattlers


def triangular_lattice(m, rows, offset=(0.0, 0.0), diameter=1.0):
    """Equal touching discs on a triangular lattice: ``rows`` (even) rows of ``m`` discs in
    the periodic cell (m d, rows d sqrt(3)/2); every disc has six contacts."""
    h = np.sqrt(3.0) / 2.0 * diameter
    pos = np.array([[(k + 0.5 * (r % 2)) * diameter, r * h]
                    for r in range(rows) for k in range(m)]) + np.asarray(offset)
    lengths = np.array([m * diameter, rows * h])
    return Packing(np.full(m * rows, diameter / 2.0), pos, lengths, boundary="periodic")


def loose_cell(nx, ny, seed, spacing=1.15, jitter=0.05):
    """Radii uniform in [0.25, 0.5] on a jittered nx x ny lattice of a periodic cell."""
    rng = np.random.default_rng(seed)
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny))
    sites = np.stack([ix.ravel(), iy.ravel()], axis=1)
    pos = (sites + 0.5) * spacing + rng.uniform(-jitter, jitter, size=sites.shape)
    radii = rng.uniform(0.25, 0.5, size=len(sites))
    return radii, np.concatenate([pos.ravel(), [nx * spacing, ny * spacing]])


def _lp(radii, u, grad_w, trust, reach):
    """One LP step: (du, i, j, shift, f) with f the multipliers of h + G du >= 0."""
    pos, lengths = geometry.split(u)
    i, j, s = geometry.find_periodic_pairs(radii, pos, lengths, reach)
    h = geometry.gaps(radii, u, i, j, s)
    g = geometry.rigidity_matrix(radii, u, i, j, shift=s).toarray()
    bounds = [(-trust, trust)] * len(u)
    bounds[0] = bounds[1] = (0.0, 0.0)  # disc 0 pinned: no translation mode
    res = linprog(grad_w, A_ub=-g, b_ub=h, bounds=bounds, method="highs",
                  options={"primal_feasibility_tolerance": 1e-10,
                           "dual_feasibility_tolerance": 1e-10})
    assert res.status == 0, res.message
    return res.x, i, j, s, -res.ineqlin.marginals


def _newton_close(radii, u, i, j, s, dofs):
    """Newton on h_A(u) = 0 over the unknowns ``dofs`` (square when isostatic)."""
    for _ in range(20):
        h = geometry.gaps(radii, u, i, j, s)
        if np.abs(h).max() < 1e-15:
            break
        g = geometry.rigidity_matrix(radii, u, i, j, shift=s).toarray()[:, dofs]
        du = np.linalg.lstsq(g, -h, rcond=None)[0]
        u = u.copy()
        u[dofs] += du
    return u


def relaxed_cell(nx=4, ny=3, seed=0, p=1.0, trust=0.05, max_iter=400):
    """An isostatic rigid equilibrium of a periodic cell under isotropic pressure ``p``.

    Returns (packing, lengths0, (i, j, shift, forces)) with the force-carrying contacts
    (rattlers removed; shifts between the packing's wrapped positions, sorted by
    (i, j, n1, n2)) and the LP's multipliers on them as forces. LP steps go on until
    the network's step is below 1e-10 with as many force-carrying contacts as unknowns.
    """
    radii, u = loose_cell(nx, ny, seed)
    n = len(radii)
    lengths0 = u[-2:].copy()
    grad_w = geometry.load_gradient(n, geometry.biaxial_forces(p, 0.0, lengths0))
    for _ in range(max_iter):
        du, i, j, s, f = _lp(radii, u, grad_w, trust, 3.0 * trust + 1e-9)
        u = u + du
        active = f > 1e-9 * float(p)
        rattler = rattlers(n, i[active], j[active])
        discs = np.flatnonzero(~rattler)[1:]
        dofs = np.concatenate([np.stack([2 * discs, 2 * discs + 1], 1).ravel(), [2 * n, 2 * n + 1]])
        if np.abs(du[dofs]).max() < 1e-10 and active.sum() == len(dofs):
            break
    else:
        raise AssertionError("the sequential LP did not converge")
    i, j, s, f = i[active], j[active], s[active], f[active]
    u = _newton_close(radii, u, i, j, s, dofs)
    packing = Packing(radii, u[:-2].reshape(-1, 2), u[-2:], boundary="periodic")
    _, image = wrap(u[:-2].reshape(-1, 2), u[-2:])  # the packing holds wrapped positions
    s = s + image[j] - image[i]
    key = np.lexsort((s[:, 1], s[:, 0], j, i))
    return packing, lengths0, (i[key], j[key], s[key], f[key])
