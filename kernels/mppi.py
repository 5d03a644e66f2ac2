"""MPPI kernels (paper Sec. III-A, V-A2): noise sampling, critics, importance weights, update.

One cycle, every step a kernel (captured as one CUDA graph per model on GPU):
``advance_seed -> sample_controls -> model.rollout -> critics -> softmax_weights ->
update_nominal``. The host reads back only the command.
"""

import warp as wp

from ado_warp.kernels.layout import PITCH, ROLL, SPEED, STEER, VX, X, Y, YAW, Z
from ado_warp.kernels.terrain import MapMeta, VehicleGeom, height_bilinear, plane_fit

wp.set_module_options({"enable_backward": False})

# per-critic cost columns
C_PATH = wp.constant(0)
C_SPEED = wp.constant(1)
C_PROGRESS = wp.constant(2)
C_ATTITUDE = wp.constant(3)
C_CRASH = wp.constant(4)
C_UNKNOWN = wp.constant(5)
C_CONTROL = wp.constant(6)
N_CRITICS = 7
CRITIC_NAMES = ("path", "speed", "progress", "attitude", "crash", "unknown", "control")

PATH_SEARCH = wp.constant(4)
"""Segments searched either side of the previous step's nearest segment (the path is monotone)."""


@wp.struct
class SamplingParams:
    """Noise and bounds of the sampled controls.

    Attributes:
        sigma: noise std (speed [m/s], steer [rad]).
        smoothing: AR(1) coefficient of the noise between steps [-], in [0, 1).
        u_min: lower control bounds (speed [m/s], steer [rad]).
        u_max: upper control bounds (speed [m/s], steer [rad]).
    """

    sigma: wp.vec2
    smoothing: float
    u_min: wp.vec2
    u_max: wp.vec2


@wp.struct
class CriticParams:
    """Weights and limits of the critics (a weight of 0 disables a critic).

    Attributes:
        w_path: squared distance to the global path [1/m^2].
        w_speed: squared deviation from the target speed [s^2/m^2].
        target_speed: cruise speed [m/s], tapered to 0 over the last ``slow_radius`` of the path.
        slow_radius: distance before the goal over which the target speed tapers [m].
        w_progress: remaining path length at the terminal state [1/m].
        w_attitude: squared roll and pitch [1/rad^2].
        rollover_limit: |roll| or |pitch| above this is a crash [rad].
        crash_cost: added per step past a hard limit (rollover, step, chassis strike) [-].
        max_step: |plane-fit twist| above this is an untraversable step [m].
        w_unknown: per step, times the unknown fraction of the wheel contacts [-].
        w_control: squared change of the control between steps [-].
    """

    w_path: float
    w_speed: float
    target_speed: float
    slow_radius: float
    w_progress: float
    w_attitude: float
    rollover_limit: float
    crash_cost: float
    max_step: float
    w_unknown: float
    w_control: float


@wp.kernel
def advance_seed_kernel(seed: wp.array(dtype=wp.int32)):
    """seed[0] += 1: each cycle draws new noise, reproducibly (counter-based RNG)."""
    seed[0] = seed[0] + 1


@wp.kernel
def sample_controls_kernel(
    # Params:
    params: SamplingParams,
    # In:
    seed: wp.array(dtype=wp.int32),
    nominal: wp.array2d(dtype=wp.float32),
    # Out:
    controls_out: wp.array3d(dtype=wp.float32),
):
    """controls[k, t] = clip(nominal[t] + eps[k, t]) with AR(1)-smoothed Gaussian noise eps.

    Sample 0 is the nominal itself and sample 1 a full stop, so the update can always keep them.
    """
    k = wp.tid()
    rng = wp.rand_init(seed[0], k)
    a = params.smoothing
    b = wp.sqrt(1.0 - a * a)
    eps = wp.vec2(wp.randn(rng) * params.sigma[0], wp.randn(rng) * params.sigma[1])
    for t in range(nominal.shape[0]):
        if t > 0:
            eps = a * eps + b * wp.vec2(wp.randn(rng) * params.sigma[0], wp.randn(rng) * params.sigma[1])
        u = wp.vec2(nominal[t, SPEED], nominal[t, STEER])
        if k == 1:
            u = wp.vec2(0.0, nominal[t, STEER])
        elif k > 1:
            u = u + eps
        controls_out[k, t, SPEED] = wp.clamp(u[0], params.u_min[0], params.u_max[0])
        controls_out[k, t, STEER] = wp.clamp(u[1], params.u_min[1], params.u_max[1])


@wp.func
def nearest_on_path(path: wp.array(dtype=wp.vec3), first: int, last: int, p: wp.vec2) -> wp.vec3:
    """Nearest point of the polyline segments [first, last) to p.

    path[i] = (x [m], y [m], arc length s [m]). Returns (squared distance [m^2], s [m], segment).
    """
    best_d2 = float(1.0e30)
    best_s = float(0.0)
    best_i = int(first)
    for i in range(first, last):
        a = path[i]
        b = path[i + 1]
        ab = wp.vec2(b[0] - a[0], b[1] - a[1])
        ap = wp.vec2(p[0] - a[0], p[1] - a[1])
        ll = wp.dot(ab, ab)
        u = float(0.0)
        if ll > 1.0e-12:
            u = wp.clamp(wp.dot(ap, ab) / ll, 0.0, 1.0)
        d = ap - u * ab
        d2 = wp.dot(d, d)
        if d2 < best_d2:
            best_d2 = d2
            best_s = a[2] + u * (b[2] - a[2])
            best_i = i
    return wp.vec3(best_d2, best_s, float(best_i))


@wp.kernel
def critics_kernel(
    # Params:
    cp: CriticParams,
    geom: VehicleGeom,
    # In:
    heights: wp.array2d(dtype=wp.float32),
    meta: wp.array(dtype=MapMeta),
    x0: wp.array(dtype=wp.float32),
    path: wp.array(dtype=wp.vec3),
    path_length: wp.array(dtype=wp.float32),
    controls: wp.array3d(dtype=wp.float32),
    states: wp.array3d(dtype=wp.float32),
    # Out:
    cost_out: wp.array(dtype=wp.float32),
    critic_out: wp.array2d(dtype=wp.float32),
):
    """Total cost of sample k (running costs over the horizon + terminal cost), per critic too.

    ``path`` holds a window of the global path (x, y, s), ``path_length[0]`` its total length [m].
    A non-finite total becomes a large finite cost, so one bad rollout never poisons the weights.
    """
    k = wp.tid()
    m = meta[0]
    horizon = states.shape[1]
    n_seg = path.shape[0] - 1
    total = path_length[0]
    fallback = x0[Z] - geom.ride_height
    c_path = float(0.0)
    c_speed = float(0.0)
    c_att = float(0.0)
    c_crash = float(0.0)
    c_unknown = float(0.0)
    c_control = float(0.0)
    seg = int(0)
    remaining = total
    for t in range(horizon):
        px = states[k, t, X]
        py = states[k, t, Y]
        yaw = states[k, t, YAW]
        first = int(0)
        last = n_seg
        if t > 0:
            first = wp.max(seg - PATH_SEARCH, 0)
            last = wp.min(seg + PATH_SEARCH + 1, n_seg)
        near = nearest_on_path(path, first, last, wp.vec2(px, py))
        seg = int(near[2])
        remaining = total - near[1]
        c_path += cp.w_path * near[0]
        # target speed tapers to zero near the goal
        vt = cp.target_speed * wp.clamp(remaining / cp.slow_radius, 0.0, 1.0)
        dv = states[k, t, VX] - vt
        c_speed += cp.w_speed * dv * dv
        roll = states[k, t, ROLL]
        pitch = states[k, t, PITCH]
        c_att += cp.w_attitude * (roll * roll + pitch * pitch)
        if wp.abs(roll) > cp.rollover_limit or wp.abs(pitch) > cp.rollover_limit:
            c_crash += cp.crash_cost
        fit = plane_fit(heights, m, geom, px, py, yaw, fallback)
        if wp.abs(fit[3]) > cp.max_step:
            c_crash += cp.crash_cost
        c_unknown += cp.w_unknown * (1.0 - fit[4])
        # chassis strike: terrain under the centre or the front bumper above the chassis bottom
        a = -wp.tan(fit[2])
        b = wp.tan(fit[1]) / wp.cos(fit[2])
        plane_c = fit[0] - geom.ride_height * wp.sqrt(1.0 + a * a + b * b)
        hc = height_bilinear(heights, m, px, py, plane_c)
        hf = height_bilinear(heights, m, px + 0.5 * geom.length * wp.cos(yaw), py + 0.5 * geom.length * wp.sin(yaw), plane_c)
        if hc[0] - plane_c > geom.clearance or hf[0] - (plane_c + a * 0.5 * geom.length) > geom.clearance:
            c_crash += cp.crash_cost
        if t > 0:
            du = controls[k, t, SPEED] - controls[k, t - 1, SPEED]
            ds = controls[k, t, STEER] - controls[k, t - 1, STEER]
            c_control += cp.w_control * (du * du + ds * ds)
    c_progress = cp.w_progress * remaining
    cost = c_path + c_speed + c_progress + c_att + c_crash + c_unknown + c_control
    if not wp.isfinite(cost):
        cost = 1.0e3 * cp.crash_cost + 1.0e9
    cost_out[k] = cost
    critic_out[k, C_PATH] = c_path
    critic_out[k, C_SPEED] = c_speed
    critic_out[k, C_PROGRESS] = c_progress
    critic_out[k, C_ATTITUDE] = c_att
    critic_out[k, C_CRASH] = c_crash
    critic_out[k, C_UNKNOWN] = c_unknown
    critic_out[k, C_CONTROL] = c_control


@wp.kernel
def softmax_weights_kernel(
    # Params:
    temperature: float,
    # In:
    cost: wp.array(dtype=wp.float32),
    # Out:
    weights_out: wp.array(dtype=wp.float32),
    stats_out: wp.array(dtype=wp.float32),
):
    """w_k = exp(-(c_k - min c) / lambda) / sum_j exp(-(c_j - min c) / lambda), one thread.

    Subtracting the minimum keeps every exponent <= 0 and the best sample's term at 1, so the sum
    is in [1, K] for any cost scale. stats_out = (min cost, sum of terms, effective sample size).
    One thread serves every device and keeps the sum order fixed (reproducible); K is a few thousand.
    """
    n = cost.shape[0]
    cmin = float(1.0e30)
    for i in range(n):
        cmin = wp.min(cmin, cost[i])
    total = float(0.0)
    for i in range(n):
        w = wp.exp(-(cost[i] - cmin) / temperature)
        weights_out[i] = w
        total += w
    sq = float(0.0)
    for i in range(n):
        w = weights_out[i] / total
        weights_out[i] = w
        sq += w * w
    stats_out[0] = cmin
    stats_out[1] = total
    stats_out[2] = 1.0 / sq


@wp.kernel
def update_nominal_kernel(
    # Params:
    shift: float,
    # In:
    weights: wp.array(dtype=wp.float32),
    controls: wp.array3d(dtype=wp.float32),
    critic: wp.array2d(dtype=wp.float32),
    # Out:
    nominal_out: wp.array2d(dtype=wp.float32),
    command_out: wp.array(dtype=wp.float32),
    critic_mean_out: wp.array(dtype=wp.float32),
):
    """Weighted control average, the command, and the warm start shifted by ``shift`` steps.

    One thread per step t computes u[t] and u[t + 1] = sum_k w_k controls[k, .]; the next cycle's
    nominal is u at t + shift (linear interpolation; the control period is a fraction of the model
    step), the last step held. Thread 0 also writes the command u[0] and the weighted per-critic
    costs.
    """
    t = wp.tid()
    horizon = controls.shape[1]
    t1 = wp.min(t + 1, horizon - 1)
    u0 = wp.vec2(0.0, 0.0)
    u1 = wp.vec2(0.0, 0.0)
    for k in range(controls.shape[0]):
        w = weights[k]
        u0 += w * wp.vec2(controls[k, t, SPEED], controls[k, t, STEER])
        u1 += w * wp.vec2(controls[k, t1, SPEED], controls[k, t1, STEER])
    u = (1.0 - shift) * u0 + shift * u1
    nominal_out[t, SPEED] = u[0]
    nominal_out[t, STEER] = u[1]
    if t == 0:
        command_out[SPEED] = u0[0]
        command_out[STEER] = u0[1]
        for c in range(critic.shape[1]):
            s = float(0.0)
            for k in range(controls.shape[0]):
                s += weights[k] * critic[k, c]
            critic_mean_out[c] = s
