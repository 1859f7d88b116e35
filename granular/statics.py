"""Statics of a rigid packing: contacts, rattlers, forces and the isostaticity report.

Rigid equilibrium (docs/physics.md): grad W = G^T f with f >= 0 on the active
contacts. With N' non-rattler discs the packing is isostatic when the
force-carrying contacts number exactly N_c = 2N' + 2 and G is square and
non-singular, so that f = G^-T grad W is fixed by geometry alone.

In a periodic cell (docs/physics.md, "The periodic cell") a rigid translation of every
disc changes no gap: G has two zero modes. They are removed by pinning the first
non-rattler disc (its two coordinates leave the unknowns, :func:`network_dofs`), which
leaves 2N' unknowns: isostatic means N_c = 2N' and the pinned G square and regular.
Pinning is exact: the two equations dropped with it are the sum of the others.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from granular import geometry
from granular.boundary import PERIODIC, WALLS
from granular.errors import InputError
from granular.packing import Packing
from granular.tolerances import CONTACT_TOL

#: Above this many unknowns the rank of G comes from a sparse LU, not a dense SVD.
DENSE_RANK_LIMIT = 600


def rattlers(n_discs: int, i: np.ndarray, j: np.ndarray, min_contacts: int = 3) -> np.ndarray:
    """(N,) bool: discs left with fewer than ``min_contacts`` contacts after iterative removal.

    A frictionless disc in 2D needs at least three contacts to be in stable
    equilibrium; removing one rattler can make its neighbours rattlers, so the
    rule is applied until nothing changes (the 3-core of the contact graph,
    walls counted as contacts that never rattle).
    """
    rattler = np.zeros(n_discs, dtype=bool)
    while True:
        keep = ~rattler[i] & ((j < 0) | ~rattler[np.maximum(j, 0)])
        count = np.bincount(i[keep], minlength=n_discs)
        disc = keep & (j >= 0)
        count += np.bincount(j[disc], minlength=n_discs)
        new = ~rattler & (count < min_contacts)
        if not new.any():
            return rattler
        rattler |= new


def spanning_rattler_chain(n_discs: int, i: np.ndarray, j: np.ndarray, shift: np.ndarray,
                           rattler: np.ndarray) -> tuple[list[int], tuple[int, int]] | None:
    """A chain of rattlers that spans a periodic cell through its own image, or None.

    Contacts (i, j, s) join disc i to the image of disc j shifted by s cells. Each
    cluster of rattlers joined by rattler-rattler contacts gets image offsets a with
    a_j = a_i + s along a spanning tree; a contact that closes a loop with
    a_i + s - a_j != 0 winds around the cell. Returns (the cluster's discs, sorted;
    that winding) for the first such cluster in disc order, else None. Such a chain
    (a row of discs touching through the cell edge, two contacts each) fixes the cell
    length it spans while the rattler rule drops it from the network.
    """
    both = np.flatnonzero(rattler[i] & (j >= 0) & rattler[np.maximum(j, 0)])
    links: dict[int, list[tuple[int, np.ndarray]]] = {}
    for k in both.tolist():
        a, b, s = int(i[k]), int(j[k]), np.asarray(shift[k], np.int64)
        links.setdefault(a, []).append((b, s))
        links.setdefault(b, []).append((a, -s))
    offset = np.zeros((n_discs, 2), dtype=np.int64)
    placed = np.zeros(n_discs, dtype=bool)
    for root in sorted(links):
        if placed[root]:
            continue
        placed[root], cluster, todo, wind = True, [root], [root], None
        while todo:
            a = todo.pop()
            for b, s in links[a]:
                if not placed[b]:
                    offset[b], placed[b] = offset[a] + s, True
                    cluster.append(b)
                    todo.append(b)
                elif wind is None and np.any(offset[a] + s != offset[b]):
                    w = offset[a] + s - offset[b]
                    w = -w if (w[0], w[1]) < (0, 0) else w  # the sign of a loop's direction
                    wind = (int(w[0]), int(w[1]))
        if wind is not None:
            return sorted(cluster), wind
    return None


def refuse_spanning_chain(method: str, n_discs: int, i: np.ndarray, j: np.ndarray,
                          shift: np.ndarray | None, rattler: np.ndarray) -> None:
    """InputError naming a chain of rattlers that spans the periodic cell
    (:func:`spanning_rattler_chain`); nothing between walls (``shift`` None)."""
    if shift is None:
        return
    found = spanning_rattler_chain(n_discs, i, j, shift, rattler)
    if found is not None:
        discs, wind = found
        shown = discs if len(discs) <= 8 else discs[:8] + ["..."]
        raise InputError(f"{method}: discs {shown} form a chain of contacts that spans the "
                         f"periodic cell through its own image (winding {wind}); with fewer "
                         f"than three contacts each they are rattlers, yet the chain holds "
                         f"the cell length it spans: a degenerate packing")


def network_dofs(n_discs: int, rattler: np.ndarray, periodic: bool = False) -> np.ndarray:
    """Indices into u of the degrees of freedom of the non-rattlers and of L1, L2.

    ``periodic``: the first non-rattler disc is pinned, its (x, y) left out, which removes
    the two translation zero modes of a periodic cell (2N' unknowns instead of 2N' + 2).
    """
    discs = np.flatnonzero(~rattler)
    if periodic:
        discs = discs[1:]
    return np.concatenate([np.stack([2 * discs, 2 * discs + 1], axis=1).ravel(),
                           [2 * n_discs, 2 * n_discs + 1]])


def solve_forces(g_matrix: sp.spmatrix, grad_w: np.ndarray) -> tuple[np.ndarray, float]:
    """Contact forces f with G^T f = grad W, and the max residual |G^T f - grad W|.

    Square G: sparse LU (the isostatic case, f unique). Otherwise the
    least-squares solution from LSQR, which is what a hyperstatic or floppy
    network can offer.
    """
    gt = sp.csc_matrix(g_matrix.T)
    if gt.shape[0] == gt.shape[1]:
        try:
            f = spla.splu(gt).solve(grad_w)
        except RuntimeError:  # exactly singular
            f = spla.lsqr(gt, grad_w, atol=1e-15, btol=1e-15, iter_lim=20 * gt.shape[0])[0]
    else:
        f = spla.lsqr(gt, grad_w, atol=1e-15, btol=1e-15, iter_lim=20 * max(gt.shape))[0]
    return f, float(np.max(np.abs(gt @ f - grad_w), initial=0.0))


def matrix_rank(g_matrix: sp.spmatrix) -> tuple[int, str]:
    """Rank of G and the method used (dense SVD when small, sparse LU pivots otherwise)."""
    rows, cols = g_matrix.shape
    if min(rows, cols) == 0:
        return 0, "empty"
    if max(rows, cols) <= DENSE_RANK_LIMIT:
        return int(np.linalg.matrix_rank(g_matrix.toarray())), "dense SVD"
    if rows != cols:
        return -1, "not computed (non-square, large)"
    try:
        lu = spla.splu(sp.csc_matrix(g_matrix))
    except RuntimeError:
        return -1, "sparse LU: singular"
    diag = np.abs(lu.U.diagonal())
    ok = diag > 1e-12 * diag.max()
    return int(ok.sum()), "sparse LU pivots"


@dataclass
class IsostaticityReport:
    """The checks of docs/physics.md (rattlers, isostaticity) for one packing under load (F1, F2).

    Lengths are in units of the largest diameter, forces and the residual in
    units of p<d>. ``isostatic`` is True only when every check passes.
    ``n_required`` is 2N' + 2 in the walled box and 2N' in a periodic cell
    (``boundary``), where ``rank`` is that of G with one disc pinned.
    """

    n: int
    n_prime: int
    n_rattlers: int
    n_contacts: int
    n_required: int
    packing_fraction: float
    coordination: float
    max_overlap: float
    max_abs_gap: float
    force_residual: float
    min_force: float
    max_force: float
    rank: int
    rank_method: str
    loads: tuple[float, float]
    tolerances: dict[str, float] = field(default_factory=dict)
    boundary: str = WALLS

    @property
    def count_rule(self) -> str:
        """The isostatic count as a formula: 2N' + 2 (walls) or 2N' (periodic cell)."""
        return "2N'" if self.boundary == PERIODIC else "2N' + 2"

    @property
    def failures(self) -> list[str]:
        """Human-readable list of the checks that fail (empty when isostatic)."""
        t = self.tolerances
        out = []
        if self.n_contacts != self.n_required:
            out.append(f"N_c = {self.n_contacts} != {self.count_rule} = {self.n_required}")
        if self.rank != self.n_required:
            out.append(f"rank G = {self.rank} ({self.rank_method}) < {self.n_required}")
        if not self.min_force > 0:
            out.append(f"min force {self.min_force:.3g} is not positive")
        if self.force_residual > t.get("residual", 1e-10):
            out.append(f"force residual {self.force_residual:.3g} > {t.get('residual', 1e-10)}")
        if self.max_overlap > t.get("overlap", 1e-12):
            out.append(f"max overlap {self.max_overlap:.3g} > {t.get('overlap', 1e-12)}")
        if self.max_abs_gap > t.get("gap", 1e-12):
            out.append(f"contact gap {self.max_abs_gap:.3g} > {t.get('gap', 1e-12)}")
        return out

    @property
    def isostatic(self) -> bool:
        """True when N_c = 2N' + 2 (2N' periodic), G has full rank, f > 0 and the
        residual, overlap and contact-gap tolerances all hold."""
        return not self.failures

    def as_dict(self) -> dict[str, object]:
        """Plain dict of every field plus ``isostatic`` (for JSON and HDF5 attributes)."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["isostatic"] = self.isostatic
        return d

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> IsostaticityReport:
        """Inverse of :meth:`as_dict` (the derived ``isostatic`` entry is ignored)."""
        fields = {k: data[k] for k in cls.__dataclass_fields__ if k in data}
        fields["loads"] = tuple(fields["loads"])  # type: ignore[arg-type]
        return cls(**fields)  # type: ignore[arg-type]

    def __str__(self) -> str:
        rows = [
            ("boundary", self.boundary),
            ("discs N", f"{self.n}"),
            ("non-rattlers N'", f"{self.n_prime}"),
            ("rattlers", f"{self.n_rattlers}"),
            ("force-carrying contacts N_c", f"{self.n_contacts}"),
            (self.count_rule, f"{self.n_required}"),
            ("rank of G", f"{self.rank} ({self.rank_method})"),
            ("packing fraction", f"{self.packing_fraction:.4f}"),
            ("coordination (non-rattlers)", f"{self.coordination:.4f}"),
            ("max overlap", f"{self.max_overlap:.2e}"),
            ("max |gap| on contacts", f"{self.max_abs_gap:.2e}"),
            ("force residual / p<d>", f"{self.force_residual:.2e}"),
            ("min force / p<d>", f"{self.min_force:.3e}"),
            ("max force / p<d>", f"{self.max_force:.3f}"),
        ]
        width = max(len(k) for k, _ in rows)
        lines = [f"  {k:<{width}}  {v}" for k, v in rows]
        verdict = "isostatic: yes" if self.isostatic else "isostatic: NO (" + \
            "; ".join(self.failures) + ")"
        return "\n".join(["isostaticity report", *lines, "  " + verdict])


@dataclass
class ForceNetwork:
    """The force-carrying network of a packing under loads (F1, F2), from :func:`force_network`.

    ``i``, ``j`` (N_c,) int64 contacts without rattlers (codes of :mod:`granular.geometry`),
    ``shift`` their (N_c, 2) image shifts in a periodic cell (None with walls), ``gaps``
    (N_c,) their gaps, ``rattler`` (N,) bool, ``dofs`` the unknowns (:func:`network_dofs`,
    one disc pinned in a periodic cell), ``forces`` (N_c,) the solution of
    G^T f = grad W on them, ``residual`` max |G^T f - grad W| over every entry of u (the
    pinned disc's included), and ``max_overlap`` the largest overlap of any pair, rattlers
    included (absolute length). Forces and residual are in the units of the loads.
    """

    i: np.ndarray
    j: np.ndarray
    shift: np.ndarray | None
    gaps: np.ndarray
    rattler: np.ndarray
    dofs: np.ndarray
    forces: np.ndarray
    residual: float
    max_overlap: float
    g_net: sp.csr_matrix


def force_network(packing: Packing, loads: tuple[float, float],
                  contact_tol: float = CONTACT_TOL) -> ForceNetwork:
    """Contacts (gap < ``contact_tol`` d_max), rattlers, unknowns and forces of ``packing``.

    In a periodic cell the contacts are those with the images of the discs
    (:func:`contacts`) and the first non-rattler disc is pinned (module docstring).
    """
    radii, u = packing.radii, packing.dofs
    dmax = 2.0 * float(radii.max())
    i, j, shift = contacts(packing, contact_tol * dmax)
    h = geometry.gaps(radii, u, i, j, shift)
    max_overlap = float(max(0.0, -h.min(initial=0.0)))
    rattler = rattlers(packing.n, i, j)
    keep = ~rattler[i] & ((j < 0) | ~rattler[np.maximum(j, 0)])
    i, j, h = i[keep], j[keep], h[keep]
    shift = None if shift is None else shift[keep]
    dofs = network_dofs(packing.n, rattler, packing.periodic)
    g_full = geometry.rigidity_matrix(radii, u, i, j, shift=shift)
    g_net = g_full[:, dofs]
    grad_w = geometry.load_gradient(packing.n, loads)
    if len(i):
        f, _ = solve_forces(g_net, grad_w[dofs])
        residual = float(np.max(np.abs(g_full.T @ f - grad_w)))
    else:
        f, residual = np.zeros(0), np.inf
    return ForceNetwork(i, j, shift, h, rattler, dofs, f, residual, max_overlap, g_net)


def isostaticity(packing: Packing, p: float = 1.0, q: float = 0.0,
                 lengths0: np.ndarray | None = None,
                 contact_tol: float = CONTACT_TOL) -> IsostaticityReport:
    """Check that ``packing`` is an isostatic rigid equilibrium under the biaxial load.

    Loads F1 = p L2^0, F2 = (p + q) L1^0 with L^0 = ``lengths0`` (default: the
    packing's own lengths, i.e. the reference state of a biaxial test). Contacts
    are pairs with gap < ``contact_tol``; rattlers are removed iteratively; the
    forces solve G^T f = grad W on the remaining network (:func:`force_network`).
    In a periodic cell the count to reach is 2N', not 2N' + 2.
    """
    for name, v in (("pressure p", p), ("q", q)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                or not np.isfinite(v):
            raise InputError(f"{name} must be a finite number, got {v!r}")
    if p <= 0:
        raise InputError(f"pressure p must be positive, got {p}")
    lengths0 = packing.lengths if lengths0 is None else np.asarray(lengths0, float)
    loads = geometry.biaxial_forces(p, q, lengths0)
    net = force_network(packing, loads, contact_tol)
    dmax = 2.0 * float(packing.radii.max())
    force_unit = p * packing.mean_diameter
    n_prime = int((~net.rattler).sum())
    if len(net.i):
        rank, method = matrix_rank(net.g_net)
        fmin, fmax = float(net.forces.min()) / force_unit, float(net.forces.max()) / force_unit
        max_gap = float(np.max(np.abs(net.gaps))) / dmax
    else:
        rank, method, fmin, fmax, max_gap = 0, "empty", 0.0, 0.0, 0.0
    n_disc_contacts = int((net.j >= 0).sum())
    coordination = (2 * n_disc_contacts + int((net.j < 0).sum())) / max(n_prime, 1)
    return IsostaticityReport(
        n=packing.n, n_prime=n_prime, n_rattlers=int(net.rattler.sum()),
        n_contacts=len(net.i), n_required=2 * n_prime + (0 if packing.periodic else 2),
        packing_fraction=packing.packing_fraction,
        coordination=coordination, max_overlap=net.max_overlap / dmax, max_abs_gap=max_gap,
        force_residual=net.residual / force_unit, min_force=fmin, max_force=fmax, rank=rank,
        rank_method=method, loads=loads,
        tolerances={"residual": 1e-10, "overlap": 1e-12, "gap": 1e-12},
        boundary=packing.boundary,
    )


def contacts(packing: Packing, margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(i, j, shift) of the pairs of ``packing`` with gap < ``margin`` (absolute length).

    Walls: :func:`granular.geometry.find_pairs`, shift None. Periodic cell:
    :func:`granular.geometry.find_periodic_pairs`, shift (m, 2) the image shifts.
    """
    return geometry.find_contact_pairs(packing.radii, packing.positions, packing.lengths,
                                       margin, packing.periodic)
