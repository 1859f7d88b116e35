"""The ASD driver: HiGHS cross-check at random q, one pivot per event, unloading
retraces loading, agreement with GQSM before the first event, an analytic two-disc
case, determinism, exact resume, and refusals."""

from functools import cache

import numpy as np
import pytest
from samples import relaxed_packing

from granular import InputError, drivers, geometry
from granular.drivers.asd import ASDDriver, ASDError, LinearProgram, solve_lp_highs
from granular.drivers.gqsm import GQSMDriver, next_vanishing_force
from granular.loading.biaxial import Biaxial
from granular.packing import Packing

#: Below this (p<d>) a force counts as zero, above it as loaded, in the comparisons.
LOADED = 1e-9


@cache
def sample(n: int, seed: int = 3) -> Packing:
    return relaxed_packing(n, seed)


def start(packing: Packing, cls=ASDDriver, **options):
    loading = Biaxial.on(packing)
    driver = cls(**options)
    driver.reset(packing, loading)
    return driver


def ramp(driver, q_values) -> list:
    events = []
    for q in q_values:
        events.extend(driver.advance(q))
    return events


def up(q_max=0.2, dq=1e-3):
    return np.arange(1, int(round(q_max / dq)) + 1) * dq


def check_against_highs(driver: ASDDriver, q: float) -> None:
    """The driver's vertex is an optimum of the LP, the one HiGHS finds where unique."""
    lp = driver.problem
    sol = solve_lp_highs(driver, q)
    assert sol.success, sol.message
    g = driver.grad(q)
    objective = float(g @ driver.x)
    scale = max(abs(sol.objective), 1e-6 * float(np.abs(g).max()))
    assert abs(objective - sol.objective) <= 1e-9 * scale
    # primal feasibility and dual feasibility of the driver's state
    assert driver.slack.min() >= -1e-12
    rows = driver.basis.rows
    f = driver.basis.solve_t(g)
    assert f.min() >= -1e-12 * driver.force_unit
    assert np.abs(lp.a[rows].T @ f - g).max() <= 1e-10 * driver.force_unit
    assert np.abs(driver.slack[rows]).max() <= 1e-12
    # complementary slackness: every loaded row of the driver is tight in HiGHS's optimum,
    # so the unknowns those rows hold (all but idle discs) agree
    loaded = rows[f > LOADED * driver.force_unit]
    assert sol.slack[loaded].max(initial=0.0) <= 1e-9
    cols = np.unique(lp.a[loaded].indices)
    assert np.abs(sol.x[cols] - driver.x[cols]).max(initial=0.0) <= 1e-9
    nonbasic = np.setdiff1d(np.arange(len(lp.b)), rows)
    unique = (len(loaded) == len(rows)
              and driver.slack[nonbasic].min(initial=np.inf) > 1e-9)
    if unique:  # non-degenerate vertex: the optimum and its active set are unique
        assert np.abs(sol.x - driver.x).max() <= 1e-9
        assert np.array_equal(sol.active, np.sort(rows))
        assert np.abs(sol.forces[rows] - f).max() <= 1e-9 * driver.force_unit


@pytest.mark.parametrize("n, seed", [(64, 3), (100, 5), (256, 3)])
def test_state_is_the_highs_optimum_at_random_q(n, seed):
    driver = start(sample(n, seed))
    rng = np.random.default_rng(n + seed)
    qs = rng.uniform(0.0, 0.2, 8)  # unsorted: the driver goes up and down
    for q in qs:
        list(driver.advance(q))
        assert driver.q == q
        check_against_highs(driver, q)
    check_against_highs(driver, driver.q)
    st = driver.state()
    assert st.forces.min() >= -1e-12 and np.array_equal(st.u, driver.u0 + driver.du)


def test_lp_arrays_round_trip_and_highs_on_arrays():
    driver = start(sample(64))
    list(driver.advance(0.1))
    arrays = driver.problem.as_arrays()
    lp = LinearProgram.from_arrays(arrays)
    a = solve_lp_highs(arrays, 0.1)
    b = solve_lp_highs(driver, 0.1)
    assert lp.a.shape == driver.problem.a.shape and np.array_equal(lp.b, driver.problem.b)
    assert a.objective == pytest.approx(b.objective, rel=1e-9)
    dense = solve_lp_highs({"a": lp.a.toarray(), "b": lp.b, "g0": lp.g0, "g1": lp.g1}, 0.1)
    assert dense.objective == pytest.approx(b.objective, rel=1e-9)
    with pytest.raises(InputError, match="missing"):
        solve_lp_highs({"b": lp.b}, 0.1)


@pytest.mark.parametrize("n", [64, 100])
def test_each_event_replaces_exactly_one_contact(n):
    driver = start(sample(n))
    lp = driver.problem
    basis = set(driver.active_rows.tolist())
    q_prev = 0.0
    events = []
    for q in up(0.2, 5e-3):
        for ev in driver.advance(q):
            events.append(ev)
            after = set(driver.active_rows.tolist())
            lost, gained = basis - after, after - basis
            assert len(lost) == len(gained) == 1 and len(after) == len(basis)
            assert ev.lost.tolist() == [[lp.i[r], lp.j[r]] for r in lost]
            assert ev.gained.tolist() == [[lp.i[r], lp.j[r]] for r in gained]
            assert ev.iterations == 1
            assert q_prev <= ev.q <= q and driver.q == ev.q
            assert np.array_equal(ev.lengths, driver.u[-2:])
            assert all(type(v) is float for v in ev.diagnostics.values())
            assert abs(ev.diagnostics["dW"]) <= 1e-12  # the move is flat at q*
            # linearised gaps feasible; the exact gaps of disc pairs are never below them
            assert driver.slack.min() >= -1e-12
            exact = geometry.gaps(driver.radii, driver.u, lp.i, lp.j)
            assert np.all(exact >= driver.slack - 1e-12)
            # idle rows carry no force
            f = driver.basis.solve_t(driver.grad(driver.q))
            assert np.abs(f[driver.idle]).max(initial=0.0) <= 1e-10
            basis, q_prev = after, ev.q
    assert len(events) >= 3


@pytest.mark.parametrize("n", [64, 100, 256])
def test_unloading_retraces_loading(n):
    driver = start(sample(n))
    ref = driver.basis.rows.copy()
    loading = ramp(driver, up(0.2))
    assert len(loading) >= 3
    unloading = ramp(driver, up(0.2)[::-1][1:].tolist() + [0.0])
    assert np.abs(driver.du).max() <= 1e-12
    assert np.array_equal(np.sort(driver.basis.rows), np.sort(ref))
    assert np.array_equal(driver.u, driver.u0)
    assert len(unloading) == len(loading)
    for a, b in zip(loading, unloading[::-1], strict=True):
        assert a.q == pytest.approx(b.q, abs=1e-10)
        assert np.array_equal(a.lost, b.gained) and np.array_equal(a.gained, b.lost)


def test_agrees_with_gqsm_before_the_first_event():
    pk = sample(64)
    asd = start(pk)
    gq = start(pk, GQSMDriver)
    # the same network gives the same stability interval
    f0 = gq.forces_at(0.0)
    k, t = next_vanishing_force(f0, gq.forces_at(1.0) - f0, 1.0)
    probe = start(pk)
    first = next(iter(probe.advance(1.0)))
    assert first.q == pytest.approx(t, rel=1e-9)
    assert first.lost.tolist() == [[gq.ai[k], gq.aj[k]]] or first.diagnostics["degenerate"]
    q = 0.5 * first.q
    assert list(asd.advance(q)) == [] and list(gq.advance(q)) == []
    a, g = asd.state(), gq.state()
    strains = Biaxial.on(pk)
    for s in (strains.strains(a.u[-2:]), strains.strains(g.u[-2:])):
        assert abs(s.eps11) <= 1e-12 and abs(s.eps22) <= 1e-12
    assert np.abs(a.u - g.u).max() <= 1e-12
    key_a = list(zip(a.i.tolist(), a.j.tolist(), strict=True))
    key_g = list(zip(g.i.tolist(), g.j.tolist(), strict=True))
    assert key_a == key_g
    assert np.abs(a.forces - g.forces).max() <= 1e-10 * asd.force_unit


def two_discs() -> tuple[Packing, float, float]:
    """Disc A (R = a) in the corner under the lid, disc B (R = b) on the floor at wall 1
    (the case of tests/test_gqsm.py): isostatic with six contacts."""
    a, b = 0.5, 0.3
    xb = a + np.sqrt((a + b) ** 2 - (a - b) ** 2)
    return Packing([a, b], [[a, a], [xb, b]], [xb + b, 2 * a]), a, b


def test_two_discs_match_the_linearised_analytic_event():
    """Unloading, the floor force on A vanishes at the q* of the exact problem (same
    network). Released, A rises with the lid while B and wall 1 slide in along the
    frozen normal n of A-B, until A meets wall 1 (L1 = 2a): then the lid has risen by
    dL2 = n_x dx_B / n_y with dx_B = 2a - L1^0 (the linearised A-B gap stays 0)."""
    pk, a, b = two_discs()
    with pytest.raises(ASDError, match="cutoff"):  # wall 1 is 0.57 away from A
        list(start(pk).advance(-0.95))
    driver = start(pk, cutoff=1.0)
    xb = pk.positions[1, 0]
    n = (pk.positions[0] - pk.positions[1]) / (a + b)
    q_star = 2 * a * n[1] / -n[0] / (xb + b) - 1.0  # (1 + q*) L1^0 = 2a |n_y| / |n_x|
    events = list(driver.advance(-0.95))
    assert len(events) == 1
    ev = events[0]
    assert ev.q == pytest.approx(q_star, abs=1e-12)
    assert ev.lost.tolist() == [[0, -4]] and ev.gained.tolist() == [[0, -1]]
    dxb = 2 * a - pk.lengths[0]
    assert ev.lengths == pytest.approx([2 * a, 2 * a + n[0] * dxb / n[1]], abs=1e-12)
    assert list(start(pk, cutoff=1.0).advance(0.5)) == []  # loading opens nothing
    back = list(driver.advance(0.0))
    assert len(back) == 1 and back[0].q == pytest.approx(q_star, abs=1e-12)
    assert np.array_equal(driver.u, pk.dofs)


def test_same_input_same_events_and_resume_is_bit_exact():
    pk = sample(100)
    opts = {"refactor_every": 3}  # checkpoints then carry an eta history
    qs = up(0.2)
    first = ramp(start(pk, **opts), qs)
    second = start(pk, **opts)
    part = ramp(second, qs[:100])
    saved = second.checkpoint()
    assert all(isinstance(v, np.ndarray) for v in saved.values())
    resumed = start(pk, **opts)
    resumed.restore(saved)
    rest = ramp(resumed, qs[100:])
    tail = ramp(second, qs[100:])
    again = part + rest
    assert len(first) == len(again) > 3
    for x, y in zip(first, again, strict=True):
        assert x.q == y.q and np.array_equal(x.lengths, y.lengths)
        assert np.array_equal(x.lost, y.lost) and np.array_equal(x.gained, y.gained)
        assert x.diagnostics == y.diagnostics
    assert [e.q for e in tail] == [e.q for e in rest]
    for key, value in second.checkpoint().items():
        assert np.array_equal(value, resumed.checkpoint()[key]), key
    # the partition of [0, q] into advance() calls does not matter either
    one_go = list(start(pk, **opts).advance(0.2))
    assert [e.q for e in one_go] == [e.q for e in first]


def test_cutoff_does_not_change_the_events_when_it_is_wide_enough():
    """From 0.1 up the events do not depend on the cutoff; at 0.05 pair (79, 88), farther
    apart than that at u0, is overrun, which ``uncovered_gap`` reports."""
    pk = sample(100)
    runs = {}
    for cutoff in (0.05, 0.1, 0.2, 0.4):
        driver = start(pk, cutoff=cutoff)
        events = ramp(driver, up(0.2, 1e-2))
        runs[cutoff] = (driver.problem.a.shape[0], driver.uncovered_gap(), driver.u,
                        [e.lost.tolist() + e.gained.tolist() for e in events])
    assert runs[0.05][0] < runs[0.1][0] < runs[0.2][0] < runs[0.4][0]
    assert runs[0.05][1] < 0 < runs[0.1][1] < runs[0.2][1] < runs[0.4][1]
    assert runs[0.1][3] == runs[0.2][3] == runs[0.4][3] != runs[0.05][3]
    assert np.abs(runs[0.1][2] - runs[0.4][2]).max() <= 1e-12


def test_lu_updates_match_refactorising_every_pivot():
    pk = sample(100)
    a = ramp(start(pk, refactor_every=1), up(0.2))
    b = ramp(start(pk), up(0.2))
    assert [e.lost.tolist() for e in a] == [e.lost.tolist() for e in b]
    assert [e.gained.tolist() for e in a] == [e.gained.tolist() for e in b]
    assert np.allclose([e.q for e in a], [e.q for e in b], rtol=0, atol=1e-12)
    assert np.allclose([e.lengths for e in a], [e.lengths for e in b], rtol=0, atol=1e-12)


def test_runs_in_the_environment_and_is_registered():
    from granular.env import BiaxialEnv

    assert drivers.get("asd") is ASDDriver and "asd" in drivers.available()
    pk = sample(64)
    env = BiaxialEnv(pk, driver="asd", max_dq=0.05)
    env.reset(seed=0)
    n_events = 0
    for _ in range(4):
        obs, reward, terminated, truncated, info = env.step(0.05)
        n_events += len(info["events"])
        assert not terminated and abs(reward) <= 1e-12
        assert all(len(e.lost) == len(e.gained) == 1 for e in info["events"])
    saved = env.checkpoint()
    obs2, *_ = env.step(-0.05)
    env.reset(options={"checkpoint": saved})
    obs3, *_ = env.step(-0.05)
    assert obs2 == obs3 and n_events >= 1
    env.close()


def test_bad_options_and_inputs_are_refused():
    for bad in ({"cutoff": -1.0}, {"cutoff": 1e-10}, {"contact_tol": float("nan")},
                {"max_pivots": 0}, {"refactor_every": 2.5}, {"tie_tol": True}):
        with pytest.raises(InputError, match="asd option"):
            ASDDriver(**bad)
    with pytest.raises(InputError, match="no option"):
        ASDDriver(bogus=1)
    driver = start(sample(64))
    with pytest.raises(InputError, match="finite"):
        list(driver.advance(float("nan")))
    with pytest.raises(InputError, match="checkpoint"):
        driver.restore({"q": np.array(0.0)})
    m = 4  # a touching square lattice of equal discs is hyperstatic
    pos = np.stack(np.meshgrid(np.arange(m), np.arange(m)), -1).reshape(-1, 2) + 0.5
    with pytest.raises(InputError, match="isostatic"):
        start(Packing(np.full(m * m, 0.5), pos, [m, m]))
    loading = Biaxial.on(sample(64))
    with pytest.raises(InputError, match="equilibrium"):
        ASDDriver().reset(sample(64), loading, q=-5.0)


def test_pivot_guard_stops_with_a_clear_message():
    driver = start(sample(64), max_pivots=1)
    seen = []
    with pytest.raises(ASDError, match="max_pivots = 1"):
        for ev in driver.advance(0.2):
            seen.append(ev)
    assert len(seen) == 1 and driver.q == seen[0].q  # the state is that of the last event
    assert len(list(start(sample(64), max_pivots=1).advance(seen[0].q))) == 0


def rattler_gaps(driver: ASDDriver, u: np.ndarray):
    """(i, j, exact gaps) of every pair with a rattler that touches or overlaps at u."""
    pos, lengths = geometry.split(u)
    i, j = geometry.find_pairs(driver.radii, pos, lengths, 0.0)
    mine = driver.rattler[i] | ((j >= 0) & driver.rattler[np.maximum(j, 0)])
    return i[mine], j[mine], geometry.gaps(driver.radii, u, i[mine], j[mine])


def test_rattlers_are_placed_and_the_state_is_a_packing():
    """Loading N = 36 to q = 0.2 through the environment: the packing validates, no disc
    leaves the box, the network (positions, contacts, forces) is that of the frozen-rattler
    run bit for bit, free rattlers overlap nothing, and a jammed rattler's overlap is the
    one the state declares and the events report."""
    from granular.env import BiaxialEnv

    pk = sample(36)
    env = BiaxialEnv(pk, driver="asd", max_dq=0.05)
    env.reset(seed=0)
    events = []
    for _ in range(4):
        events.extend(env.step(0.05)[4]["events"])
    packing = env.packing  # validates: raised PackingError while rattlers were frozen
    driver = env.driver
    st = driver.state()
    assert driver.q == pytest.approx(0.2, abs=1e-12) and len(events) >= 3
    lo = packing.positions - packing.radii[:, None]
    hi = packing.lengths - packing.positions - packing.radii[:, None]
    assert min(lo.min(), hi.min()) >= -1e-12
    frozen = start(pk, rattlers="frozen")
    ref = ramp(frozen, [0.05, 0.1, 0.15, 0.2])
    fs = frozen.state()
    net = np.append(~driver.rattler.repeat(2), [True, True])
    assert np.array_equal(st.u[net], fs.u[net]) and np.array_equal(st.forces, fs.forces)
    assert np.array_equal(st.i, fs.i) and np.array_equal(st.j, fs.j)
    assert [e.q for e in ref] == [e.q for e in events]
    moved = np.hypot(*(st.u[:-2] - pk.dofs[:-2]).reshape(-1, 2).T)[driver.rattler]
    assert moved.max() > 0.01 * driver.dmax  # the frozen positions would overlap
    i, j, h = rattler_gaps(driver, st.u)
    assert h[j < 0].min(initial=0.0) >= -1e-12  # walls: never
    last = events[-1].diagnostics
    jammed = int(last["rattlers_jammed"])
    depth = max(0.0, -float(h.min()))
    assert last["rattler_overlap"] == pytest.approx(depth / driver.dmax, rel=1e-9, abs=1e-15)
    assert st.overlap_tol == max(1e-6, 1.000001 * depth / driver.dmax)
    if jammed == 0:
        assert depth <= 5e-13
    else:  # the overlaps left all involve the jammed rattlers, no other
        bad = h < -5e-13
        both = np.stack([i[bad], j[bad]])
        involved = np.unique(both[(both >= 0) & driver.rattler[np.maximum(both, 0)]])
        assert 1 <= len(involved) <= jammed


def test_a_rattler_starts_where_the_box_deformation_carries_it():
    """The placement's start: x0 L1 / L1_0, y0 L2 / L2_0; the fixed walls x = 0, y = 0
    stay, a rattler at a mobile wall moves with it, and at the reference lengths it is u0."""
    from granular.drivers.asd import affine_positions

    u0 = np.array([0.5, 9.5, 4.0, 2.0, 10.0, 10.0])  # two discs, then L1, L2
    dofs = np.arange(4)
    np.testing.assert_array_equal(affine_positions(u0, u0[-2:], dofs), u0[:4])
    got = affine_positions(u0, np.array([10.2, 9.8]), dofs)
    np.testing.assert_allclose(got, [0.51, 9.31, 4.08, 1.96], rtol=1e-15)
    assert 9.8 - got[1] == pytest.approx((10.0 - 9.5) * 0.98)  # its gap to wall 2 shrinks
    np.testing.assert_array_equal(affine_positions(u0, np.array([10.2, 9.8]), dofs[[1, 2]]),
                                  got[[1, 2]])


def test_strict_rattlers_stop_at_a_jammed_cage():
    """With rattlers = "strict" a rattler the linearised network overruns stops the run
    with ASDError naming it; the driver is left at its last event, a valid packing."""
    pk = sample(36)
    driver = start(pk, rattlers="strict")
    seen = []
    with pytest.raises(ASDError, match=r"rattler \d+ cannot be placed at q = .*cage"):
        for q in up(0.2, 1e-2):
            seen.extend(driver.advance(q))
    q_last = seen[-1].q if seen else 0.0
    assert driver.q == q_last
    st = driver.state()
    assert st.overlap_tol == 1e-6
    Packing(pk.radii, st.u[:-2].reshape(-1, 2), st.u[-2:])  # validates
    _, _, h = rattler_gaps(driver, st.u)
    assert h.min(initial=0.0) >= -5e-13
    with pytest.raises(InputError, match="asd option rattlers"):
        ASDDriver(rattlers="ghost")
