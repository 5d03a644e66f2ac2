"""Training of M2 and M3: the small mode end to end, exported weights on the Warp path, loss goes down."""

from pathlib import Path

import numpy as np
import pytest
import warp as wp

torch = pytest.importorskip("torch")

from ado_warp.config import VehicleConfig  # noqa: E402
from ado_warp.evaluation import rotation_error as np_rotation_error  # noqa: E402
from ado_warp.evaluation import trajectory_errors  # noqa: E402
from ado_warp.metrics import discounted_error  # noqa: E402
from ado_warp.models import REGISTRY  # noqa: E402
from ado_warp.models.m2 import m2_arch  # noqa: E402
from ado_warp.models.m3 import m3_arch  # noqa: E402
from ado_warp.models.train.nets import TorchTerrain, m3_patch  # noqa: E402
from ado_warp.models.train.train import TerrainBank, rollout_loss, rotation_error  # noqa: E402
from ado_warp.models.weights import load_weights  # noqa: E402
from ado_warp.state import NX, PITCH, ROLL, X, Y, YAW, Z  # noqa: E402
from script_loader import load_script  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
VEH = VehicleConfig()
DT = 0.15
# torch float32 vs NumPy float64 of the same formula: ~1e-6
TORCH_TOL = 1e-5


def _train_script():
    return load_script("scripts/train_models.py")


@pytest.fixture(scope="module")
def trained(small_data, tmp_path_factory):
    """The small training run through the script (both models), its weights folder."""
    out = tmp_path_factory.mktemp("weights")
    assert _train_script().main(["--data", str(small_data), "--out", str(out), "--small", "--no-progress"]) == 0
    return out


def test_small_training_exports_weights_that_load_on_the_warp_path(trained):
    for name, arch in (("m2", m2_arch(DT)), ("m3", m3_arch(DT))):
        path = trained / f"{name}.npz"
        w = load_weights(path, arch)  # the models/weights.py loader: architecture, shapes, finite values
        assert w.meta["small"] is True and w.meta["settings"]["m2_step_epochs"] == 1
        assert "scripts/train_models.py" in w.meta["command"] and w.meta["val"]["e"] > 0
        model = REGISTRY[name](VEH, dt=DT, device="cpu", weights=path)
        from ado_warp.config import MapConfig
        from ado_warp.terrain import TerrainMap

        terrain = TerrainMap(MapConfig(size=3.2, resolution=0.05), VEH, device="cpu")
        terrain.fill_from(lambda x, y: 0.05 * np.sin(x) * np.cos(y))
        x0 = np.zeros(NX, np.float32)
        x0[Z] = VEH.ride_height
        u = np.tile(np.array([1.0, 0.2], np.float32), (4, 6, 1))
        out = wp.zeros((4, 6, NX), dtype=wp.float32, device="cpu")
        model.rollout(wp.array(x0, device="cpu"), wp.array(u, device="cpu"), terrain, out)
        assert np.all(np.isfinite(out.numpy()))
        card = (trained / f"{name}.md").read_text()
        assert "parameters" in card and "scripts/train_models.py" in card and "Not evaluated yet" in card


def test_one_epoch_lowers_the_training_loss(trained):
    for name, stages in (("m2", ("m2_step",)), ("m3", ("m3_autoencoder", "m3_step"))):
        meta = load_weights(trained / f"{name}.npz", m2_arch(DT) if name == "m2" else m3_arch(DT)).meta
        for s in stages:
            h = meta["stages"][s]
            # full training-set loss before the first epoch vs after it
            assert h["epochs"][0]["train"] < h["initial"]["train"], (name, s, h)


def test_training_is_deterministic(small_data, trained, tmp_path):
    assert _train_script().main(["--data", str(small_data), "--out", str(tmp_path), "--small", "--models", "m2", "--no-progress"]) == 0
    with np.load(trained / "m2.npz") as a, np.load(tmp_path / "m2.npz") as b:
        for k in a.files:
            if k != "__manifest__":
                np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_torch_error_matches_the_evaluation_error(rng):
    truth = np.zeros((5, 12, NX))
    truth[..., X : Z + 1] = rng.normal(0, 1, (5, 12, 3))
    truth[..., ROLL : YAW + 1] = rng.uniform(-1, 1, (5, 12, 3))
    pred = truth + rng.normal(0, 0.1, truth.shape)
    pred[0, :, YAW] += 2 * np.pi  # the same orientation: only the geodesic angle counts
    e_np = trajectory_errors(pred, truth, 0.9)["e"]
    e_t = rollout_loss(torch.tensor(pred, dtype=torch.float32), torch.tensor(truth, dtype=torch.float32), 0.9, reduce=False)
    np.testing.assert_allclose(e_t.numpy(), e_np, atol=TORCH_TOL)
    r_t = rotation_error(torch.tensor(pred, dtype=torch.float32), torch.tensor(truth, dtype=torch.float32))
    np.testing.assert_allclose(r_t.numpy(), np_rotation_error(pred[..., ROLL : YAW + 1], truth[..., ROLL : YAW + 1]), atol=TORCH_TOL)
    # and it has a gradient at zero error (no NaN from the norms)
    p = torch.tensor(truth, dtype=torch.float32, requires_grad=True)
    rollout_loss(p, torch.tensor(truth, dtype=torch.float32), 0.9).backward()
    assert torch.isfinite(p.grad).all()


# torch float64 against the float64 reference: the loss's norm eps (1e-10 under the position root,
# 1e-12 under the quaternion ones, there for a gradient at zero error) and its float32 discount
# weights move e by ~1e-8 at errors of ~0.1; at zero error the eps alone gives ~1.2e-5
REFERENCE_TOL = 1e-6


@pytest.mark.parametrize("lam", [0.9, 0.5, 1.0])
def test_torch_loss_equals_the_metrics_reference(rng, lam):
    w, n = 16, 30
    truth = np.zeros((w, n, NX))
    truth[..., X : Z + 1] = rng.normal(0, 2, (w, n, 3))
    truth[..., ROLL : YAW + 1] = rng.uniform(-np.pi, np.pi, (w, n, 3))
    truth[..., YAW + 1 :] = rng.normal(0, 1, (w, n, NX - YAW - 1))
    pred = truth + rng.normal(0, 0.1, truth.shape)
    pred[0, :, YAW] += 2 * np.pi  # the same orientation: only the geodesic angle counts
    pred[1, :, ROLL] += np.pi  # a large rotation error (near pi for small pitch changes)
    e_t = rollout_loss(torch.tensor(pred, dtype=torch.float64), torch.tensor(truth, dtype=torch.float64), lam, reduce=False)
    assert e_t.dtype == torch.float64
    np.testing.assert_allclose(e_t.numpy(), discounted_error(pred, truth, lam), rtol=0, atol=REFERENCE_TOL)


def test_mosaic_patches_equal_the_course_grid_patches(small_data):
    from ado_warp.data_io import load_split

    data = {s: load_split(small_data, s) for s in ("train", "val")}
    bank = TerrainBank(list(data.values()))
    idx, shift = bank.placement(data["val"])
    rng = np.random.default_rng(3)
    for e in (0, len(idx) - 1):
        h, origin, res = data["val"]["grids"][e]
        states = np.zeros((16, NX), np.float32)
        # poses over the whole course and 0.5 m beyond its edge (unknown there, in both)
        states[:, X : X + 2] = rng.uniform(-0.5, 5.5, (16, 2)) + np.asarray(origin)
        states[:, Z] = rng.uniform(0.0, 0.3, 16)
        states[:, YAW] = rng.uniform(-3, 3, 16)
        ref = m3_patch(torch.from_numpy(states), TorchTerrain.from_numpy(h, origin, res), VEH)
        moved = states.copy()
        moved[:, X] += shift[e, 0]
        moved[:, X + 1] += shift[e, 1]
        got = m3_patch(torch.from_numpy(moved), bank.terrains[idx[e]], VEH)
        # float32 coordinates offset by up to ~15 m: bilinear weights differ by ~1e-6, heights < 1 m
        np.testing.assert_allclose(got.numpy(), ref.numpy(), atol=2e-5)


def test_small_mode_uses_few_records_and_counts_parameters(trained):
    # M2: fc0 10*64+64 = 704, fc1 64*64+64 = 4160, fc2 64*5+5 = 325 -> 5189
    # M3: conv0 8*1*9+8 = 80, conv1 16*8*9+16 = 1168, fc 144*16+16 = 2320, head 25*64+64 = 1664,
    #     64*64+64 = 4160, 64*9+9 = 585 -> 9977
    for name, arch, params in (("m2", m2_arch(DT), 5189), ("m3", m3_arch(DT), 9977)):
        meta = load_weights(trained / f"{name}.npz", arch).meta
        assert meta["params"] == params
        assert meta["data"]["sizes_used"]["train_records"] <= 300 and meta["settings"]["horizon"] == 8


def test_mirrored_split_sees_the_mirrored_terrain(small_data):
    from ado_warp.data_io import load_split
    from ado_warp.models.train.train import mirror_split
    from ado_warp.state import STEER, VY, WZ

    data = load_split(small_data, "train")
    mir = mirror_split(data)
    for i in (Y, ROLL, YAW, VY, WZ):
        np.testing.assert_array_equal(mir["states"][:, i], -data["states"][:, i])
    np.testing.assert_array_equal(mir["states"][:, PITCH], data["states"][:, PITCH])
    np.testing.assert_array_equal(mir["commands"][:, STEER], -data["commands"][:, STEER])
    e = int(data["episode"][0])
    s = torch.from_numpy(data["states"][:8])
    sm = torch.from_numpy(mir["states"][:8])
    p = m3_patch(s, TorchTerrain.from_numpy(*data["grids"][e]), VEH)
    pm = m3_patch(sm, TorchTerrain.from_numpy(*mir["grids"][e]), VEH)
    # the patch's columns run left to right across the body: mirrored, they swap
    np.testing.assert_allclose(pm.numpy(), p.numpy()[:, :, ::-1], atol=2e-5)


def test_m3_patches_read_the_camera_map_for_the_stated_fraction(small_data):
    """Half of the train and val records (seeded, so the same each time) take their M3 patch from
    the camera map at the record: unknown cells 0, known cells the map's bilinear height relative
    to the ground under the car (NumPy float64 reference); the rest from the course grid."""
    from dataclasses import replace

    from ado_warp.data_io import bilinear_heights, load_split
    from ado_warp.models.m3 import PATCH
    from ado_warp.models.train.train import SMALL, TrainSettings, camera_choice, load_training_data, m3_patches

    settings = replace(TrainSettings(), **SMALL)
    assert settings.m3_camera_fraction == 0.5
    td = load_training_data(small_data, settings)
    raw = load_split(small_data, "train")
    n_tr = min(len(raw["states"]), settings.max_records)
    have = int((raw["map_index"][:n_tr] >= 0).sum())
    assert int((td["train"].camera >= 0).sum()) == 2 * round(0.5 * have)  # the split and its mirror image
    pick = camera_choice({"states": raw["states"][:n_tr], "map_index": raw["map_index"][:n_tr]}, 0.5, [settings.seed, 0])
    assert np.array_equal(td["train"].camera[:n_tr].numpy() >= 0, pick)
    assert np.array_equal(load_training_data(small_data, settings)["train"].camera, td["train"].camera)
    p = m3_patches(td["train"], td["bank"].terrains, VEH, PATCH, td["camera_maps"]).numpy()
    rows, cols, res = PATCH["rows"], PATCH["cols"], PATCH["resolution"]
    fwd = PATCH["ahead"] + (np.arange(rows)[:, None] - 0.5 * (rows - 1)) * res
    left = (np.arange(cols)[None, :] - 0.5 * (cols - 1)) * res
    n_unknown = 0
    for i in np.flatnonzero(pick):
        s = raw["states"][i].astype(np.float64)
        j = int(raw["map_index"][i])
        c, sn = np.cos(s[YAW]), np.sin(s[YAW])
        h = bilinear_heights(raw["map_heights"][j], raw["map_origin"][j], raw["map_resolution"][j],
                             s[X] + c * fwd - sn * left, s[Y] + sn * fwd + c * left)
        want = np.where(np.isfinite(h), h - (s[Z] - VEH.ride_height), 0.0)
        assert np.allclose(p[i], want, atol=1e-4), i  # float32 mosaic shift of x, y: ~1e-6 m
        n_unknown += int(np.isnan(h).any())
    assert n_unknown > 0  # some camera patches do reach unknown cells
