"""One sample, one event log, checkpoints and resume: the run flow of ``granular run``, of
every sample of an ensemble (:mod:`granular.ensemble`) and of ``granular compare``.

:func:`run_one` is the one place where a run starts or resumes::

    start = start_point(sample, settings, log, resume)  # the resume checks, once
    env = BiaxialEnv(start.packing, driver, loading, p, options, max_dq = dq / p,
                     analysers=[EventLog(log), *analysers named by specs, *observers])
    env.reset(options={"checkpoint": start.checkpoint, "stop": stop})  # q = 0, or the log's
    on_start(env)
    heartbeat(on_progress(env)): now, after every step, every progress_every_s between
    failure = env.run_to(q_max, dq, heartbeat, stop=stop)   # stop(): checkpoint, end
    (a stop inside the driver's reset or inside an MD step: StopRequested, nothing written)
    env.close()                                           # the analysers conclude
    save the results of each analyser named by a spec beside the log

A run resumes only from a log of the same sample, driver, driver options, loading path,
p and dq (:func:`check_resumable`; an InputError names what differs); its q_max may be
larger, which extends a finished run.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from granular import drivers
from granular.analysis import specs as analyser_specs
from granular.env import BiaxialEnv, check_positive_step
from granular.errors import (
    FileFormatError,
    FileWriteError,
    GranularError,
    InputError,
    StopRequested,
)
from granular.events import Observer
from granular.io.eventlog import EventLog, EventLogData, read_checkpoint, read_eventlog
from granular.packing import Packing
from granular.run_control import BAR_EVERY_S, Heartbeat

#: What :func:`run_one` does with the log named: ``"no"`` starts a new run (an existing
#: log is refused unless ``overwrite``), ``"yes"`` resumes it (it must exist and be sound),
#: ``"if_sound"`` resumes a log that reads back, and starts from q = 0 where there is
#: none, where it ended in a driver failure, or where it is damaged (with a warning): the
#: ensembles.
RESUME = ("no", "yes", "if_sound")


@dataclass(frozen=True)
class RunSettings:
    """What a run is: ``driver`` and the ``driver_options`` it sets, the ``loading`` path,
    ``p`` (None: the sample's metadata "p", else 1; on resume, the log's), and steps of
    ``dq`` from q = 0 to ``q_max`` (units of p).

    The options are passed to the driver as given (a driver may tell an option given at
    its default from one left out); on resume they must match the log's with the
    driver's defaults filled in (:func:`check_resumable`).
    """

    driver: str = "gqsm"
    driver_options: Mapping[str, Any] = field(default_factory=dict)
    loading: str = "biaxial"
    p: float | None = None
    q_max: float = 0.2
    dq: float = 1e-3

    def __post_init__(self) -> None:
        check_positive_step(self.q_max, self.dq)


@dataclass(frozen=True)
class Start:
    """Where a run starts: ``packing`` (the log's sample on resume), ``p``, and the
    ``checkpoint`` of the log to resume from (None: from q = 0)."""

    packing: Packing
    p: float
    checkpoint: dict[str, np.ndarray] | None = None


@dataclass
class RunOutcome:
    """What :func:`run_one` did.

    ``env`` the environment, closed (``q``, ``step_index``, ``n_events`` and the driver's
    state stay readable); ``resumed`` it continued a checkpoint; ``failure`` the driver's
    failure message, or None; ``stopped`` ``stop`` ended it, with a checkpoint committed
    (the log's last: a step that the driver abandoned on the stop, an MD relaxation,
    leaves the state of the step before); ``in_reset`` the stop came inside the driver's
    reset (MD's first relaxation): no step ran, and nothing was written (a log resumed
    stays as it was, a new one was not made); ``inside`` it ended inside a step (a
    rearrangement in progress: not an equilibrium);
    ``interrupted`` Ctrl-C ended it (with ``interruptible``); ``written`` the result files
    of the analysers named by specs, beside the log.
    """

    env: BiaxialEnv
    resumed: bool = False
    failure: str | None = None
    stopped: bool = False
    in_reset: bool = False
    inside: bool = False
    interrupted: bool = False
    written: list[Path] = field(default_factory=list)


def differing(stored: Mapping[str, Any], given: Mapping[str, Any]) -> list[str]:
    """The keys of ``given`` whose values differ from ``stored``'s, compared as JSON reads
    them back (a tuple is a list, 1 == 1.0)."""
    return [k for k in given if _plain(stored.get(k)) != _plain(given[k])]


def settings_differ(path: str | Path, stored: Mapping[str, Any],
                    given: Mapping[str, Any]) -> InputError:
    """The InputError of a run asked for with settings ``given`` where ``path`` holds one
    made with ``stored``: each setting that differs (:func:`differing`), both values."""
    keys = differing(stored, given)
    return InputError(f"{path} was run with " + ", ".join(f"{k}={stored.get(k)!r}" for k in keys)
                      + " but this run asks for " + ", ".join(f"{k}={given[k]!r}" for k in keys)
                      + "; give the same settings, or use another output file or folder")


def _plain(value: Any) -> Any:
    """``value`` as JSON reads it back (tuples are lists), for comparisons."""
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def check_resumable(log: str | Path, data: EventLogData, sample: Packing,
                    settings: RunSettings, *, extend: bool = True) -> None:
    """The resume checks: InputError unless the log ``data`` (read from ``log``) was
    started from ``sample`` (radii, positions and box equal, bit for bit) and run with the
    driver, driver options, loading path, dq and, when given, p of ``settings``, and,
    unless ``extend``, to its q_max (``extend``: a run may go on to another q_max, as
    ``granular run --resume`` extends a finished run; an ensemble, whose runs share one
    q_max, does not).

    The options are compared with the driver's defaults filled in on both sides (a log
    stores them so; an option it lacks is one the driver gained later, at its default).
    """
    old = data.sample
    if not (np.array_equal(old.radii, sample.radii)
            and np.array_equal(old.positions, sample.positions)
            and np.array_equal(old.lengths, sample.lengths)):
        raise InputError(f"{log} was started from another sample than this run's")
    attrs = data.attrs
    stored = {"driver": attrs.get("driver"), "loading": attrs.get("loading"),
              "dq": attrs.get("dq")}
    given = {"driver": settings.driver, "loading": settings.loading, "dq": settings.dq}
    if settings.p is not None:
        stored["p"], given["p"] = attrs.get("p"), float(settings.p)
    if not extend:
        stored["q_max"], given["q_max"] = attrs.get("q_max"), settings.q_max
    if stored["driver"] == settings.driver:  # options of another driver mean nothing here
        defaults = dict(drivers.get(settings.driver).defaults)
        theirs = {**defaults, **dict(attrs.get("driver_options") or {})}
        mine = {**defaults, **dict(settings.driver_options)}
        for key in sorted(set(theirs) | set(mine)):
            stored[f"option {key}"], given[f"option {key}"] = theirs.get(key), mine.get(key)
    if differing(stored, given):
        raise settings_differ(log, stored, given)


def start_point(sample: Packing, settings: RunSettings, log: str | Path | None = None, *,
                resume: str = "no", overwrite: bool = False, extend: bool = True) -> Start:
    """Where the run of ``settings`` on ``sample`` into ``log`` starts (see :data:`RESUME`),
    after :func:`check_resumable` (with ``extend``) on a log it resumes; nothing is
    written."""
    if resume not in RESUME:
        raise InputError(f"resume must be one of {list(RESUME)}, got {resume!r}")
    p = float(settings.p if settings.p is not None else sample.metadata.get("p", 1.0))
    fresh = Start(sample, p)
    log = None if log is None else Path(log)
    if resume == "no" or log is None:
        if log is not None and log.exists() and not overwrite:
            raise InputError(f"{log} exists; use --resume to continue it or --force to "
                             "overwrite it")
        if resume != "no":
            raise InputError("resuming a run needs its log")
        return fresh
    if not log.exists():
        if resume == "yes":
            raise InputError(f"cannot resume: {log} does not exist")
        return fresh
    try:  # every committed part must read back: the resume copies them all
        data = read_eventlog(log)
        failure = data.attrs.get("failure")
        checkpoint = None if failure is not None else read_checkpoint(log)
    except FileFormatError as exc:
        if resume == "yes":
            raise FileFormatError(f"{exc}; it cannot be resumed (start it again with "
                                  "--force)") from None
        warnings.warn(f"{exc}; {log.stem} starts again from q = 0", stacklevel=3)
        return fresh
    if failure is not None:
        if resume == "yes":
            raise InputError(f"{log} ended in a driver failure ({failure}); there is no "
                             "sound state to resume from (use --force)")
        return fresh
    check_resumable(log, data, sample, settings, extend=extend)
    p = float(settings.p) if settings.p is not None else float(data.attrs["p"])
    return Start(data.sample, p, checkpoint)


def run_one(sample: Packing, settings: RunSettings, log: str | Path | None = None, *,
            resume: str = "no", overwrite: bool = False, extend: bool = True,
            analysers: Sequence[str] = (),
            observers: Sequence[Observer] = (), stop: Callable[[], bool] | None = None,
            on_start: Callable[[BiaxialEnv], None] | None = None,
            on_progress: Callable[[BiaxialEnv], None] | None = None,
            progress_every_s: float = BAR_EVERY_S, checkpoint_every_s: float = 60.0,
            interruptible: bool = False, record_errors: bool = False) -> RunOutcome:
    """Run ``sample`` under ``settings`` through :class:`~granular.env.BiaxialEnv`, to
    ``settings.q_max`` or until ``stop()`` answers True; returns a :class:`RunOutcome`.

    ``log``: the HDF5 event log (:class:`~granular.io.eventlog.EventLog`, with ``dq`` and
    ``q_max`` among its attributes), None for a run without one (no checkpoints, no
    resume, no analysers by spec); ``resume`` and ``overwrite`` say what happens to an
    existing log (:data:`RESUME`, :func:`start_point`), ``extend`` whether a resumed run
    may go to another q_max than its log's (:func:`check_resumable`). ``analysers``: specs
    ``NAME[:KEY=VALUE...]`` (:mod:`granular.analysis.specs`), whose results go beside the
    log when the run ends; ``observers``: more observers, attached as they are (their
    results are the caller's). ``stop`` is asked before each step, where a step can
    be checkpointed, and by the driver between the batches of a long step or reset that
    it then abandons whole (:meth:`~granular.env.BiaxialEnv.run_to`,
    :meth:`~granular.env.BiaxialEnv.reset`). ``on_start(env)`` is
    called after the reset; ``on_progress(env)`` then, after every step and every
    ``progress_every_s`` seconds between, from a thread (never two at once).
    ``checkpoint_every_s``: the most seconds between checkpoints inside a step.
    ``interruptible``: Ctrl-C ends the run as a stop inside a step (``interrupted``)
    instead of propagating. ``record_errors``: a
    :class:`~granular.errors.GranularError` raised at the reset or by a bad state ends the
    run as a failure instead of propagating (the ensembles record it and go on); a
    :class:`~granular.errors.FileWriteError` (a full disk) propagates all the same.
    """
    specs = analyser_specs.check(analysers)
    if specs and log is None:
        raise InputError("analysers named by a spec save their results beside the event "
                         "log: give the run a log")
    start = start_point(sample, settings, log, resume=resume, overwrite=overwrite,
                        extend=extend)
    built = [analyser_specs.build(spec) for spec in specs]
    logs = [] if log is None else [EventLog(log, overwrite=overwrite or resume == "if_sound",
                                            attrs={"dq": settings.dq, "q_max": settings.q_max})]
    # max_dq is a multiple of p, with a little slack: the last step may be a rounding
    # error longer than dq (a p that is not a positive number is the env's to refuse)
    per_p = settings.dq / start.p if start.p > 0 and np.isfinite(start.p) else settings.dq
    env = BiaxialEnv(start.packing, driver=settings.driver, loading=settings.loading,
                     p=start.p, driver_options=dict(settings.driver_options),
                     analysers=[*logs, *built, *observers], max_dq=per_p * (1 + 1e-9),
                     checkpoint_every_s=checkpoint_every_s)
    outcome = RunOutcome(env)
    beat = Heartbeat((lambda: on_progress(env)) if on_progress is not None else _nothing,
                     progress_every_s)
    try:
        try:
            env.reset(options={"stop": stop} if start.checkpoint is None
                      else {"checkpoint": start.checkpoint, "stop": stop})
        except StopRequested:
            outcome.stopped = outcome.in_reset = True
            return outcome
        outcome.resumed = start.checkpoint is not None
        if on_start is not None:
            on_start(env)
        beat.start()
        outcome.failure = env.run_to(settings.q_max, settings.dq, beat, stop=stop)
        outcome.stopped, outcome.inside = env.stopped, env.stopped and not env.ready
    except KeyboardInterrupt:
        if not interruptible:
            raise
        outcome.interrupted = outcome.inside = True
    except FileWriteError:
        raise
    except GranularError as exc:
        if not record_errors:
            raise
        outcome.failure = f"{type(exc).__name__}: {exc}"
    finally:
        beat.stop()
        env.close()
    if log is not None:
        outcome.written = analyser_specs.save_concluded(specs, built, log)
    return outcome


def _nothing() -> None:
    """A progress report that reports nothing."""


def progress_record(env: BiaxialEnv) -> dict[str, Any]:
    """The progress counters of a run: ``q``, ``events``, ``step`` and, from the driver's
    :meth:`~granular.drivers.base.Driver.progress`, ``moves`` (where it counts them) and
    ``cascade`` (moves of the rearrangement in progress)."""
    counters = env.driver.progress()
    record: dict[str, Any] = {"q": env.q, "events": env.n_events, "step": env.step_index}
    if counters.moves is not None:
        record["moves"] = counters.moves
        record["cascade"] = counters.cascade
    return record
