"""Degenerate geometry in GQSM and ASD (issue 8 item 4): small constructed packings
where forces vanish together, contacts are collinear, G is singular, the start is
hyperstatic, or a guard must stop a driver. Each case is either handled (the
result is a checked equilibrium) or refused with one of our errors and a message."""

import numpy as np
import pytest
from test_gqsm import check_equilibrium, run

from granular import InputError, geometry
from granular.drivers.asd import ASDDriver
from granular.drivers.gqsm import GQSMDriver, MechanismError
from granular.loading.biaxial import Biaxial
from granular.packing import Packing
from granular.prepare import PrepareOptions, rigidify
from granular.statics import isostaticity


def start(driver_cls, packing: Packing, **options):
    loading = Biaxial.on(packing)
    driver = driver_cls(**options)
    driver.reset(packing, loading)
    return driver


def bridge(a: float = 0.5, m: float = 0.3, b: float = 0.5) -> tuple[Packing, float]:
    """Mirror-symmetric isostatic packing and the q where two of its forces vanish together.

    Discs A1 (radius a, corner at walls 3 and 4), A2 (a, corner at walls 1 and 4),
    M (m, on the floor between them, touching both) and B (b, on A1 and A2, under
    the lid): 10 contacts for 4 discs. The horizontal load F1 goes through M, and
    B's wedge pushes A1 and A2 apart with F2 cot(theta) / 2 (theta: angle of
    A1 -> B above the horizontal), so the mirror pair A1-M, A2-M carries
    f = (F1 - F2 cot(theta) / 2) / cos(phi): both vanish at F2 = 2 F1 tan(theta),
    i.e. (1 + q*) L1 = 2 L2 tan(theta).
    """
    xm = a + 2.0 * np.sqrt(a * m)
    yb = a + np.sqrt((a + b) ** 2 - (xm - a) ** 2)
    pk = Packing([a, a, m, b], [[a, a], [2 * xm - a, a], [xm, m], [xm, yb]], [2 * xm, yb + b])
    tan_theta = (yb - a) / (xm - a)
    return pk, 2.0 * pk.lengths[1] * tan_theta / pk.lengths[0] - 1.0


def triangular_lattice(cols: int, rows: int, delta: float, seed: int = 0) -> Packing:
    """Discs on a touching triangular lattice (spacing 1), radii 0.5 (1 - delta U[0, 1])."""
    rng = np.random.default_rng(seed)
    radii = 0.5 * (1.0 - delta * rng.uniform(0.0, 1.0, cols * rows))
    x = np.arange(cols)[None, :] + 0.5 + 0.5 * (np.arange(rows)[:, None] % 2)
    y = np.arange(rows)[:, None] * np.sqrt(3) / 2 + 0.5 + 0.0 * x
    return Packing(radii, np.stack([x.ravel(), y.ravel()], 1),
                   [cols + 0.5, (rows - 1) * np.sqrt(3) / 2 + 1.0])


def test_two_forces_vanishing_together_gqsm_opens_one_and_ends_in_equilibrium():
    pk, q_star = bridge()
    assert isostaticity(pk).isostatic
    driver = start(GQSMDriver, pk)
    events = run(driver, 0.1, check=check_equilibrium)
    assert events, "the symmetric bridge must rearrange before q = 0.1"
    first = events[0]
    assert first.q == pytest.approx(q_star, abs=1e-10)
    # exactly one of the mirror pair: by the tie rule the first in pair order
    assert first.lost.tolist() == [[0, 2]]
    st = driver.state()
    pairs = list(zip(st.i.tolist(), st.j.tolist(), strict=True))
    partner = (1, 2)
    assert partner in pairs  # the other one of the tie is still a contact, compressive
    assert st.forces[pairs.index(partner)] > 0


def test_two_forces_vanishing_together_asd_flags_the_tie_and_pivots_once():
    pk, q_star = bridge()
    driver = start(ASDDriver, pk)
    events = list(driver.advance(0.1))
    assert len(events) >= 1
    ev = events[0]
    assert ev.q == pytest.approx(q_star, abs=1e-10)
    assert ev.diagnostics["degenerate"] == 1.0
    assert ev.lost.tolist() == [[0, 2]]  # Bland: the smaller row of the tie leaves
    assert len(ev.gained) == 1 and ev.iterations == 1
    assert driver.forces_at(driver.q).min() >= -1e-12


def test_a_force_vanishing_exactly_at_the_end_of_an_increment():
    """Stopping exactly at q* (where the mirror forces reach 0) gives the same single
    event, at the same q, as going past it in one step."""
    pk, q_star = bridge()
    direct = start(GQSMDriver, pk)
    ev_direct = list(direct.advance(0.1))
    split = start(GQSMDriver, pk)
    at_end = list(split.advance(ev_direct[0].q))
    assert at_end == []  # the force is 0, not negative: still an equilibrium at q*
    assert split.forces_at(split.q).min() >= -1e-12
    ev_split = list(split.advance(0.1))
    assert len(ev_split) == len(ev_direct)
    assert ev_split[0].q == pytest.approx(ev_direct[0].q, abs=1e-14)  # round-off only
    assert ev_split[0].lost.tolist() == ev_direct[0].lost.tolist()
    assert np.abs(split.u - direct.u).max() <= 1e-12


@pytest.mark.parametrize("max_move", [0.007, 0.013, 0.02, 0.031, 0.05, 0.08, 0.13])
def test_where_a_path_step_ends_does_not_change_the_closure(max_move):
    """The analytic two-disc unloading event of tests/test_gqsm.py with path steps of
    many lengths, so that closures fall anywhere in a step, at its end included."""
    a, b = 0.5, 0.3
    xb = a + np.sqrt((a + b) ** 2 - (a - b) ** 2)
    pk = Packing([a, b], [[a, a], [xb, b]], [xb + b, 2 * a])
    driver = start(GQSMDriver, pk, max_move=max_move, margin=max(0.2, 3 * max_move))
    events = list(driver.advance(-0.95))
    assert len(events) == 1
    y_a = b + np.sqrt((a + b) ** 2 - (2 * a - b - a) ** 2)
    assert events[0].lengths == pytest.approx([2 * a, y_a + a], abs=1e-12)
    assert events[0].gained.tolist() == [[0, -1]]


def singular_pair() -> Packing:
    """Two equal discs side by side between floor and lid, A against wall 3, wall 1 away.

    Six contacts for six unknowns, but collinear: the vertical rows of A and B
    (floor and lid) hold a self-stress, and L1 appears in no row: G is singular.
    """
    return Packing([0.5, 0.5], [[0.5, 0.5], [1.5, 0.5]], [2.5, 1.0])


def test_singular_g_with_the_isostatic_count_is_refused_by_both_drivers():
    pk = singular_pair()
    report = isostaticity(pk)
    assert report.n_contacts == report.n_required and report.rank < report.n_required
    with pytest.raises(InputError, match="isostatic"):
        start(GQSMDriver, pk)
    with pytest.raises(InputError, match="isostatic"):
        start(ASDDriver, pk)


def test_hyperstatic_triangular_lattice_is_refused_by_both_drivers():
    pk = triangular_lattice(4, 5, delta=0.0)
    report = isostaticity(pk)
    assert report.n_contacts > report.n_required  # 6 contacts per inner disc
    for cls in (GQSMDriver, ASDDriver):
        with pytest.raises(InputError, match="isostatic"):
            start(cls, pk)


def test_slightly_polydisperse_triangular_lattice_runs_in_both_drivers():
    """The paper's ASD case: a triangular lattice of slightly polydisperse discs. The
    rigid relaxation leaves an isostatic subset of the lattice contacts; both drivers
    then run to q = 0.2 and every GQSM event is a checked equilibrium."""
    lattice = triangular_lattice(4, 5, delta=0.02)
    u = rigidify(lattice.radii, lattice.positions, lattice.lengths, 1.0,
                 PrepareOptions(trust=0.05))
    pk = Packing(lattice.radii, u[:-2].reshape(-1, 2), u[-2:])
    assert isostaticity(pk).isostatic
    gqsm = start(GQSMDriver, pk)
    events = run(gqsm, 0.2, check=check_equilibrium)
    asd = start(ASDDriver, pk)
    asd_events = list(asd.advance(0.2))
    assert len(asd_events) >= 1 and len(events) >= 1
    # before anything rearranges both methods describe the same rigid network
    assert asd_events[0].q == pytest.approx(events[0].q, abs=1e-9)
    assert asd.forces_at(asd.q).min() >= -1e-12


def test_opening_a_compressive_contact_is_refused_not_followed():
    """A move in the direction that raises W (no force drives it) is a MechanismError."""
    pk, _ = bridge()
    driver = start(GQSMDriver, pk)
    before = driver.u.copy()
    with pytest.raises(MechanismError, match="raise the load energy"):
        driver.move(0, +1.0)  # pair (0, -4), compressive at q = 0
    assert np.array_equal(driver.u, before)


def test_gqsm_path_step_and_move_guards_stop_with_a_message():
    """max_path_steps bounds one move, max_iterations the moves of one rearrangement
    (the ASD's max_pivots guard is tested in tests/test_asd.py)."""
    from samples import relaxed_packing

    pk, _ = bridge()
    with pytest.raises(MechanismError, match="1 path steps"):
        list(start(GQSMDriver, pk, max_path_steps=1).advance(0.1))  # the event needs 2
    pk = relaxed_packing()
    events = run(start(GQSMDriver, pk), 0.2)
    assert max(e.iterations for e in events) >= 2  # a cascade of several moves
    with pytest.raises(MechanismError, match="within max_iterations = 1 moves"):
        run(start(GQSMDriver, pk, max_iterations=1), 0.2)


def test_gqsm_default_move_cap_grows_with_the_number_of_discs():
    """Unless max_iterations is given, a rearrangement may take MOVES_PER_DISC moves per
    disc (at least the option's default): the largest cascades grow with N, a fixed cap
    would stop them. A given max_iterations is the cap, whatever N."""
    from granular.drivers.gqsm import MOVES_PER_DISC

    least = GQSMDriver.defaults["max_iterations"]
    pk, _ = bridge()
    driver = start(GQSMDriver, pk)
    assert driver.move_cap == least
    big = least // MOVES_PER_DISC * 5
    driver.n = big  # only the count enters the cap
    assert driver.move_cap == MOVES_PER_DISC * big > least
    given = start(GQSMDriver, pk, max_iterations=7)
    given.n = big
    assert given.move_cap == 7


def test_gaps_after_the_tie_event_are_closed_and_nothing_overlaps():
    pk, _ = bridge()
    driver = start(GQSMDriver, pk)
    list(driver.advance(0.1))
    st = driver.state()
    assert np.abs(geometry.gaps(driver.radii, st.u, st.i, st.j)).max() <= 1e-12
    pos, lengths = geometry.split(st.u)
    i, j = geometry.find_pairs(driver.radii, pos, lengths, 0.1)
    assert geometry.gaps(driver.radii, st.u, i, j).min() >= -1e-12


def test_an_open_pair_of_a_force_free_disc_at_a_minimum_of_w_leaves_with_the_disc():
    """A mechanism along which W stops decreasing, found (not constructed) in
    relaxed_packing(64, 1) unloading from q = 0.5: at q* = 0.139784 a move stops at the
    minimum of W with its pair open (gap frozen, docs/gqsm.md), and the coordinate
    descent ends with that pair open at zero force. The pair belongs to a disc left
    with two pairs of A (its third contact left earlier in the cascade): force-free, it
    is released as a rattler with both pairs, and the event ends in an isostatic
    equilibrium (this was refused as hypostatic before, and an N = 3025 sample of the
    paper preset met the same case). Every event, that one included, is a checked
    equilibrium, and W fell during it."""
    from samples import relaxed_packing

    pk = relaxed_packing(64, 1)
    driver = start(GQSMDriver, pk)
    path = list(np.arange(1, 51) * 1e-2) + list(np.arange(49, 12, -1) * 1e-2)
    events, flags = [], [driver.rattler.copy()]  # rattler flags before each event
    for q in path:
        for ev in driver.advance(q):
            check_equilibrium(driver, ev)
            events.append(ev)
            flags.append(driver.rattler.copy())
        assert not np.any(driver.sigma != 0)  # every equilibrium: all pairs of A closed
    at = [k for k, ev in enumerate(events) if abs(ev.q - 0.139784) < 1e-6]
    assert len(at) == 1
    ev = events[at[0]]
    assert ev.diagnostics["energy_minima"] >= 1  # a move stopped at a minimum of W
    assert ev.diagnostics["dW"] < 0
    released = np.flatnonzero(flags[at[0] + 1] & ~flags[at[0]])
    assert len(released) >= 1  # the force-free disc left as a rattler
    lost_discs = set(ev.lost.ravel().tolist())
    assert set(released.tolist()) <= lost_discs  # with its pairs
    assert driver.q == pytest.approx(0.13)


def wedge(a: float = 0.5, b: float = 0.2) -> tuple[Packing, float]:
    """Disc A (radius a) on the floor under the lid, on the mirror axis, between two
    small discs B1, B2 (radius b < a / 2) on the floor at walls 3 and 1: 8 contacts for
    3 discs. With tan(phi) = (a - b) / (2 sqrt(ab)) the floor force of A is
    F2 - 2 F1 tan(phi), which vanishes (alone, on the axis) at (1 + q*) L1 = 2 L2 tan(phi).
    Released, A rises on B1 and B2 while wall 1 comes in; the motion keeps the mirror
    symmetry, so A reaches walls 3 and 1 at the same point, L1 = 2a (before B1 meets
    B2 at L1 = 4b)."""
    x = 2.0 * np.sqrt(a * b)
    lengths = [2.0 * (b + x), 2.0 * a]
    pk = Packing([a, b, b], [[b + x, a], [b, b], [b + 2 * x, b]], lengths)
    return pk, 2.0 * lengths[1] * (a - b) / x / lengths[0] - 1.0


def test_two_gaps_closing_at_once_along_a_mechanism_both_close():
    """The symmetric wedge: both wall gaps of A close at exactly the same point of the
    mechanism. GQSM closes both in one event (two moves). The tie rule (docs/gqsm.md,
    "Ties") closes the first in pair order, wall 3 (0, -3), in the first move; the
    second move opens A's contact with B1, wall 1 closes at once, and B1 carries nothing
    (a rattler). On every CPU the state is then the same checked isostatic equilibrium
    with the analytic box: A held by the two walls, the lid and B2."""
    a, b = 0.5, 0.2
    pk, q_star = wedge(a, b)
    assert isostaticity(pk).isostatic
    driver = start(GQSMDriver, pk)
    events = list(driver.advance(-0.9))
    assert len(events) == 1
    ev = events[0]
    check_equilibrium(driver, ev)
    assert ev.q == pytest.approx(q_star, abs=1e-12)
    assert ev.gained.tolist() == [[0, -3], [0, -1]]  # A meets walls 3 and 1 together
    assert [0, -4] in ev.lost.tolist()  # A's floor contact opened
    assert ev.diagnostics["dW"] < 0 and ev.diagnostics["energy_minima"] == 0
    assert ev.lengths == pytest.approx([2 * a, b + 2 * np.sqrt(a * b) + a], abs=1e-12)
    st = driver.state()
    pairs = list(zip(st.i.tolist(), st.j.tolist(), strict=True))
    assert sorted(pairs) == [(0, -3), (0, -2), (0, -1), (0, 2), (2, -4), (2, -1)]
    assert st.forces.min() > 0
    assert driver.rattler.tolist() == [False, True, False]
    # B1 still touches the floor and wall 3, but is out of the force network
    assert np.abs(geometry.gaps(driver.radii, st.u, np.array([1, 1]),
                                np.array([-4, -3]))).max() <= 1e-12


def test_the_wedge_tie_is_decided_by_pair_order_not_by_the_geometry():
    """The mirror image of the wedge (B1 and B2 swap places): the arithmetic of the tie
    changes in its last bits, the rule does not. Wall 3 still closes first, and the disc
    now beside it, B2, becomes the rattler: the mirror image of the wedge's end state."""
    a, b = 0.5, 0.2
    pk, q_star = wedge(a, b)
    mirrored = Packing(pk.radii, pk.positions[[0, 2, 1]], pk.lengths)
    driver = start(GQSMDriver, mirrored)
    events = list(driver.advance(-0.9))
    assert len(events) == 1 and events[0].q == pytest.approx(q_star, abs=1e-12)
    check_equilibrium(driver, events[0])
    st = driver.state()
    pairs = sorted(zip(st.i.tolist(), st.j.tolist(), strict=True))
    assert pairs == [(0, -3), (0, -2), (0, -1), (0, 1), (1, -4), (1, -1)]
    assert driver.rattler.tolist() == [False, False, True]


def test_two_gaps_closing_at_once_asd_flags_the_tie_and_closes_one():
    """The same wedge in the ASD (cutoff 1: the walls are 0.33 d_max from A): the ratio
    test sees both wall rows of A close at the same t, flags the pivot degenerate, and
    Bland's rule takes wall 3; wall 1's row is then closed but non-basic (a degenerate
    vertex) and enters later with a zero step."""
    a, b = 0.5, 0.2
    pk, q_star = wedge(a, b)
    driver = start(ASDDriver, pk, cutoff=1.0)
    lp = driver.problem
    events = []
    for ev in driver.advance(-0.9):
        events.append(ev)
        assert driver.forces_at(driver.q).min() >= -1e-12 and driver.slack.min() >= -1e-12
    first = events[0]
    assert first.q == pytest.approx(q_star, abs=1e-12)
    assert first.lost.tolist() == [[0, -4]] and first.gained.tolist() == [[0, -3]]
    assert first.diagnostics["degenerate"] == 1.0
    assert first.diagnostics["enter_margin"] <= driver.options["tie_tol"]
    assert first.lengths[0] == pytest.approx(2 * a, abs=1e-12)
    assert len(events) == 2 and events[1].gained.tolist() == [[0, -1]]
    assert events[1].diagnostics["step"] == 0.0  # wall 1 was already closed
    walls = np.flatnonzero((lp.i == 0) & np.isin(lp.j, [-3, -1]))
    assert np.abs(driver.slack[walls]).max() <= 1e-12


def test_a_step_whose_located_closure_is_not_its_first_is_halved_and_retried(monkeypatch):
    """When another pair overlaps the located closure point (it closed earlier in the
    step), the step is halved and the closure located again: same analytic event."""
    from granular.drivers import gqsm

    a, b = 0.5, 0.3
    xb = a + np.sqrt((a + b) ** 2 - (a - b) ** 2)
    pk = Packing([a, b], [[a, a], [xb, b]], [xb + b, 2 * a])
    driver = start(GQSMDriver, pk, max_move=0.5, margin=1.5)
    real = driver._locate_closure
    calls = []

    def overshoot_once(*args):
        calls.append(float(np.max(np.abs(args[3] - driver.u))))  # this step's reach
        if len(calls) == 1:
            raise gqsm._Overshot("a pair closed earlier (simulated)")
        return real(*args)

    monkeypatch.setattr(driver, "_locate_closure", overshoot_once)
    events = list(driver.advance(-0.95))
    assert len(calls) >= 2 and calls[1] < calls[0]  # the retried step is shorter
    y_a = b + np.sqrt((a + b) ** 2 - (2 * a - b - a) ** 2)
    assert len(events) == 1
    assert events[0].lengths == pytest.approx([2 * a, y_a + a], abs=1e-12)
    assert events[0].gained.tolist() == [[0, -1]]


def test_an_opening_pair_negative_again_at_the_step_end_halves_the_step():
    """The pair that opens is touching at a move's start. If its gap is negative again at
    the end of a step, C turned back inside the step and the closure lies beyond the
    turn: the step must be halved (Newton from the start would return the start itself).
    A pair closing towards zero from its start is a closure there, as before."""
    from granular.drivers import gqsm

    a, b = 0.5, 0.3
    xb = a + np.sqrt((a + b) ** 2 - (a - b) ** 2)
    pk = Packing([a, b], [[a, a], [xb, b]], [xb + b, 2 * a])
    driver = start(GQSMDriver, pk)
    k0 = int(np.flatnonzero((driver.ai == 0) & (driver.aj == -4))[0])  # A on the floor
    e = np.zeros(len(driver.ai))
    e[k0] = 1.0
    base = driver.network_lu()
    z = base.solve(e)  # opening k0: G_k0 z = 1
    row = driver.g_row(driver.ai[k0], driver.aj[k0])
    ci, cj = driver.ai[[k0]], driver.aj[[k0]]
    for sign in (1.0, -1.0):
        t = sign * z / np.linalg.norm(z)
        lu = gqsm.RowReplaced(base, k0, row, t, z)
        u_end = driver.u.copy()
        u_end[driver.dofs] += 1e-3 * t
        if sign > 0:
            with pytest.raises(gqsm._Overshot):
                driver._locate_closure(k0, (ci, cj, None), np.array([-1e-9]), u_end, t, lu, t)
        else:
            u, i, j, _ = driver._locate_closure(k0, (ci, cj, None), np.array([-1e-9]), u_end,
                                                t, lu, t)
            assert np.abs(u - driver.u).max() <= 1e-12  # closed where it started
            assert np.array_equal(i, driver.ai) and np.array_equal(j, driver.aj)
