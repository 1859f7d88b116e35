"""Many samples of many sizes: a local process pool by default, a Dask cluster on request.

The files of an ensemble folder are listed in :mod:`granular.ensemble.layout`. A sample
is finished when its status file exists; :func:`run_ensemble` skips finished samples, so
re-running the same command after a crash continues the ensemble. Given a ``stop`` (a
:class:`~granular.run_control.Deadline`), the runs in flight stop at it with a checkpoint
committed, and the samples not started by then wait for the next call. A sample
interrupted mid-run resumes from the checkpoint of its event log
(:func:`granular.run.run_one`, the run flow of ``granular run --resume``), so a crash
loses at most the environment step in flight of each sample being run, or its last
minute inside a long GQSM cascade. A driver failure
(:class:`~granular.errors.ConvergenceError`, e.g. the GQSM ``MechanismError``) or a
preparation failure is recorded in the status (``"status": "failed"``) and the ensemble
goes on; so is any other :class:`~granular.errors.GranularError` raised while the sample
runs (e.g. a driver state that is not a valid packing). A
:class:`~granular.errors.FileWriteError` (a full disk) stops the ensemble with nothing
recorded against the sample, which resumes once there is room; other exceptions are bugs
and stop it too.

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

The package is split by concern: :mod:`~granular.ensemble.layout` (what names a run, where
its files are), :mod:`~granular.ensemble.status` (status files and progress records),
:mod:`~granular.ensemble.single` (one run), :mod:`~granular.ensemble.results` (statuses
and increments of an ensemble), :mod:`~granular.ensemble.sync` (archive exchange and
parking), :mod:`~granular.ensemble.states` (where each run stands, as a table) and
:mod:`~granular.ensemble.execution` (the pool and Dask). Everything public is imported here.
"""

from granular.ensemble.execution import run_ensemble
from granular.ensemble.layout import (
    SampleSpec,
    archive_file,
    archived_path,
    check_drivers,
    diameter_tag,
    log_path,
    parked_file,
    progress_path,
    sample_path,
    sample_tag,
    specs_for,
    status_path,
)
from granular.ensemble.results import EnsembleResult, finished_ensemble, run_increments
from granular.ensemble.single import PROGRESS_EVERY_S, load_or_prepare, run_sample
from granular.ensemble.states import STATES, cpu_left, format_states, sample_states
from granular.ensemble.status import FINISHED, STALE_S, in_flight, read_progress, read_status
from granular.ensemble.sync import Exchange, forget_failed, sync_archive

__all__ = ["FINISHED", "PROGRESS_EVERY_S", "STALE_S", "STATES", "EnsembleResult", "Exchange",
           "SampleSpec", "archive_file", "archived_path", "check_drivers", "cpu_left",
           "diameter_tag", "finished_ensemble", "forget_failed", "format_states", "in_flight",
           "load_or_prepare", "log_path", "parked_file", "progress_path", "read_progress",
           "read_status", "run_ensemble", "run_increments", "run_sample", "sample_path",
           "sample_states", "sample_tag", "specs_for", "status_path", "sync_archive"]
