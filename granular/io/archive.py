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

Archives are small enough to copy between machines or keep under version control, and
every file is written whole under a temporary name and renamed, so a crash leaves no
half-written file. :func:`granular.ensemble.sync_archive` exchanges finished runs
between an ensemble folder and its archive (``granular reproduce --archive``).
"""

from __future__ import annotations

import json
import os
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
from granular.errors import FileFormatError

#: ``kind`` attribute of an archived run's file.
KIND = "archive"


def write_archived(path: str | Path, status: Mapping[str, Any],
                   increments: SampleIncrements | None) -> Path:
    """Write one finished run (its status and increments, None if it has none) to
    ``path``, atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        f.attrs.update({"schema": SCHEMA, "kind": KIND,
                        "status": json.dumps(dict(status), sort_keys=True)})
        write_samples(f.create_group("samples"), [] if increments is None else [increments])
    os.replace(tmp, path)
    return path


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
