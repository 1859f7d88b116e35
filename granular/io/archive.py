"""The archive of an ensemble: a compact, portable record of its finished runs.

An ensemble folder holds each run's full event log (checkpoints, contact pairs,
diagnostics: about a megabyte per thousand discs) and its prepared packing. A report
needs only each run's status and its increments. An archive folder keeps those, one
HDF5 file per finished run, named as the run (``{driver}-N{n}-s{seed}.h5``, tens of
kilobytes), with

* root attributes ``schema`` (``granular.increments``), ``kind`` (``archive``) and
  ``status`` (the run's status, as JSON: see :func:`granular.ensemble.run_sample`);
* ``samples/sample0000``: the run's :class:`~granular.analysis.increments.SampleIncrements`
  (the layout of :func:`~granular.analysis.increments.write_samples`), absent for a run
  that contributes no events (it failed in preparation or before its first commit).

A run that was stopped before it finished can be *parked* in the archive too: its event
log, gzip-compressed (``{name}.stopped.h5.gz``, a quarter to a tenth of the log: about
1 MB at N = 4900), and its last progress record (``{name}.stopped.json``). Copied back
into an ensemble folder, the log resumes from its checkpoint as it would have where it
stopped.

Archives are small enough to copy between machines or keep under version control, and
every file is written whole under a temporary name and renamed, so a crash leaves no
half-written file. :func:`granular.ensemble.sync_archive` exchanges the runs
between an ensemble folder and its archive (``granular reproduce --archive``).
"""

from __future__ import annotations

import gzip
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import h5py

from granular.analysis.increments import (
    SCHEMA,
    SampleIncrements,
    check_file,
    read_samples,
    write_samples,
)
from granular.atomic_write import replace_with, write_hdf5
from granular.errors import FileFormatError, FileWriteError

#: ``kind`` attribute of an archived run's file.
KIND = "archive"


def write_archived(path: str | Path, status: Mapping[str, Any],
                   increments: SampleIncrements | None) -> Path:
    """Write one finished run (its status and increments, None if it has none) to
    ``path``, whole (:mod:`granular.atomic_write`)."""
    def fill(f: h5py.File) -> None:
        f.attrs.update({"schema": SCHEMA, "kind": KIND,
                        "status": json.dumps(dict(status), sort_keys=True)})
        write_samples(f.create_group("samples"), [] if increments is None else [increments])

    return write_hdf5(path, fill)


def read_archived(path: str | Path) -> tuple[dict[str, Any], SampleIncrements | None]:
    """(status, increments or None) of a file written by :func:`write_archived`;
    FileFormatError if it is not one."""
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            check_file(f, path, KIND)
            status = json.loads(f.attrs["status"])
            samples = read_samples(f["samples"])
    except (OSError, KeyError, ValueError) as exc:
        raise FileFormatError(f"{path}: not a readable archived run ({exc})") from None
    if len(samples) > 1:
        raise FileFormatError(f"{path}: {len(samples)} runs in one archived run's file")
    return status, (samples[0] if samples else None)


def _replace_from(src: Any, path: Path, *, compress: bool) -> None:
    """Write the stream ``src`` to ``path`` (gzip-compressed, with no timestamp or name, so
    the same log gives the same bytes, if ``compress``) with :func:`replace_with`."""
    data = src.read()
    replace_with(path, gzip.compress(data, mtime=0) if compress else data)


def copy_archived(path: str | Path, dest: str | Path) -> Path:
    """Copy the archived run ``path`` to ``dest`` (written whole, then renamed)."""
    with open(path, "rb") as src:
        _replace_from(src, Path(dest), compress=False)
    return Path(dest)


def parked_record(parked: str | Path) -> Path:
    """The progress record beside a parked log (``.json`` for ``.h5.gz``)."""
    parked = Path(parked)
    return parked.with_name(parked.name.removesuffix(".h5.gz") + ".json")


def park(log: str | Path, progress: Mapping[str, Any] | None, dest: str | Path) -> Path:
    """Park a stopped run: its event log ``log`` as ``dest`` (gzip-compressed) and its
    last progress record, if any, beside it (``dest`` with ``.json`` for ``.h5.gz``).
    The run must not be writing the log."""
    dest = Path(dest)
    with open(log, "rb") as src:
        _replace_from(src, dest, compress=True)
    record = parked_record(dest)
    if progress is not None:
        replace_with(record, json.dumps(dict(progress), sort_keys=True).encode())
    else:
        record.unlink(missing_ok=True)
    return dest


def unpark(parked: str | Path, log: str | Path) -> dict[str, Any] | None:
    """Copy a parked run's log back to ``log`` (uncompressed); returns its progress
    record (None if it had none). FileFormatError if the parked file is damaged."""
    parked = Path(parked)
    try:
        with gzip.open(parked, "rb") as src:
            _replace_from(src, Path(log), compress=False)
    except FileWriteError:
        raise
    except (OSError, EOFError) as exc:
        raise FileFormatError(f"{parked}: not a readable parked run ({exc})") from None
    return parked_progress(parked)


def parked_progress(parked: str | Path) -> dict[str, Any] | None:
    """The progress record parked with a run's log (None if it had none)."""
    record = parked_record(parked)
    return json.loads(record.read_text()) if record.exists() else None
