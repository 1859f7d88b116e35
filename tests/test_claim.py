"""One writer per run: claims on files (granular.io.claim), in the event log and the CLI."""

import os
import signal
import subprocess
import sys

import pytest
from samples import ELSEWHERE, held_elsewhere

from granular.cli import main
from granular.env import BiaxialEnv
from granular.errors import FileInUseError, FileWriteError, InputError
from granular.io import EventLog
from granular.io.claim import Claim, holder, lock_path

#: A child process that claims argv[1], says so, and holds the claim until its stdin ends.
HOLDER = ("import sys; from granular.io.claim import Claim; c = Claim(sys.argv[1]).acquire(); "
          "print('held', flush=True); sys.stdin.read(); c.release()")


def _holding(path):
    child = subprocess.Popen([sys.executable, "-c", HOLDER, str(path)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "held"
    return child


def test_a_claim_held_by_another_process_is_refused_and_names_it(tmp_path):
    path = tmp_path / "run.h5"
    child = _holding(path)
    try:
        with pytest.raises(FileInUseError, match=rf"run.h5 is being written by another "
                                                 rf"process \(pid {child.pid} on "):
            Claim(path).acquire()
        assert holder(path)["pid"] == child.pid
        assert not path.exists()  # nothing was touched but the lock file
    finally:
        child.stdin.close()
        assert child.wait(30) == 0
    assert holder(path) is None  # released when it ended
    assert not lock_path(path).exists()
    with Claim(path):
        assert lock_path(path).exists()
    assert not lock_path(path).exists()


def test_a_killed_holder_leaves_no_claim_behind(tmp_path):
    path = tmp_path / "run.h5"
    child = _holding(path)
    child.send_signal(signal.SIGKILL)
    child.wait(30)
    assert lock_path(path).exists()  # no chance to remove it, but its lock went with it
    with Claim(path) as claim:
        assert holder(path) is None  # this process holds it now
        assert "held" in repr(claim)
    assert not lock_path(path).exists()


def test_claims_nest_within_a_process_and_exclude_every_other(tmp_path):
    path = tmp_path / "sub" / "run.h5"  # the folder is made
    outer = Claim(path).acquire()
    with Claim(path):
        pass
    with pytest.raises(BlockingIOError):  # another open file (another process) is refused
        with held_elsewhere(path):
            pass
    outer.release()
    outer.release()  # a second release is a no-op
    assert not lock_path(path).exists()
    with held_elsewhere(path):
        with pytest.raises(FileInUseError) as err:
            Claim(path).acquire()
        assert err.value.holder == ELSEWHERE and err.value.path == path
        assert "pid 424242 on elsewhere, since 2026-12-13 00:00:00 UTC" in str(err.value)
        assert isinstance(err.value, OSError)


def test_a_claim_needs_a_file_name_and_a_writable_folder(tmp_path):
    with pytest.raises(InputError, match="needs a file name"):
        Claim("")
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(FileWriteError, match="cannot be created"):
        Claim(blocker / "run.h5").acquire()


def test_an_event_log_claims_its_file_from_reset_to_close(small_packing, tmp_path):
    path = tmp_path / "run.h5"
    env = BiaxialEnv(small_packing, driver="gqsm", analysers=[EventLog(path)])
    with held_elsewhere(path):
        with pytest.raises(FileInUseError, match="run.h5 is being written by another"):
            env.reset()
        assert not path.exists()
    env.reset()
    assert holder(path) is None and lock_path(path).exists()  # this process's claim
    env.step(1e-3)
    env.close()
    assert not lock_path(path).exists()
    other = BiaxialEnv(small_packing, driver="gqsm", analysers=[EventLog(path)])
    with pytest.raises(InputError, match="exists"):  # a refused reset releases its claim
        other.reset()
    assert not lock_path(path).exists()
    other.close()


def test_granular_run_refuses_an_output_another_process_writes(small_packing, tmp_path,
                                                                capsys):
    sample, out = tmp_path / "sample.h5", tmp_path / "run.h5"
    small_packing.save(sample)
    args = ["run", str(sample), "--q-max", "0.004", "--dq", "0.002", "-o", str(out), "-q"]
    with held_elsewhere(out):
        assert main(args) == 2
        assert main([*args, "--resume"]) == 2
    err = capsys.readouterr().err
    assert err.count("run.h5 is being written by another process (pid 424242") == 2
    assert not out.exists()
    assert main(args) == 0 and out.exists() and not lock_path(out).exists()


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
@pytest.mark.filterwarnings("ignore:This process")  # fork with threads: the child only exits
def test_a_forked_child_does_not_inherit_the_claim(tmp_path):
    path = tmp_path / "run.h5"
    with Claim(path):
        pid = os.fork()
        if pid == 0:  # the child: another process, so the claim is its parent's
            try:
                Claim(path).acquire()
                code = 1
            except FileInUseError:
                code = 0
            os._exit(code)
        _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


def test_held_tells_who_holds_a_claim_and_writes_nothing_for_a_free_one(tmp_path):
    from granular.io.claim import held

    path = tmp_path / "runs" / "run.h5"
    assert held(path) is False and not (tmp_path / "runs").exists()  # nothing made
    with Claim(path):
        assert held(path) is True  # this process
    with held_elsewhere(path):
        assert held(path) is True  # another
    assert lock_path(path).exists()  # left by the other, unlocked
    assert held(path) is False and not lock_path(path).exists()  # taken over and removed


def test_a_waiting_claim_waits_for_the_other_process_to_let_go(tmp_path):
    import threading
    import time

    path = tmp_path / "report"
    taken, let_go = threading.Event(), threading.Event()

    def other():
        with held_elsewhere(path):
            taken.set()
            let_go.wait(30)

    thread = threading.Thread(target=other)
    thread.start()
    assert taken.wait(30)
    with pytest.raises(FileInUseError):
        Claim(path).acquire()
    threading.Timer(0.3, let_go.set).start()
    t0 = time.perf_counter()
    with Claim(path, wait=True) as claim:
        assert claim.locked and time.perf_counter() - t0 >= 0.25
    thread.join(30)
    assert not lock_path(path).exists()


def test_a_claim_taken_while_another_process_tests_it_still_succeeds(tmp_path):
    import threading

    path = tmp_path / "run.h5"
    taken = threading.Event()

    def probe():  # another process testing the claim (as held() does) for 0.1 s
        with held_elsewhere(path):
            taken.set()
            threading.Event().wait(0.1)

    thread = threading.Thread(target=probe)
    thread.start()
    assert taken.wait(30)
    with Claim(path) as claim:  # kept trying for GRACE_S, not refused
        assert claim.locked
    thread.join(30)
