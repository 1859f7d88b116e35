"""The same events on every CPU (docs/reliability.md, "What is the same where").

Machines of this project differ: Intel with AVX-512, AMD with AVX2, other OpenBLAS
kernels. Each changes the last bits of numpy's and the BLAS's arithmetic. The check
emulates another CPU on whichever machine runs it: the scenes of
``tests/portable_scenes.py`` (the degenerate geometries, where candidates tie in exact
arithmetic, contacts that carry no force, and an ordinary N = 256 run) run in
subprocesses with numpy's SIMD dispatch turned off, with OpenBLAS held to an older
kernel, and with the round-off of another LU, and must give the same events as with the
defaults (in the test process): the same pairs lost and gained, q and the box within 1e-9.
"""

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from granular.prepare import prepare

SCENES = Path(__file__).parent / "portable_scenes.py"
#: q and box lengths of the same event may differ by this much between CPUs (round-off
#: of the paths that lead there, amplified by the conditioning of the network).
TOL = 1e-9


def simd_dispatch() -> list[str]:
    """numpy's dispatch targets (above its compiled baseline) that this CPU runs."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]


def variants() -> dict[str, dict[str, str]]:
    """Environments that change the arithmetic: the defaults, no SIMD dispatch in numpy,
    (on x86-64 where OPENBLAS_CORETYPE is not set already: some machines set it because
    their OpenBLAS needs it) OpenBLAS's SSE4.2 kernels as well, and every KLU solve
    perturbed by 1e-15 relative (another LU, or KLU built for another CPU: KLU calls no
    BLAS, so the variants above leave GQSM's solves as they are)."""
    out = {"defaults": {}}
    dispatch = simd_dispatch()
    if dispatch:
        out["numpy baseline only"] = {"NPY_DISABLE_CPU_FEATURES": " ".join(dispatch)}
    if platform.machine() in ("x86_64", "AMD64") and "OPENBLAS_CORETYPE" not in os.environ:
        out["numpy baseline, OpenBLAS Nehalem"] = {
            **out.get("numpy baseline only", {}), "OPENBLAS_CORETYPE": "Nehalem"}
    out["another LU's round-off"] = {"PORTABLE_LU_NOISE": "1e-15"}
    return out


def events_under(env: dict[str, str], sample: Path) -> dict:
    """The scenes' events in a subprocess with ``env`` added to this environment; with no
    ``env`` (the defaults, this process's arithmetic), in this process."""
    if not env:
        from portable_scenes import scene_events

        return json.loads(json.dumps(scene_events(str(sample))))   # the child's rows, exactly
    done = subprocess.run([sys.executable, str(SCENES), str(sample)], env={**os.environ, **env},
                          capture_output=True, text=True, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def same_events(a: list, b: list) -> str:
    """'' if the two event lists agree (pairs exactly, numbers within TOL), else why not."""
    if len(a) != len(b):
        return f"{len(a)} events against {len(b)}"
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        if x["lost"] != y["lost"] or x["gained"] != y["gained"]:
            return f"event {k}: lost {x['lost']} gained {x['gained']} against {y['lost']} " \
                   f"{y['gained']}"
        numbers = [(x["q"], y["q"]), *zip(x["lengths"], y["lengths"], strict=True)]
        if any(abs(p - r) > TOL * max(1.0, abs(p)) for p, r in numbers):
            return f"event {k}: q, lengths {x['q']}, {x['lengths']} against {y['q']}, " \
                   f"{y['lengths']}"
    return ""


@pytest.mark.slow
def test_events_are_the_same_under_other_simd_and_blas_kernels(tmp_path):
    sample = tmp_path / "n256.h5"
    prepare(256, seed=0).save(sample)
    runs = {name: events_under(env, sample) for name, env in variants().items()}
    reference = runs.pop("defaults")
    assert len(reference["ordinary gqsm"]) >= 10  # a run with rearrangements to compare
    assert len(reference["wedge gqsm"]) == 1 and len(reference["bridge gqsm"]) >= 1
    for name, events in runs.items():
        for scene, ref in reference.items():
            why = same_events(ref, events[scene])
            assert not why, f"{scene}, {name}: {why}"
