"""Visual-semantic pipeline: encoders, the PCA + mixture calibration file, and the semantic-map kernels
against scikit-learn, NumPy float64 references and hand-computed projections."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import warp as wp
from sklearn.decomposition import PCA
from sklearn.mixture import GaussianMixture

from ado_warp.config import MapConfig, SimConfig, VehicleConfig
from ado_warp.kernels import semantics as sk
from ado_warp.semantic_map import SemanticMap
from ado_warp.semantics import (
    FORMAT,
    CalibrationError,
    OpenCVEncoder,
    SemanticCalibration,
    TorchEncoder,
    bic_over_k,
    cluster_purity,
    confusion_table,
    explained_variance_ratio,
)
from ado_warp.terrain import TerrainMap

# float32 outputs of float64 arithmetic: xi of O(10) rounds to ~1e-6, a responsibility in [0, 1] to 6e-8
ATOL_XI = 1e-5
ATOL_P = 1e-5
ATOL_SUM = 1e-6  # K float32 roundings of <= 6e-8 each
ATOL_FIXED = 2e-6  # per-cell xi means go through int64 sums in units of 1e-6 (rounding 5e-7) and a float32


# ------------------------------------------------------------------------------------------ helpers
def calibration_from_sklearn(pca: PCA, gmm: GaussianMixture, n_samples: int, *, name="test", settings=None):
    """A calibration holding scikit-learn's fitted arrays as they are (independent of ``fit``)."""
    return SemanticCalibration(
        encoder_name=name, encoder_settings=settings or {"patch": 8}, n_features=pca.mean_.shape[0],
        n_clusters=gmm.n_components, n_samples=n_samples, pca_mean=pca.mean_, pca_components=pca.components_,
        pca_explained_variance=pca.explained_variance_, pca_explained_variance_ratio=pca.explained_variance_ratio_,
        gmm_weights=gmm.weights_, gmm_means=gmm.means_, gmm_covariances=gmm.covariances_,
        gmm_precisions_cholesky=gmm.precisions_cholesky_,
    )  # fmt: skip


def mixture_arrays(gmm: GaussianMixture, device):
    # log w_k + log det U_k - 3/2 log(2 pi), written out here from scikit-learn's own attributes
    log_const = np.log(gmm.weights_) + np.log(np.diagonal(gmm.precisions_cholesky_, axis1=1, axis2=2)).sum(1)
    log_const -= 1.5 * math.log(2 * math.pi)
    return [
        wp.array(gmm.means_, dtype=wp.vec3d, device=device),
        wp.array(gmm.precisions_cholesky_, dtype=wp.mat33d, device=device),
        wp.array(log_const, dtype=wp.float64, device=device),
    ]


def run_pca(pca: PCA, feats: np.ndarray, device) -> np.ndarray:
    out = wp.zeros((len(feats), 3), dtype=wp.float32, device=device)
    wp.launch(sk.pca_transform_kernel, dim=(len(feats), 3),
              inputs=[wp.array(pca.mean_, dtype=wp.float64, device=device),
                      wp.array(pca.components_, dtype=wp.float64, device=device),
                      wp.array(feats, dtype=wp.float32, device=device)],
              outputs=[out], device=device)  # fmt: skip
    return out.numpy()


def run_resp(gmm: GaussianMixture, xi: np.ndarray, device) -> np.ndarray:
    out = wp.zeros((len(xi), gmm.n_components), dtype=wp.float32, device=device)
    wp.launch(sk.responsibilities_kernel, dim=len(xi),
              inputs=[*mixture_arrays(gmm, device), wp.array(xi, dtype=wp.float32, device=device)],
              outputs=[out], device=device)  # fmt: skip
    return out.numpy()


def blobs(rng, n_per, centres, scale):
    return np.concatenate([c + scale * rng.standard_normal((n_per, len(c))) for c in centres])


def down_camera(x, y, z):
    """World-from-camera looking straight down: camera x = world +x, y (down in the image) = world -y,
    z (forward) = world -z."""
    T = np.eye(4)
    T[:3, :3] = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    T[:3, 3] = (x, y, z)
    return T


SMALL_MAP = MapConfig(size=3.2, resolution=0.1)  # 32 x 32 cells; centre (0, 0) -> origin (-1.6, -1.6)
VEH = VehicleConfig()


def small_calibration(enc: OpenCVEncoder, rng, k=2) -> SemanticCalibration:
    feats = np.concatenate([enc.encode(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)) for _ in range(4)])
    return SemanticCalibration.fit(feats, enc, n_clusters=k, seed=0)


# --------------------------------------------------------------------------------------- kernels
def test_pca_kernel_matches_sklearn_transform(device, rng):
    # features of mixed scales (up to 30x), as an encoder's are; float32 like the encoders give
    feats = (rng.standard_normal((300, 16)) * np.geomspace(0.3, 10.0, 16) + rng.uniform(-5, 5, 16)).astype(np.float32)
    pca = PCA(n_components=3, random_state=0).fit(feats.astype(np.float64))
    ref = pca.transform(feats.astype(np.float64))
    assert np.abs(ref).max() > 5.0  # xi of O(10): the tolerance is not trivially met
    np.testing.assert_allclose(run_pca(pca, feats, device), ref, atol=ATOL_XI, rtol=0)


def test_pca_kernel_nonfinite_feature_gives_nan_row(device, rng):
    feats = rng.standard_normal((6, 5)).astype(np.float32)
    pca = PCA(n_components=3).fit(rng.standard_normal((50, 5)))
    feats[2, 4] = np.nan
    feats[4, 0] = np.inf
    xi = run_pca(pca, feats, device)
    assert np.isnan(xi[[2, 4]]).all()
    np.testing.assert_allclose(xi[[0, 1, 3, 5]], pca.transform(feats[[0, 1, 3, 5]].astype(np.float64)), atol=ATOL_XI)


def test_responsibilities_kernel_matches_sklearn_predict_proba(device, rng):
    centres = [(0.0, 0.0, 0.0), (3.0, 1.0, -2.0), (-2.0, 4.0, 1.0), (1.0, -3.0, 3.0)]
    train = blobs(rng, 120, centres, 0.8)
    gmm = GaussianMixture(4, covariance_type="full", random_state=0).fit(train)
    # test points: near the clusters, between them, and far out (Mahalanobis terms in the hundreds)
    xi = np.concatenate([blobs(rng, 40, centres, 1.5), rng.uniform(-15, 15, (40, 3))]).astype(np.float32)
    ref = gmm.predict_proba(xi.astype(np.float64))
    got = run_resp(gmm, xi, device)
    assert ((ref > 0.05) & (ref < 0.95)).any()  # some points really are shared between clusters
    np.testing.assert_allclose(got, ref, atol=ATOL_P, rtol=0)
    np.testing.assert_allclose(got.sum(axis=1), 1.0, atol=ATOL_SUM)


def test_responsibilities_kernel_nonfinite_xi_gives_nan_row(device, rng):
    gmm = GaussianMixture(3, covariance_type="full", random_state=0).fit(rng.standard_normal((90, 3)))
    xi = rng.standard_normal((5, 3)).astype(np.float32)
    xi[1, 2] = np.nan
    xi[3, 0] = -np.inf
    got = run_resp(gmm, xi, device)
    assert np.isnan(got[[1, 3]]).all()
    np.testing.assert_allclose(got[[0, 2, 4]], gmm.predict_proba(xi[[0, 2, 4]].astype(np.float64)), atol=ATOL_P)


def test_calibration_numpy_twins_match_sklearn(rng):
    train = blobs(rng, 100, [(0.0,) * 6, (4.0, 1.0, 0.0, -2.0, 1.0, 3.0)], 1.0)
    pca = PCA(n_components=3).fit(train)
    gmm = GaussianMixture(2, covariance_type="full", random_state=0).fit(pca.transform(train))
    cal = calibration_from_sklearn(pca, gmm, len(train))
    np.testing.assert_allclose(cal.transform(train), pca.transform(train), atol=1e-12)
    np.testing.assert_allclose(cal.predict_proba(pca.transform(train)), gmm.predict_proba(pca.transform(train)), atol=1e-12)


# ------------------------------------------------------------------------------------ projection
def flat_frame_map(device, rng, *, k=2):
    """A semantic map over a 32 x 32 map (0.1 m cells), a 64 x 48 px frame, 8 px patches."""
    enc = OpenCVEncoder(patch=8)
    cal = small_calibration(enc, rng, k)
    terrain = TerrainMap(SMALL_MAP, VEH, n_clusters=k, device=device)
    return enc, cal, terrain, SemanticMap(cal, enc, device=device)


def test_projection_of_a_downward_camera_hits_hand_computed_cells(device, rng):
    enc, cal, terrain, sem = flat_frame_map(device, rng)
    assert terrain.origin == pytest.approx([-1.6, -1.6])
    feats = enc.encode(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    # camera 2 m above flat ground z = 0 at (0.2, 0.13), looking down: depth 2 m everywhere
    K = (50.0, 50.0, 31.5, 23.5)
    sem.update(terrain, feats, np.full((48, 64), 2.0, np.float32), down_camera(0.2, 0.13, 2.0), K)
    cells = sem.patch_cells.numpy().reshape(6, 8, 2)
    # patch (row 0, col 0): centre pixel (3.5, 3.5) -> camera ((3.5 - 31.5) / 50 * 2, (3.5 - 23.5) / 50 * 2, 2)
    # = (-1.12, -0.8, 2) -> world (0.2 - 1.12, 0.13 + 0.8, 0) = (-0.92, 0.93)
    # -> ix = floor((-0.92 + 1.6) / 0.1 + 0.5) = floor(7.3) = 7, iy = floor((0.93 + 1.6) / 0.1 + 0.5) = floor(25.8) = 25
    assert tuple(cells[0, 0]) == (7, 25)
    # patch (5, 7): centre (59.5, 43.5) -> camera (1.12, 0.8, 2) -> world (1.32, -0.67)
    # -> ix = floor(29.2 + 0.5) = 29, iy = floor(9.3 + 0.5) = 9
    assert tuple(cells[5, 7]) == (29, 9)
    # neighbouring patches are 8 px * 2 m / 50 px = 0.32 m apart: columns step +3.2 cells, rows -3.2
    assert tuple(cells[0, 1]) == (10, 25) and tuple(cells[1, 0]) == (7, 22)
    # one patch per cell: the cell holds that patch's xi and P(k | xi)
    xi = sem.xi.numpy()
    p = sem.patch_responsibilities.numpy()
    f_map = terrain.features.numpy()
    r_map = terrain.responsibilities.numpy()
    np.testing.assert_allclose(f_map[:, 25, 7], xi[0], atol=ATOL_FIXED)
    np.testing.assert_allclose(f_map[:, 9, 29], xi[47], atol=ATOL_FIXED)
    np.testing.assert_allclose(r_map[:, 25, 7], p[0], atol=ATOL_P)
    np.testing.assert_allclose(xi, cal.transform(feats), atol=ATOL_XI)
    # 48 patches, 48 distinct cells; the rest stay unknown (NaN) with uniform responsibilities
    touched = np.isfinite(f_map[0])
    assert touched.sum() == 48
    assert np.isnan(f_map[:, ~touched]).all() and np.all(r_map[:, ~touched] == 0.5)


def test_latest_frame_wins_and_layers_move_with_recentring(device, rng):
    enc, cal, terrain, sem = flat_frame_map(device, rng)
    K = (50.0, 50.0, 31.5, 23.5)
    depth = np.full((48, 64), 2.0, np.float32)
    f1 = enc.encode(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    sem.update(terrain, f1, depth, down_camera(0.2, 0.13, 2.0), K)
    first = terrain.features.numpy().copy()
    # second frame: no depth on the left half (columns 0-31, patch columns 0-3): only the right half lands
    f2 = enc.encode(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    depth2 = depth.copy()
    depth2[:, :32] = np.nan
    sem.update(terrain, f2, depth2, down_camera(0.2, 0.13, 2.0), K)
    cells = sem.patch_cells.numpy().reshape(6, 8, 2)
    assert (cells[:, :4] == -1).all() and (cells[:, 4:] >= 0).all()
    xi2 = sem.xi.numpy().reshape(6, 8, 3)
    now = terrain.features.numpy().copy()
    for r in range(6):
        for c in range(8):
            ix, iy = (int(v) for v in (cells[r, c] if c >= 4 else (-1, -1)))
            if c >= 4:
                np.testing.assert_allclose(now[:, iy, ix], xi2[r, c], atol=ATOL_FIXED)  # replaced
    # the accumulators are back to zero after each frame (else this frame's means would include the last)
    assert not sem._sums.numpy().any() and not sem._counts.numpy().any()
    untouched = ~np.isin(np.arange(32 * 32), [iy * 32 + ix for ix, iy in cells[:, 4:].reshape(-1, 2)]).reshape(32, 32)
    np.testing.assert_array_equal(now[:, untouched], first[:, untouched])  # kept (NaN stays NaN)
    # the xi layer moves with the map window (TerrainMap.recentre shifts every layer)
    # window centre x = -1.6 + 15.5 * 0.1 = -0.05; (0.45 - -0.05) / 0.1 = 5 cells along +x: ix -> ix - 5
    assert terrain.recentre((0.45, -0.05))
    assert terrain.origin == pytest.approx([-1.1, -1.6])
    np.testing.assert_array_equal(terrain.features.numpy()[:, :, :-5], now[:, :, 5:])
    assert np.isnan(terrain.features.numpy()[:, :, -5:]).all()  # scrolled in: unknown


def test_patches_sharing_a_cell_average(device, rng):
    enc, cal, terrain, sem = flat_frame_map(device, rng)
    feats = enc.encode(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    # 0.2 m above the ground with f = 50 px: patches 8 * 0.2 / 50 = 0.032 m apart, ~3 per cell side
    sem.update(terrain, feats, np.full((48, 64), 0.2, np.float32), down_camera(0.0, 0.0, 0.2), (50.0, 50.0, 31.5, 23.5))
    cells = sem.patch_cells.numpy()
    xi = sem.xi.numpy().astype(np.float64)
    f_map = terrain.features.numpy()
    keys = {tuple(c) for c in cells}
    assert len(keys) < len(cells)  # several patches per cell
    for ix, iy in keys:
        sel = (cells[:, 0] == ix) & (cells[:, 1] == iy)
        np.testing.assert_allclose(f_map[:, iy, ix], xi[sel].mean(axis=0), atol=ATOL_FIXED)
        np.testing.assert_allclose(terrain.responsibilities.numpy()[:, iy, ix],
                                   cal.predict_proba(f_map[:, iy, ix].astype(np.float64))[0], atol=ATOL_P)


def test_projection_matches_the_worlds_depth_points():
    # the world's own camera over flat ground: patches of 1 px sit on pixel centres, so each patch's
    # world point is the world's depth point of that pixel (same pose, intrinsics, ray convention)
    from ado_warp.courses import flat_course
    from ado_warp.terrain_classes import CONCRETE
    from ado_warp.world import World

    sim = SimConfig(depth_noise_base=0.0, depth_noise_quadratic=0.0)
    w = World(flat_course(CONCRETE, size=8.0), VEH, sim)
    w.reset((2.0, 4.0, 0.4))
    depth = w.depth_image()
    pts = w.depth_points().astype(np.float64)
    enc = OpenCVEncoder(patch=1)
    rng = np.random.default_rng(0)
    cal = SemanticCalibration.fit(enc.encode(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)), enc, n_clusters=2)
    terrain = TerrainMap(MapConfig(size=12.8, resolution=0.05), VEH, centre=(2.0, 4.0), n_clusters=2, device="cpu")
    sem = SemanticMap(cal, enc, device="cpu")
    feats = enc.encode(rng.integers(0, 256, depth.shape + (3,), dtype=np.uint8))
    sem.update(terrain, feats, depth, w.camera_pose(), w.camera_intrinsics())
    cells = sem.patch_cells.numpy()[np.isfinite(depth).ravel()]
    frac = (pts[:, :2] - terrain.origin) / terrain.resolution + 0.5
    ref = np.floor(frac).astype(int)
    clear = (np.abs(frac - np.round(frac)) > 1e-3).all(axis=1)  # skip points within 0.05 mm of a cell edge
    assert clear.mean() > 0.9
    np.testing.assert_array_equal(cells[clear], ref[clear])
    assert (sem.patch_cells.numpy()[~np.isfinite(depth).ravel()] == -1).all()  # sky pixels are skipped


def test_semantic_map_rejects_mismatches(rng):
    enc, cal, terrain, sem = flat_frame_map("cpu", rng)
    feats = enc.encode(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    depth = np.full((48, 64), 2.0, np.float32)
    T, K = down_camera(0.0, 0.0, 2.0), (50.0, 50.0, 31.5, 23.5)
    with pytest.raises(ValueError, match="n_clusters"):
        sem.update(TerrainMap(SMALL_MAP, VEH, n_clusters=3, device="cpu"), feats, depth, T, K)
    with pytest.raises(ValueError, match=r"features.shape = \(6, 8, 10\)"):
        sem.update(terrain, feats[..., :10], depth, T, K)
    with pytest.raises(ValueError, match=r"features.shape = \(6, 8, 11\): expected \(5, 8, 11\)"):
        sem.update(terrain, feats, depth[:40], T, K)
    with pytest.raises(ValueError, match="not a rotation"):
        sem.update(terrain, feats, depth, np.diag([1.0, 1.0, -1.0, 1.0]), K)
    with pytest.raises(ValueError, match="intrinsics"):
        sem.update(terrain, feats, depth, T, (0.0, 50.0, 31.5, 23.5))
    with pytest.raises(ValueError, match="encoder settings .* differ"):
        SemanticMap(cal, OpenCVEncoder(patch=4), device="cpu")


# ----------------------------------------------------------------------------------- calibration
def test_calibration_round_trip(tmp_path, rng):
    enc = OpenCVEncoder(patch=8)
    cal = small_calibration(enc, rng, k=3)
    path = cal.save(tmp_path / "cal.npz")
    with np.load(path, allow_pickle=False) as z:  # plain arrays only
        assert str(z["format"]) == FORMAT and int(z["version"]) == 1
    back = SemanticCalibration.load(path, encoder=enc)
    assert (back.encoder_name, back.encoder_settings) == ("opencv-lab-texture", {"edge_threshold": 2.0, "patch": 8})
    assert (back.n_features, back.n_clusters, back.n_samples) == (11, 3, 4 * 48)
    for name in SemanticCalibration.ARRAYS:
        np.testing.assert_array_equal(getattr(back, name), getattr(cal, name))
    # what fit() stores is what scikit-learn computes with the same seed
    feats = np.concatenate([enc.encode(np.random.default_rng(s).integers(0, 256, (48, 64, 3), dtype=np.uint8)) for s in range(3)])
    cal2 = SemanticCalibration.fit(feats, enc, n_clusters=2, seed=5)
    X = feats.reshape(-1, 11).astype(np.float64)
    pca = PCA(n_components=3, random_state=5).fit(X)
    gmm = GaussianMixture(2, covariance_type="full", random_state=5, n_init=3).fit(pca.transform(X))
    np.testing.assert_allclose(cal2.transform(X), pca.transform(X), atol=1e-9)
    np.testing.assert_allclose(cal2.predict_proba(cal2.transform(X)), gmm.predict_proba(pca.transform(X)), atol=1e-9)


def _arrays(cal: SemanticCalibration, tmp_path) -> dict:
    with np.load(cal.save(tmp_path / "good.npz"), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _not_pd(d):
    d["gmm_covariances"][1] = np.diag([1.0, 1.0, -0.5])


def _bad_factor(d):
    d["gmm_precisions_cholesky"][0] *= 2.0


def _nan_mean(d):
    d["gmm_means"][0, 1] = np.nan


BAD_FILES = {
    "missing field": (lambda d: d.pop("gmm_means"), "missing field 'gmm_means'"),
    "wrong shape": (lambda d: d.update(pca_components=d["pca_components"][:2]),
                    r"field 'pca_components' has shape \(2, 11\); expected \(3, 11\)"),
    "non-PD covariance": (_not_pd, r"field 'gmm_covariances'\[1\] is not positive definite"),
    "wrong format": (lambda d: d.update(format=np.array("something-else")), "field 'format' = 'something-else'"),
    "wrong version": (lambda d: d.update(version=np.array(7)), "field 'version' = 7: this reader knows version 1"),
    "non-finite": (_nan_mean, "field 'gmm_means' has 1 non-finite values"),
    "inconsistent factor": (_bad_factor, r"field 'gmm_precisions_cholesky'\[0\] is not the precision factor"),
    "weights": (lambda d: d.update(gmm_weights=d["gmm_weights"] * 0.5), "field 'gmm_weights'"),
    "settings not JSON": (lambda d: d.update(encoder_settings=np.array("{patch")), "field 'encoder_settings' is not JSON"),
    "text as number": (lambda d: d.update(encoder_name=np.array(3)), "field 'encoder_name' must be a text scalar"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_calibration_files_name_the_field(case, tmp_path, rng):
    change, message = BAD_FILES[case]
    d = _arrays(small_calibration(OpenCVEncoder(patch=8), rng, k=2), tmp_path)
    change(d)
    path = tmp_path / "bad.npz"
    np.savez(path, **d)
    with pytest.raises(CalibrationError, match="bad.npz: " + message):
        SemanticCalibration.load(path)


def test_calibration_file_with_pickled_objects_is_refused(tmp_path):
    path = tmp_path / "obj.npz"
    np.savez(path, format=np.array([{"a": 1}], dtype=object))
    with pytest.raises(CalibrationError, match="obj.npz: not a readable calibration"):
        SemanticCalibration.load(path)
    with pytest.raises(FileNotFoundError):
        SemanticCalibration.load(tmp_path / "absent.npz")


def test_calibration_encoder_mismatch(tmp_path, rng):
    enc = OpenCVEncoder(patch=8)
    path = small_calibration(enc, rng).save(tmp_path / "cal.npz")
    with pytest.raises(ValueError, match="differ from the encoder's"):
        SemanticCalibration.load(path, encoder=OpenCVEncoder(patch=8, edge_threshold=5.0))

    class Other(OpenCVEncoder):
        def __init__(self):
            super().__init__(patch=8)
            self.name = "other"

    with pytest.raises(ValueError, match="calibration is for encoder 'opencv-lab-texture', got encoder 'other'"):
        SemanticCalibration.load(path, encoder=Other())

    class Narrow(OpenCVEncoder):
        n_features = 7

    with pytest.raises(ValueError, match="n_features = 11; encoder 'opencv-lab-texture' gives 7"):
        SemanticCalibration.load(path, encoder=Narrow(patch=8))


def test_report_statistics():
    # hand-made assignment: class 0 -> clusters 0, 0, 1; class 1 -> 1, 1; class 2 -> 2
    truth = np.array([0, 0, 0, 1, 1, 2])
    clusters = np.array([0, 0, 1, 1, 1, 2])
    classes, table = confusion_table(truth, clusters)
    np.testing.assert_array_equal(classes, [0, 1, 2])
    np.testing.assert_array_equal(table, [[2, 1, 0], [0, 2, 0], [0, 0, 1]])
    # purity: majorities 2 (cluster 0) + 2 (cluster 1) + 1 (cluster 2) = 5 of 6
    assert cluster_purity(truth, clusters) == pytest.approx(5 / 6)
    rng = np.random.default_rng(3)
    xi = blobs(rng, 150, [(0.0, 0.0, 0.0), (6.0, 0.0, 0.0), (0.0, 6.0, 0.0)], 0.7)
    bic = bic_over_k(xi, range(1, 6))
    assert min(bic, key=bic.get) == 3  # three well-separated blobs
    pca = PCA(n_components=3).fit(np.c_[xi, 0.01 * rng.standard_normal((450, 2))])
    gmm = GaussianMixture(3, covariance_type="full", random_state=0).fit(pca.transform(np.c_[xi, np.zeros((450, 2))]))
    ratio = explained_variance_ratio(calibration_from_sklearn(pca, gmm, 450))
    np.testing.assert_allclose(ratio, pca.explained_variance_ratio_)
    assert ratio.sum() > 0.99  # the two noise columns hold almost nothing


# --------------------------------------------------------------------------------------- encoders
@pytest.mark.parametrize(
    "image, message",
    [
        (np.zeros((48, 64, 3), np.float32), "image.dtype = float32: expected uint8"),
        (np.zeros((48, 64), np.uint8), r"image.shape = \(48, 64\): expected \(H, W, 3\)"),
        (np.zeros((48, 64, 4), np.uint8), r"image.shape = \(48, 64, 4\)"),
        ([[[0, 0, 0]]], "image is a list"),
        (np.zeros((4, 64, 3), np.uint8), "smaller than one patch of 8 px"),
    ],
)
def test_encoder_rejects_bad_images(image, message):
    with pytest.raises(ValueError, match=message):
        OpenCVEncoder(patch=8).encode(image)


def test_encoder_rejects_nonfinite_features():
    class Broken(OpenCVEncoder):
        def _encode(self, image):
            f = super()._encode(image)
            f[1, 2, 3] = np.nan
            return f

    with pytest.raises(ValueError, match="1 non-finite features \\(first: patch row 1, column 2, feature 3 = nan\\)"):
        Broken(patch=8).encode(np.zeros((48, 64, 3), np.uint8))


def test_opencv_features_hand_computed():
    enc = OpenCVEncoder(patch=8)
    # a uniform grey 128: sRGB 128/255 = 0.50196 -> linear ((0.50196 + 0.055) / 1.055)^2.4 = 0.21586
    # -> L* = 116 * 0.21586^(1/3) - 16 = 53.59, a* = b* = 0; no texture at all
    f = enc.encode(np.full((16, 24, 3), 128, np.uint8))
    assert f.shape == (2, 3, 11) and f.dtype == np.float32
    np.testing.assert_allclose(f[..., 0], 53.59, atol=0.02)
    np.testing.assert_allclose(f[..., 1:], 0.0, atol=0.02)
    # a black / white pixel checkerboard (L* 0 and 100)
    board = (255 * ((np.arange(16)[:, None] + np.arange(24)[None]) % 2)).astype(np.uint8)
    f = enc.encode(np.repeat(board[..., None], 3, axis=2))
    np.testing.assert_allclose(f[..., 0], 50.0, atol=0.05)  # mean L*
    np.testing.assert_allclose(f[..., 3], 50.0, atol=0.05)  # std L*
    # Sobel: the neighbours either side are equal, so both derivatives vanish
    np.testing.assert_allclose(f[..., 6:8], 0.0, atol=1e-3)
    # 4-neighbour Laplacian: 4 * 0 - 4 * 100 = -400 on white, +400 on black -> std 400
    np.testing.assert_allclose(f[..., 8], 400.0, rtol=1e-4)
    # 3 x 3 box mean: 5 white + 4 black = 55.6 on white (|100 - 55.6|), 44.4 on black -> 400 / 9 = 44.44
    np.testing.assert_allclose(f[..., 9], 400.0 / 9.0, rtol=1e-4)
    np.testing.assert_allclose(f[..., 10], 100.0)  # every neighbour pair is an edge
    # patch centres: patch (r, c) at (8 c + 3.5, 8 r + 3.5); the 7-px bottom remainder is not a patch
    c = enc.patch_centres((23, 24))
    assert c.shape == (2, 3, 2)
    np.testing.assert_array_equal(c[1, 2], [19.5, 11.5])


def textures(rng, kind, n):
    """n 48 x 64 frames of uniform green grass or noisy brown soil."""
    if kind == "green":
        return [np.full((48, 64, 3), (60, 140, 50), np.uint8) for _ in range(n)]
    return [np.clip((120, 80, 40) + 30 * rng.standard_normal((48, 64, 3)), 0, 255).astype(np.uint8) for _ in range(n)]


def test_two_textures_give_two_pure_clusters(device, rng):
    enc = OpenCVEncoder(patch=8)
    train = np.concatenate([enc.encode(im) for kind in ("green", "brown") for im in textures(rng, kind, 3)])
    cal = SemanticCalibration.fit(train, enc, n_clusters=2, seed=0)
    terrain = TerrainMap(SMALL_MAP, VEH, n_clusters=2, device=device)
    sem = SemanticMap(cal, enc, device=device)
    truth, assigned = [], []
    K, depth = (50.0, 50.0, 31.5, 23.5), np.full((48, 64), 2.0, np.float32)
    for label, kind in enumerate(("green", "brown")):
        for im in textures(rng, kind, 2):  # new frames, not the training ones
            sem.update_image(terrain, im, depth, down_camera(0.0, 0.0, 2.0), K)
            p = sem.patch_responsibilities.numpy()
            truth += [label] * len(p)
            assigned += list(p.argmax(axis=1))
    assert cluster_purity(truth, assigned) == 1.0
    assert len(set(assigned)) == 2
    # a frame half green (left), half brown (right): the map's cells take the two clusters
    half = textures(rng, "brown", 1)[0]
    half[:, :32] = (60, 140, 50)
    sem.update_image(terrain, half, depth, down_camera(0.0, 0.0, 2.0), K)
    cells = sem.patch_cells.numpy().reshape(6, 8, 2)
    resp = terrain.responsibilities.numpy()
    green_k = int(np.argmax(resp[:, cells[0, 0, 1], cells[0, 0, 0]]))
    for r in range(6):
        for c in range(8):
            ix, iy = cells[r, c]
            k = int(np.argmax(resp[:, iy, ix]))
            assert (k == green_k) == (c < 4), (r, c)


# ----------------------------------------------------------------------------------- torch encoder
def _conv_module():
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    return torch, torch.nn.Sequential(torch.nn.Conv2d(3, 5, kernel_size=8, stride=8), torch.nn.Tanh())


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")  # TorchScript files are still what exporters write
@pytest.mark.parametrize("how", ["torchscript", "torch.save"])
def test_torch_encoder_loads_a_local_module(how, tmp_path, rng):
    torch, net = _conv_module()
    path = tmp_path / "enc.pt"
    if how == "torchscript":
        torch.jit.save(torch.jit.script(net), str(path))
    else:
        torch.save(net, path)
    enc = TorchEncoder(path, patch=8)
    assert enc.name == "torch:enc.pt" and enc.n_features is None
    img = rng.integers(0, 256, (50, 70, 3), dtype=np.uint8)  # 6 x 8 patches, remainder cut
    f = enc.encode(img)
    assert f.shape == (6, 8, 5) and f.dtype == np.float32 and enc.n_features == 5
    # reference: the same normalisation written out in NumPy, the module called directly
    x = (img[:48, :64].astype(np.float64) / 255.0 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])
    with torch.no_grad():
        ref = net(torch.tensor(x.transpose(2, 0, 1)[None], dtype=torch.float32))[0].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(f, ref, atol=1e-5)


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")
def test_torch_encoder_errors(tmp_path):
    torch, net = _conv_module()
    sd = tmp_path / "weights.pt"
    torch.save(net.state_dict(), sd)
    with pytest.raises(ValueError, match="weights.pt holds a (OrderedDict|dict), not a torch module"):
        TorchEncoder(sd, patch=8)
    with pytest.raises(FileNotFoundError):
        TorchEncoder(tmp_path / "none.pt", patch=8)
    path = tmp_path / "enc.pt"
    torch.save(net, path)
    with pytest.raises(ValueError, match=r"output shape = \(1, 5, 6, 8\): expected \(1, F, 12, 16\)"):
        TorchEncoder(path, patch=4).encode(np.zeros((48, 64, 3), np.uint8))
    with pytest.raises(ValueError, match="image.dtype = float64"):
        TorchEncoder(path, patch=8).encode(np.zeros((48, 64, 3)))


def test_runtime_path_imports_neither_torch_nor_sklearn():
    code = ("import sys, ado_warp.semantics, ado_warp.semantic_map, ado_warp.kernels.semantics\n"
            "print(sorted(m for m in ('torch', 'sklearn') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1].replace("'", '"')) == []
