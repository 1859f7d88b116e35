"""Two ensembles' exponents side by side (docs/statistics.md, "Two ensembles compared").

The difference D = X_a - X_b of an exponent between two ensembles (the bulk and the box,
two diameter distributions) has the statistical error sqrt(s_a^2 + s_b^2): the samples
of the two are independent. Its systematic error is not the two systematic errors
combined: a tail model that raises mu in one ensemble raises it in the other, so the
choices are **paired**. For each of alpha, beta and mu in turn, every choice that both
ensembles made (:func:`granular.analysis.scaling.exponent_choices`,
:func:`granular.analysis.tails.tail_choices`) is taken in both at once, the other two
exponents at their reported values; the systematic error of D is half the range of D over
those choices, the three exponents' parts added in quadrature (as
:func:`granular.analysis.scaling.propagated_syst` does for one ensemble).

The input of every function is the ``scaling`` record of a report's ``results.json``
(:meth:`granular.analysis.scaling.ScalingResult.to_dict`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from granular.analysis.scaling import plus_minus, syst_text
from granular.analysis.tails import half_range
from granular.errors import InputError

#: The exponents built from alpha, beta and mu, with the ones each depends on.
DERIVED = {"alpha": ("alpha",), "beta": ("beta",), "mu": ("mu",),
           "beta_mu": ("beta", "mu"), "alpha_minus_beta_mu": ("alpha", "beta", "mu")}
#: Tests with a statistical error only: the direct test's gamma (each ensemble sets its
#: thresholds from its own tail, so no choice is shared) and the growth of the median
#: window strain at fixed Delta q.
STAT_ONLY = ("rate_growth", "window_growth")


@dataclass(frozen=True)
class Difference:
    """An exponent in ensembles a and b (value, statistical error) and D = a - b with
    its statistical error ``sigma`` and paired systematic error ``syst`` (NaN where not
    estimated)."""

    name: str
    a: float
    a_sigma: float
    b: float
    b_sigma: float
    value: float
    sigma: float
    syst: float

    @property
    def z(self) -> float:
        """D over its two errors in quadrature (syst taken as 0 where not estimated)."""
        tot = float(np.hypot(self.sigma, self.syst if np.isfinite(self.syst) else 0.0))
        return float(self.value / tot) if tot > 0 else float("nan")

    def to_dict(self) -> dict[str, float | str]:
        """JSON-ready form."""
        return {"name": self.name, "a": self.a, "a_sigma": self.a_sigma, "b": self.b,
                "b_sigma": self.b_sigma, "value": self.value, "sigma": self.sigma,
                "syst": self.syst, "z": self.z}


def combine(name: str, alpha: float, beta: float, mu: float) -> float:
    """The exponent ``name`` of :data:`DERIVED` from alpha, beta and mu (beta mu,
    alpha - beta mu, or one of the three)."""
    return {"alpha": alpha, "beta": beta, "mu": mu, "beta_mu": beta * mu,
            "alpha_minus_beta_mu": alpha - beta * mu}[name]


def choices_of(scaling: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """alpha, beta and mu under each of their choices in one ensemble's ``scaling``
    record; the reported value alone where the record has no choices."""
    ch = scaling.get("choices") or {}
    tails = (scaling.get("tail_model") or {}).get("choices") or {}
    out = {"alpha": dict(ch.get("alpha") or {}), "beta": dict(ch.get("beta") or {}),
           "mu": dict(tails)}
    for k, v in out.items():
        if not v:
            out[k] = {"reported": float(scaling[k]["value"])}
    return out


def paired_syst(name: str, a: Mapping[str, Any], b: Mapping[str, Any]) -> float:
    """The systematic error of a - b for the exponent ``name`` of :data:`DERIVED` (module
    docstring): for each exponent it depends on, half the range over the choices both
    ensembles made, the parts in quadrature; NaN if no exponent has two shared choices."""
    base = {e: (float(a[e]["value"]), float(b[e]["value"])) for e in ("alpha", "beta", "mu")}
    ca, cb = choices_of(a), choices_of(b)
    parts = []
    for e in DERIVED[name]:
        shared = sorted(set(ca[e]) & set(cb[e]))
        diffs = []
        for c in shared:
            va = {**{k: v[0] for k, v in base.items()}, e: ca[e][c]}
            vb = {**{k: v[1] for k, v in base.items()}, e: cb[e][c]}
            diffs.append(combine(name, **va) - combine(name, **vb))
        parts.append(half_range(diffs))
    finite = [p for p in parts if np.isfinite(p)]
    return float(np.sqrt(np.sum(np.square(finite)))) if finite else float("nan")


def _estimate(scaling: Mapping[str, Any], name: str) -> tuple[float, float]:
    """(value, sigma) of ``name`` in a ``scaling`` record (NaN where absent)."""
    e = ((scaling.get("rates") or {}).get("combined") if name == "rate_growth"
         else scaling.get(name)) or {}
    return float(e.get("value", np.nan)), float(e.get("sigma", np.nan))


def check_scaling(scaling: Any, what: str) -> Mapping[str, Any]:
    """``scaling`` if it holds alpha, beta and mu with values; else InputError naming
    ``what`` (the report it came from)."""
    if not isinstance(scaling, Mapping) or not all(
            isinstance(scaling.get(k), Mapping) and "value" in scaling[k]
            for k in ("alpha", "beta", "mu")):
        raise InputError(f"{what} has no exponents to compare with (its report made no "
                         "scaling analysis: it needs two sizes or more)")
    return scaling


def contrast(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[Difference]:
    """The differences a - b of alpha, beta, mu, beta mu and alpha - beta mu (paired
    systematic errors) and of the tests of :data:`STAT_ONLY` (statistical errors only),
    between two ensembles' ``scaling`` records."""
    out = []
    for name in (*DERIVED, *STAT_ONLY):
        (va, sa), (vb, sb) = _estimate(a, name), _estimate(b, name)
        syst = paired_syst(name, a, b) if name in DERIVED else float("nan")
        out.append(Difference(name, va, sa, vb, sb, va - vb, float(np.hypot(sa, sb)), syst))
    return out


#: Row labels of :func:`contrast_table`.
LABELS = {"alpha": "alpha", "beta": "beta", "mu": "mu", "beta_mu": "beta mu",
          "alpha_minus_beta_mu": "alpha - beta mu",
          "rate_growth": "direct test: rate above X ~ N^gamma",
          "window_growth": "window growth: median Delta eps22 ~ N^g"}


def contrast_table(rows: list[Difference], a: str, b: str) -> str:
    """The markdown table of :func:`contrast`'s rows; ``a`` and ``b`` name the columns of
    the two ensembles."""
    lines = [f"| exponent | {a} ± stat | {b} ± stat | difference ± stat | paired syst | "
             "difference / both errors |", "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        z = f"{r.z:+.1f}" if np.isfinite(r.z) else "n/a"
        lines.append(f"| {LABELS[r.name]} | {plus_minus(r.a, r.a_sigma)} | "
                     f"{plus_minus(r.b, r.b_sigma)} | {plus_minus(r.value, r.sigma)} | "
                     f"{syst_text(r.syst)} | {z} |")
    return "\n".join(lines) + "\n"
