"""Hard crashes: real ``granular run`` processes and ensembles killed with SIGKILL.

A run killed at a random moment (seeded, so the moments are the same in every test
run) must leave an event log that reads back (or no file at all, if it died before
creating one) whose committed rows are a prefix of the uninterrupted run's, and
``--resume`` must then continue to exactly the uninterrupted result: the same HDF5
contents, so the same event sequence and the same final positions to the bit. The
chains below kill the same run again and again, each resume being killed in turn;
``benchmarks/reliability/catalogue.py`` runs a broader sweep with the same helpers.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from samples import assert_same_contents, h5_contents, relaxed_packing

from granular.cli import main
from granular.errors import FileFormatError
from granular.io.eventlog import read_checkpoint, read_eventlog

#: The seed of the kill moments.
KILL_SEED = 20261212
#: (driver, sample (n, seed), run arguments) per case: a few events each, seconds per run.
#: "gqsm-inside" commits after every move inside its rearrangements (2, 7 and 17 moves),
#: and in steps of 0.02, so that about half of its 43 commits are inside them.
RUNS = {
    "gqsm": ("gqsm", (36, 2), ["--q-max", "0.4", "--dq", "0.002"]),
    "asd": ("asd", (36, 3), ["--q-max", "0.2", "--dq", "0.001"]),
    "gqsm-inside": ("gqsm", (36, 2), ["--q-max", "0.4", "--dq", "0.02", "--option",
                                      "resume_every=1", "--checkpoint-every", "0"]),
}


def run_command(sample: Path, out: Path, driver: str, args: list[str]) -> list[str]:
    """``granular run`` in a fresh interpreter, resuming when ``out`` exists."""
    cmd = [sys.executable, "-m", "granular.cli", "run", str(sample), "--driver", driver,
           *args, "-o", str(out), "--quiet"]
    return cmd + (["--resume"] if out.exists() else [])


def _signature(path: Path | None):
    """(mtime, size) of a file, of every file in a folder, or None when absent."""
    try:
        if path.is_dir():
            return tuple(sorted((p.name, *_signature(p)) for p in path.iterdir()
                                if p.is_file()))
        st = path.stat()
        return st.st_mtime_ns, st.st_size
    except (AttributeError, OSError, TypeError):
        return None


def _wait_for_group_exit(pgid: int, timeout: float) -> None:
    """Wait until no live (non-zombie) process is left in process group ``pgid``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        alive = False
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[2]) == pgid and fields[0] != "Z":
                alive = True
                break
        if not alive:
            return
        time.sleep(0.01)
    raise AssertionError(f"process group {pgid} still alive after SIGKILL")


def kill_at(cmd: list[str], delay: float, watch: Path | None = None, writes: int = 0,
            timeout: float = 300.0) -> tuple[bool, float]:
    """Start ``cmd`` and SIGKILL its process group ``delay`` seconds later.

    With ``watch``, the delay counts from the ``writes``-th change seen to that file
    (its appearance, or a change of its mtime or size, polled every 2 ms), so that the
    kill lands in the work, wherever the machine's load puts it, rather than in the
    interpreter's start-up. Returns (killed, seconds it ran); a process that ends
    before its kill must succeed.
    """
    with tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        seen = _signature(watch)
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err,
                                start_new_session=True)
        try:
            left = writes + 1 if watch is not None else 0
            while left and proc.poll() is None:
                now = _signature(watch)
                if now != seen:
                    seen, left = now, left - 1
                time.sleep(0.002)
            rc = proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=timeout)
            _wait_for_group_exit(proc.pid, timeout)  # pool workers too: their files close
            return True, time.perf_counter() - t0
        err.seek(0)
        assert rc == 0, err.read().decode()[-3000:]
        return False, time.perf_counter() - t0


def assert_prefix(part, full) -> None:
    """The committed rows of event log ``part`` are the first rows of ``full``, exactly."""
    for table in ("events", "steps"):
        a, b = getattr(part, table), getattr(full, table)
        n = len(a["q"])
        assert n <= len(b["q"])
        for k in a:
            assert np.array_equal(a[k], b[k][:n]), (table, k)
    assert np.array_equal(part.lost, full.lost[:len(part.lost)])
    assert np.array_equal(part.gained, full.gained[:len(part.gained)])
    assert part.diagnostics == full.diagnostics[:part.n_events]


def kill_chain(sample: Path, out: Path, driver: str, args: list[str], kills,
               reference: Path) -> list[dict]:
    """Kill ``granular run`` at each of ``kills`` (resuming each time), then finish it.

    ``kills``: (writes, delay) pairs, see :func:`kill_at` (writes < 0: the delay counts
    from the process start). After every kill the file, if any, must read back as a
    prefix of ``reference``. Returns one record per attempt: the kill moment, whether
    it was killed, the committed steps and events, and whether the committed checkpoint
    was taken inside a step.
    """
    full = read_eventlog(reference)
    history = []
    for writes, delay in [*kills, (-1, 600.0)]:
        killed, ran = kill_at(run_command(sample, out, driver, args), float(delay),
                              watch=out if writes >= 0 else None, writes=max(int(writes), 0))
        rec = {"writes": int(writes), "delay": float(delay), "killed": killed,
               "ran_s": ran, "steps": 0, "events": 0, "file": out.exists(), "inside": False}
        if out.exists():
            part = read_eventlog(out)  # never a FileFormatError
            assert_prefix(part, full)
            rec.update(steps=part.n_steps, events=part.n_events,
                       inside="env/q_target" in read_checkpoint(out))
        history.append(rec)
        if not killed:
            break
    assert not history[-1]["killed"]
    return history


def kill_moments(rng: np.random.Generator, k: int, max_writes: int = 40) -> list:
    """k kill moments (writes, delay): about a quarter during start-up and file creation
    (writes = -1, delay uniform in (0, 0.6) s from the process start, shorter than a
    whole run on a quiet machine), the rest during the steps and events (after 0 to
    max_writes changes of the log, then up to 20 ms)."""
    startup = rng.random(k) < 0.25
    writes = np.where(startup, -1, rng.integers(0, max_writes + 1, k))
    delay = np.where(startup, rng.uniform(0.0, 0.6, k), rng.uniform(0.0, 0.02, k))
    return list(zip(writes.tolist(), delay.tolist(), strict=True))


@pytest.fixture(scope="module")
def reference_runs(tmp_path_factory):
    """Each driver's sample and its uninterrupted event log (run in this process)."""
    root = tmp_path_factory.mktemp("crash")
    out = {}
    for case, (driver, (n, seed), args) in RUNS.items():
        sample = relaxed_packing(n, seed).save(root / f"sample-{case}.h5")
        full = root / f"full-{case}.h5"
        assert main(["run", str(sample), "--driver", driver, *args, "-o", str(full),
                     "--quiet"]) == 0
        out[case] = (sample, full)
    return out


@pytest.mark.parametrize("case, kills, max_writes",
                         [("gqsm", 3, 40), ("asd", 2, 40), ("gqsm-inside", 4, 20)])
def test_sigkill_then_resume_gives_the_uninterrupted_run(reference_runs, tmp_path, case,
                                                        kills, max_writes):
    sample, full = reference_runs[case]
    driver, _, args = RUNS[case]
    rng = np.random.default_rng([KILL_SEED, len(case)])
    part = tmp_path / "run.h5"
    history = kill_chain(sample, part, driver, args, kill_moments(rng, kills, max_writes),
                         full)
    assert sum(h["killed"] for h in history) >= kills // 2, history
    assert any(h["killed"] and h["steps"] > 1 for h in history), history  # mid-run kills
    if case == "gqsm-inside":  # and kills that left a checkpoint inside a rearrangement
        assert any(h["killed"] and h["inside"] for h in history), history
    assert_same_contents(h5_contents(full), h5_contents(part))
    a, b = read_checkpoint(full), read_checkpoint(part)
    assert a.keys() == b.keys()
    for k in a:  # the final state, positions included, to the bit
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k


# --- ensembles ----------------------------------------------------------------------
ENSEMBLE_CHILD = r"""
import sys
from granular.ensemble import run_ensemble, specs_for
specs = specs_for([16], [3], driver="asd", q_max=0.1, dq=0.002)
run_ensemble(specs, sys.argv[1], workers=int(sys.argv[2]), progress=False)
"""


def read_after_kill(path: Path, timeout: float = 30.0):
    """read_eventlog, waiting while a killed process's HDF5 file lock is still held.

    The kernel drops a SIGKILLed worker's flock a moment after the process group
    looks gone; "unable to lock file" is that, not damage, and any other error fails.
    """
    deadline = time.monotonic() + timeout
    while True:
        try:
            return read_eventlog(path)
        except FileFormatError as exc:
            if "unable to lock file" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def assert_same_ensemble(a: Path, b: Path) -> None:
    """Two ensemble folders hold the same samples, event logs and statuses (minus timings)."""
    files = sorted(p.relative_to(a) for p in a.rglob("*.h5"))
    assert files == sorted(p.relative_to(b) for p in b.rglob("*.h5"))
    for rel in files:
        assert_same_contents(h5_contents(a / rel), h5_contents(b / rel))
    for st in sorted(a.glob("runs/*.json")):
        x, y = (json.loads(p.read_text()) for p in (st, b / st.relative_to(a)))
        assert y["cpu_s_total"] >= y["cpu_s"] and y["wall_s_total"] >= y["wall_s"]
        for k in ("wall_s", "cpu_s", "wall_s_total", "cpu_s_total", "resumed", "skipped"):
            x.pop(k, None), y.pop(k, None)
        assert x == y and x["status"] == "done", st.name


def test_sigkill_of_an_ensemble_then_rerun_gives_the_same_files(tmp_path):
    from granular.ensemble import run_ensemble, specs_for

    ref = tmp_path / "ref"
    for seed in range(3):  # premade samples, so that the ensemble does not prepare
        relaxed_packing(16, seed + 4).save(ref / "samples" / f"N16-s{seed}.h5")
    run_ensemble(specs_for([16], [3], driver="asd", q_max=0.1, dq=0.002), ref,
                 workers=1, progress=False)
    assert len(list(ref.glob("runs/*.json"))) == 3
    out = tmp_path / "ens"
    shutil.copytree(ref / "samples", out / "samples")
    (out / "runs").mkdir()
    rng = np.random.default_rng([KILL_SEED, 99])
    killed = 0
    for writes in [*rng.integers(0, 40, 1), -1]:
        cmd = [sys.executable, "-c", ENSEMBLE_CHILD, str(out), "2"]
        # kill the parent and its two pool workers after some writes to out/runs
        was_killed, _ = kill_at(cmd, rng.uniform(0.0, 0.02) if writes >= 0 else 600.0,
                                watch=out / "runs" if writes >= 0 else None,
                                writes=max(int(writes), 0))
        killed += was_killed
        for log in (out / "runs").glob("*.h5"):
            read_after_kill(log)  # every log on disk reads back after the kill
        if not was_killed:
            break
    assert killed >= 1
    assert_same_ensemble(ref, out)


# --- SIGTERM: a batch queue's time limit -------------------------------------------
def term_after_writes(cmd: list[str], watch: Path, writes: int, timeout: float = 300.0):
    """Start ``cmd``, send SIGTERM to that process alone after ``writes`` changes of
    ``watch`` (see :func:`kill_at`); return (exit status, stderr). The process must
    still be running when the signal goes."""
    with tempfile.TemporaryFile() as err:
        seen = _signature(watch)
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err,
                                start_new_session=True)
        left = writes + 1
        while left and proc.poll() is None:
            now = _signature(watch)
            if now != seen:
                seen, left = now, left - 1
            time.sleep(0.002)
        assert proc.poll() is None, "finished before the signal: use a longer run"
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=timeout)
        _wait_for_group_exit(proc.pid, timeout)
        err.seek(0)
        return rc, err.read().decode()


def test_sigterm_stops_a_run_at_a_checkpoint_and_resume_gives_the_uninterrupted_run(
        reference_runs, tmp_path):
    sample, full = reference_runs["gqsm-inside"]
    driver, _, args = RUNS["gqsm-inside"]
    part = tmp_path / "run.h5"
    rc, err = term_after_writes(run_command(sample, part, driver, args), part, 8)
    assert rc == 143 and "stopped on SIGTERM" in err and "--resume" in err, err[-2000:]
    stopped = read_eventlog(part)
    assert_prefix(stopped, read_eventlog(full))
    assert stopped.n_steps < read_eventlog(full).n_steps  # it did stop early
    assert subprocess.run(run_command(sample, part, driver, args), timeout=300).returncode == 0
    assert_same_contents(h5_contents(full), h5_contents(part))


TERM_CHILD = r"""
import sys
from granular.ensemble import run_ensemble, specs_for
from granular.run_control import sigterm_stops
specs = specs_for([36], [3], driver="gqsm", q_max=0.4, dq=0.002)
with sigterm_stops():
    run_ensemble(specs, sys.argv[1], workers=2, progress=False)
"""


def test_sigterm_to_an_ensemble_stops_its_pool_workers_and_a_rerun_completes_it(tmp_path):
    from granular.ensemble import run_ensemble, specs_for

    specs = specs_for([36], [3], driver="gqsm", q_max=0.4, dq=0.002)
    ref, out = tmp_path / "ref", tmp_path / "ens"
    for seed in range(3):
        relaxed_packing(36, seed + 2).save(ref / "samples" / f"N36-s{seed}.h5")
    shutil.copytree(ref / "samples", out / "samples")
    run_ensemble(specs, ref, workers=1, progress=False)
    (out / "runs").mkdir()
    # the signal to the parent alone: it passes it on to its two workers
    rc, err = term_after_writes([sys.executable, "-c", TERM_CHILD, str(out)], out / "runs", 4)
    assert rc == 0, err[-3000:]  # the workers stopped their runs; the parent returned
    statuses = [p for p in (out / "runs").glob("*.json") if ".progress" not in p.name]
    stopped = [p for p in (out / "runs").glob("*.progress.json")
               if json.loads(p.read_text()).get("stopped")]
    assert len(statuses) < 3 and stopped, "the ensemble ran to its end: the signal came late"
    # the rerun in this process (the pool's stop is what was under test): it resumes
    # the stopped runs and starts the rest
    run_ensemble(specs, out, workers=1, progress=False)
    assert_same_ensemble(ref, out)
