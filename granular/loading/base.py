"""The loading-path protocol (docs/physics.md, "Load, stresses and strains").

A loading path turns the scalar loading parameter q into the load on the mobile
walls. The load derives from the potential W(u) = F1(q) L1 + F2(q) L2, so
grad_u W is (F1, F2) on (L1, L2) and zero on the discs. Drivers see only
:meth:`wall_forces` and :meth:`wall_forces_rate`; they know nothing of the test.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

import numpy as np

from granular.errors import InputError

if TYPE_CHECKING:
    from granular.packing import Packing


@dataclass(frozen=True)
class Strains:
    """Strains from the reference lengths L^0 (positive in compression).

    eps11 = -(L1 - L1^0)/L1^0, eps22 = -(L2 - L2^0)/L2^0, eps_v = -eps11 - eps22
    (so eps_v > 0 is dilation, as in the paper).
    """

    eps11: float
    eps22: float
    eps_v: float

    @classmethod
    def of(cls, lengths: np.ndarray, lengths0: np.ndarray) -> Strains:
        """Strains of box ``lengths`` relative to ``lengths0``."""
        e11 = -(float(lengths[0]) - float(lengths0[0])) / float(lengths0[0])
        e22 = -(float(lengths[1]) - float(lengths0[1])) / float(lengths0[1])
        return cls(e11, e22, -e11 - e22)


_Path = TypeVar("_Path", bound="LoadingPath")


class LoadingPath(ABC):
    """How (F1, F2) depend on q. Subclasses set ``name`` and implement two methods.

    ``supported_drivers`` lists the driver names that can follow this path
    (``None``: all of them); asking another driver is an error at construction.
    The load must be affine in q between calls of :meth:`reset`, which is what
    the quasi-static drivers rely on: F(q) = F(q0) + (q - q0) dF/dq.
    """

    name: ClassVar[str] = ""
    supported_drivers: ClassVar[tuple[str, ...] | None] = None
    #: ``"stress"``: both walls carry the forces of :meth:`wall_forces`.
    #: ``"strain"``: wall 2 is moved to :meth:`wall2_length` (at ``strain_rate``, q per
    #: unit time, for dynamic drivers) and the force on it is measured; wall 1 stays
    #: force-controlled. Only drivers listed in ``supported_drivers`` accept it.
    control: ClassVar[str] = "stress"
    #: dq/dt for a strain-controlled path followed in time (MD units); unused otherwise.
    strain_rate: float = 0.0

    def __init__(self, p: float = 1.0):
        if isinstance(p, bool) or not isinstance(p, (int, float, np.integer, np.floating)) \
                or not (np.isfinite(p) and p > 0):
            raise InputError(f"pressure p must be a positive finite number, got {p!r}")
        self.p = float(p)
        self.lengths0 = np.array([np.nan, np.nan])

    def reset(self, lengths0: np.ndarray) -> None:
        """Fix the reference lengths L^0 (at q = 0): two positive finite numbers."""
        try:
            arr = np.array(lengths0, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"lengths0 must be two numbers, got {lengths0!r}") from None
        if arr.shape != (2,) or not (np.all(np.isfinite(arr)) and np.all(arr > 0)):
            raise InputError(f"lengths0 must be two positive finite lengths, got {arr.tolist()}")
        self.lengths0 = arr
        self.check_work_increment()

    @classmethod
    def on(cls: type[_Path], packing: Packing, *args: Any, **kwargs: Any) -> _Path:
        """A path built with ``cls(*args, **kwargs)`` and reset on ``packing``'s box
        (L^0 = its lengths at q = 0): what a driver's ``reset`` takes."""
        path = cls(*args, **kwargs)
        path.reset(packing.lengths)
        return path

    @abstractmethod
    def wall_forces(self, q: float) -> tuple[float, float]:
        """(F1, F2) pushing walls 1 and 2 inward at parameter q."""

    @abstractmethod
    def wall_forces_rate(self, q: float) -> tuple[float, float]:
        """(dF1/dq, dF2/dq)."""

    def wall2_length(self, q: float) -> float:
        """L2 imposed at parameter q by a strain-controlled path (``control == "strain"``)."""
        raise NotImplementedError(f"loading path {self.name!r} does not prescribe L2")

    def strains(self, lengths: np.ndarray) -> Strains:
        """Strains of ``lengths`` relative to L^0."""
        return Strains.of(lengths, self.lengths0)

    def work_increment(self, q: float, d_strains: Strains) -> float:
        """Load-energy change per unit initial area at q: dW = p d eps_v - q d eps22."""
        return self.p * d_strains.eps_v - q * d_strains.eps22

    def check_work_increment(self, qs: tuple[float, ...] = (0.0, 0.5)) -> None:
        """Check :meth:`work_increment` against :meth:`wall_forces` at ``q`` = ``qs`` p.

        For a unit strain of each wall alone, dW must be -(F1 / L2^0) d eps11 -
        (F2 / L1^0) d eps22, the change of W = F1 L1 + F2 L2 per unit initial area
        (only wall 1's term for a strain-controlled path). The opposite sign raises
        InputError (every event's dW and reward would be wrong); another mismatch warns.
        """
        import warnings

        l1, l2 = (float(x) for x in self.lengths0)
        walls = (0,) if self.control == "strain" else (0, 1)
        for q in (x * self.p for x in qs):
            forces = self.wall_forces(q)
            for a in walls:
                d = Strains(1.0 if a == 0 else 0.0, 1.0 if a == 1 else 0.0, -1.0)
                want = -float(forces[a]) / (l2 if a == 0 else l1)
                got = float(self.work_increment(q, d))
                if abs(got - want) <= 1e-9 * max(abs(want), self.p):
                    continue
                what = (f"loading path {self.name or type(self).__name__!r}: work_increment "
                        f"gives dW = {got:.6g} for a unit strain of wall {a + 1} at q = {q:g},"
                        f" and its wall forces {want:.6g} (-F{a + 1} / L{2 - a}^0)")
                if abs(got + want) <= 1e-9 * max(abs(want), self.p):
                    raise InputError(what + ": the sign is wrong (dW must be the load's "
                                     "energy change, negative when a wall moves in under load)")
                warnings.warn(what + ": they disagree", RuntimeWarning, stacklevel=3)
                return

    def check_driver(self, driver_name: str) -> None:
        """Raise InputError if ``driver_name`` cannot follow this path."""
        if self.supported_drivers is not None and driver_name not in self.supported_drivers:
            raise InputError(f"loading path {self.name!r} supports only drivers "
                             f"{list(self.supported_drivers)}, not {driver_name!r}")
