"""granular tradeoff: the metrics on small analytic inputs, the check that a sample is
the reference's, a tiny study stopped and resumed, and bad input refused before any work."""

import math
from dataclasses import replace

import numpy as np
import pytest
from samples import held_elsewhere

from granular import tradeoff as t
from granular.analysis.increments import Increments, SampleIncrements
from granular.cli import main
from granular.errors import InputError
from granular.io.archive import parked_progress, read_archived
from granular.run import RunSettings, run_one


def _sample(steps_q, steps_eps22, events_q=(), deps22=(), c=(), seed=0, n=16):
    return SampleIncrements(n, "toy", seed, {"q": np.asarray(events_q, float),
                                             "deps22": np.asarray(deps22, float),
                                             "c": np.asarray(c, int)},
                            np.asarray(steps_q, float), np.asarray(steps_eps22, float))


# ------------------------------------------------------------------ metrics, by hand
def test_the_ks_distance_of_identical_samples_is_0_and_of_disjoint_ones_1():
    a = np.array([0.0, 0.0, 1.0, 2.0, 5.0])
    assert t.ks_distance(a, a) == 0.0
    assert t.ks_distance(a, a + 10.0) == 1.0
    # three of four below 1.5 against one of four: sup |F_a - F_b| = 1/2
    assert t.ks_distance(np.array([0.0, 1.0, 1.0, 2.0]), np.array([1.0, 2.0, 2.0, 3.0])) == 0.5
    assert math.isnan(t.ks_distance(a, np.array([])))


def test_the_eps22_error_is_that_of_the_strains_gained_since_q_0():
    q = [0.0, 0.05, 0.1, 0.15, 0.2]
    # the method starts from a compressed state (MD's reset): only what it gains counts
    mine = _sample(q, [0.5, 0.625, 0.75, 1.0, 1.5])
    ref = _sample(q, [0.0, 0.0, 0.375, 0.5, 0.75])
    row = t.compare_runs([(mine, ref)], [2.0])
    assert row["err_eps22_0.05"] == 0.125       # |0.125 - 0|
    assert row["err_eps22_0.1"] == 0.125        # |0.25 - 0.375|
    assert row["err_eps22_0.2"] == 0.25         # |1.0 - 0.75|
    assert row["eps22_ref_0.2"] == 0.75
    assert row["cpu_s"] == 2.0 and row["cpu_s_per_q"] == 10.0   # 2 CPU s over q = 0.2
    short = _sample(q[:3], [0.0, 0.0, 0.25])    # stopped at q = 0.1: no error at 0.2
    assert math.isnan(t.compare_runs([(short, ref)], [1.0])["err_eps22_0.2"])


def test_events_are_found_within_the_window_and_no_farther():
    ref = np.array([0.010, 0.020, 0.050])
    mine = np.array([0.0104, 0.030, 0.0496, 0.100])
    assert t.found_within(ref, mine, 1e-3).tolist() == [True, False, True]
    assert t.match_events(ref, mine, 1e-3) == (2, 2)     # 0.030 and 0.100 unexplained
    assert t.match_events(ref, mine, 0.015) == (3, 3)    # 0.030 within 0.015 of 0.020
    assert t.match_events(ref, np.array([]), 1.0) == (0, 0)


def test_the_chance_of_a_match_is_the_fraction_of_q_the_windows_cover():
    # [0.09, 0.11] and [0.095, 0.115] overlap: 0.025 of q in [0, 0.2]
    assert t.covered(np.array([0.105, 0.1]), 0.01, 0.2) == pytest.approx(0.125)
    # clipped at q = 0 and at q_end, and two windows apart: 0.01 + 0.01 + 0.02 of 0.2
    assert t.covered(np.array([0.0, 0.2, 0.1]), 0.01, 0.2) == pytest.approx(0.2)
    assert t.covered(np.array([]), 0.01, 0.2) == 0.0
    assert t.covered(np.arange(0, 0.2, 0.001), 0.001, 0.2) == pytest.approx(1.0)


def test_a_method_that_gives_the_reference_run_is_0_off_and_finds_every_event():
    q = np.round(np.arange(0, 21) * 1e-3, 12)
    ev, de, c = [0.0025, 0.0071, 0.0150], [0.01, 0.002, 0.03], [1, 2, 1]
    eps = np.array([sum(d for e, d in zip(ev, de, strict=True) if e <= x) for x in q])
    s = _sample(q, eps, ev, de, c)
    row = t.compare_runs([(s, s)], [1.0])
    assert row["dq0.001"]["ks"] == 0.0 and row["dq0.001"]["ks_c"] == 0.0
    assert row["dq0.01"]["ks_c"] == 0.0
    # a rigid method's elastic floor is 0: the windows with any strain are compared
    assert row["dq0.001"]["floor"] == 0.0 and row["dq0.001"]["ks_floor"] == 0.0
    assert row["dq0.001"]["active"] == row["dq0.001"]["active_ref"] == 3 / 20
    assert row["match0.001"]["found"] == 1.0 and row["match0.001"]["true"] == 1.0


# ------------------------------------------------------------------ a tiny study
@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The GQSM archive of sample N = 16, seed 0, to q = 0.2 (its first event at
    q = 0.137), made as the paper preset's is (granular reproduce's ensemble, then its
    archive)."""
    from granular.ensemble import run_ensemble, specs_for, sync_archive

    root = tmp_path_factory.mktemp("reference")
    specs = specs_for([16], [1], q_max=Q, dq=1e-3)
    run_ensemble(specs, root / "ensemble", workers=1, progress=False)
    sync_archive(specs, root / "ensemble", root / "archive")
    return root / "archive"


Q = 0.2
SETTINGS = (t.Setting("asd", {}, (16,)), t.Setting("md", {"k_n": 1e4}, (16,)))


def _read_all(folder):
    return {p.name: read_archived(p) for p in sorted(folder.glob("*-N16-s0.h5"))}


def test_the_first_opening_of_the_prepared_sample_is_the_archived_first_event(reference,
                                                                               tmp_path):
    ref = t.read_reference(reference, 16, 0, Q, 1e-3)
    packing = t.load_sample(tmp_path, 16, 0)
    assert t.check_same_sample(packing, ref, "seed 0") <= t.SAME_SAMPLE_TOL
    other = t.load_sample(tmp_path, 16, 1)
    with pytest.raises(InputError, match="not the same sample"):
        t.check_same_sample(other, ref, "seed 1")     # its first force vanishes at 0.295
    # a reference with no event yet: the sample's first opening must come after its end
    early = SampleIncrements(16, "gqsm", 0, {}, ref.steps_q[:101], ref.steps_eps22[:101])
    assert t.check_same_sample(packing, early, "seed 0 to q = 0.1") == 0.0
    with pytest.raises(InputError, match="no event up to q = 0.2"):
        t.check_same_sample(packing, replace(ref, columns={}), "seed 0, no events")


def test_a_study_stopped_after_a_unit_resumes_and_ends_as_one_run_in_one_go(reference,
                                                                           tmp_path, capsys):
    planned = t.units(SETTINGS, [16], [1], Q, 1e-3)
    assert [u.name for u in planned] == ["asd-defaults-N16-s0", "md-k_n-10000-N16-s0"]
    whole = t.run_study(tmp_path / "whole", reference, planned, say=lambda _: None)
    assert whole.ran == [u.name for u in planned] and not whole.left

    # stopped inside the second unit: it is dropped, the first is kept
    folder = tmp_path / "bounded"
    calls = {"n": 0}

    def stop_in_second():
        if (folder / "asd-defaults-N16-s0.h5").exists():
            calls["n"] += 1
            return calls["n"] > 3   # a few steps into the MD unit
        return False

    first = t.run_study(folder, reference, planned, stop=stop_in_second, say=lambda _: None)
    assert first.ran == ["asd-defaults-N16-s0"] and first.left == ["md-k_n-10000-N16-s0"]
    md_path = folder / "md-k_n-10000-N16-s0.h5"
    assert not md_path.exists()
    # the stopped unit is parked at its last checkpoint, with its cost so far
    parked = t.parked_path(md_path)
    record = parked_progress(parked)
    assert 0.0 < record["q"] < Q and record["cpu_s"] > 0.0
    assert not list((folder / "inflight").iterdir())
    assert main(["tradeoff", "--setting", "md:k_n=1e4", "--sizes", "16", "--samples", "1",
                 "--q-max", str(Q), "-o", str(folder), "--list"]) == 0
    assert capsys.readouterr().out.strip() == (f"stopped md-k_n-10000-N16-s0 (q <= {Q:g}, "
                                               f"parked at q = {record['q']:.4g})")
    second = t.run_study(folder, reference, planned, say=lambda _: None)
    assert second.skipped == ["asd-defaults-N16-s0"] and second.ran == ["md-k_n-10000-N16-s0"]
    assert not parked.exists() and not list((folder / "inflight").iterdir())
    assert read_archived(md_path)[0]["cpu_s"] > record["cpu_s"]  # both parts counted

    a, b = _read_all(tmp_path / "whole"), _read_all(folder)
    assert list(a) == list(b) == ["asd-defaults-N16-s0.h5", "md-k_n-10000-N16-s0.h5"]
    for name in a:
        (sa, ia), (sb, ib) = a[name], b[name]
        assert sa["q"] == sb["q"] == pytest.approx(Q)
        np.testing.assert_array_equal(ia.steps_eps22, ib.steps_eps22)
        for col in ("q", "deps22", "c"):
            np.testing.assert_array_equal(ia.columns[col], ib.columns[col])
    # the increments read from the unit's log are those an observer collects live
    inc = Increments()
    run_one(t.load_sample(folder, 16, 0), RunSettings("md", {"k_n": 1e4}, "biaxial", 1.0, Q,
                                                      1e-3), None, observers=[inc])
    live, archived = inc.samples[-1], b["md-k_n-10000-N16-s0.h5"][1]
    np.testing.assert_array_equal(live.steps_q, archived.steps_q)
    np.testing.assert_array_equal(live.steps_eps22, archived.steps_eps22)
    for col in live.columns:
        np.testing.assert_array_equal(live.columns[col], archived.columns[col])
    rows_a = t.summarise(tmp_path / "whole", reference)
    rows_b, files = t.write_report(folder, reference)
    assert [r["label"] for r in rows_b] == ["gqsm reference", "asd defaults", "md k_n=10000"]
    for ra, rb in zip(rows_a, rows_b, strict=True):
        for key in ("err_eps22_0.05", "dq0.001", "match0.001"):
            assert ra[key] == rb[key]
    assert all(p.exists() for p in files)
    # up to the first event (q = 0.137) ASD and GQSM are rigid: no strain at all; ASD's
    # first event is where the first force vanishes, GQSM's too
    asd = next(r for r in rows_b if r["label"] == "asd defaults")
    assert asd["err_eps22_0.05"] < 1e-12
    assert asd["match0.001"]["ref_events"] >= 1 and asd["match0.001"]["found"] > 0
    # MD's strain there is elastic: of order q / K_N, not 0
    md = next(r for r in rows_b if r["label"] == "md k_n=10000")
    assert 0.1 * 0.05 / 1e4 < md["err_eps22_0.05"] < 10 * 0.05 / 1e4


def test_a_unit_in_flight_reports_its_progress(reference, tmp_path, monkeypatch):
    monkeypatch.setattr(t, "PROGRESS_EVERY_S", 0.01)
    lines = []
    planned = t.units(SETTINGS[:1], [16], [1], Q, 1e-3)
    assert t.run_study(tmp_path / "study", reference, planned, say=lines.append).ran
    qs = [float(line.split("q = ")[1].split(" ")[0]) for line in lines
          if line.startswith("  asd-defaults-N16-s0: q = ")]
    assert len(qs) >= 2 and qs == sorted(qs) and 0.0 <= qs[0] and qs[-1] <= Q
    assert lines[-1].startswith("[1/1] asd-defaults-N16-s0: ")


def test_a_unit_that_another_process_runs_is_left_to_it(reference, tmp_path, capsys):
    planned = t.units(SETTINGS, [16], [1], Q, 1e-3)
    folder = tmp_path / "shared"
    first, second = (t.unit_path(folder, u) for u in planned)
    with held_elsewhere(first):
        res = t.run_study(folder, reference, planned, say=lambda _: None)
        assert res.busy == [planned[0].name] and res.ran == [planned[1].name]
        assert not first.exists() and second.exists()
        assert main(["tradeoff", "--setting", "asd", "--setting", "md:k_n=1e4", "--sizes",
                     "16", "--samples", "1", "--q-max", str(Q), "-o", str(folder),
                     "--list"]) == 0
        assert capsys.readouterr().out.split("\n")[:2] == [
            f"running {planned[0].name} (q <= {Q:g})", f"done    {planned[1].name} (q <= {Q:g})"]
    res = t.run_study(folder, reference, planned, say=lambda _: None)  # the holder is gone
    assert res.ran == [planned[0].name] and res.skipped == [planned[1].name] and not res.busy
    status, inc = read_archived(first)
    assert status["q"] == pytest.approx(Q) and len(inc.steps_q) > 1


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("spec, message", [("nosuch", "unknown method"),
                                           ("md:stiffness=3", "no option"),
                                           ("asd:rattlers=loose", "rattlers")])
def test_an_unknown_method_or_knob_is_refused_before_any_work(spec, message, tmp_path):
    setting = t.setting_from_spec(spec, [16])
    with pytest.raises(InputError, match=message):
        t.run_study(tmp_path / "study", tmp_path / "none", t.units([setting], [16], [1], 0.05,
                                                                   1e-3))
    assert not (tmp_path / "study").exists()


def test_the_command_refuses_an_unknown_method_and_a_missing_reference(tmp_path, capsys):
    assert main(["tradeoff", "--methods", "lammps", "-o", str(tmp_path / "a")]) == 2
    assert "lammps" in capsys.readouterr().err
    assert main(["tradeoff", "--setting", "asd", "--sizes", "16", "--samples", "1",
                 "--reference", str(tmp_path / "none"), "-o", str(tmp_path / "b")]) == 2
    assert "no reference run" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


def test_the_command_runs_a_setting_lists_it_and_reports(reference, tmp_path, capsys):
    out = tmp_path / "study"
    args = ["tradeoff", "--setting", "asd:rattlers=frozen", "--sizes", "16", "--samples", "1",
            "--reference", str(reference), "-o", str(out)]
    assert main(args + ["--list"]) == 0
    assert "pending asd-rattlers-frozen-N16-s0" in capsys.readouterr().out
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "| 16 | asd rattlers=frozen | 1 | 0.2 |" in printed
    assert (out / "asd-rattlers-frozen-N16-s0.h5").exists()
    assert {p.name for p in out.glob("report.*")} == {"report.md", "report.json"}
    assert (out / "tradeoff.png").exists()
    assert main(args + ["--list"]) == 0
    assert "done    asd-rattlers-frozen-N16-s0" in capsys.readouterr().out
