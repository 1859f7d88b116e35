"""Locating the pair that closes in a GQSM path step (docs/gqsm.md, step 3).

A path step along the mechanism's curve C ends with a candidate gap below zero when a
pair closed inside it. The closure is then located exactly: Newton on A \\ {k0} + {k}
(square again) for each candidate k that went negative, the one nearest the step start
along the tangent first, ties in pair order (:mod:`granular.ties`). A step whose located
closure is not its first raises ``_Overshot`` and is halved by the caller.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from granular import geometry
from granular.drivers.gqsm.failures import MechanismError, _Overshot
from granular.drivers.gqsm.linalg import RowReplaced
from granular.drivers.gqsm.pairs import take
from granular.drivers.gqsm.rattlers import TOUCH_TOL
from granular.errors import ConvergenceError

#: A second gap below this at a located closure means that pair closed earlier in the step
#: (it was missed because it opened again, or its Newton failed): the step is halved. Gaps
#: between this and -10 newton_tol are two closures at once, an error.
OVERSHOT_GAP = -1e-9


class ClosureSearch:
    """The first closure of a path step, from its predictor or from its corrected end.

    A part of :class:`~granular.drivers.gqsm.GQSMDriver`: it reads the driver's ``u``,
    ``radii``, the network ``ai``, ``aj``, ``ash``, ``sigma``, ``dofs``, and uses its
    ``newton``, ``g_row`` and the candidate gaps ``_gaps_of``. The candidates are
    (i, j, shift), shift None between walls.
    """

    def _predicted_closure(self, k0: int, cands: tuple[Any, ...], ds: float,
                           v: np.ndarray, t: np.ndarray, lu: Any, lu_row: np.ndarray
                           ) -> tuple[Any, ...] | None:
        """The step's closure located from its predictor u + ds v, without the corrector.

        Most steps end with a closure that the ratio test predicted. Then the point of
        C after the step is needed only to see which gaps went negative, and the
        predictor (off C by O(ds^2)) shows the same: :meth:`_locate_closure` starts from
        it and lands on C exactly. Returns None (the caller follows C) when no gap is
        negative at the predictor, when no closure is found from it, or when the one
        found lies beyond the step (t . du > ds). Raises _Overshot as _locate_closure.
        """
        u_pred = self.u + ds * v
        h_pred = self._gaps_of(*cands)(u_pred)
        if not h_pred.min(initial=np.inf) < 0.0:
            return None
        try:
            closure = self._locate_closure(k0, cands, h_pred, u_pred, t, lu, lu_row)
        except _Overshot:
            raise
        except MechanismError:
            return None
        if float(t @ (closure[0] - self.u)[self.dofs]) > ds * (1.0 + 1e-9):
            return None
        return closure

    def _locate_closure(self, k0: int, cands: tuple[Any, ...], h_new: np.ndarray,
                        u_new: np.ndarray, t: np.ndarray, lu: Any, lu_row: np.ndarray
                        ) -> tuple[Any, ...]:
        """The first candidate to close in the last step: (u, new A rows i, j, shift).

        For each candidate that went negative, Newton on A \\ {k0} + {k} (square)
        from where the step's chord crosses h_k = 0, else from either end of the
        step; the closure nearest the step start along the
        tangent t comes first. Candidate k0 itself closing leaves A unchanged. ``lu``
        (the step's bordered factorisation, whose row k0 is ``lu_row``) gives each
        square system by a row replacement for the first chord iterations. Raises
        _Overshot when another candidate overlaps the located point by more than
        ``-OVERSHOT_GAP`` (it closed earlier: the caller halves the step), or when k0
        itself, opening from touching at the step's start, is negative again at its end
        (C turned back inside the step), and MechanismError for two closures at once (a second gap
        within that of zero).
        """
        ci, cj, cs = cands
        order = np.argsort(h_new)[: max(1, int((h_new < 0.0).sum()))]
        h_start = geometry.gaps(self.radii, self.u, ci[order], cj[order], take(cs, order))
        own = (ci[order] == self.ai[k0]) & (cj[order] == self.aj[k0])
        if cs is not None:
            own &= np.all(cs[order] == self.ash[k0], axis=1)
        if np.any(own & (h_start <= TOUCH_TOL)):
            v = np.zeros(len(self.u))
            v[self.dofs] = t
            rate = geometry.gap_rates(self.radii, self.u, ci[order][own], cj[order][own], v,
                                      take(cs, order[own]))
            if float(rate[0]) > 0.0:
                # k0 opening from touching and negative again at the step's end: C turned
                # back inside the step (a fold of h_k0), and k0's closure lies beyond the
                # turn. Newton from the start would return the start itself.
                raise _Overshot
        found = []
        target = self.sigma.copy()
        target[k0] = 0.0
        for c, h0 in zip(order, h_start, strict=True):
            ai, aj = self.ai.copy(), self.aj.copy()
            ai[k0], aj[k0] = ci[c], cj[c]
            ash = None if cs is None else self.ash.copy()
            if ash is not None:
                ash[k0] = cs[c]
            gaps = geometry.PairGaps(self.radii, ai, aj, ash)  # A \ {k0} + {c}
            row = self.g_row(ci[c], cj[c], take(cs, c))
            try:
                swap = RowReplaced(lu, k0, lu_row, row)
            except ConvergenceError:
                swap = None
            # first from where the chord of the step crosses h_c = 0 (Newton then needs
            # about two iterations), then from both ends of the step
            frac = float(np.clip(h0 / (h0 - h_new[c]), 0.0, 1.0)) if h0 > 0 else 0.0
            crossing = self.u.copy()
            crossing[self.dofs] += frac * (u_new - self.u)[self.dofs]
            for start in (crossing, self.u, u_new):
                u = None
                # the chord on the step's factorisation first, plain Newton if it fails
                # or lands behind the step start
                for fac in (swap, None) if swap is not None else (None,):
                    try:
                        u = self.newton(ai, aj, target, start, fac, shift=ash, gaps=gaps)
                    except ConvergenceError:
                        u = None
                        continue
                    if float(t @ (u - self.u)[self.dofs]) >= -1e-12:
                        break
                if u is None:
                    continue
                travel = float(t @ (u - self.u)[self.dofs])
                if travel < -1e-12:
                    continue  # behind the step start: try the next start
                found.append((travel, c, u, ai, aj, ash))
                break
        if not found:
            raise MechanismError(f"could not locate the closing contact at q = {self.q:.6g}")
        c, u, ai, aj, ash = self._first_closure(found, cands)
        h_all = self._gaps_of(*cands)(u)
        h_all[c] = 0.0
        second = float(h_all.min(initial=0.0))
        if second < OVERSHOT_GAP:
            raise _Overshot(f"a pair closed before the located closure at q = {self.q:.6g} "
                            f"(its gap there {second:.2e})")
        if second < -10 * self.options["newton_tol"]:
            raise MechanismError(f"two contacts closing at once near q = {self.q:.6g} "
                                 f"(second gap {second:.2e})")
        return u, ai, aj, ash

    def _first_closure(self, found: list[tuple[Any, ...]], cands: tuple[Any, ...]
                       ) -> tuple[Any, ...]:
        """The closure that comes first among ``found`` (travel, candidate, u, A's i, j,
        shift) of the candidates ``cands`` (i, j, shift).

        The smallest travel along the tangent wins. Candidates whose gap is within
        ``newton_tol`` of 0 at that point close there too (a tie, as in a mirror-symmetric
        scene): the first of them in pair order (i, j) is taken (:mod:`granular.ties`),
        and the others are left to the next move (at its point their gaps are within
        the 10 ``newton_tol`` that :meth:`_locate_closure` allows a second closure;
        in a periodic cell pair order is (i, j, n1, n2)).
        """
        ci, cj, cs = cands
        u = min(found, key=lambda x: x[0])[2]
        rows = np.array([x[1] for x in found])
        h = geometry.gaps(self.radii, u, ci[rows], cj[rows], take(cs, rows))
        tied = [x for x, hk in zip(found, h, strict=True)
                if abs(hk) <= self.options["newton_tol"]]
        first = min(tied, key=lambda x: (int(ci[x[1]]), int(cj[x[1]]),
                                         *(() if cs is None else cs[x[1]].tolist())))
        return first[1], first[2], first[3], first[4], first[5]
