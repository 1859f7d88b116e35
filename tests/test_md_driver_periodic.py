"""The MD driver on a periodic sample behind env.step(dq): every state reached is a
soft equilibrium by an independent numpy check, and translating the sample changes
nothing."""

import numpy as np
import pytest
from samples import min_image_forces

from granular.env import BiaxialEnv
from granular.packing import Packing
from granular.prepare import prepare

DQ, STEPS, TOL = 2e-3, 3, 1e-5


@pytest.fixture(scope="module")
def cell():
    return prepare(64, 0, boundary="periodic")


def run(packing):
    env = BiaxialEnv(packing=packing, driver="md", driver_options={"tol": TOL})
    env.reset()
    states = []
    for _ in range(STEPS):
        obs, _, terminated, truncated, info = env.step(DQ)
        assert not terminated and not truncated
        states.append((float(obs["q"]), env.unwrapped.driver.state(), dict(obs)))
    return env, states


@pytest.fixture(scope="module")
def runs(cell):
    return run(cell)


def test_every_state_is_a_soft_equilibrium_of_the_cell(cell, runs):
    env, states = runs
    driver = env.unwrapped.driver
    unit = env.unwrapped.p * cell.mean_diameter
    for q, st, _ in states:
        pos, lengths = st.u[:-2].reshape(-1, 2), st.u[-2:]
        assert np.all((pos >= 0) & (pos < lengths))
        force, push, overlap = min_image_forces(cell.radii, pos, lengths, driver.k_n)
        assert np.abs(force).max() <= 2 * TOL * unit
        f1, f2 = driver.loading.wall_forces(q)
        assert push == pytest.approx([f1, f2], abs=2 * TOL * unit * np.sqrt(cell.n))
        assert 0 < overlap <= 10 * max(f1, f2) / driver.k_n   # soft, small overlaps
        assert len(st.i) > 2 * 0.8 * cell.n   # a contact network, not a gas
    # the cell follows the load: compressed along 2, expanded along 1
    first, last = states[0][2], states[-1][2]
    assert last["eps22"] > first["eps22"] > 0


def test_the_snapshot_packing_is_periodic(runs):
    env, _ = runs
    snap = env.unwrapped._snapshot()
    assert snap.boundary == "periodic" and snap.packing.boundary == "periodic"


def test_translating_the_sample_changes_no_result(cell, runs):
    _, states = runs
    shift = np.array([0.41, -1.3])
    moved = Packing(cell.radii, np.mod(cell.positions + shift, cell.lengths), cell.lengths,
                    boundary="periodic")
    _, again = run(moved)
    for (q, a, oa), (q2, b, ob) in zip(states, again, strict=True):
        assert q == q2
        assert b.u[-2:] == pytest.approx(a.u[-2:], rel=1e-9)
        assert len(a.i) == len(b.i)
        # equal to the strain resolution of the equilibrium, tol p<d> / K_N ~ 1e-10
        assert ob["eps22"] == pytest.approx(oa["eps22"], abs=1e-9)


def increments(driver, qs):
    out = []
    for q in qs:
        (r,) = list(driver.advance(q))
        out.append((r.lengths.copy(), r.lost.copy(), r.gained.copy()))
    return out


def test_checkpoint_restore_resumes_exactly(cell):
    from granular.drivers.md import MDDriver
    from granular.loading.biaxial import Biaxial

    def start():
        driver = MDDriver(tol=TOL)
        driver.reset(cell, Biaxial.on(cell))
        return driver

    qs = [k * DQ for k in range(1, 5)]
    driver = start()
    increments(driver, qs[:2])
    ckpt = driver.checkpoint()
    rest = increments(driver, qs[2:])
    other = start()
    other.restore(ckpt)
    again = increments(other, qs[2:])
    for a, b in zip(rest, again, strict=True):
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_strain_control_drives_l2_and_measures_the_cell_stress(cell):
    from test_md_driver import Squeeze

    env = BiaxialEnv(cell, driver="md", loading=Squeeze(1.0), driver_options={"tol": TOL})
    env.reset()
    unit = cell.mean_diameter
    sigma = []
    for _ in range(3):
        obs, _, terminated, truncated, info = env.step(5e-5)
        assert not terminated and not truncated
        driver = env.unwrapped.driver
        st = driver.engine.state()
        assert st.lengths[1] == cell.lengths[1] * (1.0 - env.unwrapped.q)
        _, push, _ = min_image_forces(cell.radii, st.positions, st.lengths, driver.k_n)
        assert abs(push[0] - cell.lengths[1]) <= 2 * TOL * unit * np.sqrt(cell.n)
        r = info["events"][-1]
        assert r.diagnostics["F2"] == pytest.approx(push[1], rel=1e-9)
        sigma.append(r.diagnostics["sigma22"])
    assert min(sigma) > 1.0   # compressing L2 from the reset state (sigma22 = p) loads it
