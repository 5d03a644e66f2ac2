"""Latency of one full MPPI cycle with each library model at K = 2000, H = 30.

Run: ``pytest benchmarks/test_bench_mppi.py --benchmark-json=bench.json``. On CUDA the cycle is one
captured graph; the time includes the state copy-in and the command read-back.
"""

import time

import numpy as np
import pytest

from ado_warp.config import make_config
from ado_warp.models import make_model
from ado_warp.planner import MPPIPlanner
from ado_warp.state import NX, Z
from ado_warp.terrain import TerrainMap

from .conftest import H_FULL, K_FULL, device_info



def make_scene(device, K=K_FULL, H=H_FULL, seed=0, n_clusters=1):
    """A rough random map (smooth bumps, 0.3 m relief) and random controls."""
    cfg = make_config(mppi={"samples": K, "horizon": H})
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), n_clusters=n_clusters, device=device)
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(4, 2)) * 2.0
    terrain.fill_from(lambda X, Y: 0.15 * np.sin(f[0, 0] * X + f[0, 1] * Y) + 0.15 * np.cos(f[1, 0] * X - f[1, 1] * Y))
    controls = np.stack([rng.uniform(-0.5, 2.0, (K, H)), rng.uniform(-0.5, 0.5, (K, H))], -1).astype(np.float32)
    x0 = np.zeros(NX, np.float32)
    x0[Z] = cfg.vehicle.ride_height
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
