"""Per-frame update of the terrain map's semantic layers (paper Sec. IV-B, V-A1) as Warp kernels.

:class:`SemanticMap` takes one frame's encoder features (:mod:`ado_warp.semantics`), reduces them
with the frame's :class:`~ado_warp.semantics.SemanticCalibration` to the visual context xi and the
mixture responsibilities ``P(k | xi)`` (:mod:`ado_warp.kernels.semantics`), and projects every patch
through its depth and the camera pose onto the :class:`~ado_warp.terrain.TerrainMap`'s ``features``
(xi) and ``responsibilities`` layers. Imports run downwards: this module imports
:mod:`ado_warp.semantics`, never the reverse. Neither torch nor scikit-learn is imported here.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from ado_warp.kernels import semantics as sk
from ado_warp.semantics import N_COMPONENTS, Encoder, SemanticCalibration
from ado_warp.terrain import N_FEATURES


class SemanticMap:
    """Per-frame update of a terrain map's semantic layers from encoder features and depth.

    :meth:`update` launches five kernels (:mod:`ado_warp.kernels.semantics`): PCA of the patch
    features to xi, the mixture responsibilities of every patch, the projection of each patch
    centre through its depth and the camera onto a map cell, the fusion into the map's
    ``features`` layer (latest frame wins: a cell that got patches this frame takes their mean xi)
    with its ``responsibilities`` recomputed there, and the clearing of the cells' accumulators.
    Every launch is one thread per patch (or per patch and component). Device buffers are allocated once per frame size
    and per map size and reused.

    Attributes:
        calibration: the PCA + mixture.
        encoder: the encoder the features come from (checked against the calibration).
        xi: the last frame's patch contexts, (gh gw, 3) float32 Warp array (row-major patches).
        patch_responsibilities: the last frame's P(k | xi) per patch, (gh gw, K) float32.
        patch_cells: map cell (ix, iy) each patch went to, (-1, -1) if skipped, (gh gw,) vec2i.
    """

    def __init__(self, calibration: SemanticCalibration, encoder: Encoder, *, device=None, max_depth: float = math.inf):
        """Args:
            calibration: fitted for ``encoder``.
            encoder: gives the patch size and centres.
            device: Warp device.
            max_depth: patches whose depth exceeds this [m] are not projected (far patches cover many
                cells with one coarse descriptor).
        """
        calibration.check_encoder(encoder)
        if not (max_depth > 0):
            raise ValueError(f"max_depth = {max_depth!r}: expected a depth > 0 m (inf for no limit)")
        self.calibration = calibration
        self.encoder = encoder
        self.max_depth = float(max_depth)
        self.device = wp.get_device(device)
        d = self.device
        c = calibration
        self._mean = wp.array(c.pca_mean, dtype=wp.float64, device=d)
        self._components = wp.array(c.pca_components, dtype=wp.float64, device=d)
        self._means = wp.array(c.gmm_means, dtype=wp.vec3d, device=d)
        self._prec_chol = wp.array(c.gmm_precisions_cholesky, dtype=wp.mat33d, device=d)
        self._log_const = wp.array(c.log_const(), dtype=wp.float64, device=d)
        self._camera = wp.zeros(1, dtype=sk.CameraModel, device=d)
        self._frame_shape: tuple[int, int] | None = None
        self._map_n: int | None = None
        self.xi = self.patch_responsibilities = self.patch_cells = None

    def _frame_buffers(self, shape: tuple[int, int]) -> None:
        if self._frame_shape == shape:
            return
        d = self.device
        gh, gw = self.encoder.grid_shape(shape)
        n = gh * gw
        self._features = wp.zeros((n, self.calibration.n_features), dtype=wp.float32, device=d)
        self._depth = wp.zeros(shape, dtype=wp.float32, device=d)
        self._centres = wp.array(self.encoder.patch_centres(shape).reshape(-1, 2), dtype=wp.vec2, device=d)
        self.xi = wp.zeros((n, N_COMPONENTS), dtype=wp.float32, device=d)
        self.patch_responsibilities = wp.zeros((n, self.calibration.n_clusters), dtype=wp.float32, device=d)
        self.patch_cells = wp.zeros(n, dtype=wp.vec2i, device=d)
        self._frame_shape = shape

    def _map_buffers(self, n: int) -> None:
        if self._map_n == n:
            return
        self._sums = wp.zeros((N_COMPONENTS, n, n), dtype=wp.int64, device=self.device)
        self._counts = wp.zeros((n, n), dtype=wp.int32, device=self.device)
        self._map_n = n

    def _check_terrain(self, terrain) -> None:
        k = self.calibration.n_clusters
        if terrain.responsibilities.shape[0] != k:
            raise ValueError(f"terrain map has {terrain.responsibilities.shape[0]} responsibility layers (n_clusters); "
                             f"the calibration has K = {k}: make the map with n_clusters={k}")
        if terrain.features.shape[0] != N_COMPONENTS or N_FEATURES != N_COMPONENTS:
            raise ValueError(f"terrain map has {terrain.features.shape[0]} xi layers; expected {N_COMPONENTS}")
        if terrain.device != self.device:
            raise ValueError(f"terrain map is on {terrain.device}, the semantic map on {self.device}")

    def _set_camera(self, pose, intrinsics) -> None:
        T = np.asarray(pose, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"pose must be a finite world-from-camera transform of shape (4, 4), got shape {T.shape}")
        R = T[:3, :3]
        ortho = np.abs(R.T @ R - np.eye(3)).max()
        if ortho > 1e-4 or np.linalg.det(R) < 0:
            raise ValueError(f"pose rotation is not a rotation (max |R^T R - I| = {ortho:.3g}, det = {np.linalg.det(R):.3g})")
        k = np.asarray(intrinsics, dtype=np.float64).ravel()
        if k.shape != (4,) or not np.isfinite(k).all() or k[0] <= 0 or k[1] <= 0:
            raise ValueError(f"intrinsics = {np.asarray(intrinsics).tolist()}: expected finite (fx, fy, cx, cy) [px], fx, fy > 0")
        cam = sk.CameraModel()
        cam.fx, cam.fy, cam.cx, cam.cy = (float(v) for v in k)
        cam.rotation = wp.mat33(*R.astype(np.float32).ravel())
        cam.position = wp.vec3(*T[:3, 3].astype(np.float32))
        self._camera.assign([cam])

    def update(self, terrain, features, depth, pose, intrinsics) -> None:
        """Fuse one frame's patch features into the map's xi and responsibility layers.

        Args:
            terrain: the :class:`~ado_warp.terrain.TerrainMap` (``n_clusters`` = K, same device).
            features: encoder features of the frame, shape (gh, gw, F); a patch with a non-finite
                feature is skipped (its xi and responsibilities are NaN).
            depth: depth image of the same frame along the optical axis [m], shape (H, W) with
                ``encoder.grid_shape((H, W)) == (gh, gw)``; non-finite or <= 0 is no return.
            pose: world-from-camera transform, (4, 4); camera x right, y down, z forward.
            intrinsics: (fx, fy, cx, cy) [px]; pixel (u, v) has its centre at (u, v).

        Raises:
            ValueError: shapes that do not fit together, a bad pose or intrinsics, a map with
                another K or on another device.
        """
        self._check_terrain(terrain)
        dep = np.asarray(depth, dtype=np.float32)
        if dep.ndim != 2:
            raise ValueError(f"depth.shape = {dep.shape}: expected (H, W)")
        feats = np.asarray(features, dtype=np.float32)
        grid = self.encoder.grid_shape(dep.shape)
        if feats.shape != (*grid, self.calibration.n_features):
            raise ValueError(f"features.shape = {feats.shape}: expected {(*grid, self.calibration.n_features)} for a "
                             f"{dep.shape[0]} x {dep.shape[1]} px depth image, {self.encoder.patch} px patches and "
                             f"F = {self.calibration.n_features}")
        self._set_camera(pose, intrinsics)
        self._frame_buffers(dep.shape)
        self._map_buffers(terrain.n)
        self._features.assign(feats.reshape(-1, feats.shape[-1]))
        self._depth.assign(dep)
        self.run_kernels(terrain)

    def update_image(self, terrain, image, depth, pose, intrinsics) -> np.ndarray:
        """Encode an RGB frame and :meth:`update` with it; returns the features (gh, gw, F)."""
        feats = self.encoder.encode(image)
        self.calibration.check_encoder(self.encoder)
        self.update(terrain, feats, depth, pose, intrinsics)
        return feats

    def run_kernels(self, terrain) -> None:
        """The five launches of one frame on the buffers :meth:`update` filled (no host sync, no allocation)."""
        d = self.device
        n_patch = self._features.shape[0]
        wp.launch(sk.pca_transform_kernel, dim=(n_patch, N_COMPONENTS), inputs=[self._mean, self._components, self._features],
                  outputs=[self.xi], device=d)  # fmt: skip
        mix = [self._means, self._prec_chol, self._log_const]
        wp.launch(sk.responsibilities_kernel, dim=n_patch, inputs=[*mix, self.xi], outputs=[self.patch_responsibilities], device=d)
        # the accumulators are all zero here: allocated so, and cleared after each frame where it wrote
        wp.launch(
            sk.project_patches_kernel, dim=n_patch,
            inputs=[self.max_depth, self._camera, terrain.meta, self._centres, self._depth, self.xi],
            outputs=[self._sums, self._counts, self.patch_cells], device=d,
        )  # fmt: skip
        wp.launch(sk.fuse_cells_kernel, dim=n_patch, inputs=[*mix, self.patch_cells, self._sums, self._counts],
                  outputs=[terrain.features, terrain.responsibilities], device=d)  # fmt: skip
        wp.launch(sk.clear_cells_kernel, dim=n_patch, inputs=[self.patch_cells], outputs=[self._sums, self._counts], device=d)
