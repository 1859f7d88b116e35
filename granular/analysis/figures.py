"""The five figures of the report, in the manner of the paper's (PNG, matplotlib Agg).

1. ``fig1_sample.png``: one sample in its box, walls 1 and 2 with the loads F1, F2
   (the paper's sketch of the biaxial test, drawn from a real sample).
2. ``fig2_staircase.png``: eps22 against q for one sample of the largest size.
3. ``fig3_dq_pdf.png``: log-binned PDFs of dq (N / N_ref)^alpha, one curve per N.
4. ``fig4_deps22_pdf.png``: PDFs of d eps22 (N / N_ref)^beta with a line of slope
   -(1 + mu); inset: the PDF of c, the number of contacts lost per event.
5. ``fig5_fixed_dq.png``: PDFs of Delta eps22 over windows of fixed Delta q, GQSM as
   lines and MD as markers; inset: the PDF of C/N.

With a scaling analysis of two sizes or more, two more:

6. ``fig6_rates.png``: the direct test of alpha = beta mu, the rate of events per unit q
   with d eps22 above each threshold X against N, with the fitted power laws.
7. ``fig7_hill.png``: the Hill estimate of mu against the number k of tail values, with
   the KS fit and the band of the tail choices (the systematic error).

Each function takes plain data (no driver, no files) and returns the path it wrote.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from granular.analysis.fixed import Windows
from granular.analysis.increments import SampleIncrements
from granular.analysis.scaling import RateTest, group_by_size, log_binned_pdf, pool
from granular.analysis.tails import TailModel
from granular.boundary import WALLS

if TYPE_CHECKING:
    from granular.packing import Packing


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend (figures go to files)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _pdf_line(ax, x: np.ndarray, label: str, bins_per_decade: int = 5, **kw) -> bool:
    pdf = log_binned_pdf(x, bins_per_decade)
    ok = pdf.counts > 0
    if not ok.any():
        return False
    ax.plot(pdf.centers[ok], pdf.density[ok], label=label, **kw)
    return True


def _finish_loglog(ax, xlabel: str, ylabel: str = "PDF") -> None:
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="lower left")


def _quiet_inset(ins) -> None:
    from matplotlib.ticker import NullFormatter

    ins.tick_params(labelsize=6)
    ins.xaxis.set_minor_formatter(NullFormatter())
    ins.yaxis.set_minor_formatter(NullFormatter())


def _save_with_loglog_inset(plt, fig, ins, xlabel: str, path: Path) -> Path:
    """Log-log axes and small ticks on the inset ``ins``, then ``fig`` saved to ``path``."""
    ins.set_xscale("log")
    ins.set_yscale("log")
    ins.set_xlabel(xlabel, fontsize=7)
    _quiet_inset(ins)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def sample_sketch(packing: Packing, path: Path, title: str = "") -> Path:
    """Figure 1: the discs of ``packing`` in the box, with the loads on walls 1 and 2.

    A periodic cell is drawn dashed, without walls, each disc that crosses an edge drawn
    on both sides (:func:`cell_images`), with the loads on the cell lengths."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle, Rectangle

    plt = pyplot()
    L1, L2 = (float(v) for v in packing.lengths)
    periodic = getattr(packing, "boundary", WALLS) != WALLS
    fig, ax = plt.subplots(figsize=(5, 5))
    centres, radii = ((packing.positions, packing.radii) if not periodic else
                      cell_images(packing.radii, packing.positions, packing.lengths))
    discs = [Circle((x, y), r) for (x, y), r in zip(centres, radii, strict=True)]
    patches = PatchCollection(discs, facecolor="0.8", edgecolor="0.3", lw=0.4)
    ax.add_collection(patches)
    ax.plot([0, L1, L1, 0, 0], [0, 0, L2, L2, 0], "k--" if periodic else "k-",
            lw=1.0 if periodic else 1.5)
    if periodic:  # the images outside the cell are cut at its edges
        patches.set_clip_path(Rectangle((0, 0), L1, L2, transform=ax.transData))
    arrow = {"width": 0.02 * L1, "head_width": 0.06 * L1, "length_includes_head": True,
             "color": "C3"}
    ax.arrow(L1 + 0.18 * L1, L2 / 2, -0.16 * L1, 0, **arrow)
    ax.arrow(L1 / 2, L2 + 0.18 * L2, 0, -0.16 * L2, **arrow)
    ax.text(L1 + 0.1 * L1, L2 / 2 + 0.06 * L2, r"$F_1 = p\,L_2^0$", ha="center", fontsize=10)
    ax.text(L1 / 2 + 0.04 * L1, L2 + 0.2 * L2, r"$F_2 = (p + q)\,L_1^0$", fontsize=10)
    if periodic:
        ax.text(L1 + 0.02 * L1, 0.25 * L2, "periodic cell", rotation=90, fontsize=9)
    else:
        ax.text(L1 + 0.02 * L1, 0.25 * L2, "wall 1", rotation=90, fontsize=9)
        ax.text(0.15 * L1, L2 + 0.02 * L2, "wall 2", fontsize=9)
        ax.text(-0.06 * L1, 0.25 * L2, "wall 3", rotation=90, fontsize=9)
        ax.text(0.15 * L1, -0.06 * L2, "wall 4", fontsize=9)
    ax.set_xlim(-0.1 * L1, 1.3 * L1)
    ax.set_ylim(-0.1 * L2, 1.3 * L2)
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.set_title(title or f"biaxial test, N = {packing.n}" + (", periodic" if periodic else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def cell_images(radii: np.ndarray, positions: np.ndarray,
                lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centres (m, 2), radii (m,)): every image r + (n1 L1, n2 L2), n in {-1, 0, 1}^2, of
    the discs of a periodic cell (positions in it) whose circle reaches into the cell."""
    lengths = np.asarray(lengths, np.float64)
    centres, sizes = [], []
    for n1 in (-1, 0, 1):
        for n2 in (-1, 0, 1):
            c = positions + np.array([n1, n2]) * lengths
            near = np.all((c + radii[:, None] > 0) & (c - radii[:, None] < lengths), axis=1)
            centres.append(c[near])
            sizes.append(radii[near])
    return np.concatenate(centres), np.concatenate(sizes)


def staircase(sample: SampleIncrements, path: Path) -> Path:
    """Figure 2: eps22 against q of one sample (constant between events, jumps at them)."""
    plt = pyplot()
    q = np.concatenate([[0.0], np.repeat(sample.q, 2), [sample.q_end]])
    e = np.concatenate([[0.0], np.cumsum(sample.deps22)])
    eps = np.repeat(e, 2)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(q, eps[: len(q)], "k-", lw=1)
    ax.set_xlabel("q / p")
    ax.set_ylabel("eps22")
    ax.set_title(f"axial strain against deviator, N = {sample.n} ({sample.n_events} events)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def dq_pdfs(by_size: Mapping[int, np.ndarray], alpha: float, n_ref: int, path: Path) -> Path:
    """Figure 3: PDFs of the rescaled stability intervals dq (N / n_ref)^alpha."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for n, x in sorted(by_size.items()):
        _pdf_line(ax, np.asarray(x) * (n / n_ref) ** alpha, f"N = {n}", marker="o", ms=3)
    _finish_loglog(ax, f"dq (N/{n_ref})^{alpha:.2f}")
    ax.set_title("stress increments")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def deps22_pdfs(by_size: Mapping[int, np.ndarray], c_by_size: Mapping[int, np.ndarray],
                beta: float, mu: float, n_ref: int, path: Path) -> Path:
    """Figure 4: PDFs of d eps22 (N / n_ref)^beta, slope -(1 + mu) drawn; inset: PDF of c."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    allx = []
    for n, x in sorted(by_size.items()):
        xs = np.asarray(x) * (n / n_ref) ** beta
        allx.append(xs[xs > 0])
        _pdf_line(ax, xs, f"N = {n}", marker="o", ms=3)
    pooled = np.concatenate(allx) if allx else np.zeros(0)
    if np.isfinite(mu) and len(pooled) > 1:
        pdf = log_binned_pdf(pooled)
        ok = pdf.counts > 0
        x0, y0 = pdf.centers[ok][len(pdf.centers[ok]) // 2], pdf.density[ok][
            len(pdf.centers[ok]) // 2]
        xx = np.array([x0, pdf.centers[ok][-1]])
        ax.plot(xx, y0 * (xx / x0) ** (-(1 + mu)), "k--", lw=1, label=f"slope -(1+{mu:.2f})")
    _finish_loglog(ax, f"d eps22 (N/{n_ref})^{beta:.2f}")
    ax.set_title("strain increments")
    ins = ax.inset_axes([0.6, 0.58, 0.36, 0.36])
    for n, c in sorted(c_by_size.items()):
        c = np.asarray(c)
        if len(c):
            vals, counts = np.unique(c[c > 0], return_counts=True)
            if len(vals):
                ins.plot(vals, counts / len(c), marker=".", ls="-", lw=0.7, label=str(n))
    return _save_with_loglog_inset(plt, fig, ins, "c", path)


def fixed_dq_pdfs(gqsm: Mapping[int, Windows], md: Mapping[int, Windows], delta_q: float,
                  path: Path) -> Path:
    """Figure 5: PDFs of Delta eps22 at fixed Delta q (GQSM lines, MD markers); inset C/N."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for n, w in sorted(gqsm.items()):
        _pdf_line(ax, w.delta_eps22, f"GQSM N = {n}", bins_per_decade=4)
    for k, (n, w) in enumerate(sorted(md.items())):
        _pdf_line(ax, w.delta_eps22, f"MD N = {n}", bins_per_decade=4, ls="none",
                  marker="xs^v"[k % 4], ms=5)
    _finish_loglog(ax, f"Delta eps22 at Delta q = {delta_q:g}")
    ax.set_title("strain over a fixed load increment")
    ins = ax.inset_axes([0.6, 0.58, 0.36, 0.36])
    for n, w in sorted(gqsm.items()):
        _pdf_line(ins, w.C_over_N, str(n), bins_per_decade=4, lw=0.8)
    return _save_with_loglog_inset(plt, fig, ins, "C/N", path)


def rate_lines(rates: RateTest, path: Path) -> Path:
    """Figure 6: r_N(X), events per unit q with d eps22 > X, against N for each X (points,
    Poisson error bars), and the fitted N^gamma(X) (lines)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ns = np.array(sorted(rates.rates), dtype=np.float64)
    for j, (x, g) in enumerate(zip(rates.thresholds, rates.growth, strict=True)):
        r = np.array([rates.rates[int(n)][j] for n in ns])
        c = np.array([rates.counts[int(n)][j] for n in ns], dtype=np.float64)
        ok = r > 0
        line = ax.errorbar(ns[ok], r[ok], yerr=r[ok] / np.sqrt(c[ok]), ls="none", marker="o",
                           ms=4, label=f"X = {x:.2g}: gamma = {g.value:.2f} ± {g.sigma:.2f}")
        if ok.sum() >= 2 and np.isfinite(g.value):
            mid = np.exp(np.mean(np.log(ns[ok])))
            amp = np.exp(np.mean(np.log(r[ok]) - g.value * np.log(ns[ok] / mid)))
            ax.plot(ns[ok], amp * (ns[ok] / mid) ** g.value, color=line[0].get_color(), lw=1)
    _finish_loglog(ax, "N", "events per unit q with d eps22 > X")
    c = rates.combined
    ax.set_title(f"gamma = {c.value:.2f} ± {c.sigma:.2f} (stat) ± {c.syst:.2f} (syst); "
                 "0 if alpha = beta mu", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def hill_lines(model: TailModel, mu_ks: float, path: Path) -> Path:
    """Figure 7: the Hill estimate of mu against k (band: its standard error), the KS fit
    and the range of the tail choices."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    k, mu, sig = (np.asarray(model.hill[key], dtype=np.float64) for key in ("k", "mu", "sigma"))
    if len(k):
        ax.plot(k, mu, "k-", lw=1, label="Hill estimate on the top k values")
        ax.fill_between(k, mu - sig, mu + sig, color="0.8")
    if np.isfinite(mu_ks):
        ax.axhline(mu_ks, color="C0", lw=1, label=f"ML at the KS cut-off: {mu_ks:.3f}")
    if model.choices:
        v = list(model.choices.values())
        ax.axhspan(min(v), max(v), color="C1", alpha=0.2,
                   label=f"tail choices: ± {model.syst:.3f} (syst)")
    ax.set_xscale("log")
    ax.set_xlabel("k (values in the tail)")
    ax.set_ylabel("mu")
    ax.set_title("tail exponent against the depth of the tail")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def all_figures(out: Path, *, packing: Packing, stair: SampleIncrements,
                samples: Sequence[SampleIncrements], alpha: float, beta: float, mu: float,
                n_ref: int, gqsm_windows: Mapping[int, Windows],
                md_windows: Mapping[int, Windows], delta_q: float,
                rates: RateTest | None = None, tail_model: TailModel | None = None) -> list[Path]:
    """Write the five figures into ``out``, and figures 6 and 7 when ``rates`` and
    ``tail_model`` are given; returns their paths in order."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    groups = group_by_size(samples)
    nan_safe = {"alpha": alpha if np.isfinite(alpha) else 0.0,
                "beta": beta if np.isfinite(beta) else 0.0}
    return [
        sample_sketch(packing, out / "fig1_sample.png"),
        staircase(stair, out / "fig2_staircase.png"),
        dq_pdfs(pool(groups, "dq"), nan_safe["alpha"], n_ref, out / "fig3_dq_pdf.png"),
        deps22_pdfs(pool(groups, "deps22"), pool(groups, "c"), nan_safe["beta"], mu, n_ref,
                    out / "fig4_deps22_pdf.png"),
        fixed_dq_pdfs(gqsm_windows, md_windows, delta_q, out / "fig5_fixed_dq.png"),
        *([rate_lines(rates, out / "fig6_rates.png")] if rates is not None else []),
        *([hill_lines(tail_model, mu, out / "fig7_hill.png")] if tail_model is not None
          else []),
    ]
