"""The extremes of the table in docs/reliability.md ("Extremes"), each cheap: the sizes,
the diameter ratios, the steps of q, MD's stiffness, a load past the sample's failure and
a sample of rattlers but a few. Scale invariance in p is tests/test_scale.py.
"""

from functools import cache

import numpy as np
import pytest

from granular import BiaxialEnv, geometry, prepare
from granular.errors import InputError, PreparationError
from granular.packing import Packing
from granular.statics import isostaticity


@cache
def sample64() -> Packing:
    return prepare(64, seed=1)


def load(pk: Packing, driver: str, steps: int, dq: float, **kwargs) -> tuple[BiaxialEnv, list]:
    """``steps`` steps of ``dq`` from q = 0; the environment and every step's info (with
    the step's observation under ``"obs"``)."""
    env = BiaxialEnv(pk, driver=driver, **kwargs)
    env.reset()
    infos = []
    for _ in range(steps):
        obs, _, _, _, info = env.step(dq)
        infos.append({**info, "obs": obs})
        if "failure" in info:
            break
    return env, infos


def last(infos: list, key: str = "eps22") -> float:
    return float(infos[-1]["obs"][key])


def events_of(infos: list) -> list:
    return [(e.q, e.lost.tolist(), e.gained.tolist()) for i in infos for e in i["events"]]


# ------------------------------------------------------------------------ sizes
@pytest.mark.parametrize("driver", ["gqsm", "asd", "md"])
def test_two_discs(driver):
    """N = 2, the smallest sample: prepare gives an isostatic pair (2N + 2 = 6 contacts);
    it holds any deviator up to 0.2 p without an event, rigid drivers without strain."""
    pk = prepare(2, seed=0)
    rep = isostaticity(pk, 1.0)
    assert rep.isostatic and rep.n_prime == 2 and rep.n_contacts == 6
    _, infos = load(pk, driver, 4, 0.05, driver_options={"k_n": 1e4} if driver == "md"
                    else None)
    assert "failure" not in infos[-1]
    if driver != "md":
        assert events_of(infos) == [] and last(infos) == 0.0


def test_twenty_thousand_discs_validate_and_find_their_contacts():
    """N = 20000 where it is cheap: a square lattice of touching equal discs is a valid
    Packing and the cell list finds its 2 m (m - 1) disc pairs and 4 m wall pairs."""
    m = 142  # 20164 discs
    c = (np.stack(np.meshgrid(np.arange(m), np.arange(m), indexing="ij"), -1)
         .reshape(-1, 2) + 0.5)
    pk = Packing(np.full(m * m, 0.5), c, np.array([float(m), float(m)]))
    i, j = geometry.find_pairs(pk.radii, pk.positions, pk.lengths, 1e-9)
    assert int((j >= 0).sum()) == 2 * m * (m - 1)
    assert int((j < 0).sum()) == 4 * m


def test_prepare_at_20000_discs_states_its_cost():
    """prepare(20000) is not run here: its estimate (memory and time) is what a user is
    shown before it starts (granular prepare prints it)."""
    from granular.prepare import estimate_cost, format_cost

    need, seconds = estimate_cost(20_000)
    assert 0.4e9 < need < 0.5e9 and 400 < seconds < 700
    assert "GB of memory" in format_cost(20_000)


# ------------------------------------------------------------- diameter ratio
def test_monodisperse_samples_are_refused_with_the_reason():
    """size_ratio = 1: the discs crystallise, no isostatic rigid state exists, and the
    PreparationError says so (it names size_ratio and what does prepare)."""
    with pytest.raises(PreparationError, match=r"size_ratio = 1: .*crystallise.*0\.9 or less"):
        prepare(32, seed=1, size_ratio=1.0, max_attempts=1)


@pytest.mark.parametrize("ratio", [0.9, 0.1])
def test_size_ratios_from_09_to_1_to_10(ratio):
    """size_ratio 0.9 and 0.1 (1:10) prepare isostatic samples whose diameters span the
    ratio asked for, and GQSM loads them to 0.1 p with forces in equilibrium."""
    pk = prepare(48, seed=1, size_ratio=ratio)
    d = 2.0 * pk.radii
    assert d.min() >= ratio * 1.0 - 1e-12 and d.max() <= 1.0
    assert d.min() / d.max() < ratio + 0.1  # the range is used
    rep = isostaticity(pk, 1.0)
    assert rep.isostatic and rep.n_contacts == 2 * rep.n_prime + 2
    env, infos = load(pk, "gqsm", 2, 0.05)
    assert "failure" not in infos[-1]
    assert isostaticity(env.packing, 1.0, q=0.1, lengths0=pk.lengths).force_residual < 1e-9


def test_size_ratio_out_of_range_is_refused():
    with pytest.raises(InputError, match=r"size_ratio must be in \[0\.05, 1\]"):
        prepare(16, seed=0, size_ratio=0.01)


# ------------------------------------------------------------------ steps of q
@pytest.mark.parametrize("driver", ["gqsm", "asd"])
def test_steps_from_1e9_to_02_give_the_same_events(driver):
    """Rigid drivers: three steps of 1e-9 p change nothing (no event, zero strain), and one
    step of 0.2 p then finds the events of twenty steps of 0.01 p, at the same q."""
    pk = sample64()
    env = BiaxialEnv(pk, driver=driver, max_dq=0.2)
    env.reset()
    for _ in range(3):
        obs, _, _, _, info = env.step(1e-9)
        assert info["events"] == [] and float(obs["eps22"]) == 0.0
    big = events_of([env.step(0.2 - 3e-9)[-1]])
    small = events_of(load(pk, driver, 20, 0.01)[1])
    assert len(small) >= 3
    assert [e[1:] for e in big] == [e[1:] for e in small]
    np.testing.assert_allclose([e[0] for e in big], [e[0] for e in small], rtol=1e-9)


# ------------------------------------------------------------------- MD stiffness
def test_md_stiffness_from_1e2_to_1e8():
    """K_N = 1e8 p: MD's strain at q = 0.05 p is GQSM's within 1e-6; K_N = 1e2 p: soft,
    the elastic strain is of order 1 / K_N, and the state declares its overlaps."""
    pk = sample64()
    rigid = last(load(pk, "gqsm", 5, 0.01)[1])
    stiff = last(load(pk, "md", 5, 0.01, driver_options={"k_n": 1e8})[1])
    soft, infos = load(pk, "md", 5, 0.01, driver_options={"k_n": 1e2})
    assert abs(stiff - rigid) < 1e-6
    assert last(infos) - rigid > 1e-3
    st = soft.driver.state()
    assert 1e-3 < st.overlap_tol <= 0.1
    soft.packing  # noqa: B018 - a valid Packing within the declared overlap


# ------------------------------------------------------------ past the failure
def test_gqsm_past_the_failure_stops_and_says_where():
    """Past the sample's failure (N = 64: near q = 0.84 p eps22 jumps from 0.011 to 0.12)
    the run stops there: terminated, with "the sample failed at q = ..." in
    info["failure"], and further steps refused until reset."""
    env, infos = load(sample64(), "gqsm", 40, 0.05)
    failure = infos[-1].get("failure", "")
    assert failure.startswith("SampleFailedError: the sample failed at q = 0.84")
    assert 0.8 < last(infos, "q") < 0.85
    with pytest.raises(InputError, match="the driver failed"):
        env.step(0.05)


def test_failure_inside_a_long_rearrangement():
    """Where GQSM yields InFlight inside the failing rearrangement (every 2 moves here),
    the run stops there, before the rearrangement ends."""
    env, infos = load(sample64(), "gqsm", 40, 0.05, failure_strain=0.05,
                      driver_options={"resume_every": 2})
    assert "a rearrangement in progress" in infos[-1].get("failure", "")


def test_md_past_the_failure_and_failure_strain_none():
    """MD's increments are relaxations to a step's load: at the failure of the N = 64 sample
    the increment strains 0.077, which a failure_strain of 0.05 catches; None runs on."""
    kw = {"driver_options": {"k_n": 1e4}}
    _, infos = load(sample64(), "md", 20, 0.05, failure_strain=0.05, **kw)
    assert "the sample failed at q = 0.85" in infos[-1].get("failure", "")
    with pytest.raises(InputError, match="failure_strain"):
        BiaxialEnv(sample64(), failure_strain=0.0)


def test_asd_past_the_failure_stops_on_its_cut_off():
    """ASD's small-displacement LP breaks first: near q = 1.12 p it stops with an ASDError
    naming q and the cut-off, not a hang."""
    _, infos = load(sample64(), "asd", 30, 0.05)
    assert "ASDError: LP unbounded at q = 1.1" in infos[-1].get("failure", "")


# -------------------------------------------------------------- rattlers but a few
@cache
def mostly_rattlers() -> Packing:
    """prepare(12) with 44 small discs (d = 0.08) put in its voids, 0.02 from anything."""
    base = prepare(12, seed=0)
    radii, pos, (l1, l2) = list(base.radii), list(base.positions), base.lengths
    small = 0.04
    for x in np.linspace(0.0, l1, 60):
        for y in np.linspace(0.0, l2, 60):
            if min(x, y, l1 - x, l2 - y) < 1.5 * small:
                continue
            c = np.array([x, y])
            if (np.hypot(*(np.array(pos) - c).T) - np.array(radii) - small).min() > 0.02:
                pos.append(c)
                radii.append(small)
    return Packing(np.array(radii), np.array(pos), base.lengths, dict(base.metadata))


def test_a_sample_of_rattlers_but_a_few():
    """56 discs of which 46 rattle: isostatic on its 10 network discs; GQSM and ASD load it
    to 0.2 p, their first event comes at the same q (the first force of the same network
    to vanish; what follows differs, ASD being linear), and they leave no overlap."""
    pk = mostly_rattlers()
    rep = isostaticity(pk, 1.0)
    assert rep.n_rattlers >= 40 and rep.n_prime <= 12 and rep.isostatic
    firsts = []
    for driver in ("gqsm", "asd"):
        env, infos = load(pk, driver, 20, 0.01)
        assert "failure" not in infos[-1]
        ev = events_of(infos)
        assert ev
        firsts.append(ev[0])
        assert env.packing.n == pk.n  # a valid Packing: no overlap beyond the declared one
    assert firsts[0][0] == pytest.approx(firsts[1][0], rel=1e-6)


# ------------------------------------------------------------------ the docs table
def test_the_table_of_extremes_is_on_the_page_and_its_tests_exist():
    """docs/reliability.md carries the catalogue's table as it renders it, and every test
    a row names is a test function of the file it names."""
    import re
    from pathlib import Path

    from benchmarks.reliability import catalogue

    root = Path(__file__).resolve().parents[1]
    assert catalogue.EXTREMES_TEXT in (root / "docs" / "reliability.md").read_text()
    for *_, tests in catalogue.EXTREMES_ROWS:
        names = re.findall(r"`(?:(tests/[\w/]+\.py))?(?:::(\w+))?`", tests)
        assert names
        current = None
        for path, name in names:
            current = path or current
            source = (root / current).read_text()
            if name:
                assert f"def {name}(" in source, (current, name)
