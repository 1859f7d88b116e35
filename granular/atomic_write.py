"""Files written whole (atomically): HDF5 built in memory, then put on disk by Python.

HDF5 does not recover from a write of its own that fails (a full disk, a file-size
limit): h5py may crash when it closes such a file (h5py issue 914), and the file left
may no longer open. So a file that is written in one go (a sample, an archived run, a
new or rebuilt event log) is built as an in-memory image, checked against the free
space of its disk, written under ``<name>.tmp`` by Python, synced and renamed over
``path``. A crash or a full disk leaves any old file as it was and no temporary file.
"""

from __future__ import annotations

import errno
import io
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import h5py

from granular.errors import FileWriteError


def write_hdf5(path: str | Path, fill: Callable[[h5py.File], None], *,
               min_free: int = 0) -> Path:
    """Build an HDF5 file with ``fill(f)`` in memory and put it at ``path`` with
    :func:`replace_with` (which leaves ``min_free`` bytes free); returns the path."""
    image = io.BytesIO()
    with h5py.File(image, "w") as f:
        fill(f)
    return replace_with(path, image.getbuffer(), min_free=min_free)


def replace_with(path: str | Path, data: bytes | memoryview, *, min_free: int = 0) -> Path:
    """Write ``data`` to ``<path>.tmp``, sync it and rename it over ``path``.

    FileWriteError, with nothing left behind, when the disk would keep fewer than
    ``min_free`` bytes free, or when the system refuses a write."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    kept = "is left as it was" if path.exists() else "was not created"
    free, need = shutil.disk_usage(path.parent).free, len(data) + min_free
    if free < need:
        raise FileWriteError(errno.ENOSPC, f"{tmp}: cannot be written (only {megabytes(free)} "
                             f"free on its disk, {megabytes(need)} needed); {path.name} {kept}")
    try:
        with open(tmp, "wb") as out:
            out.write(data)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if not isinstance(exc, OSError):
            raise
        raise FileWriteError(exc.errno, f"{tmp}: cannot be written ({exc.strerror or exc}); "
                                        f"{path.name} {kept}") from None
    return path


def megabytes(n: int) -> str:
    """``n`` bytes as "12.3 MB"."""
    return f"{n / 1e6:.1f} MB"
