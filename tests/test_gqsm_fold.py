"""A minimum of the load energy on a fold of the mechanism (gqsm module docstring).

A disc whose third contact has left A in a cascade keeps two pairs of A: it carries
no force and only follows its neighbours along C. Where those two contacts become
collinear, C turns back (the rest of the network reaches an extremum), so W and the
opening gap are stationary together and G_A is singular. GQSM releases such discs
there as rattlers and goes on with the cascade, instead of cycling on the fold.

The constructed case: disc A (radius a) on the floor under the lid between B1
(radius b1, floor and wall 3) and B2 (radius b2, floor and wall 1), and a small disc P
(radius p) on the floor touching A, held in A by its two pairs as a cascade would have
left it. When the floor contact of A opens, A rises and P slides under it: the fold is
where P is right below A, at y_A = a + 2p.
"""

import numpy as np
import pytest
from test_gqsm import check_equilibrium

from granular import geometry
from granular.drivers.gqsm import GQSMDriver, MechanismError
from granular.loading.biaxial import Biaxial
from granular.packing import Packing

A, B1, B2, P = 0, 1, 2, 3
RADII = (0.5, 0.2, 0.25, 0.05)
Q = -0.56  # the floor force of A is a traction here (it vanishes at q = -0.537)


def packing() -> Packing:
    """The wedge of discs A, B1, B2 with P touching A and the floor (a rattler)."""
    a, b1, b2, p = RADII
    xa = b1 + 2.0 * np.sqrt(a * b1)
    xb2 = xa + 2.0 * np.sqrt(a * b2)
    xp = xa + 2.0 * np.sqrt(a * p)
    return Packing(RADII, [[xa, a], [b1, b1], [xb2, b2], [xp, p]], [xb2 + b2, 2.0 * a])


def driver(slaved: bool) -> GQSMDriver:
    """GQSM on :func:`packing` at q = Q, with P held by its two pairs (``slaved``) or a
    rattler (as reset leaves it)."""
    pk = packing()
    loading = Biaxial.on(pk)
    drv = GQSMDriver()
    drv.reset(pk, loading)
    ck = drv.checkpoint()
    ck["q"] = np.array(Q)
    if slaved:
        ck["ai"] = np.concatenate([ck["ai"], [A, P]])
        ck["aj"] = np.concatenate([ck["aj"], [P, geometry.WALL_Y_LO]])
        ck["sigma"] = np.zeros(len(ck["ai"]))
        ck["rattler"] = np.zeros(4, dtype=bool)
    drv.restore(ck)
    return drv


def floor_pair(drv: GQSMDriver) -> int:
    return int(np.flatnonzero((drv.ai == A) & (drv.aj == geometry.WALL_Y_LO))[0])


def test_start_has_a_force_free_disc_and_a_traction_on_the_floor():
    drv = driver(slaved=True)
    f = drv.forces_at(Q) / drv.force_unit
    p_pairs = (drv.ai == P) | (drv.aj == P)
    assert len(drv.ai) == len(drv.dofs) == 10
    assert np.abs(f[p_pairs]).max() < 1e-12  # P carries nothing
    assert int(np.argmin(f)) == floor_pair(drv) and f.min() < -0.01


def test_minimum_on_a_fold_releases_the_force_free_disc_and_ends_in_equilibrium(monkeypatch):
    drv = driver(slaved=True)
    folds = []
    release = drv._release_at_fold

    def spy(k0, normal):
        g_a = drv.g_matrix(drv.ai, drv.aj).toarray()
        pos, _ = geometry.split(drv.u)
        done = release(k0, normal)
        if done:
            folds.append((pos.copy(), np.linalg.svd(g_a, compute_uv=False), float(drv.sigma[k0]),
                          np.linalg.svd(drv.g_matrix(drv.ai, drv.aj).toarray(),
                                        compute_uv=False)))
        return done

    monkeypatch.setattr(drv, "_release_at_fold", spy)
    energies = [drv._energy()]
    move = drv.move

    def tracked(k0, direction):
        out = move(k0, direction)
        energies.append(drv._energy())
        return out

    monkeypatch.setattr(drv, "move", tracked)
    event = drv.rearrange(floor_pair(drv))

    a, _, _, p = RADII
    assert len(folds) == 1 and event.diagnostics["fold_releases"] == 1.0
    pos, sv_before, gap, sv_after = folds[0]
    assert pos[P, 0] == pytest.approx(pos[A, 0], abs=1e-9)  # P right below A: collinear
    assert pos[A, 1] == pytest.approx(a + 2 * p, abs=1e-9)
    assert gap == pytest.approx(2 * p, abs=1e-9)  # the floor gap of A, frozen at the fold
    assert sv_before[-1] < 1e-9 * sv_before[0]  # G_A singular at the fold ...
    assert sv_after[-1] > 1e-3 * sv_after[0]  # ... and regular once P is released
    assert np.all(np.diff(energies) <= 1e-14 * abs(energies[0]))  # no move raised W
    assert drv.rattler[P] and np.all(drv.sigma == 0)
    assert {(A, P), (P, geometry.WALL_Y_LO)} <= set(map(tuple, event.lost.tolist()))
    check_equilibrium(drv, event)
    # A ends at both side walls (L1 = 2a) under the lid, B1 left as a rattler
    assert drv.u[-2] == pytest.approx(2 * a, abs=1e-12) and drv.rattler[B1]


def test_fold_release_gives_the_state_reached_with_the_disc_a_rattler_from_the_start():
    """Independent check: the network is the same as when P never was in A (C projects
    onto the mechanism without P up to the fold, and on from there)."""
    held, free = driver(slaved=True), driver(slaved=False)
    ev_held = held.rearrange(floor_pair(held))
    ev_free = free.rearrange(floor_pair(free))
    assert ev_free.diagnostics["fold_releases"] == 0.0
    assert np.array_equal(held.ai, free.ai) and np.array_equal(held.aj, free.aj)  # sorted
    assert np.array_equal(held.rattler, free.rattler)
    assert np.abs(held.u - free.u)[free.dofs].max() < 1e-10
    assert ev_held.diagnostics["dW"] == pytest.approx(ev_free.diagnostics["dW"], rel=1e-10)


def test_without_the_release_the_cascade_is_stuck_on_the_fold(monkeypatch):
    """The case needs the new rule: ignoring the fold (the earlier behaviour) cycles."""
    drv = driver(slaved=True)
    monkeypatch.setattr(drv, "_release_at_fold", lambda k0, normal: False)
    with pytest.raises(MechanismError, match="stuck on folds"):
        drv.rearrange(floor_pair(drv))
