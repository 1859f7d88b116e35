"""The scenes of the portability check (tests/test_portability.py), run in a subprocess.

``python portable_scenes.py SAMPLE.h5`` runs each scene with the arithmetic that the
environment selects (numpy's SIMD dispatch, OpenBLAS's kernels, and with
``PORTABLE_LU_NOISE`` set the round-off of another LU) and prints its events as JSON:
per scene a list of (q, lost pairs, gained pairs, box lengths). :func:`scene_events`
gives the same rows in the test process (the default arithmetic).
"""

import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

from test_degenerate import bridge, start, wedge  # noqa: E402
from test_gqsm import degenerate_n4900  # noqa: E402
from test_gqsm_periodic import after_event_47  # noqa: E402

from granular.drivers.asd import ASDDriver  # noqa: E402
from granular.drivers.gqsm import GQSMDriver  # noqa: E402
from granular.drivers.gqsm.linalg import KluLU  # noqa: E402
from granular.packing import Packing  # noqa: E402

#: Environment variable: the relative size of the round-off added to every KLU solve
#: (another LU's rounding, emulated).
LU_NOISE = "PORTABLE_LU_NOISE"


def perturb_lu_solves(size: float, seed: int = 0) -> None:
    """Every KLU solve returns x (1 + size r) + size |x|_inf r' (r, r' uniform in [-1, 1],
    a fixed stream): the round-off of another LU, which also turns exact zeros of x
    (contacts that carry no force) into +-size |x|_inf of either sign."""
    rng = np.random.default_rng(seed)
    solve = KluLU.solve

    def noisy(self, b, trans="N"):
        x = solve(self, b, trans)
        scale = float(np.abs(x).max(initial=0.0))
        return x * (1.0 + size * rng.uniform(-1, 1, x.shape)) \
            + size * scale * rng.uniform(-1, 1, x.shape)

    KluLU.solve = noisy


def record(events) -> list:
    """Events as JSON-ready rows."""
    return [{"q": float(e.q), "lost": e.lost.tolist(), "gained": e.gained.tolist(),
             "lengths": [float(x) for x in e.lengths]} for e in events]


def ordinary(path: str, q_max: float = 0.1, dq: float = 1e-3) -> list:
    """GQSM on a prepared sample, q from 0 to ``q_max`` in steps of ``dq``."""
    pk = Packing.load(path)
    d = start(GQSMDriver, pk)
    return [e for q in np.arange(1, int(round(q_max / dq)) + 1) * dq for e in d.advance(q)]


def touching_n4900() -> GQSMDriver:
    """N = 4900 seed 1 of the paper preset at q = 0.092 (tests/data), where a pair that
    opened with almost no force touches again (a tie test of a touching pair)."""
    data = Path(__file__).parent / "data"
    d = start(GQSMDriver, Packing.load(data / "n4900_s1.h5"))
    d.restore(dict(np.load(data / "n4900_s1_tie.npz")))
    return d


def scene_events(sample: str) -> dict:
    """The events of every scene, by name, as JSON-ready rows."""
    scenes = {
        "wedge gqsm": lambda: start(GQSMDriver, wedge(0.5, 0.2)[0]).advance(-0.9),
        "wedge asd": lambda: start(ASDDriver, wedge(0.5, 0.2)[0], cutoff=1.0).advance(-0.9),
        "bridge gqsm": lambda: start(GQSMDriver, bridge()[0]).advance(0.1),
        "bridge asd": lambda: start(ASDDriver, bridge()[0]).advance(0.1),
        "n4900 five forces vanishing": lambda: degenerate_n4900().advance(0.117),
        "periodic n1024 idle contacts": lambda: after_event_47().advance(0.0652),
        "n4900 a touching pair": lambda: touching_n4900().advance(0.094),
        "ordinary gqsm": lambda: ordinary(sample),
    }
    return {name: record(list(run())) for name, run in scenes.items()}


def main(sample: str) -> None:
    """Print the events of every scene."""
    print(json.dumps(scene_events(sample)))


if __name__ == "__main__":
    if os.environ.get(LU_NOISE):
        perturb_lu_solves(float(os.environ[LU_NOISE]))
    main(sys.argv[1])
