"""Tests of the MD driver granular.drivers.md (soft contacts relaxed after each increment)."""

import numpy as np
import pytest
from samples import largest_energy_error, relaxed_packing
from test_md import brute_forces

from granular import geometry
from granular.drivers.gqsm import GQSMDriver
from granular.drivers.md import EquilibriumError, MDDriver
from granular.env import BiaxialEnv
from granular.errors import InputError
from granular.loading.base import LoadingPath
from granular.loading.biaxial import Biaxial


def start(packing, **options):
    """An MD driver reset on ``packing`` under the biaxial path at q = 0."""
    loading = Biaxial.on(packing)
    driver = MDDriver(**options)
    driver.reset(packing, loading)
    return driver, loading


def go(driver, q):
    """Advance to q; the increment's Rearrangement (None for a zero increment)."""
    out = list(driver.advance(q))
    assert len(out) <= 1
    return out[0] if out else None


def eps22(lengths, packing):
    return -(float(lengths[1]) - float(packing.lengths[1])) / float(packing.lengths[1])


@pytest.fixture(scope="module")
def pk():
    return relaxed_packing(36, 3)


def energy_error(packing, dt_factor, vrms=3e-5, t_end=0.3, samples=20):
    """max_t |E(t) - E(0)| of undamped MD from the driver's soft equilibrium, kicked."""
    driver, _ = start(packing, dt_factor=dt_factor)
    eng = driver.engine
    eng.set_damping(0.0)
    eng.set_state(velocities=np.random.default_rng(0).normal(0.0, vrms, (packing.n, 2)))
    return largest_energy_error(eng, t_end, samples)


def test_energy_conserved_at_second_order_without_damping(pk):
    coarse, e0 = energy_error(pk, 0.1)
    fine, _ = energy_error(pk, 0.05)
    assert coarse < 1e-9 * abs(e0)
    assert 3.0 <= coarse / fine <= 5.5


def test_equilibrium_meets_its_criterion_and_wall_forces(pk):
    driver, loading = start(pk)
    r = go(driver, 0.02)
    assert r.diagnostics["equilibrium"] == 1.0
    unit = pk.mean_diameter * loading.p
    tol = driver.options["tol"] * unit
    st = driver.engine.state()
    assert np.all(st.velocities == 0) and np.all(st.wall_velocities == 0)
    force, fc = brute_forces(pk.radii, st, driver.k_n, 0.0)   # independent all-pairs sums
    assert np.max(np.hypot(force[:, 0], force[:, 1])) <= tol
    f1, f2 = loading.wall_forces(0.02)
    assert abs(fc[0] - f1) <= tol and abs(fc[1] - f2) <= tol
    assert r.diagnostics["sigma22"] == pytest.approx(1.02, abs=tol / pk.lengths[0])
    # the reported contacts carry the load: G^T f = grad W up to the dropped weak ones
    s = driver.state()
    g = geometry.rigidity_matrix(pk.radii, s.u, s.i, s.j).T @ s.forces
    grad = geometry.load_gradient(pk.n, (f1, f2))
    assert np.max(np.abs(g - grad)) <= 10 * tol
    assert np.all(s.forces > 0)


@pytest.mark.parametrize("k_n", [1e2, 1e8])
def test_extreme_stiffness_is_stable(pk, k_n):
    driver, loading = start(pk, k_n=k_n)
    r = go(driver, 0.01)
    st = driver.engine.state()
    assert np.all(np.isfinite(st.positions)) and np.all(np.isfinite(st.lengths))
    assert r.diagnostics["equilibrium"] == 1.0
    u = np.concatenate([st.positions.ravel(), st.lengths])
    i, j = geometry.find_pairs(pk.radii, st.positions, st.lengths, 0.0)
    overlap = -geometry.gaps(pk.radii, u, i, j).min()
    # the largest contact force is a few p<d>: overlaps stay at that over K_N
    assert overlap * driver.k_n < 10 * pk.mean_diameter
    assert abs(eps22(st.lengths, pk)) < 0.05


def test_tiny_increment_gives_no_drift(pk):
    driver, _ = start(pk)
    r = go(driver, 0.01)
    e0 = eps22(r.lengths, pk)
    for k in range(1, 6):
        r = go(driver, 0.01 + k * 1e-9)
        assert r.diagnostics["equilibrium"] == 1.0
        assert len(r.lost) == 0 and len(r.gained) == 0
    # elastic part ~ 1e-9 * 30 / K_N; tol-level noise ~ tol p<d> / (K_N L)
    assert abs(eps22(r.lengths, pk) - e0) < 1e-12


def test_one_big_increment_reaches_the_same_state_family():
    """q = 0.2 in one step or in 200 steps of 1e-3: both equilibria, eps22 within 5 %."""
    pk3 = relaxed_packing(36, 3)
    out = []
    for steps in (1, 200):
        env = BiaxialEnv(pk3, driver="md", max_dq=0.2)
        env.reset()
        for _ in range(steps):
            obs, _, terminated, truncated, info = env.step(0.2 / steps)
            assert not terminated and not truncated
        assert info["events"][-1].diagnostics["equilibrium"] == 1.0
        out.append(float(obs["eps22"]))
    assert out[1] > 1e-3   # this sample rearranges on the way
    assert out[0] == pytest.approx(out[1], rel=0.05)


def test_unreachable_equilibrium_is_reported(pk):
    env = BiaxialEnv(pk, driver="md")
    env.reset()
    env.driver.options["max_steps"] = 5
    obs, _, terminated, truncated, info = env.step(0.02)
    assert truncated and not terminated
    assert "md" in info["truncated"] and "equilibrium" in info["truncated"]
    assert info["events"][-1].diagnostics["equilibrium"] == 0.0
    env.driver.options["max_steps"] = 2_000_000   # a bigger budget gets there
    obs, _, terminated, truncated, info = env.step(0.0)
    assert not truncated
    with pytest.raises(EquilibriumError):
        start(pk, max_steps=3)


def test_md_and_gqsm_agree_before_the_first_rearrangement(pk):
    loading = Biaxial.on(pk)
    gqsm = GQSMDriver()
    gqsm.reset(pk, loading)
    q1 = next(iter(gqsm.advance(0.2))).q   # GQSM's first rearrangement
    gqsm = GQSMDriver()
    gqsm.reset(pk, loading)
    q = 0.5 * q1
    list(gqsm.advance(q))
    assert eps22(gqsm.state().u[-2:], pk) == 0.0   # rigid: nothing moves before q1
    elastic = {}
    for k_n in (1e4, 1e5):
        driver, _ = start(pk, k_n=k_n)
        e0 = eps22(driver.engine.state().lengths, pk)
        r = go(driver, q)
        assert len(r.lost) == 0 and len(r.gained) == 0
        elastic[k_n] = eps22(r.lengths, pk) - e0
        back = go(driver, 0.0)   # elastic, hence reversible: unloading retraces it
        assert abs(eps22(back.lengths, pk) - e0) < 1e-3 * abs(elastic[k_n])
        del driver   # the next one takes its engine's kernels
    assert elastic[1e5] > 0
    assert elastic[1e4] / elastic[1e5] == pytest.approx(10.0, rel=0.1)
    assert abs(elastic[1e5]) < 1e-3 * q


def run_increments(driver, qs):
    out = []
    for q in qs:
        r = go(driver, q)
        out.append((r.lengths.copy(), r.lost.copy(), r.gained.copy()))
    return out


def test_checkpoint_restore_resumes_exactly_and_runs_repeat(pk):
    qs = [k * 2e-3 for k in range(1, 7)]
    driver, loading = start(pk)
    first = run_increments(driver, qs[:3])
    ckpt = driver.checkpoint()
    rest = run_increments(driver, qs[3:])
    del driver   # each next driver's engine takes the kernels of the one before
    other, _ = start(pk)
    other.restore(ckpt)
    again = run_increments(other, qs[3:])
    del other
    fresh, _ = start(pk)
    repeat = run_increments(fresh, qs)
    for a, b in zip(rest + first, again + repeat[:3], strict=True):
        assert np.array_equal(a[0], b[0])
        assert np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])
    assert np.array_equal(rest[-1][0], repeat[-1][0])


class Squeeze(LoadingPath):
    """Strain control: L2 = L2^0 (1 - q), wall 1 at sigma11 = p, at dq/dt = 0.05."""

    name = "squeeze"
    supported_drivers = ("md",)
    control = "strain"
    strain_rate = 0.05

    def wall_forces(self, q):
        return self.p * float(self.lengths0[1]), self.p * float(self.lengths0[0])

    def wall_forces_rate(self, q):
        return 0.0, 0.0

    def wall2_length(self, q):
        return float(self.lengths0[1]) * (1.0 - q)


def test_strain_control_moves_wall_2_and_measures_its_force(pk):
    env = BiaxialEnv(pk, driver="md", loading=Squeeze(1.0))
    env.reset()
    sigma = []
    for _ in range(4):
        obs, _, terminated, truncated, info = env.step(5e-5)
        assert not terminated and not truncated
        r = info["events"][-1]
        driver = env.driver
        st = driver.engine.state()
        assert st.lengths[1] == pk.lengths[1] * (1.0 - env.q)
        assert float(obs["eps22"]) == pytest.approx(env.q, rel=1e-12)
        _, fc = brute_forces(pk.radii, st, driver.k_n, 0.0)
        tol = driver.options["tol"] * pk.mean_diameter
        assert abs(fc[0] - pk.lengths[1]) <= tol      # wall 1 stays at sigma11 = p
        assert r.diagnostics["F2"] == pytest.approx(fc[1], abs=tol)
        assert r.diagnostics["sigma22"] == pytest.approx(fc[1] / pk.lengths[0])
        sigma.append(r.diagnostics["sigma22"])
    assert sigma[1] > sigma[0] > 0.5   # compressing from the reset state loads wall 2
    with pytest.raises(InputError):
        BiaxialEnv(pk, driver="gqsm", loading=Squeeze(1.0))


def test_bad_options_are_refused(pk):
    for bad in ({"k_n": -1.0}, {"tol": 0.0}, {"damping": -0.1}, {"relax": "sgd"},
                {"max_steps": 0}, {"wall_mass": 0.0}, {"nope": 1}):
        with pytest.raises(InputError):
            MDDriver(**bad)

    class NoRate(Squeeze):
        strain_rate = 0.0

    loading = NoRate.on(pk)
    with pytest.raises(InputError, match="strain_rate"):
        MDDriver().reset(pk, loading)


def test_damped_dynamics_reaches_the_same_equilibrium(pk):
    """The damped relaxation (no FIRE) ends in an equilibrium at the same strain."""
    fire, _ = start(pk)
    damped, _ = start(pk, relax="damped", damping=1.0, tol=1e-4)
    a, b = go(fire, 0.004), go(damped, 0.004)
    assert b.diagnostics["equilibrium"] == 1.0 and b.diagnostics["md_time"] > 0
    assert b.diagnostics["max_force"] <= 1e-4
    assert eps22(a.lengths, pk) == pytest.approx(eps22(b.lengths, pk), rel=0.02)


def test_soft_state_is_a_valid_packing_with_its_elastic_overlap(pk):
    """env.packing of an MD state validates: its overlap bound is the largest f / K_N."""
    env = BiaxialEnv(pk, driver="md", driver_options={"k_n": 1e4})
    env.reset(seed=0)
    env.step(0.01)
    st = env.driver.state()
    d_max = 2.0 * pk.radii.max()
    assert st.overlap_tol == pytest.approx(st.forces.max() / 1e4 / d_max, rel=1e-5)
    overlaps = -geometry.gaps(pk.radii, st.u, st.i, st.j) / d_max
    assert overlaps.max() <= st.overlap_tol
    assert overlaps.max() > 1e-6            # soft: more than the rigid closure tolerance
    packing = env.packing
    assert packing.overlap_tol == st.overlap_tol
    np.testing.assert_array_equal(packing.lengths, st.u[-2:])
