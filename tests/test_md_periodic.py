"""The MD engine on a periodic cell (granular.kernels.md.periodic): minimum-image
forces, the cell lengths as degrees of freedom, bits shared by every path."""

import numpy as np
import pytest
from samples import largest_energy_error, min_image_forces

from granular.errors import GranularError, InputError
from granular.kernels.md import MDEngine


def jammed_square(side=8, spacing=0.93, seed=2):
    """A square lattice of overlapping discs in a periodic cell, contacts across every edge."""
    rng = np.random.default_rng(seed)
    radii = rng.uniform(0.45, 0.5, side * side)
    g = (np.arange(side) + 0.5) * spacing
    xx, yy = np.meshgrid(g, g)
    pos = np.c_[xx.ravel(), yy.ravel()] + rng.uniform(-0.02, 0.02, (side * side, 2))
    return radii, pos, np.array([side * spacing, side * spacing])


def hexagonal(m=6, rows=6, overlap=0.02, seed=3):
    """Equal discs on a triangular lattice compressed by ``overlap`` (a stable state)."""
    a = 1.0 - overlap
    h = np.sqrt(3.0) / 2.0 * a
    pos = np.array([[(k + 0.5 * (r % 2) + 0.25) * a, (r + 0.5) * h]
                    for r in range(rows) for k in range(m)])
    rng = np.random.default_rng(seed)
    return np.full(m * rows, 0.5), pos, np.array([m * a, rows * h]), rng


def test_forces_and_cell_push_match_minimum_image_brute_force():
    radii, pos, box = jammed_square()
    eng = MDEngine(radii, pos, box, k_n=1e3, boundary="periodic")
    force, push = eng.forces()
    ref_f, ref_push, _ = min_image_forces(radii, pos, box, 1e3)
    assert np.abs(force - ref_f).max() <= 1e-9 * np.abs(ref_f).max()
    assert np.allclose(push, ref_push, rtol=1e-12)
    assert eng.boundary == "periodic"
    # the push is the contact stress: F^c_a = A sigma_aa / L_a
    assert np.all(push > 0)


@pytest.mark.parametrize("shift", [(0.3, -0.7), (3.1, 2.2)])
def test_translating_the_discs_changes_no_force(shift):
    radii, pos, box = jammed_square()
    a = MDEngine(radii, pos, box, k_n=1e3, boundary="periodic").forces()
    moved = np.mod(pos + np.asarray(shift), box)
    b = MDEngine(radii, moved, box, k_n=1e3, boundary="periodic").forces()
    assert np.abs(a[0] - b[0]).max() <= 1e-9 * np.abs(a[0]).max()
    assert np.allclose(a[1], b[1], rtol=1e-12)


def run_paths(**kw):
    """600 steps of the compressed cell (about 75 list rebuilds; a team that waits for a
    core spins, so the steps are kept few)."""
    radii, pos, box = jammed_square()
    rng = np.random.default_rng(4)
    eng = MDEngine(radii, pos, box, k_n=1e3, damping=0.2, boundary="periodic",
                   forces=(162.0, 162.0), **kw)
    eng.set_state(velocities=rng.normal(0.0, 0.05, pos.shape))
    eng.run(600)
    return eng.state(), eng.rebuilds


def test_serial_team_and_parallel_paths_give_the_same_bits():
    (a, ra), (b, rb), (c, _) = run_paths(threads=1), run_paths(threads=2), \
        run_paths(serial=False)
    assert ra > 50 and ra == rb   # the cell moved: the lists were rebuilt
    for name in ("positions", "velocities", "lengths", "wall_velocities"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert np.array_equal(getattr(a, name), getattr(c, name)), name


def energy_error(dt_factor, mobile, t_end=0.4, samples=40):
    radii, pos, box, rng = hexagonal()
    k_n = 1e4
    push = min_image_forces(radii, pos, box, k_n)[1]
    eng = MDEngine(radii, pos, box, k_n=k_n, dt_factor=dt_factor, boundary="periodic",
                   forces=tuple(0.97 * push), walls_mobile=mobile)
    eng.set_state(velocities=rng.normal(0.0, 0.2, pos.shape))
    return largest_energy_error(eng, t_end, samples)[0], eng.state().lengths - box


def test_energy_is_conserved_second_order_in_a_held_cell():
    coarse, fine = energy_error(0.1, False)[0], energy_error(0.05, False)[0]
    assert 3.0 <= coarse / fine <= 5.5


def test_energy_is_conserved_second_order_with_mobile_cell_lengths():
    """E = K + U_el + F.L with the lengths moving under F^c - F: the drift divides by
    the predicted mid-step lengths, which keeps the scheme second order."""
    (coarse, moved), (fine, _) = energy_error(0.1, True), energy_error(0.05, True)
    assert np.abs(moved).max() > 1e-3       # the cell did move
    assert 3.0 <= coarse / fine <= 5.5
    radii, pos, box, _ = hexagonal()
    scale = 0.5 * 1e4 * 0.02**2 * 3 * len(radii)   # U_el of the compressed lattice
    assert fine <= 1e-3 * scale


def test_fire_balances_the_cell_lengths_under_stress():
    """Stress control: at the FIRE minimum the contact stress is the applied one,
    sigma_aa L_b = F_a, by an independent numpy evaluation of the final state."""
    radii, pos, box = jammed_square()
    f_app = (0.5 * 180.0, 0.6 * 180.0)
    eng = MDEngine(radii, pos, box, k_n=1e3, boundary="periodic", forces=f_app)
    res = eng.fire(1e-9 * 1e3, max_steps=200_000)
    assert res.converged, res.message
    st = eng.state()
    force, push, _ = min_image_forces(radii, st.positions, st.lengths, 1e3)
    assert np.abs(force).max() <= 1e-6
    assert np.allclose(push, f_app, rtol=1e-8)


def test_strain_control_carries_the_discs_affinely():
    radii = np.full(16, 0.2)
    pos = (np.stack(np.meshgrid(np.arange(4), np.arange(4)), -1).reshape(16, 2) + 0.5) * 2.0
    box = np.array([8.0, 8.0])
    eng = MDEngine(radii, pos, box, k_n=1e3, boundary="periodic", walls_mobile=False)
    eng.set_wall_velocity(1, -0.5)
    eng.run(1000)
    st = eng.state()
    assert st.lengths[0] == pytest.approx(8.0 - 0.5 * 1000 * eng.dt, rel=1e-12)
    assert np.allclose(st.positions, pos * st.lengths / box, rtol=1e-12, atol=1e-12)


def test_a_cell_shorter_than_three_cutoffs_is_refused():
    radii, pos, box = jammed_square(side=3)
    with pytest.raises(InputError, match="periodic cell needs"):
        MDEngine(radii, pos, box, boundary="periodic")
    with pytest.raises(InputError, match="boundary"):
        MDEngine(radii, pos, box, boundary="torus")


def test_a_collapsing_cell_stops_with_a_clear_error():
    radii, pos, box = jammed_square(side=4, spacing=1.2)
    eng = MDEngine(radii * 0.3, pos, box, k_n=1e3, boundary="periodic",
                   walls_mobile=False)
    eng.set_wall_velocity(1, -2.0)
    with pytest.raises(GranularError, match="shorter than three"):
        eng.run(20_000)
