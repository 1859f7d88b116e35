"""Checkpoints inside a rearrangement: GQSM's InFlight points, the environment's
``on_checkpoint`` and the event log's commits in the middle of a step.

A GQSM cascade can take hours at N = 4900, all inside one environment step. The run
must resume from inside it, and the resumed run must be the uninterrupted one to the
bit: the same events, the same file.
"""

import shutil
from functools import cache

import numpy as np
import pytest
from samples import assert_same_contents, h5_contents

from granular.drivers.base import InFlight, Rearrangement
from granular.drivers.gqsm import GQSMDriver
from granular.env import BiaxialEnv
from granular.errors import InputError
from granular.events import Observer
from granular.io.eventlog import EventLog, read_checkpoint, read_eventlog
from granular.loading.biaxial import Biaxial
from granular.packing import Packing

#: Moves between two InFlight points: small, so that the cascades of N = 256 have many.
EVERY = 5
DQ, Q_MAX = 1e-3, 0.2


@cache
def sample() -> Packing:
    from granular.prepare import prepare

    return prepare(256, seed=1)


def driver(**options) -> GQSMDriver:
    d = GQSMDriver(resume_every=EVERY, **options)
    d.reset(sample(), Biaxial.on(sample()))
    return d


def targets(start: int = 1) -> np.ndarray:
    return np.arange(start, int(round(Q_MAX / DQ)) + 1) * DQ


def test_a_driver_restored_at_an_inflight_finishes_the_rearrangement_bit_for_bit():
    first, items, saved = driver(), [], None
    for q in targets():
        for item in first.advance_resumable(q):
            items.append(item)
            # the tenth point inside a cascade: save it with the step it belongs to
            if isinstance(item, InFlight) and saved is None \
                    and sum(isinstance(x, InFlight) for x in items) == 10:
                saved = (q, first.checkpoint(), len(items))
    assert saved is not None, "no cascade of more than a few moves"
    q_saved, ckpt, at = saved
    assert {"cascade_counts", "cascade_start", "near_u"} <= set(ckpt)
    assert items[at - 1].moves % EVERY == 0
    # between steps the checkpoint holds no cascade
    assert not any(k.startswith("cascade") for k in first.checkpoint())

    again = driver()
    again.restore(ckpt)
    assert again.moves_done == int(ckpt["moves_done"]) > 0  # progress counts on
    rest = []
    for q in targets(int(round(q_saved / DQ))):
        rest.extend(again.advance_resumable(q))
    assert_same_items(items[at:], rest)
    assert again.moves_done == first.moves_done == sum(
        x.iterations for x in items if isinstance(x, Rearrangement))
    assert np.array_equal(first.u, again.u)
    assert np.array_equal(first.ai, again.ai) and np.array_equal(first.aj, again.aj)

    # advance() yields the rearrangements alone, of the very same run
    plain = driver()
    events = [e for q in targets() for e in plain.advance(q)]
    assert_same_items([x for x in items if isinstance(x, Rearrangement)], events)


def assert_same_items(xs: list, ys: list) -> None:
    """Two sequences of rearrangements and InFlight markers are equal to the bit."""
    assert len(xs) == len(ys)
    for x, y in zip(xs, ys, strict=True):
        assert type(x) is type(y)
        if isinstance(x, Rearrangement):
            assert x.q == y.q and x.iterations == y.iterations
            assert np.array_equal(x.lengths, y.lengths)
            assert np.array_equal(x.lost, y.lost) and np.array_equal(x.gained, y.gained)
            assert x.diagnostics == y.diagnostics
        else:
            assert x == y


class CopyAt(Observer):
    """Copies the event log when it has committed its ``at``-th checkpoint inside a step:
    the file a crash right after that commit would leave."""

    wants_checkpoint = True

    def __init__(self, log, copy, at: int):
        self.log, self.copy, self.at, self.seen = log, copy, at, 0
        self.snapshot = None

    def on_checkpoint(self, snapshot) -> None:
        self.seen += 1
        if self.seen == self.at:
            shutil.copy(self.log, self.copy)
            self.snapshot = snapshot


def run_log(path, *analysers, every_s: float = 0.0, checkpoint=None) -> BiaxialEnv:
    env = BiaxialEnv(sample(), driver_options={"resume_every": EVERY},
                     analysers=[EventLog(path, overwrite=checkpoint is None), *analysers],
                     checkpoint_every_s=every_s)
    env.reset(options=None if checkpoint is None else {"checkpoint": checkpoint})
    env.run_to(Q_MAX, DQ)
    env.close()
    return env


def rows(path) -> dict:
    """The contents of a log without its checkpoint slots (which slot holds the last
    checkpoint depends on how many commits there were)."""
    return {k: v for k, v in h5_contents(path).items() if not k.startswith("checkpoint")}


def test_an_event_log_committed_inside_a_step_resumes_to_the_same_file(tmp_path):
    ref = run_log(tmp_path / "ref.h5", every_s=np.inf)  # never inside a step
    copier = CopyAt(tmp_path / "run.h5", tmp_path / "crash.h5", at=12)
    run_log(tmp_path / "run.h5", copier)
    assert copier.snapshot is not None, "fewer than 12 points inside cascades"
    # committing inside steps changes nothing in the run
    assert_same_contents(rows(tmp_path / "ref.h5"), rows(tmp_path / "run.h5"))

    # the file of a crash inside a step: its committed events run ahead of its steps,
    # and are those of the uninterrupted run
    crash = read_eventlog(tmp_path / "crash.h5")
    full = read_eventlog(tmp_path / "ref.h5")
    done_in_steps = int(crash.steps["n_events"].sum())
    assert crash.n_events == copier.snapshot.n_events >= done_in_steps
    assert crash.n_steps == copier.snapshot.step + 1  # with the reset row
    for key, col in crash.events.items():
        assert np.array_equal(col, full.events[key][:crash.n_events]), key
    ckpt = read_checkpoint(tmp_path / "crash.h5")
    assert "env/q_target" in ckpt and "driver/cascade_counts" in ckpt

    resumed = run_log(tmp_path / "crash.h5", checkpoint=ckpt)
    assert_same_contents(rows(tmp_path / "ref.h5"), rows(tmp_path / "crash.h5"))
    assert np.array_equal(resumed.driver.u, ref.driver.u)
    end = read_eventlog(tmp_path / "crash.h5")
    assert int(end.steps["n_events"].sum()) == end.n_events == full.n_events
    for key, value in read_checkpoint(tmp_path / "ref.h5").items():
        assert np.array_equal(value, read_checkpoint(tmp_path / "crash.h5")[key]), key


def test_a_run_resumed_inside_a_step_must_finish_that_step(tmp_path):
    copier = CopyAt(tmp_path / "run.h5", tmp_path / "crash.h5", at=3)
    run_log(tmp_path / "run.h5", copier)
    ckpt = read_checkpoint(tmp_path / "crash.h5")
    env = BiaxialEnv(sample(), driver_options={"resume_every": EVERY})
    env.reset(options={"checkpoint": ckpt})
    target = float(ckpt["env/q_target"])
    with pytest.raises(InputError, match="resumed inside the step"):
        env.step(target - env.q + DQ / 2)
    info = env.step(target - env.q)[-1]
    assert env.q == target and env.step_index == int(ckpt["env/step"]) + 1
    assert all(e.step == env.step_index for e in info["events"])

    bad = {**ckpt, "env/q_target": np.array(np.inf)}
    with pytest.raises(InputError, match="q_target"):
        BiaxialEnv(sample()).reset(options={"checkpoint": bad})
    for every in (-1.0, float("nan"), "often"):
        with pytest.raises(InputError, match="checkpoint_every_s"):
            BiaxialEnv(sample(), checkpoint_every_s=every)
    with pytest.raises(InputError, match="resume_every"):
        GQSMDriver(resume_every=0)


def test_run_to_stops_where_asked_and_the_resumed_run_is_the_uninterrupted_one(tmp_path):
    """``run_to(stop=...)``: before a step the run just ends; inside a cascade it commits
    a checkpoint first. Resumed from the log, both end on the uninterrupted file."""
    from samples import relaxed_packing

    small, q_max, dq = relaxed_packing(36, 2), 0.4, 0.02  # cascades of 2, 7 and 17 moves

    def env_on(path, checkpoint=None):
        env = BiaxialEnv(small, driver_options={"resume_every": 1}, checkpoint_every_s=np.inf,
                         analysers=[EventLog(path, overwrite=checkpoint is None)])
        env.reset(options=None if checkpoint is None else {"checkpoint": checkpoint})
        return env

    ref = env_on(tmp_path / "ref.h5")
    assert ref.run_to(q_max, dq) is None and not ref.stopped
    ref.close()

    # before step 4: the environment stays usable and goes on by itself
    env = env_on(tmp_path / "between.h5")
    assert env.run_to(q_max, dq, stop=lambda: env.step_index >= 3) is None
    assert env.stopped and env.step_index == 3
    assert env.run_to(q_max, dq) is None and not env.stopped
    env.close()
    assert_same_contents(rows(tmp_path / "ref.h5"), rows(tmp_path / "between.h5"))

    # inside the first cascade, at its third move: committed there, then a reset is needed
    env = env_on(tmp_path / "inside.h5")
    assert env.run_to(q_max, dq, stop=lambda: env.driver.moves_in_rearrangement >= 3) is None
    assert env.stopped and 0 < env.q < q_max
    with pytest.raises(InputError, match="reset"):
        env.step(dq)
    env.close()
    ckpt = read_checkpoint(tmp_path / "inside.h5")
    assert "env/q_target" in ckpt and int(ckpt["driver/moves_done"]) > 0
    again = env_on(tmp_path / "inside.h5", checkpoint=ckpt)
    assert again.run_to(q_max, dq) is None
    again.close()
    assert_same_contents(rows(tmp_path / "ref.h5"), rows(tmp_path / "inside.h5"))
    for key, value in read_checkpoint(tmp_path / "ref.h5").items():
        assert np.array_equal(value, read_checkpoint(tmp_path / "inside.h5")[key]), key
