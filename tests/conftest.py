"""Shared fixtures: Taichi is initialised once per test session on the CPU."""

import pytest

from granular import kernels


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
