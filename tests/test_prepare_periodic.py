"""prepare(n, seed, boundary="periodic"): isotropic compaction of a periodic cell to an
exactly rigid isostatic state, checked independently of the package's statics."""

import numpy as np
import pytest

from granular import geometry
from granular.prepare import prepare
from granular.statics import isostaticity


@pytest.fixture(scope="module", params=[(64, 0), (64, 1), (128, 0)])
def sample(request):
    n, seed = request.param
    return prepare(n, seed, boundary="periodic")


def test_a_periodic_sample_is_a_rigid_isostatic_equilibrium(sample):
    pk = sample
    assert pk.boundary == "periodic"
    assert np.all((pk.positions >= 0) & (pk.positions < pk.lengths))
    report = isostaticity(pk, 1.0)
    assert report.isostatic, report.failures
    assert report.boundary == "periodic"
    assert report.n_contacts == report.n_required == 2 * report.n_prime
    # independent check: minimum-image gaps of every pair within reach, brute force
    d = pk.positions[:, None, :] - pk.positions[None, :, :]
    d -= pk.lengths * np.round(d / pk.lengths)
    dist = np.hypot(d[..., 0], d[..., 1]) - pk.radii[:, None] - pk.radii[None, :]
    np.fill_diagonal(dist, np.inf)
    assert dist.min() >= -1e-12 * 2 * pk.radii.max()
    assert report.force_residual <= 1e-10 * 2 * pk.radii.mean()
    assert report.min_force > 0


def test_packing_fraction_is_the_bulk_one(sample):
    """No wall layers: phi near 0.84 for diameters uniform in [0.5, 1] (the box gives
    0.79-0.82 at these sizes)."""
    phi = np.pi * np.sum(sample.radii**2) / np.prod(sample.lengths)
    assert 0.82 <= phi <= 0.86


def test_translating_a_sample_changes_no_contact_or_force(sample):
    pk = sample
    base = isostaticity(pk, 1.0)
    i, j, s = geometry.find_periodic_pairs(pk.radii, pk.positions, pk.lengths, 1e-9)
    for shift in ((0.37, -1.21), (0.5 * pk.lengths[0], 0.25 * pk.lengths[1])):
        moved = type(pk)(pk.radii, np.mod(pk.positions + shift, pk.lengths), pk.lengths,
                         boundary="periodic")
        rep = isostaticity(moved, 1.0)
        assert rep.isostatic
        assert rep.n_contacts == base.n_contacts and rep.n_rattlers == base.n_rattlers
        assert rep.min_force == pytest.approx(base.min_force, rel=1e-9)
        assert rep.max_force == pytest.approx(base.max_force, rel=1e-9)
        i2, j2, _ = geometry.find_periodic_pairs(moved.radii, moved.positions, moved.lengths,
                                                 1e-9)
        assert sorted(zip(i, j, strict=True)) == sorted(zip(i2, j2, strict=True))


def test_the_same_request_gives_the_same_bits(sample):
    n = len(sample.radii)
    seed = sample.metadata["seed"]
    again = prepare(n, seed, boundary="periodic")
    assert np.array_equal(again.positions, sample.positions)
    assert np.array_equal(again.lengths, sample.lengths)
