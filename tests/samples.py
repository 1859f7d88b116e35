"""Small test samples built without MD (jittered lattices relaxed to rigid equilibrium),
the HDF5 comparison of two files, damage made on purpose in one, a stand-in for
a run's wall-clock deadline, and a file claimed as another process would claim it."""

from __future__ import annotations

import fcntl
import json
import os
from contextlib import contextmanager
from functools import cache

import numpy as np

from granular.packing import Packing


def lattice_start(n: int, seed: int, spacing: float = 1.05):
    """Discs (diameters in [0.5, 1]) on a jittered square lattice, no overlaps."""
    rng = np.random.default_rng(seed)
    m = int(np.ceil(np.sqrt(n)))
    radii = rng.uniform(0.25, 0.5, n)
    sites = np.stack(np.meshgrid(np.arange(m), np.arange(m)), -1).reshape(-1, 2)[:n]
    pos = sites * spacing + 0.55 + rng.uniform(-0.02, 0.02, (n, 2))
    lengths = np.array([m * spacing + 0.1] * 2)
    return radii, np.concatenate([pos.ravel(), lengths])


@cache
def relaxed_packing(n: int = 36, seed: int = 3) -> Packing:
    """An isostatic rigid equilibrium under the isotropic load p = 1 of its own lengths.

    The rigid stage of the preparation (:func:`granular.prepare.rigidify`, LP
    relaxation repeated until the load F1 = p L2, F2 = p L1 is that of the final
    box) applied to :func:`lattice_start`: no MD, about a second. So it is the
    reference state of a biaxial test with L^0 = its lengths. Cached, which is
    safe because a Packing's arrays are read-only.
    """
    from granular.prepare import PrepareOptions, rigidify
    from granular.statics import isostaticity

    radii, u = lattice_start(n, seed)
    u = rigidify(radii, u[:-2].reshape(-1, 2), u[-2:], 1.0, PrepareOptions(trust=0.05))
    pk = Packing(radii, u[:-2].reshape(-1, 2), u[-2:],
                 {"generator": "tests.samples.relaxed_packing", "n": n, "seed": seed, "p": 1.0})
    report = isostaticity(pk, 1.0)
    assert report.isostatic, report.failures
    return pk


def h5_contents(path) -> dict:
    """Every dataset (as an array) and attribute of an HDF5 file, keyed by path; of an
    event log, without its spare checkpoint slot (the checkpoint before the committed
    one, or none where a resumed run has not committed since: not part of the run)."""
    import h5py

    out: dict = {}
    with h5py.File(path, "r") as f:
        out["/@attrs"] = {k: _plain(v) for k, v in f.attrs.items()}
        committed = f["checkpoint"].attrs.get("committed") if "checkpoint" in f else None
        spare = f"checkpoint/slot{1 - int(committed[0])}" if committed is not None else None

        def visit(name, obj):
            if spare is not None and (name == spare or name.startswith(spare + "/")):
                return
            out[f"{name}@attrs"] = {k: _plain(v) for k, v in obj.attrs.items()}
            if isinstance(obj, h5py.Dataset):
                out[name] = obj[()]

        f.visititems(visit)
    return out


def _plain(v):
    return v.tolist() if isinstance(v, np.ndarray) else v


def assert_same_contents(a: dict, b: dict) -> None:
    """Two :func:`h5_contents` results hold the same names, values and attributes."""
    assert a.keys() == b.keys(), sorted(set(a) ^ set(b))
    for key in a:
        if isinstance(a[key], np.ndarray):
            assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
            assert np.array_equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


def local_heap_address(path, group: str) -> int:
    """File address of the local heap (the link names) of an old-style HDF5 group: the
    heap address in the symbol-table message (type 0x11) of its version-1 object header."""
    import h5py

    with h5py.File(path, "r") as f:
        addr = h5py.h5o.get_info(f[group].id).addr
    raw = path.read_bytes()
    assert raw[addr] == 1  # object header version 1
    pos = addr + 16  # prefix: version, reserved, count, refcount, size, padding
    for _ in range(int.from_bytes(raw[addr + 2:addr + 4], "little")):
        kind, size = (int.from_bytes(raw[pos + i:pos + i + 2], "little") for i in (0, 2))
        if kind == 0x11:  # B-tree address, then heap address
            return int.from_bytes(raw[pos + 16:pos + 24], "little")
        pos += 8 + size
    raise AssertionError(f"{group} has no symbol-table message")


def damage_local_heap(path, group: str) -> None:
    """Overwrite the signature of ``group``'s local heap, as a writer killed while moving
    that heap can leave it: HDF5 then fails on the group's links."""
    heap = local_heap_address(path, group)
    with open(path, "r+b") as f:
        f.seek(heap)
        f.write(b"JUNK")


class StopAtCall:
    """A ``stop`` for runs that answers True from its k-th call on: a wall-clock deadline
    replaced by a count of the calls (a run asks before it starts and before each step)."""

    def __init__(self, k: int):
        self.k, self.calls = k, 0

    def __call__(self) -> bool:
        self.calls += 1
        return self.calls >= self.k


#: What :func:`held_elsewhere` records as the holder of its claim.
ELSEWHERE = {"pid": 424242, "host": "elsewhere", "since": "2026-12-13 00:00:00 UTC",
             "command": "granular run"}


@contextmanager
def held_elsewhere(path):
    """Hold the claim on ``path`` (granular.io.claim) as another process would: a flock on
    its lock file through a second open file description, which this process's own
    claims cannot share, with :data:`ELSEWHERE` as the holder's record."""
    from granular.io.claim import lock_path

    lock = lock_path(path)
    lock.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(lock, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.write(fd, json.dumps(ELSEWHERE).encode())
        yield lock
    finally:
        os.close(fd)


def killed_by_sigterm(threads: int) -> None:
    """A pool worker's initializer that dies of a SIGTERM before it can handle one (the
    race of a SIGTERM forwarded to a worker still starting)."""
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    os.kill(os.getpid(), signal.SIGTERM)


def min_image_forces(radii, positions, lengths, k_n):
    """All-pairs numpy reference in a periodic cell, minimum image: (F (N, 2) the contact
    force on each disc, F^c (2,) = (1 / 2L) sum f d (x) d / |d| the contacts' push on the
    cell lengths, the largest overlap)."""
    d = positions[:, None, :] - positions[None, :, :]
    d -= lengths * np.round(d / lengths)
    dist = np.hypot(d[..., 0], d[..., 1])
    np.fill_diagonal(dist, np.inf)
    delta = radii[:, None] + radii[None, :] - dist
    fn = np.where(delta > 0, k_n * delta, 0.0)
    unit = d / dist[..., None]
    push = 0.5 * np.einsum("ij,ijk->k", fn, unit * d) / lengths
    return np.einsum("ij,ijk->ik", fn, unit), push, float(delta.max())


def largest_energy_error(eng, t_end: float, samples: int) -> tuple[float, float]:
    """(max |E(t) - E(0)| over ``samples`` equal stretches of MD time ``t_end``, E(0)) of
    the MD engine ``eng`` from its present state."""
    e0 = eng.energies()["total"]
    per = int(round(t_end / eng.dt)) // samples
    err = 0.0
    for _ in range(samples):
        eng.run(per)
        err = max(err, abs(eng.energies()["total"] - e0))
    return err, e0
