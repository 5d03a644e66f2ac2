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


SMALL_DATA_STEPS = 40
"""Steps per run of :func:`small_data`: 18 courses x 1 run x 40 steps = 720 records, some of them
40-step episodes, so 30-step windows exist."""


@pytest.fixture(scope="session")
def small_data(tmp_path_factory):
    """A small generated data set (``generate(small=True)``), shared read-only by the training and
    evaluation tests; its folder."""
    from ado_warp.dataset import generate

    out = tmp_path_factory.mktemp("smallset") / "data"
    generate(out, small=True, runs_per_course=1, steps=SMALL_DATA_STEPS, progress=False)
    return out
