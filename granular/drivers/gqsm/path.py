"""Path following along the mechanism in GQSM (docs/gqsm.md, step 2).

Opening pair k0 of A with every other gap held, the configurations form a curve
C = {h_c = sigma_c, c in A \\ {k0}} with one degree of freedom. A move follows it by
pseudo-arclength continuation: the tangent from the bordered system
[G_A with row k0 replaced by t_prev^T] t = e_k0, a step from the ratio test on the
candidate gaps (:func:`ratio_test`), a predictor along t and Newton back onto C on the
hyperplane t_prev . (u - u_start) = tau. The move ends when a pair closes
(:mod:`granular.drivers.gqsm.closure`), a rattler jams
(:mod:`granular.drivers.gqsm.rattlers`) or W reaches a minimum along C.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

# numba (about 100 MB of it and LLVM) is loaded with the driver, not in its first move
from granular import compiled_gaps, geometry  # noqa: F401
from granular.drivers.gqsm import linalg
from granular.drivers.gqsm.failures import LimitError, MechanismError, _Overshot
from granular.drivers.gqsm.linalg import RowReplaced, refined_solve
from granular.drivers.gqsm.pairs import pair_keys, pair_of, take
from granular.drivers.gqsm.rattlers import TOUCH_TOL
from granular.errors import ConvergenceError
from granular.statics import rattlers

#: A minimum of W along C is a fold moved only by force-free discs when the unit tangent
#: of C moves the other unknowns by less than this (it is ~1e-13 there, O(1) elsewhere).
FOLD_TOL = 1e-8


def ratio_test(h: np.ndarray, rate: np.ndarray, ds: float, push_step: float, touch: bool
               ) -> float:
    """The step length ``ds`` cut to the first predicted closure of the gaps h (units of
    the largest diameter) closing at ``rate`` (dh/ds < 0) along the tangent.

    The reach of a closing gap is h / -rate, taken 5 % long (the corrector lands
    before it) plus 1e-15. For network pairs (``touch`` False) every closing gap with
    h > 0 counts (h = 0 is k0 at its start, opening). For rattler pairs (``touch``
    True) a touching one (h <= :data:`~granular.drivers.gqsm.rattlers.TOUCH_TOL`) is
    pushed, not predicted, and caps the step at ``push_step``; one ahead caps it no
    further than that (its gap, predicted with the rattler fixed, shrinks only
    geometrically while it is pushed sideways, which would make steps vanish).
    :func:`cut_step` of the least reach, which a path step takes from
    :meth:`~granular.geometry.PairGaps.closing_reach` without these arrays.
    """
    floor = TOUCH_TOL if touch else 0.0
    closing = rate < 0
    ahead = closing & (h > floor)
    least = float(np.min(h[ahead] / -rate[ahead])) if ahead.any() else np.inf
    return cut_step(least, bool((closing & (h <= floor)).any()), ds, push_step, touch)


def cut_step(least: float, touching: bool, ds: float, push_step: float, touch: bool
             ) -> float:
    """:func:`ratio_test` from the least h / -rate of the gaps closing from h > 0 (h >
    TOUCH_TOL for rattler pairs; inf if none) and, for rattler pairs (``touch``), whether
    one closing touches."""
    if touch and touching:
        ds = min(ds, push_step)
    if least < np.inf:
        reach = 1.05 * least + 1e-15
        ds = min(ds, max(reach, push_step) if touch else reach)
    return ds


class PathFollowing:
    """A move of the driver along C: candidates, tangents, steps, minima and folds of W.

    A part of :class:`~granular.drivers.gqsm.GQSMDriver`: it reads and moves the
    driver's ``u``, reads the network ``ai``, ``aj``, ``sigma``, ``dofs``, ``_columns``,
    the loading and ``options``, keeps the pair search in ``_near``, and calls the
    closure search (``_predicted_closure``, ``_locate_closure``), the rattler handling
    (``_push_along``, ``_recruit``, ``_release``) and the network's algebra.
    """

    def _near_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Every pair (i, j, shift) with a gap below ``margin`` at the last pair search
        (shift None between walls; in a periodic cell every image within ``margin``).

        The list is kept across path steps, moves and events of one :meth:`advance`
        call. A pair left out had h >= margin at the search point u_s; since then each
        coordinate moved by at most delta = max |u - u_s|, and one path step moves it
        by at most ``max_move``, so h changes by at most 2 sqrt(2) (delta + max_move).
        The search is repeated before that bound reaches ``margin``. In a periodic cell
        the branch vector r_j + (n1 L1, n2 L2) - r_i of a pair through the cell edge
        moves with the lengths too: delta is then max |disc moves| + s max |length moves|
        / 2, s a bound on |n1|, |n2| (:meth:`_length_weight`; 1 while no disc has drifted
        a cell away from the others, the driver never wraps u), as :meth:`_move_norm`
        measures it, and the bound is the same.
        """
        opts = self.options
        reach = opts["margin"] / (2.0 * np.sqrt(2.0)) - opts["max_move"]
        if self._near is None or self._move_norm(self.u - self._near[0]) >= reach:
            pos, lengths = geometry.split(self.u)
            i, j, shift = geometry.find_contact_pairs(self.radii, pos, lengths, opts["margin"],
                                                      self.periodic)
            if shift is not None and np.any(i == j):
                raise MechanismError(f"a disc meets its own image at q = {self.q:.6g} (cell "
                                     f"lengths {lengths.tolist()})")
            self._near = (self.u.copy(), i, j, shift)
        return self._near[1], self._near[2], self._near[3]

    def _length_weight(self) -> float:
        """s / 2 of :meth:`_near_pairs`, the weight of a length's move against a disc's: s
        bounds |n1|, |n2| of any pair that can come within ``margin``. A pair's discs lie
        within the spread of the positions (at the last search), so |n_a| L_a < spread_a +
        2 R_max + 2 margin (a margin's slack for the moves since): s is the largest integer
        below that over L_a, at least 1 (1 while no disc has drifted a cell away)."""
        pos, lengths = geometry.split(self.u if self._near is None else self._near[0])
        reach = 2.0 * float(self.radii.max()) + 2.0 * float(self.options["margin"])
        spread = pos.max(axis=0) - pos.min(axis=0) + reach
        return 0.5 * max(1, int(np.max(np.ceil(spread / lengths))) - 1)

    def _move_norm(self, du: np.ndarray) -> float:
        """max |du| between walls; in a periodic cell max |du on the discs| + s max |dL| / 2
        (:meth:`_length_weight`; 2 sqrt(2) times it bounds the change of any gap,
        :meth:`_near_pairs`)."""
        du = np.abs(du)
        if not self.periodic:
            return float(np.max(du))
        return float(np.max(du[:-2], initial=0.0) + self._length_weight() * np.max(du[-2:]))

    def _candidates(self, with_pair: int = -1) -> tuple[tuple[Any, ...], tuple[Any, ...]]:
        """Near pairs (:meth:`_near_pairs`) not in A (A's pair ``with_pair`` counts as
        not in A): (network i, j, shift) and (rattler-involving i, j, shift), shift None
        between walls."""
        i, j, shift = self._near_pairs()
        key, rat, rattled = self._near_split()
        key_a = self._keys()  # sorted, as A is
        if with_pair >= 0:
            key_a = np.delete(key_a, with_pair)
        pos = np.minimum(np.searchsorted(key_a, key), max(len(key_a) - 1, 0))
        not_a = key_a[pos] != key if len(key_a) else np.ones(len(key), dtype=bool)
        net = not_a & ~rat
        return (i[net], j[net], take(shift, net)), rattled

    def _near_split(self) -> tuple[np.ndarray, np.ndarray, tuple[Any, ...]]:
        """(pair keys of the near pairs, which of them involve a rattler, those pairs (i, j,
        shift)): kept while the pair search and the rattlers stay the same (both arrays
        are replaced, never edited, when they change)."""
        kept = self._split
        if kept is None or kept[0] is not self._near or kept[1] is not self.rattler:
            i, j, shift = self._near[1:]
            rat = self.rattler[i] | ((j >= 0) & self.rattler[np.maximum(j, 0)])
            kept = self._split = (self._near, self.rattler, pair_keys(self.n, i, j, shift), rat,
                                  (i[rat], j[rat], take(shift, rat)))
        return kept[2], kept[3], kept[4]

    def _gaps_of(self, i: np.ndarray, j: np.ndarray,
                 shift: np.ndarray | None = None) -> geometry.PairGaps:
        """:class:`~granular.geometry.PairGaps` of the pair list (i, j, shift), kept while
        the same arrays are asked for (a move's candidate lists, evaluated at every path
        step)."""
        kept = self._pair_gaps.get(id(i))
        if kept is None or kept[0] is not i or kept[1] is not j:
            if len(self._pair_gaps) > 8:
                self._pair_gaps.clear()
            kept = self._pair_gaps[id(i)] = (i, j, geometry.PairGaps(self.radii, i, j, shift))
        return kept[2]

    def _arc_matrix(self, k0: int, u: np.ndarray, normal: np.ndarray) -> sp.csr_matrix:
        """G_A(u) on the network unknowns with row k0 replaced by normal^T: square, and
        regular at folds of the curve C = {h_c = sigma_c, c in A \\ {k0}} (pseudo-arclength)."""
        g = geometry.rigidity_matrix(self.radii, u, self.ai, self.aj, self._columns,
                                     shift=self.ash)  # CSR
        return sp.vstack([g[:k0], sp.csr_matrix(normal[None, :]), g[k0 + 1:]], format="csr")

    def _arc_point(self, k0: int, u0: np.ndarray, normal: np.ndarray, tau: float,
                   guess: np.ndarray, lu: Any = None) -> np.ndarray:
        """The point of C with normal . (u - u0) = tau (network unknowns), by Newton.

        C is h_c(u) = sigma_c for c in A \\ {k0}; the equations are ordered as A with
        the hyperplane in row k0. ``lu`` (a factorisation of that bordered matrix
        near u0) is reused while it contracts (chord method).
        """
        target = self.sigma
        gaps = self._gaps_of(self.ai, self.aj, self.ash)

        def residual(x: np.ndarray) -> np.ndarray:
            r = gaps(x) - target
            r[k0] = normal @ (x - u0)[self.dofs] - tau
            return r

        return linalg.chord_newton(residual, lambda x: self._arc_matrix(k0, x, normal), guess,
                            self.dofs, self.options["newton_tol"], lu, factorise=self._factorise)

    def _arc_lu(self, k0: int, m: sp.spmatrix) -> Any:
        """Sparse LU of the bordered matrix ``m`` of pair k0; MechanismError if singular."""
        try:
            return self._factorise(m)
        except RuntimeError as exc:
            raise MechanismError(f"the mechanism of pair {k0} is singular at q = {self.q:.6g} "
                                 f"({exc})") from None

    def _tangent(self, k0: int, u: np.ndarray, previous: np.ndarray) -> tuple[np.ndarray, Any]:
        """Unit tangent of C at u on the side of ``previous``, and the LU it used."""
        lu = self._arc_lu(k0, self._arc_matrix(k0, u, previous))
        rhs = np.zeros(len(self.dofs))
        rhs[k0] = 1.0
        t = lu.solve(rhs)
        return t / np.linalg.norm(t), lu

    def _tangent_update(self, k0: int, u: np.ndarray, previous: np.ndarray, ref: Any,
                        ref_row: np.ndarray) -> tuple[np.ndarray, Any, np.ndarray]:
        """The tangent of :meth:`_tangent` at u, solved by iterative refinement on ``ref``.

        ``ref`` factorises the bordered matrix at an earlier point of the move (its
        row k0 is ``ref_row``); x += ref^-1 (e_k0 - M x) from x = previous
        (:func:`~granular.drivers.gqsm.linalg.refined_solve`). When that does not reach a
        residual of 1e-13 in 6 iterations, M is factorised afresh and becomes the
        reference. Returns (t, reference, its row k0).
        """
        m = self._arc_matrix(k0, u, previous)
        e = np.zeros(len(self.dofs))
        e[k0] = 1.0
        x = refined_solve(m, ref, e, previous)
        if x is not None:
            return x / np.linalg.norm(x), ref, ref_row
        lu = self._arc_lu(k0, m)
        t = lu.solve(e)
        return t / np.linalg.norm(t), lu, previous

    def move(self, k0: int, direction: float) -> tuple[int, int]:
        """Move along C = {h_c = sigma_c, c in A \\ {k0}}, opening (+1) or closing (-1) k0.

        Pseudo-arclength continuation: tangent t from the bordered system
        [G_r; t_prev^T] t = e (so folds of h_k0 along C are crossed), step from
        the ratio test min h_k / (-G_k t) over the approaching candidates
        (network pairs, k0 itself, and network-rattler pairs not yet touching),
        capped so that no disc moves more than ``max_move`` (a tenth of it while
        a rattler is pushed); Newton back onto C on the hyperplane
        t_prev . (u - u_start) = tau. The move ends when a candidate closes (it
        replaces k0 in A; if it is k0 itself, A is unchanged and k0 is a contact
        again), when a rattler jams (it joins A, k0 leaves), or when W reaches a
        minimum along C (k0 stays in A, open, with its gap frozen; force-free discs that
        alone move C there are released).
        Returns (path steps, 1 if it stopped at a minimum).
        """
        opts = self.options
        pair = pair_of(self.ai, self.aj, self.ash, k0)
        g = self.load(self.q)[0]
        e = np.zeros(len(self.ai))
        e[k0] = 1.0
        base = self.network_lu()
        z = base.solve(e)  # G_A^-1 e_k0: the first tangent, and the z of the first step
        t = direction * z
        t /= np.linalg.norm(t)
        row_k0 = self.g_row(self.ai[k0], self.aj[k0], take(self.ash, k0))
        cands, rats = self._candidates(with_pair=k0)
        near = self._near
        slope_tol = opts["force_tol"] * self.force_unit
        last = None  # (u_start, normal, tau) of the previous step
        for step in range(1, int(opts["max_path_steps"]) + 1):
            if step == 1:  # the bordered matrix is G_A with one row replaced: no new LU
                lu, lu_row = RowReplaced(base, k0, row_k0, t, z), t
            else:
                t, lu, lu_row = self._tangent_update(k0, self.u, t, lu, lu_row)
            slope = float(g @ t)
            if slope > slope_tol:  # 0 up to round-off at a vanishing force, or a flat C
                if last is None:
                    raise MechanismError(f"moving pair {pair} at q = {self.q:.6g} would raise "
                                         f"the load energy (dW/ds = {slope:.3g})")
                self._stop_at_minimum(k0, *last)
                return step, 1
            v = np.zeros(len(self.u))
            v[self.dofs] = t
            ds = self._step_length(t, v, cands, rats)
            u_new, closure = self._corrected_step(k0, pair, cands, ds, v, t, lu, lu_row)
            tau_new = float(t @ (u_new - self.u)[self.dofs])
            u_start = self.u
            u_reached, tau, trapped = self._push_along(k0, t, tau_new, u_new, rats, lu)
            self.u = u_reached
            last = (u_start, t, tau)
            if trapped >= 0:
                self._recruit(k0, trapped, rats)
                return step, 0
            if closure is not None:
                self.u[self.dofs] = closure[0][self.dofs]
                self._replace_pair(k0, int(closure[1][k0]), int(closure[2][k0]),
                                   shift=take(closure[3], k0))
                return step, 0
            self._near_pairs()
            if self._near is not near:  # searched again: the candidates change
                cands, rats = self._candidates(with_pair=k0)
                near = self._near
        raise LimitError(f"moving pair {pair} at q = {self.q:.6g}: nothing closed within "
                         f"{opts['max_path_steps']} path steps")

    def _step_length(self, t: np.ndarray, v: np.ndarray, network: tuple[Any, ...],
                     rattled: tuple[Any, ...]) -> float:
        """Length ds of the path step along the unit tangent t (``v`` on every unknown).

        At most ``max_move`` / max |t| (no disc moves more than ``max_move``; in a periodic
        cell over the measure of :meth:`_move_norm`, so that a step changes a gap by at
        most 2 sqrt(2) ``max_move`` there too), cut by
        :func:`ratio_test` on the gaps of the ``network`` candidates (i, j, shift) and then of
        the ``rattled`` ones, pairs with a rattler (capped at a tenth of that while one
        touches).
        """
        max_move = self.options["max_move"]
        vmax = self._move_norm(v)  # max |t| between walls
        ds = max_move / vmax
        push_step = 0.1 * max_move / vmax
        for (pi, pj, ps), touch in ((network, False), (rattled, True)):
            least, touching = self._gaps_of(pi, pj, ps).closing_reach(
                self.u, v, TOUCH_TOL if touch else 0.0)
            ds = cut_step(least, touching, ds, push_step, touch)
        return ds

    def _corrected_step(self, k0: int, pair: tuple[int, ...],
                        network: tuple[Any, ...], ds: float, v: np.ndarray,
                        t: np.ndarray, lu: Any, lu_row: np.ndarray
                        ) -> tuple[np.ndarray, tuple[Any, ...] | None]:
        """The end of a path step of length up to ``ds`` from the current u along t, on C.

        Predictor u + ds v, corrector by Newton on the hyperplane t . (u - u_start) = ds
        (:meth:`_arc_point`, chord on ``lu``, the bordered matrix whose row k0 is
        ``lu_row``). When a candidate gap of ``network`` (i, j) goes negative, the
        closure is located (:meth:`_predicted_closure` from the predictor, else
        :meth:`_locate_closure`). The step is halved, up to 40 times, while the corrector
        fails or the located closure is not the step's first. Returns (u at the end,
        closure or None), the closure being (u, new A rows i, j, shift).
        """
        for _ in range(40):  # halve the step until the corrector converges and the
            # first closure in it is located alone
            try:
                closure = self._predicted_closure(k0, network, ds, v, t, lu, lu_row)
            except _Overshot:  # another pair closed earlier inside the step
                ds *= 0.5
                continue
            if closure is not None:
                return closure[0], closure
            try:
                u_new = self._arc_point(k0, self.u, t, ds, self.u + ds * v, lu)
            except ConvergenceError:
                ds *= 0.5
                continue
            h_new = self._gaps_of(*network)(u_new)
            if h_new.min(initial=np.inf) < 0.0:
                try:
                    closure = self._locate_closure(k0, network, h_new, u_new, t, lu, lu_row)
                except _Overshot:  # another pair closed earlier inside the step
                    ds *= 0.5
                    continue
                return closure[0], closure
            return u_new, None
        raise MechanismError(f"moving pair {pair} at q = {self.q:.6g}: the corrector "
                             f"fails, or two closures stay together, even for steps "
                             f"of {ds:.2e}")

    def _stop_at_minimum(self, k0: int, u0: np.ndarray, normal: np.ndarray,
                         tau_hi: float) -> None:
        """W passed its minimum along C within the last step: go back to it.

        Bisection on the sign of dW/ds over the step's hyperplane parameter;
        rattlers stay where the step left them (the minimum is inside it, where
        they were clear). k0 stays in A with its gap frozen at the minimum; at a fold
        moved by force-free discs alone those become rattlers (:meth:`_release_at_fold`).
        """
        g = self.load(self.q)[0]
        lo, hi = 0.0, tau_hi
        u_lo, u_hi = u0, self.u
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            u_mid = self._arc_point(k0, u0, normal, mid, 0.5 * (u_lo + u_hi))
            t, _ = self._tangent(k0, u_mid, normal)
            if g @ t < 0:
                lo, u_lo = mid, u_mid
            else:
                hi, u_hi = mid, u_mid
            if hi - lo < 1e-13 * max(1.0, tau_hi):
                break
        rattlers_now = self.u.copy()
        self.u = u_lo.copy()
        self.u[self.rattler.repeat(2).nonzero()[0]] = rattlers_now[
            self.rattler.repeat(2).nonzero()[0]]
        gap = float(geometry.gaps(self.radii, self.u, self.ai[k0:k0 + 1], self.aj[k0:k0 + 1],
                                  take(self.ash, slice(k0, k0 + 1)))[0])
        self.sigma[k0] = gap if gap > self.options["newton_tol"] else 0.0
        self._release_at_fold(k0, normal)

    def _release_at_fold(self, k0: int, normal: np.ndarray) -> bool:
        """At a minimum of W that is a fold of C moved by force-free discs alone, release them.

        A disc left with fewer than three pairs of A (its third contact left A earlier in
        the cascade) carries no force and only follows its neighbours along C. Where its
        two contacts become collinear, C turns back: the rest of the network reaches an
        extremum there, so W and h_k0 are stationary together and the unit tangent t of C
        moves such discs only (|t| on the other unknowns <= ``FOLD_TOL``). G_A is then
        singular (G_A t = 0) and its forces meaningless. Those discs are rattlers
        (:meth:`_release`, which keeps N_c = 2N' + 2): releasing them removes t from the
        unknowns, and the cascade goes on from the forces of the smaller network. Returns
        True when discs were released.
        """
        loose = rattlers(self.n, self.ai, self.aj) & ~self.rattler
        if not loose.any():
            return False
        t, _ = self._tangent(k0, self.u, normal)
        slaved = np.zeros(2 * self.n + 2, dtype=bool)
        slaved[: 2 * self.n] = loose.repeat(2)
        if float(np.linalg.norm(t[~slaved[self.dofs]])) > FOLD_TOL:
            return False
        self._release()
        return True
