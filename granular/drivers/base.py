"""The driver protocol shared by GQSM, ASD and MD (docs/stepping.md, the loop's needs).

A driver owns the mechanical state of one sample. It is given a packing in
equilibrium and a loading path, and :meth:`Driver.advance` carries it to a new
value of the loading parameter, yielding one :class:`Rearrangement` per
elementary rearrangement (GQSM, ASD) or per converged increment (MD). The
environment turns those into event records; the driver never sees analysers.
:meth:`Driver.advance_resumable` may also yield :class:`InFlight` markers inside a
long rearrangement: points where :meth:`Driver.checkpoint` resumes in its middle.
Every driver offers the same progress counters (:meth:`Driver.progress`: q, moves done,
moves of the rearrangement in progress), which a report may read from another thread
while :meth:`Driver.advance` runs. A driver whose one step (or reset) is long work without
such points asks :attr:`Driver.should_stop` between its batches of work and, told to
stop, abandons the step whole: it puts its state back as the step found it and raises
:class:`~granular.errors.StopRequested` (MD's relaxation).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from granular.boundary import WALLS, not_yet_supported
from granular.errors import InputError, StopRequested
from granular.loading.base import LoadingPath
from granular.packing import Packing
from granular.tolerances import PACKING_OVERLAP_TOL

#: Largest |q| (units of p) a driver accepts: far beyond any physical load, small
#: enough that loads linear in q keep their precision.
MAX_ABS_Q = 1e3


def is_real(x: Any) -> bool:
    """True for a Python or numpy real number (not a bool, a string or an array)."""
    return not isinstance(x, bool) and isinstance(x, (int, float, np.integer, np.floating))


def check_positive(driver: str, key: str, value: Any) -> None:
    """InputError unless option ``key`` is a positive finite real number (not a bool)."""
    if not is_real(value) or not (np.isfinite(value) and value > 0):
        raise InputError(f"{driver} option {key} must be positive and finite, got {value!r}")


def check_count(driver: str, key: str, value: Any, least: int = 1) -> None:
    """InputError unless option ``key`` is an integer >= ``least`` (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
        raise InputError(f"{driver} option {key} must be an integer >= {least}, got {value!r}")


def check_load_parameter(what: str, q: Any, p: float = 1.0) -> float:
    """``q`` as a float; InputError unless it is a real number with |q| <= MAX_ABS_Q p
    (``p`` the pressure of the loading path: q is a stress, in the units of p)."""
    if not is_real(q) and not (isinstance(q, np.ndarray) and q.shape == ()):
        raise InputError(f"{what} must be a number, got {q!r}")
    q = float(q)
    if not (np.isfinite(q) and abs(q) <= MAX_ABS_Q * p):
        raise InputError(f"{what} must be finite with |q| <= {MAX_ABS_Q:g} p "
                         f"(= {MAX_ABS_Q * p:g} at p = {p:g}), got {q:g}")
    return q


@dataclass(frozen=True)
class Rearrangement:
    """One move between two equilibria, as seen from outside the driver.

    ``q`` the loading parameter at which it happened; ``lengths`` (2,) the box
    after it; ``lost`` and ``gained`` (k, 2) int arrays of contact pairs (codes of
    :mod:`granular.geometry`; (k, 4) rows (i, j, n1, n2) in a periodic cell for a driver
    with :attr:`Driver.image_shifts`); ``iterations`` the number of open/close cycles
    (GQSM steps 2-3) it took; ``diagnostics`` solver figures (floats).
    """

    q: float
    lengths: np.ndarray
    lost: np.ndarray
    gained: np.ndarray
    iterations: int = 1
    diagnostics: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class InFlight:
    """Yielded by :meth:`Driver.advance_resumable` between two moves of a rearrangement.

    At this point :meth:`Driver.checkpoint` holds the rearrangement in progress, and a
    driver restored from it finishes that rearrangement exactly as the uninterrupted one
    would have. ``moves`` counts the moves of the rearrangement so far.
    """

    moves: int


@dataclass(frozen=True)
class Progress:
    """A driver's progress counters, as a report shows them (:meth:`Driver.progress`).

    ``q`` the loading parameter the driver has reached; ``moves`` the moves (GQSM: the
    open/close cycles of its steps 2-3) since :meth:`Driver.reset`, those before a
    checkpoint included after :meth:`Driver.restore`, or None for a driver that does not
    count moves; ``cascade`` the moves of the rearrangement in progress, the one under
    way included (0 between rearrangements). Events are counted by the environment
    (:attr:`granular.env.BiaxialEnv.n_events`), which sees every one.
    """

    q: float
    moves: int | None = None
    cascade: int = 0


@dataclass(frozen=True)
class DriverState:
    """A snapshot of the driver: configuration, force-carrying contacts and their forces.

    ``u`` (2N + 2,) float64; ``i``, ``j`` (N_c,) int64 contact pairs; ``forces``
    (N_c,) float64 normal forces; ``q`` the loading parameter; ``overlap_tol``
    the largest overlap (disc-disc or disc-wall, in units of the largest
    diameter, as :class:`~granular.packing.Packing` counts it) the state may
    show: the rigid drivers' closure accuracy, the ASD's declared rattler
    overlap, or for soft contacts the elastic overlap f / K_N of the largest force.
    """

    u: np.ndarray
    i: np.ndarray
    j: np.ndarray
    forces: np.ndarray
    q: float
    overlap_tol: float = PACKING_OVERLAP_TOL


class Driver(ABC):
    """Base class of all drivers. Subclasses set ``name`` and implement the hooks.

    Life cycle: ``reset(packing, loading)`` once, then ``advance(q)`` any number
    of times with q going up or down (``supports_unloading``), ``state()`` for a
    snapshot, ``checkpoint()`` / ``restore()`` to resume exactly, ``progress()`` for the
    counters of a progress report (at any time, from any thread).
    """

    name: ClassVar[str] = ""
    supports_unloading: ClassVar[bool] = True
    #: Default options and their meaning; ``__init__`` rejects unknown keys.
    defaults: ClassVar[dict[str, Any]] = {}
    #: The boundaries (:mod:`granular.boundary`) of the packings this driver deforms.
    boundaries: ClassVar[tuple[str, ...]] = (WALLS,)
    #: True when the pairs of the driver's periodic events name the image: rows
    #: (i, j, n1, n2) of disc i and the image of disc j shifted by (n1, n2) cells, where
    #: a walled event (or a driver without this) has rows (i, j).
    image_shifts: ClassVar[bool] = False
    #: Moves since :meth:`reset` (those before a checkpoint included after
    #: :meth:`restore`); a driver that counts its moves sets it in ``reset``, the others
    #: leave it None.
    moves_done: int | None = None
    #: The stop request of the run in progress, asked by :meth:`check_stop`; set by the
    #: environment for the length of :meth:`~granular.env.BiaxialEnv.run_to` and of a
    #: reset given a ``stop`` (None: no request can come).
    should_stop: Callable[[], bool] | None = None

    def __init__(self, **options: Any):
        unknown = set(options) - set(self.defaults)
        if unknown:
            raise InputError(f"driver {self.name!r} has no option(s) {sorted(unknown)}; "
                             f"known: {sorted(self.defaults)}")
        self.given = dict(options)  # the options set by the caller, defaults left out
        self.options = {**self.defaults, **options}
        self.validate_options(self.options)
        self.loading: LoadingPath | None = None
        self.q = 0.0

    def validate_options(self, options: dict[str, Any]) -> None:
        """Raise InputError for an option out of range (override in subclasses)."""
        return None

    def check_stop(self) -> None:
        """Raise :class:`~granular.errors.StopRequested` if :attr:`should_stop` answers
        True. A driver calls it between two batches of the work of one step (one Python
        call, no more) and, when it raises, puts back the state the step started from
        before letting it go on: a step abandoned this way has changed nothing. It must
        not be called after the step has yielded a :class:`Rearrangement`."""
        if self.should_stop is not None and self.should_stop():
            raise StopRequested(f"driver {self.name!r}: stopped on request inside a step or reset")

    def check_reset(self, packing: Any, loading: Any, q: Any) -> float:
        """Validate the arguments of :meth:`reset` before any state changes; returns q."""
        if not isinstance(packing, Packing):
            raise InputError(f"driver {self.name!r}: reset needs a Packing, got "
                             f"{type(packing).__name__}")
        self.check_boundary(packing)
        if not isinstance(loading, LoadingPath):
            raise InputError(f"driver {self.name!r}: reset needs a LoadingPath, got "
                             f"{type(loading).__name__}")
        loading.check_driver(self.name)
        return check_load_parameter("the starting q", q, loading.p)

    def check_boundary(self, packing: Packing) -> None:
        """InputError unless ``packing.boundary`` is one of :attr:`boundaries`."""
        if packing.boundary not in self.boundaries:
            raise not_yet_supported(f"the {self.name} driver (the packing has "
                                    f"boundary={packing.boundary!r})")

    def check_target(self, q_target: Any) -> float:
        """Validate the argument of :meth:`advance`: InputError before reset or for a bad q."""
        if self.loading is None:
            raise InputError(f"driver {self.name!r}: call reset(packing, loading) before advance")
        return check_load_parameter("q_target", q_target, self.loading.p)

    @abstractmethod
    def reset(self, packing: Packing, loading: LoadingPath, q: float = 0.0) -> None:
        """Start from ``packing``, an equilibrium under ``loading`` at parameter ``q``."""

    def reset_to_restore(self, packing: Packing, loading: LoadingPath) -> None:
        """Get ready for :meth:`restore` of a checkpoint of a run started from ``packing``
        under ``loading`` (what the environment calls to resume). By default
        :meth:`reset` at q = 0; a driver whose reset does work that the restore replaces
        (MD's relaxation) skips it, with the same run after the restore, bit for bit."""
        self.reset(packing, loading, 0.0)

    @abstractmethod
    def advance(self, q_target: float) -> Iterator[Rearrangement]:
        """Move to ``q_target``, yielding each rearrangement in order of q."""

    def advance_resumable(self, q_target: float) -> Iterator[Rearrangement | InFlight]:
        """:meth:`advance`, with :class:`InFlight` markers between two moves of a long
        rearrangement where :meth:`checkpoint` resumes inside it (what the environment
        calls). The run must be the same as with :meth:`advance`. By default there are
        no such points."""
        return self.advance(q_target)

    @property
    def moves_in_rearrangement(self) -> int:
        """Moves of the rearrangement in progress, the one under way included (0 between
        rearrangements, and for a driver that does not count moves)."""
        return 0

    def progress(self) -> Progress:
        """The counters of a progress report: q, :attr:`moves_done` and
        :attr:`moves_in_rearrangement`. Cheap, and safe to call from another thread while
        :meth:`advance` runs (the values may be one move apart)."""
        moves = self.moves_done
        return Progress(float(self.q), None if moves is None else int(moves),
                        int(self.moves_in_rearrangement))

    @abstractmethod
    def state(self) -> DriverState:
        """The current configuration, contacts and forces."""

    def box_lengths(self) -> np.ndarray:
        """(L1, L2) of the current configuration, also inside a rearrangement (where the
        environment checks for the sample's failure). By default from :meth:`state`; a
        driver that yields InFlight overrides it with a copy that computes nothing."""
        return np.asarray(self.state().u, dtype=np.float64)[-2:].copy()

    def checkpoint(self) -> dict[str, np.ndarray]:
        """Arrays from which :meth:`restore` rebuilds this exact state (override)."""
        raise NotImplementedError(f"driver {self.name!r} cannot checkpoint")

    def restore(self, data: dict[str, np.ndarray]) -> None:
        """Inverse of :meth:`checkpoint` (after ``reset`` with the same packing)."""
        raise NotImplementedError(f"driver {self.name!r} cannot restore")
