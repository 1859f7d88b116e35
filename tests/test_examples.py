"""The examples run as a user would run them (their argv, as `__main__`, but in this
process), and say what they claim."""

import re

import pytest

from granular import drivers


def _events(out: str) -> int:
    """The event count of an example's summary line ("..., 3 events")."""
    return int(re.search(r"(\d+) events", out)[1])


def test_stepping_loop_example_prints_the_rearrangements(run_example):
    out = run_example("stepping_loop.py", "--n", "64", "--seed", "1", "--q-max", "0.05")
    assert "isostatic: yes" in out
    assert "final q = 0.050" in out
    events = [line for line in out.splitlines() if line.startswith("q = ")]
    assert _events(out) == len(events) > 0  # seed 1 rearranges first at q = 0.011
    # each event line: a strain increment >= 0 (compression) and contacts lost
    assert all(float(line.split("d eps22 = ")[1].split()[0]) >= 0 for line in events)
    assert "-0.0000" not in out


def test_custom_analyser_example_measures_the_imposed_wall_stresses(tmp_path, run_example):
    out = run_example("custom_analyser.py", "--n", "64", "--seed", "1", "--q-max", "0.03", "-o",
                      str(tmp_path))
    errors = [float(line.rsplit("=", 1)[1]) for line in out.splitlines()
              if line.startswith("max |sigma")]
    assert len(errors) == 2 and max(errors) < 1e-12  # GQSM holds the load to round-off
    assert "final q = 0.030" in out and _events(out) > 0
    assert (tmp_path / "staircase.png").stat().st_size > 1000


@pytest.mark.skipif("md" not in drivers.available(),
                    reason="the MD driver `md` is not registered in this install")
def test_strain_rate_example_is_noisier_than_stress_control(tmp_path, run_example):
    out = run_example("strain_rate.py", "--n", "64", "--seed", "1", "--q-max", "0.05",
                      "--strain-steps", "100", "-o", str(tmp_path))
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


def test_cell_vs_box_example_checks_both_boundaries(tmp_path, run_example):
    out = run_example("cell_vs_box.py", "--n", "64", "--seed", "2", "--q-max", "0.15",
                      "-o", str(tmp_path))
    start = re.findall(r"^(walls|periodic): packing fraction ([\d.]+), N' = (\d+), "
                       r"N_c = (\d+), (2N'(?: \+ 2)?) = (\d+)$", out, re.M)
    assert [row[0] for row in start] == ["walls", "periodic"]
    phi = {row[0]: float(row[1]) for row in start}
    assert phi["walls"] < phi["periodic"] - 0.02  # the walls loosen a small sample
    for boundary, _, n_prime, n_c, rule, required in start:
        # isostatic: 2N' + 2 contacts with walls (two wall dofs), 2N' in the cell
        extra = 2 if boundary == "walls" else 0
        assert rule == ("2N' + 2" if extra else "2N'")
        assert int(n_c) == int(required) == 2 * int(n_prime) + extra
    end = re.findall(r"(\d+) events, final q = ([\d.]+), eps22 = (\S+); final state "
                     r"isostatic: (yes|no) \(N' = (\d+), N_c = (\d+), [^=]+= (\d+), "
                     r"force residual (\S+) p<d>\)", out)
    assert len(end) == 2
    for extra, row in zip((2, 0), end, strict=True):  # walls, then the cell
        events, q, eps22, isostatic, n_prime, n_c, required, residual = row
        assert int(events) > 0 and q == "0.150"
        assert float(eps22) > 0          # each sample shortened along the load
        assert isostatic == "yes" and int(n_c) == int(required) == 2 * int(n_prime) + extra
        assert float(residual) <= 1e-10  # the force-balance bound
    assert (tmp_path / "cell_vs_box.png").stat().st_size > 1000
