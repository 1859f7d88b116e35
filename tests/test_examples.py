"""The examples run as a user would run them, and say what they claim."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

from granular import drivers

ROOT = Path(__file__).resolve().parents[1]


def test_stepping_loop_example_runs_and_reports_an_isostatic_sample():
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "stepping_loop.py"),
                          "--n", "64", "--seed", "1", "--q-max", "0.05"],
                         capture_output=True, text=True, timeout=300, check=True).stdout
    assert "isostatic: yes" in out
    assert "final q = 0.050" in out


def test_custom_analyser_example_measures_the_imposed_wall_stresses(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "custom_analyser.py"),
                          "--n", "64", "--seed", "1", "--q-max", "0.03", "-o", str(tmp_path)],
                         capture_output=True, text=True, timeout=300, check=True).stdout
    errors = [float(line.rsplit("=", 1)[1]) for line in out.splitlines()
              if line.startswith("max |sigma")]
    assert len(errors) == 2 and max(errors) < 1e-12  # GQSM holds the load to round-off
    assert "final q = 0.030" in out
    assert (tmp_path / "staircase.png").stat().st_size > 1000


@pytest.mark.skipif("md" not in drivers.available(),
                    reason="the MD driver `md` is not registered in this install")
def test_strain_rate_example_is_noisier_than_stress_control(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "strain_rate.py"),
                          "--n", "64", "--seed", "1", "--q-max", "0.05",
                          "--strain-steps", "100", "-o", str(tmp_path)],
                         capture_output=True, text=True, timeout=300, check=True).stdout
    stress_line = next(line for line in out.splitlines() if line.startswith("stress control"))
    strain_line = next(line for line in out.splitlines() if line.startswith("strain control"))
    figure = re.compile(r"roughness ([\d.]+)")
    assert float(figure.search(stress_line)[1]) == 1.0  # q imposed: never goes down
    assert float(figure.search(strain_line)[1]) > 1.5   # q measured: drops at rearrangements
    assert int(re.search(r"(\d+) stress drops", strain_line)[1]) >= 1
    # the driver holds wall 2 where the path puts it, and balances the imposed stress
    assert float(strain_line.rsplit("=", 1)[1]) < 1e-12
    assert float(stress_line.rsplit("=", 1)[1]) < 1e-4
    assert (tmp_path / "strain_rate.png").stat().st_size > 1000
