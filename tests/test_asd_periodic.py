"""ASD on periodic samples: every state the HiGHS optimum of the frozen LP with N_c = 2N'
basis rows, one contact (i, j, n1, n2) lost and one gained per event, the first event
that of GQSM, unloading retracing loading, exact resume, translation invariance, and
rattlers placed clear of the network through the cell edges."""

from functools import cache

import numpy as np
import pytest
from test_asd import check_against_highs

from granular import geometry
from granular.drivers.asd import ASDDriver
from granular.drivers.gqsm import GQSMDriver
from granular.loading.biaxial import Biaxial
from granular.packing import Packing
from granular.prepare import prepare
from granular.tolerances import RATTLER_OVERLAP_TOL


@cache
def sample(n: int, seed: int) -> Packing:
    return prepare(n, seed=seed, boundary="periodic")


def start(packing: Packing, cls=ASDDriver, **options):
    driver = cls(**options)
    driver.reset(packing, Biaxial.on(packing))
    return driver


def ramp(driver, q_values, check=None) -> list:
    """The events up to each q in turn; ``check(driver, events of the step)`` after each
    step (at an event's own q the LP has two optimal vertices, the old and the new)."""
    events = []
    for q in q_values:
        step = list(driver.advance(q))
        events += step
        if check is not None:
            check(driver, step)
    return events


UP = np.arange(1, 201) * 1e-3


def check_state(driver: ASDDriver, step=()) -> None:
    """HiGHS's optimum of the LP, N_c = 2N' basis rows (one disc pinned), rattlers clear
    of everything at the minimum image unless jammed, (1, 4) event rows."""
    check_against_highs(driver, driver.q)
    n_prime = int((~driver.rattler).sum())
    assert len(driver.basis.rows) == len(driver.dofs) == 2 * n_prime
    u = driver.u
    pos, lengths = geometry.split(u)
    i, j, s = geometry.find_periodic_pairs(driver.radii, pos, lengths, 0.0)
    mine = driver.rattler[i] | driver.rattler[j]
    if driver.jammed == 0:
        assert geometry.gaps(driver.radii, u, i[mine], j[mine], s[mine]).min(
            initial=0.0) >= -RATTLER_OVERLAP_TOL
    for event in step:
        assert event.lost.shape == (1, 4) and event.gained.shape == (1, 4)


@pytest.mark.parametrize("n, seed", [(64, 0), (128, 2)])
def test_every_state_on_a_periodic_sample_is_the_lp_optimum(n, seed):
    driver = start(sample(n, seed))
    check_state(driver)
    events = ramp(driver, UP, check_state)
    assert len(events) >= 2
    lp = driver.problem
    for ev in events:  # the rows name LP rows with their images
        for i, j, n1, n2 in (*ev.lost.tolist(), *ev.gained.tolist()):
            hit = (lp.i == i) & (lp.j == j) & np.all(driver.pair_shift == (n1, n2), axis=1)
            assert hit.sum() == 1


def test_the_first_event_is_that_of_gqsm():
    """At the reference both drivers hold the same network and forces, so the first
    force to vanish, its q and its contact (image included) are the same."""
    pk = sample(64, 0)
    asd = ramp(start(pk), UP)[0]
    gqsm = ramp(start(pk, GQSMDriver), UP)[0]
    assert asd.q == pytest.approx(gqsm.q, rel=1e-9)
    assert asd.lost.tolist()[0] in gqsm.lost.tolist()


@pytest.mark.parametrize("n, seed", [(64, 0), (128, 2)])
def test_unloading_comes_back_to_the_reference(n, seed):
    """Back at q = 0 the network is at u0 with its first basis. Where no event is
    degenerate (64, 0), unloading retraces loading pivot by pivot; (128, 2) has a
    degenerate vertex at q = 0.0711 (several forces vanishing together), which loading
    and unloading cross by different pivots."""
    driver = start(sample(n, seed))
    ref = np.sort(driver.basis.rows)
    up = ramp(driver, UP)
    down = ramp(driver, UP[::-1][1:].tolist() + [0.0])
    assert np.abs(driver.du).max() <= 1e-12
    assert np.array_equal(np.sort(driver.basis.rows), ref)
    if not any(e.diagnostics["degenerate"] for e in (*up, *down)):
        assert len(up) == len(down) >= 2
        for a, b in zip(up, down[::-1], strict=True):
            assert a.q == pytest.approx(b.q, abs=1e-12)
            assert np.array_equal(a.lost, b.gained) and np.array_equal(a.gained, b.lost)
    else:
        assert (n, seed) == (128, 2)


def test_resume_is_exact():
    pk = sample(128, 2)
    first = start(pk)
    ramp(first, UP[:100])
    saved = first.checkpoint()
    rest = ramp(first, UP[100:])
    again = start(pk)
    again.restore(saved)
    assert [(e.q, e.lost.tolist()) for e in ramp(again, UP[100:])] == \
        [(e.q, e.lost.tolist()) for e in rest]
    assert np.array_equal(again.u, first.u)


def test_translating_the_sample_gives_the_same_events():
    pk = sample(64, 0)
    c = np.array([0.41 * pk.lengths[0], 0.77 * pk.lengths[1]])
    moved = Packing(pk.radii, pk.positions + c, pk.lengths, boundary="periodic")
    m = np.rint((pk.positions + c - moved.positions) / pk.lengths).astype(np.int64)
    a, b = ramp(start(pk), UP), ramp(start(moved), UP)
    assert len(a) == len(b) >= 2
    for x, y in zip(a, b, strict=True):
        assert y.q == pytest.approx(x.q, abs=1e-9)
        assert y.lengths == pytest.approx(x.lengths, abs=1e-9)
        for rows_x, rows_y in ((x.lost, y.lost), (x.gained, y.gained)):
            want = rows_x.copy()
            want[:, 2:] += m[want[:, 1]] - m[want[:, 0]]
            assert np.array_equal(rows_y, want)


def test_a_cell_in_which_a_disc_meets_its_own_image_is_refused():
    """L1 = 1.05: above the diameter (a valid packing) but within the ASD's pair cutoff
    (0.1 d) of it: a disc would be its own neighbour, refused before any work."""
    from granular.errors import InputError

    pk = Packing([0.5, 0.5], [[0.3, 0.5], [0.3, 1.7]], [1.05, 2.4], boundary="periodic")
    driver = ASDDriver()
    with pytest.raises(InputError, match=r"asd: a disc meets its own image within the "
                                         r"cutoff \(periodic cell lengths \[1.05, 2.4\]\)"):
        driver.reset(pk, Biaxial.on(pk))


def test_a_disc_row_spanning_the_cell_is_refused():
    """The row of tests/test_gqsm_periodic.py: three rattlers that hold L1 between them."""
    from test_gqsm_periodic import spanning_row

    from granular.errors import InputError

    pk = spanning_row()
    with pytest.raises(InputError, match=r"asd: discs \[0, 1, 2\] form a chain of contacts"):
        ASDDriver().reset(pk, Biaxial.on(pk))
