"""Courses for the simulated world: procedural mixed terrain, small test courses, and course files.

Every function returns an :class:`ado_warp.course.Course` whose cell ``[0, 0]`` is centred at world
``(0, 0)``, so a course of side ``size`` spans ``[0, size] x [0, size]`` (cell centres).

* :func:`make_mixed_course` builds a seedable course like the paper's 8 x 8 m indoor testbed
  (Sec. VI-A): regions of sand, stone dust, rock, concrete and grass with smooth boundaries, gentle
  rolling relief, a mesa with drivable ramps, a rock garden with some boulders too tall to drive
  over, and a boulder on the straight line from start to goal. The generator checks that a
  drivable route joins start and goal (:func:`ado_warp.routes.find_route`) and stores it in
  ``course.meta["route"]``.
* :func:`transition_course` (flat, rough, flat) is the model-switching course;
  :func:`flat_course` and :func:`ramp_course` are small courses for behaviour tests.
* :func:`load_course` resolves a name, a saved ``.npz`` or a Verti-Bench world folder
  (:mod:`ado_warp.verti_bench`); :func:`save_course` writes an exact ``.npz``.

The single-class courses of the dynamics data set (``make_terrain_course`` and its rock
constants) live in :mod:`ado_warp.terrain_courses`, the generators' shared grid, noise and rock
helpers in :mod:`ado_warp.relief`. The route search and drivability live in :mod:`ado_warp.routes`,
the Verti-Bench loader in :mod:`ado_warp.verti_bench`; the names callers import from here are
re-exported (``__all__``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ado_warp.course import Course
from ado_warp.relief import bump, grid, scatter_bumps, smooth_noise
from ado_warp.routes import _blur, _json_meta, _route_summary, drivable_mask, find_route, global_route
from ado_warp.terrain_classes import CONCRETE, GRASS, NUM_CLASSES, ROCK, SAND, STONE_DUST
from ado_warp.terrain_courses import ROCK_SMALL_DENSITY, ROCK_SMALL_HEIGHT
from ado_warp.verti_bench import load_verti_bench, verti_bench_pair_count

__all__ = [
    "KNOWN_COURSES",
    "COURSE_FILE_VERSION",
    "TRANSITION_SECTIONS",
    "TRANSITION2_SECTIONS",
    "TRANSITION2_LENGTH",
    "make_mixed_course",
    "default_course",
    "transition_course",
    "flat_course",
    "ramp_course",
    "save_course",
    "load_course",
    # re-exported from ado_warp.routes and ado_warp.verti_bench, where callers import them today
    "find_route",
    "global_route",
    "drivable_mask",
    "load_verti_bench",
    "verti_bench_pair_count",
]

KNOWN_COURSES = ("default", "mixed", "flat", "ramp", "transition", "transition2")
"""Course names :func:`load_course` accepts besides paths."""

COURSE_FILE_VERSION = 1
"""Format version written by :func:`save_course`."""


# ----------------------------------------------------------------------------------------------
# procedural courses


def _mixed_attempt(rng: np.random.Generator, size: float, resolution: float, max_relief: float):
    """One draw of the mixed course: (heights, labels, start, goal, features) or raises nothing."""
    X, Y, n = grid(size, resolution)
    r = max_relief / 0.7  # feature heights are designed for the testbed's 0.7 m and scale with it
    cells = 1.0 / resolution

    # start near the (0, 0) corner, goal near the opposite one; route frame (s along, w left)
    j = rng.uniform(-0.02, 0.02, 2) * size
    start_xy = np.array([0.1 * size + j[0], 0.1 * size + j[1]])
    goal_xy = np.array([0.9 * size - j[1], 0.9 * size - j[0]])
    d = goal_xy - start_xy
    L = float(np.hypot(*d))
    e = d / L
    nrm = np.array([-e[1], e[0]])
    S = (X - start_xy[0]) * e[0] + (Y - start_xy[1]) * e[1]
    W = (X - start_xy[0]) * nrm[0] + (Y - start_xy[1]) * nrm[1]

    def at(s, w):
        p = start_xy + s * e + w * nrm
        return float(p[0]), float(p[1])

    # --- background classes: argmax of smooth random fields (boundaries are smooth curves)
    fields = {c: smooth_noise(rng, n, 1.0 * cells) for c in (GRASS, STONE_DUST, CONCRETE)}
    fields[GRASS] += 0.3  # grass is the most common ground cover of the testbed
    keys = list(fields)
    labels = np.asarray(keys, np.int32)[np.argmax(np.stack([fields[k] for k in keys]), axis=0)]
    boundary_noise = smooth_noise(rng, n, 0.25 * cells)

    def region(cx, cy, radius, wobble=0.15):
        """Blob with a smooth, wobbly boundary around (cx, cy)."""
        return np.hypot(X - cx, Y - cy) + wobble * boundary_noise < radius

    # --- gentle rolling relief (slope kept below 6 deg)
    heights = smooth_noise(rng, n, 0.9 * cells) * 0.05 * r
    gy, gx = np.gradient(heights, resolution)
    max_grad = float(np.hypot(gx, gy).max())
    if max_grad > math.tan(math.radians(6.0)):
        heights *= math.tan(math.radians(6.0)) / max_grad

    features = {}

    # --- start pad: concrete, flattened
    pad = region(*start_xy, 0.6)
    labels[pad] = CONCRETE

    # --- rock garden on the route: small drivable rocks and a few boulders too tall to cross
    g_s, g_w, g_r = L * rng.uniform(0.19, 0.23), rng.uniform(-0.2, 0.2), rng.uniform(0.75, 0.9)
    gx_, gy_ = at(g_s, g_w)
    garden = region(gx_, gy_, g_r)
    labels[garden] = ROCK
    rocks = np.zeros_like(heights)
    for _ in range(int(rng.integers(35, 50))):
        a, rad = rng.uniform(0, 2 * math.pi), g_r * math.sqrt(rng.uniform(0, 1))
        rocks = np.maximum(
            rocks,
            bump(X, Y, gx_ + rad * math.cos(a), gy_ + rad * math.sin(a), rng.uniform(0.05, 0.12), rng.uniform(0.015, 0.045) * r),
        )
    # boulders: one near the middle of the garden on the route line, others to its sides, gaps >= 0.9 m
    boulders = []
    side = float(rng.choice([-1.0, 1.0]))
    offsets = [(0.0, rng.uniform(-0.1, 0.1)), (rng.uniform(-0.35, 0.35), side * rng.uniform(0.5, 0.6))]
    for ds, dw in offsets:
        bs, bw = g_s + ds, g_w + dw
        bx, by = at(bs, bw)
        boulders.append((bx, by, rng.uniform(0.16, 0.22), rng.uniform(0.3, 0.38) * r))
    for bx, by, br, bh in boulders:
        rocks = np.maximum(rocks, bump(X, Y, bx, by, br, bh))
        labels[region(bx, by, br + 0.1, wobble=0.05)] = ROCK
    features["rock_garden"] = {"centre": [round(gx_, 3), round(gy_, 3)], "radius": round(g_r, 3)}

    # --- mesa with a drivable ramp at each end along the route, steep side walls
    m_s, m_w = L * rng.uniform(0.49, 0.53), rng.uniform(-0.3, 0.3)
    m_h = rng.uniform(0.2, 0.24) * r
    ramp_deg = rng.uniform(11.0, 14.0)
    ramp_len = m_h / math.tan(math.radians(ramp_deg))
    top_half, half_w, wall = 0.45, rng.uniform(0.6, 0.75), m_h / math.tan(math.radians(40.0))
    f_s = np.clip((top_half + ramp_len - np.abs(S - m_s)) / ramp_len, 0.0, 1.0)
    f_w = np.clip((half_w + wall - np.abs(W - m_w)) / wall, 0.0, 1.0)
    mesa = m_h * np.minimum(f_s, f_w)
    labels[mesa > 0.005] = CONCRETE
    # damp the rolling relief to 20% over the mesa so its ramps keep their design slope (~1 deg)
    footprint = _blur((mesa > 0.0).astype(np.float64), 0.2 * cells)
    heights = heights * (1.0 - 0.8 * footprint)
    features["mesa"] = {
        "centre": [round(v, 3) for v in at(m_s, m_w)],
        "height": round(m_h, 4),
        "ramp_slope_deg": round(ramp_deg, 3),
        "ramp_length": round(ramp_len, 3),
        "top_length": 2 * top_half,
        "width": round(2 * half_w, 3),
    }

    # --- sand patch after the mesa (slightly sunken), and stone dust across the route
    sd_s = L * rng.uniform(0.35, 0.38)
    stone = region(*at(sd_s, rng.uniform(-0.3, 0.3)), rng.uniform(0.5, 0.6))
    labels[stone & (mesa <= 0.005) & ~garden] = STONE_DUST
    s_s = L * rng.uniform(0.73, 0.77)
    sand = region(*at(s_s, rng.uniform(-0.1, 0.1)), rng.uniform(0.75, 0.9))
    sand &= mesa <= 0.005
    labels[sand] = SAND
    heights -= 0.02 * r * _blur(sand.astype(np.float64), 0.1 * cells)
    features["sand"] = {"centre": [round(v, 3) for v in at(s_s, 0.0)]}

    # --- a lone boulder on the straight start-goal line, clear on both sides
    b_s = L * rng.uniform(0.86, 0.89)
    bx, by = at(b_s, rng.uniform(-0.05, 0.05))
    br, bh = rng.uniform(0.18, 0.24), rng.uniform(0.32, 0.4) * r
    rocks = np.maximum(rocks, bump(X, Y, bx, by, br, bh))
    labels[region(bx, by, br + 0.12, wobble=0.05)] = ROCK
    boulders.append((bx, by, br, bh))
    features["boulders"] = [[round(v, 3) for v in b] for b in boulders]

    # --- grassy mounds in the two off-route corners bring the relief towards max_relief
    base = heights + rocks + mesa
    base -= base.min()
    mounds = np.zeros_like(base)
    for k, corner in enumerate(((size, 0.0), (0.0, size))):
        cx = corner[0] + (0.6 if corner[0] == 0.0 else -0.6)
        cy = corner[1] + (0.6 if corner[1] == 0.0 else -0.6)
        sigma = rng.uniform(0.9, 1.1)
        hill = np.exp(-((X - cx) ** 2 + (Y - cy) ** 2) / (2 * sigma**2))
        local = float(base[hill > 0.95].mean())
        top = 0.97 * max_relief if k == 0 else rng.uniform(0.5, 0.8) * max_relief
        mounds = np.maximum(mounds, max(top - local, 0.0) * hill)
    labels[(mounds > 0.05 * max_relief) & (labels != ROCK)] = GRASS

    # flatten the start pad softly so the car starts level
    pad_w = _blur(pad.astype(np.float64), 0.1 * cells)
    start_level = float(np.mean(heights[pad]))
    heights = heights * (1 - pad_w) + start_level * pad_w

    total = heights + rocks + mesa + mounds
    total -= total.min()
    relief = float(total.max())
    if relief > max_relief:  # safety net: scale down (slopes become gentler, never steeper)
        total *= max_relief / relief
    start = (float(start_xy[0]), float(start_xy[1]), math.atan2(e[1], e[0]))
    goal = (float(goal_xy[0]), float(goal_xy[1]))
    return total.astype(np.float32), labels, start, goal, features


def make_mixed_course(seed: int = 0, *, size: float = 8.0, resolution: float = 0.05, max_relief: float = 0.7) -> Course:
    """A procedural mixed-terrain course like the paper's 8 x 8 m indoor testbed (Sec. VI-A).

    Layout along the diagonal from the start (near the (0, 0) corner, facing the goal) to the goal
    (near the opposite corner), with positions, sizes and heights drawn from ``seed``:

    * a flat concrete start pad;
    * a rock garden (radius 0.75-0.9 m) at about 20% of the way: small drivable rocks
      (1.5-4.5 cm) and two boulders (0.3-0.38 m, too tall to drive over), one on the route line,
      the other 0.5-0.6 m to one side, so the way round is on the other side;
    * a patch of stone dust, then a concrete mesa (0.2-0.24 m high, 0.9 m top, 1.2-1.5 m wide)
      reached by a ramp of 11-14 deg at each end along the route (the rolling relief is damped
      over it, so the ramps keep their slope to about 1 deg); its side walls are 40 deg (not
      drivable);
    * a slightly sunken sand patch (radius 0.75-0.9 m) at about 75%;
    * a lone boulder (0.32-0.4 m) on the straight start-goal line at about 87%, with clear
      ground on both sides;
    * grass, stone dust and concrete elsewhere (smooth random regions), gentle rolling relief
      (below 6 deg), and grassy mounds in the two off-route corners that bring the relief up to
      about ``max_relief``.

    Feature heights scale with ``max_relief / 0.7``. The generator retries (deterministically)
    until a drivable route exists; ``meta`` holds the route (``route``, ``route_length``,
    ``route_classes``), the feature positions and the settings.

    Args:
        seed: random seed; the same seed gives the same course.
        size: side of the square course [m].
        resolution: cell side [m].
        max_relief: upper bound of max(height) - min(height) [m].

    Raises:
        ValueError: an argument is out of range.
        RuntimeError: no draw with a drivable route was found (does not happen for the defaults).
    """
    if not (np.isfinite(max_relief) and max_relief > 0):
        raise ValueError(f"max_relief = {max_relief!r} must be > 0 m")
    if size < 4.0:
        raise ValueError(f"size = {size!r}: the mixed course needs at least 4 m")
    if resolution > 0.1:
        raise ValueError(f"resolution = {resolution!r}: the mixed course needs cells of at most 0.1 m")
    rng = np.random.default_rng(seed)
    for attempt in range(20):
        heights, labels, start, goal, features = _mixed_attempt(rng, size, resolution, max_relief)
        course = Course(f"mixed-{seed}", heights, labels, resolution, (0.0, 0.0), start, goal)
        route = find_route(course, stride=2)  # the grid these courses were generated with
        if route is not None:
            course.meta = _json_meta(
                {
                    "generator": "make_mixed_course",
                    "seed": seed,
                    "attempt": attempt,
                    "size": size,
                    "resolution": resolution,
                    "max_relief": max_relief,
                    "relief": round(float(heights.max() - heights.min()), 4),
                    "features": features,
                    **_route_summary(course, route),
                }
            )
            return course
    raise RuntimeError(f"make_mixed_course(seed={seed}): no draw with a drivable route in 20 attempts")


def default_course() -> Course:
    """The course a run uses when none is named: ``make_mixed_course(seed=0)``, named "default".

    Start (0.84, 0.73) m facing the goal (7.27, 7.16) m (yaw 45 deg; straight line 9.1 m, blocked
    by a 0.33 m boulder at (6.49, 6.33)). The drivable route (meta ``route``, about 9.9 m, about
    10 s at 1 m/s) skirts the 0.36 m boulder in the rock garden at (2.17, 2.20) on its left (a
    second one, 0.31 m, stands at (2.55, 1.73)), crosses stone dust and grass, climbs and descends
    the 0.23 m mesa centred at (4.12, 4.17) by its 12 deg ramps, crosses the sand patch at (5.7,
    5.6) and passes the lone boulder on its left onto grass at the goal.
    """
    course = make_mixed_course(seed=0)
    course.name = "default"
    return course


TRANSITION_SECTIONS = (4.0, 10.0)
"""x [m] where the rough middle section of :func:`transition_course` starts and ends: 6 m, longer
than a reactive switch takes to build up (its windows reach 4.5 s back), so the reactive
orchestrator has rough ground left to drive on once it has switched; the flat ground after it
(10 m on the default length) outlasts the 4.5 s until every window of the orchestrator starts
past the rough section again."""


TRANSITION2_SECTIONS = ((4.0, 10.0), (14.0, 20.0))
"""The two rough sections of the course ``transition2`` (:func:`load_course`): the transition
course with a second rough section of the same kind after 4 m of flat ground, so that what the
orchestrator learned on the first can be used before the second (proactive ADO without prior
knowledge can only anticipate terrain it has driven on: a window's error is known 4.5 s after
the window's start)."""
TRANSITION2_LENGTH = 30.0
"""Length of ``transition2`` [m]: 10 m of flat ground after the second section."""


def transition_course(
    seed: int = 0,
    *,
    length: float = 20.0,
    width: float = 3.0,
    resolution: float = 0.05,
    sections: Sequence[tuple[float, float]] = (TRANSITION_SECTIONS,),
    relief: float = 0.25,
    max_slope_deg: float = 15.0,
) -> Course:
    """Flat concrete, then a rough section (sand dunes strewn with rocks), then flat concrete again.

    The course for model switching (paper Sec. VI-C, Fig. 5): a strip along +x of ``length`` x
    ``width`` m. Outside the rough ``sections`` (default one, :data:`TRANSITION_SECTIONS`: x in
    [4, 10) m) the ground is flat concrete; inside them it is sand on smooth relief of at most
    ``relief`` m span and ``max_slope_deg`` slope, strewn with small drivable rocks
    (:data:`~ado_warp.terrain_courses.ROCK_SMALL_HEIGHT`, no large ones; their cells are rock),
    so the route along the centre line crosses slip, sinkage and bumps that a kinematic model
    cannot predict. The relief fades
    in and out over 0.3 m at the boundaries so the sections join without a step. Start at (0.5,
    width / 2) facing +x, goal at (length - 0.5, width / 2); ``meta["route"]`` is the centre line
    and ``meta["sections"]`` the boundaries, in order (x0, x1 of each section).

    Args:
        seed: random seed of the relief and rocks.
        length: course length along x [m]: at least 2 m past the last section.
        width: course width along y [m], at least 2.
        resolution: cell side [m].
        sections: the rough sections' (start, end) x [m], in order, not overlapping, at least
            1 m from the start.
        relief: height span of the rough relief [m], in (0, 1].
        max_slope_deg: steepest slope of the relief [deg], in (0, 30].
    """
    bounds = [(float(a), float(b)) for a, b in sections]
    last = max((b for _, b in bounds), default=0.0)
    if not (np.isfinite(length) and length >= last + 2.0) or not (np.isfinite(width) and width >= 2.0):
        raise ValueError(f"length = {length!r}, width = {width!r}: need at least {last + 2.0:g} m "
                         f"(2 m past the last rough section) and 2 m")
    if not bounds or any(not (1.0 <= a < b) for a, b in bounds) or any(b0 > a1 for (_, b0), (a1, _) in zip(bounds, bounds[1:])):
        raise ValueError(f"sections = {bounds!r}: need one or more (start, end) in order, 1 m <= start < end, "
                         f"not overlapping")
    if not (np.isfinite(relief) and 0.0 < relief <= 1.0) or not (np.isfinite(max_slope_deg) and 0.0 < max_slope_deg <= 30.0):
        raise ValueError(f"relief = {relief!r} m must lie in (0, 1] and max_slope_deg = {max_slope_deg!r} in (0, 30]")
    nx = int(round(length / resolution)) + 1
    ny = int(round(width / resolution)) + 1
    xs = np.arange(nx) * resolution
    ys = np.arange(ny) * resolution
    X, Y = np.meshgrid(xs, ys)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7411]))
    fade = np.zeros_like(X)
    rough = np.zeros(X.shape, bool)
    for x0, x1 in bounds:
        fade = np.maximum(fade, np.clip(np.minimum(X - x0, x1 - X) / 0.3, 0.0, 1.0))
        rough |= (X >= x0) & (X < x1)
    n = max(nx, ny)
    noise = smooth_noise(rng, n, rng.uniform(0.5, 0.8) / resolution)[:ny, :nx]
    noise = (noise - noise.min()) / max(float(np.ptp(noise)), 1e-9)
    relief_h = relief * noise
    gy, gx = np.gradient(relief_h, resolution)
    steepest = float(np.degrees(np.arctan(np.hypot(gx, gy).max())))
    if steepest > max_slope_deg:
        relief_h *= math.tan(math.radians(max_slope_deg)) / math.tan(math.radians(steepest))
    heights = relief_h * fade
    # small rocks only, with the rock-garden generator's heights and density
    small = np.zeros_like(X)
    cells = np.flatnonzero(rough)
    k = int(rng.poisson(ROCK_SMALL_DENSITY * cells.size * resolution**2))
    scatter_bumps(rng, X, Y, cells, k, (0.05, 0.12), ROCK_SMALL_HEIGHT, resolution, small)
    heights = heights + small * fade
    labels = np.where(rough, SAND, CONCRETE).astype(np.int32)
    labels[rough & (small > 0.01)] = ROCK
    start, goal = (0.5, (ny - 1) * resolution / 2, 0.0), ((nx - 1) * resolution - 0.5, (ny - 1) * resolution / 2)
    meta = {"generator": "transition_course", "seed": int(seed), "sections": [v for ab in bounds for v in ab], "rocks": k,
            "relief": float(np.ptp(relief_h)), "route": [list(start[:2]), list(goal)]}
    return Course("transition", heights.astype(np.float32), labels, resolution, (0.0, 0.0), start, goal, meta=meta)


def flat_course(label: int = CONCRETE, *, size: float = 4.0, resolution: float = 0.05) -> Course:
    """A flat square course of one terrain class, height 0.

    Start at (0.5, size / 2) facing +x, goal at (size - 0.5, size / 2).

    Args:
        label: terrain class index (:mod:`ado_warp.terrain_classes`).
        size: side [m].
        resolution: cell side [m].
    """
    if not (0 <= int(label) < NUM_CLASSES):
        raise ValueError(f"label = {label!r} must lie in [0, {NUM_CLASSES - 1}]")
    X, _, n = grid(size, resolution)
    if size < 1.5:
        raise ValueError(f"size = {size!r}: a flat course needs at least 1.5 m")
    from ado_warp.terrain_classes import CLASSES

    name = CLASSES[int(label)].name
    return Course(
        f"flat-{name}",
        np.zeros((n, n), np.float32),
        np.full((n, n), int(label), np.int32),
        resolution,
        (0.0, 0.0),
        (0.5, size / 2, 0.0),
        (size - 0.5, size / 2),
        meta={"generator": "flat_course", "label": name, "size": size, "resolution": resolution},
    )


def ramp_course(
    slope_deg: float,
    *,
    run_up: float = 1.5,
    ramp_length: float = 3.0,
    width: float = 2.0,
    resolution: float = 0.05,
    label: int = CONCRETE,
) -> Course:
    """Flat run-up along +x, then a constant incline to the end of the course.

    ``height(x, y) = tan(slope) * max(x - run_up, 0)`` exactly at every cell centre (``run_up``
    is snapped to a cell centre). Start at (0.5, width / 2) facing +x; goal 0.4 m before the top
    end of the ramp, on the centre line.

    Args:
        slope_deg: incline [deg], in [-30, 30] (negative: downhill).
        run_up: flat length before the incline [m].
        ramp_length: length of the incline along x [m].
        width: course width along y [m].
        resolution: cell side [m].
        label: terrain class of the whole course.
    """
    if not (np.isfinite(slope_deg) and -30.0 <= slope_deg <= 30.0):
        raise ValueError(f"slope_deg = {slope_deg!r} must lie in [-30, 30] deg")
    if run_up < 1.0 or ramp_length < 0.5 or width < 1.0:
        raise ValueError(f"run_up = {run_up}, ramp_length = {ramp_length}, width = {width}: need >= 1.0, 0.5, 1.0 m")
    if not (0 <= int(label) < NUM_CLASSES):
        raise ValueError(f"label = {label!r} must lie in [0, {NUM_CLASSES - 1}]")
    nx = int(round((run_up + ramp_length) / resolution)) + 1
    ny = int(round(width / resolution)) + 1
    x0 = round(run_up / resolution) * resolution
    xs = np.arange(nx, dtype=np.float64) * resolution
    row = math.tan(math.radians(slope_deg)) * np.maximum(xs - x0, 0.0)
    heights = np.repeat(row[None, :], ny, axis=0)
    length = (nx - 1) * resolution
    w = (ny - 1) * resolution
    return Course(
        f"ramp-{slope_deg:g}deg",
        heights,
        np.full((ny, nx), int(label), np.int32),
        resolution,
        (0.0, 0.0),
        (0.5, w / 2, 0.0),
        (length - 0.4, w / 2),
        meta={"generator": "ramp_course", "slope_deg": float(slope_deg), "ramp_start_x": x0, "resolution": resolution},
    )


# ----------------------------------------------------------------------------------------------
# files


_COURSE_KEYS = ("version", "name", "heights", "labels", "resolution", "origin", "start", "goal", "meta")


def save_course(course: Course, path: str | Path) -> Path:
    """Write a course to ``path`` (``.npz`` appended if missing); :func:`load_course` reads it back exactly.

    Returns:
        The path written.

    Raises:
        ValueError: ``course.meta`` is not JSON-serialisable.
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    try:
        meta = json.dumps(course.meta)
    except (TypeError, ValueError) as e:
        raise ValueError(f"course {course.name!r}: meta must be JSON-serialisable ({e})") from None
    np.savez_compressed(
        path,
        version=np.int32(COURSE_FILE_VERSION),
        name=np.str_(course.name),
        heights=course.heights,
        labels=course.labels,
        resolution=np.float64(course.resolution),
        origin=np.asarray(course.origin, np.float64),
        start=np.asarray(course.start, np.float64),
        goal=np.asarray(course.goal, np.float64),
        meta=np.str_(meta),
    )
    return path


def _load_course_file(path: Path) -> Course:
    def bad(e: Exception) -> ValueError:
        # NumPy's text for these suggests loading pickles unsafely: say what is wrong with the file instead.
        if "contains pickled" in str(e):
            why = "it is not a NumPy .npz archive (no zip or .npy header: damaged, truncated or another format)"
        elif "pickle" in str(e):
            why = "it holds Python object arrays, which a course file never has"
        else:
            why = f"{type(e).__name__}: {e}" if not isinstance(e, ValueError) else str(e)
            return ValueError(f"{path}: not a valid course file ({why})")
        return ValueError(f"{path}: not a valid course file: {why}; write course files with save_course")

    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _COURSE_KEYS if k not in z.files]
            if missing:
                raise ValueError(f"{path}: not a saved course (missing {missing})")
            version = int(z["version"])
            if version != COURSE_FILE_VERSION:
                raise ValueError(f"{path}: course file version {version}, this reader knows {COURSE_FILE_VERSION}")
            return Course(
                str(z["name"]),
                z["heights"],
                z["labels"],
                float(z["resolution"]),
                tuple(z["origin"].tolist()),
                tuple(z["start"].tolist()),
                tuple(z["goal"].tolist()),
                meta=json.loads(str(z["meta"])),
            )
    except ValueError as e:
        if str(path) in str(e):
            raise
        raise bad(e) from None
    except Exception as e:  # zipfile.BadZipFile, OSError, EOFError for corrupt files
        raise bad(e) from None


def load_course(
    spec: str | Path, *, seed: int = 0, pair: int | None = None, size: float | None = None, max_relief: float | None = None
) -> Course:
    """Resolve a course name or path.

    Args:
        spec: "default", "mixed" (``make_mixed_course(seed)``), "transition" (``transition_course(seed)``), "transition2" (the
            same with two rough sections, :data:`TRANSITION2_SECTIONS`), "flat" (concrete), "ramp"
            (10 deg), a saved course ``.npz`` or a Verti-Bench world folder.
        seed: seed for "mixed", "transition" and "transition2".
        pair, size, max_relief: :func:`load_verti_bench` settings (None: its defaults); only for
            a Verti-Bench world folder.

    Raises:
        ValueError: unknown name (lists the known ones), a corrupt file (names it), or a
            Verti-Bench setting given for another course (names it).
        FileNotFoundError: a path that does not exist (names it).
    """
    s = str(spec)
    vb = {k: v for k, v in (("pair", pair), ("size", size), ("max_relief", max_relief)) if v is not None}
    if vb and not Path(s).is_dir():
        given = ", ".join(f"{k} = {v!r}" for k, v in vb.items())
        raise ValueError(f"{given}: only for a Verti-Bench world folder, not course {s!r}")
    if s == "default":
        return default_course()
    if s == "mixed":
        return make_mixed_course(seed)
    if s == "flat":
        return flat_course()
    if s == "transition":
        return transition_course(seed)
    if s == "transition2":
        c = transition_course(seed, length=TRANSITION2_LENGTH, sections=TRANSITION2_SECTIONS)
        return dataclasses.replace(c, name="transition2")
    if s == "ramp":
        return ramp_course(10.0)
    path = Path(s)
    if path.is_dir():
        return load_verti_bench(path, **vb)
    if path.is_file():
        if path.suffix != ".npz":
            raise ValueError(f"course file {path}: expected a .npz saved by save_course")
        return _load_course_file(path)
    looks_like_path = path.suffix == ".npz" or "/" in s or "\\" in s
    if looks_like_path:
        raise FileNotFoundError(
            f"course {s!r}: no such .npz file or Verti-Bench world folder ({path}); known names: {list(KNOWN_COURSES)}"
        )
    raise ValueError(f"unknown course {s!r}; known names: {list(KNOWN_COURSES)}, or a .npz path or a Verti-Bench world folder")
