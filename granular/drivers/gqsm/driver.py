"""The GQSM driver (docs/gqsm.md): its options, state and checkpoints.

:class:`GQSMDriver` puts together the parts of the package: the network's linear algebra
(:mod:`~granular.drivers.gqsm.linalg`), the cascade (:mod:`~granular.drivers.gqsm.cascade`),
the path following (:mod:`~granular.drivers.gqsm.path`), the closure search
(:mod:`~granular.drivers.gqsm.closure`) and the rattlers
(:mod:`~granular.drivers.gqsm.rattlers`). It holds the state they share: the
configuration ``u``, the network A (``ai``, ``aj`` sorted by pair, in a periodic cell
with the image shifts ``ash``, :mod:`~granular.drivers.gqsm.pairs`; gap targets
``sigma``), the rattler flags and the unknowns of the network (in a periodic cell the
first non-rattler disc pinned, :func:`granular.statics.network_dofs`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from granular import geometry
from granular.boundary import PERIODIC, WALLS
from granular.drivers.base import Driver, DriverState, check_count, check_positive
from granular.drivers.gqsm.cascade import Cascade, Rearranging
from granular.drivers.gqsm.closure import ClosureSearch
from granular.drivers.gqsm.linalg import KeptOrdering, NetworkAlgebra
from granular.drivers.gqsm.pairs import pair_keys, pair_order, take
from granular.drivers.gqsm.path import PathFollowing
from granular.drivers.gqsm.rattlers import RattlerHandling
from granular.drivers.gqsm.updates import SwapChain
from granular.drivers.obstacles import Pusher
from granular.errors import ConvergenceError, InputError
from granular.loading.base import LoadingPath
from granular.packing import Packing
from granular.statics import network_dofs, rattlers, refuse_spanning_chain

#: Unless ``max_iterations`` is given, a rearrangement may take this many moves per disc
#: when that is more than the option's default. Only a guard: every move lowers W or is
#: a degenerate pivot guarded against cycling, so a cascade ends. The largest cascade of
#: a sample grows as N^2.39 (4.7, 11.4 and 21.3 moves per disc on average at N = 1024,
#: 1936 and 3025; benchmarks/ensembles/cost.py), and one of N = 4900 passed 50 per disc,
#: so the cap leaves a factor 8 at N = 4900. A cascade this long resumes from inside.
MOVES_PER_DISC = 400
#: Values of the ``opening`` option: which tensile pair step 3 opens (largest traction, as
#: in the paper, or :func:`steepest_opening`).
OPENINGS = ("traction", "steepest")


class GQSMDriver(Rearranging, PathFollowing, ClosureSearch, RattlerHandling, NetworkAlgebra,
                 Driver):
    """Exact-geometry GQSM. Options (lengths in units of the largest diameter):

    ``contact_tol`` gap below which a pair counts as a contact at reset (1e-9);
    ``newton_tol`` closure tolerance on |h| (1e-13); ``force_tol`` forces above
    -force_tol * p<d> count as compressive (1e-12); ``max_move`` largest
    displacement of any disc in one path step (0.05); ``margin`` width of the
    neighbour search for closing pairs (0.2, above 2 sqrt(2) max_move);
    ``max_iterations`` open/close cycles allowed in one rearrangement (100000; when not
    given, :data:`MOVES_PER_DISC` N if that is more);
    ``max_path_steps`` path steps allowed in one opening (100000);
    ``opening`` which tensile pair step 3 opens: ``"traction"`` the largest traction (the
    paper's prescription) or ``"steepest"`` the steepest descent of W per unit
    displacement among the ``pricing`` (16) largest (:func:`steepest_opening`);
    ``resume_every`` moves between two points inside a rearrangement where
    :meth:`advance_resumable` yields :class:`~granular.drivers.base.InFlight` and
    :meth:`checkpoint` can resume (500; each such point starts a fresh column order, as an
    event does); ``max_nudge`` the largest step of q past a degenerate event (several
    forces vanishing at once) with which a failed rearrangement is tried again, in units
    of p (1e-5; 0: never, :meth:`_rearranging_nudged`).

    ``moves_done`` counts the moves (iterations of steps 2-3) since :meth:`reset`, those
    before a checkpoint included after :meth:`restore`, and ``moves_in_rearrangement``
    those of the rearrangement in progress; both grow inside a long cascade, so another
    thread can report progress from them.
    """

    name = "gqsm"
    boundaries = (WALLS, PERIODIC)
    image_shifts = True
    defaults: dict[str, Any] = {"contact_tol": 1e-9, "newton_tol": 1e-13, "force_tol": 1e-12,
                                "max_move": 0.05, "margin": 0.2, "max_iterations": 100_000,
                                "max_path_steps": 100_000, "opening": "traction",
                                "pricing": 16, "resume_every": 500, "max_nudge": 1e-5}

    def validate_options(self, options: dict[str, Any]) -> None:
        """Each tolerance finite and positive; margin > 2 sqrt(2) max_move; counts >= 1."""
        for key in ("contact_tol", "newton_tol", "force_tol", "max_move", "margin"):
            check_positive("gqsm", key, options[key])
        if options["margin"] <= 2.0 * np.sqrt(2.0) * options["max_move"]:
            raise InputError("gqsm option margin must exceed 2 sqrt(2) * max_move (a path "
                             "step changes a gap by up to that much)")
        for key in ("max_iterations", "max_path_steps", "pricing", "resume_every"):
            check_count("gqsm", key, options[key])
        nudge = options["max_nudge"]
        if isinstance(nudge, bool) or not isinstance(nudge, (int, float)) or not (
                0.0 <= nudge < np.inf):
            raise InputError(f"gqsm option max_nudge must be a finite number >= 0, got "
                             f"{nudge!r}")
        if options["opening"] not in OPENINGS:
            raise InputError(f"gqsm option opening must be one of {', '.join(OPENINGS)}, "
                             f"got {options['opening']!r}")

    def reset(self, packing: Packing, loading: LoadingPath, q: float = 0.0) -> None:
        """Take ``packing`` as the isostatic equilibrium under ``loading`` at ``q``."""
        q = self.check_reset(packing, loading, q)
        self.loading = loading
        self.radii = packing.radii.copy()
        self._lu_key: tuple[bytes, ...] | None = None  # G_A depends on the radii too
        self._near: tuple[np.ndarray, ...] | None = None  # (u, i, j, shift or None)
        self._pusher: tuple[object, np.ndarray, Pusher] | None = None
        self.periodic = packing.periodic
        self._pair_gaps: dict[int, tuple[np.ndarray, np.ndarray, geometry.PairGaps]] = {}
        self._akeys: tuple[Any, ...] | None = None  # (ai, aj, ash, their pair keys)
        self._split: tuple[Any, ...] | None = None  # the near pairs split (_near_split)
        self._factorise = KeptOrdering()
        self._chain = SwapChain(self._factorise)
        self._cascade: Cascade | None = None  # the rearrangement in progress
        self.moves_done = 0
        self.n = packing.n
        self.u = packing.dofs.copy()
        self.q = float(q)
        self.force_unit = loading.p * packing.mean_diameter
        tol = self.options["contact_tol"] * 2.0 * float(self.radii.max())
        if self.periodic:
            self._check_cell(packing.lengths)
        i, j, shift = geometry.find_contact_pairs(self.radii, packing.positions,
                                                  packing.lengths, tol, self.periodic)
        rat = rattlers(self.n, i, j)
        refuse_spanning_chain("gqsm", self.n, i, j, shift, rat)
        keep = ~rat[i] & ((j < 0) | ~rat[np.maximum(j, 0)])
        self._set_network(i[keep], j[keep], rat, shift=take(shift, keep))
        if len(self.ai) != len(self.dofs):
            rule = "2N', one disc pinned" if self.periodic else "2N' + 2"
            raise InputError(f"gqsm needs an isostatic packing: {len(self.ai)} contacts for "
                             f"{len(self.dofs)} unknowns ({rule})")
        try:
            self.newton(self.ai, self.aj, shift=self.ash)
            f = self.forces_at(self.q)
        except ConvergenceError as exc:  # singular G_A: a mechanism with a self-stress
            raise InputError(f"gqsm needs an isostatic packing: {len(self.ai)} contacts for "
                             f"{len(self.dofs)} unknowns, but {exc}") from None
        if f.min() <= -self.options["force_tol"] * self.force_unit:
            raise InputError(f"packing is not an equilibrium under this load at q = {q}: "
                             f"min force {f.min() / self.force_unit:.3g} p<d>")

    def _check_cell(self, lengths: np.ndarray) -> None:
        """InputError for a periodic cell in which a disc could meet its own image within
        the pair search: each length must exceed the largest diameter plus ``margin``."""
        reach = 2.0 * float(self.radii.max()) + float(self.options["margin"])
        if not float(np.min(lengths)) > reach:
            raise InputError(f"gqsm: periodic cell lengths {np.asarray(lengths).tolist()} "
                             f"must exceed the largest diameter plus margin ({reach:.6g}): "
                             f"a disc would meet its own image")

    @property
    def moves_in_rearrangement(self) -> int:
        """Moves of the rearrangement in progress, the one under way included (0 between
        rearrangements)."""
        cascade = self._cascade
        return 0 if cascade is None else int(cascade.iterations)

    @property
    def move_cap(self) -> int:
        """Moves allowed in one rearrangement: ``max_iterations`` as given, else the larger
        of its default and :data:`MOVES_PER_DISC` N. (The default itself stays as it was:
        an event log stores the options with their defaults, and a run resumes only with
        the same ones.)"""
        cap = int(self.options["max_iterations"])
        return cap if "max_iterations" in self.given else max(cap, MOVES_PER_DISC * self.n)

    def _set_network(self, i: np.ndarray, j: np.ndarray, rattler: np.ndarray,
                     sigma: np.ndarray | None = None, shift: np.ndarray | None = None) -> None:
        """Store A (sorted by pair), its gap targets sigma (default 0) and the rattlers;
        ``shift`` the image shifts of the pairs (a periodic cell; None between walls)."""
        if self.periodic and shift is None:
            raise ValueError("a periodic network needs the image shifts of its pairs")
        shift = None if shift is None else np.asarray(shift, np.int64).reshape(-1, 2)
        order = pair_order(i, j, shift)
        self.ai, self.aj = i[order].astype(np.int64), j[order].astype(np.int64)
        self.ash = take(shift, order)
        self.sigma = np.zeros(len(i)) if sigma is None else np.asarray(sigma, float)[order]
        self.rattler = rattler.copy()
        self.dofs = network_dofs(self.n, rattler, self.periodic)
        self._factorise.forget()  # called at a start, a recruit or a release: new unknowns
        self._columns = np.full(2 * self.n + 2, -1, dtype=np.int64)
        self._columns[self.dofs] = np.arange(len(self.dofs))

    def _keys(self) -> np.ndarray:
        """The pair keys of A (:func:`~granular.drivers.gqsm.pairs.pair_keys`; sorted, as A
        is), computed once per network: A's arrays are replaced, never edited."""
        kept = self._akeys
        if kept is None or kept[0] is not self.ai or kept[1] is not self.aj \
                or kept[2] is not self.ash:
            kept = self._akeys = (self.ai, self.aj, self.ash,
                                  pair_keys(self.n, self.ai, self.aj, self.ash))
        return kept[3]

    def _replace_pair(self, k: int, i: int, j: int, sigma: float = 0.0,
                      shift: np.ndarray | None = None) -> None:
        """Pair k of A becomes (i, j) (image ``shift`` (2,) in a periodic cell) with gap
        target ``sigma``; A stays sorted by pair (as :meth:`_set_network` sorts it) and the
        unknowns do not change."""
        keep = np.ones(len(self.ai), dtype=bool)
        keep[k] = False
        ai, aj, sg, sh = self.ai[keep], self.aj[keep], self.sigma[keep], take(self.ash, keep)
        keys = self._keys()[keep]
        new_shift = None if sh is None else np.asarray(shift, np.int64).reshape(1, 2)
        key = pair_keys(self.n, np.array([i]), np.array([j]), new_shift)[0]
        pos = int(np.searchsorted(keys, key))
        self.ai, self.aj = np.insert(ai, pos, i), np.insert(aj, pos, j)
        if sh is not None:
            self.ash = np.insert(sh, pos, new_shift[0], axis=0)
        self.sigma = np.insert(sg, pos, sigma)
        self._akeys = (self.ai, self.aj, self.ash, np.insert(keys, pos, key))

    def state(self) -> DriverState:
        """Configuration, the contacts of A and their forces at the current q."""
        return DriverState(self.u.copy(), self.ai.copy(), self.aj.copy(), self.forces_at(self.q),
                           self.q)

    def box_lengths(self) -> np.ndarray:
        """(L1, L2) now: a copy of the last two entries of u (no force solve)."""
        return self.u[-2:].copy()

    def checkpoint(self) -> dict[str, np.ndarray]:
        """u, A, rattlers and q: everything the next step depends on (and ``moves_done``,
        for progress reports). Taken at an
        :class:`~granular.drivers.base.InFlight`, also the rearrangement in progress
        (``cascade_*``) and the pair search it uses (``near_*``)."""
        out = {"u": self.u.copy(), "ai": self.ai.copy(), "aj": self.aj.copy(),
               "rattler": self.rattler.copy(), "sigma": self.sigma.copy(),
               "q": np.array(self.q), "moves_done": np.array(self.moves_done)}
        if self.ash is not None:  # a periodic cell: the image shifts of A's pairs
            out["ash"] = self.ash.copy()
        if self._cascade is not None:
            out.update(self._cascade.to_arrays())
            if self._near is not None:
                out.update({"near_u": self._near[0].copy(), "near_i": self._near[1].copy(),
                            "near_j": self._near[2].copy()})
                if self._near[3] is not None:
                    out["near_shift"] = self._near[3].copy()
        return out

    def restore(self, data: dict[str, np.ndarray]) -> None:
        """Inverse of :meth:`checkpoint`."""
        self.u = np.array(data["u"], dtype=np.float64)
        self.q = float(np.asarray(data["q"]))
        self.moves_done = int(np.asarray(data.get("moves_done", 0)))  # absent before 2026-12-13
        if self.periodic and "ash" not in data:
            raise InputError("gqsm: this checkpoint holds no image shifts (a walled run's); "
                             "the packing is periodic")
        self._set_network(np.asarray(data["ai"]), np.asarray(data["aj"]),
                          np.asarray(data["rattler"], dtype=bool), np.asarray(data["sigma"]),
                          shift=np.asarray(data["ash"]) if self.periodic else None)
        self._lu_key = None
        self._cascade = Cascade.from_arrays(data) if "cascade_counts" in data else None
        self._near = None
        if self._cascade is not None and "near_u" in data:
            self._near = (np.array(data["near_u"], dtype=np.float64),
                          np.array(data["near_i"], dtype=np.int64),
                          np.array(data["near_j"], dtype=np.int64),
                          np.array(data["near_shift"], dtype=np.int64).reshape(-1, 2)
                          if self.periodic else None)
