"""The heartbeat of progress reports: on time, never overlapping, silent after stop; and
the wall-clock budget of a run: its durations and its deadline."""

import pickle
import threading
import time

import pytest

from granular.errors import InputError
from granular.run_control import Deadline, Heartbeat, parse_duration


def test_heartbeat_reports_on_call_and_on_time_and_never_twice_at_once():
    calls, active, overlaps = [], [0], [0]

    def report():
        active[0] += 1
        overlaps[0] += active[0] > 1
        calls.append((time.perf_counter(), threading.current_thread().name))
        time.sleep(0.002)
        active[0] -= 1

    beat = Heartbeat(report, every_s=0.01)
    with beat:
        assert len(calls) == 1  # one report at the start, from the caller
        t_end = time.perf_counter() + 0.3
        while time.perf_counter() < t_end:  # the caller reports too, as after each step
            beat()
            time.sleep(0.003)
    n = len(calls)
    time.sleep(0.05)
    assert len(calls) == n  # nothing after stop
    assert overlaps[0] == 0
    from_thread = [c for c in calls if c[1] != threading.current_thread().name]
    assert len(from_thread) >= 5  # about 30 in 0.3 s; a loaded machine gives fewer


@pytest.mark.parametrize("text, seconds", [("2h30m", 9000.0), ("90m", 5400.0), ("1.5h", 5400.0),
                                           ("45s", 45.0), ("5400", 5400.0), ("1h2m3s", 3723.0)])
def test_durations_read_as_seconds(text, seconds):
    assert parse_duration(text) == seconds


@pytest.mark.parametrize("text", ["", "soon", "0", "0h", "-5", "h", "2x", "1e3", "1m2h"])
def test_bad_durations_are_refused(text):
    with pytest.raises(InputError, match="duration"):
        parse_duration(text)


def test_a_deadline_comes_when_its_time_does_and_survives_pickling():
    assert Deadline(time.time() - 1.0)() and not Deadline.after(60.0)()
    later = Deadline.after(0.05)
    assert pickle.loads(pickle.dumps(later)) == later  # it travels to pool workers
    time.sleep(0.06)
    assert later()


@pytest.fixture
def clean_sigterm():
    """Forget any SIGTERM noted by a test, so that the next tests' deadlines are theirs."""
    from granular import run_control as progress

    yield
    progress._TERMINATED.clear()


def test_a_sigterm_brings_every_deadline_forward_and_the_handler_is_restored(clean_sigterm):
    import os
    import signal

    from granular.run_control import sigterm_stops, terminated

    before = signal.getsignal(signal.SIGTERM)
    assert not Deadline.never()() and not terminated()
    with sigterm_stops():
        assert signal.getsignal(signal.SIGTERM) is not before
        os.kill(os.getpid(), signal.SIGTERM)  # noted, not fatal
        time.sleep(0.05)
        assert terminated() and Deadline.never()() and Deadline.after(3600.0)()
    assert signal.getsignal(signal.SIGTERM) is before and terminated()
    with sigterm_stops():  # a new block starts afresh
        assert not terminated() and not Deadline.never()()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_ctrl_c_that_python_ignores_is_raised_again_at_the_next_poll():
    """A SIGINT whose KeyboardInterrupt is raised inside a ``__del__`` (where Python
    ignores exceptions, as in a weakref callback) is latched: the next poll raises it."""
    import gc
    import os
    import signal

    from granular.run_control import check_interrupt, interruptible, sigint_latched

    class SignalledWhileCollected:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)

    with sigint_latched():
        SignalledWhileCollected()   # collected at once: its KeyboardInterrupt is ignored
        gc.collect()
        poll = interruptible(lambda: False)
        with pytest.raises(KeyboardInterrupt):
            poll()
        with pytest.raises(KeyboardInterrupt):
            check_interrupt()
    check_interrupt()   # the latch ends with the block
    assert signal.getsignal(signal.SIGINT) is not None
