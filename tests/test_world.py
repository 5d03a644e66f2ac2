"""Behaviour tests of the MuJoCo world: the car, its terrain contact, the camera and the status."""

import math

import numpy as np
import pytest

from ado_warp.config import SimConfig, VehicleConfig
from ado_warp.course import Course
from ado_warp.courses import default_course, flat_course, ramp_course
from ado_warp.state import NX, PITCH, ROLL, VX, VY, WZ, YAW, X, Y, Z
from ado_warp.terrain_classes import CONCRETE, SAND
from ado_warp.world import World, ackermann_angles

VEH = VehicleConfig()
SIM = SimConfig()

RIDE_TOL = 0.01  # m: the brief's bound on the body origin above the contact plane at rest
SPEED_TOL = 0.03  # relative: the motor model loses ~1.2% to concrete rolling resistance at 1 m/s
YAW_RATE_TOL = 0.05  # relative, against v tan(steer) / L with v the measured forward speed: at
# 0.5 m/s and steer 0.3 the lateral acceleration v^2 / R = 0.24 m/s^2 is far below mu g = 8.8
# m/s^2, so the tyres barely slip and the car should follow the kinematic bicycle closely
PITCH_TOL = math.radians(1.5)  # load transfer on a 10 deg slope: dN = m g sin(10) h / L / 2 per
# wheel = 0.94 N, spring 359 N/m -> 2.6 mm per corner -> 2 * 2.6 / 320 rad = 0.93 deg extra nose-up


@pytest.fixture(scope="module")
def flat_world():
    return World(flat_course(CONCRETE, size=8.0), VEH, SIM)


def test_ackermann_geometry():
    # hand-computed: L = 0.32, T = 0.25, delta = 0.3 -> tan = 0.30934; R = L / tan = 1.03445
    # left = atan(0.32 / (1.03445 - 0.125)) = atan(0.35186) = 0.33830; right = atan(0.32 / 1.15945) = atan(0.27599) = 0.26928
    left, right = ackermann_angles(0.3, 0.32, 0.25)
    assert left == pytest.approx(0.33830, abs=1e-4)
    assert right == pytest.approx(0.26928, abs=1e-4)
    # mirror symmetry and zero
    assert ackermann_angles(-0.3, 0.32, 0.25) == pytest.approx((-right, -left), abs=1e-12)
    assert ackermann_angles(0.0, 0.32, 0.25) == (0.0, 0.0)


def test_reset_rests_at_ride_height(flat_world):
    w = flat_world
    w.reset((2.0, 3.0, 0.7))
    s = w.state()
    assert s.shape == (NX,) and s.dtype == np.float64
    assert w.time == 0.0
    assert s[X] == pytest.approx(2.0, abs=2e-3) and s[Y] == pytest.approx(3.0, abs=2e-3)
    assert s[YAW] == pytest.approx(0.7, abs=1e-3)
    assert abs(s[Z] - VEH.ride_height) < RIDE_TOL
    assert abs(s[ROLL]) < 1e-3 and abs(s[PITCH]) < 1e-3
    assert np.all(np.abs(s[[VX, VY, WZ]]) < 1e-2)
    # the four wheels carry the whole weight, evenly (centre of mass centred)
    loads = w.wheel_loads()
    assert loads.sum() == pytest.approx(VEH.mass * 9.81, rel=0.02)
    assert np.ptp(loads) < 0.05 * loads.mean()


def test_reset_on_slope_rests_on_ground():
    course = ramp_course(10.0, run_up=1.0, ramp_length=3.0)
    w = World(course, VEH, SIM)
    w.reset((2.5, 1.0, 0.0))
    s = w.state()
    # origin ride_height above the slope plane, measured along the body z axis
    ground = course.height_at(s[X], s[Y])
    assert (s[Z] - ground) * math.cos(math.radians(10)) == pytest.approx(VEH.ride_height, abs=RIDE_TOL)
    assert s[PITCH] == pytest.approx(-math.radians(10), abs=PITCH_TOL)


def test_heightfield_matches_course():
    # a smooth course: bilinear (Course.height_at) and MuJoCo's triangles agree to well under 1 mm
    n, res = 81, 0.05
    xs = np.arange(n) * res
    X_, Y_ = np.meshgrid(xs, xs)
    heights = 0.15 * np.sin(X_ / 0.7) * np.cos(Y_ / 0.9) + 0.05 * Y_
    course = Course("smooth", heights, np.zeros((n, n), np.int32), res, (0.0, 0.0), (0.5, 0.5, 0.0), (3.5, 3.5))
    w = World(course, VEH, SIM)
    rng = np.random.default_rng(0)
    for x, y in rng.uniform(0.05, 3.95, (200, 2)):
        assert w.ground_height(x, y) == pytest.approx(course.height_at(x, y), abs=1e-3)
    assert math.isnan(w.ground_height(-1.0, 2.0))


def test_heightfield_rows_and_triangles_exact():
    # on the rough default course compare with the exact triangulation MuJoCo uses: each cell
    # split along the diagonal from (iy, ix) to (iy + 1, ix + 1); also check the row order
    course = default_course()
    w = World(course, VEH, SIM)
    h = course.heights.astype(np.float64)
    rng = np.random.default_rng(1)
    for x, y in rng.uniform(0.05, 7.95, (300, 2)):
        fx, fy = x / course.resolution, y / course.resolution
        ix, iy = int(fx), int(fy)
        tx, ty = fx - ix, fy - iy
        a, b, c, d = h[iy, ix], h[iy, ix + 1], h[iy + 1, ix + 1], h[iy + 1, ix]
        ref = a + tx * (b - a) + ty * (c - b) if tx >= ty else a + ty * (d - a) + tx * (c - d)
        assert w.ground_height(x, y) == pytest.approx(ref, abs=1e-5)
        # the camera's ray mesh is the same surface
        assert w.ground_height(x, y, camera_mesh=True) == pytest.approx(ref, abs=1e-5)


def test_accelerates_to_commanded_speed(flat_world):
    w = flat_world
    w.reset((1.0, 4.0, 0.0))
    w.step((1.0, 0.0), 2.0)
    s = w.state()
    assert s[VX] == pytest.approx(1.0, rel=SPEED_TOL)
    assert abs(s[VY]) < 0.01 and abs(s[WZ]) < 0.01 and abs(s[Y] - 4.0) < 0.02
    # speed command clipped to max_speed
    w.reset((1.0, 4.0, 0.0))
    w.step((50.0, 0.0), 2.0)
    assert w.state()[VX] == pytest.approx(VEH.max_speed, rel=SPEED_TOL)


@pytest.mark.parametrize("steer", [0.3, -0.3])
def test_turns_with_bicycle_yaw_rate(flat_world, steer):
    w = flat_world
    w.reset((4.0, 4.0, 0.0))
    w.step((0.5, steer), 2.0)  # settle into the steady turn
    wz, vx = [], []
    for _ in range(20):
        w.step((0.5, steer), 0.05)
        s = w.state()
        wz.append(s[WZ])
        vx.append(s[VX])
    wz, vx = np.mean(wz), np.mean(vx)
    bicycle = vx * math.tan(steer) / VEH.wheelbase
    assert np.sign(wz) == np.sign(steer)  # positive steer turns left (yaw increases)
    assert wz == pytest.approx(bicycle, rel=YAW_RATE_TOL)
    # and against the commanded speed (the car runs ~6% below it in the turn: scrub, rolling resistance)
    assert wz == pytest.approx(0.5 * math.tan(steer) / VEH.wheelbase, rel=0.12)


def test_climbs_ramp_with_matching_pitch():
    slope = 10.0
    course = ramp_course(slope, run_up=1.5, ramp_length=3.0)
    w = World(course, VEH, SIM)
    w.step((1.0, 0.0), 3.5)
    s = w.state()
    x0 = course.meta["ramp_start_x"]
    assert s[X] > x0 + 1.0  # well onto the ramp
    assert s[PITCH] == pytest.approx(-math.radians(slope), abs=PITCH_TOL)  # nose up = negative pitch
    assert s[Z] == pytest.approx(course.height_at(s[X], s[Y]) + VEH.ride_height / math.cos(math.radians(slope)), abs=0.015)
    assert 0.6 < s[VX] < 0.97  # the motor slows on the incline at the same command


def test_slower_on_sand_than_on_concrete():
    v = {}
    for label in (CONCRETE, SAND):
        w = World(flat_course(label, size=6.0), VEH, SIM)
        w.reset((0.6, 3.0, 0.0))
        w.step((1.0, 0.0), 3.0)
        assert np.all(w.wheel_contacts() == label)
        v[label] = w.state()[VX]
    assert v[SAND] < 0.9 * v[CONCRETE]


def test_wheel_contacts_and_friction_follow_terrain():
    n, res = 81, 0.05
    labels = np.full((n, n), CONCRETE, np.int32)
    labels[:, 40:] = SAND  # x >= 2.0 m is sand
    course = Course("split", np.zeros((n, n)), labels, res, (0.0, 0.0), (2.0, 2.0, 0.0), (3.5, 2.0))
    w = World(course, VEH, SIM)
    # origin at x = 2.0: front wheels at 2.16 on sand, rear wheels at 1.84 on concrete
    assert w.wheel_contacts().tolist() == [SAND, SAND, CONCRETE, CONCRETE]


def test_steering_servo_rate_limit(flat_world):
    w = flat_world
    w.reset((4.0, 4.0, 0.0))
    dt = 0.02
    w.step((0.0, 0.5), dt)
    assert w.steer_angle == pytest.approx(VEH.steer_rate * dt, abs=1e-9)  # 6.5 * 0.02 = 0.13 rad
    prev = w.steer_joint_angles()
    for _ in range(4):
        w.step((0.0, 0.5), dt)
        now = w.steer_joint_angles()
        # the inner wheel moves faster than the centre angle: d(left)/d(delta) <= 1.4 here
        assert np.all(np.abs(now - prev) <= 1.4 * VEH.steer_rate * dt + 1e-3)
        prev = now
    w.step((0.0, 0.5), 0.2)
    assert w.steer_angle == pytest.approx(0.5)
    assert w.steer_joint_angles() == pytest.approx(ackermann_angles(0.5, VEH.wheelbase, VEH.track), abs=0.01)
    # clipped to max_steer
    w.step((0.0, 3.0), 0.5)
    assert w.steer_angle == pytest.approx(VEH.max_steer)


def test_depth_points_of_flat_ground(flat_world):
    w = flat_world
    w.reset((1.0, 4.0, 0.3))
    img = w.depth_image()
    h, wd = SIM.camera_height, SIM.camera_width
    assert img.shape == (h, wd) and img.dtype == np.float32
    valid = np.isfinite(img)
    assert 0.3 < valid.mean() < 0.95  # ground below, nothing within range above the horizon
    assert np.all(img[valid] > 0) and np.all(img[valid] <= SIM.camera_max_range)
    assert not valid[0].any() and valid[-1].all()  # top row sky, bottom row ground
    pts = w.depth_points()
    assert pts.shape == (valid.sum(), 3) and pts.dtype == np.float32
    assert np.abs(pts[:, 2]).max() < 1e-4  # on the ground
    # inside the field of view: project back with the pose and intrinsics
    fx, fy, cx, cy = w.camera_intrinsics()
    assert fx == pytest.approx(0.5 * wd / math.tan(math.radians(SIM.camera_fov) / 2))
    T = w.camera_pose()
    cam = (pts.astype(np.float64) - T[:3, 3]) @ T[:3, :3]
    assert np.all(cam[:, 2] > 0)
    u, v = fx * cam[:, 0] / cam[:, 2] + cx, fy * cam[:, 1] / cam[:, 2] + cy
    assert np.all((u > -0.5) & (u < wd - 0.5) & (v > -0.5) & (v < h - 0.5))
    assert np.allclose(cam[:, 2], img[valid], atol=1e-4)  # depth is along the optical axis
    # ground seen from about 0.45 m ahead of the body origin out to the range limit
    s = w.state()
    ahead = (pts[:, 0] - s[X]) * math.cos(s[YAW]) + (pts[:, 1] - s[Y]) * math.sin(s[YAW])
    assert 0.3 < ahead.min() < 0.6 and ahead.max() > 3.0
    # camera mount: offset ahead of and above the origin, tilted down
    assert T[:3, 3] == pytest.approx(
        [s[X] + SIM.camera_offset_x * math.cos(0.3), s[Y] + SIM.camera_offset_x * math.sin(0.3), s[Z] + SIM.camera_offset_z],
        abs=2e-3,
    )
    assert -T[2, 2] == pytest.approx(math.sin(math.radians(SIM.camera_pitch)), abs=2e-3)


def test_status_goal_off_map_rollover_stuck():
    course = flat_course(CONCRETE, size=4.0)
    w = World(course, VEH, SIM)
    assert w.status() is None
    # goal
    w.reset((course.goal[0] - 0.2, course.goal[1], 0.0))
    assert w.status() == "goal"
    # off the map: drive out over the +x edge
    w.reset((3.2, 2.0, 0.0))
    for _ in range(100):
        w.step((1.0, 0.0), 0.05)
        if w.status() == "off_map":
            break
    assert w.status() == "off_map"
    # rollover: start on its side
    w.reset((2.0, 2.0, 0.0), roll=math.pi / 2)
    assert w.status() == "rollover"
    # stuck: not moving for stuck_time (only reported once that much time has passed)
    w.reset((1.0, 1.0, 0.0))
    w.step((0.0, 0.0), SIM.stuck_time - 0.5)
    assert w.status() is None
    w.step((0.0, 0.0), 0.6)
    assert w.status() == "stuck"
    # moving is not stuck
    w.reset((0.6, 1.0, 0.0))
    w.step((0.5, 0.0), SIM.stuck_time + 0.5)
    assert w.status() is None


def test_bad_command_raises_naming_it(flat_world):
    w = flat_world
    with pytest.raises(ValueError, match="speed"):
        w.step((float("nan"), 0.0), 0.02)
    with pytest.raises(ValueError, match="steer"):
        w.step((0.5, float("inf")), 0.02)
    with pytest.raises(ValueError, match="duration"):
        w.step((0.5, 0.0), float("nan"))
    with pytest.raises(ValueError, match="command"):
        w.step((0.5,), 0.02)


def test_step_is_whole_timesteps(flat_world):
    w = flat_world
    w.reset()
    w.step((0.5, 0.0), 0.0203)
    assert w.time == pytest.approx(10 * SIM.timestep)


def test_vehicle_geometry_checked():
    with pytest.raises(ValueError, match="ride_height"):
        World(flat_course(), VehicleConfig(ride_height=0.05), SIM)
