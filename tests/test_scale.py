"""Scale invariance in p (docs/physics.md, "The system": units of p): for rigid
frictionless discs nothing but the unit of force depends on the pressure.

The same sample is prepared and loaded at p from 1e-6 to 1e6: its geometry, the events
of every driver (pairs lost and gained, in order, at the same q/p), the strains and the
forces / p must be those of p = 1. ``prepare`` runs in reduced units (p = 1), so its
geometry is the same bit for bit; the drivers compute at p, so their figures agree to a
stated tolerance (round-off for the rigid drivers, the equilibrium tolerance for MD).
"""

from functools import cache

import numpy as np
import pytest

from granular import BiaxialEnv, prepare
from granular.errors import InputError
from granular.packing import Packing
from granular.statics import isostaticity

P_VALUES = (1e-6, 1e-3, 1.0, 1e3, 1e6)
N, SEED = 64, 1
#: Steps (units of p) and their number: GQSM and ASD to q = 0.2 p, MD to q = 0.05 p.
DQ, STEPS = {"gqsm": 0.01, "asd": 0.01, "md": 0.01}, {"gqsm": 20, "asd": 20, "md": 5}
MD_OPTIONS = {"k_n": 1e4}


@cache
def sample(p: float) -> Packing:
    return prepare(N, seed=SEED, p=p)


@cache
def run(driver: str, p: float) -> dict:
    """The sample of p = 1, loaded at pressure p: events (q / p, lost, gained), strains
    and forces / p after every step."""
    base = sample(1.0)
    pk = Packing(base.radii, base.positions, base.lengths, {**base.metadata, "p": p})
    env = BiaxialEnv(pk, driver=driver, p=p,
                     driver_options=MD_OPTIONS if driver == "md" else None)
    env.reset()
    events, eps22, forces = [], [], []
    for _ in range(STEPS[driver]):
        obs, _, terminated, truncated, info = env.step(DQ[driver] * p)
        assert not (terminated or truncated), info
        events += [(e.q / p, e.lost.tolist(), e.gained.tolist()) for e in info["events"]]
        eps22.append(float(obs["eps22"]))
        forces.append(np.sort(env.driver.state().forces) / p)
    return {"events": events, "eps22": np.array(eps22), "forces": forces,
            "k_n": getattr(env.driver, "k_n", None)}


@pytest.mark.parametrize("p", P_VALUES)
def test_prepare_gives_the_same_geometry_at_every_p(p):
    """Reduced units: the same radii, positions and box at every p (bit for bit), the
    metadata records p, and the sample is isostatic under p with forces / p of p = 1."""
    pk, ref = sample(p), sample(1.0)
    assert np.array_equal(pk.radii, ref.radii)
    assert np.array_equal(pk.positions, ref.positions)
    assert np.array_equal(pk.lengths, ref.lengths)
    assert pk.metadata["p"] == p
    rep, rep1 = isostaticity(pk, p), isostaticity(ref, 1.0)
    assert rep.isostatic, rep.failures
    assert rep.n_contacts == rep1.n_contacts == 2 * rep.n_prime + 2
    assert rep.min_force == pytest.approx(rep1.min_force, rel=1e-9)
    assert rep.max_force == pytest.approx(rep1.max_force, rel=1e-9)
    assert rep.loads == pytest.approx(tuple(p * x for x in rep1.loads), rel=1e-12)


@pytest.mark.parametrize("driver", ["gqsm", "asd"])
@pytest.mark.parametrize("p", [x for x in P_VALUES if x != 1.0])
def test_rigid_drivers_give_the_same_events_at_every_p(driver, p):
    """GQSM and ASD: the same pairs lost and gained in the same order, at the same q / p
    (1e-9), the same strains (1e-12 absolute) and forces / p (1e-9 of the largest)."""
    got, ref = run(driver, p), run(driver, 1.0)
    assert len(ref["events"]) >= 3  # the comparison has events to compare
    assert [e[1:] for e in got["events"]] == [e[1:] for e in ref["events"]]
    np.testing.assert_allclose([e[0] for e in got["events"]],
                               [e[0] for e in ref["events"]], rtol=1e-9, atol=0)
    np.testing.assert_allclose(got["eps22"], ref["eps22"], rtol=0, atol=1e-12)
    for f, f1 in zip(got["forces"], ref["forces"], strict=True):
        assert f.shape == f1.shape
        np.testing.assert_allclose(f, f1, rtol=0, atol=1e-9 * f1.max())


@pytest.mark.parametrize("p", [x for x in P_VALUES if x != 1.0])
def test_md_gives_the_same_response_at_every_p(p):
    """MD: K_N is in units of p (so the overlaps, f / K_N, do not change with p); the
    strains agree within 1e-6 (MD's tolerance of 1e-5 p<d> on the forces, over K_N =
    1e4 p, leaves elastic strains uncertain by about 1e-8) and the forces / p within
    1e-3 of the largest."""
    got, ref = run("md", p), run("md", 1.0)
    assert got["k_n"] == MD_OPTIONS["k_n"] * p
    assert [round(e[0], 12) for e in got["events"]] == [round(e[0], 12) for e in ref["events"]]
    assert ref["eps22"][-1] > 1e-4  # loaded: the strains compared are not all zero
    np.testing.assert_allclose(got["eps22"], ref["eps22"], rtol=0, atol=1e-6)
    for f, f1 in zip(got["forces"], ref["forces"], strict=True):
        assert abs(len(f) - len(f1)) <= 2   # pairs at the force threshold may differ
        assert abs(f.max() - f1.max()) <= 1e-3 * f1.max()


@pytest.mark.parametrize("p", [1e-6, 1e6])
def test_env_takes_steps_in_units_of_p(p):
    """``max_dq`` is a multiple of p: a step of 0.002 p is taken at every p; one past
    0.05 p is refused with a message that gives the bound in both forms."""
    env = BiaxialEnv(sample(1.0), driver="asd", p=p)
    assert env.action_space.high[0] == pytest.approx(0.05 * p, rel=1e-15)
    env.reset()
    obs = env.step(2e-3 * p)[0]
    assert float(obs["q"]) == pytest.approx(2e-3 * p, rel=1e-12)
    with pytest.raises(InputError, match=r"exceeds max_dq p = 0\.05 p = .*\(p = "):
        env.step(0.06 * p)
    assert float(env.driver.q) == pytest.approx(2e-3 * p, rel=1e-12)  # nothing changed


@pytest.mark.parametrize("driver", ["gqsm", "asd", "md"])
def test_q_bound_is_in_units_of_p(driver):
    """The drivers accept |q| up to 1000 p, at any p, and name that bound when refusing."""
    p = 1e6
    env = BiaxialEnv(sample(1.0), driver=driver, p=p, max_dq=1.0,
                     driver_options=MD_OPTIONS if driver == "md" else None)
    env.reset()
    drv = env.driver
    assert drv.check_target(2000.0) == 2000.0   # 0.002 p: refused before q was relative
    with pytest.raises(InputError, match=r"\|q\| <= 1000 p \(= 1e\+09 at p = 1e\+06\), got 2e\+09"):
        drv.check_target(2e9)
