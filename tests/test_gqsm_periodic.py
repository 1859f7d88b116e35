"""GQSM on periodic samples: every state an isostatic rigid equilibrium by independent
checks, the pinned disc changes nothing (a translated sample gives the same events),
exact resume, the event records with their image shifts, and the refusals."""

from functools import cache
from pathlib import Path

import numpy as np
import pytest
from periodic_scenes import triangular_lattice
from test_gqsm import run, start

from granular import geometry
from granular.drivers.base import InFlight
from granular.drivers.gqsm import GQSMDriver
from granular.errors import InputError
from granular.loading.biaxial import Biaxial
from granular.packing import Packing
from granular.prepare import prepare
from granular.statics import isostaticity, rattlers


@cache
def sample(n: int, seed: int) -> Packing:
    return prepare(n, seed=seed, boundary="periodic")


def check_periodic_equilibrium(driver: GQSMDriver, event=None, min_force: float = 0.0
                               ) -> None:
    """The state is a rigid isostatic equilibrium of the periodic cell, checked without
    the driver's algebra: minimum-image gaps of every pair >= -1e-12 d, N_c = 2N' from
    the contacts' own count, no tension (every force above ``min_force`` p<d>), and
    G^T f = grad W on every entry of u (the pinned disc's included) to 1e-10 p<d>; and
    by :func:`granular.statics.isostaticity` on the state as a packing (its own contact
    search and force solve)."""
    st = driver.state()
    unit, n = driver.force_unit, driver.n
    shift = driver.ash
    assert len(shift) == len(st.i)
    rat = rattlers(n, st.i, st.j)
    n_prime = int((~rat).sum())
    assert len(st.i) == 2 * n_prime  # N_c = 2N' + 2 lengths - 2 translations
    assert st.forces.min() > min_force * unit
    g = geometry.rigidity_matrix(driver.radii, st.u, st.i, st.j, shift=shift)
    grad_w = geometry.load_gradient(n, driver.loading.wall_forces(st.q))
    assert np.abs(g.T @ st.forces - grad_w).max() <= 1e-10 * unit
    assert np.abs(geometry.gaps(driver.radii, st.u, st.i, st.j, shift)).max() <= 1e-12
    pos, lengths = geometry.split(st.u)
    i, j, s = geometry.find_periodic_pairs(driver.radii, pos, lengths, 0.05)
    assert geometry.gaps(driver.radii, st.u, i, j, s).min() >= -1e-12
    pk = Packing(driver.radii, pos, lengths, boundary="periodic")
    report = isostaticity(pk, driver.loading.p, st.q, driver.loading.lengths0)
    assert report.min_force > min_force * unit
    failures = [f for f in report.failures if min_force >= 0 or "min force" not in f]
    assert not failures, failures
    assert report.n_contacts == len(st.i) and report.n_required == 2 * n_prime
    if event is not None:
        assert event.diagnostics["dW"] <= 1e-12 * unit
        assert event.lost.shape[1] == 4 and event.gained.shape[1] == 4
        assert len(event.lost) >= 1 and len(event.gained) >= 1


@cache
def checked_run(n: int, seed: int) -> tuple[GQSMDriver, list]:
    driver = start(sample(n, seed))
    check_periodic_equilibrium(driver)
    return driver, run(driver, 0.2, check=check_periodic_equilibrium)


@pytest.mark.parametrize("n, seed", [(64, 0), (64, 1), (128, 2)])
def test_every_event_on_a_periodic_sample_ends_in_an_isostatic_equilibrium(n, seed):
    driver, events = checked_run(n, seed)
    q = np.array([e.q for e in events])
    assert len(events) >= 2
    assert np.all(np.diff(q) >= 0) and np.all((q > 0) & (q <= 0.2))
    assert driver.q == pytest.approx(0.2)


def test_events_name_the_image_of_each_pair_lost_and_gained():
    """Each lost pair (i, j, n1, n2) was a contact of the network before the event and
    each gained one is a contact after it, with exactly that image."""
    pk = sample(64, 0)
    driver = start(pk)
    before = {tuple(r) for r in np.column_stack([driver.ai, driver.aj, driver.ash]).tolist()}
    seen_shift = False
    for q in np.arange(1, 201) * 1e-3:
        for ev in driver.advance(q):
            after = {tuple(r) for r in
                     np.column_stack([driver.ai, driver.aj, driver.ash]).tolist()}
            assert {tuple(r) for r in ev.lost.tolist()} == before - after
            assert {tuple(r) for r in ev.gained.tolist()} == after - before
            seen_shift |= bool(np.any(ev.lost[:, 2:]) or np.any(ev.gained[:, 2:]))
            before = after
    assert seen_shift  # some event involves a contact across the cell


def test_translating_the_sample_gives_the_same_events_up_to_the_translation():
    """The pinned disc removes the translations exactly: the sample translated by c (and
    wrapped into the cell) gives the same events, strains and loads, its image shifts
    those of the original relabelled by the wrap (s' = s + m_j - m_i)."""
    pk = sample(64, 0)
    c = np.array([0.37 * pk.lengths[0], -0.61 * pk.lengths[1]])
    moved = Packing(pk.radii, pk.positions + c, pk.lengths, boundary="periodic")
    m = np.rint((pk.positions + c - moved.positions) / pk.lengths).astype(np.int64)
    first = run(start(pk), 0.2)
    second = run(start(moved), 0.2)
    assert len(first) == len(second) >= 3

    def relabel(rows):
        rows = np.array(rows)
        rows[:, 2:] += m[rows[:, 1]] - m[rows[:, 0]]
        return sorted(map(tuple, rows.tolist()))

    for a, b in zip(first, second, strict=True):
        assert b.q == pytest.approx(a.q, abs=1e-9)
        assert b.lengths == pytest.approx(a.lengths, abs=1e-9)  # the strains
        assert sorted(map(tuple, b.lost.tolist())) == relabel(a.lost)
        assert sorted(map(tuple, b.gained.tolist())) == relabel(a.gained)


def test_resume_from_a_checkpoint_is_exact_between_events_and_inside_a_cascade():
    pk = sample(128, 2)
    whole = start(pk, resume_every=2)
    items = []
    for q in np.arange(1, 201) * 1e-3:
        items += [x for x in whole.advance_resumable(q)]
    flights = [k for k, x in enumerate(items) if isinstance(x, InFlight)]
    assert flights, "no cascade long enough to pass a resume point"
    # stop at the first InFlight, restore a fresh driver from there, finish the run
    cut = start(pk, resume_every=2)
    done, ckpt, q_at = [], None, None
    for q in np.arange(1, 201) * 1e-3:
        for x in cut.advance_resumable(q):
            done.append(x)
            if isinstance(x, InFlight):
                ckpt, q_at = cut.checkpoint(), q
                break
        if ckpt is not None:
            break
    assert "ash" in ckpt and "near_shift" in ckpt and ckpt["cascade_start"].shape[1] == 4
    again = start(pk, resume_every=2)
    again.restore(ckpt)
    for q in np.arange(int(round(q_at / 1e-3)), 201) * 1e-3:
        done += [x for x in again.advance_resumable(q)]
    assert len(done) == len(items)
    for a, b in zip(items, done, strict=True):
        assert type(a) is type(b)
        if not isinstance(a, InFlight):
            assert a.q == b.q and np.array_equal(a.lost, b.lost)
            assert np.array_equal(a.gained, b.gained)
    assert np.array_equal(whole.u, again.u) and np.array_equal(whole.ash, again.ash)


def test_a_walled_checkpoint_is_refused_by_a_periodic_driver():
    walled = start(prepare(32, seed=0))
    driver = start(sample(64, 0))
    with pytest.raises(InputError, match="no image shifts"):
        driver.restore(walled.checkpoint())


def test_a_cell_in_which_a_disc_could_meet_its_own_image_is_refused():
    """Two discs in a cell 1.1 long (> the diameter 1, so a valid packing, but below the
    diameter plus the pair-search margin 0.2): refused before any work."""
    pk = Packing([0.5, 0.5], [[0.3, 0.5], [0.3, 1.7]], [1.1, 2.4], boundary="periodic")
    with pytest.raises(InputError, match="own image"):
        start(pk)


def test_a_periodic_sample_that_is_not_isostatic_is_refused():
    pk = triangular_lattice(4, 4)  # six contacts per disc: hyperstatic
    with pytest.raises(InputError, match=r"isostatic packing: \d+ contacts for \d+ unknowns "
                                         r"\(2N', one disc pinned\)"):
        start(pk)


def test_granular_run_and_info_on_a_periodic_sample(tmp_path, capsys):
    """`granular run` reads the boundary from the sample file: its event log holds the
    events with their image shifts ((M, 4) rows), and `granular info` describes it."""
    from granular.cli import main
    from granular.io import read_eventlog

    pk = sample(64, 0)
    path = pk.save(tmp_path / "cell.h5")
    out = tmp_path / "log.h5"
    assert main(["run", str(path), "--q-max", "0.2", "--dq", "0.01", "-o", str(out),
                 "--quiet"]) == 0
    data = read_eventlog(out)
    assert data.sample.periodic and data.lost.shape[1] == 4 and data.gained.shape[1] == 4
    direct = run(start(pk), 0.2, dq=0.01)
    assert data.n_events == len(direct) >= 2
    assert np.array_equal(data.events["q"], [e.q for e in direct])
    for k, e in enumerate(direct):
        assert np.array_equal(data.lost_of(k), e.lost)
        assert np.array_equal(data.gained_of(k), e.gained)
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    info = capsys.readouterr().out
    assert ", periodic cell" in info and f"events: {data.n_events}," in info


def test_image_pusher_clears_overlaps_across_the_cell_as_the_walled_pusher_inside_it():
    """Rattler 0 near the left edge overlaps network disc 1 through its image (shift
    (-1, 0)) and network disc 2 directly; rattler 3 sits across the edge too. The pushes
    in the periodic cell are those of the walled pusher on the scene translated by
    (2, 0), where every pair is inside the box (shift 0), up to the translation."""
    from granular.drivers.image_obstacles import ImagePusher, rattler_offsets
    from granular.drivers.obstacles import Pusher
    from granular.tolerances import RATTLER_OVERLAP_TOL

    radii = np.array([0.3, 0.5, 0.5, 0.25])
    pos = np.array([[0.1, 2.0], [3.31, 2.0], [0.1, 2.795], [3.95, 1.2]])
    lengths = np.array([4.0, 4.0])
    rattler = np.array([True, False, False, True])
    ri, rj = np.array([0, 0, 0]), np.array([1, 2, 3])
    shift = np.array([[-1, 0], [0, 0], [-1, 0]])
    u = np.concatenate([pos.ravel(), lengths])
    h = geometry.gaps(radii, u, ri, rj, shift)
    assert h[0] < -1e-3 and h[1] < -1e-3 and h[2] > 0.1
    assert rattler_offsets(4, rattler, ri, rj, shift).tolist() == [[0, 0], [0, 0], [0, 0],
                                                                     [-1, 0]]
    pushed, trapped = ImagePusher(radii, rattler, ri, rj, shift).push(u)
    assert trapped == -1
    assert geometry.gaps(radii, pushed, ri, rj, shift).min() >= -RATTLER_OVERLAP_TOL
    assert np.array_equal(pushed[2:], u[2:])  # network discs, rattler 3 and the lengths stay
    inside = np.where(pos + [2.0, 0.0] >= lengths, pos + [2.0, 0.0] - lengths, pos + [2.0, 0.0])
    w = np.concatenate([inside.ravel(), lengths])
    assert np.allclose(geometry.gaps(radii, w, ri, rj), h, atol=1e-14)
    ref, trapped_ref = Pusher(radii, rattler, ri, rj).push(w)
    assert trapped_ref == -1
    assert np.allclose(pushed[:2] + [2.0, 0.0], ref[:2], atol=1e-12)
    assert not np.allclose(pushed[:2], u[:2], atol=1e-6)  # it did move


def test_a_rattler_cluster_winding_around_the_cell_is_refused():
    from granular.drivers.image_obstacles import rattler_offsets
    from granular.errors import ConvergenceError

    rattler = np.array([True, True])
    with pytest.raises(ConvergenceError, match="winds around the periodic cell"):
        rattler_offsets(2, rattler, np.array([0, 0]), np.array([1, 1]),
                        np.array([[0, 0], [1, 0]]))


IDLE_PAIRS = {(444, 1007), (444, 840), (365, 840), (785, 840), (785, 968), (406, 444),
              (785, 1007), (546, 1007)}


def after_event_47() -> GQSMDriver:
    """N = 1024 seed 1, periodic, right after its 47th event at q = 0.0635983 (tests/data:
    the sample and the driver's checkpoint there). A force-free cluster around discs 444,
    785, 840 and 1007 is left in the network: its eight contacts carry no force and no
    rate df/dq at any load (:data:`IDLE_PAIRS`)."""
    data = Path(__file__).parent / "data"
    pk = Packing.load(data / "periodic1024_s1.h5")
    d = GQSMDriver()
    d.reset(pk, Biaxial.on(pk))
    d.restore(dict(np.load(data / "periodic1024_s1_event47.npz")))
    return d


def test_contacts_that_carry_no_force_at_any_load_start_no_event(monkeypatch):
    """An LU's round-off leaves the idle contacts at +-1e-17 with a rate of either sign
    (SuperLU did; KLU gives +-0): read as a force vanishing now, that started a spurious
    event at the same q, and the runs parted. By the rule (granular.ties.idle) idle
    contacts start no event, so every sign of that round-off gives the same events."""
    from granular import ties
    from granular.drivers.gqsm import cascade

    vanishing, seen = cascade.next_vanishing_force, []

    def perturbed(sign0: float, sign1: float):
        def call(f0, f1, direction, band=0.0, rate_band=0.0):
            seen.append((f0, f1, band, rate_band))
            zero = ties.idle(f0, f1, band, rate_band)
            f0 = np.where(zero, sign0 * 1e-4 * band, f0)
            f1 = np.where(zero, sign1 * 1e-4 * rate_band, f1)
            return vanishing(f0, f1, direction, band, rate_band)
        return call

    def events(d: GQSMDriver) -> list[tuple[float, set, set]]:
        out = []
        for e in d.advance(0.0652):
            check_periodic_equilibrium(d, e, min_force=-d.options["force_tol"])
            out.append((e.q, {tuple(p) for p in e.lost.tolist()},
                        {tuple(p) for p in e.gained.tolist()}))
        return out

    d = after_event_47()
    pairs = list(zip(d.ai.tolist(), d.aj.tolist(), strict=True))
    monkeypatch.setattr(cascade, "next_vanishing_force", perturbed(0.0, 0.0))
    reference = events(d)
    f0, f1, band, rate_band = seen[0]
    assert band == d.options["force_tol"] * d.force_unit and rate_band == band / d.loading.p
    idle = ties.idle(f0, f1, band, rate_band)
    assert {pairs[k] for k in np.flatnonzero(idle)} == IDLE_PAIRS
    assert len(reference) == 2 and reference[0][0] > 0.0645
    # without the rule, a negative round-off would start an event at once
    k, t = vanishing(np.where(idle, -1e-4 * band, f0), np.where(idle, -1e-4 * rate_band, f1),
                     1.0, band)
    assert t == 0.0 and idle[k]
    for signs in ((-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0)):
        monkeypatch.setattr(cascade, "next_vanishing_force", perturbed(*signs))
        got = events(after_event_47())
        assert [e[1:] for e in got] == [e[1:] for e in reference], signs
        assert np.allclose([e[0] for e in got], [e[0] for e in reference], rtol=1e-12, atol=0)


def test_the_first_event_is_where_the_statics_force_of_its_lost_contact_vanishes():
    """Independent of the driver's algebra: granular.statics.force_network solves the
    forces of the sample at rest at two loads; forces are affine in q on a fixed network,
    so the first q at which one vanishes follows, and it is the first event's q, with
    that contact (i, j, n1, n2) among the lost ones."""
    from granular.statics import force_network

    pk = sample(64, 0)
    loading = Biaxial.on(pk)
    nets = [force_network(pk, loading.wall_forces(q)) for q in (0.0, 0.01)]
    f0, f1 = nets[0].forces, (nets[1].forces - nets[0].forces) / 0.01
    falling = f1 < 0
    q_zero = np.where(falling, -f0 / np.where(falling, f1, 1.0), np.inf)
    k = int(np.argmin(q_zero))
    first = run(start(pk), 0.2)[0]
    assert first.q == pytest.approx(q_zero[k], rel=1e-9)
    net = nets[0]
    vanishing = (int(net.i[k]), int(net.j[k]), *(int(x) for x in net.shift[k]))
    assert vanishing in {tuple(r) for r in first.lost.tolist()}


def spanning_row() -> Packing:
    """Three discs of diameter 1 in a row touching through the cell edge (L1 = 3): the
    row is its own image. Each disc has two contacts, so all three are rattlers by the
    three-contact rule, yet the row alone fixes L1."""
    return Packing([0.5, 0.5, 0.5], [[0.5, 1.0], [1.5, 1.0], [2.5, 1.0]], [3.0, 2.0],
                   boundary="periodic")


def test_a_disc_row_spanning_the_cell_is_refused_naming_its_discs():
    with pytest.raises(InputError, match=r"gqsm: discs \[0, 1, 2\] form a chain of contacts "
                                         r"that spans the periodic cell through its own "
                                         r"image \(winding \(1, 0\)\)"):
        start(spanning_row())


def test_the_spanning_chain_is_found_by_its_winding_not_by_its_cluster():
    """spanning_rattler_chain: a cluster of touching rattlers that closes no loop around
    the cell is no chain; the same discs closing the loop through the edge are; network
    discs (not rattlers) never count; walls (no shifts) are never refused."""
    from granular.statics import refuse_spanning_chain, spanning_rattler_chain

    rat = np.ones(3, dtype=bool)
    i, j = np.array([0, 1]), np.array([1, 2])
    open_row = np.array([[0, 0], [0, 0]])
    assert spanning_rattler_chain(3, i, j, open_row, rat) is None
    i, j = np.array([0, 1, 0]), np.array([1, 2, 2])
    closed = np.array([[0, 0], [0, 0], [-1, 0]])  # 2 touches 0's image through x = 0
    assert spanning_rattler_chain(3, i, j, closed, rat) == ([0, 1, 2], (1, 0))
    assert spanning_rattler_chain(3, i, j, closed[:, ::-1], rat) == ([0, 1, 2], (0, 1))
    assert spanning_rattler_chain(3, i, j, closed, np.array([True, False, True])) is None
    refuse_spanning_chain("gqsm", 3, i, j, None, rat)  # between walls: nothing to refuse
    pk = sample(64, 0)  # a prepared cell has no such chain
    ci, cj, cs = geometry.find_periodic_pairs(pk.radii, pk.positions, pk.lengths, 1e-9)
    assert spanning_rattler_chain(pk.n, ci, cj, cs, rattlers(pk.n, ci, cj)) is None


# --------------------------------------------------------------------------------------
# an analytic cell: three discs, a column through the cell edge and a disc beside it

A, B, C = 0.6, 0.7, 0.8  # radii of discs 0, 1, 2


def column_cell() -> Packing:
    """Disc 0 (radius 0.6) and disc 2 (0.8) stacked in a column that touches its own
    image through the top edge: L2 = 2 (0.6 + 0.8) = 2.8. Disc 1 (0.7) sits half a cell
    to the side, 0.5 below disc 0 (two contacts 1.3 long, to either side) and 0.9 above
    the image of disc 2 (two contacts 1.5 long): L1 = 2 * 1.2. Six contacts, N' = 3:
    isostatic.
    See docs/gqsm.md, "An analytic cell"."""
    return Packing([A, B, C], [[0.5, 1.0], [1.7, 0.5], [0.5, 2.4]], [2.4, 2.8],
                   boundary="periodic")


def column_forces(q: float) -> dict[tuple[int, ...], float]:
    """The closed form of docs/gqsm.md: each 0-1 contact 1.95, each 1-2 contact 1.25
    (their vertical parts 1.5 in all, fixed by F1 = p L2^0 = 2.8 alone), the column
    contact inside the cell F2 = (p + q) L1^0 = 2.4 (1 + q), the one through the edge
    F2 - 1.5."""
    f2 = 2.4 * (1.0 + q)
    return {(0, 1, -1, 0): 1.95, (0, 1, 0, 0): 1.95, (0, 2, 0, -1): f2 - 1.5,
            (0, 2, 0, 0): f2, (1, 2, 0, -1): 1.25, (1, 2, 1, -1): 1.25}


def column_l2(l1: float) -> float:
    """L2 on the mechanism left when the column opens at its edge (the other five
    contacts closed): L2 = a + c + sqrt((a + b)^2 - (L1/2)^2) + sqrt((b + c)^2 - (L1/2)^2)."""
    half = l1 / 2.0
    return A + C + np.sqrt((A + B) ** 2 - half**2) + np.sqrt((B + C) ** 2 - half**2)


def row_cell() -> Packing:
    """:func:`column_cell` with x and y exchanged: the column is a row that spans L1 = 2.8,
    disc 1 beside it, L2 = 2.4."""
    pk = column_cell()
    return Packing(pk.radii, pk.positions[:, ::-1], pk.lengths[::-1], boundary="periodic")


def row_forces(q: float) -> dict[tuple[int, ...], float]:
    """The forces of :func:`column_forces` with x and y exchanged: F1 = p L2^0 = 2.4 now
    loads the row, F2 = (p + q) L1^0 = 2.8 (1 + q) the side contacts (1.95 (1 + q) and
    1.25 (1 + q)), and the row's contact through the edge carries 2.4 - 1.5 (1 + q)."""
    g = 1.0 + q
    return {(0, 1, 0, -1): 1.95 * g, (0, 1, 0, 0): 1.95 * g, (0, 2, -1, 0): 2.4 - 1.5 * g,
            (0, 2, 0, 0): 2.4, (1, 2, -1, 0): 1.25 * g, (1, 2, -1, 1): 1.25 * g}


def check_analytic_cell(pk: Packing, forces, path: tuple[float, ...], edge: tuple[int, ...],
                        q_star: float, axis: int) -> None:
    """GQSM and the ASD on a three-disc cell against its closed form: rigid along
    ``path`` with the ``forces`` of each q to 1e-12; the ``edge`` contact's force
    vanishes at ``q_star`` (to 1e-12, from the affine forces); past it GQSM follows the
    mechanism, lengths on the closed-form curve (:func:`column_l2`, the shrinking length
    along ``axis``), until disc 2 would meet its own image; the ASD stops at q*."""
    import re

    from granular.drivers.asd import ASDDriver, ASDError
    from granular.drivers.gqsm import MechanismError

    driver = start(pk)
    for q in path:
        if q != 0:
            assert list(driver.advance(q)) == []
        assert np.abs(driver.u - pk.dofs).max() <= 1e-15  # rigid: eps11 = eps22 = 0
        st = driver.state()
        rows = list(map(tuple, np.column_stack([st.i, st.j, driver.ash]).tolist()))
        want = forces(q)
        assert sorted(rows) == sorted(want)
        assert np.allclose(st.forces, [want[r] for r in rows], rtol=0, atol=1e-12)
        check_periodic_equilibrium(driver)
    k = rows.index(edge)  # forces are affine in q on the network
    f_a, f_b = driver.forces_at(path[1]), driver.forces_at(path[2])
    q_zero = path[1] - f_a[k] * (path[2] - path[1]) / (f_b[k] - f_a[k])
    assert q_zero == pytest.approx(q_star, abs=1e-12)
    assert np.all(np.delete(driver.forces_at(q_star), k) > 0.4)
    beyond = q_star + 0.01 * np.sign(q_star)
    with pytest.raises(MechanismError, match=rf"a disc meets its own image at q = "
                                             rf"{q_star:.6g} ") as err:
        list(driver.advance(beyond))
    lengths = re.search(r"cell lengths \[([^,]+), ([^\]]+)\]", str(err.value)).groups()
    shrunk, grown = float(lengths[axis]), float(lengths[1 - axis])
    assert 2 * C < shrunk < 2 * C + driver.options["margin"]
    assert grown == pytest.approx(column_l2(shrunk), abs=1e-10)  # on the mechanism
    asd = ASDDriver()
    asd.reset(pk, Biaxial.on(pk))
    with pytest.raises(ASDError, match=rf"LP unbounded at q = {q_star:.6g}: releasing pair "
                                       rf"\(0, 2\)"):
        list(asd.advance(beyond))


def test_three_disc_cell_matches_its_closed_form_and_opens_its_column_at_q_star():
    """Rigid until the column contact through the edge carries nothing, at
    q* = 1.5 / 2.4 - 1 = -0.375 on unloading; no event on loading (the column only gains
    force). Beyond q* the mechanism shrinks L1 along the closed-form L2(L1) until disc 2
    would meet its own image (L1 -> 2 c = 1.6), the only contact this cell can close,
    which GQSM refuses (docs/gqsm.md); the ASD stops at the same q*."""
    pk = column_cell()
    assert np.array_equal(pk.lengths, [2.4, 2.8])
    assert column_l2(2.4) == pytest.approx(2.8, abs=1e-15)
    check_analytic_cell(pk, column_forces, (0.0, -0.2, -0.37), (0, 2, 0, -1),
                        1.5 / 2.4 - 1.0, axis=0)
    loaded = start(pk)
    assert list(loaded.advance(0.5)) == []  # loading: the column only gains force
    assert np.allclose(sorted(loaded.forces_at(0.5)), sorted(column_forces(0.5).values()),
                       rtol=0, atol=1e-12)


def test_the_same_cell_turned_a_quarter_opens_its_row_on_loading():
    """x and y exchanged: the row through the side edge loses its force as q grows, at
    q* = 2.4 / 1.5 - 1 = 0.6; unloading never opens anything."""
    pk = row_cell()
    check_analytic_cell(pk, row_forces, (0.0, 0.3, 0.59), (0, 2, -1, 0), 2.4 / 1.5 - 1.0,
                        axis=1)
    unloaded = start(pk)
    assert list(unloaded.advance(-0.9)) == []
    assert np.allclose(sorted(unloaded.forces_at(-0.9)), sorted(row_forces(-0.9).values()),
                       rtol=0, atol=1e-12)


# --------------------------------------------------------------------------------------
# an analytic loop: a column, two twin discs beside it, a disc between the twins

TA, TB, TC, TT = 0.6, 0.51, 0.3, 0.6  # radii: column discs 0 (a) and 2 (c), disc 1 (b),
H = TA + TC  # the twins 3 and 4 (t); the column's contact length h = a + c


def twin_pose(s: float) -> tuple[float, float]:
    """(x3, y3) of twin 3 touching disc 0 at (0, 0) and disc 2 at (0, s):
    y3 = ((a + t)^2 - (c + t)^2 + s^2) / (2 s), x3 = sqrt((a + t)^2 - y3^2)."""
    y3 = ((TA + TT) ** 2 - (TC + TT) ** 2 + s * s) / (2.0 * s)
    return float(np.sqrt((TA + TT) ** 2 - y3 * y3)), y3


def twin_family(s: float) -> tuple[np.ndarray, float]:
    """u and dx on the family where every contact but the column's inside one is closed,
    parametrised by s = y2 - y0: L2 = s + h (the edge contact), disc 1 half a period
    above twin 3 and half a cell beside the column, dx = sqrt((b + t)^2 - L2^2 / 4), and
    L1 = 2 x3 + 2 dx. Positions: 0 (0, 0), 1 (L1/2, y3 + L2/2), 2 (0, s), 3 (x3, y3),
    4 (L1 - x3, y3)."""
    x3, y3 = twin_pose(s)
    l2 = s + H
    dx = float(np.sqrt((TB + TT) ** 2 - l2 * l2 / 4.0))
    l1 = 2.0 * x3 + 2.0 * dx
    pos = [[0.0, 0.0], [l1 / 2.0, y3 + l2 / 2.0], [0.0, s], [x3, y3], [l1 - x3, y3]]
    return np.concatenate([np.ravel(pos), [l1, l2]]), dx


def twin_cell() -> Packing:
    """Disc 0 (radius a = 0.6) and disc 2 (c = 0.3) form a column on x = 0 that touches
    its own image through the top edge (L2 = 2 h); the twins 3 and 4 (t = 0.6) each touch
    both column discs, mirror images of each other about the column; disc 1 (b = 0.51)
    sits on the line x = L1/2 half a period above the twins and touches both and both
    their images above (four contacts). The twins face each other across x = L1/2 with
    a gap 2 (dx - t) = 0.099. Ten contacts, N' = 5: isostatic.
    See docs/gqsm.md, "An analytic loop"."""
    u, _ = twin_family(H)
    pos, lengths = geometry.split(u)
    return Packing([TA, TB, TC, TT, TT], pos, lengths, boundary="periodic")


COLUMN, EDGE, TWINS = (0, 2, 0, 0), (0, 2, 0, -1), (3, 4, 0, 0)
DISC1 = [(1, 3, 0, 0), (1, 3, 0, 1), (1, 4, 0, 0), (1, 4, 0, 1)]


def twin_v(s: float) -> float:
    """The vertical part of each twin-column contact, v = F1 / (cot_30 + cot_32), from the
    twin's balance (the two column contacts' vertical parts cancel, their horizontal
    parts carry F1 = p L2^0 = 2 h); cot_30 = x3 / y3, cot_32 = x3 / (s - y3)."""
    x3, y3 = twin_pose(s)
    return 2.0 * H / (x3 / y3 + x3 / (s - y3))


def twin_forces(s: float, q: float, dx: float, touching: bool) -> dict[tuple[int, ...], float]:
    """The closed-form forces at s (docs/gqsm.md), F2 = (p + q) L1^0: the twin-column
    contacts v (a + t) / y3 and v (c + t) / (s - y3); disc 1 passes the vertical load U1
    from the twins below it to those above, each of its four contacts
    f13 = U1 (b + t) / L2, cot_13 = 2 dx / L2. Column closed (``touching`` false): the
    horizontal parts of disc 1's contacts carry F1, so U1 = F1 / cot_13, the edge contact
    carries F2 - U1 and the inside one F2 - U1 - 2 v. Twins touching (the column open
    inside): the edge contact 2 v, U1 = F2 - 2 v, the twins' contact F1 - U1 cot_13."""
    x3, y3 = twin_pose(s)
    l2 = s + H
    f1, f2 = 2.0 * H, (1.0 + q) * twin_family(H)[0][-2]
    v = twin_v(s)
    cot13 = 2.0 * dx / l2
    out = {(0, 3, 0, 0): v * (TA + TT) / y3, (0, 4, -1, 0): v * (TA + TT) / y3,
           (2, 3, 0, 0): v * (TC + TT) / (s - y3), (2, 4, -1, 0): v * (TC + TT) / (s - y3)}
    if touching:
        u1 = f2 - 2.0 * v
        out |= {EDGE: 2.0 * v, TWINS: f1 - u1 * cot13}
    else:
        u1 = f1 / cot13
        out |= {EDGE: f2 - u1, COLUMN: f2 - u1 - 2.0 * v}
    return out | {r: u1 * (TB + TT) / l2 for r in DISC1}


def twin_closed_form() -> dict[str, float]:
    """q* = F2* / L1^0 - 1, where the column's inside contact carries nothing:
    F2* = F1 / cot_13 + 2 v at s = h. The twins touch when dx = t:
    L2** = 2 sqrt(b^2 + 2 b t), s** = L2** - h, L1** = 2 x3(s**) + 2 t. q**, where their
    contact carries nothing on reloading: F2** = F1 / cot_13** + 2 v(s**),
    cot_13** = 2 t / L2**. q_free, where disc 1's four contacts carry nothing on
    further unloading: F2 = 2 v(s**)."""
    u0, dx0 = twin_family(H)
    l1_0, l2s = u0[-2], 2.0 * np.sqrt(TB * TB + 2.0 * TB * TT)
    ss = l2s - H
    return {"l1_0": l1_0, "l2s": l2s, "ss": ss, "l1s": twin_family(ss)[0][-2],
            "q_star": (2.0 * H / (2.0 * dx0 / (2.0 * H)) + 2.0 * twin_v(H)) / l1_0 - 1.0,
            "q_star2": (2.0 * H / (2.0 * TT / l2s) + 2.0 * twin_v(ss)) / l1_0 - 1.0,
            "q_free": 2.0 * twin_v(ss) / l1_0 - 1.0}


def contact_rows(forces: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, shift) of the rows (i, j, n1, n2) of ``forces``."""
    r = np.array(sorted(forces))
    return r[:, 0], r[:, 1], r[:, 2:]


def check_twin_forces(driver, shift, s: float, q: float, dx: float, touching: bool,
                      tol: float) -> None:
    """The driver's network and forces at q are those of :func:`twin_forces`."""
    st = driver.state()
    rows = list(map(tuple, np.column_stack([st.i, st.j, shift]).tolist()))
    want = twin_forces(s, q, dx, touching)
    assert sorted(rows) == sorted(want)
    assert np.allclose(st.forces, [want[r] for r in rows], rtol=0, atol=tol)


def test_twin_cell_unloads_through_one_event_and_reloads_through_another_in_closed_form():
    """Rigid (nothing moves, forces affine in q, the closed form to 1e-12) until the
    column's inside contact carries nothing, at q* = -0.0767; then the column opens
    there, the twins close in on the line x = L1/2 while disc 1 is pushed up and down,
    and the two twins meet there (a contact between two discs, not with an image of
    itself), at L2** = 2 sqrt(b^2 + 2 b t): one move, lengths, positions and forces on
    the closed form to 1e-10. Reloading, the twins' contact carries nothing at
    q** = 0.0814 > q*, the column closes again, and the cell is back at its first
    state exactly (a hysteresis loop); then nothing happens up to q = 1."""
    cf = twin_closed_form()
    assert cf["q_star"] == pytest.approx(-0.0767361805, abs=1e-9)  # the figures in the docs
    assert cf["q_star2"] == pytest.approx(0.0814453315, abs=1e-9)
    pk = twin_cell()
    _, dx0 = twin_family(H)
    closed = contact_rows(twin_forces(H, 0.0, dx0, False))
    assert np.abs(geometry.gaps(pk.radii, pk.dofs, *closed)).max() <= 1e-15
    driver = start(pk)
    for q in (0.0, -0.03, -0.07):
        if q != 0:
            assert list(driver.advance(q)) == []
        assert np.abs(driver.u - pk.dofs).max() <= 1e-15
        check_twin_forces(driver, driver.ash, H, q, dx0, False, 1e-12)
        check_periodic_equilibrium(driver)
    rows = list(map(tuple, np.column_stack([driver.ai, driver.aj, driver.ash]).tolist()))
    k = rows.index(COLUMN)  # forces are affine in q on the network
    f_a, f_b = driver.forces_at(-0.03), driver.forces_at(-0.07)
    assert -0.03 - f_a[k] * (-0.04) / (f_b[k] - f_a[k]) == pytest.approx(cf["q_star"], abs=1e-12)
    assert np.all(np.delete(driver.forces_at(cf["q_star"]), k) > 0.2)

    events = list(driver.advance(-0.1))
    assert len(events) == 1
    ev = events[0]
    assert ev.q == pytest.approx(cf["q_star"], abs=1e-10)
    assert ev.lost.tolist() == [list(COLUMN)] and ev.gained.tolist() == [list(TWINS)]
    us, _ = twin_family(cf["ss"])
    assert np.abs(driver.u - us).max() <= 1e-10  # disc 0 pinned: no translation to remove
    assert np.allclose(ev.lengths, [cf["l1s"], cf["l2s"]], rtol=0, atol=1e-10)
    strains = Biaxial.on(pk).strains(ev.lengths)
    assert strains.eps22 == pytest.approx(1.0 - cf["l2s"] / (2.0 * H), abs=1e-10)
    assert strains.eps11 == pytest.approx(1.0 - cf["l1s"] / cf["l1_0"], abs=1e-10)
    assert strains.eps22 < -0.03 and strains.eps11 > 0.03  # the jump of the staircase
    check_twin_forces(driver, driver.ash, cf["ss"], -0.1, TT, True, 1e-10)
    check_periodic_equilibrium(driver, ev)
    pos, lengths = geometry.split(driver.u)
    i, j, sh = geometry.find_periodic_pairs(driver.radii, pos, lengths, 0.3)
    assert np.sort(geometry.gaps(driver.radii, driver.u, i, j, sh))[10] > 0.06  # no rival

    events = []
    for q in np.arange(-99, 1001) * 1e-3:
        events += list(driver.advance(q))
    assert len(events) == 1
    back = events[0]
    assert back.q == pytest.approx(cf["q_star2"], abs=1e-10)
    assert back.lost.tolist() == [list(TWINS)] and back.gained.tolist() == [list(COLUMN)]
    assert np.abs(driver.u - pk.dofs).max() <= 1e-10
    check_twin_forces(driver, driver.ash, H, 1.0, dx0, False, 1e-10)
    check_periodic_equilibrium(driver, back)


def test_unloading_the_twin_cell_further_changes_nothing_until_disc_1_is_freed():
    """Past q* the second network holds, forces on the closed form, down to q = -0.8;
    its next event (disc 1's four contacts at once, a degenerate one by the mirror
    symmetry, not followed here) is q_free = 2 v** / L1^0 - 1 = -0.826."""
    cf = twin_closed_form()
    assert -0.83 < cf["q_free"] < -0.8
    driver = start(twin_cell())
    events = [e for q in -np.arange(1, 81) * 1e-2 for e in driver.advance(q)]
    assert len(events) == 1 and events[0].q == pytest.approx(cf["q_star"], abs=1e-10)
    check_twin_forces(driver, driver.ash, cf["ss"], -0.8, TT, True, 1e-10)
    check_periodic_equilibrium(driver)
    free = twin_forces(cf["ss"], cf["q_free"], TT, True)
    assert all(free[r] == pytest.approx(0.0, abs=1e-12) for r in DISC1)
    assert min(free.values()) >= -1e-12 and free[TWINS] > 1.0


def test_the_asd_on_the_twin_cell_takes_the_same_first_event_on_frozen_geometry():
    """The ASD's first event is GQSM's (q*, the column's inside contact out, the twins'
    contact in); its move is the tangent of the family at s = h taken until the
    linearised twin gap closes: ds = 2 (dx0 - t) dx0 / h (d(2 dx)/ds = -h / dx0), the
    lengths L^0 + ds (dL1/ds, 1) with dL1/ds = 2 x3' - h / dx0, x3' = -y3 (1 - y3 / h) / x3;
    its forces those of :func:`twin_forces` with the twins touching on the frozen angles
    of s = h. Reloading pivots back at q* itself (the ASD retraces), not at q**."""
    from granular.drivers.asd import ASDDriver

    cf = twin_closed_form()
    pk = twin_cell()
    _, dx0 = twin_family(H)
    asd = ASDDriver()
    asd.reset(pk, Biaxial.on(pk))
    assert list(asd.advance(-0.07)) == []
    check_twin_forces(asd, asd.pair_shift[asd.active_rows], H, -0.07, dx0, False, 1e-12)
    events = list(asd.advance(-0.1))
    assert len(events) == 1
    ev = events[0]
    assert ev.q == pytest.approx(cf["q_star"], abs=1e-12)
    assert ev.lost.tolist() == [list(COLUMN)] and ev.gained.tolist() == [list(TWINS)]
    x3, y3 = twin_pose(H)
    ds = 2.0 * (dx0 - TT) * dx0 / H
    dl1 = 2.0 * (-y3 * (1.0 - y3 / H) / x3) - H / dx0
    assert np.allclose(ev.lengths, [cf["l1_0"] + ds * dl1, 2.0 * H + ds], rtol=0, atol=1e-12)
    for q in (-0.1, -0.3):
        list(asd.advance(q))
        check_twin_forces(asd, asd.pair_shift[asd.active_rows], H, q, dx0, True, 1e-12)
    back = [e for q in (-0.08, 0.2) for e in asd.advance(q)]
    assert len(back) == 1 and back[0].q == pytest.approx(cf["q_star"], abs=1e-12)
    assert back[0].lost.tolist() == [list(TWINS)] and back[0].gained.tolist() == [list(COLUMN)]
    assert np.abs(asd.u - pk.dofs).max() <= 1e-12
