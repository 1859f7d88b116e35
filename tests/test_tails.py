"""The tail model's systematic error: synthetic tails of known law (a pure power law, a
truncated one, a lognormal) are recognised, and the spread of tail choices covers the truth."""

import numpy as np
import pytest

from granular.analysis.scaling import fit_tail
from granular.analysis.tails import (
    alternative_laws,
    half_range,
    hill,
    hill_curve,
    tail_model,
    weighted_slope,
)
from granular.errors import InputError

MU = 0.46


def pareto(mu, n, rng, xmin=1.0):
    """Exact power law p(x) = mu xmin^mu x^-(1 + mu), x >= xmin."""
    return xmin * rng.random(n) ** (-1.0 / mu)


def truncated(mu, lam, n, rng):
    """p(x) ~ x^-(1 + mu) exp(-lam x), x >= 1: power-law draws kept with prob exp(-lam (x-1))."""
    out = []
    while sum(len(o) for o in out) < n:
        x = pareto(mu, 4 * n, rng)
        out.append(x[rng.random(len(x)) < np.exp(-lam * (x - 1.0))])
    return np.concatenate(out)[:n]


def model_of(x):
    fit = fit_tail(x)
    return fit, tail_model(x, fit.xmin, fit.mu)


def covers(model, fit, truth):
    """The truth lies within the tail choices' range, widened by two statistical errors."""
    v = list(model.choices.values())
    return min(v) - 2 * fit.sigma <= truth <= max(v) + 2 * fit.sigma


def test_hill_is_exact_on_a_geometric_sample_and_flat_on_a_power_law():
    # x_(i) = e^(c (n - i)) for i = 1..n: log(x_(i) / x_(k+1)) = c (k + 1 - i), mean c (k+1)/2
    c, n = 0.1, 50
    x = np.exp(c * np.arange(n))
    k = np.array([1, 5, 20])
    assert hill(x, k) == pytest.approx(2 / (c * (k + 1)), rel=1e-12)
    assert np.isnan(hill(x, [0, n])).all()
    rng = np.random.default_rng(10)
    curve = hill_curve(pareto(MU, 20000, rng))
    mu, k = np.array(curve["mu"]), np.array(curve["k"])
    deep = k >= 300   # a plateau at the truth, within 3 asymptotic errors mu / sqrt(k)
    assert np.all(np.abs(mu[deep] - MU) < 3 * MU / np.sqrt(k[deep]))
    assert [row[0] for row in curve["top"]] == [0.01, 0.03, 0.1, 0.3]


def test_a_pure_power_law_passes_and_its_systematic_error_is_small():
    rng = np.random.default_rng(11)
    x = np.concatenate([pareto(MU, 5000, rng), rng.uniform(0.05, 0.6, 2000)])
    fit, m = model_of(x)
    assert abs(fit.mu - MU) < 2.5 * fit.sigma and covers(m, fit, MU)
    assert set(m.choices) == {"ks", "xmin/sqrt10", "xmin*sqrt10", "hill_30%", "hill_5%",
                              "truncated"}
    a = m.alternatives
    assert a.p_truncated > 0.01 and a.p_lognormal > 0.01 or a.r_lognormal > 0
    assert abs(a.truncated_mu - MU) < 3 * fit.sigma and a.truncated_lambda < 1e-2
    # the pure tail's choices agree to a few statistical errors; the body is out of them
    # except through the lowered cut-off, which reaches into it
    assert m.syst < 0.25 * MU


def test_a_truncated_power_law_is_detected_and_the_spread_covers_its_exponent():
    rng = np.random.default_rng(12)
    x = truncated(MU, 0.01, 20000, rng)
    fit, m = model_of(x)
    a = m.alternatives
    assert a.r_truncated < 0 and a.p_truncated < 1e-3      # the cut-off is seen
    assert abs(a.truncated_mu - MU) < 0.1 and a.truncated_lambda == pytest.approx(0.01, rel=0.5)
    assert covers(m, fit, MU) and m.syst > 2 * fit.sigma   # the choices disagree
    # the Hill estimate climbs into the cut-off: no plateau
    top = {row[0]: row[2] for row in m.hill["top"]}
    assert top[0.01] > top[0.3] + 0.3


def test_a_lognormal_tail_is_told_from_a_power_law():
    rng = np.random.default_rng(13)
    mu_ln, sigma_ln = 0.0, 2.0
    x = rng.lognormal(mu_ln, sigma_ln, 20000)
    # above its median the lognormal is told apart, and its parameters recovered
    a = alternative_laws(x, np.exp(mu_ln))
    assert a.n_tail == pytest.approx(10000, rel=0.03)
    assert a.r_lognormal < -3 and a.p_lognormal < 1e-3
    assert a.lognormal_mu == pytest.approx(mu_ln, abs=0.15)
    assert a.lognormal_sigma == pytest.approx(sigma_ln, rel=0.05)
    # the local exponent of a lognormal, (log x - mu_ln) / sigma_ln^2, grows along the
    # tail: the KS cut-off finds a stretch that looks straight, but the other tail choices
    # disagree with it, and the systematic error says so
    fit, m = model_of(x)
    assert m.syst > 3 * fit.sigma
    top = {row[0]: row[2] for row in m.hill["top"]}
    assert top[0.01] > top[0.3] + 5 * top[0.01] / np.sqrt(200)


def test_half_range_drift_and_bad_input():
    assert half_range({"a": 0.4, "b": 0.5, "c": np.nan}) == pytest.approx(0.05)
    assert np.isnan(half_range([0.4]))
    ns = np.log([1024, 1936, 3025, 4900])
    slope, err = weighted_slope(ns, 0.5 - 0.02 * ns, [0.01] * 4)
    assert slope == pytest.approx(-0.02, abs=1e-12)
    assert err == pytest.approx(0.01 / np.sqrt(np.sum((ns - ns.mean()) ** 2)), rel=1e-9)
    with pytest.raises(InputError, match="10 values above"):
        alternative_laws(np.arange(1.0, 6.0), 1.0)
