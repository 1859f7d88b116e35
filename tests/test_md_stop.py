"""A stop request inside an MD relaxation (granular.drivers.md, Driver.should_stop): the
step in progress is abandoned whole, within one batch of MD steps, and leaves the state
it started from; a run stopped so resumes to the uninterrupted result, bit for bit, and a
trade-study unit stopped so writes nothing."""

import sys
from dataclasses import replace

import numpy as np
import pytest
from samples import assert_same_contents, h5_contents, relaxed_packing
from test_md_driver import Squeeze

from granular import tradeoff as t
from granular.drivers.md import MDDriver
from granular.env import BiaxialEnv
from granular.errors import StopRequested
from granular.events import Observer
from granular.io import read_eventlog
from granular.io.eventlog import read_checkpoint
from granular.loading.biaxial import Biaxial
from granular.run import RunSettings, run_one

#: Most MD steps between two polls of the stop request (the driver's check_every).
BATCH = 100
#: The same where the stop must come early in a short relaxation (FIRE in the periodic
#: cell takes ~220 steps for one increment).
SHORT = 50
#: Increments of q (units of p): FIRE takes ~500 steps for one on this sample, damped MD
#: ~70 000.
DQ = 1e-2
#: The functions that poll the stop request from inside the driver's relaxation.
DRIVER_SIDE = {"check_stop", "fire", "run_in_launches"}


@pytest.fixture(scope="module")
def pk():
    return relaxed_packing(64, 3)


class StopInStep:
    """A stop request that answers True from the ``nth`` time the driver polls it inside
    step ``step`` on: the step after ``step`` polls of the environment between steps
    (``run_to``; 0: inside the reset). ``callers`` records who asked: the driver's
    relaxation (:data:`DRIVER_SIDE`) or the environment."""

    def __init__(self, step: int, nth: int = 1):
        self.step, self.nth, self.inside = step, nth, 0
        self.callers: list[str] = []
        self.fired = False

    def __call__(self) -> bool:
        caller = sys._getframe(1).f_code.co_name
        self.callers.append(caller)
        if (not self.fired and caller in DRIVER_SIDE
                and self.callers.count("run_to") == self.step):
            self.inside += 1
            self.fired = self.inside >= self.nth
        return self.fired


class Steps(Observer):
    """Counts the steps and events the observers hear of."""

    def __init__(self):
        self.steps, self.events = 0, 0

    def on_step(self, record):
        self.steps += 1

    def on_event(self, event):
        self.events += 1


def start(packing, loading=None, batch=BATCH, **options):
    """An MD driver reset on ``packing`` at q = 0 (biaxial unless ``loading``), polling
    every ``batch`` steps at most."""
    loading = loading or Biaxial.on(packing)
    driver = MDDriver(check_every=batch, **options)
    driver.reset(packing, loading)
    return driver


def same_arrays(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert np.array_equal(np.asarray(a[key]), np.asarray(b[key])), key


@pytest.fixture(scope="module")
def cell():
    """A periodic cell of 64 discs."""
    from granular.prepare import prepare

    return prepare(64, 0, boundary="periodic")


@pytest.mark.parametrize(("relax", "path"), [("fire", "biaxial"), ("damped", "biaxial"),
                                             ("fire", "squeeze"), ("fire", "periodic")])
def test_a_stop_inside_a_relaxation_abandons_the_step_within_one_batch(pk, cell, relax,
                                                                       path):
    """The driver polls at least every SHORT MD steps, takes none after the poll that says
    stop, and puts back the state (positions, velocities, box, loads, contacts, counters)
    of the step's start; the step run again gives the uninterrupted step's bits."""
    def make():
        if path == "squeeze":
            load = Squeeze(p=1.0)
            load.reset(pk.lengths)
            return start(pk, load, SHORT, relax=relax)
        return start(cell if path == "periodic" else pk, None, SHORT, relax=relax)

    driver, twin = make(), make()
    for d in (driver, twin):
        list(d.advance(DQ))
    before, state0 = driver.checkpoint(), driver.state()
    eng = driver.engine
    polls: list[int] = []

    def stop():
        polls.append(eng.steps_done)
        return len(polls) == 2

    driver.should_stop = stop
    first = eng.steps_done
    with pytest.raises(StopRequested):
        list(driver.advance(2 * DQ))
    assert len(polls) == 2                      # it stopped at the poll that said so
    assert eng.steps_done == polls[-1]          # and took no MD step after it
    gaps = np.diff([first, *polls])
    assert gaps.max() <= SHORT and polls[-1] - first <= 2 * SHORT
    assert polls[-1] > first                    # it was inside the relaxation
    same_arrays(driver.checkpoint(), before)    # the state of the step's start, bit for bit
    state = driver.state()
    assert driver.q == DQ
    for name in ("u", "i", "j", "forces"):
        assert np.array_equal(getattr(state, name), getattr(state0, name)), name
    # the step again, without a stop: the bits of the step never stopped
    driver.should_stop = None
    again, whole = list(driver.advance(2 * DQ)), list(twin.advance(2 * DQ))
    assert len(again) == len(whole) == 1
    assert np.array_equal(again[0].lengths, whole[0].lengths)
    assert np.array_equal(again[0].lost, whole[0].lost)
    assert np.array_equal(again[0].gained, whole[0].gained)
    a, b = again[0].diagnostics, whole[0].diagnostics   # (FIRE's md_time is NaN)
    assert a.keys() == b.keys()
    assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
    same_arrays(driver.checkpoint(), twin.checkpoint())


@pytest.mark.parametrize("relax", ["fire", "damped"])
def test_run_to_ends_on_a_stop_inside_a_step_with_the_state_before_it(pk, relax):
    """``run_to`` returns stopped, the environment still ready at the step before, no
    observer heard of the abandoned step, and stepping on ends as an uninterrupted run."""
    heard = Steps()
    env = BiaxialEnv(pk, driver="md", driver_options={"relax": relax, "check_every": BATCH},
                     max_dq=DQ * (1 + 1e-9), analysers=[heard])
    env.reset()
    env.run_to(2 * DQ, DQ)
    st0, q0, events0 = env.driver.state(), env.q, env.n_events
    stop = StopInStep(1)
    assert env.run_to(4 * DQ, DQ, stop=stop) is None
    assert stop.fired and stop.callers[-1] in DRIVER_SIDE
    assert env.stopped and env.ready
    assert (env.q, env.step_index, env.n_events) == (q0, 2, events0)
    assert (heard.steps, heard.events) == (2, events0)
    st = env.driver.state()
    for name in ("u", "i", "j", "forces"):
        assert np.array_equal(getattr(st, name), getattr(st0, name)), name
    assert env.driver.should_stop is None           # the request ends with run_to
    env.run_to(4 * DQ, DQ)
    whole = BiaxialEnv(pk, driver="md", driver_options={"relax": relax, "check_every": BATCH},
                       max_dq=DQ * (1 + 1e-9))
    whole.reset()
    whole.run_to(4 * DQ, DQ)
    same_arrays(env.checkpoint(), whole.checkpoint())
    assert heard.steps == 4


SETTINGS = RunSettings("md", {"check_every": BATCH}, "biaxial", None, 5 * DQ, DQ)


def test_a_run_stopped_inside_a_relaxation_resumes_to_the_uninterrupted_log(pk, tmp_path):
    """The log of a run stopped inside step 3 ends at step 2, between steps (no checkpoint
    inside a step); resumed, it ends on the file of a run never stopped."""
    full, part = tmp_path / "full.h5", tmp_path / "part.h5"
    whole = run_one(pk, SETTINGS, full)
    assert not whole.stopped and whole.env.step_index == 5
    stop = StopInStep(3)
    stopped = run_one(pk, SETTINGS, part, stop=stop)
    assert stop.fired and stop.callers[-1] in DRIVER_SIDE
    assert stopped.stopped and not stopped.inside and not stopped.in_reset
    assert stopped.env.step_index == 2
    ckpt = read_checkpoint(part)
    assert int(ckpt["env/step"]) == 2 and "env/q_target" not in ckpt
    assert len(read_eventlog(part).steps["q"]) == 3         # row 0 and steps 1, 2
    resumed = run_one(pk, SETTINGS, part, resume="yes")
    assert resumed.resumed and resumed.env.step_index == 5
    assert_same_contents(h5_contents(full), h5_contents(part))


def test_a_stop_in_the_first_relaxation_writes_no_log_and_a_resume_does_not_relax(pk,
                                                                                  tmp_path):
    """Stopped inside the reset's relaxation, a new run makes no log. A resumed run does
    not relax its reset at all (the checkpoint replaces it): stopped at once, it has
    taken no MD step, and its log holds what it held."""
    log = tmp_path / "run.h5"
    stop = StopInStep(0, nth=1)
    out = run_one(pk, SETTINGS, log, stop=stop)
    assert out.stopped and out.in_reset and not out.env.ready
    assert stop.callers == ["fire"]              # asked by the reset's FIRE, once
    assert not log.exists()
    first = run_one(pk, replace(SETTINGS, q_max=2 * DQ), log)
    assert first.env.driver.engine.steps_done > 0
    before = h5_contents(log)
    stop = StopInStep(0, nth=1)
    out = run_one(pk, SETTINGS, log, resume="yes", stop=lambda: stop() or True)
    assert out.stopped and out.resumed and not out.in_reset and out.env.ready
    assert stop.callers == ["<lambda>"]          # only run_to asked: no relaxation polled
    assert out.env.driver.engine.steps_done == 0
    assert out.env.step_index == 2
    after = h5_contents(log)
    a, b = before.pop("/@attrs"), after.pop("/@attrs")
    assert a.keys() == b.keys() and {k for k in a if a[k] != b[k]} <= {"q_max"}
    assert_same_contents(before, after)     # (the resumed run asks a longer q_max)


@pytest.mark.parametrize("where", ["reset", "step"])
def test_a_trade_study_unit_stopped_inside_a_relaxation_writes_nothing(pk, tmp_path, where):
    unit = t.Unit(t.Setting("md", {"check_every": BATCH, "relax": "damped"}, (64,)), 64, 0,
                  3 * DQ, DQ)
    path = tmp_path / f"{unit.name}.h5"
    stop = StopInStep(0 if where == "reset" else 2, nth=2)
    assert t.run_unit(unit, pk, path, stop=stop) is None
    assert stop.fired and stop.callers[-1] == "check_stop"
    assert stop.callers.count("run_to") == (0 if where == "reset" else 2)
    assert not path.exists()
    # stopped in its reset, a fresh unit has no log to park; stopped in a step, it parks
    assert t.parked_path(path).exists() == (where == "step")
    assert not list((tmp_path / "inflight").iterdir())


def test_sigterm_to_granular_run_inside_a_damped_step_stops_it_and_resume_ends_the_same(
        pk, tmp_path, monkeypatch, capsys):
    """``granular run`` (in this process, with its SIGTERM handler) sent a SIGTERM as the
    relaxation of step 2 begins: the step is abandoned, the run exits with status 143 and
    its log ends at step 1 (without the check it went on to the end of step 2); resumed,
    it ends on the uninterrupted file."""
    import os
    import signal

    from granular.cli import main

    sample = pk.save(tmp_path / "sample.h5")
    args = ["--driver", "md", "--option", "relax=damped", "--q-max", str(3 * DQ),
            "--dq", str(DQ), "--quiet"]
    full, part = tmp_path / "full.h5", tmp_path / "part.h5"
    assert main(["run", str(sample), *args, "-o", str(full)]) == 0
    relax = MDDriver._relax_to

    def signalled(self, q_target):
        if q_target == 2 * DQ:
            os.kill(os.getpid(), signal.SIGTERM)   # a batch queue's time limit, now
        return relax(self, q_target)

    with monkeypatch.context() as m:
        m.setattr(MDDriver, "_relax_to", signalled)
        capsys.readouterr()
        assert main(["run", str(sample), *args, "-o", str(part)]) == 143
    assert "stopped on SIGTERM at q = 0.01" in capsys.readouterr().err
    assert read_eventlog(part).n_steps == 2          # rows: q = 0 and step 1
    assert int(read_checkpoint(part)["env/step"]) == 1
    assert main(["run", str(sample), *args, "-o", str(part), "--resume"]) == 0
    assert_same_contents(h5_contents(full), h5_contents(part))
