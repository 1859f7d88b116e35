"""Where an ensemble keeps its files, and what names a run of it.

Layout of an ensemble folder ``out`` (one run per :class:`SampleSpec`)::

    out/samples/N{n}-s{seed}.h5          prepared packing (shared by every driver;
                                         N{n}-s{seed}-d{size_ratio}-1.h5 for a size
                                         ratio other than 0.5, ...-periodic.h5 in a
                                         periodic cell, and so below)
    out/runs/{driver}-N{n}-s{seed}.h5    HDF5 event log of the run (granular.io.eventlog)
    out/runs/{driver}-N{n}-s{seed}.json  status, written atomically when the run ends
    out/runs/{driver}-N{n}-s{seed}.progress.json   progress record while it runs
    out/runs/{driver}-N{n}-s{seed}.archived.h5     a run taken from an archive (no log)

and in an archive folder, ``{name}.h5`` (a finished run) and ``{name}.stopped.h5.gz``
(a parked log, :mod:`granular.ensemble.sync`).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from granular import drivers
from granular.boundary import PERIODIC, WALLS
from granular.env import check_positive_step, steps_to
from granular.errors import InputError
from granular.prepare import PrepareOptions, check_boundary_request
from granular.run import RunSettings

#: The pressure every run of an ensemble is loaded at (units of the samples' p).
P = 1.0


@dataclass(frozen=True)
class SampleSpec:
    """One run of an ensemble: ``n`` discs prepared with ``seed``, loaded biaxially by
    ``driver`` from q = 0 to ``q_max`` in environment steps of ``dq`` (units of p).

    ``size_ratio``: the samples' diameters are uniform in [size_ratio, 1]
    (:class:`granular.prepare.PrepareOptions`); any but the default 0.5 is part of the
    sample's and the run's file names (:func:`diameter_tag`), so that samples of two
    distributions never share a file, here or in an archive. ``boundary``: ``"walls"``
    (the box, the default) or ``"periodic"`` (a periodic cell, ``-periodic`` in the names).
    """

    n: int
    seed: int
    driver: str = "gqsm"
    q_max: float = 0.2
    dq: float = 1e-3
    driver_options: Mapping[str, Any] = field(default_factory=dict)
    size_ratio: float = PrepareOptions.size_ratio
    boundary: str = WALLS

    def __post_init__(self) -> None:
        if not (isinstance(self.n, (int, np.integer)) and self.n >= 2):
            raise InputError(f"n must be an integer >= 2, got {self.n!r}")
        if not (isinstance(self.seed, (int, np.integer)) and self.seed >= 0):
            raise InputError(f"seed must be an integer >= 0, got {self.seed!r}")
        check_positive_step(self.q_max, self.dq)
        PrepareOptions(size_ratio=self.size_ratio).validate()
        object.__setattr__(self, "size_ratio", float(self.size_ratio))
        check_boundary_request(self.n, self.boundary)

    @property
    def name(self) -> str:
        """File stem of the run: ``{driver}-N{n}-s{seed}``, then ``-d{size_ratio}-1`` for a
        distribution other than the default and ``-periodic`` in a periodic cell."""
        return f"{self.driver}-N{self.n}-s{self.seed}{sample_tag(self.size_ratio, self.boundary)}"

    @property
    def n_steps(self) -> int:
        """Environment steps to reach q_max (the last may be shorter than dq)."""
        return steps_to(self.q_max, self.dq)

    def settings(self) -> RunSettings:
        """The run of this spec (:func:`granular.run.run_one`): biaxial, at p = :data:`P`."""
        return RunSettings(self.driver, dict(self.driver_options), "biaxial", P,
                           float(self.q_max), float(self.dq))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"n": int(self.n), "seed": int(self.seed), "driver": self.driver,
                "q_max": float(self.q_max), "dq": float(self.dq),
                "driver_options": dict(self.driver_options),
                "size_ratio": self.size_ratio, "boundary": self.boundary}


def diameter_tag(size_ratio: float) -> str:
    """``""`` for the default distribution (diameters uniform in [0.5, 1]), else
    ``"-d{size_ratio:g}-1"`` (``"-d0.8-1"``): the suffix of file and folder names that
    tells distributions apart."""
    return "" if size_ratio == PrepareOptions.size_ratio else f"-d{size_ratio:g}-1"


def sample_tag(size_ratio: float, boundary: str = WALLS) -> str:
    """:func:`diameter_tag`, then ``"-periodic"`` for a periodic cell (``""`` for the box):
    the suffix of the names of a sample, its runs and a preset's folders."""
    return diameter_tag(size_ratio) + ("-periodic" if boundary == PERIODIC else "")


def specs_for(sizes: Sequence[int], samples: Sequence[int], *, driver: str = "gqsm",
              q_max: float = 0.2, dq: float = 1e-3, first_seed: int = 0,
              driver_options: Mapping[str, Any] | None = None,
              size_ratio: float = PrepareOptions.size_ratio, boundary: str = WALLS
              ) -> list[SampleSpec]:
    """Specs for ``samples[k]`` samples of ``sizes[k]`` discs, seeds first_seed, +1, ...

    Ordered round-robin over the sizes (the first seed of every size, then the
    second, ...), so that an ensemble stopped part-way holds every size. ``size_ratio``:
    the diameters of every sample are uniform in [size_ratio, 1]; ``boundary``: the box
    (``"walls"``) or a periodic cell.
    """
    if len(sizes) != len(samples):
        raise InputError(f"{len(sizes)} sizes but {len(samples)} sample counts")
    if any(int(m) < 0 for m in samples):
        raise InputError(f"sample counts must be >= 0, got {list(samples)}")
    return [SampleSpec(int(n), first_seed + k, driver, float(q_max), float(dq),
                       dict(driver_options or {}), size_ratio, boundary)
            for k in range(max((int(m) for m in samples), default=0))
            for n, m in zip(sizes, samples, strict=True) if k < int(m)]


def check_drivers(specs: Iterable[SampleSpec]) -> None:
    """Build each driver of the specs once with its options: an unknown driver, an unknown
    option or one out of range raises InputError here, before any sample is prepared."""
    seen = set()
    for spec in specs:
        key = (spec.driver, json.dumps(dict(spec.driver_options), sort_keys=True, default=str))
        if key not in seen:
            seen.add(key)
            drivers.get(spec.driver)(**dict(spec.driver_options))


def sample_path(out: Path, spec: SampleSpec) -> Path:
    """Where the prepared packing of ``spec`` lives."""
    tag = sample_tag(spec.size_ratio, spec.boundary)
    return Path(out) / "samples" / f"N{spec.n}-s{spec.seed}{tag}.h5"


def log_path(out: Path, spec: SampleSpec) -> Path:
    """Where the event log of ``spec`` lives."""
    return Path(out) / "runs" / f"{spec.name}.h5"


def status_path(out: Path, spec: SampleSpec) -> Path:
    """Where the status of ``spec`` is written when its run ends."""
    return Path(out) / "runs" / f"{spec.name}.json"


def archived_path(out: Path, spec: SampleSpec) -> Path:
    """Where the increments of a run taken from an archive live (it has no event log)."""
    return Path(out) / "runs" / f"{spec.name}.archived.h5"


def progress_path(out: Path, spec: SampleSpec) -> Path:
    """Where a running sample records its q and events after every step (removed when
    the run ends and its status is written)."""
    return Path(out) / "runs" / f"{spec.name}.progress.json"


def archive_file(archive: Path, spec: SampleSpec) -> Path:
    """The file of ``spec`` in an archive folder."""
    return Path(archive) / f"{spec.name}.h5"


def parked_file(archive: Path, spec: SampleSpec) -> Path:
    """The parked log of ``spec`` (a stopped run) in an archive folder."""
    return Path(archive) / f"{spec.name}.stopped.h5.gz"
