"""Small test samples built without MD (jittered lattices relaxed to rigid equilibrium),
the HDF5 comparison of two files, and a stand-in for a run's wall-clock deadline."""

from __future__ import annotations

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
    """Every dataset (as an array) and attribute of an HDF5 file, keyed by path."""
    import h5py

    out: dict = {}
    with h5py.File(path, "r") as f:
        out["/@attrs"] = {k: _plain(v) for k, v in f.attrs.items()}

        def visit(name, obj):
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


class StopAtCall:
    """A ``stop`` for runs that answers True from its k-th call on: a wall-clock deadline
    replaced by a count of the calls (a run asks before it starts and before each step)."""

    def __init__(self, k: int):
        self.k, self.calls = k, 0

    def __call__(self) -> bool:
        self.calls += 1
        return self.calls >= self.k
