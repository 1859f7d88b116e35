"""Run ASD and GQSM on the same samples and compare their staircases (issue 4, item 3).

:func:`compare_drivers` loads every sample biaxially from q = 0 to ``q_max`` with
each driver, records every event (q, dq since the previous event, d eps22, the
number c of contacts lost), the CPU time of each driver, and any
:class:`~granular.errors.ConvergenceError`, then writes ``comparison.png`` and
``comparison.json`` into ``out_dir``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from granular.errors import ConvergenceError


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


@dataclass
class ComparisonResult:
    """What :func:`compare_drivers` returns: per-driver records and the files written."""

    records: dict[str, DriverRecord]
    png: Path
    json: Path
    n_samples: int
    q_max: float
    dq: float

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


def _q_targets(q_max: float, dq: float) -> list[float]:
    n = max(0, math.ceil(q_max / dq - 1e-9))
    return [min((k + 1) * dq, q_max) for k in range(n)]


def _run_one(name: str, packing: Any, k: int, targets: Sequence[float], rec: DriverRecord,
             keep_staircase: bool) -> None:
    from granular import drivers
    from granular.loading.biaxial import Biaxial

    l20 = float(packing.lengths[1])
    t0 = time.process_time()
    try:
        driver = drivers.get(name)()
        loading = Biaxial(1.0)
        loading.reset(packing.lengths)
        driver.reset(packing, loading)
        if keep_staircase:
            rec.staircase.append((0.0, 0.0))
        q_prev, l2_prev = 0.0, l20
        for q in targets:
            for ev in driver.advance(q):
                l2 = float(ev.lengths[1])
                rec.q.append(float(ev.q))
                rec.dq.append(float(ev.q) - q_prev)
                rec.deps22.append(-(l2 - l2_prev) / l20)
                rec.c.append(len(ev.lost))
                rec.sample.append(k)
                if keep_staircase:
                    rec.staircase.append((float(ev.q), -(l2 - l20) / l20))
                q_prev, l2_prev = float(ev.q), l2
            if keep_staircase:
                l2 = float(np.asarray(driver.state().u)[-1])
                rec.staircase.append((float(q), -(l2 - l20) / l20))
    except ConvergenceError as exc:
        rec.failures.append({"sample": k, "q": float(q_prev), "error": type(exc).__name__,
                             "message": str(exc)})
    finally:
        rec.cpu_s += time.process_time() - t0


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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
                    out_dir: str | Path = "comparison") -> ComparisonResult:
    """Load each packing biaxially to ``q_max`` (steps ``dq``) with each driver; write the plots.

    Returns a :class:`ComparisonResult`; writes ``out_dir/comparison.png`` and
    ``out_dir/comparison.json``. A driver failing on a sample is recorded in its
    ``failures`` (the events before the failure are kept) and the run goes on.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    targets = _q_targets(float(q_max), float(dq))
    records = {name: DriverRecord(name) for name in drivers}
    for k, packing in enumerate(packings):
        for name in drivers:
            _run_one(name, packing, k, targets, records[name], keep_staircase=(k == 0))
    png, js = out / "comparison.png", out / "comparison.json"
    _plot(records, png)
    result = ComparisonResult(records, png, js, len(packings), float(q_max), float(dq))
    payload = {"n_samples": len(packings), "q_max": float(q_max), "dq": float(dq),
               "summary": result.summary(),
               "events": {n: {k: v for k, v in asdict(r).items()
                              if k in ("q", "dq", "deps22", "c", "sample")}
                          for n, r in records.items()}}
    js.write_text(json.dumps(payload, indent=1))
    return result
