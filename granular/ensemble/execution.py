"""run_ensemble: the unfinished runs of an ensemble, one after the other in this
process, in a local process pool, or as tasks on a Dask cluster."""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from granular.ensemble.layout import SampleSpec, check_drivers, log_path
from granular.ensemble.results import EnsembleResult
from granular.ensemble.single import run_sample
from granular.ensemble.status import in_flight, read_status
from granular.errors import InputError
from granular.run_control import stop_on_sigterm, terminated


def run_ensemble(specs: Iterable[SampleSpec], out: str | Path, *, workers: int | None = None,
                 scheduler: str | Any | None = None, progress: bool = True,
                 on_done: Callable[[dict[str, Any]], None] | None = None,
                 stop: Callable[[], bool] | None = None,
                 analysers: Sequence[str] = ()) -> EnsembleResult:
    """Run every spec into ``out``: finished samples are skipped, the rest run in parallel.

    ``workers``: processes of the local pool (default: all cores); 1 runs the samples
    one after the other in this process. Samples whose run has started (it has a log)
    go first, then the others, each in the order of ``specs``. ``scheduler``: a ``dask.distributed``
    scheduler address (``"tcp://host:8786"``) or a ``distributed.Client``; then the
    samples run as Dask tasks on that cluster instead. ``progress`` shows a tqdm bar
    over the samples (failures in its postfix); ``on_done(status)`` is called for each
    sample as it finishes. ``stop`` (a :class:`~granular.run_control.Deadline`, or any
    picklable callable) ends the runs in flight with a checkpoint once it answers True,
    and the samples not started then are left pending (:func:`run_sample`); the next
    call goes on with them. ``analysers``: analyser specs attached to every run that
    runs (:func:`run_sample`).
    """
    specs = list(specs)
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise InputError("two specs of the ensemble name the same run (driver, n, seed)")
    if workers is not None and not (isinstance(workers, int) and workers >= 1):
        raise InputError(f"workers must be an integer >= 1, got {workers!r}")
    check_drivers(specs)
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    statuses: dict[str, dict[str, Any]] = {}
    todo = []
    for spec in specs:
        st = read_status(out, spec)
        if st is None:
            todo.append(spec)
        else:
            statuses[spec.name] = {**st, "skipped": True}
    # the runs that have started go first (their order kept): they finish sooner, and a
    # bounded run that stops leaves fewer runs part-way
    todo.sort(key=lambda spec: not log_path(out, spec).exists())
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(specs), initial=len(statuses), unit="sample",
                   desc="granular ensemble", dynamic_ncols=True)

    last = ""

    def postfix() -> str:
        n_failed = sum(s.get("status") == "failed" for s in statuses.values())
        n_stopped = sum(s.get("status") in ("stopped", "pending") for s in statuses.values())
        n_elsewhere = sum(s.get("status") == "running" for s in statuses.values())
        running = in_flight(out, [s for s in todo if s.name not in statuses])
        return ", ".join([f"failed={n_failed}", *([f"stopped={n_stopped}"] if n_stopped else []),
                          *([f"elsewhere={n_elsewhere}"] if n_elsewhere else []),
                          *([f"last={last}"] if last else []),
                          *([f"running: {'; '.join(running)}"] if running else [])])

    def finished(st: dict[str, Any]) -> None:
        nonlocal last
        statuses[st["name"]] = st
        last = st["name"]
        if bar is not None:
            bar.set_postfix_str(postfix(), refresh=False)
            bar.update(1)
        if on_done is not None:
            on_done(st)

    ended = threading.Event()
    if bar is not None:  # the q of the samples in flight, every 10 s (samples take hours)

        def tick() -> None:
            while not ended.wait(10.0):
                bar.set_postfix_str(postfix())

        threading.Thread(target=tick, daemon=True).start()
    try:
        if not todo:
            pass
        elif scheduler is not None:
            _run_dask(todo, out, scheduler, finished, stop, analysers)
        elif (workers or os.cpu_count() or 1) == 1 or len(todo) == 1:
            for spec in todo:
                finished(run_sample(spec, out, stop=stop, analysers=analysers))
        else:
            _run_pool(todo, out, min(workers or os.cpu_count() or 1, len(todo)), finished,
                      stop, analysers)
    finally:
        ended.set()
        if bar is not None:
            bar.close()
    for spec in specs:  # a run left to another process may have finished since
        if statuses[spec.name].get("status") == "running":
            st = read_status(out, spec)
            if st is not None:
                statuses[spec.name] = {**st, "skipped": True}
    return EnsembleResult(out, specs, [statuses[s.name] for s in specs])


def _run_pool(todo: list[SampleSpec], out: Path, workers: int,
              finished: Callable[[dict[str, Any]], None],
              stop: Callable[[], bool] | None, analysers: Sequence[str] = (),
              initializer: Callable[[int], None] | None = None) -> None:
    """Run ``todo`` on a pool of ``workers`` spawned processes, each set up by
    ``initializer(threads)`` (default :func:`_init_worker`).

    A SIGTERM to this process is forwarded to the workers, which stop their runs at a
    checkpoint. A worker it reaches before its initializer has set that up dies with the
    signal; the pool is then broken, and after a SIGTERM that is a stop like the others
    (the runs not finished stay pending), not an error.
    """
    import multiprocessing
    import signal
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = multiprocessing.get_context("spawn")  # no Taichi runtime inherited through fork
    threads = max(1, (os.cpu_count() or 1) // workers)
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=initializer or _init_worker,
                             initargs=(threads,)) as pool:
        futures = [pool.submit(run_sample, spec, str(out), stop=stop,
                               analysers=analysers) for spec in todo]
        pending, forwarded = set(futures), False
        try:
            while pending:
                done, pending = wait(pending, timeout=0.25, return_when=FIRST_COMPLETED)
                for fut in done:
                    finished(fut.result())  # a bug in a worker re-raises here
                if terminated() and not forwarded:  # a SIGTERM to this process alone
                    for proc in list(getattr(pool, "_processes", {}).values()):
                        with contextlib.suppress(ProcessLookupError):  # each stops at a
                            os.kill(proc.pid, signal.SIGTERM)          # checkpoint
                    forwarded = True
        except BrokenProcessPool:
            for other in futures:
                other.cancel()
            if not terminated():
                raise
        except BaseException:
            for other in futures:
                other.cancel()
            raise


def _run_dask(todo: list[SampleSpec], out: Path, scheduler: str | Any,
              finished: Callable[[dict[str, Any]], None],
              stop: Callable[[], bool] | None, analysers: Sequence[str] = ()) -> None:
    from distributed import Client, as_completed

    client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
    try:
        futures = client.map(run_sample, todo, out=str(out), stop=stop, analysers=analysers,
                             pure=False,
                             key=[f"granular-{s.name}-{time.time_ns()}" for s in todo])
        for fut in as_completed(futures):
            finished(fut.result())
    finally:
        if client is not scheduler:
            client.close()


def _init_worker(threads: int) -> None:
    """Pool worker start-up: Taichi on the CPU with ``threads`` threads; a SIGTERM stops
    the worker's run at a checkpoint (:func:`granular.run_control.stop_on_sigterm`)."""
    from granular import kernels

    stop_on_sigterm()
    kernels.init("cpu", threads=threads)
