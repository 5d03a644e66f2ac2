"""Shared fixtures: every kernel test runs on ``cpu`` and on ``cuda:0`` when Warp sees a GPU.

With ``ADO_WARP_TEST_BOUNDS=1`` in the environment (what ``tests/test_bounds.py`` sets for the
pytest it starts) Warp compiles in debug mode (every array access bounds-checked), only CPU cases
are run and only the tests that run CPU thread blocks at their CUDA width (``wide_cpu_blocks``).
"""

import os

import numpy as np
import pytest
import warp as wp

BOUNDS_ENV = "ADO_WARP_TEST_BOUNDS"
BOUNDS_RUN = os.environ.get(BOUNDS_ENV) == "1"

wp.config.log_level = wp.LOG_WARNING
if BOUNDS_RUN:
    wp.config.mode = "debug"
wp.init()

DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() and not BOUNDS_RUN else [])


def pytest_collection_modifyitems(config, items):
    if BOUNDS_RUN:
        keep = [i for i in items if "wide_cpu_blocks" in getattr(i, "fixturenames", ())]
        config.hook.pytest_deselected(items=[i for i in items if i not in keep])
        items[:] = keep


@pytest.fixture(params=DEVICES)
def device(request):
    """Warp device name: "cpu", and "cuda:0" when present."""
    return request.param


@pytest.fixture
def wide_cpu_blocks(monkeypatch):
    """Run CPU thread blocks at the width they are launched with (cooperative fibers), as on CUDA.

    Warp runs a CPU block as one thread unless ``wp.config.enable_cpu_blocks`` is set; with it, the
    tile and block-reduction kernels see their real thread counts on ``cpu`` too, so a result that
    depends on how the block's threads share the work fails here and not first on a GPU.
    """
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)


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
