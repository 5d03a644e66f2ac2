"""The visual-semantic pipeline of proactive ADO: its per-frame cost and its per-cycle cost.

Run: ``pytest benchmarks/test_bench_semantics.py --benchmark-json=bench.json``. Per colour frame
(at the camera rate, 10 Hz): the encoder (OpenCV descriptor, on the host), and on the device the
PCA, the mixture responsibilities and the projection onto the map (``SemanticMap.update``), for a
frame of the default camera size (64 x 48 px, 8 px patches) and a realistic one (320 x 240 px), with
the shipped calibration (K = 10). Per control cycle: the proactive part of the selection, i.e. the
newest record's context and the clusters along the nominal's planar path (``TerrainContext.update``,
two launches; inside the planner's graph on CUDA) plus reading it and scoring Eq. 3 on the host
(``ProactiveADO._p_future`` +
``Orchestrator.select``), beside the reactive selection alone.
"""

import functools
from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp

from ado_warp.config import AdoConfig, Config, MapConfig, VehicleConfig
from ado_warp.context import TerrainContext
from ado_warp.history import History
from ado_warp.kernels.terrain import vehicle_geom
from ado_warp.orchestrator import Orchestrator
from ado_warp.semantic_map import SemanticMap
from ado_warp.semantics import DEFAULT_SEMANTICS, SemanticCalibration, encoder_for
from ado_warp.state import NU, NX
from ado_warp.terrain import TerrainMap

from .conftest import H_FULL, device_info

SIZES = {"64x48": (48, 64), "320x240": (240, 320)}


def _frame(shape, seed=0):
    """A synthetic RGB-D frame looking down at flat ground 1-4 m ahead."""
    h, w = shape
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    depth = np.tile(np.linspace(4.0, 1.0, h)[:, None], (1, w)).astype(np.float32)
    pose = np.eye(4)
    pose[:3, :3] = [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]  # camera z forward = world x
    pose[2, 3] = 0.4
    f = w / (2.0 * np.tan(np.radians(37.5)))
    return image, depth, pose, (f, f, (w - 1) / 2.0, (h - 1) / 2.0)


def _pipeline(device):
    cal = SemanticCalibration.load(DEFAULT_SEMANTICS)
    enc = encoder_for(cal)
    terrain = TerrainMap(MapConfig(), VehicleConfig(), centre=(0.0, 0.0), n_clusters=cal.n_clusters, device=device)
    return cal, enc, SemanticMap(cal, enc, device=device, max_depth=4.0), terrain


@pytest.mark.parametrize("size", list(SIZES))
def test_encoder_per_frame(benchmark, size):
    cal, enc, _, _ = _pipeline("cpu")
    image = _frame(SIZES[size])[0]
    benchmark.extra_info.update(size=size, patch=enc.patch, features=enc.n_features, stage="encoder (host, OpenCV)")
    benchmark(lambda: enc.encode(image))


@pytest.mark.parametrize("size", list(SIZES))
def test_semantic_map_update_per_frame(benchmark, device, size):
    """PCA + responsibilities + projection of one frame's features (the device part)."""
    cal, enc, smap, terrain = _pipeline(device)
    image, depth, pose, intr = _frame(SIZES[size])
    feats = enc.encode(image)

    def run():
        smap.update(terrain, feats, depth, pose, intr)
        wp.synchronize_device(terrain.device)

    run()
    benchmark.extra_info.update(device_info(device), size=size, clusters=cal.n_clusters, stage="PCA + mixture + projection")
    benchmark(run)


@pytest.mark.parametrize("mode", ["reactive", "proactive"])
def test_selection_per_cycle(benchmark, device, mode):
    """The per-cycle part: reactive selection, or the newest record's context and the clusters
    along the nominal (two launches; on CUDA captured into a graph, as they run inside the
    planner's graph in the control stack) plus Eq. 3."""
    cal = SemanticCalibration.load(DEFAULT_SEMANTICS)
    k = cal.n_clusters
    terrain = TerrainMap(MapConfig(), VehicleConfig(), centre=(0.0, 0.0), n_clusters=k, device=device)
    xi = terrain.features.numpy().copy()
    xi[:, :, :] = 0.0  # every cell seen: the kernel reads every responsibility
    terrain.features.assign(xi)
    history = History(8, xi_dim=k, device=device)
    history.append(0.0, np.zeros(NX), [0.0, 0.0], 0, 1.0)  # a record whose context the launch writes
    ctx = TerrainContext(terrain, history, lam=0.9)
    cfg = Config()
    nominal = np.zeros((H_FULL, NU), np.float32)
    nominal[:, 0] = 3.0 / (H_FULL * cfg.mppi.dt)  # 3 m straight ahead, on seen ground
    planner = SimpleNamespace(x0=wp.zeros(NX, dtype=wp.float32, device=device), cfg=cfg, geom=vehicle_geom(cfg.vehicle),
                              nominal=wp.array(nominal, dtype=wp.float32, device=device))
    ado = AdoConfig(latency_profile="orin_nx")
    orch = Orchestrator(["m1", "m2", "m3"], ado, clusters=k + 1 if mode == "proactive" else 1)
    orch.E[:] = np.random.default_rng(0).uniform(0.05, 0.3, orch.E.shape)

    if mode == "proactive":
        launch = functools.partial(ctx.update, planner)
        if terrain.device.is_cuda:
            launch()  # the first launch makes the scratch rows
            with wp.ScopedCapture(device=terrain.device) as capture:
                launch()
            launch = functools.partial(wp.capture_launch, capture.graph)

        def run():
            launch()
            wp.synchronize_device(terrain.device)  # in the control stack the selection's read waits
            p = np.asarray(ctx.p_future, np.float64)
            orch.select(p / p.sum())
    else:
        def run():
            orch.select()

    run()
    benchmark.extra_info.update(device_info(device), mode=mode, clusters=k, H=H_FULL)
    benchmark(run)
