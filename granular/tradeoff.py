"""``granular tradeoff``: speed against accuracy of GQSM, ASD and MD on the samples of the
paper preset, measured against the archived exact GQSM runs (docs/tradeoff.md).

A *setting* is a driver with some of its options changed from their defaults
(:class:`Setting`); :data:`DESIGN` varies one knob at a time around each driver's
defaults. A *unit* is one setting run on one prepared sample (N, seed) from q = 0 to
q_max in steps dq, with an event log and checkpoints. Each unit is written, when it ends,
as an archived run (:func:`granular.io.archive.write_archived`: its status, cost and the
increments of its log) into the study folder, ``{setting}-N{n}-s{seed}.h5``; a unit whose
file exists is skipped, so the same command continues a stopped study. ``stop`` (a
:class:`~granular.run_control.Deadline`) ends the unit in flight at its next checkpoint,
which is parked beside the units (:func:`parked_path`) and resumed next time, with the
same result as one run in one go. A unit in flight is claimed (:mod:`granular.io.claim`),
so several processes started on one study folder share its units.

The reference of every sample is the archived GQSM run of the same sample (``results/paper``,
GQSM defaults): GQSM's exact staircase is not run again. Before a sample's first unit its
packing is prepared (or loaded from ``{folder}/samples``, not meant to be kept) and checked
against the archive: the q at which the first contact force of the prepared sample
vanishes (:func:`first_opening`) must equal the q of the archive's first event.

:func:`summarise` compares each (setting, N) with the reference on the same samples:
|eps22(q) - eps22_ref(q)| at :data:`Q_CHECK`, the KS distance of Delta eps22 over windows
of Delta q (:data:`DELTA_Q`) with the quick preset's treatment of MD's elastic floor
(:func:`granular.analysis.fixed.above_floor`), the reference events found within a
window of q (:func:`match_events`), and the CPU seconds per sample and per unit q.
:func:`write_report` writes the table and the Pareto figure.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from granular import drivers, geometry
from granular.analysis.fixed import Windows, above_floor, windows
from granular.analysis.increments import SampleIncrements
from granular.atomic_write import replace_with
from granular.errors import FileFormatError, FileInUseError, InputError
from granular.io.archive import park, parked_record, read_archived, unpark, write_archived
from granular.io.claim import Claim
from granular.io.eventlog import read_eventlog
from granular.packing import Packing
from granular.registry import parse_spec
from granular.run import RunSettings, run_one
from granular.statics import force_network

#: The q (units of p) at which the error of eps22(q) is measured.
Q_CHECK = (0.05, 0.1, 0.2)
#: The window widths Delta q of the Delta eps22 distributions.
DELTA_Q = (1e-3, 1e-2)
#: The windows of q within which a reference event counts as found: 1e-6, for the
#: methods that place their events in q (GQSM, ASD: at N = 4900 ASD has an event every
#: 6e-5 of q on average, so a window of 1e-4 would find most events by chance); 1e-3,
#: one step, the resolution of MD, whose events are its increments. Each comes with the
#: fraction found by chance (:func:`covered`).
MATCH_WINDOWS = (1e-6, 1e-3)
#: The sizes and sample counts of the study (seeds 0, 1, ...).
SIZES, SAMPLES = (1024, 4900), (8, 2)
#: Largest |q* - q_first| (units of p) between the prepared sample and the archive.
SAME_SAMPLE_TOL = 1e-9
#: Seconds between the progress lines of a unit in flight (an ASD or MD unit at
#: N = 4900 runs for up to an hour).
PROGRESS_EVERY_S = 60.0
#: Most CPU seconds of a unit lost when its process is stopped or killed: the interval
#: of its checkpoints.
CHECKPOINT_EVERY_S = 60.0


@dataclass(frozen=True)
class Setting:
    """A driver (``method``) with ``options`` changed from its defaults, run on samples of
    ``sizes``; ``q_max`` a shorter q range than the study's (None: the study's)."""

    method: str
    options: Mapping[str, Any] = field(default_factory=dict)
    sizes: tuple[int, ...] = (1024,)
    q_max: float | None = None

    @property
    def label(self) -> str:
        """``md k_n=1e+04`` (``md defaults`` for no change)."""
        knobs = " ".join(f"{k}={_fmt(v)}" for k, v in self.options.items())
        return f"{self.method} {knobs or 'defaults'}"

    @property
    def slug(self) -> str:
        """File-name form of the label: ``md-k_n-1e+04``, ``md-defaults``."""
        return self.label.replace(" ", "-").replace("=", "-")

    @property
    def spec(self) -> str:
        """The driver spec ``NAME[:KEY=VALUE...]``."""
        return ":".join([self.method, *(f"{k}={json.dumps(v)}" for k, v in self.options.items())])


def _fmt(v: Any) -> str:
    return format(v, "g") if isinstance(v, float) else str(v)


#: The study's design: every driver at its defaults, then one knob at a time. Cheap
#: settings come first, so a study stopped part-way holds every method; the GQSM
#: variants run at N = 1024 only (an N = 4900 GQSM run takes 1.5-3.6 CPU hours), damped MD
#: to q = 0.01 only (it took 3e4-3e5 steps per increment already at N = 64).
DESIGN: tuple[Setting, ...] = (
    Setting("asd", {}, (1024, 4900)),
    Setting("asd", {"rattlers": "frozen"}, (1024, 4900)),
    Setting("asd", {"rattlers": "strict"}),
    Setting("asd", {"cutoff": 0.05}),
    Setting("asd", {"cutoff": 0.2}),
    Setting("md", {}, (1024, 4900)),
    Setting("md", {"k_n": 1e3}),
    Setting("md", {"k_n": 1e4}),
    Setting("md", {"k_n": 1e6}),
    Setting("md", {"tol": 1e-3}),
    Setting("md", {"tol": 1e-4}),
    Setting("md", {"tol": 1e-6}),
    Setting("md", {"dt_factor": 0.05}),
    Setting("md", {"dt_factor": 0.2}),
    Setting("gqsm", {"newton_tol": 1e-10}),
    Setting("gqsm", {"newton_tol": 1e-8}),
    Setting("gqsm", {"opening": "steepest"}),
    Setting("md", {"relax": "damped"}, q_max=0.01),
)


def check_settings(settings: Iterable[Setting]) -> None:
    """Build each setting's driver once: an unknown method or knob, or a value out of
    range, raises InputError before any work."""
    for s in settings:
        if s.method not in drivers.available():
            raise InputError(f"unknown method {s.method!r}; available: "
                             f"{', '.join(drivers.available())}")
        drivers.get(s.method)(**dict(s.options))
        if s.q_max is not None and not (math.isfinite(s.q_max) and s.q_max > 0):
            raise InputError(f"setting {s.label}: q_max must be > 0, got {s.q_max}")


def setting_from_spec(spec: str, sizes: Sequence[int]) -> Setting:
    """A :class:`Setting` from a driver spec ``NAME[:KEY=VALUE...]``, run at ``sizes``."""
    _, name, options = parse_spec(spec)
    return Setting(name, options, tuple(int(n) for n in sizes))


@dataclass(frozen=True)
class Unit:
    """One setting on one sample: (setting, n, seed) to ``q_max`` in steps ``dq``."""

    setting: Setting
    n: int
    seed: int
    q_max: float
    dq: float

    @property
    def name(self) -> str:
        """File stem: ``{slug}-N{n}-s{seed}``."""
        return f"{self.setting.slug}-N{self.n}-s{self.seed}"


def units(settings: Sequence[Setting], sizes: Sequence[int], samples: Sequence[int],
          q_max: float, dq: float) -> list[Unit]:
    """The units of a study, round-robin over the seeds (seed 0 of every size and setting,
    then seed 1, ...): a study stopped part-way has every setting on its first samples."""
    if len(sizes) != len(samples):
        raise InputError(f"{len(sizes)} sizes but {len(samples)} sample counts")
    if not (math.isfinite(q_max) and q_max > 0 and math.isfinite(dq) and 0 < dq <= q_max):
        raise InputError(f"need 0 < dq <= q_max, got dq = {dq}, q_max = {q_max}")
    out = []
    for k in range(max(samples, default=0)):
        for n, m in zip(sizes, samples, strict=True):
            for s in settings:
                if k < m and n in s.sizes:
                    out.append(Unit(s, int(n), k, min(q_max, s.q_max or q_max), float(dq)))
    return out


# ------------------------------------------------------------------- the reference
def reference_path(reference: str | Path, n: int, seed: int) -> Path:
    """The archived GQSM run of sample (n, seed) in the archive folder ``reference``."""
    return Path(reference) / f"gqsm-N{n}-s{seed}.h5"


def read_reference(reference: str | Path, n: int, seed: int, q_max: float,
                   dq: float) -> SampleIncrements:
    """The increments of the archived GQSM run of (n, seed): a finished run with GQSM's
    defaults, steps ``dq``, to ``q_max`` or beyond; InputError otherwise."""
    path = reference_path(reference, n, seed)
    if not path.exists():
        raise InputError(f"no reference run {path} (the GQSM archive of sample N = {n}, "
                         f"seed {seed})")
    status, inc = read_archived(path)
    if status.get("status") != "done" or inc is None or inc.failure:
        raise InputError(f"{path}: the reference run did not finish ({status.get('status')})")
    if status.get("driver_options"):
        raise InputError(f"{path}: the reference ran with options {status['driver_options']}, "
                         "not GQSM's defaults")
    if not math.isclose(float(status["dq"]), dq, rel_tol=1e-12) or \
            float(status["q_max"]) < q_max - 1e-12:
        raise InputError(f"{path}: steps {status['dq']} to q = {status['q_max']}; the study "
                         f"needs steps {dq} to q = {q_max}")
    return inc


def first_opening(packing: Packing, p: float = 1.0) -> float:
    """q* (units of p) at which the first contact force of the rigid network vanishes.

    The forces of an isostatic network are linear in the load: f(q) = f0 + q f1 with
    f0 = f(0), f1 = f(1) - f(0) (loads F1 = p L2, F2 = (p + q) L1). The first force to
    vanish does so at q* = min over f1_c < 0 of -f0_c / f1_c (inf if none decreases):
    where every rigid method's first event is.
    """
    f0 = force_network(packing, geometry.biaxial_forces(p, 0.0, packing.lengths)).forces
    f1 = force_network(packing, geometry.biaxial_forces(p, p, packing.lengths)).forces - f0
    dec = f1 < 0
    return float(np.min(-f0[dec] / f1[dec]) / p) if np.any(dec) else math.inf


def check_same_sample(packing: Packing, ref: SampleIncrements, what: str) -> float:
    """|q* - q of the reference's first event| (:func:`first_opening`); InputError above
    :data:`SAME_SAMPLE_TOL`, or when the reference has no event and q* comes before its
    end: the prepared sample is not the one the reference ran on."""
    if ref.n != packing.n:
        raise InputError(f"{what}: the reference has {ref.n} discs, the sample {packing.n}")
    q_star = first_opening(packing)
    if ref.n_events == 0:
        if q_star <= ref.q_end:
            raise InputError(f"{what}: the prepared sample's first force vanishes at q = "
                             f"{q_star:.6g}, but the reference has no event up to q = "
                             f"{ref.q_end:g}: not the same sample")
        return 0.0
    diff = abs(q_star - float(ref.columns["q"][0]))
    if not diff <= SAME_SAMPLE_TOL:
        raise InputError(f"{what}: the prepared sample's first force vanishes {diff:.3g} "
                         "away from the reference's first event: not the same sample")
    return diff


def load_sample(folder: Path, n: int, seed: int) -> Packing:
    """The prepared packing (n, seed) from ``folder/samples``, prepared and saved if
    missing (preparation is deterministic)."""
    from granular.prepare import prepare

    path = folder / "samples" / f"N{n}-s{seed}.h5"
    with Claim(path, wait=True):  # another process preparing it: wait for its file
        if path.exists():
            try:
                return Packing.load(path)
            except FileFormatError:
                pass
        packing = prepare(n, seed=seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        packing.save(path)
    return packing


# ------------------------------------------------------------------- running units
@dataclass
class StudyRun:
    """What :func:`run_study` did: units run now, found finished, left (stopped), and
    left to another process running them (``busy``)."""

    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    left: list[str] = field(default_factory=list)
    busy: list[str] = field(default_factory=list)


def unit_path(folder: str | Path, unit: Unit) -> Path:
    """The file of ``unit`` in the study folder."""
    return Path(folder) / f"{unit.name}.h5"


def _check_finished(path: Path, unit: Unit) -> None:
    """InputError if the finished unit at ``path`` ran another q range or step."""
    status, _ = read_archived(path)
    if not (math.isclose(status["q_max"], unit.q_max) and math.isclose(status["dq"], unit.dq)):
        raise InputError(f"{path} ran to q = {status['q_max']} in steps {status['dq']}, the "
                         f"study asks {unit.q_max} in steps {unit.dq}; move it away or ask "
                         "the same")


def parked_path(path: Path) -> Path:
    """Where the event log of a stopped unit whose file is ``path`` is parked:
    ``{name}.stopped.h5.gz`` beside it, its cost so far in ``{name}.stopped.json``."""
    return path.with_name(path.stem + ".stopped.h5.gz")


def run_unit(unit: Unit, packing: Packing, path: Path,
             stop: Callable[[], bool] | None = None,
             say: Callable[[str], None] | None = None) -> dict[str, Any] | None:
    """Run ``unit`` on ``packing`` and write it to ``path``; its status, or None if
    ``stop`` ended it first.

    The run keeps an event log with checkpoints (every :data:`CHECKPOINT_EVERY_S`) in
    ``inflight/`` beside ``path``. A stopped unit parks it (:func:`parked_path`, with its
    CPU and wall seconds so far) and the next call resumes from its last checkpoint, with
    the same result as one run in one go (a unit stopped inside the reset of its first
    run has no log yet and leaves nothing); a log left by a killed process is resumed too.
    The status's ``cpu_s`` and ``wall_s`` add up the parts. ``say`` gets a progress line
    (q, events, CPU s) every :data:`PROGRESS_EVERY_S` seconds."""
    settings = RunSettings(unit.setting.method, dict(unit.setting.options), "biaxial", 1.0,
                           unit.q_max, unit.dq)
    log, parked = path.parent / "inflight" / path.name, parked_path(path)
    record = log.with_suffix(".json")
    log.parent.mkdir(parents=True, exist_ok=True)
    if parked.exists() and not log.exists():
        replace_with(record, json.dumps(unpark(parked, log) or {}).encode())
    spent = json.loads(record.read_text()) if log.exists() and record.exists() else {}
    load0, wall0, cpu0 = os.getloadavg()[0], time.time(), time.process_time()

    def cost() -> dict[str, float]:
        return {"cpu_s": spent.get("cpu_s", 0.0) + time.process_time() - cpu0,
                "wall_s": spent.get("wall_s", 0.0) + time.time() - wall0}

    last = [wall0]

    def progress(env: Any) -> None:
        if time.time() - last[0] >= PROGRESS_EVERY_S:
            last[0] = time.time()
            so_far = cost()
            replace_with(record, json.dumps(so_far).encode())  # kept if the process dies
            if say is not None:
                say(f"  {unit.name}: q = {env.q:.4f} of {unit.q_max:g}, {env.n_events} "
                    f"events, {so_far['cpu_s']:.0f} CPU s")

    outcome = run_one(packing, settings, log, resume="if_sound", stop=stop,
                      on_progress=progress, progress_every_s=PROGRESS_EVERY_S,
                      checkpoint_every_s=CHECKPOINT_EVERY_S, record_errors=True)
    spent_now = cost()
    if outcome.stopped or outcome.interrupted:
        if log.exists():  # a stop inside the reset of a fresh run leaves no log to park
            park(log, {**spent_now, "q": float(outcome.env.q)}, parked)
            log.unlink()
        record.unlink(missing_ok=True)
        return None
    sample = read_eventlog(log).increments() if outcome.env.step_index > 0 else None
    status = {"status": "failed" if outcome.failure else "done", "method": unit.setting.method,
              "options": dict(unit.setting.options), "label": unit.setting.label,
              "n": unit.n, "seed": unit.seed, "q_max": unit.q_max, "dq": unit.dq,
              "q": float(outcome.env.q), "events": 0 if sample is None else sample.n_events,
              "failure": outcome.failure or "", **spent_now,
              "load_average": [load0, os.getloadavg()[0]],
              "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    write_archived(path, status, sample)
    for leftover in (log, record, parked, parked_record(parked)):
        leftover.unlink(missing_ok=True)
    return status


def run_study(folder: str | Path, reference: str | Path, planned: Sequence[Unit], *,
              stop: Callable[[], bool] | None = None,
              say: Callable[[str], None] = print) -> StudyRun:
    """Run every unit of ``planned`` whose file is not in ``folder`` yet, in order, until
    ``stop`` answers True (the unit in flight is parked at its last checkpoint and resumes
    next time, :func:`run_unit`); ``say`` gets a line per unit. Each sample is checked
    against its reference before its first unit runs.

    A unit is claimed (:class:`~granular.io.claim.Claim` on its file) while it runs, so
    several processes on one study share its units: one that finds a unit claimed by
    another leaves it to that process and goes on with the next."""
    folder = Path(folder)
    check_settings(list({u.setting.label: u.setting for u in planned}.values()))
    done = StudyRun()
    todo = []
    for u in planned:
        path = unit_path(folder, u)
        if path.exists():
            _check_finished(path, u)
            done.skipped.append(u.name)
        else:
            todo.append(u)
    refs = {(u.n, u.seed): read_reference(reference, u.n, u.seed, u.q_max, u.dq)
            for u in todo}
    folder.mkdir(parents=True, exist_ok=True)
    checked: dict[tuple[int, int], Packing] = {}
    for k, u in enumerate(todo):
        if stop is not None and stop():
            done.left = [v.name for v in todo[k:]]
            break
        path = unit_path(folder, u)
        try:
            claim = Claim(path).acquire()
        except FileInUseError as exc:
            done.busy.append(u.name)
            say(f"{u.name}: left to another process ({exc})")
            continue
        with claim:
            if path.exists():  # another process finished it since the listing
                _check_finished(path, u)
                done.skipped.append(u.name)
                continue
            key = (u.n, u.seed)
            if key not in checked:
                packing = load_sample(folder, u.n, u.seed)
                diff = check_same_sample(packing, refs[key], f"N = {u.n}, seed {u.seed}")
                say(f"sample N = {u.n}, seed {u.seed}: the same as the reference's "
                    f"(first opening {diff:.1e} from its first event)")
                checked = {key: packing}
            status = run_unit(u, checked[key], path, stop, say)
        if status is None:
            done.left = [v.name for v in todo[k:]]
            say(f"stopped in {u.name}: parked at its last checkpoint, it resumes next time")
            break
        done.ran.append(u.name)
        say(f"[{len(done.skipped) + len(done.ran)}/{len(planned)}] {u.name}: "
            f"{status['cpu_s']:.1f} CPU s to q = {status['q']:g}, {status['events']} events"
            + (f", FAILED: {status['failure']}" if status["failure"] else ""))
    return done


# ------------------------------------------------------------------- the metrics
def eps22_at(s: SampleIncrements, q: float) -> float:
    """eps22(q) - eps22(0) at the step end q (the reset row is q = 0, which leaves MD's
    compression at the reset out); NaN if the run did not reach q."""
    k = np.flatnonzero(np.abs(s.steps_q - q) <= 1e-9 * max(1.0, abs(q)))
    return float(s.steps_eps22[k[0]] - s.steps_eps22[0]) if len(k) else math.nan


def ks_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sample Kolmogorov-Smirnov distance sup_x |F_a(x) - F_b(x)|
    (scipy.stats.ks_2samp); NaN if a side is empty."""
    from scipy.stats import ks_2samp

    if len(a) == 0 or len(b) == 0:
        return math.nan
    with warnings.catch_warnings():   # ties: scipy falls back to the asymptotic p
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(ks_2samp(a, b).statistic)


def found_within(x: np.ndarray, y: np.ndarray, window: float) -> np.ndarray:
    """(len(x),) bool: whether some y lies within ``window`` of each x (|x - y| <= window)."""
    x, y = np.asarray(x, float), np.sort(np.asarray(y, float))
    if len(y) == 0:
        return np.zeros(len(x), dtype=bool)
    i = np.searchsorted(y, x)
    lo, hi = y[np.clip(i - 1, 0, len(y) - 1)], y[np.clip(i, 0, len(y) - 1)]
    return np.minimum(np.abs(x - lo), np.abs(x - hi)) <= window


def match_events(ref_q: np.ndarray, q: np.ndarray, window: float) -> tuple[int, int]:
    """(reference events with an event of the method within ``window`` of q, events of
    the method with a reference event within ``window``): recall and precision counts."""
    return int(found_within(ref_q, q, window).sum()), int(found_within(q, ref_q, window).sum())


def covered(q: np.ndarray, window: float, q_end: float) -> float:
    """The fraction of [0, q_end] within ``window`` of some q: the chance that a reference
    event placed at random is found (the length of the union of [q - w, q + w] clipped
    to [0, q_end], over q_end)."""
    if q_end <= 0 or len(q) == 0:
        return 0.0
    lo = np.clip(np.sort(np.asarray(q, float)) - window, 0.0, q_end)
    hi = np.clip(np.sort(np.asarray(q, float)) + window, 0.0, q_end)
    total, start, end = 0.0, lo[0], hi[0]
    for a, b in zip(lo[1:], hi[1:], strict=True):
        if a > end:
            total, start = total + (end - start), a
        end = max(end, b)
    return float((total + end - start) / q_end)


def _cat(ws: Sequence[Windows]) -> Windows:
    return Windows(ws[0].n, ws[0].delta_q, np.concatenate([w.delta_eps22 for w in ws]),
                   np.concatenate([w.C for w in ws]), np.concatenate([w.C_over_N for w in ws]))


def window_metrics(pairs: Sequence[tuple[SampleIncrements, SampleIncrements]],
                   delta_q: float, soft: bool = False) -> dict[str, float]:
    """KS distances of Delta eps22 over windows of ``delta_q`` between the method and the
    reference (pairs (method, reference) of the same samples, each cut at the q the
    method reached): ``ks`` all windows, ``ks_c`` those with a contact lost (C > 0),
    ``ks_floor`` those above the method's elastic floor x0 (``soft``: MD,
    :func:`above_floor`, NaN when it has no window without a lost contact to measure x0
    on; a rigid method: x0 = 0), and the fractions of windows above x0 (``active``,
    ``active_ref``)."""
    mine = _cat([windows(m, delta_q, m.q_end) for m, _ in pairs])
    ref = _cat([windows(r, delta_q, m.q_end) for m, r in pairs])
    out = {"ks": ks_distance(mine.delta_eps22, ref.delta_eps22),
           "ks_c": ks_distance(mine.delta_eps22[mine.C > 0], ref.delta_eps22[ref.C > 0]),
           "windows": int(len(mine.delta_eps22)), "ks_floor": math.nan,
           "floor": math.nan, "active": math.nan, "active_ref": math.nan}
    if not soft:
        a, b = mine.delta_eps22[mine.delta_eps22 > 0], ref.delta_eps22[ref.delta_eps22 > 0]
        out.update(ks_floor=ks_distance(a, b), floor=0.0,
                   active=len(a) / max(len(mine.delta_eps22), 1),
                   active_ref=len(b) / max(len(ref.delta_eps22), 1))
        return out
    try:
        f = above_floor(ref, mine)
        out.update(ks_floor=f["ks"], floor=f["floor"], active=f["soft_fraction"],
                   active_ref=f["rigid_fraction"])
    except InputError:
        pass
    return out


def event_metrics(pairs: Sequence[tuple[SampleIncrements, SampleIncrements]],
                  window: float) -> dict[str, float]:
    """Fraction of the reference events (q up to what the method reached) found by the
    method within ``window`` of q (``found``), the fraction a reference event placed at
    random would find (``chance``, :func:`covered`), and the fraction of the method's
    events (those with a contact lost) that a reference event explains (``true``)."""
    found = n_ref = true = n_mine = 0
    chance = 0.0
    for m, r in pairs:
        rq = r.columns["q"][r.columns["q"] <= m.q_end + 1e-12]
        mq = m.columns["q"][m.columns["c"] > 0]
        a, b = match_events(rq, mq, window)
        found, n_ref, true, n_mine = found + a, n_ref + len(rq), true + b, n_mine + len(mq)
        chance += covered(mq, window, m.q_end) * len(rq)
    return {"found": found / n_ref if n_ref else math.nan,
            "true": true / n_mine if n_mine else math.nan,
            "chance": chance / n_ref if n_ref else math.nan, "ref_events": n_ref,
            "events": n_mine}


def compare_runs(pairs: Sequence[tuple[SampleIncrements, SampleIncrements]],
                 cpu_s: Sequence[float], soft: bool = False) -> dict[str, Any]:
    """Every metric of one (setting, N) over its samples: pairs (method, reference), the
    CPU seconds of each method run, ``soft`` for soft contacts (MD)."""
    row: dict[str, Any] = {"samples": len(pairs), "seeds": [int(m.seed) for m, _ in pairs]}
    for q in Q_CHECK:
        e = [abs(eps22_at(m, q) - eps22_at(r, q)) for m, r in pairs]
        e = [x for x in e if math.isfinite(x)]
        row[f"err_eps22_{q:g}"] = float(np.mean(e)) if e else math.nan
        ref = [abs(eps22_at(r, q)) for _, r in pairs]
        row[f"eps22_ref_{q:g}"] = float(np.mean(ref))
    for dq in DELTA_Q:
        row[f"dq{dq:g}"] = window_metrics(pairs, dq, soft)
    for w in MATCH_WINDOWS:
        row[f"match{w:g}"] = event_metrics(pairs, w)
    q_run = float(sum(m.q_end for m, _ in pairs))
    row.update(q_reached=min(m.q_end for m, _ in pairs), cpu_s=float(np.mean(cpu_s)),
               cpu_s_per_q=float(sum(cpu_s) / q_run) if q_run > 0 else math.nan)
    return row


def summarise(folder: str | Path, reference: str | Path) -> list[dict[str, Any]]:
    """One row per (setting, N) of the finished units in ``folder`` (all their metrics,
    :func:`compare_runs`), and one per N for the reference itself (its cost as archived)."""
    groups: dict[tuple[str, int], list[tuple[dict[str, Any], SampleIncrements]]] = {}
    for path in sorted(Path(folder).glob("*-N*-s*.h5")):
        status, inc = read_archived(path)
        if inc is None:
            continue
        groups.setdefault((status["label"], int(status["n"])), []).append((status, inc))
    rows = []
    for n in sorted({n for _, n in groups}):
        refs = {}
        for (_, m), members in groups.items():
            if m == n:
                for st, _ in members:
                    refs[st["seed"]] = read_archived(reference_path(reference, n, st["seed"]))
        seeds = sorted(refs)
        ref_pairs = [(refs[k][1], refs[k][1]) for k in seeds]
        rows.append({"label": "gqsm reference", "method": "gqsm", "options": {}, "n": n,
                     **compare_runs(ref_pairs, [refs[k][0]["cpu_s_total"] for k in seeds]),
                     "failures": 0, "reference": True})
        for (label, m), members in sorted(groups.items(), key=lambda g: _order(g[0][0])):
            if m != n:
                continue
            members.sort(key=lambda x: x[0]["seed"])
            pairs = [(inc, refs[st["seed"]][1]) for st, inc in members]
            st0 = members[0][0]
            rows.append({"label": label, "method": st0["method"], "options": st0["options"],
                         "n": n, **compare_runs(pairs, [st["cpu_s"] for st, _ in members],
                                                st0["method"] == "md"),
                         "failures": sum(st["status"] != "done" for st, _ in members),
                         "reference": False})
    return rows


def failures(folder: str | Path) -> list[str]:
    """One line per unit of ``folder`` that ended in a driver failure: its name, the q it
    reached and the driver's message (a unit that failed at the reset has no increments
    and no row in :func:`summarise`)."""
    out = []
    for path in sorted(Path(folder).glob("*-N*-s*.h5")):
        status, _ = read_archived(path)
        if status.get("status") != "done":
            out.append(f"{path.stem} (q = {status['q']:g}): {status['failure']}")
    return out


def _order(label: str) -> int:
    """The position of a setting in :data:`DESIGN` (others after it)."""
    labels = [s.label for s in DESIGN]
    return labels.index(label) if label in labels else len(labels)


# ------------------------------------------------------------------- the report
def _e(v: float) -> str:
    return "-" if v is None or not math.isfinite(v) else (f"{v:.2g}" if v == 0 else f"{v:.1e}")


def _f(v: float, spec: str = ".2f") -> str:
    return "-" if v is None or not math.isfinite(v) else format(v, spec)


def table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The markdown table of :func:`summarise`'s rows, then the reference's mean eps22 at
    :data:`Q_CHECK` per N (the scale of the errors)."""
    head = ("| N | setting | samples | q reached | CPU s / sample | CPU s / unit q "
            "| err eps22 @ 0.05 | @ 0.1 | @ 0.2 | KS C>0, Delta q 1e-3 | above floor "
            "| KS C>0, 1e-2 | above floor | events found (1e-6) | (1e-3) | by chance (1e-3) "
            "| true events (1e-3) |")
    lines = [head, "|---:|---|" + "---:|" * 15]
    for r in rows:
        a, b = r["dq0.001"], r["dq0.01"]
        lines.append(
            f"| {r['n']} | {r['label']} | {r['samples']} | {r['q_reached']:g} "
            f"| {_f(r['cpu_s'], '.1f')} | {_f(r['cpu_s_per_q'], '.0f')} "
            + " ".join(f"| {_e(r[f'err_eps22_{q:g}'])}" for q in Q_CHECK)
            + f" | {_f(a['ks_c'], '.3f')} | {_f(a['ks_floor'], '.3f')} | {_f(b['ks_c'], '.3f')} "
            f"| {_f(b['ks_floor'], '.3f')} | {_f(r['match1e-06']['found'])} "
            f"| {_f(r['match0.001']['found'])} | {_f(r['match0.001']['chance'])} "
            f"| {_f(r['match0.001']['true'])} |")
    scale = [f"N = {r['n']}: " + ", ".join(f"{r[f'eps22_ref_{q:g}']:.2g}" for q in Q_CHECK)
             for r in rows if r["reference"]]
    return ("\n".join(lines) + "\n\nMean eps22 of the reference at q = "
            + ", ".join(f"{q:g}" for q in Q_CHECK) + ": " + "; ".join(scale) + ".\n")


#: The panels of the Pareto figure: (key path into a row, axis label, log axis).
PANELS = ((("err_eps22_0.2",), r"$|\varepsilon_{22} - \varepsilon_{22}^{GQSM}|$ at q = 0.2",
           True),
          (("err_eps22_0.05",), r"$|\varepsilon_{22} - \varepsilon_{22}^{GQSM}|$ at q = 0.05",
           True),
          (("dq0.001", "ks_c"), r"KS distance of $\Delta\varepsilon_{22}$ (C > 0), "
                                r"$\Delta q = 10^{-3}$", False),
          (("dq0.01", "ks_c"), r"KS distance of $\Delta\varepsilon_{22}$ (C > 0), "
                               r"$\Delta q = 10^{-2}$", False),
          (("match0.001", "missed"), "fraction of the reference events missed (window 1e-3)",
           False))

_COLOURS = {"gqsm": "Greens", "asd": "Blues", "md": "Oranges"}
_MARKERS = "osD^v<>ph*X"


def _value(row: Mapping[str, Any], keys: Sequence[str]) -> float:
    if keys[-1] == "missed":
        found = row[keys[0]]["found"]
        return 1.0 - found if math.isfinite(found) else math.nan
    v: Any = row
    for k in keys:
        v = v[k]
    return float(v)


def _styles(plt: Any, labels: Sequence[str]) -> dict[str, tuple[Any, str]]:
    """(colour, marker) of each setting: a colour scale per method, a marker each."""
    style = {}
    for method, cmap_name in _COLOURS.items():
        mine = [lb for lb in labels if lb.split(" ")[0] == method]
        cmap = plt.get_cmap(cmap_name)
        for k, lb in enumerate(mine):
            style[lb] = (cmap(0.45 + 0.5 * k / max(len(mine) - 1, 1)), _MARKERS[k % len(_MARKERS)])
    return style


def _legend_label(row: Mapping[str, Any], q_max: float) -> str:
    """The setting's label, with where it stopped when it did not reach ``q_max``."""
    if row["q_reached"] < q_max - 1e-9:
        return f"{row['label']} (to q = {row['q_reached']:.2g} only)"
    return row["label"]


def plot(rows: Sequence[Mapping[str, Any]], path: str | Path, title: str) -> Path:
    """The Pareto figure: CPU s per sample against each error of :data:`PANELS`, one
    marker per setting (filled at the smallest N, hollow at the others), named in one
    legend; on a log axis an error of 0 is drawn at the axis' left end."""
    from matplotlib.ticker import NullFormatter

    from granular.analysis.figures import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(2, 3, figsize=(16, 9.5))
    labels = list(dict.fromkeys(r["label"] for r in rows))
    style = _styles(plt, labels)
    q_max = max(r["q_reached"] for r in rows)
    n_min = min(r["n"] for r in rows)
    handles: dict[str, tuple[Any, str]] = {}
    for ax, (keys, xlabel, log) in zip(axes.flat, PANELS, strict=False):
        vals = [_value(r, keys) for r in rows]
        pos = [v for v in vals if math.isfinite(v) and v > 0]
        floor = min(pos) / 10 if pos else 1e-12
        for r, v in zip(rows, vals, strict=True):
            if not math.isfinite(v):
                continue
            colour, marker = style[r["label"]]
            h = ax.scatter(max(v, floor) if log else v, r["cpu_s"], s=70, marker=marker,
                           facecolors=colour if r["n"] == n_min else "none",
                           edgecolors=colour, linewidths=1.5, zorder=3)
            handles.setdefault(r["label"], (h, _legend_label(r, q_max)))
        if log:
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(NullFormatter())
            xlabel += f" (0 drawn at {floor:.0e})"
        else:
            ax.set_xlim(-0.03, 1.03)
        ax.set_yscale("log")
        ax.set_xlabel(xlabel, fontsize=9)
        ax.set_ylabel("CPU s per sample")
        ax.grid(True, which="major", alpha=0.3)
    legend_ax = axes.flat[-1]
    legend_ax.axis("off")
    shown = [handles[lb] for lb in labels if lb in handles]
    legend_ax.legend([h for h, _ in shown], [t for _, t in shown], loc="center", fontsize=8,
                     title=f"setting (filled: N = {n_min}; hollow: larger N)",
                     title_fontsize=8, ncol=1 if len(shown) <= 14 else 2)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _clean(obj: Any) -> Any:
    """JSON-ready: NaN and inf as None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def write_report(folder: str | Path, reference: str | Path,
                 figure: str | Path | None = None) -> tuple[list[dict[str, Any]], list[Path]]:
    """Summarise the finished units of ``folder`` (:func:`summarise`) into
    ``folder/report.md`` (the table), ``folder/report.json`` (every metric) and the Pareto
    figure (``figure``, default ``folder/tradeoff.png``); (rows, files written)."""
    from granular.atomic_write import replace_with

    folder = Path(folder)
    rows = summarise(folder, reference)
    if not rows:
        return rows, []
    md, js = folder / "report.md", folder / "report.json"
    failed = failures(folder)
    text = table(rows) + ("\nUnits that ended in a driver failure (their increments up to "
                          "it are in the table):\n\n" + "".join(f"* {line}\n" for line in failed)
                          if failed else "")
    replace_with(md, text.encode())
    replace_with(js, json.dumps(_clean({"q_check": Q_CHECK, "delta_q": DELTA_Q,
                                        "match_windows": MATCH_WINDOWS, "rows": rows,
                                        "failures": failed}),
                                indent=1).encode())
    counts = {n: max(r["samples"] for r in rows if r["n"] == n) for n in {r["n"] for r in rows}}
    title = ("Cost against error of GQSM, ASD and MD settings, each against the archived "
             "GQSM runs of the same samples (steps dq = 1e-3); samples per setting: "
             + ", ".join(f"up to {m} of N = {n}" for n, m in sorted(counts.items())))
    png = plot(rows, figure or folder / "tradeoff.png", title)
    return rows, [md, js, png]
