"""Ensembles: the process pool, Dask and a serial run give the same files; restarts skip."""

import shutil

import numpy as np
import pytest
from samples import relaxed_packing

from granular.ensemble import (
    EnsembleResult,
    SampleSpec,
    in_flight,
    log_path,
    progress_path,
    run_ensemble,
    sample_path,
    specs_for,
    status_path,
)
from granular.errors import InputError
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
    with pytest.raises(InputError, match="another output folder"):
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
    import granular.ensemble as ens

    out = _fresh(premade, tmp_path, "live")
    spec = _specs()[0]
    (out / "runs").mkdir(exist_ok=True)
    progress_path(out, spec).write_text('{"q": 0.5, "events": 7, "step": 1}')  # a killed run's
    records = []
    real = ens._write_json

    def spy(path, data):
        real(path, data)
        if path == progress_path(out, spec):
            records.append(dict(data))
            # what the ensemble's progress bar shows while the sample runs
            cascade = f", {data['cascade']} in this cascade" if data["cascade"] else ""
            assert in_flight(out, [spec]) == [f"{spec.name} q={data['q']:.4f} "
                                              f"({data['events']} events, {data['moves']} moves"
                                              f"{cascade})"]

    monkeypatch.setattr(ens, "_write_json", spy)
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


def test_in_flight_reads_progress_records_and_skips_broken_ones(tmp_path):
    a, b = SampleSpec(36, 0), SampleSpec(49, 0)
    (tmp_path / "runs").mkdir()
    progress_path(tmp_path, a).write_text('{"q": 0.0125, "events": 3, "step": 12}')
    progress_path(tmp_path, b).write_text("{not json")
    assert in_flight(tmp_path, [a, b]) == ["gqsm-N36-s0 q=0.0125 (3 events)"]
    progress_path(tmp_path, b).write_text('{"q": 0.2, "events": 9, "moves": 40, "cascade": 7}')
    assert in_flight(tmp_path, [b]) == ["gqsm-N49-s0 q=0.2000 (9 events, 40 moves, "
                                        "7 in this cascade)"]


def test_a_bad_driver_or_option_stops_the_ensemble_before_any_sample_is_prepared(tmp_path):
    for spec in (SampleSpec(16, 0, "gqsm", 0.01, 0.01, {"no_such": 1}),
                 SampleSpec(16, 0, "gqsm", 0.01, 0.01, {"max_move": 0.0}),
                 SampleSpec(16, 0, "no_such_driver", 0.01, 0.01)):
        with pytest.raises(InputError):
            run_ensemble([SampleSpec(16, 1), spec], tmp_path / "ens", workers=1, progress=False)
        assert not (tmp_path / "ens").exists()
