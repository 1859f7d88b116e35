"""``granular reproduce``: run the paper's ensemble (or a smaller one) and write a report.

A :class:`Preset` names the GQSM ensemble (sizes, samples per size, q range, step, the
diameter distribution of its samples),
the MD comparison (sizes and samples; run only when a driver named ``md`` is
registered) and the analysis settings. :func:`reproduce` runs every sample with
:func:`granular.ensemble.run_ensemble` into ``out/ensemble`` (restartable: run the
same command again after a crash) and writes the report into ``out``:

* ``fig1_sample.png`` ... ``fig5_fixed_dq.png``: the five figures, and with two sizes
  or more ``fig6_rates.png`` (the direct test of alpha = beta mu) and ``fig7_hill.png``
  (the Hill curve of the tail) (:mod:`granular.analysis.figures`);
* ``exponents.md``: alpha, beta, mu, beta mu and alpha - beta mu with their statistical
  (bootstrap) and systematic errors beside the paper's, and the direct test;
* ``results.json``: every estimate, correlation and count (deterministic: the same
  ensemble gives the same file, however often it was interrupted);
* ``summary.md``: what was run (the diameter distribution too), how many samples failed,
  the bond order of the samples (:mod:`granular.analysis.order`), the checks and their
  verdicts.

With ``finished_only`` nothing runs: the report covers the samples of the preset that
have finished in ``out/ensemble``, an interim report of a preset that takes many bounded runs.
With ``stop_after`` the runs stop at that wall-clock budget (checkpointed, and parked in
the archive with ``park``) and the report covers the samples finished by then.
"""

from __future__ import annotations

import collections
import contextlib
import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from granular import asdreport, drivers
from granular.analysis import specs as analyser_specs
from granular.analysis.contrast import (
    Difference,
    check_scaling,
    contrast,
    contrast_table,
)
from granular.analysis.figures import all_figures
from granular.analysis.fixed import FLOOR_FACTOR, Windows, above_floor, lag1_above, pooled
from granular.analysis.increments import SampleIncrements, correlations, merge_zero_width
from granular.analysis.order import CRYSTALLISED_FRACTION, ORDERED_PSI6
from granular.analysis.scaling import (
    PAPER,
    ScalingResult,
    local_growth,
    plus_minus,
    scaling_analysis,
    syst_text,
    z_scores,
)
from granular.asdreport import unloading_results
from granular.atomic_write import replace_with
from granular.boundary import PERIODIC, WALLS
from granular.ensemble import (
    FINISHED,
    EnsembleResult,
    SampleSpec,
    check_drivers,
    finished_ensemble,
    forget_failed,
    load_or_prepare,
    run_ensemble,
    sample_tag,
    specs_for,
    sync_archive,
)
from granular.errors import InputError
from granular.io.claim import Claim
from granular.prepare import PrepareOptions, check_boundary_request
from granular.run_control import Deadline, terminated

#: The drivers that can run a preset's ensemble: the exact rigid method, and the
#: linearised one (docs/asd.md) on the same samples, which GQSM's runs then serve as the
#: reference for.
DRIVERS = ("gqsm", "asd")


@dataclass(frozen=True)
class Preset:
    """An ensemble and its analysis. Sizes and sample counts pair up index by index;
    ``driver`` runs the ensemble (one of :data:`DRIVERS`: ``gqsm``, or ``asd`` on the
    same samples), ``options`` and ``md_options`` are the driver options of its runs and
    of the MD runs (defaults where empty); ``size_ratio``: the diameters of every sample
    are uniform in [size_ratio, 1] (:class:`granular.prepare.PrepareOptions`);
    ``boundary``: every sample in the box (``"walls"``) or in a periodic cell."""

    name: str
    sizes: tuple[int, ...]
    samples: tuple[int, ...]
    q_max: float = 0.2
    dq: float = 1e-3
    md_sizes: tuple[int, ...] = ()
    md_samples: tuple[int, ...] = ()
    md_q_max: float = 0.2
    delta_q: float = 1e-3
    n_boot: int = 200
    n_ref: int = 1024
    first_seed: int = 0
    options: Mapping[str, Any] = field(default_factory=dict)
    md_options: Mapping[str, Any] = field(default_factory=dict)
    size_ratio: float = PrepareOptions.size_ratio
    driver: str = "gqsm"
    unload_samples: int = 1
    boundary: str = WALLS

    def __post_init__(self) -> None:
        if self.driver not in DRIVERS:
            raise InputError(f"preset {self.name!r}: driver {self.driver!r} cannot run the "
                             f"ensemble; choose one of {list(DRIVERS)}")
        if len(self.sizes) != len(self.samples):
            raise InputError(f"preset {self.name!r}: {len(self.sizes)} sizes but "
                             f"{len(self.samples)} sample counts")
        if len(self.md_sizes) != len(self.md_samples):
            raise InputError(f"preset {self.name!r}: {len(self.md_sizes)} MD sizes but "
                             f"{len(self.md_samples)} MD sample counts")
        if not self.sizes:
            raise InputError(f"preset {self.name!r} has no sizes")
        for n in (*self.sizes, *self.md_sizes):
            if n < 2:
                raise InputError(f"preset {self.name!r}: size {n} < 2")
        for m in (*self.samples, *self.md_samples):
            if m < 0:
                raise InputError(f"preset {self.name!r}: sample count {m} < 0")
        if sum(self.samples) < 1:
            raise InputError(f"preset {self.name!r} has no GQSM sample (sample counts "
                             f"{list(self.samples)}): there would be nothing to report")
        if not (self.delta_q > 0 and self.dq > 0 and self.q_max > 0 and self.md_q_max >= 0):
            raise InputError(f"preset {self.name!r}: q_max, dq and delta_q must be > 0")
        if self.n_boot < 0:
            raise InputError(f"preset {self.name!r}: n_boot must be >= 0")
        if self.unload_samples < 0:
            raise InputError(f"preset {self.name!r}: unload_samples must be >= 0")
        PrepareOptions(size_ratio=self.size_ratio).validate()
        object.__setattr__(self, "size_ratio", float(self.size_ratio))
        for n in (*self.sizes, *self.md_sizes):
            check_boundary_request(n, self.boundary)

    @property
    def folder(self) -> str:
        """The name of its default folders: the preset's name, then the diameter tag of a
        size ratio other than 0.5 (``polydispersity-d0.8-1``) and ``-periodic`` in a
        periodic cell (``bulk-periodic``; :func:`~granular.ensemble.sample_tag`)."""
        return f"{self.name}{sample_tag(self.size_ratio, self.boundary)}"

    def specs(self, md: bool) -> list[SampleSpec]:
        """The specs of the ensemble's driver, then the MD specs when ``md``."""
        out = specs_for(self.sizes, self.samples, driver=self.driver, q_max=self.q_max, dq=self.dq,
                        first_seed=self.first_seed, driver_options=self.options,
                        size_ratio=self.size_ratio, boundary=self.boundary)
        if md:
            out += specs_for(self.md_sizes, self.md_samples, driver="md",
                             q_max=self.md_q_max, dq=self.delta_q, first_seed=self.first_seed,
                             driver_options=self.md_options, size_ratio=self.size_ratio,
                             boundary=self.boundary)
        return out


#: The built-in presets. ``quick`` checks the pipeline (its time: docs/performance.md).
#: ``polydispersity`` is the paper's two smallest sizes with their sample counts, with
#: diameters uniform in [0.8, 1] unless told otherwise, in the box with walls (the
#: paper preset's comparison is then direct); no MD comparison. ``bulk`` is the paper's
#: ensemble in periodic cells.
PRESETS: dict[str, Preset] = {
    "quick": Preset("quick", sizes=(64, 100, 144), samples=(16, 10, 8), q_max=0.2,
                    md_sizes=(64, 144), md_samples=(2, 2), md_q_max=0.2, n_ref=64),
    "paper": Preset("paper", sizes=(1024, 1936, 3025, 4900), samples=(51, 23, 10, 15),
                    q_max=0.2, md_sizes=(1024, 3025), md_samples=(5, 2), md_q_max=0.2,
                    n_ref=1024),
    "polydispersity": Preset("polydispersity", sizes=(1024, 1936), samples=(51, 23),
                             q_max=0.2, n_ref=1024, size_ratio=0.8),
    "bulk": Preset("bulk", sizes=(1024, 1936, 3025, 4900), samples=(51, 23, 10, 15),
                   q_max=0.2, md_sizes=(1024, 3025), md_samples=(5, 2), md_q_max=0.2,
                   n_ref=1024, boundary=PERIODIC),
}


def preset(name: str, **overrides: Any) -> Preset:
    """A built-in preset by name, with fields replaced by ``overrides``."""
    if name not in PRESETS:
        raise InputError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    unknown = set(overrides) - set(Preset.__dataclass_fields__)
    if unknown:
        raise InputError(f"unknown preset field(s) {sorted(unknown)}")
    return replace(PRESETS[name], **overrides)


def md_available() -> bool:
    """True when a driver named ``md`` is registered."""
    return "md" in drivers.available()


@dataclass
class Report:
    """What :func:`reproduce` produced: the paths and the numbers behind them."""

    out: Path
    preset: Preset
    ensemble: EnsembleResult
    results: dict[str, Any]
    figures: list[Path]
    wall_s: float

    @property
    def summary(self) -> Path:
        """The markdown summary."""
        return self.out / "summary.md"


def exponent_table(scaling: ScalingResult | None) -> str:
    """The markdown table of alpha, beta, mu, beta mu and alpha - beta mu (value ± stat,
    syst) beside the paper's values, and the direct test's exponent (0 if alpha = beta mu).
    The last column divides the difference from the paper by the three errors combined in
    quadrature."""
    rows = ["| exponent | this run ± stat | syst | paper | difference / combined error |",
            "|---|---:|---:|---:|---:|"]
    for key, label in (("alpha", "alpha (dq ~ N^-alpha)"), ("beta", "beta (d eps22 ~ N^-beta)"),
                       ("mu", "mu (tail x^-(1+mu))"), ("beta_mu", "beta mu"),
                       ("alpha_minus_beta_mu", "alpha - beta mu"),
                       ("rate_growth", "direct: rate above X ~ N^gamma")):
        pv, ps = PAPER.get(key, (float("nan"), float("nan")))
        paper = f"{pv:.3f} ± {ps:.3f}" if np.isfinite(pv) else "n/a"
        e = None
        if scaling is not None:
            e = (scaling.rates.combined if scaling.rates is not None else None) \
                if key == "rate_growth" else getattr(scaling, key)
        if e is None:
            rows.append(f"| {label} | n/a | n/a | {paper} | n/a |")
            continue
        syst = e.syst if np.isfinite(e.syst) else 0.0
        comb = float(np.sqrt(e.sigma ** 2 + syst ** 2 + ps ** 2))
        z = (e.value - pv) / comb if np.isfinite(e.value) and comb > 0 else float("nan")
        zs = f"{z:+.1f}" if np.isfinite(z) else "n/a"
        rows.append(f"| {label} | {plus_minus(e.value, e.sigma)} | {syst_text(e.syst)} | "
                    f"{paper} | {zs} |")
    return "\n".join(rows) + "\n"


#: Statistics of the fixed-Delta-q windows of each run, in the summary's column order:
#: the fraction with a rearrangement (C > 0), the median, 90 % quantile and mean of
#: Delta eps22, and the mean C/N.
WINDOW_STATS = ("active", "median_delta_eps22", "q90_delta_eps22", "mean_delta_eps22",
                "mean_C_over_N")
#: The GQSM windows are also cut WIDE times wider, so that a window of the paper's sizes
#: holds several events (the paper expects N-independence only then).
WIDE = 10


def analyse(ens: EnsembleResult, p: Preset) -> tuple[dict[str, Any], ScalingResult | None,
                                                     list[SampleIncrements],
                                                     dict[int, Windows], dict[int, Windows]]:
    """(results dict, scaling or None, GQSM samples, GQSM windows, MD windows)."""
    merged = [merge_zero_width(s) for s in ens.samples(p.driver)]
    gq = [s for s, _ in merged]
    zero_width: dict[str, int] = {}
    for s, k in merged:
        zero_width[str(s.n)] = zero_width.get(str(s.n), 0) + k
    md = ens.samples("md")
    scaling: ScalingResult | None = None
    note = ""
    try:
        scaling = scaling_analysis(gq, n_boot=p.n_boot, seed=0, n_ref=p.n_ref,
                                   window_dq=WIDE * p.delta_q)
    except InputError as exc:
        note = str(exc)
    gw = pooled(gq, p.delta_q)
    mw = pooled(md, p.delta_q)

    def wstats(w: Windows) -> dict[str, float]:
        d = w.delta_eps22
        if not len(d):
            return {"windows": 0, **dict.fromkeys(WINDOW_STATS, float("nan"))}
        return {"windows": int(len(d)), "active": float(np.mean(w.C > 0)),
                "median_delta_eps22": float(np.median(d)),
                "q90_delta_eps22": float(np.quantile(d, 0.9)),
                "mean_delta_eps22": float(np.mean(d)), "mean_C_over_N": float(np.mean(w.C_over_N))}

    ks = {}
    if gw and mw:
        from scipy.stats import ks_2samp

        for n, w in mw.items():
            if n in gw and len(w.delta_eps22) and len(gw[n].delta_eps22):
                r = ks_2samp(gw[n].delta_eps22, w.delta_eps22)
                ks[str(n)] = {"ks": float(r.statistic), "p_value": float(r.pvalue)}
                # MD's quiet windows carry an elastic strain ~ dq / K_N where GQSM has 0:
                # compare also the windows with at least one contact lost (C > 0).
                a, b = gw[n].delta_eps22[gw[n].C > 0], w.delta_eps22[w.C > 0]
                if len(a) and len(b):
                    r = ks_2samp(a, b)
                    ks[str(n)].update(ks_rearranging=float(r.statistic),
                                      p_value_rearranging=float(r.pvalue),
                                      windows_rearranging=[int(len(a)), int(len(b))])
                with contextlib.suppress(InputError):
                    f = ks[str(n)]["above_floor"] = above_floor(gw[n], w)
                    f["md_lag1"] = lag1_above([s for s in md if s.n == n], p.delta_q,
                                              f["floor"]).to_dict()
    results = {
        "preset": {**asdict(p), "sizes": list(p.sizes), "samples": list(p.samples),
                   "md_sizes": list(p.md_sizes), "md_samples": list(p.md_samples)},
        "counts": ens.counts(),
        "bond_order": bond_order_by_size(ens),
        "failures": [{k: s.get(k) for k in ("name", "stage", "error", "q")}
                     for s in ens.failed],
        "scaling": scaling.to_dict() if scaling is not None else None,
        "scaling_note": note,
        "zero_width_merged": zero_width,
        "correlations": {k: c.to_dict() for k, c in correlations(gq).items()},
        "fixed_dq": {"delta_q": p.delta_q,
                     p.driver: {str(n): wstats(w) for n, w in gw.items()},
                     "md": {str(n): wstats(w) for n, w in mw.items()},
                     "gqsm_vs_md_ks": ks,
                     "wide": {"delta_q": WIDE * p.delta_q,
                              p.driver: {str(n): wstats(w) for n, w in
                                         pooled(gq, WIDE * p.delta_q).items()}}},
    }
    return results, scaling, gq, gw, mw


def bond_order_by_size(ens: EnsembleResult) -> dict[str, dict[str, Any]]:
    """Per size of the ensemble's driver, the bond order of the samples
    (``psi6_ordered_fraction`` of their statuses,
    :func:`granular.ensemble.single.ordered_fraction`): how many recorded it, the mean and
    largest fraction of discs with |psi6| > 0.7, and how many samples are flagged as
    crystallised (fraction above :data:`~granular.analysis.order.CRYSTALLISED_FRACTION`)."""
    by: dict[int, list[float]] = {}
    for spec, st in zip(ens.specs, ens.statuses, strict=True):
        if spec.driver != "md" and st.get("psi6_ordered_fraction") is not None:
            by.setdefault(spec.n, []).append(float(st["psi6_ordered_fraction"]))
    return {str(n): {"samples": len(v), "mean_ordered_fraction": float(np.mean(v)),
                     "max_ordered_fraction": float(np.max(v)),
                     "crystallised": int(sum(f > CRYSTALLISED_FRACTION for f in v))}
            for n, v in sorted(by.items())}


def _sample_lines(p: Preset, order: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The summary's lines on the diameters of the samples and their bond order."""
    where = "in a box with walls" if p.boundary == WALLS else "in a periodic cell (no walls)"
    lines = ["", f"Diameters uniform in [{p.size_ratio:g}, 1] (units of the largest diameter; the "
             f"paper's samples have [0.5, 1]), {where}."]
    if order:
        per = "; ".join(f"N = {n}: {100 * o['mean_ordered_fraction']:.1f} % (largest "
                        f"{100 * o['max_ordered_fraction']:.1f} %, {o['crystallised']} of "
                        f"{o['samples']} flagged)" for n, o in order.items())
        lines.append(f"Bond order (docs/preparation.md, \"Crystallisation\"): the mean fraction "
                     f"of discs with |psi6| > {ORDERED_PSI6:g}, per size: {per}; a sample is "
                     f"flagged as crystallised above {100 * CRYSTALLISED_FRACTION:g} %.")
    else:
        lines.append("Bond order: not recorded by these runs.")
    return lines


#: Below this many samples at a size, resampling them misses most of their spread.
FEW_SAMPLES = 5


def _few_samples(scaling: ScalingResult) -> str:
    """A warning naming the sizes with too few samples for honest bootstrap errors."""
    few = [f"N = {n} ({c['samples']})" for n, c in scaling.sizes.items()
           if c["samples"] < FEW_SAMPLES]
    if not few:
        return ""
    return (f" Sizes with fewer than {FEW_SAMPLES} samples: {', '.join(few)}; resampling so few "
            "misses much of their spread, so the error bars are too small "
            "(benchmarks/ensembles/window_null.py measures by how much for the paper "
            "preset's design).")


def _window_line(scaling: ScalingResult) -> list[str]:
    """The summary's line on the growth of the window strain, if it was measured."""
    g, levy = scaling.window_growth, scaling.levy_window_growth
    if g is None or levy is None:
        return []
    return [f"- Window strain: the median Delta eps22 of windows of Delta q = "
            f"{scaling.window_dq:g} grows as N to the power {plus_minus(g.value, g.sigma)}; the "
            f"Lévy argument predicts alpha/mu - beta = {plus_minus(levy.value, levy.sigma)}, and "
            "0 if alpha = beta mu (no size effect at fixed Delta q)."]


#: The smallest size of the paper's ensemble: below it the exponents are not the paper's test.
PAPER_MIN_N = 1024


def _small_sizes(p: Preset) -> list[str]:
    """The summary's warning when every size is below the paper's (the quick preset)."""
    if max(p.sizes) >= PAPER_MIN_N:
        return []
    return [f"**These sizes (N <= {max(p.sizes)}) cannot test the paper's numbers**: its "
            f"ensemble has N = {PAPER_MIN_N} to 4900, and at a few hundred discs the "
            "exponents (mu above all) are far from their large-N values. This run checks "
            "that the pipeline works; the paper preset tests the physics (docs/results.md).",
            ""]
def _verdict(z_stat: float, z_tot: float) -> str:
    """The reading of alpha - beta mu (or of the direct exponent) against 0, from its
    z-scores on the statistical error and on both errors: |z| < 2 is consistent."""
    if not np.isfinite(z_tot):
        return "undecided"
    if abs(z_tot) >= 2:
        return "not consistent with alpha = beta mu"
    if np.isfinite(z_stat) and abs(z_stat) >= 2:
        return ("undecided: not consistent on the statistical error alone, consistent "
                "within the systematic one")
    return "consistent with alpha = beta mu"


def _difference_lines(scaling: ScalingResult) -> list[str]:
    """The summary's lines on alpha - beta mu and on the direct test."""
    e = scaling.alpha_minus_beta_mu
    z_stat, z_tot = z_scores(e)
    out = [f"- alpha - beta mu = {plus_minus(e.value, e.sigma)} (stat) {syst_text(e.syst)} (syst): "
           f"z = {z_stat:.2f} on the statistical error alone, {z_tot:.2f} on both in "
           f"quadrature: {_verdict(z_stat, z_tot)}."]
    r = scaling.rates
    if r is None:
        return out + ["- Direct test: not measured (it needs two sizes with events above a "
                      "common threshold)."]
    c = r.combined
    per_x = "; ".join(f"X = {x:.3g}: {plus_minus(g.value, g.sigma)}"
                      for x, g in zip(r.thresholds, r.growth, strict=True))
    low = min(min(v) for v in r.counts.values())
    local = "; ".join(f"N = {k}: {np.nanmean(v):.3f}" for k, v in local_growth(r.rates).items()
                      if np.isfinite(v).any())
    zc_stat, zc = z_scores(c)
    return out + [
        f"- Direct test (fig6_rates.png): the number of events per unit q with d eps22 > X "
        f"grows as N to the power gamma; {per_x}. Mean over the {len(r.thresholds)} "
        f"threshold(s): gamma = {plus_minus(c.value, c.sigma)} (stat) {syst_text(c.syst)} "
        "(syst, half "
        f"the range over X); alpha - beta mu predicts it, and alpha = beta mu means 0 "
        f"(z = {zc:.2f} on both errors: {_verdict(zc_stat, zc)}). Fewest events above a "
        f"threshold at one size: {low}. Between neighbouring sizes (mean over X): {local}."]


def _tail_lines(scaling: ScalingResult) -> list[str]:
    """The summary's lines on the tail model: choices, Hill curve, likelihood ratios,
    per-size fits."""
    m = scaling.tail_model
    t = scaling.tail
    out = [f"- Tail fit: mu = {plus_minus(t.mu, t.sigma)} (ML error) on {t.n_tail} of {t.n} "
           f"rescaled d eps22 above the KS cut-off x_min = {t.xmin:.3g}."]
    if m is None:
        return out
    ch = ", ".join(f"{k} {v:.3f}" for k, v in m.choices.items())
    out.append(f"- Tail model (fig7_hill.png): mu under each tail choice: {ch}; systematic "
               f"error = half their range = {syst_text(m.syst)}.")
    if m.scan:
        out.append("- Scan of cut-offs, ML mu at x_min(KS) 10^d: " + ", ".join(
            f"d = {r['decades']:+g}: {r['mu']:.3f}" for r in m.scan) + ".")
    if m.hill["top"]:
        out.append("- Hill estimate on the top k values: " + ", ".join(
            f"top {100 * f:g} % (k = {k}): {mu:.3f}" for f, k, mu in m.hill["top"])
            + " (a pure power-law tail gives a plateau).")
    a = m.alternatives
    if a is not None:
        out.append(f"- Likelihood ratios above x_min ({a.n_tail} values), power law against "
                   f"a truncated power law (mu = {a.truncated_mu:.3f}, lambda = "
                   f"{a.truncated_lambda:.3g}): R = {a.r_truncated:.2f} (p = "
                   f"{a.p_truncated:.2g}, Wilks); against a lognormal: R = "
                   f"{a.r_lognormal:.2f} (p = {a.p_lognormal:.2g}, Vuong); R < 0 favours the "
                   "alternative.")
    by = "; ".join(f"N = {n}: {plus_minus(f.mu, f.sigma)} ({f.n_tail} values)"
                   for n, f in scaling.mu_by_size.items())
    out.append(f"- Per-size tail fits (KS cut-off, ML errors): {by}"
               + (f"; drift d mu / d ln N = {plus_minus(m.drift, m.drift_sigma)}."
                  if np.isfinite(m.drift) else "."))
    return out


def _exclusion_line(scaling: ScalingResult, zero_width: Mapping[str, int]) -> str:
    """The summary's count of every event merged or left out, per size."""
    ex = scaling.excluded

    def per(key: str) -> str:
        return ", ".join(str(ex[n][key]) for n in ex)

    merged = ", ".join(str(zero_width.get(str(n), 0)) for n in ex)
    return (f"- Events (N = {', '.join(map(str, ex))}): {per('events')} after merging "
            f"{merged} zero-width event(s) (dq = 0) into the rearrangement before each. Left "
            f"out: d eps22 <= 0: {per('deps22_nonpositive')} (of beta, mu and the PDFs); "
            f"dq = 0 left (kept in the mean of alpha, out of the collapse): {per('dq_zero')}; "
            f"non-finite: {per('nonfinite')}.")


def _summary(p: Preset, results: dict[str, Any], scaling: ScalingResult | None,
             md_note: str, wall_s: float) -> str:
    unfinished = results.get("unfinished", [])
    lines = [f"# granular reproduce: preset `{p.name}`", "",
             f"{p.driver.upper()}: N = {', '.join(map(str, p.sizes))} with "
             f"{', '.join(map(str, p.samples))} samples, q from 0 to {p.q_max:g} in steps of "
             f"{p.dq:g}. MD: " + (", ".join(f"N = {n} ({m} samples)" for n, m in zip(
                 p.md_sizes, p.md_samples, strict=True)) or "none") + f". {md_note}".rstrip(),
             *[f"{name} driver options: `{json.dumps(dict(o), sort_keys=True)}`."
               for name, o in ((p.driver.upper(), p.options), ("MD", p.md_options)) if o],
             *_sample_lines(p, results.get("bond_order", {})),
             "", "## Samples", ""]
    if unfinished:
        lines += [_interim_line(p, unfinished), ""]
    lines += ["| run | samples | done | failed | events |", "|---|---:|---:|---:|---:|"]
    n_fail = 0
    for k, c in results["counts"].items():
        lines.append(f"| {k} | {c['samples']} | {c['done']} | {c['failed']} | {c['events']} |")
        n_fail += c["failed"]
    lines += ["", f"**{n_fail} sample(s) failed.** A failed sample keeps the events it "
              "completed before the failure (see docs/statistics.md)."]
    for f in results["failures"]:
        lines.append(f"- {f['name']} ({f['stage']}, q = {f['q']:.4g}): {f['error']}")
    lines += ["", "## Exponents", "", exponent_table(scaling), *_small_sizes(p)]
    if scaling is None:
        lines.append(f"No scaling analysis: {results['scaling_note']}")
    else:
        g = scaling.gclt_slope
        inv = 1 / scaling.mu.value if scaling.mu.value > 0 else float("nan")
        if len(scaling.sizes) == 1:
            lines.append("- One system size: alpha, beta and the collapse need two or more "
                         "(n/a above); mu and the GCLT slope are from that size alone.")
        else:
            lines += [
                *_difference_lines(scaling),
                *_window_line(scaling),
                f"- Collapse exponents (quantile least squares): alpha = "
                f"{plus_minus(scaling.alpha_collapse.value, scaling.alpha_collapse.sigma)}, beta = "
                f"{plus_minus(scaling.beta_collapse.value, scaling.beta_collapse.sigma)}; mean KS "
                f"distance between sizes after rescaling: dq {scaling.collapse_ks['dq']:.3f}, "
                f"d eps22 {scaling.collapse_ks['deps22']:.3f}."]
        lines += [
            *_tail_lines(scaling),
            _exclusion_line(scaling, results["zero_width_merged"]),
            f"- Generalised CLT: sums of n successive d eps22 grow as n to the power "
            f"{plus_minus(g.value, g.sigma)}; 1/mu = {inv:.3f} (expected equal when mu < 1).",
            f"- Bootstrap: {scaling.n_boot} replicates over samples (seed {scaling.seed})."
            + _few_samples(scaling), ""]
    lines += _against_lines(results)
    lines += ["## Independence of successive increments (Spearman within each size, "
              "combined over sizes)", "",
              "| pair | r | ± | p-value | pairs |", "|---|---:|---:|---:|---:|"]
    for k, c in results["correlations"].items():
        lines.append(f"| {k} | {c['r']:.3f} | {c['sigma']:.3f} | {c['p_value']:.3g} | "
                     f"{c['n']} |")
    fx = results["fixed_dq"]
    lines += ["", f"## Fixed Delta q = {fx['delta_q']:g}", "",
              "| run | windows | with C > 0 | median Delta eps22 | 90 % quantile | mean | "
              "mean C/N |", "|---|---:|---:|---:|---:|---:|---:|"]
    rows = [(f"{drv} N={n}", w) for drv in (p.driver, "md") for n, w in fx[drv].items()]
    rows += [(f"{p.driver} N={n}, Delta q = {fx['wide']['delta_q']:g}", w)
             for n, w in fx["wide"][p.driver].items()]
    for name, w in rows:
        lines.append(f"| {name} | {w['windows']} | "
                     + " | ".join(f"{w[k]:.3g}" for k in WINDOW_STATS) + " |")
    for n, r in fx["gqsm_vs_md_ks"].items():
        line = (f"\nGQSM against MD at N = {n}: KS distance {r['ks']:.3f} "
                f"(p = {r['p_value']:.3g}) over all windows, where MD's quiet windows carry "
                "its elastic strain (about Delta q / K_N) and GQSM's are exactly 0")
        if "ks_rearranging" in r:
            na, nb = r["windows_rearranging"]
            line += (f"; over the windows with C > 0 ({na} GQSM, {nb} MD): KS distance "
                     f"{r['ks_rearranging']:.3f} (p = {r['p_value_rearranging']:.3g})")
        if "above_floor" in r:
            f = r["above_floor"]
            line += (f". Above MD's elastic floor (Delta eps22 > {f['floor']:.3g}, "
                     f"{FLOOR_FACTOR:g} x the "
                     f"median of its windows with C = 0): {100 * f['rigid_fraction']:.1f} % "
                     f"of the GQSM windows and {100 * f['soft_fraction']:.1f} % of MD's, KS "
                     f"distance {f['ks']:.3f} (p = {f['p_value']:.3g}; {f['rigid_windows']} "
                     f"and {f['soft_windows']} windows)")
            c = f["md_lag1"]
            line += (f". Successive MD windows both above that floor: lag-1 Spearman r = "
                     f"{c['r']:.3f} ± {c['sigma']:.3f} (p = {c['p_value']:.3g}, {c['n']} "
                     f"pairs; the paper finds them uncorrelated)")
        lines.append(line + ".")
    lines += ["", "## Figures", ""]
    lines += [f"![{name}]({name}.png)" for name in (
        "fig1_sample", "fig2_staircase", "fig3_dq_pdf", "fig4_deps22_pdf", "fig5_fixed_dq",
        *(["fig6_rates"] if scaling is not None and scaling.rates is not None else []),
        *(["fig7_hill"] if scaling is not None and scaling.tail_model is not None else []))]
    lines += ["", f"Wall time: {wall_s:.0f} s (this invocation).", ""]
    return "\n".join(lines)


def _interim_line(p: Preset, unfinished: Sequence[str]) -> str:
    """The summary's line on the samples left out of an interim report: how many of each
    driver and size, and their names when there are at most ten (all of them are in
    ``results.json``)."""
    specs = p.specs(md=True)
    total = collections.Counter((s.driver, s.n) for s in specs)
    kind = {s.name: (s.driver, s.n) for s in specs}
    left = collections.Counter(kind[name] for name in unfinished)
    per = ", ".join(f"{d} N={n}: {left[d, n]} of {total[d, n]}" for d, n in sorted(left))
    names = f": {', '.join(unfinished)}" if len(unfinished) <= 10 else (
        " (their names are in results.json, under `unfinished`)")
    return (f"**Interim report**: {len(unfinished)} sample(s) of the preset have not "
            f"finished and are left out ({per}){names}.")


def read_scaling(report: str | Path) -> dict[str, Any]:
    """The ``scaling`` record of the report in folder ``report`` (its ``results.json``);
    InputError when there is none."""
    path = Path(report) / "results.json"
    try:
        results = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{report}: no report there (no results.json); make one with "
                         "granular reproduce ... --finished-only") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable report ({exc})") from None
    return dict(check_scaling(results.get("scaling") if isinstance(results, dict) else None,
                              f"the report in {report}"))


def _against_lines(results: Mapping[str, Any]) -> list[str]:
    """The summary's section with this ensemble's exponents beside another report's."""
    a = results.get("against")
    if not a:
        return []
    if not a["differences"]:
        return [f"## Against {a['report']}", "", "No comparison: this ensemble has no "
                "exponents (no scaling analysis, above).", ""]
    rows = [Difference(**{k: v for k, v in d.items() if k != "z"}) for d in a["differences"]]
    return [f"## Against {a['report']}", "",
            contrast_table(rows, a["this"], Path(a["report"]).name),
            "Differences are this ensemble minus the other. Their statistical error "
            "combines the two bootstrap errors (independent samples); the paired "
            "systematic error takes each choice of alpha, beta and mu in both ensembles "
            "at once (docs/statistics.md, \"Two ensembles compared\"); the last two "
            "rows have statistical errors only.", ""]


def _check_run_options(finished_only: bool, archive: str | Path | None, park: bool,
                       stop_after: float | None, retry_failed: bool) -> None:
    """InputError for options of :func:`reproduce` that contradict each other or are out
    of range."""
    if park and archive is None:
        raise InputError("park needs an archive to park the stopped runs in")
    if stop_after is not None:
        if finished_only:
            raise InputError("stop_after stops runs, and finished_only runs none")
        if isinstance(stop_after, bool) or not (
                isinstance(stop_after, (int, float)) and np.isfinite(stop_after)
                and stop_after > 0):
            raise InputError(f"stop_after must be a positive number of seconds, got "
                             f"{stop_after!r}")
    if retry_failed and finished_only:
        raise InputError("retry_failed runs the failed samples again, and finished_only "
                         "runs none")


def reproduce(p: Preset, out: str | Path, *, workers: int | None = None,
              scheduler: str | Any | None = None, progress: bool = True,
              on_done: Callable[[dict[str, Any]], None] | None = None,
              finished_only: bool = False, archive: str | Path | None = None,
              park: bool = False, stop_after: float | None = None,
              retry_failed: bool = False, analysers: Sequence[str] = (),
              reference: str | Path | None = None,
              against: str | Path | None = None) -> Report | None:
    """Run the ensemble of preset ``p`` into ``out/ensemble`` and write the report in ``out``
    (with ``finished_only``: run nothing, report on the samples that have finished).

    ``archive``: a folder (:mod:`granular.io.archive`) whose finished runs count as
    finished here, and to which every run finished here is added as it ends; its parked
    runs resume here. ``park``: also park there the logs of the runs stopped here (those
    that ``stop_after`` stopped, when it stops them; with ``finished_only``, the runs
    killed earlier).
    ``stop_after``: seconds of wall time after which the runs in flight commit a
    checkpoint and stop, and no sample starts; the report then covers the samples
    finished so far (None is returned if there is none yet). The same call later goes
    on where they stopped. A SIGTERM inside :func:`~granular.run_control.sigterm_stops`
    (as ``granular reproduce`` runs it) stops the runs in the same way at any time.
    ``retry_failed``: first remove the failed runs (here and in the archive,
    :func:`~granular.ensemble.forget_failed`), so that they run again, after a fix.
    ``analysers``: analyser specs (:mod:`granular.analysis.specs`) attached to every run
    that runs here; their results go beside each run's log in ``out/ensemble/runs``.

    With ``p.driver == "asd"`` the report adds the section of :mod:`granular.asdreport`:
    first the unloading tests of the first ``p.unload_samples`` seeds of each size are
    run (within ``stop_after``; with ``finished_only`` only those made before are read),
    and ``reference``, the GQSM archive of the same samples, gives GQSM's figures beside
    the ASD's.

    ``against``: the folder of an earlier report (its ``results.json``) of another
    ensemble; the summary adds this ensemble's exponents beside that one's and their
    differences, with paired systematic errors (:mod:`granular.analysis.contrast`)."""
    t0 = time.perf_counter()
    _check_run_options(finished_only, archive, park, stop_after, retry_failed)
    other = read_scaling(against) if against is not None else None
    if reference is not None and not Path(reference).is_dir():
        raise InputError(f"reference archive {reference} is not a folder")
    analysers = analyser_specs.check(analysers)
    md = md_available()
    want_md = any(m > 0 for m in p.md_samples)
    md_note = "" if md or not want_md else (
        "The MD comparison was skipped: no driver named 'md' is registered "
        "(granular.drivers.available()).")
    out = Path(out)
    specs = p.specs(md and want_md)
    on_done = _exchange(specs, out, archive, park=park, finished_only=finished_only,
                        retry_failed=retry_failed, progress=progress, on_done=on_done)
    stop = Deadline.after(stop_after) if stop_after else Deadline.never()
    unloading = []
    if p.driver == "asd":  # the unloading tests first: a bounded run makes them at once
        check_drivers(specs)
        unloading = unloading_results(specs, out / "ensemble", p.unload_samples,
                                      archive=archive, run=not finished_only, stop=stop)
    if finished_only:
        ens = finished_ensemble(specs, out / "ensemble")
    else:  # run_ensemble checks the drivers and options before it makes out/ensemble
        ens = run_ensemble(specs, out / "ensemble", workers=workers, scheduler=scheduler,
                           progress=progress, on_done=on_done, analysers=analysers, stop=stop)
        if ens.unfinished:
            ens = _after_the_stop(ens, specs, out, archive, park, stop_after)
            if ens is None:
                return None
    results, scaling, gq, gw, mw = analyse(ens, p)
    results["md_note"] = md_note
    done = {s.name for s in ens.specs}
    results["unfinished"] = [s.name for s in specs if s.name not in done]
    if other is not None:
        results["against"] = {"report": str(against), "this": out.name, "differences": [
            d.to_dict() for d in contrast(scaling.to_dict(), other)] if scaling else []}
    asd = _asd_section(ens, p, gq, unloading, reference) if p.driver == "asd" else None
    if asd is not None:
        results["asd"] = asd[0]
    # one report at a time in ``out`` (another process on the folder may be writing its
    # own), and the text files written whole: a crash leaves the last whole report
    with Claim(out / "report", wait=True):
        figures = _figures(out, p, ens, gq, scaling, gw, mw)
        if asd is not None:
            figures.append(asdreport.figure(asd[0], out / "fig8_asd.png"))
        replace_with(out / "results.json", json.dumps(results, indent=1, sort_keys=True,
                                                      default=_json).encode())
        replace_with(out / "exponents.md", exponent_table(scaling).encode())
        wall = time.perf_counter() - t0
        text = _summary(p, results, scaling, md_note, wall)
        if asd is not None:
            text += "\n".join(asdreport.summary_lines(asd[0], scaling, asd[1]))
        replace_with(out / "summary.md", text.encode())
    return Report(out, p, ens, results, figures, wall)


def _figures(out: Path, p: Preset, ens: EnsembleResult, gq: Sequence[SampleIncrements],
             scaling: ScalingResult | None, gw: dict[int, Windows],
             md_windows: dict[int, Windows]) -> list[Path]:
    """The report's figures (:func:`granular.analysis.figures.all_figures`), the sample
    and staircase those of the largest GQSM sample; none without GQSM samples."""
    if not gq:
        return []
    big = max(gq, key=lambda s: (s.n, -s.seed))
    packing = load_or_prepare(ens.out, SampleSpec(big.n, big.seed, size_ratio=p.size_ratio,
                                                  boundary=p.boundary))
    nan = float("nan")
    return all_figures(out, packing=packing, stair=big, samples=gq,
                       alpha=scaling.alpha.value if scaling else nan,
                       beta=scaling.beta.value if scaling else nan,
                       mu=scaling.mu.value if scaling else nan, n_ref=p.n_ref,
                       gqsm_windows=gw, md_windows=md_windows, delta_q=p.delta_q,
                       rates=scaling.rates if scaling else None,
                       tail_model=scaling.tail_model if scaling else None)


def _exchange(specs: Sequence[SampleSpec], out: Path, archive: str | Path | None, *,
              park: bool, finished_only: bool, retry_failed: bool, progress: bool,
              on_done: Callable[[dict[str, Any]], None] | None
              ) -> Callable[[dict[str, Any]], None] | None:
    """Before :func:`reproduce` runs: forget the failed runs (``retry_failed``), take the
    archive's runs and give it this folder's; returns ``on_done`` extended to add each
    run to the archive as it ends."""
    if retry_failed or archive is not None:
        check_drivers(specs)  # bad options fail before anything is written or removed
    if retry_failed:
        again = forget_failed(specs, out / "ensemble", archive)
        if progress:
            print(f"granular reproduce: {len(again)} failed run(s) to run again"
                  + (f": {', '.join(again)}" if again else ""), file=sys.stderr)
    if archive is not None:
        # parked when nothing more runs here: now, or when the stop comes
        done = sync_archive(specs, out / "ensemble", archive, park=park and finished_only)
        if progress:
            print(f"granular reproduce: archive {archive}: {len(done.imported)} run(s) taken "
                  f"from it, {len(done.exported)} added to it", file=sys.stderr)
        if done.running:
            print(f"granular reproduce: not parked, still running in another process: "
                  f"{', '.join(done.running)}", file=sys.stderr)
        by_name = {s.name: s for s in specs}
        user_done = on_done

        def on_done(status: dict[str, Any]) -> None:
            sync_archive([by_name[status["name"]]], out / "ensemble", archive)
            if user_done is not None:
                user_done(status)
    return on_done


def _asd_section(ens: EnsembleResult, p: Preset, samples: Sequence[SampleIncrements],
                 unloading: Sequence[Any], reference: str | Path | None
                 ) -> tuple[dict[str, Any], ScalingResult | None]:
    """The ASD section (:func:`granular.asdreport.analyse_asd`) of the finished runs, with
    GQSM's runs of the same samples from the archive ``reference`` (if given)."""
    ref, missing = asdreport.reference_samples(ens.specs, reference) \
        if reference is not None else ([], [])
    return asdreport.analyse_asd(samples, ref, unloading, n_boot=p.n_boot, n_ref=p.n_ref,
                                 missing=missing,
                                 reference_dir=str(reference) if reference else None)


def _after_the_stop(ens: EnsembleResult, specs: Sequence[SampleSpec], out: Path,
                    archive: str | Path | None, park: bool,
                    stop_after: float | None) -> EnsembleResult | None:
    """Say what ``stop_after`` left unfinished, and which runs another process holds,
    park the stopped runs (with ``park``), and return the finished part of ``ens``
    (None if nothing has finished)."""
    stopped = [s["name"] for s in ens.unfinished if s["status"] == "stopped"]
    elsewhere = [s["name"] for s in ens.unfinished if s["status"] == "running"]
    if len(elsewhere) < len(ens.unfinished):
        why = "on SIGTERM" if terminated() else f"after {stop_after or 0:.0f} s"
        print(f"granular reproduce: stopped {why}: {len(stopped)} run(s) "
              f"stopped at a checkpoint ({', '.join(stopped) or 'none'}), "
              f"{len(ens.unfinished) - len(stopped) - len(elsewhere)} not started; the same "
              "command goes on", file=sys.stderr)
    if elsewhere:
        print(f"granular reproduce: {len(elsewhere)} run(s) left to the process that is "
              f"running them: {', '.join(elsewhere)}", file=sys.stderr)
    if park:
        parked = sync_archive(specs, out / "ensemble", archive, park=True)
        print(f"granular reproduce: archive {archive}: {len(parked.exported)} run(s) added "
              "or parked", file=sys.stderr)
    kept = [(spec, st) for spec, st in zip(ens.specs, ens.statuses, strict=True)
            if st["status"] in FINISHED]
    if not kept:
        return None
    return EnsembleResult(ens.out, [spec for spec, _ in kept], [st for _, st in kept])


def _json(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot store {type(obj).__name__} as JSON")


def parse_ints(text: str, what: str) -> tuple[int, ...]:
    """``"64,100,144"`` as a tuple of ints (InputError naming ``what`` otherwise)."""
    try:
        out = tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise InputError(f"{what} must be comma-separated integers, got {text!r}") from None
    return out


def per_size(counts: Sequence[int], n_sizes: int) -> tuple[int, ...]:
    """``counts`` as one count per size: a single count stands for all ``n_sizes`` sizes."""
    counts = tuple(counts)
    return counts * n_sizes if len(counts) == 1 else counts


def custom(base: Preset, *, sizes: Sequence[int] | None = None,
           samples: Sequence[int] | None = None, **fields: Any) -> Preset:
    """``base`` with other sizes and counts (one count for all sizes is accepted)."""
    if sizes is not None:
        sizes = tuple(sizes)
        if samples is None:
            raise InputError("--sizes needs --samples (one count, or one per size)")
        fields.update(sizes=sizes, samples=per_size(samples, len(sizes)),
                      name=f"{base.name}-custom")
    elif samples is not None:
        fields.update(samples=per_size(samples, len(base.sizes)), name=f"{base.name}-custom")
    return replace(base, **{k: v for k, v in fields.items() if v is not None})
