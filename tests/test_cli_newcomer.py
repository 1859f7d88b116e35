"""A newcomer's first hour with the ``granular`` command (issue 35), each check running
the real command in a subprocess: huge requests refused with a figure, Ctrl-C obeyed,
one grammar, our output only on stdout, event logs described, degenerate requests
refused before any work, analysers from the command line."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from granular.io import read_eventlog

BIN = Path(sys.executable).with_name("granular")
COMMANDS = ("prepare", "info", "run", "compare", "reproduce")


def granular(*args, cwd=None, timeout=300):
    """``granular ARGS`` in a subprocess: the CompletedProcess (text)."""
    cmd = [str(BIN)] if BIN.exists() else [sys.executable, "-m", "granular.cli"]
    return subprocess.run([*cmd, *map(str, args)], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    """A 64-disc sample written by ``granular prepare`` (seed 1: first event at q = 0.011)."""
    path = tmp_path_factory.mktemp("newcomer") / "s.h5"
    done = granular("prepare", "--n", 64, "--seed", 1, "-o", path, "-q")
    assert done.returncode == 0, done.stderr
    return path


def _interrupt_when(args, marker, after_s=0.0, cwd=None):
    """Start ``granular ARGS``, send SIGINT once ``marker`` shows on its stderr (plus
    ``after_s``); return (CompletedProcess-like tuple, seconds from SIGINT to its end)."""
    cmd = [str(BIN)] if BIN.exists() else [sys.executable, "-m", "granular.cli"]
    # as from a terminal: SIGINT at its default, whatever this process inherited (a
    # pytest-xdist worker, like a background job of a shell, starts with it ignored)
    proc = subprocess.Popen([*cmd, *map(str, args)], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    err, seen = [], threading.Event()

    def read():
        for chunk in iter(lambda: proc.stderr.read(1), ""):
            err.append(chunk)
            if marker in "".join(err[-200:]):
                seen.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    assert seen.wait(240), "".join(err)
    time.sleep(after_s)
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    out = proc.stdout.read()
    proc.wait(120)
    took = time.monotonic() - sent
    reader.join(10)
    return proc.returncode, out, "".join(err), took


# --- 1. huge requests, Ctrl-C ------------------------------------------------------
def test_a_huge_sample_is_refused_with_the_memory_it_needs(tmp_path):
    done = granular("prepare", "--n", 10**9, "-o", tmp_path / "big.h5")
    assert done.returncode == 2
    need, have = map(float, re.search(r"needs about ([\d.e+]+) GB of memory, and this "
                                      r"machine has ([\d.e+]+) GB", done.stderr).groups())
    assert need > have and need > 10**9 * 10e3 / 1e9  # at least 10 kB per disc
    assert not (tmp_path / "big.h5").exists()


def test_the_memory_check_and_the_estimate():
    from granular.errors import InputError
    from granular.prepare import check_memory, estimate_cost

    small, big = estimate_cost(1024), estimate_cost(4096)
    assert big[0] > small[0] and big[1] > small[1]  # both grow with N
    check_memory(1024, available=10**12)
    with pytest.raises(InputError, match="needs about"):
        check_memory(1024, available=10**6)


def test_ctrl_c_stops_the_mixing_of_a_large_sample_promptly(tmp_path):
    # N = 3000 mixes for tens of seconds; before the MD ran in short launches, a SIGINT
    # waited for the whole stage
    rc, out, err, took = _interrupt_when(["prepare", "--n", 3000, "-o", tmp_path / "s.h5"],
                                         "mixing", after_s=2.0)
    assert rc == 130, err
    assert "granular prepare: interrupted (Ctrl-C)" in err
    assert took < 10, took  # a launch lasts a fraction of a second
    assert not (tmp_path / "s.h5").exists()


def test_ctrl_c_in_a_run_labels_the_state_it_stopped_in(sample, tmp_path):
    log = tmp_path / "r.h5"
    # steps of 1e-5 p: the run would take minutes to reach the sample's failure (q = 0.84),
    # so the SIGINT always lands inside it (with steps of 1e-3 it ended by itself 2 s after
    # its first progress line, and a SIGINT landing in the interpreter's exit killed it)
    rc, out, err, took = _interrupt_when(["run", sample, "--q-max", 5, "--dq", 1e-5,
                                          "-o", log], "events=", after_s=1.0)
    assert rc == 130 and "interrupted at q = " in err and "--resume" in err, \
        (rc, err[-3000:], out[-1000:])
    assert "inside a step (a rearrangement in progress, not an equilibrium" in out
    assert read_eventlog(log).n_steps >= 1  # the committed part stays readable


# --- 3. analysers --------------------------------------------------------------------
def test_run_with_analysers_writes_their_results_beside_the_log(sample, tmp_path):
    log = tmp_path / "run.h5"
    done = granular("run", sample, "--q-max", 0.05, "-o", log, "-q",
                    "--analyser", "increments", "--analyser", "fixed_increments:delta_q=0.01")
    assert done.returncode == 0, done.stderr
    data = read_eventlog(log)
    inc = json.loads((tmp_path / "run.increments.json").read_text())
    assert inc["n_events"] == data.n_events > 0
    columns = inc["results"]["samples"][0]["columns"]
    # GQSM strains change only at events: their increments add up to the final strain
    assert np.sum(columns["deps22"]) == pytest.approx(data.steps["eps22"][-1], rel=1e-9)
    fixed = json.loads((tmp_path / "run.fixed_increments.json").read_text())
    assert fixed["options"] == {"delta_q": 0.01} and fixed["results"]["delta_q"] == 0.01
    bad = granular("run", sample, "-o", tmp_path / "x.h5", "--analyser", "increments:x=1")
    assert bad.returncode == 2 and "does not take the options ['x']" in bad.stderr
    assert not (tmp_path / "x.h5").exists()


def test_reproduce_with_an_analyser_and_the_unified_flags(tmp_path):
    out = tmp_path / "rep"
    done = granular("reproduce", "--sizes", 36, "--samples", 1, "--no-md", "--q-max", 0.05,
                    "--dq", 0.01, "--n-boot", 0, "--option", "gqsm:max_move=0.05",
                    "--analyser", "increments", "-o", out, "-q", "--workers", 1)
    assert done.returncode == 0, done.stderr
    logs = sorted((out / "ensemble" / "runs").glob("*.h5"))
    assert len(logs) == 1
    inc = json.loads(logs[0].with_name(f"{logs[0].stem}.increments.json").read_text())
    assert inc["n_events"] == read_eventlog(logs[0]).n_events
    assert read_eventlog(logs[0]).attrs["driver_options"]["max_move"] == 0.05
    summary = (out / "summary.md").read_text()
    assert "cannot test the paper's numbers" in summary  # N = 36 is far below 1024


# --- 4. one grammar ------------------------------------------------------------------
def _help(capsys, *args: str) -> str:
    """What ``granular ARGS --help`` prints, from :func:`granular.cli.main` in this process
    (the command's own start and exit status are checked by the subprocesses here)."""
    from granular.cli import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        main([*args, "--help"])
    assert exit_.value.code == 0
    return capsys.readouterr().out


def test_one_grammar_version_arch_and_registry_choices(capsys):
    from granular import drivers, loading
    from granular.cli import build_parser

    version = granular("--version")
    assert version.returncode == 0 and re.fullmatch(r"granular \S+\n", version.stdout)
    parser = build_parser()
    sub = next(a for a in parser._actions if hasattr(a, "choices") and a.choices)
    for name in COMMANDS:
        flags = {f for a in sub.choices[name]._actions for f in a.option_strings}
        assert {"-o", "--output", "--arch"} <= flags, name
    for name in ("run", "compare"):
        flags = {f for a in sub.choices[name]._actions for f in a.option_strings}
        assert {"--driver", "--drivers", "--analyser"} <= flags, name
    assert "--out" in {f for a in sub.choices["reproduce"]._actions for f in a.option_strings}
    run_help = _help(capsys, "run")
    flat = " ".join(run_help.split())
    for name in (*drivers.available(), *loading.available()):
        assert name in flat, name
    for name in ("", *COMMANDS):
        text = _help(capsys, *([name] if name else []))
        assert "``" not in text and ":func:" not in text, name
    bad = granular("info", "x.h5", "--arch", "abacus")
    assert bad.returncode == 2 and "unknown Taichi arch 'abacus'" in bad.stderr


# --- 5 and 6. our output only; event logs described ----------------------------------
def test_info_prints_only_its_report_on_stdout(sample, tmp_path):
    done = granular("info", sample)
    assert done.returncode == 0
    assert done.stdout.startswith(f"{sample}: Packing(n=64")
    assert "[Taichi]" not in done.stdout and "isostatic: yes" in done.stdout
    report = tmp_path / "report.txt"
    assert granular("info", sample, "-o", report).returncode == 0
    assert report.read_text().strip() == done.stdout.strip()


def test_info_summarises_an_event_log_and_run_keeps_its_input(sample, tmp_path):
    log = tmp_path / "run.h5"
    assert granular("run", sample, "--q-max", 0.02, "-o", log, "-q").returncode == 0
    data = read_eventlog(log)
    text = granular("info", log).stdout
    assert "event log of a gqsm run" in text and "seed 1" in text
    assert f"events: {data.n_events}" in text and "status: finished" in text
    assert "q = 0.02 after 20 steps" in text and "checkpoint: committed" in text
    copy = tmp_path / "s.h5"
    shutil.copy(sample, copy)
    before = copy.read_bytes()
    done = granular("run", copy, "-o", copy, "--force", "-q")
    assert done.returncode == 2 and "is the input sample itself" in done.stderr
    assert copy.read_bytes() == before


# --- 7. degenerate requests ----------------------------------------------------------
@pytest.mark.parametrize("args, message", [
    (["reproduce", "--sizes", "64", "--samples", "0", "-o", "{tmp}/rep"], "no GQSM sample"),
    (["compare", "--drivers", "nope", "-o", "{tmp}/cmp"], "unknown driver 'nope'"),
    (["compare", "--drivers", "gqsm:foo=1", "-o", "{tmp}/cmp"], "foo"),
    (["prepare", "--n", "16", "-o", "{tmp}/no/such/dir/s.h5"], "does not exist; create it"),
])
def test_degenerate_requests_are_refused_before_any_work(tmp_path, args, message):
    done = granular(*(a.format(tmp=tmp_path) for a in args))
    assert done.returncode == 2 and message in done.stderr, done.stderr
    assert "preparing N" not in done.stderr  # refused before any sample was made
    assert os.listdir(tmp_path) == []


# --- 8. numbers that say what they mean ------------------------------------------------
def test_no_negative_zero_and_the_small_preset_warning():
    from granular.cli import _num
    from granular.reproduce import _small_sizes, preset

    assert _num(-0.0) == "0" and _num(-1e-7) == "-1e-07"
    assert "cannot test the paper's numbers" in " ".join(_small_sizes(preset("quick")))
    assert _small_sizes(preset("paper")) == []


def test_compare_with_an_analyser_logs_each_driver_run(tmp_path):
    out = tmp_path / "cmp"
    done = granular("compare", "--n", 64, "--samples", 1, "--seed", 1, "--q-max", 0.02,
                    "--driver", "gqsm", "--analyser", "increments", "-o", out, "-q")
    assert done.returncode == 0, done.stderr
    staircase = json.loads((out / "comparison.json").read_text())["summary"]["gqsm"]
    inc = json.loads((out / "runs" / "gqsm-0.increments.json").read_text())
    # the analysed run is the same deterministic run as the comparison's
    assert inc["n_events"] == read_eventlog(out / "runs" / "gqsm-0.h5").n_events
    assert inc["n_events"] == staircase["events"] > 0
