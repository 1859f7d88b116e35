"""The cascade of GQSM (docs/gqsm.md, steps 1 and 3): events, moves and their choice.

Step 1: on a fixed network the forces are affine in q, f(q) = f0 + (q - q0) f1, and the
next event is the first q where one vanishes (:func:`next_vanishing_force`). Then a
rearrangement at fixed load: move a pair (step 2, :mod:`granular.drivers.gqsm.path`),
and from the forces of the new network pick the next one (the largest traction, or a
frozen open pair whose force lowers W; :meth:`Rearranging._next_move`), until every
force is compressive. :class:`Cascade` is what a rearrangement carries between moves
(and into a checkpoint taken inside it); a failed one is tried again with the load
nudged (:func:`nudge_ladder`).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from granular import geometry, ties
from granular.drivers.base import InFlight, Rearrangement
from granular.drivers.gqsm.failures import LimitError, MechanismError
from granular.drivers.gqsm.pairs import matches, pair_of, pair_rows, split_pair, take
from granular.errors import ConvergenceError

#: Tensile pairs tried, in order of traction, at each nudge of a failed rearrangement
#: (:meth:`GQSMDriver._rearranging_nudged`).
NUDGE_PAIRS = 8


def next_vanishing_force(f0: np.ndarray, f1: np.ndarray, direction: float,
                         band: float = 0.0, rate_band: float = 0.0) -> tuple[int, float]:
    """First contact whose force f0 + t direction f1 reaches 0 for t > 0, and that t.

    Forces that are within ``band`` of 0 when the first one vanishes vanish with it (a
    tie): the smallest position among them is taken (:mod:`granular.ties`), with its own
    t. Idle contacts (|f0| <= ``band`` and |f1| <= ``rate_band``: no force at any q,
    :func:`granular.ties.idle`) take no part. Returns (-1, inf) when no force decreases
    along the loading direction.
    """
    rate = direction * f1
    dec = (rate < 0) & ~ties.idle(f0, f1, band, rate_band)
    if not dec.any():
        return -1, np.inf
    t = np.full(len(f0), np.inf)
    t[dec] = np.maximum(f0[dec], 0.0) / -rate[dec]
    t_first = float(t.min())
    at_first = np.where(dec, f0 + t_first * rate, np.inf)  # each force when the first vanishes
    k = int(np.flatnonzero(dec & (at_first <= band))[0]) if band > 0 else int(np.argmin(t))
    return k, float(t[k])


def nudge_ladder(max_nudge: float) -> tuple[float, ...]:
    """The load nudges tried, in turn, on a failed rearrangement: 1e-9, 1e-8, ... (in
    units of p) up to ``max_nudge``, which ends the ladder; none if ``max_nudge`` is 0."""
    if max_nudge <= 0.0:
        return ()
    steps = [10.0 ** e for e in range(-9, 1) if 10.0 ** e < max_nudge * (1 - 1e-12)]
    return (*steps, max_nudge)


def steepest_opening(drive: np.ndarray, lu: Any, tol: float, pricing: int) -> int:
    """The pair whose move lowers W fastest per unit displacement (steepest edge).

    Moving pair k along C starts along t_k = G_A^-1 e_k (its gap opens by ds, every
    other gap of A holds), so with G_A^T f = g the load energy changes at the rate
    dW/ds = g . t_k = f_k: per unit displacement |du| = |t_k| ds it is -drive_k / |t_k|
    (``drive`` the generalised force of each pair towards lower W, >= 0; ``lu``
    factorises G_A). Among the ``pricing`` largest drives above ``tol`` (ties in pair
    order), returns the k with the largest drive_k / |t_k|.
    """
    live = np.flatnonzero(drive > tol)
    if len(live) > pricing:
        top = ties.ranked_within(drive[live], ties.force_band(drive.max()), pricing)
        live = np.sort(live[top])
    e = np.zeros((len(drive), len(live)))
    e[live, np.arange(len(live))] = 1.0
    rate = drive[live] / np.linalg.norm(lu.solve(e), axis=0)
    return int(live[ties.largest_within(rate, ties.force_band(rate.max()))])


def network_digest(ai: np.ndarray, aj: np.ndarray, ash: np.ndarray | None = None) -> int:
    """A 64-bit digest of the pair list (ai, aj) (and the image shifts ``ash`` in a
    periodic cell), the same in every process (Python's ``hash`` of bytes is salted per
    process, so it cannot go into a checkpoint)."""
    data = ai.tobytes() + aj.tobytes() + (b"" if ash is None else ash.tobytes())
    digest = hashlib.blake2b(data, digest_size=8).digest()
    return int.from_bytes(digest, "little", signed=True)


@dataclass
class Cascade:
    """Steps 2-3 in progress at fixed load: what a rearrangement carries between moves.

    ``k0`` the pair of A to move next and ``direction`` the sign of its gap's change;
    ``start`` (k, 2) the pairs of A when it began ((k, 4) rows (i, j, n1, n2) in a periodic
    cell, :func:`~granular.drivers.gqsm.pairs.pair_rows`); ``w0`` the load energy then;
    ``iterations``, ``path_steps``, ``minima``, ``fold_releases`` its counters; ``nudge``
    the step of q it was started again with (:meth:`GQSMDriver._rearranging_nudged`);
    ``stuck`` pairs not to move until W decreases; ``seen`` digests of the networks met
    since W last decreased; ``same_q`` events in a row at the same q before it began.
    """

    k0: int
    start: np.ndarray
    w0: float
    same_q: int = 0
    direction: float = 1.0
    iterations: int = 0
    path_steps: int = 0
    minima: int = 0
    fold_releases: int = 0
    nudge: float = 0.0
    stuck: set[tuple[int, ...]] = field(default_factory=set)
    seen: set[int] = field(default_factory=set)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The record as checkpoint arrays (keys ``cascade_*``)."""
        return {"cascade_counts": np.array([self.k0, self.same_q, self.iterations,
                                            self.path_steps, self.minima,
                                            self.fold_releases], dtype=np.int64),
                "cascade_values": np.array([self.direction, self.w0, self.nudge]),
                "cascade_start": self.start.copy(),
                "cascade_stuck": np.array(sorted(self.stuck), dtype=np.int64).reshape(
                    -1, self.start.shape[1]),
                "cascade_seen": np.array(sorted(self.seen), dtype=np.int64)}

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray]) -> Cascade:
        """Inverse of :meth:`to_arrays`."""
        k0, same_q, iterations, path_steps, minima, folds = (
            int(x) for x in np.asarray(data["cascade_counts"]))
        # (direction, w0, nudge); checkpoints before 2026-12-13 hold no nudge
        direction, w0, nudge = (*(float(x) for x in np.asarray(data["cascade_values"])),
                                0.0)[:3]
        start = np.asarray(data["cascade_start"], np.int64)
        width = start.shape[1] if start.ndim == 2 else 2  # 4 in a periodic cell
        start = start.reshape(-1, width)
        stuck = {tuple(int(x) for x in row)
                 for row in np.asarray(data["cascade_stuck"], np.int64).reshape(-1, width)}
        return cls(k0=k0, start=start,
                   w0=w0, same_q=same_q, direction=direction, iterations=iterations,
                   path_steps=path_steps, minima=minima, fold_releases=folds, stuck=stuck,
                   nudge=nudge,
                   seen={int(x) for x in np.asarray(data["cascade_seen"])})



class Rearranging:
    """The events of the driver along the load, and the moves of each rearrangement.

    A part of :class:`~granular.drivers.gqsm.GQSMDriver`: it reads and changes the
    driver's ``q``, ``_cascade`` (the rearrangement in progress), ``moves_done`` and the
    network, and calls ``move`` (step 2), the network's algebra and the checkpoints.
    """

    def advance(self, q_target: float) -> Iterator[Rearrangement]:
        """Raise (or lower) q to ``q_target``, yielding each rearrangement on the way."""
        for item in self.advance_resumable(q_target):
            if isinstance(item, Rearrangement):
                yield item

    def advance_resumable(self, q_target: float) -> Iterator[Rearrangement | InFlight]:
        """:meth:`advance`, with :class:`~granular.drivers.base.InFlight` every
        ``resume_every`` moves inside a rearrangement. A driver restored from a checkpoint
        taken there first finishes that rearrangement.
        """
        q_target = self.check_target(q_target)
        direction = 1.0 if q_target >= self.q else -1.0
        same_q = 0  # events in a row without any change of q
        if self._cascade is not None:  # restored inside a rearrangement: finish it
            same_q = self._cascade.same_q
            yield from self._rearranging(self._cascade)
        else:
            self._near = None  # searched afresh in every call: a resumed run repeats it
        while True:
            # every event starts from a fresh COLAMD LU, so that its round-off depends on
            # the state alone (a run resumed between two events repeats it bit for bit)
            self._factorise.forget()
            self._lu_key = None
            g, g1 = self.load(self.q)
            lu = self.network_lu()
            f0, f1 = lu.solve(g, trans="T"), lu.solve(g1, trans="T")
            band = self.options["force_tol"] * self.force_unit
            k, t = next_vanishing_force(f0, f1, direction, band, band / self.loading.p)
            if k < 0 or t >= abs(q_target - self.q):
                self.q = float(q_target)
                return
            self.q = self.q + direction * t
            same_q = same_q + 1 if t == 0.0 else 0
            if same_q > self.move_cap:
                raise LimitError(f"more than max_iterations = {self.move_cap} events "
                                     f"in a row at q = {self.q:.9g} without any change of q")
            yield from self._rearranging_nudged(k, same_q, q_target, direction)

    def _rearranging_nudged(self, k0: int, same_q: int, q_target: float, direction: float
                            ) -> Iterator[Rearrangement | InFlight]:
        """:meth:`_rearranging` from pair ``k0`` at the current q, retried on a failure.

        Where several forces vanish at the same q (a group of discs whose load goes
        through zero at once), W is flat to first order along each of their openings,
        and the rearrangement may fail (stuck on folds, or a corrector that does not
        converge). If it fails before its first InFlight (other than on a bound of the
        options, :class:`LimitError`), it starts again from the same state with q moved
        on by each nudge of :func:`nudge_ladder` in turn, so that those forces are
        tensile to first order, opening each of the :data:`NUDGE_PAIRS`
        largest tractions there in turn; the record then carries ``load_nudge``. If every
        try fails (or a nudge would pass ``q_target``), the driver is put back in the
        state before the event, at its q, and the first failure is raised.
        """
        start, near = self.checkpoint(), self._near
        first: ConvergenceError | None = None
        for nudge, k in self._tries(k0, start, near, q_target, direction):
            c, flown = self._begin(k, same_q), False
            c.nudge = nudge
            try:
                for item in self._rearranging(c):
                    flown = flown or isinstance(item, InFlight)
                    yield item
                return
            except ConvergenceError as exc:
                if flown or isinstance(exc, LimitError):  # a resumed run could not start
                    raise                                  # this again; a bound is a bound
                self._cascade = None
                first = first or exc
        assert first is not None  # the first try always runs
        self._restore_at(start, near, float(start["q"]))  # the state before the event
        if not nudge:
            raise first
        raise type(first)(f"{first} (tried again with q moved on by up to {nudge:g})"
                          ) from first

    def _tries(self, k0: int, start: dict[str, np.ndarray], near: Any, q_target: float,
               direction: float) -> Iterator[tuple[float, int]]:
        """(nudge, pair to open) of each try of :meth:`_rearranging_nudged`; before each
        try after the first, the driver is restored to ``start`` at the nudged q."""
        yield 0.0, k0
        tol = self.options["force_tol"] * self.force_unit
        for step in nudge_ladder(float(self.options["max_nudge"])):
            nudge = step * self.loading.p   # the ladder is in units of p
            q = float(start["q"]) + direction * nudge
            if (q - q_target) * direction > 0:
                return
            self._restore_at(start, near, q)
            f = self.forces_at(q)
            tensile = np.flatnonzero(f < -tol)
            top = ties.ranked_within(-f[tensile], ties.force_band(f.min()), NUDGE_PAIRS)
            order = tensile[top].tolist()
            for n, k in enumerate(order):
                if n:  # the try before moved the discs: start again
                    self._restore_at(start, near, q)
                yield nudge, int(k)

    def _restore_at(self, start: dict[str, np.ndarray], near: Any, q: float) -> None:
        """The state ``start`` (a checkpoint between rearrangements), at load q."""
        self.restore(start)
        self._near, self.q = near, q
        self._factorise.forget()

    def rearrange(self, k0: int) -> Rearrangement:
        """Steps 2-3 at fixed load, starting with the opening of pair ``k0`` of A."""
        for item in self._rearranging(self._begin(k0)):
            if isinstance(item, Rearrangement):
                return item
        raise AssertionError("a rearrangement ended without its record")  # pragma: no cover

    def _begin(self, k0: int, same_q: int = 0) -> Cascade:
        """The record of a rearrangement that opens pair ``k0`` of A now."""
        return Cascade(k0=k0, start=pair_rows(self.ai, self.aj, self.ash), w0=self._energy(),
                       same_q=same_q)

    def _rearranging(self, c: Cascade) -> Iterator[Rearrangement | InFlight]:
        """Run the rearrangement ``c`` to its end; yield InFlight every ``resume_every``
        moves (after a fresh column order, so a restored run factorises the same way) and
        then its Rearrangement."""
        self._cascade = c
        every = int(self.options["resume_every"])
        while c.k0 >= 0:
            self._one_move(c)
            if c.k0 >= 0 and c.iterations % every == 0:
                self._factorise.forget()
                self._lu_key = None
                yield InFlight(c.iterations)
        self._cascade = None
        yield self._conclude(c)

    def _one_move(self, c: Cascade) -> None:
        """Move pair ``c.k0`` (step 2), update the record, and pick the next move (step 3)."""
        c.iterations += 1
        if c.iterations > self.move_cap:
            raise LimitError(f"rearrangement at q = {self.q:.6g} did not end within "
                                 f"max_iterations = {self.move_cap} moves")
        pair = pair_of(self.ai, self.aj, self.ash, c.k0)
        w_before, n_rattlers = self._energy(), int(self.rattler.sum())
        steps, minimum = self.move(c.k0, c.direction)
        self.moves_done += 1
        c.path_steps += steps
        c.minima += minimum
        released = int(self.rattler.sum()) - n_rattlers  # at a fold (_release_at_fold)
        c.fold_releases += released > 0
        if w_before - self._energy() > 1e-14 * abs(w_before) or released > 0:
            c.stuck.clear()
            c.seen.clear()
        elif minimum:
            # stopped at once on a fold of C (W has no lower point along it):
            # do not pick that pair again until something else moves
            c.stuck.add(pair)
        elif not self._resolve_tie(pair):
            # a pair closed at once, or W fell by round-off only (a degenerate
            # pivot): fine, unless the same network comes back, which would cycle
            key = network_digest(self.ai, self.aj, self.ash)
            if key in c.seen:
                c.stuck.add(pair)
            c.seen.add(key)
        c.k0, c.direction = self._next_move(self.forces_at(self.q), c.stuck)

    def _conclude(self, c: Cascade) -> Rearrangement:
        """The record of the finished rearrangement ``c``, after releasing its rattlers."""
        if c.stuck:
            raise MechanismError(f"rearrangement at q = {self.q:.6g} is stuck on folds of "
                                 f"the mechanism of pairs {sorted(c.stuck)}")
        # discs left with fewer than three pairs carry no force: released as rattlers, they
        # take their pairs along, open ones included (a frozen pair of such a disc has
        # zero force at the minimum of W where its move stopped)
        self._release()
        if np.any(self.sigma != 0):
            raise MechanismError(f"rearrangement at q = {self.q:.6g} ended in a hypostatic "
                                 f"equilibrium ({int(np.sum(self.sigma != 0))} open pairs "
                                 f"with zero force)")
        f = self.forces_at(self.q)
        # pairs (i, j), or (i, j, n1, n2) in a periodic cell: a pair that leaves through
        # one image and comes back through another is one contact lost and one gained
        start = set(map(tuple, c.start.tolist()))
        rows = pair_rows(self.ai, self.aj, self.ash)
        end = set(map(tuple, rows.tolist()))
        lost = np.array(sorted(start - end), dtype=np.int64).reshape(-1, rows.shape[1])
        gained = np.array(sorted(end - start), dtype=np.int64).reshape(-1, rows.shape[1])
        return Rearrangement(q=self.q, lengths=self.u[-2:].copy(), lost=lost, gained=gained,
                             iterations=c.iterations,
                             diagnostics={"path_steps": float(c.path_steps),
                                          "energy_minima": float(c.minima),
                                          "fold_releases": float(c.fold_releases),
                                          "dW": self._energy() - c.w0,
                                          "min_force": float(f.min()) / self.force_unit,
                                          **({"load_nudge": c.nudge} if c.nudge else {})})

    def _resolve_tie(self, left: tuple[int, ...]) -> bool:
        """``left`` opened and a touching pair closed at once: pick a basis of both.

        With T = A + {left} (one pair more than unknowns) the forces solving
        G_T^T f = g form a line f = (f_A, 0) + lam (w, 1), w = -G_A^-T G_left^T.
        If some lam >= 0 makes every force non-negative, the smallest such lam
        zeroes one pair c of A: A := T - {c} is an equilibrium without any motion
        (a hyperstatic touching set). Returns False if no lam works, or if ``left`` is
        no longer touching (gap above 10 ``newton_tol``): a pair with almost no force
        opens while W falls by round-off only, and put back into A with sigma = 0 it
        would leave u off C by its gap.
        """
        li, lj, lshift = split_pair(left)
        gap = geometry.gaps(self.radii, self.u, np.array([li]), np.array([lj]), lshift)
        if float(gap[0]) > 10 * self.options["newton_tol"]:
            return False
        g = self.load(self.q)[0]
        lu = self.network_lu()
        f = lu.solve(g, trans="T")
        w = -lu.solve(self.g_row(li, lj, take(lshift, 0)), trans="T")
        tol = self.options["force_tol"] * self.force_unit
        neg = f < -tol
        if np.any(neg & (w <= 0)):
            return False
        lam_lo = float(np.max(-f[neg] / w[neg])) if neg.any() else 0.0
        pos = w < 0
        lam_hi = float(np.min(f[pos] / -w[pos])) if pos.any() else np.inf
        if lam_lo > lam_hi:
            return False
        if not neg.any():
            return False
        ratio = -f[neg] / w[neg]  # the lam that zeroes each tensile pair: the largest leaves
        out = int(np.flatnonzero(neg)[ties.largest_within(ratio, ties.force_band(ratio.max()))])
        self._replace_pair(out, li, lj, sigma=float(self.sigma[out]), shift=take(lshift, 0))
        return True

    def _next_move(self, f: np.ndarray, stuck: set[tuple[int, ...]] = frozenset()
                   ) -> tuple[int, float]:
        """The pair of A with the largest driving force and the direction that lowers W.

        A closed pair (sigma = 0) moves only if tensile (it opens); an open
        (frozen) pair moves either way; pairs in ``stuck`` are skipped. Returns
        (-1, 0) when nothing can move.
        """
        tol = self.options["force_tol"] * self.force_unit
        closed = self.sigma == 0
        drive = np.where(closed, np.maximum(-f, 0.0), np.abs(f))
        for pair in stuck:
            drive[matches(self.ai, self.aj, self.ash, pair)] = 0.0
        k = ties.largest_within(drive, ties.force_band(drive.max()))
        if drive[k] <= tol:
            return -1, 0.0
        if self.options["opening"] == "steepest":
            k = steepest_opening(drive, self.network_lu(), tol, int(self.options["pricing"]))
        return k, (1.0 if f[k] < 0 else -1.0)

    def _energy(self) -> float:
        f1, f2 = self.loading.wall_forces(self.q)
        return float(f1 * self.u[-2] + f2 * self.u[-1])
