"""The ``granular`` command line: ``granular prepare``, ``info``, ``run``, ``compare`` and
``reproduce``."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from granular.errors import FileFormatError, GranularError, InputError


def _cmd_prepare(args: argparse.Namespace) -> int:
    from granular.prepare import prepare
    from granular.statics import IsostaticityReport

    t0 = time.perf_counter()
    packing = prepare(args.n, seed=args.seed, p=args.p, progress=not args.quiet, arch=args.arch)
    elapsed = time.perf_counter() - t0
    packing.metadata["wall_time_s"] = round(elapsed, 3)
    path = packing.save(args.output)
    print(IsostaticityReport.from_dict(packing.metadata["isostaticity"]))  # checked by prepare
    print(f"saved {path} ({packing.n} discs, {elapsed:.1f} s)")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from granular.packing import Packing
    from granular.statics import isostaticity

    packing = Packing.load(args.path)
    meta = packing.metadata
    print(f"{args.path}: {packing!r}")
    print(f"  boundary: {packing.boundary}")
    for key in ("generator", "n", "seed", "p", "attempt"):
        if key in meta:
            print(f"  {key}: {meta[key]}")
    print(isostaticity(packing, float(meta.get("p", 1.0))))
    return 0


def _parse_options(items: Sequence[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings as a dict; values are JSON when they parse, else strings."""
    from granular.compare import parse_option

    return dict(parse_option(item, f"--option expects KEY=VALUE, got {item!r}")
                for item in items)


def _cmd_run(args: argparse.Namespace) -> int:
    """Deform a sample from q = 0 to q_max in steps of dq, writing an event log, which
    this process claims first (another process writing it is an error)."""
    from granular.io.claim import Claim

    with Claim(args.output):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    """:func:`_cmd_run` once the output is claimed."""
    from granular.env import BiaxialEnv, check_positive_step, steps_to
    from granular.io.eventlog import EventLog, read_checkpoint, read_eventlog
    from granular.packing import Packing
    from granular.progress import (
        BAR_EVERY_S,
        Deadline,
        Heartbeat,
        parse_duration,
        sigterm_stops,
        terminated,
    )

    q_max, dq = float(args.q_max), float(args.dq)
    check_positive_step(q_max, dq, "--q-max", "--dq")
    budget = parse_duration(args.stop_after) if args.stop_after is not None else None
    if args.resume and args.force:
        raise InputError("--resume and --force exclude each other")
    out = Path(args.output)
    options = _parse_options(args.option)
    sample = Packing.load(args.sample)
    checkpoint = None
    if args.resume:
        if not out.exists():
            raise InputError(f"cannot resume: {out} does not exist")
        try:  # every committed part must read back: the resume copies them all
            data = read_eventlog(out)
        except FileFormatError as exc:
            raise FileFormatError(f"{exc}; it cannot be resumed (start it again with --force)"
                                  ) from None
        attrs, packing = data.attrs, data.sample
        if "failure" in attrs:
            raise InputError(f"{out} ended in a driver failure ({attrs['failure']}); "
                             "there is no sound state to resume from (use --force)")
        if not (np.array_equal(packing.radii, sample.radii)
                and np.array_equal(packing.positions, sample.positions)
                and np.array_equal(packing.lengths, sample.lengths)):
            raise InputError(f"{out} was started from another sample than {args.sample}")
        stored = {"driver": attrs.get("driver"), "loading": attrs.get("loading"),
                  "dq": attrs.get("dq")}
        given = {"driver": args.driver, "loading": args.loading, "dq": dq}
        diff = [k for k in stored if stored[k] != given[k]]
        if diff:
            raise InputError(f"{out} was run with " + ", ".join(
                f"{k}={stored[k]!r}" for k in diff) + "; resume with the same values")
        file_options = dict(attrs.get("driver_options") or {})
        clash = {k: v for k, v in options.items() if file_options.get(k) != v}
        if clash:
            raise InputError(f"{out} was run with driver options {file_options}; "
                             f"cannot change {sorted(clash)} on resume")
        options = file_options
        p = float(attrs["p"]) if args.p is None else float(args.p)
        checkpoint = read_checkpoint(out)
    else:
        if out.exists() and not args.force:
            raise InputError(f"{out} exists; use --resume to continue it or --force to "
                             "overwrite it")
        packing = sample
        p = float(args.p if args.p is not None else packing.metadata.get("p", 1.0))

    log = EventLog(out, overwrite=args.force, attrs={"dq": dq, "q_max": q_max})
    # a little slack on max_dq: the last step may be a rounding error longer than dq
    env = BiaxialEnv(packing, driver=args.driver, loading=args.loading, p=p,
                     driver_options=options, analysers=[log], max_dq=dq * (1 + 1e-9),
                     checkpoint_every_s=args.checkpoint_every)
    n_total = steps_to(q_max, dq)
    bar = None
    status = 0
    t0 = time.perf_counter()
    stop = Deadline.after(budget) if budget is not None else Deadline.never()
    try:
        env.reset(options={"checkpoint": checkpoint} if checkpoint is not None else None)
        start_events = env.n_events
        if env.step_index >= n_total:
            print(f"{out}: already at step {env.step_index} (q = {env.q:.6g}); nothing to do")
        if not args.quiet:
            from tqdm.auto import tqdm

            bar = tqdm(total=round(q_max, 12), initial=round(env.q, 12), unit="q",
                       desc="granular run", dynamic_ncols=True,
                       bar_format="{desc}: {percentage:3.0f}%|{bar}| q={n:.4f}/{total:.4f} "
                                  "[{elapsed}<{remaining}{postfix}]")

        def progress() -> None:
            if bar is not None:
                rate = (env.n_events - start_events) / max(time.perf_counter() - t0, 1e-9)
                moves = getattr(env.driver, "moves_done", None)
                cascade = getattr(env.driver, "moves_in_rearrangement", 0)
                bar.set_postfix_str(f"events={env.n_events}, {rate:.1f} events/s"
                                    + (f", moves={moves}" if moves is not None else "")
                                    + (f" ({cascade} in this cascade)" if cascade else ""),
                                    refresh=False)
                bar.update(round(env.q, 12) - bar.n)  # redraws at most every 0.1 s

        # the bar moves inside cascades; a batch queue's SIGTERM stops as the budget does
        with sigterm_stops(), Heartbeat(progress, BAR_EVERY_S) as beat:
            failure = env.run_to(q_max, dq, beat, stop=stop)
        if env.stopped:
            why = "on SIGTERM" if terminated() else f"after {args.stop_after}"
            print(f"granular: stopped {why} at q = {env.q:.6g} (checkpoint committed); "
                  "continue with --resume", file=sys.stderr)
            status = 143 if terminated() else 0
        if failure is not None:
            print(f"granular: driver stopped at q = {env.q:.6g}: {failure}", file=sys.stderr)
            status = 1
    except KeyboardInterrupt:
        print(f"\ninterrupted at q = {env.q:.6g}; continue with --resume", file=sys.stderr)
        status = 130
    finally:
        if bar is not None:
            bar.close()
        env.close()
    elapsed = time.perf_counter() - t0
    # the lengths from the driver's state: env.packing would re-validate the discs, and a
    # driver that leaves rattlers behind (ASD) may have some outside the box by now
    lengths = np.asarray(env.driver.state().u)[-2:]
    obs_note = (f"q = {env.q:.6g}, eps22 = {env.loading.strains(lengths).eps22:.6g}"
                if env.step_index else f"q = {env.q:.6g}")
    print(f"{out}: {env.step_index} steps, {env.n_events} events, {obs_note} "
          f"({elapsed:.1f} s)")
    return status


def _cmd_compare(args: argparse.Namespace) -> int:
    """Run several drivers on the same fresh samples and write comparison.png/json."""
    from granular.compare import compare_drivers
    from granular.prepare import prepare

    if args.samples < 1:
        raise InputError(f"--samples must be >= 1, got {args.samples}")
    packings = [prepare(args.n, seed=args.seed + k, progress=False) for k in range(args.samples)]
    drivers = tuple(d.strip() for item in args.drivers for d in item.split(",") if d.strip())
    study = args.study or ("increments" if any(d.split(":")[0] == "md" or ":" in d
                                               for d in drivers) else "staircase")
    if study == "increments":
        from granular.compare import compare_increments

        result = compare_increments(packings, drivers=drivers, q_max=args.q_max, dq=args.dq,
                                    out_dir=args.output, progress=True)
    else:
        result = compare_drivers(packings, q_max=args.q_max, dq=args.dq, drivers=drivers,
                                 out_dir=args.output)
    print(result.table())
    print(f"wrote {result.png} and {result.json}")
    return 0


def _cmd_reproduce(args: argparse.Namespace) -> int:
    """Run a preset ensemble (restartable) and write the report folder."""
    from granular.progress import parse_duration, sigterm_stops, terminated
    from granular.reproduce import custom, parse_ints, per_size, preset, reproduce

    budget = parse_duration(args.stop_after) if args.stop_after is not None else None
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    base = preset(args.preset)
    md = {}
    if args.no_md:
        md = {"md_sizes": (), "md_samples": ()}
    elif args.md_sizes is not None:
        md_sizes = parse_ints(args.md_sizes, "--md-sizes")
        md_samples = parse_ints(args.md_samples or "1", "--md-samples")
        md = {"md_sizes": md_sizes, "md_samples": per_size(md_samples, len(md_sizes))}
    p = custom(base, sizes=parse_ints(args.sizes, "--sizes") if args.sizes else None,
               samples=parse_ints(args.samples, "--samples") if args.samples else None,
               q_max=args.q_max, dq=args.dq, md_q_max=args.md_q_max, n_boot=args.n_boot,
               first_seed=args.seed, options=_parse_options(args.option) or None,
               md_options=_parse_options(args.md_option) or None, **md)
    out = Path(args.out or f"reproduce-{p.name}")
    if args.status:
        from granular.ensemble import format_states, sample_states
        from granular.reproduce import md_available

        if not (out / "ensemble").is_dir() and args.archive is None:
            raise InputError(f"{out} holds no ensemble (no {out / 'ensemble'} folder)")
        specs = p.specs(md_available() and any(m > 0 for m in p.md_samples))
        print(format_states(sample_states(specs, out / "ensemble", archive=args.archive)),
              end="")
        return 0
    print(f"granular reproduce: preset {p.name}, GQSM N = {list(p.sizes)} x {list(p.samples)}"
          f" samples, q <= {p.q_max:g}; report in {out}")
    with sigterm_stops():  # a batch queue's SIGTERM: runs stop at checkpoints, as at budget
        report = reproduce(p, out, workers=args.workers, scheduler=args.scheduler,
                           progress=not args.quiet, finished_only=args.finished_only,
                           archive=args.archive, park=args.park,
                           stop_after=budget, retry_failed=args.retry_failed)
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


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for the docs and the tests)."""
    parser = argparse.ArgumentParser(prog="granular", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("prepare", help="prepare an isostatic sample by isotropic compaction")
    p.add_argument("--n", type=int, default=1024, help="number of discs (default 1024)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--p", type=float, default=1.0, help="confining pressure (default 1)")
    p.add_argument("-o", "--output", required=True, help="HDF5 file to write")
    p.add_argument("--arch", default=None, help="Taichi arch: cpu (default), gpu, cuda, ...")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_prepare)

    i = sub.add_parser("info", help="describe a sample file and check its isostaticity")
    i.add_argument("path", help="HDF5 sample written by `granular prepare`")
    i.set_defaults(func=_cmd_info)

    r = sub.add_parser("run", help="deform a sample quasi-statically and log every event")
    r.add_argument("sample", help="HDF5 sample written by `granular prepare`")
    r.add_argument("--driver", default="gqsm", help="driver name (default gqsm)")
    r.add_argument("--loading", default="biaxial", help="loading path (default biaxial)")
    r.add_argument("--q-max", type=float, default=0.2, help="final deviator q/p (default 0.2)")
    r.add_argument("--dq", type=float, default=1e-3, help="step of q (default 0.001)")
    r.add_argument("--p", type=float, default=None,
                   help="pressure (default: the sample's, else 1)")
    r.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="driver option (repeatable; VALUE parsed as JSON when it can be)")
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

    c = sub.add_parser("compare", help="run several drivers on the same samples and compare")
    c.add_argument("--n", type=int, default=256, help="number of discs (default 256)")
    c.add_argument("--samples", type=int, default=2, help="number of samples (default 2)")
    c.add_argument("--seed", type=int, default=0, help="seed of the first sample (default 0)")
    c.add_argument("--q-max", type=float, default=0.2, help="final deviator q/p (default 0.2)")
    c.add_argument("--dq", type=float, default=1e-3, help="step of q (default 0.001)")
    c.add_argument("--drivers", nargs="+", default=["asd,gqsm"],
                   help="driver specs NAME[:KEY=VALUE...], space- or comma-separated, e.g. "
                        "gqsm md md:relax=damped:damping=1 (default asd,gqsm)")
    c.add_argument("--study", choices=("staircase", "increments"), default=None,
                   help="staircase: events of each driver (ASD vs GQSM); increments: "
                        "Delta eps22 and C/N per fixed dq, KS tests against the first "
                        "driver (default: increments when a spec is md or has options)")
    c.add_argument("-o", "--output", required=True, help="directory to write the comparison to")
    c.set_defaults(func=_cmd_compare)

    rp = sub.add_parser("reproduce", help="run the paper's ensemble (or a preset) and write "
                        "figures, the exponent table and a summary")
    rp.add_argument("--preset", choices=("quick", "paper"), default="quick",
                    help="quick: a few minutes on 2 cores; paper: the paper's ensemble")
    rp.add_argument("--sizes", default=None, help="custom GQSM sizes, e.g. 64,100,144")
    rp.add_argument("--samples", default=None,
                    help="samples per size: one count, or one per size (e.g. 8,6,4)")
    rp.add_argument("--q-max", type=float, default=None, help="final q/p of the GQSM runs")
    rp.add_argument("--dq", type=float, default=None, help="environment step of q")
    rp.add_argument("--md-sizes", default=None, help="custom MD sizes (comma-separated)")
    rp.add_argument("--md-samples", default=None, help="MD samples: one count or one per size")
    rp.add_argument("--md-q-max", type=float, default=None, help="final q/p of the MD runs")
    rp.add_argument("--no-md", action="store_true", help="skip the MD comparison")
    rp.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                    help="GQSM driver option (repeatable; VALUE parsed as JSON when it can be)")
    rp.add_argument("--md-option", action="append", default=[], metavar="KEY=VALUE",
                    help="MD driver option (repeatable)")
    rp.add_argument("--n-boot", type=int, default=None, help="bootstrap replicates")
    rp.add_argument("--seed", type=int, default=None, help="seed of the first sample (0)")
    rp.add_argument("--out", default=None, help="report folder (default reproduce-PRESET); "
                    "the ensemble goes to OUT/ensemble and resumes when run again")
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
    rp.set_defaults(func=_cmd_reproduce)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``granular`` script; returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except GranularError as exc:
        print(f"granular: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
