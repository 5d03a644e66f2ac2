"""M2 (bicycle + residual MLP): Warp rollouts against the torch reference, the M1 limit, weights files."""

import subprocess
import sys

import numpy as np
import pytest

from ado_warp.config import VehicleConfig, make_config
from ado_warp.models import M1, M2, REGISTRY
from ado_warp.models import m2 as m2mod
from ado_warp.models.m2 import IMPLS, m2_arch, random_m2_arrays
from ado_warp.models.weights import WeightsError, load_weights, save_weights
from ado_warp.planner import MPPIPlanner
from ado_warp.state import NX, PITCH, ROLL, VX, VY, WZ, X, Y, YAW, Z
from rollout_helpers import (
    ATOL_H30,
    H30,
    cpu_rollouts_at_h30,
    random_controls,
    random_terrain,
    realistic_starts,
    rough_terrain,
    smooth_controls,
    start_state,
    torch_terrain64,
    warp_rollout,
)

VEH = VehicleConfig()
DT = 0.15
# float32 Warp vs float32 torch over <= 8 steps: transcendental and summation-order round-off
# stays ~1e-6 m; 1e-4 leaves room without hiding a wrong index or sign (those are O(0.01..1))
ATOL = 1e-4


def torch_rollout(arrays, x0, controls, terrain):
    torch = pytest.importorskip("torch")
    from ado_warp.models.train import ResidualMLP, TorchTerrain, load_arrays, m2_rollout

    net = load_arrays(ResidualMLP(DT), arrays)
    with torch.no_grad():
        return m2_rollout(net, torch.from_numpy(x0), torch.from_numpy(controls), TorchTerrain.from_map(terrain), VEH).numpy()


@pytest.mark.usefixtures("wide_cpu_blocks")
@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("horizon", [1, 8], ids=["step", "rollout"])
def test_m2_matches_torch_reference(device, rng, impl, horizon):
    terrain = random_terrain(rng, device)
    arrays = random_m2_arrays(rng, scale=2.0)
    arrays["norm.in_mean"] = rng.normal(0, 0.3, 10).astype(np.float32)
    arrays["norm.in_std"] = rng.uniform(0.5, 2.0, 10).astype(np.float32)
    arrays["norm.out_scale"] = np.array([0.3, 0.1, 0.5, 0.05, 0.05], np.float32)
    controls = random_controls(rng, 24, horizon)
    x0 = start_state()
    got = warp_rollout(M2(VEH, dt=DT, device=device, weights=arrays, impl=impl), x0, controls, terrain, device)
    ref = torch_rollout(arrays, x0, controls, terrain)
    # the residual is large (|r| up to ~0.5 m/s, attitude up to ~0.1 rad): M2 is far from M1 here,
    # so this tests the MLP path of the rates and of the attitude
    m1 = warp_rollout(M1(VEH, dt=DT, device=device), x0, controls, terrain, device)
    assert np.abs(got[..., VX] - m1[..., VX]).max() > 0.05
    assert np.abs(got[:, -1, ROLL] - m1[:, -1, ROLL]).max() > 0.01 and np.abs(got[:, -1, PITCH] - m1[:, -1, PITCH]).max() > 0.01
    np.testing.assert_allclose(got, ref, atol=ATOL)


def test_m2_with_zero_residual_equals_m1(device, rng):
    terrain = random_terrain(rng, device)
    arrays = random_m2_arrays(rng)
    arrays["fc2.weight"][:] = 0.0
    arrays["fc2.bias"][:] = 0.0
    controls = random_controls(rng, 16, 10)
    x0 = start_state()
    m1 = warp_rollout(M1(VEH, dt=DT, device=device), x0, controls, terrain, device)
    for impl in IMPLS:
        m2 = warp_rollout(M2(VEH, dt=DT, device=device, weights=arrays, impl=impl), x0, controls, terrain, device)
        # same float32 operations in the same order: equal to round-off of the tile matmul (exact 0 here)
        np.testing.assert_allclose(m2[..., [X, Y, YAW]], m1[..., [X, Y, YAW]], atol=1e-6, err_msg=impl)
        # z, roll, pitch from the plane fit: on CUDA the compiler contracts multiply-adds (FMA) differently
        # in the two kernels and the slopes of the random terrain amplify that round-off (seen: 1.4e-6 rad)
        np.testing.assert_allclose(m2[..., [Z, ROLL, PITCH, VX, VY, WZ]], m1[..., [Z, ROLL, PITCH, VX, VY, WZ]],
                                   atol=1e-6 if device == "cpu" else 1e-5, err_msg=impl)


def test_m2_rollout_is_sequential_in_the_velocity(device, rng):
    """Step t's residual reads step t-1's rates: changing x0's velocity changes later steps."""
    terrain = random_terrain(rng, device, holes=False)
    model = M2(VEH, dt=DT, device=device, weights=random_m2_arrays(rng, scale=2.0))
    controls = random_controls(rng, 4, 6)
    a = start_state()
    b = a.copy()
    b[VX] += 1.0
    ra, rb = (warp_rollout(model, x, controls, terrain, device) for x in (a, b))
    assert np.abs(ra[:, 0, VX] - rb[:, 0, VX]).min() > 1e-4
    assert np.abs(ra[:, -1, X] - rb[:, -1, X]).min() > 1e-5
    assert model.sequential and model.name == "m2" and REGISTRY["m2"] is M2


def test_m2_runs_in_the_planner(device, rng):
    cfg = make_config(mppi=dict(samples=32, horizon=8))
    terrain = random_terrain(rng, device, holes=False)
    model = M2(cfg.vehicle, dt=cfg.mppi.dt, device=device, weights=random_m2_arrays(rng))
    planner = MPPIPlanner(cfg, model, terrain)
    planner.set_path([[0.0, 0.0], [3.0, 0.0]])
    state = np.zeros(NX)
    state[Z] = 0.11
    for _ in range(2):
        res = planner.step(state)
    assert np.all(np.isfinite(res.command))
    assert np.all(np.isfinite(planner.nominal_plan()))


# --------------------------------------------------------------------------- weights files


def test_weights_round_trip_from_torch_export(tmp_path, rng, device):
    torch = pytest.importorskip("torch")
    from ado_warp.models.train import ResidualMLP, export_weights, module_arrays

    net = ResidualMLP(DT)
    with torch.no_grad():
        net.norm.in_std.uniform_(0.5, 2.0)
        net.norm.out_scale.fill_(0.2)
    path = export_weights(net, tmp_path / "m2.npz", meta={"run": "test"})
    w = load_weights(path, m2_arch(DT))
    assert w.meta == {"run": "test"}
    for name, a in module_arrays(net).items():
        np.testing.assert_array_equal(w.arrays[name], a)
    terrain = random_terrain(rng, device)
    controls = random_controls(rng, 8, 5)
    got = warp_rollout(M2(VEH, dt=DT, device=device, weights=path), start_state(), controls, terrain, device)
    ref = torch_rollout(module_arrays(net), start_state(), controls, terrain)
    np.testing.assert_allclose(got, ref, atol=ATOL)


def test_weights_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.npz does not exist"):
        M2(VEH, dt=DT, device="cpu", weights=tmp_path / "nope.npz")


def test_default_weights_absent_names_the_training_script(tmp_path, monkeypatch):
    monkeypatch.setattr(m2mod.M2, "DEFAULT_WEIGHTS", tmp_path / "m2.npz")
    with pytest.raises(FileNotFoundError, match=r"scripts/train_models\.py --models m2"):
        M2(VEH, dt=DT, device="cpu")


def test_weights_corrupt_file(tmp_path):
    bad = tmp_path / "m2.npz"
    bad.write_bytes(b"this is not a zip archive")
    with pytest.raises(WeightsError, match=r"m2\.npz: not a readable \.npz weights file"):
        M2(VEH, dt=DT, device="cpu", weights=bad)
    plain = tmp_path / "plain.npz"
    np.savez(plain, a=np.zeros(3))
    with pytest.raises(WeightsError, match="no '__manifest__' entry"):
        load_weights(plain, m2_arch(DT))


def _write_with(tmp_path, rng, name, arrays):
    """A file whose manifest is right but whose arrays are whatever the test gives."""
    path = save_weights(tmp_path / name, model="m2", arch=m2_arch(DT), arrays=random_m2_arrays(rng))
    with np.load(path) as z:
        manifest = z["__manifest__"]
    np.savez(path, __manifest__=manifest, **arrays)
    return path


def test_weights_shape_mismatch(tmp_path, rng):
    arrays = random_m2_arrays(rng)
    arrays["fc1.weight"] = np.zeros((64, 32), np.float32)
    path = _write_with(tmp_path, rng, "shape.npz", arrays)
    with pytest.raises(WeightsError, match=r"shape\.npz: array 'fc1\.weight' has shape \(64, 32\), the architecture needs \(64, 64\)"):
        M2(VEH, dt=DT, device="cpu", weights=path)


def test_weights_missing_array_and_non_finite(tmp_path, rng):
    arrays = random_m2_arrays(rng)
    del arrays["norm.out_scale"]
    path = _write_with(tmp_path, rng, "missing.npz", arrays)
    with pytest.raises(WeightsError, match=r"missing\.npz: array 'norm\.out_scale' is missing"):
        load_weights(path, m2_arch(DT))
    arrays = random_m2_arrays(rng)
    arrays["fc0.bias"][3] = np.nan
    path = _write_with(tmp_path, rng, "nan.npz", arrays)
    with pytest.raises(WeightsError, match=r"nan\.npz: array 'fc0\.bias' has 1 non-finite value"):
        load_weights(path, m2_arch(DT))
    arrays = random_m2_arrays(rng)
    arrays["norm.in_std"][0] = 0.0
    with pytest.raises(WeightsError, match=r"'norm\.in_std' must be > 0"):
        M2(VEH, dt=DT, device="cpu", weights=arrays)


def test_weights_architecture_and_model_mismatch(tmp_path, rng):
    path = save_weights(tmp_path / "dt.npz", model="m2", arch=m2_arch(0.1), arrays=random_m2_arrays(rng))
    with pytest.raises(WeightsError, match=r"dt\.npz: architecture mismatch: arch\.dt = 0\.1 in the file, the model expects 0\.15"):
        M2(VEH, dt=DT, device="cpu", weights=path)
    other = {**m2_arch(DT), "model": "m3"}
    path = save_weights(tmp_path / "other.npz", model="m3", arch=other, arrays=random_m2_arrays(rng))
    with pytest.raises(WeightsError, match="weights are for model 'm3', not 'm2'"):
        load_weights(path, m2_arch(DT))


def test_runtime_path_never_imports_torch(tmp_path):
    code = (
        "import sys; import ado_warp.models, ado_warp.models.m2, ado_warp.models.m3, ado_warp.models.weights; "
        "import ado_warp.kernels.nn; assert 'torch' not in sys.modules, 'torch imported'; "
        "assert 'ado_warp.models.train' not in sys.modules"
    )
    # from an empty folder, so a source tree in the working directory cannot stand in for the install
    subprocess.run([sys.executable, "-c", code], check=True, cwd=tmp_path)


# --------------------------------------------------------------------------- shipped weights, full horizon


@pytest.mark.usefixtures("wide_cpu_blocks")
@pytest.mark.parametrize("impl", IMPLS)
def test_m2_shipped_weights_match_torch_at_full_horizon(rng, impl):
    torch = pytest.importorskip("torch")
    from ado_warp.models.train import ResidualMLP, TorchTerrain, load_arrays, m2_rollout

    terrain = rough_terrain(rng)
    x0 = realistic_starts(rng, terrain, 8)
    controls = smooth_controls(rng, 8, H30)
    model = M2(VEH, dt=DT, device="cpu", impl=impl)  # no weights argument: the shipped file
    assert model.weights_source == str(m2mod.DEFAULT_WEIGHTS)
    got = warp_rollout(model, x0, controls, terrain, "cpu")
    net = load_arrays(ResidualMLP(DT), load_weights(m2mod.DEFAULT_WEIGHTS, m2_arch(DT)).arrays)
    with torch.no_grad():
        ref = m2_rollout(net, torch.from_numpy(x0), torch.from_numpy(controls), TorchTerrain.from_map(terrain), VEH).numpy()
        ref64 = m2_rollout(net.double(), torch.from_numpy(x0).double(), torch.from_numpy(controls).double(),
                           torch_terrain64(terrain), VEH).numpy()
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, ref, atol=ATOL_H30, err_msg=f"{impl} vs float32 torch")
    np.testing.assert_allclose(got, ref64, atol=ATOL_H30, err_msg=f"{impl} vs float64 torch")
    # the rows drove somewhere (a model stuck at x0 would also "match" a stuck mirror)
    assert np.linalg.norm(got[:, -1, X : Y + 1] - x0[:, X : Y + 1], axis=1).min() > 0.1


SHAPED_CASES = {
    # the block rollout: 6 samples in blocks of 1, 3, 4 (a last block half past K), 8 (one thread a
    # sample) and the CUDA default's 16 (ten past K)
    "block-one-thread-blocks": ("fused-block", False, 64, 4), "block-64-threads-1-sample": ("fused-block", True, 64, 1),
    "block-32-threads-4-samples": ("fused-block", True, 32, 4), "block-24-threads-3-samples": ("fused-block", True, 24, 3),
    "block-8-threads-8-samples": ("fused-block", True, 8, 8),
    "block-the-cuda-default": ("fused-block", True, m2mod.BLOCK_THREADS, m2mod.BLOCK_SAMPLES),
    # the warp rollout at 8, 16, 4 and 1 threads a sample (a warp's last samples compute past K, write nothing)
    "warp-one-thread-blocks": ("fused-warp", False, 128, 16), "warp-8-lanes": ("fused-warp", True, 32, 4),
    "warp-16-lanes": ("fused-warp", True, 32, 2), "warp-4-lanes": ("fused-warp", True, 64, 16),
    "warp-1-lane": ("fused-warp", True, 64, 64),
    "warp-the-cuda-default": ("fused-warp", True, m2mod.WARP_THREADS, m2mod.WARP_SAMPLES),
}


@pytest.mark.parametrize(("impl", "wide", "threads", "samples"), list(SHAPED_CASES.values()), ids=list(SHAPED_CASES))
def test_m2_shaped_rollouts_match_the_per_thread_path(rng, monkeypatch, impl, wide, threads, samples):
    """The block rollout (a block per few samples, a sample's threads running its physics, each
    layer one tile matmul over the block's samples) and the warp rollout (a sample on some lanes
    of a warp, the layers and the contact lookups shared out over them by register shuffles)
    against one thread per sample (``fused-scalar``): the same states up to rounding (the matmul
    adds the bias last; the residual's butterfly sum), at one thread per block and at CUDA block
    widths."""
    import warp as wp

    monkeypatch.setattr(wp.config, "enable_cpu_blocks", wide)
    model = M2(VEH, dt=DT, device="cpu", impl=impl, block_threads=threads, block_samples=samples)
    shaped, thread = cpu_rollouts_at_h30(rng, model, M2(VEH, dt=DT, device="cpu", impl="fused-scalar"))
    assert np.all(np.isfinite(shaped))
    np.testing.assert_allclose(shaped, thread, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(("threads", "samples", "match"), [(96, 8, "32-thread warp"), (48, 2, "multiple of 32"), (64, 2, "hidden = 64")])
def test_m2_warp_rejects_a_shape_whose_lanes_do_not_fit(threads, samples, match):
    with pytest.raises(ValueError, match=match):
        M2(VEH, dt=DT, device="cpu", impl="fused-warp", block_threads=threads, block_samples=samples)


@pytest.mark.parametrize(("threads", "samples"), [(64, 0), (0, 1), (30, 4), (2048, 1), (32.5, 1), (True, 1)])
def test_m2_rejects_a_bad_block_shape(threads, samples):
    with pytest.raises(ValueError, match="block_(threads|samples)"):
        M2(VEH, dt=DT, device="cpu", impl="fused-block", block_threads=threads, block_samples=samples)
