"""Scaling estimators recover known exponents from synthetic ensembles, with honest errors."""

import numpy as np
import pytest

from granular.analysis.increments import SampleIncrements
from granular.analysis.scaling import (
    block_sum_slope,
    collapse_exponent,
    fit_tail,
    local_growth,
    log_binned_pdf,
    scaling_analysis,
    size_exponent,
)
from granular.errors import InputError

ALPHA, MU = 1.16, 0.46
SIZES = (64, 144, 256, 576, 1024)


def pareto(mu, n, rng, xmin=1.0):
    """Exact power law p(x) = mu xmin^mu x^-(1 + mu), x >= xmin."""
    return xmin * rng.random(n) ** (-1.0 / mu)


def ensemble(samples_per_size, *, beta=ALPHA / MU, events=30, seed=0):
    """Samples whose dq N^alpha and deps22 N^beta have size-independent laws."""
    rng = np.random.default_rng(seed)
    out = []
    for n in SIZES:
        for k in range(samples_per_size):
            dq = rng.exponential(0.02 * (n / 64) ** -ALPHA, events)
            de = pareto(MU, events, rng, 1e-4 * (n / 64) ** -beta)
            out.append(SampleIncrements(n, "synthetic", k,
                                        {"q": np.cumsum(dq), "dq": dq, "deps22": de}))
    return out


def test_tail_fit_finds_mu_and_the_cutoff_above_a_body():
    rng = np.random.default_rng(1)
    x = np.concatenate([pareto(MU, 1500, rng), rng.uniform(0.05, 0.6, 1000)])
    fit = fit_tail(x)
    assert abs(fit.mu - MU) < 2 * fit.sigma
    assert 0.6 <= fit.xmin < 1.5 and fit.n_tail >= 1400   # the body is cut off
    # a cut-off forced into the body biases mu low: the KS choice matters
    assert fit_tail(x, xmin=0.05).mu < MU - 5 * fit.sigma


def test_tail_error_bars_cover_the_truth():
    rng = np.random.default_rng(2)
    fits = [fit_tail(pareto(MU, 400, rng)) for _ in range(200)]
    z = np.array([(f.mu - MU) / f.sigma for f in fits])
    assert 0.52 < np.mean(np.abs(z) < 1) < 0.8   # nominal 0.68; the KS cut-off costs a little
    assert np.mean(np.abs(z) < 2) > 0.88


def test_exact_scaling_is_recovered_exactly():
    base = np.random.default_rng(3).exponential(size=200)
    groups = {n: base * n ** -1.7 for n in SIZES}
    assert size_exponent(groups, "mean") == pytest.approx(1.7, abs=1e-12)
    assert size_exponent(groups, "median") == pytest.approx(1.7, abs=1e-12)
    assert collapse_exponent(groups) == pytest.approx(1.7, abs=1e-12)
    assert np.isnan(size_exponent({64: base}))
    with pytest.raises(InputError, match="stat"):
        size_exponent(groups, "mode")


def test_scaling_analysis_recovers_alpha_beta_mu_within_its_error_bars():
    res = scaling_analysis(ensemble(10), n_boot=150, seed=0)
    for name, true in (("alpha", ALPHA), ("beta", ALPHA / MU), ("mu", MU),
                       ("beta_mu", ALPHA), ("alpha_collapse", ALPHA),
                       ("beta_collapse", ALPHA / MU)):
        e = getattr(res, name)
        assert e.sigma > 0 and abs(e.value - true) < 2.5 * e.sigma, (name, e)
    assert abs(res.z_alpha_beta_mu) < 2.5
    # generalised CLT: sums of n increments grow as n^(1/mu)
    assert abs(res.gclt_slope.value - 1 / MU) < 3 * res.gclt_slope.sigma
    assert res.sizes[64] == {"samples": 10, "events": 300}


def test_alpha_equals_beta_mu_is_rejected_when_false():
    res = scaling_analysis(ensemble(10, beta=1.5), n_boot=100, seed=0)
    assert abs(res.beta.value - 1.5) < 2.5 * res.beta.sigma
    assert res.z_alpha_beta_mu > 4


def test_error_bars_shrink_with_more_samples():
    few = scaling_analysis(ensemble(5, seed=4), n_boot=100, seed=1)
    many = scaling_analysis(ensemble(40, seed=5), n_boot=100, seed=1)
    for name in ("alpha", "beta", "mu"):
        ratio = getattr(few, name).sigma / getattr(many, name).sigma
        assert ratio > 1.8, (name, ratio)   # sqrt(40 / 5) = 2.8 expected


def test_block_sums_of_a_finite_mean_law_grow_linearly():
    rng = np.random.default_rng(6)
    slope, ns, med = block_sum_slope([rng.exponential(size=2000) for _ in range(4)])
    assert slope == pytest.approx(1.0, abs=0.05) and ns[0] == 1 and len(ns) == len(med)


def test_log_binned_pdf_is_a_normalised_density():
    rng = np.random.default_rng(7)
    x = rng.exponential(size=20000)
    pdf = log_binned_pdf(np.concatenate([x, [-1.0, 0.0, np.nan]]), bins_per_decade=5)
    assert pdf.n == 20000 and pdf.counts.sum() == 20000
    assert np.sum(pdf.density * np.diff(pdf.edges)) == pytest.approx(1.0)
    # the bin average of exp(-x) over a well-filled bin
    b = np.flatnonzero((pdf.edges[:-1] > 0.3) & (pdf.edges[1:] < 2.0))
    exact = (np.exp(-pdf.edges[b]) - np.exp(-pdf.edges[b + 1])) / np.diff(pdf.edges)[b]
    assert np.allclose(pdf.density[b], exact, rtol=0.08)


def test_one_size_gives_the_tail_exponent_only():
    one = [s for s in ensemble(2) if s.n == 64]
    res = scaling_analysis(one, n_boot=20)
    assert np.isnan(res.alpha.value) and np.isnan(res.beta.value)
    assert np.isnan(res.beta_mu.value) and np.isnan(res.alpha_collapse.value)
    # the tail exponent is scale-free, so it is the fit of that size's own increments
    assert res.mu.value == res.mu_by_size[64].mu and np.isfinite(res.mu.value)
    assert res.mu.sigma > 0 and np.isfinite(res.gclt_slope.value)
    with pytest.raises(InputError, match="at least one system size"):
        scaling_analysis([])


def loaded(samples_per_size, *, beta, q_max=1.0, seed=0):
    """Samples loaded to a fixed q_max (so larger N have more events, as in a real run),
    whose dq N^alpha and deps22 N^beta have size-independent laws."""
    rng = np.random.default_rng(seed)
    out = []
    for n in SIZES:
        mean = 0.02 * (n / 64) ** -ALPHA
        for k in range(samples_per_size):
            dq = rng.exponential(mean, int(2 * q_max / mean) + 50)
            q = np.cumsum(dq)
            dq, q = dq[q <= q_max], q[q <= q_max]
            de = pareto(MU, len(dq), rng, 1e-4 * (n / 64) ** -beta)
            out.append(SampleIncrements(n, "synthetic", k, {"q": q, "dq": dq, "deps22": de,
                                                            "c": np.ones(len(dq))}))
    return out


def test_window_strain_grows_as_the_levy_argument_says():
    """Windows of fixed Delta q hold M ~ N^alpha events: their median strain grows as
    N^(alpha/mu - beta), N-independent exactly when alpha = beta mu."""
    runs = {beta: scaling_analysis(loaded(6, beta=beta), n_boot=60, seed=0, window_dq=0.2)
            for beta in (ALPHA / MU, 1.5)}
    for beta, res in runs.items():
        g = res.window_growth
        assert g.sigma > 0 and abs(g.value - (ALPHA / MU - beta)) < 2.5 * g.sigma, (beta, g)
        levy = res.levy_window_growth
        assert abs(levy.value - (ALPHA / MU - beta)) < 2.5 * levy.sigma, (beta, levy)
        assert res.to_dict()["window_dq"] == 0.2
    # the same draws with another beta: every window strain scales by (N/64)^-(beta' - beta)
    shift = runs[1.5].window_growth.value - runs[ALPHA / MU].window_growth.value
    assert shift == pytest.approx(ALPHA / MU - 1.5, abs=1e-9)
    assert scaling_analysis(loaded(2, beta=1.5), n_boot=0).window_growth is None
    with pytest.raises(InputError, match="window_dq"):
        scaling_analysis(loaded(2, beta=1.5), n_boot=0, window_dq=0.0)


def test_the_direct_rate_test_measures_alpha_minus_beta_mu():
    """Events per unit q above a fixed X grow as N^(alpha - beta mu): 0 when alpha = beta mu,
    alpha - 1.5 mu with beta = 1.5; the systematic errors cover the true exponents."""
    for beta in (ALPHA / MU, 1.5):
        res = scaling_analysis(loaded(6, beta=beta), n_boot=60, seed=0, n_ref=64)
        r = res.rates
        assert 3 <= len(r.thresholds) <= 5 and min(min(c) for c in r.counts.values()) >= 50
        assert np.all(np.diff(np.log10(r.thresholds)) >= 0.5 - 1e-9)   # two a decade at most
        for g in (*r.growth, r.combined):
            assert g.sigma > 0 and abs(g.value - (ALPHA - beta * MU)) < 2.5 * g.sigma, (beta, g)
        # each rate is its count over the load the samples covered (to their last event
        # here, as they have no step rows)
        samples = loaded(6, beta=beta)
        assert r.q[64] == pytest.approx(sum(s.q[-1] for s in samples if s.n == 64))
        assert r.rates[64][0] == pytest.approx(r.counts[64][0] / r.q[64])
        for name, true in (("alpha", ALPHA), ("beta", beta), ("mu", MU)):
            e = getattr(res, name)
            assert np.isfinite(e.syst) and abs(e.value - true) < 2.5 * np.hypot(e.sigma, e.syst)
        d = res.alpha_minus_beta_mu
        assert abs(d.value - (ALPHA - beta * MU)) < 2.5 * np.hypot(d.sigma, d.syst)
        assert res.to_dict()["rates"]["thresholds"] == r.thresholds
        # between neighbouring sizes too, within the errors of the whole fit
        local = r.to_dict()["local"]
        assert list(local) == ["64-144", "144-256", "256-576", "576-1024"]
        assert abs(np.nanmean(np.concatenate(list(local.values())))
                   - (ALPHA - beta * MU)) < 2.5 * r.combined.sigma
    # the local exponent is exact on exact power laws, and NaN where a rate is 0
    local = local_growth({64: [1.0, 2.0], 256: [4.0, 0.0]})
    assert local["64-256"][0] == pytest.approx(1.0, abs=1e-12) and np.isnan(local["64-256"][1])
    # thresholds given: used as they are
    fixed = scaling_analysis(loaded(3, beta=1.5), n_boot=0, n_ref=64, thresholds=[1e-5, 1e-4])
    assert fixed.rates.thresholds == [1e-5, 1e-4]
    with pytest.raises(InputError, match="thresholds"):
        scaling_analysis(loaded(2, beta=1.5), n_boot=0, thresholds=[0.0])


def test_every_left_out_event_is_counted():
    samples = ensemble(3)
    s = samples[0]
    s.columns["deps22"][:4] = [-1e-6, 0.0, np.nan, 1e-5]
    s.columns["dq"][5] = 0.0
    res = scaling_analysis(samples, n_boot=0)
    assert res.excluded[64] == {"events": 90, "dq_zero": 1, "deps22_nonpositive": 2,
                                "nonfinite": 1}
    assert res.excluded[144]["deps22_nonpositive"] == 0
    # a zero-width interval counts in the mean width, which sets alpha
    groups = {64: np.array([0.0, 2.0]), 128: np.array([1.0])}
    assert size_exponent(groups, "mean") == pytest.approx(0.0, abs=1e-12)
