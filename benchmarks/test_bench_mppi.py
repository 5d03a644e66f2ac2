"""Latency of one full MPPI cycle with each library model at K = 2000, H = 30.

Run: ``pytest benchmarks/test_bench_mppi.py --benchmark-json=bench.json``. On CUDA the cycle is one
captured graph; the time includes the state copy-in and the command read-back.
"""

import time

import numpy as np
import pytest

from ado_warp.models import make_model
from ado_warp.planner import MPPIPlanner
from ado_warp.profile import rough_scene

from .conftest import H_FULL, K_FULL, device_info



def make_scene(device, K=K_FULL, H=H_FULL, seed=0, n_clusters=1):
    """A rough random map (smooth bumps, 0.3 m relief: :func:`ado_warp.profile.rough_scene`) and random controls."""
    cfg, terrain, x0, rng = rough_scene(device, K, H, seed, n_clusters)
    controls = np.stack([rng.uniform(-0.5, 2.0, (K, H)), rng.uniform(-0.5, 0.5, (K, H))], -1).astype(np.float32)
    return cfg, terrain, controls, x0


@pytest.mark.parametrize("name", ["m1", "m2", "m3"])
def test_mppi_cycle(benchmark, device, name):
    """One full cycle: state copy-in, graph launch (sample, rollout, critics, weights, update), command read-back."""
    cfg, terrain, _, x0 = make_scene(device)
    model = make_model(name, cfg.vehicle, dt=cfg.mppi.dt, device=device)
    t = time.perf_counter()
    planner = MPPIPlanner(cfg, model, terrain)
    planner.set_path([[0.0, 0.0], [6.0, 0.5]])
    planner.step(x0)
    compile_s = time.perf_counter() - t
    benchmark.extra_info.update(device_info(device), K=K_FULL, H=H_FULL, model=name,
                                impl="warp-" + getattr(model, "impl", "kernel"), compile_s=compile_s,
                                graph=planner.use_graph)
    if device == "cpu" and name != "m1":  # seconds per cycle: a few rounds
        benchmark.pedantic(lambda: planner.step(x0), rounds=3, warmup_rounds=0)
    else:
        benchmark(lambda: planner.step(x0))
