"""Rattler pushes: the exact nearest free point, and the Taichi sweeps against numpy.

The numpy reference (:func:`nearest_free_point`, :func:`reference_sweeps`) is
checked against brute-force searches; the kernel (:class:`Pusher`) against the
reference, candidate rules and all, on random cages of network discs and walls.
"""

import numpy as np
import pytest

from granular import geometry
from granular.drivers.obstacles import (
    DETOUR,
    OVERLAPS_LEFT,
    Pusher,
    exact_push,
    joint_clear,
    joint_push,
    moves_pass_through,
    nearest_free_point,
    nearest_reachable_point,
    passes_through,
    push_rattlers,
    reference_sweeps,
    trapped_cluster,
)
from granular.errors import InputError
from granular.tolerances import RATTLER_OVERLAP_TOL


def _free_mask(pts, r, centres, radii, lengths, slack=0.0):
    """Points where a disc of radius r overlaps no disc by more than ``slack`` and is inside."""
    d = np.hypot(pts[:, None, 0] - centres[None, :, 0], pts[:, None, 1] - centres[None, :, 1])
    ok = np.all(d >= radii[None, :] + r - slack, axis=1) if len(radii) else np.ones(len(pts), bool)
    return ok & np.all((pts >= r - slack) & (pts <= np.asarray(lengths) - r + slack), axis=1)


def _reachable_mask(p, pts, r, centres, radii, slack=0.0):
    """Points a straight move from p reaches without going deeper into a disc than at p
    (the segment's closest approach to each centre, by projection), with ``slack``
    (moves away from a centre, closest at p, are always allowed)."""
    s = pts - p
    ss = np.maximum(np.einsum("ij,ij->i", s, s), 1e-300)
    ok = np.ones(len(pts), bool)
    for c, rad in zip(centres, radii, strict=True):
        t = np.clip((s @ (c - p)) / ss, 0.0, 1.0)
        closest = np.hypot(p[0] + t * s[:, 0] - c[0], p[1] + t * s[:, 1] - c[1])
        ok &= (t == 0.0) | (closest >= min(np.hypot(*(p - c)), rad + r) - slack)
    return ok


def _cage(seed):
    """A disc of radius r at p among 2-7 discs around it, some overlapping it, in a small box."""
    rng = np.random.default_rng(seed)
    lengths = rng.uniform(1.5, 3.0, 2)
    r = rng.uniform(0.15, 0.35)
    p = rng.uniform(0.2, 1.0, 2) * lengths if rng.random() < 0.8 else np.array([r * 0.7, 0.9])
    m = rng.integers(2, 8)
    ang = rng.uniform(0, 2 * np.pi, m)
    radii = rng.uniform(0.2, 0.5, m)
    dist = (radii + r) * rng.uniform(0.6, 1.3, m)
    centres = p + dist[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    return p, r, centres, radii, lengths


@pytest.mark.parametrize("seed", range(40))
def test_nearest_free_point_is_free_and_nearest(seed):
    p, r, centres, radii, lengths = _cage(seed)
    q = nearest_free_point(p, r, centres, radii, lengths)
    # brute force: every free point of a polar grid around p and of a grid over the box
    rad = np.concatenate([np.linspace(0, 1.5, 601)[1:] ** 2])
    ang = np.linspace(0, 2 * np.pi, 1440, endpoint=False)
    polar = p + (rad[:, None, None] * np.stack([np.cos(ang), np.sin(ang)], -1)).reshape(-1, 2)
    gx, gy = np.meshgrid(np.linspace(0, lengths[0], 301), np.linspace(0, lengths[1], 301))
    pts = np.concatenate([p[None], polar, np.stack([gx.ravel(), gy.ravel()], 1)])
    free = pts[_free_mask(pts, r, centres, radii, lengths, slack=-1e-9)]
    if q is None:
        assert len(free) == 0
        return
    assert _free_mask(q[None], r, centres, radii, lengths, slack=1e-14)[0]
    move = np.hypot(*(q - p))
    best = np.hypot(free[:, 0] - p[0], free[:, 1] - p[1]).min() if len(free) else np.inf
    assert move <= best + 1e-12  # nothing sampled is nearer
    # and the optimum is attained by the sampling up to its resolution (2.5 mm at 1.5)
    assert best - move < 0.01


@pytest.mark.parametrize("seed", range(40))
def test_nearest_reachable_point_is_free_reachable_and_nearest(seed):
    p, r, centres, radii, lengths = _cage(seed)
    q = nearest_reachable_point(p, r, centres, radii, lengths)
    rad = np.linspace(0, 1.5, 601)[1:] ** 2
    ang = np.linspace(0, 2 * np.pi, 1440, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], -1)
    pts = p + (rad[:, None, None] * ring).reshape(-1, 2)
    if q is not None:  # and finer around q: the region reached near it may be a thin wedge
        local = q + (np.linspace(1e-4, 1e-2, 25)[:, None, None] * ring).reshape(-1, 2)
        pts = np.concatenate([pts, local])
    ok = _free_mask(pts, r, centres, radii, lengths, slack=-1e-9)
    ok[ok] = _reachable_mask(p, pts[ok], r, centres, radii, slack=-1e-9)
    good = pts[ok]
    nearest = nearest_free_point(p, r, centres, radii, lengths)
    if nearest is not None and not passes_through(p, nearest, centres, radii, r):
        assert np.array_equal(q, nearest)  # the reachable nearest free point is the answer
    if q is None:
        assert len(good) == 0
        return
    assert _free_mask(q[None], r, centres, radii, lengths, slack=1e-14)[0]
    assert _reachable_mask(p, q[None], r, centres, radii, slack=1e-12)[0]
    move = np.hypot(*(q - p))
    best = np.hypot(good[:, 0] - p[0], good[:, 1] - p[1]).min() if len(good) else np.inf
    assert move <= best + 1e-12
    assert best - move < 0.01


def test_a_rattler_closing_a_narrow_gate_does_not_jump_through_it():
    """Rattler 0 (radius 1/2) just below the gate of network discs 1, 2 (radius 1/2, the
    gate 2e-4 narrower than the rattler), disc 3 touching it from below. Its nearest
    free point is above the gate, behind the gate discs: it is trapped, not moved there."""
    delta, y0 = 1e-4, 0.005
    pos = np.array([[5.0, 5.0 - y0], [4.0 + delta, 5.0], [6.0 - delta, 5.0],
                    [5.0, 4.0 - y0]])
    radii = np.full(4, 0.5)
    u = np.concatenate([pos.ravel(), [10.0, 10.0]])
    rattler = np.array([True, False, False, False])
    ri, rj = np.zeros(7, int), np.array([1, 2, 3, -1, -2, -3, -4])
    p = nearest_free_point(pos[0], 0.5, pos[1:], radii[1:], u[-2:])
    assert p[1] > 5.0 and np.hypot(*(p - pos[0])) < 0.1 * 0.5  # beyond the gate, in reach
    assert passes_through(pos[0], p, pos[1:], radii[1:], 0.5)
    assert nearest_reachable_point(pos[0], 0.5, pos[1:], radii[1:], u[-2:]) is None
    assert reference_sweeps(radii, u, rattler, ri, rj)[1] == 0
    assert Pusher(radii, rattler, ri, rj).push(u)[1] == 0
    # without disc 3 the rattler leaves the gate downwards, the way it came
    got, trapped = Pusher(radii, rattler, ri[[0, 1, 3, 4, 5, 6]],
                          rj[[0, 1, 3, 4, 5, 6]]).push(u)
    assert trapped == -1 and got[1] < 5.0 - np.sqrt(2 * delta - delta**2) + 1e-12


def _passes_alone(p, p_new, centres, radii, r):
    """One move's test, written out with scalars: the formula of ``passes_through``."""
    sx, sy = float(p_new[0] - p[0]), float(p_new[1] - p[1])
    ss = sx * sx + sy * sy
    if not ss > 0 or len(radii) == 0:
        return False
    cx, cy = centres[:, 0], centres[:, 1]
    t = np.clip(((cx - p[0]) * sx + (cy - p[1]) * sy) / ss, 0.0, 1.0)
    depth = radii + r - np.hypot(p[0] + t * sx - cx, p[1] + t * sy - cy)
    start = radii + r - np.hypot(p[0] - cx, p[1] - cy)
    return bool(np.any(depth > np.maximum(start, 0.0) + RATTLER_OVERLAP_TOL))


@pytest.mark.parametrize("seed", range(4))
def test_many_moves_pass_through_as_each_move_alone(seed):
    """The detour search tests all its candidate moves at once: each answer is that of
    the move alone, also for moves that graze a disc within the tolerance, moves of
    length 0 and no discs at all."""
    rng = np.random.default_rng(seed)
    p = rng.random(2) * 2.0
    centres, radii = rng.random((8, 2)) * 2.0, 0.2 + 0.3 * rng.random(8)
    ends = np.concatenate([p + rng.normal(size=(200, 2)), p[None], p[None] + 1e-300])
    # grazing: end points whose closest approach to disc 0 sits at the tolerance
    e = (centres[0] - p) / np.hypot(*(centres[0] - p))
    side = np.array([-e[1], e[0]])
    for gap in (-2 * RATTLER_OVERLAP_TOL, 0.0, 2 * RATTLER_OVERLAP_TOL):
        foot = centres[0] + side * (radii[0] + 0.25 - gap)
        ends = np.concatenate([ends, [foot + (foot - p)]])
    want = [_passes_alone(p, end, centres, radii, 0.25) for end in ends]
    got = moves_pass_through(p, ends, centres, radii, 0.25)
    assert got.tolist() == want and 0 < sum(want) < len(want)
    assert [passes_through(p, end, centres, radii, 0.25) for end in ends] == want
    assert not moves_pass_through(p, ends, centres[:0], radii[:0], 0.25).any()


# The pushes that failed on sample N = 1936 seed 12 at q = 0.0474 (the paper preset), cut
# to the discs within 1.5 of rattler 11 (x, y, R, rattler; shifted so that 11 is at
# (5, 5)) and the pairs of a rattler among them. Discs 0 and 2 make a gate 2.3e-4
# narrower than disc 11; its nearest network-only free point lies beyond it, on
# rattler 3.
_S12_DISCS = np.array([
    (5.838856976570852, 5.286142680137566, 0.4730109232858334, 0),
    (3.617247729135366, 5.238002640766269, 0.29586636368948704, 0),
    (4.176743586815153, 4.74857629217381, 0.44748669203664926, 0),
    (5.189712866632409, 5.667327232239784, 0.27977314362771966, 1),
    (5.437433178660244, 3.598098797443864, 0.4481119470693855, 0),
    (5.7244209241289985, 6.21554226711019, 0.4634073605827363, 0),
    (4.917008764403044, 6.228815120937255, 0.3441138863959705, 0),
    (4.167569658607041, 3.9964229258431265, 0.2858533181888734, 0),
    (4.270280988563915, 5.689440362071323, 0.4980155255969307, 0),
    (6.299414590048857, 4.645729425826489, 0.3152954282563659, 0),
    (4.829527259675019, 4.198390137800881, 0.40622949500450667, 0),
    (5.0, 5.0, 0.4133065483566849, 1),
    (5.607575948119239, 4.436586657379705, 0.40746414730151426, 0),
])
_S12_PAIRS = ([0, 0, 2, 3, 3, 3, 3, 8, 10, 11], [3, 11, 11, 5, 6, 8, 11, 11, 11, 12])


def test_the_seed_12_rattler_is_trapped_in_its_gate_not_pushed_through_it():
    pos, radii, rattler = _S12_DISCS[:, :2], _S12_DISCS[:, 2], _S12_DISCS[:, 3] == 1
    u = np.concatenate([pos.ravel(), [10.0, 10.0]])
    ri, rj = (np.array(a) for a in _S12_PAIRS)
    net = np.array([0, 2, 8, 10, 12])  # the network neighbours of rattler 11
    gate = np.hypot(*(pos[0] - pos[2])) - radii[0] - radii[2]
    assert 2 * radii[11] - gate == pytest.approx(2.3e-4, abs=0.1e-4)
    p = nearest_free_point(pos[11], radii[11], pos[net], radii[net], u[-2:])
    assert np.hypot(*(p - pos[11])) < 0.1 * radii[11]  # within reach, but through the gate
    assert passes_through(pos[11], p, pos[net], radii[net], radii[11])
    assert np.hypot(*(p - pos[3])) < radii[3] + radii[11]  # and onto rattler 3
    pusher = Pusher(radii, rattler, ri, rj)
    assert pusher._sweeps.push(u)[1] == DETOUR
    got, trapped = pusher.push(u)
    ref, status = reference_sweeps(radii, u, rattler, ri, rj)
    assert trapped == status == 11 and np.array_equal(got, ref)
    _assert_trapped(radii, got, rattler, ri, rj, 11, 0.1)


def test_a_rattler_at_its_jam_point_is_trapped_by_kernel_and_reference_alike():
    """A push of an N = 1024 run (q < 0.06): rattler 0 within 1e-12 of three network
    discs (overlapping disc 1 by 5e-13). Its nearest free point, as enumerated, is 1.4
    away; the crossings of the nearly concurrent exclusion circles nearer to it fail
    the free test by round-off. The reachable search (only for detours) finds a point
    1e-12 away that passes it: it must not run here, or reference and kernel part."""
    discs = np.array([
        (5.0, 5.0, 0.43561223211580835),
        (5.440292805392216, 5.705290836484917, 0.3958280354383913),
        (6.030297798551068, 5.039411243656417, 0.49383567861194133),
        (4.241024650179382, 5.355842775528782, 0.3746223404726232),
        (4.259956933739381, 4.55194413012206, 0.4294992072100393),
        (5.531815869722268, 4.434149276272754, 0.29027291241995656),
        (4.7278780961360365, 5.873836073402003, 0.33625270795814355),
        (4.947534562477805, 4.241135791888933, 0.32506345994013963),
    ])
    pos, radii = discs[:, :2], discs[:, 2]
    u = np.concatenate([pos.ravel(), [10.0, 10.0]])
    rattler = np.arange(8) == 0
    ri, rj = np.zeros(7, int), np.arange(1, 8)
    h = geometry.gaps(radii, u, ri, rj)
    assert np.sum(np.abs(h) < 2e-12) == 3 and h.min() < -RATTLER_OVERLAP_TOL
    p = nearest_free_point(pos[0], radii[0], pos[1:], radii[1:], u[-2:])
    assert np.hypot(*(p - pos[0])) > 0.1 * radii[0]
    assert reference_sweeps(radii, u, rattler, ri, rj)[1] == 0
    assert Pusher(radii, rattler, ri, rj).push(u)[1] == 0


def _scene(seed):
    """Rattlers (some in chains) in a jittered lattice of network discs, the walls near.

    Returns radii, u, rattler, the pairs within 0.3 that involve a rattler, max_jump,
    sweeps (few sweeps leave chains to the joint push).
    """
    rng = np.random.default_rng(seed)
    m = int(rng.integers(3, 6))
    n = m * m
    radii = rng.uniform(0.3, 0.5, n)
    sites = np.stack(np.meshgrid(np.arange(m), np.arange(m)), -1).reshape(-1, 2)
    pos = sites + 0.55 + rng.uniform(-0.1, 0.1, (n, 2)) * rng.uniform(0, 1.5)
    rattler = rng.random(n) < rng.uniform(0.1, 0.6)
    radii[rattler] = rng.uniform(0.15, 0.45, rattler.sum())
    pos[rattler] += rng.uniform(-0.25, 0.25, (rattler.sum(), 2))
    lengths = np.full(2, m + 0.1) * rng.uniform(0.95, 1.02)
    u = np.concatenate([pos.ravel(), lengths])
    pi, pj = np.triu_indices(n, 1)
    pieces_i, pieces_j = [pi], [pj]
    for w in (1, 2, 3, 4):
        pieces_i.append(np.arange(n))
        pieces_j.append(np.full(n, -w))
    i, j = np.concatenate(pieces_i), np.concatenate(pieces_j)
    keep = geometry.gaps(radii, u, i, j) < 0.3
    keep &= rattler[i] | ((j >= 0) & rattler[np.maximum(j, 0)])
    i, j = i[keep], j[keep]
    order = np.lexsort((j, i))
    return (radii, u, rattler, i[order], j[order], float(rng.choice([0.1, 0.3, 1.0, 3.0])),
            int(rng.choice([1, 2, 8])))


def test_kernel_sweeps_match_the_numpy_reference():
    outcomes = {"clear": 0, "moved": 0, "trapped": 0, "joint": 0}
    detours = 0
    worst = 0.0
    for seed in range(300):
        radii, u, rattler, ri, rj, jump, sweeps = _scene(seed)
        pusher = Pusher(radii, rattler, ri, rj, max_jump=jump, sweeps=sweeps)
        rng = np.random.default_rng(1000 + seed)
        for trial in range(2):  # one Pusher, several configurations
            v = u.copy()
            if trial:
                v[:-2] += rng.uniform(-0.03, 0.03, len(v) - 2) * ~np.repeat(rattler, 2)
            ref, status = reference_sweeps(radii, v, rattler, ri, rj, jump, sweeps)
            if status == OVERLAPS_LEFT:
                ref, status = joint_clear(radii, ref, rattler, ri, rj, jump)
                outcomes["joint"] += 1
            got, trapped = pusher.push(v)
            detours += pusher._sweeps.push(v)[1] == DETOUR  # the kernel handed it over
            assert trapped == status, seed
            worst = max(worst, float(np.abs(got - ref).max()))
            assert np.array_equal(got[:-2][~np.repeat(rattler, 2)], v[:-2][~np.repeat(rattler, 2)])
            assert np.array_equal(got[-2:], v[-2:])
            if trapped < 0:
                moved = not np.array_equal(got, v)
                outcomes["moved" if moved else "clear"] += 1
                assert geometry.gaps(radii, got, ri, rj).min(initial=0.0) >= -RATTLER_OVERLAP_TOL
            else:
                outcomes["trapped"] += 1
                assert rattler[trapped]
                _assert_trapped(radii, got, rattler, ri, rj, trapped, jump)
    assert worst <= 1e-14
    assert min(outcomes.values()) >= 5, outcomes  # every path was exercised
    assert detours >= 1


def _assert_trapped(radii, u, rattler, ri, rj, d, jump):
    """No point within jump R_d of rattler d that a straight push reaches is clear of
    the network bodies and walls."""
    pos, lengths = geometry.split(u)
    rows = (ri == d) | (rj == d)
    other = np.where(ri[rows] == d, rj[rows], ri[rows])
    other = other[(other >= 0)]
    other = other[~rattler[other]]
    reach = jump * radii[d]
    rad = np.linspace(0, reach, 200)
    ang = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    pts = pos[d] + (rad[:, None, None] * np.stack([np.cos(ang), np.sin(ang)], -1)).reshape(-1, 2)
    ok = _free_mask(pts, radii[d], pos[other], radii[other], lengths, slack=-1e-12)
    ok[ok] = _reachable_mask(pos[d], pts[ok], radii[d], pos[other], radii[other], slack=-1e-12)
    assert not ok.any()


def test_push_rattlers_is_the_one_off_pusher():
    radii, u, rattler, ri, rj, jump, _ = _scene(7)
    a = push_rattlers(radii, u, rattler, ri, rj, max_jump=jump)
    b = Pusher(radii, rattler, ri, rj, max_jump=jump).push(u)
    assert a[1] == b[1] and np.array_equal(a[0], b[0])
    assert push_rattlers(radii, u, rattler, ri[:0], rj[:0])[1] == -1


def test_pusher_rejects_mismatched_input():
    radii, u, rattler, ri, rj, _, _ = _scene(3)
    with pytest.raises(InputError, match="pair indices"):
        Pusher(radii, rattler, ri, rj[:-1])
    with pytest.raises(InputError, match="u has"):
        Pusher(radii, rattler, ri, rj).push(u[:-1])


def _straight_chain(k, overlap, height=10.0):
    """k rattlers of radius 1/2 in a straight row between two network discs of radius 1/2,
    all touching (gap 0) except the last rattler and the right network disc (gap -overlap);
    the box is 10 wide and ``height`` high, the row at mid-height (height 1: the walls
    touch every disc). Returns radii, u, rattler, the pairs of a rattler (discs, walls)."""
    n = k + 2
    radii = np.full(n, 0.5)
    x = 1.0 + np.arange(n, dtype=float)
    x[-1] -= overlap
    pos = np.stack([x, np.full(n, height / 2)], 1)
    u = np.concatenate([pos.ravel(), [10.0, height]])
    rattler = np.zeros(n, bool)
    rattler[1:-1] = True
    i, j = np.triu_indices(n, 1)
    keep = rattler[i] | rattler[j]
    i = np.concatenate([i[keep], np.repeat(np.arange(1, n - 1), 4)])
    j = np.concatenate([j[keep], np.tile([-1, -2, -3, -4], k)])
    return radii, u, rattler, i, j


@pytest.mark.parametrize("k", [2, 3])
def test_a_straight_chain_buckles_where_the_linear_program_sees_no_move(k):
    delta = 1e-10
    radii, u, rattler, ri, rj = _straight_chain(k, delta)
    assert joint_push(radii, u, rattler, ri, rj)[1] >= 0  # no first-order clearing move
    # a Pusher that stops at the linear programs reports the chain trapped
    assert rattler[Pusher(radii, rattler, ri, rj, sweeps=0).push(u, exact=False)[1]]
    v = exact_push(radii, u, rattler, ri, rj, max_jump=0.1)
    assert v is not None
    assert geometry.gaps(radii, v, ri, rj).min() >= -RATTLER_OVERLAP_TOL
    d = (v - u)[:-2].reshape(-1, 2)
    assert np.array_equal(d[~rattler], np.zeros((2, 2))) and np.array_equal(v[-2:], u[-2:])
    # least move: sideways y with links shortening by (y_a - y_b)^2 / (2 l), l = 1, summing
    # to delta: min |y|^2 = 2 l delta / lambda_max of the path Laplacian (tridiag -1 2 -1),
    # lambda_max = 2 + 2 cos(pi / (k + 1)): 2 delta / 3 for k = 2
    lam = 2.0 + 2.0 * np.cos(np.pi / (k + 1))
    assert np.sum(d**2) == pytest.approx(2.0 * delta / lam, rel=0.02)
    assert np.abs(d[:, 1]).max() == pytest.approx(np.sqrt(delta), rel=1.0)  # ~ sqrt(delta R)
    assert np.abs(d[:, 0]).max() < 10 * delta  # the axial moves are first order in delta
    ys = d[rattler, 1]
    assert np.all(ys[1:] * ys[:-1] < 0)  # the optimum is the zigzag
    # and the Pusher gets there (no sweeps: the LP, then the exact push)
    got, trapped = Pusher(radii, rattler, ri, rj, sweeps=0).push(u)
    assert trapped == -1 and np.allclose(got, v, rtol=0, atol=1e-12)
    # a clearing move longer than max_jump R is refused
    assert exact_push(radii, u, rattler, ri, rj, max_jump=1e-6) is None


def test_a_straight_chain_between_walls_is_trapped():
    radii, u, rattler, ri, rj = _straight_chain(2, 1e-10, height=1.0)
    assert exact_push(radii, u, rattler, ri, rj) is None
    for sweeps in (0, 8):
        got, trapped = Pusher(radii, rattler, ri, rj, sweeps=sweeps).push(u)
        assert rattler[trapped]


def test_a_caged_rattler_is_trapped():
    """A rattler of radius 1/2 in a cage of three network discs of radius 1/2 at
    distance 0.999 (120 degrees apart): no free point anywhere near."""
    ang = np.array([0.0, 2.0, 4.0]) * np.pi / 3
    pos = np.vstack([[[5.0, 5.0]], 5.0 + 0.999 * np.stack([np.cos(ang), np.sin(ang)], 1)])
    radii = np.full(4, 0.5)
    u = np.concatenate([pos.ravel(), [10.0, 10.0]])
    rattler = np.array([True, False, False, False])
    ri, rj = np.array([0, 0, 0, 0, 0, 0, 0]), np.array([1, 2, 3, -1, -2, -3, -4])
    assert exact_push(radii, u, rattler, ri, rj) is None
    assert Pusher(radii, rattler, ri, rj).push(u)[1] == 0
    assert joint_clear(radii, u, rattler, ri, rj)[1] == 0


def test_a_jammed_pair_of_rattlers_is_trapped():
    """Rattlers a, b (radius 1/2) overlapping by 1e-10 on the x axis, each wedged by two
    touching network discs at 50 degrees either side of the line away from the other:
    5 = 2k + 1 contacts, no move clears them at any order."""
    a, b = np.array([5.0, 5.0]), np.array([6.0 - 1e-10, 5.0])
    ang = np.radians([130.0, 230.0])
    back = np.stack([np.cos(ang), np.sin(ang)], 1)
    pos = np.vstack([a, b, a + back, b - back])
    radii = np.full(6, 0.5)
    u = np.concatenate([pos.ravel(), [12.0, 10.0]])
    rattler = np.array([True, True, False, False, False, False])
    ri = np.array([0, 0, 0, 1, 1])
    rj = np.array([1, 2, 3, 4, 5])
    assert exact_push(radii, u, rattler, ri, rj) is None
    for sweeps in (0, 8):
        assert rattler[Pusher(radii, rattler, ri, rj, sweeps=sweeps).push(u)[1]]
    discs, rows = trapped_cluster(radii, u, rattler, ri, rj, 0, 1e-9)
    assert discs.tolist() == [0, 1] and len(rows) == 5


def test_an_unjammed_deeper_overlap_is_not_blamed_for_a_jammed_cluster():
    """Two separate clusters: a straight chain (overlap 1e-10, clears by buckling) and
    the jammed pair of the previous test (overlap 1e-11): the pair is named trapped."""
    rc, uc, fc, ic, jc = _straight_chain(2, 1e-10)
    a, b = np.array([5.0, 8.0]), np.array([6.0 - 1e-11, 8.0])
    ang = np.radians([130.0, 230.0])
    back = np.stack([np.cos(ang), np.sin(ang)], 1)
    extra = np.vstack([a, b, a + back, b - back])
    n = len(rc)
    radii = np.concatenate([rc, np.full(6, 0.5)])
    u = np.concatenate([uc[:-2], extra.ravel(), uc[-2:]])
    rattler = np.concatenate([fc, [True, True, False, False, False, False]])
    ri = np.concatenate([ic, n + np.array([0, 0, 0, 1, 1])])
    rj = np.concatenate([jc, n + np.array([1, 2, 3, 4, 5])])
    assert joint_push(radii, u, rattler, ri, rj)[1] in (1, 2)  # the LP blames the chain
    assert joint_clear(radii, u, rattler, ri, rj)[1] in (n, n + 1)


@pytest.mark.parametrize("seed", range(6))
def test_least_l1_move_solves_the_program_of_linprog(seed):
    """The joint pushes' program min sum |d| subject to a d >= -b: HiGHS called directly
    gives scipy linprog's optimum (same objective, every row satisfied) and None exactly
    where linprog finds no solution."""
    import scipy.sparse as sp
    from scipy.optimize import linprog

    from granular.drivers.obstacles import least_l1_move

    rng = np.random.default_rng(seed)
    m, n = 12, 8
    dense = rng.normal(size=(m, n)) * (rng.random((m, n)) < 0.4)
    a = sp.csc_matrix(dense)
    b = rng.normal(size=m) * (0.05 if seed % 2 else 1.0)
    d = least_l1_move(a, b)
    ref = linprog(np.ones(2 * n), A_ub=sp.hstack([-a, a]).tocsr(), b_ub=b, bounds=(0, None),
                  method="highs")
    if ref.status != 0:
        assert d is None
        return
    assert d is not None
    assert np.abs(d).sum() == pytest.approx(ref.fun, rel=1e-9, abs=1e-12)
    assert np.min(dense @ d + b) >= -1e-9


@pytest.mark.parametrize("seed", range(6))
def test_highs_lp_solves_the_program_of_linprog(seed):
    """A jammed rattler's max-min program (maximise s with s <= h_k + n_k . d, a box on d,
    s free): HiGHS called directly gives linprog's optimum, every row satisfied, and
    None exactly where linprog finds no optimum (seed 5: an empty box)."""
    import scipy.sparse as sp
    from scipy.optimize import linprog

    from granular.drivers.obstacles import highs_lp

    rng = np.random.default_rng(seed)
    k = 3 + seed
    n = rng.normal(size=(k, 2))
    n /= np.hypot(n[:, 0], n[:, 1])[:, None]
    a = np.column_stack([-n, np.ones(k)])
    h = rng.normal(size=k) * 1e-3
    step = 0.25 if seed < 5 else -0.25
    lower, upper = np.array([-step, -step, -np.inf]), np.array([step, step, np.inf])
    cost = np.array([0.0, 0.0, -1.0])
    x = highs_lp(cost, sp.csc_matrix(a), h, lower, upper)
    ref = linprog(cost, A_ub=a, b_ub=h, bounds=[(-step, step), (-step, step), (None, None)],
                  method="highs")
    if ref.status != 0:
        assert x is None
        return
    assert x is not None
    assert x[2] == pytest.approx(-ref.fun, rel=1e-9, abs=1e-15)
    assert np.max(a @ x - h) <= 1e-12 and np.max(np.abs(x[:2])) <= step


def test_least_l1_move_leaves_the_other_highs_models_working():
    """HiGHS's thread pool is shared by every model of a process: the joint pushes' model
    must ask for the one thread that the rigid stage's warm-started model asks for, or
    whichever runs second fails (it did: "linear program failed: Not Set")."""
    import scipy.sparse as sp

    from granular.drivers.obstacles import least_l1_move
    from granular.rigid import LPSolver

    a = sp.csc_matrix(np.array([[1.0, 0.0], [0.0, 1.0]]))
    assert least_l1_move(a, np.array([-1.0, 1.0])) == pytest.approx([1.0, 0.0])
    solver = LPSolver(2)
    x, _ = solver.solve(np.array([1.0, 1.0]), sp.csr_matrix(-np.eye(2)), np.array([0.5, 0.5]),
                        np.array([1.0, 1.0]), np.array([0, 1]))
    assert x == pytest.approx([-0.5, -0.5])
