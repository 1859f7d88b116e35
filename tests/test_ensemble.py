"""Ensembles: the process pool, Dask and a serial run give the same files; restarts skip."""

import json
import os
import shutil
import time

import numpy as np
import pytest
from samples import (
    ELSEWHERE,
    StopAtCall,
    damage_local_heap,
    held_elsewhere,
    killed_by_sigterm,
    relaxed_packing,
)

from granular.ensemble import (
    STALE_S,
    EnsembleResult,
    SampleSpec,
    archive_file,
    archived_path,
    finished_ensemble,
    forget_failed,
    format_states,
    in_flight,
    log_path,
    parked_file,
    progress_path,
    run_ensemble,
    sample_path,
    sample_states,
    specs_for,
    status_path,
    sync_archive,
)
from granular.errors import FileFormatError, FileWriteError, InputError
from granular.io.eventlog import read_eventlog

SIZES, COUNTS = [36, 49], [2, 1]


def _specs():
    return specs_for(SIZES, COUNTS, q_max=0.2, dq=0.02)


@pytest.fixture(scope="module")
def premade(tmp_path_factory):
    """An ensemble folder holding the prepared samples (LP-relaxed lattices, no MD)."""
    root = tmp_path_factory.mktemp("premade")
    for spec in _specs():
        relaxed_packing(spec.n, spec.seed + 3).save(sample_path(root, spec))
    return root


def _fresh(premade, tmp_path, name):
    out = tmp_path / name
    shutil.copytree(premade, out)
    return out


def _logs(result: EnsembleResult):
    out = {}
    for spec in result.specs:
        d = read_eventlog(log_path(result.out, spec))
        out[spec.name] = (d.events, d.steps, d.lost, d.gained)
    return out


def _assert_same(a: EnsembleResult, b: EnsembleResult):
    keep = ("name", "status", "events", "steps", "q", "error")
    assert [{k: s.get(k) for k in keep} for s in a.statuses] == \
        [{k: s.get(k) for k in keep} for s in b.statuses]
    la, lb = _logs(a), _logs(b)
    for name in la:
        ea, sa, lost_a, gained_a = la[name]
        eb, sb, lost_b, gained_b = lb[name]
        for k in ea:
            assert np.array_equal(ea[k], eb[k]), (name, k)
        for k in sa:
            assert np.array_equal(sa[k], sb[k]), (name, k)
        assert np.array_equal(lost_a, lost_b) and np.array_equal(gained_a, gained_b)


@pytest.fixture(scope="module")
def serial(premade, tmp_path_factory):
    out = _fresh(premade, tmp_path_factory.mktemp("serial"), "ens")
    return run_ensemble(_specs(), out, workers=1, progress=False)


def test_serial_run_records_every_sample(serial):
    assert [s["status"] for s in serial.statuses] == ["done"] * 3
    assert sum(s["events"] for s in serial.statuses) > 0
    assert all(0 < s["cpu_s"] and 0 < s["wall_s"] for s in serial.statuses)
    samples = serial.samples()
    # round-robin over sizes: a run stopped part-way holds every size
    assert [(s.n, s.seed) for s in samples] == [(36, 0), (49, 0), (36, 1)]
    assert all(s.q_end == pytest.approx(0.2) for s in samples)
    assert serial.counts()["gqsm N=36"] == {"samples": 2, "done": 2, "failed": 0,
                                            "events": sum(st["events"] for st in serial.statuses
                                                          if st["n"] == 36)}


def test_process_pool_gives_the_serial_results(serial, premade, tmp_path):
    seen = []
    pool = run_ensemble(_specs(), _fresh(premade, tmp_path, "pool"), workers=2, progress=False,
                        on_done=seen.append)
    assert not any(s["skipped"] for s in pool.statuses)
    assert sorted(s["name"] for s in seen) == sorted(s.name for s in _specs())
    _assert_same(serial, pool)


def test_a_pool_broken_by_a_sigterm_while_it_starts_is_a_stop(premade, tmp_path, monkeypatch):
    """A SIGTERM that kills a worker before it can stop at a checkpoint breaks the pool:
    after a SIGTERM that ends the ensemble with its samples unfinished; without one it is
    an error."""
    from concurrent.futures.process import BrokenProcessPool

    from granular import run_control
    from granular.ensemble import execution

    out, todo, got = _fresh(premade, tmp_path, "broken"), _specs()[:2], []
    monkeypatch.setattr(run_control, "_TERMINATED", [15])
    execution._run_pool(todo, out, 2, got.append, None, initializer=killed_by_sigterm)
    assert got == [] and not any(log_path(out, s).exists() for s in todo)
    monkeypatch.setattr(run_control, "_TERMINATED", [])
    with pytest.raises(BrokenProcessPool):
        execution._run_pool(todo, out, 2, got.append, None, initializer=killed_by_sigterm)


def test_dask_local_cluster_gives_the_serial_results(serial, premade, tmp_path):
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        dask = run_ensemble(_specs(), _fresh(premade, tmp_path, "dask"), scheduler=client,
                            progress=False)
    _assert_same(serial, dask)


def test_finished_samples_are_skipped_and_lost_status_is_rerun(serial, premade, tmp_path):
    out = _fresh(premade, tmp_path, "again")
    first = run_ensemble(_specs(), out, workers=1, progress=False)
    # a crash between the end of the log and its status: that sample reruns (resuming
    # from its checkpoint at the last step), the others are skipped
    spec = _specs()[1]
    status_path(out, spec).unlink()
    second = run_ensemble(_specs(), out, workers=1, progress=False)
    assert [s["skipped"] for s in second.statuses] == [True, False, True]
    assert second.statuses[1]["resumed"]
    _assert_same(first, second)
    _assert_same(serial, second)


def test_driver_failure_is_recorded_and_the_ensemble_goes_on(toy, premade, tmp_path):
    out = _fresh(premade, tmp_path, "fail")
    specs = [SampleSpec(36, 0, "toy", 0.1, 0.01, {"fail_at": 0.035}),
             SampleSpec(36, 1, "toy", 0.1, 0.01)]
    res = run_ensemble(specs, out, workers=1, progress=False)
    bad, good = res.statuses
    assert bad["status"] == "failed" and "toy failure" in bad["error"] and bad["stage"] == "run"
    assert bad["events"] == 3 and bad["q"] == pytest.approx(0.03)
    assert good["status"] == "done" and good["events"] == 10
    assert len(res.failed) == 1
    # the failed sample's events before the failure stay usable
    assert [s.n_events for s in res.samples()] == [3, 10]
    again = run_ensemble(specs, out, workers=1, progress=False)
    assert all(s["skipped"] for s in again.statuses) and again.statuses[0]["status"] == "failed"


def test_a_folder_of_other_settings_is_refused(serial, premade, tmp_path):
    out = _fresh(premade, tmp_path, "other")
    run_ensemble(_specs()[:1], out, workers=1, progress=False)
    longer = specs_for([36], [1], q_max=0.3, dq=0.02)
    with pytest.raises(InputError, match="q_max=0.2.*q_max=0.3"):
        run_ensemble(longer, out, workers=1, progress=False)
    # an interrupted run (log without status) of other settings is refused too
    status_path(out, longer[0]).unlink()
    with pytest.raises(InputError, match="was run with q_max=0.2 but this run asks for q_max=0.3"):
        run_ensemble(longer, out, workers=1, progress=False)


def test_bad_specs_are_refused():
    with pytest.raises(InputError, match="sizes but"):
        specs_for([36, 49], [1])
    with pytest.raises(InputError, match="dq"):
        SampleSpec(36, 0, dq=0.0)
    with pytest.raises(InputError, match="same run"):
        run_ensemble([SampleSpec(36, 0)] * 2, "unused", progress=False)
    with pytest.raises(InputError, match="workers"):
        run_ensemble([SampleSpec(36, 0)], "unused", workers=0, progress=False)


def test_a_running_sample_records_its_progress_and_removes_it_at_the_end(premade, tmp_path,
                                                                        monkeypatch):
    import granular.ensemble.single as ens

    out = _fresh(premade, tmp_path, "live")
    spec = _specs()[0]
    (out / "runs").mkdir(exist_ok=True)
    progress_path(out, spec).write_text(  # a killed run's last record, with its cost so far
        '{"q": 0.5, "events": 7, "step": 1, "cpu_s_total": 100.0, "wall_s_total": 300.0}')
    records = []
    real = ens.write_json

    def spy(path, data):
        real(path, data)
        if path == progress_path(out, spec):
            records.append(dict(data))
            # what the ensemble's progress bar shows while the sample runs
            cascade = f", {data['cascade']} in this cascade" if data["cascade"] else ""
            assert in_flight(out, [spec]) == [f"{spec.name} q={data['q']:.4f} "
                                              f"({data['events']} events, {data['moves']} moves"
                                              f"{cascade})"]

    monkeypatch.setattr(ens, "write_json", spy)
    monkeypatch.setattr(ens, "PROGRESS_EVERY_S", 0.005)  # records between steps too
    res = run_ensemble([spec], out, workers=1, progress=False)
    st = res.statuses[0]
    # a record at the start, one after each step, more from the timer in between; q,
    # events and moves never go back; the last is the final state; nothing left behind
    steps = [r["step"] for r in records]
    assert steps[0] == 0 and sorted(set(steps)) == list(range(st["steps"] + 1)) == \
        list(range(11))
    assert len(records) > st["steps"] + 1
    for key in ("step", "q", "events", "moves"):
        assert all(a[key] <= b[key] for a, b in zip(records, records[1:], strict=False))
    assert records[-1]["q"] == pytest.approx(0.2) and records[-1]["events"] == st["events"]
    assert records[-1]["moves"] >= st["events"]  # each event is at least one move
    # timer records inside rearrangements count their moves, the one under way included
    assert all(0 <= r["cascade"] <= r["moves"] + 1 for r in records)
    assert records[-1]["cascade"] == 0
    assert not progress_path(out, spec).exists() and in_flight(out, [spec]) == []
    # the cost counts the killed attempt's too, and grows along the run
    assert st["cpu_s_total"] == pytest.approx(100.0 + st["cpu_s"])
    assert st["wall_s_total"] == pytest.approx(300.0 + st["wall_s"])
    totals = [r["cpu_s_total"] for r in records]
    assert 100.0 <= totals[0] and totals == sorted(totals) and totals[-1] <= st["cpu_s_total"]


@pytest.fixture
def no_locks(monkeypatch):
    """A system whose claims hold nothing (no flock): liveness falls back on the age of
    progress records."""
    import granular.io.claim as claim

    monkeypatch.setattr(claim, "fcntl", None)


def test_in_flight_reads_progress_records_of_runs_that_hold_their_claim(tmp_path):
    from granular.io.claim import Claim

    a, b = SampleSpec(36, 0), SampleSpec(49, 0)
    (tmp_path / "runs").mkdir()
    progress_path(tmp_path, a).write_text('{"q": 0.0125, "events": 3, "step": 12}')
    progress_path(tmp_path, b).write_text("{not json")
    with held_elsewhere(log_path(tmp_path, a)), Claim(log_path(tmp_path, b)):
        assert in_flight(tmp_path, [a, b]) == ["gqsm-N36-s0 q=0.0125 (3 events)"]
        progress_path(tmp_path, b).write_text('{"q": 0.2, "events": 9, "moves": 40, '
                                              '"cascade": 7}')
        # this process's own run counts too (a serial ensemble's progress bar)
        assert in_flight(tmp_path, [b]) == ["gqsm-N49-s0 q=0.2000 (9 events, 40 moves, "
                                            "7 in this cascade)"]
    assert in_flight(tmp_path, [a, b]) == []  # fresh records, but nobody runs them


def test_without_locks_a_fresh_progress_record_stands_for_a_live_run(tmp_path, no_locks):
    b = SampleSpec(49, 0)
    (tmp_path / "runs").mkdir()
    progress_path(tmp_path, b).write_text('{"q": 0.2, "events": 9, "moves": 40, "cascade": 7}')
    assert in_flight(tmp_path, [b]) == ["gqsm-N49-s0 q=0.2000 (9 events, 40 moves, "
                                        "7 in this cascade)"]
    old = time.time() - 2 * STALE_S  # a killed run's record is not shown as running
    os.utime(progress_path(tmp_path, b), (old, old))
    assert in_flight(tmp_path, [b]) == []


def test_sample_states_tell_done_failed_running_stopped_and_pending(serial, premade, tmp_path):
    out = _fresh(serial.out, tmp_path, "states")
    a, b, c = _specs()
    pending, failed = SampleSpec(36, 7, q_max=0.2, dq=0.02), SampleSpec(49, 8, q_max=0.2, dq=0.02)
    status_path(out, b).unlink()  # b runs now: a process holds it, with a fresh record
    progress_path(out, b).write_text('{"q": 0.08, "events": 2, "step": 4, "moves": 9, '
                                     '"cascade": 3, "cpu_s_total": 5.0}')
    status_path(out, c).unlink()  # c was killed: its log, and its last record
    progress_path(out, c).write_text('{"q": 0.04, "events": 1, "step": 2}')
    status_path(out, failed).write_text(
        '{"status": "failed", "q": 0.1, "events": 4, "error": "MechanismError: stuck", '
        '"q_max": 0.2, "dq": 0.02, "driver_options": {}, "cpu_s": 2.0, "resumed": true}')
    just_started = SampleSpec(36, 9, q_max=0.2, dq=0.02)  # held, no record yet
    with held_elsewhere(log_path(out, b)), held_elsewhere(log_path(out, just_started)):
        rows = sample_states([a, b, c, pending, failed, just_started], out)
    assert [r["state"] for r in rows] == ["done", "running", "stopped", "pending", "failed",
                                          "running"]
    rows = rows[:5]
    assert rows[0]["events"] == serial.statuses[0]["events"] > 0
    assert rows[0]["cpu_s"] == serial.statuses[0]["cpu_s"]  # not resumed: cpu_s is all of it
    assert rows[4]["cpu_s"] is None  # resumed, and no total recorded: unknown
    assert (rows[1]["q"], rows[1]["moves"], rows[1]["cascade"]) == (0.08, 9, 3)
    progress_path(out, c).unlink()  # a log without a record is stopped too
    assert sample_states([c], out)[0]["state"] == "stopped"
    text = format_states(rows)
    assert "| gqsm | 36 | 1 | 0 | 0 | 1 | 1 |" in text
    assert "| gqsm | 49 | 0 | 1 | 1 | 0 | 0 |" in text
    assert "* running: gqsm-N49-s0 at q = 0.0800 (2 events, 9 moves, 3 in this cascade, " \
           "5 CPU s so far, pid 424242 on elsewhere)" in text
    assert rows[1]["holder"] == ELSEWHERE
    assert "* failed: gqsm-N49-s8 at q = 0.1000: MechanismError: stuck" in text


def test_the_status_command_reads_the_folder_of_a_reproduce_run(serial, tmp_path, capsys):
    from granular.cli import main

    shutil.copytree(serial.out, tmp_path / "rep" / "ensemble")
    args = ["reproduce", "--sizes", "36,49", "--samples", "2,1", "--q-max", "0.2", "--dq",
            "0.02", "--no-md", "--status"]
    assert main([*args, "--out", str(tmp_path / "rep")]) == 0
    out = capsys.readouterr().out
    assert "| gqsm | 36 | 2 | 0 | 0 | 0 | 0 |" in out and "| gqsm | 49 | 1 | 0 | 0 | 0 | 0 |" in out
    assert not (tmp_path / "rep" / "summary.md").exists()  # nothing written
    assert main([*args, "--out", str(tmp_path / "none")]) == 2


def test_a_bad_driver_or_option_stops_the_ensemble_before_any_sample_is_prepared(tmp_path):
    for spec in (SampleSpec(16, 0, "gqsm", 0.01, 0.01, {"no_such": 1}),
                 SampleSpec(16, 0, "gqsm", 0.01, 0.01, {"max_move": 0.0}),
                 SampleSpec(16, 0, "no_such_driver", 0.01, 0.01)):
        with pytest.raises(InputError):
            run_ensemble([SampleSpec(16, 1), spec], tmp_path / "ens", workers=1, progress=False)
        assert not (tmp_path / "ens").exists()


def _same_increments(a, b):
    assert [(s.n, s.seed, s.driver, s.failure) for s in a] == \
        [(s.n, s.seed, s.driver, s.failure) for s in b]
    for x, y in zip(a, b, strict=True):
        for k in x.columns:
            assert np.array_equal(x.columns[k], y.columns[k]), k
        assert np.array_equal(x.steps_q, y.steps_q)
        assert np.array_equal(x.steps_eps22, y.steps_eps22)


def test_an_archive_carries_the_finished_runs_to_a_folder_that_runs_none_again(serial,
                                                                                 tmp_path):
    archive = tmp_path / "archive"
    names = [s.name for s in _specs()]
    assert sync_archive(_specs(), serial.out, archive) == (names, [], [])
    for spec in _specs():  # the point of it: far smaller than the event log
        assert archive_file(archive, spec).stat().st_size < \
            log_path(serial.out, spec).stat().st_size / 3
    fresh = tmp_path / "fresh"
    assert sync_archive(_specs(), fresh, archive) == ([], names, [])
    assert sync_archive(_specs(), fresh, archive) == ([], [], [])  # nothing left to exchange
    again = run_ensemble(_specs(), fresh, workers=1, progress=False)
    assert all(s["skipped"] and s["archived"] for s in again.statuses)
    assert not (fresh / "samples").exists()  # nothing was prepared, nothing run
    assert [s["events"] for s in again.statuses] == [s["events"] for s in serial.statuses]
    _same_increments(again.samples(), serial.samples())
    for spec, s in zip(_specs(), again.samples(), strict=True):  # moves come along too
        assert np.array_equal(s.iterations, read_eventlog(log_path(serial.out, spec))
                              .events["iterations"])
    assert sum(s.iterations.sum() for s in again.samples()) > 0
    assert again.counts() == serial.counts()
    # the archive's own statuses are what --status shows for a folder that has none
    rows = sample_states(_specs(), tmp_path / "nothing", archive=archive)
    assert [r["state"] for r in rows] == ["done"] * 3
    assert [r["events"] for r in rows] == [s["events"] for s in serial.statuses]


def test_an_archived_run_wins_over_a_stale_log_of_an_attempt_here(serial, tmp_path):
    archive = tmp_path / "archive"
    sync_archive(_specs(), serial.out, archive)
    a, _, c = _specs()
    out = tmp_path / "out"
    (out / "runs").mkdir(parents=True)
    shutil.copyfile(log_path(serial.out, c), log_path(out, a))  # some other, older log
    sync_archive([a], out, archive)
    (mine,) = finished_ensemble([a], out).samples()
    _same_increments([mine], serial.samples()[:1])


def test_failed_runs_travel_through_the_archive(toy, premade, tmp_path):
    out = _fresh(premade, tmp_path, "fail")
    specs = [SampleSpec(36, 0, "toy", 0.1, 0.01, {"fail_at": 0.035}),
             SampleSpec(36, 1, "toy", 0.1, 0.01)]
    res = run_ensemble(specs, out, workers=1, progress=False)
    unprepared = SampleSpec(49, 5, "toy", 0.1, 0.01)  # failed in preparation: no events
    status_path(out, unprepared).write_text(
        '{"status": "failed", "stage": "prepare", "error": "PreparationError: jammed", '
        '"q": 0.0, "events": 0, "q_max": 0.1, "dq": 0.01, "driver_options": {}}')
    archive = tmp_path / "archive"
    sync_archive([*specs, unprepared], out, archive)
    fresh = tmp_path / "fresh"
    sync_archive([*specs, unprepared], fresh, archive)
    got = finished_ensemble([*specs, unprepared], fresh)
    assert [s["status"] for s in got.statuses] == ["failed", "done", "failed"]
    assert got.statuses[2]["stage"] == "prepare"
    assert [s.n_events for s in got.samples()] == [3, 10]  # the failure's 3 events kept
    _same_increments(got.samples(), res.samples())
    assert "toy failure" in got.samples()[0].failure


def test_failed_runs_forgotten_run_again_here_and_in_the_archive(toy, premade, tmp_path,
                                                                 monkeypatch):
    out = _fresh(premade, tmp_path, "retry")
    specs = [SampleSpec(36, 0, "toy", 0.1, 0.01, {"fail_at": 0.035}),
             SampleSpec(36, 1, "toy", 0.1, 0.01)]
    archive = tmp_path / "archive"
    run_ensemble(specs, out, workers=1, progress=False)
    sync_archive(specs, out, archive)
    elsewhere = _fresh(premade, tmp_path, "elsewhere")  # holds the failure from the archive
    sync_archive(specs, elsewhere, archive)
    assert read_eventlog(log_path(out, specs[0])).n_events == 3
    # "the fix": the toy driver no longer fails there
    monkeypatch.setattr(toy.ToyDriver, "validate_options",
                        lambda self, options: options.update(fail_at=None))
    assert forget_failed(specs, out, archive) == [specs[0].name]
    assert not status_path(out, specs[0]).exists() and not log_path(out, specs[0]).exists()
    assert not archive_file(archive, specs[0]).exists()
    assert status_path(out, specs[1]).exists() and archive_file(archive, specs[1]).exists()
    assert sample_path(out, specs[0]).exists()  # the same sample runs again
    again = run_ensemble(specs, out, workers=1, progress=False)
    assert [s["status"] for s in again.statuses] == ["done", "done"]
    assert [s["skipped"] for s in again.statuses] == [False, True]
    assert [s.n_events for s in again.samples()] == [10, 10]
    # a copy imported from the archive goes too; the done run is kept
    assert forget_failed(specs, elsewhere) == [specs[0].name]
    assert not archived_path(elsewhere, specs[0]).exists()
    assert status_path(elsewhere, specs[1]).exists()
    assert forget_failed(specs, out, archive) == []


def test_an_archive_of_other_settings_or_a_damaged_one_is_refused(serial, tmp_path):
    archive = tmp_path / "archive"
    sync_archive(_specs(), serial.out, archive)
    longer = specs_for(SIZES, COUNTS, q_max=0.3, dq=0.02)
    with pytest.raises(InputError, match="q_max=0.2.*q_max=0.3"):
        sync_archive(longer, tmp_path / "other", archive)
    archive_file(archive, _specs()[0]).write_bytes(b"not HDF5")
    with pytest.raises(FileFormatError, match="not a readable archived run"):
        sync_archive(_specs(), tmp_path / "damaged", archive)
    assert not archived_path(tmp_path / "damaged", _specs()[0]).exists()


def test_a_stopped_run_parked_in_the_archive_resumes_elsewhere_as_if_unbroken(
        serial, premade, tmp_path, monkeypatch):
    from granular.ensemble import run_sample
    from granular.env import BiaxialEnv

    spec = _specs()[2]
    out = _fresh(premade, tmp_path, "here")
    step, calls = BiaxialEnv.step, []

    def stop_after_four(self, dq):  # the machine goes away in the middle of the run
        calls.append(dq)
        if len(calls) > 4:
            raise KeyboardInterrupt
        return step(self, dq)

    monkeypatch.setattr(BiaxialEnv, "step", stop_after_four)
    with pytest.raises(KeyboardInterrupt):
        run_sample(spec, out)
    monkeypatch.setattr(BiaxialEnv, "step", step)
    archive = tmp_path / "archive"
    # its progress record is fresh, but no process holds its claim: it is not running
    with held_elsewhere(log_path(out, spec)):  # while one does, it is not parked
        assert sync_archive([spec], out, archive, park=True) == ([], [], [spec.name])
    assert sync_archive([spec], out, archive, park=True) == ([spec.name], [], [])
    parked = parked_file(archive, spec)
    assert parked.stat().st_size < log_path(out, spec).stat().st_size / 3  # gzipped
    before = json.loads(progress_path(out, spec).read_text())
    (row,) = sample_states([spec], tmp_path / "nowhere", archive=archive)
    assert (row["state"], row["q"], row["events"]) == ("stopped", before["q"], before["events"])
    # elsewhere: the log comes back, the run resumes from its checkpoint at step 4
    there = _fresh(premade, tmp_path, "there")
    assert sync_archive([spec], there, archive) == ([], [spec.name], [])
    assert sample_states([spec], there)[0]["state"] == "stopped"
    res = run_ensemble([spec], there, workers=1, progress=False)
    (st,) = res.statuses
    assert st["resumed"] and st["status"] == "done"
    assert st["cpu_s_total"] >= before["cpu_s_total"] + st["cpu_s"] - 1e-9
    _assert_same(EnsembleResult(serial.out, [spec], [serial.statuses[2]]), res)
    # finished: archived, and the parked log is dropped
    assert sync_archive([spec], there, archive).exported == [spec.name]
    assert not parked.exists() and not list(archive.glob("*.stopped.*"))


def test_a_stop_leaves_runs_stopped_or_pending_that_park_at_once_and_resume(serial, premade,
                                                                           tmp_path):
    from granular.ensemble import read_progress
    from granular.run_control import Deadline

    out, specs = _fresh(premade, tmp_path, "stop"), _specs()
    res = run_ensemble(specs, out, workers=1, progress=False, stop=Deadline(0.0))  # passed
    assert [s["status"] for s in res.statuses] == ["pending"] * 3 == \
        [s["status"] for s in res.unfinished]
    assert not list((out / "runs").iterdir()) and res.samples() == []
    # call 1 lets the first sample start, calls 2-5 its steps 1-4: it stops before step 5
    res = run_ensemble(specs, out, workers=1, progress=False, stop=StopAtCall(6))
    first = res.statuses[0]
    assert [s["status"] for s in res.statuses] == ["stopped", "pending", "pending"]
    assert 0 < first["q"] < 0.2 and res.samples() == []  # a stopped run is not reported
    record = read_progress(out, specs[0])
    assert record["stopped"] and not record["live"] and record["q"] == first["q"]
    assert not status_path(out, specs[0]).exists()
    assert [r["state"] for r in sample_states(specs, out)] == ["stopped", "pending", "pending"]
    # not live, so parked at once (a killed run waits STALE_S for that)
    archive = tmp_path / "archive"
    assert sync_archive(specs, out, archive, park=True) == ([specs[0].name], [], [])
    assert parked_file(archive, specs[0]).exists()
    # the same call without a stop goes on: the run resumes, the others start
    res = run_ensemble(specs, out, workers=1, progress=False)
    assert res.statuses[0]["resumed"] and res.unfinished == []
    assert res.statuses[0]["cpu_s_total"] >= record["cpu_s_total"] + res.statuses[0]["cpu_s"] \
        - 1e-9
    _assert_same(serial, res)


def test_a_run_that_another_process_holds_is_left_to_it(serial, premade, tmp_path, capsys):
    from granular.io.claim import lock_path
    from granular.run_control import Deadline

    out, specs = _fresh(premade, tmp_path, "shared"), _specs()
    with held_elsewhere(log_path(out, specs[1])):
        res = run_ensemble(specs, out, workers=1, progress=False)
        assert [s["status"] for s in res.statuses] == ["done", "running", "done"]
        assert res.statuses[1]["holder"]["pid"] == ELSEWHERE["pid"]
        assert res.unfinished == [res.statuses[1]]
        assert not log_path(out, specs[1]).exists() and not status_path(out, specs[1]).exists()
        assert [s.seed for s in res.samples()] == [0, 1]  # the other two are reported
        # neither parked nor replaced from the archive while it is held
        archive = tmp_path / "archive"
        done = sync_archive(specs, out, archive, park=True)
        assert done.exported == [specs[0].name, specs[2].name] and done.running == [specs[1].name]
        # a sitting that stops at once only says which runs the other process has
        from granular.reproduce import _after_the_stop
        _after_the_stop(res, specs, out, None, False, None)
        assert "1 run(s) left to the process that is running them: gqsm-N49-s0" in \
            capsys.readouterr().err
    assert lock_path(log_path(out, specs[1])).exists()  # the holder's file stays, unlocked
    res = run_ensemble(specs, out, workers=1, progress=False, stop=Deadline.never())
    assert [s["status"] for s in res.statuses] == ["done"] * 3
    assert not list((out / "runs").glob("*.lock"))  # taken over, then removed
    _assert_same(serial, res)


def test_a_run_the_other_process_finishes_meanwhile_counts_at_the_end(serial, premade,
                                                                      tmp_path):
    import contextlib

    from granular.ensemble import run_sample

    out, specs = _fresh(premade, tmp_path, "meanwhile"), _specs()
    other = contextlib.ExitStack()
    other.enter_context(held_elsewhere(log_path(out, specs[1])))

    def on_done(status):  # the other process finishes specs[1] after this one left it
        if status["name"] == specs[1].name:
            assert status["status"] == "running"
            other.close()
            assert run_sample(specs[1], out)["status"] == "done"

    res = run_ensemble(specs, out, workers=1, progress=False, on_done=on_done)
    assert [s["status"] for s in res.statuses] == ["done"] * 3 and res.unfinished == []
    assert res.statuses[1]["skipped"]  # done, but not by this call
    _assert_same(serial, res)


def test_runs_that_have_started_go_first(serial, premade, tmp_path):
    from granular.ensemble import run_sample

    out, specs = _fresh(premade, tmp_path, "order"), _specs()
    assert run_sample(specs[2], out, stop=StopAtCall(4))["status"] == "stopped"
    seen = []
    res = run_ensemble(specs, out, workers=1, progress=False, on_done=seen.append)
    assert [s["name"] for s in seen] == [specs[2].name, specs[0].name, specs[1].name]
    assert [s["name"] for s in res.statuses] == [s.name for s in specs]  # reported in order
    _assert_same(serial, res)


def test_cpu_left_from_the_finished_samples_and_their_growth_with_n():
    from granular.ensemble import cpu_left

    def row(n, state, cpu=None, driver="gqsm"):
        return {"driver": driver, "n": n, "state": state, "cpu_s": cpu, "q": 0.1,
                "events": 1, "name": f"{driver}-N{n}", "error": "x"}

    rows = [row(100, "done", 10.0), row(100, "failed", 30.0), row(100, "pending"),  # c = 20
            row(400, "done", 160.0), row(400, "running", 100.0), row(400, "stopped", 500.0),
            row(1600, "pending"), row(1600, "pending"),     # c = 160 (1600/400)^1.5 = 1280
            row(64, "pending", driver="md")]                # nothing to go by
    left = cpu_left(rows)
    assert left[("gqsm", 100)] == (20.0, False)
    assert left[("gqsm", 400)] == (60.0, False)  # 160 - 100, and 0 for the one past 160
    assert left[("gqsm", 1600)][1] and left[("gqsm", 1600)][0] == pytest.approx(2560.0)
    assert ("md", 64) not in left
    text = format_states(rows)
    assert "| gqsm | 1600 | 0 | 0 | 0 | 0 | 2 | 0 | n/a | 0.71 (extrapolated in N) |" in text
    assert "| md | 64 | 0 | 0 | 0 | 0 | 1 | 0 | n/a | n/a |" in text
    assert "* left, estimated: 0.7 CPU h" in text
    # a group that cannot be estimated is named, not silently left out of the total
    assert "; not counted, with no finished sample to estimate from: md N = 64" in text
    only_md = format_states([row(64, "pending", driver="md")])
    assert "* left, estimated: 0.0 CPU h" in only_md and "md N = 64" in only_md


def test_a_run_parked_further_along_elsewhere_replaces_the_stale_log_here(serial, premade,
                                                                         tmp_path):
    from granular.ensemble import read_progress, run_sample

    spec, archive = _specs()[2], tmp_path / "archive"
    here, there = _fresh(premade, tmp_path, "here"), _fresh(premade, tmp_path, "there")
    assert run_sample(spec, here, stop=StopAtCall(4))["status"] == "stopped"  # 2 steps
    assert sync_archive([spec], here, archive, park=True).exported == [spec.name]
    # the other machine takes it on from the archive, and parks it 3 steps further
    assert sync_archive([spec], there, archive).imported == [spec.name]
    assert run_sample(spec, there, stop=StopAtCall(5))["status"] == "stopped"
    assert sync_archive([spec], there, archive, park=True).exported == [spec.name]
    ahead = read_progress(there, spec)
    assert ahead["step"] == read_progress(here, spec)["step"] + 3
    # back here: the parked copy is further along, so it replaces the stale log, and
    # parking here does not put the stale one back
    assert sync_archive([spec], here, archive, park=True) == ([], [spec.name], [])
    assert read_progress(here, spec)["step"] == ahead["step"]
    assert sync_archive([spec], here, archive, park=True).exported == [spec.name]  # the same
    res = run_ensemble([spec], here, workers=1, progress=False)
    assert res.statuses[0]["resumed"]
    _assert_same(EnsembleResult(serial.out, [spec], [serial.statuses[2]]), res)


def test_a_log_damaged_in_its_committed_part_starts_its_sample_again(serial, premade,
                                                                     tmp_path):
    out, specs = _fresh(premade, tmp_path, "damaged"), _specs()
    res = run_ensemble(specs, out, workers=1, progress=False, stop=StopAtCall(6))
    assert res.statuses[0]["status"] == "stopped" and res.statuses[0]["q"] > 0
    damage_local_heap(log_path(out, specs[0]), "events")
    with pytest.warns(UserWarning, match=f"damaged.*; {specs[0].name} starts again from q = 0"):
        res = run_ensemble(specs, out, workers=1, progress=False)
    assert not res.statuses[0]["resumed"]
    _assert_same(serial, res)


def test_a_full_disk_stops_the_ensemble_and_the_sample_resumes_later(serial, premade,
                                                                   tmp_path, monkeypatch):
    import errno

    import granular.atomic_write as whole

    out, specs = _fresh(premade, tmp_path, "full"), _specs()
    res = run_ensemble(specs, out, workers=1, progress=False, stop=StopAtCall(6))
    assert res.statuses[0]["status"] == "stopped"
    log = log_path(out, specs[0])
    before = log.read_bytes()

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(whole.os, "fsync", full)
    with pytest.raises(FileWriteError, match=r"\.h5\.tmp: cannot be written \(No space left "
                                             r"on device\); .* is left as it was"):
        run_ensemble(specs, out, workers=1, progress=False)
    assert log.read_bytes() == before and not status_path(out, specs[0]).exists()
    assert not log.with_name(log.name + ".tmp").exists()
    monkeypatch.undo()
    res = run_ensemble(specs, out, workers=1, progress=False)
    assert res.statuses[0]["resumed"]
    _assert_same(serial, res)
