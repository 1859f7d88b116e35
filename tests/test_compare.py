"""The ASD-versus-GQSM comparison (issue 4, item 3): library, CLI and example."""

import json

import pytest

from granular.cli import main
from granular.compare import compare_drivers
from granular.prepare import prepare


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    return compare_drivers([prepare(64, seed=1)], q_max=0.05, dq=1e-3, out_dir=out)


def test_writes_png_and_json(result):
    assert result.png.is_file() and result.png.stat().st_size > 0
    data = json.loads(result.json.read_text())
    assert set(data["summary"]) == {"asd", "gqsm"}
    for name, s in data["summary"].items():
        assert s["events"] == len(result.records[name].q)
        assert s["cpu_s"] >= 0
        assert s["failures"] == []


def test_asd_events_replace_exactly_one_contact(result):
    asd = result.records["asd"]
    assert asd.c, "no ASD event up to q = 0.05 on this sample"
    assert all(c == 1 for c in asd.c)


def test_zero_strain_and_same_first_event(result):
    asd, gqsm = result.records["asd"], result.records["gqsm"]
    assert asd.q and gqsm.q
    assert asd.q[0] == pytest.approx(gqsm.q[0], abs=1e-9)
    for rec in (asd, gqsm):
        before = [eps for q, eps in rec.staircase if q < rec.q[0]]
        assert before and all(abs(eps) < 1e-12 for eps in before)
        assert rec.dq[0] == pytest.approx(rec.q[0])


def test_cli_compare_exits_zero(tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["compare", "--n", "64", "--samples", "1", "--seed", "1",
                 "--q-max", "0.02", "-o", str(out)]) == 0
    assert (out / "comparison.png").is_file() and (out / "comparison.json").is_file()
    assert "asd" in capsys.readouterr().out


def test_example_runs(tmp_path, run_example):
    out = run_example("asd_vs_gqsm.py", "--n", "64", "--samples", "1", "--seed", "1", "--q-max",
                      "0.02", "-o", str(tmp_path / "ex"))
    assert "gqsm" in out
    summary = json.loads((tmp_path / "ex" / "comparison.json").read_text())["summary"]
    assert summary["gqsm"]["events"] > 0 and summary["asd"]["events"] > 0  # a staircase


# --- fixed increments: GQSM vs MD (issue 5) -------------------------------------------


@pytest.fixture(scope="module")
def increments(tmp_path_factory):
    from granular.compare import compare_increments

    out = tmp_path_factory.mktemp("increments")
    return compare_increments([prepare(64, seed=1)], drivers=("gqsm", "md", "md:k_n=1e4"),
                              q_max=0.03, dq=1e-3, out_dir=out)


def test_increment_study_records_every_increment(increments):
    data = json.loads(increments.json.read_text())
    assert increments.png.is_file() and increments.png.stat().st_size > 0
    assert set(data["records"]) == {"gqsm", "md", "md:k_n=1e4"}
    assert data["records"]["md:k_n=1e4"]["options"] == {"k_n": 1e4}
    for rec in increments.records.values():
        assert rec.failures == [] and rec.unconverged == 0
        assert len(rec.deps22) == len(rec.c_over_n) == 30
        assert all(0.0 <= c <= 1.0 for c in rec.c_over_n)
        assert rec.cpu_s > 0


def test_increment_strains_add_up_and_agree(increments):
    """Summed increments = final strain; GQSM and MD end near the same eps22 at q = 0.03."""
    gq, md = increments.records["gqsm"], increments.records["md"]
    assert all(c == 0.0 for d, c in zip(gq.deps22, gq.c_over_n, strict=True) if d == 0.0)
    # MD's soft contacts add the elastic part, ~ q / K_N per unit of the packing's modulus
    assert sum(md.deps22) == pytest.approx(sum(gq.deps22), abs=2e-4)


def test_ks_tests_against_the_first_driver(increments):
    from scipy.stats import ks_2samp

    ks = increments.ks
    assert set(ks) == {"md", "md:k_n=1e4"}
    ref = ks_2samp(increments.records["gqsm"].deps22, increments.records["md"].deps22)
    assert ks["md"]["deps22_stat"] == pytest.approx(ref.statistic)
    assert 0.0 <= ks["md"]["cn_p"] <= 1.0
    assert "KS deps22" in increments.table()


def test_driver_specs_parse():
    from granular.errors import InputError
    from granular.registry import parse_spec

    assert parse_spec("md:damping=1:relax=damped") == (
        "md:damping=1:relax=damped", "md", {"damping": 1, "relax": "damped"})
    with pytest.raises(InputError):
        parse_spec("md:damping")


def test_cli_increment_study(tmp_path, capsys):
    out = tmp_path / "inc"
    # the sample of the fixtures above: its MD engines are compiled in this process already
    assert main(["compare", "--n", "64", "--samples", "1", "--seed", "1", "--q-max", "0.005",
                 "--drivers", "gqsm", "md", "md:tol=1e-4", "-o", str(out)]) == 0
    assert (out / "increments.png").is_file() and (out / "increments.json").is_file()
    printed = capsys.readouterr().out
    assert "md:tol=1e-4" in printed and "KS" in printed


def test_gqsm_vs_md_example_runs(tmp_path, run_example):
    out = run_example("gqsm_vs_md.py", "--n", "64", "--seed", "1", "--q-max", "0.02",
                      "--drivers", "gqsm", "md:k_n=1e4", "-o", str(tmp_path))
    assert "md:k_n=1e4" in out
    data = json.loads((tmp_path / "increments.json").read_text())
    assert all(len(r["deps22"]) == 20 for r in data["records"].values())
    # seed 1 rearranges (first at q = 0.011): some increment loses contacts
    assert max(data["records"]["gqsm"]["c_over_n"]) > 0
