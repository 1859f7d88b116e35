"""Increment statistics: the per-event increments of one or many runs and their correlations.

Every event k of a run (``granular.events.Event``) contributes one row:
``dq`` (the width of the stability interval that ended with it, units of p),
``deps11``, ``deps22``, ``deps_v`` (strain steps, positive in compression, dilation
positive for ``deps_v``), ``dW`` (change of the load potential per unit initial area)
and ``c`` (number of contacts lost). :class:`SampleIncrements` holds these columns for
one sample; it is built either live by the :class:`Increments` analyser (from the event
notifications) or afterwards from an HDF5 event log
(``read_eventlog(path).increments()``, :meth:`granular.io.eventlog.EventLogData.increments`);
both give the same arrays.

Independence along q (paper: successive increments are uncorrelated, and the width of
a stability interval is not correlated with the strain step that follows it) is
measured by :func:`lag_correlation`: Spearman's rank correlation of pairs
(a_k, b_{k+lag}) taken inside each sample, pooled over the samples of one size and
combined over sizes. Ranks are used
because d eps22 has a tail with no finite mean, where Pearson's coefficient is
dominated by a few events.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import h5py
import numpy as np

from granular.analysis.base import Analyser
from granular.atomic_write import write_hdf5
from granular.errors import FileFormatError, InputError
from granular.events import Event, Snapshot, StepRecord

#: Per-event columns of a :class:`SampleIncrements`.
COLUMNS = ("q", "dq", "deps11", "deps22", "deps_v", "dW", "c", "gained", "iterations")
#: The integer columns among them: contacts lost and gained, and the driver's iterations
#: (moves, for GQSM: iterations of its steps 2-3).
INT_COLUMNS = ("c", "gained", "iterations")
#: Schema name of the increments HDF5 file.
SCHEMA = "granular.increments"


@dataclass
class SampleIncrements:
    """The event increments of one run, as float64 columns (:data:`INT_COLUMNS` int64).

    ``n`` number of discs; ``driver`` the driver's name; ``seed`` the sample seed
    (-1 if unknown); ``steps_q``, ``steps_eps22`` the (q, eps22) state after every
    environment step, the reset row first (for staircases and fixed-Delta-q windows);
    ``failure`` the driver's message if the run ended in a failure ('' if not).
    """

    n: int
    driver: str = ""
    seed: int = -1
    columns: dict[str, np.ndarray] = field(default_factory=dict)
    steps_q: np.ndarray = field(default_factory=lambda: np.zeros(0))
    steps_eps22: np.ndarray = field(default_factory=lambda: np.zeros(0))
    failure: str = ""

    def __post_init__(self) -> None:
        for name in COLUMNS:
            dtype = np.int64 if name in INT_COLUMNS else np.float64
            self.columns[name] = np.asarray(self.columns.get(name, ()), dtype=dtype)
        self.steps_q = np.asarray(self.steps_q, dtype=np.float64)
        self.steps_eps22 = np.asarray(self.steps_eps22, dtype=np.float64)

    def __getattr__(self, name: str) -> np.ndarray:
        cols = self.__dict__.get("columns")
        if cols is not None and name in cols:
            return cols[name]
        raise AttributeError(name)

    @property
    def n_events(self) -> int:
        """Number of events."""
        return int(len(self.columns["q"]))

    @property
    def q_end(self) -> float:
        """The q the run reached (last step row; last event if there are no steps)."""
        if len(self.steps_q):
            return float(self.steps_q[-1])
        return float(self.columns["q"][-1]) if self.n_events else 0.0

    @classmethod
    def from_events(cls, events: Iterable[Event], n: int, *, driver: str = "", seed: int = -1,
                    steps_q: Sequence[float] = (), steps_eps22: Sequence[float] = (),
                    failure: str = "") -> SampleIncrements:
        """Build from :class:`~granular.events.Event` records."""
        ev = list(events)
        cols = {name: [getattr(e, name) for e in ev]
                for name in ("q", "dq", "deps11", "deps22", "deps_v", "dW")}
        cols["c"] = [e.n_lost for e in ev]
        cols["gained"] = [e.n_gained for e in ev]
        cols["iterations"] = [e.iterations for e in ev]
        return cls(int(n), driver, int(seed), cols, np.asarray(steps_q),
                   np.asarray(steps_eps22), failure)


@dataclass(frozen=True)
class Correlation:
    """A rank correlation: ``r`` (Spearman), ``p_value`` (two-sided, no correlation),
    ``sigma`` (1/sqrt(n - 3), its standard error under independence), ``n`` pairs."""

    r: float
    p_value: float
    sigma: float
    n: int

    def to_dict(self) -> dict[str, float]:
        """JSON-ready form."""
        return {"r": self.r, "p_value": self.p_value, "sigma": self.sigma, "n": self.n}


def _pairs(samples: Sequence[SampleIncrements], a: str, b: str,
           lag: int) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = [], []
    for s in samples:
        x, y = s.columns[a], s.columns[b]
        m = len(x) - lag
        if m > 0:
            xs.append(x[:m])
            ys.append(y[lag:])
    return (np.concatenate(xs) if xs else np.zeros(0),
            np.concatenate(ys) if ys else np.zeros(0))


def lag_correlation(samples: Sequence[SampleIncrements], a: str, b: str | None = None,
                    lag: int = 1) -> Correlation:
    """Spearman correlation of (a_k, b_{k+lag}) over the events of every sample.

    ``b`` defaults to ``a`` (autocorrelation). ``lag = 0`` pairs quantities of the same
    event: ``lag_correlation(s, "dq", "deps22", 0)`` correlates each stability interval
    with the strain step that ends it. Pairs never straddle two samples. The pairs of
    each system size N are pooled and ranked apart (the scale of the increments depends
    on N, which would correlate pooled pairs of different sizes spuriously); the
    per-size coefficients r_N are combined with Fisher's z, weighted by n_N - 3:
    r = tanh(sum (n_N - 3) atanh r_N / sum (n_N - 3)), sigma = 1 / sqrt(sum (n_N - 3))
    (on the z scale, which is also the error of r near 0). NaN when no size has 4 pairs.
    """
    b = a if b is None else b
    for name in (a, b):
        if name not in COLUMNS:
            raise InputError(f"unknown increment column {name!r}; known: {list(COLUMNS)}")
    if lag < 0:
        raise InputError(f"lag must be >= 0, got {lag}")
    by_n: dict[int, list[SampleIncrements]] = {}
    for s in samples:
        by_n.setdefault(int(s.n), []).append(s)
    return combined_spearman([_pairs(group, a, b, lag) for group in by_n.values()])


def combined_spearman(groups: Sequence[tuple[np.ndarray, np.ndarray]]) -> Correlation:
    """Spearman r of each group of pairs (x, y), combined with Fisher's z weighted by
    n - 3 (see :func:`lag_correlation`); groups of fewer than 4 pairs or constant ones are
    left out of r but counted in ``n``. NaN when no group is left."""
    from scipy.stats import norm, spearmanr

    zsum, wsum, n_total = 0.0, 0.0, 0
    for x, y in groups:
        n_total += len(x)
        if len(x) < 4 or np.ptp(x) == 0 or np.ptp(y) == 0:
            continue
        r = float(np.clip(spearmanr(x, y).statistic, -0.999999, 0.999999))
        zsum += (len(x) - 3) * np.arctanh(r)
        wsum += len(x) - 3
    if wsum == 0:
        return Correlation(float("nan"), float("nan"), float("nan"), n_total)
    z = zsum / wsum
    sigma = 1.0 / np.sqrt(wsum)
    return Correlation(float(np.tanh(z)), float(2 * norm.sf(abs(z) / sigma)), float(sigma),
                       n_total)


#: The correlations reported by default: name -> (a, b, lag).
DEFAULT_CORRELATIONS: dict[str, tuple[str, str, int]] = {
    "dq_lag1": ("dq", "dq", 1),
    "deps22_lag1": ("deps22", "deps22", 1),
    "deps11_lag1": ("deps11", "deps11", 1),
    "deps_v_lag1": ("deps_v", "deps_v", 1),
    "dW_lag1": ("dW", "dW", 1),
    "c_lag1": ("c", "c", 1),
    "dq_then_deps22": ("dq", "deps22", 0),
}


def correlations(samples: Sequence[SampleIncrements]) -> dict[str, Correlation]:
    """Every correlation of :data:`DEFAULT_CORRELATIONS` over ``samples``."""
    return {k: lag_correlation(samples, a, b, lag)
            for k, (a, b, lag) in DEFAULT_CORRELATIONS.items()}


# --- HDF5 ---------------------------------------------------------------------------
def write_samples(group: h5py.Group, samples: Sequence[SampleIncrements]) -> None:
    """Store samples as subgroups ``sample0000``, ... of ``group``."""
    group.attrs["n_samples"] = len(samples)
    for k, s in enumerate(samples):
        g = group.create_group(f"sample{k:04d}")
        g.attrs.update({"n": s.n, "driver": s.driver, "seed": s.seed, "failure": s.failure})
        for name in COLUMNS:
            g.create_dataset(name, data=s.columns[name])
        g.create_dataset("steps_q", data=s.steps_q)
        g.create_dataset("steps_eps22", data=s.steps_eps22)


def read_samples(group: h5py.Group) -> list[SampleIncrements]:
    """Read what :func:`write_samples` stored."""
    out = []
    for k in range(int(group.attrs["n_samples"])):
        g = group[f"sample{k:04d}"]
        out.append(SampleIncrements(int(g.attrs["n"]), str(g.attrs["driver"]),
                                    int(g.attrs["seed"]), {c: g[c][()] for c in COLUMNS},
                                    g["steps_q"][()], g["steps_eps22"][()],
                                    str(g.attrs["failure"])))
    return out


def check_file(f: h5py.File, path: Path, kind: str) -> None:
    """FileFormatError unless ``f`` is a granular increments file of this ``kind``."""
    schema = f.attrs.get("schema")
    schema = schema.decode() if isinstance(schema, bytes) else schema
    if schema != SCHEMA or f.attrs.get("kind") != kind:
        raise FileFormatError(f"{path}: not a granular {kind} file (schema {schema!r})")


# --- the analyser -----------------------------------------------------------------------
class Increments(Analyser):
    """Collect the increments of every run (one :class:`SampleIncrements` per reset).

    Statistics accumulate across resets: each reset starts a new sample, so one
    analyser attached to an environment that is reset on several packings gathers an
    ensemble. A resumed run (from a checkpoint) starts a new, partial sample: the
    events before the checkpoint were sent to other observers.

    Results after the analysis: ``samples`` (list of SampleIncrements), ``n_events``
    (total), ``correlations`` (name -> :class:`Correlation`, see
    :data:`DEFAULT_CORRELATIONS`).
    """

    name = "increments"

    def __init__(self) -> None:
        super().__init__()
        self.samples: list[SampleIncrements] = []
        self._events: list[Event] = []

    def _prepare(self, snapshot: Snapshot) -> None:
        self._flush()
        self._current = {"n": int(len(snapshot.radii)), "driver": str(snapshot.run.get(
            "driver", "")), "seed": int(snapshot.metadata.get("seed", -1)),
            "steps_q": [snapshot.q], "steps_eps22": [snapshot.strains.eps22], "failure": ""}

    def _on_event(self, event: Event) -> None:
        self._events.append(event)

    def _on_step(self, record: StepRecord) -> None:
        self._current["steps_q"].append(record.q)
        self._current["steps_eps22"].append(record.strains.eps22)
        if record.failure is not None:
            self._current["failure"] = record.failure

    def _flush(self) -> None:
        cur = getattr(self, "_current", None)
        if cur is not None:
            self.samples.append(SampleIncrements.from_events(self._events, **cur))
        self._current = None
        self._events = []

    def _conclude(self) -> None:
        self._flush()
        self.results.samples = list(self.samples)
        self.results.n_events = int(sum(s.n_events for s in self.samples))
        self.results.correlations = correlations(self.samples)

    def write(self, path: str | Path) -> Path:
        """Write the collected samples and correlations to an HDF5 file, whole
        (:mod:`granular.atomic_write`); returns the path."""
        def fill(f: h5py.File) -> None:
            f.attrs.update({"schema": SCHEMA, "kind": "increments"})
            write_samples(f.create_group("samples"), self.results.samples)
            cg = f.create_group("correlations")
            for k, c in self.results.correlations.items():
                cg.attrs[k] = np.array([c.r, c.p_value, c.sigma, c.n], dtype=np.float64)

        return write_hdf5(path, fill)


def read_increments(path: str | Path) -> list[SampleIncrements]:
    """The samples of a file written by :meth:`Increments.write`."""
    path = Path(path)
    with h5py.File(path, "r") as f:
        check_file(f, path, "increments")
        return read_samples(f["samples"])



# --- zero-width events ------------------------------------------------------------------
#: The columns that add up when two events are one rearrangement.
SUMMED = ("deps11", "deps22", "deps_v", "dW", "c", "gained", "iterations")


def merge_zero_width(sample: SampleIncrements) -> tuple[SampleIncrements, int]:
    """(sample, merged): every event with dq = 0 after an earlier one joined to the event
    before it.

    No stability interval separates such an event from its predecessor: both happened at
    the same load, and the pair is one rearrangement that the driver reported in two
    parts. The merged row keeps the q and dq of the first part and the sums of the
    :data:`SUMMED` columns (strains, dW, contacts lost and gained, iterations); ``merged``
    counts the rows joined. A first event with dq = 0 has nothing before it and stays.
    """
    dq = sample.columns["dq"]
    if not len(dq):
        return sample, 0
    start = dq != 0
    start[0] = True
    merged = int(len(dq) - start.sum())
    if not merged:
        return sample, 0
    idx = np.flatnonzero(start)
    cols = {k: v if len(v) != len(dq) else np.add.reduceat(v, idx) if k in SUMMED else v[idx]
            for k, v in sample.columns.items()}  # a column left empty stays empty
    return replace(sample, columns=cols), merged
