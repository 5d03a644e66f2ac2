"""Kinematic bicycle kernels and the M1 terrain pose (paper Sec. V-B1).

M1 splits the SE(3) state: x, y, yaw come from planar bicycle kinematics (cheap, no terrain), then
z, roll, pitch come from the plane fit at the four predicted wheel contacts, one thread per
(sample, step), so no step waits for another step's terrain query.

The body origin is the midpoint between the axles; with the rear and front axles at
``-+wheelbase/2`` the kinematic slip angle at the origin is ``beta = atan(tan(steer) / 2)``.
"""

import warp as wp

from ado_warp.kernels.layout import PITCH, ROLL, SPEED, STEER, VX, VY, WZ, X, Y, YAW, Z, start_row
from ado_warp.kernels.terrain import MapMeta, VehicleGeom, plane_fit

wp.set_module_options({"enable_backward": False})


@wp.func
def bicycle_rates(speed: float, steer: float, wheelbase: float) -> wp.vec3:
    """Body-frame (vx [m/s], vy [m/s], yaw rate [rad/s]) of the kinematic bicycle at the body origin."""
    beta = wp.atan(0.5 * wp.tan(steer))
    vx = speed * wp.cos(beta)
    return wp.vec3(vx, speed * wp.sin(beta), vx * wp.tan(steer) / wheelbase)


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


@wp.kernel
def bicycle_planar_kernel(
    # Params:
    geom: VehicleGeom,
    dt: float,
    # In:
    x0: wp.array2d(dtype=wp.float32),
    controls: wp.array3d(dtype=wp.float32),
    # Out:
    states_out: wp.array3d(dtype=wp.float32),
):
    """Planar bicycle rollout of one sample: x, y, yaw, vx, vy, wz of states_out[k, t] (K, H, NX).

    x0 (1 or K, NX): one initial state for all samples, or one per sample.
    """
    k = wp.tid()
    j = start_row(x0, k)
    pose = wp.vec3(x0[j, X], x0[j, Y], x0[j, YAW])
    for t in range(controls.shape[1]):
        steer = wp.clamp(controls[k, t, STEER], -geom.max_steer, geom.max_steer)
        rates = bicycle_rates(controls[k, t, SPEED], steer, geom.wheelbase)
        pose = integrate_planar(pose, rates, dt)
        states_out[k, t, X] = pose[0]
        states_out[k, t, Y] = pose[1]
        states_out[k, t, YAW] = pose[2]
        states_out[k, t, VX] = rates[0]
        states_out[k, t, VY] = rates[1]
        states_out[k, t, WZ] = rates[2]


@wp.kernel
def terrain_pose_kernel(
    # Params:
    geom: VehicleGeom,
    # In:
    heights: wp.array2d(dtype=wp.float32),
    meta: wp.array(dtype=MapMeta),
    x0: wp.array2d(dtype=wp.float32),
    # Out:
    states_out: wp.array3d(dtype=wp.float32),
):
    """z, roll, pitch of states_out[k, t] from the plane fit at its (x, y, yaw); one thread each.

    Unknown cells fall back to the ground height under the sample's initial state (x0 (1 or K, NX)).
    """
    k, t = wp.tid()
    fallback = x0[start_row(x0, k), Z] - geom.ride_height
    fit = plane_fit(heights, meta[0], geom, states_out[k, t, X], states_out[k, t, Y], states_out[k, t, YAW], fallback)
    states_out[k, t, Z] = fit[0]
    states_out[k, t, ROLL] = fit[1]
    states_out[k, t, PITCH] = fit[2]
