"""Periodic cells: the packing, minimum-image pairs, gaps and G, statics with a pinned disc.

Small scenes with gaps known in closed form; the cell list against a brute force over
the images; G against finite differences of the gaps (the L1, L2 columns included); a
triangular lattice whose forces are known by symmetry; isostatic cells made by a
sequential LP written in the tests (tests/periodic_scenes.py), whose multipliers must be
the forces of the statics; translation invariance; the HDF5 file, old files included;
and the components not built for periodic cells yet refuse them.
"""

import re
from pathlib import Path

import h5py
import numpy as np
import pytest
from periodic_scenes import loose_cell, relaxed_cell, triangular_lattice

from granular import FileFormatError, InputError, Packing, PackingError, geometry
from granular.boundary import wrap
from granular.geometry import find_periodic_pairs, gap_rates, gaps, rigidity_matrix
from granular.packing import SCHEMA_VERSION
from granular.statics import (
    force_network,
    isostaticity,
    network_dofs,
    solve_forces,
)

DATA = Path(__file__).parent / "data"


def periodic(radii, pos, lengths, **kw):
    return Packing(np.asarray(radii, float), np.asarray(pos, float), np.asarray(lengths, float),
                   boundary="periodic", **kw)


# --------------------------------------------------------------------------------------
# the packing


def test_boundary_is_walls_by_default_and_an_unknown_one_is_refused():
    radii, pos, lengths = [0.5, 0.5], [[0.5, 0.5], [2.0, 0.5]], [3.0, 1.0]
    assert Packing(radii, pos, lengths).boundary == "walls"
    assert not Packing(radii, pos, lengths).periodic
    for bad in ("torus", "Periodic", None, 1):
        with pytest.raises(PackingError, match=r"boundary must be one of \['walls', 'periodic'\]"):
            Packing(radii, pos, lengths, boundary=bad)


def test_periodic_positions_are_wrapped_into_the_cell():
    lengths = np.array([4.0, 3.0])
    inside = np.array([[0.5, 0.5], [1.75, 2.875], [3.25, 1.5]])
    moved = inside + np.array([[4.0, -3.0], [-8.0, 6.0], [0.0, 3.0]])  # whole cells
    pk = periodic([0.5, 0.4, 0.3], moved, lengths)
    assert pk.periodic and pk.boundary == "periodic"
    assert np.array_equal(pk.positions, inside)  # dyadic values: the wrap is exact
    assert np.all((pk.positions >= 0) & (pk.positions < lengths))
    # a position already in the cell keeps its bits, and so does the whole packing
    again = periodic(pk.radii, pk.positions, lengths)
    assert np.array_equal(again.positions.view(np.uint64), pk.positions.view(np.uint64))
    assert pk.with_dofs(pk.dofs).boundary == "periodic"
    assert "boundary='periodic'" in repr(pk)


def test_wrap_puts_a_coordinate_rounded_onto_the_edge_at_zero():
    """-1e-17 + 1 rounds to 1 = L1 and goes to 0 (image 0); y = L2 is the next cell's 0."""
    wrapped, image = wrap(np.array([[-1e-17, 3.0]]), np.array([1.0, 3.0]))
    assert wrapped.tolist() == [[0.0, 0.0]]
    assert image.tolist() == [[0, 1]]


def test_a_disc_crossing_the_cell_edge_is_a_valid_periodic_packing_only():
    radii, pos, lengths = [0.5, 0.5], [[0.2, 1.5], [1.7, 1.5]], [3.0, 3.0]
    with pytest.raises(PackingError, match="outside the box"):
        Packing(radii, pos, lengths)
    assert periodic(radii, pos, lengths).n == 2


@pytest.mark.parametrize("first, other, shift", [((0.2, 1.5), (2.3, 1.5), "[-1, 0]"),
                                                 ((0.1, 0.1), (2.9, 2.9), "[-1, -1]")])
def test_overlap_with_an_image_is_refused(first, other, shift):
    """Disc 1 seen from disc 0 across the left edge (overlap 0.1) or the corner."""
    with pytest.raises(PackingError, match=r"discs 0 and 1 overlap by .* across the cell "
                                           r"\(image shift " + re.escape(shift) + r"\)"):
        periodic([0.5, 0.5], [first, other], [3.0, 3.0])


def test_a_cell_not_longer_than_the_largest_diameter_is_refused():
    """A disc would touch (L = d) or overlap (L < d) its own image: a degenerate cell."""
    for l1 in (0.9, 1.0):
        with pytest.raises(PackingError, match=r"periodic cell length L1 = .* must exceed the "
                                               r"largest diameter 1.0: .* its own image"):
            periodic([0.5, 0.25], [[0.5, 0.5], [0.5, 2.0]], [l1, 3.0])
    assert periodic([0.5, 0.25], [[0.5, 0.5], [0.5, 2.0]], [1.01, 3.0]).n == 2


def test_periodic_round_trip_and_file_attribute(tmp_path):
    pk = relaxed_cell(4, 3, seed=1)[0]
    path = pk.save(tmp_path / "cell.h5")
    back = Packing.load(path)
    assert back.boundary == "periodic"
    for a, b in ((back.radii, pk.radii), (back.positions, pk.positions),
                 (back.lengths, pk.lengths)):
        assert np.array_equal(a.view(np.uint64), b.view(np.uint64))
    with h5py.File(path, "r") as f:
        assert f.attrs["boundary"] == "periodic" and int(f.attrs["schema_version"]) == 2
    assert SCHEMA_VERSION == 2


def test_a_version_1_file_reads_as_walls():
    """A sample file written before the boundary existed (schema version 1)."""
    path = DATA / "n1024_s26.h5"
    with h5py.File(path, "r") as f:
        assert int(f.attrs["schema_version"]) == 1 and "boundary" not in f.attrs
    pk = Packing.load(path)
    assert pk.boundary == "walls" and pk.n == 1024
    assert isostaticity(pk, 1.0).isostatic


def test_a_file_without_the_attribute_or_with_an_unknown_one(tmp_path):
    path = periodic([0.5, 0.5], [[0.5, 0.5], [2.0, 0.5]], [3.0, 1.5]).save(tmp_path / "c.h5")
    with h5py.File(path, "a") as f:
        f.attrs["boundary"] = "helical"
    with pytest.raises(FileFormatError, match="unknown boundary 'helical'"):
        Packing.load(path)
    with h5py.File(path, "a") as f:
        del f.attrs["boundary"]
        f.attrs["schema_version"] = 1
    assert Packing.load(path).boundary == "walls"


# --------------------------------------------------------------------------------------
# pairs, gaps and G


def three_disc_scene():
    """Disc 0 touches disc 1 across the left edge and disc 2 across the bottom edge.

    Cell (3, 2). Disc 1's image shifted (-1, 0) sits at (-0.5, 0.25), 0.75 = R0 + R1
    left of disc 0; disc 2's image shifted (0, -1) sits at (0.625, -0.25), at
    (0.375, -0.5) from disc 0: distance 0.625 = R0 + R2 (a 3-4-5 triangle). Discs 1 and
    2 are nearest through the image (1, -1): d = (1.125, -0.5), gap sqrt(1.515625) - 0.625.
    Every coordinate is dyadic, so the closed contacts have gaps of exactly 0.
    """
    radii = np.array([0.375, 0.375, 0.25])
    pos = np.array([[0.25, 0.25], [2.5, 0.25], [0.625, 1.75]])
    return periodic(radii, pos, [3.0, 2.0])


def test_three_disc_scene_gaps_are_the_analytic_ones():
    pk = three_disc_scene()
    i, j, s = find_periodic_pairs(pk.radii, pk.positions, pk.lengths, 0.7)
    assert i.tolist() == [0, 0, 1] and j.tolist() == [1, 2, 2]
    assert s.tolist() == [[-1, 0], [0, -1], [1, -1]]
    h = gaps(pk.radii, pk.dofs, i, j, s)
    assert h[0] == 0.0 and h[1] == 0.0
    assert h[2] == pytest.approx(np.sqrt(1.515625) - 0.625, abs=1e-15)
    # only the two contacts within a small margin
    i, j, s = find_periodic_pairs(pk.radii, pk.positions, pk.lengths, 0.1)
    assert list(zip(i.tolist(), j.tolist(), map(tuple, s.tolist()), strict=True)) == \
        [(0, 1, (-1, 0)), (0, 2, (0, -1))]


def test_three_disc_scene_rigidity_rows_are_the_analytic_ones():
    """e from disc 0 to the image: (-1, 0) and (0.6, -0.8). dh/dr_0 = -e, dh/dr_j = e,
    dh/dL1 = n1 e_x, dh/dL2 = n2 e_y: opening the cell opens both contacts."""
    pk = three_disc_scene()
    i, j, s = np.array([0, 0]), np.array([1, 2]), np.array([[-1, 0], [0, -1]])
    g = rigidity_matrix(pk.radii, pk.dofs, i, j, shift=s).toarray()
    #                 x0    y0    x1    y1    x2    y2    L1   L2
    want = np.array([[1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
                     [-0.6, 0.8, 0.0, 0.0, 0.6, -0.8, 0.0, 0.8]])
    assert np.allclose(g, want, rtol=0, atol=1e-15)


def brute_periodic_pairs(radii, wrapped, lengths, margin, reach=2):
    """Every (i, j, shift) with gap < margin over the shifts in [-reach, reach]^2, i < j or
    i = j with shift > (0, 0), by the kernel's operations in its order (exact compare)."""
    rows = []
    for n1 in range(-reach, reach + 1):
        for n2 in range(-reach, reach + 1):
            off = np.array([n1 * lengths[0], n2 * lengths[1]])
            d = (wrapped[None, :, :] + off) - wrapped[:, None, :]
            gap = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) - radii[:, None] \
                - radii[None, :]
            ii, jj = np.nonzero(gap < margin)
            own = n1 > 0 or (n1 == 0 and n2 > 0)
            for a, b in zip(ii, jj, strict=True):
                if b > a or (a == b and own):
                    rows.append((a, b, n1, n2))
    rows.sort()
    arr = np.array(rows, dtype=np.int64).reshape(-1, 4)
    return arr[:, 0], arr[:, 1], arr[:, 2:]


def random_cell(n, lengths, seed):
    rng = np.random.default_rng(seed)
    lengths = np.asarray(lengths, float)
    return rng.uniform(0.25, 0.5, n), rng.uniform(0.0, 1.0, (n, 2)) * lengths, lengths


@pytest.mark.parametrize("n, lengths", [(40, (6.0, 5.0)), (300, (17.0, 13.5)),
                                        (3, (1.05, 7.0)), (5, (1.6, 1.3)), (9, (2.5, 2.2))])
@pytest.mark.parametrize("seed", [0, 1])
def test_find_periodic_pairs_matches_brute_force(n, lengths, seed):
    """Overlapping gases included; cells of 1 or 2 neighbour cells across, where pairs
    meet several images and a disc its own one, are the cases a wrap can get wrong."""
    radii, pos, lengths = random_cell(n, lengths, seed)
    for margin in (-0.02, 0.0, 0.03, 0.15, 0.6):
        got = find_periodic_pairs(radii, pos, lengths, margin)
        want = brute_periodic_pairs(radii, pos, lengths, margin)
        assert all(g.dtype == np.int64 for g in got)
        assert len(got[0]) == len(want[0])
        for g, w in zip(got, want, strict=True):
            assert np.array_equal(g, w)
    if n >= 40:
        assert len(got[0]) > n


def test_shifts_refer_to_the_positions_given_wrapped_or_not():
    radii, pos, lengths = random_cell(60, (8.0, 6.5), 3)
    pos = np.round(pos * 2**20) / 2**20  # dyadic, so whole-cell moves are exact
    k = np.random.default_rng(4).integers(-3, 4, size=pos.shape)
    i, j, s = find_periodic_pairs(radii, pos, lengths, 0.2)
    i2, j2, s2 = find_periodic_pairs(radii, pos + k * lengths, lengths, 0.2)
    assert np.array_equal(i, i2) and np.array_equal(j, j2)
    assert np.array_equal(s2, s + k[i] - k[j])
    u2 = np.concatenate([(pos + k * lengths).ravel(), lengths])
    u = np.concatenate([pos.ravel(), lengths])
    assert np.array_equal(gaps(radii, u2, i2, j2, s2), gaps(radii, u, i, j, s))


@pytest.mark.parametrize("lengths", [(6.0, 5.0), (1.2, 2.3)])
def test_rigidity_matrix_matches_finite_differences_of_the_gaps(lengths):
    """Central differences of h with respect to every disc coordinate and to L1, L2; the
    small cell has pairs meeting two images and discs within reach of their own image."""
    radii, pos, lengths = random_cell(12 if lengths[0] > 2 else 3, lengths, 5)
    u = np.concatenate([pos.ravel(), lengths])
    i, j, s = find_periodic_pairs(radii, pos, lengths, 0.6)
    assert len(i) > 0
    if lengths[0] < 2:
        assert np.any(i == j)  # a disc and its own image
    g = rigidity_matrix(radii, u, i, j, shift=s).toarray()
    eps = 1e-6
    fd = np.empty_like(g)
    for k in range(len(u)):
        du = np.zeros_like(u)
        du[k] = eps
        fd[:, k] = (gaps(radii, u + du, i, j, s) - gaps(radii, u - du, i, j, s)) / (2 * eps)
    assert np.abs(g - fd).max() < 1e-8
    assert np.abs(g[:, -2:]).max() > 0.1  # the length columns are exercised
    # the rates are G du, and a rigid translation opens or closes nothing
    du = np.random.default_rng(6).normal(size=len(u))
    assert np.allclose(gap_rates(radii, u, i, j, du, shift=s), g @ du, rtol=0, atol=1e-13)
    t = np.zeros_like(u)
    t[0:-2:2], t[1:-2:2] = 0.3, -0.7
    assert np.abs(g @ t).max() < 1e-14


def test_dense_rows_and_column_map_agree_with_the_sparse_matrix():
    pk = three_disc_scene()
    i, j, s = find_periodic_pairs(pk.radii, pk.positions, pk.lengths, 0.7)
    full = rigidity_matrix(pk.radii, pk.dofs, i, j, shift=s).toarray()
    rows = geometry.rigidity_rows(pk.radii, pk.dofs, i, j, shift=s)
    assert np.array_equal(rows, full)
    dofs = network_dofs(3, np.zeros(3, bool), periodic=True)
    assert dofs.tolist() == [2, 3, 4, 5, 6, 7]  # disc 0 pinned
    columns = np.full(8, -1)
    columns[dofs] = np.arange(len(dofs))
    sub = rigidity_matrix(pk.radii, pk.dofs, i, j, columns, shift=s).toarray()
    assert np.array_equal(sub, full[:, dofs])


# --------------------------------------------------------------------------------------
# statics


def virial(packing, net):
    """(sum_c f_c d_x e_x, sum_c f_c d_y e_y): L1 F1 and L2 F2 at equilibrium."""
    d = geometry.branch_vectors(packing.dofs, net.i, net.j, net.shift)
    e = d / np.linalg.norm(d, axis=1)[:, None]
    return float(np.sum(net.forces * d[:, 0] * e[:, 0])), \
        float(np.sum(net.forces * d[:, 1] * e[:, 1]))


@pytest.mark.parametrize("m, rows", [(3, 2), (4, 4)])
def test_triangular_lattice_carries_the_forces_known_by_symmetry(m, rows):
    """Equal discs, six contacts each, under isotropic p: every contact carries
    f = p d / sqrt(3) (the stress p = (3/2) f d / (sqrt(3)/2 d^2) per disc). The lattice
    is hyperstatic (N_c = 3N > 2N'), so the least-squares forces are the symmetric ones.
    In the 3 x 2 cell each disc meets two images of some neighbours."""
    pk = triangular_lattice(m, rows, offset=(0.1, 0.2))
    p = 1.0
    net = force_network(pk, geometry.biaxial_forces(p, 0.0, pk.lengths))
    assert len(net.i) == 3 * pk.n and not net.rattler.any()
    assert np.allclose(net.forces, p / np.sqrt(3.0), rtol=1e-10, atol=0)
    assert net.residual < 1e-12
    l1f1, l2f2 = virial(pk, net)
    assert l1f1 == pytest.approx(pk.lengths[0] * p * pk.lengths[1], rel=1e-12)
    assert l2f2 == pytest.approx(pk.lengths[1] * p * pk.lengths[0], rel=1e-12)
    rep = isostaticity(pk, p)
    assert rep.boundary == "periodic" and rep.n_required == 2 * pk.n
    assert rep.rank == 2 * pk.n  # rigid
    assert not rep.isostatic and rep.failures == [f"N_c = {3 * pk.n} != 2N' = {2 * pk.n}"]


@pytest.fixture(scope="module", params=[1, 3])
def cell(request):
    """(packing, lengths0, LP contacts and multipliers): an isostatic periodic cell."""
    return relaxed_cell(4, 3, seed=request.param)


def test_relaxed_cell_is_isostatic_with_two_n_prime_contacts(cell):
    pk, lengths0, _ = cell
    rep = isostaticity(pk, 1.0, lengths0=lengths0)
    assert rep.isostatic, rep.failures
    assert rep.n_contacts == 2 * rep.n_prime == rep.rank == rep.n_required
    assert rep.force_residual < 1e-12 and rep.min_force > 0
    text = str(rep)
    assert "boundary                     periodic" in text and "isostatic: yes" in text
    assert "2N'  " in text and "2N' + 2" not in text


def test_statics_forces_are_the_lp_multipliers_and_balance_the_cell(cell):
    """Two independent methods: HiGHS's multipliers of the test's LP, and the LU solve of
    G^T f = grad W with one disc pinned; and the virial sum_c f d_x e_x = L1 F1."""
    pk, lengths0, (li, lj, ls, lf) = cell
    loads = geometry.biaxial_forces(1.0, 0.0, lengths0)
    net = force_network(pk, loads)
    assert np.array_equal(net.i, li) and np.array_equal(net.j, lj)
    assert np.array_equal(net.shift, ls)
    assert np.allclose(net.forces, lf, rtol=1e-6, atol=1e-9)
    l1f1, l2f2 = virial(pk, net)
    assert l1f1 == pytest.approx(pk.lengths[0] * loads[0], rel=1e-12)
    assert l2f2 == pytest.approx(pk.lengths[1] * loads[1], rel=1e-12)


def test_the_pinned_disc_does_not_change_the_forces(cell):
    """Pinning any disc, or none (a least-squares solve of the whole system), gives the
    same forces: the equations dropped with the pinned disc follow from the others."""
    pk, lengths0, _ = cell
    loads = geometry.biaxial_forces(1.0, 0.3, lengths0)
    net = force_network(pk, loads)
    g = rigidity_matrix(pk.radii, pk.dofs, net.i, net.j, shift=net.shift)
    grad_w = geometry.load_gradient(pk.n, loads)
    discs = np.flatnonzero(~net.rattler)
    for pin in discs[[0, len(discs) // 2, -1]]:
        keep = np.setdiff1d(network_dofs(pk.n, net.rattler), [2 * pin, 2 * pin + 1])
        f, residual = solve_forces(g[:, keep], grad_w[keep])
        assert np.allclose(f, net.forces, rtol=1e-11, atol=1e-13)
        assert np.abs(g.T @ f - grad_w).max() < 1e-12
    unpinned = np.linalg.lstsq(g.toarray().T, grad_w, rcond=None)[0]
    assert np.allclose(unpinned, net.forces, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("shift", [(0.37, -1.91), (5.5, 2.25), (-0.001, 0.0)])
def test_translating_the_cell_changes_no_force(cell, shift):
    """Every disc moved by the same vector (then wrapped): the same contacts, each with the
    same force, and the same report."""
    pk, lengths0, _ = cell
    moved = periodic(pk.radii, pk.positions + np.asarray(shift), pk.lengths)
    loads = geometry.biaxial_forces(1.0, 0.0, lengths0)
    a, b = force_network(pk, loads), force_network(moved, loads)

    def keyed(packing, net):
        d = geometry.branch_vectors(packing.dofs, net.i, net.j, net.shift)
        keys = [(int(i), int(j), round(float(x), 6), round(float(y), 6))
                for i, j, (x, y) in zip(net.i, net.j, d, strict=True)]
        return dict(zip(keys, net.forces, strict=True))

    fa, fb = keyed(pk, a), keyed(moved, b)
    assert fa.keys() == fb.keys()
    assert max(abs(fa[k] - fb[k]) for k in fa) < 1e-11
    ra, rb = isostaticity(pk, 1.0, lengths0=lengths0), isostaticity(moved, 1.0, lengths0=lengths0)
    assert rb.isostatic and (ra.n_contacts, ra.rank) == (rb.n_contacts, rb.rank)


def test_report_sees_an_opened_contact_in_a_periodic_cell(cell):
    pk, lengths0, _ = cell
    radii = pk.radii.copy()
    k = int(np.argmax(radii))
    radii[k] *= 1 - 1e-7  # shrinking a non-rattler opens its contacts
    rep = isostaticity(periodic(radii, pk.positions, pk.lengths), 1.0, lengths0=lengths0)
    assert not rep.isostatic and rep.n_contacts < rep.n_required


# --------------------------------------------------------------------------------------
# exact rigid equilibrium of a periodic cell (granular.rigid, periodic=True)


@pytest.fixture(scope="module", params=[0, 2])
def rigid_cell(request):
    """(radii, u0, loads, RigidResult): relax_rigid from a loose 6 x 5 periodic cell."""
    from granular.rigid import relax_rigid

    radii, u0 = loose_cell(6, 5, request.param)
    loads = geometry.biaxial_forces(1.0, 0.0, u0[-2:])
    return radii, u0, loads, relax_rigid(radii, u0, loads, trust=0.05, periodic=True)


def test_relax_rigid_reaches_an_isostatic_periodic_equilibrium(rigid_cell):
    radii, u0, loads, res = rigid_cell
    assert res.success, res.message
    n_prime = int((~res.rattler).sum())
    assert len(res.forces) == 2 * n_prime and res.forces.min() > 0
    g = rigidity_matrix(radii, res.u, res.i, res.j, shift=res.shift)
    assert np.abs(g.T @ res.forces - geometry.load_gradient(len(radii), loads)).max() < 1e-11
    assert np.abs(gaps(radii, res.u, res.i, res.j, res.shift)).max() < 1e-13
    pos, lengths = geometry.split(res.u)
    i, j, s = find_periodic_pairs(radii, pos, lengths, 0.1)
    assert gaps(radii, res.u, i, j, s).min() > -1e-13  # nothing overlaps, rattlers included
    pk = periodic(radii, pos, lengths)
    rep = isostaticity(pk, 1.0, lengths0=u0[-2:])
    assert rep.isostatic, rep.failures
    assert rep.n_contacts == len(res.forces) and rep.n_rattlers == int(res.rattler.sum())
    w = np.array([h["W"] for h in res.history])
    assert w[0] <= loads[0] * u0[-2] + loads[1] * u0[-1] + 1e-12
    assert np.all(np.diff(w) <= 1e-10)  # the load energy never rises


def test_relaxed_periodic_cell_is_lp_optimal_with_its_forces_as_multipliers(rigid_cell):
    """From the equilibrium, a fresh LP (scipy, no warm start), disc 0 pinned, finds no
    descent direction, and its multipliers are the forces of relax_rigid."""
    from granular.rigid import periodic_lp_step

    radii, _, loads, res = rigid_cell
    grad_w = geometry.load_gradient(len(radii), loads)
    pin = int(np.flatnonzero(~res.rattler)[0])
    bounds = np.full(len(res.u), 0.01)
    bounds[2 * pin:2 * pin + 2] = 0.0
    du, i, j, s, f = periodic_lp_step(radii, res.u, grad_w, 0.01, bounds=bounds)
    assert grad_w @ du > -1e-9
    index = {(a, b, c, d): k for k, (a, b, (c, d)) in
             enumerate(zip(res.i.tolist(), res.j.tolist(), res.shift.tolist(), strict=True))}
    mine = np.zeros(len(i))
    for k, (a, b, (c, d)) in enumerate(zip(i.tolist(), j.tolist(), s.tolist(), strict=True)):
        if (a, b, c, d) in index:
            mine[k] = res.forces[index[(a, b, c, d)]]
    assert np.allclose(f, mine, atol=1e-6 * res.forces.max())


# --------------------------------------------------------------------------------------
# components not built for periodic cells refuse them


def test_prepare_refuses_a_periodic_cell_too_small_before_any_work():
    from granular import prepare

    with pytest.raises(InputError, match="periodic cell needs n >= 32"):
        prepare(16, seed=0, boundary="periodic")
    with pytest.raises(InputError, match="boundary must be one of"):
        prepare(16, seed=0, boundary="box")


def test_gqsm_and_asd_take_a_periodic_packing(cell):
    from granular import drivers

    assert drivers.get("gqsm").boundaries == drivers.get("asd").boundaries == (
        "walls", "periodic")


@pytest.fixture
def walled_only():
    """A driver that lists only the walls in ``boundaries`` (as a plugin's may): GQSM
    so restricted, registered as "walled-gqsm" for one test."""
    from granular import drivers
    from granular.drivers.gqsm import GQSMDriver

    class WalledGQSM(GQSMDriver):
        name = "walled-gqsm"
        boundaries = ("walls",)

    drivers.register(WalledGQSM.name, WalledGQSM, replace=True)
    yield WalledGQSM.name
    drivers.registry.unregister(WalledGQSM.name)


def test_drivers_and_the_environment_refuse_a_periodic_packing(cell, walled_only):
    from granular import drivers, loading
    from granular.env import BiaxialEnv

    name = walled_only
    pk = cell[0]
    driver = drivers.get(name)()
    loading = loading.get("biaxial")(1.0)
    loading.reset(pk.lengths)
    with pytest.raises(InputError, match=rf"periodic cells are not yet supported by the "
                                         rf"{name} driver"):
        driver.reset(pk, loading)
    with pytest.raises(InputError, match="periodic cells are not yet supported"):
        BiaxialEnv(packing=pk, driver=name)


def test_sample_figure_draws_the_cell_with_the_discs_cut_by_its_edges(tmp_path):
    """Disc 0 crosses the left edge and disc 1 the bottom one: each is drawn again on the
    far side, where its image reaches into the cell."""
    from granular.analysis.figures import cell_images, sample_sketch

    radii = np.array([0.5, 0.25])
    pos = np.array([[0.2, 1.0], [1.5, 0.1]])  # disc 0 crosses x = 0, disc 1 crosses y = 0
    centres, sizes = cell_images(radii, pos, np.array([3.0, 2.0]))
    got = sorted((round(x, 9), round(y, 9), r) for (x, y), r in zip(centres, sizes, strict=True))
    assert got == [(0.2, 1.0, 0.5), (1.5, 0.1, 0.25), (1.5, 2.1, 0.25), (3.2, 1.0, 0.5)]
    path = sample_sketch(periodic(radii, pos, [3.0, 2.0]), tmp_path / "fig.png")
    assert path.stat().st_size > 1000


def test_granular_info_reports_the_boundary(cell, tmp_path, capsys):
    from granular.cli import main

    path = cell[0].save(tmp_path / "cell.h5")
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "  boundary: periodic" in out and "N_c" in out


def test_granular_run_refuses_a_periodic_sample_with_a_clear_message(cell, tmp_path, capsys,
                                                                    walled_only):
    from granular.cli import main

    path = cell[0].save(tmp_path / "cell.h5")
    out = tmp_path / "log.h5"
    assert main(["run", str(path), "--driver", walled_only, "--q-max", "0.01", "--dq",
                 "0.01", "-o", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"periodic cells are not yet supported by the {walled_only} driver" in err
    assert not out.exists()
