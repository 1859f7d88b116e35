"""Finite-size scaling of the increments: alpha, beta, mu with bootstrap error bars.

The estimators (each is written out with its assumptions in ``docs/statistics.md``):

* :func:`log_binned_pdf`: histogram of the positive values on logarithmic bins,
  normalised as a density over the positive values.
* :func:`size_exponent`: if x N^e has an N-independent law, every scale statistic of x
  (mean, median) goes as N^-e; e = -slope of the least-squares line of log stat(x)
  against log N. alpha uses the mean of dq (exponential tail: finite mean); beta the
  median of the positive d eps22 (the tail has no finite mean when mu < 1).
* :func:`collapse_exponent`: the exponent that best collapses the rescaled laws,
  by least squares on the quantiles of log x (probabilities 0.1 ... 0.9): the shift
  e log N that makes the quantile curves of all sizes coincide. Closed form.
  :func:`collapse_distance` scores a collapse by the mean two-sample
  Kolmogorov-Smirnov distance between sizes.
* :func:`fit_tail`: maximum-likelihood exponent of a power-law tail
  p(x) ~ x^-(1 + mu), x >= x_min (mu = n_tail / sum log(x / x_min), standard error
  mu / sqrt(n_tail)), with x_min the candidate that minimises the KS distance between
  the tail and the fitted law (Clauset, Shalizi & Newman 2009).
* :func:`block_sum_slope`: the generalised central limit theorem check. Sums of n
  successive increments with a tail of index mu < 1 grow as n^(1/mu); the slope of
  log median(sum) against log n estimates 1/mu without any tail fit.
* :func:`rate_growth`: the direct test of alpha = beta mu. The number of events per unit
  q with d eps22 above a fixed X grows as N^(alpha - beta mu); its exponent needs
  neither beta nor mu.
* :func:`scaling_analysis`: all of these over an ensemble, with error bars from a
  bootstrap over samples (each size's samples drawn with replacement, every estimate
  recomputed on each replicate), and the test of alpha = beta mu on the replicates of
  the difference. Systematic errors come from the spread of defensible choices
  (:func:`exponent_choices`, :mod:`granular.analysis.tails`). Given a window width
  Delta q, also the growth with N of the median strain of fixed-Delta-q windows,
  beside the Lévy prediction alpha/mu - beta.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from granular.analysis.fixed import windows
from granular.analysis.increments import SampleIncrements
from granular.analysis.tails import (
    NAN_TAIL,
    TailFit,
    TailModel,
    fit_tail,
    half_range,
    positive,
    tail_model,
)
from granular.errors import InputError

#: The paper's values (Combe & Roux 2000): name -> (value, error bar).
PAPER: dict[str, tuple[float, float]] = {
    "alpha": (1.16, 0.04),
    "beta": (2.18, 0.12),
    "mu": (0.46, 0.03),
    "beta_mu": (2.18 * 0.46, float(np.hypot(0.12 * 0.46, 2.18 * 0.03))),
}


@dataclass(frozen=True)
class Estimate:
    """A value with its bootstrap standard error ``sigma`` and 16-84 % interval."""

    value: float
    sigma: float = float("nan")
    lo: float = float("nan")
    hi: float = float("nan")
    n_boot: int = 0
    #: The systematic error from the spread of equally defensible choices (NaN: none
    #: estimated); ``sigma`` is the statistical one.
    syst: float = float("nan")

    def to_dict(self) -> dict[str, float]:
        """JSON-ready form."""
        return {"value": self.value, "sigma": self.sigma, "lo": self.lo, "hi": self.hi,
                "n_boot": self.n_boot, "syst": self.syst}

    def __format__(self, spec: str) -> str:
        spec = spec or ".3f"
        out = f"{self.value:{spec}} +- {self.sigma:{spec}}"
        return out + (f" (stat) +- {self.syst:{spec}} (syst)" if np.isfinite(self.syst)
                      else "")


def plus_minus(value: float, sigma: float) -> str:
    """``value ± sigma`` to three decimals; the value alone where sigma is not finite,
    "n/a" where the value is not."""
    if not np.isfinite(value):
        return "n/a"
    return f"{value:.3f} ± {sigma:.3f}" if np.isfinite(sigma) else f"{value:.3f}"


def syst_text(syst: float) -> str:
    """``± syst`` to three decimals, "n/a" where it was not estimated."""
    return f"± {syst:.3f}" if np.isfinite(syst) else "n/a"


def z_scores(e: Estimate) -> tuple[float, float]:
    """(value / sigma, value / sqrt(sigma^2 + syst^2)): the distance of an estimate from 0
    in statistical errors, and in both errors (syst taken as 0 where not estimated)."""
    tot = float(np.hypot(e.sigma, e.syst if np.isfinite(e.syst) else 0.0))
    return (float(e.value / e.sigma) if e.sigma > 0 else float("nan"),
            float(e.value / tot) if tot > 0 else float("nan"))


@dataclass(frozen=True)
class BinnedPDF:
    """A log-binned density: ``edges`` (m + 1), ``centers`` (geometric), ``density``,
    ``counts`` (m), ``n`` the number of positive values it normalises over."""

    edges: np.ndarray
    centers: np.ndarray
    density: np.ndarray
    counts: np.ndarray
    n: int


def log_binned_pdf(x: np.ndarray, bins_per_decade: int = 5) -> BinnedPDF:
    """Density of the positive finite values of ``x`` on logarithmic bins.

    density_b = counts_b / (n (e_{b+1} - e_b)), so that sum density * width = 1 over
    the positive values; bins are aligned on powers of 10^(1/bins_per_decade).
    """
    if bins_per_decade < 1:
        raise InputError(f"bins_per_decade must be >= 1, got {bins_per_decade}")
    x = positive(x)
    if not len(x):
        e = np.zeros(0)
        return BinnedPDF(e, e, e, np.zeros(0, dtype=np.int64), 0)
    lo = np.floor(np.log10(x.min()) * bins_per_decade)
    hi = np.ceil(np.log10(x.max()) * bins_per_decade)
    hi = max(hi, lo + 1)
    edges = 10.0 ** (np.arange(lo, hi + 1) / bins_per_decade)
    counts, _ = np.histogram(x, edges)
    density = counts / (len(x) * np.diff(edges))
    return BinnedPDF(edges, np.sqrt(edges[:-1] * edges[1:]), density, counts, int(len(x)))


def nonnegative(x: np.ndarray) -> np.ndarray:
    """The finite values x >= 0 of ``x``: those a mean of widths takes (a zero-width
    stability interval is one)."""
    x = np.asarray(x, dtype=np.float64)
    return x[np.isfinite(x) & (x >= 0)]


def size_exponent(groups: Mapping[int, np.ndarray], stat: str = "mean") -> float:
    """e such that stat(x) ~ N^-e: minus the least-squares slope of log stat against log N.

    ``groups`` maps N to the pooled values of that size; ``stat`` is ``mean`` (over
    the finite values >= 0), ``median`` or ``geomean`` (over the positive ones). NaN
    with fewer than two usable sizes.
    """
    fn = {"mean": np.mean, "median": np.median,
          "geomean": lambda v: np.exp(np.mean(np.log(v)))}.get(stat)
    if fn is None:
        raise InputError(f"stat must be mean, median or geomean, got {stat!r}")
    ln, ls = [], []
    keep = nonnegative if stat == "mean" else positive
    for n, x in sorted(groups.items()):
        x = keep(x)
        if len(x) and fn(x) > 0:
            ln.append(np.log(n))
            ls.append(np.log(fn(x)))
    if len(ln) < 2:
        return float("nan")
    return float(-np.polyfit(ln, ls, 1)[0])


def collapse_exponent(groups: Mapping[int, np.ndarray],
                      probs: Sequence[float] = tuple(np.linspace(0.1, 0.9, 9))) -> float:
    """The e that best superposes the laws of x N^e (least squares on log-quantiles).

    With Q_N(p) the p-quantile of log x at size N, the model Q_N(p) = a(p) - e log N
    gives e = -sum_{p,N} (Q_N(p) - mean_N Q(p)) (log N - mean log N) /
    (len(probs) sum_N (log N - mean log N)^2). NaN with fewer than two usable sizes.
    """
    ln, qs = [], []
    for n, x in sorted(groups.items()):
        x = positive(x)
        if len(x):
            ln.append(np.log(n))
            qs.append(np.quantile(np.log(x), probs))
    if len(ln) < 2:
        return float("nan")
    lnv = np.asarray(ln) - np.mean(ln)
    q = np.asarray(qs)
    q = q - q.mean(axis=0)
    return float(-(lnv @ q).sum() / (q.shape[1] * (lnv @ lnv)))


def collapse_distance(groups: Mapping[int, np.ndarray], exponent: float) -> float:
    """Mean two-sample KS statistic between every pair of sizes of log x + e log N.

    0 for a perfect collapse; a shift of e does not change the within-size laws, so
    the minimum over e measures how well the shapes agree.
    """
    from scipy.stats import ks_2samp

    items = [(np.log(positive(x)) + exponent * np.log(n)) for n, x in sorted(groups.items())
             if len(positive(x))]
    d = [ks_2samp(items[i], items[j]).statistic for i in range(len(items))
         for j in range(i + 1, len(items))]
    return float(np.mean(d)) if d else float("nan")


def block_sum_slope(arrays: Sequence[np.ndarray], ns: Sequence[int] | None = None,
                    min_blocks: int = 8) -> tuple[float, np.ndarray, np.ndarray]:
    """(slope, ns, medians): log median of sums of n successive values against log n.

    Blocks are non-overlapping runs of n consecutive values inside one array (one
    sample); ``ns`` defaults to 1, 2, 4, ... while at least ``min_blocks`` blocks exist.
    For i.i.d. values with a tail of index mu < 1 the slope tends to 1/mu (generalised
    CLT); with a finite mean it tends to 1. NaN slope with fewer than two usable n.
    """
    arrays = [np.asarray(a, dtype=np.float64) for a in arrays]
    if ns is None:
        ns, n = [], 1
        while sum(len(a) // n for a in arrays) >= min_blocks:
            ns.append(n)
            n *= 2
    used, med = [], []
    for n in ns:
        sums = [a[: len(a) // n * n].reshape(-1, n).sum(axis=1) for a in arrays if len(a) >= n]
        sums = np.concatenate(sums) if sums else np.zeros(0)
        if len(sums) >= min_blocks and np.median(sums) > 0:
            used.append(int(n))
            med.append(float(np.median(sums)))
    used_a, med_a = np.asarray(used, dtype=np.int64), np.asarray(med)
    if len(used) < 2:
        return float("nan"), used_a, med_a
    return float(np.polyfit(np.log(used_a), np.log(med_a), 1)[0]), used_a, med_a


# --- the direct test of alpha = beta mu ---------------------------------------------------
def q_span(sample: SampleIncrements) -> float:
    """The load range a run covered: its last q less its q at reset (0 without step rows)."""
    start = float(sample.steps_q[0]) if len(sample.steps_q) else 0.0
    return sample.q_end - start


def exceedance_rates(groups: Mapping[int, Sequence[SampleIncrements]],
                     thresholds: Sequence[float]) -> dict[int, tuple[np.ndarray, np.ndarray,
                                                                     float]]:
    """N -> (rates, counts, q): r_N(X) = #{events with d eps22 > X} / q for each threshold
    X, with q = sum of :func:`q_span` over the samples of that size."""
    x = np.asarray(thresholds, dtype=np.float64)
    out = {}
    for n, ss in groups.items():
        de = np.concatenate([s.columns["deps22"] for s in ss])
        counts = np.array([int(np.sum(de > t)) for t in x], dtype=np.int64)
        q = float(sum(q_span(s) for s in ss))
        out[n] = (counts / q if q > 0 else np.full(len(x), np.nan), counts, q)
    return out


def rate_growth(groups: Mapping[int, Sequence[SampleIncrements]],
                thresholds: Sequence[float]) -> np.ndarray:
    """gamma(X): the least-squares slope of log r_N(X) against log N, for each X
    (:func:`exceedance_rates`); NaN where fewer than two sizes have an event above X.

    If dq N^alpha and d eps22 N^beta have N-independent laws and X lies in the tail
    P(d eps22 > X) ~ (X N^beta)^-mu at every size, then r_N(X) = P(d eps22 > X) /
    mean(dq) ~ N^(alpha - beta mu): gamma = alpha - beta mu, without fitting alpha,
    beta or mu. alpha = beta mu means that the rate of strain steps above a fixed size
    does not depend on N.
    """
    rates = exceedance_rates(groups, thresholds)
    ns = np.array(sorted(rates), dtype=np.float64)
    r = np.array([rates[int(n)][0] for n in ns]).reshape(len(ns), -1)
    out = np.full(r.shape[1], np.nan)
    for j in range(r.shape[1]):
        ok = np.isfinite(r[:, j]) & (r[:, j] > 0)
        if ok.sum() >= 2:
            out[j] = np.polyfit(np.log(ns[ok]), np.log(r[ok, j]), 1)[0]
    return out


def rate_thresholds(groups: Mapping[int, Sequence[SampleIncrements]], x_lo: float, *,
                    points: int = 5, min_count: int = 50) -> np.ndarray:
    """The thresholds X of the direct test: values evenly spaced in log from ``x_lo``
    (where the tail of the smallest size starts) to x_hi, the largest X above which every
    size still has m events (m = ``min_count``, or a quarter of the positive d eps22 of
    the size that has fewest, at least 5, when that is smaller). ``points`` values, but
    at most 1 + 2 log10(x_hi / x_lo) of them (two a decade): x_hi alone when the range
    is under half a decade or x_hi <= x_lo. None when a size has fewer than 5 positive
    d eps22."""
    des = [np.sort(positive(np.concatenate([s.columns["deps22"] for s in ss])))
           for ss in groups.values()]
    m = min(min_count, max(min(len(d) for d in des) // 4, 5))
    if min(len(d) for d in des) < m:
        return np.zeros(0)
    tops = [d[-m] * (1 - 1e-12) for d in des]  # just below the m-th largest: m values above
    x_hi = float(min(tops))
    if not (np.isfinite(x_lo) and x_lo < x_hi):
        return np.array([x_hi])
    k = min(points, 1 + int(2 * np.log10(x_hi / x_lo)))
    return np.geomspace(x_lo, x_hi, k) if k > 1 else np.array([x_hi])


def local_growth(rates: Mapping[int, Sequence[float]]) -> dict[str, list[float]]:
    """"N1-N2" -> log(r_N2(X) / r_N1(X)) / log(N2 / N1) for each X, for every pair of
    neighbouring sizes (NaN where a rate is 0): whether gamma holds across the sizes."""
    ns = sorted(rates)
    out = {}
    for a, b in zip(ns[:-1], ns[1:], strict=True):
        ra, rb = np.asarray(rates[a], dtype=np.float64), np.asarray(rates[b], dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            g = np.where((ra > 0) & (rb > 0), np.log(rb / ra) / np.log(b / a), np.nan)
        out[f"{a}-{b}"] = g.tolist()
    return out


@dataclass
class RateTest:
    """The direct test: per threshold X, the rate r_N(X) of events per unit q with
    d eps22 > X at each size (``rates``, ``counts``, over a load ``q``), its growth
    exponent gamma(X) (``growth``, bootstrap errors), and ``combined``: the mean of gamma
    over the thresholds, its bootstrap error, and as systematic error half the range of
    gamma over the thresholds."""

    thresholds: list[float]
    rates: dict[int, list[float]]
    counts: dict[int, list[int]]
    q: dict[int, float]
    growth: list[Estimate]
    combined: Estimate

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"thresholds": self.thresholds,
                "rates": {str(n): v for n, v in self.rates.items()},
                "counts": {str(n): v for n, v in self.counts.items()},
                "q": {str(n): v for n, v in self.q.items()},
                "growth": [g.to_dict() for g in self.growth], "combined": self.combined.to_dict(),
                "local": local_growth(self.rates)}


# --- systematic errors ------------------------------------------------------------------
def exponent_choices(dq: Mapping[int, np.ndarray],
                     de: Mapping[int, np.ndarray]) -> dict[str, dict[str, float]]:
    """The estimators of alpha and beta whose spread is their systematic error: alpha from
    the mean (the reported one), the median and the collapse of dq; beta from the median
    (reported), the geometric mean and the collapse of the positive d eps22."""
    return {"alpha": {"mean": size_exponent(dq, "mean"), "median": size_exponent(dq, "median"),
                      "collapse": collapse_exponent(dq)},
            "beta": {"median": size_exponent(de, "median"),
                     "geomean": size_exponent(de, "geomean"), "collapse": collapse_exponent(de)}}


def propagated_syst(alpha: float, beta: float, mu: float, s_alpha: float, s_beta: float,
                    s_mu: float) -> tuple[float, float]:
    """(syst of beta mu, syst of alpha - beta mu) from independent systematic errors, to
    first order: s(beta mu)^2 = (mu s_beta)^2 + (beta s_mu)^2 and
    s(alpha - beta mu)^2 = s_alpha^2 + s(beta mu)^2."""
    s_bm = float(np.hypot(mu * s_beta, beta * s_mu))
    return s_bm, float(np.hypot(s_alpha, s_bm))


def exclusions(groups: Mapping[int, Sequence[SampleIncrements]]) -> dict[int, dict[str, int]]:
    """N -> the events, and those each estimator leaves out: ``dq_zero`` (dq = 0: in the
    mean of alpha, out of the log-quantile collapse), ``deps22_nonpositive`` (d eps22 <= 0:
    out of beta, the collapse, the tail fits and the PDFs, below every threshold of the
    direct test), ``nonfinite`` (NaN or infinite dq or d eps22: out of everything)."""
    out = {}
    for n, ss in groups.items():
        dq = np.concatenate([s.columns["dq"] for s in ss])
        de = np.concatenate([s.columns["deps22"] for s in ss])
        fin = np.isfinite(dq) & np.isfinite(de)
        out[n] = {"events": int(len(dq)), "dq_zero": int(np.sum(dq == 0)),
                  "deps22_nonpositive": int(np.sum(de <= 0)), "nonfinite": int(np.sum(~fin))}
    return out


# --- the ensemble analysis ------------------------------------------------------------
@dataclass
class ScalingResult:
    """Everything :func:`scaling_analysis` estimates (``Estimate`` values with bootstrap
    errors, and for alpha, beta, mu, beta mu and alpha - beta mu a systematic error),
    plus per-size counts and the inputs' reference size ``n_ref``."""

    alpha: Estimate
    beta: Estimate
    mu: Estimate
    beta_mu: Estimate
    alpha_minus_beta_mu: Estimate
    alpha_collapse: Estimate
    beta_collapse: Estimate
    gclt_slope: Estimate
    tail: TailFit
    collapse_ks: dict[str, float]
    sizes: dict[int, dict[str, int]]
    n_ref: int
    n_boot: int
    seed: int
    mu_by_size: dict[int, TailFit] = field(default_factory=dict)
    #: With a window width: g in median(Delta eps22 over windows of window_dq) ~ N^g, and
    #: the Lévy prediction alpha/mu - beta of g (0 when alpha = beta mu).
    window_dq: float | None = None
    window_growth: Estimate | None = None
    levy_window_growth: Estimate | None = None
    #: The tail model's effect on mu (:mod:`granular.analysis.tails`).
    tail_model: TailModel | None = None
    #: The estimates of alpha and beta whose spread is their systematic error.
    choices: dict[str, dict[str, float]] = field(default_factory=dict)
    #: The direct test of alpha = beta mu (None without thresholds).
    rates: RateTest | None = None
    #: N -> what the estimators leave out (:func:`exclusions`).
    excluded: dict[int, dict[str, int]] = field(default_factory=dict)

    @property
    def z_alpha_beta_mu(self) -> float:
        """(alpha - beta mu) / its bootstrap error: |z| < 2 supports alpha = beta mu."""
        e = self.alpha_minus_beta_mu
        return float(e.value / e.sigma) if e.sigma > 0 else float("nan")

    @property
    def z_total(self) -> float:
        """(alpha - beta mu) / (stat and syst errors in quadrature)."""
        return z_scores(self.alpha_minus_beta_mu)[1]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        est = {k: getattr(self, k).to_dict() for k in (
            "alpha", "beta", "mu", "beta_mu", "alpha_minus_beta_mu", "alpha_collapse",
            "beta_collapse", "gclt_slope")}
        return {**est, "z_alpha_beta_mu": self.z_alpha_beta_mu, "z_total": self.z_total,
                "tail": self.tail.to_dict(), "collapse_ks": self.collapse_ks,
                "sizes": {str(k): v for k, v in self.sizes.items()},
                "mu_by_size": {str(k): v.to_dict() for k, v in self.mu_by_size.items()},
                **({"window_dq": self.window_dq,
                    "window_growth": self.window_growth.to_dict(),
                    "levy_window_growth": self.levy_window_growth.to_dict()}
                   if self.window_growth is not None and self.levy_window_growth is not None
                   else {}),
                "tail_model": None if self.tail_model is None else self.tail_model.to_dict(),
                "choices": self.choices,
                "rates": None if self.rates is None else self.rates.to_dict(),
                "excluded": {str(k): v for k, v in self.excluded.items()},
                "n_ref": self.n_ref, "n_boot": self.n_boot, "seed": self.seed}


def window_strains(groups: Mapping[int, Sequence[SampleIncrements]],
                   delta_q: float) -> dict[int, list[np.ndarray]]:
    """N -> the Delta eps22 of the windows of width ``delta_q`` of each sample, in order."""
    return {n: [windows(s, delta_q).delta_eps22 for s in ss] for n, ss in groups.items()}


def window_growth(strains: Mapping[int, Sequence[np.ndarray]]) -> float:
    """g such that the median positive window strain grows as N^g (least squares over the
    sizes, :func:`size_exponent` of the :func:`window_strains` pooled per size).

    If dq N^alpha and d eps22 N^beta have N-independent laws and the tail index mu < 1,
    a window holds M ~ delta_q N^alpha events and its strain, a sum of M such increments,
    scales as N^-beta M^(1/mu): g = alpha / mu - beta, zero exactly when alpha = beta mu
    (the paper's condition for a stress-strain law without size effect).
    """
    return -size_exponent({n: np.concatenate(list(v)) for n, v in strains.items()}, "median")


def _point(groups: Mapping[int, list[SampleIncrements]], n_ref: int, min_tail: int,
           strains: Mapping[int, Sequence[np.ndarray]] | None = None,
           thresholds: Sequence[float] = ()) -> dict[str, Any]:
    """All point estimates on one (possibly resampled) ensemble; ``strains``: the window
    strains of the same samples, for :func:`window_growth`; ``thresholds``: those of the
    direct test (``rate_growth_j`` for each, ``rate_growth`` their mean)."""
    dq, de = pool(groups, "dq"), pool(groups, "deps22")
    alpha = size_exponent(dq, "mean")
    beta = size_exponent(de, "median")
    out: dict[str, Any] = {"alpha": alpha, "beta": beta, "alpha_collapse": collapse_exponent(dq),
                           "beta_collapse": collapse_exponent(de)}
    if not np.isfinite(beta) and len(groups) == 1:
        beta_scale = 0.0  # one size: no rescaling, and the tail exponent is scale-free
    else:
        beta_scale = beta
    scaled = np.zeros(0)
    if np.isfinite(beta_scale):
        scaled = np.concatenate([de[n] * (n / n_ref) ** beta_scale for n in de])
        tail = fit_tail(scaled, min_tail=min_tail)
        per_sample = [s.columns["deps22"] * (n / n_ref) ** beta_scale
                      for n, ss in groups.items() for s in ss]
        slope = block_sum_slope(per_sample)[0]
    else:
        tail, slope = NAN_TAIL, float("nan")
    out.update({"mu": tail.mu, "beta_mu": beta * tail.mu,
                "alpha_minus_beta_mu": alpha - beta * tail.mu, "gclt_slope": slope})
    if strains is not None:
        out["window_growth"] = window_growth(strains)
        out["levy_window_growth"] = alpha / tail.mu - beta if tail.mu > 0 else float("nan")
    if len(thresholds):
        g = rate_growth(groups, thresholds)
        out.update({f"rate_growth_{j}": v for j, v in enumerate(g)})
        out["rate_growth"] = float(np.mean(g[np.isfinite(g)])) if np.isfinite(g).any() \
            else float("nan")
    out["_tail"], out["_scaled"] = tail, scaled
    return out


def group_by_size(samples: Sequence[SampleIncrements]) -> dict[int, list[SampleIncrements]]:
    """Samples by number of discs, sizes ascending."""
    out: dict[int, list[SampleIncrements]] = {}
    for s in sorted(samples, key=lambda s: s.n):
        out.setdefault(int(s.n), []).append(s)
    return out


def pool(groups: Mapping[int, Sequence[SampleIncrements]], column: str) -> dict[int, np.ndarray]:
    """N -> the ``column`` of every sample of that size, concatenated in sample order."""
    return {n: np.concatenate([s.columns[column] for s in ss]) for n, ss in groups.items()}


def _bootstrap(groups: Mapping[int, list[SampleIncrements]], point: Mapping[str, Any],
               n_boot: int, seed: int, replicate: Callable[..., dict[str, Any]],
               strains: Mapping[int, Sequence[np.ndarray]] | None) -> dict[str, Estimate]:
    """Every finite point estimate with its bootstrap error: each replicate draws, for
    each size, as many samples as it has, with replacement, and calls ``replicate`` on
    them (and on their window strains)."""
    rng = np.random.default_rng(seed)
    keys = [k for k in point if not k.startswith("_")]
    reps: dict[str, list[float]] = {k: [] for k in keys}
    for _ in range(n_boot):
        drawn = {n: rng.integers(0, len(ss), len(ss)) for n, ss in groups.items()}
        g = {n: [ss[i] for i in drawn[n]] for n, ss in groups.items()}
        p = replicate(g, None if strains is None else
                      {n: [strains[n][i] for i in drawn[n]] for n in groups})
        for k in keys:
            reps[k].append(p[k])
    out = {}
    for k in keys:
        r = np.asarray(reps[k], dtype=np.float64)
        r = r[np.isfinite(r)]
        if len(r) < 2:
            out[k] = Estimate(float(point[k]), float("nan"), float("nan"), float("nan"), len(r))
        else:
            out[k] = Estimate(float(point[k]), float(np.std(r, ddof=1)),
                              float(np.quantile(r, 0.16)), float(np.quantile(r, 0.84)),
                              int(len(r)))
    return out


def _check(samples: Sequence[SampleIncrements], n_boot: int, window_dq: float | None,
           thresholds: Sequence[float] | None) -> dict[int, list[SampleIncrements]]:
    """The samples by size (those with events), after the checks of the arguments."""
    groups = group_by_size(samples)
    groups = {n: ss for n, ss in groups.items() if any(s.n_events for s in ss)}
    if not groups:
        raise InputError("scaling needs events from at least one system size, got none")
    if n_boot < 0:
        raise InputError(f"n_boot must be >= 0, got {n_boot}")
    if window_dq is not None and not (np.isfinite(window_dq) and window_dq > 0):
        raise InputError(f"window_dq must be a positive number, got {window_dq}")
    if thresholds is not None:
        t = np.asarray(thresholds, dtype=np.float64)
        if t.ndim != 1 or not np.all(np.isfinite(t) & (t > 0)):
            raise InputError(f"thresholds must be positive numbers, got {thresholds!r}")
    return groups


def scaling_analysis(samples: Sequence[SampleIncrements], *, n_boot: int = 200, seed: int = 0,
                     n_ref: int = 1024, min_tail: int = 10, window_dq: float | None = None,
                     thresholds: Sequence[float] | None = None) -> ScalingResult:
    """alpha, beta, mu (and the collapse and GCLT checks) with bootstrap errors, the
    systematic errors of the tail model and of the estimators, and the direct test.

    ``samples`` of one size or more. With a single size, alpha, beta, beta mu and the
    collapse are NaN, and mu and the GCLT slope come from that size's d eps22 (the tail
    exponent does not depend on the scale of x). Each bootstrap replicate draws, for each
    size, as many samples as it has, with replacement (seeded by ``seed``), and
    recomputes every estimate: sigma is the replicates' standard deviation, (lo, hi) their
    16 and 84 % quantiles. mu is fitted on the pooled d eps22 rescaled by (N / n_ref)^beta
    with the replicate's own beta. The GCLT slope uses the d eps22 of each sample in
    order, rescaled the same way. With ``window_dq``, also :func:`window_growth` over
    windows of that width and its Lévy prediction alpha/mu - beta. The direct test
    (:func:`rate_growth`) uses ``thresholds``, by default :func:`rate_thresholds` from the
    KS cut-off of the smallest size; it needs two sizes. The systematic errors (attribute
    ``syst`` of the estimates) are half the range of :func:`exponent_choices` for alpha
    and beta, and of the tail choices (:func:`granular.analysis.tails.tail_choices`) for
    mu, propagated by :func:`propagated_syst`.
    """
    groups = _check(samples, n_boot, window_dq, thresholds)
    dq, de = pool(groups, "dq"), pool(groups, "deps22")
    by_size = {n: fit_tail(de[n], min_tail=min_tail) for n in groups}
    if thresholds is None and len(groups) >= 2:
        thresholds = rate_thresholds(groups, by_size[min(groups)].xmin)
    thr = np.asarray(thresholds if thresholds is not None and len(groups) >= 2 else (),
                     dtype=np.float64)
    strains = window_strains(groups, window_dq) if window_dq is not None else None
    point = _point(groups, n_ref, min_tail, strains, thr)
    est = _bootstrap(groups, point, n_boot, seed,
                     lambda g, st: _point(g, n_ref, min_tail, st, thr), strains)
    tail: TailFit = point["_tail"]
    model = tail_model(point["_scaled"], tail.xmin, tail.mu, min_tail=min_tail,
                       by_size={n: (f.mu, f.sigma) for n, f in by_size.items()})
    choices = exponent_choices(dq, de) if len(groups) >= 2 else {}
    s_a, s_b = (half_range(choices[k]) if choices else float("nan") for k in ("alpha", "beta"))
    s_bm, s_diff = propagated_syst(point["alpha"], point["beta"], tail.mu, s_a, s_b, model.syst)
    for k, s in (("alpha", s_a), ("beta", s_b), ("mu", model.syst), ("beta_mu", s_bm),
                 ("alpha_minus_beta_mu", s_diff)):
        est[k] = replace(est[k], syst=s)
    rates = None
    if len(thr):
        r = exceedance_rates(groups, thr)
        growth = [est[f"rate_growth_{j}"] for j in range(len(thr))]
        rates = RateTest(thr.tolist(), {n: v[0].tolist() for n, v in r.items()},
                         {n: v[1].tolist() for n, v in r.items()},
                         {n: v[2] for n, v in r.items()}, growth,
                         replace(est["rate_growth"], syst=half_range([g.value for g in growth])))
    sizes = {n: {"samples": len(ss), "events": int(sum(s.n_events for s in ss))}
             for n, ss in groups.items()}
    return ScalingResult(
        alpha=est["alpha"], beta=est["beta"], mu=est["mu"], beta_mu=est["beta_mu"],
        alpha_minus_beta_mu=est["alpha_minus_beta_mu"], alpha_collapse=est["alpha_collapse"],
        beta_collapse=est["beta_collapse"], gclt_slope=est["gclt_slope"], tail=tail,
        collapse_ks={"dq": collapse_distance(dq, point["alpha"]),
                     "deps22": collapse_distance(de, point["beta"])
                     if np.isfinite(point["beta"]) else float("nan")},
        sizes=sizes, n_ref=int(n_ref), n_boot=int(n_boot), seed=int(seed), mu_by_size=by_size,
        window_dq=window_dq,
        window_growth=est["window_growth"] if window_dq is not None else None,
        levy_window_growth=est["levy_window_growth"] if window_dq is not None else None,
        tail_model=model, choices=choices, rates=rates, excluded=exclusions(groups))
