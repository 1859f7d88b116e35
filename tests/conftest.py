"""Shared fixtures: Taichi is initialised once per test session on the CPU, and OpenBLAS
runs on one thread in each test process."""

import os

# Before numpy is imported (here, or in a child process that inherits it): one OpenBLAS
# thread. The dense checks of the tests (matrix ranks, solves) then take their CPU time
# once; with a thread per core in each of the pytest-xdist workers (one per core), the
# threads that wait for a core spin, which cost the suite up to 7 times the CPU of those
# checks. The runs' arrays do not depend on it (docs/reliability.md).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pytest  # noqa: E402

from granular import kernels  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _taichi_cpu():
    kernels.init("cpu")
    yield


@pytest.fixture
def toy():
    """The deterministic test drivers (tests/toy_driver.py), registered for one test."""
    import toy_driver

    toy_driver.register()
    yield toy_driver
    toy_driver.unregister()


@pytest.fixture(scope="session")
def small_packing():
    """A 36-disc rigid equilibrium (tests/samples.py), built once per session."""
    from samples import relaxed_packing

    return relaxed_packing(36, 3)


@pytest.fixture
def run_example(capsys, monkeypatch):
    """``run_example(name, *args)`` runs ``examples/<name>`` as ``python examples/<name>
    args...`` would (argv, ``__main__``), but in this process, where its Taichi kernels
    are compiled already; it returns what the example printed."""
    import runpy
    import sys
    from pathlib import Path

    def run(name: str, *args: str) -> str:
        path = Path(__file__).resolve().parents[1] / "examples" / name
        monkeypatch.setattr(sys, "argv", [str(path), *args])
        capsys.readouterr()
        runpy.run_path(str(path), run_name="__main__")
        return capsys.readouterr().out

    return run
