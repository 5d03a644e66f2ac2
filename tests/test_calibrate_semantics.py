"""Offline semantic calibration (``ado-warp calibrate-semantics``): patch labels against hand-computed ray
hits, a two-class calibration, the command line and the shipped calibration file."""

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

import ado_warp.models
from ado_warp.calibrate_semantics import collect_frames, patch_labels, patch_points
from ado_warp.cli import main
from ado_warp.config import Config, SimConfig, VehicleConfig, replace_in
from ado_warp.course import Course
from ado_warp.semantics import OpenCVEncoder, SemanticCalibration, cluster_purity
from ado_warp.terrain_classes import CONCRETE, GRASS, SAND
from ado_warp.world import World

SHIPPED = Path(ado_warp.models.__file__).resolve().parent / "weights" / "semantics_opencv.npz"
N, RES = 81, 0.05  # 4 x 4 m flat courses, cells centred at 0, 0.05, ..., 4.0 m
BOUNDARY_Y = 2.025  # rows iy >= 41 (y >= 2.05) are the second class: nearest-cell labels switch at y = 2.025


def two_class_course(name: str, below: int, above: int) -> Course:
    """Flat course: class ``below`` for y < 2.025 m, ``above`` beyond (image left when looking along +x)."""
    labels = np.full((N, N), below)
    labels[N // 2 + 1 :] = above
    return Course(name, np.zeros((N, N)), labels, RES, (0.0, 0.0), (0.6, 2.0, 0.0), (3.5, 2.0))


def clean_sim(**kw) -> SimConfig:
    return SimConfig(depth_noise_base=0.0, depth_noise_quadratic=0.0, rgb_noise=0.0, **kw)


# ---------------------------------------------------------------------------------------- labels
def test_patch_labels_are_the_class_at_the_centre_rays_ground_hit():
    course = two_class_course("two", SAND, GRASS)
    w = World(course, VehicleConfig(), clean_sim())  # 64 x 48 px, fov 75 deg
    w.reset((1.0, 2.0, 0.0))  # looking along +x: image left = world +y (grass), right = sand
    rgb, depth, T = w.rgbd_frame()
    enc = OpenCVEncoder(patch=8)
    centres = enc.patch_centres(rgb.shape)  # u = 3.5, 11.5, ..., 59.5; v = 3.5, ..., 43.5
    pts = patch_points(depth, T, w.camera_intrinsics(), centres)
    lab = patch_labels(course, pts)
    assert lab.shape == (6, 8)

    # independent reference: each pixel's ray meets the plane z = 0 at depth t (camera z = 1 rays);
    # a patch's depth is the mean over its centre's 4 nearest pixels with a hit (on the course, within 4 m),
    # taken along the centre ray
    fx, fy, cx, cy = w.camera_intrinsics()
    assert (cx, cy) == (31.5, 23.5) and fx == pytest.approx(32 / math.tan(math.radians(37.5)))  # 41.70 px
    R, o = T[:3, :3], T[:3, 3]

    def plane_depth(u, v):
        ray = R @ np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
        t = -o[2] / ray[2] if ray[2] < 0 else math.inf
        x, y, _ = o + t * ray if math.isfinite(t) else (math.inf,) * 3
        return t if t <= w.sim.camera_max_range and course.contains(x, y) else math.inf  # the ground ends at 4 m

    assert plane_depth(20, 30) == pytest.approx(float(depth[30, 20]), abs=1e-4)  # the world casts the same plane
    hit = np.isfinite(pts).all(-1)
    for r in range(6):
        for c in range(8):
            u, v = (float(a) for a in centres[r, c])
            near = [plane_depth(pu, pv) for pu in (u - 0.5, u + 0.5) for pv in (v - 0.5, v + 0.5)]
            near = [d for d in near if math.isfinite(d)]
            if not near:
                assert not hit[r, c] and lab[r, c] == -1
                continue
            p = o + R @ (np.array([(u - cx) / fx, (v - cy) / fy, 1.0]) * np.mean(near))
            np.testing.assert_allclose(pts[r, c], p, atol=1e-4)
            assert abs(p[1] - BOUNDARY_Y) > 0.005  # no patch centre sits on the boundary: its label is clear
            assert lab[r, c] == (GRASS if p[1] > BOUNDARY_Y else SAND)
    # by hand: the camera (y = 2.0) sees +y on its left, so columns 0-3 (u < cx) are grass, 4-7 sand;
    # row 0 (v = 3.5, 5.6 deg above the horizon at a 20 deg tilt) hits nothing, row 1 (v = 11.5, 3.7 deg
    # below it: 0.3 m / tan 3.7 deg = 4.7 m away) lies mostly beyond the 4 m range, rows 2-5 hit
    assert (lab[0] == -1).all()
    assert (lab[2:, :4] == GRASS).all() and (lab[2:, 4:] == SAND).all()


def test_patches_with_sky_are_dropped_unless_asked_for():
    course = two_class_course("two", SAND, GRASS)
    cfg = replace_in(Config(), "sim", depth_noise_base=0.0, depth_noise_quadratic=0.0, rgb_noise=0.0)
    enc = OpenCVEncoder(patch=8)
    full = collect_frames([course], enc, frames=2, cfg=cfg, progress=False)
    some = collect_frames([course], enc, frames=2, cfg=cfg, progress=False, min_hit_share=0.0)
    assert (full.hit_share == 1.0).all()
    assert some.labels.size > full.labels.size and (some.hit_share < 1.0).any()
    # the same poses and frames: the full patches are a subset, with the same features and labels
    for i in range(2):
        assert set(full.grids[i]) <= set(some.grids[i])
        assert full.frames[i]["pose"] == some.frames[i]["pose"]
    a = {(int(f), int(g)): j for j, (f, g) in enumerate(zip(full.frame, np.concatenate(full.grids)))}
    b = {(int(f), int(g)): j for j, (f, g) in enumerate(zip(some.frame, np.concatenate(some.grids)))}
    for key, j in a.items():
        np.testing.assert_array_equal(full.features[j], some.features[b[key]])
        assert full.labels[j] == some.labels[b[key]]


# ---------------------------------------------------------------------------------------- calibration
def test_two_strongly_different_classes_are_separated_on_a_held_out_frame():
    enc = OpenCVEncoder(patch=8)
    cfg = Config()  # default depth and colour noise
    calib = collect_frames([two_class_course("calib", CONCRETE, GRASS)], enc, frames=8, cfg=cfg, progress=False)
    assert set(np.unique(calib.labels)) == {CONCRETE, GRASS}
    cal = SemanticCalibration.fit(calib.features, enc, n_clusters=2, seed=0)
    # held out: another world seed (another realisation of the procedural textures and the noise),
    # a pose not among the calibration ones, looking across the boundary
    held_course = two_class_course("held", CONCRETE, GRASS)
    w = World(held_course, VehicleConfig(), replace_in(cfg, "sim", seed=7).sim)
    w.reset((2.3, 1.2, 1.2))
    rgb, depth, T = w.rgbd_frame()
    pts = patch_points(depth, T, w.camera_intrinsics(), enc.patch_centres(rgb.shape)).reshape(-1, 3)
    lab = patch_labels(held_course, pts)
    # the class under every pixel (its own ray's hit): a patch is "whole" when all its pixels hit one class
    u, v = np.meshgrid(np.arange(64.0), np.arange(48.0))
    pix = patch_labels(held_course, patch_points(depth, T, w.camera_intrinsics(), np.stack([u, v], -1)))
    tiles = pix.reshape(6, 8, 8, 8).swapaxes(1, 2).reshape(48, 64)
    whole = (tiles >= 0).all(1) & (tiles == tiles[:, :1]).all(1)
    assert (tiles[whole, 0] == lab[whole]).all()
    keep = (lab >= 0) & whole
    assert set(np.unique(lab[keep])) == {CONCRETE, GRASS} and keep.sum() >= 20  # both classes in view
    feats = enc.encode(rgb).reshape(-1, enc.n_features)[keep]
    clusters = cal.predict_proba(cal.transform(feats)).argmax(1)
    assert cluster_purity(lab[keep], clusters) == 1.0
    assert len(np.unique(clusters)) == 2
    # (patches across the boundary, 8 of the 31 here, are labelled by their centre and may go either way)


# ---------------------------------------------------------------------------------------- command line
SMALL = ["--frames", "4", "--courses", "1", "--holdout", "2", "--clusters", "3", "--k-range", "2-3", "--no-progress"]


def test_cli_small_run_writes_calibration_report_and_pictures(tmp_path, capsys):
    out = tmp_path / "cal"
    assert main(["calibrate-semantics", *SMALL, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "held-out purity" in printed and str(out) in printed
    enc = OpenCVEncoder()
    cal = SemanticCalibration.load(out / "semantics.npz", encoder=enc)
    assert cal.n_clusters == 3 and cal.n_features == enc.n_features
    rep = json.loads((out / "report.json").read_text())
    assert rep["n_clusters"] == 3 and rep["clusters_chosen_by"] == "given"
    assert rep["calibration_courses"] == [1] and rep["holdout_courses"] == [2] and rep["frames_per_course"] == 4
    assert rep["patches"]["calibration"] == cal.n_samples
    conf = np.array(rep["confusion_holdout"]["counts"])
    assert conf.shape == (len(rep["confusion_holdout"]["classes"]), 3) and conf.sum() == rep["patches"]["holdout"]
    assert rep["purity_holdout"] == pytest.approx(conf.max(axis=0).sum() / conf.sum(), abs=1e-6)
    assert set(rep["bic_calibration"]) == {"2", "3"} and rep["bic_min_k"] in (2, 3)
    np.testing.assert_allclose(rep["explained_variance_ratio"], cal.pca_explained_variance_ratio, atol=1e-6)
    assert "held-out purity" in (out / "report.md").read_text()
    fig, bic = cv2.imread(str(out / "pipeline.png")), cv2.imread(str(out / "bic.png"))
    assert fig is not None and fig.shape[1] == 4 * 4 * 64  # four panels of the 64 px frame scaled 4 x
    assert bic is not None and bic.shape == (400, 640, 3)


def test_cli_run_is_deterministic_for_a_seed(tmp_path):
    for name in ("a", "b"):
        assert main(["calibrate-semantics", *SMALL, "--seed", "3", "--out", str(tmp_path / name)]) == 0
    a, b = (np.load(tmp_path / n / "semantics.npz") for n in ("a", "b"))
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k])
    ra, rb = (json.loads((tmp_path / n / "report.json").read_text()) for n in ("a", "b"))
    assert ra["confusion_holdout"] == rb["confusion_holdout"] and ra["figure_frame"] == rb["figure_frame"]


@pytest.mark.parametrize(
    "args, option",
    [
        (["--frames", "0"], "--frames"),
        (["--frames", "many"], "--frames"),
        (["--courses", "1,x"], "--courses"),
        (["--courses", "1,1"], "--courses"),
        (["--holdout", "1"], "--holdout"),  # 1 is a default calibration course
        (["--clusters", "0"], "--clusters"),
        (["--k-range", "5-2"], "--k-range"),
        (["--patch", "0"], "--patch"),
        (["--patch", "64"], "--patch"),  # larger than the 48 px high camera
        (["--encoder", "missing.pt"], "--encoder"),
        (["--texture-root", "NOWHERE"], "--texture-root"),
    ],
)
def test_cli_bad_options_exit_2_naming_the_option(args, option, tmp_path, capsys):
    args = [str(tmp_path / a) if a in ("missing.pt", "NOWHERE") else a for a in args]
    try:
        rc = main(["calibrate-semantics", *args, "--out", str(tmp_path / "out"), "--no-progress"])
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    assert rc == 2
    assert option in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # nothing collected or written


def test_cli_help_documents_the_options(capsys):
    with pytest.raises(SystemExit) as e:
        main(["calibrate-semantics", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for opt in ("--clusters", "--frames", "--courses", "--holdout", "--texture-root", "--encoder", "--patch", "--out"):
        assert opt in text


# ---------------------------------------------------------------------------------------- shipped file
def test_shipped_calibration_loads_and_fits_the_opencv_encoder():
    enc = OpenCVEncoder()
    cal = SemanticCalibration.load(SHIPPED, encoder=enc)
    assert cal.n_features == enc.n_features == 11
    assert cal.encoder_settings == {"patch": 8, "edge_threshold": 2.0}
    # it classifies a real frame: every responsibility row is a distribution
    w = World(two_class_course("two", SAND, GRASS), VehicleConfig(), SimConfig())
    rgb, _, _ = w.rgbd_frame()
    p = cal.predict_proba(cal.transform(enc.encode(rgb)))
    assert p.shape == (48, cal.n_clusters) and np.allclose(p.sum(1), 1.0)


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")  # TorchEncoder tries TorchScript first
def test_cli_takes_a_torch_module_file_as_the_encoder(tmp_path):
    torch = pytest.importorskip("torch")
    from ado_warp.semantics import TorchEncoder

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, kernel_size=8, stride=8), torch.nn.Tanh())  # (1, 4, H/8, W/8)
    path = tmp_path / "enc.pt"
    torch.save(net, path)
    out = tmp_path / "cal"
    assert main(["calibrate-semantics", *SMALL, "--encoder", str(path), "--out", str(out)]) == 0
    enc = TorchEncoder(path, patch=8)
    cal = SemanticCalibration.load(out / "semantics.npz", encoder=enc)
    assert cal.encoder_name == "torch:enc.pt" and cal.n_features == 4
