"""What ``granular reproduce --driver asd`` adds to the report: ASD on the preset's
samples beside GQSM's runs of the same samples, the running mean of d eps22, and the
unloading test.

Within the ASD (docs/asd.md) the paper states that the strain increments have a finite
mean and that unloading retraces the loading path. The report measures both:

* **Running mean** (:mod:`granular.analysis.mean`): per size, the mean of d eps22 over
  the first m samples (seed order) at m = 1, 2, 4, ..., and its log-log growth with
  their number of events (0 for a finite mean, 1/mu - 1 for mu < 1); the same for
  GQSM's runs of the same samples, read from a reference archive (``reference``: the GQSM archive of
  the same preset, e.g. ``results/paper``).
* **Tail and scaling**: the ASD's alpha, beta and mu (the report's exponent table) beside
  GQSM's, fitted by the same estimators on the same samples.
* **Unloading** (:func:`granular.unloading.unloading_test`): the first ``unload_samples``
  seeds of each size are loaded to q_max and unloaded to 0 on the same grid; the
  largest |eps22 up - eps22 down| is reported. Each result is written to
  ``out/ensemble/unloading/{name}.json`` and to the archive as
  ``{name}.unloading.json``, so an archive carries it with the runs.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from granular.analysis import mean as running
from granular.analysis.increments import SampleIncrements, merge_zero_width
from granular.analysis.scaling import ScalingResult, scaling_analysis
from granular.atomic_write import replace_with
from granular.ensemble import SampleSpec, archive_file, load_or_prepare
from granular.errors import FileFormatError, InputError
from granular.io import archive as arc
from granular.unloading import UnloadingResult, unloading_test

#: The driver whose runs of the same samples are the reference.
REFERENCE = "gqsm"


def reference_spec(spec: SampleSpec) -> SampleSpec:
    """The GQSM run (default options) of the sample and loading of ``spec``."""
    return SampleSpec(spec.n, spec.seed, REFERENCE, spec.q_max, spec.dq,
                      size_ratio=spec.size_ratio, boundary=spec.boundary)


def reference_samples(specs: Sequence[SampleSpec], reference: str | Path
                      ) -> tuple[list[SampleIncrements], list[str]]:
    """(increments of the GQSM runs of ``specs``' samples found in the archive
    ``reference``, with zero-width events merged as in the report; names of the
    runs not found there). InputError if the folder does not exist or a run found
    there was loaded otherwise (q_max, dq)."""
    reference = Path(reference)
    if not reference.is_dir():
        raise InputError(f"reference archive {reference} is not a folder")
    found, missing = [], []
    for spec in specs:
        ref = reference_spec(spec)
        path = archive_file(reference, ref)
        if not path.exists():
            missing.append(ref.name)
            continue
        status, inc = arc.read_archived(path)
        for key in ("q_max", "dq"):
            if not np.isclose(float(status.get(key, np.nan)), getattr(ref, key), rtol=1e-12):
                raise InputError(f"{path}: {key} = {status.get(key)}, but the runs compared "
                                 f"with it have {getattr(ref, key)}")
        if inc is not None:
            inc.seed = spec.seed
            found.append(merge_zero_width(inc)[0])
    return found, missing


def unloading_specs(specs: Sequence[SampleSpec], count: int) -> list[SampleSpec]:
    """The first ``count`` seeds of each size of ``specs`` (smallest size first)."""
    by: dict[int, list[SampleSpec]] = {}
    for spec in sorted(specs, key=lambda s: (s.n, s.seed)):
        by.setdefault(spec.n, []).append(spec)
    return [s for n in sorted(by) for s in by[n][:max(count, 0)]]


def unloading_file(folder: str | Path, spec: SampleSpec) -> Path:
    """Where the unloading test of ``spec`` is kept in an archive folder."""
    return Path(folder) / f"{spec.name}.unloading.json"


def _read(path: Path, spec: SampleSpec) -> UnloadingResult | None:
    """The result in ``path`` (None if absent). InputError if it was made with another
    loading or other driver options than ``spec``'s: a folder holds one set of options
    per driver, as for the runs."""
    if not path.exists():
        return None
    try:
        r = UnloadingResult.from_dict(json.loads(path.read_text()))
    except (ValueError, KeyError, TypeError) as exc:
        raise FileFormatError(f"{path}: not an unloading result ({exc})") from None
    same = (r.driver, r.n, r.seed) == (spec.driver, spec.n, spec.seed) and \
        np.isclose(r.q_max, spec.q_max) and np.isclose(r.dq, spec.dq) and \
        r.driver_options == dict(spec.driver_options)
    if not same:
        raise InputError(f"{path} was made with q_max = {r.q_max}, dq = {r.dq} and driver "
                         f"options {r.driver_options}, not those of {spec.name} (q_max = "
                         f"{spec.q_max}, dq = {spec.dq}, options {dict(spec.driver_options)})"
                         "; give another --out or --archive")
    return r


def _write(r: UnloadingResult, paths: Sequence[Path]) -> None:
    data = json.dumps(r.to_dict(), sort_keys=True).encode()
    for path in paths:
        path.parent.mkdir(parents=True, exist_ok=True)
        replace_with(path, data)


def unloading_results(specs: Sequence[SampleSpec], out: str | Path, count: int, *,
                      archive: str | Path | None = None, run: bool = True,
                      stop: Callable[[], bool] | None = None) -> list[UnloadingResult]:
    """The unloading tests of :func:`unloading_specs` (``count`` per size): read from
    ``out/unloading`` or ``archive``, else (with ``run``, until ``stop()``) run on the
    prepared packing of the ensemble folder ``out`` and written to both. A test that
    ``stop`` ended is not kept (it starts again next time)."""
    out, stop = Path(out), stop or (lambda: False)
    done = []
    for spec in unloading_specs(specs, count):
        here = unloading_file(out / "unloading", spec)
        there = unloading_file(archive, spec) if archive is not None else None
        r = _read(here, spec) or (_read(there, spec) if there is not None else None)
        if r is None and run and not stop():
            r = unloading_test(load_or_prepare(out, spec), spec.q_max, spec.dq,
                               driver=spec.driver, driver_options=spec.driver_options,
                               seed=spec.seed, stop=stop)
            if not r.completed:
                continue
        if r is None:
            continue
        _write(r, [p for p in (here, there) if p is not None and _read(p, spec) is None])
        done.append(r)
    return done


def _scaling(samples: Sequence[SampleIncrements], n_boot: int, n_ref: int
             ) -> tuple[ScalingResult | None, str]:
    """The scaling analysis of ``samples`` (None and the reason if it cannot be made)."""
    if not samples:
        return None, "no sample"
    try:
        return scaling_analysis(samples, n_boot=n_boot, seed=0, n_ref=n_ref), ""
    except InputError as exc:
        return None, str(exc)


def analyse_asd(samples: Sequence[SampleIncrements], reference: Sequence[SampleIncrements],
                unloading: Sequence[UnloadingResult], *, n_boot: int, n_ref: int,
                missing: Sequence[str] = (), reference_dir: str | None = None
                ) -> tuple[dict[str, Any], ScalingResult | None]:
    """The ASD section of results.json, and the scaling analysis of the GQSM reference
    (same estimators, on the samples of ``samples`` that have a GQSM run)."""
    seeds = {(s.n, s.seed) for s in samples}
    paired = [s for s in reference if (s.n, s.seed) in seeds]
    ref_scaling, note = _scaling(paired, n_boot, n_ref) if reference_dir else (None, "")
    return {
        "running_mean": {str(n): c.to_dict()
                         for n, c in running.by_size(samples, n_boot).items()},
        "reference": {
            "archive": reference_dir, "driver": REFERENCE, "samples": len(paired),
            "missing": list(missing),
            "running_mean": {str(n): c.to_dict()
                             for n, c in running.by_size(paired, n_boot).items()},
            "scaling": ref_scaling.to_dict() if ref_scaling is not None else None,
            "scaling_note": note},
        "unloading": [r.to_dict() for r in unloading],
    }, ref_scaling


def _est(e: Any) -> str:
    if e is None or not np.isfinite(e.value):
        return "n/a"
    syst = f" ± {e.syst:.3f}" if np.isfinite(e.syst) else ""
    return f"{e.value:.3f} ± {e.sigma:.3f}{syst}"


def _mean_rows(res: Mapping[str, Any]) -> list[str]:
    """The summary's table of the running mean per size, ASD and GQSM."""
    rows = ["| run | samples | events | mean d eps22 ± bootstrap | median | mean / median | "
            "growth over samples | mean over the first m = 1, 2, 4, ... samples |",
            "|---|---:|---:|---:|---:|---:|---:|---|"]
    for label, block in (("asd", res["running_mean"]),
                         (REFERENCE, res["reference"]["running_mean"])):
        for n, c in block.items():
            by = ", ".join(f"{m:.3g}" for m in c["by_samples"])
            rows.append(f"| {label} N={n} | {c['samples']} | {c['events']} | "
                        f"{c['mean']:.4g} ± {c['sigma']:.2g} | {c['median']:.3g} | "
                        f"{c['mean_over_median']:.3g} | {c['growth']:.3f} | {by} |")
    return rows


def _unloading_rows(res: Mapping[str, Any]) -> list[str]:
    rows = ["| sample | events loading | events unloading | max abs(eps22 up - down) | "
            "eps22 back at q = 0 | largest eps22 | event q: farthest from the other half | CPU s |",
            "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in res["unloading"]:
        if r.get("failure"):
            rows.append(f"| {r['driver']}-N{r['n']}-s{r['seed']} | {r['events_up']} | "
                        f"{r['events_down']} | failed: {r['failure']} | | | | "
                        f"{r['cpu_s']:.0f} |")
            continue
        rows.append(f"| {r['driver']}-N{r['n']}-s{r['seed']} | {r['events_up']} | "
                    f"{r['events_down']} | {r['max_difference']:.3g} | "
                    f"{r['back_at_zero']:.3g} | {r['max_eps22']:.3g} | "
                    f"{r['max_event_q_difference']:.3g} | {r['cpu_s']:.0f} |")
    return rows


def summary_lines(res: Mapping[str, Any], scaling: ScalingResult | None,
                  ref_scaling: ScalingResult | None) -> list[str]:
    """The ASD section of summary.md."""
    ref = res["reference"]
    lines = ["## ASD on the same samples as GQSM", "",
             "The exponent table above sets the ASD beside the paper's values, which are "
             "GQSM's; here it is set beside GQSM's runs of the same samples.", ""]
    if ref["archive"]:
        lines.append(f"GQSM reference: archive `{ref['archive']}`, {ref['samples']} runs of "
                     f"the same samples" + (f"; not found there: {', '.join(ref['missing'])}"
                                            if ref["missing"] else "") + ".")
    else:
        lines.append("No GQSM reference (give the GQSM archive of the same samples with "
                     "--reference).")
    lines += ["", "| exponent | ASD ± stat ± syst | GQSM, same samples |", "|---|---:|---:|"]
    for key in ("alpha", "beta", "mu", "beta_mu"):
        a = getattr(scaling, key) if scaling is not None else None
        g = getattr(ref_scaling, key) if ref_scaling is not None else None
        lines.append(f"| {key.replace('_', ' ')} | {_est(a)} | {_est(g)} |")
    if scaling is not None:
        t = scaling.tail
        lines += ["", f"ASD tail: mu = {t.mu:.3f} (ML error {t.sigma:.3f}) on {t.n_tail} of "
                  f"{t.n} rescaled d eps22 above x_min = {t.xmin:.3g}; a finite mean needs "
                  "mu > 1."]
    lines += ["", "### Running mean of d eps22", "",
              "Per size, in seed order: the mean of d eps22 over the events of the first "
              "m samples, and the growth, the slope of its logarithm against that of "
              "their number of events (m = 1, 2, 4, ..., all; four samples at least). At "
              "one N it settles for any tail (a sample's increments add up to its finite "
              "strain at q_max); the ratio of the mean to the median of the positive "
              "d eps22 is what grows with N when mu < 1.", "", *_mean_rows(res), "",
              "### Unloading", "",
              "Loaded from q = 0 to q_max and unloaded to 0 in the same steps; the strain "
              "compared at every q of the grid.", ""]
    lines += _unloading_rows(res) if res["unloading"] else ["No unloading test in this report."]
    return [*lines, ""]


def figure(res: Mapping[str, Any], path: Path) -> Path:
    """``fig8_asd.png``: the mean of d eps22 over the first m samples against their number
    of events (ASD solid, GQSM dashed, one colour per size) and the last unloading
    test's eps22(q) on loading and on unloading."""
    from granular.analysis.figures import pyplot

    plt = pyplot()

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for i, n in enumerate(res["running_mean"]):
        for block, style, label in ((res["running_mean"], "-", "ASD"),
                                    (res["reference"]["running_mean"], "--", "GQSM")):
            c = block.get(n)
            if c and c["events_by_samples"]:
                ax.plot(c["events_by_samples"], c["by_samples"], style, marker="o",
                        color=f"C{i}", label=f"{label} N = {n}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("events of the first m = 1, 2, 4, ... samples")
    ax.set_ylabel("mean d eps22 over them")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    done = [r for r in res["unloading"] if r["q"]]
    if done:
        r = done[-1]
        ax2.plot(r["q"], r["eps22_up"], "-", label="loading")
        ax2.plot(r["q"], r["eps22_down"], "--", label="unloading")
        ax2.set_title(f"N = {r['n']}, seed {r['seed']}: max difference "
                      f"{r['max_difference']:.2g}", fontsize=9)
        ax2.legend(fontsize=8)
    ax2.set_xlabel("q / p")
    ax2.set_ylabel("eps22")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
