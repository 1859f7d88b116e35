"""Rattler pushes: the exact nearest free point, and the Taichi sweeps against numpy.

The numpy reference (:func:`nearest_free_point`, :func:`reference_sweeps`) is
checked against brute-force searches; the kernel (:class:`Pusher`) against the
reference, candidate rules and all, on random cages of network discs and walls.
"""

import numpy as np
import pytest

from granular import geometry
from granular.drivers.obstacles import (
    OVERLAP_TOL,
    OVERLAPS_LEFT,
    Pusher,
    joint_push,
    nearest_free_point,
    push_rattlers,
    reference_sweeps,
)
from granular.errors import InputError


def _free_mask(pts, r, centres, radii, lengths, slack=0.0):
    """Points where a disc of radius r overlaps no disc by more than ``slack`` and is inside."""
    d = np.hypot(pts[:, None, 0] - centres[None, :, 0], pts[:, None, 1] - centres[None, :, 1])
    ok = np.all(d >= radii[None, :] + r - slack, axis=1) if len(radii) else np.ones(len(pts), bool)
    return ok & np.all((pts >= r - slack) & (pts <= np.asarray(lengths) - r + slack), axis=1)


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
                ref, status = joint_push(radii, ref, rattler, ri, rj)
                outcomes["joint"] += 1
            got, trapped = pusher.push(v)
            assert trapped == status, seed
            worst = max(worst, float(np.abs(got - ref).max()))
            assert np.array_equal(got[:-2][~np.repeat(rattler, 2)], v[:-2][~np.repeat(rattler, 2)])
            assert np.array_equal(got[-2:], v[-2:])
            if trapped < 0:
                moved = not np.array_equal(got, v)
                outcomes["moved" if moved else "clear"] += 1
                assert geometry.gaps(radii, got, ri, rj).min(initial=0.0) >= -OVERLAP_TOL
            else:
                outcomes["trapped"] += 1
                assert rattler[trapped]
                _assert_trapped(radii, got, rattler, ri, rj, trapped, jump)
    assert worst <= 1e-14
    assert min(outcomes.values()) >= 5, outcomes  # every path was exercised


def _assert_trapped(radii, u, rattler, ri, rj, d, jump):
    """No point within jump R_d of rattler d is clear of the network bodies and walls."""
    pos, lengths = geometry.split(u)
    rows = (ri == d) | (rj == d)
    other = np.where(ri[rows] == d, rj[rows], ri[rows])
    other = other[(other >= 0)]
    other = other[~rattler[other]]
    reach = jump * radii[d]
    rad = np.linspace(0, reach, 200)
    ang = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    pts = pos[d] + (rad[:, None, None] * np.stack([np.cos(ang), np.sin(ang)], -1)).reshape(-1, 2)
    assert not _free_mask(pts, radii[d], pos[other], radii[other], lengths, slack=-1e-12).any()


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
