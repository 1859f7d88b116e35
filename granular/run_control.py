"""Long work: a heartbeat for its progress reports (a function called after each unit of
work and, from a thread, every few seconds in between, so that a report still moves while
one long unit, a GQSM cascade of hours, runs), and a wall-clock deadline to stop it at,
which a SIGTERM brings forward (what batch queues send at their time limit)."""

from __future__ import annotations

import math
import re
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from granular.errors import InputError

#: Seconds between the redraws of a progress bar (``granular run``).
BAR_EVERY_S = 2.0


class Heartbeat:
    """Calls ``report()`` when called, and every ``every_s`` seconds between
    :meth:`start` and :meth:`stop`. The calls never overlap (one lock), so ``report``
    may write one file or redraw one progress bar. Use as a context manager, or call
    start and stop."""

    def __init__(self, report: Callable[[], None], every_s: float):
        self.report, self.every_s = report, float(every_s)
        self._lock, self._stop = threading.Lock(), threading.Event()
        self._thread: threading.Thread | None = None

    def __call__(self, *_: Any) -> None:
        with self._lock:
            self.report()

    def _beat(self) -> None:
        while not self._stop.wait(self.every_s):
            self()

    def start(self) -> Heartbeat:
        """Report now and start the thread."""
        self()
        self._thread = threading.Thread(target=self._beat, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread (after its report in progress, if any)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def __enter__(self) -> Heartbeat:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


_DURATION = re.compile(r"(?:(\d+(?:\.\d*)?)h)?(?:(\d+(?:\.\d*)?)m)?(?:(\d+(?:\.\d*)?)s?)?")


def parse_duration(text: str) -> float:
    """Seconds in ``"2h30m"``, ``"90m"``, ``"1.5h"``, ``"45s"`` or ``"5400"`` (> 0);
    InputError otherwise."""
    match = _DURATION.fullmatch(str(text).strip())
    if not text or match is None or not any(match.groups()):
        raise InputError(f"a duration is like 2h30m, 90m, 45s or 5400 (seconds), got {text!r}")
    h, m, s = (float(g) if g else 0.0 for g in match.groups())
    seconds = 3600.0 * h + 60.0 * m + s
    if not (math.isfinite(seconds) and seconds > 0):
        raise InputError(f"a duration must be positive, got {text!r}")
    return seconds


def format_duration(seconds: float) -> str:
    """``"45 s"``, ``"12 min"``, ``"3.5 h"``, ``"2.1 days"``: a duration for people."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    if seconds < 172800:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} days"


#: The signals received since :func:`stop_on_sigterm` (their numbers).
_TERMINATED: list[int] = []


def _note_signal(signum: int, frame: Any) -> None:
    _TERMINATED.append(signum)


def stop_on_sigterm() -> Any:
    """Make SIGTERM in this process a request to stop: every :class:`Deadline` then
    answers True, so a run commits a checkpoint and stops as at its deadline. Returns
    the handler it replaced, or None where none can be installed (outside the main
    thread)."""
    import signal

    _TERMINATED.clear()
    try:
        return signal.signal(signal.SIGTERM, _note_signal)
    except ValueError:
        return None


#: The SIGINTs received inside :func:`sigint_latched` (their numbers).
_INTERRUPTED: list[int] = []


def _latch_interrupt(signum: int, frame: Any) -> None:
    _INTERRUPTED.append(signum)
    raise KeyboardInterrupt


def check_interrupt() -> None:
    """Raise KeyboardInterrupt if a Ctrl-C came inside :func:`sigint_latched`."""
    if _INTERRUPTED:
        raise KeyboardInterrupt


@contextmanager
def sigint_latched() -> Iterator[None]:
    """Inside the block a Ctrl-C (SIGINT) raises KeyboardInterrupt as usual and is also
    latched, so that :func:`check_interrupt` raises it again at the next point that polls
    it. Python ignores an exception raised in a weakref callback or a ``__del__`` (it
    prints "Exception ignored in ..."), and a signal handler can happen to run there: the
    latch keeps such a Ctrl-C from being lost. Outside the main thread it does nothing."""
    import signal

    _INTERRUPTED.clear()
    try:
        previous = signal.signal(signal.SIGINT, _latch_interrupt)
    except ValueError:
        previous = None
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
        _INTERRUPTED.clear()


def interruptible(stop: Callable[[], bool]) -> Callable[[], bool]:
    """``stop`` that first raises a latched Ctrl-C (:func:`check_interrupt`)."""

    def poll() -> bool:
        check_interrupt()
        return stop()

    return poll


@contextmanager
def sigterm_stops() -> Iterator[None]:
    """:func:`stop_on_sigterm` inside the block, the previous handler after it
    (:func:`terminated` still tells whether a SIGTERM came)."""
    import signal

    previous = stop_on_sigterm()
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def terminated() -> bool:
    """Whether a SIGTERM has come since :func:`stop_on_sigterm`."""
    return bool(_TERMINATED)


@dataclass(frozen=True)
class Deadline:
    """A wall-clock time (``time.time()``, seconds since the epoch) to stop at: called, it
    tells whether that time has come, or a SIGTERM (:func:`stop_on_sigterm`). Picklable,
    so it travels to pool and Dask workers (whose clocks must agree with the caller's)."""

    at: float

    @classmethod
    def after(cls, seconds: float) -> Deadline:
        """The deadline ``seconds`` from now."""
        return cls(time.time() + float(seconds))

    @classmethod
    def never(cls) -> Deadline:
        """No deadline: only a SIGTERM stops."""
        return cls(math.inf)

    def __call__(self) -> bool:
        return terminated() or time.time() >= self.at
