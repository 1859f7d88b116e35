"""granular.analysis.order: psi6 on lattices where it is known exactly, and its reading of
disorder."""

import numpy as np
import pytest

from granular import InputError, Packing
from granular.analysis.order import CRYSTALLISED_FRACTION, bond_order, delaunay_bonds, psi6


def triangular(cols: int, rows: int, spacing: float = 1.0) -> np.ndarray:
    """Centres of a cols x rows patch of the triangular lattice (odd rows shifted by half a
    spacing), the lower-left centre at (spacing / 2, spacing / 2)."""
    x, y = np.meshgrid(np.arange(cols, dtype=float), np.arange(rows, dtype=float))
    x = x + 0.5 * (y % 2)
    return np.stack([(x.ravel() + 0.5) * spacing,
                     (y.ravel() * np.sqrt(3) / 2 + 0.5) * spacing], axis=1)


def test_one_bond_gives_the_phase_of_six_times_its_angle():
    angles = np.array([0.0, 0.3, 1.0, 2.5])
    bonds = 2.0 * np.stack([np.cos(angles), np.sin(angles)], axis=1)  # any length
    values = psi6(5, np.arange(4), bonds)
    assert np.allclose(values[:4], np.exp(6j * angles), rtol=0, atol=1e-12)
    assert np.isnan(values[4])  # no bond: undefined


def test_triangular_lattice_has_psi6_one_whatever_its_orientation():
    pts = triangular(12, 12)
    col, row = np.arange(144) % 12, np.arange(144) // 12
    core = (col > 0) & (col < 11) & (row > 0) & (row < 11)
    theta = 0.37
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    for centres, phase in ((pts, 1.0), (pts @ rot.T, np.exp(6j * theta))):
        i, bonds, interior = delaunay_bonds(centres)
        values = psi6(len(centres), i, bonds)
        # the hull (the outer ring, about) is left out; the discs just inside it miss a
        # neighbour or two, but those they have are still 60 degrees apart
        assert interior.sum() >= 10 * 10
        assert np.allclose(values[interior], phase, rtol=0, atol=1e-12)
        counts = np.bincount(i, minlength=len(centres))
        assert np.all(counts[core] == 6)


def test_square_lattice_has_psi6_zero():
    # four nearest neighbours at 0, 90, 180 and 270 degrees: exp(6 i theta) = 1, -1, 1, -1
    # (a Delaunay triangulation of the square lattice is degenerate: the bonds are given)
    n = 25
    side = np.arange(5, dtype=float)
    x, y = np.meshgrid(side, side)
    pts = np.stack([x.ravel(), y.ravel()], axis=1)
    diff = pts[None, :, :] - pts[:, None, :]
    near = np.isclose(np.hypot(diff[..., 0], diff[..., 1]), 1.0)
    i, j = np.nonzero(near)
    values = psi6(n, i, pts[j] - pts[i])
    inner = (x.ravel() % 4 != 0) & (y.ravel() % 4 != 0)
    assert np.all(np.abs(values[inner]) < 1e-12)
    # a disc on an edge (three bonds: 0, 90, 270 degrees) has |psi6| = 1/3
    edge = (x.ravel() == 0) & (y.ravel() % 4 != 0)
    assert np.allclose(np.abs(values[edge]), 1 / 3, rtol=0, atol=1e-12)


def test_a_triangular_crystal_of_touching_discs_is_flagged():
    pts = triangular(10, 10)
    box = np.array([10.5, 9 * np.sqrt(3) / 2 + 1.0])
    packing = Packing(np.full(len(pts), 0.5), pts, box)
    r = bond_order(packing)
    assert r.ordered_fraction == 1.0 and r.crystallised
    assert r.mean_abs == pytest.approx(1.0, abs=1e-12)
    assert "100.0 % of" in r.summary() and ": crystallised" in r.summary()


def test_a_periodic_triangular_cell_has_every_disc_ordered():
    cols, rows = 6, 6
    pts = triangular(cols, rows)
    cell = np.array([cols, rows * np.sqrt(3) / 2])
    packing = Packing(np.full(len(pts), 0.5), pts, cell, boundary="periodic")
    r = bond_order(packing)
    assert r.interior.all()
    assert np.allclose(np.abs(r.psi6), 1.0, rtol=0, atol=1e-12)


def test_random_points_are_far_below_the_flag():
    # an ideal gas: about six nearly random phases per point, |psi6| ~ 1/sqrt(6)
    rng = np.random.default_rng(0)
    pts = rng.uniform(0.0, 50.0, (2500, 2))
    i, bonds, interior = delaunay_bonds(pts)
    mag = np.abs(psi6(len(pts), i, bonds))[interior]
    assert np.mean(mag > 0.7) < 0.5 * CRYSTALLISED_FRACTION
    assert 0.2 < np.mean(mag) < 0.5


def test_bad_input_is_named():
    with pytest.raises(InputError, match="bonds must have shape"):
        psi6(3, np.array([0, 1]), np.zeros((3, 2)))
    with pytest.raises(InputError, match="length 0"):
        psi6(2, np.array([0]), np.zeros((1, 2)))
    with pytest.raises(InputError, match="at least 3 discs"):
        delaunay_bonds(np.zeros((2, 2)))
    packing = Packing(np.full(3, 0.5), triangular(3, 1), np.array([3.5, 1.0]))
    with pytest.raises(InputError, match="threshold"):
        bond_order(packing, threshold=1.5)
