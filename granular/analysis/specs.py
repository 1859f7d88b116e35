"""Analysers named on the command line: ``NAME[:KEY=VALUE...]`` specs, built and saved.

``granular run/compare/reproduce --analyser SPEC`` attaches, to each run, the analyser
registered as ``NAME`` (entry-point group ``granular.analysers``) built with the
keyword arguments ``KEY=VALUE`` (values read as JSON when they parse). Its results are
written beside the run's event log, as ``<log stem>.<NAME>.json``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from granular import registry
from granular.analysis.base import Analyser
from granular.errors import InputError

#: Analysers the command line attaches itself, or that need a path: not for --analyser.
NOT_FOR_THE_CLI = ("eventlog",)


def parse_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """``name[:key=value[:key=value...]]`` -> (name, options), the syntax of driver specs
    (:func:`granular.registry.parse_spec`); InputError when it is malformed."""
    _, name, options = registry.parse_spec(spec, "analyser")
    return name, options


def build(spec: str) -> Analyser:
    """A fresh analyser of ``spec``; InputError naming an unknown analyser or option."""
    from granular import analysis

    name, options = parse_spec(spec)
    if name in NOT_FOR_THE_CLI:
        raise InputError(f"analyser {name!r} is written by the command itself; choose one "
                         f"of {choices()}")
    cls = analysis.get(name)
    try:
        return cls(**options)
    except TypeError as exc:
        raise InputError(f"analyser {name!r} does not take the options {sorted(options)} "
                         f"({exc})") from None


def check(specs: Sequence[str]) -> list[str]:
    """The specs, each built once so that a bad one stops the command before any work."""
    specs = list(specs)
    names = [parse_spec(s)[0] for s in specs]
    if len(set(names)) != len(names):
        raise InputError(f"an analyser is named twice: {names}")
    for spec in specs:
        build(spec)
    return specs


def choices() -> list[str]:
    """The analysers ``--analyser`` accepts: every registered one but the event log."""
    from granular import analysis

    return [n for n in analysis.available() if n not in NOT_FOR_THE_CLI]


def results_path(log: str | Path, spec: str) -> Path:
    """Where the results of ``spec``'s analyser go: ``<log stem>.<name>.json`` beside it."""
    log = Path(log)
    return log.with_name(f"{log.stem}.{parse_spec(spec)[0]}.json")


def save(analyser: Analyser, spec: str, log: str | Path) -> Path:
    """Write the analyser's results (JSON) beside ``log``; return the path."""
    path = results_path(log, spec)
    name, options = parse_spec(spec)
    payload = {"analyser": name, "options": options,
               "log": Path(log).name, "n_events": analyser.n_events,
               "n_steps": analyser.n_steps, "results": dict(analyser.results)}
    path.write_text(json.dumps(payload, indent=1, default=_plain))
    return path


def save_concluded(specs: Sequence[str], analysers: Sequence[Analyser],
                   log: str | Path) -> list[Path]:
    """:func:`save` each of ``analysers`` (built from ``specs``, in order) that saw a run to
    its end (``concluded``: not so when the driver's reset failed); the paths written."""
    return [save(a, spec, log) for spec, a in zip(specs, analysers, strict=True)
            if a.concluded]


def _plain(obj: Any) -> Any:
    """JSON for what ``json`` cannot write: arrays, numpy scalars, dataclasses, paths."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    return str(obj)
