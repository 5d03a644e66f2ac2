"""The ground-truth world: a 1/10-scale crawler on a course, simulated with MuJoCo.

This is the stand-in for the real robot and its motion-capture and depth-camera sensors. It knows
the course (:class:`ado_warp.course.Course`) and the vehicle (:class:`ado_warp.config.VehicleConfig`),
never the planner or the dynamics models.
"""

from __future__ import annotations

import math
from collections import deque

import mujoco
import numpy as np

from ado_warp.camera import RGBDCamera, add_ray_mesh
from ado_warp.camera import surface_normals as _surface_normals
from ado_warp.config import SimConfig, VehicleConfig
from ado_warp.course import Course
from ado_warp.state import NX, PITCH, ROLL, VX, VY, WZ, YAW, X, Y, Z
from ado_warp.terrain_classes import CLASSES, TYRE_WIDTH, bekker_sinkage, slip_ratio
from ado_warp.textures import Textures

WHEELS = ("fl", "fr", "rl", "rr")
"""Wheel order of every per-wheel array: front-left, front-right, rear-left, rear-right."""

# Numbers of the car model that VehicleConfig does not carry (sources in the World docstring).
_WHEEL_MASS_FRACTION = 0.0375  # 0.12 kg wheel + tyre of a 3.2 kg car
_CARRIER_MASS_FRACTION = 0.0156  # 0.05 kg knuckle / axle carrier per corner
_WHEEL_WIDTH = TYRE_WIDTH  # m, 1.9" crawler tyre
_CHASSIS_HEIGHT = 0.12  # m, height of the box over which the sprung mass is spread
_RIDE_FREQUENCY = 3.8  # Hz, sprung-mass natural frequency per corner
_RIDE_DAMPING = 0.5  # damping ratio of the suspension
_DRIVE_ARMATURE = 8e-4  # kg m^2 per wheel, motor rotor reflected through the gearbox
_STEER_KP = 80.0  # N m / rad, steering servo position gain
_STEER_ARMATURE = 2e-3  # kg m^2, servo gear train reflected to the steering axis
_STEER_TORQUE = 1.5  # N m, servo stall torque (15 kg cm class)
_CONTACT_SOLREF = (0.005, 1.0)  # s, damping ratio: stiff soft contact (time constant >= 2 timesteps)
_TERRAIN_GROUP = 0  # geom group of the terrain heightfield (contacts)
_CONTACT_EVERY = 5  # physics steps between updates of wheel friction and rolling resistance
_STUCK_SAMPLE = 0.1  # s, spacing of the position samples behind World.status() "stuck"
_ESC_INTEGRAL_TIME = 0.25  # s, integral time of the ESC's speed loop (> the 0.12 s wheel-car lag)
_SINK_RATE = 0.05  # m/s, largest rate of change of a wheel's sinkage (entering / leaving a rut)
_SLIP_TIME = 0.1  # s, time constant of the slip and soil-load filters (the soil shears and
# compacts over a few cm of travel; faster filters let sinkage, load and slip ring together)


def _euler_zyx(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) [rad] of a rotation matrix R = Rz(yaw) Ry(pitch) Rx(roll)."""
    pitch = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def _quat_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """MuJoCo quaternion (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def ackermann_angles(delta: float, wheelbase: float, track: float) -> tuple[float, float]:
    """Left and right front-wheel angles [rad] for a centre (bicycle) steering angle ``delta`` [rad].

    Both wheels turn about the same centre on the rear-axle line: tan(left) = L tan(d) / (L - T/2
    tan(d)), tan(right) = L tan(d) / (L + T/2 tan(d)); positive = left.
    """
    t = math.tan(delta)
    # the denominators stay positive for |delta| < atan(2 L / T) (about 1.2 rad for this car)
    return math.atan2(wheelbase * t, wheelbase - 0.5 * track * t), math.atan2(wheelbase * t, wheelbase + 0.5 * track * t)


class World:
    """A 1/10-scale four-wheel-drive crawler on a course heightfield, simulated with MuJoCo.

    The car (all numbers from :class:`VehicleConfig` unless listed here):

    * Chassis: a free body of the sprung mass ``mass - 4 * 0.053 mass`` (2.52 kg at the default
      3.2 kg), centre of mass at the body origin, inertia of a uniform box 0.85 length x 0.7 width x
      0.12 m (the mass of a crawler sits inside its frame rails, not out to the bumpers). Its
      collision box spans the full length and width, from the body origin up 0.09 m, so its
      underside clears the ground by ``ride_height`` (0.11 m): rocks taller than that hit it.
    * Suspension: each corner an independent slide joint along body z, with a spring giving a
      3.8 Hz sprung-mass frequency (1.2 Hz of a full-size car, Froude-scaled by sqrt(10)) and
      damping ratio 0.5 (oil shocks of a crawler), travel +/- ``suspension_travel`` about the
      loaded rest position (static deflection g / (2 pi f)^2 = 17 mm). At rest the body origin is
      ``ride_height`` above the wheel-contact plane (wheel centres ``ride_height - wheel_radius``
      below the origin).
    * Wheels: 0.12 kg (1.9" crawler wheel and tyre), spin inertia 0.8 m r^2 / 2, collision sphere
      of ``wheel_radius`` (a sphere rolls like the tyre and is the cheapest and smoothest shape on
      a heightfield). Each spin joint has 8e-4 kg m^2 armature: a 540 motor rotor (about 2e-6 kg
      m^2) through the 35:1 reduction, shared by four wheels.
    * Steering: Ackermann on the front wheels (hinge about body z per wheel, left/right angles from
      :func:`ackermann_angles` for the centre angle), driven by a servo whose centre angle follows
      the command at most ``steer_rate`` and is limited to ``max_steer``; each hinge tracks it with
      an 80 N m/rad, critically damped position actuator (torque limit 1.5 N m, a 15 kg cm servo;
      about 10 ms lag) and 2e-3 kg m^2 armature (servo gear train).
    * Drive: all-wheel drive with locked differentials, as four wheel motors that share one ESC
      (:meth:`_update_drive`): a brushed motor's linear torque-speed curve T = T_s (u - omega /
      omega_f) per wheel, T_s = ``wheel_torque`` (stall), omega_f = ``motor_kv`` x
      ``battery_voltage`` / ``gear_ratio`` (free speed, 44.3 rad/s = 2.44 m/s by default; sources
      in :class:`VehicleConfig`), and a speed-controlling ESC whose command is the wheel-speed
      target v_cmd / r: duty u = no-load duty + PI on the mean wheel-speed error, |u| <= 1. The
      car holds the commanded speed under load (rolling resistance, slopes) while the motor curve
      has torque left, and reaches ``max_speed`` on flat concrete (measured 2.00 m/s within
      0.5 s). Every wheel gets torque whatever the others do (a lifted wheel cannot take it from
      the rest, the point of diff locks); a wheel may turn a little faster or slower than the
      others in a turn, against the motor's slope T_s / omega_f, which stands in for the tyre
      compliance that MuJoCo's rigid Coulomb contact lacks (tying the wheels with equality
      constraints gave 64% of the kinematic yaw rate; here the car turns within 5% of it).
    * Terrain contact: every 5 physics steps (10 ms) each wheel's sliding friction is set to ``mu``
      of the terrain class under its centre (wheel geoms have contact priority, so their value is
      used), and rolling resistance ``crr * N * r`` (N = that wheel's normal contact force) is set
      as dry friction on its spin joint (:mod:`ado_warp.terrain_classes`): MuJoCo solves it as a
      constraint, so it resists rolling without ever driving the wheel backwards.
    * Deformable classes (sand, stone dust, mud; :meth:`_update_deformation`): the wheel sinks by
      Bekker's sinkage at its load (its collision sphere shrinks, so the car sits lower: 9.0 mm on
      sand) and slips by the Janosi-Hanamoto slip ratio at the traction it transmits (the wheel
      turns 1 / (1 - i) times faster than it rolls over the ground: 0.22 on sand at steady speed).
    * Physics: MuJoCo, ``sim.timestep``, implicit-fast integrator (motor and damper terms implicit),
      pyramidal friction cones, contact solref (5 ms, critical).

    Sensors: ground-truth pose (:meth:`state`, like the paper's motion capture) and an RGB-D
    camera (:mod:`ado_warp.camera`, which documents its geometry, time-of-flight depth noise,
    texture, shading and colour noise): depth (:meth:`depth_image`, :meth:`depth_points`), colour
    (:meth:`rgb_image`) or both of the same rays (:meth:`rgbd_frame`), ray-cast against the terrain
    only, mounted ``camera_offset_x`` ahead of and ``camera_offset_z`` above the body origin,
    tilted ``camera_pitch`` down. Its depth and colour noise streams (seeded with ``sim.seed``)
    restart with :meth:`reset`.

    Attributes:
        course: the course the world is built on.
        vehicle: the vehicle settings.
        sim: the simulation settings.
        model: the MuJoCo model.
        data: the MuJoCo data.
    """

    def __init__(self, course: Course, vehicle: VehicleConfig | None = None, sim: SimConfig | None = None):
        """Build the MuJoCo model of ``course`` and the car, and reset the car to ``course.start``."""
        self.course = course
        self.vehicle = vehicle = vehicle if vehicle is not None else VehicleConfig()
        self.sim = sim = sim if sim is not None else SimConfig()
        if vehicle.ride_height <= vehicle.wheel_radius:
            raise ValueError(
                f"vehicle.ride_height = {vehicle.ride_height} must exceed vehicle.wheel_radius = {vehicle.wheel_radius}"
            )
        top = self._free_speed() * vehicle.wheel_radius
        if top <= max(vehicle.max_speed, -vehicle.min_speed):
            raise ValueError(
                f"vehicle.max_speed = {vehicle.max_speed} / min_speed = {vehicle.min_speed} m/s: the motor's free speed "
                f"motor_kv * battery_voltage / gear_ratio * wheel_radius = {top:.3f} m/s must exceed both"
            )
        self._xml = self._mjcf()
        spec = mujoco.MjSpec.from_string(self._xml)
        add_ray_mesh(spec, course)
        self.model = m = spec.compile()
        h = course.heights.astype(np.float64)
        hmin = float(h.min())
        m.hfield_data[:] = ((h - hmin) / max(float(h.max()) - hmin, 1e-3)).ravel()
        self.data = mujoco.MjData(m)

        name = lambda kind, n: mujoco.mj_name2id(m, kind, n)  # noqa: E731
        J, G, A, B = mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_GEOM, mujoco.mjtObj.mjOBJ_ACTUATOR, mujoco.mjtObj.mjOBJ_BODY
        self._chassis = name(B, "chassis")
        self._wheel_geoms = np.array([name(G, f"wheel_{w}") for w in WHEELS])
        self._spin_dofs = np.array([m.jnt_dofadr[name(J, f"spin_{w}")] for w in WHEELS])
        self._steer_qadr = np.array([m.jnt_qposadr[name(J, f"steer_{w}")] for w in ("fl", "fr")])
        self._act_steer = np.array([name(A, f"steer_{w}") for w in ("fl", "fr")])
        self._act_drive = np.array([name(A, f"drive_{w}") for w in WHEELS])
        self._free_qadr = m.jnt_qposadr[name(J, "root")]
        self._geom_to_wheel = {int(g): i for i, g in enumerate(self._wheel_geoms)}

        self._mu = np.array([c.mu for c in CLASSES])
        self._crr = np.array([c.crr for c in CLASSES])
        self._soils = [c.soil for c in CLASSES]
        n_car = self._car_numbers()
        self._omega_free = n_car["free_speed"]
        self._drive_kv = n_car["drive_kv"]
        self._sink = np.zeros(4)  # m, current sinkage per wheel
        self._soil_load = np.zeros(4)  # N, wheel loads low-passed with _SLIP_TIME
        self._slip = np.zeros(4)  # current longitudinal slip ratio per wheel
        self._ratio = np.ones(4)  # wheel (motor-side) speed per spin-joint speed
        self._duty = 0.0
        self._esc_integral = 0.0
        self._omega_target = 0.0
        self._wheel_load = np.zeros(4)
        self._wheel_labels = np.zeros(4, np.int64)
        self._substep = 0
        self._ground_group = np.zeros(6, np.uint8)  # ground_height: the heightfield the wheels touch
        self._ground_group[_TERRAIN_GROUP] = 1
        self._ray_geomid = np.zeros(1, np.int32)
        self._ground_top = float(course.heights.max()) + 1.0

        self._camera = RGBDCamera(course, sim, m, self.data, self._chassis)

        self.reset()

    # ------------------------------------------------------------------------------------------
    # model

    def _car_numbers(self) -> dict:
        """Masses [kg], spring [N/m] and damper [N s/m] per corner, spring reference and gains of the car."""
        v = self.vehicle
        g = 9.81
        m_wheel = _WHEEL_MASS_FRACTION * v.mass
        m_carrier = _CARRIER_MASS_FRACTION * v.mass
        m_chassis = v.mass - 4 * (m_wheel + m_carrier)
        corner_load = m_chassis * g / 4  # N on each spring at rest (centre of mass centred)
        k = (m_chassis / 4) * (2 * math.pi * _RIDE_FREQUENCY) ** 2
        c = 2 * _RIDE_DAMPING * math.sqrt(k * m_chassis / 4)
        return {
            "m_wheel": m_wheel,
            "m_carrier": m_carrier,
            "m_chassis": m_chassis,
            "k": k,
            "c": c,
            "springref": -corner_load / k,
            "wheel_z": -(v.ride_height - v.wheel_radius),
            "free_speed": self._free_speed(),
            "drive_kv": v.wheel_torque / self._free_speed(),
            "steer_kv": 2 * math.sqrt(_STEER_KP * _STEER_ARMATURE),
        }

    def _free_speed(self) -> float:
        """Free (no-load) wheel speed at full battery voltage [rad/s]: KV V / gear ratio."""
        v = self.vehicle
        return v.motor_kv * v.battery_voltage * 2.0 * math.pi / 60.0 / v.gear_ratio

    def _mjcf(self) -> str:
        """The MJCF of the terrain and the car (heightfield data is filled in after compiling)."""
        c, v, s = self.course, self.vehicle, self.sim
        n = self._car_numbers()
        solref = f"{_CONTACT_SOLREF[0]} {_CONTACT_SOLREF[1]}"
        ny, nx = c.heights.shape
        rx, ry = 0.5 * (nx - 1) * c.resolution, 0.5 * (ny - 1) * c.resolution
        hmin = float(c.heights.min())
        elev = max(float(c.heights.max()) - hmin, 1e-3)
        px, py = c.origin[0] + rx, c.origin[1] + ry
        Lc, Wc = 0.85 * v.length, 0.7 * v.width
        mc = n["m_chassis"]
        ixx = mc / 12 * (Wc**2 + _CHASSIS_HEIGHT**2)
        iyy = mc / 12 * (Lc**2 + _CHASSIS_HEIGHT**2)
        izz = mc / 12 * (Lc**2 + Wc**2)
        r, mw, mk = v.wheel_radius, n["m_wheel"], n["m_carrier"]
        i_spin = 0.8 * mw * r**2 / 2
        i_tr = mw * (3 * r**2 + _WHEEL_WIDTH**2) / 12
        i_k = mk * 0.03**2 / 6  # 3 cm knuckle
        box_h = 0.045  # half height of the chassis collision box
        corners = {
            "fl": (0.5 * v.wheelbase, 0.5 * v.track),
            "fr": (0.5 * v.wheelbase, -0.5 * v.track),
            "rl": (-0.5 * v.wheelbase, 0.5 * v.track),
            "rr": (-0.5 * v.wheelbase, -0.5 * v.track),
        }
        steer_range = min(v.max_steer + 0.4, 1.5)
        bodies = []
        for w, (x, y) in corners.items():
            steer = ""
            if w in ("fl", "fr"):
                steer = (
                    f'<joint name="steer_{w}" type="hinge" axis="0 0 1" range="{-steer_range} {steer_range}" '
                    f'armature="{_STEER_ARMATURE}"/>'
                )
            bodies.append(
                f"""
      <body name="carrier_{w}" pos="{x} {y} {n["wheel_z"]}">
        <joint name="susp_{w}" type="slide" axis="0 0 1" range="{-v.suspension_travel} {v.suspension_travel}"
               stiffness="{n["k"]}" springref="{n["springref"]}" damping="{n["c"]}"/>
        {steer}
        <inertial pos="0 0 0" mass="{mk}" diaginertia="{i_k} {i_k} {i_k}"/>
        <body name="wheel_{w}">
          <joint name="spin_{w}" type="hinge" axis="0 1 0" armature="{_DRIVE_ARMATURE}"/>
          <inertial pos="0 0 0" mass="{mw}" diaginertia="{i_tr} {i_spin} {i_tr}"/>
          <geom name="wheel_{w}" type="sphere" size="{r}" group="2" contype="1" conaffinity="0" condim="3"
                priority="1" friction="{CLASSES[0].mu} 0.005 0.0001" solref="{solref}"/>
        </body>
      </body>"""
            )
        actuators = []
        for w in ("fl", "fr"):
            actuators.append(
                f'<position name="steer_{w}" joint="steer_{w}" kp="{_STEER_KP}" kv="{n["steer_kv"]}" '
                f'forcerange="{-_STEER_TORQUE} {_STEER_TORQUE}" ctrlrange="{-steer_range} {steer_range}"/>'
            )
        for w in WHEELS:
            actuators.append(
                f'<velocity name="drive_{w}" joint="spin_{w}" kv="{n["drive_kv"]}"/>'
            )
        return f"""<mujoco model="ado_world">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{s.timestep}" integrator="implicitfast" cone="pyramidal" gravity="0 0 -9.81"/>
  <asset>
    <hfield name="terrain" nrow="{ny}" ncol="{nx}" size="{rx} {ry} {elev} 0.2"/>
  </asset>
  <worldbody>
    <geom name="terrain" type="hfield" hfield="terrain" pos="{px} {py} {hmin}" group="{_TERRAIN_GROUP}"
          contype="1" conaffinity="1" condim="3" friction="0.1 0.005 0.0001" solref="{solref}"/>
    <body name="chassis" pos="{c.start[0]} {c.start[1]} {hmin + 1.0}">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="{mc}" diaginertia="{ixx} {iyy} {izz}"/>
      <geom name="chassis" type="box" size="{0.5 * v.length} {0.5 * v.width} {box_h}" pos="0 0 {box_h}"
            group="1" contype="1" conaffinity="0" condim="3" friction="0.6 0.005 0.0001" solref="{solref}"/>
      {"".join(bodies)}
    </body>
  </worldbody>
  <actuator>
    {chr(10).join("    " + a for a in actuators)}
  </actuator>
</mujoco>
"""

    # ------------------------------------------------------------------------------------------
    # simulation

    @property
    def time(self) -> float:
        """Simulated time since the last :meth:`reset` [s]."""
        return float(self.data.time)

    @property
    def steer_angle(self) -> float:
        """Current centre steering angle of the servo [rad] (positive = left)."""
        return self._servo

    def steer_joint_angles(self) -> np.ndarray:
        """Measured angles of the left and right steering hinges [rad], shape (2,)."""
        return self.data.qpos[self._steer_qadr].copy()

    def reset(self, start=None, *, roll: float = 0.0, pitch: float = 0.0) -> None:
        """Place the car at ``start`` resting on the ground, let it settle, and set time to 0.

        Args:
            start: (x [m], y [m], yaw [rad]); None = ``course.start``.
            roll: initial roll [rad] (0: aligned with the ground plane under the wheels).
            pitch: initial pitch [rad], positive = nose down (0: aligned with the ground plane).
                With a non-zero roll or pitch the car is dropped from 0.35 m above the ground.
        """
        x, y, yaw = (float(v) for v in (start if start is not None else self.course.start))
        for nm, val in (("x", x), ("y", y), ("yaw", yaw), ("roll", roll), ("pitch", pitch)):
            if not math.isfinite(val):
                raise ValueError(f"reset: {nm} = {val!r} must be finite")
        if not self.course.contains(x, y):
            raise ValueError(f"reset: start ({x}, {y}) lies outside the course extent {self.course.extent}")
        m, d, v = self.model, self.data, self.vehicle
        mujoco.mj_resetData(m, d)
        cy, sy = math.cos(yaw), math.sin(yaw)
        # ground plane under the four wheels: z = a + b (forward) + c (left)
        pts = [(0.5 * v.wheelbase * sx, 0.5 * v.track * sl) for sx, sl in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
        hs = [self.course.height_at(x + f * cy - lat * sy, y + f * sy + lat * cy) for f, lat in pts]
        slope_f = (hs[0] + hs[1] - hs[2] - hs[3]) / (2 * v.wheelbase)
        slope_l = (hs[0] + hs[2] - hs[1] - hs[3]) / (2 * v.track)
        ground = sum(hs) / 4
        if roll == 0.0 and pitch == 0.0:
            pitch_g = -math.atan(slope_f)  # nose up on an uphill slope = negative pitch
            roll_g = math.atan(slope_l * math.cos(pitch_g))
            z = ground + v.ride_height / (math.cos(pitch_g) * math.cos(roll_g)) + 0.003
        else:
            roll_g, pitch_g = roll, pitch
            z = ground + 0.35
        d.qpos[self._free_qadr : self._free_qadr + 3] = (x, y, z)
        d.qpos[self._free_qadr + 3 : self._free_qadr + 7] = _quat_zyx(roll_g, pitch_g, yaw)
        self._servo = 0.0
        self._command = (0.0, 0.0)
        self._camera.reset()
        self._sink[:] = 0.0
        self._slip[:] = 0.0
        self._soil_load[:] = v.mass * 9.81 / 4
        self._ratio[:] = 1.0
        m.geom_size[self._wheel_geoms, 0] = v.wheel_radius
        m.actuator_gainprm[self._act_drive, 0] = self._drive_kv
        m.actuator_biasprm[self._act_drive, 2] = -self._drive_kv
        self._duty = 0.0
        self._esc_integral = 0.0
        self._omega_target = 0.0
        d.ctrl[self._act_drive] = 0.0
        self._next_sample = math.inf  # no stuck samples while settling
        self._substep = 0
        mujoco.mj_forward(m, d)
        n_settle = int(round(self.sim.settle_time / self.sim.timestep))
        self._run(n_settle)
        d.time = 0.0
        self._history = deque()
        self._sample()

    def step(self, command, duration: float) -> None:
        """Apply ``command`` for ``duration`` seconds of simulated time.

        Args:
            command: (speed [m/s], steer [rad], positive = left); clipped to the vehicle limits
                (``min_speed``..``max_speed``, +/- ``max_steer``). The steering servo moves towards
                the commanded angle at most ``steer_rate``.
            duration: time to simulate [s], rounded to a whole number of ``sim.timestep`` steps.

        Raises:
            ValueError: a command entry or the duration is NaN/inf, or the command is malformed.
        """
        try:
            speed, steer = (float(c) for c in command)
        except (TypeError, ValueError):
            raise ValueError(f"command must be (speed, steer), got {command!r}") from None
        for nm, val in (("speed", speed), ("steer", steer)):
            if not math.isfinite(val):
                raise ValueError(f"command {nm} = {val!r} must be finite")
        duration = float(duration)
        if not (math.isfinite(duration) and duration >= 0):
            raise ValueError(f"duration = {duration!r} must be finite and >= 0 s")
        v = self.vehicle
        speed = min(max(speed, v.min_speed), v.max_speed)
        steer = min(max(steer, -v.max_steer), v.max_steer)
        if (speed, steer) != self._command:  # a new command reaches the ESC now; an unchanged one
            # changes nothing, so stepping in pieces gives the same motion as one call
            self._command = (speed, steer)
            self._omega_target = speed / v.wheel_radius
            self._update_drive(0.0)
        self._run(int(round(duration / self.sim.timestep)))

    def _run(self, n: int) -> None:
        """Advance ``n`` physics steps with the steering servo and the terrain-dependent contact."""
        m, d, v = self.model, self.data, self.vehicle
        max_move = v.steer_rate * self.sim.timestep
        target = self._command[1]
        act_l, act_r = int(self._act_steer[0]), int(self._act_steer[1])
        L, T = v.wheelbase, v.track
        for _ in range(n):
            err = target - self._servo
            if err != 0.0:
                self._servo += max(-max_move, min(max_move, err))
                d.ctrl[act_l], d.ctrl[act_r] = ackermann_angles(self._servo, L, T)
            if self._substep % _CONTACT_EVERY == 0:
                self._update_terrain_contact()
                self._update_deformation()
                self._update_drive(_CONTACT_EVERY * self.sim.timestep)
            self._substep += 1
            mujoco.mj_step(m, d)
            if d.time >= self._next_sample:
                self._sample()

    def _sample(self) -> None:
        """Record the chassis position for the stuck test."""
        p = self.data.xpos[self._chassis]
        t = float(self.data.time)
        self._history.append((t, float(p[0]), float(p[1])))
        while self._history and self._history[0][0] < t - self.sim.stuck_time - 2 * _STUCK_SAMPLE:
            self._history.popleft()
        self._next_sample = t + _STUCK_SAMPLE - 1e-9

    def _update_terrain_contact(self) -> None:
        """Set each wheel's friction and rolling resistance from the terrain class under it.

        Sliding friction: the wheel geom's ``mu`` (it has contact priority over the terrain).
        Rolling resistance: dry friction on the wheel's spin joint of ``crr * N * r`` [N m], with
        N the wheel's normal contact force of the last step; MuJoCo solves joint friction as a
        constraint, so it resists rolling without ever driving the wheel backwards.
        """
        m, d, c = self.model, self.data, self.course
        ny, nx = c.heights.shape
        labels = self._wheel_labels
        for i, g in enumerate(self._wheel_geoms):
            px, py = d.geom_xpos[g, 0], d.geom_xpos[g, 1]
            ix = min(max(int(round((px - c.origin[0]) / c.resolution)), 0), nx - 1)
            iy = min(max(int(round((py - c.origin[1]) / c.resolution)), 0), ny - 1)
            labels[i] = c.labels[iy, ix]
        m.geom_friction[self._wheel_geoms, 0] = self._mu[labels]
        # normal force per wheel (pyramidal cone, condim 3: the sum of the four edge forces)
        load = self._wheel_load
        load[:] = 0.0
        gw = self._geom_to_wheel
        con = d.contact
        for i in range(d.ncon):
            wi = gw.get(int(con.geom1[i]), gw.get(int(con.geom2[i])))
            a = con.efc_address[i]
            if wi is not None and a >= 0:
                load[wi] += d.efc_force[a : a + 4].sum()
        m.dof_frictionloss[self._spin_dofs] = self._crr[labels] * load * (self.vehicle.wheel_radius - self._sink)

    def _update_deformation(self) -> None:
        """Sinkage and slip of each wheel on a deformable class (:mod:`ado_warp.terrain_classes`).

        Sinkage: Bekker's static sinkage at the wheel's normal load (:func:`bekker_sinkage`),
        the load low-passed with ``_SLIP_TIME``, approached at most ``_SINK_RATE`` (a wheel
        runs into and out of its rut over a few cm instead of dropping through the surface); the wheel's collision sphere shrinks by it, so
        the wheel centre and the car sit that much lower.

        Slip: the longitudinal slip ratio i = 1 - v / (omega r) at which the soil carries the
        traction H = T / r the wheel transmits (T: its drive torque of the last step), from
        Janosi-Hanamoto (:func:`slip_ratio`), filtered with ``_SLIP_TIME``; only while the
        wheel drives (a braking wheel gets none). MuJoCo's wheel rolls on the ground without
        slipping, so its spin joint stands for the ground-coupled rolling; the wheel itself (and
        the motor) turns ``1 / (1 - i)`` times faster, which :meth:`_update_drive` applies.
        """
        m, d, v = self.model, self.data, self.vehicle
        r = v.wheel_radius
        dt = _CONTACT_EVERY * self.sim.timestep
        target_sink = np.zeros(4)
        target_slip = np.zeros(4)
        alpha = dt / (_SLIP_TIME + dt)
        self._soil_load += alpha * (self._wheel_load - self._soil_load)
        for i, lab in enumerate(self._wheel_labels):
            soil = self._soils[int(lab)]
            if soil is None:
                continue
            w = self._soil_load[i]
            target_sink[i] = float(bekker_sinkage(soil, w, _WHEEL_WIDTH, 2.0 * r))
            tau = float(d.actuator_force[self._act_drive[i]])
            omega = float(d.qvel[self._spin_dofs[i]])
            if tau * omega >= 0.0:
                traction = abs(tau) / (r - self._sink[i])
                target_slip[i] = float(slip_ratio(soil, traction, w, _WHEEL_WIDTH, 2.0 * r))
        step = _SINK_RATE * dt
        self._sink += np.clip(target_sink - self._sink, -step, step)
        self._slip += alpha * (target_slip - self._slip)
        m.geom_size[self._wheel_geoms, 0] = r - self._sink
        # wheel speed per joint speed: the sunk sphere rolls on r - z, the wheel slips by i
        self._ratio[:] = (r - self._sink) / ((1.0 - self._slip) * r)

    def _update_drive(self, dt: float) -> None:
        """The ESC and motor: set the four drive actuators from the wheel-speed target.

        Motor: a brushed DC motor on a PWM duty u in [-1, 1] has the linear torque-speed curve
        T = T_s (u - omega / omega_f) at each wheel (T_s = ``wheel_torque``, the stall torque,
        omega_f the free wheel speed KV V / gear ratio, see :class:`VehicleConfig`); |u| <= 1
        keeps every torque inside the motor's curve. ESC: a speed controller whose command is
        the wheel-speed target omega_t = v_cmd / r: u = omega_t / omega_f (the no-load duty)
        + a PI correction on omega_t - mean wheel speed (integral time ``_ESC_INTEGRAL_TIME``,
        held while u saturates), so the car holds the commanded speed under load (rolling
        resistance, slopes) up to the torque the motor curve has left.

        Each wheel is a MuJoCo velocity actuator (implicit in the integrator), in spin-joint
        terms: joint torque = T (r - z) / r so that the ground force stays T / r on a sunk
        sphere, and wheel speed = ratio * joint speed (see :meth:`_update_deformation`).
        """
        m, d = self.model, self.data
        wf, kv = self._omega_free, self._drive_kv
        ratio = self._ratio
        wheel = ratio * d.qvel[self._spin_dofs]
        err = self._omega_target - float(wheel.mean())
        u_ff = self._omega_target / wf
        if dt > 0.0:
            u_try = u_ff + err / wf + self._esc_integral + err * dt / (wf * _ESC_INTEGRAL_TIME)
            if -1.0 < u_try < 1.0 or (u_try >= 1.0 and err < 0) or (u_try <= -1.0 and err > 0):
                self._esc_integral += err * dt / (wf * _ESC_INTEGRAL_TIME)
        u = min(1.0, max(-1.0, u_ff + err / wf + self._esc_integral))
        self._duty = u
        r = self.vehicle.wheel_radius
        lever = (r - self._sink) / r
        gain = kv * ratio * lever
        m.actuator_gainprm[self._act_drive, 0] = gain
        m.actuator_biasprm[self._act_drive, 2] = -gain
        d.ctrl[self._act_drive] = u * wf / ratio

    # ------------------------------------------------------------------------------------------
    # sensors

    def state(self) -> np.ndarray:
        """Chassis state in the layout of :mod:`ado_warp.state`, shape (NX,), float64.

        x, y, z of the body origin [m]; roll, pitch, yaw ZYX Euler [rad] (pitch positive = nose
        down); body-frame vx, vy [m/s] of the origin and yaw rate (body z) [rad/s].
        """
        d = self.data
        out = np.zeros(NX)
        out[[X, Y, Z]] = d.xpos[self._chassis]
        R = d.xmat[self._chassis].reshape(3, 3)
        out[ROLL], out[PITCH], out[YAW] = _euler_zyx(R)
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_BODY, self._chassis, vel, 1)
        out[VX], out[VY] = vel[3], vel[4]
        out[WZ] = vel[2]
        return out

    def wheel_contacts(self) -> np.ndarray:
        """Terrain class under each wheel centre (order ``WHEELS``), shape (4,), int32."""
        c = self.course
        pos = self.data.geom_xpos[self._wheel_geoms]
        return np.array([c.label_at(p[0], p[1]) for p in pos], np.int32)

    def wheel_loads(self) -> np.ndarray:
        """Normal contact force on each wheel in the last physics step [N] (order ``WHEELS``), shape (4,)."""
        return self._wheel_load.copy()

    def wheel_speeds(self) -> np.ndarray:
        """Spin speed of each wheel [rad/s] (order ``WHEELS``), shape (4,): the wheel itself, slip included.

        On a deformable class it exceeds the ground speed over the wheel radius by 1 / (1 - slip).
        """
        return self._ratio * self.data.qvel[self._spin_dofs]

    def slip_ratios(self) -> np.ndarray:
        """Longitudinal slip ratio 1 - v / (omega r) of each wheel [-] (order ``WHEELS``), shape (4,)."""
        return self._slip.copy()

    def sinkages(self) -> np.ndarray:
        """Sinkage of each wheel into the terrain [m] (order ``WHEELS``), shape (4,)."""
        return self._sink.copy()

    def ground_height(self, x: float, y: float, *, camera_mesh: bool = False) -> float:
        """Terrain height at world (x, y) [m] by a downward ray; NaN off the course.

        Args:
            x, y: world position [m].
            camera_mesh: cast onto the triangle mesh the depth camera sees instead of the
                heightfield the wheels touch (the two are the same surface).
        """
        top = self._ground_top
        group = self._camera.ray_group if camera_mesh else self._ground_group
        dist = mujoco.mj_ray(
            self.model,
            self.data,
            np.array([x, y, top], dtype=np.float64),
            np.array([0.0, 0.0, -1.0]),
            group,
            1,
            -1,
            self._ray_geomid,
        )
        return top - dist if dist >= 0 else math.nan

    def camera_intrinsics(self) -> tuple[float, float, float, float]:
        """Pinhole intrinsics (fx, fy, cx, cy) [px]; pixel (u, v) has its centre at (u, v)."""
        return self._camera.intrinsics

    def camera_pose(self) -> np.ndarray:
        """World-from-camera transform, shape (4, 4); camera axes x right, y down, z forward."""
        return self._camera.pose()

    def depth_image(self) -> np.ndarray:
        """Depth along the optical axis [m], inf where nothing is hit within range, shape (h, w), float32.

        Each call is a new frame with new noise (see :mod:`ado_warp.camera`)."""
        return self._camera.depth_image()

    def frame_points(self, depth: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """World-frame points [m] of a depth frame's valid pixels (row-major pixel order), shape (N, 3),
        float32: what :meth:`depth_points` returns, for the ``depth`` and ``pose`` of :meth:`rgbd_frame`.

        Raises:
            ValueError: a depth image of another shape than this camera's.
        """
        return self._camera.frame_points(depth, pose)

    def depth_points(self) -> np.ndarray:
        """World-frame points [m] of the valid depth pixels (row-major pixel order), shape (N, 3), float32.

        Each call is a new frame; the noise moves each point along its pixel's ray."""
        return self._camera.depth_points()

    @property
    def textures(self) -> Textures:
        """The ground textures of the colour camera (loaded with the first colour frame)."""
        return self._camera.textures

    def surface_normals(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Upward unit normal of the terrain triangle over each world point, shape (N, 3), float64.

        The triangles are those of the ray mesh (and of MuJoCo's heightfield): cell corners at the
        course cell centres, each cell split along its diagonal from (ix, iy) to (ix + 1, iy + 1).
        Points off the course take the nearest border triangle.

        Args:
            x, y: world coordinates [m], shape (N,).
        """
        return _surface_normals(self.course, x, y)

    def rgbd_frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One RGB-D frame: colour and depth of the same rays, and the camera pose.

        Returns:
            rgb: colour, shape (h, w, 3), uint8 (see :mod:`ado_warp.camera`).
            depth: depth along the optical axis [m] as :meth:`depth_image` (with its noise, the
                same draw as a depth_image call in its place), inf where nothing is hit, shape
                (h, w), float32.
            pose: world-from-camera transform, shape (4, 4) (as :meth:`camera_pose`).
        """
        return self._camera.rgbd_frame()

    def rgb_image(self) -> np.ndarray:
        """Colour image, shape (h, w, 3), uint8: the ``rgb`` of :meth:`rgbd_frame` (a new frame).

        Draws no depth noise: the depth noise stream is the same with or without colour frames."""
        return self._camera.rgb_image()

    def status(self) -> str | None:
        """ "rollover", "off_map", "goal", "stuck", or None while the run goes on (checked in that order).

        rollover: |roll| or |pitch| > ``sim.rollover_angle``; off_map: the body origin left the
        course extent; goal: within ``sim.goal_tolerance`` of ``course.goal`` in xy; stuck: every
        position of the last ``sim.stuck_time`` seconds (sampled every 0.1 s) lies within
        ``sim.stuck_distance`` of the current one, checked once that much time has passed.
        """
        s = self.state()
        if abs(s[ROLL]) > self.sim.rollover_angle or abs(s[PITCH]) > self.sim.rollover_angle:
            return "rollover"
        if not self.course.contains(s[X], s[Y]):
            return "off_map"
        if math.hypot(s[X] - self.course.goal[0], s[Y] - self.course.goal[1]) <= self.sim.goal_tolerance:
            return "goal"
        t = self.time
        if t >= self.sim.stuck_time and self._history:
            window = [(hx, hy) for ht, hx, hy in self._history if ht >= t - self.sim.stuck_time - 1e-9]
            if window and all(math.hypot(hx - s[X], hy - s[Y]) < self.sim.stuck_distance for hx, hy in window):
                return "stuck"
        return None
