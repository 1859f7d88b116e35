"""Taichi's kernel cache survives a killed process: stale lock files are removed at init."""

import os
import subprocess
import sys
import time

import pytest

from granular import kernels


def _lock(path, age_s: float):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.touch()
    then = time.time() - age_s
    os.utime(path, (then, then))
    return path


def test_only_old_locks_are_removed(tmp_path):
    old = _lock(tmp_path / "ticache.lock", kernels.STALE_LOCK_S + 60)
    nested = _lock(tmp_path / "gfx" / "metadata.lock", 10 * kernels.STALE_LOCK_S)
    fresh = _lock(tmp_path / "other.lock", 1.0)  # may be a live process's: kept
    data = tmp_path / "kernel.tic"
    _lock(data, 10 * kernels.STALE_LOCK_S)       # cached kernels are not locks
    with pytest.warns(RuntimeWarning, match="stale Taichi cache lock"):
        removed = kernels.remove_stale_cache_locks(tmp_path)
    assert sorted(removed) == sorted([old, nested])
    assert not old.exists() and not nested.exists() and fresh.exists() and data.exists()
    assert kernels.remove_stale_cache_locks(tmp_path / "absent") == []


def test_a_fresh_process_clears_a_stale_lock_before_taichi_reads_the_cache(tmp_path):
    lock = _lock(tmp_path / "ticache.lock", 2 * kernels.STALE_LOCK_S)
    env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=str(tmp_path))
    proc = subprocess.run([sys.executable, "-c", "from granular import kernels; "
                           "kernels.init('cpu')"], env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "stale Taichi cache lock" in proc.stderr
    assert "Lock" not in proc.stderr.replace("stale Taichi cache lock", "")  # Taichi's own
    assert not lock.exists()



ENDING = """
import sys
import taichi as ti
from granular import kernels
kernels.init("cpu")
@ti.kernel
def twice(x: ti.f64) -> ti.f64:
    return 2.0 * x
twice(1.0)   # compiled into the fresh cache, which Taichi writes as the process ends
print("done", flush=True)
"""


def test_a_process_writes_the_kernel_cache_only_under_the_writer_lock(tmp_path):
    """Taichi writes its cache's index when the process ends and warns (and skips it) if
    another process holds its lock just then, as ensemble workers ending together would.
    granular.kernels.finalize makes the processes take turns: while another holds the
    writer lock, a process that has finished its work waits, and writes once it is free."""
    import fcntl

    cache = tmp_path / "cache"
    cache.mkdir()
    script = tmp_path / "ending.py"  # Taichi reads a kernel's source from its file
    script.write_text(ENDING)
    env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=str(cache))
    with open(cache / kernels.WRITE_LOCK, "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        proc = subprocess.Popen([sys.executable, str(script)], env=env, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        while proc.stdout.readline().strip() not in ("done", ""):
            pass  # Taichi's banner
        time.sleep(2.0)
        assert proc.poll() is None  # its work is done, but it waits for the lock
        assert not list(cache.rglob("*.tic"))  # and has written nothing yet
        fcntl.flock(held, fcntl.LOCK_UN)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "Lock" not in err
    assert list(cache.rglob("*.tic"))  # the kernel was cached once the lock was free
