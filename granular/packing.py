"""The packing: polydisperse discs in a rectangular box or a periodic cell, and its HDF5 file.

Conventions (docs/physics.md, "The system"): walls 3 (x = 0) and 4 (y = 0) are fixed, walls
1 (x = L1) and 2 (y = L2) are mobile. A periodic packing (docs/physics.md, "The periodic
cell") has no walls: the cell [0, L1) x [0, L2) repeats in both directions. Lengths are
in units of the largest diameter, forces in units of p times that length.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from scipy.spatial import cKDTree

from granular.atomic_write import write_hdf5
from granular.boundary import BOUNDARIES, PERIODIC, WALLS, wrap
from granular.errors import FileFormatError, PackingError
from granular.tolerances import PACKING_OVERLAP_TOL

#: Name and version of the sample file layout written by :meth:`Packing.save`. Version 2
#: added the ``boundary`` attribute; a version-1 file has walls.
SCHEMA = "granular.packing"
SCHEMA_VERSION = 2


def _as_float_array(name: str, value: Any, shape_tail: tuple[int, ...]) -> np.ndarray:
    try:
        raw = np.asarray(value)
        if raw.dtype.kind == "c":  # numpy would silently drop the imaginary part
            raise TypeError("got complex values")
        if raw.dtype.kind not in "iufO" or (raw.dtype.kind == "O" and any(
                isinstance(x, (str, bytes, bool, np.bool_)) for x in raw.ravel())):
            # numpy would turn "0.5" into 0.5 and True into 1.0
            raise TypeError(f"got {raw.dtype} values")
        arr = np.array(raw, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise PackingError(f"{name} must be an array of real numbers: {exc}") from None
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        want = "(N" + "".join(f", {s}" for s in shape_tail) + ")"
        raise PackingError(f"{name} must have shape {want}, got {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        i = int(np.argwhere(bad)[0][0])
        if name == "lengths":
            raise PackingError(f"box length L{i + 1} is not finite ({arr[i]})")
        raise PackingError(f"{name} of disc {i} is not finite ({arr[i]})")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Packing:
    """N discs of radii ``radii`` (N,) at ``positions`` (N, 2) in the box [0, L1] x [0, L2].

    Construction validates the data and raises :class:`~granular.errors.PackingError`
    naming the first disc at fault: values must be finite, radii positive, every
    disc inside the box and no two discs overlapping by more than ``overlap_tol``
    (in units of the largest diameter). ``metadata`` holds provenance (seed,
    generator parameters, pressure) and is saved with the packing.

    ``boundary`` is ``"walls"`` (the box) or ``"periodic"`` (a periodic cell of lengths
    L1, L2). A periodic packing stores its positions wrapped into [0, L1) x [0, L2)
    (:func:`granular.boundary.wrap`; positions already inside keep their bits), checks
    overlaps between every disc and every image of the others, and needs both lengths
    above the largest diameter, so that no disc can touch or overlap its own image.
    """

    radii: np.ndarray
    positions: np.ndarray
    lengths: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    overlap_tol: float = PACKING_OVERLAP_TOL
    boundary: str = WALLS

    def __post_init__(self) -> None:
        radii = _as_float_array("radii", self.radii, ())
        positions = _as_float_array("positions", self.positions, (2,))
        try:
            flat_lengths = np.reshape(self.lengths, (-1,))
        except (TypeError, ValueError) as exc:  # e.g. a ragged list
            raise PackingError(f"lengths must be an array of real numbers: {exc}") from None
        lengths = _as_float_array("lengths", flat_lengths, ())
        if lengths.shape != (2,):
            raise PackingError(f"lengths must be (L1, L2), got {lengths.shape[0]} values")
        if len(radii) < 2:
            raise PackingError(f"a packing needs at least 2 discs, got {len(radii)}")
        if len(positions) != len(radii):
            raise PackingError(
                f"positions has {len(positions)} rows but radii has {len(radii)} entries")
        if np.any(lengths <= 0):
            raise PackingError(f"box lengths must be positive, got {lengths.tolist()}")
        if np.any(radii <= 0):
            i = int(np.argmax(radii <= 0))
            raise PackingError(f"radius of disc {i} is not positive ({radii[i]})")
        try:
            tol = float(self.overlap_tol)
        except (TypeError, ValueError):
            tol = float("nan")
        if not (np.isfinite(tol) and tol >= 0.0):  # a NaN would switch every check off
            raise PackingError(
                f"overlap_tol must be a finite number >= 0, got {self.overlap_tol!r}")
        object.__setattr__(self, "overlap_tol", tol)
        if not isinstance(self.metadata, dict):
            raise PackingError(f"metadata must be a dict, got {type(self.metadata).__name__}")
        if not isinstance(self.boundary, str) or self.boundary not in BOUNDARIES:
            raise PackingError(f"boundary must be one of {list(BOUNDARIES)}, "
                               f"got {self.boundary!r}")
        tol *= 2.0 * float(radii.max())
        if self.boundary == PERIODIC:
            positions = _check_periodic(radii, positions, lengths, tol)
        else:
            _check_in_box(radii, positions, lengths, tol)
            i, j, overlap = _worst_overlap(radii, positions)
            if overlap > tol:
                raise PackingError(
                    f"discs {i} and {j} overlap by {overlap:.3g} (tolerance {tol:.3g})")
        object.__setattr__(self, "radii", radii)
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "lengths", lengths)
        object.__setattr__(self, "metadata", dict(self.metadata))

    # --- derived quantities -------------------------------------------------
    @property
    def n(self) -> int:
        """Number of discs N."""
        return int(self.radii.shape[0])

    @property
    def diameters(self) -> np.ndarray:
        """(N,) float64: disc diameters 2 R_i."""
        return 2.0 * self.radii

    @property
    def mean_diameter(self) -> float:
        """<d>, the force scale p<d> of the residual checks is built on it."""
        return float(2.0 * self.radii.mean())

    @property
    def periodic(self) -> bool:
        """True for a periodic cell, False for the walled box."""
        return self.boundary == PERIODIC

    @property
    def packing_fraction(self) -> float:
        """Disc area over box (or cell) area, sum(pi R_i^2) / (L1 L2)."""
        return float(np.pi * np.sum(self.radii**2) / (self.lengths[0] * self.lengths[1]))

    @property
    def dofs(self) -> np.ndarray:
        """(2N + 2,) the configuration vector u = (x_1, y_1, ..., x_N, y_N, L1, L2)."""
        return np.concatenate([self.positions.ravel(), self.lengths])

    def with_dofs(self, u: np.ndarray, **metadata: Any) -> Packing:
        """A new packing at configuration ``u`` (same radii and boundary), metadata updated."""
        u = np.asarray(u, dtype=np.float64)
        meta = {**self.metadata, **metadata}
        return Packing(self.radii, u[:-2].reshape(-1, 2), u[-2:], meta, self.overlap_tol,
                       self.boundary)

    def __repr__(self) -> str:
        cell = ", boundary='periodic'" if self.periodic else ""
        return (f"Packing(n={self.n}, lengths=({self.lengths[0]:.6g}, {self.lengths[1]:.6g}), "
                f"phi={self.packing_fraction:.4f}{cell})")

    # --- HDF5 ---------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the packing to an HDF5 file, whole (:mod:`granular.atomic_write`: a crash or
        a full disk leaves no half file).

        Datasets ``radii``, ``positions``, ``lengths`` (float64); attributes
        ``schema``, ``schema_version``, ``granular_version``, ``units``, ``boundary``
        and ``metadata`` (JSON). Reading it back with :meth:`load` is exact.
        """
        return write_hdf5(path, lambda f: write_packing_group(f, self, version("granular")))

    @classmethod
    def load(cls, path: str | Path, group: str = "/") -> Packing:
        """Read a packing written by :meth:`save` (or the group of a larger file)."""
        path = Path(path)
        if not path.exists():
            raise FileFormatError(f"{path}: no such file")
        try:
            f = h5py.File(path, "r")
        except OSError as exc:
            raise FileFormatError(f"{path}: not a readable HDF5 file ({exc})") from None
        with f:
            if not isinstance(group, str) or not isinstance(f.get(group), h5py.Group):
                raise FileFormatError(f"{path}: no group {group!r}")
            return read_packing_group(f[group], str(path))


def write_packing_group(g: h5py.Group, packing: Packing, version: str) -> None:
    """Store ``packing`` in the HDF5 group ``g`` (datasets plus attributes)."""
    try:
        meta = json.dumps(packing.metadata, sort_keys=True, default=_json_default)
    except (TypeError, ValueError) as exc:
        raise PackingError(f"metadata cannot be stored as JSON: {exc}") from None
    g.attrs["schema"] = SCHEMA
    g.attrs["schema_version"] = SCHEMA_VERSION
    g.attrs["granular_version"] = version
    g.attrs["units"] = "length: largest diameter; force: p * length; p = 1"
    g.attrs["metadata"] = meta
    g.attrs["overlap_tol"] = packing.overlap_tol
    g.attrs["boundary"] = packing.boundary
    g.create_dataset("radii", data=packing.radii)
    g.create_dataset("positions", data=packing.positions)
    g.create_dataset("lengths", data=packing.lengths)


def read_packing_group(g: h5py.Group, where: str = "") -> Packing:
    """Inverse of :func:`write_packing_group`; raises FileFormatError on a foreign file.

    A group without a ``boundary`` attribute (schema version 1) holds a walled packing.
    """
    schema = g.attrs.get("schema")
    if isinstance(schema, bytes):
        schema = schema.decode()
    if schema != SCHEMA:
        raise FileFormatError(f"{where}: not a granular packing (schema {schema!r})")
    try:
        version = int(g.attrs.get("schema_version", -1))
    except (TypeError, ValueError):
        raise FileFormatError(
            f"{where}: schema_version {g.attrs.get('schema_version')!r} is not an integer"
        ) from None
    if version > SCHEMA_VERSION:
        raise FileFormatError(
            f"{where}: packing schema version {version} is newer than this granular "
            f"understands ({SCHEMA_VERSION}); upgrade granular")
    data = {}
    for k in ("radii", "positions", "lengths"):
        if not isinstance(g.get(k), h5py.Dataset):
            raise FileFormatError(f"{where}: missing dataset {k!r}")
        try:
            data[k] = g[k][()]
        except OSError as exc:
            raise FileFormatError(f"{where}: unreadable dataset {k!r} ({exc})") from None
    try:
        meta = json.loads(g.attrs.get("metadata", "{}"))
    except (json.JSONDecodeError, TypeError) as exc:
        raise FileFormatError(f"{where}: metadata is not JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise FileFormatError(f"{where}: metadata is not a JSON object")
    try:
        tol = float(g.attrs.get("overlap_tol", PACKING_OVERLAP_TOL))
    except (TypeError, ValueError):
        raise FileFormatError(f"{where}: overlap_tol {g.attrs.get('overlap_tol')!r} is not "
                              "a number") from None
    boundary = g.attrs.get("boundary", WALLS)
    if isinstance(boundary, bytes):
        boundary = boundary.decode()
    if boundary not in BOUNDARIES:
        raise FileFormatError(f"{where}: unknown boundary {boundary!r} (known: "
                              f"{list(BOUNDARIES)})")
    return Packing(data["radii"], data["positions"], data["lengths"], meta, tol, str(boundary))


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"cannot store {type(obj).__name__} in packing metadata")


def _check_in_box(radii: np.ndarray, positions: np.ndarray, lengths: np.ndarray,
                  tol: float) -> None:
    """PackingError naming the first disc that crosses a wall by more than ``tol``."""
    lo = positions - radii[:, None]
    hi = positions + radii[:, None] - lengths[None, :]
    outside = (lo < -tol) | (hi > tol)
    if outside.any():
        i = int(np.argwhere(outside)[0][0])
        x, y = (float(c) for c in positions[i])
        raise PackingError(
            f"disc {i} at ({x:.17g}, {y:.17g}) with radius {float(radii[i]):.17g} is "
            f"outside the box [0, {float(lengths[0]):.17g}] x [0, {float(lengths[1]):.17g}]")


def _check_periodic(radii: np.ndarray, positions: np.ndarray, lengths: np.ndarray,
                    tol: float) -> np.ndarray:
    """The positions wrapped into the cell; PackingError for a cell too small or an overlap.

    Each length must exceed the largest diameter 2 R_max: then no disc reaches its own
    image, and only the images shifted by -1, 0 or +1 cell in each direction can touch.
    """
    dmax = 2.0 * float(radii.max())
    for k in (0, 1):
        if not lengths[k] > dmax:
            raise PackingError(
                f"periodic cell length L{k + 1} = {float(lengths[k])!r} must exceed the "
                f"largest diameter {dmax!r}: a disc would touch or overlap its own image")
    wrapped, _ = wrap(positions, lengths)
    i, j, shift, overlap = _worst_image_overlap(radii, wrapped, lengths)
    if overlap > tol:
        where = "" if not shift.any() else f" across the cell (image shift {shift.tolist()})"
        raise PackingError(
            f"discs {i} and {j} overlap by {overlap:.3g}{where} (tolerance {tol:.3g})")
    wrapped.setflags(write=False)
    return wrapped


def _worst_image_overlap(radii: np.ndarray, wrapped: np.ndarray,
                         lengths: np.ndarray) -> tuple[int, int, np.ndarray, float]:
    """(i, j, shift, overlap) of the largest R_i + R_j - |r_j + shift L - r_i| over pairs
    i < j at their minimum image, shift = -round((r_j - r_i) / L) (overlap <= 0 if none;
    of equal overlaps the pair first in (i, j) order).

    Positions must lie in the cell and both lengths exceed 2 R_max, so that no disc meets
    its own image; ``cKDTree(boxsize=L)`` finds the pairs within reach across the cell.
    """
    tree = cKDTree(wrapped, boxsize=lengths)
    pairs = tree.query_pairs(2.0 * float(radii.max()), output_type="ndarray")
    if len(pairs) == 0:
        return -1, -1, np.zeros(2, dtype=np.int64), -np.inf
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    i, j = pairs[:, 0], pairs[:, 1]
    d = wrapped[j] - wrapped[i]
    shift = -np.rint(d / lengths).astype(np.int64)
    d = d + shift * lengths
    overlap = radii[i] + radii[j] - np.hypot(d[:, 0], d[:, 1])
    k = int(np.argmax(overlap))
    return int(i[k]), int(j[k]), shift[k], float(overlap[k])


def _worst_overlap(radii: np.ndarray, positions: np.ndarray) -> tuple[int, int, float]:
    """The pair (i, j) with the largest overlap R_i + R_j - |r_i - r_j| (<= 0 if none)."""
    tree = cKDTree(positions)
    pairs = tree.query_pairs(2.0 * float(radii.max()), output_type="ndarray")
    if len(pairs) == 0:
        return -1, -1, -np.inf
    i, j = pairs[:, 0], pairs[:, 1]
    overlap = radii[i] + radii[j] - np.linalg.norm(positions[i] - positions[j], axis=1)
    k = int(np.argmax(overlap))
    return int(i[k]), int(j[k]), float(overlap[k])
