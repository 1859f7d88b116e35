"""A claim on a file: one process at a time writes a run.

Two processes writing the same event log (two bounded runs of one ensemble started
by mistake, a second ``granular run -o run.h5``, two machines on a shared folder) would
interleave their commits and ruin it. So a process claims a run's file before it
touches it: it takes an exclusive ``flock`` on ``<name>.lock`` beside the file and
records there who it is (pid, host, start time, command). A second process that wants
the same file gets a :class:`~granular.errors.FileInUseError` naming the holder,
before it does any work.

The system drops the lock when its process ends, however it ends, so a crash (even a
SIGKILL) leaves no claim behind: a lock file left by a killed process is simply taken
over. A released claim removes its lock file. Claims are per process and nest (the
ensemble claims a run, and the event log inside it claims the same file again).
:func:`held` and :func:`holder` test a claim by taking it for a few milliseconds, so a
claim found held is tried again for :data:`GRACE_S` before the file is called in use.
Where the system has no ``flock`` (Windows), or the file system refuses it, a claim
holds nothing, with a warning in the second case.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

from granular.errors import FileInUseError, FileWriteError, InputError

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

#: Suffix of the lock file beside the claimed file.
SUFFIX = ".lock"
#: Seconds a claim keeps trying before it calls the file in use: :func:`held` holds a
#: claim for milliseconds to test it, and a run starting then must not take that for
#: another run.
GRACE_S = 0.5

_held: dict[Path, list[Any]] = {}  # lock file -> [file descriptor or None, depth]
_registry = threading.Lock()
_warned: set[Path] = set()  # folders where locks were found not to work (warned once)
if hasattr(os, "register_at_fork"):  # a forked child is another process: it holds nothing
    os.register_at_fork(after_in_child=_held.clear)


def lock_path(path: str | Path) -> Path:
    """The lock file of ``path``: ``<name>.lock`` in the same folder."""
    path = Path(path)
    return path.with_name(path.name + SUFFIX)


def _key(lock: Path) -> Path:
    """The registry key of a lock file: its path with the folder resolved."""
    return lock.parent.resolve() / lock.name


class Claim:
    """This process's exclusive claim on ``path`` (a context manager).

    :meth:`acquire` raises FileInUseError when another process holds the claim for
    more than ``grace`` seconds (with ``wait``, it waits for that process to let go), and
    FileWriteError when the lock file cannot be made (its folder is created if
    missing); :meth:`release` gives it up. A claim this process already holds is taken
    again at once (claims nest).
    """

    def __init__(self, path: str | Path, *, wait: bool = False, grace: float = GRACE_S):
        if not isinstance(path, (str, Path)) or not Path(path).name:
            raise InputError(f"a claim needs a file name, got {path!r}")
        self.path = Path(path)
        self.wait, self.grace = bool(wait), float(grace)
        self._key: Path | None = None

    def __repr__(self) -> str:
        return f"<Claim {str(self.path)!r}{' held' if self._key else ''}>"

    def acquire(self) -> Claim:
        """Take the claim (see the class docstring); returns self."""
        if self._key is not None:
            return self
        lock = lock_path(self.path)
        try:
            lock.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise FileWriteError(exc.errno, f"{lock}: cannot be created "
                                            f"({exc.strerror or exc})") from None
        key = _key(lock)
        with _registry:
            entry = _held.get(key)
            if entry is not None:
                entry[1] += 1
            else:
                _held[key] = [_lock(self.path, lock, self.wait, self.grace), 1]
        self._key = key
        return self

    def release(self) -> None:
        """Give the claim up; the lock file goes when the outermost claim ends."""
        key, self._key = self._key, None
        if key is None:
            return
        with _registry:
            entry = _held.get(key)  # None in a forked child: the parent's claim
            if entry is None:
                return
            entry[1] -= 1
            if entry[1] > 0:
                return
            del _held[key]
            fd = entry[0]
            if fd is None:
                return
            try:
                if os.path.samestat(os.fstat(fd), os.stat(key)):
                    os.unlink(key)  # while locked: a newcomer then makes a new file
            except OSError:
                pass
            finally:
                os.close(fd)

    @property
    def locked(self) -> bool:
        """Whether this claim is held and excludes other processes (False where claims
        hold nothing: no ``flock`` on this system or file system)."""
        with _registry:
            entry = _held.get(self._key) if self._key is not None else None
            return entry is not None and entry[0] is not None

    def __enter__(self) -> Claim:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def holder(path: str | Path) -> dict[str, Any] | None:
    """What the process holding the claim on ``path`` recorded (``pid``, ``host``,
    ``since``, ``command``; possibly empty), or None when no other process holds it."""
    return _probe(path)[1]


def held(path: str | Path) -> bool | None:
    """Whether a process, this one included, holds the claim on ``path``; None where
    claims hold nothing (then nobody can tell). Writes nothing unless a lock file is
    there (a holder's, or one a killed process left, which goes)."""
    lock = lock_path(path)
    with _registry:
        entry = _held.get(_key(lock)) if lock.exists() else None
    if entry is not None:
        return True if entry[0] is not None else None
    return _probe(path)[0]


def _probe(path: str | Path) -> tuple[bool | None, dict[str, Any] | None]:
    """(whether another process holds the claim on ``path``, None where claims hold
    nothing; its record), found by taking the claim for a moment if it is free."""
    if fcntl is None:  # pragma: no cover - Windows
        return None, None
    if not lock_path(path).exists():  # a holder makes it before it locks it, removes it last
        return False, None
    try:
        with Claim(path, grace=0.0) as claim:
            return (False if claim.locked else None), None
    except FileInUseError as exc:
        return True, exc.holder


def _lock(path: Path, lock: Path, wait: bool, grace: float) -> int | None:
    """A descriptor of ``lock`` holding an exclusive flock, with this process's record
    in it; FileInUseError if another process holds it for ``grace`` seconds (unless
    ``wait``: then once it lets go); None where locks do not work."""
    if fcntl is None:  # pragma: no cover - Windows
        return None
    give_up = time.monotonic() + grace
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise FileWriteError(exc.errno, f"{lock}: cannot be created "
                                            f"({exc.strerror or exc})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            record = _read_record(fd)
            os.close(fd)
            if time.monotonic() < give_up:  # perhaps a probe (held()), gone in ms
                time.sleep(0.01)
                continue
            raise FileInUseError(path, record) from None
        except OSError as exc:  # a file system without locks (some network mounts)
            os.close(fd)
            if lock.parent not in _warned:
                _warned.add(lock.parent)
                warnings.warn(f"{lock}: file locks do not work here ({exc.strerror or exc}); "
                              f"nothing stops a second process from writing the files of "
                              f"{lock.parent}", stacklevel=4)
            return None
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(lock))
        except FileNotFoundError:
            same = False
        if same:
            _write_record(fd)
            return fd
        os.close(fd)  # its holder removed it as this process opened it: open the new one


def _record() -> dict[str, Any]:
    return {"pid": os.getpid(), "host": socket.gethostname(),
            "since": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            "command": " ".join(sys.argv)[:300]}


def _write_record(fd: int) -> None:
    """Who holds the claim, for the message a second process gets (advisory: a full
    disk or a file-size limit only leaves it empty)."""
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(_record()).encode(), 0)
    except OSError:
        pass


def _read_record(fd: int) -> dict[str, Any]:
    try:
        data = json.loads(os.pread(fd, 4096, 0) or b"{}")
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}
