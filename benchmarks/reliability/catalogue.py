"""The reliability catalogue (issue 8): bad inputs tried, faults injected, and what happened.

    python -m benchmarks.reliability.catalogue              # everything; writes docs/reliability.md
    python -m benchmarks.reliability.catalogue --kills 8    # fewer SIGKILL points per driver
    python -m benchmarks.reliability.catalogue --skip-slow  # without the 10-20 s driver cases
    python -m benchmarks.reliability.catalogue --bad-input-only --output check.md

Each input of the catalogue is given to the public entry point it names and the
outcome is classified: ``refused`` (an error of ours, an InputError, whose message
names the problem), ``ran`` (a GranularError that is not an InputError: the input was
accepted and something failed later), ``foreign`` (an exception that is not ours) or
``accepted``. Bad input must be refused; for the environment the script also checks
that the state (its checkpoint, every array) is the same after the refusal. The fault
part kills real ``granular run`` processes and an ensemble with SIGKILL (and
interrupts some with SIGINT) at seeded moments, checks that every log reads back as a
prefix of the uninterrupted run, resumes, and compares the end result bit for bit;
then digests the same pipeline in two fresh processes with 1 and 2 Taichi threads.

Writes docs/reliability.md (generated: do not edit it by hand; ``--output`` another file)
and benchmarks/results/reliability.json. ``--bad-input-only`` tries the bad inputs alone
(in this process, a few seconds), without the faults and the determinism check. The
catalogue reuses the cases of tests/test_bad_input.py and the kill helpers of
tests/test_crash.py, loaded from their files (:func:`tests_module`).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from benchmarks.common import ROOT, command, result_path, write_json
from granular import kernels
from granular.errors import GranularError, InputError

DOC = ROOT / "docs" / "reliability.md"


def tests_module(name: str) -> types.ModuleType:
    """The module tests/{name}.py, imported from its file under its own name (the one
    already imported, as pytest does, when there is one): its helpers import each other
    by those names (``from samples import ...``)."""
    path = ROOT / "tests" / f"{name}.py"
    known = sys.modules.get(name)
    if known is not None and Path(getattr(known, "__file__", "")).resolve() == path:
        return known
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    sys.modules[name] = module
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


samples = tests_module("samples")  # first: the test modules import it by name
bad = tests_module("test_bad_input")
crash = tests_module("test_crash")
det = tests_module("test_determinism")
assert_same_contents, h5_contents = samples.assert_same_contents, samples.h5_contents
relaxed_packing = samples.relaxed_packing


# --- classification ------------------------------------------------------------------
def attempt(fn: Callable[[], Any], expect: str = "") -> dict[str, Any]:
    """Call ``fn`` and classify what happened; ``expect`` a regex the message must match."""
    t0 = time.perf_counter()
    try:
        fn()
        outcome, kind, message = "accepted", "", ""
    except InputError as exc:
        outcome, kind, message = "refused", type(exc).__name__, str(exc)
    except GranularError as exc:
        outcome, kind, message = "ran", type(exc).__name__, str(exc)
    except Exception as exc:  # a catalogue reports, it does not stop
        outcome, kind, message = "foreign", type(exc).__name__, str(exc)
    ok = outcome == "refused" and (not expect or re.search(expect, message) is not None)
    return {"outcome": outcome, "error": kind, "message": _short(message),
            "ok": bool(ok), "seconds": time.perf_counter() - t0}


def _short(text: str, width: int = 110) -> str:
    text = " ".join(text.split())
    return text if len(text) <= width else text[:width - 3] + "..."


class Catalogue:
    """Rows of (section, case, entry point, outcome)."""

    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []
        self.work = ""  # the temporary folder, shown as <tmp> in messages

    def add(self, section: str, case: str, entry: str, fn: Callable[[], Any],
            expect: str = "", check: Callable[[], str] | None = None) -> dict[str, Any]:
        row = {"section": section, "case": case, "entry": entry, **attempt(fn, expect)}
        if self.work:
            row["message"] = row["message"].replace(self.work, "<tmp>")
        if check is not None:  # e.g. "state unchanged"
            note = check()
            row["after"] = note
            row["ok"] = row["ok"] and note == "unchanged"
        self.rows.append(row)
        mark = "ok " if row["ok"] else "GAP"
        print(f"  [{mark}] {section}: {case}: {row['outcome']} {row['error']}", flush=True)
        return row


# --- bad input ---------------------------------------------------------------------
def packing_cases(cat: Catalogue) -> None:
    from granular.packing import Packing

    pk = relaxed_packing(36, 3)
    r, p, L = pk.radii, pk.positions, pk.lengths

    def with_(i=None, radius=None, pos=None, length=None):
        rr, pp, ll = r.copy(), p.copy(), L.copy()
        if radius is not None:
            rr[i] = radius
        if pos is not None:
            pp[i] = pos
        if length is not None:
            ll[i] = length
        return lambda: Packing(rr, pp, ll)

    sec, entry = "packing", "Packing(radii, positions, lengths)"
    cat.add(sec, "radius NaN", entry, with_(5, radius=np.nan), "radii of disc 5 is not finite")
    cat.add(sec, "position +inf", entry, with_(7, pos=[np.inf, 1.0]),
            "positions of disc 7 is not finite")
    cat.add(sec, "box length -inf", entry, with_(1, length=-np.inf), "L2 is not finite")
    cat.add(sec, "radius 0", entry, with_(3, radius=0.0), "radius of disc 3 is not positive")
    cat.add(sec, "radius -0.4", entry, with_(3, radius=-0.4), "radius of disc 3")
    cat.add(sec, "box length 0", entry, with_(0, length=0.0), "box lengths must be positive")
    cat.add(sec, "disc 9 outside the box by 0.3", entry,
            with_(9, pos=[L[0] - r[9] + 0.3, p[9, 1]]), "disc 9 at .* outside the box")
    radii, pos, lengths = bad._grid(9)  # discs 3 diameters apart; 4 is the middle one
    pos[5] = pos[4] + [0.3, 0.0]
    cat.add(sec, "disc 5 moved to 0.3 from disc 4 (9 discs)", entry,
            lambda: Packing(radii, pos, lengths), "discs 4 and 5 overlap by")
    for n in (0, 1):
        radii, pos, lengths = bad._grid(n)
        cat.add(sec, f"N = {n}", entry,
                lambda radii=radii, pos=pos, lengths=lengths, n=n:
                Packing(radii, pos.reshape(n, 2), lengths), "at least 2 discs")
    for name, make in {**bad.SHAPES, **bad.DTYPES}.items():
        args = make(r.copy(), p.copy(), L.copy())
        cat.add(sec, name, entry, lambda args=args: Packing(*args),
                "shape|rows|real numbers|not finite|L1, L2")
    cat.add(sec, "overlap_tol NaN", entry,
            lambda: Packing(r, p, L, overlap_tol=np.nan), "overlap_tol")
    cat.add(sec, "metadata a list", entry, lambda: Packing(r, p, L, metadata=[1]),
            "metadata must be a dict")


def file_cases(cat: Catalogue, work: Path) -> None:
    from granular.env import BiaxialEnv
    from granular.io.eventlog import EventLog
    from granular.packing import SCHEMA_VERSION, Packing

    pk = relaxed_packing(36, 3)
    sample = pk.save(work / "sample.h5")
    log = work / "run.h5"
    env = BiaxialEnv(pk, driver="gqsm", analysers=[EventLog(log, overwrite=True)])
    env.reset()
    for _ in range(10):
        env.step(0.01)
    env.close()
    files = {"sample": sample, "log": log}
    sec = "files"
    for which, loaders in (("sample", ["packing"]), ("log", ["eventlog", "checkpoint"])):
        raw = files[which].read_bytes()
        for frac in (0.0, 0.01, 0.5, 0.999):
            cut = work / f"cut-{which}-{frac}.h5"
            cut.write_bytes(raw[:int(len(raw) * frac)])
            for loader in loaders:
                cat.add(sec, f"{which} truncated to {frac:.1%} of its bytes", loader,
                        lambda cut=cut, loader=loader: bad.LOADERS[loader](cut),
                        "not a readable HDF5 file")
    junk = work / "junk.h5"
    junk.write_bytes(bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)))
    cat.add(sec, "4 KiB of random bytes", "packing", lambda: Packing.load(junk),
            "not a readable HDF5")
    cat.add(sec, "a folder", "eventlog", lambda: bad.LOADERS["eventlog"](work),
            "not a readable HDF5")
    cat.add(sec, "no such file", "packing", lambda: Packing.load(work / "absent.h5"),
            "no such file")
    import h5py

    other = work / "other.h5"
    with h5py.File(other, "w") as f:
        f["radii"] = np.ones(3)
        f.attrs["schema"] = "netcdf4-like"
    for loader in ("packing", "eventlog", "header", "checkpoint"):
        cat.add(sec, "HDF5 file of another program", loader,
                lambda loader=loader: bad.LOADERS[loader](other), "not a granular")
    cat.add(sec, "event log given as a packing", "packing", lambda: Packing.load(log),
            "not a granular packing")
    for which, loader, version in (("sample", "packing", SCHEMA_VERSION + 1),
                                   ("log", "eventlog", 2), ("log", "checkpoint", 99)):
        newer = work / f"newer-{which}-{loader}.h5"
        shutil.copy(files[which], newer)
        with h5py.File(newer, "r+") as f:
            f.attrs["schema_version"] = version
        cat.add(sec, f"{which} of schema version {version}", loader,
                lambda newer=newer, loader=loader: bad.LOADERS[loader](newer), "is newer")
    for case, (which, edit, loader, message) in sorted(bad.DAMAGE.items()):
        path = work / f"damaged-{len(cat.rows)}.h5"
        shutil.copy(files[which], path)
        with h5py.File(path, "r+") as f:
            edit(f)
        cat.add(sec, case, loader, lambda path=path, loader=loader: bad.LOADERS[loader](path),
                message)


def prepare_cases(cat: Catalogue) -> None:
    from granular import prepare

    sec, entry = "prepare", "prepare(n, seed, p, **options)"
    module = sys.modules["granular.prepare"]
    real = module.loose_state

    def no_work(*a, **k):
        raise AssertionError("prepare started working")

    cases = [("n = 0", {"n": 0}, "n must be at least 2"), ("n = 1", {"n": 1}, "at least 2"),
             ("n = 2.5", {"n": 2.5}, "integer"), ("n = '16'", {"n": "16"}, "integer"),
             ("seed = -1", {"seed": -1}, "seed"), ("p = NaN", {"p": np.nan}, "p must be"),
             ("p = 0", {"p": 0.0}, "p must be"), ("p = -1", {"p": -1.0}, "p must be"),
             ("phi0 = 0.9", {"phi0": 0.9}, "phi0"), ("damping = 11", {"damping": 11.0},
                                                   "damping"),
             ("k_n = inf", {"k_n": np.inf}, "k_n"), ("max_attempts = 0", {"max_attempts": 0},
                                                     "max_attempts"),
             ("max_md_steps = 2.5", {"max_md_steps": 2.5}, "max_md_steps"),
             ("unknown option", {"speed": 1.0}, "unknown preparation option"),
             ("arch = 'tpu'", {"arch": "tpu"}, "unknown Taichi arch")]
    module.loose_state = no_work
    try:
        for case, kw, message in cases:
            kw = {"n": 16, **kw}
            cat.add(sec, case, entry, lambda kw=kw: prepare(kw.pop("n"), **kw), message)
    finally:
        module.loose_state = real


def env_cases(cat: Catalogue) -> None:
    from granular.env import BiaxialEnv

    pk = relaxed_packing(36, 3)
    sec, entry = "environment", "BiaxialEnv(...)"
    for case, kw, message in [
            ("max_dq = NaN", {"max_dq": np.nan}, "max_dq"), ("max_dq = 0", {"max_dq": 0.0},
                                                             "max_dq"),
            ("p = -1", {"p": -1.0}, "pressure p"), ("p = 'high'", {"p": "high"}, "p must be"),
            ("unknown driver", {"driver": "dem"}, "unknown driver 'dem'"),
            ("unknown loading", {"loading": "shear"}, "unknown loading path"),
            ("driver_options a list", {"driver_options": [1]}, "driver_options"),
            ("analysers = 5", {"analysers": 5}, "analysers"),
            ("render_mode = 'human'", {"render_mode": "human"}, "render"),
            ("gqsm newton_tol = -1", {"driver": "gqsm", "driver_options": {"newton_tol": -1}},
             "newton_tol"),
            ("gqsm margin < 2 sqrt(2) max_move",
             {"driver": "gqsm", "driver_options": {"margin": 0.01}}, "margin"),
            ("gqsm unknown option", {"driver": "gqsm", "driver_options": {"speed": 1}},
             "no option"),
            ("asd cutoff = NaN", {"driver": "asd", "driver_options": {"cutoff": np.nan}},
             "cutoff"),
            ("asd max_pivots = 0", {"driver": "asd", "driver_options": {"max_pivots": 0}},
             "max_pivots"),
            ("no sample, n = 1", {"packing": None, "n": 1}, "n must be")]:
        kw = {"packing": pk, **kw}
        cat.add(sec, case, entry, lambda kw=kw: BiaxialEnv(**kw), message)

    for driver in ("gqsm", "asd"):
        env = BiaxialEnv(pk, driver=driver, max_dq=0.02)
        env.reset()
        env.step(0.02)
        before = bad._state(env)

        def unchanged(env=env, before=before) -> str:
            try:
                bad._same_state(before, bad._state(env))
                return "unchanged"
            except AssertionError as exc:
                return f"CHANGED ({exc})"

        for case, action in [("dq = NaN", np.nan), ("dq = +inf", np.inf),
                             ("dq = -inf", -np.inf), ("dq = 1e300", 1e300),
                             ("dq = 0.021 > max_dq", 0.021), ("dq = '0.01'", "0.01"),
                             ("dq = 0.01 + 0j", 0.01 + 0j), ("dq = True", True),
                             ("dq = None", None), ("dq of shape (2,)", np.array([0.01, 0.01])),
                             ("dq of shape (0,)", np.array([]))]:
            cat.add(sec, f"{driver}: step({case})", "BiaxialEnv.step", lambda a=action,
                    env=env: env.step(a), "dq", check=unchanged)
        ckpt = env.checkpoint()
        for case, (edit, message) in sorted(bad.BAD_CHECKPOINTS.items()):
            cat.add(sec, f"{driver}: resume from checkpoint with {case}",
                    "BiaxialEnv.reset(options={'checkpoint': ...})",
                    lambda edit=edit, env=env, c=ckpt: env.reset(options={"checkpoint": edit(c)}),
                    message, check=unchanged)
        cut = {k: (v[:1] if k.startswith("driver/") and v.ndim else v) for k, v in ckpt.items()}
        cat.add(sec, f"{driver}: resume from driver arrays cut to one element",
                "BiaxialEnv.reset(options={'checkpoint': ...})",
                lambda env=env, cut=cut: env.reset(options={"checkpoint": cut}), "checkpoint")
        cat.add(sec, f"{driver}: step after that refused resume", "BiaxialEnv.step",
                lambda env=env: env.step(0.01), "reset")
        env.close()
    loose = bad.Packing(*bad._grid(4))
    cat.add(sec, "sample that is no equilibrium (4 separate discs)",
            "BiaxialEnv.reset(options={'packing': ...})",
            lambda: BiaxialEnv(pk).reset(options={"packing": loose}), "isostatic")


def eventlog_cases(cat: Catalogue, work: Path) -> None:
    from granular.env import BiaxialEnv
    from granular.io.eventlog import EventLog

    sec = "event log"
    for case, kw, message in [("chunk = 0", {"chunk": 0}, "chunk"),
                              ("path = None", {"path": None}, "path"),
                              ("attrs with 'schema'", {"attrs": {"schema": "x"}}, "reserved"),
                              ("attrs value an object", {"attrs": {"x": object()}},
                               "cannot be stored"),
                              ("min_free = -1", {"min_free": -1}, "min_free")]:
        kw = {"path": work / "new-log.h5", **kw}
        cat.add(sec, case, "EventLog(...)", lambda kw=kw: EventLog(**kw), message)
    existing = work / "run.h5"
    before = existing.read_bytes()
    cat.add(sec, "a fresh run onto an existing log", "BiaxialEnv.reset with EventLog(path)",
            lambda: BiaxialEnv(relaxed_packing(36, 3), analysers=[EventLog(existing)]).reset(),
            "exists", check=lambda: "unchanged" if existing.read_bytes() == before
            else "CHANGED")


def cli_cases(cat: Catalogue, work: Path) -> None:
    import contextlib
    import io

    from granular.cli import main
    from granular.packing import Packing

    junk = work / "junk.h5"
    loose = Packing(*bad._grid(4)).save(work / "loose.h5")
    cut = work / "cut-log.h5"
    raw = (work / "run.h5").read_bytes()
    cut.write_bytes(raw[:len(raw) // 2])
    other = work / "other.h5"  # an HDF5 file of someone else's
    with h5py.File(other, "w") as f:
        f["x"] = [1, 2]
    names = {"root": str(work), "junk": str(junk), "log": str(work / "run.h5"),
             "sample": str(work / "sample.h5"), "loose": str(loose), "cut": str(cut),
             "other": str(other)}
    for case, (argv, message) in sorted(bad.CLI_CASES.items()):
        out = work / f"cli-out-{len(cat.rows)}.h5"
        args = [a.format(**names, out=str(out)) for a in argv]
        args += ["--quiet"] if args[0] != "info" else []

        def call(args=args, message=message, out=out):
            err = io.StringIO()
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                rc = main(args)
            text = err.getvalue().strip().splitlines()
            msg = text[-1] if text else ""
            if rc == 2 and msg.startswith("granular: error: ") and not out.exists():
                raise InputError(msg[len("granular: error: "):] + f" (exit status {rc})")
            raise RuntimeError(f"exit status {rc}: {msg}; output written: {out.exists()}")

        cat.add("command line", f"granular {case}", "granular " + args[0], call,
                re.escape(message))


def gap_cases(cat: Catalogue, slow: bool) -> None:
    """Arguments of the drivers, loading paths and statics."""
    sec = "drivers, loading, statics"
    for case, fn in sorted(bad.REFUSED.items()):
        cat.add(sec, case, case.split("(")[0].split(" ")[0], fn)
    for name in ("gqsm", "asd", "md"):
        d, loading = bad._driver(name)
        cat.add(sec, f"{name}: advance() before reset()", f"{name} driver",
                lambda d=d: list(d.advance(0.01)), "reset")
        cat.add(sec, f"{name}: reset(None, loading)", f"{name} driver",
                lambda d=d, loading=loading: d.reset(None, loading), "Packing")
        for q in (np.nan, np.inf, 1e300):
            d, loading = bad._driver(name)
            d.reset(relaxed_packing(36, 3), loading)
            cat.add(sec, f"{name}: advance({q})", f"{name} driver",
                    lambda d=d, q=q: list(d.advance(q)), "q_target")


def state_checks() -> list[dict[str, Any]]:
    """Each driver loaded to q = 0.2: is its state still a valid Packing (env.packing)?"""
    from granular import drivers
    from granular.env import BiaxialEnv

    out = []
    for name in drivers.available():
        env = BiaxialEnv(relaxed_packing(36, 3), driver=name, max_dq=0.005)
        env.reset()
        for _ in range(40):
            env.step(0.005)
        u = np.asarray(env.driver.state().u)
        pos, lengths, radii = u[:-2].reshape(-1, 2), u[-2:], relaxed_packing(36, 3).radii
        poke = np.maximum.reduce([radii - pos[:, 0], radii - pos[:, 1],
                                  pos[:, 0] + radii - lengths[0], pos[:, 1] + radii - lengths[1]])
        try:
            _ = env.packing
            verdict, message = "ok", ""
        except GranularError as exc:
            verdict, message = "gap", f"{type(exc).__name__}: {_short(str(exc), 90)}"
        out.append({"driver": name, "events": env.n_events, "outside": float(poke.max()),
                    "ok": verdict == "ok", "message": message})
        env.close()
    return out


# --- faults ------------------------------------------------------------------------
def kill_sweep(work: Path, case: str, kills: int, seed: int) -> dict[str, Any]:
    """SIGKILL chain of one case's run (tests/test_crash.py helpers and RUNS), then resume."""
    from granular.cli import main

    driver, (n, s), args = crash.RUNS[case]
    sample = relaxed_packing(n, s).save(work / f"kill-sample-{case}.h5")
    full = work / f"kill-full-{case}.h5"
    assert main(["run", str(sample), "--driver", driver, *args, "-o", str(full),
                 "--quiet"]) == 0
    rng = np.random.default_rng([seed, len(case)])
    history, problem = [], ""
    # the case that commits inside rearrangements has 43 commits in all
    remaining = crash.kill_moments(rng, kills, 20 if case == "gqsm-inside" else 40)
    part = work / f"kill-part-{case}-{seed}.h5"
    while remaining:  # restart the chain whenever a run finishes before the kills run out
        part.unlink(missing_ok=True)
        try:
            chunk = crash.kill_chain(sample, part, driver, args, remaining, full)
        except AssertionError as exc:
            problem = f"{type(exc).__name__}: {_short(str(exc), 200)}"
            break
        history += chunk
        remaining = remaining[len(chunk):]  # the moments used (and the final run)
        try:
            assert_same_contents(h5_contents(full), h5_contents(part))
        except AssertionError as exc:
            problem = f"resumed file differs: {_short(str(exc), 200)}"
            break
    killed = [h for h in history if h["killed"]]
    return {"driver": driver, "case": case, "kills": len(killed), "attempts": len(history),
            "no_file": sum(not h["file"] for h in killed),
            "mid_run": sum(h["steps"] > 1 for h in killed),
            "with_events": sum(h["events"] > 0 for h in killed),
            "problem": problem, "ok": not problem and len(killed) > 0, "history": history}


def sigint_sweep(work: Path, driver: str, count: int, seed: int) -> dict[str, Any]:
    """SIGINT (Ctrl-C) at seeded moments: exit status 130, a readable log, exact resume."""
    from granular.cli import main
    from granular.io.eventlog import read_eventlog

    _, (n, s), args = crash.RUNS[driver]
    sample = relaxed_packing(n, s).save(work / f"int-sample-{driver}.h5")
    full = work / f"kill-full-{driver}.h5"
    rng = np.random.default_rng([seed, 7])
    problems, statuses = [], []
    for k in range(count):
        part = work / f"int-part-{driver}-{k}.h5"
        cmd = crash.run_command(sample, part, driver, args)
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        seen, left = None, int(rng.integers(1, 30))
        while left and proc.poll() is None:
            now = crash._signature(part)
            if now != seen:
                seen, left = now, left - 1
            time.sleep(0.002)
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=300)
        err = proc.stderr.read().decode()
        statuses.append(rc)
        if rc not in (0, 130) or (rc == 130 and "--resume" not in err):
            problems.append(f"exit {rc}: {_short(err, 120)}")
            continue
        crash.assert_prefix(read_eventlog(part), read_eventlog(full))
        assert main(["run", str(sample), "--driver", driver, *args, "-o", str(part),
                     "--quiet", "--resume"]) == 0
        try:
            assert_same_contents(h5_contents(full), h5_contents(part))
        except AssertionError as exc:
            problems.append(f"resumed file differs: {exc}")
    return {"driver": driver, "signals": count, "exit_statuses": statuses,
            "problem": "; ".join(problems), "ok": not problems}


def prepare_kill_sweep(work: Path, count: int, seed: int) -> dict[str, Any]:
    """SIGKILL of ``granular prepare``: the output is either absent or a whole sample."""
    from granular.packing import Packing

    rng = np.random.default_rng([seed, 3])
    out = work / "prepared.h5"
    ref = work / "prepared-ref.h5"
    cmd = [sys.executable, "-m", "granular.cli", "prepare", "--n", "64", "--seed", "1",
           "--quiet"]
    t0 = time.perf_counter()
    crash.kill_at([*cmd, "-o", str(ref)], 600.0)
    span = time.perf_counter() - t0
    whole, absent, problems = 0, 0, []
    for _ in range(count):
        out.unlink(missing_ok=True)
        killed, _ = crash.kill_at([*cmd, "-o", str(out)], float(rng.uniform(0.5, span)))
        if not out.exists():
            absent += 1
            continue
        try:
            a, b = Packing.load(out), Packing.load(ref)
            assert np.array_equal(a.positions, b.positions)
            whole += 1
        except Exception as exc:
            problems.append(f"{type(exc).__name__}: {exc}")
    return {"kills": count, "absent": absent, "whole": whole, "span_s": span,
            "problem": "; ".join(problems), "ok": not problems}


def ensemble_kill_sweep(work: Path, kills: int, seed: int) -> dict[str, Any]:
    """SIGKILL of an ensemble (parent and two pool workers), re-run to the end."""
    from granular.ensemble import run_ensemble, specs_for

    ref = work / "ens-ref"
    shutil.rmtree(ref, ignore_errors=True)
    for s in range(3):
        relaxed_packing(16, s + 4).save(ref / "samples" / f"N16-s{s}.h5")
    run_ensemble(specs_for([16], [3], driver="asd", q_max=0.1, dq=0.002), ref, workers=1,
                 progress=False)
    out = work / "ens"
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(ref / "samples", out / "samples")
    (out / "runs").mkdir()
    rng = np.random.default_rng([seed, 99])
    killed, problem = 0, ""
    for writes in [*rng.integers(0, 60, kills), -1]:
        cmd = [sys.executable, "-c", crash.ENSEMBLE_CHILD, str(out), "2"]
        was, _ = crash.kill_at(cmd, rng.uniform(0.0, 0.02) if writes >= 0 else 600.0,
                               watch=out / "runs" if writes >= 0 else None,
                               writes=max(int(writes), 0))
        killed += was
        try:
            for log in (out / "runs").glob("*.h5"):
                crash.read_after_kill(log)
        except Exception as exc:
            problem = f"{type(exc).__name__}: {exc}"
            break
        if not was:
            break
    if not problem:
        try:
            crash.assert_same_ensemble(ref, out)
        except AssertionError as exc:
            problem = f"differs from the uninterrupted ensemble: {_short(str(exc), 200)}"
    return {"kills": killed, "problem": problem, "ok": not problem and killed > 0}


def full_disk_sweep(work: Path, count: int, seed: int) -> dict[str, Any]:
    """A disk that fills. No room for a new log (a file-size limit in a fresh interpreter,
    so that the write itself fails), then the free space below ``min_free`` after a
    seeded number of the log's checks, each followed by a resume with room."""
    import contextlib
    import io

    from granular.cli import main
    from granular.io.eventlog import read_eventlog

    driver, (n, s), args = crash.RUNS["gqsm-inside"]
    sample = relaxed_packing(n, s).save(work / "disk-sample.h5")
    full = work / "disk-full.h5"
    assert main(["run", str(sample), "--driver", driver, *args, "-o", str(full),
                 "--quiet"]) == 0
    problems = []
    new = work / "disk-new.h5"
    limit = full.stat().st_size // 20
    code = ("import resource, runpy, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
            f"resource.setrlimit(resource.RLIMIT_FSIZE, ({limit},) * 2); "
            "sys.argv = ['granular', *sys.argv[1:]]; "
            "runpy.run_module('granular.cli', run_name='__main__')")
    cmd = crash.run_command(sample, new, driver, args)
    done = subprocess.run([sys.executable, "-c", code, *cmd[3:]], capture_output=True,
                          text=True, timeout=300)
    if done.returncode != 2 or "cannot be written (File too large)" not in done.stderr \
            or new.exists() or new.with_name(new.name + ".tmp").exists():
        problems.append(f"new log under a size limit: exit {done.returncode}, "
                        f"{_short(done.stderr.strip()[-200:], 150)}")
    real, stops = shutil.disk_usage, []
    rng = np.random.default_rng([seed, 11])
    for checks in sorted(rng.choice(np.arange(1, 44), count, replace=False).tolist()):
        part = work / f"disk-part-{checks}.h5"
        def filling(path, checks=checks, calls=[]):  # noqa: B006 (one list per run)
            calls.append(path)
            return real(path)._replace(free=real(path).free if len(calls) <= checks else 0)

        err = io.StringIO()
        shutil.disk_usage = filling
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                rc = main(["run", str(sample), "--driver", driver, *args, "-o", str(part),
                           "--quiet"])
        finally:
            shutil.disk_usage = real
        try:
            assert rc == 2 and "make room, then resume it" in err.getvalue(), \
                f"exit {rc}: {err.getvalue()[-200:]}"
            if part.exists():
                crash.assert_prefix(read_eventlog(part), read_eventlog(full))
            stops.append(read_eventlog(part).n_steps - 1 if part.exists() else 0)
            assert main(["run", str(sample), "--driver", driver, *args, "-o", str(part),
                         "--quiet", *(["--resume"] if part.exists() else [])]) == 0
            assert_same_contents(h5_contents(full), h5_contents(part))
        except AssertionError as exc:
            problems.append(f"free space gone after {checks} checks: {_short(str(exc), 150)}")
    return {"stops": len(stops), "committed_steps": stops, "problem": "; ".join(problems),
            "ok": not problems}


def second_writer_sweep(work: Path, count: int, seed: int) -> dict[str, Any]:
    """Second ``granular run`` processes on a log that a first one is writing, started at
    seeded moments while it runs (a plain run, ``--resume`` and ``--force`` in turn).
    Each must exit 2 naming the first process, and the first run's log must end equal to
    an undisturbed run's. A second process that ends after the first is counted as late,
    not as refused (it may have come after the first had let go)."""
    from granular.cli import main

    driver, (n, s), args = crash.RUNS["gqsm"]
    sample = relaxed_packing(n, s).save(work / "writer-sample.h5")
    full, part = work / "writer-full.h5", work / "writer-part.h5"
    assert main(["run", str(sample), "--driver", driver, *args, "-o", str(full),
                 "--quiet"]) == 0
    rng = np.random.default_rng([seed, 13])
    cmd = [c for c in crash.run_command(sample, part, driver, args) if c != "--resume"]
    first = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             text=True)
    t0, seconds = time.perf_counter(), []
    modes = ([], ["--resume"], ["--force"])
    for k in range(count):
        time.sleep(float(rng.uniform(0.0, 0.3)))
        seconds.append((modes[k % 3], subprocess.Popen(
            cmd + modes[k % 3], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)))
    ended: dict[int, float] = {}  # when each process was first seen ended
    while len(ended) < count + 1:
        now = time.perf_counter()
        if now > t0 + 900:
            for proc in [first, *(p for _, p in seconds)]:
                proc.kill()
        for k, proc in enumerate([first, *(p for _, p in seconds)]):
            if k not in ended and proc.poll() is not None:
                ended[k] = now
        time.sleep(0.02)
    rc, err = first.returncode, first.stderr.read()
    refused, late, problems = 0, 0, []
    for k, (mode, proc) in enumerate(seconds, start=1):
        out = proc.stderr.read()
        if proc.returncode == 2 and \
                f"is being written by another process (pid {first.pid} " in out:
            refused += 1
        elif ended[k] >= ended[0]:
            late += 1
        else:
            problems.append(f"second writer {' '.join(mode) or 'plain'}: exit "
                            f"{proc.returncode}, {_short(out.strip()[-200:], 150)}")
    try:
        assert rc == 0, f"first run: exit {rc}, {err[-200:]}"
        assert_same_contents(h5_contents(full), h5_contents(part))
    except AssertionError as exc:
        problems.append(_short(str(exc), 200))
    return {"second_writers": count, "refused": refused, "late": late,
            "first_run_s": round(ended[0] - t0, 1), "problem": "; ".join(problems),
            "ok": not problems and refused > 0}


def determinism_check() -> dict[str, Any]:
    """The pipeline of tests/test_determinism.py in fresh processes with 1 and 2 threads."""
    digests = {}
    for threads in (1, 2):
        res = subprocess.run([sys.executable, "-c", det._CHILD, str(threads),
                              str(ROOT / "tests")], capture_output=True, text=True,
                             timeout=1200)
        line = next((x for x in res.stdout.splitlines() if x.startswith("DIGEST ")), None)
        digests[threads] = json.loads(line[7:]) if line else {"error": res.stderr[-500:]}
    same = digests[1] == digests[2] and "error" not in digests[1]
    return {"same": same, "events": {d: digests[1].get(d, {}).get("events")
                                     for d in ("gqsm", "asd")},
            "digests": digests[1]}


# --- report ------------------------------------------------------------------------
#: What is the same where: (what, where, checked by).
PORTABILITY_ROWS = [
    (
        'every float64 array of a run (states, forces, event logs)',
        'bit for bit on one machine with the same library versions (numpy, scipy,'
        ' OpenBLAS, HiGHS, Taichi), whatever the Taichi thread count, the process'
        ' or the pool worker',
        '`tests/test_determinism.py` (SHA-256 digests with 1 and 2 threads, '
        'above)',
    ),
    (
        'the events of GQSM and ASD: the pairs lost and gained, in order',
        'on any CPU; q, strains and box lengths within 1e-9 relative',
        '`tests/test_portability.py`: degenerate scenes (mirror-symmetric ties) '
        "and an ordinary N = 256 run, in subprocesses under numpy's baseline SIMD"
        ' (`NPY_DISABLE_CPU_FEATURES` set to every dispatch target the CPU has) '
        "and OpenBLAS's Nehalem kernels (`OPENBLAS_CORETYPE`, where the machine "
        'does not set it already); and `benchmarks/gqsm_archive_match.py`, which '
        'runs archived samples of `results/paper` again and compares them event '
        'by event',
    ),
    (
        'statistics (exponents, PDFs, the report of a preset)',
        'on any CPU, as they are computed from the events',
        'follows from the row above',
    ),
]
#: The extremes a user may try, each with its test: (extreme, what happens, what the
#: user is told, the tests). Figures from those tests (N = 64 seed 1 unless said).
EXTREMES_ROWS = [
    (
        'N = 2',
        '`prepare` gives an isostatic pair (N\' = 2, 2N + 2 = 6 contacts); GQSM and ASD '
        'load it to q = 0.2 p without an event or a strain, MD with its elastic strain',
        'nothing: it works (N = 0 or 1: `InputError` "n must be at least 2")',
        '`tests/test_extremes.py::test_two_discs`',
    ),
    (
        'N = 20000',
        '`Packing` validation and the cell-list pair search are tested there (a 142 x 142 '
        'lattice: its 2m(m - 1) disc pairs and 4m wall pairs, in 3 s with the compilation of '
        'its kernel). `prepare` is '
        'estimated at 0.46 GB and about 9 min and is not run by the tests; no test runs a '
        'driver above N = 4900 (the paper preset\'s largest)',
        '`granular prepare` prints the estimate before it starts; an `InputError` where '
        'the machine has less memory than the estimate',
        '`tests/test_extremes.py::test_twenty_thousand_discs_validate_and_find_their_'
        'contacts`, `::test_prepare_at_20000_discs_states_its_cost`',
    ),
    (
        'diameter ratio 1 (monodisperse, `size_ratio=1`)',
        'the discs crystallise into hyperstatic patches and the rigid stage\'s LP fails at '
        'every attempt; a monodisperse packing built by hand is not tested',
        '`PreparationError`: "... (size_ratio = 1: discs of nearly equal size crystallise '
        'into hyperstatic patches, which have no isostatic rigid equilibrium; samples of '
        'size_ratio 0.9 or less are prepared)"',
        '`tests/test_extremes.py::test_monodisperse_samples_are_refused_with_the_reason`',
    ),
    (
        'diameter ratio 0.9 to 1:10 (`size_ratio` 0.9 to 0.1)',
        'isostatic samples (at 1:10 the small discs rattle: 14 of 64); GQSM and ASD load '
        'them. MD is slower at 1:10: the smallest disc sets the time step (5 steps took '
        '18 s against 4 s at 0.9)',
        '`InputError` for a `size_ratio` outside [0.05, 1]',
        '`tests/test_extremes.py::test_size_ratios_from_09_to_1_to_10`, '
        '`::test_size_ratio_out_of_range_is_refused`',
    ),
    (
        'dq = 1e-9 p and dq = 0.2 p',
        'GQSM, ASD: steps of 1e-9 p change nothing (no event, zero strain); one step of '
        '0.2 p finds the events of twenty steps of 0.01 p at the same q (1e-9). MD reports '
        'one increment per step, so its events follow the steps',
        'a step above `max_dq p` (0.05 p by default) is refused: "|dq| = ... exceeds max_dq '
        'p = 0.05 p = ..."',
        '`tests/test_extremes.py::test_steps_from_1e9_to_02_give_the_same_events`',
    ),
    (
        'K_N = 1e2 p to 1e8 p (MD)',
        'at 1e8 p the strain at q = 0.05 p is GQSM\'s within 1e-6 (1.3e-8 measured); at '
        '1e2 p the sample is soft (eps22 0.019 against 0.0013) and its overlaps, f / K_N, '
        'are a few hundredths of a diameter. The time step goes as K_N^-1/2',
        'the state declares its overlap (`overlap_tol`, at most 0.1 d) and `env.packing` '
        'accepts it',
        '`tests/test_extremes.py::test_md_stiffness_from_1e2_to_1e8`',
    ),
    (
        'p = 1e-6 to 1e6',
        '`prepare` gives the same geometry, bit for bit (reduced units); GQSM and ASD the '
        'same events, q / p within 1e-9, strains within 1e-12, forces / p within 1e-9 of '
        'the largest; MD (K_N in units of p) strains within 1e-6 (2e-8 measured)',
        'bounds are given at the run\'s p: "|q| <= 1000 p (= 1e+09 at p = 1e+06)", '
        '"exceeds max_dq p = 0.05 p = ..."',
        '`tests/test_scale.py`',
    ),
    (
        'q past the sample\'s failure',
        'GQSM: near q = 0.84 p eps22 jumps from 0.011 to 0.12 in one rearrangement, and '
        'the run stops there (inside the rearrangement where it yields `InFlight`). MD: '
        'its increment at the failure strains 0.077, under the default `failure_strain` of '
        '0.1, so it runs on (0.16 by q = p) unless given 0.05. ASD: its linear program has '
        'no bounded solution near q = 1.12 p',
        'terminated, `info["failure"]` = "SampleFailedError: the sample failed at q = '
        '0.843779 (0.8438 p): one rearrangement moved a wall by a strain of 0.126 ..."; '
        'ASD: "ASDError: LP unbounded at q = 1.11648096: ... raise cutoff"',
        '`tests/test_extremes.py::test_gqsm_past_the_failure_stops_and_says_where`, '
        '`::test_failure_inside_a_long_rearrangement`, '
        '`::test_md_past_the_failure_and_failure_strain_none`, '
        '`::test_asd_past_the_failure_stops_on_its_cut_off`',
    ),
    (
        'every disc a rattler but a few',
        '56 discs of which 46 rattle (12 prepared, 44 small discs put in the voids): '
        'isostatic on its network; GQSM and ASD load it to 0.2 p, their first event at '
        'the same q, no overlap left. MD runs too (20 steps in 21 s: the small discs set '
        'the time step), not in the tests',
        'nothing: it works; the isostaticity report counts the rattlers',
        '`tests/test_extremes.py::test_a_sample_of_rattlers_but_a_few`',
    ),
]
EXTREMES_TEXT = "\n".join([
    "## Extremes", "",
    "Inputs at the ends of what a study may ask for. Each row says what happens and what "
    "the user is told, and names the tests that check it.", "",
    "| extreme | what happens | what the user is told | tests |", "|---|---|---|---|",
    *(f"| {a} | {b} | {c} | {d} |" for a, b, c, d in EXTREMES_ROWS), "",
])
PORTABILITY_TEXT = "\n".join([
    '## What is the same where', "",
    'Three levels, each with the check behind it:', "",
    "| what | the same where | checked by |", "|---|---|---|",
    *(f"| {a} | {b} | {c} |" for a, b, c in PORTABILITY_ROWS),
    """\

Events are the same on any CPU because every discrete choice of the drivers either has a
margin far above round-off or is a tie decided by a fixed rule (GQSM: the first pair in
`(i, j)` order among candidates within a stated band, see [GQSM](gqsm.md); ASD: Bland's
rule within `tie_tol`). The last bits of q and of the strains still differ between CPUs
(numpy and OpenBLAS pick other SIMD kernels, which round differently), so those are
compared to a tolerance, never bit for bit. Two things are not covered: MD trajectories
(the Taichi kernels are compiled by LLVM for the CPU they run on; a trajectory is
reproducible on one machine, and across machines its results agree statistically, see
[MD](md.md)), and a decision whose margin on another CPU would fall between round-off and
the tie band, which no measured run has shown.

**Runs archived before the tie rule.** The paper preset's runs in `results/paper` were
computed when rounding decided ties. A generic sample meets exact ties too: two contact
forces that reach zero at the same load, to 16 digits (a part of the network that one
opening unloads as a whole). `benchmarks/gqsm_archive_match.py` gives every archived
event of N = 1024 seeds 0 and 1 (131 each, q within 7.6e-12 relative); seed 2 departs
from its archive at the 62nd of 139 events. Before that event the rule decided 13
choices of the first force to vanish, every one between forces that vanish at the same
load to within 6e-16 relative, where the archived run had followed the rounding of the
machine it ran on (`benchmarks/gqsm_tie_decisions.py`). The archive stays a valid set
of runs of the same algorithm, with its ties decided one way; a run made now decides
them the same way on every CPU.
"""])

DETERMINISM_TEXT = """\
Every result of granular is a deterministic function of its inputs (sample, seed,
options, loading steps) on the CPU, whatever the number of Taichi threads, the
process, the worker of a process pool or Dask cluster, or what ran before in the
process. Floating-point addition is not associative, so this holds only because no
sum is ever formed in an order that depends on scheduling:

- **Where a parallel reduction would break it.** A Taichi kernel's outermost loop runs
  in parallel, and `a[None] += x` or `ti.atomic_add` on a float inside it is an atomic
  reduction whose order is whatever the threads make it: a different last bit from run
  to run. In the MD engine these would be the disc forces (scatter of -F_ij onto j), the
  forces on the walls, the energies and the three FIRE sums F.v, |v|^2, |F|^2; in the
  cell list, the order in which pairs are emitted.
- **How the default avoids it.** On the CPU the MD engine runs a whole batch of steps as
  one launch whose step loop is serialised (`granular/kernels/md/verlet.py`): disc i's force
  sums its pair terms in ascending j (half neighbour lists visited in ascending i, each
  pair pushed once with Newton's third law, which gives the same terms in the same order
  as a gather), wall forces and energies are summed in ascending i, and FIRE's sums are
  plain serial accumulations: no float atomics at all. The two-thread team kernel
  splits the discs into blocks but keeps each disc's sum in the same order (neighbours
  below the block are gathered, not pushed) and lets one thread sum the walls, so it
  gives the serial kernel's bits. The only atomics left are integer ones (counters,
  flags, the maximum of an int) whose result does not depend on order. The cell-list
  pair finder emits pairs through an atomic counter, in parallel, but
  `geometry.find_pairs` sorts them by (i, j) before anyone sees them. Kernels are
  compiled with `fast_math=False` in float64, so differently specialised kernels round
  alike. Everything else (the LP of the rigid stage, sparse LU, Newton, the event
  logic) is numpy, scipy, KLU (GQSM's sparse LU, which calls no BLAS) and HiGHS, on data
  in a fixed order; the warm-started
  HiGHS model of the rigid stage runs on one thread with a fixed random seed
  (`granular/rigid.py`).
- **Where it is not guaranteed.** The GPU path (one parallel launch per step, full
  neighbour lists) gives the same MD bits as the CPU, but its FIRE sums use float
  atomics, so relaxations there are reproducible to round-off only. The dense SVD of the
  isostaticity report's rank check (below 600 unknowns) goes through LAPACK, whose
  summation order may follow the number of BLAS threads; only an integer rank comes out
  of it, after a tolerance.
"""


def _summary_lines(cat: Catalogue, faults: dict[str, Any],
                   meta: dict[str, Any]) -> list[str]:
    """The report's title, its legend of outcomes and the one-line summary."""
    lines = ["# Reliability", "",
             "<!-- generated by benchmarks/reliability/catalogue.py; do not edit by hand -->",
             "",
             f"Generated by `{meta['command']}` on {meta['date']} ({meta['machine']}). "
             "Every row below is an input that was actually given to the entry point named, "
             "or a fault that was actually injected; the outcome column is what happened.",
             "", "Outcomes: **refused** = an error of ours (an `InputError`, which is also a "
             "`ValueError`) naming the problem, raised before any state changed; **ran** = the "
             "input was accepted and a `GranularError` came later; **foreign** = an exception "
             "that is not ours; **accepted** = no error. A row is *ok* when bad input was "
             "refused with a message that names the problem (and, where an *after* column "
             "is shown, the state was unchanged); otherwise it is a *gap*.", ""]
    n_ok = sum(r["ok"] for r in cat.rows)
    outside = sum(not r["ok"] for r in cat.rows if r["section"].startswith("outside"))
    sweeps = [k for name, v in faults.items() if name != "states"
              for k in (v if isinstance(v, list) else [v])]
    n_faults, bad_faults = len(sweeps), sum(not k["ok"] for k in sweeps)
    bad_states = [k["driver"] for k in faults.get("states", []) if not k["ok"]]
    lines += [f"Summary: {len(cat.rows)} bad inputs tried, {n_ok} refused as they should be, "
              f"{len(cat.rows) - n_ok} gaps ({outside} of them at entry points outside "
              f"the validated modules: drivers, loading paths, statics); {n_faults} fault "
              f"sweeps, {bad_faults} with a problem; driver states that are not valid "
              f"packings after loading: {', '.join(bad_states) or 'none'}.", ""]
    return lines


def _bad_input_lines(cat: Catalogue) -> list[str]:
    """One table per section of bad input."""
    lines: list[str] = []
    for section in dict.fromkeys(r["section"] for r in cat.rows):
        rows = [r for r in cat.rows if r["section"] == section]
        after = any("after" in r for r in rows)
        lines += [f"## Bad input: {section}", "",
                  "| input | entry point | outcome | error: message |"
                  + (" state after |" if after else "") + " verdict |",
                  "|---|---|---|---|" + ("---|" if after else "") + "---|"]
        for r in rows:
            msg = f"{r['error']}: {r['message']}" if r["error"] else ""
            msg = msg.replace("|", "\\|")
            cells = [r["case"].replace("|", "\\|"), f"`{r['entry']}`", r["outcome"], msg]
            if after:
                cells.append(r.get("after", ""))
            cells.append("ok" if r["ok"] else "**gap**")
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _fault_lines(faults: dict[str, Any]) -> list[str]:
    """The table of injected faults and the driver states read as packings."""
    lines: list[str] = []
    lines += ["## Faults injected", "",
              "| fault | runs | outcome | verdict |", "|---|---|---|---|"]
    for k in faults.get("kill", []):
        inside = " committing after every move of a rearrangement" \
            if k["case"] != k["driver"] else ""
        lines.append(
            f"| SIGKILL of `granular run --driver {k['driver']}`{inside} (N = 36) at seeded "
            f"moments (start-up, file creation, steps, events), then `--resume` | "
            f"{k['kills']} kills in {k['attempts']} processes | every log read back as a "
            f"prefix of the uninterrupted run ({k['no_file']} kills before the file existed, "
            f"{k['mid_run']} after the first step, {k['with_events']} after an event); "
            f"the resumed file equals the uninterrupted one in every dataset and attribute "
            f"(the spare checkpoint slot aside)"
            f"{': ' + k['problem'] if k['problem'] else ''} | "
            f"{'ok' if k['ok'] else '**gap**'} |")
    for k in faults.get("sigint", []):
        lines.append(
            f"| SIGINT (Ctrl-C) of `granular run --driver {k['driver']}` | {k['signals']} "
            f"signals | exit statuses {sorted(set(k['exit_statuses']))} (130: interrupted, "
            f"says to resume; 0: had finished); readable prefix; resume equals the "
            f"uninterrupted run{': ' + k['problem'] if k['problem'] else ''} | "
            f"{'ok' if k['ok'] else '**gap**'} |")
    if "prepare" in faults:
        k = faults["prepare"]
        lines.append(
            f"| SIGKILL of `granular prepare --n 64` at uniform moments over its "
            f"{k['span_s']:.1f} s | {k['kills']} kills | output absent {k['absent']} times, "
            f"a whole sample equal to the uninterrupted one {k['whole']} times, never a "
            f"partial file{': ' + k['problem'] if k['problem'] else ''} | "
            f"{'ok' if k['ok'] else '**gap**'} |")
    if "ensemble" in faults:
        k = faults["ensemble"]
        lines.append(
            f"| SIGKILL of an ensemble (3 ASD samples, N = 16, process pool of 2: parent "
            f"and workers) after seeded numbers of writes, re-run | {k['kills']} kills | "
            f"every log readable after each kill; the finished folder equals an "
            f"uninterrupted serial ensemble (samples, logs, statuses minus timings)"
            f"{': ' + k['problem'] if k['problem'] else ''} | "
            f"{'ok' if k['ok'] else '**gap**'} |")
    if "disk" in faults:
        k = faults["disk"]
        lines.append(
            f"| A full disk: a new log under a file-size limit (the write fails), then "
            f"`granular run --driver gqsm` committing after every move with the free space "
            f"gone after seeded numbers of the log's checks, each resumed with room | 1 + "
            f"{k['stops']} runs | the new log: exit status 2, FileWriteError, no file; "
            f"each run: exit status 2, stopped at its last commit (committed steps "
            f"{sorted(set(k['committed_steps']))}), readable prefix; the resumed file equals "
            f"the uninterrupted one{': ' + k['problem'] if k['problem'] else ''} | "
            f"{'ok' if k['ok'] else '**gap**'} |")
    if "writers" in faults:
        k = faults["writers"]
        lines.append(
            f"| Second writers: `granular run` (plain, `--resume`, `--force` in turn) on the "
            f"log that a first `granular run --driver gqsm` is writing, started at seeded "
            f"moments of its {k['first_run_s']:.1f} s | {k['second_writers']} processes | "
            f"{k['refused']} refused with exit status 2, naming the first process (pid), "
            f"{k['late']} after it had ended; the first run's log equals an undisturbed "
            f"run's{': ' + k['problem'] if k['problem'] else ''} | "
            f"{'ok' if k['ok'] else '**gap**'} |")
    if "states" in faults:
        lines += ["", "## Driver states as packings", "",
                  "Each driver loads the 36-disc sample to q = 0.2 (steps of 0.005); then the "
                  "environment's `packing` (its state as a validated `Packing`) is built.", "",
                  "| driver | events | largest poke out of the box (d) | `env.packing` | "
                  "verdict |", "|---|---:|---:|---|---|"]
        for k in faults["states"]:
            lines.append(f"| {k['driver']} | {k['events']} | {max(k['outside'], 0.0):.3g} | "
                         f"{k['message'] or 'built'} | {'ok' if k['ok'] else '**gap**'} |")
    return lines


def _gap_lines(cat: Catalogue, faults: dict[str, Any]) -> list[str]:
    """Every row and fault that is not ok, or "None."."""
    lines: list[str] = []
    gaps = [r for r in cat.rows if not r["ok"]] + [
        {"case": f"{name}: {k.get('driver', '')}",
         "outcome": k.get("problem") or k.get("message", "")}
        for name, ks in faults.items() for k in (ks if isinstance(ks, list) else [ks])
        if not k["ok"]]
    if not gaps:
        lines.append("None.")
    for r in gaps:
        entry = f" (`{r['entry']}`)" if r.get("entry") else ""
        lines.append(f"- {r['case']}{entry}: {r['outcome']} "
                     f"{r.get('error', '')} {r.get('message', '')}".rstrip())
    return lines


def write_report(cat: Catalogue, faults: dict[str, Any], det_res: dict[str, Any] | None,
                 meta: dict[str, Any]) -> str:
    """docs/reliability.md: the bad inputs, the faults, determinism and the gaps."""
    lines = _summary_lines(cat, faults, meta) + _bad_input_lines(cat) + _fault_lines(faults)
    lines += ["", "## Determinism", ""]
    if det_res is not None:
        lines += [f"The pipeline of `tests/test_determinism.py` (the environment prepares "
                  f"N = 24 from reset seed 4, then GQSM and ASD load it to q = 0.4; "
                  f"{det_res['events']['gqsm']} and {det_res['events']['asd']} events) run "
                  f"in two fresh processes with 1 and 2 Taichi threads: SHA-256 digests of "
                  f"every float64 array {'**equal**' if det_res['same'] else '**differ**'}.",
                  ""]
    lines += [DETERMINISM_TEXT, PORTABILITY_TEXT, EXTREMES_TEXT, "## Gaps", ""]
    lines += _gap_lines(cat, faults)
    lines.append("")
    return "\n".join(lines)


#: The sections of bad input, in the order the report lists them: (catalogue, work
#: folder, slow cases too) -> None.
SECTIONS: dict[str, Callable[[Catalogue, Path, bool], None]] = {
    "packing": lambda cat, work, slow: packing_cases(cat),
    "files": lambda cat, work, slow: file_cases(cat, work),
    "prepare": lambda cat, work, slow: prepare_cases(cat),
    "env": lambda cat, work, slow: env_cases(cat),
    "eventlog": lambda cat, work, slow: eventlog_cases(cat, work),
    "cli": lambda cat, work, slow: cli_cases(cat, work),
    "gaps": lambda cat, work, slow: gap_cases(cat, slow=slow),
}


def faults_and_determinism(work: Path, args: argparse.Namespace, faults: dict[str, Any]
                           ) -> dict[str, Any]:
    """The fault sweeps (filling ``faults``) and the determinism check (its result)."""
    print("faults", flush=True)
    faults["kill"] = [kill_sweep(work, c, args.kills, args.seed)
                      for c in ("gqsm", "asd", "gqsm-inside")]
    for k in faults["kill"]:
        print(f"  SIGKILL {k['driver']}: {k['kills']} kills, ok={k['ok']} {k['problem']}",
              flush=True)
    faults["sigint"] = [sigint_sweep(work, d, 5, args.seed) for d in ("gqsm", "asd")]
    faults["prepare"] = prepare_kill_sweep(work, max(3, args.kills // 4), args.seed)
    faults["ensemble"] = ensemble_kill_sweep(work, max(2, args.kills // 5), args.seed)
    faults["disk"] = full_disk_sweep(work, max(3, args.kills // 2), args.seed)
    faults["writers"] = second_writer_sweep(work, max(3, args.kills // 2), args.seed)
    faults["states"] = state_checks()
    for name in ("sigint", "prepare", "ensemble", "disk", "writers", "states"):
        print(f"  {name}: {faults[name]}", flush=True)
    print("determinism", flush=True)
    det_res = determinism_check()
    print(f"  same bits with 1 and 2 threads: {det_res['same']}", flush=True)
    return det_res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=20, help="SIGKILL points per driver (20)")
    ap.add_argument("--seed", type=int, default=crash.KILL_SEED, help="seed of the moments")
    ap.add_argument("--skip-slow", action="store_true",
                    help="skip GQSM advance(nan/inf/1e300) (10-20 s each)")
    ap.add_argument("--output", type=Path, default=DOC)
    ap.add_argument("--bad-input-only", action="store_true",
                    help="the bad inputs alone: no faults injected, no determinism check")
    ap.add_argument("--sections", nargs="+", choices=list(SECTIONS), default=list(SECTIONS),
                    help="the sections of bad input to try (default: all; files before cli, "
                         "which reuses its files)")
    args = ap.parse_args(argv)
    kernels.init("cpu")
    cat = Catalogue()
    faults: dict[str, Any] = {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        cat.work = str(work)
        print("bad input", flush=True)
        for name in args.sections:
            SECTIONS[name](cat, work, not args.skip_slow)
        det_res = None if args.bad_input_only else faults_and_determinism(work, args, faults)
    import taichi

    meta = {"command": command("benchmarks.reliability.catalogue", argv),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "machine": f"{os.cpu_count()} CPUs, {platform.platform(terse=True)}, Python "
                       f"{platform.python_version()}, Taichi "
                       f"{'.'.join(map(str, taichi.__version__))}, "
                       f"{time.perf_counter() - t0:.0f} s",
            }
    text = write_report(cat, faults, det_res, meta)
    args.output.write_text(text)
    out = write_json(result_path("reliability.json"), {
        "meta": meta, "rows": cat.rows, "faults": faults, "determinism": det_res})
    print(f"wrote {args.output} and {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
