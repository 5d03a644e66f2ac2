"""A top-down PNG of a course with the driven path, drawn with OpenCV (no matplotlib).

Layout of the image (all sizes in pixels)::

    +---------------------------------------------+------------------+
    | title band (TITLE_H_PX): title, course size                     |
    +---------------------------------------------+------------------+
    | map: terrain classes shaded by elevation,   | legend           |
    | contour lines, planned and driven paths,    | (LEGEND_W_PX)    |
    | events, start (green) and goal (red),       |                  |
    | scale bar, x/y axes                         |                  |
    +---------------------------------------------+------------------+

The map is drawn with y up: image row 0 is the maximum y. Map pixel size is
``scale_px_per_m`` per metre (default: the longer side of the course is ``MAP_PX`` pixels, so an
8 m course is 800 x 800 px). :func:`plot_xy_to_px` maps world metres to image pixels for the
plot and for anyone who wants to annotate it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from ado_warp.course import Course
from ado_warp.terrain_classes import CLASSES

__all__ = [
    "plot_run",
    "plot_xy_to_px",
    "map_scale_px_per_m",
    "TITLE_H_PX",
    "LEGEND_W_PX",
    "MAP_PX",
    "START_BGR",
    "GOAL_BGR",
    "PLAN_BGR",
    "MARKER_RADIUS_PX",
]

TITLE_H_PX = 40
"""Height of the title band above the map [px]."""
LEGEND_W_PX = 210
"""Width of the legend panel right of the map [px]."""
MAP_PX = 800
"""Default length of the longer map side [px]."""
START_BGR = (0, 200, 0)
"""Fill colour of the start marker (B, G, R)."""
GOAL_BGR = (0, 0, 230)
"""Fill colour of the goal marker (B, G, R)."""
PLAN_BGR = (255, 0, 255)
"""Colour of planned trajectories (B, G, R)."""
MARKER_RADIUS_PX = 8
"""Radius of the start and goal discs [px]."""

CLUSTER_BGR = ((230, 159, 0), (0, 114, 213), (115, 158, 0), (167, 121, 204), (66, 228, 240), (180, 180, 30),
               (0, 84, 146), (200, 200, 200), (40, 40, 40), (128, 0, 255), (0, 200, 120), (255, 60, 60))
"""Display colours (B, G, R) of semantic clusters 0, 1, ... (repeating past 12)."""


def cluster_bgr(k: int) -> tuple[int, int, int]:
    """Display colour (B, G, R) of semantic cluster ``k`` (:data:`CLUSTER_BGR`)."""
    return CLUSTER_BGR[int(k) % len(CLUSTER_BGR)]


_FONT = cv2.FONT_HERSHEY_SIMPLEX
_AA = cv2.LINE_AA
_BLACK = (0, 0, 0)
_WHITE = (255, 255, 255)
_GREY = (90, 90, 90)
_LIGHT_AZIMUTH = math.radians(135.0)  # light from the upper left of the map (north-west)
_LIGHT_ALTITUDE = math.radians(45.0)
_SHADE_EXAGGERATION = 3.0  # vertical exaggeration of the hillshade only, so gentle relief reads


def map_scale_px_per_m(course: Course, scale_px_per_m: float | None = None) -> float:
    """Map scale [px/m]: the given one, or such that the longer course side is ``MAP_PX`` px.

    Args:
        course: the course.
        scale_px_per_m: explicit scale [px/m] (> 0), or None for the default.
    """
    if scale_px_per_m is not None:
        s = float(scale_px_per_m)
        if not (math.isfinite(s) and s > 0):
            raise ValueError(f"scale_px_per_m = {scale_px_per_m!r} must be > 0")
        return s
    ny, nx = course.shape
    return MAP_PX / (max(nx, ny) * course.resolution)


def _map_size(course: Course, s: float) -> tuple[int, int]:
    """(width, height) of the map area [px]; the map covers whole cells (n * resolution)."""
    ny, nx = course.shape
    return max(1, round(nx * course.resolution * s)), max(1, round(ny * course.resolution * s))


def plot_xy_to_px(course: Course, xy: np.ndarray, *, scale_px_per_m: float | None = None) -> np.ndarray:
    """World (x, y) [m] -> continuous image coordinates (column, row) [px] of :func:`plot_run`.

    The map covers the cells of the course, from ``origin - resolution / 2`` to
    ``origin + (n - 1/2) * resolution`` on each axis, below the title band; y is up. The pixel
    that contains a point is ``floor`` of its coordinates.

    Args:
        course: the course that was (or will be) plotted.
        xy: world points [m], shape (..., 2).
        scale_px_per_m: the scale given to :func:`plot_run` (None = its default).

    Returns:
        (column, row) [px], float64, shape (..., 2).
    """
    s = map_scale_px_per_m(course, scale_px_per_m)
    p = np.asarray(xy, dtype=np.float64)
    if p.shape[-1:] != (2,):
        raise ValueError(f"xy must have shape (..., 2), got {p.shape}")
    ny, _ = course.shape
    x_left = course.origin[0] - 0.5 * course.resolution
    y_top = course.origin[1] + (ny - 0.5) * course.resolution
    col = (p[..., 0] - x_left) * s
    row = TITLE_H_PX + (y_top - p[..., 1]) * s
    return np.stack([col, row], axis=-1)


def _nice(value: float, steps: Sequence[float] = (1.0, 2.0, 2.5, 5.0)) -> float:
    """Largest 'nice' number (steps x 10^k) not above value (> 0)."""
    k = math.floor(math.log10(value))
    best = steps[0] * 10.0**k
    for st in steps:
        if st * 10.0**k <= value * (1 + 1e-9):
            best = st * 10.0**k
    return best


def _fmt(v: float) -> str:
    return f"{v:g}"


def _text(img, text, org, scale=0.45, color=_BLACK, thickness=1):
    """Put text at org (left, baseline) [px]."""
    cv2.putText(img, text, (int(org[0]), int(org[1])), _FONT, scale, color, thickness, _AA)


def _label(img, text: str, anchor, map_w: int, map_h: int, side: tuple[int, int] = (1, 1), scale: float = 0.42) -> None:
    """Text on a translucent white box beside a map point, kept inside the map.

    Args:
        side: preferred side of the anchor, (+1 right / -1 left, +1 below / -1 above); flipped
            where the box would leave the map or cover the scale bar and axes.
    """
    (tw, th), base = cv2.getTextSize(text, _FONT, scale, 1)
    ax, ay = int(anchor[0]), int(anchor[1])
    bottom = TITLE_H_PX + map_h - 40  # keep clear of the scale bar and axes
    sx, sy = side
    if (sx > 0 and ax + 12 + tw + 4 > map_w) or (sx < 0 and ax - 12 - tw - 4 < 0):
        sx = -sx
    if (sy > 0 and ay + th + 10 + base + 4 > bottom) or (sy < 0 and ay - 12 - th - 4 < TITLE_H_PX):
        sy = -sy
    x = ax + 12 if sx > 0 else ax - 12 - tw
    y = ay + th + 10 if sy > 0 else ay - 12
    x0, y0 = max(0, x - 3), max(TITLE_H_PX, y - th - 3)
    x1, y1 = min(map_w, x + tw + 3), min(TITLE_H_PX + map_h, y + base + 2)
    if x1 > x0 and y1 > y0:
        box = img[y0:y1, x0:x1]
        box[:] = (0.3 * box + 0.7 * 255).astype(np.uint8)
    _text(img, text, (x, y), scale=scale)


def _terrain_image(course: Course, w: int, h: int, clusters: np.ndarray | None = None) -> tuple[np.ndarray, float | None]:
    """Terrain classes (or, where ``clusters`` >= 0, semantic cluster colours; the classes faded
    elsewhere) shaded by elevation, y up, size (h, w, 3) uint8, and the contour interval [m]."""
    heights = course.heights.astype(np.float64)
    lut = np.array([c.color_bgr for c in CLASSES], dtype=np.float32)
    colors = lut[course.labels]  # (ny, nx, 3)
    if clusters is not None:
        seen = clusters >= 0
        colors = 0.35 * colors + 0.65 * 235.0  # unseen ground: the class colour, faded
        clut = np.array(CLUSTER_BGR, dtype=np.float32)
        colors[seen] = clut[clusters[seen] % len(CLUSTER_BGR)]
    # Hillshade: Lambert shading of the (3x exaggerated) surface normal under a light from the
    # north-west, scaled so that flat ground keeps its class colour.
    dz_dy, dz_dx = np.gradient(heights * _SHADE_EXAGGERATION, course.resolution)
    normal = np.stack([-dz_dx, -dz_dy, np.ones_like(heights)], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    ca = math.cos(_LIGHT_ALTITUDE)
    light = np.array([ca * math.cos(_LIGHT_AZIMUTH), ca * math.sin(_LIGHT_AZIMUTH), math.sin(_LIGHT_ALTITUDE)])
    shade = np.clip(normal @ light, 0.0, None) / math.sin(_LIGHT_ALTITUDE)
    lo, hi = float(heights.min()), float(heights.max())
    relief = hi - lo
    tint = 0.85 + 0.3 * (heights - lo) / relief if relief > 0 else np.ones_like(heights)  # higher = lighter
    gain = np.clip((0.35 + 0.65 * shade) * tint, 0.35, 1.45).astype(np.float32)

    # Rows flipped so that image row 0 is the maximum y; classes stay crisp, shading smooth.
    colors_up = cv2.resize(np.ascontiguousarray(colors[::-1]), (w, h), interpolation=cv2.INTER_NEAREST)
    gain_up = cv2.resize(np.ascontiguousarray(gain[::-1]), (w, h), interpolation=cv2.INTER_LINEAR)
    img = colors_up * gain_up[..., None]

    interval = None
    if relief > 1e-6:
        interval = _nice(relief / 8.0, steps=(1.0, 2.0, 5.0))
        h_up = cv2.resize(np.ascontiguousarray(heights[::-1].astype(np.float32)), (w, h), interpolation=cv2.INTER_LINEAR)
        level = np.floor((h_up - lo) / interval).astype(np.int64)
        edge = np.zeros((h, w), bool)
        edge[:, 1:] |= level[:, 1:] != level[:, :-1]
        edge[1:, :] |= level[1:, :] != level[:-1, :]
        major = np.zeros((h, w), bool)
        m5 = level // 5
        major[:, 1:] |= m5[:, 1:] != m5[:, :-1]
        major[1:, :] |= m5[1:, :] != m5[:-1, :]
        img[edge] *= 0.72
        img[major] *= 0.75
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), interval


def _as_xy(name: str, a, n_min: int = 1) -> np.ndarray:
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < n_min:
        raise ValueError(f"{name} must have shape (N, 2) with N >= {n_min} (world x, y [m]), got {p.shape}")
    return p


def _planned_list(planned_xy) -> list[np.ndarray]:
    if planned_xy is None:
        return []
    if isinstance(planned_xy, np.ndarray):
        if planned_xy.ndim == 3:
            return [_as_xy("planned_xy[k]", p) for p in planned_xy]
        return [_as_xy("planned_xy", planned_xy)]
    return [_as_xy(f"planned_xy[{k}]", p) for k, p in enumerate(planned_xy)]


def _colormap(values: np.ndarray) -> np.ndarray:
    """Values in [0, 1], shape (N,) -> viridis colours (B, G, R), shape (N, 3) uint8."""
    idx = np.clip(np.round(values * 255), 0, 255).astype(np.uint8).reshape(-1, 1)
    return cv2.applyColorMap(idx, cv2.COLORMAP_VIRIDIS).reshape(-1, 3)


_SHIFT = 4  # fractional bits of cv2 drawing coordinates (1/16 px)


def _fixed(px: np.ndarray) -> np.ndarray:
    """Continuous image coordinates [px] -> cv2 fixed-point pixel-index coordinates (shift bits)."""
    return np.round((px - 0.5) * (1 << _SHIFT)).astype(np.int64)


def _polyline_segments(img, px: np.ndarray, colors: np.ndarray | None, color, thickness: int) -> None:
    """Draw consecutive segments between finite points; colors (N, 3) per segment start, or one colour."""
    ok = np.all(np.isfinite(px), axis=1)
    pts = _fixed(np.where(ok[:, None], px, 0.0))
    for i in range(len(pts) - 1):
        if ok[i] and ok[i + 1]:
            c = color if colors is None else tuple(int(v) for v in colors[i])
            cv2.line(img, tuple(int(v) for v in pts[i]), tuple(int(v) for v in pts[i + 1]), c, thickness, _AA, _SHIFT)


def _draw_scale_bar(img, s: float, map_w: int, map_h: int) -> None:
    length_m = _nice(map_w / s / 5.0, steps=(1.0, 2.0, 5.0))
    length_px = int(round(length_m * s))
    x0, y0 = 14, TITLE_H_PX + map_h - 16
    label = f"{_fmt(length_m)} m"
    (tw, th), _ = cv2.getTextSize(label, _FONT, 0.45, 1)
    box = img[max(TITLE_H_PX, y0 - th - 16) : y0 + 8, max(0, x0 - 8) : x0 + max(length_px, tw) + 8]
    box[:] = (0.3 * box + 0.7 * 255).astype(np.uint8)
    half = length_px // 2
    cv2.rectangle(img, (x0, y0 - 3), (x0 + half, y0 + 3), _BLACK, -1)
    cv2.rectangle(img, (x0 + half, y0 - 3), (x0 + length_px, y0 + 3), _WHITE, -1)
    cv2.rectangle(img, (x0, y0 - 3), (x0 + length_px, y0 + 3), _BLACK, 1)
    _text(img, label, (x0, y0 - 8))


def _draw_axes(img, map_w: int, map_h: int) -> None:
    """Small x (right) and y (up) arrows in the lower right of the map."""
    ox, oy = map_w - 50, TITLE_H_PX + map_h - 16
    for end, label, lpos in (((ox + 34, oy), "x", (ox + 36, oy + 5)), ((ox, oy - 34), "y", (ox - 4, oy - 38))):
        cv2.arrowedLine(img, (ox, oy), end, _WHITE, 4, _AA, tipLength=0.3)
        cv2.arrowedLine(img, (ox, oy), end, _BLACK, 2, _AA, tipLength=0.3)
        _text(img, label, lpos)


MODEL_BGR = {"m1": (200, 120, 30), "m2": (40, 150, 250), "m3": (60, 60, 200)}
"""Plot colour of each library model (B, G, R); other names are grey."""
_OTHER_MODEL_BGR = (120, 120, 120)


def _legend(
    course: Course,
    *,
    has_driven: bool,
    models: Sequence[str] = (),
    speed_range: tuple[float, float] | None,
    has_planned: bool,
    has_events: bool,
    interval: float | None,
    clusters: np.ndarray | None = None,
) -> list[tuple]:
    """Legend rows: (kind, payload, text) in drawing order."""
    if clusters is None:
        rows: list[tuple] = [("header", None, "terrain")]
        present = set(np.unique(course.labels).tolist())
        rows += [("swatch", c.color_bgr, c.name.replace("_", " ")) for c in CLASSES if c.index in present]
    else:
        rows = [("header", None, "semantic cluster (seen)")]
        rows += [("swatch", cluster_bgr(k), f"cluster {k}") for k in np.unique(clusters[clusters >= 0]).tolist()]
        rows.append(("note", None, "pale: class, not seen"))
    rows.append(("header", None, "markers"))
    rows.append(("disc", START_BGR, "start"))
    rows.append(("disc", GOAL_BGR, "goal"))
    if models:
        rows.append(("header", None, "driven by model"))
        rows += [("line", MODEL_BGR.get(m, _OTHER_MODEL_BGR), m) for m in models]
    elif has_driven:
        if speed_range is None:
            rows.append(("gradient", None, "driven (early > late)"))
        else:
            rows.append(("gradient", None, f"driven speed {_fmt(round(speed_range[0], 2))}-{_fmt(round(speed_range[1], 2))} m/s"))
    if has_planned:
        rows.append(("line", PLAN_BGR, "planned"))
    if has_events:
        rows.append(("cross", _BLACK, "event"))
    lo, hi = float(course.heights.min()), float(course.heights.max())
    rows.append(("header", None, "elevation"))
    rows.append(("note", None, f"{lo:.2f} to {hi:.2f} m"))
    if interval is not None:
        rows.append(("note", None, f"contours every {_fmt(interval)} m"))
    return rows


_ROW_H = 22


def _draw_legend(img, rows: list[tuple], x0: int) -> None:
    y = TITLE_H_PX + 10
    for kind, payload, text in rows:
        y += _ROW_H
        if kind == "header":
            _text(img, text, (x0, y), scale=0.5, thickness=1, color=_GREY)
            continue
        cx, cy = x0 + 12, y - 5
        if kind == "swatch":
            cv2.rectangle(img, (x0, cy - 8), (x0 + 24, cy + 7), payload, -1)
            cv2.rectangle(img, (x0, cy - 8), (x0 + 24, cy + 7), _GREY, 1)
        elif kind == "disc":
            cv2.circle(img, (cx, cy), 7, payload, -1, _AA)
            cv2.circle(img, (cx, cy), 7, _BLACK, 1, _AA)
        elif kind == "gradient":
            colors = _colormap(np.linspace(0, 1, 25))
            for i, c in enumerate(colors):
                cv2.line(img, (x0 + i, cy - 3), (x0 + i, cy + 3), tuple(int(v) for v in c), 1)
        elif kind == "line":
            cv2.line(img, (x0, cy), (x0 + 24, cy), payload, 2, _AA)
        elif kind == "cross":
            cv2.drawMarker(img, (cx, cy), payload, cv2.MARKER_TILTED_CROSS, 12, 2, _AA)
        _text(img, text, (x0 + (0 if kind == "note" else 32), y), scale=0.42)


def plot_run(
    course: Course,
    out_png: str | Path,
    *,
    driven_xy: np.ndarray | None = None,
    planned_xy: np.ndarray | Sequence[np.ndarray] | None = None,
    title: str = "",
    events: Sequence[tuple[float, float, str]] | None = None,
    scale_px_per_m: float | None = None,
    driven_speed: np.ndarray | None = None,
    driven_model: Sequence[str] | None = None,
    clusters: np.ndarray | None = None,
) -> Path:
    """Render a course top-down with the driven path and write it as a PNG.

    Terrain classes (:mod:`ado_warp.terrain_classes` colours) are shaded by a hillshade (3x
    vertical exaggeration) and an elevation tint, with contour lines at a 'nice' interval (1, 2
    or 5 x 10^k m) near an eighth of the relief, every fifth darker. Start is a green disc with
    a heading arrow, goal a red disc. The driven path is coloured by time (viridis, dark =
    early), with ``driven_speed`` by speed, or with ``driven_model`` by the model in control (the
    paper's Fig. 5, colours :data:`MODEL_BGR`). A legend, a metre scale bar, x/y axes and a
    title line complete the picture; y is up.

    Args:
        course: the course to draw.
        out_png: output file, ``.png``; parent folders are created.
        driven_xy: driven positions (world x, y) [m], shape (N, 2), in time order; rows with
            NaN break the line.
        planned_xy: planned trajectories (world x, y) [m]: one (H, 2) array, a (K, H, 2) array,
            or a sequence of (H_k, 2) arrays.
        title: title line (default: the course name).
        events: markers (x [m], y [m], label), e.g. collisions or model switches.
        scale_px_per_m: map scale [px/m]; default makes the longer course side ``MAP_PX`` px.
        driven_speed: speed along the driven path [m/s], shape (N,); colours the path by speed.
        driven_model: name of the model in control at each driven position, length N; colours
            the path by model (takes precedence over ``driven_speed``).
        clusters: the semantic map instead of the terrain classes: the cluster seen at each
            course cell, shape of ``course.labels``, int (-1 = not seen).

    Returns:
        The path of the written PNG. Image size: width = map width + ``LEGEND_W_PX``, height =
        ``TITLE_H_PX`` + max(map height, legend height), map size = cells * resolution * scale.
    """
    out = Path(out_png)
    if out.suffix.lower() != ".png":
        raise ValueError(f"out_png {str(out)!r} must end in .png")
    s = map_scale_px_per_m(course, scale_px_per_m)
    map_w, map_h = _map_size(course, s)
    driven = None if driven_xy is None else _as_xy("driven_xy", driven_xy)
    speed = None
    if driven_speed is not None:
        if driven is None:
            raise ValueError("driven_speed needs driven_xy")
        speed = np.asarray(driven_speed, dtype=np.float64).reshape(-1)
        if speed.shape != (len(driven),):
            raise ValueError(f"driven_speed must have shape ({len(driven)},) like driven_xy, got {np.shape(driven_speed)}")
    models: list[str] = []
    if driven_model is not None:
        if driven is None:
            raise ValueError("driven_model needs driven_xy")
        driven_model = [str(m) for m in driven_model]
        if len(driven_model) != len(driven):
            raise ValueError(f"driven_model must have {len(driven)} entries like driven_xy, got {len(driven_model)}")
        models = list(dict.fromkeys(driven_model))
        speed = None
    planned = _planned_list(planned_xy)
    events = list(events or [])
    for e in events:
        if len(e) != 3:
            raise ValueError(f"each event must be (x [m], y [m], label), got {e!r}")

    if clusters is not None:
        clusters = np.asarray(clusters)
        if clusters.shape != course.labels.shape:
            raise ValueError(f"clusters has shape {clusters.shape}, expected the course grid {course.labels.shape}")
        clusters = clusters.astype(np.int64)
    terrain, interval = _terrain_image(course, map_w, map_h, clusters)
    speed_range = None
    if speed is not None and np.isfinite(speed).any():
        speed_range = (float(np.nanmin(speed)), float(np.nanmax(speed)))
    rows = _legend(
        course,
        has_driven=driven is not None,
        models=models,
        speed_range=speed_range,
        has_planned=bool(planned),
        has_events=bool(events),
        interval=interval,
        clusters=clusters,
    )
    legend_h = 10 + _ROW_H * len(rows) + 16
    width, height = map_w + LEGEND_W_PX, TITLE_H_PX + max(map_h, legend_h)
    img = np.full((height, width, 3), 255, np.uint8)
    img[TITLE_H_PX : TITLE_H_PX + map_h, :map_w] = terrain

    def to_px(xy):
        return plot_xy_to_px(course, xy, scale_px_per_m=s)

    # Map furniture first, so that the data is drawn over it.
    _draw_scale_bar(img, s, map_w, map_h)
    _draw_axes(img, map_w, map_h)

    # Planned trajectories, blended so the terrain stays visible under them.
    if planned:
        layer = img.copy()
        for p in planned:
            _polyline_segments(layer, to_px(p), None, PLAN_BGR, 2)
        cv2.addWeighted(layer, 0.75, img, 0.25, 0.0, dst=img)

    # Driven path: a dark outline, then segments coloured by time or speed.
    if driven is not None:
        px = to_px(driven)
        if speed_range is not None:
            lo, hi = speed_range
            frac = (np.nan_to_num(speed, nan=lo) - lo) / (hi - lo) if hi > lo else np.full(len(speed), 0.5)
        else:
            frac = np.linspace(0.0, 1.0, len(driven)) if len(driven) > 1 else np.zeros(1)
        _polyline_segments(img, px, None, _BLACK, 5)
        if models:
            seg = np.array([MODEL_BGR.get(m, _OTHER_MODEL_BGR) for m in driven_model], np.float64)
            _polyline_segments(img, px, seg, None, 3)
        else:
            _polyline_segments(img, px, _colormap(frac), None, 3)
        if len(driven) == 1 and np.all(np.isfinite(px[0])):
            cv2.circle(img, tuple(int(v) for v in np.floor(px[0])), 3, _BLACK, -1, _AA)

    labels: list[tuple[str, tuple[int, int], tuple[int, int]]] = []
    for x, y, label in events:
        c, r = (int(v) for v in np.floor(to_px(np.array([x, y], float))))
        cv2.drawMarker(img, (c, r), _WHITE, cv2.MARKER_TILTED_CROSS, 14, 4, _AA)
        cv2.drawMarker(img, (c, r), _BLACK, cv2.MARKER_TILTED_CROSS, 14, 2, _AA)
        labels.append((str(label), (c, r), (1, 1)))

    # Start (with heading) and goal, on top of everything on the map.
    sx, sy, syaw = course.start
    start_px = np.floor(to_px(np.array([sx, sy]))).astype(int)
    arrow_m = max(0.3, 3 * course.resolution)
    tip = np.floor(to_px(np.array([sx + arrow_m * math.cos(syaw), sy + arrow_m * math.sin(syaw)]))).astype(int)
    cv2.arrowedLine(img, tuple(start_px), tuple(tip), _WHITE, 5, _AA, tipLength=0.3)
    cv2.arrowedLine(img, tuple(start_px), tuple(tip), (0, 110, 0), 3, _AA, tipLength=0.3)
    goal_px = np.floor(to_px(np.array(course.goal))).astype(int)
    for centre, fill in ((start_px, START_BGR), (goal_px, GOAL_BGR)):
        cv2.circle(img, tuple(centre), MARKER_RADIUS_PX + 1, _BLACK, -1, _AA)
        cv2.circle(img, tuple(centre), MARKER_RADIUS_PX - 1, fill, -1)
    away = (-1 if math.cos(syaw) > 0 else 1, 1 if math.sin(syaw) > 0 else -1)  # opposite the heading arrow
    labels += [("start", tuple(start_px), away), ("goal", tuple(goal_px), (1, 1))]

    for text, anchor, side in labels:
        _label(img, text, anchor, map_w, map_h, side)

    # Keep overlays off the bands: the title band and legend panel are drawn last, on white.
    img[:TITLE_H_PX] = 255
    img[TITLE_H_PX:, map_w:] = 255
    cv2.line(img, (0, TITLE_H_PX - 1), (width - 1, TITLE_H_PX - 1), (200, 200, 200), 1)
    cv2.line(img, (map_w, TITLE_H_PX), (map_w, height - 1), (200, 200, 200), 1)
    _text(img, title or course.name, (10, 26), scale=0.62, thickness=1)
    xmin, xmax, ymin, ymax = course.extent
    info = (
        f"{course.name}: {_fmt(round(course.shape[1] * course.resolution, 3))} x "
        f"{_fmt(round(course.shape[0] * course.resolution, 3))} m, {_fmt(course.resolution)} m cells"
    )
    (tw, _), _ = cv2.getTextSize(info, _FONT, 0.42, 1)
    _text(img, info, (width - tw - 10, 26), scale=0.42, color=_GREY)
    _draw_legend(img, rows, map_w + 14)

    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), img):
        raise OSError(f"could not write PNG {str(out)!r}")
    return out
