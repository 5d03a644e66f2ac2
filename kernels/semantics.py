"""Visual-semantic kernels (paper Sec. IV-B, V-A1): PCA of patch features, mixture responsibilities,
projection of the patches onto the terrain map.

Three stages, one launch each per camera frame (the host side is :class:`ado_warp.semantic_map.SemanticMap`):

* :func:`pca_transform_kernel`: encoder features f (N, F) of the N image patches to the compact
  visual context ``xi = (f - mean) @ components.T`` (N, 3), as scikit-learn's ``PCA.transform``
  (no whitening). A patch with any non-finite feature gets a NaN row.
* :func:`responsibilities_kernel`: ``P(k | xi)`` (N, K) of a Gaussian mixture with full 3 x 3
  covariances, in the form scikit-learn's ``GaussianMixture`` uses: with the precision Cholesky
  factor U_k (``precisions_cholesky_[k]``, upper triangular, ``U_k U_k^T = Sigma_k^-1``)::

      log p_k(xi) = log w_k + sum_j log U_k[j, j] - 3/2 log(2 pi) - 1/2 |(xi - mu_k) @ U_k|^2
      P(k | xi)   = exp(log p_k(xi) - logsumexp_j log p_j(xi))

  The constant part ``log w_k + sum_j log U_k[j, j] - 3/2 log(2 pi)`` comes in precomputed per
  component (``log_const``). A non-finite xi gives a NaN row. The arithmetic is float64: a
  Mahalanobis term of a few hundred (a patch far from every cluster) would cost float32 its last
  four digits of a responsibility, and there are only K x 9 multiply-adds per patch.
* :func:`project_patches_kernel`, :func:`fuse_cells_kernel`, :func:`clear_cells_kernel`: each patch centre (u, v) [px]
  with the depth at it goes through the pinhole and the camera pose to a world point, then to the
  map cell :func:`ado_warp.kernels.terrain.cell_index` gives (the same rule as the depth points
  of the elevation layer). The cells sum the xi of their patches in fixed point (:data:`XI_FIXED`,
  int64, so the order of the atomic adds on CUDA cannot change the map) and count them; the fuse
  kernel writes, in every cell that got at least one patch this frame, the mean xi of those
  patches (**latest frame wins**: it replaces what the cell held, since the camera of a car
  driving towards ground sees it nearer, at a finer patch footprint, on every later frame) and
  recomputes the cell's responsibilities from that stored xi. Cells no patch reached keep theirs.
  All three run one thread per patch, never over the whole grid: the accumulators are all zero
  between frames (the clear kernel zeroes what the frame touched), so a frame costs O(patches)
  whatever the map size.

Camera conventions (:meth:`ado_warp.world.World.camera_pose`, ``camera_intrinsics``): camera axes x
right, y down, z forward (optical axis); pixel (u, v) has its centre at (u, v); depth is along the
optical axis, so the camera-frame point of pixel (u, v) at depth d is
``((u - cx) / fx d, (v - cy) / fy d, d)``.
"""

import warp as wp

from ado_warp.kernels.terrain import MapMeta, cell_index

wp.set_module_options({"enable_backward": False})

N_XI = wp.constant(3)
"""Channels of the visual context xi (3 PCA components)."""

XI_FIXED = wp.constant(1.0e-6)
"""Unit of the per-cell xi sums of :func:`project_patches_kernel` (fixed point, in xi units)."""

XI_LIMIT = wp.constant(1.0e6)
"""Patches with any |xi| above this are skipped by the projection (they would overflow the int64
fixed-point sums after ~9e6 patches in one cell; no calibrated xi comes near it)."""


@wp.struct
class CameraModel:
    """Pinhole camera and its pose for one frame.

    Attributes:
        fx: focal length along u [px].
        fy: focal length along v [px].
        cx: principal point u [px] (pixel u has its centre at u).
        cy: principal point v [px].
        rotation: world-from-camera rotation (columns: camera x right, y down, z forward in world).
        position: camera centre in the world [m].
    """

    fx: float
    fy: float
    cx: float
    cy: float
    rotation: wp.mat33
    position: wp.vec3


@wp.func
def component_log_density(xi: wp.vec3d, mean: wp.vec3d, prec_chol: wp.mat33d, log_const: wp.float64) -> wp.float64:
    """Weighted log density ``log w_k + log N(xi; mu_k, Sigma_k)`` of one mixture component.

    Args:
        xi: visual context.
        mean: component mean mu_k.
        prec_chol: precision Cholesky factor U_k (upper triangular, U_k U_k^T = Sigma_k^-1).
        log_const: ``log w_k + sum_j log U_k[j, j] - 3/2 log(2 pi)``.
    """
    y = wp.transpose(prec_chol) @ (xi - mean)  # the row vector (xi - mu) @ U
    return log_const - wp.float64(0.5) * wp.dot(y, y)


@wp.func
def mixture_log_normaliser(
    xi: wp.vec3d, means: wp.array(dtype=wp.vec3d), prec_chol: wp.array(dtype=wp.mat33d), log_const: wp.array(dtype=wp.float64)
) -> wp.float64:
    """``logsumexp_k log p_k(xi)`` over the K components (max-shifted, so no term overflows)."""
    n = means.shape[0]
    top = component_log_density(xi, means[0], prec_chol[0], log_const[0])
    for k in range(1, n):
        top = wp.max(top, component_log_density(xi, means[k], prec_chol[k], log_const[k]))
    s = wp.float64(0.0)
    for k in range(n):
        s += wp.exp(component_log_density(xi, means[k], prec_chol[k], log_const[k]) - top)
    return top + wp.log(s)


@wp.func
def xi_finite(xi: wp.vec3d) -> bool:
    return wp.isfinite(xi[0]) and wp.isfinite(xi[1]) and wp.isfinite(xi[2])


@wp.kernel
def pca_transform_kernel(
    # Params:
    mean: wp.array(dtype=wp.float64),
    components: wp.array2d(dtype=wp.float64),
    # In:
    features: wp.array2d(dtype=wp.float32),
    # Out:
    xi_out: wp.array2d(dtype=wp.float32),
):
    """xi_out[i, c] = sum_f (features[i, f] - mean[f]) components[c, f]; one thread per (patch, component).

    Shapes: mean (F,), components (3, F), features (N, F), xi_out (N, 3). Any non-finite feature of a
    patch makes its row NaN.
    """
    i, c = wp.tid()
    acc = wp.float64(0.0)
    for f in range(features.shape[1]):
        v = features[i, f]
        if not wp.isfinite(v):
            xi_out[i, c] = wp.nan
            return
        acc += (wp.float64(v) - mean[f]) * components[c, f]
    xi_out[i, c] = wp.float32(acc)


@wp.kernel
def responsibilities_kernel(
    # Params:
    means: wp.array(dtype=wp.vec3d),
    prec_chol: wp.array(dtype=wp.mat33d),
    log_const: wp.array(dtype=wp.float64),
    # In:
    xi: wp.array2d(dtype=wp.float32),
    # Out:
    resp_out: wp.array2d(dtype=wp.float32),
):
    """resp_out[i, k] = P(k | xi[i]) of the mixture (module docstring); one thread per patch.

    Shapes: means (K,), prec_chol (K,), log_const (K,), xi (N, 3), resp_out (N, K). A non-finite xi
    gives a NaN row.
    """
    i = wp.tid()
    x = wp.vec3d(wp.float64(xi[i, 0]), wp.float64(xi[i, 1]), wp.float64(xi[i, 2]))
    if not xi_finite(x):
        for k in range(means.shape[0]):
            resp_out[i, k] = wp.nan
        return
    lse = mixture_log_normaliser(x, means, prec_chol, log_const)
    for k in range(means.shape[0]):
        resp_out[i, k] = wp.float32(wp.exp(component_log_density(x, means[k], prec_chol[k], log_const[k]) - lse))


@wp.func
def depth_at(depth: wp.array2d(dtype=wp.float32), u: float, v: float, max_depth: float) -> float:
    """Mean of the valid depths (finite, in (0, max_depth]) of the pixels around (u, v): the one pixel
    at an integer centre, the 2 or 4 nearest at half-pixel centres (even patch sizes); NaN if none."""
    h = depth.shape[0]
    w = depth.shape[1]
    u0 = wp.clamp(int(wp.floor(u)), 0, w - 1)
    u1 = wp.clamp(int(wp.ceil(u)), 0, w - 1)
    v0 = wp.clamp(int(wp.floor(v)), 0, h - 1)
    v1 = wp.clamp(int(wp.ceil(v)), 0, h - 1)
    acc = float(0.0)
    n = int(0)
    for c in range(4):
        pu = wp.where(c % 2 == 0, u0, u1)
        pv = wp.where(c // 2 == 0, v0, v1)
        d = depth[pv, pu]
        if wp.isfinite(d) and d > 0.0 and d <= max_depth:
            acc += d
            n += 1
    if n == 0:
        return wp.nan
    return acc / float(n)


@wp.kernel
def project_patches_kernel(
    # Params:
    max_depth: float,
    # In:
    camera: wp.array(dtype=CameraModel),
    meta: wp.array(dtype=MapMeta),
    centres: wp.array(dtype=wp.vec2),
    depth: wp.array2d(dtype=wp.float32),
    xi: wp.array2d(dtype=wp.float32),
    # Out:
    sum_out: wp.array3d(dtype=wp.int64),
    count_out: wp.array2d(dtype=wp.int32),
    cell_out: wp.array(dtype=wp.vec2i),
):
    """Project each patch centre to its map cell and add its xi there; one thread per patch.

    Shapes: centres (N,) pixel (u, v) [px], depth (H, W) along the optical axis [m] (non-finite or
    <= 0 invalid), xi (N, 3), sum_out (3, ny, nx) in :data:`XI_FIXED` units, count_out (ny, nx),
    cell_out (N,) the (ix, iy) each patch went to, (-1, -1) for one skipped (no valid depth, off the
    map, or a non-finite or out-of-range xi).
    """
    i = wp.tid()
    cell_out[i] = wp.vec2i(-1, -1)
    x = wp.vec3d(wp.float64(xi[i, 0]), wp.float64(xi[i, 1]), wp.float64(xi[i, 2]))
    if not xi_finite(x):
        return
    lim = wp.float64(XI_LIMIT)
    if wp.abs(x[0]) > lim or wp.abs(x[1]) > lim or wp.abs(x[2]) > lim:
        return
    uv = centres[i]
    d = depth_at(depth, uv[0], uv[1], max_depth)
    if not wp.isfinite(d):
        return
    cam = camera[0]
    p_cam = wp.vec3((uv[0] - cam.cx) / cam.fx * d, (uv[1] - cam.cy) / cam.fy * d, d)
    p = cam.rotation @ p_cam + cam.position
    cell = cell_index(meta[0], p[0], p[1])
    if cell[0] < 0:
        return
    cell_out[i] = cell
    for c in range(N_XI):
        wp.atomic_add(sum_out, c, cell[1], cell[0], wp.int64(wp.round(x[c] / wp.float64(XI_FIXED))))
    wp.atomic_add(count_out, cell[1], cell[0], 1)


@wp.kernel
def fuse_cells_kernel(
    # Params:
    means: wp.array(dtype=wp.vec3d),
    prec_chol: wp.array(dtype=wp.mat33d),
    log_const: wp.array(dtype=wp.float64),
    # In:
    cells: wp.array(dtype=wp.vec2i),
    sums: wp.array3d(dtype=wp.int64),
    counts: wp.array2d(dtype=wp.int32),
    # Out:
    features_out: wp.array3d(dtype=wp.float32),
    responsibilities_out: wp.array3d(dtype=wp.float32),
):
    """Latest frame wins: the cell of each projected patch takes the mean xi of this frame's patches
    there and its P(k | xi); one thread per patch (cells no patch reached are not visited).

    Shapes: cells (N,) from :func:`project_patches_kernel`, sums (3, ny, nx), counts (ny, nx),
    features_out (3, ny, nx) (the map's xi layer), responsibilities_out (K, ny, nx). Patches that
    share a cell compute and write the same values from the same sums, so the order of their
    threads does not matter. The responsibilities are those of the stored (float32) xi, so the two
    layers agree with :func:`responsibilities_kernel` applied to the xi layer.
    """
    i = wp.tid()
    cell = cells[i]
    if cell[0] < 0:
        return
    iy = cell[1]
    ix = cell[0]
    n = counts[iy, ix]
    x = wp.vec3d()
    for c in range(N_XI):
        v = wp.float32(wp.float64(sums[c, iy, ix]) * wp.float64(XI_FIXED) / wp.float64(n))
        features_out[c, iy, ix] = v
        x[c] = wp.float64(v)
    lse = mixture_log_normaliser(x, means, prec_chol, log_const)
    for k in range(means.shape[0]):
        responsibilities_out[k, iy, ix] = wp.float32(wp.exp(component_log_density(x, means[k], prec_chol[k], log_const[k]) - lse))


@wp.kernel
def clear_cells_kernel(
    # In:
    cells: wp.array(dtype=wp.vec2i),
    # Out:
    sum_out: wp.array3d(dtype=wp.int64),
    count_out: wp.array2d(dtype=wp.int32),
):
    """Zero the sums and counts of the cells this frame's patches went to, so the next frame starts
    from all-zero accumulators without clearing the whole grid; one thread per patch."""
    i = wp.tid()
    cell = cells[i]
    if cell[0] < 0:
        return
    for c in range(N_XI):
        sum_out[c, cell[1], cell[0]] = wp.int64(0)
    count_out[cell[1], cell[0]] = 0
