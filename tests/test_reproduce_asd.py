"""`granular reproduce --driver asd`: the ASD on the samples of a GQSM ensemble, its own
archive, the report beside GQSM's archive of the same samples, and the unloading test."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from samples import StopAtCall, relaxed_packing

from granular.analysis.increments import SampleIncrements, merge_zero_width
from granular.analysis.mean import convergence, doubling_points, mean_growth, running_mean
from granular.cli import main
from granular.ensemble import SampleSpec, archive_file, sample_path
from granular.io.archive import read_archived
from granular.unloading import hausdorff, unloading_test

SIZES, SEEDS = (36, 64), (0, 1)
BASE = ["reproduce", "--sizes", "36,64", "--samples", "2", "--q-max", "0.2", "--dq", "0.01",
        "--workers", "1", "--n-boot", "20", "-q"]


def _premade(out: Path) -> Path:
    """LP-relaxed samples (no MD compaction: fast) where the ensemble looks for them: the
    same files for the GQSM and the ASD ensemble, as preparation would give."""
    for n in SIZES:
        for seed in SEEDS:
            path = sample_path(out / "ensemble", SampleSpec(n, seed))
            if not path.exists():
                relaxed_packing(n, seed + 3).save(path)
    return out


@pytest.fixture(scope="module")
def ensembles(tmp_path_factory):
    """(GQSM archive, ASD report folder, ASD archive) of the same four samples."""
    root = tmp_path_factory.mktemp("asd")
    gq_archive, asd_archive = root / "gqsm-archive", root / "asd-archive"
    assert main([*BASE, "--no-md", "--out", str(_premade(root / "gqsm")),
                 "--archive", str(gq_archive)]) == 0
    out = _premade(root / "asd")
    assert main([*BASE, "--driver", "asd", "--out", str(out), "--archive", str(asd_archive),
                 "--reference", str(gq_archive)]) == 0
    return gq_archive, out, asd_archive


def _archived(archive: Path, driver: str) -> dict:
    found = {}
    for n in SIZES:
        for seed in SEEDS:
            status, inc = read_archived(archive_file(archive, SampleSpec(n, seed, driver,
                                                                         0.2, 0.01)))
            found[(n, seed)] = (status, inc)
    return found


def test_the_asd_runs_the_same_samples_into_its_own_archive(ensembles):
    gq_archive, out, asd_archive = ensembles
    asd, gq = _archived(asd_archive, "asd"), _archived(gq_archive, "gqsm")
    assert not list(asd_archive.glob("gqsm-*")) and not list(gq_archive.glob("asd-*"))
    for key, (status, inc) in asd.items():
        assert status["driver"] == "asd" and status["status"] == "done"
        assert status["q"] == pytest.approx(0.2)
        g = gq[key][1]
        if inc.n_events and g.n_events:
            # one network, one load: the first force to vanish is the same for both
            assert inc.q[0] == pytest.approx(g.q[0], rel=1e-9)
    res = json.loads((out / "results.json").read_text())
    assert set(res["counts"]) == {"asd N=36", "asd N=64"}
    assert res["preset"]["driver"] == "asd" and "fig8_asd.png" in \
        [p.name for p in out.iterdir()]
    # windows of fixed Delta q = 1e-3 under the driver's name: 200 per sample to q = 0.2
    assert "gqsm" not in res["fixed_dq"] and res["fixed_dq"]["asd"]["36"]["windows"] == 400
    summary = (out / "summary.md").read_text()
    assert "ASD: N = 36, 64 with 2, 2 samples" in summary and "| asd N=36 | 400 |" in summary


def test_the_status_of_the_asd_ensemble_comes_from_its_archive(ensembles, tmp_path, capsys):
    _, _, asd_archive = ensembles
    capsys.readouterr()
    assert main([*BASE, "--driver", "asd", "--out", str(tmp_path / "none"), "--archive",
                 str(asd_archive), "--status"]) == 0
    table = capsys.readouterr().out
    assert "| asd | 36 | 2 | 0 | 0 | 0 | 0 |" in table and "gqsm" not in table
    assert not (tmp_path / "none").exists()


def test_the_running_mean_is_that_of_the_archived_increments(ensembles):
    gq_archive, out, asd_archive = ensembles
    res = json.loads((out / "results.json").read_text())["asd"]
    for block, archive, driver in ((res["running_mean"], asd_archive, "asd"),
                                   (res["reference"]["running_mean"], gq_archive, "gqsm")):
        for n in SIZES:
            x = np.concatenate([merge_zero_width(inc)[0].deps22 for (m, _), (_, inc) in
                                sorted(_archived(archive, driver).items()) if m == n])
            c = block[str(n)]
            assert c["events"] == len(x) and c["samples"] == len(SEEDS)
            if len(x):
                assert c["mean"] == pytest.approx(np.mean(x), rel=1e-12)
                assert c["at_events"][-1] == pytest.approx(np.mean(x), rel=1e-12)
                assert c["events_by_samples"][-1] == len(x) and c["m"] == [1, 2]
                assert c["by_samples"][-1] == pytest.approx(np.mean(x), rel=1e-12)
    assert res["reference"]["samples"] == len(SIZES) * len(SEEDS)
    assert res["reference"]["missing"] == []
    summary = (out / "summary.md").read_text()
    assert "## ASD on the same samples as GQSM" in summary and "### Unloading" in summary


def test_the_report_unloads_the_first_seed_of_each_size_and_keeps_it_in_the_archive(
        ensembles, tmp_path):
    _, out, asd_archive = ensembles
    res = json.loads((out / "results.json").read_text())["asd"]["unloading"]
    assert [(r["n"], r["seed"]) for r in res] == [(36, 0), (64, 0)]
    for r in res:
        assert r["failure"] is None and r["completed"]
        # the ASD retraces its loading path: the same strain at every q, and q = 0 is the
        # reference state again
        assert r["max_difference"] <= 1e-12 * max(1.0, r["max_eps22"])
        assert abs(r["back_at_zero"]) <= 1e-12
        assert (asd_archive / f"asd-N{r['n']}-s0.unloading.json").exists()
    # a fresh folder with the archive alone: the report reads the tests, runs none
    fresh = tmp_path / "fresh"
    assert main([*BASE, "--driver", "asd", "--out", str(fresh), "--archive",
                 str(asd_archive)]) == 0
    again = json.loads((fresh / "results.json").read_text())["asd"]["unloading"]
    assert again == res
    assert [p for p in (fresh / "ensemble" / "runs").glob("*.h5")
            if not p.name.endswith(".archived.h5")] == []  # no run made again


def test_unloading_retraces_loading_for_the_asd_and_not_for_gqsm():
    pk = relaxed_packing(64, 4)
    asd = unloading_test(pk, 0.2, 0.01, driver="asd")
    assert asd.events_up >= 1 and asd.max_eps22 > 0
    assert asd.max_difference <= 1e-12 * asd.max_eps22
    assert abs(asd.back_at_zero) <= 1e-12 and asd.max_event_q_difference <= 1e-9
    np.testing.assert_array_equal(asd.q, np.minimum(np.arange(21) * 0.01, 0.2))
    # the exact geometry dissipates: GQSM's unloading leaves a strain behind
    gq = unloading_test(pk, 0.2, 0.01, driver="gqsm")
    assert gq.events_up >= 1
    assert gq.max_difference > 1e-3 * gq.max_eps22


def test_an_unloading_stopped_part_way_is_not_a_result():
    calls = iter(range(100))
    r = unloading_test(relaxed_packing(36, 3), 0.2, 0.01, stop=lambda: next(calls) >= 5)
    assert not r.completed and np.isnan(r.max_difference) and len(r.q) == 0


def test_running_mean_and_its_growth():
    assert running_mean(np.array([1.0, 3.0, 2.0])).tolist() == [1.0, 2.0, 2.0]
    assert doubling_points(20, 4).tolist() == [4, 8, 16, 20]
    assert doubling_points(3, 4).tolist() == []
    # a finite mean does not grow; m_k = k^(1/mu - 1), as the running mean of a mu < 1
    # tail grows, gives back 1/mu - 1
    k = 2.0 ** np.arange(8)
    assert mean_growth(k, np.full(8, 3.0)) == pytest.approx(0.0, abs=1e-12)
    assert mean_growth(k, k ** (1 / 0.5 - 1)) == pytest.approx(1.0, rel=1e-9)
    assert np.isnan(mean_growth(k[:2], k[:2]))
    # over samples: eight samples of one event each, x = 1, 2, 4, ...: the mean of the
    # first m is (2^m - 1) / m
    samples = [SampleIncrements(n=4, seed=j, columns={"deps22": np.array([2.0 ** j])})
               for j in range(8)]
    c = convergence(samples, n_boot=0)
    assert c.m == [1, 2, 4, 8] and c.events_by_samples == [1, 2, 4, 8]
    assert c.by_samples == pytest.approx([1.0, 1.5, 15 / 4, 255 / 8], rel=1e-12)
    assert c.mean == pytest.approx(255 / 8) and np.isnan(c.sigma)
    assert c.median == pytest.approx(12.0) and \
        c.mean_over_median == pytest.approx(255 / 8 / 12)
    assert hausdorff(np.array([0.1, 0.2]), np.array([0.2, 0.1, 0.1])) == 0.0
    assert hausdorff(np.array([0.1]), np.array([0.25])) == pytest.approx(0.15)


def test_bad_asd_requests_stop_before_any_work(tmp_path, capsys):
    out = tmp_path / "bad"
    assert main([*BASE, "--driver", "asd", "--out", str(out), "--reference",
                 str(tmp_path / "none")]) == 2
    assert "reference archive" in capsys.readouterr().err
    assert main([*BASE, "--out", str(out), "--reference", str(tmp_path)]) == 2
    assert main([*BASE, "--driver", "asd", "--option", "cutoff=-1", "--out", str(out)]) == 2
    assert main([*BASE, "--driver", "asd", "--unload-samples", "-1", "--out", str(out)]) == 2
    assert not out.exists()


def test_an_unloading_result_of_other_driver_options_is_refused(ensembles, tmp_path):
    from granular.asdreport import unloading_file, unloading_results
    from granular.errors import InputError

    _, out, asd_archive = ensembles
    archive = tmp_path / "archive"
    shutil.copytree(asd_archive, archive)
    spec = SampleSpec(36, 0, "asd", 0.2, 0.01)
    before = unloading_file(archive, spec).read_text()
    other = SampleSpec(36, 0, "asd", 0.2, 0.01, {"rattlers": "frozen"})
    with pytest.raises(InputError, match="driver options"):
        unloading_results([other], out / "ensemble", 1, archive=archive)
    assert unloading_file(archive, spec).read_text() == before
    shutil.copytree(out / "ensemble" / "samples", tmp_path / "fresh" / "samples")
    (r,) = unloading_results([other], tmp_path / "fresh", 1)  # elsewhere it runs
    assert r.driver_options == {"rattlers": "frozen"} and r.max_difference <= 1e-12


def test_a_bounded_asd_run_parks_and_resumes_to_the_same_report(ensembles, tmp_path,
                                                                 monkeypatch, capsys):
    import granular.reproduce
    from granular.ensemble import parked_file

    gq_archive, out, asd_archive = ensembles
    mine, archive = _premade(tmp_path / "rep"), tmp_path / "archive"
    archive.mkdir()  # with the unloading tests made: the stop then counts steps of runs
    for name in ("asd-N36-s0.unloading.json", "asd-N64-s0.unloading.json"):
        shutil.copy(asd_archive / name, archive / name)
    args = [*BASE, "--driver", "asd", "--out", str(mine), "--archive", str(archive),
            "--reference", str(gq_archive)]
    # the first run stops in its third step (workers 1: one process asks the deadline)
    monkeypatch.setattr(granular.reproduce.Deadline, "after",
                        staticmethod(lambda s: StopAtCall(4)))
    assert main([*args, "--stop-after", "1h", "--park"]) == 0
    assert "1 run(s) stopped at a checkpoint (asd-N36-s0)" in capsys.readouterr().err
    assert parked_file(archive, SampleSpec(36, 0, "asd", 0.2, 0.01)).exists()
    monkeypatch.undo()
    shutil.rmtree(mine / "ensemble" / "runs")  # elsewhere: the archive alone goes on
    assert main(args) == 0
    a = json.loads((mine / "results.json").read_text())
    b = json.loads((out / "results.json").read_text())
    assert a == b
