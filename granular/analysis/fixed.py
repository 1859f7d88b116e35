"""Statistics at a fixed increment of the load: Delta eps22 and C/N over windows of Delta q.

The q axis of a run is cut into consecutive windows (k Delta q, (k + 1) Delta q],
k = 0, 1, ..., up to the q the run reached. For each window

* ``Delta eps22`` = the sum of the d eps22 of the events whose q lies in it (the
  strain the staircase gains across the window: eps22 is constant between events);
* ``C`` = the number of contacts lost in those events; ``C / N`` its fraction of
  the number of discs N.

This is the paper's figure 4 quantity: if alpha = beta mu, the distribution of
Delta eps22 at fixed Delta q does not depend on N once a window holds many events.
A stress-controlled MD run stepped by Delta q gives the same windows from its
per-step increments. Windows are right-closed because an event at q belongs to the
load increment that reached q.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from granular.analysis.base import Analyser
from granular.analysis.increments import (
    SCHEMA,
    Correlation,
    Increments,
    SampleIncrements,
    check_file,
    combined_spearman,
    read_samples,
    write_samples,
)
from granular.atomic_write import write_hdf5
from granular.errors import InputError
from granular.events import Event, Snapshot, StepRecord


@dataclass(frozen=True)
class Windows:
    """Fixed-Delta-q windows of one sample: ``delta_eps22``, ``C`` (int64), ``C_over_N``,
    one entry per window, and ``n`` (discs), ``delta_q``."""

    n: int
    delta_q: float
    delta_eps22: np.ndarray
    C: np.ndarray
    C_over_N: np.ndarray


def windows(sample: SampleIncrements, delta_q: float, q_max: float | None = None) -> Windows:
    """Cut ``sample`` into windows of width ``delta_q`` up to ``q_max`` (default: its q_end).

    Only complete windows count: the last one ends at floor(q_max / delta_q) delta_q
    (with a relative slack of 1e-9 for rounding of the step ends).
    """
    if not (np.isfinite(delta_q) and delta_q > 0):
        raise InputError(f"delta_q must be a positive number, got {delta_q}")
    q_end = sample.q_end if q_max is None else min(float(q_max), sample.q_end)
    m = int(np.floor(q_end / delta_q * (1 + 1e-9) + 1e-9))
    q = sample.columns["q"]
    # window index of each event: (k dq, (k+1) dq] -> k = ceil(q / dq) - 1
    k = np.ceil(q / delta_q * (1 - 1e-12)).astype(np.int64) - 1
    keep = (k >= 0) & (k < m)
    de = np.bincount(k[keep], weights=sample.columns["deps22"][keep], minlength=m)[:m]
    c = np.bincount(k[keep], weights=sample.columns["c"][keep], minlength=m)[:m]
    c = np.rint(c).astype(np.int64)
    return Windows(sample.n, float(delta_q), de.astype(np.float64), c, c / float(sample.n))


def pooled(samples: Sequence[SampleIncrements], delta_q: float,
           q_max: float | None = None) -> dict[int, Windows]:
    """Windows of every sample, concatenated per number of discs N."""
    by_n: dict[int, list[Windows]] = {}
    for s in samples:
        by_n.setdefault(s.n, []).append(windows(s, delta_q, q_max))
    return {n: Windows(n, float(delta_q), np.concatenate([w.delta_eps22 for w in ws]),
                       np.concatenate([w.C for w in ws]),
                       np.concatenate([w.C_over_N for w in ws])) for n, ws in by_n.items()}


#: The elastic floor of soft-contact windows is this many times their median quiet
#: Delta eps22 (:func:`above_floor`).
FLOOR_FACTOR = 10.0


def above_floor(rigid: Windows, soft: Windows, factor: float = FLOOR_FACTOR) -> dict[str, float]:
    """Compare the windows of a rigid-grain method with those of soft contacts (MD) above
    the soft method's elastic floor.

    A soft window without a lost contact (C = 0) still strains by about Delta q / K_N,
    where a rigid one strains by exactly 0, so the two distributions differ below that
    floor whatever the rearrangements do. Floor x0 = ``factor`` x median Delta eps22 of
    the soft windows with C = 0. Returns x0, the fraction of each side's windows with
    Delta eps22 > x0 (``rigid_fraction``, ``soft_fraction``; equal when the methods
    rearrange as often), the counts, and the two-sample KS test (scipy.stats.ks_2samp) of
    Delta eps22 above x0 (``ks``, ``p_value``: equal shapes of the rearranging part).
    InputError when the soft side has no quiet window or a side none above the floor.
    """
    from scipy.stats import ks_2samp

    quiet = soft.delta_eps22[soft.C == 0]
    if len(quiet) == 0:
        raise InputError("no soft window without a lost contact: no elastic floor to measure")
    x0 = factor * float(np.median(quiet))
    a, b = rigid.delta_eps22[rigid.delta_eps22 > x0], soft.delta_eps22[soft.delta_eps22 > x0]
    if len(a) == 0 or len(b) == 0:
        raise InputError(f"no window above the elastic floor {x0:.3g} on one side "
                         f"({len(a)} rigid, {len(b)} soft)")
    r = ks_2samp(a, b)
    return {"floor": x0, "rigid_fraction": len(a) / len(rigid.delta_eps22),
            "soft_fraction": len(b) / len(soft.delta_eps22), "rigid_windows": int(len(a)),
            "soft_windows": int(len(b)), "ks": float(r.statistic), "p_value": float(r.pvalue)}


def lag1_above(samples: Sequence[SampleIncrements], delta_q: float,
               floor: float) -> Correlation:
    """Spearman correlation of successive windows' Delta eps22 where both exceed ``floor``.

    Pairs (Delta eps22_k, Delta eps22_(k+1)) of each sample's windows (never across two
    samples), kept when both are above ``floor``, combined over sizes as in
    :func:`~granular.analysis.increments.lag_correlation`. For MD, ``floor`` is its
    elastic floor (:func:`above_floor`): below it the strain steps follow the elastic
    compliance, which varies slowly along q and from sample to sample and so correlates
    successive quiet windows whatever the rearrangements do.
    """
    by_n: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
    for s in samples:
        d = windows(s, delta_q).delta_eps22
        keep = (d[:-1] > floor) & (d[1:] > floor)
        by_n.setdefault(int(s.n), []).append((d[:-1][keep], d[1:][keep]))
    return combined_spearman([(np.concatenate([x for x, _ in g]),
                               np.concatenate([y for _, y in g])) for g in by_n.values()])


class FixedIncrements(Increments):
    """An :class:`~granular.analysis.increments.Increments` that also cuts windows of
    ``delta_q`` (default 1e-3, the paper's).

    Results after the analysis: those of ``Increments`` plus ``delta_q`` and
    ``windows`` (N -> :class:`Windows`, the samples of each size pooled).
    """

    name = "fixed_increments"

    def __init__(self, delta_q: float = 1e-3) -> None:
        if not (np.isfinite(delta_q) and delta_q > 0):
            raise InputError(f"delta_q must be a positive number, got {delta_q}")
        super().__init__()
        self.delta_q = float(delta_q)

    def _conclude(self) -> None:
        super()._conclude()
        self.results.delta_q = self.delta_q
        self.results.windows = pooled(self.samples, self.delta_q)

    def write(self, path: str | Path) -> Path:
        """Write the samples and the pooled windows to an HDF5 file, whole
        (:mod:`granular.atomic_write`); returns the path."""
        def fill(f: h5py.File) -> None:
            f.attrs.update({"schema": SCHEMA, "kind": "fixed_increments",
                            "delta_q": self.delta_q})
            write_samples(f.create_group("samples"), self.results.samples)
            wg = f.create_group("windows")
            for n, w in self.results.windows.items():
                g = wg.create_group(f"N{n}")
                g.attrs["n"] = n
                g.create_dataset("delta_eps22", data=w.delta_eps22)
                g.create_dataset("C", data=w.C)
                g.create_dataset("C_over_N", data=w.C_over_N)

        return write_hdf5(path, fill)


class StepIncrements(Analyser):
    """Per environment step, a fixed increment Delta q of the load (``granular compare``
    steps the run by Delta q): ``deps22``, eps22 of the loading path after the step minus
    before (the driver's own box, not a sum over events, so MD's elastic part counts);
    ``C``, the force-carrying contacts present before the step and absent after it (a set
    difference over the whole step, the same for every driver); and the events a driver
    flagged without equilibrium (``diagnostics["equilibrium"] == 0``). A step that ends in
    a driver failure records nothing.

    Results after the analysis: ``n`` (discs), ``deps22`` (float64) and ``C`` (int64),
    one entry per step, ``unconverged`` (events).
    """

    name = "step_increments"

    def _prepare(self, snapshot: Snapshot) -> None:
        self._n = int(len(snapshot.radii))
        self._eps22, self._contacts = snapshot.strains.eps22, _pairs(snapshot.contacts)
        self._deps22: list[float] = []
        self._c: list[int] = []
        self._unconverged = 0

    def _on_event(self, event: Event) -> None:
        if event.diagnostics.get("equilibrium", 1.0) == 0.0:
            self._unconverged += 1

    def _on_step(self, record: StepRecord) -> None:
        if record.failure is not None:
            return
        now = _pairs(record.snapshot.contacts)
        self._deps22.append(record.strains.eps22 - self._eps22)
        self._c.append(len(self._contacts - now))
        self._eps22, self._contacts = record.strains.eps22, now

    def _conclude(self) -> None:
        self.results.n = self._n
        self.results.deps22 = np.asarray(self._deps22, dtype=np.float64)
        self.results.C = np.asarray(self._c, dtype=np.int64)
        self.results.unconverged = self._unconverged


def _pairs(contacts: np.ndarray) -> set[tuple[int, int]]:
    """The (N_c, 2) contact pairs as a set of int tuples."""
    return {(int(i), int(j)) for i, j in np.asarray(contacts).reshape(-1, 2)}


def read_fixed(path: str | Path) -> tuple[float, list[SampleIncrements], dict[int, Windows]]:
    """(delta_q, samples, windows by N) of a file written by :meth:`FixedIncrements.write`."""
    path = Path(path)
    with h5py.File(path, "r") as f:
        check_file(f, path, "fixed_increments")
        dq = float(f.attrs["delta_q"])
        out = {int(g.attrs["n"]): Windows(int(g.attrs["n"]), dq, g["delta_eps22"][()],
                                          g["C"][()], g["C_over_N"][()])
               for g in f["windows"].values()}
        return dq, read_samples(f["samples"]), out
