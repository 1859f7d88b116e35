"""The examples run as a user would run them, and say what they claim."""

import subprocess
import sys
from pathlib import Path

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
