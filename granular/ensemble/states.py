"""Where each run of an ensemble stands, as rows and as a markdown table with the CPU
hours spent and left (``granular reproduce --status``); nothing is run or written."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from granular.ensemble.layout import SampleSpec, archive_file, log_path, parked_file
from granular.ensemble.status import FINISHED, counts, read_progress, read_status
from granular.io import archive as arc
from granular.io.claim import held, holder

#: The states of :func:`sample_states`, in the order the table shows them.
STATES = ("done", "failed", "running", "stopped", "pending")


def sample_states(specs: Iterable[SampleSpec], out: str | Path, *,
                  archive: str | Path | None = None) -> list[dict[str, Any]]:
    """Where each of ``specs`` stands in the ensemble folder ``out`` (or, for a run not
    finished there, in the archive folder ``archive``, where a parked run counts as
    stopped); nothing is run or written.

    One dict per spec: ``name``, ``driver``, ``n``, ``seed``, ``state`` (one of
    :data:`STATES`: "done" or "failed" from its status; "running" if its progress record
    is fresh; "stopped" if it was started and is not running, so it resumes from its
    checkpoint; "pending" if never started) and, where known, ``q``, ``events``,
    ``moves``, ``cascade``, ``cpu_s`` (over every attempt, where recorded), ``error``,
    and for a run that another process holds, that process's ``holder`` record.
    """
    out = Path(out)
    rows = []
    for spec in specs:
        row: dict[str, Any] = {"name": spec.name, "driver": spec.driver, "n": spec.n,
                               "seed": spec.seed}
        status = read_status(out, spec)
        progress = read_progress(out, spec) if status is None else None
        if status is None and archive is not None:
            if archive_file(archive, spec).exists():
                status = arc.read_archived(archive_file(archive, spec))[0]
            elif progress is None and not log_path(out, spec).exists() and \
                    parked_file(archive, spec).exists():  # parked: it resumes from there
                progress = {**(arc.parked_progress(parked_file(archive, spec)) or {}),
                            "live": False}
        if status is not None:
            row.update(state=status["status"], q=status.get("q"), events=status.get("events"),
                       error=status.get("error"))
            # before cpu_s_total existed, cpu_s of a resumed run was its last part only
            row["cpu_s"] = status.get("cpu_s_total",
                                      None if status.get("resumed") else status.get("cpu_s"))
        elif progress is not None and "q" in progress:
            row.update(state="running" if progress["live"] else "stopped",
                       **{k: progress.get(k) for k in ("q", "events", "moves", "cascade")},
                       cpu_s=progress.get("cpu_s_total"))
        elif held(log_path(out, spec)):  # started elsewhere, no progress record yet
            row["state"] = "running"
        else:
            row["state"] = "stopped" if log_path(out, spec).exists() or progress else "pending"
        if row["state"] == "running":
            who = holder(log_path(out, spec))
            if who:
                row["holder"] = who
        rows.append(row)
    return rows


def _groups(rows: Sequence[Mapping[str, Any]]) -> dict[tuple[str, int], list[Any]]:
    """The rows of :func:`sample_states` per (driver, N), in the order they come."""
    groups: dict[tuple[str, int], list[Mapping[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["driver"], row["n"]), []).append(row)
    return groups


def cpu_left(rows: Sequence[Mapping[str, Any]]) -> dict[tuple[str, int], tuple[float, bool]]:
    """CPU seconds the unfinished samples of each (driver, N) of :func:`sample_states`
    still need, estimated, and whether the estimate is extrapolated.

    A sample of the group costs c_N, the mean CPU of its finished samples; a pending one
    needs c_N, a running or stopped one c_N less its CPU so far (not below 0). A group
    with no finished sample takes c_N = a N^b fitted (least squares in log-log) to the
    other sizes of its driver, when there are two or more: flagged True. Groups with
    nothing to estimate from are left out.
    """
    mean: dict[tuple[str, int], float] = {}
    for key, group in _groups(rows).items():
        cpu = [r["cpu_s"] for r in group if r["state"] in FINISHED and r.get("cpu_s")]
        if cpu:
            mean[key] = float(np.mean(cpu))
    out = {}
    for (driver, n), group in _groups(rows).items():
        cost, extrapolated = mean.get((driver, n)), False
        known = [(m, c) for (d, m), c in mean.items() if d == driver]
        if cost is None and len(known) >= 2:
            b, log_a = np.polyfit(np.log([m for m, _ in known]), np.log([c for _, c in known]), 1)
            cost, extrapolated = float(np.exp(log_a) * n**b), True
        if cost is not None:
            left = [max(cost - (r.get("cpu_s") or 0.0), 0.0) if r["state"] != "pending"
                    else cost for r in group if r["state"] not in FINISHED]
            out[(driver, n)] = (float(sum(left)), extrapolated)
    return out


def format_states(rows: Sequence[Mapping[str, Any]]) -> str:
    """A markdown table of :func:`sample_states` per driver and size, with the CPU hours
    of the finished samples and those left (:func:`cpu_left`), then one line for each
    sample that is running, stopped or failed."""
    left = cpu_left(rows)
    lines = ["| run | N | " + " | ".join(STATES) + " | events (finished) | CPU h (finished) "
             "| CPU h left (est.) |", "|---|---:|" + "---:|" * (len(STATES) + 3)]
    unknown = []  # the groups with samples left and nothing to estimate their CPU from
    for (driver, n), group in _groups(rows).items():
        ended = [r for r in group if r["state"] in FINISHED]
        cpu = [r["cpu_s"] for r in ended if r.get("cpu_s") is not None]
        cpu_text = "n/a" if not cpu else f"{sum(cpu) / 3600:.2f}" + (
            "" if len(cpu) == len(ended) else f" ({len(cpu)} of {len(ended)} recorded)")
        todo, extrapolated = left.get((driver, n), (None, False))
        if todo is None and len(ended) < len(group):
            unknown.append(f"{driver} N = {n}")
        left_text = "n/a" if todo is None else f"{todo / 3600:.2f}" + (
            " (extrapolated in N)" if extrapolated else "")
        lines.append(f"| {driver} | {n} | "
                     + " | ".join(str(sum(r["state"] == s for r in group)) for s in STATES)
                     + f" | {sum(r.get('events') or 0 for r in ended)} | {cpu_text} "
                     f"| {left_text} |")
    if any(v for v, _ in left.values()) or unknown:
        lines.append(f"* left, estimated: {sum(v for v, _ in left.values()) / 3600:.1f} CPU h "
                     "(the mean CPU of a finished sample of each size, less what each "
                     "unfinished one has used)" + (
                         f"; not counted, with no finished sample to estimate from: "
                         f"{', '.join(unknown)}" if unknown else ""))
    for row in rows:
        if row["state"] in ("running", "stopped") and row.get("q") is not None:
            cpu = () if row.get("cpu_s") is None else (f"{row['cpu_s']:.0f} CPU s so far",)
            who = row.get("holder") or {}
            by = (f"pid {who['pid']} on {who.get('host', '?')}",) if "pid" in who else ()
            lines.append(f"* {row['state']}: {row['name']} at q = {row['q']:.4f} "
                         f"({counts(row, *cpu, *by)})")
        elif row["state"] == "stopped":
            lines.append(f"* stopped: {row['name']} (its log resumes from its checkpoint)")
        elif row["state"] == "failed":
            lines.append(f"* failed: {row['name']} at q = {row['q']:.4f}: {row['error']}")
    return "\n".join(lines) + "\n"
