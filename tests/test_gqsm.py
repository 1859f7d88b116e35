"""The exact-geometry GQSM driver: invariants after every event, an analytic case,
determinism, exact resume and the statistics of a real sample."""

import re
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from granular import geometry
from granular.drivers.gqsm import GQSMDriver, MechanismError, nudge_ladder, steepest_opening
from granular.loading.biaxial import Biaxial
from granular.packing import Packing
from granular.statics import rattlers


@cache
def sample(n: int, seed: int) -> Packing:
    from granular.prepare import prepare

    return prepare(n, seed=seed)


def start(packing: Packing, **options) -> GQSMDriver:
    loading = Biaxial.on(packing)
    driver = GQSMDriver(**options)
    driver.reset(packing, loading)
    return driver


def run(driver: GQSMDriver, q_max: float, dq: float = 1e-3, check=None) -> list:
    events = []
    for q in np.arange(1, int(round(q_max / dq)) + 1) * dq:
        for event in driver.advance(q):
            events.append(event)
            if check is not None:
                check(driver, event)
    return events


def check_equilibrium(driver: GQSMDriver, event, min_force: float = 0.0) -> None:
    """The state after an event is an isostatic rigid equilibrium under the load at q
    (every force above ``min_force`` p<d>)."""
    st = driver.state()
    n = driver.n
    unit = driver.force_unit
    rat = rattlers(n, st.i, st.j)
    n_prime = int((~rat).sum())
    assert len(st.i) == 2 * n_prime + 2
    assert st.forces.min() > min_force * unit
    g = geometry.rigidity_matrix(driver.radii, st.u, st.i, st.j)
    grad_w = geometry.load_gradient(n, driver.loading.wall_forces(st.q))
    assert np.abs(g.T @ st.forces - grad_w).max() <= 1e-10 * unit
    assert np.abs(geometry.gaps(driver.radii, st.u, st.i, st.j)).max() <= 1e-12
    pos, lengths = geometry.split(st.u)
    i, j = geometry.find_pairs(driver.radii, pos, lengths, 0.05)
    assert geometry.gaps(driver.radii, st.u, i, j).min() >= -1e-12
    assert event.diagnostics["dW"] <= 1e-12 * unit  # the load energy never rose
    assert len(event.lost) >= 1 and len(event.gained) >= 1


def test_two_discs_match_the_analytic_staircase():
    """Disc A (R = a) in the corner under the lid, disc B (R = b) on the floor at wall 1.

    Contacts A-w3, A-w4, A-w2, A-B, B-w1, B-w4: isostatic (6 unknowns). The floor
    force on A is f = F2 - F1 |n_y| / n_x with n the A->B normal, so on unloading
    it vanishes at (1 + q*) L1^0 = 2a |n_y| / n_x. A then rises along the lid's
    motion while B slides in until A meets wall 1 (L1 = 2a), and then
    L2 = a + b + sqrt((a + b)^2 - (a - b)^2) - ... follows from |A - B| = a + b.
    """
    a, b = 0.5, 0.3
    xb = a + np.sqrt((a + b) ** 2 - (a - b) ** 2)
    pk = Packing([a, b], [[a, a], [xb, b]], [xb + b, 2 * a])
    driver = start(pk)
    ny = (b - a) / (a + b)
    nx = np.sqrt(1 - ny**2)
    q_star = 2 * a * abs(ny) / nx / (xb + b) - 1.0
    events = list(driver.advance(-0.95))
    assert len(events) == 1
    ev = events[0]
    assert ev.q == pytest.approx(q_star, abs=1e-12)
    assert ev.lost.tolist() == [[0, -4]] and ev.gained.tolist() == [[0, -1]]
    # after: B at x = 2a - b on the floor, A at x = a touching B, L2 = y_A + a
    y_a = b + np.sqrt((a + b) ** 2 - (2 * a - b - a) ** 2)
    assert ev.lengths == pytest.approx([2 * a, y_a + a], abs=1e-12)
    assert ev.diagnostics["dW"] < 0
    # loading (q up) instead never opens anything: the floor force only grows
    assert list(start(pk).advance(0.5)) == []


@cache
def checked_run(n: int, seed: int) -> tuple[GQSMDriver, list]:
    """The driver and events of ``sample(n, seed)`` loaded to q = 0.2, every event
    checked by :func:`check_equilibrium` as it comes; once per test process."""
    driver = start(sample(n, seed))
    return driver, run(driver, 0.2, check=check_equilibrium)


@pytest.mark.parametrize("n, seed", [(64, 0), (64, 1), (64, 2), (256, 1)])
def test_every_event_ends_in_an_isostatic_equilibrium(n, seed):
    driver, events = checked_run(n, seed)
    q = np.array([e.q for e in events])
    assert np.all(np.diff(q) >= 0) and np.all((q > 0) & (q <= 0.2))
    assert driver.q == pytest.approx(0.2)


def test_same_sample_gives_the_same_events_and_resume_is_exact():
    pk = sample(64, 1)
    first = run(start(pk), 0.2)
    second = start(pk)
    part = run(second, 0.1)
    saved = second.checkpoint()
    resumed = start(pk)
    resumed.restore(saved)
    rest = []
    for q in np.arange(101, 201) * 1e-3:
        rest.extend(resumed.advance(q))
    again = part + rest
    assert len(first) == len(again) > 0
    for x, y in zip(first, again, strict=True):
        assert x.q == y.q
        assert np.array_equal(x.lengths, y.lengths)
        assert np.array_equal(x.lost, y.lost) and np.array_equal(x.gained, y.gained)


def test_strains_are_sums_of_event_increments_and_nothing_moves_between_events():
    pk = sample(64, 2)
    driver = start(pk)
    lengths = [pk.lengths.copy()]
    for q in np.arange(1, 201) * 1e-3:
        before = driver.u.copy()
        evs = list(driver.advance(q))
        if not evs:
            assert np.array_equal(driver.u, before)  # rigid: no event, no motion
        lengths += [e.lengths for e in evs]
    assert np.array_equal(lengths[-1], driver.u[-2:])


def test_n256_statistics_show_iterated_rearrangements():
    """On N = 256 to q = 0.2: many events, some with c > 1 contacts lost, broad
    strain increments, and stability intervals dq of exponential-like spread."""
    pk = sample(256, 1)
    _, events = checked_run(256, 1)   # each of its events checked as an equilibrium
    assert len(events) >= 10
    c = np.array([len(e.lost) for e in events])
    assert c.max() > 1
    l2 = np.array([pk.lengths[1]] + [e.lengths[1] for e in events])
    deps22 = -np.diff(l2) / pk.lengths[1]
    big = np.abs(deps22)
    assert big.max() > 10 * np.median(big)
    dq = np.diff(np.r_[0.0, [e.q for e in events]])
    cv = dq.std() / dq.mean()
    assert 0.4 < cv < 2.5  # exponential: cv = 1


def test_bad_options_and_non_isostatic_input_are_refused():
    from granular import InputError

    with pytest.raises(InputError, match="newton_tol"):
        GQSMDriver(newton_tol=-1.0)
    with pytest.raises(InputError, match="no option"):
        GQSMDriver(bogus=1)
    with pytest.raises(InputError, match="opening must be one of traction, steepest"):
        GQSMDriver(opening="random")
    with pytest.raises(InputError, match="pricing"):
        GQSMDriver(pricing=0)
    m = 4  # a touching square lattice of equal discs is hyperstatic
    pos = (np.stack(np.meshgrid(np.arange(m), np.arange(m)), -1).reshape(-1, 2) + 0.5)
    pk = Packing(np.full(m * m, 0.5), pos, [m, m])
    with pytest.raises(InputError, match="isostatic"):
        start(pk)


def test_steepest_opening_picks_the_fastest_descent_of_the_load_energy():
    """dW/ds = g . G_A^-1 e_k = f_k along the move of pair k; the steepest opening divides
    each drive by |G_A^-1 e_k| (dense inverse here) and prices only the largest drives."""
    driver = start(sample(64, 0))
    g_a = driver.g_matrix(driver.ai, driver.aj).toarray()
    inv = np.linalg.inv(g_a)
    grad = driver.load(driver.q)[0]
    f = driver.forces_at(driver.q)
    assert grad @ inv == pytest.approx(f, rel=1e-10, abs=1e-12)  # the slopes are the forces
    rng = np.random.default_rng(0)
    drive = np.zeros(len(f))
    drive[rng.choice(len(f), 20, replace=False)] = rng.uniform(0.1, 1.0, 20)
    rate = drive / np.linalg.norm(inv, axis=0)  # -dW per unit displacement
    lu = driver.network_lu()
    assert steepest_opening(drive, lu, 1e-12, 100) == int(np.argmax(rate))
    top3 = np.argsort(-drive)[:3]
    assert steepest_opening(drive, lu, 1e-12, 3) == int(top3[np.argmax(rate[top3])])
    assert steepest_opening(drive, lu, 1e-12, 1) == int(np.argmax(drive))
    assert np.argmax(rate) != np.argmax(drive)  # the two rules differ on this sample


def test_steepest_opening_ends_every_event_in_an_isostatic_equilibrium():
    """N = 256 to q = 0.2: the same invariants after every event as the paper's rule,
    the same events from the same start, and another path through the cascades."""
    pk = sample(256, 1)
    events = run(start(pk, opening="steepest"), 0.2, check=check_equilibrium)
    again = run(start(pk, opening="steepest"), 0.2)
    assert len(events) == len(again) > 0
    assert [e.q for e in events] == [e.q for e in again]
    paper = run(start(pk), 0.2)
    assert max(e.iterations for e in events) > 1
    assert [e.iterations for e in events] != [e.iterations for e in paper]


def test_kept_column_order_solves_exactly_and_is_renewed_when_the_fill_grows():
    """KeptOrdering: the first matrix gets KLU's own order (block triangular form and
    COLAMD), the next (G_A with a row swapped, as after a move) is factorised in that
    order, and both solve G x = b
    and G^T f = g to round-off; a matrix whose fill in the kept order grows past REFILL
    gets a fresh order next time, as does one with other unknowns."""
    import scipy.sparse as sp

    from granular.drivers.gqsm import KeptOrdering, KluLU, sparse_lu

    driver = start(sample(64, 0))
    g = driver.g_matrix(driver.ai, driver.aj).tocsr()
    i, j = geometry.find_pairs(driver.radii, *geometry.split(driver.u), 0.2)
    in_a = set(zip(driver.ai.tolist(), driver.aj.tolist(), strict=True))
    for k in range(len(i)):  # the first outside pair that replaces row 0 regularly
        swapped = sp.vstack([sp.csr_matrix(driver.g_row(i[k], j[k])), g[1:]], format="csr")
        if (i[k], j[k]) not in in_a:
            try:
                sparse_lu(swapped)
                break
            except RuntimeError:
                continue
    rng = np.random.default_rng(0)
    b = rng.normal(size=g.shape[0])
    order = KeptOrdering()
    for m in (g, swapped):
        lu = order(m)
        x, f = lu.solve(b), lu.solve(b, trans="T")
        assert np.abs(m @ x - b).max() <= 1e-11 * np.abs(m).max() * np.abs(x).max()
        assert np.abs(m.T @ f - b).max() <= 1e-11 * np.abs(m).max() * np.abs(f).max()
    assert isinstance(lu, KluLU) and order.kept is not None  # the swap kept the order
    order = KeptOrdering()
    order(sp.identity(g.shape[0], format="csr"))  # fill n: any other matrix is denser
    assert order.kept is not None
    lu = order(g)
    assert order.kept is None  # renewed on the next call
    assert np.abs(g @ lu.solve(b) - b).max() <= 1e-9
    order(g)
    assert order.kept is not None and len(order.kept[1]) == g.shape[1]
    small = sp.identity(g.shape[0] - 2, format="csr")
    assert np.allclose(order(small).solve(b[:-2]), b[:-2])  # other unknowns: fresh order


class _JamAt:
    """A stand-in Pusher on a path u = tau (one unknown): a rattler is jammed from
    tau = ``lp`` on in the linear programs, from tau = ``exact`` on in the exact push."""

    def __init__(self, lp: float, exact: float):
        self.lp, self.exact, self.exact_calls = lp, exact, 0

    def push(self, u, exact=True):
        self.exact_calls += exact
        return u.copy(), (0 if u[0] >= (self.exact if exact else self.lp) else -1)


@pytest.mark.parametrize("lp, exact", [(0.3, 0.3), (0.3, 0.6), (0.3, 2.0), (2.0, 2.0)])
def test_the_jam_point_bisection_stops_at_the_exact_jam_point(lp, exact):
    """_push_along locates the jam point of the exact push to TRAP_TOL, with the linear
    programs in its tries: the exact push runs once where both jam at the same point,
    and the bisection goes on where the exact push clears (a buckling chain)."""
    from types import SimpleNamespace

    from granular.drivers.gqsm import TRAP_TOL

    pusher = _JamAt(lp, exact)
    fake = SimpleNamespace(u=np.zeros(1), dofs=np.array([0]), q=0.0,
                           _rattler_pusher=lambda rats: pusher,
                           _arc_point=lambda k0, u0, t, tau, guess, lu=None: u0 + tau * t)
    u, tau, trapped = GQSMDriver._push_along(fake, 0, np.ones(1), 1.0, np.ones(1), None, None)
    if exact >= 1.0:  # nothing jams within the step
        assert trapped == -1 and tau == 1.0 and u[0] == 1.0
    else:
        assert trapped == 0 and exact - TRAP_TOL <= tau < exact and u[0] == tau
    if lp >= 1.0:
        assert pusher.exact_calls == 0  # nothing failed: no confirmation
    elif lp == exact:
        assert pusher.exact_calls == 1  # the one confirmation of the located failure
    else:
        assert pusher.exact_calls > 1  # confirmation cleared: the tries went on exact


def test_a_stale_chord_that_overshoots_in_a_rattler_push_falls_back_to_newton():
    """N = 1024 seed 26 of the paper preset, 6040 moves into the cascade of the step from
    q = 0.160 (tests/data: the sample and the driver's checkpoint there). A few moves on,
    locating where a rattler jams, Newton on the move's stale LU overshot
    (|h| 1.8e-6 -> 2.2e-5) and the run failed with "Newton diverged". Plain Newton from
    the same point converges; the cascade goes on with the network closed and no overlap."""
    from granular.drivers.base import InFlight

    data = Path(__file__).parent / "data"
    pk = Packing.load(data / "n1024_s26.h5")
    d = GQSMDriver(resume_every=5)
    d.reset(pk, Biaxial.on(pk))
    d.restore(dict(np.load(data / "n1024_s26_inflight.npz")))
    for item in d.advance_resumable(0.161):
        if isinstance(item, InFlight) and item.moves >= 6060:
            break
    else:
        raise AssertionError("the cascade ended before the moves of the test")
    tol = d.options["newton_tol"]
    assert np.max(np.abs(geometry.gaps(d.radii, d.u, d.ai, d.aj) - d.sigma)) <= 10 * tol
    i, j, _ = d._near_pairs()
    assert geometry.gaps(d.radii, d.u, i, j).min() >= -1e-12


def test_nudge_ladder():
    assert nudge_ladder(1e-5) == (1e-9, 1e-8, 1e-7, 1e-6, 1e-5)
    assert nudge_ladder(3e-8) == (1e-9, 1e-8, 3e-8)
    assert nudge_ladder(1e-9) == (1e-9,) and nudge_ladder(0.0) == ()
    from granular import InputError

    for bad in (-1e-6, float("inf"), float("nan"), "1e-6", True):
        with pytest.raises(InputError, match="max_nudge"):
            GQSMDriver(max_nudge=bad)


def degenerate_n4900() -> GQSMDriver:
    """N = 4900 seed 6 of the paper preset at q = 0.116254 (tests/data: the sample and the
    driver's state there), where the five forces on a pair of discs (3322 and 3905,
    wedged between four others) vanish together."""
    data = Path(__file__).parent / "data"
    pk = Packing.load(data / "n4900_s6.h5")
    d = start(pk)
    d.restore(dict(np.load(data / "n4900_s6_degenerate.npz")))
    return d


def test_forces_vanishing_together_are_resolved_by_a_nudge_of_the_load():
    """The paper run failed there: opening any one of the five pairs leaves W flat to
    first order, and the cascade stuck or its corrector failed. Tried again at
    q + 1e-6, where they are tensile, the pair of discs leaves the network and one
    contact closes elsewhere; the run goes on from a sound equilibrium."""
    degenerate = {(1559, 3322), (2615, 3905), (2796, 3905), (3322, 3905), (3322, 4262)}
    d = degenerate_n4900()
    d.options["max_nudge"] = 0.0
    # without a nudge the cascade fails; how (stuck on a fold, or a corrector that does
    # not converge) is decided by rounding, but the error names pairs of the group
    with pytest.raises(MechanismError) as failure:
        list(d.advance(0.117))
    named = {tuple(int(x) for x in m) for m in re.findall(r"\((\d+), (\d+)\)",
                                                          str(failure.value))}
    assert named & degenerate, str(failure.value)
    before = dict(np.load(Path(__file__).parent / "data" / "n4900_s6_degenerate.npz"))
    assert np.array_equal(d.u, before["u"]) and np.array_equal(d.ai, before["ai"])
    d = degenerate_n4900()
    q0, events = d.q, []
    for e in d.advance(0.117):
        # the N = 4900 network holds force-free clusters (forces exactly 0): zero allowed
        check_equilibrium(d, e, min_force=-d.options["force_tol"])
        events.append(e)
    first = events[0]
    assert first.diagnostics["load_nudge"] == pytest.approx(1e-6)
    assert first.q == pytest.approx(q0 + 1e-6, abs=1e-12)
    lost = {tuple(p) for p in first.lost.tolist()}
    assert degenerate <= lost
    assert d.rattler[[3322, 3905]].all()
    assert all("load_nudge" not in e.diagnostics for e in events[1:])
    assert len(events) >= 2 and d.q == 0.117


def test_a_pair_that_opened_is_not_put_back_as_a_tie():
    """N = 4900 seed 1 of the paper preset from q = 0.092 (tests/data: the sample and the
    driver's state there). Five moves on, pair (3383, 4001), with almost no force, opens by
    8.4e-8 while W falls by round-off only, and a contact closes. Taken for a tie, it was
    put back into A with sigma = 0: u was left off C by its gap, and the next move failed
    ("the corrector fails") whatever the nudge. Now it stays open, and the run goes on
    from sound equilibria that stay on C."""
    data = Path(__file__).parent / "data"
    pk = Packing.load(data / "n4900_s1.h5")
    d = start(pk)
    d.restore(dict(np.load(data / "n4900_s1_tie.npz")))
    gaps_offered = []
    resolve = d._resolve_tie

    def recorded(left):
        h = geometry.gaps(d.radii, d.u, np.array([left[0]]), np.array([left[1]]))[0]
        gaps_offered.append(float(h))
        return resolve(left)

    d._resolve_tie = recorded
    tol = d.options["newton_tol"]
    events = []
    for e in d.advance(0.094):
        check_equilibrium(d, e, min_force=-d.options["force_tol"])
        assert np.max(np.abs(geometry.gaps(d.radii, d.u, d.ai, d.aj) - d.sigma)) <= 10 * tol
        events.append(e)
    assert max(gaps_offered) == pytest.approx(8.42e-8, rel=0.01)
    assert d.q == 0.094 and len(events) >= 2
    assert events[0].q == pytest.approx(0.0927881, abs=1e-7)


def test_a_cascade_record_keeps_its_nudge_across_a_checkpoint():
    from granular.drivers.gqsm import Cascade

    c = Cascade(k0=3, start=np.array([[0, 1], [1, -1]]), w0=-1.5, same_q=2, direction=-1.0,
                iterations=7, nudge=1e-6, stuck={(0, 1)}, seen={5})
    arrays = c.to_arrays()
    back = Cascade.from_arrays(arrays)
    assert back.nudge == 1e-6 and back.stuck == c.stuck and back.seen == c.seen
    assert (back.k0, back.w0, back.direction, back.iterations) == (3, -1.5, -1.0, 7)
    assert np.array_equal(back.start, c.start)
    arrays["cascade_values"] = arrays["cascade_values"][:2]  # written before the nudge
    assert Cascade.from_arrays(arrays).nudge == 0.0
