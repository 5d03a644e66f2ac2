"""Rollout latency of every library model at K = 2000, H = 30, beside the same model in PyTorch.

Run: ``pytest benchmarks/test_bench_models.py --benchmark-json=models.json``. Weights are random
(latency does not depend on their values); the PyTorch peers are the torch mirrors of
``ado_warp.models.train.nets`` run under ``torch.no_grad()``, eager, and on CUDA also as a torch
CUDA graph. Each peer is checked against the Warp rollout before it is timed.
"""

import time

import numpy as np
import pytest
import warp as wp

from ado_warp.models import make_model
from ado_warp.models.m2 import IMPLS as M2_IMPLS
from ado_warp.models.m2 import random_m2_arrays
from ado_warp.models.m3 import IMPLS as M3_IMPLS
from ado_warp.models.m3 import random_m3_arrays
from ado_warp.profile import launch_resources
from ado_warp.state import NX

from .conftest import H_FULL, K_FULL, device_info
from .test_bench_mppi import make_scene

torch = pytest.importorskip("torch")
from ado_warp.models.train import nets  # noqa: E402

from .torch_peers import m1_rollout, timed_call  # noqa: E402

RANDOM_WEIGHTS = {"m2": random_m2_arrays, "m3": random_m3_arrays}
# float32 rollouts of 30 sequential network steps drift apart by accumulated rounding
PEER_ATOL = 5e-3


def build(name, device, impl="auto"):
    cfg, terrain, controls, x0 = make_scene(device)
    opts = {"weights": RANDOM_WEIGHTS[name](np.random.default_rng(0), scale=0.3)} if name in RANDOM_WEIGHTS else {}
    if impl != "auto":
        opts["impl"] = impl
    model = make_model(name, cfg.vehicle, dt=cfg.mppi.dt, device=device, **opts)
    return cfg, terrain, controls, x0, model, opts.get("weights")


def torch_peer(name, arrays, cfg, terrain, tdev):
    """A callable (x0, controls) -> (K, H, NX) tensor: the model written in PyTorch."""
    if name == "m1":
        h = torch.tensor(terrain.heights.numpy(), device=tdev)
        return lambda x0, u: m1_rollout(x0, u, h, terrain.origin, terrain.resolution, cfg.vehicle, cfg.mppi.dt)
    tt = nets.TorchTerrain.from_map(terrain, device=tdev)
    if name == "m2":
        net = nets.load_arrays(nets.ResidualMLP(cfg.mppi.dt), arrays).to(tdev).eval()
        return lambda x0, u: nets.m2_rollout(net, x0, u, tt, cfg.vehicle)
    net = nets.load_arrays(nets.M3Net(cfg.mppi.dt), arrays).to(tdev).eval()
    return lambda x0, u: nets.m3_rollout(net, x0, u, tt, cfg.vehicle)


# every implementation of the learned models on CUDA (which one "auto" picks is decided from these);
# on CPU the default one only (the tile paths exist for CUDA)
WARP_CASES = [("m1", "auto"), ("m2", "auto"), ("m3", "auto")] + [
    ("m2", impl) for impl in M2_IMPLS] + [("m3", impl) for impl in M3_IMPLS]


@pytest.mark.parametrize(("name", "impl"), WARP_CASES, ids=[f"{n}-{i}" for n, i in WARP_CASES])
def test_rollout_warp(benchmark, device, name, impl):
    if impl != "auto" and not wp.get_device(device).is_cuda:
        pytest.skip("explicit implementations are timed on CUDA; CPU times the default one")
    cfg, terrain, controls, x0, model, _ = build(name, device, impl)
    wx, wc = wp.array(x0, device=device), wp.array(controls, device=device)
    out = wp.zeros((K_FULL, H_FULL, NX), dtype=wp.float32, device=device)
    t = time.perf_counter()
    model.rollout(wx, wc, terrain, out)
    wp.synchronize_device(device)
    compile_s = time.perf_counter() - t
    if wp.get_device(device).is_cuda:
        with wp.ScopedCapture(device=device) as cap:
            model.rollout(wx, wc, terrain, out)
        run = lambda: (wp.capture_launch(cap.graph), wp.synchronize_device(device))  # noqa: E731
    else:
        run = lambda: (model.rollout(wx, wc, terrain, out), wp.synchronize_device(device))  # noqa: E731
    benchmark.extra_info.update(device_info(device), K=K_FULL, H=H_FULL, model=name,
                                impl="warp-" + getattr(model, "impl", "kernel"),
                                graph=wp.get_device(device).is_cuda, first_call_s=compile_s)
    benchmark(run)


# block shapes (threads per block, samples per block) of the block-per-samples rollouts on CUDA (the
# defaults are M2 fused-block 128 x 16, fused-warp 128 x 8, M3 64 x 4): one sample a block, then fewer threads a sample, several
# samples a warp; M2 also at 16 threads a sample with 8 and 16 samples a block (more warps an SM
# for the same matmul columns: at 128 x 16, K = 2000 is 125 blocks, one an SM, one warp a scheduler);
# M2's warp rollout at 8, 16, 4 and 1 threads a sample (no shared memory: the block size only packs warps)
BLOCK_CASES = [("m2", "fused-block", t, s) for t, s in ((64, 1), (32, 1), (32, 2), (32, 4), (64, 4), (64, 8), (32, 8), (128, 16),
                                                         (128, 8), (256, 16))] + [
    ("m2", "fused-warp", t, s) for t, s in ((128, 16), (64, 8), (32, 4), (128, 8), (64, 4), (256, 16), (128, 32), (64, 16), (64, 64))] + [
    ("m3", "fused", t, s) for t, s in ((64, 1), (32, 1), (128, 1), (64, 2), (128, 4), (64, 4), (32, 4), (64, 8), (128, 8))]


@pytest.mark.parametrize(("name", "impl", "threads", "samples"), BLOCK_CASES,
                         ids=[f"{n}-{i.removeprefix('fused-') + '-' if n == 'm2' else ''}{t}x{s}" for n, i, t, s in BLOCK_CASES])
def test_rollout_block_shape(benchmark, device, name, impl, threads, samples):
    """The learned models' block rollouts at other block shapes (CUDA only; a CPU block is one
    thread), each checked against the default shape's states before it is timed."""
    if not wp.get_device(device).is_cuda:
        pytest.skip("block shapes are a CUDA launch parameter")
    cfg, terrain, controls, x0, model, arrays = build(name, device, impl)
    shaped = make_model(name, cfg.vehicle, dt=cfg.mppi.dt, device=device, weights=arrays, impl=impl,
                        block_threads=threads, block_samples=samples)
    wx, wc = wp.array(x0, device=device), wp.array(controls, device=device)
    ref = wp.zeros((K_FULL, H_FULL, NX), dtype=wp.float32, device=device)
    out = wp.zeros_like(ref)
    model.rollout(wx, wc, terrain, ref)
    res = launch_resources(lambda: shaped.rollout(wx, wc, terrain, out), device)  # also the check's rollout
    np.testing.assert_allclose(out.numpy(), ref.numpy(), rtol=1e-4, atol=1e-4)
    with wp.ScopedCapture(device=device) as cap:
        shaped.rollout(wx, wc, terrain, out)
    (r,) = res.values()  # the one kernel of a block rollout: what the shape asks of an SM
    benchmark.extra_info.update(device_info(device), K=K_FULL, H=H_FULL, model=name, impl=f"warp-{impl}",
                                block_threads=threads, block_samples=samples, graph=True, registers=r.registers,
                                local_bytes=r.local_bytes, smem_bytes=r.static_smem_bytes + r.dynamic_smem_bytes,
                                blocks_per_sm=r.blocks_per_sm, occupancy=r.occupancy)  # fmt: skip
    benchmark(lambda: (wp.capture_launch(cap.graph), wp.synchronize_device(device)))


@pytest.mark.parametrize("graph", [False, True], ids=["eager", "cudagraph"])
@pytest.mark.parametrize("name", ["m1", "m2", "m3"])
def test_rollout_torch(benchmark, device, name, graph):
    tdev = "cuda" if device.startswith("cuda") else "cpu"
    if graph and tdev == "cpu":
        pytest.skip("torch CUDA graphs need CUDA")
    cfg, terrain, controls, x0, model, arrays = build(name, device)
    fn = torch_peer(name, arrays, cfg, terrain, tdev)
    tx, tc = torch.tensor(x0, device=tdev), torch.tensor(controls, device=tdev)
    out = wp.zeros((K_FULL, H_FULL, NX), dtype=wp.float32, device=device)
    model.rollout(wp.array(x0, device=device), wp.array(controls, device=device), terrain, out)
    with torch.no_grad():
        np.testing.assert_allclose(fn(tx, tc).cpu().numpy(), out.numpy(), atol=PEER_ATOL)
    def call():
        with torch.no_grad():
            return fn(tx, tc)

    run = timed_call(call, tdev, graph=graph)
    benchmark.extra_info.update(device_info(device), K=K_FULL, H=H_FULL, model=name,
                                impl="torch-" + ("cudagraph" if graph else "eager"), torch=torch.__version__)
    benchmark.pedantic(run, rounds=5 if tdev == "cpu" else 50, warmup_rounds=1)
