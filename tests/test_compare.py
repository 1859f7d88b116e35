"""The ASD-versus-GQSM comparison (issue 4, item 3): library, CLI and example."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from granular.cli import main
from granular.compare import compare_drivers
from granular.prepare import prepare

ROOT = Path(__file__).resolve().parents[1]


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


def test_example_runs(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "asd_vs_gqsm.py"),
                          "--n", "64", "--samples", "1", "--seed", "1", "--q-max", "0.02",
                          "-o", str(tmp_path / "ex")],
                         capture_output=True, text=True, timeout=300, check=True).stdout
    assert "gqsm" in out
    assert (tmp_path / "ex" / "comparison.json").is_file()
