"""Rigid equilibrium by sequential LP, rattlers and the isostaticity report."""

import numpy as np
import pytest
from samples import lattice_start

from granular import geometry
from granular.packing import Packing
from granular.rigid import lp_step, relax_rigid
from granular.statics import isostaticity, rattlers


@pytest.fixture(scope="module")
def relaxed():
    radii, u = lattice_start(64, seed=3)
    loads = (u[-1], u[-2])  # F1 = p L2, F2 = p L1 with p = 1
    return radii, u, loads, relax_rigid(radii, u, loads, trust=0.05)


def test_relax_rigid_reaches_isostatic_equilibrium(relaxed):
    radii, u0, loads, res = relaxed
    assert res.success, res.message
    n = len(radii)
    n_prime = int((~res.rattler).sum())
    assert len(res.forces) == 2 * n_prime + 2
    assert res.forces.min() > 0
    # KKT: grad W = G^T f on the force-carrying contacts, at round-off
    g = geometry.rigidity_matrix(radii, res.u, res.i, res.j)
    resid = g.T @ res.forces - geometry.load_gradient(n, loads)
    assert np.abs(resid).max() < 1e-11
    # contacts closed exactly, nothing overlaps anywhere
    assert np.abs(geometry.gaps(radii, res.u, res.i, res.j)).max() < 1e-13
    pos, lengths = geometry.split(res.u)
    i, j = geometry.find_pairs(radii, pos, lengths, 0.1)
    assert geometry.gaps(radii, res.u, i, j).min() > -1e-13


def test_load_energy_decreases_monotonically(relaxed):
    _, u0, loads, res = relaxed
    w = np.array([h["W"] for h in res.history])
    w0 = loads[0] * u0[-2] + loads[1] * u0[-1]
    assert w[0] <= w0 + 1e-12
    assert np.all(np.diff(w) <= 1e-10)


def test_final_state_is_lp_optimal(relaxed):
    """From the equilibrium, a fresh HiGHS LP finds no descent direction."""
    radii, _, loads, res = relaxed
    grad_w = geometry.load_gradient(len(radii), loads)
    du, i, j, f = lp_step(radii, res.u, grad_w, trust=0.01)
    assert grad_w @ du > -1e-9
    # its multipliers are the forces of our network
    idx = {(a, b): k for k, (a, b) in enumerate(zip(res.i, res.j, strict=True))}
    mine = np.zeros(len(i))
    for k, (a, b) in enumerate(zip(i, j, strict=True)):
        if (a, b) in idx:
            mine[k] = res.forces[idx[(a, b)]]
    assert np.allclose(f, mine, atol=1e-6 * res.forces.max())


def test_report_on_relaxed_packing(relaxed):
    radii, u0, loads, res = relaxed
    pk = Packing(radii, res.u[:-2].reshape(-1, 2), res.u[-2:])
    rep = isostaticity(pk, 1.0, lengths0=u0[-2:])
    assert rep.isostatic, rep.failures
    assert rep.n_contacts == 2 * rep.n_prime + 2 == rep.rank
    assert rep.force_residual < 1e-10
    assert rep.max_overlap < 1e-12 and rep.max_abs_gap < 1e-12
    assert "isostatic: yes" in str(rep)


def test_report_detects_overlap_and_open_contact(relaxed):
    radii, u0, _, res = relaxed
    k = int(res.i[res.j >= 0][0])  # a network disc with disc contacts
    for shift in (1e-8, -1e-8):
        u = res.u.copy()
        u[2 * k] += shift
        rep = isostaticity(Packing(radii, u[:-2].reshape(-1, 2), u[-2:]), 1.0,
                           lengths0=u0[-2:])
        assert not rep.isostatic
        assert rep.failures


def test_hyperstatic_lattice_is_not_isostatic():
    """Equal discs on a touching square lattice: N_c > 2N' + 2."""
    m = 4
    pos = (np.stack(np.meshgrid(np.arange(m), np.arange(m)), -1).reshape(-1, 2) + 0.5) * 1.0
    pk = Packing(np.full(m * m, 0.5), pos, [m, m])
    rep = isostaticity(pk, 1.0)
    assert rep.n_contacts > rep.n_required
    assert not rep.isostatic


def test_rattlers_iterative_removal():
    # disc 0 touches 1, 2 only -> rattler; then 1 has 2 contacts left -> rattler too
    i = np.array([0, 0, 1, 1, 2, 2, 2, 3, 3, 3])
    j = np.array([1, 2, 2, -1, -1, -2, 3, -3, -4, -2])
    r = rattlers(4, i, j)
    assert r.tolist() == [True, True, False, False]


def test_bad_pressure_is_refused(relaxed):
    radii, _, _, res = relaxed
    pk = Packing(radii, res.u[:-2].reshape(-1, 2), res.u[-2:])
    from granular import InputError

    for p in (0.0, -1.0, np.nan):
        with pytest.raises(InputError, match="pressure"):
            isostaticity(pk, p)


def test_report_round_trips_through_its_dict(relaxed):
    from granular.statics import IsostaticityReport

    radii, u0, _, res = relaxed
    pk = Packing(radii, res.u[:-2].reshape(-1, 2), res.u[-2:])
    rep = isostaticity(pk, 1.0, lengths0=u0[-2:])
    again = IsostaticityReport.from_dict(rep.as_dict())
    assert again == rep and str(again) == str(rep)
