"""Benchmark fixtures: devices, and sizes of the paper's planner (K = 2000, H = 30)."""

import pytest
import warp as wp

from ado_warp.provenance import device_info  # noqa: F401  (the benchmarks' extra_info)

wp.config.log_level = wp.LOG_WARNING
wp.init()

DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])
K_FULL = 2000
H_FULL = 30


@pytest.fixture(params=DEVICES)
def device(request):
    """Warp device name: "cpu", and "cuda:0" when present."""
    return request.param

