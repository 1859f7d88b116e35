"""Run drivers on the same samples and compare them: ASD vs GQSM staircases
(:func:`compare_drivers`), and the fixed-increment study of GQSM vs MD
(:func:`compare_increments`).

Every run goes through the run flow of ``granular run`` (:func:`granular.run.run_one`:
:class:`~granular.env.BiaxialEnv` stepped by dq, any registered loading path) with an
increment analyser attached: :class:`~granular.analysis.increments.Increments` (per
event) for the staircases, :class:`~granular.analysis.fixed.StepIncrements` (per step)
for the fixed increments. :func:`compare_drivers` records every event (q, dq since the
previous event, d eps22, the number c of contacts lost), the CPU time of each driver
and any :class:`~granular.errors.ConvergenceError`, then writes ``comparison.png`` and
``comparison.json`` into ``out_dir``. Given analyser specs, each run also writes its
event log ``out_dir/runs/<label>-<k>.h5`` and the analysers' results beside it.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from granular.analysis.fixed import StepIncrements
from granular.analysis.increments import Increments, SampleIncrements
from granular.events import Observer
from granular.packing import Packing
from granular.registry import parse_spec
from granular.run import RunOutcome, RunSettings, run_one


@dataclass
class DriverRecord:
    """Everything recorded for one driver over all samples.

    ``q``, ``dq``, ``deps22``, ``c`` one entry per event (all samples
    concatenated; ``sample`` says which); ``staircase`` the (q, eps22) points of
    the first sample (step ends and events); ``cpu_s`` the process time spent in
    the driver; ``failures`` one dict per sample that raised.
    """

    name: str
    q: list[float] = field(default_factory=list)
    dq: list[float] = field(default_factory=list)
    deps22: list[float] = field(default_factory=list)
    c: list[int] = field(default_factory=list)
    sample: list[int] = field(default_factory=list)
    staircase: list[tuple[float, float]] = field(default_factory=list)
    cpu_s: float = 0.0
    failures: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """Summary numbers (JSON-ready)."""
        n = len(self.q)
        return {"events": n,
                "mean_dq": float(np.mean(self.dq)) if n else None,
                "mean_deps22": float(np.mean(self.deps22)) if n else None,
                "max_c": int(max(self.c)) if n else None,
                "cpu_s": float(self.cpu_s),
                "cpu_s_per_event": float(self.cpu_s / n) if n else None,
                "failures": list(self.failures)}


@dataclass(kw_only=True)
class _Study:
    """What every comparison writes and on what: the figure, the JSON, the samples and
    the load steps."""

    png: Path
    json: Path
    n_samples: int
    q_max: float
    dq: float
    #: Event logs and analyser results of the runs, when analyser specs were given.
    written: list[Path] = field(default_factory=list)


@dataclass(kw_only=True)
class ComparisonResult(_Study):
    """What :func:`compare_drivers` returns: per-driver records and the files written."""

    records: dict[str, DriverRecord]

    def summary(self) -> dict[str, dict[str, Any]]:
        """Per-driver summary numbers."""
        return {name: rec.summary() for name, rec in self.records.items()}

    def table(self) -> str:
        """A short plain-text table of the summary."""
        head = f"{'driver':8s} {'events':>7s} {'mean dq':>10s} {'mean deps22':>12s} " \
               f"{'max c':>6s} {'CPU s':>8s} {'failures':>8s}"
        lines = [head]
        for name, s in self.summary().items():
            def fmt(v: Any, spec: str) -> str:
                return "-" if v is None else format(v, spec)
            lines.append(f"{name:8s} {s['events']:7d} {fmt(s['mean_dq'], '10.3e')} "
                         f"{fmt(s['mean_deps22'], '12.3e')} {fmt(s['max_c'], '6d')} "
                         f"{s['cpu_s']:8.2f} {len(s['failures']):8d}")
        return "\n".join(lines)


def _run(spec: str, packing: Packing, k: int, observer: Observer, q_max: float, dq: float,
         loading: str, analysers: Sequence[str], out_dir: Path | None
         ) -> tuple[RunOutcome, float, list[Path]]:
    """Run driver ``spec`` on sample ``k`` with ``observer`` attached (and, given analyser
    specs, an event log ``out_dir/runs/<label>-<k>.h5`` with their results beside it):
    (outcome, CPU seconds, files written). A driver failure, at the reset too, is the
    outcome's ``failure``."""
    label, name, options = parse_spec(spec)
    log = None
    if analysers:
        log = Path(out_dir) / "runs" / f"{label.replace(':', '_').replace('=', '-')}-{k}.h5"
        log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.process_time()
    outcome = run_one(packing, RunSettings(name, options, loading, None, q_max, dq), log,
                      overwrite=True, analysers=analysers, observers=[observer],
                      checkpoint_every_s=math.inf, record_errors=True)
    written = [] if log is None else [log, *outcome.written]
    return outcome, time.process_time() - t0, written


def _failure(outcome: RunOutcome, k: int) -> dict[str, Any]:
    """The record of a run that ended in a driver failure: sample, q where the driver
    stopped, the error's type and message."""
    error, _, message = str(outcome.failure).partition(": ")
    return {"sample": k, "q": float(outcome.env.q), "error": error, "message": message}


def _staircase(s: SampleIncrements) -> list[tuple[float, float]]:
    """(q, eps22) after every event and every step of ``s``, in order, from (0, 0): the
    events of a step (q in (q_{k-1}, q_k]) come before its end."""
    eps = s.steps_eps22[0] + np.cumsum(s.columns["deps22"])
    points = [(float(q), 0, float(e)) for q, e in zip(s.columns["q"], eps, strict=True)]
    points += [(float(q), 1, float(e)) for q, e in zip(s.steps_q[1:], s.steps_eps22[1:],
                                                         strict=True)]
    points.sort(key=lambda p: (p[0], p[1]))
    return [(float(s.steps_q[0]), float(s.steps_eps22[0]))] + [(q, e) for q, _, e in points]


def _add_events(rec: DriverRecord, s: SampleIncrements, k: int, keep_staircase: bool) -> None:
    """The events of sample ``k`` (an :class:`Increments` sample) into ``rec``."""
    cols = s.columns
    rec.q += [float(x) for x in cols["q"]]
    rec.dq += [float(x) for x in cols["dq"]]
    rec.deps22 += [float(x) for x in cols["deps22"]]
    rec.c += [int(x) for x in cols["c"]]
    rec.sample += [k] * s.n_events
    if keep_staircase:
        rec.staircase += _staircase(s)


def _log_hist(ax: Any, data: dict[str, np.ndarray], xlabel: str) -> None:
    pos = [v[v > 0] for v in data.values()]
    pos_all = np.concatenate(pos) if pos else np.array([])
    if pos_all.size:
        lo, hi = pos_all.min(), pos_all.max()
        if hi <= lo:
            hi = lo * 10.0
        bins = np.logspace(np.log10(lo), np.log10(hi), 20)
        ax.hist([v for v in pos], bins=bins, label=list(data), density=False)
        ax.set_xscale("log")
        ax.legend()
    ax.set_xlabel(xlabel)
    ax.set_ylabel("events")


def _plot(records: dict[str, DriverRecord], path: Path) -> None:
    from granular.analysis.figures import pyplot

    plt = pyplot()

    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5))
    ax = axes[0, 0]
    for name, rec in records.items():
        if rec.staircase:
            s = np.array(rec.staircase)
            ax.step(s[:, 1], s[:, 0], where="post", label=name)
    ax.set_xlabel(r"$\varepsilon_{22}$")
    ax.set_ylabel("q / p")
    ax.set_title("staircases, first sample")
    ax.legend()

    _log_hist(axes[0, 1], {n: np.asarray(r.dq) for n, r in records.items()}, "dq per event")
    axes[0, 1].set_title("distribution of dq")
    _log_hist(axes[0, 2], {n: np.abs(np.asarray(r.deps22)) for n, r in records.items()},
              r"$|\Delta\varepsilon_{22}|$ per event")
    axes[0, 2].set_title(r"distribution of $\Delta\varepsilon_{22}$")

    ax = axes[1, 0]
    for name, rec in records.items():
        if rec.deps22:
            d = np.asarray(rec.deps22)
            ax.plot(np.arange(1, d.size + 1), np.cumsum(d) / np.arange(1, d.size + 1),
                    label=name)
    ax.set_xlabel("number of events")
    ax.set_ylabel(r"running mean of $\Delta\varepsilon_{22}$")
    ax.set_title("running mean")
    if any(rec.deps22 for rec in records.values()):  # no events (an isotropic load): no lines
        ax.legend()

    ax = axes[1, 1]
    cmax = max([max(r.c) for r in records.values() if r.c] or [1])
    bins = np.arange(0.5, cmax + 1.5)
    ax.hist([np.asarray(r.c) for r in records.values()], bins=bins, label=list(records))
    ax.set_xlabel("c = contacts lost per event")
    ax.set_ylabel("events")
    ax.set_title("c per event")
    ax.legend()

    ax = axes[1, 2]
    names = list(records)
    ax.bar(names, [records[n].cpu_s for n in names])
    ax.set_ylabel("CPU time (s)")
    ax.set_title("CPU time")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def compare_drivers(packings: Sequence[Any], q_max: float = 0.2, dq: float = 1e-3,
                    drivers: Sequence[str] = ("asd", "gqsm"),
                    out_dir: str | Path = "comparison", *, loading: str = "biaxial",
                    analysers: Sequence[str] = ()) -> ComparisonResult:
    """Load each packing along ``loading`` (registry name; biaxial by default) to ``q_max``
    (steps ``dq``) with each driver spec (``NAME[:KEY=VALUE...]``); write the plots.

    Returns a :class:`ComparisonResult`; writes ``out_dir/comparison.png`` and
    ``out_dir/comparison.json``. A driver failing on a sample is recorded in its
    ``failures`` (the events before the failure are kept) and the run goes on.
    ``analysers``: specs of analysers attached to every run, with an event log
    (``out_dir/runs``; the files are in ``written``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    records = {spec: DriverRecord(spec) for spec in drivers}
    written: list[Path] = []
    for k, packing in enumerate(packings):
        for spec, rec in records.items():
            inc = Increments()
            outcome, cpu, files = _run(spec, packing, k, inc, float(q_max), float(dq),
                                       loading, analysers, out)
            rec.cpu_s += cpu
            written += files
            if inc.samples:
                _add_events(rec, inc.samples[-1], k, keep_staircase=(k == 0))
            if outcome.failure is not None:
                rec.failures.append(_failure(outcome, k))
    png, js = out / "comparison.png", out / "comparison.json"
    _plot(records, png)
    result = ComparisonResult(records=records, png=png, json=js, n_samples=len(packings),
                              q_max=float(q_max), dq=float(dq), written=written)
    payload = {"n_samples": len(packings), "q_max": float(q_max), "dq": float(dq),
               "summary": result.summary(),
               "events": {n: {k: v for k, v in asdict(r).items()
                              if k in ("q", "dq", "deps22", "c", "sample")}
                          for n, r in records.items()}}
    js.write_text(json.dumps(payload, indent=1))
    return result


# --------------------------------------------------------------------------------------
# Fixed increments of q (the paper's last figure): GQSM against MD, or any drivers.


@dataclass
class IncrementRecord:
    """Per fixed increment Delta q, for one driver spec over all samples.

    ``deps22`` the strain increment -Delta L2 / L2^0; ``c_over_n`` C / N with C the
    force-carrying contacts present before the increment and absent after it;
    ``sample`` the sample of each; ``cpu_s`` process time in the driver;
    ``unconverged`` increments a driver flagged without equilibrium; ``failures``
    one dict per sample that raised.
    """

    label: str
    driver: str
    options: dict[str, Any]
    deps22: list[float] = field(default_factory=list)
    c_over_n: list[float] = field(default_factory=list)
    sample: list[int] = field(default_factory=list)
    cpu_s: float = 0.0
    unconverged: int = 0
    failures: list[dict[str, Any]] = field(default_factory=list)


@dataclass(kw_only=True)
class IncrementStudy(_Study):
    """What :func:`compare_increments` returns: records, KS tests and the files written."""

    records: dict[str, IncrementRecord]
    ks: dict[str, dict[str, float]]

    def table(self) -> str:
        """Plain-text table: per spec, increments, means, KS against the first, CPU time."""
        width = max([28, *(len(x) for x in self.records)])
        head = (f"{'driver':{width}s} {'incr':>5s} {'mean deps22':>12s} {'mean C/N':>9s} "
                f"{'KS deps22':>9s} {'p':>7s} {'KS C/N':>7s} {'p':>7s} {'KS C>0':>7s} "
                f"{'p':>7s} {'CPU s':>8s}")
        lines = [head]
        for label, rec in self.records.items():
            k = self.ks.get(label, {})
            n = len(rec.deps22)

            def fmt(v: Any, spec: str) -> str:
                return "-" if v is None or (isinstance(v, float) and math.isnan(v)) \
                    else format(v, spec)
            lines.append(f"{label:{width}s} {n:5d} "
                         f"{fmt(float(np.mean(rec.deps22)) if n else None, '12.3e')} "
                         f"{fmt(float(np.mean(rec.c_over_n)) if n else None, '9.4f')} "
                         f"{fmt(k.get('deps22_stat'), '9.3f')} {fmt(k.get('deps22_p'), '7.3f')} "
                         f"{fmt(k.get('cn_stat'), '7.3f')} {fmt(k.get('cn_p'), '7.3f')} "
                         f"{fmt(k.get('rearr_stat'), '7.3f')} {fmt(k.get('rearr_p'), '7.3f')} "
                         f"{rec.cpu_s:8.2f}")
        return "\n".join(lines)


def _run_increments(rec: IncrementRecord, packing: Packing, k: int, q_max: float,
                    dq: float, loading: str = "biaxial", analysers: Sequence[str] = (),
                    out_dir: Path | None = None) -> list[Path]:
    """One sample, one driver spec: Delta eps22 and C/N of every increment into ``rec``
    (:class:`~granular.analysis.fixed.StepIncrements`); the files written."""
    steps = StepIncrements()
    outcome, cpu, written = _run(rec.label, packing, k, steps, q_max, dq, loading,
                                 analysers, out_dir)
    rec.cpu_s += cpu
    if steps.concluded:
        res = steps.results
        rec.deps22 += [float(x) for x in res.deps22]
        rec.c_over_n += [int(c) / res.n for c in res.C]
        rec.sample += [k] * len(res.C)
        rec.unconverged += int(res.unconverged)
    if outcome.failure is not None:
        rec.failures.append(_failure(outcome, k))
    return written


def run_increments(spec: str, packings: Sequence[Any], q_max: float = 0.2,
                   dq: float = 1e-3, loading: str = "biaxial") -> IncrementRecord:
    """One driver spec over ``packings``: the :class:`IncrementRecord` of every increment."""
    label, name, options = parse_spec(spec)
    rec = IncrementRecord(label, name, options)
    for k, packing in enumerate(packings):
        _run_increments(rec, packing, k, float(q_max), float(dq), loading)
    return rec


def rearranging(rec: IncrementRecord) -> list[float]:
    """Delta eps22 of the increments of ``rec`` that lost a contact (C > 0)."""
    return [d for d, c in zip(rec.deps22, rec.c_over_n, strict=True) if c > 0]


def ks_tests(records: dict[str, IncrementRecord]) -> dict[str, dict[str, float]]:
    """Two-sample KS (scipy.stats.ks_2samp) of every spec against the first one.

    Keys deps22_stat, deps22_p (Delta eps22), cn_stat, cn_p (C/N) and rearr_stat,
    rearr_p (Delta eps22 of the increments that lost a contact, C > 0: a rigid
    driver gives exactly 0 elsewhere and MD its elastic part, ~ dq / K_N, which
    alone would set the KS distance of quiet stretches to 1); NaN when a side has
    no such increments.
    """
    from scipy.stats import ks_2samp

    labels = list(records)
    out: dict[str, dict[str, float]] = {}
    if not labels:
        return out
    ref = records[labels[0]]
    for label in labels[1:]:
        rec = records[label]
        row: dict[str, float] = {}
        for key, a, b in (("deps22", ref.deps22, rec.deps22),
                          ("cn", ref.c_over_n, rec.c_over_n),
                          ("rearr", rearranging(ref), rearranging(rec))):
            if a and b:
                with warnings.catch_warnings():   # ties: scipy falls back to asymptotics
                    warnings.simplefilter("ignore", RuntimeWarning)
                    res = ks_2samp(a, b)
                row[f"{key}_stat"], row[f"{key}_p"] = float(res.statistic), float(res.pvalue)
            else:
                row[f"{key}_stat"] = row[f"{key}_p"] = math.nan
        out[label] = row
    return out


def _plot_increments(records: dict[str, IncrementRecord], path: Path) -> None:
    from granular.analysis.figures import pyplot

    plt = pyplot()

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    ax = axes[0]
    pos = [np.asarray(r.deps22)[np.asarray(r.deps22) > 0] for r in records.values()]
    allpos = np.concatenate(pos) if pos else np.array([])
    if allpos.size:
        lo, hi = allpos.min(), max(allpos.max(), allpos.min() * 10)
        bins = np.logspace(np.log10(lo), np.log10(hi), 25)
        for label, d in zip(records, pos, strict=True):
            if d.size:
                h, e = np.histogram(d, bins=bins, density=True)
                c = np.sqrt(e[1:] * e[:-1])
                ax.loglog(c[h > 0], h[h > 0], "o-", ms=3, label=label)
        ax.legend(fontsize=8)
    ax.set_xlabel(r"$\Delta\varepsilon_{22}$ per increment $\Delta q$")
    ax.set_ylabel("PDF")
    ax.set_title(r"PDF of $\Delta\varepsilon_{22}$ (positive part)")
    ax = axes[1]
    cmax = max([max(r.c_over_n) for r in records.values() if r.c_over_n] or [0.0])
    bins = np.linspace(0.0, max(cmax, 1e-3) * 1.05, 21)
    for label, rec in records.items():
        if rec.c_over_n:
            h, e = np.histogram(rec.c_over_n, bins=bins, density=True)
            ax.plot(0.5 * (e[1:] + e[:-1]), h, "o-", ms=3, label=label)
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel("C / N per increment")
    ax.set_ylabel("PDF")
    ax.set_title("PDF of C/N")
    ax.legend(fontsize=8)
    ax = axes[2]
    labels = list(records)
    ax.bar(range(len(labels)), [records[n].cpu_s for n in labels])
    ax.set_xticks(range(len(labels)), labels, rotation=20, fontsize=8)
    ax.set_ylabel("CPU time (s)")
    ax.set_title("run time")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def compare_increments(packings: Sequence[Any], drivers: Sequence[str] = ("gqsm", "md"),
                       q_max: float = 0.2, dq: float = 1e-3,
                       out_dir: str | Path = "increments",
                       progress: bool = False, *, loading: str = "biaxial",
                       analysers: Sequence[str] = ()) -> IncrementStudy:
    """Fixed increments ``dq`` up to ``q_max`` along ``loading`` (registry name; biaxial by
    default) with each driver spec on the same packings.

    ``drivers`` are specs of :func:`parse_spec` (``"md:damping=0.1"``). Per
    increment Delta eps22 and C/N; KS tests against the first spec
    (:func:`ks_tests`); writes ``out_dir/increments.png`` (overlaid PDFs, run times)
    and ``out_dir/increments.json``. ``progress``: a tqdm bar over (sample, spec) runs.
    ``analysers``: specs of analysers attached to every run, with an event log
    (``out_dir/runs``; the files are in ``written``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    records: dict[str, IncrementRecord] = {}
    for spec in drivers:
        label, name, options = parse_spec(spec)
        records[label] = IncrementRecord(label, name, options)
    from tqdm.auto import tqdm

    bar = tqdm(total=len(packings) * len(records), desc="compare", unit="run",
               disable=not progress)
    for k, packing in enumerate(packings):
        for rec in records.values():
            bar.set_postfix_str(f"sample {k}, {rec.label}", refresh=True)
            written += _run_increments(rec, packing, k, float(q_max), float(dq), loading,
                                       analysers, out)
            bar.update()
    bar.close()
    ks = ks_tests(records)
    png, js = out / "increments.png", out / "increments.json"
    _plot_increments(records, png)
    study = IncrementStudy(records=records, ks=ks, png=png, json=js, n_samples=len(packings),
                           q_max=float(q_max), dq=float(dq), written=written)
    payload = {"n_samples": len(packings), "n": [int(p.n) for p in packings],
               "q_max": float(q_max), "dq": float(dq), "ks_against": next(iter(records), None),
               "ks": ks, "records": {label: asdict(r) for label, r in records.items()}}
    js.write_text(json.dumps(payload, indent=1))
    return study
