"""`granular prepare` and `granular info` from the command line."""

import numpy as np

from granular.cli import main
from granular.packing import Packing


def test_prepare_writes_an_isostatic_sample_and_info_reads_it(tmp_path, capsys):
    out = tmp_path / "s.h5"
    assert main(["prepare", "--n", "64", "--seed", "3", "-o", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "isostatic: yes" in text and str(out) in text
    pk = Packing.load(out)
    assert pk.n == 64 and pk.metadata["seed"] == 3 and pk.metadata["n"] == 64
    assert main(["info", str(out)]) == 0
    info = capsys.readouterr().out
    assert "isostatic: yes" in info and "seed: 3" in info
    # the same command again gives the same file contents, bit for bit
    again = tmp_path / "t.h5"
    assert main(["prepare", "--n", "64", "--seed", "3", "-o", str(again), "--quiet"]) == 0
    assert np.array_equal(Packing.load(again).positions.view(np.uint64),
                          pk.positions.view(np.uint64))


def test_bad_requests_exit_with_a_message(tmp_path, capsys):
    assert main(["prepare", "--n", "1", "-o", str(tmp_path / "x.h5"), "--quiet"]) == 2
    assert "n must be at least 2" in capsys.readouterr().err
    assert main(["prepare", "--n", "16", "--p", "-1", "-o", str(tmp_path / "x.h5"),
                 "--quiet"]) == 2
    assert "p must be positive" in capsys.readouterr().err
    assert main(["info", str(tmp_path / "missing.h5")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not (tmp_path / "x.h5").exists()


def test_prepare_a_periodic_cell_from_the_command_line(tmp_path, capsys):
    out = tmp_path / "cell.h5"
    assert main(["prepare", "--n", "16", "--boundary", "periodic", "-o", str(out)]) == 2
    assert "periodic cell needs n >= 32" in capsys.readouterr().err
    assert not out.exists()
    assert main(["prepare", "--n", "48", "--seed", "1", "--boundary", "periodic", "-o",
                 str(out), "--quiet"]) == 0
    assert "isostatic: yes" in capsys.readouterr().out
    pk = Packing.load(out)
    assert pk.boundary == "periodic" and pk.n == 48
    assert main(["info", str(out)]) == 0
    assert "boundary: periodic" in capsys.readouterr().out
