"""Shared fixtures: every kernel test runs on ``cpu`` and on ``cuda:0`` when Warp sees a GPU."""

import numpy as np
import pytest
import warp as wp

wp.config.log_level = wp.LOG_WARNING
wp.init()

DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


@pytest.fixture(params=DEVICES)
def device(request):
    """Warp device name: "cpu", and "cuda:0" when present."""
    return request.param


@pytest.fixture
def rng():
    """A seeded NumPy generator, so every test is reproducible."""
    return np.random.default_rng(1234)
