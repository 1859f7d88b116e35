"""Many samples of many sizes: a local process pool by default, a Dask cluster on request.

Layout of an ensemble folder ``out``::

    out/samples/N{n}-s{seed}.h5          prepared packing (shared by every driver)
    out/runs/{driver}-N{n}-s{seed}.h5    HDF5 event log of the run (granular.eventlog)
    out/runs/{driver}-N{n}-s{seed}.json  status, written atomically when the run ends
    out/runs/{driver}-N{n}-s{seed}.archived.h5   a run taken from an archive (no event log)

A sample is finished when its status file exists; :func:`run_ensemble` skips
finished samples, so re-running the same command after a crash continues the
ensemble. Given a ``stop`` (a :class:`~granular.progress.Deadline`), the runs in flight
stop at it with a checkpoint committed, and the samples not started by then wait for
the next call. A sample interrupted mid-run resumes from the checkpoint of its event log
(the same machinery as ``granular run --resume``), so a crash loses at most the
environment step in flight of each sample being run, or its last minute inside a long
GQSM cascade. A driver failure
(:class:`~granular.errors.ConvergenceError`, e.g. the GQSM ``MechanismError``) or a
preparation failure is recorded in the status (``"status": "failed"``) and the
ensemble goes on; so is any other :class:`~granular.errors.GranularError` raised while
the sample runs (e.g. a driver state that is not a valid packing). A
:class:`~granular.errors.FileWriteError` (a full disk) stops the ensemble with nothing
recorded against the sample, which resumes once there is room; other exceptions are
bugs and stop it too.

A process claims a sample's log before it runs or exchanges it
(:mod:`granular.io.claim`): a sample that another process is running, say a second
bounded run started on the same folder by mistake, or another machine on a shared one,
is left to that process (status "running"), so two runs of the ensemble can share a
folder and each runs only what the other does not.

An archive (:mod:`granular.io.archive`, :func:`sync_archive`) keeps the status and
increments of every finished run in a few tens of kilobytes: finished runs copied from
it count as finished here, so an ensemble can move between machines, or outlive one,
at the cost of its small archive alone.

Every sample is deterministic given (n, seed, driver, options): preparation and
drivers give the same bits on the CPU whatever the number of threads, so the process
pool, a Dask cluster and a serial run produce identical files. Dask workers must see
the same file system as the caller (the folder is passed by path).
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
import time
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from granular import drivers
from granular.analysis import specs as analyser_specs
from granular.atomic_write import replace_with
from granular.env import BiaxialEnv, check_positive_step, steps_to
from granular.errors import (
    FileFormatError,
    FileInUseError,
    FileWriteError,
    GranularError,
    InputError,
    PreparationError,
)
from granular.io import archive as arc
from granular.io.claim import Claim, held, holder
from granular.io.eventlog import EventLog, read_checkpoint, read_eventlog
from granular.packing import Packing
from granular.prepare import prepare
from granular.progress import Deadline, Heartbeat, stop_on_sigterm, terminated

#: Seconds between the progress records a running sample writes inside a long step.
PROGRESS_EVERY_S = 10.0
#: Where claims on files hold nothing (:mod:`granular.io.claim`), a progress record older
#: than this is a run's that was killed (a live one is rewritten every PROGRESS_EVERY_S):
#: not shown as running.
STALE_S = 120.0
#: The statuses of a finished run (it has a status file); a ``stop`` leaves the others
#: "stopped" or "pending", and a run that another process holds is "running".
FINISHED = ("done", "failed")


@dataclass(frozen=True)
class SampleSpec:
    """One run of an ensemble: ``n`` discs prepared with ``seed``, loaded biaxially by
    ``driver`` from q = 0 to ``q_max`` in environment steps of ``dq`` (units of p)."""

    n: int
    seed: int
    driver: str = "gqsm"
    q_max: float = 0.2
    dq: float = 1e-3
    driver_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (isinstance(self.n, (int, np.integer)) and self.n >= 2):
            raise InputError(f"n must be an integer >= 2, got {self.n!r}")
        if not (isinstance(self.seed, (int, np.integer)) and self.seed >= 0):
            raise InputError(f"seed must be an integer >= 0, got {self.seed!r}")
        check_positive_step(self.q_max, self.dq)

    @property
    def name(self) -> str:
        """File stem of the run: ``{driver}-N{n}-s{seed}``."""
        return f"{self.driver}-N{self.n}-s{self.seed}"

    @property
    def n_steps(self) -> int:
        """Environment steps to reach q_max (the last may be shorter than dq)."""
        return steps_to(self.q_max, self.dq)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"n": int(self.n), "seed": int(self.seed), "driver": self.driver,
                "q_max": float(self.q_max), "dq": float(self.dq),
                "driver_options": dict(self.driver_options)}


def specs_for(sizes: Sequence[int], samples: Sequence[int], *, driver: str = "gqsm",
              q_max: float = 0.2, dq: float = 1e-3, first_seed: int = 0,
              driver_options: Mapping[str, Any] | None = None) -> list[SampleSpec]:
    """Specs for ``samples[k]`` samples of ``sizes[k]`` discs, seeds first_seed, +1, ...

    Ordered round-robin over the sizes (the first seed of every size, then the
    second, ...), so that an ensemble stopped part-way holds every size.
    """
    if len(sizes) != len(samples):
        raise InputError(f"{len(sizes)} sizes but {len(samples)} sample counts")
    if any(int(m) < 0 for m in samples):
        raise InputError(f"sample counts must be >= 0, got {list(samples)}")
    return [SampleSpec(int(n), first_seed + k, driver, float(q_max), float(dq),
                       dict(driver_options or {}))
            for k in range(max((int(m) for m in samples), default=0))
            for n, m in zip(sizes, samples, strict=True) if k < int(m)]


def check_drivers(specs: Iterable[SampleSpec]) -> None:
    """Build each driver of the specs once with its options: an unknown driver, an unknown
    option or one out of range raises InputError here, before any sample is prepared."""
    seen = set()
    for spec in specs:
        key = (spec.driver, json.dumps(dict(spec.driver_options), sort_keys=True, default=str))
        if key not in seen:
            seen.add(key)
            drivers.get(spec.driver)(**dict(spec.driver_options))


def sample_path(out: Path, spec: SampleSpec) -> Path:
    """Where the prepared packing of ``spec`` lives."""
    return Path(out) / "samples" / f"N{spec.n}-s{spec.seed}.h5"


def log_path(out: Path, spec: SampleSpec) -> Path:
    """Where the event log of ``spec`` lives."""
    return Path(out) / "runs" / f"{spec.name}.h5"


def status_path(out: Path, spec: SampleSpec) -> Path:
    """Where the status of ``spec`` is written when its run ends."""
    return Path(out) / "runs" / f"{spec.name}.json"


def archived_path(out: Path, spec: SampleSpec) -> Path:
    """Where the increments of a run taken from an archive live (it has no event log)."""
    return Path(out) / "runs" / f"{spec.name}.archived.h5"


def progress_path(out: Path, spec: SampleSpec) -> Path:
    """Where a running sample records its q and events after every step (removed when
    the run ends and its status is written)."""
    return Path(out) / "runs" / f"{spec.name}.progress.json"


def in_flight(out: Path, specs: Iterable[SampleSpec]) -> list[str]:
    """'name q=... (events, moves[, moves of the cascade in progress])' for each of
    ``specs`` with a progress record, i.e. running now when ``specs`` are the unfinished
    ones of an ensemble that is running."""
    out_lines = []
    for spec in specs:
        p = read_progress(out, spec)
        if p is not None and p["live"]:
            out_lines.append(f"{spec.name} q={p['q']:.4f} ({_counts(p)})")
    return out_lines


def _counts(record: Mapping[str, Any], *extra: str) -> str:
    """'E events[, M moves[, C in this cascade]][, extra...]' of a progress record."""
    parts = [f"{record['events']} events"]
    if record.get("moves") is not None:
        parts.append(f"{record['moves']} moves")
    if record.get("cascade"):
        parts.append(f"{record['cascade']} in this cascade")
    return ", ".join([*parts, *extra])


def read_progress(out: Path, spec: SampleSpec) -> dict[str, Any] | None:
    """The last progress record of ``spec`` with its age (``age_s``, from the file's
    modification time) and ``live`` (its run is going on: a process, this one included,
    holds the claim on its log; where claims hold nothing, the record is younger than
    :data:`STALE_S` and not written by a run that stopped at its ``stop``), or None if
    there is none or it cannot be read."""
    path = progress_path(out, spec)
    try:
        record = json.loads(path.read_text())
        age = time.time() - path.stat().st_mtime
    except (OSError, json.JSONDecodeError):
        return None
    if not (isinstance(record, dict) and "q" in record):
        return None
    live = held(log_path(out, spec))
    if live is None:
        live = age <= STALE_S and not record.get("stopped")
    return {**record, "age_s": age, "live": live}


def read_status(out: Path, spec: SampleSpec) -> dict[str, Any] | None:
    """The status of a finished sample, or None if it has not finished.

    InputError if the folder holds a run of the same name made with other settings
    (q_max, dq or driver options): reusing it would mix two ensembles.
    """
    path = status_path(out, spec)
    if not path.exists():
        return None
    try:
        status = json.loads(path.read_text())
    except json.JSONDecodeError:  # cannot happen with the atomic write; treat as unfinished
        return None
    _check_same_status(path, status, spec)
    return status


def _check_same_status(path: Path, status: Mapping[str, Any], spec: SampleSpec) -> None:
    """InputError unless the run of ``status`` had the settings of ``spec``."""
    _check_same_run(path, {k: status.get(k) for k in ("q_max", "dq", "driver_options")}, spec)


def _check_same_run(path: Path, stored: Mapping[str, Any], spec: SampleSpec) -> None:
    mine = spec.to_dict()
    diff = [k for k, v in stored.items() if v != mine[k]]
    if diff:
        raise InputError(f"{path} belongs to a run with " + ", ".join(
            f"{k}={stored[k]!r}" for k in diff) + " but this ensemble asks for " + ", ".join(
            f"{k}={mine[k]!r}" for k in diff) + "; use another output folder")


def _write_json(path: Path, data: Mapping[str, Any]) -> None:
    replace_with(path, json.dumps(data, indent=1, sort_keys=True).encode())


def load_or_prepare(out: Path, spec: SampleSpec) -> Any:
    """The prepared packing of ``spec`` in ``out``, prepared and saved there if missing
    or damaged (preparation is deterministic: the same packing either way)."""
    path = sample_path(out, spec)
    if path.exists():
        try:
            return Packing.load(path)
        except FileFormatError:
            pass  # a damaged file: prepare again (the result is the same)
    packing = prepare(spec.n, seed=spec.seed)
    packing.save(path)
    return packing


def run_sample(spec: SampleSpec, out: str | Path, *,
               stop: Callable[[], bool] | None = None,
               analysers: Sequence[str] = ()) -> dict[str, Any]:
    """Run one sample into ``out`` (skipped if finished) and return its status dict.

    ``stop`` (say a :class:`~granular.progress.Deadline`; by default
    :meth:`~granular.progress.Deadline.never`, which a SIGTERM still brings forward
    where :func:`~granular.progress.stop_on_sigterm` is on) is asked before the sample
    starts and as it runs (:meth:`~granular.env.BiaxialEnv.run_to`). Once it answers
    True the run commits a checkpoint and ends with ``status`` "stopped" (or "pending"
    if it had not started: nothing was done); no status file is written, its progress
    record stays (with ``stopped``: not live), and the next call resumes it. The run
    holds the claim on its log (:mod:`granular.io.claim`); a sample whose log another
    process holds is left to that process: ``status`` "running", with its ``holder``.

    Status keys: ``name``, the spec's fields, ``status`` ("done" or "failed"),
    ``stage`` and ``error`` for a failure, ``q`` reached, ``events``, ``steps``,
    ``wall_s`` and ``cpu_s`` (of this call; CPU seconds of the process that ran it, so
    exact where a process runs one sample at a time, as the process pool does),
    ``wall_s_total`` and ``cpu_s_total`` (the same over every attempt at the sample: a
    killed attempt's are taken from its last progress record, so up to
    ``PROGRESS_EVERY_S`` of each is missed), ``resumed`` (it continued a checkpoint),
    ``skipped`` (it had finished before; then the stored status is returned).

    ``analysers``: specs ``NAME[:KEY=VALUE...]`` (:mod:`granular.analysis.specs`) of
    analysers attached to the run; each one's results go beside the sample's log
    (``<log stem>.<NAME>.json``) when the run ends, and cover what this call ran.
    """
    out = Path(out)
    stop = Deadline.never() if stop is None else stop
    done = read_status(out, spec)
    if done is not None:
        return {**done, "skipped": True}
    if stop():
        before = read_progress(out, spec) or {}
        started = bool(before) or log_path(out, spec).exists()
        return {"name": spec.name, **spec.to_dict(), "skipped": False,
                "status": "stopped" if started else "pending",
                **{k: before[k] for k in ("q", "events") if k in before}}
    claim = Claim(log_path(out, spec))
    try:
        claim.acquire()
    except FileInUseError as exc:  # another process runs it: leave it to that one
        return {"name": spec.name, **spec.to_dict(), "skipped": False, "status": "running",
                "holder": exc.holder}
    try:
        done = read_status(out, spec)  # it may have finished while this process waited
        if done is not None:
            return {**done, "skipped": True}
        return _run_claimed(spec, out, stop, analysers)
    finally:
        claim.release()


def _run_claimed(spec: SampleSpec, out: Path, stop: Callable[[], bool],
                 analysers: Sequence[str] = ()) -> dict[str, Any]:
    """:func:`run_sample` once this process holds the claim on the sample's log."""
    t0, c0 = time.perf_counter(), time.process_time()
    # the cost of earlier attempts, from the last record of a run that was killed
    before = read_progress(out, spec) or {}
    cpu0, wall0 = float(before.get("cpu_s_total", 0.0)), float(before.get("wall_s_total", 0.0))

    def cost() -> dict[str, float]:
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        return {"wall_s": wall, "cpu_s": cpu, "wall_s_total": wall0 + wall,
                "cpu_s_total": cpu0 + cpu}

    status: dict[str, Any] = {"name": spec.name, **spec.to_dict(), "resumed": False}
    try:
        packing = load_or_prepare(out, spec)
    except PreparationError as exc:
        status.update(status="failed", stage="prepare", error=f"{type(exc).__name__}: {exc}",
                      q=0.0, events=0, steps=0, **cost())
        _write_json(status_path(out, spec), status)
        return {**status, "skipped": False}
    log = log_path(out, spec)
    checkpoint = None
    if log.exists():
        try:  # every committed part must read back: the resume copies them all
            attrs = read_eventlog(log).attrs
            _check_same_run(log, {"q_max": attrs.get("q_max"), "dq": attrs.get("dq")}, spec)
            checkpoint = None if "failure" in attrs else read_checkpoint(log)
        except FileFormatError as exc:  # nothing sound to resume: start the sample again
            warnings.warn(f"{exc}; {spec.name} starts again from q = 0", stacklevel=2)
            checkpoint = None
    extra = [analyser_specs.build(a) for a in analysers]
    env = BiaxialEnv(packing, driver=spec.driver, driver_options=dict(spec.driver_options),
                     analysers=[EventLog(log, overwrite=True,
                                         attrs={"dq": spec.dq, "q_max": spec.q_max}), *extra],
                     max_dq=spec.dq * (1 + 1e-9))
    failure = None
    live = Heartbeat(lambda: _write_json(progress_path(out, spec),
                                         {**_progress_record(env), **cost()}),
                     PROGRESS_EVERY_S)
    try:
        env.reset(options={"checkpoint": checkpoint} if checkpoint is not None else None)
        status["resumed"] = checkpoint is not None
        live.start()
        failure = env.run_to(spec.q_max, spec.dq, live, stop=stop)
    except FileWriteError:  # a full disk is no fault of the sample: stop, record nothing
        raise
    except GranularError as exc:  # raised outside a step (driver.reset), or a bad state
        failure = f"{type(exc).__name__}: {exc}"
    finally:
        live.stop()
        env.close()
    analyser_specs.save_concluded(analysers, extra, log)
    if env.stopped:  # its checkpoint is committed: the next call resumes it
        record = {**_progress_record(env), **cost(), "stopped": True}
        _write_json(progress_path(out, spec), record)
        return {**status, "status": "stopped", "skipped": False,
                **{k: record[k] for k in ("q", "events", "wall_s", "cpu_s")}}
    status.update(status="failed" if failure else "done", q=float(env.q),
                  events=int(env.n_events), steps=int(env.step_index), **cost())
    if failure:
        status.update(stage="run", error=str(failure))
    _write_json(status_path(out, spec), status)
    progress_path(out, spec).unlink(missing_ok=True)
    return {**status, "skipped": False}


def _progress_record(env: Any) -> dict[str, Any]:
    """q, events, steps and the driver's ``moves_done`` and ``moves_in_rearrangement``
    (``moves`` and ``cascade``, where it has them) of a run."""
    record = {"q": env.q, "events": env.n_events, "step": env.step_index}
    for key, attr in (("moves", "moves_done"), ("cascade", "moves_in_rearrangement")):
        value = getattr(env.driver, attr, None)
        if value is not None:
            record[key] = int(value)
    return record


def _init_worker(threads: int) -> None:
    """Pool worker start-up: Taichi on the CPU with ``threads`` threads; a SIGTERM stops
    the worker's run at a checkpoint (:func:`granular.progress.stop_on_sigterm`)."""
    from granular import kernels

    stop_on_sigterm()
    kernels.init("cpu", threads=threads)


@dataclass
class EnsembleResult:
    """The statuses of an ensemble (in the order of its specs) and its folder."""

    out: Path
    specs: list[SampleSpec]
    statuses: list[dict[str, Any]]

    @property
    def failed(self) -> list[dict[str, Any]]:
        """Statuses of the samples that failed."""
        return [s for s in self.statuses if s.get("status") == "failed"]

    @property
    def unfinished(self) -> list[dict[str, Any]]:
        """Statuses of the samples not finished: "stopped" or "pending" (a ``stop`` left
        them), or "running" (in another process)."""
        return [s for s in self.statuses if s.get("status") not in FINISHED]

    def samples(self, driver: str | None = None) -> list[Any]:
        """:class:`~granular.analysis.increments.SampleIncrements` of every finished run
        with a log.

        A failed run contributes the events before its failure (each is a complete
        rearrangement between two equilibria); a run that failed in preparation, or
        before its log's first commit, contributes nothing, and so does an unfinished one.
        """
        out = []
        for spec, st in zip(self.specs, self.statuses, strict=True):
            if (driver is not None and spec.driver != driver) or \
                    st.get("status") not in FINISHED:
                continue
            s = run_increments(self.out, spec, st)
            if s is not None:
                out.append(s)
        return out

    def counts(self) -> dict[str, dict[str, int]]:
        """Per driver and size: samples, done, failed, events."""
        out: dict[str, dict[str, int]] = {}
        for spec, st in zip(self.specs, self.statuses, strict=True):
            d = out.setdefault(f"{spec.driver} N={spec.n}",
                               {"samples": 0, "done": 0, "failed": 0, "events": 0})
            d["samples"] += 1
            d["done"] += int(st.get("status") == "done")
            d["failed"] += int(st.get("status") == "failed")
            d["events"] += int(st.get("events", 0))
        return out


def run_increments(out: Path, spec: SampleSpec, status: Mapping[str, Any]) -> Any:
    """The :class:`~granular.analysis.increments.SampleIncrements` of a finished run, from
    its event log or its archived copy; None for a run with no events to give (failed in
    preparation or before its log's first commit)."""
    if status.get("stage") == "prepare":
        return None
    try:  # an archived copy first: a log beside it is an attempt the archive superseded
        if archived_path(out, spec).exists():
            s = arc.read_archived(archived_path(out, spec))[1]
        elif log_path(out, spec).exists():
            s = read_eventlog(log_path(out, spec)).increments()
        else:
            return None
    except FileFormatError:  # a run that failed before its first commit
        return None
    if s is not None:
        s.seed = spec.seed
    return s


def archive_file(archive: Path, spec: SampleSpec) -> Path:
    """The file of ``spec`` in an archive folder."""
    return Path(archive) / f"{spec.name}.h5"


class Exchange(NamedTuple):
    """What :func:`sync_archive` did: the names of the runs written to the archive
    (``exported``), copied from it (``imported``), and those not parked because their
    run is going on (``running``: another process holds the claim on its log; where
    claims hold nothing, its progress record is younger than :data:`STALE_S`)."""

    exported: list[str]
    imported: list[str]
    running: list[str]


def parked_file(archive: Path, spec: SampleSpec) -> Path:
    """The parked log of ``spec`` (a stopped run) in an archive folder."""
    return Path(archive) / f"{spec.name}.stopped.h5.gz"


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
        _check_same_status(theirs, status, spec)
        arc.copy_archived(theirs, archived_path(out, spec))
        _write_json(status_path(out, spec), {**status, "archived": True})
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
        _write_json(progress_path(out, spec), record)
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


def finished_ensemble(specs: Iterable[SampleSpec], out: str | Path) -> EnsembleResult:
    """The samples among ``specs`` that have finished in ``out`` (done or failed), as an
    :class:`EnsembleResult` of those alone; nothing is run. InputError when none has."""
    specs = list(specs)
    out = Path(out)
    kept = [(spec, st) for spec in specs if (st := read_status(out, spec)) is not None]
    if not kept:
        raise InputError(f"no sample of this ensemble has finished in {out}")
    return EnsembleResult(out, [spec for spec, _ in kept],
                          [{**st, "skipped": True} for _, st in kept])


#: The states of :func:`sample_states`, in the order the table shows them.
STATES = ("done", "failed", "running", "stopped", "pending")


def sample_states(specs: Iterable[SampleSpec], out: str | Path, *,
                  archive: str | Path | None = None) -> list[dict[str, Any]]:
    """Where each of ``specs`` stands in the ensemble folder ``out`` (or, for a run not
    finished there, in the archive folder ``archive``, where a parked run counts as
    stopped); nothing is run or written.

    One dict per spec: ``name``, ``driver``, ``n``, ``seed``, ``state`` (one of
    :data:`STATES`: "done" or "failed" from its status; "running" if its progress record
    is fresh; "stopped" if it was started and is not running, so it resumes from its
    checkpoint; "pending" if never started) and, where known, ``q``, ``events``,
    ``moves``, ``cascade``, ``cpu_s`` (over every attempt, where recorded), ``error``,
    and for a run that another process holds, that process's ``holder`` record.
    """
    out = Path(out)
    rows = []
    for spec in specs:
        row: dict[str, Any] = {"name": spec.name, "driver": spec.driver, "n": spec.n,
                               "seed": spec.seed}
        status = read_status(out, spec)
        progress = read_progress(out, spec) if status is None else None
        if status is None and archive is not None:
            if archive_file(archive, spec).exists():
                status = arc.read_archived(archive_file(archive, spec))[0]
            elif progress is None and not log_path(out, spec).exists() and \
                    parked_file(archive, spec).exists():  # parked: it resumes from there
                progress = {**(arc.parked_progress(parked_file(archive, spec)) or {}),
                            "live": False}
        if status is not None:
            row.update(state=status["status"], q=status.get("q"), events=status.get("events"),
                       error=status.get("error"))
            # before cpu_s_total existed, cpu_s of a resumed run was its last part only
            row["cpu_s"] = status.get("cpu_s_total",
                                      None if status.get("resumed") else status.get("cpu_s"))
        elif progress is not None and "q" in progress:
            row.update(state="running" if progress["live"] else "stopped",
                       **{k: progress.get(k) for k in ("q", "events", "moves", "cascade")},
                       cpu_s=progress.get("cpu_s_total"))
        elif held(log_path(out, spec)):  # started elsewhere, no progress record yet
            row["state"] = "running"
        else:
            row["state"] = "stopped" if log_path(out, spec).exists() or progress else "pending"
        if row["state"] == "running":
            who = holder(log_path(out, spec))
            if who:
                row["holder"] = who
        rows.append(row)
    return rows


def _groups(rows: Sequence[Mapping[str, Any]]) -> dict[tuple[str, int], list[Any]]:
    """The rows of :func:`sample_states` per (driver, N), in the order they come."""
    groups: dict[tuple[str, int], list[Mapping[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["driver"], row["n"]), []).append(row)
    return groups


def cpu_left(rows: Sequence[Mapping[str, Any]]) -> dict[tuple[str, int], tuple[float, bool]]:
    """CPU seconds the unfinished samples of each (driver, N) of :func:`sample_states`
    still need, estimated, and whether the estimate is extrapolated.

    A sample of the group costs c_N, the mean CPU of its finished samples; a pending one
    needs c_N, a running or stopped one c_N less its CPU so far (not below 0). A group
    with no finished sample takes c_N = a N^b fitted (least squares in log-log) to the
    other sizes of its driver, when there are two or more: flagged True. Groups with
    nothing to estimate from are left out.
    """
    mean: dict[tuple[str, int], float] = {}
    for key, group in _groups(rows).items():
        cpu = [r["cpu_s"] for r in group if r["state"] in FINISHED and r.get("cpu_s")]
        if cpu:
            mean[key] = float(np.mean(cpu))
    out = {}
    for (driver, n), group in _groups(rows).items():
        cost, extrapolated = mean.get((driver, n)), False
        known = [(m, c) for (d, m), c in mean.items() if d == driver]
        if cost is None and len(known) >= 2:
            b, log_a = np.polyfit(np.log([m for m, _ in known]), np.log([c for _, c in known]), 1)
            cost, extrapolated = float(np.exp(log_a) * n**b), True
        if cost is not None:
            left = [max(cost - (r.get("cpu_s") or 0.0), 0.0) if r["state"] != "pending"
                    else cost for r in group if r["state"] not in FINISHED]
            out[(driver, n)] = (float(sum(left)), extrapolated)
    return out


def format_states(rows: Sequence[Mapping[str, Any]]) -> str:
    """A markdown table of :func:`sample_states` per driver and size, with the CPU hours
    of the finished samples and those left (:func:`cpu_left`), then one line for each
    sample that is running, stopped or failed."""
    left = cpu_left(rows)
    lines = ["| run | N | " + " | ".join(STATES) + " | events (finished) | CPU h (finished) "
             "| CPU h left (est.) |", "|---|---:|" + "---:|" * (len(STATES) + 3)]
    for (driver, n), group in _groups(rows).items():
        ended = [r for r in group if r["state"] in FINISHED]
        cpu = [r["cpu_s"] for r in ended if r.get("cpu_s") is not None]
        cpu_text = "n/a" if not cpu else f"{sum(cpu) / 3600:.2f}" + (
            "" if len(cpu) == len(ended) else f" ({len(cpu)} of {len(ended)} recorded)")
        todo, extrapolated = left.get((driver, n), (None, False))
        left_text = "n/a" if todo is None else f"{todo / 3600:.2f}" + (
            " (extrapolated in N)" if extrapolated else "")
        lines.append(f"| {driver} | {n} | "
                     + " | ".join(str(sum(r["state"] == s for r in group)) for s in STATES)
                     + f" | {sum(r.get('events') or 0 for r in ended)} | {cpu_text} "
                     f"| {left_text} |")
    if any(v for v, _ in left.values()):
        lines.append(f"* left, estimated: {sum(v for v, _ in left.values()) / 3600:.1f} CPU h "
                     "(the mean CPU of a finished sample of each size, less what each "
                     "unfinished one has used)")
    for row in rows:
        if row["state"] in ("running", "stopped") and row.get("q") is not None:
            cpu = () if row.get("cpu_s") is None else (f"{row['cpu_s']:.0f} CPU s so far",)
            who = row.get("holder") or {}
            by = (f"pid {who['pid']} on {who.get('host', '?')}",) if "pid" in who else ()
            lines.append(f"* {row['state']}: {row['name']} at q = {row['q']:.4f} "
                         f"({_counts(row, *cpu, *by)})")
        elif row["state"] == "stopped":
            lines.append(f"* stopped: {row['name']} (its log resumes from its checkpoint)")
        elif row["state"] == "failed":
            lines.append(f"* failed: {row['name']} at q = {row['q']:.4f}: {row['error']}")
    return "\n".join(lines) + "\n"


def run_ensemble(specs: Iterable[SampleSpec], out: str | Path, *, workers: int | None = None,
                 scheduler: str | Any | None = None, progress: bool = True,
                 on_done: Callable[[dict[str, Any]], None] | None = None,
                 stop: Callable[[], bool] | None = None,
                 analysers: Sequence[str] = ()) -> EnsembleResult:
    """Run every spec into ``out``: finished samples are skipped, the rest run in parallel.

    ``workers``: processes of the local pool (default: all cores); 1 runs the samples
    one after the other in this process. Samples whose run has started (it has a log)
    go first, then the others, each in the order of ``specs``. ``scheduler``: a ``dask.distributed``
    scheduler address (``"tcp://host:8786"``) or a ``distributed.Client``; then the
    samples run as Dask tasks on that cluster instead. ``progress`` shows a tqdm bar
    over the samples (failures in its postfix); ``on_done(status)`` is called for each
    sample as it finishes. ``stop`` (a :class:`~granular.progress.Deadline`, or any
    picklable callable) ends the runs in flight with a checkpoint once it answers True,
    and the samples not started then are left pending (:func:`run_sample`); the next
    call goes on with them. ``analysers``: analyser specs attached to every run that
    runs (:func:`run_sample`).
    """
    specs = list(specs)
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise InputError("two specs of the ensemble name the same run (driver, n, seed)")
    if workers is not None and not (isinstance(workers, int) and workers >= 1):
        raise InputError(f"workers must be an integer >= 1, got {workers!r}")
    check_drivers(specs)
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    statuses: dict[str, dict[str, Any]] = {}
    todo = []
    for spec in specs:
        st = read_status(out, spec)
        if st is None:
            todo.append(spec)
        else:
            statuses[spec.name] = {**st, "skipped": True}
    # the runs that have started go first (their order kept): they finish sooner, and a
    # bounded run that stops leaves fewer runs part-way
    todo.sort(key=lambda spec: not log_path(out, spec).exists())
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(specs), initial=len(statuses), unit="sample",
                   desc="granular ensemble", dynamic_ncols=True)

    last = ""

    def postfix() -> str:
        n_failed = sum(s.get("status") == "failed" for s in statuses.values())
        n_stopped = sum(s.get("status") in ("stopped", "pending") for s in statuses.values())
        n_elsewhere = sum(s.get("status") == "running" for s in statuses.values())
        running = in_flight(out, [s for s in todo if s.name not in statuses])
        return ", ".join([f"failed={n_failed}", *([f"stopped={n_stopped}"] if n_stopped else []),
                          *([f"elsewhere={n_elsewhere}"] if n_elsewhere else []),
                          *([f"last={last}"] if last else []),
                          *([f"running: {'; '.join(running)}"] if running else [])])

    def finished(st: dict[str, Any]) -> None:
        nonlocal last
        statuses[st["name"]] = st
        last = st["name"]
        if bar is not None:
            bar.set_postfix_str(postfix(), refresh=False)
            bar.update(1)
        if on_done is not None:
            on_done(st)

    ended = threading.Event()
    if bar is not None:  # the q of the samples in flight, every 10 s (samples take hours)

        def tick() -> None:
            while not ended.wait(10.0):
                bar.set_postfix_str(postfix())

        threading.Thread(target=tick, daemon=True).start()
    try:
        if not todo:
            pass
        elif scheduler is not None:
            _run_dask(todo, out, scheduler, finished, stop, analysers)
        elif (workers or os.cpu_count() or 1) == 1 or len(todo) == 1:
            for spec in todo:
                finished(run_sample(spec, out, stop=stop, analysers=analysers))
        else:
            _run_pool(todo, out, min(workers or os.cpu_count() or 1, len(todo)), finished,
                      stop, analysers)
    finally:
        ended.set()
        if bar is not None:
            bar.close()
    for spec in specs:  # a run left to another process may have finished since
        if statuses[spec.name].get("status") == "running":
            st = read_status(out, spec)
            if st is not None:
                statuses[spec.name] = {**st, "skipped": True}
    return EnsembleResult(out, specs, [statuses[s.name] for s in specs])


def _run_pool(todo: list[SampleSpec], out: Path, workers: int,
              finished: Callable[[dict[str, Any]], None],
              stop: Callable[[], bool] | None, analysers: Sequence[str] = ()) -> None:
    import multiprocessing
    import signal
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = multiprocessing.get_context("spawn")  # no Taichi runtime inherited through fork
    threads = max(1, (os.cpu_count() or 1) // workers)
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(threads,)) as pool:
        futures = [pool.submit(run_sample, spec, str(out), stop=stop,
                               analysers=analysers) for spec in todo]
        pending, forwarded = set(futures), False
        try:
            while pending:
                done, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
                for fut in done:
                    finished(fut.result())  # a bug in a worker re-raises here
                if terminated() and not forwarded:  # a SIGTERM to this process alone
                    for proc in list(getattr(pool, "_processes", {}).values()):
                        with contextlib.suppress(ProcessLookupError):  # each stops at a
                            os.kill(proc.pid, signal.SIGTERM)          # checkpoint
                    forwarded = True
        except BaseException:
            for other in futures:
                other.cancel()
            raise


def _run_dask(todo: list[SampleSpec], out: Path, scheduler: str | Any,
              finished: Callable[[dict[str, Any]], None],
              stop: Callable[[], bool] | None, analysers: Sequence[str] = ()) -> None:
    from distributed import Client, as_completed

    client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
    try:
        futures = client.map(run_sample, todo, out=str(out), stop=stop, analysers=analysers,
                             pure=False,
                             key=[f"granular-{s.name}-{time.time_ns()}" for s in todo])
        for fut in as_completed(futures):
            finished(fut.result())
    finally:
        if client is not scheduler:
            client.close()
