"""The HDF5 event log: rows equal the events, schema, crash safety and exact resume."""

import json
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest
from samples import assert_same_contents, damage_local_heap, h5_contents
from toy_driver import Recorder

from granular import FileFormatError, InputError
from granular.env import BiaxialEnv
from granular.io import EventLog, read_checkpoint, read_eventlog, read_header

STEPS = (0.013, 0.0, 0.027, 0.004, 0.031, 0.025, 0.012)


def _run(packing, path, steps=STEPS, driver="toy", **log_kw):
    log, rec = EventLog(path, **log_kw), Recorder()
    env = BiaxialEnv(packing, driver=driver, analysers=[log, rec], max_dq=0.05)
    obs = [env.reset(seed=0)[0]]
    for dq in steps:
        obs.append(env.step(dq)[0])
    return env, log, rec, obs


def test_rows_equal_the_events_received(toy, small_packing, tmp_path):
    env, log, rec, obs = _run(small_packing, tmp_path / "run.h5")
    env.close()
    assert log.results.n_events == len(rec.events) == 11 and log.results.n_steps == 8
    data = read_eventlog(tmp_path / "run.h5")
    assert data.n_events == len(rec.events)
    for k, e in enumerate(rec.events):
        for name in ("step", "q", "dq", "deps11", "deps22", "deps_v", "dW", "iterations"):
            assert data.events[name][k] == getattr(e, name), (k, name)
        assert data.events["n_lost"][k] == e.n_lost and data.events["n_gained"][k] == e.n_gained
        assert np.array_equal(data.lost_of(k), e.lost)
        assert np.array_equal(data.gained_of(k), e.gained)
        assert data.diagnostics[k] == e.diagnostics
    assert data.lost.shape == (sum(e.n_lost for e in rec.events), 2)
    # one row per step after the reset row; they hold the observations
    assert data.n_steps == len(STEPS) + 1
    assert list(data.steps["step"]) == list(range(len(STEPS) + 1))
    for key in ("q", "eps11", "eps22", "eps_v", "W", "n_contacts"):
        assert np.array_equal(data.steps[key], [o[key] for o in obs]), key
    assert np.array_equal(data.steps["dq"][1:], STEPS)
    assert data.steps["n_events"].sum() == data.n_events
    assert np.array_equal(data.steps["n_events"][1:], [len(r.events) for r in rec.records])


def test_schema_attributes_and_sample(toy, small_packing, tmp_path):
    env, *_ = _run(small_packing, tmp_path / "run.h5", attrs={"dq": 0.01, "note": "x"})
    env.close()
    attrs, sample = read_header(tmp_path / "run.h5")
    assert attrs["schema"] == "granular.eventlog" and attrs["schema_version"] == 1
    assert attrs["driver"] == "toy" and attrs["loading"] == "biaxial" and attrs["p"] == 1.0
    assert attrs["driver_options"] == {"spacing": 0.01, "fail_at": None}
    assert attrs["failure_strain"] == 0.1   # the env's default
    assert attrs["dq"] == 0.01 and attrs["note"] == "x" and "units" in attrs
    assert np.array_equal(attrs["lengths0"], small_packing.lengths)
    assert np.array_equal(sample.positions, small_packing.positions)
    assert np.array_equal(sample.radii, small_packing.radii)
    with h5py.File(tmp_path / "run.h5") as f:
        assert f["sample"].attrs["schema"] == "granular.packing"
        ds = f["events/q"]
        assert ds.maxshape == (None,) and ds.chunks is not None
        assert f["events/lost"].maxshape == (None, 2)


def test_refuses_to_overwrite(toy, small_packing, tmp_path):
    path = tmp_path / "run.h5"
    path.write_bytes(b"precious")
    env = BiaxialEnv(small_packing, driver="toy", analysers=[EventLog(path)])
    with pytest.raises(InputError, match="exists"):
        env.reset()
    assert path.read_bytes() == b"precious"
    env, *_ = _run(small_packing, path, overwrite=True)
    env.reset()  # the log may replace its own file at a new reset
    env.close()
    assert read_eventlog(path).n_events == 0


def test_flushed_after_every_step(toy, small_packing, tmp_path):
    """While the run goes on, a reader sees every finished step (nothing left in buffers)."""
    env, log, rec, _ = _run(small_packing, tmp_path / "run.h5")
    data = read_eventlog(tmp_path / "run.h5")  # the writer has not closed the file
    assert data.n_events == len(rec.events) and data.n_steps == len(STEPS) + 1
    env.close()


def test_uncommitted_rows_are_ignored(toy, small_packing, tmp_path):
    path = tmp_path / "run.h5"
    env, log, rec, _ = _run(small_packing, path)
    env.close()
    with h5py.File(path, "r+") as f:  # a crash after writing rows, before the commit
        for name in ("q", "dq", "step"):
            f["events"][name].resize((f["events"][name].shape[0] + 3,))
    assert read_eventlog(path).n_events == len(rec.events)


def test_checkpoint_is_the_env_checkpoint(toy, small_packing, tmp_path):
    env, *_ = _run(small_packing, tmp_path / "run.h5")
    mine = env.checkpoint()
    env.close()
    theirs = read_checkpoint(tmp_path / "run.h5")
    assert mine.keys() == theirs.keys()
    for k in mine:
        assert mine[k].shape == theirs[k].shape and np.array_equal(mine[k], theirs[k]), k
    assert "env/q_target" not in mine  # taken between steps


def test_resume_continues_exactly(toy, small_packing, tmp_path):
    """Run A: 7 steps. Run B: 3 steps, stop; resume from B's file for 4 more."""
    env, *_ = _run(small_packing, tmp_path / "a.h5")
    env.close()
    env, _, rec_b1, _ = _run(small_packing, tmp_path / "b.h5", steps=STEPS[:3])
    del env  # like a crash: no close
    rec = Recorder()
    env = BiaxialEnv(small_packing, driver="toy", max_dq=0.05,
                     analysers=[EventLog(tmp_path / "b.h5"), rec])
    env.reset(options={"checkpoint": read_checkpoint(tmp_path / "b.h5")})
    assert rec.snapshots[0].resumed and rec.snapshots[0].step == 3
    for dq in STEPS[3:]:
        env.step(dq)
    env.close()
    assert_same_contents(h5_contents(tmp_path / "a.h5"), h5_contents(tmp_path / "b.h5"))
    a = read_eventlog(tmp_path / "a.h5")
    assert rec.events[0].index == len(rec_b1.events)
    assert [e.q for e in rec_b1.events + rec.events] == list(a.events["q"])


def test_resume_refuses_another_run(toy, small_packing, tmp_path):
    env, *_ = _run(small_packing, tmp_path / "a.h5", steps=STEPS[:2])
    ckpt = env.checkpoint()
    env.close()
    other = BiaxialEnv(small_packing, driver="toy", driver_options={"spacing": 0.02},
                       analysers=[EventLog(tmp_path / "a.h5")])
    with pytest.raises(InputError, match="another run"):
        other.reset(options={"checkpoint": ckpt})
    env2, *_ = _run(small_packing, tmp_path / "c.h5", steps=STEPS[:3])
    later = env2.checkpoint()
    env2.close()
    mism = BiaxialEnv(small_packing, driver="toy", analysers=[EventLog(tmp_path / "a.h5")])
    with pytest.raises(InputError, match="checkpoint is at step 2"):
        mism.reset(options={"checkpoint": later})


def _drop_stored_option(path, key):
    """Make the log look written by a driver that had no option ``key`` yet."""
    with h5py.File(path, "r+") as f:
        opts = json.loads(f.attrs["driver_options"])
        del opts[key]
        f.attrs["driver_options"] = json.dumps(opts, sort_keys=True)


def test_resume_a_log_older_than_an_option(toy, small_packing, tmp_path):
    """An option the stored log lacks counts as at its default there: the run resumes
    with it at the default, and refuses another value."""
    env, *_ = _run(small_packing, tmp_path / "a.h5")
    env.close()
    env, *_ = _run(small_packing, tmp_path / "b.h5", steps=STEPS[:3])
    ckpt = env.checkpoint()
    env.close()
    _drop_stored_option(tmp_path / "b.h5", "fail_at")
    other = BiaxialEnv(small_packing, driver="toy", driver_options={"fail_at": 99.0},
                       max_dq=0.05, analysers=[EventLog(tmp_path / "b.h5")])
    with pytest.raises(InputError, match="another run"):
        other.reset(options={"checkpoint": ckpt})
    env = BiaxialEnv(small_packing, driver="toy", max_dq=0.05,
                     analysers=[EventLog(tmp_path / "b.h5")])
    env.reset(options={"checkpoint": ckpt})
    for dq in STEPS[3:]:
        env.step(dq)
    env.close()
    assert np.array_equal(read_eventlog(tmp_path / "a.h5").events["q"],
                          read_eventlog(tmp_path / "b.h5").events["q"])


def test_driver_without_checkpoint(toy, small_packing, tmp_path):
    env, *_ = _run(small_packing, tmp_path / "n.h5", driver="toy-nockpt")
    env.close()
    assert read_eventlog(tmp_path / "n.h5").n_events == 11
    with pytest.raises(FileFormatError, match="no checkpoint"):
        read_checkpoint(tmp_path / "n.h5")


def test_foreign_files_are_refused(small_packing, tmp_path):
    small_packing.save(tmp_path / "sample.h5")
    with pytest.raises(FileFormatError, match="not a granular event log"):
        read_eventlog(tmp_path / "sample.h5")
    with pytest.raises(FileFormatError, match="no such file"):
        read_eventlog(tmp_path / "none.h5")


def test_checkpoint_arrays_may_change_shape_dtype_and_keys(tmp_path):
    """Checkpoint slots are rewritten in place: resized, retyped, pruned, 0-d kept 0-d."""
    from granular.io.eventlog import _write_arrays

    writes = [
        {"a": np.arange(5.0), "n": np.array(3), "pairs": np.zeros((4, 2), np.int64)},
        {"a": np.arange(9.0), "n": np.array(4), "pairs": np.ones((0, 2), np.int64)},
        {"a": np.arange(2, dtype=np.int32), "n": np.array([7]), "x/y": np.array(1.5)},
    ]
    with h5py.File(tmp_path / "c.h5", "w") as f:
        g = f.create_group("slot")
        cache: dict = {}
        for k, arrays in enumerate(writes):
            _write_arrays(g, arrays, cache if k < 2 else {})  # last: as after a reopen
            got = {}
            g.visititems(lambda name, obj, got=got: got.__setitem__(name, obj)
                         if isinstance(obj, h5py.Dataset) else None)
            assert set(got) == set(arrays)
            for key, value in arrays.items():
                stored = got[key][()]
                if int(got[key].attrs["ndim"]) == 0:
                    stored = stored.reshape(())
                assert stored.dtype == value.dtype and stored.shape == value.shape, key
                assert np.array_equal(stored, value), key


def _slot(f, slot: int) -> dict:
    out = {}
    f[f"checkpoint/slot{slot}"].visititems(
        lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset)
        else None)
    return out


def test_both_slots_hold_their_checkpoints_though_unchanged_arrays_are_not_rewritten(
        toy, small_packing, tmp_path):
    """A slot is written every other commit and an array equal to what that slot holds is
    skipped: after every step the committed slot holds this step's checkpoint and the
    spare one the step's before, bit for bit (q = 0 steps repeat every array)."""
    path = tmp_path / "run.h5"
    log = EventLog(path)
    env = BiaxialEnv(small_packing, driver="toy", analysers=[log], max_dq=0.05)
    env.reset(seed=0)
    previous = None
    for dq in (0.013, 0.0, 0.0, 0.027, 0.0, 0.004, 0.004, 0.0):
        env.step(dq)
        mine = {k: np.asarray(v).reshape(-1) for k, v in env.checkpoint().items()}
        with h5py.File(path, "r") as f:  # the writer holds it open: a reader after a flush
            slot = int(f["checkpoint"].attrs["committed"][0])
            now, before = _slot(f, slot), _slot(f, 1 - slot)
        for held, want in ((now, mine), (before, previous)):
            if want is None:
                continue
            assert held.keys() == want.keys()
            for k in want:
                assert held[k].dtype == want[k].dtype and held[k].tobytes() == \
                    want[k].tobytes(), k
        previous = mine
    env.close()


def test_a_slot_rewrite_skips_only_arrays_of_the_same_bits(tmp_path):
    """-0.0 is not 0.0 and a NaN is itself: the slot ends as the last write, bit for bit."""
    from granular.io.eventlog import _write_arrays

    writes = [{"x": np.array([0.0, 1.0]), "y": np.array([np.nan]), "n": np.array(1)},
              {"x": np.array([-0.0, 1.0]), "y": np.array([np.nan]), "n": np.array(1)},
              {"x": np.array([-0.0, 1.0]), "y": np.array([2.0]), "n": np.array(2)},
              {"x": np.array([-0.0, 1.0, 2.0]), "y": np.array([2.0]), "n": np.array(2)}]
    with h5py.File(tmp_path / "c.h5", "w") as f:
        g = f.create_group("slot")
        cache: dict = {}
        for arrays in writes:
            _write_arrays(g, arrays, cache)
            for key in ("x", "y"):
                assert g[key][()].tobytes() == arrays[key].tobytes(), key
            assert int(g["n"][0]) == int(arrays["n"]) and int(g["n"].attrs["ndim"]) == 0


def test_driver_failure_is_recorded(toy, small_packing, tmp_path):
    log = EventLog(tmp_path / "f.h5")
    env = BiaxialEnv(small_packing, driver="toy", driver_options={"fail_at": 0.03},
                     analysers=[log])
    env.reset()
    env.step(0.025)
    assert env.step(0.025)[2] is True
    env.close()
    data = read_eventlog(tmp_path / "f.h5")
    assert "toy failure" in data.attrs["failure"] and data.n_events == 2 and data.n_steps == 3


def _visit_all(path) -> None:
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: obj[()] if isinstance(obj, h5py.Dataset) else None)


def test_a_resume_rebuilds_the_file_without_its_damaged_uncommitted_parts(
        toy, small_packing, tmp_path):
    """A killed writer can leave a structure it was changing half written, here the
    spare checkpoint slot's link names ("bad local heap signature", as seen once after a
    SIGKILL in tests/test_reproduce.py). The resume copies only the committed part into a
    new file: it reads back whole at once, and the run ends equal to an unbroken one."""
    ref, *_ = _run(small_packing, tmp_path / "ref.h5")
    ref.close()
    env, *_ = _run(small_packing, tmp_path / "run.h5", steps=STEPS[:3])
    env.close()
    path = tmp_path / "run.h5"
    committed = read_eventlog(path).committed["slot"]
    damage_local_heap(path, f"checkpoint/slot{1 - committed}")
    with pytest.raises((RuntimeError, OSError, KeyError), match="heap"):
        _visit_all(path)
    env = BiaxialEnv(small_packing, driver="toy", max_dq=0.05, analysers=[EventLog(path)])
    env.reset(options={"checkpoint": read_checkpoint(path)})
    _visit_all(path)  # the new file holds no trace of the damage
    for dq in STEPS[3:]:
        env.step(dq)
    env.close()
    assert_same_contents(h5_contents(tmp_path / "ref.h5"), h5_contents(path))
    # damage in the committed part is a FileFormatError naming the file
    damage_local_heap(path, "events")
    for reader in (read_eventlog, read_checkpoint):
        with pytest.raises(FileFormatError, match="run.h5: damaged, cannot be read"):
            reader(path)


KILLED_WRITER = """
import os, sys
import h5py, numpy as np
# a writer that appends diagnostics past the committed rows and is killed before any flush:
# with no chunk cache the raw rows reach the file, their strings' global heap does not
f = h5py.File(sys.argv[1], "r+", rdcc_nbytes=0)
ds = f["events/diagnostics"]
n = ds.shape[0]
for k in range(5):
    ds.resize((n + 3,))
    ds[n:n + 3] = np.array([f"lost {k} {i} " * 20 for i in range(3)], dtype=object)
    n += 3
os._exit(0)
"""


def test_resume_after_a_writer_killed_in_the_string_heap(toy, small_packing, tmp_path):
    """Rows written past the commit by a killed process can point into a global heap that
    never reached the file; HDF5 fails on overwriting them ("bad heap index"). The resumed
    log writes its strings into a dataset made afresh and ends equal to an unbroken run.
    The damage needs the committed rows to end inside a chunk (the killed writer then fills
    the rest of that chunk in place), as they almost always do with 4096 rows a chunk."""
    env, *_ = _run(small_packing, tmp_path / "a.h5", chunk=8)
    env.close()
    env, *_ = _run(small_packing, tmp_path / "b.h5", steps=STEPS[:3], chunk=8)
    env.close()
    subprocess.run([sys.executable, "-c", KILLED_WRITER, str(tmp_path / "b.h5")], check=True)
    shutil.copy(tmp_path / "b.h5", tmp_path / "c.h5")
    with h5py.File(tmp_path / "c.h5", "r+") as f:  # the damage is there: overwriting fails
        rows = f["events/diagnostics"]
        n = rows.shape[0]
        assert n % 8
        rows.resize((n + 8,))
        with pytest.raises(OSError):  # "bad heap index" or "len not positive ... EOA"
            rows[n:] = np.array(["new"] * 8, dtype=object)
    env = BiaxialEnv(small_packing, driver="toy", max_dq=0.05,
                     analysers=[EventLog(tmp_path / "b.h5", chunk=8)])
    env.reset(options={"checkpoint": read_checkpoint(tmp_path / "b.h5")})
    for dq in STEPS[3:]:
        env.step(dq)
    env.close()
    assert_same_contents(h5_contents(tmp_path / "a.h5"), h5_contents(tmp_path / "b.h5"))


@pytest.mark.parametrize("failure_strain", [0.05, None])
def test_the_log_records_the_failure_strain_of_its_run(toy, small_packing, tmp_path,
                                                        failure_strain):
    path = tmp_path / "run.h5"
    env = BiaxialEnv(small_packing, driver="toy", max_dq=0.05, failure_strain=failure_strain,
                     analysers=[EventLog(path)])
    env.reset(seed=0)
    env.step(0.01)
    env.close()
    assert read_header(path)[0]["failure_strain"] == failure_strain
    assert read_eventlog(path).attrs["failure_strain"] == failure_strain
