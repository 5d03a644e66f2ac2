"""The colour of the RGB-D camera: ground textures per terrain class, shading, noise, alignment with depth."""

import logging
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from ado_warp.camera import AMBIENT, SKY_RGB, SUN_DIRECTION
from ado_warp.config import ConfigError, SimConfig, VehicleConfig, make_section
from ado_warp.course import Course
from ado_warp.courses import flat_course
from ado_warp.terrain_classes import CLASSES, CONCRETE, GRASS, MUD, NUM_CLASSES, ROCK, SAND, STONE_DUST
from ado_warp.textures import (
    BASE_RGB,
    PHOTO_TEXTURES,
    Textures,
    photo_textures,
    procedural_textures,
    sample_texture,
)
from ado_warp.world import World

VERTI_BENCH = Path(__file__).resolve().parents[2] / "shared" / "data" / "verti_bench"
VEH = VehicleConfig()
# small noise-free frames: colour = texture x shade exactly (up to the 8-bit rounding)
CLEAN = SimConfig(camera_width=32, camera_height=24, depth_noise_base=0.0, depth_noise_quadratic=0.0, rgb_noise=0.0)
# flat ground, n = +z: shade = AMBIENT + (1 - AMBIENT) sin(55 deg) = 0.35 + 0.65 * 0.819152 = 0.882449
FLAT_SHADE = 0.882449
Q = 0.5 / 255 + 1e-4  # the 8-bit rounding of a colour in [0, 1] (plus float32 slack)


def _world_points(w: World, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(valid mask (h, w), world points (N, 3) float64) of a depth image, from the intrinsics and pose."""
    fx, fy, cx, cy = w.camera_intrinsics()
    T = w.camera_pose()
    h, wd = depth.shape
    v, u = np.mgrid[0:h, 0:wd].astype(np.float64)
    ok = np.isfinite(depth)
    d = depth[ok].astype(np.float64)
    cam = np.stack([(u[ok] - cx) / fx * d, (v[ok] - cy) / fy * d, d], axis=-1)
    return ok, cam @ T[:3, :3].T + T[:3, 3]


def _triangle_normal(course: Course, x: float, y: float) -> np.ndarray:
    """Unit upward normal of the mesh triangle over (x, y), by the cross product of its vertices."""
    r, (x0, y0), h = course.resolution, course.origin, course.heights.astype(np.float64)
    fx, fy = (x - x0) / r, (y - y0) / r
    ix, iy = int(math.floor(fx)), int(math.floor(fy))

    def vert(jx, jy):
        return np.array([x0 + jx * r, y0 + jy * r, h[jy, jx]])

    a, c = vert(ix, iy), vert(ix + 1, iy + 1)
    b = vert(ix + 1, iy) if fx - ix >= fy - iy else vert(ix, iy + 1)
    n = np.cross(b - a, c - a)
    n = n if n[2] > 0 else -n
    return n / np.linalg.norm(n)


# ---------------------------------------------------------------------------------------------
# texture lookup


def test_sample_texture_bilinear_and_wrapped_by_hand():
    img = np.zeros((2, 4, 4, 3), np.float32)
    img[0, :, :, 0] = np.arange(16, dtype=np.float32).reshape(4, 4) / 16  # red = (4 r + c) / 16
    img[1] = 0.5
    tex = Textures(img, 2.0, ("procedural",) * 2)  # 4 texels over 2 m: 0.5 m per texel
    # texel (r, c) centred at ((c + 0.5) * 0.5, (r + 0.5) * 0.5) m: (0.75, 0.25) is texel (0, 1) exactly
    out = sample_texture(tex, np.array([0, 0, 0, 0, 1]), np.array([0.75, 0.875, 0.875 + 2.0, 0.875 - 4.0, 0.875]),
                         np.array([0.25, 0.5, 0.5 + 2.0, 0.5 - 2.0, 0.5]))
    assert out.shape == (5, 3) and out.dtype == np.float32
    assert out[0, 0] == pytest.approx(1 / 16)
    # (0.875, 0.5): texel coords u = 0.875 * 2 - 0.5 = 1.25, v = 0.5 * 2 - 0.5 = 0.5 -> between texels
    # (r 0, c 1) = 1/16, (0, 2) = 2/16, (1, 1) = 5/16, (1, 2) = 6/16:
    # 0.5 * (0.75 * 1 + 0.25 * 2) / 16 + 0.5 * (0.75 * 5 + 0.25 * 6) / 16 = (0.625 + 2.625) / 16 = 0.203125
    assert out[1, 0] == pytest.approx(0.203125)
    assert out[2, 0] == pytest.approx(0.203125) and out[3, 0] == pytest.approx(0.203125)  # the tile repeats
    assert out[4] == pytest.approx([0.5, 0.5, 0.5])  # class 1's tile
    # across the wrap: u = -0.5 lies halfway between column 3 (left neighbour) and column 0
    edge = sample_texture(tex, np.array([0]), np.array([0.0]), np.array([0.25]))
    assert edge[0, 0] == pytest.approx(0.5 * (3 + 0) / 16)
    with pytest.raises(ValueError, match="class_ids"):
        sample_texture(tex, np.array([2]), np.array([0.0]), np.array([0.0]))
    with pytest.raises(ValueError, match="shapes"):
        sample_texture(tex, np.array([0, 1]), np.array([0.0]), np.array([0.0]))


def test_procedural_textures_deterministic_and_seeded():
    a = procedural_textures(3)
    assert a.images.shape == (NUM_CLASSES, 256, 256, 3) and a.images.dtype == np.float32
    assert a.images.min() >= 0.0 and a.images.max() <= 1.0 and not a.images.flags.writeable
    procedural_textures.cache_clear()
    np.testing.assert_array_equal(procedural_textures(3).images, a.images)  # recomputed, same tiles
    b = procedural_textures(4)
    for k in range(NUM_CLASSES):
        assert not np.array_equal(a.images[k], b.images[k])
    with pytest.raises(ValueError, match="size"):
        procedural_textures(0, 8)


def _luminance_features(patch: np.ndarray) -> np.ndarray:
    """Colour-blind texture statistics of an RGB patch: log std, log mean gradient / std, log x/y gradient, skew."""
    lum = patch.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    lum = lum - lum.mean()
    s = lum.std()
    gx, gy = np.abs(np.diff(lum, axis=1)).mean(), np.abs(np.diff(lum, axis=0)).mean()
    return np.array([math.log(s), math.log(0.5 * (gx + gy) / s), math.log(gx / gy), (lum**3).mean() / s**3])


def test_classes_distinguishable_by_colour_and_by_texture_statistics():
    ref = procedural_textures(0).images
    # colour: the tiles' mean colours are the base colours and lie >= 0.1 apart (RGB in [0, 1])
    means = ref.reshape(NUM_CLASSES, -1, 3).mean(1)
    for k in range(NUM_CLASSES):
        assert means[k] == pytest.approx(BASE_RGB[k], abs=0.03)
    gaps = np.linalg.norm(means[:, None] - means[None], axis=-1) + np.eye(NUM_CLASSES)
    assert gaps.min() > 0.1
    # texture: nearest class centre of colour-blind luminance statistics (centres and the pooled
    # within-class spread from the tiles of seeds 0 and 1) classifies 0.5 x 0.5 m patches of the
    # tiles of other seeds
    P = 128

    def feats(seeds):
        return np.concatenate([
            np.array([[_luminance_features(procedural_textures(s).images[k, r : r + P, c : c + P])
                       for r in (0, P) for c in (0, P)] for k in range(NUM_CLASSES)])
            for s in seeds], axis=1)  # (K, 4 per seed, F)

    train = feats((0, 1))
    centre = train.mean(1)
    scale = np.sqrt(((train - centre[:, None]) ** 2).mean((0, 1)))
    held_out = feats((2, 3, 4))
    dist = np.linalg.norm((held_out[:, :, None, :] - centre[None, None]) / scale, axis=-1)
    correct = dist.argmin(-1) == np.arange(NUM_CLASSES)[:, None]
    assert correct.mean(1).min() >= 11 / 12, correct.mean(1)


# ---------------------------------------------------------------------------------------------
# rendering


def test_flat_plane_pixel_is_its_class_texture_by_hand():
    w = World(flat_course(SAND, size=4.0), VEH, CLEAN)
    w.reset((1.0, 2.0, 0.4))
    rgb, depth, T = w.rgbd_frame()
    h, wd = CLEAN.camera_height, CLEAN.camera_width
    assert rgb.shape == (h, wd, 3) and rgb.dtype == np.uint8 and depth.shape == (h, wd) and depth.dtype == np.float32
    np.testing.assert_allclose(T, w.camera_pose())
    # one pixel by hand: ray of pixel (u, v) in the camera, into the world, down to the plane z = 0
    u, v = 21, 20
    fx, fy, cx, cy = w.camera_intrinsics()
    ray = T[:3, :3] @ np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
    t = -T[2, 3] / ray[2]  # ray z component 1 in the camera: t is the depth
    x, y = T[0, 3] + t * ray[0], T[1, 3] + t * ray[1]
    assert depth[v, u] == pytest.approx(t, abs=1e-5)
    # bilinear texel of the sand tile at (x, y), written out
    tex = w.textures.images[SAND].astype(np.float64)
    n = tex.shape[0]
    tu, tv = x / w.textures.tile * n - 0.5, y / w.textures.tile * n - 0.5
    c0, r0 = math.floor(tu), math.floor(tv)
    a, b = tu - c0, tv - r0
    c0, r0, c1, r1 = c0 % n, r0 % n, (c0 + 1) % n, (r0 + 1) % n
    albedo = (1 - b) * ((1 - a) * tex[r0, c0] + a * tex[r0, c1]) + b * ((1 - a) * tex[r1, c0] + a * tex[r1, c1])
    assert AMBIENT + (1 - AMBIENT) * SUN_DIRECTION[2] == pytest.approx(FLAT_SHADE, abs=1e-6)
    assert rgb[v, u] / 255.0 == pytest.approx(albedo * FLAT_SHADE, abs=Q)
    # every ground pixel: its colour divided by the flat shade is the sand texture at its hit point
    ok, pts = _world_points(w, depth)
    assert 0.3 < ok.mean() < 0.95
    expect = sample_texture(w.textures, np.full(len(pts), SAND), pts[:, 0], pts[:, 1]) * FLAT_SHADE
    assert np.abs(rgb[ok] / 255.0 - expect).max() <= Q
    # sky: no hit within range
    assert np.all(rgb[~ok] == np.rint(np.array(SKY_RGB) * 255).astype(np.uint8))


@pytest.mark.parametrize("slope", [0.25, -0.25])
def test_shade_of_a_slope_from_its_normal(slope):
    n = 81
    res = 0.05
    X = np.arange(n) * res
    heights = np.tile(slope * X, (n, 1))  # z = slope * x
    course = Course("slope", heights, np.full((n, n), CONCRETE), res, (0.0, 0.0), (0.6, 2.0, 0.0), (3.5, 2.0))
    w = World(course, VEH, CLEAN)
    w.reset((1.0, 2.0, 0.0))
    rgb, depth, _ = w.rgbd_frame()
    # n = (-slope, 0, 1) / sqrt(1 + slope^2); sun (cos 55 cos 135, cos 55 sin 135, sin 55)
    # = (-0.405580, 0.405580, 0.819152): n . sun = (0.405580 slope + 0.819152) / 1.030776
    # slope +0.25 (facing the sun, towards -x): 0.920547 / 1.030776 = 0.893063 -> shade 0.930491
    # slope -0.25: 0.717757 / 1.030776 = 0.696327 -> shade 0.802613
    shade = {0.25: 0.930491, -0.25: 0.802613}[slope]
    assert AMBIENT + (1 - AMBIENT) * (-slope * SUN_DIRECTION[0] + SUN_DIRECTION[2]) / math.sqrt(1 + slope**2) == pytest.approx(shade, abs=1e-5)
    ok, pts = _world_points(w, depth)
    assert np.abs(pts[:, 2] - slope * pts[:, 0]).max() < 1e-4  # the points lie on the slope
    expect = sample_texture(w.textures, np.full(len(pts), CONCRETE), pts[:, 0], pts[:, 1]) * shade
    assert np.abs(rgb[ok] / 255.0 - expect).max() <= Q


def _relief_course() -> Course:
    """6 x 6 m of smooth hills (0.3 m) with every class in 0.2 x 0.25 m patches."""
    n, res = 121, 0.05
    Y, X = np.mgrid[0:n, 0:n] * res
    heights = 0.15 * np.sin(1.3 * X) * np.cos(0.9 * Y) + 0.05 * np.sin(3.1 * X + 1.7 * Y)
    iy, ix = np.mgrid[0:n, 0:n]
    labels = (ix // 4 + iy // 5) % NUM_CLASSES
    return Course("relief", heights, labels, res, (0.0, 0.0), (1.0, 3.0, 0.0), (5.0, 3.0))


def test_each_pixel_shows_the_texture_of_the_cell_its_depth_point_lies_in():
    course = _relief_course()
    sim = SimConfig(camera_width=40, camera_height=30, depth_noise_base=0.0, depth_noise_quadratic=0.0, rgb_noise=0.0)
    w = World(course, VEH, sim)
    w.reset((1.5, 2.5, 0.5))
    rgb, depth, _ = w.rgbd_frame()
    ok, pts = _world_points(w, depth)
    assert ok.mean() > 0.3
    # reference per pixel: the class of the course cell of its depth point, that class's texture
    # there, shaded by the normal of the mesh triangle under it (vertex cross product)
    labels = np.array([course.label_at(p[0], p[1]) for p in pts])
    assert len(np.unique(labels)) == NUM_CLASSES  # every class is in view
    normals = np.array([_triangle_normal(course, p[0], p[1]) for p in pts])
    np.testing.assert_allclose(w.surface_normals(pts[:, 0], pts[:, 1]), normals, atol=1e-9)
    shade = AMBIENT + (1 - AMBIENT) * np.maximum(normals @ SUN_DIRECTION, 0.0)
    assert np.ptp(shade) > 0.05  # the relief shades the ground unevenly
    expect = sample_texture(w.textures, labels, pts[:, 0], pts[:, 1]) * shade[:, None]
    assert np.abs(rgb[ok] / 255.0 - expect).max() <= Q
    # rgb_image is the same picture (noise off)
    np.testing.assert_array_equal(w.rgb_image(), rgb)


def test_two_class_course_shows_each_half_in_its_class_colour():
    n, res = 81, 0.05
    labels = np.full((n, n), SAND)
    labels[n // 2 + 1 :] = GRASS  # y > 2.025 m grass, below sand
    course = Course("two", np.zeros((n, n)), labels, res, (0.0, 0.0), (0.6, 2.0, 0.0), (3.5, 2.0))
    sim = SimConfig(camera_width=48, camera_height=36)  # default depth and colour noise
    w = World(course, VEH, sim)
    w.reset((1.0, 2.0, 0.0))  # looking along +x: image left = world +y (grass), right = sand
    rgb, depth, _ = w.rgbd_frame()
    ok = np.isfinite(depth)
    colour = {k: np.array(BASE_RGB[k]) * FLAT_SHADE for k in (SAND, GRASS)}
    left, right = ok.copy(), ok.copy()
    left[:, 20:] = False
    right[:, :28] = False
    for mask, k, other in ((left, GRASS, SAND), (right, SAND, GRASS)):
        px = rgb[mask] / 255.0
        assert len(px) > 100
        assert px.mean(0) == pytest.approx(colour[k], abs=0.04)
        near = np.linalg.norm(px - colour[k], axis=1) < np.linalg.norm(px - colour[other], axis=1)
        assert near.mean() > 0.97


# ---------------------------------------------------------------------------------------------
# noise and determinism


def test_rgb_frames_deterministic_and_depth_stream_unchanged():
    sim = SimConfig(seed=5, camera_width=24, camera_height=18)  # default depth and colour noise
    a = World(flat_course(GRASS, size=4.0), VEH, sim)
    b = World(flat_course(GRASS, size=4.0), VEH, sim)
    ra, da, _ = a.rgbd_frame()
    rb, db, _ = b.rgbd_frame()
    np.testing.assert_array_equal(ra, rb)
    np.testing.assert_array_equal(da, db)
    assert not np.array_equal(a.rgb_image(), ra)  # each frame new noise
    a.reset()
    np.testing.assert_array_equal(a.rgbd_frame()[0], ra)  # reset restarts the colour stream
    c = World(flat_course(GRASS, size=4.0), VEH, SimConfig(seed=6, camera_width=24, camera_height=18))
    assert not np.array_equal(c.rgbd_frame()[0], ra)
    # the depth of an RGB-D frame is the depth_image frame in its place: the same depth noise,
    # whatever the colour noise, and colour-only frames draw none of it
    quiet = World(flat_course(GRASS, size=4.0), VEH, SimConfig(seed=5, camera_width=24, camera_height=18, rgb_noise=0.0))
    d1, d2 = quiet.depth_image(), quiet.depth_image()
    np.testing.assert_array_equal(da, d1)
    a.reset()
    a.rgb_image()
    np.testing.assert_array_equal(a.rgbd_frame()[1], d1)
    a.rgb_image()
    np.testing.assert_array_equal(a.depth_image(), d2)


def test_rgb_noise_std_as_configured():
    sigma = 0.03
    base = dict(camera_width=32, camera_height=24, depth_noise_base=0.0, depth_noise_quadratic=0.0)
    exact = World(flat_course(STONE_DUST, size=4.0), VEH, SimConfig(rgb_noise=0.0, **base))
    noisy = World(flat_course(STONE_DUST, size=4.0), VEH, SimConfig(rgb_noise=sigma, **base))
    truth = exact.rgb_image().astype(np.float64) / 255
    ground = np.isfinite(exact.depth_image())
    inside = ground & np.all((truth > 0.15) & (truth < 0.85), axis=-1)  # no clipping at 0 or 1 within 5 sigma
    assert inside.sum() > 0.95 * ground.sum() > 300
    resid = np.stack([noisy.rgb_image().astype(np.float64) / 255 - truth for _ in range(4)])[:, inside].ravel()
    # residual = noise + the 8-bit rounding of the noisy value minus that of the exact one:
    # std sqrt(sigma^2 + 2 / (12 * 255^2)) = sqrt(9e-4 + 2.56e-6) = 0.030043
    n = resid.size  # about 11,000: std of the sample std sigma / sqrt(2 n) = 2e-4
    assert np.std(resid) == pytest.approx(0.030043, abs=5 * sigma / math.sqrt(2 * n))
    assert abs(resid.mean()) < 5 * sigma / math.sqrt(n)
    with pytest.raises(ValueError, match="sim.rgb_noise"):
        World(flat_course(CONCRETE, size=4.0), VEH, SimConfig(rgb_noise=-0.1))
    with pytest.raises(ConfigError, match=r"sim.rgb_noise = 0.7 is out of range"):
        make_section("sim", {"rgb_noise": 0.7})
    with pytest.raises(ConfigError, match="sim.texture_root"):
        make_section("sim", {"texture_root": 3})


# ---------------------------------------------------------------------------------------------
# photo textures


def _write_photo(folder: Path, group: str, name: str, stem: str, img_bgr: np.ndarray, suffix=".jpg") -> Path:
    d = folder / "textures" / group / name
    d.mkdir(parents=True, exist_ok=True)
    p = d / (stem + suffix)
    assert cv2.imwrite(str(p), img_bgr)
    return p


def test_photo_folder_maps_files_to_classes_and_keeps_procedural_for_the_rest(tmp_path, caplog):
    # a synthetic sand "photo": pure red in RGB (BGR 0, 0, 255), a png so the stem is what matters
    group, name, stem = PHOTO_TEXTURES[SAND]
    red = np.zeros((60, 90, 3), np.uint8)
    red[..., 2] = 255
    path = _write_photo(tmp_path, group, name, stem, red, ".png")
    # a left-to-right ramp for rock: the tile mirrors it, so it is seamless
    g, nm, st = PHOTO_TEXTURES[ROCK]
    ramp = np.tile(np.linspace(0, 255, 64).astype(np.uint8)[None, :, None], (64, 1, 3))
    _write_photo(tmp_path, g, nm, st, ramp, ".png")
    with caplog.at_level(logging.INFO, logger="ado_warp.textures"):
        tex = photo_textures(tmp_path, seed=2, size=64)
    assert tex.sources[SAND] == str(path)
    assert tex.images[SAND] == pytest.approx(np.broadcast_to([1.0, 0.0, 0.0], (64, 64, 3)))  # BGR -> RGB
    rock = tex.images[ROCK, 10, :, 0]
    np.testing.assert_allclose(rock, rock[::-1], atol=1e-6)  # mirrored: left edge = right edge
    assert rock[0] < 0.1 and rock[31] > 0.9
    proc = procedural_textures(2, 64)
    for k in (CONCRETE, GRASS, STONE_DUST, MUD):
        assert tex.sources[k] == "procedural"
        np.testing.assert_array_equal(tex.images[k], proc.images[k])
        assert CLASSES[k].name in caplog.text
    # the world renders the photo: a flat sand course is red, shaded
    sim = SimConfig(camera_width=16, camera_height=12, rgb_noise=0.0, texture_root=str(tmp_path))
    w = World(flat_course(SAND, size=4.0), VEH, sim)
    rgb, depth, _ = w.rgbd_frame()
    ok = np.isfinite(depth)
    assert w.textures.sources[SAND] == str(path)
    assert np.all(rgb[ok] == np.rint(np.array([FLAT_SHADE, 0.0, 0.0]) * 255).astype(np.uint8))


def test_bad_texture_folder_names_the_path(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(ValueError, match="nowhere"):
        World(flat_course(CONCRETE, size=4.0), VEH, SimConfig(texture_root=str(missing)))
    with pytest.raises(ValueError, match="nowhere"):
        photo_textures(missing)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty.*not a Verti-Bench data folder"):
        photo_textures(tmp_path / "empty")
    (tmp_path / "nophotos" / "textures" / "rigid" / "rock").mkdir(parents=True)
    with pytest.raises(ValueError, match=r"nophotos.*none of the photos"):
        photo_textures(tmp_path / "nophotos")
    group, name, stem = PHOTO_TEXTURES[MUD]
    bad = tmp_path / "broken" / "textures" / group / name
    bad.mkdir(parents=True)
    (bad / f"{stem}.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(ValueError, match=rf"{stem}\.jpg: not a readable colour image"):
        photo_textures(tmp_path / "broken")


def test_verti_bench_photos_colour_the_ground():
    if not (VERTI_BENCH / "textures").is_dir():
        pytest.skip(f"Verti-Bench data not found at {VERTI_BENCH}")
    tex = photo_textures(VERTI_BENCH, size=128)
    for k, (group, name, stem) in PHOTO_TEXTURES.items():
        src = Path(tex.sources[k])
        assert src.parent.name == name and src.stem == stem and src.is_file()
        # the tile's mean colour is the photo's centre square's, in RGB order
        bgr = cv2.imread(str(src)).astype(np.float64) / 255
        h, wd = bgr.shape[:2]
        s = min(h, wd)
        crop = bgr[(h - s) // 2 : (h - s) // 2 + s, (wd - s) // 2 : (wd - s) // 2 + s]
        assert tex.images[k].reshape(-1, 3).mean(0) == pytest.approx(crop.reshape(-1, 3).mean(0)[::-1], abs=0.01)
    sand = tex.images[SAND].reshape(-1, 3).mean(0)
    assert sand[0] > sand[2] + 0.1  # sand is yellow: red above blue
    sim = SimConfig(camera_width=24, camera_height=18, depth_noise_base=0.0, depth_noise_quadratic=0.0, rgb_noise=0.0,
                    texture_root=str(VERTI_BENCH))
    w = World(flat_course(SAND, size=4.0), VEH, sim)
    rgb, depth, _ = w.rgbd_frame()
    assert w.textures.sources == photo_textures(VERTI_BENCH).sources
    ok, pts = _world_points(w, depth)
    expect = sample_texture(w.textures, np.full(len(pts), SAND), pts[:, 0], pts[:, 1]) * FLAT_SHADE
    assert np.abs(rgb[ok] / 255.0 - expect).max() <= Q
    proc = sample_texture(procedural_textures(0), np.full(len(pts), SAND), pts[:, 0], pts[:, 1]) * FLAT_SHADE
    assert np.abs(rgb[ok] / 255.0 - proc).mean() > 0.02  # not the procedural sand
