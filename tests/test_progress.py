"""The heartbeat of progress reports: on time, never overlapping, silent after stop."""

import threading
import time

from granular.progress import Heartbeat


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
