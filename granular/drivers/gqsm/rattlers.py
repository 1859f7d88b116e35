"""Rattlers and jams in GQSM (docs/gqsm.md): the pushes, the jam point, recruits, releases.

Rattlers (discs with fewer than three contacts in A) are hard obstacles that never carry
force (:mod:`granular.drivers.obstacles`). After every path step each rattler the network
overlaps is pushed aside by the least displacement; one that cannot be cleared is
trapped: the step is bisected down to :data:`TRAP_TOL` to the point where it jams
(:meth:`RattlerHandling._push_along`), and it joins the network there with its three
contacts (a cluster of k with 2k + 1), replacing the pair that moved
(:meth:`RattlerHandling._recruit`). At the end of a rearrangement, or at a fold, discs
left with fewer than three pairs in A become rattlers again
(:meth:`RattlerHandling._release`).
"""

from __future__ import annotations

from itertools import combinations
from typing import Any

import numpy as np

from granular.drivers.gqsm.failures import MechanismError
from granular.drivers.gqsm.pairs import take
from granular.drivers.image_obstacles import ImagePusher
from granular.drivers.obstacles import Pusher, trapped_cluster
from granular.errors import ConvergenceError
from granular.statics import rattlers

#: Gap below which a rattler counts as touching (it is pushed, not predicted).
TOUCH_TOL = 1e-10
#: Gap below which a pair counts as jamming a trapped rattler.
RECRUIT_TOL = 1e-9
#: Precision (path parameter, units of the largest diameter) of the point where a
#: rattler jams; far below RECRUIT_TOL, and the recruit's Newton closes it exactly.
TRAP_TOL = 1e-12
#: Push attempts allowed in one path step (bisection needs about 2 log2(step / TRAP_TOL)).
MAX_PUSH_TRIES = 400


def jammed_subset(seed: int, discs: np.ndarray, touching: np.ndarray, ri: np.ndarray,
                  rj: np.ndarray, rattler: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest set S of touching rattlers with ``seed`` that is jammed on its own.

    S is jammed when its 2|S| unknowns meet 2|S| + 1 contacts with the
    network, the walls or each other (contacts with rattlers outside S do
    not hold it, since those can still move). ``discs`` the cluster of ``seed``,
    ``touching`` the positions in (ri, rj) of its contacts, ``rattler`` the flags of
    every disc. Returns (S, its contacts), or the inputs unchanged when no subset
    qualifies.
    """
    others = [int(d) for d in discs if d != seed]
    for size in range(0, min(len(others), 6) + 1):
        for extra in combinations(others, size):
            members = np.array(sorted((seed, *extra)))
            partner_ok = []
            for k in touching:
                a, b = int(ri[k]), int(rj[k])
                inside_a, inside_b = a in members, b in members
                fixed_a = not rattler[a]
                fixed_b = b < 0 or not rattler[b]
                partner_ok.append((inside_a and (inside_b or fixed_b))
                                  or (inside_b and fixed_a))
            rows = touching[np.array(partner_ok, dtype=bool)]
            if len(rows) == 2 * len(members) + 1:
                return members, rows
    return discs, touching


class RattlerHandling:
    """The rattlers of the driver along a move, and the network discs that join or leave.

    A part of :class:`~granular.drivers.gqsm.GQSMDriver`: it reads and changes the
    driver's ``u``, ``rattler``, the network ``ai``, ``aj``, ``sigma`` (through
    ``_set_network``), and uses its pair search ``_near`` and ``_arc_point`` (a point of
    the mechanism's curve).
    """

    def _rattler_pusher(self, rats: tuple[Any, ...]) -> Pusher | ImagePusher:
        """The :class:`~granular.drivers.obstacles.Pusher` of the rattler pairs
        (ri, rj, shift) of :meth:`_candidates` (in a periodic cell its
        :class:`~granular.drivers.image_obstacles.ImagePusher`), rebuilt only when the
        pair search or the rattlers change."""
        cached = self._pusher
        if cached is None or cached[0] is not self._near \
                or not np.array_equal(cached[1], self.rattler):
            ri, rj, rs = rats
            flags = self.rattler.copy()  # the Pusher keeps these flags: never edited
            pusher = (Pusher(self.radii, flags, ri, rj) if rs is None
                      else ImagePusher(self.radii, flags, ri, rj, rs))
            cached = self._pusher = (self._near, flags, pusher)
        return cached[2]

    def _push_along(self, k0: int, t: np.ndarray, tau1: float, u1: np.ndarray,
                    rats: tuple[Any, ...], lu: Any = None
                    ) -> tuple[np.ndarray, float, int]:
        """Carry the rattlers along the step from the current point to ``u1`` (tau1).

        Tries the whole step first. When the rattlers cannot be cleared, bisects
        the step's hyperplane parameter between the last point that worked (from
        which it goes on, so pushes stay small where they are hard) and the first
        that failed; after each success the failed point is tried again from the
        new, closer start, since a failure from far away may only mean that a push
        was too long. Returns (u, tau reached, trapped): trapped >= 0 names a
        rattler that cannot be cleared even by a further move of ``TRAP_TOL``,
        i.e. it is jammed there (the recruit's Newton then closes its contacts).

        The tries stop at the linear programs of the joint pushes (``exact=False``
        in :meth:`~granular.drivers.obstacles.Pusher.push`: a jammed chain fails there
        at once, where the exact push would run SLSQP to no avail). Only the failure
        that ends the bisection is confirmed by the exact push; if that clears (a chain
        that buckles sideways, which the linearisation cannot see), the bisection goes
        on with exact pushes.
        """
        try:
            pusher = self._rattler_pusher(rats)
        except ConvergenceError as exc:  # a rattler cluster around a periodic cell
            raise MechanismError(f"{exc} at q = {self.q:.6g}") from None
        exact = False
        u0 = self.u
        u_cur, tau_cur, failed = self.u, 0.0, None
        target, guess = tau1, u1
        u_failed = u1  # the point of C at ``failed`` (at tau1 while nothing failed)
        for _ in range(MAX_PUSH_TRIES):
            if guess is None:  # start Newton on the chord of C across the bracket: once the
                # bracket is short the chord is on C to within newton_tol, and Newton stops
                hi, u_hi = (failed, u_failed) if failed is not None else (tau1, u1)
                chord = u_cur + (target - tau_cur) / (hi - tau_cur) * (u_hi - u_cur)
                try:
                    guess = self._arc_point(k0, u0, t, target, chord, lu)
                except ConvergenceError:  # the step's LU overshot here: plain Newton
                    guess = self._arc_point(k0, u0, t, target, chord)
            u_try = u_cur.copy()
            u_try[self.dofs] = guess[self.dofs]
            point, guess = guess, None
            pushed, trapped = pusher.push(u_try, exact)
            if trapped >= 0 and not exact and abs(target - tau_cur) <= TRAP_TOL:
                exact = True  # the end of the bisection: confirmed by the exact push
                pushed, trapped = pusher.push(u_try, exact)
            if trapped < 0:
                u_cur, tau_cur = pushed, target
                if tau_cur == tau1:
                    return u_cur, tau_cur, -1
                if failed is None or target == failed:
                    failed, target = None, tau1  # the failure was a long push: go on
                    guess = u1
                else:
                    target, guess = failed, u_failed  # try the failed point from closer
                continue
            failed, u_failed = target, point
            if abs(failed - tau_cur) <= TRAP_TOL:
                return u_cur, tau_cur, trapped
            target = 0.5 * (tau_cur + failed)
        raise MechanismError(f"locating a jammed rattler at q = {self.q:.6g} took more than "
                             f"{MAX_PUSH_TRIES} tries (step {tau1:.3g}, reached {tau_cur:.3g})")

    def _recruit(self, k0: int, trapped: int, rats: tuple[Any, ...]) -> None:
        """Rattler ``trapped`` is jammed at the current point: it joins A, k0 leaves.

        It becomes a network disc (two more unknowns) with the three contacts
        that jam it, which with A \\ {k0} is square again; Newton closes them
        exactly. A cluster of k rattlers jammed together joins with its 2k + 1
        contacts.
        """
        ri, rj, rs = rats
        discs, touching = trapped_cluster(self.radii, self.u, self.rattler, ri, rj, trapped,
                                          RECRUIT_TOL, shift=rs)
        partner = np.where(ri[touching] == trapped, rj[touching], ri[touching])
        alone = touching[((ri[touching] == trapped) | (rj[touching] == trapped))
                         & ((partner < 0) | ~self.rattler[np.maximum(partner, 0)])]
        if len(alone) == 3:  # caged by network bodies only: it joins alone
            discs, touching = np.array([trapped]), alone
        if len(touching) != 2 * len(discs) + 1:
            discs, touching = jammed_subset(trapped, discs, touching, ri, rj, self.rattler)
        if len(touching) != 2 * len(discs) + 1:
            raise MechanismError(f"rattlers {discs.tolist()} trapped with {len(touching)} "
                                 f"contacts (need {2 * len(discs) + 1}) at q = {self.q:.6g}")
        keep = np.ones(len(self.ai), dtype=bool)
        keep[k0] = False
        rattler = self.rattler.copy()
        rattler[discs] = False
        ai = np.concatenate([self.ai[keep], ri[touching]])
        aj = np.concatenate([self.aj[keep], rj[touching]])
        ash = None if rs is None else np.concatenate([self.ash[keep], rs[touching]])
        sigma = np.concatenate([self.sigma[keep], np.zeros(len(touching))])
        self._set_network(ai, aj, rattler, sigma, shift=ash)
        self.newton(self.ai, self.aj, self.sigma, shift=self.ash)

    def _release(self) -> None:
        """Discs left with fewer than three contacts in A become rattlers again
        (iteratively, as in :func:`granular.statics.rattlers`), with their pairs."""
        loose = rattlers(self.n, self.ai, self.aj) & ~self.rattler
        if not loose.any():
            return
        keep = ~loose[self.ai] & ((self.aj < 0) | ~loose[np.maximum(self.aj, 0)])
        self._set_network(self.ai[keep], self.aj[keep], self.rattler | loose, self.sigma[keep],
                          shift=take(self.ash, keep))
        if len(self.ai) != len(self.dofs):
            raise MechanismError(f"releasing rattlers {np.flatnonzero(loose).tolist()} left "
                                 f"{len(self.ai)} contacts for {len(self.dofs)} unknowns at "
                                 f"q = {self.q:.6g}")
