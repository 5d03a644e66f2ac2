"""The dynamics data set: small generation end to end, record round trip, resume, splits, windows."""

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from ado_warp.config import Config
from ado_warp.courses import drivable_mask
from ado_warp.data_io import SPLITS, bilinear_heights, class_counts, load_split, windows
from ado_warp.dataset import (
    EDGE_MARGIN,
    POLICIES,
    CourseSpec,
    ExplorePolicy,
    assign_splits,
    data_config,
    data_courses,
    generate,
    plan_runs,
)
from ado_warp.kernels import terrain as tk
from ado_warp.state import NU, NX, X, Y
from ado_warp.terrain_classes import CLASSES, NUM_CLASSES
from ado_warp.terrain_courses import make_terrain_course
from ado_warp.world import World

REPO = Path(__file__).resolve().parents[1]
VERTI_BENCH = REPO.parent / "shared" / "data" / "verti_bench"
SMALL_STEPS = 16  # steps per run of the small set: 18 courses x 1 run x 16 = 288 records
TIME_TOL = 1e-6  # s: log times are quantised to 1 ns
SMALL_BUDGET_S = 60.0  # the brief's bound on the small generation


@pytest.fixture(scope="module")
def small_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    t0 = time.perf_counter()
    rep = generate(out, small=True, runs_per_course=1, steps=SMALL_STEPS, progress=False)
    return out, rep, time.perf_counter() - t0


def _course_by_id(out: Path, course_id: str) -> CourseSpec:
    spec = next(c for c in json.loads((out / "courses.json").read_text())["courses"] if c["id"] == course_id)
    return CourseSpec.from_json(spec)


def test_small_generation_end_to_end(small_set):
    out, rep, wall = small_set
    assert wall < SMALL_BUDGET_S
    assert rep.runs == rep.written == 18 and rep.skipped == 0
    assert rep.steps_written == 18 * SMALL_STEPS
    total = 0
    seen_policies = set()
    for split in SPLITS:
        data = load_split(out, split)
        n = len(data["states"])
        total += n
        assert n > 0
        assert data["states"].shape == (n, NX) and data["next_states"].shape == (n, NX)
        assert data["commands"].shape == (n, NU) and data["labels"].shape == (n,) and data["wheel_labels"].shape == (n, 4)
        counts = class_counts(data)
        assert sum(v > 0 for v in counts.values()) >= 3, (split, counts)
        assert data["dt"] == pytest.approx(Config().mppi.dt)
        seen_policies |= set(data["episode_policy"].tolist())
        # one terrain grid per episode, the course's
        for e in range(len(data["episode_steps"])):
            h, origin, res = data["grids"][e]
            assert h.ndim == 2 and origin.shape == (2,) and res > 0
            assert data["label_grids"][e].shape == h.shape
    assert 200 <= total <= 400
    assert seen_policies == set(POLICIES)


def test_records_round_trip_by_resimulating(small_set):
    """Replaying each recorded episode from a fresh world reproduces every state exactly (float32)."""
    out, _, _ = small_set
    data = load_split(out, "train")
    cfg = data_config()
    dt = cfg.mppi.dt
    for policy in POLICIES:
        e = int(np.flatnonzero(data["episode_policy"] == policy)[0])
        rows = np.flatnonzero(data["episode"] == e)
        assert np.array_equal(data["step"][rows], np.arange(len(rows)))
        # timestamps: record k of the episode is k * dt after its first
        t = data["time"][rows]
        assert np.allclose(t - t[0], np.arange(len(rows)) * dt, atol=TIME_TOL, rtol=0)
        # next_states[k] is states[k + 1] within the episode
        assert np.array_equal(data["next_states"][rows[:-1]], data["states"][rows[1:]])
        course = _course_by_id(out, str(data["episode_course"][e])).build()
        h, origin, res = data["grids"][e]
        assert np.array_equal(h, course.heights) and tuple(origin) == course.origin and res == course.resolution
        assert np.array_equal(data["label_grids"][e], course.labels)
        world = World(course, cfg.vehicle, cfg.sim)
        world.reset(tuple(data["episode_start"][e]))
        for i in rows:
            s = world.state()
            assert np.array_equal(s.astype(np.float32), data["states"][i]), (policy, i)
            assert data["labels"][i] == course.label_at(s[X], s[Y])
            assert np.array_equal(world.wheel_contacts(), data["wheel_labels"][i])
            world.step(data["commands"][i].astype(np.float64), dt)
            assert np.array_equal(world.state().astype(np.float32), data["next_states"][i]), (policy, i)
            assert world.time == pytest.approx((data["step"][i] + 1) * dt, abs=1e-9)


def test_commands_within_limits_and_start_inside(small_set):
    out, _, _ = small_set
    v = Config().vehicle
    for split in SPLITS:
        data = load_split(out, split)
        u = data["commands"]
        assert np.all(u[:, 0] >= v.min_speed) and np.all(u[:, 0] <= v.max_speed)
        assert np.all(np.abs(u[:, 1]) <= v.max_steer + 1e-7)
        # every recorded state keeps the body EDGE_MARGIN inside the course (wheels on the terrain)
        for e, (h, origin, res) in data["grids"].items():
            rows = data["episode"] == e
            xy = data["states"][rows][:, :2]
            ny, nx = h.shape
            lo, hi = np.asarray(origin), np.asarray(origin) + (np.array([nx, ny]) - 1) * res
            assert np.all(xy >= lo + EDGE_MARGIN - 1e-4) and np.all(xy <= hi - EDGE_MARGIN + 1e-4)


def test_resume_skips_finished_runs_and_regenerates_identically(small_set):
    out, _, _ = small_set
    files = sorted(out.glob("*/*/*.mcap"))
    assert len(files) == 18
    mtimes = {p: p.stat().st_mtime_ns for p in files}
    rep = generate(out, small=True, runs_per_course=1, steps=SMALL_STEPS, progress=False)
    assert rep.written == 0 and rep.skipped == 18 and rep.steps_written == 0
    assert {p: p.stat().st_mtime_ns for p in sorted(out.glob("*/*/*.mcap"))} == mtimes
    # an interrupted run (a leftover .tmp, no final file) is written again, identically
    victim = files[0]
    before = victim.read_bytes()
    victim.rename(victim.with_name(victim.name + ".tmp"))
    rep = generate(out, small=True, runs_per_course=1, steps=SMALL_STEPS, progress=False)
    assert rep.written == 1 and rep.skipped == 17
    assert victim.is_file() and not victim.with_name(victim.name + ".tmp").exists()
    assert victim.read_bytes() == before


def test_load_split_cache(small_set):
    out, _, _ = small_set
    a = load_split(out, "val")
    assert (out / "val" / "records.npz").is_file()
    b = load_split(out, "val")  # from the cache
    c = load_split(out, "val", cache=False)
    for k in ("states", "commands", "next_states", "labels", "wheel_labels", "episode", "step", "time", "episode_course"):
        assert np.array_equal(a[k], b[k]) and np.array_equal(a[k], c[k]), k
    assert a["grids"].keys() == b["grids"].keys()
    for e in a["grids"]:
        assert np.array_equal(a["grids"][e][0], b["grids"][e][0])
    with pytest.raises(ValueError, match="unknown split"):
        load_split(out, "dev")
    with pytest.raises(ValueError, match="no run files"):
        load_split(out / "nowhere", "train")


def test_windows_are_aligned(small_set):
    out, _, _ = small_set
    data = load_split(out, "test")
    L = 5
    got = list(windows(data, L))
    # each episode of n records holds n - L + 1 windows
    steps = data["episode_steps"]
    assert len(got) == int(np.sum(np.maximum(steps - L + 1, 0)))
    for w in got:
        i = w.index
        assert w.commands.shape == (L, NU) and w.states.shape == (L, NX) and w.start_state.shape == (NX,)
        assert np.array_equal(w.start_state, data["states"][i])
        assert np.array_equal(w.commands, data["commands"][i : i + L])
        assert np.all(data["episode"][i : i + L] == w.episode)
        # row t is the state after command t: the record after it starts there
        assert np.array_equal(w.states[:-1], data["states"][i + 1 : i + L])
        assert w.label == data["labels"][i]
    strided = list(windows(data, L, stride=4))
    assert 0 < len(strided) < len(got) and all(data["step"][w.index] % 4 == 0 for w in strided)


def test_split_assignment_is_deterministic_stratified_and_disjoint():
    specs = data_courses(seed=0, verti_bench=VERTI_BENCH)
    a, b = assign_splits(specs), assign_splits(list(reversed(specs)))
    assert a == b  # order-independent, deterministic
    assert set(a) == {s.id for s in specs} and set(a.values()) == set(SPLITS)
    by = {s: {c.id for c in specs if a[c.id] == s} for s in SPLITS}
    assert not (by["train"] & by["val"]) and not (by["train"] & by["test"]) and not (by["val"] & by["test"])
    for split in SPLITS:
        groups = {c.group for c in specs if a[c.id] == split}
        assert {f"terrain:{c.name}" for c in CLASSES} <= groups, split
        assert "mixed" in groups
    vb = [c for c in specs if c.kind == "verti_bench"]
    if vb:  # worlds are split by world, each split gets some
        assert {a[c.id] for c in vb} == set(SPLITS)
    # runs follow their course's split
    runs = plan_runs(specs, a, runs_per_course=2, steps=10)
    assert all(r.split == a[r.course.id] and r.path.startswith(f"{r.split}/{r.course.id}/") for r in runs)
    assert {r.policy for r in runs if r.course.id == specs[0].id} == set(POLICIES)
    with pytest.raises(ValueError, match="duplicate"):
        assign_splits(specs + specs[:1])
    # specs survive JSON (Verti-Bench worlds by folder name, resolved against the data root)
    for c in specs:
        assert CourseSpec.from_json(json.loads(json.dumps(c.to_json())), verti_bench=VERTI_BENCH) == c


def test_data_courses_cover_every_class_and_the_relief_range():
    specs = data_courses(seed=0, verti_bench=None)
    terrain = [s for s in specs if s.kind == "terrain"]
    assert {s.params["label"] for s in terrain} == {c.name for c in CLASSES}
    assert min(s.params["relief"] for s in terrain) == 0.0 and max(s.params["relief"] for s in terrain) == 0.5
    assert all(s.params["seed"] != 0 for s in specs if s.kind == "mixed")  # seed 0 is the default course
    # several courses (seeds) per class and relief, all distinct
    per = {}
    for s in terrain:
        per.setdefault((s.params["label"], s.params["relief"]), set()).add(s.params["seed"])
    assert all(v == {0, 1} for v in per.values()) and len({s.id for s in specs}) == len(specs)
    assert len(data_courses(seed=3, n_seeds=3, n_mixed=0, verti_bench=None)) == 3 * len(terrain) // 2
    with pytest.raises(ValueError, match="n_seeds = 0"):
        data_courses(n_seeds=0)
    assert len(data_courses(small=True)) == 3 * NUM_CLASSES


def test_explore_policy_is_smooth_random_and_bounded():
    v = Config().vehicle
    dt = Config().mppi.dt
    p = ExplorePolicy(np.random.default_rng(0), v, dt)
    u = np.array([p() for _ in range(4000)])
    assert np.all(u[:, 0] >= v.min_speed) and np.all(u[:, 0] <= v.max_speed)
    assert np.all(np.abs(u[:, 1]) <= v.max_steer)
    assert (u[:, 0] < -0.1).mean() > 0.02  # reverses sometimes
    assert np.abs(u[:, 1]).max() > 0.95 * v.max_steer  # uses the full steering range
    assert u[:, 0].mean() > 0.5
    q = ExplorePolicy(np.random.default_rng(0), v, dt)
    assert np.array_equal(u[:50], np.array([q() for _ in range(50)]))  # same seed, same commands


def test_bilinear_heights_matches_the_map_kernel(device, rng):
    h = rng.uniform(-0.2, 0.3, (20, 30)).astype(np.float32)
    h[3, 4] = h[10, 10] = h[10, 11] = h[11, 10] = h[11, 11] = np.nan  # unknown corners are skipped
    origin, res = (1.0, -2.0), 0.1
    pts = np.stack([rng.uniform(0.5, 4.5, 500), rng.uniform(-2.5, 0.5, 500)], axis=1)  # some off the grid (clamped)
    pts[0] = (1.0 + 10.5 * res, -2.0 + 10.5 * res)  # all four corners unknown
    meta = tk.MapMeta()
    meta.origin, meta.resolution, meta.nx, meta.ny = wp.vec2(*origin), res, 30, 20
    out = wp.zeros(len(pts), dtype=wp.vec2, device=device)
    wp.launch(
        tk.sample_heights_kernel,
        dim=len(pts),
        inputs=[wp.array(h, dtype=wp.float32, device=device), wp.array([meta], dtype=tk.MapMeta, device=device),
                wp.array(pts.astype(np.float32), dtype=wp.vec2, device=device), -9.0],
        outputs=[out],
        device=device,
    )
    ref = bilinear_heights(h, origin, res, pts[:, 0], pts[:, 1], fallback=-9.0)
    assert ref[0] == -9.0
    np.testing.assert_allclose(out.numpy()[:, 0], ref, atol=2e-6)  # float32 kernel vs float64 twin


def test_bilinear_heights_matches_course_height_at(rng):
    c = make_terrain_course("grass", relief=0.3, seed=3, size=4.0)
    x, y = rng.uniform(-0.5, 4.5, 200), rng.uniform(-0.5, 4.5, 200)
    ref = np.array([c.height_at(a, b) for a, b in zip(x, y)])
    got = bilinear_heights(c.heights, c.origin, c.resolution, x, y)
    xmin, xmax, ymin, ymax = c.extent
    inside = (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)
    assert 20 < inside.sum() < 200
    np.testing.assert_allclose(got[inside], ref[inside], atol=1e-12)
    # beyond the last cell centre by more than a cell, the grid says nothing (the course clamps)
    far = (x < xmin - c.resolution) | (x > xmax + c.resolution) | (y < ymin - c.resolution) | (y > ymax + c.resolution)
    assert far.any() and np.all(np.isnan(got[far]))


def test_random_starts_are_drivable_and_inside(small_set):
    out, _, _ = small_set
    for split in SPLITS:
        data = load_split(out, split)
        for e in np.flatnonzero(data["episode_policy"] == "explore"):
            course = _course_by_id(out, str(data["episode_course"][e])).build()
            x, y, _ = data["episode_start"][e]
            iy, ix = course.cell(x, y)
            assert drivable_mask(course)[iy, ix], (course.name, x, y)


def test_cli_small(tmp_path):
    r = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "gen_data.py"), "--out", str(tmp_path / "d"), "--small", "--no-progress",
         "--workers", "1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert "18 runs written" in r.stdout
    for split in SPLITS:
        assert any(line.startswith(split) for line in r.stdout.splitlines())
    summary = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert sum(s["records"] for s in summary["splits"].values()) == 18 * SMALL_STEPS
    assert math.isfinite(summary["generation_s"])


def test_verti_bench_spec_builds_with_a_route():
    specs = [c for c in data_courses(verti_bench=VERTI_BENCH) if c.kind == "verti_bench"]
    if not specs:
        pytest.skip(f"Verti-Bench data not found at {VERTI_BENCH}")
    low = next(c for c in specs if c.group == "verti_bench:low")
    course = low.build()
    assert course.name == low.id and course.meta["route"] is not None
    assert np.ptp(course.heights) <= 0.5 + 1e-6  # VERTI_BENCH_RELIEF
    # the route joins the chosen pair's start and goal
    route = course.meta["route"]
    assert route[0] == pytest.approx(list(course.start[:2])) and route[-1] == pytest.approx(list(course.goal))


def test_camera_map_equals_a_map_rebuilt_at_every_camera_frame(small_set):
    """The recorded /map of an episode is the sim's camera map: a fresh TerrainMap at the episode
    start, updated as run_sim does at every 1 / camera_rate_hz of simulated time (here found by
    stepping the physics one timestep at a time), rounded to float16; cells behind the start are
    unknown, cells under the driven path known. Also: the driven states are unchanged by it."""
    from ado_warp.dataset import MAP_EVERY
    from ado_warp.terrain import TerrainMap

    out, _, _ = small_set
    data = load_split(out, "train")
    cfg = data_config()
    dt, ts = cfg.mppi.dt, cfg.sim.timestep
    per_frame = round(1.0 / cfg.sim.camera_rate_hz / ts)  # 0.1 s / 0.002 s = 50 physics steps
    per_step = round(dt / ts)  # 0.15 s / 0.002 s = 75
    e = int(np.flatnonzero(data["episode_steps"] >= 11)[0])
    rows = np.flatnonzero(data["episode"] == e)
    course = _course_by_id(out, str(data["episode_course"][e])).build()
    world = World(course, cfg.vehicle, cfg.sim)
    world.reset(tuple(data["episode_start"][e]))
    tm = TerrainMap(cfg.map, cfg.vehicle, centre=world.state()[:2], device="cpu")
    checked = 0
    for k, i in enumerate(rows):
        for sub in range(per_step):
            if (k * per_step + sub) % per_frame == 0:  # a camera frame, as in run_sim
                s = world.state()
                tm.integrate_points(world.depth_points())
                tm.integrate_footprint(s)
                if tm.recentre(s[:2]):
                    tm.integrate_footprint(s)
            if sub == 0 and k % MAP_EVERY == 0:
                j = int(data["map_index"][i])
                assert data["map_record"][j] == i
                want = tm.heights_numpy().astype(np.float16)
                assert np.array_equal(data["map_heights"][j], want, equal_nan=True), k
                assert np.allclose(data["map_origin"][j], tm.origin, atol=1e-12) and data["map_resolution"][j] == tm.resolution
                checked += 1
            world.step(data["commands"][i].astype(np.float64), ts)
        assert np.array_equal(world.state().astype(np.float32), data["next_states"][i]), k
    assert checked == len(range(0, len(rows), MAP_EVERY)) >= 3
    # the last map: known under the path driven so far, unknown 1 m behind the start
    j = int(data["map_index"][rows[-1]])
    h, o, r = data["map_heights"][j].astype(np.float64), data["map_origin"][j], data["map_resolution"][j]
    def cell(x, y):
        return h[int(round((y - o[1]) / r)), int(round((x - o[0]) / r))]
    path = data["states"][rows[: int(data["map_record"][j]) - rows[0] + 1]]
    assert all(np.isfinite(cell(p[X], p[Y])) for p in path)
    x0, y0, yaw0 = data["episode_start"][e]
    assert np.isnan(cell(x0 - 1.0 * math.cos(yaw0), y0 - 1.0 * math.sin(yaw0)))


def test_old_data_set_version_is_refused(tmp_path):
    """A run file of data-set version 1 (no camera maps) is refused with a message naming both versions."""
    from ado_warp.data_io import DATASET_VERSION
    from ado_warp.mcap_log import RunLogger

    with RunLogger(tmp_path / "train" / "c" / "run00.mcap", metadata={"dataset_version": 1}) as log:
        log.log_json("/episode", 0.0, {"episode": 0})
    with pytest.raises(ValueError, match=rf"version 1, this code reads version {DATASET_VERSION}.*regenerate"):
        load_split(tmp_path, "train", cache=False)
