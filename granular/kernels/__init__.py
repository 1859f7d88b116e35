"""Taichi kernels: the only package of granular that imports taichi.

Taichi is initialised lazily, on the first kernel object created, never at
import time; its banners (version, arch) go to stderr, as stdout carries only
results. Call :func:`init` first to choose the architecture; the default is
the CPU backend in double precision without fast math, so that kernels compiled
with different constants give identical bits (``GRANULAR_ARCH=gpu`` or ``cuda``
in the environment changes the default). Taichi's CPU runtime also flushes
subnormal floats to zero for the whole process once initialised.

Compiled kernels are kept in Taichi's offline cache (``~/.cache/taichi/ticache``, or
``$TI_OFFLINE_CACHE_FILE_PATH``). Taichi guards it with lock files that a killed
process leaves behind; a stale one would make every later process compile all its
kernels again, so :func:`init` removes lock files older than :data:`STALE_LOCK_S`.
Taichi writes the cache's index (and trims it) when the process ends, and gives up with
a warning when another process holds its lock at that moment, as the workers of an
ensemble that end together would. So every process of granular ends Taichi itself, one
at a time: under an exclusive lock of its own on :data:`WRITE_LOCK` in the cache folder,
which it waits for (:func:`finalize`).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import sys
import time
import warnings
from pathlib import Path

# Taichi's banner goes to stderr (stdout is for results); without TI_ENABLE_PYBUF=0 the
# redirection would make Taichi wrap every kernel call to copy kernel prints to stdout
os.environ.setdefault("TI_ENABLE_PYBUF", "0")
with contextlib.redirect_stdout(sys.stderr):
    import taichi as ti

from granular.errors import InputError

#: Most bytes of compiled kernels Taichi keeps in its offline cache (Taichi's own
#: default, 100 MB, is less than one run of the test suite fills: it then drops the
#: least recently used quarter, and the next run compiles those kernels again).
OFFLINE_CACHE_BYTES = 1 << 30
#: A cache lock file older than this (s) belongs to a dead process: Taichi holds its
#: locks for the milliseconds it takes to read or write the cache's index. Until it is
#: removed, every process compiles all its kernels (seconds each) and warns.
STALE_LOCK_S = 60.0
#: The file in the cache folder whose exclusive lock (``flock``) a process of granular
#: holds while Taichi writes the cache at its end (the name is not Taichi's ``*.lock``,
#: so that :func:`remove_stale_cache_locks` never takes it for one of Taichi's).
WRITE_LOCK = "granular-writer.flock"

_state: dict[str, object] = {"arch": None, "epoch": 0}

#: The names ``init`` accepts, and the Taichi arch each stands for.
ARCHS = {"cpu": "cpu", "x64": "cpu", "arm64": "cpu", "gpu": "gpu", "cuda": "cuda",
         "vulkan": "vulkan", "metal": "metal"}


def check_arch(arch: str) -> str:
    """The Taichi arch that ``arch`` names (a key of :data:`ARCHS`, any case); InputError
    naming the choices otherwise."""
    name = str(arch).lower()
    if name not in ARCHS:
        raise InputError(f"unknown Taichi arch {arch!r}; choose one of {sorted(set(ARCHS))}")
    return ARCHS[name]


def init(arch: str | None = None, *, threads: int | None = None, force: bool = False) -> str:
    """Initialise Taichi once (f64 everywhere) and return the architecture name.

    ``arch`` is one of cpu, gpu, cuda, vulkan, metal (default: ``$GRANULAR_ARCH``
    or cpu). A second call with another arch, or ``force=True``, resets Taichi:
    every kernel object created before becomes unusable.
    """
    name = check_arch(arch or os.environ.get("GRANULAR_ARCH", "cpu"))
    if _state["arch"] == name and not force:
        return name
    if _state["arch"] is not None:
        ti.reset()
    kwargs: dict[str, object] = {"default_fp": ti.f64, "default_ip": ti.i32,
                                 "fast_math": False, "log_level": ti.WARN,
                                 "offline_cache": True,
                                 "offline_cache_max_size_of_files": OFFLINE_CACHE_BYTES}
    if threads is not None:
        kwargs["cpu_max_num_threads"] = int(threads)
    remove_stale_cache_locks(offline_cache_dir())
    with contextlib.redirect_stdout(sys.stderr):  # "[Taichi] Starting on arch=..."
        ti.init(arch=getattr(ti, name), **kwargs)
    if _state["arch"] is None and not _state.get("finalizer"):
        atexit.register(finalize)  # runs before Taichi's own exit handler (LIFO)
        _state["finalizer"] = True
    _state["arch"] = name
    _state["epoch"] = int(_state["epoch"]) + 1  # type: ignore[call-overload]
    return name


def offline_cache_dir() -> Path:
    """Where Taichi keeps its compiled kernels (``$TI_OFFLINE_CACHE_FILE_PATH`` first)."""
    from taichi.lang import impl

    return Path(os.environ.get("TI_OFFLINE_CACHE_FILE_PATH")
                or impl.default_cfg().offline_cache_file_path)


def remove_stale_cache_locks(cache_dir: Path, max_age_s: float = STALE_LOCK_S) -> list[Path]:
    """Delete the ``*.lock`` files under ``cache_dir`` older than ``max_age_s``; return them.

    Each removal is reported with a warning. A missing folder is not an error.
    """
    removed = []
    now = time.time()
    for lock in Path(cache_dir).rglob("*.lock"):
        try:
            if now - lock.stat().st_mtime > max_age_s:
                lock.unlink()
                removed.append(lock)
        except OSError:  # gone meanwhile, or not ours to remove: Taichi will say so
            continue
    for lock in removed:
        warnings.warn(f"removed the stale Taichi cache lock {lock} (left by a killed "
                      "process; it disabled the kernel cache)", RuntimeWarning, stacklevel=3)
    return removed


def finalize() -> None:
    """End Taichi now, writing its offline cache while this process holds the exclusive
    lock on :data:`WRITE_LOCK` (waiting for it), so that processes ending together write
    the cache one after the other. Registered at exit by :func:`init`; a no-op when
    Taichi is not running, or where ``fcntl`` does not exist (the lock is skipped)."""
    if _state["arch"] is None:
        return
    try:
        import fcntl
    except ImportError:  # not POSIX: Taichi ends at exit as usual
        return
    folder = offline_cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        handle = open(folder / WRITE_LOCK, "a")  # noqa: SIM115 (held across the reset)
    except OSError:
        return
    with handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            reset()
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def ensure_init() -> str:
    """Initialise Taichi with the defaults unless it already is; return the arch."""
    return _state["arch"] if _state["arch"] is not None else init()  # type: ignore[return-value]


def reset() -> None:
    """Forget the Taichi runtime (tests use this to isolate kernels)."""
    if _state["arch"] is not None:
        ti.reset()
    _state["arch"] = None


def epoch() -> int:
    """Counts Taichi initialisations: kernel objects cached under an older epoch are dead."""
    return int(_state["epoch"])  # type: ignore[call-overload]


def is_gpu() -> bool:
    """True when the current arch is a GPU backend."""
    return ensure_init() != "cpu"
