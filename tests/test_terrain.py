"""Terrain kernels against NumPy float64 references: bilinear lookup, plane fit, map updates."""

import math

import numpy as np
import pytest
import warp as wp

from ado_warp.config import MapConfig, VehicleConfig
from ado_warp.kernels import terrain as tk
from ado_warp.terrain import TerrainMap

# float32 kernels vs float64 references on heights of O(1 m): a few ulp of 1 m
ATOL_H = 2e-6
ATOL_ANGLE = 2e-6


def make_meta(origin, res, nx, ny, device):
    m = tk.MapMeta()
    m.origin = wp.vec2(*origin)
    m.resolution = res
    m.nx = nx
    m.ny = ny
    return wp.array([m], dtype=tk.MapMeta, device=device)


def bilinear_ref(h, origin, res, x, y, fallback):
    """float64 reference of height_bilinear: skip NaN corners and corners outside the grid, renormalise."""
    ny, nx = h.shape
    fx = (x - origin[0]) / res
    fy = (y - origin[1]) / res
    ix, iy = int(np.floor(fx)), int(np.floor(fy))
    tx, ty = fx - ix, fy - iy
    acc = wsum = 0.0
    for dy in (0, 1):
        for dx in (0, 1):
            cx, cy = ix + dx, iy + dy
            if not (0 <= cx < nx and 0 <= cy < ny):
                continue
            w = (tx if dx else 1 - tx) * (ty if dy else 1 - ty)
            v = h[cy, cx]
            if np.isfinite(v):
                acc += w * v
                wsum += w
    return (acc / wsum, wsum) if wsum > 1e-6 else (fallback, 0.0)


def run_bilinear(h, origin, res, pts, fallback, device):
    ny, nx = h.shape
    out = wp.zeros(len(pts), dtype=wp.vec2, device=device)
    wp.launch(
        tk.sample_heights_kernel,
        dim=len(pts),
        inputs=[wp.array(h, dtype=wp.float32, device=device), make_meta(origin, res, nx, ny, device),
                wp.array(pts, dtype=wp.vec2, device=device), fallback],
        outputs=[out],
        device=device,
    )
    return out.numpy()


def test_bilinear_random_maps_match_reference(device, rng):
    for trial in range(3):
        ny, nx = rng.integers(3, 20, size=2)
        h = rng.normal(0, 0.3, size=(ny, nx)).astype(np.float32)
        origin, res = rng.uniform(-3, 3, size=2), rng.uniform(0.02, 0.3)
        pts = np.stack([rng.uniform(origin[0] - 0.5, origin[0] + nx * res + 0.5, 200),
                        rng.uniform(origin[1] - 0.5, origin[1] + ny * res + 0.5, 200)], 1).astype(np.float32)
        got = run_bilinear(h, origin, res, pts, 0.0, device)
        ref = np.array([bilinear_ref(h.astype(np.float64), origin, res, *p, 0.0) for p in pts.astype(np.float64)])
        # tolerance: the query point is float32, so fx carries ~1e-7 relative error times the slope
        np.testing.assert_allclose(got, ref, atol=5e-5)


def test_bilinear_exact_at_cell_centres_and_midpoints(device):
    h = np.array([[0.0, 1.0], [2.0, 4.0]], dtype=np.float32)
    pts = np.array([[0, 0], [1, 0], [0, 1], [1, 1], [0.5, 0.5], [0.25, 0.0]], dtype=np.float32)
    got = run_bilinear(h, (0.0, 0.0), 1.0, pts, -9.0, device)
    # centre (0.5, 0.5): (0 + 1 + 2 + 4) / 4 = 1.75; (0.25, 0): 0.75 * 0 + 0.25 * 1 = 0.25
    np.testing.assert_allclose(got[:, 0], [0, 1, 2, 4, 1.75, 0.25], atol=ATOL_H)
    np.testing.assert_allclose(got[:, 1], 1.0, atol=ATOL_H)


def test_bilinear_outside_the_grid_is_unknown(device):
    """Ground outside the map is unknown, not the border extruded: far points get the fallback and
    weight 0; half a cell beyond the last column keeps only the inside corners' weight."""
    h = np.arange(12, dtype=np.float32).reshape(3, 4)
    pts = np.array([[-5, -5], [10, 10], [-1, 1], [1.5, 7], [3.5, 1.0], [3.0, 2.0]], dtype=np.float32)
    got = run_bilinear(h, (0.0, 0.0), 1.0, pts, -9.0, device)
    # (3.5, 1): corners (3, 1) = 7 with weight 0.5 inside, (4, 1) outside -> 7, weight 0.5
    # (3, 2): the last cell itself, 11, weight 1
    np.testing.assert_allclose(got, [[-9, 0], [-9, 0], [-9, 0], [-9, 0], [7, 0.5], [11, 1]], atol=ATOL_H)


def test_bilinear_skips_nan_cells_and_falls_back(device):
    h = np.array([[1.0, np.nan], [3.0, np.nan]], dtype=np.float32)
    pts = np.array([[0.5, 0.5], [1.0, 0.0], [0.25, 0.0]], dtype=np.float32)
    got = run_bilinear(h, (0.0, 0.0), 1.0, pts, -7.0, device)
    # (0.5,0.5): known corners 1 and 3 with weight 0.25 each -> mean 2, weight 0.5
    # (1,0): only the NaN corner has weight -> fallback -7, weight 0
    # (0.25,0): weights 0.75 (h=1) known, 0.25 unknown -> 1.0, weight 0.75
    np.testing.assert_allclose(got, [[2.0, 0.5], [-7.0, 0.0], [1.0, 0.75]], atol=ATOL_H)
    assert np.all(np.isfinite(got))


def plane_fit_ref(height_fn, geom, x, y, yaw):
    """float64 reference: numpy lstsq plane through the four contacts, then angles from the normal."""
    c, s = np.cos(yaw), np.sin(yaw)
    offs = [(geom.wheelbase / 2, geom.track / 2), (geom.wheelbase / 2, -geom.track / 2),
            (-geom.wheelbase / 2, geom.track / 2), (-geom.wheelbase / 2, -geom.track / 2)]
    P = np.array([[x + c * f - s * l, y + s * f + c * l] for f, l in offs])
    z = np.array([height_fn(px, py) for px, py in P])
    A = np.c_[P - [x, y], np.ones(4)]
    (gx, gy, c0), *_ = np.linalg.lstsq(A, z, rcond=None)
    n = np.array([-gx, -gy, 1.0]) / np.linalg.norm([-gx, -gy, 1.0])
    # body z = Rz(yaw) Ry(pitch) Rx(roll) e3 = n  ->  in the yaw frame: (cos r sin p, -sin r, cos r cos p)
    nb = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) @ n
    roll = -np.arcsin(nb[1])
    pitch = np.arctan2(nb[0], nb[2])
    return c0 + geom.ride_height / n[2], roll, pitch


GEOM_CFG = VehicleConfig(wheelbase=0.32, track=0.25)  # the geometry the hand-computed contacts below use


@pytest.mark.parametrize("gx,gy", [(0.2, 0.0), (-0.2, 0.0), (0.0, 0.3), (0.0, -0.3), (0.15, -0.25)])
@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_plane_fit_on_analytic_planes(device, gx, gy, yaw):
    """On z = 0.1 + gx x + gy y the fit is exact; check against the lstsq reference and by hand."""
    geom = tk.vehicle_geom(GEOM_CFG)
    res, n = 0.05, 81
    origin = (-2.0, -2.0)
    xs = origin[0] + np.arange(n) * res
    ys = origin[1] + np.arange(n) * res
    X, Y = np.meshgrid(xs, ys)
    plane = lambda x, y: 0.1 + gx * x + gy * y  # noqa: E731
    h = plane(X, Y).astype(np.float32)
    x, y = 0.13, -0.21
    out = wp.zeros(1, dtype=tk.vec5, device=device)
    wp.launch(tk.plane_fit_kernel, dim=1,
              inputs=[geom, wp.array(h, device=device), make_meta(origin, res, n, n, device),
                      wp.array([wp.vec3(x, y, yaw)], dtype=wp.vec3, device=device), 0.0],
              outputs=[out], device=device)
    z, roll, pitch, twist, known = out.numpy()[0]
    zr, rr, pr = plane_fit_ref(plane, GEOM_CFG, x, y, yaw)
    # bilinear interpolation of a plane is exact, so only float32 rounding remains
    assert z == pytest.approx(zr, abs=1e-5)
    assert roll == pytest.approx(rr, abs=1e-5)
    assert pitch == pytest.approx(pr, abs=1e-5)
    assert twist == pytest.approx(0.0, abs=1e-5)
    assert known == pytest.approx(1.0)
    # by hand: slope along the heading a = gx cos(yaw) + gy sin(yaw); nose-up slope -> negative pitch
    a = gx * np.cos(yaw) + gy * np.sin(yaw)
    b = -gx * np.sin(yaw) + gy * np.cos(yaw)
    assert pitch == pytest.approx(-np.arctan(a), abs=1e-5)
    assert roll == pytest.approx(np.arctan(b * np.cos(np.arctan(a))), abs=1e-5)
    assert np.sign(roll) == np.sign(b) or abs(b) < 1e-9


def test_plane_fit_known_tilt_by_hand(device):
    """A 10 deg ramp rising along +x, vehicle heading +x: pitch = -10 deg, roll = 0,
    z = 0.5 + ride_height / cos(10 deg) at x = 0 on z = 0.5 + tan(10 deg) x."""
    geom = tk.vehicle_geom(GEOM_CFG)
    t = math.tan(math.radians(10))
    n, res = 41, 0.05
    X, _ = np.meshgrid(-1 + np.arange(n) * res, -1 + np.arange(n) * res)
    h = (0.5 + t * X).astype(np.float32)
    out = wp.zeros(2, dtype=tk.vec5, device=device)
    wp.launch(tk.plane_fit_kernel, dim=2,
              inputs=[geom, wp.array(h, device=device), make_meta((-1, -1), res, n, n, device),
                      wp.array([wp.vec3(0, 0, 0), wp.vec3(0, 0, math.pi / 2)], dtype=wp.vec3, device=device), 0.0],
              outputs=[out], device=device)
    r = out.numpy()
    assert r[0, 2] == pytest.approx(-math.radians(10), abs=1e-5)
    assert r[0, 1] == pytest.approx(0.0, abs=1e-5)
    assert r[0, 0] == pytest.approx(0.5 + GEOM_CFG.ride_height / math.cos(math.radians(10)), abs=1e-5)
    # heading +y on the same ramp: the ground falls to the left (+x is to the right) -> roll = -10 deg
    assert r[1, 1] == pytest.approx(-math.radians(10), abs=1e-5)
    assert r[1, 2] == pytest.approx(0.0, abs=1e-5)


def test_plane_fit_twist_and_unknown(device):
    """A single raised contact: LS residual (twist) = dh / 4; an unknown map gives known = 0."""
    geom = tk.vehicle_geom(GEOM_CFG)
    n, res = 61, 0.01
    h = np.zeros((n, n), np.float32)
    origin = (-0.3, -0.3)
    # raise the cell under the front-left contact (0.16, 0.125) by 0.04 m, over a 3x3 patch
    ix, iy = round((0.16 + 0.3) / res), round((0.125 + 0.3) / res)
    h[iy - 1:iy + 2, ix - 1:ix + 2] = 0.04
    out = wp.zeros(2, dtype=tk.vec5, device=device)
    unknown = np.full((n, n), np.nan, np.float32)
    for i, grid in enumerate((h, unknown)):
        wp.launch(tk.plane_fit_kernel, dim=1,
                  inputs=[geom, wp.array(grid, device=device), make_meta(origin, res, n, n, device),
                          wp.array([wp.vec3(0, 0, 0)], dtype=wp.vec3, device=device), 0.2],
                  outputs=[out[i:i + 1]], device=device)
    r = out.numpy()
    assert r[0, 3] == pytest.approx(0.01, abs=1e-5)  # 0.04 / 4
    assert r[0, 0] == pytest.approx(0.01 + GEOM_CFG.ride_height * math.sqrt(1 + (0.04 / 0.64) ** 2 + (0.04 / 0.5) ** 2), abs=1e-5)
    assert r[1, 4] == 0.0 and r[1, 0] == pytest.approx(0.2 + GEOM_CFG.ride_height)


@pytest.mark.parametrize("unknown, want", [
    # which contacts (fl, fr, rl, rr) lie on unseen cells -> the (z, roll, pitch, twist) they give
    # on the plane h = 0.1 + 0.2 x + 0.1 y (x forward, y left; contacts at +-0.16, +-0.125)
    ((), "plane"),
    (("rr",), "plane"),  # three known: their plane, the ground's own
    (("fl",), "plane"),
    (("fl", "fr"), (0.1 - 0.032, math.atan(0.1), 0.0)),  # the rear pair's height and roll carried forward
    (("fl", "rl"), (0.1 - 0.0125, 0.0, -math.atan(0.2))),  # the right pair's carried across
    # each takes its axle partner's height: a = 2 (h_fr - h_rl) / (2 wheelbase), h_fr - h_rl = 0.064 - 0.025
    (("fl", "rr"), (0.1, 0.0, -math.atan(0.039 / 0.32))),
    (("fl", "fr", "rl"), (0.1 + 0.2 * -0.16 + 0.1 * -0.125, 0.0, 0.0)),  # the one known contact, level
])
def test_plane_fit_puts_unseen_contacts_on_the_seen_ground(device, unknown, want):
    """An unseen contact is placed on the ground the seen ones describe, not at the fallback height
    (which under a crest reads as a hole: a phantom twist): hand-computed planes, no twist."""
    geom = tk.vehicle_geom(GEOM_CFG)
    n, res, origin = 81, 0.01, (-0.4, -0.4)
    xs = origin[0] + np.arange(n) * res
    gx, gy = np.meshgrid(xs, xs)
    h = (0.1 + 0.2 * gx + 0.1 * gy).astype(np.float32)
    corners = {"fl": (0.16, 0.125), "fr": (0.16, -0.125), "rl": (-0.16, 0.125), "rr": (-0.16, -0.125)}
    for name in unknown:
        cx, cy = corners[name]
        ix, iy = round((cx - origin[0]) / res), round((cy - origin[1]) / res)
        h[iy - 3:iy + 4, ix - 3:ix + 4] = np.nan
    out = wp.zeros(1, dtype=tk.vec5, device=device)
    wp.launch(tk.plane_fit_kernel, dim=1,
              inputs=[geom, wp.array(h, device=device), make_meta(origin, res, n, n, device),
                      wp.array([wp.vec3(0, 0, 0)], dtype=wp.vec3, device=device), -1.0],  # fallback far below
              outputs=[out], device=device)
    z, roll, pitch, twist, known = out.numpy()[0]
    if want == "plane":
        pitch_w = -math.atan(0.2)
        want = (0.1, math.atan(0.1 * math.cos(pitch_w)), pitch_w)
        c_w = 0.1
    else:
        c_w = want[0]
    a, b = -math.tan(want[2]), math.tan(want[1]) / math.cos(want[2])
    assert z == pytest.approx(c_w + GEOM_CFG.ride_height * math.sqrt(1 + a * a + b * b), abs=1e-5)
    assert (roll, pitch) == pytest.approx(want[1:], abs=1e-5)
    assert twist == pytest.approx(0.0, abs=1e-6)
    assert known == pytest.approx(1.0 - 0.25 * len(unknown))


def test_map_cell_means_match_float64_and_ignore_point_order(device, rng):
    """Many returns per cell: each cell takes the float64 mean of its points (to the 1 um fixed
    point of the sums), bit for bit the same whatever order the points (and the atomic adds) come in."""
    cfg = MapConfig(size=1.0, resolution=0.1)
    o = TerrainMap(cfg, VehicleConfig(), centre=(0.0, 0.0), device=device).origin
    pts = np.column_stack([o[0] - 0.05 + rng.uniform(0, 1.0, 5000), o[1] - 0.05 + rng.uniform(0, 1.0, 5000),
                           rng.uniform(-0.7, 0.7, 5000)]).astype(np.float32)
    maps = []
    for order in (np.arange(len(pts)), rng.permutation(len(pts))):
        m = TerrainMap(cfg, VehicleConfig(), centre=(0.0, 0.0), device=device)
        m.integrate_points(pts[order])
        maps.append(m.heights_numpy())
    np.testing.assert_array_equal(maps[0], maps[1])
    p = pts.astype(np.float64)
    ix = np.floor((p[:, 0] - o[0]) / cfg.resolution + 0.5).astype(int)
    iy = np.floor((p[:, 1] - o[1]) / cfg.resolution + 0.5).astype(int)
    ref = np.full((10, 10), np.nan)
    for y in range(10):
        for x in range(10):
            sel = (ix == x) & (iy == y)
            ref[y, x] = p[sel, 2].mean()
    np.testing.assert_allclose(maps[0], ref, atol=2e-6)


def test_map_integrates_points_and_recentres(device):
    cfg = MapConfig(size=1.0, resolution=0.1, recentre_cells=2)
    m = TerrainMap(cfg, VehicleConfig(), centre=(0.0, 0.0), device=device)
    assert m.known_cells() == 0
    with pytest.raises(ValueError, match="all 100 cells are unknown"):
        m.check_usable()
    o = m.origin
    # two returns in one cell (mean 0.3), one in another; one far outside the window is dropped
    pts = np.array([[o[0], o[1], 0.2], [o[0] + 0.01, o[1], 0.4], [o[0] + 0.3, o[1] + 0.2, -0.1], [50, 50, 1.0]])
    m.integrate_points(pts)
    h = m.heights_numpy()
    assert h[0, 0] == pytest.approx(0.3) and h[2, 3] == pytest.approx(-0.1)
    assert m.known_cells() == 2
    var = m.variance.numpy()
    assert var[0, 0] == pytest.approx(cfg.measurement_std**2 / 2) and np.isinf(var[1, 1])
    # a second return of 0.5 at cell (2,3) with equal variance: Kalman blend -> mean -0.1 / 0.5 = 0.2
    m.integrate_points(np.array([[o[0] + 0.3, o[1] + 0.2, 0.5]]))
    assert m.heights_numpy()[2, 3] == pytest.approx(0.2)
    # recentre 3 cells along +x and 2 along +y: cell (2,3) moves to (0,0)
    before = m.heights_numpy()
    assert not m.recentre(m.centre + [0.1, 0.1])
    assert m.recentre(m.centre + [0.3, 0.2])
    after = m.heights_numpy()
    np.testing.assert_allclose(after[0, 0], before[2, 3])
    np.testing.assert_array_equal(np.isnan(after[-2:, :]), True)
    np.testing.assert_allclose(m.origin, o + [0.3, 0.2])
    assert np.isinf(m.variance.numpy()[-1, -1])


def test_footprint_fills_unknown_cells_only(device):
    cfg = MapConfig(size=1.0, resolution=0.05)
    veh = VehicleConfig()
    m = TerrainMap(cfg, veh, centre=(0.0, 0.0), device=device)
    h = np.full((m.n, m.n), np.nan, np.float32)
    h[0, 0] = 5.0
    m.set_heights(h)
    pitch = -0.1  # nose up: ground rises ahead
    state = np.zeros(9)
    state[2] = 0.3 + veh.ride_height * math.sqrt(1 + math.tan(pitch) ** 2)
    state[4] = pitch
    m.integrate_footprint(state)
    got = m.heights_numpy()
    assert got[0, 0] == 5.0
    # the cell at the centre: plane height 0.3; 0.2 m ahead: 0.3 + tan(0.1) * 0.2
    ic = round((0 - m.origin[0]) / cfg.resolution)
    assert got[ic, ic] == pytest.approx(0.3, abs=1e-5)
    assert got[ic, ic + 4] == pytest.approx(0.3 + math.tan(0.1) * (m.origin[0] + (ic + 4) * 0.05), abs=1e-5)
    # outside the footprint (0.45 m to the side) stays unknown
    assert np.isnan(got[ic + 9, ic])


@pytest.mark.parametrize("z_error", [0.0, 0.3, 0.6, 1e6, -1e6])
def test_footprint_is_not_laid_from_a_pose_that_disagrees_with_the_map(device, z_error):
    """A pose whose ground plane is more than FOOTPRINT_TOLERANCE (0.5 m) off a known cell under the
    vehicle (a state estimate gone wrong) fills nothing; within it the unknown cells are filled
    from the pose as before. The known cells never change."""
    from ado_warp.terrain import FOOTPRINT_TOLERANCE

    cfg = MapConfig(size=1.0, resolution=0.05)
    veh = VehicleConfig()
    m = TerrainMap(cfg, veh, centre=(0.0, 0.0), device=device)
    h = np.full((m.n, m.n), 0.2, np.float32)
    ic = round((0 - m.origin[0]) / cfg.resolution)
    h[ic - 1 : ic + 2, ic - 3 : ic + 4] = np.nan  # unseen ground under the robot
    m.set_heights(h)
    state = np.zeros(9)
    state[2] = 0.2 + veh.ride_height + z_error  # the plane at 0.2 m + z_error
    m.integrate_footprint(state)
    got = m.heights_numpy()
    hole = got[ic - 1 : ic + 2, ic - 3 : ic + 4]
    if abs(z_error) <= FOOTPRINT_TOLERANCE:
        np.testing.assert_allclose(hole, 0.2 + z_error, atol=1e-5)
    else:
        assert np.isnan(hole).all()
    known = np.isfinite(h)
    np.testing.assert_array_equal(got[known], h[known])


def test_map_rejects_bad_points(device):
    m = TerrainMap(MapConfig(size=1.0, resolution=0.1), VehicleConfig(), device=device)
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        m.integrate_points(np.zeros((4, 2)))


def test_uncertain_cells_read_as_unknown_and_process_noise_keeps_the_map_moving(device):
    """Process noise: a cell seen at 0 m for a long time, then at 0.1 m, moves towards 0.1 m (without
    process noise its variance shrinks as 1/n and it freezes near 0). Variance above max_variance
    makes a cell unknown in the layer the planner reads."""
    vehicle = VehicleConfig()
    cfg = MapConfig(size=1.0, resolution=0.1, measurement_std=0.01, process_noise=1e-4, max_variance=1e-3)
    m = TerrainMap(cfg, vehicle, centre=(0.0, 0.0), device=device)
    p = np.array([[0.0, 0.0, 0.0]], np.float32)
    for _ in range(200):  # 20 s of 10 Hz returns at 0 m
        m.predict(0.1)
        m.integrate_points(p)
    for _ in range(10):  # 1 s at 0.1 m
        m.predict(0.1)
        m.integrate_points(p + np.float32([0, 0, 0.1]))
    i = int(round(-m.origin[0] / cfg.resolution))  # the cell of (0, 0)
    # steady state of the scalar Kalman filter: v = q dt / 2 + sqrt((q dt)^2 / 4 + q dt r) -> gain
    # k = (v + q dt) / (v + q dt + r) with q dt = 1e-5, r = 1e-4: k = 0.27, so ten updates move the
    # estimate by 1 - (1 - k)^10 = 96% of the change (without process noise: 10 / 210 = 5%)
    assert m.estimate.numpy()[i, i] == pytest.approx(0.1, abs=0.01)
    assert m.heights.numpy()[i, i] == m.estimate.numpy()[i, i]
    # unseen for 10 s: variance grows past max_variance (1e-3) and the cell reads as unknown
    m.predict(10.0)
    assert m.variance.numpy()[i, i] > cfg.max_variance
    assert np.isnan(m.heights.numpy()[i, i]) and np.isfinite(m.estimate.numpy()[i, i])
    with pytest.raises(ValueError, match="elapsed = -1.0"):
        m.predict(-1.0)


def test_footprint_on_unseen_ground_keeps_to_the_last_pose_laid(device):
    """With no known cell under the vehicle the pose's height is checked against the last pose laid:
    an absurd z there (the car cannot climb 0.5 m between two map updates) fills nothing, a pose
    a few centimetres off it fills as before; the first pose on unseen ground has nothing to be
    checked against and is laid."""
    cfg = MapConfig(size=2.0, resolution=0.05)
    veh = VehicleConfig()
    m = TerrainMap(cfg, veh, centre=(0.0, 0.0), device=device)
    ic = round((0 - m.origin[1]) / cfg.resolution)

    def cell(x):  # the map cell at (x, 0)
        return m.heights_numpy()[ic, round((x - m.origin[0]) / cfg.resolution)]

    def pose(x, ground):
        s = np.zeros(9)
        s[0], s[2] = x, ground + veh.ride_height
        return s

    m.integrate_footprint(pose(-0.5, 0.2))  # an all-unknown map: laid
    assert cell(-0.5) == pytest.approx(0.2, abs=1e-5)
    far = -0.5 + veh.length + 0.2  # no cell of the first footprint under the vehicle there
    for z in (1e6, -1e6, 0.2 + 0.6):
        m.integrate_footprint(pose(far, z))
        assert np.isnan(cell(far)), z
    m.integrate_footprint(pose(far, 0.23))
    assert cell(far) == pytest.approx(0.23, abs=1e-5)


@pytest.mark.parametrize("roll, pitch, laid", [(0.0, 0.3, True), (0.4, -0.4, True), (0.0, 1e3, False), (0.0, -1e3, False),
                                               (1e3, 0.0, False), (0.0, 0.9, False)])
def test_footprint_is_not_laid_from_a_tilt_past_the_bound(device, roll, pitch, laid):
    """A vehicle tilted past FOOTPRINT_MAX_TILT (45 deg: cos(roll) cos(pitch) below cos 45) lays
    no footprint: a roll or pitch of 1000 rad (56 deg once wrapped) from a broken estimate, whose
    slope stays within the tolerance of the known cells under half the vehicle, is not a slope."""
    from ado_warp.terrain import FOOTPRINT_MAX_TILT

    assert (math.cos(roll) * math.cos(pitch) >= math.cos(FOOTPRINT_MAX_TILT)) == laid  # the case is what it says
    cfg = MapConfig(size=1.0, resolution=0.05)
    veh = VehicleConfig()
    m = TerrainMap(cfg, veh, centre=(0.0, 0.0), device=device)
    ic = round((0 - m.origin[0]) / cfg.resolution)
    h = np.full((m.n, m.n), np.nan, np.float32)
    h[:, : ic - 1] = 0.2  # the rear half of the footprint known, flat
    m.set_heights(h)
    state = np.zeros(9)
    state[2], state[3], state[4] = 0.2 + veh.ride_height, roll, pitch
    m.integrate_footprint(state)
    front = m.heights_numpy()[ic - 1 : ic + 2, ic + 1 : ic + 4]
    assert np.isfinite(front).all() if laid else np.isnan(front).all()


@wp.kernel(module="unique", enable_backward=False)
def _plane_fit_shared_kernel(geom: tk.VehicleGeom, heights: wp.array2d(dtype=wp.float32), meta: wp.array(dtype=tk.MapMeta),
                             poses: wp.array(dtype=wp.vec3), samples: int, fit_out: wp.array2d(dtype=wp.float32)):
    blk, lane = wp.tid()
    lanes = wp.block_dim() // samples
    s = lane // lanes
    sub = lane - s * lanes
    i = wp.min(blk * samples + s, poses.shape[0] - 1)
    contacts = wp.tile_zeros(shape=16, dtype=wp.vec2, storage="shared")
    p = poses[i]
    f = tk.plane_fit_shared(heights, meta[0], geom, p[0], p[1], p[2], 0.2, contacts, 4 * s, sub, lanes)
    for c in range(5):
        fit_out[i * wp.block_dim() + lane, c] = f[c]


@pytest.mark.usefixtures("wide_cpu_blocks")
@pytest.mark.parametrize(("block", "samples"), [(16, 4), (8, 1), (10, 2), (6, 2), (1, 1)])
def test_plane_fit_shared_is_plane_fit_bit_for_bit(device, rng, block, samples):
    """The plane fit with its four contact lookups shared out over a sample's threads gives every
    thread of the sample :func:`plane_fit`'s floats exactly: on rough ground with unseen cells and
    at poses off the map, at 4, 5 and 8 threads a sample, and alone at 3 and 1 (no sharing)."""
    geom = tk.vehicle_geom(GEOM_CFG)
    n, res = 64, 0.02
    h = (0.1 * rng.standard_normal((n, n))).astype(np.float32)
    h[rng.random((n, n)) < 0.01] = np.nan
    meta = make_meta((-0.64, -0.64), res, n, n, device)
    poses = np.column_stack([rng.uniform(-0.9, 0.9, 40), rng.uniform(-0.9, 0.9, 40), rng.uniform(-np.pi, np.pi, 40)])
    grid = wp.array(h, device=device)
    pw = wp.array(poses.astype(np.float32), dtype=wp.vec3, device=device)
    want = wp.zeros(len(poses), dtype=tk.vec5, device=device)
    wp.launch(tk.plane_fit_kernel, dim=len(poses), inputs=[geom, grid, meta, pw, 0.2], outputs=[want], device=device)
    got = wp.full((len(poses) * block, 5), np.nan, dtype=wp.float32, device=device)
    wp.launch_tiled(_plane_fit_shared_kernel, dim=(len(poses) + samples - 1) // samples, inputs=[geom, grid, meta, pw, samples],
                    outputs=[got], block_dim=block, device=device)
    lanes = block // samples
    g = got.numpy().reshape(len(poses), block, 5)
    w = want.numpy()
    for sample_lanes in range(lanes):  # every thread of a sample holds the fit
        lane_of = (np.arange(len(poses)) % samples) * lanes + sample_lanes
        np.testing.assert_array_equal(g[np.arange(len(poses)), lane_of], w)
    assert np.isfinite(w).all() and (w[:, 4] < 1.0).any() and (w[:, 4] == 1.0).any()
