"""The diameter distribution (size_ratio: diameters uniform in [size_ratio, 1]) as an
option of the ensembles, the presets and the command line: validation, the default
draw unchanged, the saved option, isostatic samples of another distribution, and the
polydispersity preset at a tiny size."""

import json

import h5py
import numpy as np
import pytest

from granular import InputError, Packing
from granular.cli import main, parse_diameters
from granular.ensemble import SampleSpec, diameter_tag, sample_path, specs_for
from granular.prepare import loose_state, prepare, size_ratio_of
from granular.reproduce import custom, preset
from granular.statics import isostaticity

_cache: dict = {}


def sample(n: int, seed: int, size_ratio: float = 0.5) -> Packing:
    """prepare(n, seed, size_ratio=...) once per test session."""
    key = (n, seed, size_ratio)
    if key not in _cache:
        _cache[key] = prepare(n, seed, size_ratio=size_ratio)
    return _cache[key]


def same_bits(a: Packing, b: Packing) -> bool:
    return all(np.array_equal(x, y) for x, y in ((a.radii, b.radii),
                                                 (a.positions, b.positions),
                                                 (a.lengths, b.lengths)))


@pytest.mark.parametrize("bad", [0.0, -0.5, 1.5, float("nan"), "0.5", True, None])
def test_bad_size_ratios_are_refused_before_any_work(bad):
    with pytest.raises(InputError, match="size_ratio"):
        SampleSpec(64, 0, size_ratio=bad)
    with pytest.raises(InputError, match="size_ratio"):
        custom(preset("polydispersity"), size_ratio=bad if bad is not None else "x")


def test_the_draw_is_the_one_of_before_the_option():
    # before the option, loose_state drew 0.5 * uniform(0.5, 1.0, n) from its stream
    for ratio in (0.5, 0.8, 0.25):
        radii = loose_state(100, np.random.default_rng(7), 0.4, ratio)[0]
        assert np.array_equal(radii, 0.5 * np.random.default_rng(7).uniform(ratio, 1.0, 100))
    assert np.array_equal(loose_state(100, np.random.default_rng(7), 0.4)[0],
                          0.5 * np.random.default_rng(7).uniform(0.5, 1.0, 100))
    assert sample(64, 1).metadata["options"]["size_ratio"] == 0.5


def test_a_narrow_distribution_gives_an_isostatic_sample_in_its_range():
    pk = sample(64, 0, 0.8)
    d = 2.0 * pk.radii
    assert d.min() >= 0.8 and d.max() <= 1.0
    assert d.min() < 0.85 and d.max() > 0.95  # 64 draws fill the range
    report = isostaticity(pk, 1.0)
    assert report.isostatic, report.failures
    assert not same_bits(pk, sample(64, 0))


def test_the_size_ratio_is_saved_and_old_files_read_as_the_default(tmp_path):
    pk = sample(64, 0, 0.8)
    path = pk.save(tmp_path / "narrow.h5")
    with h5py.File(path, "r") as f:  # where docs/hdf5.md says it is
        assert json.loads(f.attrs["metadata"])["options"]["size_ratio"] == 0.8
    assert size_ratio_of(Packing.load(path).metadata) == 0.8
    # a file written before the option: its options have no size_ratio
    old = {**pk.metadata, "options": {k: v for k, v in pk.metadata["options"].items()
                                      if k != "size_ratio"}}
    assert size_ratio_of(old) == 0.5 and size_ratio_of({}) == 0.5


def test_the_cli_prepares_with_diameters_and_info_shows_them_and_the_bond_order(tmp_path,
                                                                                 capsys):
    out = tmp_path / "s.h5"
    assert main(["prepare", "--n", "64", "--seed", "0", "--diameters", "0.8,1", "-q",
                 "-o", str(out)]) == 0
    assert same_bits(Packing.load(out), sample(64, 0, 0.8))
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "diameters: uniform in [0.8, 1] (size_ratio)" in text
    assert "bond order:" in text and "|psi6| > 0.7" in text
    assert parse_diameters("4,5") == 0.8 and parse_diameters("0.8,1") == 0.8
    for bad in ("0.8", "1,0.8", "a,b", "0,1", "0.01,1", "1,2,3", "nan,1"):
        assert main(["prepare", "--n", "64", "--diameters", bad, "-q",
                     "-o", str(tmp_path / "x.h5")]) == 2
        assert "diameters" in capsys.readouterr().err
    assert not (tmp_path / "x.h5").exists()


def test_specs_name_their_distribution_and_the_default_keeps_its_names(tmp_path):
    assert diameter_tag(0.5) == "" and diameter_tag(0.8) == "-d0.8-1"
    a, b = SampleSpec(1024, 3), SampleSpec(1024, 3, size_ratio=0.25)
    assert a.name == "gqsm-N1024-s3" and b.name == "gqsm-N1024-s3-d0.25-1"
    assert sample_path(tmp_path, a).name == "N1024-s3.h5"
    assert sample_path(tmp_path, b).name == "N1024-s3-d0.25-1.h5"
    assert b.to_dict()["size_ratio"] == 0.25
    specs = specs_for((36, 64), (2, 1), size_ratio=0.8)
    assert [s.size_ratio for s in specs] == [0.8] * 3


def test_the_polydispersity_preset():
    p = preset("polydispersity")
    assert (p.sizes, p.samples, p.size_ratio) == ((1024, 1936), (51, 23), 0.8)
    assert p.md_samples == () and p.folder == "polydispersity-d0.8-1"
    wide = custom(p, size_ratio=0.25)
    assert wide.folder == "polydispersity-d0.25-1"
    assert all(s.size_ratio == 0.25 for s in wide.specs(md=False))
    assert preset("paper").folder == "paper"


def test_the_default_folder_names_the_distribution(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["reproduce", "--preset", "polydispersity", "--diameters", "0.25,1",
                 "--status"]) == 2
    assert "reproduce-polydispersity-d0.25-1 holds no ensemble" in capsys.readouterr().err


def test_the_preset_runs_at_a_tiny_size_and_its_report_shows_the_distribution(tmp_path):
    out = tmp_path / "rep"
    assert main(["reproduce", "--preset", "polydispersity", "--sizes", "25,36",
                 "--samples", "2", "--q-max", "0.05", "--dq", "0.01", "--n-boot", "20",
                 "--workers", "1", "-q", "--out", str(out)]) == 0
    summary = (out / "summary.md").read_text()
    assert "Diameters uniform in [0.8, 1]" in summary
    assert "Bond order" in summary and "N = 25:" in summary
    results = json.loads((out / "results.json").read_text())
    assert results["preset"]["size_ratio"] == 0.8
    assert set(results["bond_order"]) == {"25", "36"}
    assert all(o["samples"] == 2 for o in results["bond_order"].values())
    for n in (25, 36):
        for seed in (0, 1):
            spec = SampleSpec(n, seed, size_ratio=0.8)
            pk = Packing.load(sample_path(out / "ensemble", spec))
            assert 2 * pk.radii.min() >= 0.8 and 2 * pk.radii.max() <= 1.0
            status = json.loads((out / "ensemble" / "runs" / f"{spec.name}.json").read_text())
            assert status["size_ratio"] == 0.8
            assert 0 <= status["psi6_ordered_fraction"] <= 1
