"""Kinematic bicycle kernels and the M1 terrain pose (paper Sec. V-B1).

M1 splits the SE(3) state: x, y, yaw come from planar bicycle kinematics (cheap, no terrain), then
z, roll, pitch come from the plane fit at the four predicted wheel contacts, parallel over the
(sample, step) pairs, so no step waits for another step's terrain query.

The body origin is the midpoint between the axles; with the rear and front axles at
``-+wheelbase/2`` the kinematic slip angle at the origin is ``beta = atan(tan(steer) / 2)``.
"""

import warp as wp

from ado_warp.kernels.layout import PITCH, ROLL, SPEED, STEER, VX, VY, WZ, X, Y, YAW, Z, block_barrier, start_row, step_run
from ado_warp.kernels.terrain import MapMeta, VehicleGeom, plane_fit

wp.set_module_options({"enable_backward": False})


@wp.func
def bicycle_rates(speed: float, steer: float, wheelbase: float) -> wp.vec3:
    """Body-frame (vx [m/s], vy [m/s], yaw rate [rad/s]) of the kinematic bicycle at the body origin.

    The slip angle is beta = atan(tan(steer) / 2); for |steer| < pi / 2 (every caller clamps it to
    the steering limit) cos(beta) = 1 / sqrt(1 + tan^2 / 4) and sin(beta) = (tan / 2) cos(beta), so
    one tangent and one square root give (speed cos(beta), speed sin(beta), vx tan(steer) / L)
    without the arctangent, sine and cosine (the same values to rounding)."""
    tn = wp.tan(steer)
    c = 1.0 / wp.sqrt(1.0 + 0.25 * tn * tn)
    vx = speed * c
    return wp.vec3(vx, 0.5 * tn * vx, vx * tn / wheelbase)


@wp.func
def commanded_rates(speed: float, steer: float, geom: VehicleGeom) -> wp.vec3:
    """:func:`bicycle_rates` of a command (speed [m/s], steer [rad]), the steer clamped to the limit."""
    return bicycle_rates(speed, wp.clamp(steer, -geom.max_steer, geom.max_steer), geom.wheelbase)


@wp.func
def world_velocity(yaw: float, rates: wp.vec3, dt: float) -> wp.vec2:
    """World-frame (x, y) velocity [m/s] of a step from heading ``yaw`` [rad] with body rates (vx,
    vy, wz): the body velocity turned by the step's midpoint heading yaw + wz dt / 2."""
    yaw_mid = yaw + 0.5 * rates[2] * dt
    c = wp.cos(yaw_mid)
    s = wp.sin(yaw_mid)
    return wp.vec2(c * rates[0] - s * rates[1], s * rates[0] + c * rates[1])


@wp.func
def integrate_planar(pose: wp.vec3, rates: wp.vec3, dt: float) -> wp.vec3:
    """Advance world (x, y, yaw) by body rates (vx, vy, wz) over dt, midpoint rule for the heading."""
    v = world_velocity(pose[2], rates, dt)
    return wp.vec3(pose[0] + v[0] * dt, pose[1] + v[1] * dt, pose[2] + rates[2] * dt)


@wp.func
def write_state(states_out: wp.array3d(dtype=wp.float32), k: int, t: int, pose: wp.vec3, z: float, roll: float, pitch: float,
                rates: wp.vec3):
    """states_out[k, t] = (x, y, yaw of ``pose``, z, roll, pitch, vx, vy, wz of ``rates``)."""
    states_out[k, t, X] = pose[0]
    states_out[k, t, Y] = pose[1]
    states_out[k, t, Z] = z
    states_out[k, t, ROLL] = roll
    states_out[k, t, PITCH] = pitch
    states_out[k, t, YAW] = pose[2]
    states_out[k, t, VX] = rates[0]
    states_out[k, t, VY] = rates[1]
    states_out[k, t, WZ] = rates[2]


M1_BLOCK = 32
"""Threads per sample of :func:`m1_rollout_kernel` on CUDA (one warp; a longer horizon gives each
thread a run of consecutive steps)."""


@wp.kernel
def m1_rollout_kernel(
    # Params:
    geom: VehicleGeom,
    dt: float,
    # In:
    heights: wp.array2d(dtype=wp.float32),
    meta: wp.array(dtype=MapMeta),
    x0: wp.array2d(dtype=wp.float32),
    controls: wp.array3d(dtype=wp.float32),
    # Out:
    states_out: wp.array3d(dtype=wp.float32),
):
    """M1 rollout of sample k (states_out (K, H, NX)), one block per sample, its threads sharing the
    steps (launch: ``wp.launch_tiled(dim=K, block_dim=M1_BLOCK)``), in four phases with a block
    barrier between them, each thread over its run of steps:

    1. the body rates of each step from its command (every step at once), written to vx, vy, wz;
    2. the heading: the sum of the rates' yaw increments of the steps before the run (the rates
       read back, a few additions where every thread once integrated the whole pose through
       them), then each step's yaw and world velocity; the velocity parked in the z and roll
       columns;
    3. x, y: the same running sums of the parked velocities;
    4. z, roll, pitch from the plane fit at the four wheel contacts (the terrain queries parallel
       over the horizon), over the parked values.

    Every value comes from the same operations in the same order as one thread integrating the
    sample step by step, so the states do not depend on the block size. Unknown cells fall back
    to the ground height under the sample's initial state; x0 is (1 or K, NX), one initial state
    for all samples or one per sample.
    """
    k, lane = wp.tid()
    nb = wp.block_dim()
    horizon = controls.shape[1]
    run = step_run(horizon, lane, nb)
    t0 = run[0]
    t1 = run[1]
    sync = wp.tile_zeros(shape=1, dtype=wp.int32, storage="shared")
    j = start_row(x0, k)
    for t in range(t0, t1):
        r = commanded_rates(controls[k, t, SPEED], controls[k, t, STEER], geom)
        states_out[k, t, VX] = r[0]
        states_out[k, t, VY] = r[1]
        states_out[k, t, WZ] = r[2]
    block_barrier(sync)
    yaw = x0[j, YAW]
    for t in range(t0):
        yaw = yaw + states_out[k, t, WZ] * dt
    for t in range(t0, t1):
        r = wp.vec3(states_out[k, t, VX], states_out[k, t, VY], states_out[k, t, WZ])
        v = world_velocity(yaw, r, dt)
        states_out[k, t, Z] = v[0]
        states_out[k, t, ROLL] = v[1]
        yaw = yaw + r[2] * dt
        states_out[k, t, YAW] = yaw
    block_barrier(sync)
    px = x0[j, X]
    py = x0[j, Y]
    for t in range(t1):
        px = px + states_out[k, t, Z] * dt
        py = py + states_out[k, t, ROLL] * dt
        if t >= t0:
            states_out[k, t, X] = px
            states_out[k, t, Y] = py
    block_barrier(sync)
    m = meta[0]
    fallback = x0[j, Z] - geom.ride_height
    for t in range(t0, t1):
        fit = plane_fit(heights, m, geom, states_out[k, t, X], states_out[k, t, Y], states_out[k, t, YAW], fallback)
        states_out[k, t, Z] = fit[0]
        states_out[k, t, ROLL] = fit[1]
        states_out[k, t, PITCH] = fit[2]
