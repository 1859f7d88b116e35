"""Whether the mean strain increment exists: the running mean of d eps22 and its growth.

For increments with a power-law tail P(x) ~ x^-(1 + mu), the mean is finite when mu > 1:
the running mean m_k = (1/k) sum_{i <= k} x_i then settles to it. When mu < 1 the mean
is infinite and m_k grows as k^(1/mu - 1) (the sum is dominated by its largest term,
which grows as k^(1/mu)). Within one sample the increments are not identically
distributed (the staircase steepens with q), so the convergence is read over whole
samples: :func:`convergence` takes the mean over the first m samples of a size (seed
order), m = 1, 2, 4, ..., against the number of events they hold, and
:func:`mean_growth` the log-log slope of that curve, 0 for a finite mean and 1/mu - 1
for an infinite one (up to the noise of the few largest terms). At a fixed N that
curve converges whatever the tail: the increments of a sample add up to its strain at
q_max, which is finite, so the mean over samples is the mean strain over the mean number
of events. What the tail changes is how the mean grows with N against the typical
increment: ``mean_over_median`` is the ratio of the mean to the median, which does not
depend on N for a finite mean of the rescaled increments and grows with N when mu < 1.
The running mean over events, at doubling k, is kept beside it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from granular.analysis.increments import SampleIncrements


def pooled_deps22(samples: Sequence[SampleIncrements]) -> np.ndarray:
    """The finite d eps22 of every event of ``samples``, in the order given, sample by
    sample (no unit: a strain; positive in compression)."""
    parts = [np.asarray(s.deps22, dtype=np.float64) for s in samples]
    x = np.concatenate(parts) if parts else np.zeros(0)
    return x[np.isfinite(x)]


def running_mean(x: np.ndarray) -> np.ndarray:
    """m_k = (1/k) sum_{i <= k} x_i for k = 1 ... len(x)."""
    x = np.asarray(x, dtype=np.float64)
    return np.cumsum(x) / np.arange(1, len(x) + 1)


def doubling_points(n: int, start: int = 1) -> np.ndarray:
    """k = start, 2 start, 4 start, ... below n, then n itself (empty if n < start)."""
    if n < start:
        return np.zeros(0, dtype=np.int64)
    k = start * 2 ** np.arange(int(np.floor(np.log2(n / start))) + 1)
    return np.unique(np.append(k[k < n], n)).astype(np.int64)


def mean_growth(k: np.ndarray, m: np.ndarray) -> float:
    """Least-squares slope of ln m against ln k (the running mean ``m`` after ``k``
    events; 0 for a finite mean, 1/mu - 1 when mu < 1); nan with fewer than three
    points or a non-positive m."""
    k, m = np.asarray(k, dtype=np.float64), np.asarray(m, dtype=np.float64)
    if len(k) < 3 or np.any(m <= 0) or np.any(k <= 0):
        return float("nan")
    return float(np.polyfit(np.log(k), np.log(m), 1)[0])


def bootstrap_mean(samples: Sequence[SampleIncrements], n_boot: int, seed: int = 0) -> float:
    """Standard deviation of the pooled mean of d eps22 over ``n_boot`` resamplings of the
    samples with replacement (nan with fewer than two samples or n_boot < 2)."""
    if len(samples) < 2 or n_boot < 2:
        return float("nan")
    rng = np.random.default_rng(seed)
    per = [pooled_deps22([s]) for s in samples]
    sums = np.array([x.sum() for x in per])
    counts = np.array([len(x) for x in per])
    picks = rng.integers(0, len(samples), size=(n_boot, len(samples)))
    tot = counts[picks].sum(axis=1)
    means = sums[picks].sum(axis=1)[tot > 0] / tot[tot > 0]
    return float(np.std(means, ddof=1)) if len(means) >= 2 else float("nan")


@dataclass(frozen=True)
class MeanConvergence:
    """The running mean of d eps22 of one size's samples (:func:`convergence`).

    ``events`` pooled; ``mean`` over all of them with ``sigma``, its bootstrap error over
    samples; ``m`` = 1, 2, 4, ..., all samples, ``events_by_samples`` the events of the
    first m samples and ``by_samples`` their mean; ``growth`` the slope of
    :func:`mean_growth` over those points (nan below four samples); ``k`` and
    ``at_events`` the running mean over events at doubling k; ``median`` the median of
    the positive d eps22, and ``mean_over_median`` the ratio of the mean to it (set by
    the tail: it grows with N when mu < 1 and the largest increments grow with N)."""

    n: int
    samples: int
    events: int
    mean: float
    sigma: float
    growth: float
    median: float = float("nan")
    mean_over_median: float = float("nan")
    m: list[int] = field(default_factory=list)
    events_by_samples: list[int] = field(default_factory=list)
    by_samples: list[float] = field(default_factory=list)
    k: list[int] = field(default_factory=list)
    at_events: list[float] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def convergence(samples: Sequence[SampleIncrements], n_boot: int = 200,
                seed: int = 0) -> MeanConvergence:
    """:class:`MeanConvergence` of ``samples`` (one size), pooled in the order given."""
    x = pooled_deps22(samples)
    run = running_mean(x)
    k = doubling_points(len(x))
    counts = np.cumsum([len(pooled_deps22([s])) for s in samples]).astype(np.int64)
    ms = doubling_points(len(samples))
    ks = counts[ms - 1] if len(ms) else np.zeros(0, dtype=np.int64)
    by = [float(run[j - 1]) if j > 0 else float("nan") for j in ks]
    use = ks > 0
    pos = x[x > 0]
    median = float(np.median(pos)) if len(pos) else float("nan")
    mean = float(run[-1]) if len(run) else float("nan")
    return MeanConvergence(
        n=int(samples[0].n) if samples else 0, samples=len(samples), events=int(len(x)),
        mean=mean, sigma=bootstrap_mean(samples, n_boot, seed),
        median=median, mean_over_median=mean / median if median > 0 else float("nan"),
        growth=mean_growth(ks[use], np.asarray(by)[use]),
        m=[int(j) for j in ms], events_by_samples=[int(j) for j in ks], by_samples=by,
        k=[int(j) for j in k], at_events=[float(run[j - 1]) for j in k])


def by_size(samples: Sequence[SampleIncrements], n_boot: int = 200,
            seed: int = 0) -> dict[int, MeanConvergence]:
    """:func:`convergence` of each size's samples, in seed order, smallest size first."""
    groups: dict[int, list[SampleIncrements]] = {}
    for s in sorted(samples, key=lambda s: (s.n, s.seed)):
        groups.setdefault(s.n, []).append(s)
    return {n: convergence(g, n_boot, seed) for n, g in groups.items()}
