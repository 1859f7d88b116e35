"""One run of an ensemble: its sample prepared or loaded, its log claimed, the run made
or resumed by :func:`granular.run.run_one`, its progress and status written."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from granular.analysis.order import bond_order
from granular.ensemble.layout import SampleSpec, log_path, progress_path, sample_path, status_path
from granular.ensemble.status import read_progress, read_status, write_json
from granular.errors import FileFormatError, FileInUseError, PreparationError
from granular.io.claim import Claim
from granular.packing import Packing
from granular.prepare import prepare
from granular.run import progress_record, run_one
from granular.run_control import Deadline

#: Seconds between the progress records a running sample writes inside a long step.
PROGRESS_EVERY_S = 10.0


def load_or_prepare(out: Path, spec: SampleSpec) -> Any:
    """The prepared packing of ``spec`` in ``out``, prepared (with the spec's size ratio
    and boundary) and saved there if missing or damaged (preparation is deterministic: the same
    packing either way)."""
    path = sample_path(out, spec)
    if path.exists():
        try:
            return Packing.load(path)
        except FileFormatError:
            pass  # a damaged file: prepare again (the result is the same)
    packing = prepare(spec.n, seed=spec.seed, size_ratio=spec.size_ratio,
                      boundary=spec.boundary)
    packing.save(path)
    return packing


def ordered_fraction(packing: Packing) -> float | None:
    """The fraction of the sample's discs in hexagonal order (|psi6| > 0.7,
    :func:`granular.analysis.order.bond_order`); None below 3 discs."""
    return bond_order(packing).ordered_fraction if packing.n >= 3 else None


def run_sample(spec: SampleSpec, out: str | Path, *,
               stop: Callable[[], bool] | None = None,
               analysers: Sequence[str] = ()) -> dict[str, Any]:
    """Run one sample into ``out`` (skipped if finished) and return its status dict.

    ``stop`` (say a :class:`~granular.run_control.Deadline`; by default
    :meth:`~granular.run_control.Deadline.never`, which a SIGTERM still brings forward
    where :func:`~granular.run_control.stop_on_sigterm` is on) is asked before the sample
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
    ``psi6_ordered_fraction`` (the sample's bond order, :func:`ordered_fraction`),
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
        write_json(status_path(out, spec), status)
        return {**status, "skipped": False}
    status["psi6_ordered_fraction"] = ordered_fraction(packing)
    log = log_path(out, spec)
    # a log that reads back resumes (InputError if made with other settings, q_max
    # included); a damaged or failed one starts again from q = 0
    outcome = run_one(packing, spec.settings(), log, resume="if_sound", extend=False,
                      analysers=analysers, stop=stop, progress_every_s=PROGRESS_EVERY_S,
                      on_progress=lambda env: write_json(progress_path(out, spec),
                                                         {**progress_record(env), **cost()}),
                      record_errors=True)  # a bad state fails the sample; a full disk raises
    env, failure = outcome.env, outcome.failure
    status["resumed"] = outcome.resumed
    if outcome.stopped:  # its checkpoint is committed: the next call resumes it
        record = {**progress_record(env), **cost(), "stopped": True}
        write_json(progress_path(out, spec), record)
        return {**status, "status": "stopped", "skipped": False,
                **{k: record[k] for k in ("q", "events", "wall_s", "cpu_s")}}
    status.update(status="failed" if failure else "done", q=float(env.q),
                  events=int(env.n_events), steps=int(env.step_index), **cost())
    if failure:
        status.update(stage="run", error=str(failure))
    write_json(status_path(out, spec), status)
    progress_path(out, spec).unlink(missing_ok=True)
    return {**status, "skipped": False}
