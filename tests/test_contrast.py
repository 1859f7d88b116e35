"""Two ensembles' exponents compared (granular.analysis.contrast): the differences, their
statistical errors and the paired systematic errors, on records whose choices are known."""

import json

import numpy as np
import pytest

from granular.analysis.contrast import check_scaling, contrast, contrast_table, paired_syst
from granular.errors import InputError
from granular.reproduce import read_scaling


def _record(alpha, beta, mu, sigma=0.02):
    """A ``scaling`` record with the choices ``alpha``, ``beta``, ``mu`` (name -> value;
    the reported value is the first of each)."""
    a, b, m = (next(iter(c.values())) for c in (alpha, beta, mu))
    est = {k: {"value": v, "sigma": sigma} for k, v in (
        ("alpha", a), ("beta", b), ("mu", m), ("beta_mu", b * m),
        ("alpha_minus_beta_mu", a - b * m), ("window_growth", 0.6))}
    return {**est, "choices": {"alpha": alpha, "beta": beta}, "tail_model": {"choices": mu},
            "rates": {"combined": {"value": 0.2, "sigma": sigma}}}


ALPHA = {"mean": 1.2, "median": 1.25, "collapse": 1.1}
BETA = {"median": 2.0, "geomean": 2.1, "collapse": 1.9}
MU = {"ks": 0.5, "hill_5%": 0.6, "truncated": 0.45}


def _shifted(choices, by):
    return {k: v + by for k, v in choices.items()}


def test_a_systematic_shared_by_both_ensembles_cancels_in_their_difference():
    a = _record(ALPHA, BETA, MU)
    b = _record(_shifted(ALPHA, -0.1), _shifted(BETA, 0.05), _shifted(MU, 0.02))
    rows = {r.name: r for r in contrast(a, b)}
    assert rows["alpha"].value == pytest.approx(0.1)
    assert rows["mu"].value == pytest.approx(-0.02)
    # each ensemble's own systematic error on alpha is 0.075; the choices move both alike
    assert rows["alpha"].syst == pytest.approx(0.0, abs=1e-12)
    assert rows["beta"].syst == pytest.approx(0.0, abs=1e-12)
    assert rows["mu"].syst == pytest.approx(0.0, abs=1e-12)
    assert rows["alpha"].sigma == pytest.approx(0.02 * np.sqrt(2))
    assert rows["alpha"].z == pytest.approx(0.1 / (0.02 * np.sqrt(2)))
    # beta mu: beta varied in both at once, then mu; the two half-ranges in quadrature.
    # beta_a(c) mu_a - beta_b(c) mu_b = -0.02 beta_a(c) - 0.05 * 0.52 over beta_a in [1.9, 2.1]
    # beta_a mu_a(c) - beta_b mu_b(c) = -0.05 mu_a(c) - 2.05 * 0.02 over mu_a in [0.45, 0.6]
    s_beta, s_mu = 0.02 * 0.2 / 2, 0.05 * 0.15 / 2
    assert rows["beta_mu"].syst == pytest.approx(np.hypot(s_beta, s_mu))
    assert rows["beta_mu"].value == pytest.approx(2.0 * 0.5 - 2.05 * 0.52)
    # alpha - beta mu: alpha's part is 0 (shifted alike), beta's and mu's as above
    assert rows["alpha_minus_beta_mu"].syst == pytest.approx(np.hypot(s_beta, s_mu))
    # the tests without paired choices: statistical errors only
    assert np.isnan(rows["rate_growth"].syst) and rows["rate_growth"].value == 0.0


def test_only_the_choices_both_ensembles_made_are_paired():
    a = _record(ALPHA, BETA, MU)
    b = _record(ALPHA, BETA, {"ks": 0.55, "truncated": 0.40})  # no hill_5% in b
    # mu's differences over ks and truncated: -0.05 and +0.05
    assert paired_syst("mu", a, b) == pytest.approx(0.05)
    alone = _record(ALPHA, BETA, {"ks": 0.5})
    assert np.isnan(paired_syst("mu", a, alone))  # one shared choice: no range
    # the same ensemble against itself: no difference, no systematic error
    for r in contrast(a, a):
        assert r.value == 0.0 and (np.isnan(r.syst) or r.syst == 0.0)
    table = contrast_table(contrast(a, b), "one", "two")
    assert "| mu | 0.500 ± 0.020 | 0.550 ± 0.020 | -0.050 ± 0.028 | ± 0.050 |" in table


def test_a_report_without_exponents_is_refused(tmp_path):
    with pytest.raises(InputError, match="no exponents to compare with"):
        check_scaling(None, "the report in x")
    with pytest.raises(InputError, match="no report there"):
        read_scaling(tmp_path)
    (tmp_path / "results.json").write_text(json.dumps({"scaling": None}))
    with pytest.raises(InputError, match="needs two sizes or more"):
        read_scaling(tmp_path)
    (tmp_path / "results.json").write_text("{not json")
    with pytest.raises(InputError, match="not a readable report"):
        read_scaling(tmp_path)


def test_a_report_without_exponents_says_why_it_compares_nothing():
    from granular.reproduce import _against_lines

    lines = _against_lines({"against": {"report": "paper", "this": "bulk", "differences": []}})
    assert lines[0] == "## Against paper" and "No comparison: this ensemble has no" in lines[2]
    a = _record(ALPHA, BETA, MU)
    rows = [d.to_dict() for d in contrast(a, a)]
    text = "\n".join(_against_lines({"against": {"report": "x/paper", "this": "bulk",
                                                 "differences": rows}}))
    assert "| exponent | bulk ± stat | paper ± stat |" in text
    assert "| alpha | 1.200 ± 0.020 | 1.200 ± 0.020 | 0.000 ± 0.028 | ± 0.000 | +0.0 |" in text
