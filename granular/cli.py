"""The granular command line: granular prepare, info, run, compare, reproduce and tradeoff.

Every command takes -o/--output, --arch and, where runs are made, --driver(s) and
--analyser with the same spec syntax NAME[:KEY=VALUE...]. Results go to stdout;
progress bars, banners and messages to stderr.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from granular.errors import FileFormatError, GranularError, InputError


def _num(x: float, spec: str = ".6g") -> str:
    """``x`` formatted by ``spec``, with -0 written 0 (a strain of -0 means nothing)."""
    return format(float(x) + 0.0, spec)


def _output_file(path: str | Path, what: str = "-o/--output") -> Path:
    """``path`` as a Path whose folder exists (InputError otherwise: nothing is created)."""
    path = Path(path)
    folder = path.resolve().parent
    if not folder.is_dir():
        raise InputError(f"{what}: the folder {folder} does not exist; create it first")
    return path


def _announce(args: argparse.Namespace, n: int) -> None:
    """The estimated cost of preparing ``n`` discs, on stderr, after checking the memory."""
    from granular.prepare import check_memory, format_cost

    check_memory(n)
    if not getattr(args, "quiet", False):
        print(f"granular: preparing N = {n} takes {format_cost(n)} (estimated)",
              file=sys.stderr)


def parse_diameters(text: str) -> float:
    """``"DMIN,DMAX"`` (``"0.8,1"``) as the size ratio DMIN / DMAX (lengths are in units of
    the largest diameter); InputError unless two finite numbers with 0 < DMIN <= DMAX whose
    ratio PrepareOptions accepts."""
    from granular.prepare import PrepareOptions

    try:
        dmin, dmax = (float(t) for t in text.split(","))
    except ValueError:
        raise InputError(f"--diameters must be DMIN,DMAX (two numbers), got {text!r}") from None
    if not (np.isfinite(dmin) and np.isfinite(dmax) and 0 < dmin <= dmax):
        raise InputError(f"--diameters DMIN,DMAX needs 0 < DMIN <= DMAX, got {text!r}")
    try:
        PrepareOptions(size_ratio=dmin / dmax).validate()
    except InputError as exc:
        raise InputError(f"--diameters {text}: {exc}") from None
    return dmin / dmax


def _cmd_prepare(args: argparse.Namespace) -> int:
    from granular.prepare import check_boundary_request, check_request, prepare
    from granular.statics import IsostaticityReport

    out = _output_file(args.output)
    check_request(args.n, args.seed, args.p)
    check_boundary_request(args.n, args.boundary)
    _announce(args, args.n)
    t0 = time.perf_counter()
    packing = prepare(args.n, seed=args.seed, p=args.p, progress=not args.quiet, arch=args.arch,
                      boundary=args.boundary, size_ratio=parse_diameters(args.diameters))
    elapsed = time.perf_counter() - t0
    packing.metadata["wall_time_s"] = round(elapsed, 3)
    path = packing.save(out)
    print(IsostaticityReport.from_dict(packing.metadata["isostaticity"]))  # checked by prepare
    print(f"saved {path} ({packing.n} discs, {elapsed:.1f} s)")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    """Describe a sample (and check it again) or summarise an event log."""
    from granular.io.eventlog import read_eventlog

    out = _output_file(args.output) if args.output else None
    try:
        text = _log_summary(args.path, read_eventlog(args.path))
    except FileFormatError:  # not a log: a sample, or the sample's own message
        text = _sample_summary(args.path)
    if out is None:
        print(text)
    else:
        out.write_text(text + "\n")
        print(f"wrote {out}", file=sys.stderr)
    return 0


def _sample_summary(path: str) -> str:
    from granular.analysis.order import bond_order
    from granular.packing import Packing
    from granular.prepare import size_ratio_of
    from granular.statics import isostaticity

    packing = Packing.load(path)
    meta = packing.metadata
    lines = [f"{path}: {packing!r}", f"  boundary: {packing.boundary}"]
    lines += [f"  {key}: {meta[key]}" for key in ("generator", "n", "seed", "p", "attempt")
              if key in meta]
    d = 2.0 * packing.radii
    if meta.get("generator") == "granular.prepare":
        lines.append(f"  diameters: uniform in [{_num(size_ratio_of(meta))}, 1] (size_ratio); "
                     f"drawn {_num(d.min(), '.4g')} to {_num(d.max(), '.4g')}")
    else:
        lines.append(f"  diameters: {_num(d.min(), '.4g')} to {_num(d.max(), '.4g')}")
    if packing.n >= 3:
        lines.append(f"  {bond_order(packing).summary()}")
    lines.append(str(isostaticity(packing, float(meta.get("p", 1.0)))))
    return "\n".join(lines)


def _diameter_note(meta: dict[str, Any]) -> str:
    """``", diameters uniform in [0.8, 1]"`` for a sample of granular.prepare, else ``""``."""
    from granular.prepare import size_ratio_of

    if meta.get("generator") != "granular.prepare":
        return ""
    return f", diameters uniform in [{_num(size_ratio_of(meta))}, 1]"


def _log_summary(path: str, data: Any) -> str:
    """Sample, driver, options, q reached, events, checkpoint and status of an event log."""
    a, steps = data.attrs, data.steps
    q, q_max = float(steps["q"][-1]), a.get("q_max")
    meta = data.sample.metadata
    if "failure" in a:
        status = f"failed: {a['failure']}"
    elif q_max is not None and q >= float(q_max) - 1e-12:
        status = "finished"
    else:
        status = "unfinished: continue it with granular run ... --resume"
    slot = data.committed.get("slot", -1)
    lines = [f"{path}: event log of a {a.get('driver', '?')} run",
             f"  sample: {data.sample.n} discs, seed {meta.get('seed', '?')}, "
             f"p = {_num(a.get('p', np.nan))}{_diameter_note(meta)}"
             + (", periodic cell" if data.sample.periodic else ""),
             f"  driver: {a.get('driver', '?')}, options {a.get('driver_options') or {}}",
             f"  loading: {a.get('loading', '?')}, dq = {a.get('dq', '?')}, "
             f"q_max = {q_max if q_max is not None else '?'}",
             f"  reached: q = {_num(q)} after {data.n_steps - 1} steps, eps22 = "
             f"{_num(steps['eps22'][-1])}, eps_v = {_num(steps['eps_v'][-1])}",
             f"  events: {data.n_events}" + (
                 f", first at q = {_num(data.events['q'][0])}, total d eps22 = "
                 f"{_num(np.sum(data.events['deps22']))}" if data.n_events else ""),
             "  checkpoint: " + ("committed (the run can be resumed from it)" if slot >= 0
                                 else "none (this driver does not checkpoint)"),
             f"  status: {status}"]
    return "\n".join(lines)


def _parse_options(items: Sequence[str], flag: str = "--option") -> dict[str, Any]:
    """``KEY=VALUE`` strings as a dict; values are JSON when they parse, else strings."""
    from granular.registry import parse_option

    return dict(parse_option(item, f"{flag} expects KEY=VALUE, got {item!r}")
                for item in items)


def _one_driver(args: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    """(driver, options) of ``granular run``: ``--driver NAME[:KEY=VALUE...]`` and the
    ``--option KEY=VALUE`` items (the same key twice with two values is an error)."""
    from granular.registry import parse_spec

    specs = args.driver or ["gqsm"]
    if len(specs) != 1:
        raise InputError(f"granular run takes one driver, got {specs} (compare them with "
                         "granular compare)")
    _, name, options = parse_spec(specs[0])
    for key, value in _parse_options(args.option).items():
        if key in options and options[key] != value:
            raise InputError(f"driver option {key!r} is given twice: {options[key]!r} and "
                             f"{value!r}")
        options[key] = value
    return name, options


def _cmd_run(args: argparse.Namespace) -> int:
    """Deform a sample from q = 0 to q_max in steps of dq, writing an event log, which
    this process claims first (another process writing it is an error)."""
    from granular.io.claim import Claim

    out = _output_file(args.output)
    if Path(args.sample).exists() and out.exists() and out.samefile(args.sample):
        raise InputError(f"-o/--output {out} is the input sample itself; name another file")
    with Claim(out):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    """:func:`_cmd_run` once the output is claimed: :func:`granular.run.run_one` with a
    progress bar, a budget and SIGTERM as a stop."""
    from granular.analysis import specs as analyser_specs
    from granular.env import check_positive_step
    from granular.packing import Packing
    from granular.run import RunSettings, run_one
    from granular.run_control import (
        Deadline,
        interruptible,
        parse_duration,
        sigint_latched,
        sigterm_stops,
    )

    q_max, dq = float(args.q_max), float(args.dq)
    check_positive_step(q_max, dq, "--q-max", "--dq")
    budget = parse_duration(args.stop_after) if args.stop_after is not None else None
    out = Path(args.output)
    driver, options = _one_driver(args)
    specs = analyser_specs.check(args.analyser)
    sample = Packing.load(args.sample)
    settings = RunSettings(driver, options, args.loading, args.p, q_max, dq)
    bar = _RunBar(out, q_max, dq, quiet=args.quiet)
    t0 = time.perf_counter()
    try:
        # a batch queue's SIGTERM stops as the budget does; a Ctrl-C is never lost
        with sigterm_stops(), sigint_latched():
            deadline = Deadline.after(budget) if budget is not None else Deadline.never()
            outcome = run_one(sample, settings, out, resume="yes" if args.resume else "no",
                              overwrite=args.force, analysers=specs,
                              stop=interruptible(deadline),
                              on_start=bar.start, on_progress=bar.progress,
                              checkpoint_every_s=args.checkpoint_every, interruptible=True)
    finally:
        bar.close()
    status = _end_message(outcome, args)
    for path in outcome.written:
        print(f"wrote {path}")
    env = outcome.env
    elapsed = time.perf_counter() - t0
    if outcome.in_reset:  # the counters of the log (if any) were never read back
        print(f"{out}: no step run ({elapsed:.1f} s)")
        return status
    print(f"{out}: {env.step_index} steps, {env.n_events} events, "
          f"{_state_note(env, outcome.inside)} ({elapsed:.1f} s)")
    return status


class _RunBar:
    """The progress bar of ``granular run`` (tqdm on stderr; nothing when ``quiet``): q
    reached, events per second and the driver's moves (:meth:`Driver.progress`)."""

    def __init__(self, out: Path, q_max: float, dq: float, quiet: bool):
        self.out, self.q_max, self.dq, self.quiet = out, q_max, dq, quiet
        self.bar: Any = None
        self.t0, self.start_events = time.perf_counter(), 0

    def start(self, env: Any) -> None:
        """After the reset: say if there is nothing to do, and open the bar."""
        from granular.env import steps_to

        self.t0, self.start_events = time.perf_counter(), env.n_events
        if env.step_index >= steps_to(self.q_max, self.dq):
            print(f"{self.out}: already at step {env.step_index} (q = {_num(env.q)}); "
                  "nothing to do")
        if not self.quiet:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=round(self.q_max, 12), initial=round(env.q, 12), unit="q",
                            desc="granular run", dynamic_ncols=True,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| q={n:.4f}/{total:.4f} "
                                       "[{elapsed}<{remaining}{postfix}]")

    def progress(self, env: Any) -> None:
        """Redraw (at most every 0.1 s): the bar moves inside cascades too."""
        if self.bar is None:
            return
        counters = env.driver.progress()
        rate = (env.n_events - self.start_events) / max(time.perf_counter() - self.t0, 1e-9)
        self.bar.set_postfix_str(
            f"events={env.n_events}, {rate:.1f} events/s"
            + (f", moves={counters.moves}" if counters.moves is not None else "")
            + (f" ({counters.cascade} in this cascade)" if counters.cascade else ""),
            refresh=False)
        self.bar.update(round(env.q, 12) - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _end_message(outcome: Any, args: argparse.Namespace) -> int:
    """How the run ended, on stderr; its exit status (0, 1 for a driver failure, 130 for
    Ctrl-C, 143 for SIGTERM)."""
    from granular.run_control import terminated

    env, status = outcome.env, 0
    if outcome.interrupted:
        print(f"\ngranular: interrupted at q = {_num(env.q)}; continue with --resume",
              file=sys.stderr)
        return 130
    if outcome.stopped:
        why = "on SIGTERM" if terminated() else f"after {args.stop_after}"
        if outcome.in_reset and not args.resume:
            print(f"granular: stopped {why} in the driver's first relaxation, before any "
                  "step; nothing was written: run the same command again", file=sys.stderr)
        elif outcome.in_reset:
            print(f"granular: stopped {why} in the driver's reset, before any step; the "
                  "log is as it was: continue with --resume", file=sys.stderr)
        else:
            print(f"granular: stopped {why} at q = {_num(env.q)} (checkpoint committed); "
                  "continue with --resume", file=sys.stderr)
        status = 143 if terminated() else 0
    if outcome.failure is not None:
        print(f"granular: driver stopped at q = {_num(env.q)}: {outcome.failure}",
              file=sys.stderr)
        status = 1
    return status


def _state_note(env: Any, inside: bool) -> str:
    """``q = ..., eps22 = ...`` of the run's last state, labelled when it is a state inside
    a step (an interrupted rearrangement: not an equilibrium, and not reproducible)."""
    if not env.step_index and not inside:
        return f"q = {_num(env.q)}"
    # the lengths from the driver's state: env.packing would re-validate the discs, and a
    # driver that leaves rattlers behind (ASD) may have some outside the box by now
    lengths = np.asarray(env.driver.state().u)[-2:]
    eps22 = _num(env.loading.strains(lengths).eps22)
    if inside:
        return (f"q = {_num(env.q)}, eps22 = {eps22} inside a step (a rearrangement in "
                "progress, not an equilibrium: the log ends at its last committed state)")
    return f"q = {_num(env.q)}, eps22 = {eps22}"


def _driver_specs(items: Sequence[str] | None, default: Sequence[str]) -> tuple[str, ...]:
    """The driver specs of ``--drivers`` (space- or comma-separated), each checked: an
    unknown driver or option raises InputError here, before any sample is prepared."""
    from granular import drivers
    from granular.registry import parse_spec

    specs = tuple(d.strip() for item in (items or default) for d in item.split(",")
                  if d.strip())
    if not specs:
        raise InputError("--drivers names no driver")
    for spec in specs:
        _, name, options = parse_spec(spec)
        drivers.get(name)(**options)
    return specs


def _cmd_compare(args: argparse.Namespace) -> int:
    """Run several drivers on the same fresh samples and write comparison.png/json."""
    from granular.analysis import specs as analyser_specs
    from granular.compare import compare_drivers, compare_increments
    from granular.prepare import check_boundary_request, check_request, prepare

    if args.samples < 1:
        raise InputError(f"--samples must be >= 1, got {args.samples}")
    drivers = _driver_specs(args.driver, ["asd,gqsm"])
    specs = analyser_specs.check(args.analyser)
    check_request(args.n, args.seed, 1.0)
    check_boundary_request(args.n, args.boundary)
    _output_file(args.output)
    _announce(args, args.n)
    packings = [prepare(args.n, seed=args.seed + k, progress=False, boundary=args.boundary)
                for k in range(args.samples)]
    study = args.study or ("increments" if any(d.split(":")[0] == "md" or ":" in d
                                               for d in drivers) else "staircase")
    if study == "increments":
        result = compare_increments(packings, drivers=drivers, q_max=args.q_max, dq=args.dq,
                                    out_dir=args.output, progress=not args.quiet,
                                    analysers=specs)
    else:
        result = compare_drivers(packings, q_max=args.q_max, dq=args.dq, drivers=drivers,
                                 out_dir=args.output, analysers=specs)
    print(result.table())
    print(f"wrote {result.png} and {result.json}")
    for path in result.written:  # the event logs and analyser results of the runs
        print(f"wrote {path}")
    return 0


def _cmd_tradeoff(args: argparse.Namespace) -> int:
    """Run the speed/accuracy study's units not yet in OUTPUT (bounded, resumable) and
    write its report."""
    from granular import tradeoff as t
    from granular.io.archive import parked_progress
    from granular.io.claim import Claim, held
    from granular.reproduce import parse_ints, per_size
    from granular.run_control import Deadline, parse_duration, sigterm_stops, terminated

    budget = parse_duration(args.stop_after) if args.stop_after is not None else None
    sizes = parse_ints(args.sizes, "--sizes") if args.sizes else t.SIZES
    samples = per_size(parse_ints(args.samples, "--samples"), len(sizes)) if args.samples \
        else per_size(t.SAMPLES, len(sizes)) if len(sizes) == len(t.SAMPLES) \
        else per_size((t.SAMPLES[0],), len(sizes))
    if args.setting:
        settings = [t.setting_from_spec(spec, sizes) for spec in args.setting]
    else:
        methods = [m for m in ",".join(args.methods).split(",") if m] if args.methods \
            else ["asd", "md", "gqsm"]
        unknown = sorted(set(methods) - {s.method for s in t.DESIGN})
        if unknown:
            raise InputError(f"--methods: no setting of {unknown} in the design; it has "
                             "asd, md and gqsm (or give --setting SPEC)")
        settings = [s for s in t.DESIGN if s.method in methods]
    md_q = args.md_q_max
    if md_q is not None:
        settings = [replace(s, q_max=min(md_q, s.q_max or md_q)) if s.method == "md" else s
                    for s in settings]
    t.check_settings(settings)
    planned = t.units(settings, sizes, samples, args.q_max, args.dq)
    out = Path(args.output)
    if args.list:
        for u in planned:
            path = t.unit_path(out, u)
            parked = parked_progress(t.parked_path(path)) or {}
            state = ("done   " if path.exists() else "running" if held(path) else
                     "stopped" if "q" in parked else "pending")
            at = f", parked at q = {parked['q']:.4g}" if state == "stopped" else ""
            print(f"{state} {u.name} (q <= {u.q_max:g}{at})")
        return 0
    if not args.report_only:
        stop = Deadline.after(budget) if budget is not None else Deadline.never()
        print(f"granular tradeoff: {len(planned)} units ({len(settings)} settings, N = "
              f"{list(sizes)} x {list(samples)} samples) into {out}; reference "
              f"{args.reference}", flush=True)
        with sigterm_stops():
            res = t.run_study(out, args.reference, planned, stop=stop,
                              say=lambda line: print(line, flush=True))
        print(f"granular tradeoff: {len(res.ran)} units run, {len(res.skipped)} were done, "
              + (f"{len(res.busy)} run by another process, " if res.busy else "")
              + f"{len(res.left)} left" + (" (run the same command again to go on)"
                                           if res.left else ""))
        if terminated():
            return 143
    with Claim(out / "report", wait=True):  # one process at a time writes the report
        rows, files = t.write_report(out, args.reference, args.figure)
    if not rows:
        print(f"granular tradeoff: no unit has finished in {out}; no report")
        return 0
    print(files[0].read_text(), end="")   # the table and the failures (report.md)
    for path in files:
        print(f"wrote {path}")
    return 0


def _preset_options(items: Sequence[str], md_items: Sequence[str], driver: str = "gqsm"
                    ) -> tuple[dict[str, Any], dict[str, Any]]:
    """(options of ``driver``, MD options) of ``--option [DRIVER:]KEY=VALUE`` (no prefix:
    ``driver``, the ensemble's) and of the older ``--md-option KEY=VALUE``."""
    from granular.registry import parse_spec

    options: dict[str, dict[str, Any]] = {driver: {}, "md": _parse_options(md_items,
                                                                            "--md-option")}
    for item in items:
        head = item.split(":", 1)[0]
        if ":" in item and "=" not in head:
            _, name, given = parse_spec(item)
        else:
            name, given = driver, _parse_options([item])
        if name not in options:
            raise InputError(f"--option {item!r}: this ensemble runs the drivers {driver} "
                             f"and md, not {name!r}")
        options[name].update(given)
    return options[driver], options["md"]


def _cmd_reproduce(args: argparse.Namespace) -> int:
    """Run a preset ensemble (restartable) and write the report folder."""
    from granular.reproduce import custom, parse_ints, per_size, preset, reproduce
    from granular.run_control import parse_duration, sigterm_stops, terminated

    budget = parse_duration(args.stop_after) if args.stop_after is not None else None
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    base = preset(args.preset, driver=args.driver)
    md = {}
    if args.no_md or args.driver != "gqsm":  # the MD comparison is GQSM's
        md = {"md_sizes": (), "md_samples": ()}
    elif args.md_sizes is not None:
        md_sizes = parse_ints(args.md_sizes, "--md-sizes")
        md_samples = parse_ints(args.md_samples or "1", "--md-samples")
        md = {"md_sizes": md_sizes, "md_samples": per_size(md_samples, len(md_sizes))}
    options, md_options = _preset_options(args.option, args.md_option, args.driver)
    p = custom(base, sizes=parse_ints(args.sizes, "--sizes") if args.sizes else None,
               samples=parse_ints(args.samples, "--samples") if args.samples else None,
               q_max=args.q_max, dq=args.dq, md_q_max=args.md_q_max, n_boot=args.n_boot,
               first_seed=args.seed, options=options or None,
               md_options=md_options or None, unload_samples=args.unload_samples, **md,
               size_ratio=parse_diameters(args.diameters) if args.diameters else None,
               boundary=args.boundary)
    if args.reference is not None and p.driver == "gqsm":
        raise InputError("--reference is the GQSM archive that --driver asd is compared with; "
                         "a GQSM ensemble has none")
    out = Path(args.output or f"reproduce-{p.folder}"
               + ("" if p.driver == "gqsm" else f"-{p.driver}"))
    if args.status:
        return _reproduce_status(p, out, args.archive)
    _output_file(out)
    if not args.finished_only:
        from granular.prepare import check_memory

        check_memory(max((*p.sizes, *p.md_sizes)))
    print(f"granular reproduce: preset {p.name}, {p.driver.upper()} N = {list(p.sizes)} x "
          f"{list(p.samples)}"
          f" samples, q <= {p.q_max:g}; report in {out}")
    with sigterm_stops():  # a batch queue's SIGTERM: runs stop at checkpoints, as at budget
        report = reproduce(p, out, workers=args.workers, scheduler=args.scheduler,
                           progress=not args.quiet, finished_only=args.finished_only,
                           archive=args.archive, park=args.park, analysers=args.analyser,
                           stop_after=budget, retry_failed=args.retry_failed,
                           reference=args.reference, against=args.against)
    status = 143 if terminated() else 0
    if report is None:
        print(f"granular reproduce: no sample has finished yet; no report in {out}")
        return status
    n_failed = len(report.ensemble.failed)
    left = report.results["unfinished"]
    print(f"{report.summary}: {len(report.ensemble.specs)} samples ({n_failed} failed)"
          + (f", {len(left)} unfinished left out" if left else "")
          + f", {len(report.figures)} figures, {report.wall_s:.0f} s")
    print((out / "exponents.md").read_text(), end="")
    return status


def _reproduce_status(p: Any, out: Path, archive: str | None) -> int:
    """``granular reproduce --status``: where each sample stands; runs and writes nothing."""
    from granular.ensemble import format_states, sample_states
    from granular.reproduce import md_available

    if not (out / "ensemble").is_dir() and archive is None:
        raise InputError(f"{out} holds no ensemble (no {out / 'ensemble'} folder)")
    specs = p.specs(md_available() and any(m > 0 for m in p.md_samples))
    print(format_states(sample_states(specs, out / "ensemble", archive=archive)), end="")
    return 0


def _names(kind: str) -> str:
    """The registered names of ``kind`` (drivers, loading, analysers), for help texts."""
    from granular import analysis, drivers, loading
    from granular.analysis.specs import NOT_FOR_THE_CLI

    registry = {"drivers": drivers.registry, "loading": loading.registry,
                "analysers": analysis.registry}[kind]
    return ", ".join(n for n in registry.names() if n not in NOT_FOR_THE_CLI)


def _common() -> argparse.ArgumentParser:
    """The options every command shares: --arch."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--arch", default=None,
                        help="Taichi backend: cpu (default), gpu, cuda, vulkan, metal; the "
                             "environment variable GRANULAR_ARCH sets the default")
    return common


def _add_run_options(r: argparse.ArgumentParser, several: bool) -> None:
    """--driver/--drivers and --analyser, as run, compare and reproduce share them."""
    if several:
        r.add_argument("--drivers", "--driver", dest="driver", nargs="+", default=None,
                       metavar="SPEC",
                       help="driver specs NAME[:KEY=VALUE...], space- or comma-separated, "
                            "e.g. gqsm md md:relax=damped:damping=1 (default asd,gqsm); "
                            f"drivers: {_names('drivers')}")
    else:
        r.add_argument("--driver", "--drivers", dest="driver", action="append", default=None,
                       metavar="SPEC",
                       help="the driver, NAME[:KEY=VALUE...] (default gqsm); drivers: "
                            f"{_names('drivers')}")
    r.add_argument("--analyser", action="append", default=[], metavar="SPEC",
                   help="attach an analyser to every run, NAME[:KEY=VALUE...] (repeatable); "
                        "its results go beside the run's event log as STEM.NAME.json; "
                        f"analysers: {_names('analysers')}")


def _parser_prepare(sub: Any, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser("prepare", parents=[common],
                       help="prepare an isostatic sample by isotropic compaction")
    p.add_argument("--n", type=int, default=1024, help="number of discs (default 1024)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--p", type=float, default=1.0, help="confining pressure (default 1)")
    p.add_argument("--boundary", choices=["walls", "periodic"], default="walls",
                   help="the box (walls, default) or a periodic cell (periodic, n >= 32)")
    p.add_argument("--diameters", default="0.5,1", metavar="DMIN,DMAX",
                   help="diameters uniform in [DMIN, DMAX], in units of DMAX (default 0.5,1)")
    p.add_argument("-o", "--output", required=True, help="HDF5 file to write")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no estimate")
    p.set_defaults(func=_cmd_prepare)

    i = sub.add_parser("info", parents=[common],
                       help="describe a sample (checking its isostaticity) or an event log")
    i.add_argument("path", help="HDF5 sample (granular prepare) or event log (granular run)")
    i.add_argument("-o", "--output", default=None,
                   help="write the report to this file instead of stdout")
    i.set_defaults(func=_cmd_info)


def _parser_run(sub: Any, common: argparse.ArgumentParser) -> None:
    r = sub.add_parser("run", parents=[common],
                       help="deform a sample quasi-statically and log every event")
    r.add_argument("sample", help="HDF5 sample written by granular prepare")
    _add_run_options(r, several=False)
    r.add_argument("--loading", default="biaxial",
                   help=f"loading path (default biaxial): {_names('loading')}")
    r.add_argument("--q-max", type=float, default=0.2,
                   help="final deviator q, a stress as p is (default 0.2)")
    r.add_argument("--dq", type=float, default=1e-3, help="step of q (default 0.001)")
    r.add_argument("--p", type=float, default=None,
                   help="pressure (default: the sample's, else 1)")
    r.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="driver option (repeatable; the same as --driver NAME:KEY=VALUE)")
    r.add_argument("-o", "--output", required=True, help="HDF5 event log to write")
    r.add_argument("--checkpoint-every", type=float, default=60.0, metavar="SECONDS",
                   help="inside a long GQSM cascade, commit a checkpoint at most this often "
                        "(default 60; inf: only between steps)")
    r.add_argument("--stop-after", default=None, metavar="DURATION",
                   help="wall-time budget (2h30m, 90m, 5400): then commit a checkpoint, "
                        "inside a cascade if need be, and stop (continue with --resume)")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true",
                   help="continue the run in OUTPUT from its checkpoint")
    g.add_argument("--force", action="store_true", help="overwrite OUTPUT if it exists")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=_cmd_run)

    c = sub.add_parser("compare", parents=[common],
                       help="run several drivers on the same samples and compare")
    c.add_argument("--n", type=int, default=256, help="number of discs (default 256)")
    c.add_argument("--samples", type=int, default=2, help="number of samples (default 2)")
    c.add_argument("--seed", type=int, default=0, help="seed of the first sample (default 0)")
    c.add_argument("--boundary", choices=("walls", "periodic"), default="walls",
                   help="the samples in the box (walls, default) or in a periodic cell "
                        "(periodic, n >= 32)")
    c.add_argument("--q-max", type=float, default=0.2,
                   help="final deviator q, a stress as p is (default 0.2)")
    c.add_argument("--dq", type=float, default=1e-3, help="step of q (default 0.001)")
    _add_run_options(c, several=True)
    c.add_argument("--study", choices=("staircase", "increments"), default=None,
                   help="staircase: events of each driver (ASD vs GQSM); increments: "
                        "Delta eps22 and C/N per fixed dq, KS tests against the first "
                        "driver (default: increments when a spec is md or has options)")
    c.add_argument("-o", "--output", required=True, help="directory to write the comparison to")
    c.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no estimate")
    c.set_defaults(func=_cmd_compare)


def _parser_reproduce(sub: Any, common: argparse.ArgumentParser) -> None:
    rp = sub.add_parser("reproduce", parents=[common],
                        help="run the paper's ensemble (or a preset) and write figures, the "
                             "exponent table and a summary")
    rp.add_argument("--preset", choices=("quick", "paper", "polydispersity", "bulk"),
                    default="quick",
                    help="quick: N <= 144, 1-10 minutes on 2 cores, a check of the pipeline; "
                         "paper: the paper's ensemble, N = 1024-4900, tens of CPU hours; "
                         "polydispersity: N = 1024 and 1936 with the paper's counts, "
                         "diameters uniform in [0.8, 1] unless --diameters says otherwise; "
                         "bulk: the paper's ensemble in periodic cells")
    rp.add_argument("--boundary", choices=("walls", "periodic"), default=None,
                    help="the samples' boundary (default: the preset's; periodic for bulk, "
                         "walls for the others); periodic is in the default folder and "
                         "the file names (-periodic)")
    rp.add_argument("--diameters", default=None, metavar="DMIN,DMAX",
                    help="diameters of the samples, uniform in [DMIN, DMAX] (default: the "
                         "preset's; 0.5,1 but for polydispersity); a distribution other "
                         "than 0.5,1 is in the default folder and the file names")
    rp.add_argument("--driver", choices=("gqsm", "asd"), default="gqsm",
                    help="the driver of the ensemble: gqsm (default), or asd on the same "
                         "samples (same sizes and seeds; report on the finite mean, tail and "
                         "unloading, beside GQSM's archive with --reference); no MD with asd")
    rp.add_argument("--reference", default=None, metavar="DIR",
                    help="with --driver asd: the GQSM archive of the same samples (e.g. "
                         "results/paper), whose runs the report sets beside the ASD's")
    rp.add_argument("--against", default=None, metavar="REPORT",
                    help="the folder of an earlier report of another ensemble (e.g. the "
                         "box's beside the bulk's): the summary sets the exponents side by "
                         "side, with their differences and paired systematic errors")
    rp.add_argument("--unload-samples", type=int, default=None, metavar="COUNT",
                    help="with --driver asd: load and unload the first COUNT seeds of each "
                         "size and compare the strain (default 1; 0: none)")
    rp.add_argument("--sizes", default=None, help="custom sizes, e.g. 64,100,144")
    rp.add_argument("--samples", default=None,
                    help="samples per size: one count, or one per size (e.g. 8,6,4)")
    rp.add_argument("--q-max", type=float, default=None, help="final q/p of the runs")
    rp.add_argument("--dq", type=float, default=None, help="environment step of q")
    rp.add_argument("--md-sizes", default=None, help="custom MD sizes (comma-separated)")
    rp.add_argument("--md-samples", default=None, help="MD samples: one count or one per size")
    rp.add_argument("--md-q-max", type=float, default=None, help="final q/p of the MD runs")
    rp.add_argument("--no-md", action="store_true", help="skip the MD comparison")
    rp.add_argument("--option", action="append", default=[], metavar="[DRIVER:]KEY=VALUE",
                    help="driver option of every run of DRIVER, gqsm (the default) or md "
                         "(repeatable; VALUE parsed as JSON when it can be)")
    rp.add_argument("--md-option", action="append", default=[], metavar="KEY=VALUE",
                    help="the same as --option md:KEY=VALUE")
    rp.add_argument("--analyser", action="append", default=[], metavar="SPEC",
                    help="attach an analyser to every run that runs, NAME[:KEY=VALUE...] "
                         "(repeatable); results beside each log in OUTPUT/ensemble/runs; "
                         f"analysers: {_names('analysers')}")
    rp.add_argument("--n-boot", type=int, default=None, help="bootstrap replicates")
    rp.add_argument("--seed", type=int, default=None, help="seed of the first sample (0)")
    rp.add_argument("-o", "--output", "--out", dest="output", default=None,
                    help="report folder (default reproduce-PRESET, reproduce-PRESET-dDMIN-1 "
                         "for diameters other than 0.5,1); the ensemble goes to "
                         "OUTPUT/ensemble and resumes when run again")
    _parser_reproduce_sittings(rp)
    rp.set_defaults(func=_cmd_reproduce)


def _parser_reproduce_sittings(rp: argparse.ArgumentParser) -> None:
    """The options of ``granular reproduce`` for where and how long the samples run."""
    rp.add_argument("--workers", type=int, default=None,
                    help="local worker processes (default: all cores; 1 = in this process)")
    rp.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="dask.distributed scheduler address: run the samples there")
    rp.add_argument("--status", action="store_true",
                    help="show where each sample of the ensemble stands (done, failed, "
                         "running, stopped, pending) and exit; runs and writes nothing")
    rp.add_argument("--finished-only", action="store_true",
                    help="run nothing: report on the samples that have finished")
    rp.add_argument("--archive", default=None, metavar="DIR",
                    help="archive folder: its finished runs count as finished, and each "
                         "run finished here is added to it (a few tens of kB per run)")
    rp.add_argument("--park", action="store_true",
                    help="with --archive: also copy there the logs of runs stopped here "
                         "(gzipped, MBs each), so they resume from their checkpoints "
                         "wherever the archive goes")
    rp.add_argument("--stop-after", default=None, metavar="DURATION",
                    help="wall-time budget (2h30m, 90m, 5400): then the runs in flight "
                         "stop at a checkpoint (parked with --park), no sample starts, and "
                         "the report covers the samples finished; run again to go on")
    rp.add_argument("--retry-failed", action="store_true",
                    help="run the failed samples again from the start (after a fix): "
                         "their statuses and logs go, here and in the archive")
    rp.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def _parser_tradeoff(sub: Any, common: argparse.ArgumentParser) -> None:
    t = sub.add_parser("tradeoff", parents=[common],
                       help="speed against accuracy of GQSM, ASD and MD settings on the paper "
                            "preset's samples, against its archived GQSM runs (resumable)")
    t.add_argument("--sizes", default=None, help="sizes (default 1024,4900)")
    t.add_argument("--samples", default=None,
                   help="samples per size, seeds 0, 1, ...: one count or one per size "
                        "(default 8,2)")
    t.add_argument("--methods", nargs="+", default=None, metavar="METHOD",
                   help="the settings of these methods in the design (asd, md, gqsm; "
                        "default all)")
    t.add_argument("--setting", action="append", default=[], metavar="SPEC",
                   help="run this driver spec NAME[:KEY=VALUE...] instead of the design "
                        "(repeatable), at every size")
    t.add_argument("--q-max", type=float, default=0.2, help="final q/p (default 0.2)")
    t.add_argument("--md-q-max", type=float, default=None,
                   help="a shorter final q/p for the MD settings (default: --q-max)")
    t.add_argument("--dq", type=float, default=1e-3, help="step of q (default 0.001; the "
                   "reference's)")
    t.add_argument("--reference", default="results/paper", metavar="DIR",
                   help="the archive of the GQSM runs of the same samples (default "
                        "results/paper)")
    t.add_argument("-o", "--output", "--out", dest="output", default="results/tradeoff",
                   help="the study folder: one file per finished unit, the report "
                        "(default results/tradeoff)")
    t.add_argument("--stop-after", default=None, metavar="DURATION",
                   help="wall-time budget (2h30m, 90m, 5400): then the unit in flight is "
                        "parked at its checkpoint and the study stops; run again to go on")
    t.add_argument("--report-only", action="store_true",
                   help="run nothing: the report of the finished units")
    t.add_argument("--list", action="store_true",
                   help="list the units, done, running (claimed by a process), stopped "
                        "(parked) or pending, and exit")
    t.add_argument("--figure", default=None, metavar="PNG",
                   help="where the Pareto figure goes (default OUTPUT/tradeoff.png)")
    t.set_defaults(func=_cmd_tradeoff)


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("granular")
    except metadata.PackageNotFoundError:
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for the docs and the tests)."""
    parser = argparse.ArgumentParser(prog="granular", description=__doc__)
    parser.add_argument("--version", action="version", version=f"granular {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    common = _common()
    _parser_prepare(sub, common)
    _parser_run(sub, common)
    _parser_reproduce(sub, common)
    _parser_tradeoff(sub, common)
    return parser


def _set_arch(arch: str | None) -> None:
    """``--arch``: checked, then made the default of this process and of its workers."""
    if arch is None:
        return
    from granular.kernels import check_arch

    try:
        check_arch(arch)
    except InputError as exc:
        raise InputError(f"--arch: {exc}") from None
    os.environ["GRANULAR_ARCH"] = arch.lower()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``granular`` script; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        _set_arch(args.arch)
        return int(args.func(args))
    except GranularError as exc:
        print(f"granular: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ngranular {args.command}: interrupted (Ctrl-C); nothing more was written",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
