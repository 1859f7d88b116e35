"""Contact pairs (Taichi cell list), gaps and the rigidity matrix G.

The cell list is checked against a brute-force O(N^2) search written here in
numpy: same pairs, same order, bit for bit. G is checked against a central
finite-difference Jacobian of the gaps.
"""

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from granular import geometry
from granular.geometry import (
    WALL_X_HI,
    WALL_X_LO,
    WALL_Y_HI,
    WALL_Y_LO,
    PairGaps,
    find_pairs,
    gaps,
    rigidity_matrix,
    rigidity_row,
)
from granular.kernels.cells import PairFinder

# --------------------------------------------------------------------------------------
# reference implementation and sample builders


def brute_pairs(radii, positions, lengths, margin):
    """Every pair with gap < margin, by checking all N(N-1)/2 disc pairs and 4N walls.

    Gaps are evaluated with the same operations in the same order as the kernel
    (|r_i - r_j| - R_i - R_j, L - x - R, x - R), so the comparison is exact.
    """
    radii = np.asarray(radii, dtype=np.float64)
    pos = np.asarray(positions, dtype=np.float64)
    n = len(radii)
    d = pos[:, None, :] - pos[None, :, :]
    dist = np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1])
    gap = dist - radii[:, None] - radii[None, :]
    close = (gap < margin) & (np.arange(n)[None, :] > np.arange(n)[:, None])
    di, dj = np.nonzero(close)
    i_parts, j_parts = [di], [dj]
    x, y = pos[:, 0], pos[:, 1]
    wall_gaps = {
        WALL_X_HI: lengths[0] - x - radii,
        WALL_Y_HI: lengths[1] - y - radii,
        WALL_X_LO: x - radii,
        WALL_Y_LO: y - radii,
    }
    for code, h in wall_gaps.items():
        (k,) = np.nonzero(h < margin)
        i_parts.append(k)
        j_parts.append(np.full(len(k), code))
    i = np.concatenate(i_parts).astype(np.int64)
    j = np.concatenate(j_parts).astype(np.int64)
    key = np.lexsort((j, i))
    return i[key], j[key]


def assert_same_pairs(got, want):
    gi, gj = got
    wi, wj = want
    assert gi.dtype == np.int64 and gj.dtype == np.int64
    assert len(gi) == len(wi), f"{len(gi)} pairs found, brute force has {len(wi)}"
    assert np.array_equal(gi, wi) and np.array_equal(gj, wj)


def jittered_lattice(n, rng, spacing=1.1, jitter=0.04, aspect=1.0):
    """A valid polydisperse packing of n discs: R in [0.25, 0.5] on a jittered lattice.

    spacing - 2 jitter >= 1 (the largest diameter), so no two discs overlap and
    every disc is inside the box; the box is generally not a multiple of a cell.
    """
    nx = max(1, int(np.ceil(np.sqrt(n * aspect))))
    ny = int(np.ceil(n / nx))
    cells = np.stack(np.meshgrid(np.arange(nx), np.arange(ny)), axis=-1).reshape(-1, 2)
    cells = cells[rng.permutation(len(cells))[:n]]
    pos = (cells + 0.5) * spacing + rng.uniform(-jitter, jitter, size=(n, 2))
    radii = rng.uniform(0.25, 0.5, size=n)
    lengths = np.array([nx * spacing, ny * spacing])
    return radii, pos, lengths


def random_gas(n, rng, lengths):
    """Discs R in [0.25, 0.5] at uniform random positions (overlaps allowed)."""
    lengths = np.asarray(lengths, dtype=np.float64)
    radii = rng.uniform(0.25, 0.5, size=n)
    pos = rng.uniform(0.0, 1.0, size=(n, 2)) * lengths
    return radii, pos, lengths


# --------------------------------------------------------------------------------------
# find_pairs against the brute force


@pytest.mark.parametrize("n", [2, 17, 256, 2000])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_find_pairs_matches_brute_force_on_lattice_packings(n, seed):
    rng = np.random.default_rng(seed)
    radii, pos, lengths = jittered_lattice(n, rng, aspect=1.0 + 0.5 * seed)
    counts = []
    for margin in (-0.02, 0.0, 0.03, 0.15, 0.6):
        want = brute_pairs(radii, pos, lengths, margin)
        assert_same_pairs(find_pairs(radii, pos, lengths, margin), want)
        counts.append(len(want[0]))
    # the margins span from (almost) no pair to many disc-disc and wall pairs
    assert counts == sorted(counts)
    if n >= 17:
        assert counts[-1] > n


@pytest.mark.parametrize("seed", [3, 4])
@pytest.mark.parametrize("n", [17, 256])
def test_find_pairs_matches_brute_force_on_overlapping_gas(n, seed):
    rng = np.random.default_rng(seed)
    side = np.sqrt(n) * 0.9
    radii, pos, lengths = random_gas(n, rng, (side * 1.3, side / 1.3))
    for margin in (0.0, 0.1, 0.45):
        assert_same_pairs(find_pairs(radii, pos, lengths, margin),
                          brute_pairs(radii, pos, lengths, margin))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.sampled_from([3, 40]),
       margin=st.floats(-0.1, 1.5), l1=st.floats(0.8, 12.0), l2=st.floats(0.8, 12.0))
def test_find_pairs_matches_brute_force_random_boxes(seed, n, margin, l1, l2):
    rng = np.random.default_rng(seed)
    radii, pos, lengths = random_gas(n, rng, (l1, l2))
    assert_same_pairs(find_pairs(radii, pos, lengths, margin),
                      brute_pairs(radii, pos, lengths, margin))


def test_output_is_sorted_and_coded():
    rng = np.random.default_rng(5)
    radii, pos, lengths = jittered_lattice(64, rng)
    i, j = find_pairs(radii, pos, lengths, 0.2)
    assert np.all(np.diff(i) >= 0)
    same_i = np.diff(i) == 0
    assert np.all(np.diff(j)[same_i] > 0)  # strictly increasing j within one i: no duplicates
    disc = j >= 0
    assert np.all(i[disc] < j[disc])
    assert set(np.unique(j[~disc])) == {WALL_X_HI, WALL_Y_HI, WALL_X_LO, WALL_Y_LO}


@pytest.mark.parametrize("multiple", [True, False])
def test_discs_on_cell_borders(multiple):
    """Centres at cell borders +- ~1e-9: pairs in adjacent cells right at the threshold.

    With R = R_max = 0.5 the gap between lattice neighbours is cx - 1 +- O(eps);
    when L is a multiple of the cell size, cx equals the cell size and every
    neighbour pair sits within 1e-8 of gap == margin, on either side.
    """
    rng = np.random.default_rng(11 if multiple else 12)
    margin = 0.25
    cell = 1.0 + margin  # 2 R_max + margin
    if multiple:
        lengths = np.array([6 * cell, 5 * cell])
    else:
        lengths = np.array([6.4 * cell, 5.7 * cell])
    finder = PairFinder(2)  # only used to read the grid it would choose
    nx, ny = finder.grid(lengths, cell)
    assert (nx, ny) == (6, 5)
    cx, cy = lengths[0] / nx, lengths[1] / ny
    if multiple:
        assert cx == pytest.approx(cell, rel=1e-15) and cy == pytest.approx(cell, rel=1e-15)
    else:
        assert cx > 1.05 * cell and cy > 1.1 * cell
    kx, ky = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1))
    base = np.stack([kx.ravel() * cx, ky.ravel() * cy], axis=1)
    n = len(base)
    # distinct tiny offsets of random sign: no two pairs tie exactly at the threshold
    eps = rng.choice([-1.0, 1.0], size=(n, 2)) * rng.uniform(1.0, 5.0, size=(n, 2)) * 1e-9
    pos = base + eps
    radii = np.full(n, 0.5)
    radii[rng.permutation(n)[: n // 3]] = rng.uniform(0.25, 0.5, size=n // 3)
    want = brute_pairs(radii, pos, lengths, margin)
    got = find_pairs(radii, pos, lengths, margin)
    assert_same_pairs(got, want)
    if multiple:
        # a real test of the threshold: some neighbour pairs are in, some just out
        wi, wj = want
        disc = wj >= 0
        h = gaps(radii, np.concatenate([pos.ravel(), lengths]), wi[disc], wj[disc])
        assert np.sum(np.abs(h - margin) < 1e-7) >= 10
        full = brute_pairs(radii, pos, lengths, margin + 1e-7)
        assert len(full[0]) > len(wi)
    # lengths chosen so the other grids (a margin changes the cell) are exercised too
    for m in (0.0, 0.1, 0.5):
        assert_same_pairs(find_pairs(radii, pos, lengths, m),
                          brute_pairs(radii, pos, lengths, m))


def test_wall_pairs_at_the_threshold():
    rng = np.random.default_rng(13)
    margin = 0.1
    lengths = np.array([7.3, 4.1])
    n = 40
    radii = rng.uniform(0.25, 0.5, size=n)
    pos = rng.uniform(1.5, 2.5, size=(n, 2))
    eps = rng.choice([-1.0, 1.0], size=n) * rng.uniform(1.0, 5.0, size=n) * 1e-9
    side = np.arange(n) % 4
    # put each disc at gap margin + eps from one wall
    pos[side == 0, 0] = lengths[0] - radii[side == 0] - margin - eps[side == 0]
    pos[side == 1, 1] = lengths[1] - radii[side == 1] - margin - eps[side == 1]
    pos[side == 2, 0] = radii[side == 2] + margin + eps[side == 2]
    pos[side == 3, 1] = radii[side == 3] + margin + eps[side == 3]
    want = brute_pairs(radii, pos, lengths, margin)
    walls = want[1] < 0
    assert 5 < walls.sum() < n  # some are in, some are out
    assert_same_pairs(find_pairs(radii, pos, lengths, margin), want)


@pytest.mark.parametrize("lengths", [(1.5, 1.3), (0.9, 0.8), (30.0, 1.2), (1.1, 25.0)])
def test_very_small_and_thin_boxes(lengths):
    """Boxes no wider than a cell: a 1 x 1 (or 1 x k) grid, all discs in one row of cells."""
    rng = np.random.default_rng(7)
    lengths = np.array(lengths)
    n = 3 if lengths.max() < 2 else 40
    radii, pos, _ = random_gas(n, rng, lengths)
    margin = 0.3
    cell = 2 * radii.max() + margin
    nx, ny = PairFinder(2).grid(lengths, cell)
    assert min(nx, ny) == 1
    if lengths.max() < 2:
        assert (nx, ny) == (1, 1)
    for m in (0.0, margin, 2.0):
        assert_same_pairs(find_pairs(radii, pos, lengths, m), brute_pairs(radii, pos, lengths, m))


def test_discs_slightly_outside_the_box_are_binned_at_the_edge():
    rng = np.random.default_rng(8)
    radii, pos, lengths = jittered_lattice(256, rng)
    pos = pos.copy()
    pos[:8, 0] = -1e-3 - rng.uniform(0, 1e-3, 8)
    pos[8:16, 1] = lengths[1] + 1e-3 + rng.uniform(0, 1e-3, 8)
    for m in (0.0, 0.2):
        assert_same_pairs(find_pairs(radii, pos, lengths, m), brute_pairs(radii, pos, lengths, m))


def test_pair_capacity_grows():
    """More pairs than the initial capacity (dense overlapping gas, big margin)."""
    rng = np.random.default_rng(9)
    n = 300
    radii, pos, lengths = random_gas(n, rng, (4.0, 4.0))
    finder = PairFinder(n)
    initial = finder.pair_capacity
    want = brute_pairs(radii, pos, lengths, 5.0)
    assert len(want[0]) == n * (n - 1) // 2 + 4 * n > initial
    assert_same_pairs(finder.find(radii, pos, lengths, 5.0), want)
    assert finder.pair_capacity >= len(want[0]) > initial
    # the grown finder keeps working, for fewer pairs and on other configurations
    assert_same_pairs(finder.find(radii, pos, lengths, 0.0), brute_pairs(radii, pos, lengths, 0.0))
    radii2, pos2, lengths2 = random_gas(n, rng, (3.0, 3.5))
    assert_same_pairs(finder.find(radii2, pos2, lengths2, 8.0),
                      brute_pairs(radii2, pos2, lengths2, 8.0))


def test_pair_capacity_grows_through_find_pairs():
    """The cached finder of geometry.find_pairs grows too, and then serves small searches."""
    rng = np.random.default_rng(10)
    n = 150
    radii, pos, lengths = random_gas(n, rng, (3.0, 2.5))
    small = brute_pairs(radii, pos, lengths, 0.0)
    assert_same_pairs(find_pairs(radii, pos, lengths, 0.0), small)
    want = brute_pairs(radii, pos, lengths, 4.0)
    assert len(want[0]) > geometry._finder(n, False).pair_capacity
    assert_same_pairs(find_pairs(radii, pos, lengths, 4.0), want)
    assert_same_pairs(find_pairs(radii, pos, lengths, 0.0), small)


def test_one_finder_serves_every_size_of_its_class():
    """find_pairs of N = 30 and then N = 45 discs: one finder, resized, and the pairs of
    each are the brute-force ones (the slots past N are never read)."""
    rng = np.random.default_rng(11)
    big = random_gas(45, rng, (6.0, 6.0))
    small = random_gas(30, rng, (5.0, 4.0))
    for radii, pos, lengths in (big, small, big):
        assert_same_pairs(find_pairs(radii, pos, lengths, 0.2),
                          brute_pairs(radii, pos, lengths, 0.2))
    assert geometry._finder(30, False) is geometry._finder(45, False)
    with pytest.raises(ValueError, match="1 to 1024 discs"):
        geometry._finder(30, False).resize(1025)


def test_cell_capacity_grows():
    rng = np.random.default_rng(14)
    n = 200
    finder = PairFinder(n, cell_capacity=4)
    radii, pos, lengths = random_gas(n, rng, (1.8, 1.8))
    assert finder.grid(lengths, 2 * radii.max() + 0.1) == (1, 1)
    assert_same_pairs(finder.find(radii, pos, lengths, 0.1), brute_pairs(radii, pos, lengths, 0.1))
    # now a sparse gas in a big box: many more cells than the capacity
    radii, pos, lengths = random_gas(n, rng, (60.0, 40.0))
    cell = 2 * radii.max() + 0.1
    nx, ny = finder.grid(lengths, cell)
    assert nx * ny > 4
    assert_same_pairs(finder.find(radii, pos, lengths, 0.1), brute_pairs(radii, pos, lengths, 0.1))
    assert finder.cell_capacity >= nx * ny
    # and back to a small grid after the reallocation
    radii, pos, lengths = random_gas(n, rng, (5.0, 6.0))
    assert_same_pairs(finder.find(radii, pos, lengths, 0.3), brute_pairs(radii, pos, lengths, 0.3))


def test_finder_rejects_wrong_size():
    finder = PairFinder(5)
    with pytest.raises(ValueError, match="5 discs"):
        finder.find(np.full(4, 0.5), np.ones((4, 2)), np.array([3.0, 3.0]), 0.1)


# --------------------------------------------------------------------------------------
# gaps: analytic cases


def _u(positions, lengths):
    return np.concatenate([np.asarray(positions, dtype=np.float64).ravel(),
                           np.asarray(lengths, dtype=np.float64)])


def test_gap_between_two_discs():
    radii = np.array([0.5, 0.25, 0.375])
    u = _u([[1.0, 1.0], [4.0, 5.0], [1.5, 1.25]], [10.0, 10.0])
    i = np.array([0, 1, 0, 2])
    j = np.array([1, 0, 2, 1])
    h = gaps(radii, u, i, j)
    d02 = np.hypot(0.5, 0.25)
    np.testing.assert_array_equal(h[:2], [5.0 - 0.75, 5.0 - 0.75])  # 3-4-5, symmetric
    assert h[2] == pytest.approx(d02 - 0.875, abs=1e-15)
    assert h[2] < 0  # discs 0 and 2 overlap
    assert h[3] == pytest.approx(np.hypot(2.5, 3.75) - 0.625, abs=1e-15)


def test_gaps_to_each_wall():
    radii = np.array([0.5, 0.25])
    u = _u([[0.75, 0.625], [2.5, 1.5]], [3.0, 2.0])
    i = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    j = np.array([WALL_X_HI, WALL_Y_HI, WALL_X_LO, WALL_Y_LO] * 2)
    h = gaps(radii, u, i, j)
    np.testing.assert_array_equal(h, [1.75, 0.875, 0.25, 0.125, 0.25, 0.25, 2.25, 1.25])


def test_gaps_follow_the_mobile_walls():
    radii = np.array([0.5, 0.5])
    pos = [[1.0, 1.0], [2.0, 1.0]]
    i, j = np.array([1, 1, 0, 0]), np.array([WALL_X_HI, WALL_Y_HI, WALL_X_LO, WALL_Y_LO])
    h1 = gaps(radii, _u(pos, [3.0, 2.0]), i, j)
    h2 = gaps(radii, _u(pos, [3.5, 2.25]), i, j)
    np.testing.assert_array_equal(h2 - h1, [0.5, 0.25, 0.0, 0.0])
    # a disc overlapping wall 1 has a negative gap
    assert gaps(radii, _u(pos, [2.25, 2.0]), i[:1], j[:1])[0] == -0.25


def test_gaps_of_mixed_pair_list_in_any_order():
    rng = np.random.default_rng(20)
    radii, pos, lengths = jittered_lattice(30, rng)
    i, j = find_pairs(radii, pos, lengths, 0.3)
    u = _u(pos, lengths)
    h = gaps(radii, u, i, j)
    perm = rng.permutation(len(i))
    np.testing.assert_array_equal(gaps(radii, u, i[perm], j[perm]), h[perm])
    # every pair found with margin 0.3 has a gap below 0.3, and the packing has no overlap
    assert np.all(h < 0.3) and np.all(h >= 0)
    assert gaps(radii, u, i[:0], j[:0]).shape == (0,)


# --------------------------------------------------------------------------------------
# rigidity matrix against finite differences


def fd_jacobian(radii, u, i, j, step=1e-6):
    jac = np.empty((len(i), len(u)))
    for k in range(len(u)):
        up, um = u.copy(), u.copy()
        up[k] += step
        um[k] -= step
        jac[:, k] = (gaps(radii, up, i, j) - gaps(radii, um, i, j)) / (2 * step)
    return jac


def all_pairs(n, rng, reversed_fraction=0.3):
    """Every disc pair (some written as (j, i)) and every disc against every wall."""
    i, j = np.triu_indices(n, k=1)
    flip = rng.random(len(i)) < reversed_fraction
    i, j = np.where(flip, j, i), np.where(flip, i, j)
    wi = np.repeat(np.arange(n), 4)
    wj = np.tile([WALL_X_HI, WALL_Y_HI, WALL_X_LO, WALL_Y_LO], n)
    return np.concatenate([i, wi]).astype(np.int64), np.concatenate([j, wj]).astype(np.int64)


def _check_against_fd(radii, u, i, j):
    g = rigidity_matrix(radii, u, i, j)
    assert sp.issparse(g)
    assert g.shape == (len(i), len(u))
    dense = g.toarray()
    fd = fd_jacobian(radii, u, i, j)
    np.testing.assert_allclose(dense, fd, rtol=0, atol=1e-7)
    return dense


def _random_scene(seed: int, n: int):
    """(radii, u, i, j): n discs in a random box, every disc and wall pair."""
    rng = np.random.default_rng(seed)
    lengths = rng.uniform(2.0, 6.0, size=2)
    radii = rng.uniform(0.25, 0.5, size=n)
    while True:  # keep the curvature 1/|r_i - r_j| of the gaps moderate
        pos = rng.uniform(0.0, 1.0, size=(n, 2)) * lengths
        d = np.linalg.norm(pos[:, None] - pos[None, :], axis=-1) + 10 * np.eye(n)
        if d.min() > 0.1:
            break
    i, j = all_pairs(n, rng)
    return radii, _u(pos, lengths), i, j


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 9))
def test_rigidity_matrix_is_the_jacobian_of_the_gaps(seed, n):
    radii, u, i, j = _random_scene(seed, n)
    dense = _check_against_fd(radii, u, i, j)
    disc = j >= 0
    # disc rows: unit normals, opposite on the two discs, zero on L1 and L2
    ni = dense[np.arange(len(i))[disc][:, None], 2 * i[disc][:, None] + [0, 1]]
    nj = dense[np.arange(len(i))[disc][:, None], 2 * j[disc][:, None] + [0, 1]]
    np.testing.assert_allclose(np.linalg.norm(ni, axis=1), 1.0, rtol=1e-14)
    np.testing.assert_array_equal(ni, -nj)
    assert not dense[disc][:, -2:].any()
    # wall rows: exactly +-1 entries; L1 (L2) only in the rows of wall 1 (2)
    walls = dense[~disc]
    assert set(np.unique(walls)) <= {-1.0, 0.0, 1.0}
    np.testing.assert_array_equal(dense[:, -2], (j == WALL_X_HI).astype(float))
    np.testing.assert_array_equal(dense[:, -1], (j == WALL_Y_HI).astype(float))
    np.testing.assert_array_equal(np.abs(walls).sum(axis=1),
                                  np.where(j[~disc] >= WALL_Y_HI, 2.0, 1.0))


def test_rigidity_matrix_of_found_contacts_in_a_packing():
    rng = np.random.default_rng(21)
    radii, pos, lengths = jittered_lattice(49, rng)
    i, j = find_pairs(radii, pos, lengths, 0.5)
    assert (j == WALL_X_HI).any() and (j == WALL_Y_HI).any() and (j >= 0).sum() > 40
    _check_against_fd(radii, _u(pos, lengths), i, j)


def test_rigidity_matrix_without_pairs():
    radii = np.array([0.5, 0.5])
    g = rigidity_matrix(radii, _u([[1, 1], [3, 1]], [5, 5]), np.zeros(0, np.int64),
                        np.zeros(0, np.int64))
    assert g.shape == (0, 6) and g.nnz == 0


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 9))
def test_single_rows_and_column_maps_agree_with_the_whole_matrix(seed, n):
    """A column map, and each row alone (scalar arithmetic), give the entries of the full G."""
    radii, u, i, j = _random_scene(seed, n)
    rng = np.random.default_rng(seed + 1)
    full = rigidity_matrix(radii, u, i, j).toarray()
    keep = rng.random(len(u)) < 0.6  # some unknowns left out, the others renumbered
    columns = np.where(keep, np.cumsum(keep) - 1, -1)
    sub = full[:, keep]
    np.testing.assert_array_equal(rigidity_matrix(radii, u, i, j, columns).toarray(), sub)
    for rows, cols in ((full, None), (sub, columns)):
        alone = np.array([rigidity_row(radii, u, a, b, cols) for a, b in zip(i, j, strict=True)])
        np.testing.assert_allclose(alone.reshape(rows.shape), rows, rtol=0.0, atol=1e-15)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 9))
def test_a_fixed_pair_list_gives_the_same_gaps(seed, n):
    """PairGaps (Newton's form: the index work done once) gives the gaps of its pairs at
    any configuration, with wall pairs in the list and without."""
    radii, u, i, j = _random_scene(seed, n)
    rng = np.random.default_rng(seed + 2)
    fixed = PairGaps(radii, i, j)
    for _ in range(3):
        v = u + 0.01 * rng.standard_normal(len(u))
        np.testing.assert_allclose(fixed(v), gaps(radii, v, i, j), rtol=0.0, atol=1e-14)
    disc = j >= 0
    np.testing.assert_allclose(PairGaps(radii, i[disc], j[disc])(u),
                               gaps(radii, u, i[disc], j[disc]), rtol=0.0, atol=1e-14)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 9))
def test_the_rates_of_a_fixed_pair_list_are_the_derivative_of_its_gaps(seed, n):
    """PairGaps.with_rates gives the gaps and dh/ds along u + s du: the rates of
    gap_rates, and the central difference of the gaps (second order: error ~ s^2
    |d2h/ds2| below 1e-8 here)."""
    radii, u, i, j = _random_scene(seed, n)
    rng = np.random.default_rng(seed + 3)
    du = rng.standard_normal(len(u))
    h, rate = PairGaps(radii, i, j).with_rates(u, du)  # gaps and rates together
    np.testing.assert_allclose(rate, geometry.gap_rates(radii, u, i, j, du), rtol=0.0,
                               atol=1e-14)
    s = 1e-5
    central = (gaps(radii, u + s * du, i, j) - gaps(radii, u - s * du, i, j)) / (2 * s)
    np.testing.assert_allclose(rate, central, rtol=0.0, atol=1e-6)
    np.testing.assert_allclose(h, gaps(radii, u, i, j), rtol=0.0, atol=1e-14)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 9), k=st.integers(0, 10**6),
       other=st.integers(0, 10**6))
def test_a_pair_list_with_one_pair_replaced_gives_that_lists_gaps(seed, n, k, other):
    """The PairGaps of a list with pair k swapped for another pair (disc for disc, wall
    for wall, or one kind for the other) gives that list's gaps, and the first list's
    stay its own."""
    radii, u, i, j = _random_scene(seed, n)
    fixed = PairGaps(radii, i, j)
    k, other = k % len(i), other % len(i)
    i2, j2 = i.copy(), j.copy()
    i2[k], j2[k] = i[other], j[other]
    swapped = PairGaps(radii, i2, j2)
    v = u + 0.01 * np.random.default_rng(seed + 4).standard_normal(len(u))
    np.testing.assert_allclose(swapped(v), gaps(radii, v, i2, j2), rtol=0.0, atol=1e-14)
    np.testing.assert_allclose(fixed(v), gaps(radii, v, i, j), rtol=0.0, atol=1e-14)


def _touching_scene(seed: int, m: int, periodic: bool):
    """(radii, u, du, i, j, shift) of m pairs of 2m discs in a 40 x 40.5 box or cell: pair
    k is disc k and disc m + k at a distance of 0.5-1.5 times the sum of their radii in a
    random direction (half of them overlap, h < 0); between walls one pair in ten is
    disc k and a wall instead, the disc's centre up to 0.4 beyond or short of a radius
    from it (half of those overlap too); in a periodic cell the second disc of a pair
    lies in a neighbouring image, (n1, n2) in {-1, 0, 1}^2."""
    rng = np.random.default_rng(seed)
    n = 2 * m
    lengths = np.array([40.0, 40.5])
    radii = rng.uniform(0.25, 0.5, n)
    pos = rng.uniform(1.0, 39.0, (n, 2))
    i, j = np.arange(m), m + rng.permutation(m)
    shift = rng.integers(-1, 2, (m, 2)) if periodic else np.zeros((m, 2), np.int64)
    angle = rng.uniform(0.0, 2 * np.pi, m)
    dist = rng.uniform(0.5, 1.5, m) * (radii[i] + radii[j])
    pos[j] = pos[i] + dist[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1) \
        - shift * lengths
    if not periodic:
        wall = rng.random(m) < 0.1
        w = rng.integers(1, 5, m)
        j = np.where(wall, -w, j)
        axis = (w - 1) % 2
        depth = radii[i] + rng.uniform(-0.4, 0.4, m)  # the disc's centre from the wall
        at = np.where(w <= 2, lengths[axis] - depth, depth)
        pos[i[wall], axis[wall]] = at[wall]
    u = _u(pos, lengths)
    return radii, u, rng.standard_normal(len(u)), i, j, shift if periodic else None


def _bits(a):
    return np.ascontiguousarray(a, np.float64).view(np.int64)


@pytest.mark.parametrize("periodic", [False, True])
def test_the_compiled_gaps_and_rates_are_the_numpy_bits(periodic):
    """PairGaps (numba loops) gives every gap and rate of 200000 pairs with exactly the bits
    of the numpy formulas: gaps and gap_rates between walls (wall pairs included), and
    |d| - (R_i + R_j) with the rates of gap_rates in a periodic cell; half of the pairs
    overlap (h < 0), walls included. Both sides call the C library's hypot and do the same
    IEEE operations in the same order on this machine, so they agree on any machine."""
    radii, u, du, i, j, shift = _touching_scene(7, 200_000, periodic)
    fixed = PairGaps(radii, i, j, shift)
    if shift is None:
        want = gaps(radii, u, i, j)
        assert (want[j < 0] < 0).sum() > 1000  # walls overlapped too
    else:
        d = geometry.branch_vectors(u, i, j, shift.astype(np.float64))
        want = np.hypot(d[:, 0], d[:, 1]) - (radii[i] + radii[j])
    assert 0.4 < (want < 0).mean() < 0.6
    want_rate = geometry.gap_rates(radii, u, i, j, du,
                                   None if shift is None else shift.astype(np.float64))
    np.testing.assert_array_equal(_bits(fixed(u)), _bits(want))
    h, rate = fixed.with_rates(u, du)
    np.testing.assert_array_equal(_bits(h), _bits(want))
    np.testing.assert_array_equal(_bits(rate), _bits(want_rate))


@pytest.mark.parametrize("periodic", [False, True])
def test_the_compiled_reach_is_the_ratio_test_of_the_gaps_and_rates(periodic):
    """PairGaps.closing_reach, through cut_step, cuts a path step exactly as ratio_test on
    the arrays of with_rates, for network pairs (floor 0) and rattler pairs (TOUCH_TOL,
    with touching pairs among them), on lists with pairs closing, opening and touching."""
    from granular.drivers.gqsm.path import cut_step, ratio_test
    from granular.drivers.gqsm.rattlers import TOUCH_TOL

    radii, u, du, i, j, shift = _touching_scene(11, 20_000, periodic)
    rng = np.random.default_rng(3)
    for size in (0, 1, 50, 20_000):
        rows = rng.permutation(len(i))[:size]
        fixed = PairGaps(radii, i[rows], j[rows], None if shift is None else shift[rows])
        h, rate = fixed.with_rates(u, du)
        for touch, floor in ((False, 0.0), (True, TOUCH_TOL)):
            least, touching = fixed.closing_reach(u, du, floor)
            for ds, push in ((10.0, 1e-3), (1e-4, 1e-5)):
                assert cut_step(least, touching, ds, push, touch) == \
                    ratio_test(h, rate, ds, push, touch)
            closing = (rate < 0) & (h > floor)
            assert least == (np.min(h[closing] / -rate[closing]) if closing.any() else np.inf)
            assert touching == bool(((rate < 0) & (h <= floor)).any())
    # the whole list has pairs closing from ahead and closing while touching (overlapped)
    assert np.isfinite(least) and touching
    assert cut_step(least, touching, 10.0, 1e-3, True) <= 1e-3 < 10.0


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 9))
def test_the_entry_values_fill_the_rigidity_matrix(seed, n):
    """rigidity_values, gathered where rigidity_entries gives a column, is the data of
    rigidity_matrix (walled), and rigidity_csr of the entries is that matrix."""
    radii, u, i, j = _random_scene(seed, n)
    cols, vals, ncol = geometry.rigidity_entries(radii, u, i, j)
    g = rigidity_matrix(radii, u, i, j)
    keep = cols.ravel() >= 0
    np.testing.assert_allclose(geometry.rigidity_values(u, i, j).ravel()[keep], g.data,
                               rtol=0.0, atol=1e-15)
    assert abs(geometry.rigidity_csr(cols, vals, ncol) - g).max() <= 1e-15
