"""Shared fixtures: Taichi is initialised once per test session on the CPU."""

import pytest

from granular import kernels


@pytest.fixture(scope="session", autouse=True)
def _taichi_cpu():
    kernels.init("cpu")
    yield
