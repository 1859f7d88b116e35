"""Every benchmark of benchmarks/ run at a tiny size, in this process, through its main(argv).

A refactor of the package that breaks a benchmark fails here, not months later when
someone reruns a figure. Each run is checked against what it measures where that is
cheap to know: ASD and HiGHS reach the same optimum, the numpy and Taichi rattler
pushes agree, a run of an archived sample gives its archived events, fitted exponents
of exact power laws come out exact. The GQSM benchmarks share one prepared sample
(:data:`N`, :data:`SEED`: two events, four moves by q = 0.02). Timings are printed by
the benchmarks, never asserted. JSON goes to a temporary folder
(``$GRANULAR_BENCHMARK_RESULTS``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from benchmarks import common
from benchmarks.asd import pivots, placement, rattler_modes
from benchmarks.ensembles import cost, polydispersity_cost, reproduce_time, window_null
from benchmarks.features import scene
from benchmarks.geometry import pair_search
from benchmarks.gqsm import (
    archive_match,
    cascade,
    compiled_gaps,
    decision_margins,
    events,
    joint_push_lp,
    linear_algebra,
    logs_match,
    move_engine,
    move_stages,
    opening_rules,
    rattler_pushes,
    tie_decisions,
)
from benchmarks.gqsm import periodic as gqsm_periodic
from benchmarks.md import (
    against_base,
    default_engine,
    engine_reuse,
    lammps_ref,
    launch_args,
    numpy_ref,
    periodic,
    switches,
    throughput,
)
from benchmarks.md import driver as md_driver
from benchmarks.memory import peak
from benchmarks.prepare import periodic_phi, timing
from benchmarks.reliability import catalogue
from benchmarks.suite import cold_cache, cpu_by_file
from granular import ties
from granular.analysis.increments import SampleIncrements
from granular.io.archive import write_archived
from granular.prepare import prepare
from granular.statics import isostaticity

#: The shared sample: prepare(N, SEED) has two events (four moves) by q = 0.02.
N, SEED, Q = 64, 1, 0.02
GQSM = ["--n", str(N), "--seed", str(SEED)]


@pytest.fixture(scope="module", autouse=True)
def results(tmp_path_factory: pytest.TempPathFactory):
    """Every benchmark of this module writes its JSON into one temporary folder."""
    folder = tmp_path_factory.mktemp("benchmark-results")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(common.RESULTS_ENV, str(folder))
        yield folder


def written(name: str, key: str) -> list:
    """``key`` of the JSON a benchmark wrote as ``name`` in the results folder."""
    return json.loads((Path(os.environ[common.RESULTS_ENV]) / name).read_text())[key]


# --- GQSM ------------------------------------------------------------------------------


def test_gqsm_events(results):
    record = events.main(["--sizes", str(N), "--seed", str(SEED), "--q-max", str(Q),
                          "--in-process", "--reuse"])
    row = record["rows"][0]
    assert row["status"] == "done" and row["q_reached"] == pytest.approx(Q)
    assert row["events"] >= 1 and row["iterations"] == sum(e[1] for e in row["per_event"])
    assert written("gqsm_events.json", "rows")[0]["events"] == row["events"]


@pytest.mark.parametrize("mode", [[], ["--no-profile"]])
def test_gqsm_cascade(results, mode):
    out = cascade.main([*GQSM, "--q-start", "0.01", "--dq", "0.01", *mode])
    if mode:
        assert out["moves"] >= 1 and out["per_move"]["LU"] >= 1
    else:  # every move lowers W, the quantity GQSM descends (docs/gqsm.md)
        assert sum(out["kinds"].values()) == sum(e["moves"] for e in out["events"]) >= 1
        assert out["w_drop_over_w"]["1 %"] > 0


def test_gqsm_periodic():
    out = gqsm_periodic.main(["--sizes", str(N), "--seeds", "0", "--q-max", "0.1"])
    rows = {r["boundary"]: r for r in out["rows"]}
    assert set(rows) == {"walls", "periodic"} and rows["periodic"]["moves"] >= 1
    assert out["ratios"][0]["ratio"] == pytest.approx(
        rows["periodic"]["ms_per_move"] / rows["walls"]["ms_per_move"])
    assert written("gqsm_periodic.json", "ratios") == out["ratios"]
    for r in rows.values():  # every move factorises G_A at least once, which fills in
        calls = r["stage_calls"]
        assert calls["LU factorisations"] + calls["LU refactorisations"] >= r["moves"]
        assert r["lu_fill_mean"] >= 2 * r["network"]


def test_gqsm_compiled_gaps():
    out = compiled_gaps.main([*GQSM, "--q-max", "0.1", "--periodic-n", str(N),
                              "--repeats", "2"])
    assert out["moves"]["walls"] >= 1 and out["moves"]["periodic"] >= 1
    # every evaluation of the runs, walled and periodic, gives numpy's bits
    assert {"gaps", "ratio test"} <= set(out["checked"])  # a path step: no rate arrays
    assert all(r["calls"] >= 1 and r["differ"] == 0 for r in out["checked"].values())
    assert {r["list"] for r in out["costs"]} == {"network", "near pairs"}
    assert set(out["compile"]) == {"empty cache", "filled cache"}


def test_gqsm_decision_margins():
    out = decision_margins.main([*GQSM, "--q-max", str(Q)])
    assert out["decisions"] >= 1
    assert out["inside_tie_band"] == 0 and out["smallest_margin"] > ties.FORCE_RTOL


def test_gqsm_joint_push_lp():
    out = joint_push_lp.main([*GQSM, "--q-max", str(Q)])
    assert out["moves"] >= 1 and out["same"] == out["programs"]


def test_gqsm_linear_algebra():
    out = linear_algebra.main([*GQSM, "--q-max", str(Q), "--orderings-n", str(N)])
    assert all(r["residual"] < 1e-9 for r in out["solvers"][N])
    assert out["refinement"]["moves"] >= 0


def test_gqsm_linear_algebra_on_a_periodic_network():
    """The orderings on the torus's G_A (its rows with their image shifts): every order
    factorises the same matrix, so the solvers' residuals are small."""
    out = linear_algebra.main(["--seed", "0", "--orderings-n", str(N), "--no-refinement",
                               "--boundary", "periodic"])
    assert all(r["residual"] < 1e-9 for r in out["solvers"][N])
    assert all(r["fill"] > 0 for r in out["orderings"][N])


def test_gqsm_move_stages():
    out = move_stages.main([*GQSM, "--q-max", str(Q)])
    share = {r["stage"]: r["share"] for r in out["stages"]}
    assert out["moves"] >= 1 and all(0 <= s <= 1 for s in share.values())
    # every wrapped call is one the driver makes (the joint pushes only where rattlers jam)
    assert all(r["calls_per_move"] > 0 for r in out["stages"] if "joint" not in r["stage"]
               and "linear programs" not in r["stage"])
    # stages nest: KLU's factorisation inside the fresh LUs
    assert share["KLU's factorisation (with its ordering)"] <= share[
        "fresh LUs (every caller), matrix handed over"]


def test_gqsm_move_stages_restores_the_driver():
    driver = move_stages.gqsm.GQSMDriver
    before = dict(vars(driver)), driver.move
    move_stages.main([*GQSM, "--q-max", "0.001"])
    assert dict(vars(driver)) == before[0] and driver.move is before[1]


def test_gqsm_opening_rules_cascade():
    out = opening_rules.main(["cascade", *GQSM, "--q-start", "0.01", "--dq", "0.01",
                              "--repeats", "1"])
    assert {r["opening"] for r in out["runs"]} == {"traction", "steepest/16"}
    assert all(r["moves"] >= 1 and np.isfinite(r["W"]) for r in out["runs"])


def test_gqsm_rattler_pushes():
    row = rattler_pushes.main(["--sizes", str(N), "--seed", str(SEED), "--q-max", str(Q)])[0]
    assert row["pushes"] >= 1 and row["same_status"] and row["max_du"] < 1e-9


def test_asd_pivots():
    row = pivots.main(["--sizes", str(N), "--seed", str(SEED), "--q-max", str(Q),
                       "--samples", "2"])[0]
    assert row["status"] == "done" and row["events"] >= 1
    assert row["objective_rel_diff"] < 1e-9  # the ASD optimum is HiGHS's


def test_asd_rattler_modes():
    (row,) = rattler_modes.main(["--sizes", "64", "--seed", str(SEED), "--q-max", "0.1",
                                 "--dq", "0.01"])
    assert row["place_failure"] is None and row["frozen_failure"] is None
    assert row["events"] >= 1 and row["same_increments"]  # rattlers are no rows of the LP


def test_asd_placement():
    rows = placement.main(["--n", "64", "--seed", str(SEED), "--q-from", "0.05", "--q-to",
                           "0.1", "--base", "HEAD"])
    assert [r["tree"] for r in rows] == ["HEAD", "this tree"] and rows[0]["pivots"] >= 1
    assert rows[0]["pivots"] == rows[1]["pivots"]  # the frozen path, in both trees
    assert rows[0]["digest"] == rows[1]["digest"]  # and the same placements


@pytest.fixture(scope="module")
def archive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An archive folder holding one finished GQSM run of the shared sample to q = Q."""
    from granular.ensemble import SampleSpec, run_sample, sync_archive

    root = tmp_path_factory.mktemp("archive")
    spec = SampleSpec(N, SEED, "gqsm", Q, 1e-3)
    common.place_sample(root / "ensemble", spec)
    assert run_sample(spec, root / "ensemble")["status"] == "done"
    sync_archive([spec], root / "ensemble", root / "archive")
    return root / "archive"


def test_gqsm_archive_match(archive):
    row = archive_match.main(["--archive", str(archive), "--sizes", str(N), "--seeds",
                              str(SEED)])[0]
    assert row["archived"] >= 1 and row["all_match"]  # the same events again


def test_gqsm_logs_match(archive, tmp_path):
    """The event logs of one ensemble folder match themselves run by run, and a run of
    another sample under the same name is reported as differing."""
    import shutil

    from granular.ensemble import SampleSpec, run_sample

    folder = archive.parent / "ensemble"
    out = logs_match.main([str(folder), str(folder), "--out", str(tmp_path / "a.json")])
    assert out["matching_runs"] == len(out["runs"]) >= 1
    other = tmp_path / "other"
    spec = SampleSpec(N, SEED + 1, "gqsm", Q, 1e-3)
    common.place_sample(other, spec)
    assert run_sample(spec, other)["status"] == "done"
    name = out["runs"][0]["run"]
    (tmp_path / "swapped" / "runs").mkdir(parents=True)
    shutil.copy(other / "runs" / f"gqsm-N{N}-s{SEED + 1}.h5",
                tmp_path / "swapped" / "runs" / f"{name}.h5")
    out = logs_match.main([str(folder), str(tmp_path / "swapped"),
                           "--out", str(tmp_path / "b.json")])
    assert out["matching_runs"] == 0


def test_gqsm_tie_decisions(archive):
    out = tie_decisions.main(["--archive", str(archive), "--n", str(N), "--seed", str(SEED),
                              "--q-max", str(Q)])
    assert out["departs_at"] == -1  # the run made with the rule gives its events again


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git (a worktree of HEAD)")
def test_gqsm_move_engine(results):
    inside = subprocess.run(["git", "-C", str(common.ROOT), "rev-parse", "HEAD"],
                            capture_output=True, check=False)
    if inside.returncode != 0:
        pytest.skip("not a git checkout: no base commit to compare with")
    row = move_engine.main(["--base", "HEAD", *GQSM, "--q-max", str(Q)])[0]
    assert row["same_events"] and row["base_moves"] == row["this_moves"] >= 1


# --- ensembles: synthetic archives whose answers are known -------------------------------


def synthetic_archive(folder: Path, moves_per_event: dict[int, int],
                      samples: int = 2) -> Path:
    """Archived GQSM runs with exact power laws: at size n, 10 n/100 events of
    ``moves_per_event[n]`` moves and 2 contacts lost each, Pareto d eps22."""
    folder.mkdir(parents=True)
    for n, per_event in moves_per_event.items():
        for seed in range(samples):
            k = 10 * n // 100
            rng = np.random.default_rng(seed)
            deps22 = 1e-6 * rng.random(k) ** -1.0
            columns = {"q": np.linspace(0.01, 0.2, k), "dq": np.full(k, 0.19 / k),
                       "deps22": deps22, "c": np.full(k, 2), "gained": np.full(k, 1),
                       "iterations": np.full(k, per_event)}
            inc = SampleIncrements(n, "gqsm", seed, columns, np.linspace(0, 0.2, k + 1),
                                   np.concatenate([[0.0], np.cumsum(deps22)]))
            write_archived(folder / f"gqsm-N{n}-s{seed}.h5",
                           {"n": n, "seed": seed, "driver": "gqsm", "status": "done",
                            "cpu_s_total": 1e-3 * per_event * k}, inc)
    return folder


def test_ensemble_cost_exponents(tmp_path):
    folder = synthetic_archive(tmp_path / "a", {100: 5, 400: 10})  # moves/event ~ N^0.5
    out = cost.main([str(folder), "--boot", "20"])
    fits = out["fits"]
    assert fits["events"]["exponent"] == pytest.approx(1.0)
    # every sample of a size has the same events: no spread of their mean
    assert [(r["events"], r["events_sem"]) for r in out["rows"]] == [(10.0, 0.0), (40.0, 0.0)]
    assert fits["moves per event"]["exponent"] == pytest.approx(0.5)
    assert fits["moves per contact lost"]["lo"] == pytest.approx(0.5)


def test_standard_error_of_a_mean():
    assert cost.standard_error([1.0, 2.0, 3.0, 4.0]) == pytest.approx((5 / 3) ** 0.5 / 2)
    assert np.isnan(cost.standard_error([7.0]))


def test_polydispersity_cost_projects_from_the_archive(tmp_path):
    folder = synthetic_archive(tmp_path / "a", {1024: 10, 1936: 20})
    out = polydispersity_cost.main(["--sizes", "36", "--seeds", "0", "--q-max", "0.01",
                                    "--diameters", "0.5,1", "0.8,1", "--archive", str(folder)])
    rows, proj = out["rows"], out["projection"]
    assert [r["size_ratio"] for r in rows] == [0.5, 0.8]
    assert all(r["status"] == "done" and 0.7 < r["phi"] < 0.9 for r in rows)
    for r in rows:  # the rattlers recorded are those of the statics of the same sample
        report = isostaticity(prepare(36, seed=0, size_ratio=r["size_ratio"]))
        assert r["rattler_fraction"] == report.n_rattlers / 36
    base = proj["0.5,1"]
    assert base["cpu_factor"] == 1.0
    # the archive's CPU per sample (1e-3 s per move, 10 n / 100 events of 10 or 20 moves)
    # times the preset's counts, 51 at N = 1024 and 23 at N = 1936
    assert base["cpu_h"] == pytest.approx((51 * 102 * 10 + 23 * 193 * 20) * 1e-3 / 3600)
    assert proj["0.8,1"]["cpu_h"] == pytest.approx(base["cpu_h"] * proj["0.8,1"]["cpu_factor"])


def test_opening_rules_ensembles(tmp_path):
    traction = synthetic_archive(tmp_path / "traction", {100: 8})
    steepest = synthetic_archive(tmp_path / "steepest", {100: 4})
    row = opening_rules.main(["ensembles", str(traction), str(steepest)])["sizes"][0]
    assert row["traction"]["moves_mean"] == 2 * row["steepest"]["moves_mean"] == 80
    assert row["ks_deps22"]["D"] == 0  # the same strain steps in both


def test_window_null():
    rows = window_null.main(["--repeats", "1", "--boot", "2", "--samples", "1", "1", "1", "1"])
    assert [r["estimate"] for r in rows] == ["window_growth", "alpha_minus_beta_mu"] * 2
    assert all(np.isfinite(r["mean"]) for r in rows)


def test_reproduce_time():
    out = reproduce_time.main(["--sizes", str(N), "--seeds", str(SEED), "--min-events", "1",
                               "--max-seconds", "30", "--no-md"])
    assert out["measured"][0]["gqsm_events"] >= 1 and out["total_cpu_s"] > 0


# --- MD, geometry, preparation, memory ---------------------------------------------------


def test_md_driver():
    row = md_driver.main(["--sizes", str(N), "--seed", str(SEED), "--q-max", "0.002"])[0]
    assert row["increments"] == 2 and row["steps"] > 0


def test_md_throughput_against_numpy():
    out = throughput.main(["--n", str(N), "--steps", "20", "--warmup", "5", "--repeats", "1",
                           "--threads", "1", "--modes", "ours", "--no-lammps",
                           "--in-process"])
    ours, npy = (next(r for r in out["runs"] if r["engine"] == e) for e in ("ours", "numpy"))
    # the same workload from the same state: the same kinetic energy after the same steps
    assert ours["ke_last"] == pytest.approx(npy["ke_last"], rel=1e-6)


def test_prepare_periodic_phi_beside_the_box():
    rows = periodic_phi.main(["--sizes", "32", "--seeds", "0"])
    by = {r["boundary"]: r for r in rows}
    assert by["walls"]["isostatic"] and by["periodic"]["isostatic"]
    assert by["periodic"]["n_contacts"] == by["periodic"]["n_required"]
    assert by["periodic"]["phi"] > by["walls"]["phi"]   # no wall layers
    for r in rows:  # the rattlers are those the isostatic count leaves out
        assert r["rattler_fraction"] * 32 == r["n_rattlers"] and 0 <= r["ordered_fraction"] <= 1


def test_md_periodic_beside_the_box():
    (row,) = periodic.main(["--n", "256", "--steps", "20", "--warmup", "5", "--repeats", "1"])
    assert all(r > 0 for r in row["particle_steps_per_s"].values())
    assert row["cost_ratio_periodic_over_walls"] > 0


def test_md_default_engine_beside_its_kernels():
    out = default_engine.main(["--n", str(N), "--steps", "20", "--rounds", "2", "--warmup",
                               "5", "--in-process"])
    (row,) = out["runs"]
    # serial, team and default engines ran the same steps: the same bits, whichever kernel
    assert row["same_bits"] and all(len(v) == 2 for v in row["rates"].values())
    assert len(row["early_exits"]) == 2 and min(row["early_exits"]) >= 0


def test_md_engine_reuse_against_a_base():
    inside = subprocess.run(["git", "-C", str(common.ROOT), "rev-parse", "HEAD"],
                            capture_output=True, check=False)
    if inside.returncode != 0:
        pytest.skip("not a git checkout: no base commit to compare with")
    out = engine_reuse.main(["--base", "HEAD", "--side", "4", "--steps", "50", "--engines",
                             "2", "--prepares", "0", "--no-warm"])
    # every engine of both trees ran the same steps from the same state: the same bits
    assert {len(r["engines"]) for r in out.values()} == {2}
    assert len({d for r in out.values() for d in r["digests"]}) == 1


def test_md_switches():
    """The engine with the dashpot and the wall kicks compiled out, with them compiled
    in, and a base commit's engine: the same bits (a tiny run, here the base is HEAD)."""
    inside = subprocess.run(["git", "-C", str(common.ROOT), "rev-parse", "HEAD"],
                            capture_output=True, check=False)
    if inside.returncode != 0:
        pytest.skip("not a git checkout: no base commit to compare with")
    out = switches.main(["--base", "HEAD", "--n", str(N), "--steps", "10", "--rounds", "1",
                         "--alternations", "1", "--pairs", "2"])
    (row,) = out["rows"]
    assert row["same_bits"] and row["out_over_in"] > 0 and row["out_over_base"] > 0
    assert len(out["paired"][str(N)]["cpu"]["out"]) == 2 and row["paired_out_over_in"] > 0


def test_md_compilations_with_an_empty_kernel_cache():
    inside = subprocess.run(["git", "-C", str(common.ROOT), "rev-parse", "HEAD"],
                            capture_output=True, check=False)
    if inside.returncode != 0:
        pytest.skip("not a git checkout: no base commit to compare with")
    out = cold_cache.main(["--base", "HEAD", "--no-tests", "--sizes", "16", "25"])
    runs = out["engines"]["this"]["runs"]
    # N = 25 belongs to the size class of N = 16: its first engine compiles nothing new
    # but the holder's clearing kernel; the second engines nothing but that either
    assert [r["kernels"] > 1 for r in runs] == [True, False, False, False]
    for n in (16, 25):   # both trees, every engine of an N: the same bits
        assert len({r["digest"] for t in out["engines"].values() for r in t["runs"]
                    if r["n"] == n}) == 1


def test_md_against_a_base():
    inside = subprocess.run(["git", "-C", str(common.ROOT), "rev-parse", "HEAD"],
                            capture_output=True, check=False)
    if inside.returncode != 0:
        pytest.skip("not a git checkout: no base commit to compare with")
    out = against_base.main(["--base", "HEAD", "--n", str(N), "--steps", "10", "--rounds",
                             "1", "--alternations", "1"])
    (row,) = out["rows"]
    assert row["same_bits"] and row["speed_ratio"] > 0


def test_launch_args():
    out = launch_args.main(["--launches", "20", "--repeats", "1"])
    assert set(out["us_per_launch"]) == {"field", "1 ndarray", "8 ndarrays"}


def test_numpy_md():
    row = numpy_ref.main(["--n", str(N), "--steps", "10"])[0]
    assert row["steps"] == 10 and row["ke_last"] > 0


@pytest.mark.skipif(not lammps_ref.available(), reason="LAMMPS is not installed")
def test_lammps_ref():
    lammps_ref.main(["--n", str(N), "--steps", "20", "--repeats", "1"])


def test_scene_features():
    """The bare run is the baseline of its own ratios; GQSM and ASD solve for the same
    backbone, fewer unknowns than every disc and wall when the sample has rattlers."""
    data = scene.main(["--n", str(N), "--seed", str(SEED), "--q-max", "0.004",
                       "--repeats", "1"])
    bare = [r for r in data["observers"] if r["observers"] == "none"]
    assert [r["ratio"] for r in bare] == [1.0, 1.0]
    unk = data["unknowns"]
    assert unk["gqsm_unknowns"] == unk["asd_unknowns"] == unk["all_unknowns"] - 2 * unk["rattlers"]


def test_pair_search():
    contact, near = pair_search.main(["--sizes", str(N), "--calls", "1", "--repeats", "1"])
    # the lattice of spacing 1.1 (jitter 0.04, radii <= 0.5) has no contact, walls included
    assert contact["walled_pairs"] == contact["periodic_pairs"] == 0
    assert near["walled_pairs"] > 0 and near["periodic_pairs"] > 0


def test_prepare_timing():
    assert timing.main(["--sizes", "16", "--in-process"]) == 0
    assert written("prepare_time.json", "runs")[0]["isostatic"]


def test_memory_peak():
    assert peak.main(["--sizes", "16", "--drivers", "gqsm", "--in-process"]) == 0
    rows = written("memory.json", "rows")
    assert [r["status"] for r in rows] == ["ok", "ok"] and rows[0]["isostatic"]


def test_reliability_catalogue(tmp_path):
    report = tmp_path / "reliability.md"
    assert catalogue.main(["--bad-input-only", "--skip-slow", "--output", str(report),
                           "--sections", "packing", "files", "env", "cli"]) == 0
    rows = written("reliability.json", "rows")
    assert rows and all(r["ok"] for r in rows if r["section"] == "packing")
    assert report.read_text().startswith("# Reliability")


def test_suite_cpu_by_file():
    out = cpu_by_file.main(["tests/test_tails.py", "-n", "0"])
    (row,) = out["files"]
    # every test of the file was timed, and a file's CPU is the sum over its tests
    assert out["pytest_exit_status"] == 0 and row["file"] == "tests/test_tails.py"
    assert row["tests"] == len(out["tests"]) > 0
    assert row["cpu_s"] == pytest.approx(sum(t["cpu_s"] for t in out["tests"]))
