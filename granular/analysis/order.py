"""Bond-orientational order: psi6 per disc, and how much of a packing is crystalline.

A nearly monodisperse packing (diameters uniform in [0.8, 1], say) can crystallise
into patches of the triangular lattice, where each disc has six neighbours at angles
60 degrees apart. The bond-orientational order parameter of disc k,

    psi6_k = (1 / n_k) sum_{l in nb(k)} exp(6 i theta_kl),

(theta_kl: the angle of the bond r_l - r_k to the x axis, n_k: the neighbours of k)
has |psi6_k| = 1 on that lattice, whichever of the six neighbours are counted, and 0 on
the square lattice (four neighbours at 90 degrees: exp(6 i theta) = +1, -1, +1, -1). In
a disordered packing the n_k phases are nearly random and |psi6_k| is of order
1 / sqrt(n_k). The neighbours are those of the Voronoi tessellation of the centres (the
edges of their Delaunay triangulation, scipy.spatial.Delaunay), about six per disc, and
docs/preparation.md ("Crystallisation") gives the thresholds: a disc is ordered when
|psi6_k| > :data:`ORDERED_PSI6`, a sample is flagged as crystallised when more than
:data:`CRYSTALLISED_FRACTION` of its discs are.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import Delaunay

from granular.boundary import PERIODIC
from granular.errors import InputError

if TYPE_CHECKING:
    from granular.packing import Packing

#: |psi6| above which a disc counts as ordered (locally hexagonal).
ORDERED_PSI6 = 0.7
#: Fraction of ordered discs above which a sample is flagged as crystallised.
CRYSTALLISED_FRACTION = 0.5


def psi6(n: int, i: np.ndarray, bonds: np.ndarray) -> np.ndarray:
    """psi6_k = mean over the bonds of disc k of exp(6 i theta), complex (n,).

    ``i`` (M,) names the disc each bond starts from and ``bonds`` (M, 2) the bond
    vectors r_l - r_k (any length unit; only the angle counts). Each neighbour pair is
    given once per end: the two ends see the same phase, exp(6 i (theta + pi)) =
    exp(6 i theta). Discs without a bond get NaN.
    """
    i = np.asarray(i, dtype=np.int64)
    bonds = np.asarray(bonds, dtype=np.float64)
    if bonds.shape != (len(i), 2):
        raise InputError(f"bonds must have shape ({len(i)}, 2), got {bonds.shape}")
    z = bonds[:, 0] + 1j * bonds[:, 1]
    r = np.abs(z)
    if np.any(r == 0):
        raise InputError("a bond of length 0: two centres coincide")
    phase = (z / r) ** 6
    total = np.zeros(n, dtype=np.complex128)
    np.add.at(total, i, phase)
    count = np.bincount(i, minlength=n)
    out = np.full(n, np.nan + 0j)
    has = count > 0
    out[has] = total[has] / count[has]
    return out


def delaunay_bonds(positions: np.ndarray, lengths: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, bonds, interior) of the Voronoi neighbours of the centres ``positions`` (N, 2).

    Every edge of the Delaunay triangulation gives two bonds, one from each end.
    ``lengths`` (L1, L2), for a periodic cell: the triangulation is of the centres and
    their eight neighbouring images, and the bonds are those of the central copy, so
    every disc is interior. Without it (a box) ``interior`` is False for the discs on
    the convex hull, whose neighbours lie on one side only.
    """
    positions = np.asarray(positions, dtype=np.float64)
    n = len(positions)
    if n < 3:
        raise InputError(f"a Delaunay triangulation needs at least 3 discs, got {n}")
    if lengths is None:
        points, owner = positions, np.arange(n)
    else:
        shifts = np.array([(a, b) for a in (0, -1, 1) for b in (0, -1, 1)], dtype=np.float64)
        points = (positions[None, :, :] + (shifts * np.asarray(lengths))[:, None, :]).reshape(-1, 2)
        owner = np.tile(np.arange(n), len(shifts))
    tri = Delaunay(points)
    s = tri.simplices
    edges = np.concatenate([s[:, [0, 1]], s[:, [1, 2]], s[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    a, b = np.concatenate([edges[:, 0], edges[:, 1]]), np.concatenate([edges[:, 1], edges[:, 0]])
    keep = a < n  # bonds that start in the central copy (the first n points)
    a, b = a[keep], b[keep]
    bonds = points[b] - points[a]
    interior = np.ones(n, dtype=bool)
    if lengths is None:
        interior[np.unique(tri.convex_hull)] = False
    return owner[a], bonds, interior


@dataclass(frozen=True)
class OrderResult:
    """The bond-orientational order of a packing (:func:`bond_order`).

    ``psi6`` complex (N,), per disc; ``interior`` bool (N,), the discs counted (not on
    the convex hull of a box); ``ordered_fraction`` the fraction of interior discs with
    |psi6| > ``threshold``; ``mean_abs`` the mean |psi6| over them; ``crystallised``
    whether ``ordered_fraction`` exceeds :data:`CRYSTALLISED_FRACTION`.
    """

    psi6: np.ndarray
    interior: np.ndarray
    threshold: float
    ordered_fraction: float
    mean_abs: float
    crystallised: bool

    def summary(self) -> str:
        """One line for people: the fraction of ordered discs and the verdict."""
        verdict = "crystallised" if self.crystallised else "not crystallised"
        return (f"bond order: {100 * self.ordered_fraction:.1f} % of {int(self.interior.sum())} "
                f"interior discs have |psi6| > {self.threshold:g} (mean |psi6| "
                f"{self.mean_abs:.3f}): {verdict} (flag above "
                f"{100 * CRYSTALLISED_FRACTION:g} %)")

    def as_dict(self) -> dict[str, float | bool | int]:
        """JSON-ready scalars."""
        return {"ordered_fraction": self.ordered_fraction, "mean_abs_psi6": self.mean_abs,
                "threshold": self.threshold, "crystallised": self.crystallised,
                "discs": int(self.interior.sum())}


def bond_order(packing: Packing, threshold: float = ORDERED_PSI6) -> OrderResult:
    """psi6 of every disc of ``packing`` from its Voronoi neighbours, and the fraction of
    interior discs with |psi6| > ``threshold`` (:func:`delaunay_bonds`)."""
    if not 0 < threshold < 1:
        raise InputError(f"threshold must be in (0, 1), got {threshold}")
    lengths = packing.lengths if packing.boundary == PERIODIC else None
    i, bonds, interior = delaunay_bonds(packing.positions, lengths)
    values = psi6(packing.n, i, bonds)
    counted = interior & np.isfinite(values)
    mag = np.abs(values[counted])
    fraction = float(np.mean(mag > threshold)) if len(mag) else float("nan")
    return OrderResult(values, counted, float(threshold), fraction,
                       float(np.mean(mag)) if len(mag) else float("nan"),
                       bool(fraction > CRYSTALLISED_FRACTION))
