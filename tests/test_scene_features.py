"""A run computes only what its scene and its observers use (docs/architecture.md,
"Features a run does not use").

An observer that is not attached costs nothing: without one that wants checkpoints the
environment never takes the driver's checkpoint; the rigid drivers solve for the
backbone discs and the two mobile walls only, and GQSM pushes rattlers only when the
network runs into them (counted by ``benchmarks/features/scene.py``).
"""

from __future__ import annotations

import numpy as np
import pytest

from granular import geometry
from granular.analysis import get as analyser
from granular.drivers.gqsm import GQSMDriver
from granular.env import BiaxialEnv
from granular.io.eventlog import EventLog
from granular.prepare import prepare
from granular.statics import rattlers

N, SEED, Q_MAX, DQ = 64, 1, 0.02, 1e-3


@pytest.fixture(scope="module")
def packing():
    return prepare(N, seed=SEED)


class CountingEnv(BiaxialEnv):
    """The environment, counting the checkpoints it takes of the run."""

    checkpoints = 0

    def checkpoint(self):
        self.checkpoints += 1
        return super().checkpoint()


def checkpoints_taken(packing, observers) -> int:
    """Checkpoints the environment took in a run to Q_MAX with ``observers`` attached."""
    env = CountingEnv(packing, analysers=observers)
    env.reset()
    env.run_to(Q_MAX, DQ)
    env.close()
    return env.checkpoints


def test_no_checkpoint_without_an_observer_that_wants_one(packing, tmp_path):
    bare = checkpoints_taken(packing, [])
    plain = checkpoints_taken(packing, [analyser("increments")()])
    logged = checkpoints_taken(packing, [EventLog(tmp_path / "run.h5")])
    assert bare == 0 and plain == 0
    assert logged >= round(Q_MAX / DQ)   # one per step (and one at reset)


def test_rigid_unknowns_are_the_backbone_and_the_mobile_walls(packing):
    from granular.drivers.asd import ASDDriver
    from granular.loading.biaxial import Biaxial

    i, j = geometry.find_pairs(packing.radii, packing.positions, packing.lengths, 1e-9)
    idle = rattlers(packing.n, i, j)   # discs with fewer than 3 force-carrying contacts
    assert idle.any()   # the sample has rattlers to leave out
    backbone = np.flatnonzero(~idle)
    expected = np.concatenate([np.stack([2 * backbone, 2 * backbone + 1], axis=1).ravel(),
                               [2 * N, 2 * N + 1]])
    for cls in (GQSMDriver, ASDDriver):
        drv = cls()
        drv.reset(packing, Biaxial.on(packing))
        assert np.array_equal(np.sort(drv.dofs), expected), cls.__name__
