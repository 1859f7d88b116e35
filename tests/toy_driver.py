"""A small deterministic driver for tests of the stepping loop (no physics).

``ToyDriver`` implements the :class:`granular.drivers.Driver` protocol on a real
Packing: a rearrangement happens at every multiple of ``spacing`` in q; each
dilates the box (and the positions with it, so no overlap can appear) by a
small factor that depends on the event number, and swaps one or two contacts
of its list for fake new pairs. It checkpoints and restores its state exactly.

Hooks for the tests: ``fail_at`` (option) raises ConvergenceError at the first
event at or above that q; the environment variable ``TOY_CRASH_AT_EVENT=k``
kills the process (``os._exit``) just before event k, like a hard crash.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np
from scipy.spatial import cKDTree

from granular import drivers
from granular.analysis import Analyser
from granular.drivers.base import Driver, DriverState, Rearrangement
from granular.errors import ConvergenceError, InputError


def contacts_of(radii: np.ndarray, positions: np.ndarray, lengths: np.ndarray,
                tol: float = 1e-9) -> np.ndarray:
    """(N_c, 2) pairs with gap below ``tol`` (discs and walls), without Taichi."""
    pairs = cKDTree(positions).query_pairs(2 * radii.max() + tol, output_type="ndarray")
    d = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1)
    disc = pairs[d - radii[pairs[:, 0]] - radii[pairs[:, 1]] < tol]
    walls = []
    for w, axis, hi in ((1, 0, True), (2, 1, True), (3, 0, False), (4, 1, False)):
        x = positions[:, axis]
        h = (lengths[axis] - x if hi else x) - radii
        walls += [(int(i), -w) for i in np.flatnonzero(h < tol)]
    out = np.concatenate([disc.reshape(-1, 2), np.array(walls, dtype=np.int64).reshape(-1, 2)])
    return out[np.lexsort((out[:, 1], out[:, 0]))].astype(np.int64)


class ToyDriver(Driver):
    """Events at q = spacing, 2 spacing, ...; deterministic box dilation and contact swaps."""

    name = "toy"
    supports_unloading = False
    defaults = {"spacing": 0.01, "fail_at": None}

    def validate_options(self, options):
        if not options["spacing"] > 0:
            raise InputError("spacing must be > 0")

    def reset(self, packing, loading, q=0.0):
        self.loading = loading
        self.radii = packing.radii
        self.u = packing.dofs.copy()
        self.contacts = contacts_of(packing.radii, packing.positions, packing.lengths)
        self.forces = np.linspace(1.0, 2.0, len(self.contacts))
        self.q = float(q)
        self.k = 0

    def advance(self, q_target) -> Iterator[Rearrangement]:
        spacing = self.options["spacing"]
        crash = os.environ.get("TOY_CRASH_AT_EVENT")
        while (self.k + 1) * spacing <= q_target * (1 + 1e-12):
            k = self.k
            q_ev = (k + 1) * spacing
            if crash is not None and k == int(crash):
                os._exit(3)
            if self.options["fail_at"] is not None and q_ev >= self.options["fail_at"]:
                raise ConvergenceError(f"toy failure at q = {q_ev}")
            a = 1e-4 * (1 + k % 5)
            b = 5e-5 * (1 + (3 * k) % 7)
            scale = np.tile([1 + a, 1 + b], len(self.radii) + 1)
            self.u = self.u * scale
            c = 2 if k % 3 == 2 else 1
            n, nc = len(self.radii), len(self.contacts)
            idx = np.array([(7 * k + 3 * m) % nc for m in range(c)])
            lost = self.contacts[idx].copy()
            gained = np.array([[k % n, (k + 1 + m) % n] for m in range(c)], dtype=np.int64)
            gained.sort(axis=1)
            self.contacts[idx] = gained
            self.k += 1
            self.q = q_ev
            yield Rearrangement(q=q_ev, lengths=self.u[-2:].copy(), lost=lost, gained=gained,
                                iterations=c, diagnostics={"residual": 1e-14 * (k + 1),
                                                           "k": float(k)})
        self.q = float(q_target)

    def state(self) -> DriverState:
        return DriverState(u=self.u.copy(), i=self.contacts[:, 0].copy(),
                           j=self.contacts[:, 1].copy(), forces=self.forces.copy(), q=self.q)

    def checkpoint(self):
        return {"u": self.u.copy(), "contacts": self.contacts.copy(),
                "forces": self.forces.copy(), "q": np.array(self.q), "k": np.array(self.k)}

    def restore(self, data):
        self.u = np.array(data["u"], dtype=np.float64)
        self.contacts = np.array(data["contacts"], dtype=np.int64).reshape(-1, 2)
        self.forces = np.array(data["forces"], dtype=np.float64)
        self.q = float(data["q"])
        self.k = int(data["k"])


class UnloadingToy(ToyDriver):
    """The toy that accepts dq < 0 (it simply does nothing when q decreases)."""

    name = "toy-unload"
    supports_unloading = True


class NoCheckpointToy(ToyDriver):
    """The toy without checkpoint support (the base class's NotImplementedError)."""

    name = "toy-nockpt"

    def checkpoint(self):
        return Driver.checkpoint(self)

    def restore(self, data):
        return Driver.restore(self, data)


class Recorder(Analyser):
    """An analyser that keeps every notification it receives."""

    def __init__(self):
        super().__init__()
        self.snapshots, self.events, self.records, self.concluded_runs = [], [], [], 0

    def _prepare(self, snapshot):
        self.snapshots.append(snapshot)

    def _on_event(self, event):
        self.events.append(event)

    def _on_step(self, record):
        self.records.append(record)

    def _conclude(self):
        self.concluded_runs += 1
        self.results.n_events = len(self.events)
        self.results.dq = np.array([e.dq for e in self.events])


TOYS = (ToyDriver, UnloadingToy, NoCheckpointToy)


def register() -> None:
    """Register the toys in the driver registry (idempotent)."""
    for cls in TOYS:
        drivers.register(cls.name, cls, replace=True)


def unregister() -> None:
    """Remove the toys from the driver registry."""
    for cls in TOYS:
        drivers.registry.unregister(cls.name)
