"""The files that say where a run of an ensemble stands: its status (written when it
ends) and its progress record (rewritten while it runs), read back here."""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from granular.atomic_write import replace_with
from granular.ensemble.layout import SampleSpec, log_path, progress_path, status_path
from granular.io.claim import held
from granular.run import differing, settings_differ

#: Where claims on files hold nothing (:mod:`granular.io.claim`), a progress record older
#: than this is a run's that was killed (a live one is rewritten every PROGRESS_EVERY_S):
#: not shown as running.
STALE_S = 120.0


#: The statuses of a finished run (it has a status file); a ``stop`` leaves the others
#: "stopped" or "pending", and a run that another process holds is "running".
FINISHED = ("done", "failed")


def in_flight(out: Path, specs: Iterable[SampleSpec]) -> list[str]:
    """'name q=... (events, moves[, moves of the cascade in progress])' for each of
    ``specs`` with a progress record, i.e. running now when ``specs`` are the unfinished
    ones of an ensemble that is running."""
    out_lines = []
    for spec in specs:
        p = read_progress(out, spec)
        if p is not None and p["live"]:
            out_lines.append(f"{spec.name} q={p['q']:.4f} ({counts(p)})")
    return out_lines


def counts(record: Mapping[str, Any], *extra: str) -> str:
    """``E events, M moves, C in this cascade, extra...``: the counts of a progress record
    (moves and cascade where it has them, then the ``extra`` texts)."""
    parts = [f"{record['events']} events"]
    if record.get("moves") is not None:
        parts.append(f"{record['moves']} moves")
    if record.get("cascade"):
        parts.append(f"{record['cascade']} in this cascade")
    return ", ".join([*parts, *extra])


def read_progress(out: Path, spec: SampleSpec) -> dict[str, Any] | None:
    """The last progress record of ``spec`` with its age (``age_s``, from the file's
    modification time) and ``live`` (its run is going on: a process, this one included,
    holds the claim on its log; where claims hold nothing, the record is younger than
    :data:`STALE_S` and not written by a run that stopped at its ``stop``), or None if
    there is none or it cannot be read."""
    path = progress_path(out, spec)
    try:
        record = json.loads(path.read_text())
        age = time.time() - path.stat().st_mtime
    except (OSError, json.JSONDecodeError):
        return None
    if not (isinstance(record, dict) and "q" in record):
        return None
    live = held(log_path(out, spec))
    if live is None:
        live = age <= STALE_S and not record.get("stopped")
    return {**record, "age_s": age, "live": live}


def read_status(out: Path, spec: SampleSpec) -> dict[str, Any] | None:
    """The status of a finished sample, or None if it has not finished.

    InputError if the folder holds a run of the same name made with other settings
    (q_max, dq or driver options): reusing it would mix two ensembles.
    """
    path = status_path(out, spec)
    if not path.exists():
        return None
    try:
        status = json.loads(path.read_text())
    except json.JSONDecodeError:  # cannot happen with the atomic write; treat as unfinished
        return None
    check_same_status(path, status, spec)
    return status


def check_same_status(path: Path, status: Mapping[str, Any], spec: SampleSpec) -> None:
    """InputError unless the run of ``status`` had the settings of ``spec`` (q_max, dq and
    driver options), in the words of :func:`granular.run.settings_differ`."""
    mine = spec.to_dict()
    keys = ("q_max", "dq", "driver_options")
    stored = {k: status.get(k) for k in keys}
    given = {k: mine[k] for k in keys}
    if differing(stored, given):
        raise settings_differ(path, stored, given)


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    replace_with(path, json.dumps(data, indent=1, sort_keys=True).encode())
