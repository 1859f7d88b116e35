"""The HDF5 event log: an analyser that writes every event and step of a run.

One file holds one run (schema ``granular.eventlog``, see ``docs/hdf5.md``):

* root attributes: ``schema``, ``schema_version``, ``granular_version``,
  ``units``, the run options (``driver``, ``driver_options`` as JSON,
  ``loading``, ``p``, ``max_dq``, ``failure_strain``, ``lengths0``, ``start_step``) and
  any extra attributes given to :class:`EventLog` (the CLI stores ``dq`` and ``q_max``);
* ``sample``: the packing the run started from (``granular.packing`` group);
* ``events/``: one row per event in resizable, chunked 1-D datasets, plus the
  lost and gained contact pairs as flat (M, 2) datasets indexed by per-event
  offsets ((M, 4) rows (i, j, n1, n2) for a periodic sample whose driver names the
  image of each pair, GQSM), and the driver's diagnostics as one JSON string per event;
* ``steps/``: one row per environment step; row 0 is the state at reset;
* ``checkpoint/``: two slots holding the environment's checkpoint arrays,
  written alternately after every step (and inside a long step), and the
  attribute ``committed`` that names the valid slot and the number of committed
  rows.

Rows are buffered during a step and written when it ends; then the checkpoint goes into
the spare slot (only the arrays that differ from what that slot holds), the file is
flushed, ``committed`` is overwritten in place and the file flushed again. Inside a
step, at each ``on_checkpoint`` (a long GQSM cascade), the events so far are written and
committed the same way with a checkpoint of the rearrangement in progress, so the
committed events may run ahead of the step rows by those of the step in progress. A
crash therefore loses at most the step in progress, or the last minute of it: rows past
the committed counts are ignored by the readers. A new file is built in memory, with its
first row committed, written to ``<name>.tmp`` and renamed, so a crash while creating it
leaves no half-made file and a full disk leaves no file at all (a
:class:`~granular.errors.FileWriteError`). A resumed run never writes into the file a
crash left behind: HDF5 updates its metadata in place, and a process killed between two
of those writes can leave structures that read back but fail when written (a local heap,
a B-tree). The committed part (root attributes, sample, committed rows, committed
checkpoint slot) is copied into a new file, built the same way, which is renamed over
the old one; the run then continues exactly (same event sequence, same committed
contents). A file whose committed part does not read back is a
:class:`~granular.errors.FileFormatError` ("damaged").
"""

from __future__ import annotations

import errno
import functools
import json
import shutil
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from h5py import h5a, h5s, h5t

from granular import __version__
from granular.analysis.base import Analyser
from granular.analysis.increments import SampleIncrements
from granular.atomic_write import megabytes, write_hdf5
from granular.errors import FileFormatError, FileWriteError, InputError
from granular.events import Event, Snapshot, StepRecord
from granular.io.claim import Claim
from granular.packing import Packing, read_packing_group, write_packing_group

#: Name and version of the event-log layout.
SCHEMA = "granular.eventlog"
SCHEMA_VERSION = 1
UNITS = ("length: largest diameter; q, p, forces per unit length: p = 1; strains: "
         "dimensionless, positive in compression; dW, W: per unit initial area L1^0 L2^0")

#: Per-event columns (datasets under ``events/``) and their dtypes.
EVENT_COLUMNS: dict[str, type] = {
    "step": np.int64, "q": np.float64, "dq": np.float64, "deps11": np.float64,
    "deps22": np.float64, "deps_v": np.float64, "dW": np.float64, "n_lost": np.int64,
    "n_gained": np.int64, "iterations": np.int64, "lost_offset": np.int64,
    "gained_offset": np.int64,
}
#: Per-step columns (datasets under ``steps/``) and their dtypes.
STEP_COLUMNS: dict[str, type] = {
    "step": np.int64, "q": np.float64, "dq": np.float64, "eps11": np.float64,
    "eps22": np.float64, "eps_v": np.float64, "W": np.float64, "n_contacts": np.int64,
    "n_events": np.int64,
}
_PAIRS = ("lost", "gained")
#: Layout of the ``checkpoint`` attribute ``committed``.
_COMMITTED = ("slot", "n_steps", "n_events", "n_lost", "n_gained")
#: Free bytes an event log leaves on its disk: it stops the run rather than go below.
MIN_FREE = 64 * 2**20


class EventLog(Analyser):
    """Write the events and steps of a run to the HDF5 file ``path``.

    A fresh run (``env.reset()``) creates the file; an existing file is refused
    unless ``overwrite`` is True (or this EventLog object created it earlier).
    A resumed run (``env.reset(options={"checkpoint": read_checkpoint(path)})``)
    checks that the file belongs to the same run, rebuilds it from its committed part
    and appends after the committed rows. ``attrs`` are extra root attributes (numbers
    or strings), written at creation and updated on resume. ``chunk`` is the number of
    rows per HDF5 chunk of the per-event datasets.

    From reset until it is closed the log holds this process's claim on ``path``
    (:mod:`granular.io.claim`): a reset while another process writes the file raises
    FileInUseError and touches nothing.

    Before each write the log checks the free space on its disk: below ``min_free``
    bytes (default :data:`MIN_FREE`) it raises FileWriteError and writes nothing, so
    the file stays as at its last commit and the run resumes once there is room. (A
    write that HDF5 itself sees fail can leave the whole file unreadable.)

    Results after the analysis: ``path``, ``n_events`` and ``n_steps`` (rows in
    the file, the reset row included).
    """

    name = "eventlog"
    wants_checkpoint = True

    def __init__(self, path: str | Path, *, overwrite: bool = False,
                 attrs: dict[str, Any] | None = None, chunk: int = 4096,
                 min_free: int = MIN_FREE):
        super().__init__()
        if not (isinstance(chunk, (int, np.integer)) and chunk >= 1):
            raise InputError(f"chunk must be a positive integer, got {chunk!r}")
        if not (isinstance(min_free, (int, np.integer)) and min_free >= 0):
            raise InputError(f"min_free must be a number of bytes >= 0, got {min_free!r}")
        if not isinstance(path, (str, Path)) or not str(path):
            raise InputError(f"path must be a file name, got {path!r}")
        if attrs is not None and not isinstance(attrs, dict):
            raise InputError(f"attrs must be a dict, got {type(attrs).__name__}")
        for key, value in (attrs or {}).items():  # checked here, before any file is touched
            if not isinstance(key, str) or key in {"schema", "schema_version"}:
                raise InputError(f"attribute {key!r} is reserved or not a string")
            if not isinstance(value, (str, int, float, np.generic)):
                try:
                    json.dumps(value, default=_json_default)
                except (TypeError, ValueError) as exc:
                    raise InputError(f"attribute {key!r} cannot be stored: {exc}") from None
        self.path = Path(path)
        self.overwrite = bool(overwrite)
        self.attrs = dict(attrs or {})
        self.chunk = int(chunk)
        self.min_free = int(min_free)
        self._file: h5py.File | None = None
        self._claim: Claim | None = None
        self._ds: dict[str, h5py.Dataset] = {}
        self._slot_cache: dict[int, tuple[h5py.Group, dict[str, Any]]] = {}
        self._committed_attr: h5a.AttrID | None = None
        self._created = False
        self._buffer: list[Event] = []
        self._step_events = 0  # events of the step in progress already in the file
        self._committed = np.zeros(len(_COMMITTED), dtype=np.int64)

    def __repr__(self) -> str:
        return f"<EventLog {str(self.path)!r}>"

    # --- analyser hooks -------------------------------------------------------
    def _prepare(self, snapshot: Snapshot) -> None:
        self._close_file()
        self._buffer = []
        self._step_events = 0
        self._claim = Claim(self.path).acquire()  # FileInUseError if another process writes it
        try:
            if snapshot.resumed:
                self._reopen(snapshot)
            else:
                self._create(snapshot)
        except BaseException:
            self._close_file()
            raise

    def _on_event(self, event: Event) -> None:
        self._buffer.append(event)

    def _on_step(self, record: StepRecord) -> None:
        f = self._require_file()
        self._require_room()
        n_events, n_lost, n_gained = self._write_events()
        n_steps = int(self._committed[1])
        self._write_step_row(f, n_steps, record.step, record.dq, record.q, record.strains,
                             record.W, record.n_contacts, self._step_events)
        self._step_events = 0
        if record.failure is not None:
            f.attrs["failure"] = record.failure
        self._commit(f, record.snapshot.checkpoint,
                     (n_steps + 1, n_events, n_lost, n_gained))

    def _on_checkpoint(self, snapshot: Snapshot) -> None:
        if snapshot.checkpoint is None:
            return
        f = self._require_file()
        self._require_room()
        counts = self._write_events()
        self._commit(f, snapshot.checkpoint, (int(self._committed[1]), *counts))

    def _write_events(self) -> tuple[int, int, int]:
        """Write the buffered events after the committed rows; returns the new counts of
        events, lost and gained pairs (committed by the caller)."""
        ds = self._ds
        events, self._buffer = self._buffer, []
        _, _, n_events, n_lost, n_gained = (int(x) for x in self._committed)
        if not events:
            return n_events, n_lost, n_gained
        lost = [e.lost for e in events]
        gained = [e.gained for e in events]
        n_l = np.array([len(a) for a in lost], dtype=np.int64)
        n_g = np.array([len(a) for a in gained], dtype=np.int64)
        cols = {
            "step": [e.step for e in events], "q": [e.q for e in events],
            "dq": [e.dq for e in events], "deps11": [e.deps11 for e in events],
            "deps22": [e.deps22 for e in events], "deps_v": [e.deps_v for e in events],
            "dW": [e.dW for e in events], "n_lost": n_l, "n_gained": n_g,
            "iterations": [e.iterations for e in events],
            "lost_offset": n_lost + np.concatenate([[0], np.cumsum(n_l)[:-1]]),
            "gained_offset": n_gained + np.concatenate([[0], np.cumsum(n_g)[:-1]]),
        }
        for name, dtype in EVENT_COLUMNS.items():
            _append(ds[f"events/{name}"], n_events, np.asarray(cols[name], dtype=dtype))
        _append(ds["events/diagnostics"], n_events,
                np.array([_diag_json(e.diagnostics) for e in events], dtype=object))
        width = ds["events/lost"].shape[1]  # 4 in a periodic log that names images
        _append(ds["events/lost"], n_lost, _pair_rows(lost, width))
        _append(ds["events/gained"], n_gained, _pair_rows(gained, width))
        self._step_events += len(events)
        return n_events + len(events), n_lost + int(n_l.sum()), n_gained + int(n_g.sum())

    def _conclude(self) -> None:
        self._close_file()
        self.results.path = self.path
        self.results.n_events = int(self._committed[2])
        self.results.n_steps = int(self._committed[1])

    # --- file handling --------------------------------------------------------
    def _create(self, snapshot: Snapshot) -> None:
        if self.path.exists() and not (self.overwrite or self._created):
            raise InputError(f"{self.path} exists; pass overwrite=True to replace it "
                             "(or resume from its checkpoint)")
        self._build(lambda f: self._fill_new(f, snapshot, __version__))
        self._created = True

    def _build(self, fill: Callable[[h5py.File], None]) -> None:
        """Write the file whole with ``fill`` (which commits its first rows; see
        :mod:`granular.atomic_write`) and open it for the rows to come."""
        try:
            write_hdf5(self.path, fill, min_free=self.min_free)
        finally:
            self._forget_handles()  # handles into the image, closed with it
        self._file = h5py.File(self.path, "r+")
        self._cache_handles(self._file)

    def _fill_new(self, f: h5py.File, snapshot: Snapshot, version: str) -> None:
        """Root attributes, sample, empty row datasets, row 0 and the first checkpoint."""
        run = snapshot.run
        f.attrs["schema"] = SCHEMA
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["granular_version"] = version
        f.attrs["units"] = UNITS
        f.attrs["driver"] = str(run.get("driver", ""))
        f.attrs["driver_options"] = json.dumps(run.get("driver_options", {}), sort_keys=True,
                                               default=_json_default)
        f.attrs["loading"] = str(run.get("loading", ""))
        f.attrs["p"] = float(run.get("p", np.nan))
        f.attrs["max_dq"] = float(run.get("max_dq", np.nan))
        if "failure_strain" in run:   # None (never) is written as "none"
            fs = run["failure_strain"]
            f.attrs["failure_strain"] = "none" if fs is None else float(fs)
        f.attrs["lengths0"] = np.asarray(snapshot.lengths0, dtype=np.float64)
        f.attrs["start_step"] = int(snapshot.step)
        self._write_attrs(f)
        # the sample given to the reset, not the driver's state after it (MD relaxes it):
        # a resumed run is checked against it and starts from it
        write_packing_group(f.create_group("sample"), snapshot.start_packing, version)
        self._layout(f, _pair_width(snapshot))
        self._committed = np.array([-1, 0, 0, 0, 0], dtype=np.int64)
        f["checkpoint"].attrs["committed"] = self._committed
        self._cache_handles(f)
        self._write_step_row(f, 0, snapshot.step, 0.0, snapshot.q, snapshot.strains,
                             snapshot.W, snapshot.n_contacts, 0)
        self._commit(f, snapshot.checkpoint, (1, 0, 0, 0))

    def _layout(self, f: h5py.File, width: int = 2) -> None:
        """The empty row datasets and the ``checkpoint`` group; ``width`` the columns of
        the pair datasets (:func:`_pair_width`)."""
        ev = f.create_group("events")
        for name, dtype in EVENT_COLUMNS.items():
            ev.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype,
                              chunks=(self.chunk,))
        ev.create_dataset("diagnostics", shape=(0,), maxshape=(None,),
                          dtype=h5py.string_dtype(), chunks=(self.chunk,))
        for name in _PAIRS:
            ev.create_dataset(name, shape=(0, width), maxshape=(None, width), dtype=np.int64,
                              chunks=(self.chunk, width))
        st = f.create_group("steps")
        for name, dtype in STEP_COLUMNS.items():
            st.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype,
                              chunks=(1024,))
        f.create_group("checkpoint")

    def _reopen(self, snapshot: Snapshot) -> None:
        """Check that the file at ``path`` belongs to this run and stands where the
        environment resumed, then rebuild it from its committed part (see the module
        docstring) and go on writing there."""
        if not self.path.exists():
            raise InputError(f"cannot resume: {self.path} does not exist")
        with _open(self.path) as f, _damage_is_a_format_error(self.path):
            _check_schema(f, self.path)
            run = snapshot.run
            stored = _decode_attrs(f, self.path).get("driver_options", {})
            mine = {"driver": str(run.get("driver", "")), "loading": str(run.get("loading", "")),
                    "p": float(run.get("p", np.nan)),
                    "driver_options": _canonical(_comparable_options(
                        run.get("driver_options", {}), stored, run.get("driver_defaults", {})))}
            theirs = {"driver": _str(f.attrs.get("driver")),
                      "loading": _str(f.attrs.get("loading")),
                      "p": float(f.attrs.get("p", np.nan)),
                      "driver_options": _canonical(stored)}
            diff = [k for k in mine if mine[k] != theirs[k]]
            if diff:
                raise InputError(f"{self.path} was written by another run: "
                                 + ", ".join(f"{k} {theirs[k]!r} in the file, {mine[k]!r} now"
                                             for k in diff))
            committed = _read_committed(f, self.path)
            n_steps = int(committed[1])
            last = int(f["steps/step"][n_steps - 1]) if n_steps else -1
            if last != snapshot.step or int(committed[2]) != snapshot.n_events:
                raise InputError(
                    f"{self.path}: its checkpoint is at step {last} after {int(committed[2])} "
                    f"events, but the environment resumed at step {snapshot.step} after "
                    f"{snapshot.n_events} events")
            rows = _committed_rows(f, committed)
            self._build(lambda new: self._copy_committed(f, new, committed, rows))
        # events of a step committed in its middle (on_checkpoint) before the crash
        self._step_events = int(committed[2]) - int(np.sum(rows["steps/n_events"]))

    def _copy_committed(self, old: h5py.File, f: h5py.File, committed: np.ndarray,
                        rows: dict[str, np.ndarray]) -> None:
        """Fill the new file ``f`` with the committed part of ``old``, verbatim."""
        for key, value in old.attrs.items():
            f.attrs[key] = value
        self._write_attrs(f)
        old.copy(_sample_group(old, self.path), f, name="sample")
        self._layout(f, int(old["events/lost"].shape[1]))
        slot = int(committed[0])
        if slot >= 0:
            old.copy(old[f"checkpoint/slot{slot}"], f["checkpoint"], name=f"slot{slot}")
        self._cache_handles(f)
        for name, data in rows.items():
            _append(self._ds[name], 0, data)
        f.flush()
        f["checkpoint"].attrs["committed"] = committed
        f.flush()
        self._committed = committed

    def _cache_handles(self, f: h5py.File) -> None:
        """Open every row dataset once (h5py lookups cost more than the writes)."""
        names = [f"events/{k}" for k in (*EVENT_COLUMNS, "diagnostics", *_PAIRS)]
        names += [f"steps/{k}" for k in STEP_COLUMNS]
        self._ds = {k: f[k] for k in names}
        self._slot_cache, self._committed_attr = {}, None

    def _forget_handles(self) -> None:
        self._ds, self._slot_cache, self._committed_attr = {}, {}, None

    def _write_attrs(self, f: h5py.File) -> None:
        for key, value in self.attrs.items():
            if key in {"schema", "schema_version"}:
                raise InputError(f"attribute {key!r} is reserved")
            f.attrs[key] = value if isinstance(value, (str, int, float, np.generic)) else \
                json.dumps(value, sort_keys=True, default=_json_default)

    def _write_step_row(self, f: h5py.File, row: int, step: int, dq: float, q: float,
                        strains: Any, w: float, n_contacts: int, n_events: int) -> None:
        values = {"step": step, "q": q, "dq": dq, "eps11": strains.eps11,
                  "eps22": strains.eps22, "eps_v": strains.eps_v, "W": w,
                  "n_contacts": n_contacts, "n_events": n_events}
        for name, dtype in STEP_COLUMNS.items():
            _append(self._ds[f"steps/{name}"], row, np.array([values[name]], dtype=dtype))

    def _commit(self, f: h5py.File, checkpoint: Any, counts: tuple[int, int, int, int]) -> None:
        """Checkpoint into the spare slot, flush, then switch ``committed`` and flush.

        ``committed`` is overwritten in place (same shape and dtype): between the two
        flushes nothing changes in the file but that one attribute, the commit itself."""
        slot = -1
        if checkpoint is not None:
            slot = 0 if int(self._committed[0]) != 0 else 1
            if slot not in self._slot_cache:
                self._slot_cache[slot] = (f.require_group(f"checkpoint/slot{slot}"), {})
            group, cache = self._slot_cache[slot]
            _write_arrays(group, checkpoint, cache)
        f.flush()
        committed = np.array([slot, *counts], dtype=np.int64)
        if self._committed_attr is None:
            self._committed_attr = h5a.open(f["checkpoint"].id, b"committed")
        self._committed_attr.write(committed)
        f.flush()
        self._committed = committed

    def _require_room(self) -> None:
        """FileWriteError, before anything is written, when the disk of the log has fewer
        than ``min_free`` bytes free."""
        free = shutil.disk_usage(self.path.parent).free
        if free < self.min_free:
            raise FileWriteError(errno.ENOSPC, f"{self.path}: only {megabytes(free)} free on its "
                                 f"disk (min_free {megabytes(self.min_free)}); the run stops at "
                                 f"its last commit (step {int(self._committed[1]) - 1}): make "
                                 "room, then resume it")

    def _require_file(self) -> h5py.File:
        if self._file is None:
            raise InputError(f"{self!r} has no open file: it was closed or never reset")
        return self._file

    def _close_file(self) -> None:
        self._forget_handles()
        try:
            if self._file is not None:
                try:
                    self._file.close()
                finally:
                    self._file = None
        finally:
            if self._claim is not None:
                self._claim.release()
                self._claim = None


# --- reading ------------------------------------------------------------------
@dataclass(frozen=True)
class EventLogData:
    """The committed contents of an event log, as numpy arrays.

    ``events[name]`` (n_events,) for every column of :data:`EVENT_COLUMNS`;
    ``steps[name]`` (n_steps,) for :data:`STEP_COLUMNS` (row 0: the reset state);
    ``lost``, ``gained`` (M, 2) int64 all pairs ((M, 4) rows (i, j, n1, n2) in a
    periodic log of GQSM or ASD), event k's being
    ``lost[lost_offset[k] : lost_offset[k] + n_lost[k]]`` (see :meth:`lost_of`);
    ``diagnostics`` one dict per event; ``attrs`` the root attributes (JSON
    ones decoded); ``sample`` the starting packing.
    """

    events: dict[str, np.ndarray]
    steps: dict[str, np.ndarray]
    lost: np.ndarray
    gained: np.ndarray
    diagnostics: list[dict[str, float]]
    attrs: dict[str, Any]
    sample: Packing
    committed: dict[str, int] = field(default_factory=dict)

    @property
    def n_events(self) -> int:
        """Number of committed events."""
        return int(len(self.events["q"]))

    @property
    def n_steps(self) -> int:
        """Number of committed step rows (the reset row included)."""
        return int(len(self.steps["q"]))

    def lost_of(self, k: int) -> np.ndarray:
        """(c, 2) int64 ((c, 4) in a periodic log): the contacts lost in event ``k``."""
        o, n = int(self.events["lost_offset"][k]), int(self.events["n_lost"][k])
        return self.lost[o:o + n]

    def gained_of(self, k: int) -> np.ndarray:
        """(k', 2) int64 ((k', 4) in a periodic log): the contacts gained in event ``k``."""
        o, n = int(self.events["gained_offset"][k]), int(self.events["n_gained"][k])
        return self.gained[o:o + n]

    def increments(self) -> SampleIncrements:
        """The per-event increments of the committed rows: the columns the
        :class:`~granular.analysis.increments.Increments` analyser collects live."""
        ev = self.events
        cols = {name: ev[name] for name in ("q", "dq", "deps11", "deps22", "deps_v", "dW")}
        cols["c"] = ev["n_lost"]
        cols["gained"] = ev["n_gained"]
        cols["iterations"] = ev["iterations"]
        return SampleIncrements(int(self.sample.n), str(self.attrs.get("driver", "")),
                                int(self.sample.metadata.get("seed", -1)), cols,
                                self.steps["q"], self.steps["eps22"],
                                str(self.attrs.get("failure", "")))


def read_eventlog(path: str | Path) -> EventLogData:
    """Read the committed rows of the event log at ``path`` (FileFormatError if it is not one)."""
    path = Path(path)
    with _open(path) as f, _damage_is_a_format_error(path):
        _check_schema(f, path)
        committed = _read_committed(f, path)
        rows = _committed_rows(f, committed)
        try:
            diag = [json.loads(s) for s in rows.pop("events/diagnostics")]
        except json.JSONDecodeError as exc:
            raise FileFormatError(f"{path}: event diagnostics are not JSON ({exc})") from None
        events = {k: rows[f"events/{k}"] for k in EVENT_COLUMNS}
        steps = {k: rows[f"steps/{k}"] for k in STEP_COLUMNS}
        attrs = _decode_attrs(f, path)
        sample = read_packing_group(_sample_group(f, path), f"{path}:/sample")
        lost, gained = rows["events/lost"], rows["events/gained"]
    return EventLogData(events, steps, lost, gained, diag, attrs, sample,
                        dict(zip(_COMMITTED, (int(x) for x in committed), strict=True)))


def read_header(path: str | Path) -> tuple[dict[str, Any], Packing]:
    """(root attributes, starting sample) of an event log, without reading the rows."""
    path = Path(path)
    with _open(path) as f, _damage_is_a_format_error(path):
        _check_schema(f, path)
        attrs = _decode_attrs(f, path)
        return attrs, read_packing_group(_sample_group(f, path), f"{path}:/sample")


def read_checkpoint(path: str | Path) -> dict[str, np.ndarray]:
    """The committed checkpoint of an event log, for ``env.reset(options={"checkpoint": ...})``."""
    path = Path(path)
    with _open(path) as f, _damage_is_a_format_error(path):
        _check_schema(f, path)
        slot = int(_read_committed(f, path)[0])
        if slot < 0:
            raise FileFormatError(f"{path}: no checkpoint (the driver cannot checkpoint)")
        g = f[f"checkpoint/slot{slot}"]
        out: dict[str, np.ndarray] = {}

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                data = obj[()]
                out[name] = data.reshape(()) if int(obj.attrs.get("ndim", data.ndim)) == 0 \
                    else data

        g.visititems(visit)
        return out


# --- helpers --------------------------------------------------------------------
def _open(path: Path) -> h5py.File:
    if not path.exists():
        raise FileFormatError(f"{path}: no such file")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise FileFormatError(f"{path}: not a readable HDF5 file ({exc})") from None


@contextmanager
def _damage_is_a_format_error(path: Path) -> Iterator[None]:
    """Turn what h5py raises on a damaged file (a missing or unreadable object) into a
    FileFormatError naming the file; a failed write (FileWriteError) passes as it is."""
    try:
        yield
    except FileWriteError:
        raise
    except (OSError, RuntimeError, KeyError) as exc:
        raise FileFormatError(f"{path}: damaged, cannot be read ({type(exc).__name__}: "
                              f"{exc})") from None


def _check_schema(f: h5py.File, path: Path) -> None:
    schema = _str(f.attrs.get("schema"))
    if schema != SCHEMA:
        raise FileFormatError(f"{path}: not a granular event log (schema {schema!r})")
    try:
        version = int(f.attrs.get("schema_version", -1))
    except (TypeError, ValueError):
        raise FileFormatError(f"{path}: schema_version {f.attrs.get('schema_version')!r} is "
                              "not an integer") from None
    if version > SCHEMA_VERSION:
        raise FileFormatError(f"{path}: event-log schema version {version} is newer than "
                              f"this granular understands ({SCHEMA_VERSION}); upgrade granular")


def _read_committed(f: h5py.File, path: Path) -> np.ndarray:
    try:
        committed = np.asarray(f["checkpoint"].attrs["committed"], dtype=np.int64)
    except KeyError:
        raise FileFormatError(f"{path}: no checkpoint/committed attribute") from None
    if committed.shape != (len(_COMMITTED),) or committed[0] not in (-1, 0, 1) \
            or committed[1] < 1 or np.any(committed[2:] < 0):
        raise FileFormatError(f"{path}: malformed checkpoint/committed {committed!r}")
    rows = {"steps/step": committed[1], "events/q": committed[2],
            "events/lost": committed[3], "events/gained": committed[4]}
    for name, need in rows.items():
        ds = f[name] if name in f else None  # "in" raises on a damaged group, get() would not
        if not isinstance(ds, h5py.Dataset):
            raise FileFormatError(f"{path}: missing dataset {name!r}")
        if len(ds) < need:
            raise FileFormatError(f"{path}: checkpoint/committed claims {need} rows of "
                                  f"{name!r}, which holds {len(ds)} (a damaged file)")
    if committed[0] >= 0 and not isinstance(f.get(f"checkpoint/slot{committed[0]}"),
                                            h5py.Group):
        raise FileFormatError(f"{path}: committed checkpoint slot {committed[0]} is missing")
    return committed


def _committed_rows(f: h5py.File, committed: np.ndarray) -> dict[str, np.ndarray]:
    """The committed rows of every row dataset, keyed by its path in the file
    (``events/diagnostics`` as an object array of str)."""
    _, n_steps, n_events, n_lost, n_gained = (int(x) for x in committed)
    rows = {f"events/{k}": f["events"][k][:n_events] for k in EVENT_COLUMNS}
    rows["events/diagnostics"] = np.array(f["events/diagnostics"].asstr()[:n_events],
                                          dtype=object)
    rows["events/lost"] = f["events/lost"][:n_lost]
    rows["events/gained"] = f["events/gained"][:n_gained]
    rows.update({f"steps/{k}": f["steps"][k][:n_steps] for k in STEP_COLUMNS})
    return rows


def _pair_width(snapshot: Snapshot) -> int:
    """Columns of the pair datasets: 4, (i, j, n1, n2), for a periodic sample run by a
    driver whose events name the image (:attr:`granular.drivers.base.Driver.image_shifts`),
    else 2, (i, j)."""
    from granular import drivers
    from granular.boundary import PERIODIC

    if snapshot.boundary != PERIODIC:
        return 2
    try:
        names = bool(drivers.get(str(snapshot.run.get("driver", ""))).image_shifts)
    except InputError:  # not a registered driver
        names = False
    return 4 if names else 2


def _pair_rows(pairs: list[np.ndarray], width: int) -> np.ndarray:
    """The pair rows of several events as one (M, width) array; InputError for rows of
    another width."""
    rows = np.concatenate([np.asarray(p, np.int64).reshape(len(p), -1) if len(p)
                           else np.zeros((0, width), np.int64) for p in pairs])
    if rows.shape[1] != width:
        raise InputError(f"event pairs have {rows.shape[1]} columns, the log {width}")
    return rows


def _append(ds: h5py.Dataset, start: int, rows: np.ndarray) -> None:
    """Write ``rows`` at ``start``, growing (or cutting) the dataset to end there.

    Numbers go through h5py's low-level calls (extent, hyperslab, write with a memory
    type made once per dtype), a fraction of the cost of ``resize`` and slice assignment,
    which re-read the dataset's shape and build a selection and a type each time; strings
    take the high-level path, which converts them."""
    end = start + len(rows)
    ds.id.set_extent((end, *rows.shape[1:]))
    if not len(rows):
        return
    if rows.dtype.kind == "O":
        ds[start:end] = rows
        return
    space = ds.id.get_space()
    space.select_hyperslab((start, *(0,) * (rows.ndim - 1)), rows.shape)
    rows = np.ascontiguousarray(rows)
    ds.id.write(h5s.create_simple(rows.shape), space, rows, mtype=_memory_type(rows.dtype))


@functools.cache
def _memory_type(dtype: np.dtype) -> h5t.TypeID:
    """The HDF5 memory type of a numeric numpy dtype (h5py builds it anew at every write)."""
    return h5t.py_create(dtype)


def _write_arrays(g: h5py.Group, arrays: Any, cache: dict[str, Any]) -> None:
    """Store a flat mapping of arrays in ``g`` (keys may contain '/'), reusing datasets.

    Datasets are chunked and resizable along every axis so that rewriting a
    checkpoint of a different size does not leak file space; 0-d arrays are
    stored with one element and the attribute ``ndim = 0``. ``cache`` maps the
    keys of the previous write to (dataset, dtype, ndim, data): reusing the handles
    saves most of h5py's per-call cost, and an array equal bit for bit to the ``data``
    this writer last put there (None: not known) is not written again. Keys absent from
    ``arrays`` are removed.
    """
    if not cache:  # a slot this writer has not written yet: learn what it holds
        def learn(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                cache[name] = (obj, obj.dtype, int(obj.attrs.get("ndim", -1)), None)

        g.visititems(learn)
    for key, value in arrays.items():
        a = np.asarray(value)
        if a.dtype.kind not in "biuf":
            raise InputError(f"checkpoint array {key!r} has dtype {a.dtype}; only numbers "
                             "can be stored")
        data = np.ascontiguousarray(a.reshape(1) if a.ndim == 0 else a)
        hit = cache.get(key)
        if hit is not None and hit[1] == data.dtype and hit[2] == a.ndim:
            ds, held = hit[0], hit[3]
            if held is not None and held.shape == data.shape and _same_bits(held, data):
                continue
            if (ds.shape if held is None else held.shape) != data.shape:
                ds.id.set_extent(data.shape)
        else:
            if key in g:
                del g[key]
            chunks = tuple(max(1, min(s, 1 << 16)) for s in data.shape)
            ds = g.create_dataset(key, shape=data.shape, maxshape=(None,) * data.ndim,
                                  dtype=data.dtype, chunks=chunks)
            ds.attrs["ndim"] = a.ndim
        if data.size:
            ds.id.write(h5s.ALL, h5s.ALL, data, mtype=_memory_type(data.dtype))
        cache[key] = (ds, data.dtype, a.ndim, data.copy())
    for key in [k for k in cache if k not in arrays]:
        if key in g:
            del g[key]
        del cache[key]


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two C-contiguous arrays of one dtype and shape hold the same bytes (so
    -0.0 differs from 0.0 and a NaN equals itself: what a bit-exact resume needs)."""
    return a.tobytes() == b.tobytes()


def _diag_json(diagnostics: Any) -> str:
    return json.dumps(dict(diagnostics), sort_keys=True, default=_json_default)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (tuple, set, frozenset)):
        return list(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot store {type(obj).__name__} as JSON")


def _comparable_options(options: Mapping[str, Any], stored: Mapping[str, Any],
                        defaults: Mapping[str, Any]) -> dict[str, Any]:
    """``options`` without those a stored log lacks and that are at their defaults: a
    log written before the driver had such an option ran as if it were at its default."""
    return {k: v for k, v in options.items()
            if k in stored or k not in defaults or _canonical(v) != _canonical(defaults[k])}


def _canonical(options: Any) -> str:
    """A comparable form of driver options (what JSON makes of them)."""
    return json.dumps(options, sort_keys=True, default=_json_default)


def _str(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value) if value is not None \
        else ""


def _sample_group(f: h5py.File, path: Path) -> h5py.Group:
    g = f.get("sample")
    if not isinstance(g, h5py.Group):
        raise FileFormatError(f"{path}: no 'sample' group (the packing the run started from)")
    return g


def _decode_attrs(f: h5py.File, path: Path) -> dict[str, Any]:
    try:
        return {k: _decode_attr(k, v) for k, v in f.attrs.items()}
    except json.JSONDecodeError as exc:
        raise FileFormatError(f"{path}: attribute driver_options is not JSON ({exc})") from None


def _decode_attr(key: str, value: Any) -> Any:
    if isinstance(value, bytes):
        value = value.decode()
    if key == "driver_options" and isinstance(value, str):
        return json.loads(value)
    if key == "failure_strain" and value == "none":
        return None
    if isinstance(value, np.generic):
        return value.item()
    return value
