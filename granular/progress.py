"""A heartbeat for progress reports: a function called after each unit of work and, from
a thread, every few seconds in between, so that a report still moves while one long
unit (a GQSM cascade of hours) runs."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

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
