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
