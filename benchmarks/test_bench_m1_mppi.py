"""Latency of the M1 rollout and of one full MPPI cycle at K = 2000, H = 30, beside PyTorch.

Run: ``pytest benchmarks/test_bench_m1_mppi.py --benchmark-json=bench.json``. On CUDA the Warp
side times ``wp.capture_launch`` of a captured graph + ``wp.synchronize_device()``; the PyTorch
peer runs eager, and on CUDA also as a torch CUDA graph.
"""

import time

import numpy as np
import pytest
import warp as wp

from ado_warp.config import make_config
from ado_warp.models import M1
from ado_warp.planner import MPPIPlanner
from ado_warp.state import NU, NX, Z
from ado_warp.terrain import TerrainMap

from .conftest import H_FULL, K_FULL, device_info

torch = pytest.importorskip("torch")
from .torch_peers import m1_rollout  # noqa: E402


def make_scene(device, K=K_FULL, H=H_FULL, seed=0):
    """A rough random map (smooth bumps, 0.3 m relief) and random controls."""
    cfg = make_config(mppi={"samples": K, "horizon": H})
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), device=device)
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(4, 2)) * 2.0
    terrain.fill_from(lambda X, Y: 0.15 * np.sin(f[0, 0] * X + f[0, 1] * Y) + 0.15 * np.cos(f[1, 0] * X - f[1, 1] * Y))
    controls = np.stack([rng.uniform(-0.5, 2.0, (K, H)), rng.uniform(-0.5, 0.5, (K, H))], -1).astype(np.float32)
    x0 = np.zeros(NX, np.float32)
    x0[Z] = cfg.vehicle.ride_height
    return cfg, terrain, controls, x0


def timed_compile(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


@pytest.mark.parametrize("K", [K_FULL])
def test_m1_rollout_warp(benchmark, device, K):
    cfg, terrain, controls, x0 = make_scene(device, K)
    model = M1(cfg.vehicle, dt=cfg.mppi.dt, device=device)
    wc = wp.array(controls, device=device)
    wx = wp.array(x0, device=device)
    out = wp.zeros((K, H_FULL, NX), dtype=wp.float32, device=device)
    compile_s = timed_compile(lambda: (model.rollout(wx, wc, terrain, out), wp.synchronize_device(device)))
    if wp.get_device(device).is_cuda:
        with wp.ScopedCapture(device=device) as cap:
            model.rollout(wx, wc, terrain, out)
        run = lambda: (wp.capture_launch(cap.graph), wp.synchronize_device(device))  # noqa: E731
    else:
        run = lambda: (model.rollout(wx, wc, terrain, out), wp.synchronize_device(device))  # noqa: E731
    benchmark.extra_info.update(device_info(device), K=K, H=H_FULL, model="m1", impl="warp", compile_s=compile_s,
                                graph=wp.get_device(device).is_cuda)
    benchmark(run)


@pytest.mark.parametrize("graph", [False, True], ids=["eager", "cudagraph"])
def test_m1_rollout_torch(benchmark, device, graph):
    tdev = "cuda" if device.startswith("cuda") else "cpu"
    if graph and tdev == "cpu":
        pytest.skip("torch CUDA graphs need CUDA")
    cfg, terrain, controls, x0 = make_scene(device)
    h = torch.tensor(terrain.heights.numpy(), device=tdev)
    tc, tx = torch.tensor(controls, device=tdev), torch.tensor(x0, device=tdev)
    origin, res = terrain.origin, terrain.resolution
    fn = lambda: m1_rollout(tx, tc, h, origin, res, cfg.vehicle, cfg.mppi.dt)  # noqa: E731
    # the peer computes the same thing as the Warp kernels
    out = wp.zeros((K_FULL, H_FULL, NX), dtype=wp.float32, device=device)
    M1(cfg.vehicle, dt=cfg.mppi.dt, device=device).rollout(wp.array(x0, device=device), wp.array(controls, device=device), terrain, out)
    np.testing.assert_allclose(fn().cpu().numpy(), out.numpy(), atol=2e-3)
    sync = torch.cuda.synchronize if tdev == "cuda" else (lambda: None)
    if graph:
        s = torch.cuda.Stream()
        s.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(s):
            for _ in range(3):
                fn()
        torch.cuda.current_stream().wait_stream(s)
        g = torch.cuda.CUDAGraph()
        with torch.cuda.graph(g):
            fn()
        run = lambda: (g.replay(), sync())  # noqa: E731
    else:
        run = lambda: (fn(), sync())  # noqa: E731
    benchmark.extra_info.update(device_info(device), K=K_FULL, H=H_FULL, model="m1", impl="torch-" + ("cudagraph" if graph else "eager"),
                                torch=torch.__version__)
    benchmark(run)


def test_mppi_cycle_m1(benchmark, device):
    """One full cycle: state copy-in, graph launch (sample, rollout, critics, weights, update), command read-back."""
    cfg, terrain, _, x0 = make_scene(device)
    model = M1(cfg.vehicle, dt=cfg.mppi.dt, device=device)
    t = time.perf_counter()
    planner = MPPIPlanner(cfg, model, terrain)
    planner.set_path([[0.0, 0.0], [6.0, 0.5]])
    planner.step(x0)
    compile_s = time.perf_counter() - t
    benchmark.extra_info.update(device_info(device), K=K_FULL, H=H_FULL, model="m1", impl="warp", compile_s=compile_s,
                                graph=planner.use_graph)
    benchmark(lambda: planner.step(x0))
