"""Single-terrain-class courses for the dynamics data set (:mod:`ado_warp.dataset`).

:func:`make_terrain_course` builds a course of one dominant terrain class (rock: a rock garden) on
smooth random relief of a given bound, with patches of other classes; the constants bound its relief
slope and its rocks (:data:`ROCK_SMALL_HEIGHT` and :data:`ROCK_SMALL_DENSITY` are shared with
:func:`ado_warp.courses.transition_course`). The mixed, transition and small test courses and the
course files live in :mod:`ado_warp.courses`, the route search in :mod:`ado_warp.routes`.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ado_warp.course import Course
from ado_warp.relief import grid, scatter_bumps, smooth_noise
from ado_warp.routes import ROUTE_BORDER, _blur, _json_meta, _route_summary, drivable_mask, find_route
from ado_warp.terrain_classes import NUM_CLASSES, ROCK

__all__ = [
    "TERRAIN_MAX_SLOPE_DEG",
    "ROCK_SMALL_HEIGHT",
    "ROCK_LARGE_HEIGHT",
    "ROCK_SMALL_DENSITY",
    "ROCK_LARGE_DENSITY",
    "make_terrain_course",
]

TERRAIN_MAX_SLOPE_DEG = 20.0
"""Steepest slope of the smooth relief of :func:`make_terrain_course` [deg] (central differences on
the cell grid); a draw that would be steeper is scaled down, so its relief stays below the bound."""
ROCK_SMALL_HEIGHT = (0.02, 0.06)
"""Height range of the small, drivable rocks of a rock garden [m] (below the 0.07 m clearance)."""
ROCK_LARGE_HEIGHT = (0.08, 0.14)
"""Height range of the larger rocks of a rock garden [m] (about the 0.11 m ride height: some are
crossed with a scrape or a lifted wheel, the route check treats them as blocked)."""
ROCK_SMALL_DENSITY = 8.0
"""Small rocks per square metre of rock-garden area [1/m^2]."""
ROCK_LARGE_DENSITY = 0.15
"""Larger rocks per square metre of rock-garden area [1/m^2]."""


def _class_index(label: int | str) -> int:
    """A terrain class index from an index or a class name (ValueError for an unknown one)."""
    from ado_warp.terrain_classes import class_by_name

    if isinstance(label, str):
        return class_by_name(label).index
    if isinstance(label, (bool, np.bool_)) or not isinstance(label, (int, np.integer)) or not 0 <= int(label) < NUM_CLASSES:
        raise ValueError(f"label = {label!r} must be a class name or an index in [0, {NUM_CLASSES - 1}]")
    return int(label)


def _rock_field(
    rng: np.random.Generator, X: np.ndarray, Y: np.ndarray, garden: np.ndarray, resolution: float
) -> tuple[np.ndarray, dict]:
    """Rock-garden bumps on the cells of ``garden`` (bool, (n, n)): heights [m] and a summary.

    Small rocks (``ROCK_SMALL_HEIGHT``, radius 0.05-0.12 m) and larger ones (``ROCK_LARGE_HEIGHT``,
    radius 0.15-0.25 m) at ``ROCK_*_DENSITY`` per square metre of garden, centred on garden
    cells. The field is multiplied by a soft mask whose support lies inside the garden, so the
    rocks never raise a cell of another class.
    """
    rocks = np.zeros_like(X)
    cells = np.flatnonzero(garden)
    area = cells.size * resolution**2
    counts = {"small": 0, "large": 0}
    if cells.size == 0:
        return rocks, counts
    for kind, density, (hlo, hhi), (rlo, rhi) in (
        ("small", ROCK_SMALL_DENSITY, ROCK_SMALL_HEIGHT, (0.05, 0.12)),
        ("large", ROCK_LARGE_DENSITY, ROCK_LARGE_HEIGHT, (0.15, 0.25)),
    ):
        k = int(rng.poisson(density * area))
        counts[kind] = k
        scatter_bumps(rng, X, Y, cells, k, (rlo, rhi), (hlo, hhi), resolution, rocks, jitter=True)
    # soft mask: erode by the blur's reach, then blur, so its support stays inside the garden
    sigma = 1.0
    reach = int(math.ceil(3 * sigma))
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * reach + 1, 2 * reach + 1))
    inner = cv2.erode(garden.astype(np.uint8), disk, borderType=cv2.BORDER_REPLICATE).astype(np.float64)
    soft = _blur(inner, sigma) * garden
    return rocks * soft, counts


def make_terrain_course(
    label: int | str,
    *,
    relief: float,
    seed: int,
    size: float = 8.0,
    resolution: float = 0.05,
    max_slope_deg: float = TERRAIN_MAX_SLOPE_DEG,
) -> Course:
    """A course of one dominant terrain class on smooth random relief, for dynamics data.

    * Relief: two octaves of smooth noise (length scales 0.9-1.4 m and 0.3-0.5 m, weights 1 and
      0.3) scaled so max - min equals ``relief``; if a slope (central differences on the cell
      grid) would then exceed ``max_slope_deg``, the whole relief is scaled down until it does
      not. So the smooth surface spans at most ``relief`` and is nowhere steeper than
      ``max_slope_deg``. ``relief = 0`` gives a flat course.
    * Classes: ``label`` everywhere except 3-6 blobs (radius 0.4-1.0 m at size 8 m, wobbly
      smooth boundaries) of other classes drawn at random; the dominant class keeps most of the
      area (``meta["class_share"]``).
    * Rock: every rock cell (the whole course for ``label`` rock, else the rock blobs) is a rock
      garden: many small drivable rocks (``ROCK_SMALL_HEIGHT``) and some larger ones
      (``ROCK_LARGE_HEIGHT``) on top of the relief, confined to rock cells. So on cells of any
      other class the height is the smooth relief alone.
    * Start and goal: on opposite sides of the centre (0.38 ``size`` from it, at a random
      bearing), each snapped to the nearest :func:`drivable_mask` cell (any cell away from the
      edge if none is drivable), facing each other. Up to 12 bearings are tried for a drivable
      route (:func:`find_route`); ``meta["route"]`` holds it, or None when none was found (steep
      rock gardens), in which case the course is still valid for exploratory driving.

    Args:
        label: dominant terrain class, an index or a name of :mod:`ado_warp.terrain_classes`.
        relief: upper bound of max - min of the smooth relief [m], in [0, 2].
        seed: random seed; the same (label, relief, seed, size, resolution) gives the same course.
        size: side of the square course [m], at least 2.
        resolution: cell side [m], at most 0.1.
        max_slope_deg: steepest slope of the smooth relief [deg], in (0, 45].

    Returns:
        The course, named ``terrain-<class>-r<relief>-s<seed>``; ``meta`` holds the settings,
        the relief and steepest slope drawn, the blobs, rock counts, class shares and the route.

    Raises:
        ValueError: an argument is out of range or the class is unknown.
    """
    from ado_warp.terrain_classes import CLASSES

    idx = _class_index(label)
    if not (np.isfinite(relief) and 0.0 <= relief <= 2.0):
        raise ValueError(f"relief = {relief!r} must lie in [0, 2] m")
    if size < 2.0:
        raise ValueError(f"size = {size!r}: a terrain course needs at least 2 m")
    if resolution > 0.1:
        raise ValueError(f"resolution = {resolution!r}: a terrain course needs cells of at most 0.1 m")
    if not (np.isfinite(max_slope_deg) and 0.0 < max_slope_deg <= 45.0):
        raise ValueError(f"max_slope_deg = {max_slope_deg!r} must lie in (0, 45] deg")
    X, Y, n = grid(size, resolution)
    cells = 1.0 / resolution
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), idx, int(round(relief * 1e4))]))

    # --- smooth relief, bounded in span and slope
    base = smooth_noise(rng, n, rng.uniform(0.9, 1.4) * cells) + 0.3 * smooth_noise(rng, n, rng.uniform(0.3, 0.5) * cells)
    base -= base.min()
    span = float(base.max())
    if relief > 0.0 and span > 0.0:
        base *= relief / span
        gy, gx = np.gradient(base, resolution)
        steepest = float(np.hypot(gx, gy).max())
        limit = math.tan(math.radians(max_slope_deg))
        if steepest > limit:
            base *= limit / steepest
    else:
        base[:] = 0.0
    gy, gx = np.gradient(base, resolution)
    slope_deg = math.degrees(math.atan(float(np.hypot(gx, gy).max())))

    # --- classes: the dominant one plus blobs of others
    labels = np.full((n, n), idx, np.int32)
    boundary = smooth_noise(rng, n, 0.25 * cells)
    others = [c for c in range(NUM_CLASSES) if c != idx]
    blobs = []
    scale = size / 8.0
    for _ in range(int(rng.integers(3, 7))):
        c = int(rng.choice(others))
        cx, cy = (float(v) for v in rng.uniform(0.1, 0.9, 2) * size)
        r = rng.uniform(0.4, 1.0) * scale
        labels[np.hypot(X - cx, Y - cy) + 0.15 * r * boundary < r] = c
        blobs.append({"class": CLASSES[c].name, "centre": [round(cx, 3), round(cy, 3)], "radius": round(r, 3)})

    # --- rock gardens on the rock cells
    rocks, rock_counts = _rock_field(rng, X, Y, labels == ROCK, resolution)
    heights = (base + rocks).astype(np.float32)

    # --- start and goal across the centre, on drivable cells, with a route if one exists
    probe = Course("probe", heights, labels, resolution, (0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0))
    ok = drivable_mask(probe)
    if not ok.any():
        b = int(math.ceil(ROUTE_BORDER / resolution))
        ok = np.zeros_like(ok)
        ok[b:-b, b:-b] = True
    oky, okx = np.nonzero(ok)

    def snap(p):
        i = int(np.argmin((X[oky, okx] - p[0]) ** 2 + (Y[oky, okx] - p[1]) ** 2))
        return float(X[oky[i], okx[i]]), float(Y[oky[i], okx[i]])

    centre = np.array([0.5 * size, 0.5 * size])
    name = f"terrain-{CLASSES[idx].name}-r{relief:.2f}-s{int(seed)}"
    course = route = None
    bearing = float(rng.uniform(0.0, 2 * math.pi))
    for attempt in range(12):
        a = bearing + attempt * (2 * math.pi / 12) * (5 if attempt % 2 else 1)
        d = 0.38 * size * np.array([math.cos(a), math.sin(a)])
        s, g = snap(centre - d), snap(centre + d)
        yaw = math.atan2(g[1] - s[1], g[0] - s[0])
        cand = Course(name, heights, labels, resolution, (0.0, 0.0), (s[0], s[1], yaw), g)
        if course is None:
            course = cand
        route = find_route(cand, stride=2)  # the grid these courses were generated with (data sets)
        if route is not None:
            course = cand
            break
    share = np.bincount(labels.ravel(), minlength=NUM_CLASSES) / labels.size
    course.meta = _json_meta(
        {
            "generator": "make_terrain_course",
            "label": CLASSES[idx].name,
            "seed": int(seed),
            "size": size,
            "resolution": resolution,
            "relief_bound": relief,
            "relief": round(float(base.max() - base.min()), 4),
            "max_slope_deg": round(slope_deg, 3),
            "slope_bound_deg": max_slope_deg,
            "blobs": blobs,
            "rocks": rock_counts,
            "class_share": {CLASSES[i].name: round(float(v), 4) for i, v in enumerate(share) if v > 0},
            **(_route_summary(course, route) if route is not None else {"route": None}),
        }
    )
    return course
