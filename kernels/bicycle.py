"""Kinematic bicycle kernels and the M1 terrain pose (paper Sec. V-B1).

M1 splits the SE(3) state: x, y, yaw come from planar bicycle kinematics (cheap, no terrain), then
z, roll, pitch come from the plane fit at the four predicted wheel contacts, parallel over the
(sample, step) pairs, so no step waits for another step's terrain query.

The body origin is the midpoint between the axles; with the rear and front axles at
``-+wheelbase/2`` the kinematic slip angle at the origin is ``beta = atan(tan(steer) / 2)``.
"""

import warp as wp

from ado_warp.kernels.layout import PITCH, ROLL, SPEED, STEER, VX, VY, WZ, X, Y, YAW, Z, start_row, step_run
from ado_warp.kernels.terrain import MapMeta, VehicleGeom, plane_fit

wp.set_module_options({"enable_backward": False})


@wp.func
def bicycle_rates(speed: float, steer: float, wheelbase: float) -> wp.vec3:
    """Body-frame (vx [m/s], vy [m/s], yaw rate [rad/s]) of the kinematic bicycle at the body origin."""
    beta = wp.atan(0.5 * wp.tan(steer))
    vx = speed * wp.cos(beta)
    return wp.vec3(vx, speed * wp.sin(beta), vx * wp.tan(steer) / wheelbase)


@wp.func
def commanded_rates(speed: float, steer: float, geom: VehicleGeom) -> wp.vec3:
    """:func:`bicycle_rates` of a command (speed [m/s], steer [rad]), the steer clamped to the limit."""
    return bicycle_rates(speed, wp.clamp(steer, -geom.max_steer, geom.max_steer), geom.wheelbase)


@wp.func
def integrate_planar(pose: wp.vec3, rates: wp.vec3, dt: float) -> wp.vec3:
    """Advance world (x, y, yaw) by body rates (vx, vy, wz) over dt, midpoint rule for the heading."""
    yaw_mid = pose[2] + 0.5 * rates[2] * dt
    c = wp.cos(yaw_mid)
    s = wp.sin(yaw_mid)
    return wp.vec3(
        pose[0] + (c * rates[0] - s * rates[1]) * dt,
        pose[1] + (s * rates[0] + c * rates[1]) * dt,
        pose[2] + rates[2] * dt,
    )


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
    steps (launch: ``wp.launch_tiled(dim=K, block_dim=M1_BLOCK)``).

    Each thread integrates the planar bicycle from x0 through the steps before its run without
    writing them (the planar pose is cheap and needs no terrain), then writes its run of steps:
    x, y, yaw, vx, vy, wz, and z, roll, pitch from the plane fit at the four wheel contacts, so the
    terrain queries run parallel over the horizon and no thread waits for another. The same
    operations in the same order as one thread per sample: the states do not depend on the block
    size. Unknown cells fall back to the ground height under the sample's initial state; x0 is
    (1 or K, NX), one initial state for all samples or one per sample.
    """
    k, lane = wp.tid()
    nb = wp.block_dim()
    horizon = controls.shape[1]
    run = step_run(horizon, lane, nb)
    t0 = run[0]
    t1 = run[1]
    if t0 >= t1:
        return  # a thread left over (no steps): no tile operation follows, so it may leave
    m = meta[0]
    j = start_row(x0, k)
    fallback = x0[j, Z] - geom.ride_height
    pose = wp.vec3(x0[j, X], x0[j, Y], x0[j, YAW])
    for t in range(t0):  # the steps before the run: planar pose only
        pose = integrate_planar(pose, commanded_rates(controls[k, t, SPEED], controls[k, t, STEER], geom), dt)
    # the run in a loop of its own: its trip count is the same in every thread with steps, so
    # their plane fits (the map lookups) issue together; inside one loop over [0, t1) with an
    # `if t >= t0`, thread j's fit ran in iteration j, one thread at a time (warp divergence)
    for t in range(t0, t1):
        rates = commanded_rates(controls[k, t, SPEED], controls[k, t, STEER], geom)
        pose = integrate_planar(pose, rates, dt)
        fit = plane_fit(heights, m, geom, pose[0], pose[1], pose[2], fallback)
        write_state(states_out, k, t, pose, fit[0], fit[1], fit[2], rates)
