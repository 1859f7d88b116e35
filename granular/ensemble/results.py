"""The statuses of an ensemble and the increments of its finished runs."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from granular.ensemble.layout import SampleSpec, archived_path, log_path
from granular.ensemble.status import FINISHED, read_status
from granular.errors import FileFormatError, InputError
from granular.io import archive as arc
from granular.io.eventlog import read_eventlog


@dataclass
class EnsembleResult:
    """The statuses of an ensemble (in the order of its specs) and its folder."""

    out: Path
    specs: list[SampleSpec]
    statuses: list[dict[str, Any]]

    @property
    def failed(self) -> list[dict[str, Any]]:
        """Statuses of the samples that failed."""
        return [s for s in self.statuses if s.get("status") == "failed"]

    @property
    def unfinished(self) -> list[dict[str, Any]]:
        """Statuses of the samples not finished: "stopped" or "pending" (a ``stop`` left
        them), or "running" (in another process)."""
        return [s for s in self.statuses if s.get("status") not in FINISHED]

    def samples(self, driver: str | None = None) -> list[Any]:
        """:class:`~granular.analysis.increments.SampleIncrements` of every finished run
        with a log.

        A failed run contributes the events before its failure (each is a complete
        rearrangement between two equilibria); a run that failed in preparation, or
        before its log's first commit, contributes nothing, and so does an unfinished one.
        """
        out = []
        for spec, st in zip(self.specs, self.statuses, strict=True):
            if (driver is not None and spec.driver != driver) or \
                    st.get("status") not in FINISHED:
                continue
            s = run_increments(self.out, spec, st)
            if s is not None:
                out.append(s)
        return out

    def counts(self) -> dict[str, dict[str, int]]:
        """Per driver and size: samples, done, failed, events."""
        out: dict[str, dict[str, int]] = {}
        for spec, st in zip(self.specs, self.statuses, strict=True):
            d = out.setdefault(f"{spec.driver} N={spec.n}",
                               {"samples": 0, "done": 0, "failed": 0, "events": 0})
            d["samples"] += 1
            d["done"] += int(st.get("status") == "done")
            d["failed"] += int(st.get("status") == "failed")
            d["events"] += int(st.get("events", 0))
        return out


def run_increments(out: Path, spec: SampleSpec, status: Mapping[str, Any]) -> Any:
    """The :class:`~granular.analysis.increments.SampleIncrements` of a finished run, from
    its event log or its archived copy; None for a run with no events to give (failed in
    preparation or before its log's first commit)."""
    if status.get("stage") == "prepare":
        return None
    try:  # an archived copy first: a log beside it is an attempt the archive superseded
        if archived_path(out, spec).exists():
            s = arc.read_archived(archived_path(out, spec))[1]
        elif log_path(out, spec).exists():
            s = read_eventlog(log_path(out, spec)).increments()
        else:
            return None
    except FileFormatError:  # a run that failed before its first commit
        return None
    if s is not None:
        s.seed = spec.seed
    return s


def finished_ensemble(specs: Iterable[SampleSpec], out: str | Path) -> EnsembleResult:
    """The samples among ``specs`` that have finished in ``out`` (done or failed), as an
    :class:`EnsembleResult` of those alone; nothing is run. InputError when none has."""
    specs = list(specs)
    out = Path(out)
    kept = [(spec, st) for spec in specs if (st := read_status(out, spec)) is not None]
    if not kept:
        raise InputError(f"no sample of this ensemble has finished in {out}")
    return EnsembleResult(out, [spec for spec, _ in kept],
                          [{**st, "skipped": True} for _, st in kept])
