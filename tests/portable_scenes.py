"""The scenes of the portability check (tests/test_portability.py), run in a subprocess.

``python portable_scenes.py SAMPLE.h5`` runs each scene with the arithmetic that the
environment selects (numpy's SIMD dispatch, OpenBLAS's kernels) and prints its events
as JSON: per scene a list of (q, lost pairs, gained pairs, box lengths).
:func:`scene_events` gives the same rows in the test process (the default arithmetic).
"""

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

from test_degenerate import bridge, start, wedge  # noqa: E402
from test_gqsm import degenerate_n4900  # noqa: E402

from granular.drivers.asd import ASDDriver  # noqa: E402
from granular.drivers.gqsm import GQSMDriver  # noqa: E402
from granular.packing import Packing  # noqa: E402


def record(events) -> list:
    """Events as JSON-ready rows."""
    return [{"q": float(e.q), "lost": e.lost.tolist(), "gained": e.gained.tolist(),
             "lengths": [float(x) for x in e.lengths]} for e in events]


def ordinary(path: str, q_max: float = 0.1, dq: float = 1e-3) -> list:
    """GQSM on a prepared sample, q from 0 to ``q_max`` in steps of ``dq``."""
    pk = Packing.load(path)
    d = start(GQSMDriver, pk)
    return [e for q in np.arange(1, int(round(q_max / dq)) + 1) * dq for e in d.advance(q)]


def scene_events(sample: str) -> dict:
    """The events of every scene, by name, as JSON-ready rows."""
    scenes = {
        "wedge gqsm": lambda: start(GQSMDriver, wedge(0.5, 0.2)[0]).advance(-0.9),
        "wedge asd": lambda: start(ASDDriver, wedge(0.5, 0.2)[0], cutoff=1.0).advance(-0.9),
        "bridge gqsm": lambda: start(GQSMDriver, bridge()[0]).advance(0.1),
        "bridge asd": lambda: start(ASDDriver, bridge()[0]).advance(0.1),
        "n4900 five forces vanishing": lambda: degenerate_n4900().advance(0.117),
        "ordinary gqsm": lambda: ordinary(sample),
    }
    return {name: record(list(run())) for name, run in scenes.items()}


def main(sample: str) -> None:
    """Print the events of every scene."""
    print(json.dumps(scene_events(sample)))


if __name__ == "__main__":
    main(sys.argv[1])
