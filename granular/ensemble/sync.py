"""Exchange runs with an archive folder: finished runs both ways, stopped logs parked
there and taken back, failed runs forgotten (:mod:`granular.io.archive` holds the files).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

from granular.ensemble.layout import (
    SampleSpec,
    archive_file,
    archived_path,
    log_path,
    parked_file,
    progress_path,
    status_path,
)
from granular.ensemble.results import run_increments
from granular.ensemble.status import (
    STALE_S,
    check_same_status,
    read_progress,
    read_status,
    write_json,
)
from granular.errors import FileInUseError
from granular.io import archive as arc
from granular.io.claim import Claim


class Exchange(NamedTuple):
    """What :func:`sync_archive` did: the names of the runs written to the archive
    (``exported``), copied from it (``imported``), and those not parked because their
    run is going on (``running``: another process holds the claim on its log; where
    claims hold nothing, its progress record is younger than :data:`STALE_S`)."""

    exported: list[str]
    imported: list[str]
    running: list[str]


def sync_archive(specs: Iterable[SampleSpec], out: str | Path, archive: str | Path, *,
                 park: bool = False) -> Exchange:
    """Exchange runs between the ensemble folder ``out`` and an archive folder.

    Every run of ``specs`` finished in ``out`` and missing from the archive is written
    to it, and every run in the archive not finished in ``out`` is copied into ``out``
    (its status, and its increments as ``runs/{name}.archived.h5``), where it then
    counts as finished. A run in both is left alone. With ``park``, the log of every run
    stopped in ``out`` (started, not finished, its progress record not live) is parked
    in the archive, replacing an older copy; a parked run with no log in ``out``, or
    further along than the stopped log there (it ran on elsewhere), is copied back
    there, to resume from its checkpoint. A parked log is dropped from the
    archive once its run has finished. InputError if an archived run was made with
    other settings, as for a run of the folder (:func:`read_status`); FileFormatError
    if an archived file is damaged.
    A run whose log another process holds (:mod:`granular.io.claim`) is left alone:
    with ``park`` it is listed as running.
    """
    out, archive = Path(out), Path(archive)
    archive.mkdir(parents=True, exist_ok=True)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    done = Exchange([], [], [])
    for spec in specs:
        claim = Claim(log_path(out, spec))
        try:
            claim.acquire()
        except FileInUseError:  # another process runs it: neither parked nor replaced
            if park:
                done.running.append(spec.name)
            continue
        try:
            _exchange(spec, out, archive, park, done, exact=claim.locked)
        finally:
            claim.release()
    return done


def _exchange(spec: SampleSpec, out: Path, archive: Path, park: bool, done: Exchange, *,
              exact: bool) -> None:
    """:func:`sync_archive` for one run, whose log this process holds the claim on
    (``exact``: a claim that excludes other processes, so no other runs it)."""
    exported, imported, running = done
    mine = read_status(out, spec)
    theirs, parked = archive_file(archive, spec), parked_file(archive, spec)
    if mine is not None and not theirs.exists():
        arc.write_archived(theirs, mine, run_increments(out, spec, mine))
        exported.append(spec.name)
    elif mine is None and theirs.exists():
        status, _ = arc.read_archived(theirs)
        check_same_status(theirs, status, spec)
        arc.copy_archived(theirs, archived_path(out, spec))
        write_json(status_path(out, spec), {**status, "archived": True})
        imported.append(spec.name)
    elif mine is None and log_path(out, spec).exists():
        progress = read_progress(out, spec)
        if progress is not None and progress["live"] and not exact:
            if park:
                running.append(spec.name)
        elif parked.exists() and _further(arc.parked_progress(parked), progress):
            _unpark(arc, parked, out, spec)  # run on elsewhere since this log stopped
            imported.append(spec.name)
        elif park:
            if progress is not None:
                progress = {k: v for k, v in progress.items() if k not in ("age_s", "live")}
            arc.park(log_path(out, spec), progress, parked)
            exported.append(spec.name)
    elif mine is None and parked.exists():
        _unpark(arc, parked, out, spec)
        imported.append(spec.name)
    if theirs.exists():  # finished: a parked log of it is spent
        parked.unlink(missing_ok=True)
        arc.parked_record(parked).unlink(missing_ok=True)


def _further(a: Mapping[str, Any] | None, b: Mapping[str, Any] | None) -> bool:
    """Whether progress record ``a`` is further along its run than ``b``: (step, events,
    moves) compared in that order; False if either is missing."""
    def reached(r: Mapping[str, Any]) -> tuple[int, int, int]:
        return int(r.get("step", 0)), int(r.get("events", 0)), int(r.get("moves") or 0)

    return a is not None and b is not None and reached(a) > reached(b)


def _unpark(arc: Any, parked: Path, out: Path, spec: SampleSpec) -> None:
    """Copy the parked log of ``spec`` into ``out`` with its progress record, dated as old
    (so not shown as running): the run resumes from the parked checkpoint."""
    record = arc.unpark(parked, log_path(out, spec))
    if record is not None:
        write_json(progress_path(out, spec), record)
        old = time.time() - 2 * STALE_S
        os.utime(progress_path(out, spec), (old, old))
    else:
        progress_path(out, spec).unlink(missing_ok=True)


def forget_failed(specs: Iterable[SampleSpec], out: str | Path,
                  archive: str | Path | None = None) -> list[str]:
    """Remove the failed runs of ``specs``, so that the next run starts them again.

    A run failed in ``out`` loses its status, its event log (a failed log does not
    resume: its checkpoint is the state that failed) and its progress record; a run
    failed in ``archive`` loses its archived copy. The sample stays, so the same sample
    runs again. Returns the names of the runs removed (from either).
    """
    out, names = Path(out), []
    for spec in specs:
        forgot = False
        mine = read_status(out, spec)
        if mine is not None and mine.get("status") == "failed":
            for path in (status_path(out, spec), log_path(out, spec),
                         archived_path(out, spec), progress_path(out, spec)):
                path.unlink(missing_ok=True)
            forgot = True
        theirs = archive_file(Path(archive), spec) if archive is not None else None
        if theirs is not None and theirs.exists():
            status, _ = arc.read_archived(theirs)
            if status.get("status") == "failed":
                theirs.unlink()
                forgot = True
        if forgot:
            names.append(spec.name)
    return names
