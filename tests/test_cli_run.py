"""``granular run``: event log, refusal to overwrite, and exact resume after a hard crash."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from samples import assert_same_contents, damage_local_heap, h5_contents

from granular.cli import main
from granular.io import read_eventlog

TESTS = Path(__file__).parent
ARGS = ["--driver", "toy", "--q-max", "0.1", "--dq", "0.004"]


@pytest.fixture
def sample(small_packing, tmp_path):
    return str(small_packing.save(tmp_path / "sample.h5"))


def _cli_subprocess(args, env_extra=None, file_size_limit=None):
    """``granular`` in a fresh interpreter, with the toy drivers registered; with
    ``file_size_limit`` (bytes) no file it writes may grow beyond that (RLIMIT_FSIZE)."""
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import toy_driver; "
            "toy_driver.register(); from granular.cli import main; sys.exit(main(sys.argv[2:]))")
    if file_size_limit is not None:
        code = ("import resource, signal; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
                f"resource.setrlimit(resource.RLIMIT_FSIZE, ({file_size_limit},) * 2); " + code)
    env = {**os.environ, **(env_extra or {})}
    return subprocess.run([sys.executable, "-c", code, str(TESTS), *args], env=env,
                          capture_output=True, text=True, timeout=120)


def test_run_writes_the_event_log(toy, sample, tmp_path, capsys):
    out = tmp_path / "run.h5"
    assert main(["run", sample, *ARGS, "-o", str(out)]) == 0
    captured = capsys.readouterr()
    assert "events/s" in captured.err  # the progress bar
    assert "25 steps, 10 events" in captured.out
    data = read_eventlog(out)
    assert data.n_steps == 26 and data.n_events == 10
    assert data.steps["q"][-1] == 0.1
    assert np.allclose(data.steps["q"], np.arange(26) * 0.004, rtol=0, atol=1e-15)
    assert np.all(np.diff(data.events["q"]) > 0) and np.all(data.events["dq"] > 0)
    assert data.attrs["dq"] == 0.004 and data.attrs["q_max"] == 0.1
    assert data.attrs["driver"] == "toy"


def test_the_progress_bar_counts_the_moves_of_a_gqsm_run(sample, tmp_path, capsys):
    out = tmp_path / "gqsm.h5"
    assert main(["run", sample, "--driver", "gqsm", "--q-max", "0.2", "--dq", "0.01", "-o",
                 str(out)]) == 0
    moves = int(np.sum(read_eventlog(out).events["iterations"]))
    assert moves > 0 and f"moves={moves}" in capsys.readouterr().err  # the last redraw


def test_refuses_to_overwrite_without_resume_or_force(toy, sample, tmp_path, capsys):
    out = tmp_path / "run.h5"
    assert main(["run", sample, *ARGS, "-o", str(out), "--quiet"]) == 0
    before = out.read_bytes()
    assert main(["run", sample, *ARGS, "-o", str(out), "--quiet"]) == 2
    assert "exists; use --resume" in capsys.readouterr().err
    assert out.read_bytes() == before
    assert main(["run", sample, "--driver", "toy", "--q-max", "0.02", "--dq", "0.004", "-o",
                 str(out), "--quiet", "--force"]) == 0
    assert read_eventlog(out).n_steps == 6


def test_resume_after_a_hard_crash_gives_the_same_file(toy, sample, tmp_path):
    full, part = tmp_path / "full.h5", tmp_path / "part.h5"
    assert main(["run", sample, *ARGS, "-o", str(full), "--quiet"]) == 0
    # the process dies (os._exit, nothing closed) inside the step that holds event 6
    crashed = _cli_subprocess(["run", sample, *ARGS, "-o", str(part), "--quiet"],
                              {"TOY_CRASH_AT_EVENT": "6"})
    assert crashed.returncode == 3, crashed.stderr
    kept = read_eventlog(part)
    assert kept.n_events == 6 and 0 < kept.n_steps < 26  # everything before the step
    assert main(["run", sample, *ARGS, "-o", str(part), "--quiet", "--resume"]) == 0
    assert_same_contents(h5_contents(full), h5_contents(part))


def test_resume_in_a_subprocess_and_extending_a_run(toy, sample, tmp_path):
    full, part = tmp_path / "full.h5", tmp_path / "part.h5"
    assert main(["run", sample, *ARGS, "-o", str(full), "--quiet"]) == 0
    short = ["--driver", "toy", "--q-max", "0.048", "--dq", "0.004"]
    assert main(["run", sample, *short, "-o", str(part), "--quiet"]) == 0
    res = _cli_subprocess(["run", sample, *ARGS, "-o", str(part), "--quiet", "--resume"])
    assert res.returncode == 0, res.stderr
    assert_same_contents(h5_contents(full), h5_contents(part))
    # resuming a finished run changes nothing
    before = h5_contents(part)
    assert main(["run", sample, *ARGS, "-o", str(part), "--quiet", "--resume"]) == 0
    assert_same_contents(before, h5_contents(part))


def test_resume_refuses_other_settings(toy, sample, tmp_path, small_packing, capsys):
    out = tmp_path / "run.h5"
    assert main(["run", sample, *ARGS, "-o", str(out), "--quiet", "--resume"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["run", sample, "--driver", "toy", "--q-max", "0.02", "--dq", "0.004",
                 "-o", str(out), "--quiet"]) == 0
    assert main(["run", sample, "--driver", "toy", "--q-max", "0.1", "--dq", "0.002",
                 "-o", str(out), "--quiet", "--resume"]) == 2
    assert "dq=0.004" in capsys.readouterr().err
    assert main(["run", sample, *ARGS, "-o", str(out), "--quiet", "--resume",
                 "--option", "spacing=0.02"]) == 2
    assert "was run with option spacing=0.01 but this run asks for option spacing=0.02" \
        in capsys.readouterr().err
    other = tmp_path / "other.h5"
    moved = small_packing.with_dofs(small_packing.dofs * 1.01)
    moved.save(other)
    assert main(["run", str(other), *ARGS, "-o", str(out), "--quiet", "--resume"]) == 2
    assert "another sample" in capsys.readouterr().err


def test_resume_refuses_a_damaged_log_and_force_starts_it_again(toy, sample, tmp_path,
                                                                 capsys):
    out, full = tmp_path / "run.h5", tmp_path / "full.h5"
    assert main(["run", sample, *ARGS, "-o", str(full), "--quiet"]) == 0
    assert main(["run", sample, "--driver", "toy", "--q-max", "0.02", "--dq", "0.004",
                 "-o", str(out), "--quiet"]) == 0
    damage_local_heap(out, "events")
    before = out.read_bytes()
    assert main(["run", sample, *ARGS, "-o", str(out), "--quiet", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "run.h5: damaged, cannot be read" in err and "start it again with --force" in err
    assert out.read_bytes() == before
    assert main(["run", sample, *ARGS, "-o", str(out), "--quiet", "--force"]) == 0
    assert_same_contents(h5_contents(full), h5_contents(out))


def test_a_log_that_cannot_be_written_says_so_and_leaves_nothing_behind(toy, sample,
                                                                       tmp_path):
    out = tmp_path / "run.h5"
    assert main(["run", sample, "--driver", "toy", "--q-max", "0.02", "--dq", "0.004",
                 "-o", str(out), "--quiet"]) == 0
    before = out.read_bytes()
    # the rebuilt log may not reach a tenth of the old one's size, as on a full disk
    done = _cli_subprocess(["run", sample, *ARGS, "-o", str(out), "--quiet", "--resume"],
                           file_size_limit=len(before) // 10)
    assert done.returncode == 2, done.stderr
    assert "run.h5.tmp: cannot be written (File too large); run.h5 is left as it was" \
        in done.stderr
    assert "damaged" not in done.stderr
    assert out.read_bytes() == before and not (tmp_path / "run.h5.tmp").exists()
    assert main(["run", sample, *ARGS, "-o", str(out), "--quiet", "--resume"]) == 0
    assert read_eventlog(out).steps["q"][-1] == 0.1
    new = tmp_path / "new.h5"  # a new log: no file at all
    done = _cli_subprocess(["run", sample, *ARGS, "-o", str(new), "--quiet"],
                           file_size_limit=len(before) // 10)
    assert done.returncode == 2 and "new.h5.tmp: cannot be written (File too large); " \
        "new.h5 was not created" in done.stderr, done.stderr
    assert not new.exists() and not (tmp_path / "new.h5.tmp").exists()


def test_a_disk_near_full_stops_the_run_at_its_last_commit(toy, sample, tmp_path,
                                                          monkeypatch, capsys):
    import shutil

    full, out = tmp_path / "full.h5", tmp_path / "run.h5"
    assert main(["run", sample, *ARGS, "-o", str(full), "--quiet"]) == 0
    disk, calls = shutil.disk_usage(tmp_path), []

    def filling(path):  # the file is created, then the disk fills after 6 steps
        calls.append(path)
        return disk._replace(free=disk.free if len(calls) <= 7 else 10**6)

    monkeypatch.setattr(shutil, "disk_usage", filling)
    assert main(["run", sample, *ARGS, "-o", str(out), "--quiet"]) == 2
    assert "run.h5: only 1.0 MB free on its disk (min_free 67.1 MB); the run stops at its " \
        "last commit (step 6): make room, then resume it" in capsys.readouterr().err
    part = read_eventlog(out)
    assert part.n_steps == 7 and part.steps["q"][-1] == pytest.approx(0.024)
    monkeypatch.undo()
    assert main(["run", sample, *ARGS, "-o", str(out), "--quiet", "--resume"]) == 0
    assert_same_contents(h5_contents(full), h5_contents(out))


def test_stop_after_commits_and_resume_finishes_the_same_file(toy, sample, tmp_path,
                                                              monkeypatch, capsys):
    from granular.run_control import Deadline

    full, part = tmp_path / "full.h5", tmp_path / "part.h5"
    assert main(["run", sample, *ARGS, "-o", str(full), "--quiet"]) == 0
    calls = []  # the wall clock, replaced by a count of the calls: before steps 1, 2, ...
    monkeypatch.setattr(Deadline, "after", staticmethod(
        lambda s: lambda: calls.append(s) or len(calls) > 3))
    assert main(["run", sample, *ARGS, "-o", str(part), "--quiet", "--stop-after", "1h"]) == 0
    assert calls[0] == 3600.0
    assert "stopped after 1h at q = 0.012" in capsys.readouterr().err
    assert read_eventlog(part).n_steps == 4  # the reset row and steps 1-3
    monkeypatch.undo()
    assert main(["run", sample, *ARGS, "-o", str(part), "--quiet", "--resume"]) == 0
    assert_same_contents(h5_contents(full), h5_contents(part))
    assert main(["run", sample, *ARGS, "-o", str(tmp_path / "x.h5"), "--stop-after", "-1"]) == 2
    assert "a duration is like" in capsys.readouterr().err
    assert not (tmp_path / "x.h5").exists()


def test_bad_arguments(toy, sample, tmp_path, capsys):
    out = str(tmp_path / "x.h5")
    assert main(["run", sample, "--driver", "toy", "--dq", "0", "-o", out]) == 2
    assert main(["run", sample, "--driver", "nope", "-o", out, "--quiet"]) == 2
    assert "unknown driver 'nope'" in capsys.readouterr().err
    assert main(["run", sample, "--driver", "toy", "--option", "spacing", "-o", out]) == 2
    capsys.readouterr()
    assert main(["run", sample, "--driver", "toy", "--checkpoint-every", "-1", "-o", out]) == 2
    assert "checkpoint_every_s must be a number >= 0" in capsys.readouterr().err
    assert not (tmp_path / "x.h5").exists()  # refused before any file was made
    with pytest.raises(SystemExit):
        main(["run", sample, "-o", out, "--resume", "--force"])


def test_driver_options_from_the_command_line(toy, sample, tmp_path):
    out = tmp_path / "run.h5"
    assert main(["run", sample, *ARGS, "-o", str(out), "--quiet",
                 "--option", "spacing=0.02"]) == 0
    data = read_eventlog(out)
    assert data.attrs["driver_options"]["spacing"] == 0.02 and data.n_events == 5


def test_a_failed_run_is_not_resumed(toy, sample, tmp_path, capsys):
    out = tmp_path / "run.h5"
    args = ["run", sample, *ARGS, "-o", str(out), "--quiet", "--option", "fail_at=0.05"]
    assert main(args) == 1
    assert "toy failure" in capsys.readouterr().err
    assert read_eventlog(out).n_events == 4
    assert main([*args, "--resume"]) == 2
    assert "driver failure" in capsys.readouterr().err
