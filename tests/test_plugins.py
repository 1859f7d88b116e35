"""The two loading-path plugins in plugins/: found through entry points only, the
proportional path checked against the biaxial test (rigid grains feel only the stress
ratio) and by the wall balance and the load energy of GQSM runs, the strain-rate path
refused by every quasi-static driver when the environment is built."""

from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
from granular_proportional import Proportional
from granular_strainrate import StrainRate, wall2_stress
from samples import relaxed_packing

import granular
from granular import drivers
from granular import loading as loading_registry
from granular.errors import InputError
from granular.loading import Strains

ROOT = Path(__file__).resolve().parents[1]


def run_env(packing, loading, targets, driver="gqsm", check=None):
    """Step a BiaxialEnv through the q values ``targets``; (env, events, observations)."""
    env = granular.BiaxialEnv(packing, driver=driver, loading=loading, max_dq=1.0)
    env.reset(seed=0)
    events, obs_list, q = [], [], 0.0
    for target in targets:
        obs, _, terminated, _, info = env.step(target - q)
        q = target
        assert not terminated, info.get("failure")
        events += info["events"]
        obs_list.append(obs)
        if check is not None:
            check(env, info["events"])
    return env, events, obs_list


# --- registration -------------------------------------------------------------

@pytest.mark.parametrize("name, dist, value", [
    ("proportional", "granular-proportional", "granular_proportional:Proportional"),
    ("strain-rate", "granular-strainrate", "granular_strainrate:StrainRate"),
])
def test_plugins_register_through_their_own_entry_points(name, dist, value):
    (ep,) = [e for e in metadata.entry_points(group="granular.loading") if e.name == name]
    assert ep.value == value
    assert ep.dist.name == dist  # declared by the plugin's own distribution
    cls = loading_registry.get(name)
    assert cls.name == name and cls.__module__ == value.split(":")[0]


def test_granular_itself_never_names_the_plugins():
    sources = [p.read_text() for p in (ROOT / "granular").rglob("*.py")]
    sources.append((ROOT / "pyproject.toml").read_text())  # no entry point of ours names them
    for text in sources:
        assert "granular_proportional" not in text and "granular_strainrate" not in text


# --- proportional path: analytic --------------------------------------------

def test_proportional_stresses_forces_and_work_increment():
    rng = np.random.default_rng(0)
    for _ in range(20):
        p = rng.uniform(0.5, 2.0)
        path = Proportional(p)
        lengths0 = rng.uniform(5.0, 20.0, 2)
        path.reset(lengths0)
        q = rng.uniform(-1.5 * p, 1.5 * p)
        f1, f2 = path.wall_forces(q)
        s11, s22 = f1 / lengths0[1], f2 / lengths0[0]
        assert (s11 + s22) / 2 == pytest.approx(p, rel=1e-14)      # constant mean stress
        assert s22 - s11 == pytest.approx(q, rel=1e-12, abs=1e-14)  # the deviator
        r1, r2 = path.wall_forces_rate(q)
        g1, g2 = path.wall_forces(q + 0.25)
        assert (g1 - f1, g2 - f2) == pytest.approx((0.25 * r1, 0.25 * r2), rel=1e-12)
        # dW per unit initial area is F . dL / (L1^0 L2^0) for any finite move at fixed q
        before, after = lengths0 * rng.uniform(0.9, 1.1, 2), lengths0 * rng.uniform(0.9, 1.1, 2)
        s0, s1 = path.strains(before), path.strains(after)
        d = Strains(s1.eps11 - s0.eps11, s1.eps22 - s0.eps22, s1.eps_v - s0.eps_v)
        direct = (f1 * (after[0] - before[0]) + f2 * (after[1] - before[1])) / lengths0.prod()
        assert path.work_increment(q, d) == pytest.approx(direct, rel=1e-10, abs=1e-15)


# --- proportional path: GQSM and ASD runs -----------------------------------

@pytest.mark.parametrize("driver, q_max", [("gqsm", 0.3), ("asd", 0.2)])
def test_proportional_run_is_the_biaxial_run_at_the_same_stress_ratio(driver, q_max):
    """Rigid equilibria are unchanged by scaling both stresses: only sigma22/sigma11 counts.

    (p + q/2)/(p - q/2) = (p + q_b)/p gives q_b = q / (1 - q/(2p)); the events must come
    at mapped q, with the same strains, and dW scales by sigma11/p.
    """
    packing = relaxed_packing(64, 2)
    qs = np.linspace(0.0, q_max, 31)[1:]
    _, prop, _ = run_env(packing, "proportional", qs, driver)
    _, biax, _ = run_env(packing, "biaxial", qs / (1 - qs / 2), driver)
    assert len(prop) == len(biax) >= 3
    for a, b in zip(prop, biax, strict=True):
        assert a.q / (1 - a.q / 2) == pytest.approx(b.q, abs=1e-12)
        assert (a.deps11, a.deps22) == pytest.approx((b.deps11, b.deps22), abs=1e-12)
        assert np.array_equal(a.lost, b.lost) and np.array_equal(a.gained, b.gained)
        assert a.dW == pytest.approx((1 - a.q / 2) * b.dW, rel=1e-9, abs=1e-16)


def test_proportional_gqsm_wall_balance_and_load_energy():
    packing = relaxed_packing(64, 2)
    unit = packing.mean_diameter
    area0 = float(np.prod(packing.lengths))

    def check(env, events):
        st = env.driver.state()
        f1, f2 = env.loading.wall_forces(st.q)
        on = {w: float(st.forces[st.j == -w].sum()) for w in (1, 2, 3, 4)}
        # the mobile walls carry the path's forces; the fixed ones balance them
        assert on[1] == pytest.approx(f1, abs=1e-10 * unit)
        assert on[3] == pytest.approx(f1, abs=1e-10 * unit)
        assert on[2] == pytest.approx(f2, abs=1e-10 * unit)
        assert on[4] == pytest.approx(f2, abs=1e-10 * unit)
        for ev in events:  # the path's dW is the driver's own energy change, and <= 0
            assert ev.dW * area0 == pytest.approx(ev.diagnostics["dW"], abs=1e-12 * unit)
            assert ev.dW <= 1e-15

    qs = np.linspace(0.0, 0.3, 31)[1:]
    env, events, obs = run_env(packing, "proportional", qs, check=check)
    assert len(events) >= 3
    assert float(obs[-1]["W"]) == pytest.approx(sum(e.dW for e in events), abs=1e-15)
    # W(q_end, L_end) - W(0, L^0) = sum of event dW (moves at fixed q) + sum of L dF
    # between events (loading at fixed geometry), all per unit initial area
    path = env.loading
    energy = lambda q, lengths: float(np.dot(path.wall_forces(q), lengths)) / area0  # noqa: E731
    lengths, q_prev, loading_work = packing.lengths.copy(), 0.0, 0.0
    for ev in events:
        loading_work += energy(ev.q, lengths) - energy(q_prev, lengths)
        lengths = lengths - packing.lengths * np.array([ev.deps11, ev.deps22])
        q_prev = ev.q
    final = env.packing.lengths
    np.testing.assert_allclose(lengths, final, rtol=1e-13)
    loading_work += energy(qs[-1], final) - energy(q_prev, final)
    assert energy(qs[-1], final) - energy(0.0, packing.lengths) == pytest.approx(
        loading_work + sum(e.dW for e in events), abs=1e-13)


# --- strain-rate path ---------------------------------------------------------

@pytest.mark.parametrize("driver", ["gqsm", "asd"])
def test_strain_rate_is_refused_by_quasi_static_drivers_at_construction(driver):
    packing = relaxed_packing(36, 3)
    with pytest.raises(InputError, match=r"'strain-rate' supports only drivers \['md'\]"):
        granular.BiaxialEnv(packing, driver=driver, loading="strain-rate")
    path = StrainRate.on(packing)
    with pytest.raises(InputError, match="supports only drivers"):  # the driver alone, too
        drivers.get(driver)().reset(packing, path)


def test_cli_run_refuses_strain_rate_with_gqsm(tmp_path, capsys):
    from granular.cli import main

    sample = tmp_path / "sample.h5"
    relaxed_packing(36, 3).save(sample)
    status = main(["run", str(sample), "--driver", "gqsm", "--loading", "strain-rate",
                   "-o", str(tmp_path / "run.h5"), "-q"])
    assert status == 2
    assert "supports only drivers ['md'], not 'gqsm'" in capsys.readouterr().err


def test_strain_rate_geometry_stress_and_bad_input():
    path = StrainRate(p=1.5, strain_rate=0.02)
    assert (path.control, path.supported_drivers, path.strain_rate) == ("strain", ("md",), 0.02)
    lengths0 = np.array([8.0, 10.0])
    path.reset(lengths0)
    for q in (0.0, 0.01, 0.3):
        assert path.strains(np.array([8.0, path.wall2_length(q)])).eps22 == pytest.approx(q)
    d = Strains(-0.01, 0.02, -0.01)  # wall 1 out by 1 % of L1^0: dW = F1 dL1 / A0
    assert path.work_increment(0.1, d) == pytest.approx(1.5 * 10.0 * (0.01 * 8.0) / 80.0)
    for bad in (0.0, -1e-3, float("nan"), float("inf"), "fast"):
        with pytest.raises(InputError, match="strain_rate"):
            StrainRate(strain_rate=bad)
    with pytest.raises(InputError, match="close the box"):
        path.wall2_length(1.0)


def test_wall2_stress_reads_the_biaxial_load_off_a_gqsm_equilibrium():
    packing = relaxed_packing(64, 2)
    env, _, _ = run_env(packing, "biaxial", [0.05, 0.1])
    st = env.driver.state()
    assert wall2_stress(st.i, st.j, st.forces, env.lengths0) == pytest.approx(1.1, rel=1e-10)


# --- with the MD driver (skipped until it is registered) ----------------------

needs_md = pytest.mark.skipif("md" not in drivers.available(),
                              reason="the MD driver `md` is not registered in this install")


@needs_md
def test_md_follows_the_imposed_wall_and_measures_its_stress():
    packing = relaxed_packing(36, 3)
    path = StrainRate(strain_rate=0.05)
    env = granular.BiaxialEnv(packing, driver="md", loading=path, max_dq=0.01)
    env.reset(seed=0)
    for k in range(1, 4):
        obs, _, terminated, _, info = env.step(2e-3)
        assert not terminated, info.get("failure")
        assert float(obs["eps22"]) == pytest.approx(2e-3 * k, rel=1e-6, abs=1e-9)
        st = env.driver.state()
        assert np.isfinite(wall2_stress(st.i, st.j, st.forces, env.lengths0))
    env.close()


def _strain_run(p: float, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """(eps11, wall-2 stress / p) after each of 4 steps of 2e-3 of strain, sample of
    p = 1 loaded at p."""
    base = relaxed_packing(36, 3)
    packing = granular.Packing(base.radii, base.positions, base.lengths,
                               {**base.metadata, "p": p})
    env = granular.BiaxialEnv(packing, driver="md", loading=StrainRate(p, strain_rate=rate),
                              p=p, max_dq=0.01)
    env.reset(seed=0)
    eps11, stress = [], []
    for _ in range(4):
        obs, _, terminated, _, info = env.step(2e-3)
        assert not terminated, info.get("failure")
        st = env.driver.state()
        eps11.append(float(obs["eps11"]))
        stress.append(wall2_stress(st.i, st.j, st.forces, env.lengths0) / p)
    env.close()
    return np.array(eps11), np.array(stress)


@needs_md
def test_strain_rate_is_the_same_run_at_every_p_in_reduced_units():
    """q is a strain, K_N is in units of p, and MD's time step scales as
    sqrt(m / K_N) ~ p^-1/2: at p = 1e3 the run with strain_rate x sqrt(p) (the same
    rate in reduced time) takes the same steps and gives the same strains and
    stresses / p as at p = 1: the strains within 1e-8 (MD's force tolerance of 1e-5 p<d>
    over K_N = 1e5 p leaves the elastic strains uncertain by about 1e-10), the stress
    within 1e-4 p (the wall's force is the sum of a few contact forces, each balanced to
    1e-5 p<d> only)."""
    p, rate = 1e3, 0.05
    eps11, stress = _strain_run(1.0, rate)
    eps11_p, stress_p = _strain_run(p, rate * np.sqrt(p))
    assert np.all(np.abs(eps11) > 1e-6)      # wall 1 moved: the strains compared are not 0
    np.testing.assert_allclose(eps11_p, eps11, rtol=0, atol=1e-8)
    np.testing.assert_allclose(stress_p, stress, rtol=0, atol=1e-4)


@needs_md
def test_md_accepts_the_proportional_path():
    packing = relaxed_packing(36, 3)
    env = granular.BiaxialEnv(packing, driver="md", loading="proportional")
    env.reset(seed=0)
    obs, _, terminated, _, info = env.step(1e-3)
    assert not terminated, info.get("failure")
    f1, f2 = env.loading.wall_forces(1e-3)
    st = env.driver.state()
    tol = 1e-3 * packing.mean_diameter  # MD balance is to its tolerance, not round-off
    assert float(st.forces[st.j == -3].sum()) == pytest.approx(f1, abs=tol * f1)
    assert float(st.forces[st.j == -4].sum()) == pytest.approx(f2, abs=tol * f2)
    env.close()


# --- the base class checks work_increment against the wall forces ----------------------
class _WrongSign(Proportional):
    """The proportional path with the sign of its work increment flipped: every event's
    dW would come out positive."""

    name = "wrong-sign"

    def work_increment(self, q, d_strains):
        return -super().work_increment(q, d_strains)


class _Biaxial(Proportional):
    """The proportional path's forces with the biaxial path's work increment."""

    name = "half-right"

    def work_increment(self, q, d_strains):
        return self.p * d_strains.eps_v - q * d_strains.eps22


def test_a_path_whose_work_increment_has_the_wrong_sign_is_refused_at_reset():
    packing = relaxed_packing(36, 3)
    env = granular.BiaxialEnv(packing, driver="gqsm", loading=_WrongSign())
    with pytest.raises(InputError, match="'wrong-sign': work_increment .* the sign is wrong"):
        env.reset(seed=0)
    with pytest.warns(RuntimeWarning, match="'half-right': work_increment .* they disagree"):
        _Biaxial().reset(packing.lengths)
    for name in loading_registry.available():  # every installed path agrees with itself
        loading_registry.get(name)().reset(packing.lengths)
