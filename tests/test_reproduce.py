"""`granular reproduce`: the report folder, and a run killed mid-way then restarted."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from samples import StopAtCall, relaxed_packing

from granular.cli import main
from granular.ensemble import sample_path
from granular.reproduce import PRESETS, Preset, custom, md_available, preset

SIZES, COUNTS = (36, 64), (2, 2)
ARGS = ["reproduce", "--sizes", "36,64", "--samples", "2", "--q-max", "0.2", "--dq", "0.01",
        "--md-sizes", "36", "--md-samples", "1", "--md-q-max", "0.005", "--workers", "1",
        "--n-boot", "40", "-q"]
FIGURES = ("fig1_sample", "fig2_staircase", "fig3_dq_pdf", "fig4_deps22_pdf", "fig5_fixed_dq")


def _premade(out: Path) -> Path:
    """Put LP-relaxed samples (no MD compaction: fast) where the ensemble looks for them."""
    p = custom(PRESETS["quick"], sizes=SIZES, samples=COUNTS, md_sizes=(36,), md_samples=(1,))
    for spec in p.specs(md=True):
        path = sample_path(out / "ensemble", spec)
        if not path.exists():
            relaxed_packing(spec.n, spec.seed + 3).save(path)
    return out


def _report(out: Path) -> dict:
    summary = [ln for ln in (out / "summary.md").read_text().splitlines()
               if not ln.startswith("Wall time")]
    return {"results": json.loads((out / "results.json").read_text()),
            "table": (out / "exponents.md").read_text(), "summary": summary}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = _premade(tmp_path_factory.mktemp("reference") / "rep")
    assert main([*ARGS, "--out", str(out)]) == 0
    return out


def _check_exponent_lines(res, table, summary, folder):
    """The exponents with stat and syst errors, the tail model, the direct test and the
    counts of every merged or left-out event, in the JSON, the table and the summary."""
    sc = res["scaling"]
    for key, label in (("alpha", "alpha (dq"), ("mu", "mu (tail"),
                       ("alpha_minus_beta_mu", "alpha - beta mu |")):
        e = sc[key]
        if np.isfinite(e["value"]) and np.isfinite(e["syst"]):
            assert f"| {label}" in table and f"{e['value']:.3f} ± {e['sigma']:.3f} | " \
                f"± {e['syst']:.3f} |" in table, key
    d = sc["alpha_minus_beta_mu"]
    if np.isfinite(d["syst"]):
        assert f"alpha - beta mu = {d['value']:.3f} ± {d['sigma']:.3f} (stat) " \
            f"± {d['syst']:.3f} (syst)" in summary
    model = sc["tail_model"]
    if model is not None and model["choices"]:
        assert model["syst"] == pytest.approx((max(model["choices"].values())
                                               - min(model["choices"].values())) / 2)
        assert f"half their range = ± {model['syst']:.3f}" in summary
        if model["scan"]:
            r = model["scan"][0]
            assert f"d = {r['decades']:+g}: {r['mu']:.3f}" in summary
        assert (folder / "fig7_hill.png").exists()
    if sc["rates"] is not None:   # the direct test: the rates are counts over the load
        r = sc["rates"]
        for n in r["rates"]:
            assert r["rates"][n][0] == pytest.approx(r["counts"][n][0] / r["q"][n])
        c = r["combined"]
        assert f"gamma = {c['value']:.3f} ± {c['sigma']:.3f} (stat) ± {c['syst']:.3f}" in summary
        assert (folder / "fig6_rates.png").exists()
    else:
        assert "Direct test: not measured" in summary
    ex = sc["excluded"]
    merged = res["zero_width_merged"]
    left = ", ".join(str(v["deps22_nonpositive"]) for v in ex.values())
    assert f"Left out: d eps22 <= 0: {left}" in summary
    assert (f"after merging {', '.join(str(merged[n]) for n in ex)} zero-width event(s)"
            in summary)


def test_report_folder_has_figures_table_and_summary(reference):
    import matplotlib.image as mpimg

    for name in FIGURES:
        img = mpimg.imread(reference / f"{name}.png")
        assert img.shape[0] > 200 and img.shape[1] > 200, name
    table = (reference / "exponents.md").read_text()
    for paper in ("1.160 ± 0.040", "2.180 ± 0.120", "0.460 ± 0.030"):
        assert paper in table
    res = json.loads((reference / "results.json").read_text())
    counts = res["counts"]
    assert counts["gqsm N=36"]["samples"] == 2 and counts["gqsm N=64"]["samples"] == 2
    n_failed = sum(c["failed"] for c in counts.values())
    summary = (reference / "summary.md").read_text()
    assert f"**{n_failed} sample(s) failed.**" in summary
    assert "alpha - beta mu" in summary or "No scaling analysis" in summary
    if res["scaling"] is not None:  # 2 samples a size: the error bars are flagged as too small
        assert "Sizes with fewer than 5 samples: N = 36 (2), N = 64 (2);" in summary
    if res["scaling"] is not None:  # the window strain against the Lévy argument
        assert res["scaling"]["window_dq"] == pytest.approx(0.01)
        g = res["scaling"]["window_growth"]["value"]
        assert f"grows as N to the power {g:.3f}" in summary
    if res["scaling"] is not None:
        _check_exponent_lines(res, table, summary, reference)

    if md_available():
        md = counts["md N=36"]
        assert md["samples"] == 1
        if md["done"]:  # q to 0.005 in windows of 1e-3
            assert res["fixed_dq"]["md"]["36"]["windows"] == 5
        else:           # a failed MD sample is reported, and the rest went on
            assert [f["name"] for f in res["failures"]] == ["md-N36-s0"]
    else:
        assert "skipped" in res["md_note"] and "md N=36" not in counts
    # GQSM windows of 1e-3 up to q = 0.2: 200 per sample
    assert res["fixed_dq"]["gqsm"]["36"]["windows"] == 400
    # the windows tile q: their mean Delta eps22 is the samples' mean eps22 at q = 0.2
    from granular.ensemble import SampleSpec, log_path
    from granular.io.eventlog import read_eventlog

    for n in SIZES:
        w = res["fixed_dq"]["gqsm"][str(n)]
        final = [read_eventlog(log_path(reference / "ensemble", SampleSpec(n, s, q_max=0.2,
                                                                          dq=0.01)))
                 .steps["eps22"][-1] for s in range(2)]
        assert w["mean_delta_eps22"] == pytest.approx(np.mean(final) / 200, rel=1e-9)
        assert 0 < w["active"] <= 1 and w["median_delta_eps22"] <= w["q90_delta_eps22"]
        assert f"| gqsm N={n} | 400 | {w['active']:.3g} |" in summary
        wide = res["fixed_dq"]["wide"]["gqsm"][str(n)]  # windows of 1e-2: 20 per sample
        assert wide["windows"] == 40 and wide["active"] >= w["active"]
        assert wide["mean_delta_eps22"] == pytest.approx(10 * w["mean_delta_eps22"], rel=1e-9)


def test_killed_and_restarted_gives_the_same_report(reference, tmp_path):
    out = _premade(tmp_path / "rep")
    runs = out / "ensemble" / "runs"
    total = sum(COUNTS) + (1 if md_available() else 0)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(Path(__file__).parent.parent), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-m", "granular.cli", *ARGS, "--out", str(out)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if runs.exists() and any(runs.glob("*.json")):
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the ensemble ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    n_done = len(list(runs.glob("*.json")))
    assert 1 <= n_done < total
    assert not (out / "results.json").exists()
    assert main([*ARGS, "--out", str(out)]) == 0
    assert _report(out) == _report(reference)


def test_presets_and_custom_sizes():
    paper = preset("paper")
    assert paper.sizes == (1024, 1936, 3025, 4900) and paper.samples == (51, 23, 10, 15)
    assert paper.md_sizes == (1024, 3025) and min(paper.md_samples) >= 2
    assert paper.md_samples[0] >= 5 and paper.q_max == pytest.approx(0.2)
    c = custom(paper, sizes=(64, 100), samples=(3,))
    assert c.samples == (3, 3) and c.name == "paper-custom"
    from granular.errors import InputError

    with pytest.raises(InputError, match="unknown preset"):
        preset("huge")
    with pytest.raises(InputError, match="sample counts"):
        Preset("x", sizes=(64,), samples=(1, 2))
    assert main(["reproduce", "--workers", "0", "--out", "unused"]) == 2
    assert not Path("unused").exists()


def test_an_interim_report_counts_what_it_leaves_out_per_size():
    from granular.reproduce import _interim_line

    p = preset("bulk")
    left = [s.name for s in p.specs(md=True)][10:]  # all but the first ten samples
    line = _interim_line(p, left)
    assert line.startswith(f"**Interim report**: {len(left)} sample(s)") and len(left) == 96
    counts = {f"{s.driver} N={s.n}" for s in p.specs(md=True)}
    assert all(f"{k}: " in line for k in counts)
    assert "md N=3025: 2 of 2" in line and "(their names are in results.json" in line
    assert left[0] not in line  # too many to name


def test_the_boundary_is_part_of_a_preset_and_of_every_name():
    from granular.errors import InputError

    bulk = preset("bulk")
    assert bulk.boundary == "periodic" and bulk.folder == "bulk-periodic"
    assert (bulk.sizes, bulk.samples) == (preset("paper").sizes, preset("paper").samples)
    specs = bulk.specs(md=True)
    assert {s.boundary for s in specs} == {"periodic"}
    assert {s.name.endswith("-periodic") for s in specs} == {True}
    assert preset("paper").specs(md=False)[0].name == "gqsm-N1024-s0"   # the box: no tag
    poly = preset("polydispersity", boundary="periodic")
    assert poly.folder == "polydispersity-d0.8-1-periodic"
    assert sample_path(Path("e"), poly.specs(md=False)[0]).name == "N1024-s0-d0.8-1-periodic.h5"
    with pytest.raises(InputError, match="n >= 32"):
        custom(preset("quick"), sizes=(16, 64), samples=(1,), boundary="periodic")
    with pytest.raises(InputError, match="boundary"):
        preset("quick", boundary="torus")
    assert main(["reproduce", "--boundary", "periodic", "--sizes", "16", "--samples", "1",
                 "--out", "unused"]) == 2
    assert not Path("unused").exists()


def test_md_part_is_skipped_with_a_note_when_no_md_driver(monkeypatch, tmp_path):
    import granular.reproduce as rp

    monkeypatch.setattr(rp, "md_available", lambda: False)
    out = _premade(tmp_path / "rep")
    one_size = ["36" if a == "36,64" else a for a in ARGS]  # also: a report with no scaling
    assert main([*one_size, "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert "no driver named 'md'" in res["md_note"]
    assert not any(k.startswith("md") for k in res["counts"]) and res["fixed_dq"]["md"] == {}
    summary = (out / "summary.md").read_text()
    assert "MD comparison was skipped" in summary
    assert "One system size: alpha, beta and the collapse need two or more" in summary
    assert not list((out / "ensemble" / "runs").glob("md-*"))


def test_driver_options_reach_every_run_and_bad_ones_stop_before_any_work(tmp_path):
    from granular.io.eventlog import read_header

    base = ["reproduce", "--sizes", "36", "--samples", "1", "--dq", "0.01", "--md-sizes", "36",
            "--md-samples", "1", "--md-q-max", "0.005", "--workers", "1", "--n-boot", "0", "-q"]
    for bad in (["--option", "no_such=1"], ["--option", "force_tol=-1"],
                ["--md-option", "damping=-1"], ["--option", "max_iterations"]):
        out = tmp_path / "bad"
        assert main([*base, *bad, "--out", str(out)]) == 2
        assert not out.exists()
    out = _premade(tmp_path / "rep")
    # a cap the tiny runs never reach, and MD's relaxation: both stored in each log
    assert main([*base, "--option", "max_iterations=54321", "--md-option", "relax=damped",
                 "--out", str(out)]) == 0
    gq, _ = read_header(out / "ensemble" / "runs" / "gqsm-N36-s0.h5")
    md, _ = read_header(out / "ensemble" / "runs" / "md-N36-s0.h5")
    assert gq["driver_options"]["max_iterations"] == 54321
    assert md["driver_options"]["relax"] == "damped"
    summary = (out / "summary.md").read_text()
    assert '`{"max_iterations": 54321}`' in summary and '`{"relax": "damped"}`' in summary
    # the same ensemble folder does not resume under other options
    assert main([*base, "--out", str(out)]) != 0


def test_an_archive_alone_gives_the_same_report(reference, tmp_path):
    import shutil

    archive, out = tmp_path / "archive", tmp_path / "copy"
    shutil.copytree(reference / "ensemble", out / "ensemble")
    assert main([*ARGS, "--out", str(out), "--finished-only", "--archive", str(archive)]) == 0
    runs = sorted(p.stem for p in (reference / "ensemble" / "runs").glob("*.json"))
    assert sorted(p.stem for p in archive.glob("*.h5")) == runs
    # on another machine: the archive and the command; nothing runs again
    fresh = tmp_path / "fresh"
    assert main([*ARGS, "--out", str(fresh), "--archive", str(archive)]) == 0
    logs = [p for p in (fresh / "ensemble" / "runs").glob("*.h5")
            if not p.name.endswith(".archived.h5")]
    assert logs == []
    assert _report(fresh) == _report(reference)


def test_the_status_command_counts_the_archived_runs(reference, tmp_path, capsys):
    import shutil

    archive, out = tmp_path / "archive", tmp_path / "copy"
    shutil.copytree(reference / "ensemble", out / "ensemble")
    assert main([*ARGS, "--out", str(out), "--finished-only", "--archive", str(archive)]) == 0
    capsys.readouterr()
    # no ensemble folder at all: the archive alone tells what is done, and nothing is made
    args = [*ARGS, "--out", str(tmp_path / "none"), "--status"]
    assert main([*args, "--archive", str(archive)]) == 0
    assert "| gqsm | 36 | 2 | 0 | 0 | 0 | 0 |" in capsys.readouterr().out
    assert not (tmp_path / "none").exists()
    assert main(args) == 2  # without the archive there is nothing to show
    assert main([*ARGS, "--out", str(tmp_path / "p"), "--finished-only", "--park"]) == 2
    assert "park needs an archive" in capsys.readouterr().err


def test_finished_only_reports_the_finished_samples_and_runs_nothing(reference, tmp_path):
    import shutil

    out = tmp_path / "rep"
    shutil.copytree(reference / "ensemble", out / "ensemble")
    before = sorted(p.name for p in (out / "ensemble" / "runs").iterdir())
    # a preset one sample larger per size: seed 2 has not run, and must not run now
    more = [a if a != "2" else "3" for a in ARGS]
    assert more[more.index("--samples") + 1] == "3"
    assert main([*more, "--out", str(out), "--finished-only"]) == 0
    assert sorted(p.name for p in (out / "ensemble" / "runs").iterdir()) == before
    mine, theirs = _report(out), _report(reference)
    assert mine["results"].pop("unfinished") == ["gqsm-N36-s2", "gqsm-N64-s2"]
    assert theirs["results"].pop("unfinished") == []
    assert mine["results"].pop("preset")["samples"] == [3, 3]
    assert theirs["results"].pop("preset")["samples"] == [2, 2]
    assert mine["results"] == theirs["results"] and mine["table"] == theirs["table"]
    assert any(ln.startswith("**Interim report**") and "(gqsm N=36: 1 of 3, gqsm N=64: 1 "
               "of 3): gqsm-N36-s2, gqsm-N64-s2." in ln for ln in mine["summary"])
    # nothing finished: an error, and no report
    assert main([*ARGS, "--out", str(tmp_path / "empty"), "--finished-only"]) == 2
    assert not (tmp_path / "empty" / "summary.md").exists()
    # retrying failed runs runs them: refused with --finished-only, nothing touched
    assert main([*more, "--out", str(out), "--finished-only", "--retry-failed"]) == 2
    assert sorted(p.name for p in (out / "ensemble" / "runs").iterdir()) == before


def test_stop_after_parks_the_stopped_run_and_reports_the_finished_ones(reference, tmp_path,
                                                                       monkeypatch, capsys):
    import shutil

    import granular.reproduce
    from granular.ensemble import SampleSpec, parked_file

    more = [a if a != "2" else "3" for a in ARGS]  # seed 2 of each size has not run
    bad = [*more, "--out", str(tmp_path / "bad")]
    assert main([*bad, "--stop-after", "soon"]) == 2
    assert "a duration is like" in capsys.readouterr().err
    assert main([*bad, "--stop-after", "1h", "--finished-only"]) == 2
    assert not (tmp_path / "bad").exists()

    out, archive = tmp_path / "rep", tmp_path / "archive"
    shutil.copytree(reference / "ensemble", out / "ensemble")
    monkeypatch.setattr(granular.reproduce.Deadline, "after", staticmethod(lambda s: StopAtCall(3)))
    assert main([*more, "--out", str(out), "--stop-after", "2h", "--archive", str(archive),
                 "--park"]) == 0
    err = capsys.readouterr().err
    assert "stopped after 7200 s: 1 run(s) stopped at a checkpoint (gqsm-N36-s2), " \
           "1 not started" in err
    assert parked_file(archive, SampleSpec(36, 2, q_max=0.2, dq=0.01)).exists()
    assert not parked_file(archive, SampleSpec(64, 2, q_max=0.2, dq=0.01)).exists()
    mine, theirs = _report(out), _report(reference)
    assert mine["results"].pop("unfinished") == ["gqsm-N36-s2", "gqsm-N64-s2"]
    theirs["results"].pop("unfinished")
    mine["results"].pop("preset"), theirs["results"].pop("preset")
    assert mine["results"] == theirs["results"]  # the stopped run is left out

    # nothing has finished by the stop: no report, and no error
    monkeypatch.setattr(granular.reproduce.Deadline, "after", staticmethod(lambda s: StopAtCall(1)))
    assert main([*ARGS, "--out", str(tmp_path / "none"), "--stop-after", "5m"]) == 0
    assert "no sample has finished yet" in capsys.readouterr().out
    assert not (tmp_path / "none" / "summary.md").exists()


def test_the_quick_preset_in_periodic_cells(reference, tmp_path, capsys):
    """The pipeline without walls: every run of a periodic quick ensemble finishes, its
    samples are periodic, and the report has exponents and figures, set beside those of
    the walled reference report (--against)."""
    from granular.packing import Packing

    out = tmp_path / "rep"
    args = ["reproduce", "--boundary", "periodic", "--sizes", "36,49", "--samples", "2",
            "--q-max", "0.2", "--dq", "0.01", "--no-md", "--workers", "1", "--n-boot", "20",
            "-q", "--out", str(out)]
    # a folder without a report is refused before any work
    assert main([*args, "--against", str(tmp_path)]) == 2
    assert "no report there (no results.json)" in capsys.readouterr().err
    assert not out.exists()
    assert main([*args, "--against", str(reference)]) == 0
    runs = sorted((out / "ensemble" / "runs").glob("gqsm-*-periodic.json"))
    assert len(runs) == 4
    for path in runs:
        status = json.loads(path.read_text())
        assert status["status"] == "done" and status["boundary"] == "periodic"
        assert status["events"] > 0 and status["q"] == pytest.approx(0.2)
    for path in (out / "ensemble" / "samples").glob("*.h5"):
        assert path.name.endswith("-periodic.h5") and Packing.load(path).boundary == "periodic"
    res = json.loads((out / "results.json").read_text())
    assert np.isfinite(res["scaling"]["mu"]["value"])
    summary = (out / "summary.md").read_text()
    assert "in a periodic cell (no walls)" in summary
    walled = json.loads((reference / "results.json").read_text())["scaling"]
    rows = {d["name"]: d for d in res["against"]["differences"]}
    for key in ("alpha", "beta", "mu", "alpha_minus_beta_mu"):
        d = rows[key]
        np.testing.assert_equal([d["a"], d["b"]],
                                [res["scaling"][key]["value"], walled[key]["value"]])
        assert d["value"] == pytest.approx(d["a"] - d["b"], nan_ok=True)
        assert d["sigma"] == pytest.approx(np.hypot(res["scaling"][key]["sigma"],
                                                    walled[key]["sigma"]), nan_ok=True)
    assert f"## Against {reference}" in summary
    def cell(v, s):
        return "n/a" if not np.isfinite(v) else (
            f"{v:.3f} ± {s:.3f}" if np.isfinite(s) else f"{v:.3f}")

    mu = rows["mu"]
    assert (f"| mu | {cell(mu['a'], mu['a_sigma'])} | {cell(mu['b'], mu['b_sigma'])} | "
            f"{cell(mu['value'], mu['sigma'])} |") in summary
    assert (out / "fig1_sample.png").exists()
