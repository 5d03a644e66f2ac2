"""Offline calibration of the visual-semantic pipeline (paper Sec. IV-B, V-A1): ``ado-warp calibrate-semantics``.

The paper calibrates its PCA and Gaussian mixture offline "using a representative dataset of the
environment's visual textures". Here that data set is made in the simulated world:

1. **Collect.** On each course (procedural mixed courses by seed, :func:`ado_warp.courses.make_mixed_course`)
   the car is placed at seeded random drivable poses (:meth:`ado_warp.world.World.reset`) and one
   RGB-D frame is taken at each (:meth:`~ado_warp.world.World.rgbd_frame`). Views are balanced over
   the course's terrain classes: frame i aims the camera at a random cell of the i-th class (in
   turn) from 0.6-1.6 m away, so a small sand or rock patch is seen about as often as the grass
   around it (:func:`view_pose`). The world of course seed s has ``sim.seed = s``, so every course
   has its own realisation of the procedural textures and of the sensor noise.
2. **Label.** Each frame is encoded into patch features (:class:`~ado_warp.semantics.OpenCVEncoder`
   by default). The true class of a patch is the course label at the world point where its
   patch-centre ray meets the depth the camera measured there (:func:`patch_points`: the same depth
   rule as the runtime projection, :func:`ado_warp.kernels.semantics.depth_at`), looked up in the
   nearest course cell as the colour camera does. Patches whose centre ray hits nothing (sky, out of
   range) are dropped.
3. **Fit** :class:`~ado_warp.semantics.SemanticCalibration` (PCA to 3 components, full-covariance
   mixture of K components) on the calibration courses' patches. K is given, or ``"auto"``: the
   minimum of the BIC over a range of K on the calibration courses (never the held-out ones).
4. **Evaluate** on held-out courses (other seeds): purity of the arg-max cluster against the true
   class (:func:`~ado_warp.semantics.cluster_purity`), the confusion table (classes x clusters),
   the explained variance ratio and the BIC over K.
5. **Write** the calibration ``.npz``, ``report.json``, ``report.md``, a picture after the paper's
   Fig. 3 (:func:`plot_pipeline`) and the BIC-over-K plot (:func:`plot_bic`).

Everything is deterministic for a seed (course layouts, poses, world noise, the fits).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ado_warp.config import Config, replace_in
from ado_warp.course import Course
from ado_warp.plot import cluster_bgr
from ado_warp.terrain_classes import CLASSES, NUM_CLASSES

if TYPE_CHECKING:
    from ado_warp.semantics import Encoder, SemanticCalibration

# ado_warp.semantics and ado_warp.world (and with it Warp) are imported inside the functions that need
# them, so that the command line can read this module's defaults without loading Warp

__all__ = [
    "DEFAULT_COURSES",
    "DEFAULT_HOLDOUT",
    "DEFAULT_FRAMES",
    "DEFAULT_K_RANGE",
    "FrameSet",
    "CalibrationResult",
    "view_pose",
    "patch_points",
    "patch_labels",
    "collect_frames",
    "calibrate_semantics",
    "plot_pipeline",
    "plot_bic",
    "make_encoder",
]

DEFAULT_COURSES = (1, 2, 3, 4)
"""Seeds of the mixed courses the calibration is fitted on."""
DEFAULT_HOLDOUT = (0, 101)
"""Seeds of the held-out mixed courses it is evaluated on (0 is the layout of the default course)."""
DEFAULT_FRAMES = 60
"""RGB-D frames per course (calibration and held-out courses alike)."""
DEFAULT_K_RANGE = (2, 10)
"""Smallest and largest K of the BIC scan (inclusive)."""
VIEW_DISTANCE = (0.6, 1.6)
"""m, range of the distance from the car's body origin to the cell a frame aims at (the camera's
optical axis meets flat ground about 1 m ahead of the body origin at the default mount)."""
VIEW_YAW_JITTER = 0.35
"""rad, the car's yaw is the bearing to the aimed cell plus a uniform draw in +/- this."""
_POSE_TRIES = 200
_SEED_TAG = 0xCA1B  # mixed into the seed of the pose generator


# ---------------------------------------------------------------------------------------- poses
def view_pose(course: Course, rng: np.random.Generator, target_class: int | None,
              drivable: np.ndarray) -> tuple[float, float, float]:
    """A drivable car pose (x [m], y [m], yaw [rad]) whose camera looks towards a cell of ``target_class``.

    A cell of the class is drawn at random, then a distance in :data:`VIEW_DISTANCE` and a bearing;
    the car stands that far from the cell on the opposite side of the bearing, facing it (yaw
    jittered by :data:`VIEW_YAW_JITTER`), on a cell of ``drivable``. After ``_POSE_TRIES`` failed
    draws (or with ``target_class`` None or absent) the pose is a random drivable cell with a random
    yaw.

    Args:
        course: the course.
        rng: the generator (the only source of randomness).
        target_class: terrain class index to look at, or None.
        drivable: cells the car may stand on, shape (ny, nx), bool (:func:`ado_warp.routes.drivable_mask`).

    Raises:
        ValueError: the course has no drivable cell.
    """
    ny, nx = course.labels.shape
    ok_y, ok_x = np.nonzero(drivable)
    if ok_y.size == 0:
        raise ValueError(f"course {course.name!r} has no drivable cell to place the car on")
    res, (ox, oy) = course.resolution, course.origin
    if target_class is not None:
        ty, tx = np.nonzero(course.labels == int(target_class))
        for _ in range(_POSE_TRIES if ty.size else 0):
            j = int(rng.integers(ty.size))
            gx, gy = ox + tx[j] * res, oy + ty[j] * res
            d = rng.uniform(*VIEW_DISTANCE)
            a = rng.uniform(-math.pi, math.pi)
            x, y = gx - d * math.cos(a), gy - d * math.sin(a)
            if not course.contains(x, y):
                continue
            iy, ix = course.cell(x, y)
            if drivable[iy, ix]:
                return float(x), float(y), float(a + rng.uniform(-VIEW_YAW_JITTER, VIEW_YAW_JITTER))
    j = int(rng.integers(ok_y.size))
    return float(ox + ok_x[j] * res), float(oy + ok_y[j] * res), float(rng.uniform(-math.pi, math.pi))


# ---------------------------------------------------------------------------------------- labels
def patch_points(depth: np.ndarray, pose: np.ndarray, intrinsics, centres: np.ndarray, *,
                 max_depth: float = math.inf) -> np.ndarray:
    """World point where each patch-centre ray meets the measured depth, NaN where it hits nothing.

    The depth of a patch centre (u, v) is the mean of the valid depths (finite, in (0, max_depth])
    of the one pixel at an integer centre or the 2 or 4 nearest pixels at half-pixel centres (even
    patch sides), as in the runtime projection (``depth_at`` in :mod:`ado_warp.kernels.semantics`);
    the point is ``pose @ ((u - cx) / fx d, (v - cy) / fy d, d)``.

    Args:
        depth: depth along the optical axis [m], shape (H, W); inf or NaN: no return.
        pose: world-from-camera transform, shape (4, 4).
        intrinsics: (fx, fy, cx, cy) [px].
        centres: patch-centre pixels (u, v) [px], shape (gh, gw, 2) (:meth:`Encoder.patch_centres`).
        max_depth: depths beyond this [m] count as no return.

    Returns:
        World points [m], shape (gh, gw, 3), float64; NaN rows for patches without a valid depth.
    """
    dep = np.asarray(depth, dtype=np.float64)
    h, w = dep.shape
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    u, v = centres[..., 0].astype(np.float64), centres[..., 1].astype(np.float64)
    us = [np.clip(np.floor(u).astype(np.int64), 0, w - 1), np.clip(np.ceil(u).astype(np.int64), 0, w - 1)]
    vs = [np.clip(np.floor(v).astype(np.int64), 0, h - 1), np.clip(np.ceil(v).astype(np.int64), 0, h - 1)]
    acc = np.zeros(u.shape)
    n = np.zeros(u.shape)
    for pu in us:
        for pv in vs:
            d = dep[pv, pu]
            ok = np.isfinite(d) & (d > 0) & (d <= max_depth)
            acc += np.where(ok, d, 0.0)
            n += ok
    d = np.where(n > 0, acc / np.maximum(n, 1), np.nan)
    p_cam = np.stack([(u - cx) / fx * d, (v - cy) / fy * d, d], axis=-1)
    T = np.asarray(pose, dtype=np.float64)
    return p_cam @ T[:3, :3].T + T[:3, 3]


def patch_labels(course: Course, points: np.ndarray) -> np.ndarray:
    """Course label of the nearest cell to each world point, -1 where the point is NaN.

    Args:
        course: the course.
        points: world points [m], shape (..., 3) (:func:`patch_points`).

    Returns:
        Terrain class index per point, shape (...), int64.
    """
    pts = np.asarray(points, dtype=np.float64)
    ok = np.isfinite(pts).all(axis=-1)
    ny, nx = course.labels.shape
    x = np.where(ok, pts[..., 0], course.origin[0])
    y = np.where(ok, pts[..., 1], course.origin[1])
    ix = np.clip(np.rint((x - course.origin[0]) / course.resolution).astype(np.int64), 0, nx - 1)
    iy = np.clip(np.rint((y - course.origin[1]) / course.resolution).astype(np.int64), 0, ny - 1)
    return np.where(ok, course.labels[iy, ix].astype(np.int64), -1)


# ---------------------------------------------------------------------------------------- frames
@dataclass
class FrameSet:
    """Patches of the frames of a set of courses (only patches whose centre ray hit the ground).

    Attributes:
        features: encoder features of the kept patches, shape (N, F), float64.
        labels: true terrain class of each, shape (N,), int64.
        points: world point of each patch centre [m], shape (N, 3).
        frame: index of the frame each patch came from, shape (N,), int64 (into ``frames``).
        frames: per frame: course name, course seed, pose (x, y, yaw), patches kept.
        courses: the courses by name.
        images: the RGB frames (H, W, 3) uint8, kept only when collected with ``keep_images``.
        grids: per frame, the flat patch index (row-major over the patch grid) of each kept patch, shape (n_i,).
        grid_shape: patch grid (gh, gw) of every frame.
        hit_share: share of each kept patch's pixels whose ray hit the ground (1: no sky in it), shape (N,).
    """

    features: np.ndarray
    labels: np.ndarray
    points: np.ndarray
    frame: np.ndarray
    frames: list[dict]
    courses: dict[str, Course]
    images: list[np.ndarray] = field(default_factory=list)
    grids: list[np.ndarray] = field(default_factory=list)
    grid_shape: tuple[int, int] = (0, 0)
    hit_share: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def class_counts(self) -> dict[str, int]:
        """Kept patches per terrain class name (classes without patches left out)."""
        c = np.bincount(self.labels, minlength=NUM_CLASSES)
        return {CLASSES[k].name: int(c[k]) for k in range(NUM_CLASSES) if c[k]}


def _world(course: Course, cfg: Config, seed: int):
    from ado_warp.world import World

    return World(course, cfg.vehicle, replace_in(cfg, "sim", seed=int(seed)).sim)


def collect_frames(seeds, encoder: Encoder, *, frames: int, cfg: Config | None = None, seed: int = 0,
                   keep_images: bool = False, progress: bool = True, desc: str = "frames",
                   min_hit_share: float = 1.0) -> FrameSet:
    """RGB-D frames at seeded random drivable poses on mixed courses, encoded and labelled per patch.

    Args:
        seeds: mixed-course seeds (:func:`ado_warp.courses.make_mixed_course`), whose world has
            ``sim.seed`` = the course seed (texture and noise realisation), or
            :class:`~ado_warp.course.Course` objects, whose world has ``cfg.sim.seed``; names must differ.
        encoder: the image encoder.
        frames: frames per course, >= 1.
        cfg: settings (camera, noise, textures: ``cfg.sim``; the car: ``cfg.vehicle``); default the built-in ones.
        seed: seed of the pose generator (with each course seed).
        keep_images: keep the RGB frames (for the pictures).
        progress: show a tqdm bar over the frames.
        desc: the bar's label.
        min_hit_share: keep only patches at least this share of whose pixels hit the ground (1.0:
            no patch with sky in it); the centre ray must hit in any case.

    Raises:
        ValueError: ``frames`` < 1, no seeds, or no patch of any frame hit the ground.
    """
    from tqdm import tqdm

    from ado_warp.courses import make_mixed_course
    from ado_warp.routes import drivable_mask

    cfg = cfg if cfg is not None else Config()
    items = [(s, int(cfg.sim.seed)) if isinstance(s, Course) else (int(s), int(s)) for s in seeds]
    if not items:
        raise ValueError("no course seeds given")
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ValueError(f"frames = {frames!r}: expected an integer >= 1 (frames per course)")
    feats, labels, points, frame_of, info, images, grids, shares = [], [], [], [], [], [], [], []
    courses: dict[str, Course] = {}
    grid_shape = (0, 0)
    bar = tqdm(total=len(items) * frames, desc=desc, unit="frame", disable=not progress, dynamic_ncols=True)
    try:
        for spec, s in items:
            course = spec if isinstance(spec, Course) else make_mixed_course(spec)
            if course.name in courses:
                raise ValueError(f"course {course.name!r} given twice")
            courses[course.name] = course
            world = _world(course, cfg, s)
            drivable = drivable_mask(course)
            present = [k for k in range(NUM_CLASSES) if (course.labels == k).any()]
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), s, _SEED_TAG]))
            centres = None
            for i in range(frames):
                pose = view_pose(course, rng, present[i % len(present)], drivable)
                world.reset(pose)
                rgb, depth, T = world.rgbd_frame()
                f = encoder.encode(rgb)
                if centres is None:
                    centres = encoder.patch_centres(rgb.shape)
                    grid_shape = f.shape[:2]
                pts = patch_points(depth, T, world.camera_intrinsics(), centres).reshape(-1, 3)
                lab = patch_labels(course, pts)
                gh, gw, p = f.shape[0], f.shape[1], encoder.patch
                hit = np.isfinite(depth[: gh * p, : gw * p]).reshape(gh, p, gw, p).mean(axis=(1, 3)).ravel()
                keep = np.flatnonzero((lab >= 0) & (hit >= min_hit_share))
                shares.append(hit[keep])
                n_frame = len(info)
                feats.append(f.reshape(-1, f.shape[-1])[keep].astype(np.float64))
                labels.append(lab[keep])
                points.append(pts[keep])
                frame_of.append(np.full(keep.size, n_frame, np.int64))
                grids.append(keep)
                info.append({"course": course.name, "seed": s, "pose": [round(v, 4) for v in pose], "patches": int(keep.size)})
                if keep_images:
                    images.append(rgb)
                bar.update(1)
    finally:
        bar.close()
    fs = FrameSet(np.concatenate(feats), np.concatenate(labels), np.concatenate(points), np.concatenate(frame_of), info,
                  courses, images, grids, tuple(grid_shape), np.concatenate(shares))  # fmt: skip
    if fs.labels.size == 0:
        raise ValueError(f"no patch of the {len(info)} frames hit the ground: nothing to calibrate on")
    return fs


# ---------------------------------------------------------------------------------------- encoders
def make_encoder(spec: str = "opencv", *, patch: int = 8) -> Encoder:
    """The encoder named on the command line: ``"opencv"`` or a torch module file (``.pt``).

    Raises:
        ValueError: a bad patch size or module file.
        FileNotFoundError: no such module file.
    """
    from ado_warp.semantics import OpenCVEncoder, TorchEncoder

    if spec == "opencv":
        return OpenCVEncoder(patch=patch)

    return TorchEncoder(spec, patch=patch)


# ---------------------------------------------------------------------------------------- calibration
@dataclass
class CalibrationResult:
    """What :func:`calibrate_semantics` made.

    Attributes:
        calibration: the fitted PCA + mixture.
        report: the numbers of ``report.json``.
        files: written files by role (calibration, report_json, report_md, figure, bic_plot).
        calib: the calibration courses' patches.
        holdout: the held-out courses' patches.
    """

    calibration: SemanticCalibration
    report: dict
    files: dict[str, Path]
    calib: FrameSet
    holdout: FrameSet


def _cluster_of(calibration: SemanticCalibration, features: np.ndarray) -> np.ndarray:
    return calibration.predict_proba(calibration.transform(features)).argmax(axis=1)


def _confusion_dict(labels: np.ndarray, clusters: np.ndarray, k: int) -> dict:
    from ado_warp.semantics import confusion_table

    classes, table = confusion_table(labels, clusters, n_clusters=k)
    return {"classes": [CLASSES[int(c)].name for c in classes], "clusters": list(range(k)), "counts": table.tolist()}


def calibrate_semantics(out_dir, *, courses=DEFAULT_COURSES, holdout=DEFAULT_HOLDOUT, frames: int = DEFAULT_FRAMES,
                        clusters: int | str = "auto", k_range: tuple[int, int] = DEFAULT_K_RANGE,
                        encoder: Encoder | None = None, cfg: Config | None = None, seed: int = 0,
                        min_hit_share: float = 1.0, progress: bool = True, command: str = "") -> CalibrationResult:
    """Collect, fit, evaluate and write a semantic calibration (module docstring, steps 1-5).

    Args:
        out_dir: output folder (created).
        courses: calibration mixed-course seeds.
        holdout: held-out mixed-course seeds, none of them in ``courses``.
        frames: frames per course.
        clusters: K, or "auto" for the BIC minimum over ``k_range`` on the calibration courses.
        k_range: (smallest, largest) K of the BIC scan, 1 <= smallest <= largest.
        encoder: image encoder (default :class:`OpenCVEncoder` with 8 px patches).
        cfg: settings (``cfg.sim``: camera, noise, ``texture_root``).
        seed: seed of the poses and the fits.
        min_hit_share: keep patches at least this share of whose pixels hit the ground (default 1.0:
            a patch with sky in it is dropped, its colour statistics are partly the sky's).
        progress: tqdm bars over the frames.
        command: the command line, recorded in the report.

    Returns:
        The calibration, the report and the written files.

    Raises:
        ValueError: overlapping or empty seed lists, a bad K or K range, too few patches.
    """
    from ado_warp.semantics import OpenCVEncoder, SemanticCalibration, bic_over_k, cluster_purity, explained_variance_ratio

    t0 = time.perf_counter()
    cfg = cfg if cfg is not None else Config()
    encoder = encoder if encoder is not None else OpenCVEncoder()
    courses, holdout = [int(s) for s in courses], [int(s) for s in holdout]
    if not courses:
        raise ValueError("courses: no calibration course seeds")
    if not holdout:
        raise ValueError("holdout: no held-out course seeds")
    both = sorted(set(courses) & set(holdout))
    if both:
        raise ValueError(f"holdout seeds {both} are also calibration courses: held-out courses must be others")
    lo, hi = (int(v) for v in k_range)
    if not 1 <= lo <= hi:
        raise ValueError(f"k_range = {tuple(k_range)!r}: expected 1 <= smallest <= largest")
    if clusters != "auto" and (isinstance(clusters, bool) or not isinstance(clusters, (int, np.integer)) or clusters < 1):
        raise ValueError(f"clusters = {clusters!r}: expected an integer >= 1 or 'auto'")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    if not (math.isfinite(min_hit_share) and 0.0 <= min_hit_share <= 1.0):
        raise ValueError(f"min_hit_share = {min_hit_share!r}: expected a share in [0, 1]")
    kw = {"encoder": encoder, "frames": frames, "cfg": cfg, "seed": seed, "progress": progress, "min_hit_share": min_hit_share}
    calib = collect_frames(courses, desc="calibration frames", **kw)
    held = collect_frames(holdout, keep_images=True, desc="held-out frames", **kw)
    t_collect = time.perf_counter() - t0

    # PCA first (K-independent), the BIC scan on the calibration courses' xi, then the mixture
    pca_only = SemanticCalibration.fit(calib.features, encoder, n_clusters=1, seed=seed)
    xi_calib = pca_only.transform(calib.features)
    ks = list(range(lo, hi + 1))
    bic = bic_over_k(xi_calib, ks, seed=seed)
    k_bic = min(bic, key=bic.get)
    k = k_bic if clusters == "auto" else int(clusters)
    calibration = SemanticCalibration.fit(calib.features, encoder, n_clusters=k, seed=seed)
    # the held-out BIC is reported, never used to choose anything
    bic_held = bic_over_k(calibration.transform(held.features), ks, seed=seed)

    cl_calib = _cluster_of(calibration, calib.features)
    cl_held = _cluster_of(calibration, held.features)
    purity_held = cluster_purity(held.labels, cl_held)
    purity_calib = cluster_purity(calib.labels, cl_calib)
    evr = explained_variance_ratio(calibration)
    wall = time.perf_counter() - t0

    files = {"calibration": out / "semantics.npz", "report_json": out / "report.json", "report_md": out / "report.md",
             "figure": out / "pipeline.png", "bic_plot": out / "bic.png"}
    calibration.save(files["calibration"])
    texture_root = cfg.sim.texture_root
    report = {
        "command": command,
        "encoder": {"name": encoder.name, "settings": encoder.settings(), "n_features": calibration.n_features},
        "camera": {"width": cfg.sim.camera_width, "height": cfg.sim.camera_height, "fov_deg": cfg.sim.camera_fov,
                   "grid": list(calib.grid_shape)},
        "textures": Path(texture_root).name if texture_root else "procedural",
        "seed": int(seed),
        "calibration_courses": courses,
        "holdout_courses": holdout,
        "frames_per_course": int(frames),
        "min_hit_share": float(min_hit_share),
        "patches": {"calibration": int(calib.labels.size), "holdout": int(held.labels.size)},
        "class_patches": {"calibration": calib.class_counts(), "holdout": held.class_counts()},
        "n_clusters": int(k),
        "clusters_chosen_by": "bic" if clusters == "auto" else "given",
        "explained_variance_ratio": [round(float(v), 6) for v in evr],
        "explained_variance_total": round(float(evr.sum()), 6),
        "bic_calibration": {str(kk): round(v, 2) for kk, v in bic.items()},
        "bic_min_k": int(k_bic),
        "bic_min_at_range_end": bool(k_bic == hi and lo < hi),
        "bic_holdout": {str(kk): round(v, 2) for kk, v in bic_held.items()},
        "purity_holdout": round(purity_held, 6),
        "purity_calibration": round(purity_calib, 6),
        "confusion_holdout": _confusion_dict(held.labels, cl_held, k),
        "confusion_calibration": _confusion_dict(calib.labels, cl_calib, k),
        "wall_time_s": round(wall, 2),
        "collect_time_s": round(t_collect, 2),
        "files": {r: p.name for r, p in files.items()},
    }
    frame = _figure_frame(held)
    report["figure_frame"] = held.frames[frame]
    plot_pipeline(files["figure"], calibration, encoder, held, frame, xi_ref=xi_calib)
    plot_bic(files["bic_plot"], bic, bic_held, k_bic, k)
    files["report_json"].write_text(json.dumps(report, indent=2) + "\n")
    files["report_md"].write_text(_markdown(report))
    return CalibrationResult(calibration, report, files, calib, held)


def _markdown(r: dict) -> str:
    lines = [
        "# Semantic calibration",
        "",
        f"`{r['command']}`" if r["command"] else "",
        "",
        f"- encoder: {r['encoder']['name']} {r['encoder']['settings']} (F = {r['encoder']['n_features']}), "
        f"camera {r['camera']['width']} x {r['camera']['height']} px "
        f"({r['camera']['grid'][0]} x {r['camera']['grid'][1]} patches)",
        f"- textures: {r['textures']}",
        f"- calibration courses (mixed, seeds): {r['calibration_courses']}; held out: {r['holdout_courses']}; "
        f"{r['frames_per_course']} frames per course, seed {r['seed']}",
        f"- patches: {r['patches']['calibration']} calibration, {r['patches']['holdout']} held out",
        f"- K = {r['n_clusters']} ({'BIC minimum on the calibration courses' if r['clusters_chosen_by'] == 'bic' else 'given'}; "
        f"BIC minimum at K = {r['bic_min_k']}"
        + (", the end of the range scanned: the BIC has no minimum inside it)" if r["bic_min_at_range_end"] else ")"),
        f"- explained variance ratio of the 3 PCA axes: {', '.join(f'{v:.3f}' for v in r['explained_variance_ratio'])} "
        f"(total {r['explained_variance_total']:.3f})",
        f"- **held-out purity {r['purity_holdout']:.3f}** (calibration courses: {r['purity_calibration']:.3f})",
        f"- wall time {r['wall_time_s']:.1f} s ({r['collect_time_s']:.1f} s collecting frames)",
        "",
        "## Held-out confusion (true class x cluster, patches)",
        "",
    ]
    conf = r["confusion_holdout"]
    lines.append("| class | " + " | ".join(f"k{c}" for c in conf["clusters"]) + " |")
    lines.append("|---|" + "---:|" * len(conf["clusters"]))
    for name, row in zip(conf["classes"], conf["counts"]):
        lines.append(f"| {name} | " + " | ".join(str(v) for v in row) + " |")
    lines += ["", "## BIC over K (lower is better)", "", "| K | calibration | held out |", "|---:|---:|---:|"]
    for kk, v in r["bic_calibration"].items():
        lines.append(f"| {kk} | {v:.1f} | {r['bic_holdout'][kk]:.1f} |")
    lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------- pictures
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_AA = cv2.LINE_AA
PANEL_SCALE = 4
"""Image panels of the pipeline picture are the camera frame scaled by this (nearest neighbour)."""
def _figure_frame(fs: FrameSet) -> int:
    """The held-out frame shown in the picture: the most true classes among its patches, then the most patches."""
    best, key = 0, (-1, -1)
    for i in range(len(fs.frames)):
        lab = fs.labels[fs.frame == i]
        kk = (len(np.unique(lab)), lab.size)
        if kk > key:
            best, key = i, kk
    return best


def _grid_image(values_bgr: np.ndarray, keep: np.ndarray, grid: tuple[int, int], patch: int, shape) -> np.ndarray:
    """A (H, W, 3) picture with each kept patch filled with its colour, the others dark grey."""
    gh, gw = grid
    img = np.full((gh * gw, 3), 60, np.uint8)
    img[keep] = values_bgr
    img = img.reshape(gh, gw, 3).repeat(patch, 0).repeat(patch, 1)
    out = np.full((shape[0], shape[1], 3), 60, np.uint8)
    out[: img.shape[0], : img.shape[1]] = img
    return out


def _panel(img_bgr: np.ndarray, title: str) -> np.ndarray:
    big = cv2.resize(img_bgr, None, fx=PANEL_SCALE, fy=PANEL_SCALE, interpolation=cv2.INTER_NEAREST)
    band = np.full((26, big.shape[1], 3), 255, np.uint8)
    cv2.putText(band, title, (6, 18), _FONT, 0.5, (0, 0, 0), 1, _AA)
    return np.concatenate([band, big], axis=0)


def _map_panel(course: Course, fs: FrameSet, cluster_of_patch: np.ndarray, frame: int, size_px: int) -> np.ndarray:
    """Top-down view of the frame's course: true classes dimmed, every held-out patch of it as a cluster dot."""
    ny, nx = course.labels.shape
    lut = np.array([c.color_bgr for c in CLASSES], np.uint8)
    bg = lut[course.labels[::-1]]  # y up
    bg = (0.45 * bg + 0.55 * 255).astype(np.uint8)
    s = size_px / max(nx, ny)
    img = cv2.resize(bg, (int(round(nx * s)), int(round(ny * s))), interpolation=cv2.INTER_NEAREST)
    x0, _, y0, y1 = course.extent
    on = np.array([fs.frames[i]["course"] == course.name for i in range(len(fs.frames))])
    sel = np.flatnonzero(on[fs.frame])
    px = ((fs.points[sel, 0] - x0) / course.resolution + 0.5) * s
    py = ((y1 - fs.points[sel, 1]) / course.resolution + 0.5) * s
    for u, v, k in zip(px, py, cluster_of_patch[sel]):
        cv2.circle(img, (int(u), int(v)), 2, cluster_bgr(k), -1, _AA)
    x, y, yaw = fs.frames[frame]["pose"]
    c = (int(((x - x0) / course.resolution + 0.5) * s), int(((y1 - y) / course.resolution + 0.5) * s))
    tip = (int(c[0] + 18 * math.cos(yaw)), int(c[1] - 18 * math.sin(yaw)))
    cv2.circle(img, c, 6, (0, 0, 0), -1, _AA)
    cv2.arrowedLine(img, c, tip, (0, 0, 0), 2, _AA, tipLength=0.35)
    return img


def plot_pipeline(out_png, calibration: SemanticCalibration, encoder: Encoder, fs: FrameSet, frame: int, *,
                  xi_ref: np.ndarray | None = None) -> Path:
    """The pipeline on one frame, after the paper's Fig. 3, as a PNG.

    Top row (the frame scaled by :data:`PANEL_SCALE`): the RGB image; the true class per patch
    (class colours); the PCA false colour of xi per patch (each component scaled to 0-255 over the
    1st-99th percentile of ``xi_ref``, the calibration patches, as R, G, B); the arg-max cluster per
    patch. Below: a map view of the frame's course (true classes dimmed) with every patch of
    ``fs`` on that course projected onto the ground as a dot in its cluster's colour, the car of
    the frame as a black arrow; and a legend of classes and clusters. Patches without a ground hit
    are dark grey.

    Args:
        out_png: output ``.png``.
        calibration: the fitted calibration.
        encoder: its encoder (patch size).
        fs: a frame set collected with ``keep_images``.
        frame: index of the frame into ``fs.frames``.
        xi_ref: xi rows setting the false-colour scale (default: those of ``fs``).

    Raises:
        ValueError: ``fs`` has no images or ``frame`` is out of range.
    """
    if not fs.images:
        raise ValueError("plot_pipeline needs a frame set collected with keep_images=True")
    if not 0 <= frame < len(fs.images):
        raise ValueError(f"frame = {frame}: the frame set has {len(fs.images)} frames")
    rgb = fs.images[frame]
    sel = fs.frame == frame
    keep = fs.grids[frame]
    feats = fs.features[sel]
    xi = calibration.transform(feats)
    ref = xi_ref if xi_ref is not None else calibration.transform(fs.features)
    lo, hi = np.percentile(ref, 1, axis=0), np.percentile(ref, 99, axis=0)
    fc = np.clip((xi - lo) / np.maximum(hi - lo, 1e-12), 0, 1)
    fc_bgr = np.rint(255 * fc[:, ::-1]).astype(np.uint8)  # xi0 -> R, xi1 -> G, xi2 -> B
    cl_all = _cluster_of(calibration, fs.features)
    cl = cl_all[sel]
    lut = np.array([c.color_bgr for c in CLASSES], np.uint8)
    p, grid, shape = encoder.patch, fs.grid_shape, rgb.shape
    truth = _grid_image(lut[fs.labels[sel]], keep, grid, p, shape)
    false = _grid_image(fc_bgr, keep, grid, p, shape)
    clus = _grid_image(np.array([cluster_bgr(k) for k in cl], np.uint8).reshape(-1, 3), keep, grid, p, shape)
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    top = np.concatenate([_panel(bgr, "RGB"), _panel(truth, "true class per patch"), _panel(false, "PCA xi (false colour)"),
                          _panel(clus, f"cluster (K = {calibration.n_clusters})")], axis=1)
    info = fs.frames[frame]
    course = fs.courses[info["course"]]
    mp = _map_panel(course, fs, cl_all, frame, size_px=360)
    band = np.full((26, mp.shape[1], 3), 255, np.uint8)
    cv2.putText(band, f"map view: {course.name}, all held-out patches", (6, 18), _FONT, 0.5, (0, 0, 0), 1, _AA)
    mp = np.concatenate([band, mp], axis=0)
    legend = np.full((mp.shape[0], top.shape[1] - mp.shape[1], 3), 255, np.uint8)
    y = 40
    cv2.putText(legend, "true classes", (20, y - 14), _FONT, 0.5, (0, 0, 0), 1, _AA)
    for c in CLASSES:
        cv2.rectangle(legend, (20, y), (38, y + 14), c.color_bgr, -1)
        cv2.putText(legend, c.name, (46, y + 12), _FONT, 0.45, (0, 0, 0), 1, _AA)
        y += 22
    y = 40
    cv2.putText(legend, "clusters", (220, y - 14), _FONT, 0.5, (0, 0, 0), 1, _AA)
    for k in range(calibration.n_clusters):
        cv2.rectangle(legend, (220, y), (238, y + 14), cluster_bgr(k), -1)
        cv2.putText(legend, f"k{k}", (246, y + 12), _FONT, 0.45, (0, 0, 0), 1, _AA)
        y += 22
    pose = ", ".join(f"{v:.2f}" for v in info["pose"])
    cv2.putText(legend, f"frame: {info['course']} at (x, y, yaw) = ({pose})", (20, mp.shape[0] - 40), _FONT, 0.45,
                (0, 0, 0), 1, _AA)
    cv2.putText(legend, "dark grey: no ground hit (dropped)", (20, mp.shape[0] - 18), _FONT, 0.45, (0, 0, 0), 1, _AA)
    if legend.shape[1] > 0:
        bottom = np.concatenate([mp, legend], axis=1)
    else:
        bottom = mp[:, : top.shape[1]]
    img = np.concatenate([top, bottom], axis=0)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), img):
        raise ValueError(f"could not write {out}")
    return out


def plot_bic(out_png, bic: dict[int, float], bic_holdout: dict[int, float] | None, k_min: int, k_used: int) -> Path:
    """BIC over K as a PNG: calibration courses (blue, minimum ringed), held-out courses (orange, dashed look),
    the K used marked by a vertical line. Each curve is drawn on its own scale (min to max of that curve)."""
    w, h, m = 640, 400, 60
    img = np.full((h, w, 3), 255, np.uint8)
    ks = sorted(bic)
    x_of = (lambda k: m + (k - ks[0]) / max(ks[-1] - ks[0], 1) * (w - 2 * m))  # noqa: E731
    cv2.rectangle(img, (m, m // 2), (w - m, h - m), (0, 0, 0), 1)
    x = int(x_of(k_used))
    cv2.line(img, (x, m // 2), (x, h - m), (160, 160, 160), 1)
    for curve, colour, label, row in ((bic, (200, 90, 0), "calibration", 0), (bic_holdout, (0, 140, 255), "held out", 1)):
        if not curve:
            continue
        v = np.array([curve[k] for k in ks])
        lo, hi = float(v.min()), float(v.max())
        y_of = (lambda b, lo=lo, hi=hi: (h - m) - (b - lo) / max(hi - lo, 1e-12) * (h - 1.5 * m))  # noqa: E731
        pts = np.array([[x_of(k), y_of(b)] for k, b in zip(ks, v)], np.int32)
        cv2.polylines(img, [pts], False, colour, 2, _AA)
        for p in pts:
            cv2.circle(img, tuple(int(c) for c in p), 3, colour, -1, _AA)
        cv2.putText(img, f"{label}: BIC {lo:.0f} .. {hi:.0f}", (w - m - 250, m // 2 + 18 + 18 * row), _FONT, 0.45, colour, 1,
                    _AA)
    b = bic[k_min]
    v = np.array([bic[k] for k in ks])
    y = (h - m) - (b - v.min()) / max(float(np.ptp(v)), 1e-12) * (h - 1.5 * m)
    cv2.circle(img, (int(x_of(k_min)), int(y)), 8, (200, 90, 0), 2, _AA)
    for k in ks:
        cv2.putText(img, str(k), (int(x_of(k)) - 5, h - m + 18), _FONT, 0.45, (0, 0, 0), 1, _AA)
    cv2.putText(img, f"K (BIC minimum on calibration: {k_min}; used: {k_used})", (m, h - 14), _FONT, 0.5, (0, 0, 0), 1, _AA)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), img):
        raise ValueError(f"could not write {out}")
    return out
