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
