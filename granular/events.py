"""Event records and the notification bus between the stepping loop and its observers.

The environment (:mod:`granular.env`) turns each :class:`~granular.drivers.Rearrangement`
a driver yields into an :class:`Event`: the rearrangement plus the strain and
load-energy increments since the previous event, as computed by the loading path
from the box lengths. Observers (analysers, the HDF5 event log) never see the
driver; they receive three kinds of notification through an :class:`EventBus`:

``on_reset(snapshot)``
    a new run starts (or resumes) from the state in a :class:`Snapshot`;
``on_event(event)``
    one :class:`Event`, in order of occurrence;
``on_step(record)``
    one environment step ended; :class:`StepRecord` carries the state after it;
``on_checkpoint(snapshot)``
    inside a step (a long rearrangement in progress), a :class:`Snapshot` with a
    checkpoint from which the run resumes there; only for observers that want
    checkpoints.

The loop builds one object per notification and hands that same object to every
observer (HOOMD-blue and OpenMM do the same with their snapshots and reporters):
a driver's state is copied to the host once per report, not once per observer.
All arrays in these records are read-only, so sharing them is safe.

Attachment is owned by the base class: :meth:`EventBus.attach` refuses an observer
that is already attached (to this bus or another one), and subclasses of
:class:`Observer` only override the ``on_*`` hooks. Nothing here imports
gymnasium.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from granular.boundary import WALLS
from granular.errors import InputError
from granular.loading.base import LoadingPath, Strains
from granular.packing import Packing
from granular.tolerances import PACKING_OVERLAP_TOL

if TYPE_CHECKING:  # pragma: no cover
    from granular.drivers.base import Rearrangement


def _frozen(a: Any, dtype: Any, shape_tail: tuple[int, ...] | None = None) -> np.ndarray:
    """A read-only copy of ``a`` as ``dtype``; pair arrays stay (k, 2) even when empty."""
    arr = np.array(a, dtype=dtype, copy=True)
    if shape_tail is not None:
        arr = arr.reshape((-1, *shape_tail))
    arr.setflags(write=False)
    return arr


def _pair_tail(a: Any) -> tuple[int]:
    """(4,) for pair rows (i, j, n1, n2) of a periodic cell, else (2,)."""
    shape = np.shape(a)
    return (4,) if len(shape) == 2 and shape[1] == 4 else (2,)


def _same(a: Any, b: Any) -> bool:
    """Equality for record fields: arrays element-wise, floats with NaN == NaN."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


@dataclass(frozen=True, eq=False)
class Event:
    """One elementary rearrangement between two equilibria (docs/stepping.md, "Events").

    Scalars are float64 in units of p (``q``, ``dq``), dimensionless (strains) or
    per unit initial box area L1^0 L2^0 (``dW``):

    ``index``
        position in the run (0, 1, 2, ... since reset, continued on resume);
    ``step``
        the environment step (1-based) during which it happened;
    ``q``
        loading parameter at which the rearrangement took place;
    ``dq``
        q minus the q of the previous event (or of the reset for the first one);
        > 0 when loading, < 0 when unloading;
    ``deps11``, ``deps22``, ``deps_v``
        strain increments of the rearrangement (positive in compression,
        ``deps_v = -deps11 - deps22``, so dilation is positive);
    ``dW``
        change of the load potential during the rearrangement at fixed q, from
        :meth:`~granular.loading.base.LoadingPath.work_increment`
        (biaxial: p d eps_v - q d eps22). Negative for a dissipative move;
    ``lost``, ``gained``
        (k, 2) int64: contact pairs (i, j) that opened and closed, with the wall
        codes of :mod:`granular.geometry`; ``c = len(lost)`` in the paper. In a periodic
        cell a driver that names images (GQSM) gives (k, 4) rows (i, j, n1, n2): disc i
        and the image of disc j shifted by (n1, n2) cells;
    ``iterations``
        number of open/close cycles (GQSM steps 2-3) the driver needed;
    ``diagnostics``
        solver figures reported by the driver (name -> float).

    Equality compares every field, arrays element-wise; events are not hashable.
    """

    index: int
    step: int
    q: float
    dq: float
    deps11: float
    deps22: float
    deps_v: float
    dW: float
    lost: np.ndarray
    gained: np.ndarray
    iterations: int = 1
    diagnostics: Mapping[str, float] = field(default_factory=dict)

    #: Scalar fields, in the order of the event-log columns.
    scalar_fields: ClassVar[tuple[str, ...]] = (
        "step", "q", "dq", "deps11", "deps22", "deps_v", "dW", "iterations")

    def __post_init__(self) -> None:
        for name in ("index", "step", "iterations"):
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("q", "dq", "deps11", "deps22", "deps_v", "dW"):
            object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "lost", _frozen(self.lost, np.int64, _pair_tail(self.lost)))
        object.__setattr__(self, "gained", _frozen(self.gained, np.int64,
                                                   _pair_tail(self.gained)))
        object.__setattr__(self, "diagnostics", dict(self.diagnostics))

    @property
    def n_lost(self) -> int:
        """Number of contacts lost, c in the paper."""
        return int(self.lost.shape[0])

    @property
    def n_gained(self) -> int:
        """Number of contacts gained."""
        return int(self.gained.shape[0])

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Event):
            return NotImplemented
        return all(_same(getattr(self, k), getattr(other, k))
                   for k in self.__dataclass_fields__)

    __hash__ = None  # type: ignore[assignment]

    @classmethod
    def from_rearrangement(cls, r: Rearrangement, *, index: int, step: int, q_prev: float,
                           lengths_prev: np.ndarray, loading: LoadingPath) -> Event:
        """The event of rearrangement ``r``, given the q and box lengths before it.

        Strain increments are differences of the loading path's strain measures
        (relative to its L^0), so that the strains of the final state are the sum
        of the event increments up to round-off; ``dW`` is the loading path's
        work increment at q = ``r.q``.
        """
        before = loading.strains(np.asarray(lengths_prev, dtype=np.float64))
        after = loading.strains(np.asarray(r.lengths, dtype=np.float64))
        d = Strains(after.eps11 - before.eps11, after.eps22 - before.eps22,
                    after.eps_v - before.eps_v)
        q = float(r.q)
        return cls(index=index, step=step, q=q, dq=q - float(q_prev), deps11=d.eps11,
                   deps22=d.eps22, deps_v=d.eps_v, dW=float(loading.work_increment(q, d)),
                   lost=r.lost, gained=r.gained, iterations=r.iterations,
                   diagnostics=r.diagnostics)


@dataclass(frozen=True, eq=False)
class Snapshot:
    """The state of the run at one notification, shared by every observer.

    ``step`` steps done since reset (0 at reset); ``n_events`` events so far;
    ``q`` loading parameter; ``radii`` (N,) and ``u`` (2N + 2,) float64, the
    configuration (x_1, y_1, ..., L1, L2); ``contacts`` (N_c, 2) int64 and
    ``forces`` (N_c,) float64, the force-carrying contacts and their normal
    forces; ``lengths0`` (2,) the reference lengths L^0; ``strains`` and ``W``
    (sum of the events' dW since reset) as in the observation; ``metadata`` the
    sample's provenance; ``run`` the run options (driver, driver_options,
    loading, p, max_dq); ``resumed`` True when the run continues from a
    checkpoint (the events before it were sent to other observers, earlier);
    ``checkpoint`` the environment's checkpoint arrays of this state when an
    attached observer asked for them (``wants_checkpoint``) and the driver can
    checkpoint, else None; ``overlap_tol`` the overlap the driver's state may
    show (see :class:`~granular.drivers.base.DriverState`), used by :attr:`packing`;
    ``boundary`` the sample's boundary (:mod:`granular.boundary`), also used there;
    ``start_u`` in the snapshot of a reset, the configuration of the sample the run
    started from (:attr:`start_packing`), which a driver's reset may have moved (MD's
    soft relaxation), else None.
    """

    step: int
    n_events: int
    q: float
    radii: np.ndarray
    u: np.ndarray
    contacts: np.ndarray
    forces: np.ndarray
    lengths0: np.ndarray
    strains: Strains
    W: float
    metadata: Mapping[str, Any] = field(default_factory=dict)
    run: Mapping[str, Any] = field(default_factory=dict)
    resumed: bool = False
    checkpoint: Mapping[str, np.ndarray] | None = None
    overlap_tol: float = PACKING_OVERLAP_TOL
    boundary: str = WALLS
    start_u: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.checkpoint is not None:
            frozen = {}
            for key, value in self.checkpoint.items():
                arr = np.array(value, copy=True)
                arr.setflags(write=False)
                frozen[key] = arr
            object.__setattr__(self, "checkpoint", frozen)
        object.__setattr__(self, "radii", _frozen(self.radii, np.float64))
        object.__setattr__(self, "u", _frozen(self.u, np.float64))
        object.__setattr__(self, "contacts", _frozen(self.contacts, np.int64, (2,)))
        object.__setattr__(self, "forces", _frozen(self.forces, np.float64))
        object.__setattr__(self, "lengths0", _frozen(self.lengths0, np.float64))

    @property
    def lengths(self) -> np.ndarray:
        """(2,) float64: the box lengths (L1, L2)."""
        return self.u[-2:]

    @property
    def n_contacts(self) -> int:
        """Number of force-carrying contacts N_c."""
        return int(self.contacts.shape[0])

    @cached_property
    def packing(self) -> Packing:
        """The state as a :class:`~granular.packing.Packing` (built on first use, then shared)."""
        return self._as_packing(self.u, self.overlap_tol)

    @property
    def start_packing(self) -> Packing:
        """The sample the run started from (``start_u``; :attr:`packing` where there is
        none), with the metadata of :attr:`packing`: what an event log keeps as its
        sample, and a resumed run is checked against."""
        if self.start_u is None:
            return self.packing
        return self._as_packing(_frozen(self.start_u, np.float64), PACKING_OVERLAP_TOL)

    def _as_packing(self, u: np.ndarray, overlap_tol: float) -> Packing:
        meta = {**self.metadata, "q": self.q, "lengths0": self.lengths0.tolist()}
        return Packing(self.radii, u[:-2].reshape(-1, 2), u[-2:], meta, overlap_tol,
                       boundary=self.boundary)


@dataclass(frozen=True, eq=False)
class StepRecord:
    """What happened in one environment step, sent to observers after it.

    ``step`` index of the step (1-based); ``dq`` the requested increment;
    ``q``, ``strains``, ``W``, ``n_contacts`` the observation after it;
    ``events`` the events of the step in order; ``n_events`` the total number
    of events since reset; ``snapshot`` the state after the step (the same
    object for every observer, with its ``checkpoint`` when one was asked for);
    ``failure`` the driver's message when it gave up (then ``terminated`` was
    True).
    """

    step: int
    dq: float
    q: float
    strains: Strains
    W: float
    n_contacts: int
    events: tuple[Event, ...]
    n_events: int
    snapshot: Snapshot
    failure: str | None = None

    @property
    def checkpoint(self) -> Mapping[str, np.ndarray] | None:
        """The checkpoint of the state after the step (``snapshot.checkpoint``)."""
        return self.snapshot.checkpoint


class Observer:
    """Receives the notifications of a run. Subclasses override the ``on_*`` hooks.

    Attaching and detaching is the business of :class:`EventBus`; an observer
    can be attached to one bus at a time. Set ``wants_checkpoint = True`` to get
    the environment's checkpoint arrays in every :class:`Snapshot`.
    """

    wants_checkpoint: ClassVar[bool] = False

    @property
    def attached(self) -> bool:
        """True while the observer is attached to a bus."""
        return getattr(self, "_bus", None) is not None

    def on_reset(self, snapshot: Snapshot) -> None:
        """A run starts (or resumes) from ``snapshot``."""

    def on_event(self, event: Event) -> None:
        """One event, in order."""

    def on_step(self, record: StepRecord) -> None:
        """A step ended."""

    def on_checkpoint(self, snapshot: Snapshot) -> None:
        """Inside a step: ``snapshot.checkpoint`` resumes the run here. ``step`` and
        ``n_events`` count the steps and events done, ``q`` is the q of the rearrangement
        in progress; the events so far came through ``on_event``."""

    def on_close(self) -> None:
        """The observer is detached or the environment closed: finish up."""


class EventBus:
    """The ordered list of attached observers and the fan-out of notifications."""

    def __init__(self, observers: Iterable[Observer] = ()):
        self._observers: list[Observer] = []
        for obs in observers:
            self.attach(obs)

    @property
    def observers(self) -> tuple[Observer, ...]:
        """The attached observers, in order of attachment (= order of notification)."""
        return tuple(self._observers)

    @property
    def wants_checkpoint(self) -> bool:
        """True if any attached observer asked for checkpoints."""
        return any(o.wants_checkpoint for o in self._observers)

    def attach(self, observer: Observer) -> None:
        """Add ``observer``; InputError if it is not an Observer or is attached already."""
        if not isinstance(observer, Observer):
            raise InputError(f"{observer!r} is not a granular.events.Observer (or Analyser)")
        bus = getattr(observer, "_bus", None)
        if bus is self:
            raise InputError(f"{observer!r} is already attached to this environment")
        if bus is not None:
            raise InputError(f"{observer!r} is already attached to another environment; "
                             "detach it there first")
        observer._bus = self  # type: ignore[attr-defined]
        self._observers.append(observer)

    def detach(self, observer: Observer) -> None:
        """Remove ``observer`` after calling its ``on_close``; InputError if not attached here."""
        if getattr(observer, "_bus", None) is not self:
            raise InputError(f"{observer!r} is not attached to this environment")
        self._observers.remove(observer)
        observer._bus = None  # type: ignore[attr-defined]
        observer.on_close()

    def reset(self, snapshot: Snapshot) -> None:
        """Send ``on_reset(snapshot)`` to every observer (the same object to all)."""
        for obs in self._observers:
            obs.on_reset(snapshot)

    def event(self, event: Event) -> None:
        """Send ``on_event(event)`` to every observer."""
        for obs in self._observers:
            obs.on_event(event)

    def step(self, record: StepRecord) -> None:
        """Send ``on_step(record)`` to every observer."""
        for obs in self._observers:
            obs.on_step(record)

    def checkpoint(self, snapshot: Snapshot) -> None:
        """Send ``on_checkpoint(snapshot)`` to the observers that want checkpoints."""
        for obs in self._observers:
            if obs.wants_checkpoint:
                obs.on_checkpoint(snapshot)

    def close(self) -> None:
        """Send ``on_close()`` to every observer (they stay attached)."""
        for obs in self._observers:
            obs.on_close()
