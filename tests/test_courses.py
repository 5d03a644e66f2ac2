"""Procedural courses, the small test courses, the loaders and the course file format."""

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from ado_warp.course import Course
from ado_warp.courses import (
    KNOWN_COURSES,
    default_course,
    drivable_mask,
    find_route,
    flat_course,
    load_course,
    load_verti_bench,
    make_mixed_course,
    ramp_course,
    save_course,
    verti_bench_pair_count,
)
from ado_warp.routes import CAR_HALF_DIAGONAL, NO_ROUTE_CODES, ROUTE_BORDER, no_route_reason
from ado_warp.terrain_classes import CLASSES, CONCRETE, GRASS, NUM_CLASSES, ROCK, SAND, STONE_DUST
from ado_warp.terrain_courses import ROCK_LARGE_HEIGHT, ROCK_SMALL_HEIGHT, TERRAIN_MAX_SLOPE_DEG, make_terrain_course
from ado_warp.verti_bench import VERTI_BENCH_LABELS, VERTI_BENCH_TO_CLASS

VERTI_BENCH = Path(__file__).resolve().parents[2] / "shared" / "data" / "verti_bench"
F32_TOL = 1e-6  # m: heights are stored as float32 (7 digits on values below 1 m)


def _same_course(a: Course, b: Course) -> bool:
    return (
        a.name == b.name
        and np.array_equal(a.heights, b.heights)
        and np.array_equal(a.labels, b.labels)
        and a.resolution == b.resolution
        and a.origin == b.origin
        and a.start == b.start
        and a.goal == b.goal
        and json.dumps(a.meta, sort_keys=True) == json.dumps(b.meta, sort_keys=True)
    )


# ----------------------------------------------------------------------------------------------
# mixed course


def test_mixed_course_is_deterministic():
    assert _same_course(make_mixed_course(3), make_mixed_course(3))
    assert not np.array_equal(make_mixed_course(3).heights, make_mixed_course(4).heights)


@pytest.mark.parametrize("seed", [0, 1, 2, 5])
def test_mixed_course_layout(seed):
    c = make_mixed_course(seed)
    assert c.shape == (161, 161) and c.resolution == 0.05 and c.extent == (0.0, 8.0, 0.0, 8.0)
    relief = float(np.ptp(c.heights))
    assert 0.5 < relief <= 0.7 + F32_TOL
    # every testbed class covers a real share of the course
    share = np.bincount(c.labels.ravel(), minlength=NUM_CLASSES) / c.labels.size
    for cls in (CONCRETE, GRASS, STONE_DUST, SAND, ROCK):
        assert share[cls] > 0.01, CLASSES[cls].name
    # start near the (0, 0) corner facing the goal near the opposite one
    sx, sy, syaw = c.start
    gx, gy = c.goal
    assert sx < 1.2 and sy < 1.2 and gx > 6.8 and gy > 6.8
    assert syaw == pytest.approx(math.atan2(gy - sy, gx - sx))
    # a drivable route, a bit longer than the straight line (which a boulder blocks), with variety
    straight = math.hypot(gx - sx, gy - sy)
    assert straight < c.meta["route_length"] < 1.3 * straight
    assert len(c.meta["route_classes"]) >= 3
    bx, by, br, bh = c.meta["features"]["boulders"][-1]
    t = ((bx - sx) * (gx - sx) + (by - sy) * (gy - sy)) / straight**2
    off_line = abs((bx - sx) * (gy - sy) - (by - sy) * (gx - sx)) / straight
    assert 0 < t < 1 and off_line < 0.1 and bh > 0.2  # too tall for the 0.11 m ground clearance
    # gentle start pad: level within 2 cm under the car
    iy, ix = c.cell(sx, sy)
    pad = c.heights[iy - 5 : iy + 6, ix - 5 : ix + 6]
    assert np.ptp(pad) < 0.02


def test_mixed_course_ramp_slope():
    c = make_mixed_course(0)
    mesa = c.meta["features"]["mesa"]
    assert 11.0 <= mesa["ramp_slope_deg"] <= 14.0
    # slope along the route on the ramp, halfway up: (height rise) / (run) over 0.2 m
    cx, cy = mesa["centre"]
    sx, sy, yaw = c.start
    e = np.array([math.cos(yaw), math.sin(yaw)])
    d_mid = mesa["top_length"] / 2 + mesa["ramp_length"] / 2  # from the mesa centre to the ramp middle
    p = np.array([cx, cy]) - d_mid * e
    h0, h1 = c.height_at(*(p - 0.1 * e)), c.height_at(*(p + 0.1 * e))
    # the rolling relief is damped to 20% over the mesa: within 1 deg of the design slope
    assert math.degrees(math.atan((h1 - h0) / 0.2)) == pytest.approx(mesa["ramp_slope_deg"], abs=1.0)


def test_mixed_course_relief_bound_scales():
    c = make_mixed_course(1, max_relief=0.4)
    assert np.ptp(c.heights) <= 0.4 + F32_TOL
    assert c.meta["max_relief"] == 0.4


def test_mixed_course_bad_arguments():
    with pytest.raises(ValueError, match="max_relief"):
        make_mixed_course(0, max_relief=-1.0)
    with pytest.raises(ValueError, match="size"):
        make_mixed_course(0, size=2.0)


def test_default_course():
    c = default_course()
    assert c.name == "default"
    m = make_mixed_course(0)
    assert np.array_equal(c.heights, m.heights) and c.start == m.start
    # 10-15 s at ~1 m/s
    assert 9.0 < c.meta["route_length"] < 13.0


def test_find_route_none_when_walled_off():
    c = flat_course(CONCRETE, size=4.0)
    heights = c.heights.copy()
    heights[:, 38:42] = 0.5  # a wall across the course
    walled = Course("walled", heights, c.labels, c.resolution, c.origin, c.start, c.goal)
    assert find_route(walled) is None
    assert find_route(c) is not None


# ----------------------------------------------------------------------------------------------
# small courses


def test_flat_course():
    c = flat_course(SAND, size=3.0)
    assert np.all(c.heights == 0) and np.all(c.labels == SAND)
    assert c.extent == (0.0, 3.0, 0.0, 3.0)
    assert c.contains(*c.start[:2]) and c.contains(*c.goal)
    assert c.start[2] == 0.0 and c.goal[1] == c.start[1]


@pytest.mark.parametrize("slope_deg", [5.0, 10.0, 15.0, -8.0])
def test_ramp_course_slope_exact(slope_deg):
    c = ramp_course(slope_deg, run_up=1.5, ramp_length=3.0)
    x0 = c.meta["ramp_start_x"]
    assert x0 == pytest.approx(1.5)
    xs = c.origin[0] + np.arange(c.shape[1]) * c.resolution
    expected = math.tan(math.radians(slope_deg)) * np.maximum(xs - x0, 0.0)
    # every row is the analytic profile: flat run-up, then tan(slope) * (x - x0)
    assert np.abs(c.heights - expected[None, :]).max() < F32_TOL
    rise = c.heights[0, -1] - c.heights[0, int(round(x0 / c.resolution))]
    assert math.degrees(math.atan(rise / (xs[-1] - x0))) == pytest.approx(slope_deg, abs=1e-4)
    assert c.start[0] < x0 < c.goal[0]


def test_ramp_course_bad_slope():
    with pytest.raises(ValueError, match="slope_deg"):
        ramp_course(45.0)


# ----------------------------------------------------------------------------------------------
# files and names


def test_save_load_round_trip(tmp_path):
    c = make_mixed_course(2)
    path = save_course(c, tmp_path / "course")
    assert path.suffix == ".npz" and path.is_file()
    back = load_course(str(path))
    assert _same_course(c, back)
    assert back.heights.dtype == np.float32 and back.labels.dtype == np.int32


def test_load_course_names():
    assert load_course("default").name == "default"
    assert load_course("mixed", seed=4).name == "mixed-4"
    assert load_course("flat").name.startswith("flat")
    assert load_course("ramp").meta["slope_deg"] == 10.0


def test_load_course_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown course 'hills'") as e:
        load_course("hills")
    for name in KNOWN_COURSES:
        assert name in str(e.value)
    missing = tmp_path / "nope.npz"
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        load_course(str(missing))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="bad.npz"):
        load_course(str(bad))
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(ValueError, match="other.npz.*missing"):
        load_course(str(other))
    txt = tmp_path / "course.txt"
    txt.write_text("hello")
    with pytest.raises(ValueError, match="course.txt"):
        load_course(str(txt))


# ----------------------------------------------------------------------------------------------
# Verti-Bench


def _write_world(folder: Path, *, n: int = 33, half: float = 16.0, hmax: float = 8.0) -> dict:
    """A synthetic Verti-Bench world: height rises along +x, labels change along +y (image row 0 = +y)."""
    folder.mkdir(parents=True)
    col = np.linspace(0, 255, n).round().astype(np.uint8)
    img = np.repeat(col[None, :], n, axis=0)
    cv2.imwrite(str(folder / "height.bmp"), img)
    labels = np.zeros((n, n), np.int32)
    labels[: n // 2, :] = VERTI_BENCH_LABELS.index("sand")  # top rows of the image = north = +y
    labels[n // 2 :, :] = VERTI_BENCH_LABELS.index("grass")
    np.save(folder / "labels.npy", labels)
    obst = img.copy()
    obst[n // 2, n // 4] = 255  # one rock at image row n//2, column n//4
    cv2.imwrite(str(folder / "obstacles.bmp"), obst)
    cfg = {
        "terrain": {"length": half, "width": half, "max_height": hmax, "min_height": 0.0, "difficulty": "low"},
        "positions": [{"start": [-12.0, -12.0, 1.0], "goal": [12.0, 12.0, 1.0]}],
    }
    (folder / "config.yaml").write_text(yaml.safe_dump(cfg))
    return {"n": n, "half": half, "hmax": hmax}


def test_verti_bench_conventions(tmp_path):
    info = _write_world(tmp_path / "007")
    n, half = info["n"], info["half"]
    c = load_verti_bench(tmp_path / "007", size=8.0, max_relief=0.7)
    assert c.name == "verti-bench-007" and c.shape == (n, n)
    assert c.extent == pytest.approx((0.0, 8.0, 0.0, 8.0))
    scale = 8.0 / (2 * half)
    assert c.meta["scale_xy"] == pytest.approx(scale)
    # source relief 8 m; 8 * 0.25 = 2 m > 0.7 m, so compressed to 0.7 m
    assert c.meta["scale_z"] == pytest.approx(0.7 / 8.0)
    assert np.ptp(c.heights) <= 0.7 + F32_TOL
    # height rises along +x
    assert c.heights[3, 0] == pytest.approx(0.0, abs=F32_TOL) and c.heights[3, -1] == pytest.approx(0.7, abs=F32_TOL)
    # image row 0 (sand) is the north edge: high y in the course
    assert c.label_at(4.0, 7.9) == VERTI_BENCH_TO_CLASS["sand"] == SAND
    assert c.label_at(4.0, 0.1) == VERTI_BENCH_TO_CLASS["grass"] == GRASS
    # the rock: image (row n//2, col n//4) -> course iy = n - 1 - n//2, ix = n//4, raised and labelled
    iy, ix = n - 1 - n // 2, n // 4
    assert c.labels[iy, ix] == ROCK
    assert c.heights[iy, ix] - c.heights[iy, ix + 1] > 0.1
    # start/goal scaled from [-12, 12] in a [-16, 16] world: (-12 + 16) * 0.25 = 1.0, (12 + 16) * 0.25 = 7.0
    assert c.start[:2] == pytest.approx((1.0, 1.0)) and c.goal == pytest.approx((7.0, 7.0))
    assert c.start[2] == pytest.approx(math.pi / 4)


def test_verti_bench_keeps_true_slopes_when_relief_is_small(tmp_path):
    _write_world(tmp_path / "w", hmax=1.0)
    c = load_verti_bench(tmp_path / "w")
    assert c.meta["scale_z"] == pytest.approx(c.meta["scale_xy"])  # 1 m * 0.25 = 0.25 m <= 0.7 m


def test_verti_bench_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no_world"):
        load_verti_bench(tmp_path / "no_world")
    _write_world(tmp_path / "a")
    (tmp_path / "a" / "labels.npy").unlink()
    with pytest.raises(FileNotFoundError, match="labels.npy"):
        load_verti_bench(tmp_path / "a")
    _write_world(tmp_path / "b")
    (tmp_path / "b" / "height.bmp").write_bytes(b"BM garbage")
    with pytest.raises(ValueError, match="height.bmp"):
        load_verti_bench(tmp_path / "b")
    _write_world(tmp_path / "c")
    (tmp_path / "c" / "config.yaml").write_text("terrain: [unclosed")
    with pytest.raises(ValueError, match="config.yaml"):
        load_verti_bench(tmp_path / "c")
    _write_world(tmp_path / "d")
    (tmp_path / "d" / "labels.npy").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="labels.npy"):
        load_verti_bench(tmp_path / "d")
    _write_world(tmp_path / "e")
    with pytest.raises(ValueError, match="pair = 3"):
        load_verti_bench(tmp_path / "e", pair=3)
    # a Verti-Bench folder through load_course
    assert load_course(str(tmp_path / "e")).name == "verti-bench-e"


def test_verti_bench_real_world():
    world = VERTI_BENCH / "worlds" / "001"
    if not world.is_dir():
        pytest.skip(f"Verti-Bench data not found at {VERTI_BENCH}")
    cfg = yaml.safe_load((world / "config.yaml").read_text())
    c = load_verti_bench(world, pair=1)
    assert c.shape == (129, 129) and c.extent == pytest.approx((0.0, 8.0, 0.0, 8.0))
    assert np.ptp(c.heights) <= 0.7 + F32_TOL
    half = cfg["terrain"]["length"]
    scale = 8.0 / (2 * half)
    assert c.meta["scale_xy"] == pytest.approx(scale)
    assert c.meta["scale_z"] <= scale + 1e-12
    # start/goal of pair 1, scaled
    p = cfg["positions"][1]
    assert c.start[:2] == pytest.approx(((p["start"][0] + half) * scale, (p["start"][1] + half) * scale))
    assert c.goal == pytest.approx(((p["goal"][0] + half) * scale, (p["goal"][1] + half) * scale))
    # every listed rock lies on (or next to) a raised rock cell
    assert c.meta["rock_cells"] > 0
    for rock in cfg["obstacles"]["rocks"]:
        x, y = (rock["position"]["x"] + half) * scale, (rock["position"]["y"] + half) * scale
        iy, ix = c.cell(x, y)
        assert (c.labels[max(iy - 1, 0) : iy + 2, max(ix - 1, 0) : ix + 2] == ROCK).any(), rock
    # texture patches' terrain types agree with the mapped labels at their centres
    agree = 0
    for t in cfg["textures"]:
        x, y = (t["center_position"]["x"] + half) * scale, (t["center_position"]["y"] + half) * scale
        agree += c.label_at(x, y) in (VERTI_BENCH_TO_CLASS[t["terrain_type"]], ROCK)
    assert agree == len(cfg["textures"])
    assert set(np.unique(c.labels)) <= set(range(NUM_CLASSES))


# ----------------------------------------------------------------------------------------------
# single-class terrain courses (dynamics data set)


def _slope_deg(h: np.ndarray, res: float) -> np.ndarray:
    gy, gx = np.gradient(h.astype(np.float64), res)
    return np.degrees(np.arctan(np.hypot(gx, gy)))


def test_terrain_course_is_deterministic():
    a = make_terrain_course("sand", relief=0.3, seed=4, size=5.0)
    b = make_terrain_course(SAND, relief=0.3, seed=4, size=5.0)  # by index, the same course
    assert _same_course(a, b)
    assert not np.array_equal(a.heights, make_terrain_course("sand", relief=0.3, seed=5, size=5.0).heights)
    assert not np.array_equal(a.labels, make_terrain_course("grass", relief=0.3, seed=4, size=5.0).labels)
    assert a.name == "terrain-sand-r0.30-s4"


@pytest.mark.parametrize("label", [c.name for c in CLASSES])
@pytest.mark.parametrize("relief", [0.0, 0.2, 0.5])
def test_terrain_course_relief_and_slope_bounds(label, relief):
    c = make_terrain_course(label, relief=relief, seed=1)
    assert c.shape == (161, 161) and c.extent == pytest.approx((0.0, 8.0, 0.0, 8.0))
    smooth = c.labels != ROCK  # rocks sit on rock cells only: elsewhere the surface is the smooth relief
    assert np.ptp(c.heights[smooth]) <= relief + F32_TOL
    assert c.meta["relief"] <= relief + 1e-4 and c.meta["max_slope_deg"] <= TERRAIN_MAX_SLOPE_DEG + 1e-6
    # slope of the smooth relief on cells whose neighbours are not rock either
    interior = cv2.erode(smooth.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert _slope_deg(c.heights, c.resolution)[interior].max() <= TERRAIN_MAX_SLOPE_DEG + 0.05  # float32 heights
    if relief == 0.0:
        assert np.all(c.heights[smooth] == 0.0)
    elif relief >= 0.2:
        assert c.meta["relief"] >= 0.5 * relief  # the slope cap trims, it does not flatten
    # rocks add at most the large-rock height on top of the relief
    assert np.ptp(c.heights) <= relief + ROCK_LARGE_HEIGHT[1] + F32_TOL
    # the dominant class keeps most of the area, and there are patches of others
    share = c.meta["class_share"]
    assert share[label] > 0.6 and len(share) >= 2
    # start and goal on drivable cells
    ok = drivable_mask(c)
    assert ok[c.cell(*c.start[:2])] and ok[c.cell(*c.goal)]


def test_terrain_course_rock_garden():
    flat = make_terrain_course("rock", relief=0.0, seed=2)
    bumps = flat.heights[flat.labels == ROCK]
    assert flat.meta["rocks"]["small"] > 200 and flat.meta["rocks"]["large"] >= 1
    assert (bumps > ROCK_SMALL_HEIGHT[0]).mean() > 0.05  # many bumps of 2 cm and more
    assert bumps.max() <= ROCK_LARGE_HEIGHT[1] + F32_TOL
    assert bumps.max() > ROCK_SMALL_HEIGHT[1]  # plus some larger ones
    # drivable: the small rocks leave most of the garden open and a route exists
    assert drivable_mask(flat).mean() > 0.5 and flat.meta["route"] is not None


def test_terrain_course_routes():
    for label in ("concrete", "mud"):
        c = make_terrain_course(label, relief=0.3, seed=0)
        route = c.meta["route"]
        assert route is not None and route[0] == pytest.approx(list(c.start[:2]), abs=1e-3)
        assert c.meta["route_length"] > 0.5 * 8.0  # start and goal lie across the centre


def test_terrain_course_bad_arguments():
    with pytest.raises(ValueError, match="unknown terrain class"):
        make_terrain_course("lava", relief=0.1, seed=0)
    with pytest.raises(ValueError, match="label"):
        make_terrain_course(NUM_CLASSES, relief=0.1, seed=0)
    with pytest.raises(ValueError, match="relief"):
        make_terrain_course("sand", relief=-0.1, seed=0)
    with pytest.raises(ValueError, match="size"):
        make_terrain_course("sand", relief=0.1, seed=0, size=1.0)
    with pytest.raises(ValueError, match="resolution"):
        make_terrain_course("sand", relief=0.1, seed=0, resolution=0.2)


def test_drivable_mask_matches_find_route():
    c = flat_course(size=4.0)
    ok = drivable_mask(c)
    b = int(math.ceil(0.35 / c.resolution))  # ROUTE_BORDER in cells
    assert not ok[:b].any() and not ok[:, -b:].any() and ok[b:-b, b:-b].all()
    # a wall across the course: its cells are blocked and there is no route
    h = np.zeros_like(c.heights)
    h[:, 38:42] = 0.5
    walled = Course("walled", h, c.labels, c.resolution, c.origin, c.start, c.goal)
    assert not drivable_mask(walled)[:, 38:42].any() and find_route(walled) is None


# ----------------------------------------------------------------------------------------------
# route search on the full grid, start/goal near the edge, Verti-Bench pairs


def _with(c: Course, heights=None, start=None, goal=None) -> Course:
    """``c`` with other heights, start (x, y, yaw) or goal (x, y)."""
    return Course(c.name, c.heights if heights is None else heights, c.labels, c.resolution, c.origin,
                  c.start if start is None else start, c.goal if goal is None else goal)  # fmt: skip


def _connected(ok: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    """Reference: cells a and b in one 8-connected component of ``ok`` (a and b forced free)."""
    ok = ok.copy()
    ok[a] = ok[b] = True
    _, lab = cv2.connectedComponents(ok.astype(np.uint8), connectivity=8)
    return lab[a] == lab[b]


def _assert_valid_route(c: Course, route) -> None:
    """Route joins start and goal through 8-neighbouring drivable cells of the full grid."""
    assert route[0] == pytest.approx(c.start[:2]) and route[-1] == pytest.approx(c.goal)
    cells = [c.cell(x, y) for x, y in route]
    steps = np.abs(np.diff(np.array(cells), axis=0))
    assert steps.max() == 1  # 8-neighbours, no jumps
    ok = drivable_mask(c)
    assert all(ok[iy, ix] for iy, ix in cells[1:-1])


def _gap_course() -> Course:
    """A 4 m flat course walled off at x = 1.9-2.05 m except for a 17-cell (0.85 m) gap in the wall."""
    c = flat_course(size=4.0)  # 81 x 81 cells of 0.05 m, start (0.5, 2.0), goal (3.5, 2.0)
    h = np.zeros_like(c.heights)
    h[:, 38:42] = 0.5
    h[32:49, 38:42] = 0.0  # rows 32..48 open
    return _with(c, heights=h)


def test_find_route_uses_the_full_grid():
    # After the 0.09 m step test (5 x 5 window) and the 0.22 m inflation only one cell of column 40
    # is drivable in the gap: a one-cell passage, which no aligned 2 x 2 block of a stride-2 grid holds.
    c = _gap_course()
    ok = drivable_mask(c)
    assert ok[:, 40].sum() == 1
    assert _connected(ok, c.cell(*c.start[:2]), c.cell(*c.goal))
    assert find_route(c, stride=2) is None  # the coarse grid closes the passage (the old default)
    route = find_route(c)
    assert route is not None
    _assert_valid_route(c, route)
    passage = [iy for iy, ix in (c.cell(x, y) for x, y in route) if ix == 40]
    assert passage and all(ok[iy, 40] for iy in passage)
    assert no_route_reason(c) is None
    with pytest.raises(ValueError, match="stride = 0"):
        find_route(c, stride=0)


def test_find_route_start_in_edge_strip_where_the_car_fits():
    c = flat_course(size=4.0)
    # 0.30 m from the west edge: inside the 0.35 m strip, but beyond the 0.287 m half-diagonal
    # (0.5 * hypot(0.50, 0.28) = 0.2865 m), so the car fits; the goal likewise at the east edge.
    inside = _with(c, start=(0.30, 2.0, 0.0), goal=(3.70, 2.0))
    assert CAR_HALF_DIAGONAL == pytest.approx(0.2865, abs=1e-4) and ROUTE_BORDER == 0.35
    route = find_route(inside, stride=1)
    assert route is not None
    # the car never gets closer to the edge than its half-diagonal along the route
    assert min(min(x, y, 4.0 - x, 4.0 - y) for x, y in route) >= CAR_HALF_DIAGONAL - 1e-9
    # 0.25 m from the edge the car does not fit: no route, and the reason says so
    outside = _with(c, start=(0.25, 2.0, 0.0))
    assert find_route(outside) is None
    code, why = no_route_reason(outside)
    assert code == "edge" and "0.25 m from the course edge" in why and "start" in why


def test_no_route_reasons_on_small_courses():
    c = flat_course(size=4.0)
    wall = np.zeros_like(c.heights)
    wall[:, 38:42] = 0.5  # a wall across the course: slopes and a step
    code, why = no_route_reason(_with(c, heights=wall))
    assert code == "enclosed_slope_step" and "cut off" in why
    # a rock ring (0.15 m step, no long slope) around the goal encloses it
    yy, xx = np.mgrid[0:81, 0:81] * c.resolution
    ring = np.abs(np.hypot(xx - 3.0, yy - 2.0) - 0.6) < 0.05
    code, why = no_route_reason(_with(c, heights=np.where(ring, 0.15, 0.0).astype(np.float32), goal=(3.0, 2.0)))
    assert code in ("enclosed_step", "enclosed_slope_step") and why.startswith("the goal's drivable region")
    # a start on a 0.35 m rock (0.15 m high): its cell is blocked and no neighbour is drivable
    block = np.zeros_like(c.heights)
    block[37:44, 7:14] = 0.15  # the start cell (row 40, column 10) in the middle
    code, why = no_route_reason(_with(c, heights=block, start=(0.5, 2.0, 0.0)))
    assert code == "start_blocked" and "start (0.50, 2.00)" in why
    assert no_route_reason(c) is None and set(NO_ROUTE_CODES) >= {"edge", "start_blocked", "enclosed_step"}


def test_global_route_error_says_why():
    from ado_warp.courses import global_route

    c = flat_course(size=4.0)
    wall = np.zeros_like(c.heights)
    wall[:, 38:42] = 0.5
    with pytest.raises(ValueError, match="no drivable route.*cut off.*enclosed_slope_step"):
        global_route(_with(c, heights=wall))
    assert global_route(_gap_course()).shape[1] == 2  # found on the full grid


def _benchmark_world(folder: Path) -> Path:
    """A 129 x 129 world like the benchmark's: 64.5 m half-side, ten pairs on a 60 m circle."""
    _write_world(folder, n=129, half=64.5, hmax=8.0)
    cfg = yaml.safe_load((folder / "config.yaml").read_text())
    a = np.radians(36.0 * np.arange(10))  # pair k: start at angle 36 k deg, goal opposite (as in the benchmark)
    cfg["positions"] = [
        {"start": [60.0 * math.cos(t), 60.0 * math.sin(t), 1.0], "goal": [-60.0 * math.cos(t), -60.0 * math.sin(t), 1.0]}
        for t in a.tolist()
    ]
    (folder / "config.yaml").write_text(yaml.safe_dump(cfg))
    return folder


def test_verti_bench_pair_near_the_edge_moves_inward(tmp_path):
    world = _benchmark_world(tmp_path / "w")
    assert verti_bench_pair_count(world) == 10
    # pair 0: start (60, 0) m -> (60 + 64.5) * 8 / 129 = 7.7209 m, 0.2791 m from the east edge
    raw = load_verti_bench(world, pair=0, move_from_edge=False)
    assert raw.start[0] == pytest.approx(124.5 * 8 / 129) and raw.meta["moved"] == {}
    assert find_route(raw) is None and no_route_reason(raw)[0] == "edge"
    c = load_verti_bench(world, pair=0)
    ok = drivable_mask(c)
    for name, p, old in (("start", c.start[:2], (124.5 * 8 / 129, 4.0)), ("goal", c.goal, (4.5 * 8 / 129, 4.0))):
        m = c.meta["moved"][name]
        assert m["from"] == pytest.approx(old) and m["to"] == pytest.approx(p)
        assert ok[c.cell(*p)] and min(p[0], p[1], 8.0 - p[0], 8.0 - p[1]) >= ROUTE_BORDER
        assert m["shift"] == pytest.approx(math.hypot(p[0] - old[0], p[1] - old[1])) and m["shift"] < 0.2
    assert len(c.meta["notes"]) == 2 and "edge strip" in c.meta["notes"][0]
    assert c.start[2] == pytest.approx(math.atan2(c.goal[1] - c.start[1], c.goal[0] - c.start[0]))
    _assert_valid_route(c, find_route(c))
    # pair 1 lies 0.99 m inside the edge: not moved
    p1 = load_verti_bench(world, pair=1)
    assert p1.meta["moved"] == {} and p1.meta["notes"] == []


def test_verti_bench_pair_and_scale_errors(tmp_path):
    world = _benchmark_world(tmp_path / "w")
    with pytest.raises(ValueError, match=r"pair = 10 out of range.*10 start/goal pairs \(valid: 0..9\)"):
        load_verti_bench(world, pair=10)
    with pytest.raises(ValueError, match=r"pair = -1 out of range.*valid: 0..9"):
        load_course(str(world), pair=-1)
    with pytest.raises(ValueError, match="pair = '2' must be an integer"):
        load_verti_bench(world, pair="2")
    bad = (
        ({"size": 0.0}, r"size = 0.0 must lie in \[2, 1000\] m"),
        ({"size": float("nan")}, "size = nan"),
        ({"max_relief": 0.0}, r"max_relief = 0.0 must lie in \(0, 10\] m"),
        ({"rock_height": -0.1}, "rock_height = -0.1"),
    )
    for kw, match in bad:
        with pytest.raises(ValueError, match=match):
            load_verti_bench(world, **kw)
    with pytest.raises(ValueError, match="pair = 1: only for a Verti-Bench world folder"):
        load_course("flat", pair=1)
    c = load_course(str(world), pair=3, size=6.45, max_relief=0.5)
    assert c.meta["pair"] == 3 and c.extent == pytest.approx((0.0, 6.45, 0.0, 6.45)) and np.ptp(c.heights) <= 0.5 + F32_TOL


def test_verti_bench_worlds_every_pair():
    """Every pair of every 4th world of the data folder: a route exactly where the full grid
    connects start and goal (reference: cv2 connected components of ``drivable_mask``), and a
    stated reason everywhere else; pairs 0 and 5 (0.28 m from the edge) are moved inward and work."""
    import collections

    worlds = sorted(p for p in (VERTI_BENCH / "worlds").glob("[0-9]*") if p.is_dir())[::4] if VERTI_BENCH.is_dir() else []
    if not worlds:
        pytest.skip(f"Verti-Bench data not found at {VERTI_BENCH}")
    codes, by_pair, fine_only = collections.Counter(), collections.defaultdict(dict), 0
    for world in worlds:
        for pair in range(verti_bench_pair_count(world)):
            c = load_verti_bench(world, pair=pair)
            s, g = c.cell(*c.start[:2]), c.cell(*c.goal)
            route, why = find_route(c), no_route_reason(c)
            connected = _connected(drivable_mask(c), s, g)
            assert (route is not None) == connected == (why is None), (world.name, pair, why)
            by_pair[pair][world.name] = route is not None
            if route is not None:
                _assert_valid_route(c, route)
                fine_only += find_route(c, stride=2) is None
            else:
                code, text = why
                assert code in NO_ROUTE_CODES and code != "edge" and len(text) > 20, (world.name, pair, why)
                codes[code] += 1
            if pair in (0, 5):  # 60 m from the centre of a 64.5 m half-world: inside the edge strip
                assert set(c.meta["moved"]) == {"start", "goal"}
                for p in (c.start[:2], c.goal):
                    assert min(p[0], p[1], 8.0 - p[0], 8.0 - p[1]) >= ROUTE_BORDER
    n_route = sum(sum(v.values()) for v in by_pair.values())
    # pair 0 (never drivable before: its start lay in the edge strip) has a route on some worlds,
    # and exactly on those where its reverse, pair 5, has one
    assert sum(by_pair[0].values()) > 0 and by_pair[0] == by_pair[5]
    assert n_route > len(worlds) * 10 // 3 and fine_only > 0  # some routes exist only on the full grid
    assert sum(codes.values()) + n_route == sum(len(v) for v in by_pair.values())


def test_cli_sim_pair_all_runs_every_pair(tmp_path, monkeypatch, capsys):
    """``--pair all``: each pair into OUT/pair-N, a line per pair, exit 0 only if all reach the goal."""
    import ado_warp.sim as sim
    from ado_warp.cli import build_parser, main

    world = tmp_path / "w"
    _write_world(world)
    cfg = yaml.safe_load((world / "config.yaml").read_text())
    cfg["positions"] = cfg["positions"] * 3  # three pairs
    (world / "config.yaml").write_text(yaml.safe_dump(cfg))
    seen = []

    def fake_run_sim(cfg, *, course, out_dir, **kw):  # the closed loop is tested in test_sim.py
        seen.append((course.meta["pair"], course.meta["size"], Path(out_dir)))
        if course.meta["pair"] == 1:
            raise ValueError("no drivable route (test)")
        files = {"log": "run.mcap", "plot": "course.png", "summary": "summary.json"}
        stats = dict.fromkeys(("mean_abs_roll", "max_abs_roll", "mean_abs_pitch", "max_abs_pitch", "latency_median_ms",
                               "latency_p99_ms", "ess_median", "ess_in_band"), 0.0)
        return sim.SimResult(outcome="goal", traversal_time=9.5, path_length=8.25, cycles=1, device="cpu", model="m1", samples=8,
                             course=course.name, wall_time=1.0, out_dir=str(out_dir), files=files, **stats)

    monkeypatch.setattr(sim, "run_sim", fake_run_sim)
    out = tmp_path / "out"
    rc = main(["sim", "--course", str(world), "--pair", "all", "--vb-size", "6", "--out", str(out), "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 1  # pair 1 has no route
    assert seen == [(p, 6.0, out / f"pair-{p}") for p in range(3)]
    assert "1 of 3 pairs" not in text and "2 of 3 pairs reached the goal" in text
    assert f"pair 0: goal  9.50 s  8.25 m  {out / 'pair-0'}" in text and "pair 1: not run: no drivable route (test)" in text
    seen.clear()
    assert main(["sim", "--course", str(world), "--pair", "2", "--out", str(out), "--no-progress"]) == 0
    assert seen == [(2, 8.0, out)]
    seen.clear()
    # bad values name the flag and the valid range
    assert main(["sim", "--course", str(world), "--pair", "7", "--no-progress"]) == 2
    assert "--pair" in (err := capsys.readouterr().err) and "valid: 0..2" in err
    assert main(["sim", "--course", str(world), "--vb-size", "0.5", "--no-progress"]) == 2
    assert "--vb-size" in (err := capsys.readouterr().err) and "size = 0.5 must lie in [2, 1000] m" in err
    assert main(["sim", "--course", "flat", "--pair", "all", "--no-progress"]) == 2
    assert "only for a Verti-Bench world folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        build_parser().parse_args(["sim", "--pair", "first"])
    assert seen == []


def test_transition_course_is_flat_then_rough_then_flat():
    from ado_warp.courses import TRANSITION_SECTIONS, load_course, transition_course

    c = transition_course(seed=3)
    x = c.origin[0] + np.arange(c.heights.shape[1]) * c.resolution
    x0, x1 = TRANSITION_SECTIONS
    flat = (x < x0) | (x >= x1)
    assert np.all(c.heights[:, flat] == 0.0) and np.all(c.labels[:, flat] == 0)  # concrete
    rough = (x >= x0 + 0.3) & (x < x1 - 0.3)
    middle = c.labels[:, (x >= x0) & (x < x1)]
    assert set(np.unique(middle).tolist()) == {3, 4} and np.mean(middle == 3) > 0.5  # sand, with rock cells
    assert c.heights[:, rough].max() > 0.05 and c.heights.max() <= 0.25 + 0.06 + 1e-6  # relief + a small rock
    assert c.start[0] < x0 < x1 < c.goal[0] and c.meta["sections"] == [x0, x1]
    assert load_course("transition", seed=3).heights.tobytes() == c.heights.tobytes()  # by name, same seed


def test_transition_course_with_several_rough_sections_and_its_relief():
    from ado_warp.courses import transition_course

    c = transition_course(seed=1, length=26.0, sections=((4.0, 8.0), (12.0, 18.0)), relief=0.1, max_slope_deg=10.0)
    x = c.origin[0] + np.arange(c.heights.shape[1]) * c.resolution
    inside = ((x >= 4.0) & (x < 8.0)) | ((x >= 12.0) & (x < 18.0))
    assert np.all(c.heights[:, ~inside] == 0.0) and np.all(c.labels[:, ~inside] == 0)  # concrete between and after
    for a, b in ((4.0, 8.0), (12.0, 18.0)):
        part = c.labels[:, (x >= a) & (x < b)]
        assert np.mean(part == 3) > 0.5  # sand in each section
    # relief span 0.1 m (+ a small rock of at most 6 cm) and slopes of the relief at most 10 deg
    assert c.meta["relief"] <= 0.1 + 1e-6 and c.heights.max() <= 0.1 + 0.06 + 1e-6
    assert c.meta["sections"] == [4.0, 8.0, 12.0, 18.0] and c.goal[0] == pytest.approx(25.5)
    from ado_warp.courses import TRANSITION2_SECTIONS, load_course

    two = load_course("transition2", seed=2)  # by name: two rough sections of the same kind, 30 m
    assert two.name == "transition2" and two.meta["sections"] == [4.0, 10.0, 14.0, 20.0] == [v for ab in TRANSITION2_SECTIONS for v in ab]
    assert two.goal[0] == pytest.approx(29.5)
    assert np.array_equal(two.heights, transition_course(2, length=30.0, sections=TRANSITION2_SECTIONS).heights)
    for bad, match in (({"sections": ((4.0, 8.0), (7.0, 9.0))}, "not overlapping"), ({"sections": ()}, "one or more"),
                       ({"sections": ((4.0, 30.0),)}, "2 m past the last"), ({"relief": 0.0}, r"relief = 0.0 m"),
                       ({"max_slope_deg": 45.0}, r"max_slope_deg = 45.0")):
        with pytest.raises(ValueError, match=match):
            transition_course(**bad)
