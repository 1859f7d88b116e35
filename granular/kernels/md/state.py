"""Host-side data of the MD engine: its state, the outcome of a relaxation, and the
checked construction parameters (units and equations in :mod:`granular.kernels.md`)."""

import math
from dataclasses import dataclass

import numpy as np

from granular.errors import InputError


@dataclass(frozen=True)
class MDState:
    """Host copy of the dynamical state; fields also read as ``state["positions"]``.

    positions (N, 2), velocities (N, 2), lengths (2,) = (L1, L2),
    wall_velocities (2,) = (V1, V2); all float64.
    """

    positions: np.ndarray
    velocities: np.ndarray
    lengths: np.ndarray
    wall_velocities: np.ndarray

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self.__dataclass_fields__:
            raise KeyError(key)
        return getattr(self, key)

    def keys(self) -> "tuple[str, ...]":
        """Field names, so that ``dict(state)`` and ``set_state(**state)`` work."""
        return tuple(self.__dataclass_fields__)


@dataclass(frozen=True)
class RelaxResult:
    """Outcome of :meth:`MDEngine.fire` or :meth:`MDEngine.relax`.

    ``converged``: max disc force <= ftol and (mobile walls) wall imbalance <= ftol;
    ``steps``: steps taken by this call; ``max_force``: max_i |F_i|;
    ``wall_imbalance`` (2,): |F^c_a - F_a| for walls 1 and 2; ``stopped``: a ``stop``
    or a ``callback`` ended it before convergence.
    """

    converged: bool
    steps: int
    max_force: float
    wall_imbalance: np.ndarray
    message: str
    stopped: bool = False

    @property
    def success(self) -> bool:
        """Alias of ``converged`` (scipy ``OptimizeResult`` spelling)."""
        return self.converged


def _mobile_bits(mobile: object) -> int:
    """Bit mask of the mobile walls (bit 0: wall 1, bit 1: wall 2) from a bool or a pair."""
    if isinstance(mobile, (bool, np.bool_, int, np.integer)):
        return 3 if mobile else 0
    try:
        m1, m2 = mobile
    except (TypeError, ValueError):
        raise InputError(f"walls_mobile must be a bool or a pair of bools, got {mobile!r}"
                         ) from None
    return int(bool(m1)) | (int(bool(m2)) << 1)


def _features(damping: float, walls_mobile: object, dashpot: "bool | None",
              wall_kicks: "bool | None") -> "tuple[bool, bool]":
    """The features an engine compiles in: (dashpot, wall kicks).

    Each defaults to what the scene starts with: the dashpot when ``damping`` > 0, the
    kicks of walls 1 and 2 (the cell lengths' equations of motion) when either wall
    starts mobile. True compiles a feature in for later use (``set_damping``,
    ``set_walls_mobile``); False with a scene that needs it is an InputError.
    """
    need_dashpot = float(damping) > 0.0
    need_kicks = _mobile_bits(walls_mobile) != 0
    for name, value, need, scene in (
            ("dashpot", dashpot, need_dashpot, f"damping = {damping}"),
            ("wall_kicks", wall_kicks, need_kicks, f"walls_mobile = {walls_mobile!r}")):
        if value is not None and not isinstance(value, (bool, np.bool_)):
            raise InputError(f"{name} must be True, False or None, got {value!r}")
        if value is not None and not value and need:
            raise InputError(f"{name}=False contradicts {scene}")
    return (need_dashpot if dashpot is None else bool(dashpot),
            need_kicks if wall_kicks is None else bool(wall_kicks))


def _as_array(name: str, value: object, shape: "tuple[int, ...]") -> np.ndarray:
    """``value`` as a new float64 array of ``shape``, all finite; InputError otherwise."""
    arr = np.array(value, dtype=np.float64, copy=True)
    if arr.shape != shape:
        raise InputError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be finite")
    return arr


def _check_cell(lengths: np.ndarray, cutoff: float) -> None:
    """InputError unless both lengths of a periodic cell hold three cell-grid cutoffs
    ``cutoff`` = 2 R_max + skin (so that every minimum image is unique and the wrapped
    3 x 3 cells around a disc are distinct)."""
    if np.any(lengths < 3.0 * cutoff):
        raise InputError(f"a periodic cell needs both lengths >= 3 (2 R_max + skin) = "
                         f"{3.0 * cutoff:g}, got {lengths.tolist()}")


@dataclass(frozen=True)
class _Setup:
    """Checked construction parameters of an engine (see :func:`_setup`)."""

    radii: np.ndarray       # (N,)
    positions: np.ndarray   # (N, 2)
    lengths: np.ndarray     # (2,) = (L1, L2)
    mass: np.ndarray        # (N,), m_i = pi R_i^2
    k_n: float
    dt: float
    t_stiff: float          # sqrt(m_min / k_n), the shortest time scale of the contacts
    skin: float
    wall_mass: float

    @property
    def n(self) -> int:
        """Number of discs N."""
        return len(self.radii)


def _setup(radii: object, positions: object, lengths: object, *, k_n: float,
           damping: float, dt: "float | None", dt_factor: float,
           wall_mass: "float | None", skin: float) -> _Setup:
    """Check the engine's inputs (InputError naming the first bad one) and derive the rest.

    m_i = pi R_i^2 (unit surface density); default wall mass M = sum_i m_i / sqrt(N);
    default step dt = dt_factor sqrt(m_min / k_n), m_min = min(min_i m_i, M / sqrt(N)).
    """
    rad = np.array(radii, dtype=np.float64, copy=True)
    if rad.ndim != 1 or len(rad) == 0:
        raise InputError(f"radii must have shape (N,) with N >= 1, got {rad.shape}")
    if not np.all(np.isfinite(rad)) or np.any(rad <= 0):
        raise InputError("radii must be finite and positive")
    n = len(rad)
    pos = _as_array("positions", positions, (n, 2))
    box = _as_array("lengths", lengths, (2,))
    if np.any(box <= 0):
        raise InputError(f"lengths must be positive, got {box}")
    for name, val in (("k_n", k_n), ("dt_factor", dt_factor), ("skin", skin)):
        if not (math.isfinite(val) and val > 0):
            raise InputError(f"{name} must be finite and positive, got {val}")
    if not (math.isfinite(damping) and damping >= 0):
        raise InputError(f"damping must be >= 0, got {damping}")
    mass = np.pi * rad**2
    if wall_mass is None:
        wall_mass = float(mass.sum() / math.sqrt(n))
    if not (math.isfinite(wall_mass) and wall_mass > 0):
        raise InputError(f"wall_mass must be positive, got {wall_mass}")
    m_min = min(float(mass.min()), wall_mass / math.sqrt(n))
    if dt is None:
        dt = dt_factor * math.sqrt(m_min / k_n)
    if not (math.isfinite(dt) and dt > 0):
        raise InputError(f"dt must be finite and positive, got {dt}")
    return _Setup(rad, pos, box, mass, float(k_n), float(dt), math.sqrt(m_min / k_n),
                  float(skin), float(wall_mass))
