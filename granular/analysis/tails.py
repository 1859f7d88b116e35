"""How much mu depends on the tail model: the Hill curve, a scan of cut-offs, alternative
laws, and the systematic error of mu that these choices span.

:func:`fit_tail` gives one mu: the maximum-likelihood
exponent above the cut-off that minimises the KS distance. Other defensible choices give
other values when the tail is not a pure power law; this module measures by how much
(the choices and the rule are set out in ``docs/statistics.md``):

* :func:`hill`: the Hill estimate of mu on the k largest values, for many k
  (:func:`hill_curve`); a pure power-law tail gives a plateau.
* :func:`cutoff_scan`: the ML fit at fixed cut-offs around the KS one.
* :func:`alternative_laws`: a truncated power law and a lognormal fitted above the KS
  cut-off by maximum likelihood, and the log-likelihood ratio tests of the power law
  against each (Vuong's test for the lognormal, Wilks's for the nested truncated law),
  the estimators of the ``powerlaw`` package (Alstott, Bullmore & Plenz 2014) written
  out here (``docs/statistics.md`` says why).
* :func:`tail_choices` and :func:`half_range`: mu under each choice of
  :data:`HILL_FRACTIONS`, :data:`CUTOFF_FACTORS` and the truncated law, and the
  systematic error, half the range they span.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from granular.errors import InputError

#: The Hill choices of the systematic error: the top 30 % and the top 5 % of the values.
HILL_FRACTIONS = (0.30, 0.05)
#: The cut-off choices: the KS cut-off divided and multiplied by sqrt(10).
CUTOFF_FACTORS = (10 ** -0.5, 10 ** 0.5)
#: The scan of cut-offs: x_min / x_min(KS) = 10^d for these d (one decade either way).
SCAN_DECADES = tuple(np.round(np.linspace(-1.0, 1.0, 9), 3))


def positive(x: np.ndarray) -> np.ndarray:
    """The finite values x > 0 of ``x`` (as float64): those a logarithm can take.

    Every estimator that takes logarithms uses only these;
    :func:`~granular.analysis.scaling.exclusions` counts what they leave out."""
    x = np.asarray(x, dtype=np.float64)
    return x[np.isfinite(x) & (x > 0)]


@dataclass(frozen=True)
class TailFit:
    """A power-law tail p(x) ~ x^-(1 + mu) for x >= ``xmin``: ``mu``, its ML standard
    error ``sigma`` = mu / sqrt(n_tail), ``n_tail`` values in the tail out of ``n``,
    ``ks`` the KS distance of the fit."""

    mu: float
    sigma: float
    xmin: float
    n_tail: int
    n: int
    ks: float

    def to_dict(self) -> dict[str, float]:
        """JSON-ready form."""
        return {"mu": self.mu, "sigma": self.sigma, "xmin": self.xmin, "n_tail": self.n_tail,
                "n": self.n, "ks": self.ks}


#: The fit of a tail too short to fit: every number NaN.
NAN_TAIL = TailFit(float("nan"), float("nan"), float("nan"), 0, 0, float("nan"))


def fit_tail(x: np.ndarray, *, xmin: float | None = None, min_tail: int = 10,
             max_candidates: int = 300) -> TailFit:
    """Maximum-likelihood power-law tail of the positive values of ``x``.

    For a tail x >= x_min with density mu x_min^mu x^-(1 + mu), the likelihood is
    maximal at mu = n_tail / sum_i log(x_i / x_min). Unless ``xmin`` is given, x_min
    is chosen among the data values (at most ``max_candidates`` of them, evenly
    spaced in rank, keeping at least ``min_tail`` values above) as the one whose fit
    has the smallest KS distance D = max |F_emp - (1 - (x / x_min)^-mu)| over the tail.
    NaN fields when fewer than ``min_tail`` positive values exist.
    """
    if min_tail < 2:
        raise InputError(f"min_tail must be >= 2, got {min_tail}")
    s = np.sort(positive(x))
    n = len(s)
    if n < min_tail:
        return TailFit(float("nan"), float("nan"), float("nan"), 0, n, float("nan"))
    logs = np.log(s)
    suffix = np.cumsum(logs[::-1])[::-1]  # suffix[i] = sum_{j >= i} log s_j
    if xmin is not None:
        idx = np.array([int(np.searchsorted(s, float(xmin), side="left"))])
        if n - idx[0] < 2:
            return TailFit(float("nan"), float("nan"), float(xmin), int(n - idx[0]), n,
                           float("nan"))
    else:
        last = n - min_tail
        cand = np.unique(np.searchsorted(s, s[: last + 1], side="left"))
        if len(cand) > max_candidates:
            cand = cand[np.unique(np.linspace(0, len(cand) - 1, max_candidates).astype(int))]
        idx = cand
    best: tuple[float, float, int] | None = None
    for i in idx:
        nt = n - i
        denom = suffix[i] - nt * logs[i]
        if denom <= 0:
            continue
        mu = nt / denom
        model = 1.0 - np.exp(-mu * (logs[i:] - logs[i]))
        ranks = np.arange(nt, dtype=np.float64)
        d = max(np.max(np.abs(model - (ranks + 1) / nt)), np.max(np.abs(model - ranks / nt)))
        if best is None or d < best[0]:
            best = (float(d), float(mu), int(i))
    if best is None:
        return NAN_TAIL
    d, mu, i = best
    nt = n - i
    return TailFit(mu, mu / np.sqrt(nt), float(s[i]), int(nt), int(n), d)


def hill(x: np.ndarray, k: Sequence[int] | np.ndarray) -> np.ndarray:
    """Hill estimates of mu on the k largest positive values, for each k.

    With x_(1) >= x_(2) >= ... the positive values in decreasing order,
    mu_k = k / sum_{i=1}^{k} log(x_(i) / x_(k+1)); NaN where k < 1 or k >= n.
    """
    s = np.sort(positive(x))[::-1]
    k = np.asarray(k, dtype=np.int64)
    out = np.full(len(k), np.nan)
    if len(s) < 2:
        return out
    csum = np.concatenate([[0.0], np.cumsum(np.log(s))])  # csum[k] = sum_{i<k} log s_i
    ok = (k >= 1) & (k < len(s))
    kk = k[ok]
    denom = csum[kk] - kk * np.log(s[kk])
    with np.errstate(divide="ignore", invalid="ignore"):
        out[ok] = np.where(denom > 0, kk / denom, np.nan)
    return out


#: The depths of the tail at which the report quotes the Hill estimate: top 1 ... 30 %.
HILL_QUOTED = (0.01, 0.03, 0.10, 0.30)


def hill_curve(x: np.ndarray, *, min_k: int = 10, points: int = 25) -> dict[str, Any]:
    """The Hill estimate on a logarithmic grid of k from ``min_k`` to half the values:
    {"k": ..., "mu": ..., "sigma": mu / sqrt(k)} (its asymptotic standard error), and
    "top": [fraction, k, mu] at each fraction of :data:`HILL_QUOTED` with k >= min_k."""
    n = len(positive(x))
    if n // 2 < min_k:
        return {"k": [], "mu": [], "sigma": [], "top": []}
    k = np.unique(np.geomspace(min_k, n // 2, points).astype(np.int64))
    mu = hill(x, k)
    kq = [int(round(f * n)) for f in HILL_QUOTED]
    top = [[f, kk, float(m)] for f, kk, m in zip(HILL_QUOTED, kq, hill(x, kq), strict=True)
           if kk >= min_k]
    return {"k": k.tolist(), "mu": mu.tolist(), "sigma": (mu / np.sqrt(k)).tolist(),
            "top": top}


def cutoff_scan(x: np.ndarray, xmin: float, decades: Sequence[float] = SCAN_DECADES,
                min_tail: int = 10) -> list[dict[str, float]]:
    """ML fits (:func:`fit_tail`) at x_min 10^d for each d;
    cut-offs that leave fewer than ``min_tail`` values above are left out."""
    out = []
    for d in decades:
        f = fit_tail(x, xmin=xmin * 10 ** float(d))
        if f.n_tail >= min_tail and np.isfinite(f.mu):
            out.append({"decades": float(d), **f.to_dict()})
    return out


@dataclass(frozen=True)
class AlternativeLaws:
    """The laws fitted to the tail above ``xmin`` (``n_tail`` values): the truncated
    power law p ~ x^-(1 + mu) exp(-lambda x) (``truncated_mu``, ``truncated_lambda``)
    and the lognormal (``lognormal_mu``, ``lognormal_sigma`` of log x). ``r_*`` are the
    log-likelihood ratios power law / alternative, normalised by their standard
    deviation (sqrt(n) times that of the pointwise ratios): negative when the
    alternative fits better; ``p_*`` the probability of so large a ratio by chance."""

    xmin: float
    n_tail: int
    truncated_mu: float
    truncated_lambda: float
    r_truncated: float
    p_truncated: float
    lognormal_mu: float
    lognormal_sigma: float
    r_lognormal: float
    p_lognormal: float

    def to_dict(self) -> dict[str, float]:
        """JSON-ready form."""
        return {k: float(v) for k, v in asdict(self).items()}


def _log_norm_truncated(mu: float, lam: float, xmin: float) -> float:
    """log Z, Z = int_{x_min}^inf x^-(1 + mu) exp(-lam x) dx
    = x_min^-mu int_0^inf exp(-mu u - lam x_min e^u) du (x = x_min e^u), by quadrature up to
    the u where the integrand has fallen below e^-60."""
    from scipy.integrate import quad

    c = lam * xmin
    top = max(np.log(60.0 / c), 1.0) if c > 0 else 60.0 / mu
    top = min(top, 60.0 / mu)
    val = quad(lambda u: np.exp(-mu * u - c * np.exp(u)), 0.0, top, limit=200)[0]
    return float(-mu * np.log(xmin) + np.log(val))


def loglik_power_law(tail: np.ndarray, xmin: float, mu: float) -> np.ndarray:
    """log p(x_i) of the power law p(x) = mu x_min^mu x^-(1 + mu), x >= x_min."""
    return np.log(mu) + mu * np.log(xmin) - (1.0 + mu) * np.log(tail)


def fit_truncated(tail: np.ndarray, xmin: float, mu0: float) -> tuple[float, float, np.ndarray]:
    """(mu, lambda, log p(x_i)): maximum likelihood of the truncated power law
    p(x) = x^-(1 + mu) exp(-lambda x) / Z(mu, lambda) on x >= x_min
    (:func:`_log_norm_truncated`), by Nelder-Mead over (mu, log lambda) from (mu0, log of
    0.1 / max x); lambda = 0 (the power law at mu0) when nothing better is found."""
    from scipy.optimize import minimize

    lx, sx, n = np.log(tail), float(np.sum(tail)), len(tail)

    def nll(p: np.ndarray) -> float:
        mu, lam = float(p[0]), float(np.exp(p[1]))
        return float((1.0 + mu) * lx.sum() + lam * sx + n * _log_norm_truncated(mu, lam, xmin))

    pl = loglik_power_law(tail, xmin, mu0)
    start = np.array([mu0, np.log(0.1 / tail.max())])
    res = minimize(nll, start, method="Nelder-Mead", bounds=[(1e-3, 20.0), (-60.0, 20.0)],
                   options={"xatol": 1e-6, "fatol": 1e-6, "maxiter": 2000})
    if not res.success or res.fun >= -pl.sum():
        return float(mu0), 0.0, pl
    mu, lam = float(res.x[0]), float(np.exp(res.x[1]))
    return mu, lam, -(1.0 + mu) * lx - lam * tail - _log_norm_truncated(mu, lam, xmin)


def fit_lognormal(tail: np.ndarray, xmin: float) -> tuple[float, float, np.ndarray]:
    """(m, s, log p(x_i)): maximum likelihood of the lognormal of log-mean m and log-width s
    conditioned on x >= x_min, p(x) = phi((log x - m) / s) / (s x P(log x > log x_min)),
    by Nelder-Mead over (m, log s) from the mean and spread of log x."""
    from scipy.optimize import minimize
    from scipy.stats import norm

    lx, lmin = np.log(tail), float(np.log(xmin))

    def ll(p: np.ndarray) -> np.ndarray:
        m, s = float(p[0]), float(np.exp(p[1]))
        return norm.logpdf((lx - m) / s) - np.log(s) - lx - norm.logsf((lmin - m) / s)

    start = np.array([lx.mean(), np.log(max(lx.std(), 1e-3))])
    res = minimize(lambda p: -float(ll(p).sum()), start, method="Nelder-Mead",
                   options={"xatol": 1e-6, "fatol": 1e-6, "maxiter": 4000})
    return float(res.x[0]), float(np.exp(res.x[1])), ll(res.x)


def likelihood_ratio(ll1: np.ndarray, ll2: np.ndarray, nested: bool) -> tuple[float, float]:
    """(R, p) of two fits' pointwise log-likelihoods: R = sum(ll1 - ll2) / (sqrt(n) sd),
    sd the standard deviation of the pointwise differences (R < 0 favours the second);
    p = erfc(|R| / sqrt(2)) (Vuong), or for nested laws P(chi2_1 > 2 |sum(ll1 - ll2)|)
    (Wilks)."""
    from scipy.special import erfc
    from scipy.stats import chi2

    d = ll1 - ll2
    sd = float(np.std(d))
    raw = float(d.sum())
    r = raw / (np.sqrt(len(d)) * sd) if sd > 0 else 0.0
    p = float(chi2.sf(2 * abs(raw), 1)) if nested else float(erfc(abs(r) / np.sqrt(2)))
    return float(r), p


def alternative_laws(x: np.ndarray, xmin: float) -> AlternativeLaws:
    """Fit the truncated power law (:func:`fit_truncated`) and the lognormal
    (:func:`fit_lognormal`) above ``xmin`` and compare each with the power law by
    :func:`likelihood_ratio`: Wilks's test for the truncated law, which contains the power
    law (lambda = 0), Vuong's for the lognormal, which does not."""
    x = positive(x)
    tail = x[x >= xmin]
    if len(tail) < 10:
        raise InputError(f"alternative_laws needs 10 values above x_min = {xmin:g}, "
                         f"got {len(tail)}")
    mu_pl = float(len(tail) / np.sum(np.log(tail / xmin)))
    pl = loglik_power_law(tail, xmin, mu_pl)
    mu_t, lam, ll_t = fit_truncated(tail, xmin, mu_pl)
    m, s, ll_l = fit_lognormal(tail, xmin)
    r_t, p_t = likelihood_ratio(pl, ll_t, nested=True)
    r_l, p_l = likelihood_ratio(pl, ll_l, nested=False)
    return AlternativeLaws(float(xmin), int(len(tail)), mu_t, lam, r_t, p_t, m, s, r_l, p_l)


def tail_choices(x: np.ndarray, xmin: float, mu_ks: float, truncated_mu: float, *,
                 min_tail: int = 10) -> dict[str, float]:
    """mu under each tail choice of the systematic error: ``ks`` (the KS cut-off),
    ``xmin/sqrt10`` and ``xmin*sqrt10`` (ML at the KS cut-off moved by
    :data:`CUTOFF_FACTORS`), ``hill_30%`` and ``hill_5%`` (:data:`HILL_FRACTIONS`), and
    ``truncated`` (the truncated power law's exponent). A choice that leaves fewer than
    ``min_tail`` values in the tail is left out."""
    out = {"ks": float(mu_ks)}
    for f, name in zip(CUTOFF_FACTORS, ("xmin/sqrt10", "xmin*sqrt10"), strict=True):
        t = fit_tail(x, xmin=xmin * f)
        if t.n_tail >= min_tail and np.isfinite(t.mu):
            out[name] = t.mu
    n = len(positive(x))
    for frac in HILL_FRACTIONS:
        k = int(round(frac * n))
        if k >= min_tail:
            out[f"hill_{100 * frac:.0f}%"] = float(hill(x, [k])[0])
    if np.isfinite(truncated_mu):
        out["truncated"] = float(truncated_mu)
    return {k: v for k, v in out.items() if np.isfinite(v)}


def half_range(values: Mapping[str, float] | Sequence[float]) -> float:
    """(max - min) / 2 of the finite values: the systematic error that a set of equally
    defensible choices spans (NaN with fewer than two)."""
    v = np.asarray(list(values.values()) if isinstance(values, Mapping) else values,
                   dtype=np.float64)
    v = v[np.isfinite(v)]
    return float((v.max() - v.min()) / 2) if len(v) >= 2 else float("nan")


def weighted_slope(x: Sequence[float], y: Sequence[float],
                   sigma: Sequence[float]) -> tuple[float, float]:
    """(slope, its standard error) of the weighted least-squares line y = a + b x,
    weights 1 / sigma^2: b = S_w,xy / S_w,xx about the weighted means, error
    1 / sqrt(S_w,xx). NaN with fewer than two finite points."""
    x, y, s = (np.asarray(v, dtype=np.float64) for v in (x, y, sigma))
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(s) & (s > 0)
    if ok.sum() < 2:
        return float("nan"), float("nan")
    w = 1.0 / s[ok] ** 2
    xm = np.sum(w * x[ok]) / w.sum()
    ym = np.sum(w * y[ok]) / w.sum()
    sxx = np.sum(w * (x[ok] - xm) ** 2)
    return float(np.sum(w * (x[ok] - xm) * (y[ok] - ym)) / sxx), float(1.0 / np.sqrt(sxx))


@dataclass
class TailModel:
    """What the tail model does to mu: ``choices`` (name -> mu, :func:`tail_choices`),
    ``syst`` their half range, the ``hill`` curve, the cut-off ``scan``, the
    ``alternatives`` (None when the tail is too short) and the drift of the per-size
    fits, d mu / d log N (``drift``, ``drift_sigma``, from their ML errors)."""

    choices: dict[str, float]
    syst: float
    hill: dict[str, Any]
    scan: list[dict[str, float]]
    alternatives: AlternativeLaws | None
    drift: float = float("nan")
    drift_sigma: float = float("nan")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"choices": self.choices, "syst": self.syst, "hill": self.hill,
                "scan": self.scan, "drift": self.drift, "drift_sigma": self.drift_sigma,
                "alternatives": None if self.alternatives is None
                else self.alternatives.to_dict()}


def tail_model(x: np.ndarray, xmin: float, mu_ks: float, *, min_tail: int = 10,
               by_size: Mapping[int, tuple[float, float]] | None = None) -> TailModel:
    """The :class:`TailModel` of the values ``x`` around their KS fit (``xmin``,
    ``mu_ks``); ``by_size`` maps N to the (mu, sigma) of each size's own fit, for the
    drift."""
    alt = None
    if np.isfinite(xmin) and np.sum(positive(x) >= xmin) >= max(min_tail, 10):
        alt = alternative_laws(x, xmin)
    choices = tail_choices(x, xmin, mu_ks, alt.truncated_mu if alt else float("nan"),
                           min_tail=min_tail) if np.isfinite(mu_ks) else {}
    drift = (float("nan"), float("nan"))
    if by_size:
        ns = sorted(by_size)
        drift = weighted_slope(np.log(ns), [by_size[n][0] for n in ns],
                               [by_size[n][1] for n in ns])
    return TailModel(choices, half_range(choices), hill_curve(x, min_k=min_tail),
                     cutoff_scan(x, xmin, min_tail=min_tail) if np.isfinite(xmin) else [],
                     alt, *drift)
