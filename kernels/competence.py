"""Model competence kernel of ADO (paper Sec. IV-A): the replay error e_i.

:func:`discounted_error_kernel`: the paper's discounted residual
``e = (1 - lam) / (1 - lam^N) sum_j lam^(j-1) (e_pos_j + e_rot_j)`` of W predicted windows against
the recorded trajectory, one launch for all windows of a model, in float64 (the states come in as
the float32 rollout layout). It is the Warp twin of :func:`ado_warp.metrics.discounted_error`, the
NumPy float64 reference it is tested against; the weights (N,) come from
:func:`ado_warp.metrics.discount_weights`, so lambda is defined once. A window with a non-finite
position or angle (prediction or truth) gives e = NaN, a flag the EMA refuses (the NumPy reference
gives inf there, the evaluation's "infinitely wrong").

The EMA of E and V and the score J work on an M x K table the selection reads on the host every
cycle: they are NumPy in :class:`ado_warp.orchestrator.Orchestrator`.

Threads and order: one thread per window, summing its N steps in step order; a (window, step)
split would need atomics (float sums in no fixed order) or a second launch for the reduction, and
N = 30 steps of a few dozen flops is too little work to split.
"""

import warp as wp

from ado_warp.kernels.layout import NX, PITCH, ROLL, X, Y, YAW, Z

wp.set_module_options({"enable_backward": False})


@wp.func
def zyx_quaternion(roll: wp.float64, pitch: wp.float64, yaw: wp.float64) -> wp.vec4d:
    """Unit quaternion (w, x, y, z) of ZYX Euler angles [rad], R = Rz(yaw) Ry(pitch) Rx(roll)."""
    half = wp.float64(0.5)
    cr = wp.cos(half * roll)
    sr = wp.sin(half * roll)
    cp = wp.cos(half * pitch)
    sp = wp.sin(half * pitch)
    cy = wp.cos(half * yaw)
    sy = wp.sin(half * yaw)
    return wp.vec4d(
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


@wp.func
def geodesic_angle(q1: wp.vec4d, q2: wp.vec4d) -> wp.float64:
    """Angle [rad] in [0, pi] between two unit quaternions: 4 atan2(|q1 - q2|, |q1 + q2|) after sign alignment."""
    q = q2
    if wp.dot(q1, q2) < wp.float64(0.0):
        q = -q2
    return wp.float64(4.0) * wp.atan2(wp.length(q1 - q), wp.length(q1 + q))


@wp.kernel
def discounted_error_kernel(
    # In:
    pred: wp.array3d(dtype=wp.float32),
    truth: wp.array3d(dtype=wp.float32),
    weights: wp.array(dtype=wp.float64),
    # Out:
    e_out: wp.array(dtype=wp.float64),
):
    """Discounted residual of window w: e_out[w] = sum_j weights[j] (e_pos_j + e_rot_j); one thread each.

    pred, truth (W, N, NX) states after each step [m, rad]; weights (N,) (sum 1); e_out (W,) [m + rad],
    NaN when any step's position or angle is non-finite.
    """
    w = wp.tid()
    acc = wp.float64(0.0)
    finite = bool(True)
    for j in range(pred.shape[1]):
        dx = wp.float64(pred[w, j, X]) - wp.float64(truth[w, j, X])
        dy = wp.float64(pred[w, j, Y]) - wp.float64(truth[w, j, Y])
        dz = wp.float64(pred[w, j, Z]) - wp.float64(truth[w, j, Z])
        pos = wp.sqrt(dx * dx + dy * dy + dz * dz)
        q1 = zyx_quaternion(wp.float64(pred[w, j, ROLL]), wp.float64(pred[w, j, PITCH]), wp.float64(pred[w, j, YAW]))
        q2 = zyx_quaternion(wp.float64(truth[w, j, ROLL]), wp.float64(truth[w, j, PITCH]), wp.float64(truth[w, j, YAW]))
        step = pos + geodesic_angle(q1, q2)
        if not wp.isfinite(step):
            finite = False
        acc += weights[j] * step
    if finite:
        e_out[w] = acc
    else:
        e_out[w] = wp.float64(wp.nan)


# ----------------------------------------------------------------------------------------------
# launchers: check shapes and dtypes, then launch (no allocation, no host synchronisation)


def _check(name: str, a, shape: tuple, dtype) -> None:
    if a.dtype != dtype or tuple(a.shape) != tuple(shape):
        raise ValueError(
            f"{name} has shape {tuple(a.shape)} and dtype {wp.types.type_repr(a.dtype)}: "
            f"need {wp.types.type_repr(dtype)} of shape {tuple(shape)}"
        )


def discounted_errors(pred: wp.array, truth: wp.array, weights: wp.array, e_out: wp.array) -> None:
    """Launch :func:`discounted_error_kernel` for all W windows of one model.

    Args:
        pred: predicted states (W, N, NX), float32 (a model's rollout ``out``).
        truth: recorded states after the same steps (W, N, NX), float32.
        weights: discount weights (N,), float64, e.g. ``metrics.discount_weights(N, lam)``.
        e_out: e per window (W,), float64 [m + rad]; NaN flags a non-finite window.

    Raises:
        ValueError: an array of the wrong shape or dtype, naming it.
    """
    if pred.ndim != 3 or pred.shape[2] != NX:
        raise ValueError(f"pred has shape {tuple(pred.shape)}: need (W, N, {NX})")
    w, n = pred.shape[0], pred.shape[1]
    _check("pred", pred, (w, n, NX), wp.float32)
    _check("truth", truth, (w, n, NX), wp.float32)
    _check("weights", weights, (n,), wp.float64)
    _check("e_out", e_out, (w,), wp.float64)
    wp.launch(discounted_error_kernel, dim=w, inputs=[pred, truth, weights], outputs=[e_out], device=pred.device)
