"""M2: kinematic bicycle + learned residual MLP, rolled out sequentially (paper Sec. V-B2).

Per step t of sample k (each step needs step t-1's output: Sequential Time Dependencies):

1. features from the previous state (x0 for t = 0) and control t, in the order of
   :data:`FEATURES`: ``[vx, vy, wz, sin(roll), sin(pitch), speed_cmd, steer_cmd, prior_vx,
   prior_vy, prior_wz]``, where steer_cmd is clamped to the steering limit and the prior is
   :func:`ado_warp.kernels.bicycle.bicycle_rates` of (speed_cmd, steer_cmd);
2. normalised ``(f - norm.in_mean) / norm.in_std``; the MLP of :func:`m2_arch` (dense layers,
   tanh hidden, linear output) gives the normalised residual ``r``;
3. body rates = prior + ``norm.out_scale[0:3] * r[0:3]``;
4. x, y, yaw by :func:`~ado_warp.kernels.bicycle.integrate_planar` (the midpoint rule of M1),
   z, roll, pitch by the wheel-contact plane fit at the new pose exactly as M1 (unknown cells fall
   back to the ground height under x0), and roll, pitch corrected by the chassis attitude relative
   to that plane, ``norm.out_scale[3:5] * r[3:5]`` (the suspension's roll in turns and pitch under
   acceleration, which the plane cannot show; the next step's features read the corrected
   attitude, so it also carries that response from step to step);
5. the full state row (x, y, z, roll, pitch, yaw, vx, vy, wz = the rates) into ``out[k, t]``.

Zero last-layer weights and bias give M1 exactly (every state component).

Several rollout structures compute this (``impl``); all only launch kernels on preallocated
buffers, so a rollout can be captured in a CUDA graph:

* ``"fused-scalar"`` / ``"fused-tile"``: one kernel for the whole rollout, one sample per thread,
  the horizon looped inside (STYLE item 8). The scalar variant keeps the MLP in per-thread
  registers; the tile variant stages the weights once in shared memory and evaluates each layer
  for the block's samples with one cooperative ``wp.tile_matmul`` (``wp.tile`` of the per-thread
  features in, ``wp.untile`` of the residuals out to the scalar physics).
* ``"fused-block"``: one kernel too, but a group of threads per sample (:func:`m2_block_kernel`;
  ``block_threads`` per block, ``block_samples`` samples per block, by default 128 and 16): a
  sample's threads run its physics, each layer is one tile matmul over the block's samples with
  the weights staged in shared memory, so K samples fill K / 16 blocks (the fused kernels above put
  32 samples in a block, one thread each: 63 blocks at K = 2000 on a 132-SM H100).
* ``"fused-warp"``: one kernel, a sample on ``block_threads / block_samples`` threads of one warp
  (:func:`m2_warp_kernel`; by default 128 and 8, 16 threads a sample): its threads run its physics,
  each dense layer's outputs are shared out over them and the inputs handed round by register
  shuffles, so a step waits on no block barrier. ``auto`` picks it on CUDA (the block rollout
  waited on about 21 barriers a step).
* ``"layers-scalar"`` / ``"layers-tile"``: per step a features kernel, one batched launch per
  dense layer (:mod:`ado_warp.kernels.nn`) and an integrate kernel: H x 5 launches per rollout,
  each parallel over K x n_out threads; the generic layer-by-layer path.

Measured (K = 2000, H = 30, dt = 0.15 s, graph replay, medians; BENCHMARKS.md): on an NVIDIA
H100 on 2026-12-15 with Warp's own tile GEMM, fused-tile 0.71 ms, layers-tile 1.13 ms,
fused-scalar 1.68 ms, layers-scalar 1.70 ms; each compiles in a few seconds. On an NVIDIA H200
on 2026-12-21 (after the fourth session's planner changes), fused-block 0.543 ms, fused-tile
0.815 ms, layers-tile 1.18 ms, fused-scalar 1.73 ms, layers-scalar 1.77 ms; the whole MPPI cycle
0.72 ms with fused-block against 0.98 ms with fused-tile. So CUDA used fused-block (3.2x the
scalar kernel, 1.5x fused-tile) until fused-warp (below), and the CPU uses fused-scalar (a CPU block is one thread, so the tile
and block variants have nothing to share; the fused kernel is twice as fast as the layered one
without a graph: counterfactual replay). With cuBLASDx (:data:`ado_warp.kernels.nn.MATHDX_GEMM`) fused-tile
took 0.99 ms on an H200 after 130-160 s of LTO compile per kernel, so it stays off. On an H100
on 2026-12-22, fused-block at four samples per block (:data:`BLOCK_SAMPLES`) 0.308 ms against
0.604 ms at one, fused-tile 0.803 ms; with its layers as tile matmuls (sixteenth session) 0.245 ms
at four samples per block, 0.216 ms at eight. On an H100 (twentieth session): fused-warp 0.130 ms
at 16 threads a sample (:data:`WARP_SAMPLES`), fused-block 0.146 ms at its best shape
(:data:`BLOCK_SAMPLES`); with the prior's algebraic form 0.100 and 0.126 ms.
"""

import functools
from pathlib import Path

import numpy as np
import warp as wp

from ado_warp.kernels import nn
from ado_warp.kernels.bicycle import bicycle_rates, integrate_planar, write_state
from ado_warp.kernels.layout import PITCH, ROLL, SPEED, STEER, VX, VY, WZ, X, Y, YAW, Z, start_row
from ado_warp.kernels.terrain import MapMeta, VehicleGeom, plane_fit, plane_fit_lanes, plane_fit_shared, vec5
from ado_warp.models.base import LearnedModel, start_states

wp.set_module_options({"enable_backward": False})

FEATURES = ("vx", "vy", "wz", "sin_roll", "sin_pitch", "speed_cmd", "steer_cmd", "prior_vx", "prior_vy", "prior_wz")
"""MLP inputs, in order (velocities [m/s, rad/s], commands [m/s, rad], prior rates [m/s, rad/s])."""
OUTPUTS = ("dvx", "dvy", "dwz", "droll", "dpitch")
"""MLP outputs (after ``out_scale``): residual body rates added to the prior [m/s, m/s, rad/s], and
the chassis attitude relative to the wheel-contact plane (suspension roll and pitch) [rad]."""
N_FEATURES = len(FEATURES)
N_OUTPUTS = len(OUTPUTS)

HIDDEN = 64
"""Width of the two hidden layers."""
ACTIVATION = "tanh"
"""Hidden activation: smooth and bounded, so the residual stays bounded off the training data."""

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "m2.npz"
"""Shipped weights, written by :data:`TRAIN_SCRIPT`."""
TRAIN_SCRIPT = "scripts/train_models.py --models m2"
"""The script that trains M2 and writes :data:`DEFAULT_WEIGHTS`."""

IMPLS = ("fused-scalar", "fused-tile", "fused-block", "fused-warp", "layers-scalar", "layers-tile")
AUTO_IMPL = {"cpu": "fused-scalar", "cuda": "fused-warp"}
"""``impl="auto"`` per device type (from the K = 2000, H = 30 timings in the module docstring)."""
FUSED_BLOCK = 32
"""Samples (threads) per block of the fused tile kernel."""


def m2_arch(dt: float) -> dict:
    """The M2 architecture for a model step ``dt`` [s] (what :func:`load_weights` checks).

    Layers ``fc0`` 10 -> 64 tanh, ``fc1`` 64 -> 64 tanh, ``fc2`` 64 -> 5 linear (5,056 MAC per
    sample-step); normalisation ``in_mean``/``in_std`` (10,), ``out_scale`` (5,).
    """
    return {
        "model": "m2",
        "dt": float(dt),
        "inputs": list(FEATURES),
        "outputs": list(OUTPUTS),
        "layers": [
            {"name": "fc0", "type": "dense", "in": N_FEATURES, "out": HIDDEN, "act": ACTIVATION},
            {"name": "fc1", "type": "dense", "in": HIDDEN, "out": HIDDEN, "act": ACTIVATION},
            {"name": "fc2", "type": "dense", "in": HIDDEN, "out": N_OUTPUTS, "act": "none"},
        ],
        "normalisation": {"in_mean": N_FEATURES, "in_std": N_FEATURES, "out_scale": N_OUTPUTS},
        "positive": ["norm.in_std"],
    }


vec_feat = wp.types.vector(length=N_FEATURES, dtype=wp.float32)
vec_out = wp.types.vector(length=N_OUTPUTS, dtype=wp.float32)


@wp.func
def norm_vec(a: wp.array(dtype=wp.float32)) -> vec_feat:
    """The N_FEATURES values of a normalisation array in registers: the rollouts read them once, not every step."""
    v = vec_feat()
    for i in range(N_FEATURES):
        v[i] = a[i]
    return v


@wp.func
def recip_vec(a: wp.array(dtype=wp.float32)) -> vec_feat:
    """The reciprocals of ``norm.in_std``'s N_FEATURES values in registers: the features are scaled by
    a multiplication each step, not a division (see :func:`norm_vec`)."""
    v = vec_feat()
    for i in range(N_FEATURES):
        v[i] = 1.0 / a[i]
    return v


@wp.func
def scale_vec(a: wp.array(dtype=wp.float32)) -> vec_out:
    """``norm.out_scale``'s N_OUTPUTS values in registers (see :func:`norm_vec`)."""
    v = vec_out()
    for i in range(N_OUTPUTS):
        v[i] = a[i]
    return v


@wp.func
def m2_features(
    vel: wp.vec3,
    roll: float,
    pitch: float,
    speed: float,
    steer: float,
    prior: wp.vec3,
    in_mean: vec_feat,
    inv_std: vec_feat,
) -> vec_feat:
    """Normalised MLP inputs (see :data:`FEATURES`) from the previous rates/attitude, a control and
    its bicycle prior (``bicycle_rates(speed, steer)``, computed once a step for this and
    :func:`m2_rates`); ``in_mean``, ``inv_std``: the normalisation in registers, :func:`norm_vec` and
    the reciprocals of :func:`recip_vec` (``(f - mean) * (1 / std)`` differs from a division by
    rounding only)."""
    f = vec_feat(vel[0], vel[1], vel[2], wp.sin(roll), wp.sin(pitch), speed, steer, prior[0], prior[1], prior[2])
    for i in range(N_FEATURES):
        f[i] = (f[i] - in_mean[i]) * inv_std[i]
    return f


@wp.func
def m2_rates(prior: wp.vec3, residual: vec_out, out_scale: vec_out) -> wp.vec3:
    """Body rates (vx, vy, wz) = bicycle prior + out_scale * residual[0:3]."""
    return wp.vec3(prior[0] + out_scale[0] * residual[0], prior[1] + out_scale[1] * residual[1], prior[2] + out_scale[2] * residual[2])


@wp.func
def m2_start(geom: VehicleGeom, x0: wp.array2d(dtype=wp.float32), k: int):
    """Sample k's start (:func:`~ado_warp.kernels.layout.start_row` of ``x0``) as the rollouts carry
    it: pose (x, y, yaw), rates (vx, vy, wz), attitude (roll, pitch) and the ground height under it
    (the plane fit's fallback for unknown cells)."""
    j = start_row(x0, k)
    return (wp.vec3(x0[j, X], x0[j, Y], x0[j, YAW]), wp.vec3(x0[j, VX], x0[j, VY], x0[j, WZ]), wp.vec2(x0[j, ROLL], x0[j, PITCH]),
            x0[j, Z] - geom.ride_height)


@wp.func
def m2_write_row(
    fit: vec5,
    pose: wp.vec3,
    rates: wp.vec3,
    residual: vec_out,
    out_scale: vec_out,
    k: int,
    t: int,
    states_out: wp.array3d(dtype=wp.float32),
) -> wp.vec2:
    """The plane fit at ``pose`` (:func:`~ado_warp.kernels.terrain.plane_fit`) plus the chassis
    attitude residual; writes state row ``[k, t]`` when ``k >= 0``; returns the new (roll, pitch) [rad]."""
    att = wp.vec2(fit[1] + out_scale[3] * residual[3], fit[2] + out_scale[4] * residual[4])
    if k < 0:
        return att
    write_state(states_out, k, t, pose, fit[0], att[0], att[1], rates)
    return att


# --------------------------------------------------------------------------- layer-by-layer path


@wp.kernel
def m2_features_kernel(
    # Params:
    geom: VehicleGeom,
    t: int,
    # In:
    x0: wp.array2d(dtype=wp.float32),
    controls: wp.array3d(dtype=wp.float32),
    states: wp.array3d(dtype=wp.float32),
    in_mean: wp.array(dtype=wp.float32),
    in_std: wp.array(dtype=wp.float32),
    # Out:
    feat_out: wp.array2d(dtype=wp.float32),
):
    """Normalised features (K, 10) of step t from states[k, t - 1] (x0 for t = 0) and controls[k, t]."""
    k = wp.tid()
    j = start_row(x0, k)
    vel = wp.vec3(x0[j, VX], x0[j, VY], x0[j, WZ])
    roll = x0[j, ROLL]
    pitch = x0[j, PITCH]
    if t > 0:
        vel = wp.vec3(states[k, t - 1, VX], states[k, t - 1, VY], states[k, t - 1, WZ])
        roll = states[k, t - 1, ROLL]
        pitch = states[k, t - 1, PITCH]
    steer = wp.clamp(controls[k, t, STEER], -geom.max_steer, geom.max_steer)
    speed = controls[k, t, SPEED]
    f = m2_features(vel, roll, pitch, speed, steer, bicycle_rates(speed, steer, geom.wheelbase), norm_vec(in_mean), recip_vec(in_std))
    for i in range(N_FEATURES):
        feat_out[k, i] = f[i]


@wp.kernel
def m2_integrate_kernel(
    # Params:
    geom: VehicleGeom,
    dt: float,
    t: int,
    # In:
    heights: wp.array2d(dtype=wp.float32),
    meta: wp.array(dtype=MapMeta),
    x0: wp.array2d(dtype=wp.float32),
    controls: wp.array3d(dtype=wp.float32),
    residual: wp.array2d(dtype=wp.float32),
    out_scale: wp.array(dtype=wp.float32),
    # Out:
    states_out: wp.array3d(dtype=wp.float32),
):
    """Rates = prior + residual, planar integration and plane fit: writes states_out[k, t]."""
    k = wp.tid()
    j = start_row(x0, k)
    pose = wp.vec3(x0[j, X], x0[j, Y], x0[j, YAW])
    if t > 0:
        pose = wp.vec3(states_out[k, t - 1, X], states_out[k, t - 1, Y], states_out[k, t - 1, YAW])
    steer = wp.clamp(controls[k, t, STEER], -geom.max_steer, geom.max_steer)
    r = vec_out()
    for i in range(N_OUTPUTS):
        r[i] = residual[k, i]
    scale = scale_vec(out_scale)
    rates = m2_rates(bicycle_rates(controls[k, t, SPEED], steer, geom.wheelbase), r, scale)
    pose = integrate_planar(pose, rates, dt)
    fit = plane_fit(heights, meta[0], geom, pose[0], pose[1], pose[2], x0[j, Z] - geom.ride_height)
    m2_write_row(fit, pose, rates, r, scale, k, t, states_out)


# --------------------------------------------------------------------------- fused path


@functools.cache
def m2_fused_kernel(hidden: int, act: str, tile: bool):
    """The whole M2 rollout in one kernel, one sample per thread, the horizon looped inside.

    Args:
        hidden: width of the two hidden layers.
        act: hidden activation.
        tile: evaluate the MLP with cooperative tile matmuls (weights staged in shared memory) instead
            of per-thread loops. Launch with ``dim`` = K rounded up to the block size.

    Returns:
        A kernel ``(geom, dt, heights, meta, x0, controls, w0, b0, w1, b1, w2, b2, in_mean, in_std,
        out_scale, states_out)``.
    """
    fn = nn.activation(act)
    fc0, _, _ = nn.dense_vec(N_FEATURES, hidden, act)
    fc1, _, _ = nn.dense_vec(hidden, hidden, act)
    fc2, _, _ = nn.dense_vec(hidden, N_OUTPUTS, "none")

    @wp.kernel(module="unique", enable_backward=False, module_options=nn.tile_module_options() if tile else None)
    def m2_rollout(
        # Params:
        geom: VehicleGeom,
        dt: float,
        # In:
        heights: wp.array2d(dtype=wp.float32),
        meta: wp.array(dtype=MapMeta),
        x0: wp.array2d(dtype=wp.float32),
        controls: wp.array3d(dtype=wp.float32),
        w0: wp.array2d(dtype=wp.float32),
        b0: wp.array1d(dtype=wp.float32),
        w1: wp.array2d(dtype=wp.float32),
        b1: wp.array1d(dtype=wp.float32),
        w2: wp.array2d(dtype=wp.float32),
        b2: wp.array1d(dtype=wp.float32),
        in_mean: wp.array(dtype=wp.float32),
        in_std: wp.array(dtype=wp.float32),
        out_scale: wp.array(dtype=wp.float32),
        # Out:
        states_out: wp.array3d(dtype=wp.float32),
    ):
        tid = wp.tid()
        n = controls.shape[0]
        live = tid < n
        k = wp.min(tid, n - 1)  # padding threads of the last block compute sample n - 1, write nothing
        m = meta[0]
        pose, vel, att, fallback = m2_start(geom, x0, k)
        mean = norm_vec(in_mean)  # the normalisation in registers for the whole rollout
        inv_std = recip_vec(in_std)
        scale = scale_vec(out_scale)
        if wp.static(tile):
            t_w0 = wp.tile_load(w0, shape=(hidden, N_FEATURES), storage="shared")
            t_w1 = wp.tile_load(w1, shape=(hidden, hidden), storage="shared")
            t_w2 = wp.tile_load(w2, shape=(N_OUTPUTS, hidden), storage="shared")
            t_b0 = wp.tile_reshape(wp.tile_load(b0, shape=hidden, storage="shared"), shape=(hidden, 1))
            t_b1 = wp.tile_reshape(wp.tile_load(b1, shape=hidden, storage="shared"), shape=(hidden, 1))
            t_b2 = wp.tile_reshape(wp.tile_load(b2, shape=N_OUTPUTS, storage="shared"), shape=(N_OUTPUTS, 1))
        for t in range(controls.shape[1]):
            speed = controls[k, t, SPEED]
            steer = wp.clamp(controls[k, t, STEER], -geom.max_steer, geom.max_steer)
            prior = bicycle_rates(speed, steer, geom.wheelbase)
            f = m2_features(vel, att[0], att[1], speed, steer, prior, mean, inv_std)
            if wp.static(tile):
                a = wp.tile(f)
                z = wp.tile_matmul(t_w0, a)
                z = wp.tile_map(wp.static(fn), z + wp.tile_broadcast(t_b0, shape=z.shape))
                z1 = wp.tile_matmul(t_w1, z)
                z1 = wp.tile_map(wp.static(fn), z1 + wp.tile_broadcast(t_b1, shape=z1.shape))
                o = wp.tile_matmul(t_w2, z1)
                r = wp.untile(o + wp.tile_broadcast(t_b2, shape=o.shape))
                residual = vec_out()
                for i in range(N_OUTPUTS):
                    residual[i] = r[i]
            else:
                residual = fc2(fc1(fc0(f, w0, b0), w1, b1), w2, b2)
            vel = m2_rates(prior, residual, scale)
            pose = integrate_planar(pose, vel, dt)
            row = k
            if not live:
                row = -1  # padding thread: same arithmetic, nothing written
            fit = plane_fit(heights, m, geom, pose[0], pose[1], pose[2], fallback)
            att = m2_write_row(fit, pose, vel, residual, scale, row, t, states_out)

    return m2_rollout


BLOCK_THREADS = 128
"""Threads per block of the block rollout (:func:`m2_block_kernel`) on CUDA."""
BLOCK_SAMPLES = 16
"""Samples per block of the block rollout on CUDA (each gets ``BLOCK_THREADS // BLOCK_SAMPLES`` = 8
threads for its physics): several samples per warp run their per-step physics side by side
instead of every thread of a block repeating one sample's, and each layer's matmul has sixteen
columns, so every weight read from shared memory serves sixteen samples. The kernel needs 229
registers a thread (sm_90), so an SM holds 2 blocks of 128 threads: K = 2000 samples (125 blocks)
in one wave on a 132-SM H100. Measured there (nineteenth session, BENCHMARKS.md, K = 2000,
H = 30, one run): 155.2 us a rollout at 128 x 16, 168.3 at 64 x 8 (the default before), 190.8 at
64 x 4, 199.5 / 211.0 / 261.3 us at 32 x 4 / 32 x 8 / 32 x 2, 486.0 / 645.6 us at 32 x 1 / 64 x 1;
the whole cycle 237.2 us against 245.4 at 64 x 8. A smaller GPU runs K = 2000 in several waves
either way; the sixteen columns' reuse of each weight does not depend on the GPU."""


WARP_THREADS = 128
"""Threads per block of the warp rollout (:func:`m2_warp_kernel`) on CUDA (a block only packs whole
warps: the kernel has no shared memory and no block barrier)."""
WARP_SAMPLES = 8
"""Samples per block of the warp rollout on CUDA: 16 threads a sample, two samples a warp, each
thread 4 of a hidden layer's 64 outputs. Measured on an H100 (twentieth session, BENCHMARKS.md,
K = 2000, H = 30): 130.4 us a rollout at 128 x 8 against 138.1 at 128 x 16 (8 threads a sample),
and 146.3 for the block rollout at its best shape (128 x 16); the whole cycle 211.4 us at 128 x 8
against 214.9 at 128 x 16 (before the prior's algebraic form). At 4 threads a sample the rollout took 212 us and
at 1 thread 966 us (each thread's share of the 64 x 64 layer then dominates)."""

BLOCK_SHAPES = {"fused-block": (BLOCK_THREADS, BLOCK_SAMPLES), "fused-warp": (WARP_THREADS, WARP_SAMPLES)}
"""The default (threads, samples) per block of each rollout that takes a block shape."""


@functools.cache
def m2_block_kernel(hidden: int, act: str, samples: int):
    """The whole M2 rollout in one kernel, a block of threads per ``samples`` samples: each sample
    has ``block_dim // samples`` threads, every one of them holding the sample's state and running
    its physics; each dense layer is one cooperative ``wp.tile_matmul`` of the weights (n_out,
    n_in), staged in shared memory once per block, with the (n_in, samples) tile of the block's
    inputs (a sample's features scattered into its column by its threads), bias and activation
    with ``wp.tile_map``; a sample's threads read its residual column back. Warp's tile GEMM sums
    each output from zero and adds the bias last (``fused-tile`` does the same), so the states
    agree with ``fused-scalar`` to rounding.

    Launch: ``wp.launch_tiled(dim=ceil(K / samples), block_dim=T)`` with T a multiple of
    ``samples`` (the last block's samples past K compute sample K - 1 again and write nothing).
    Same arguments as :func:`m2_fused_kernel`'s kernel. On an H100 (sixteenth session,
    BENCHMARKS.md) 245 us a rollout at K = 2000, H = 30 against 309 us with each layer's outputs
    shared out over a sample's threads in rounds (a sum per output, every weight a global load
    with run-time strides: 70% of the kernel's instructions were the three layers).
    """
    fn = nn.activation(act)

    @wp.kernel(module="unique", enable_backward=False, module_options=nn.tile_module_options())
    def m2_rollout_block(
        # Params:
        geom: VehicleGeom,
        dt: float,
        # In:
        heights: wp.array2d(dtype=wp.float32),
        meta: wp.array(dtype=MapMeta),
        x0: wp.array2d(dtype=wp.float32),
        controls: wp.array3d(dtype=wp.float32),
        w0: wp.array2d(dtype=wp.float32),
        b0: wp.array1d(dtype=wp.float32),
        w1: wp.array2d(dtype=wp.float32),
        b1: wp.array1d(dtype=wp.float32),
        w2: wp.array2d(dtype=wp.float32),
        b2: wp.array1d(dtype=wp.float32),
        in_mean: wp.array(dtype=wp.float32),
        in_std: wp.array(dtype=wp.float32),
        out_scale: wp.array(dtype=wp.float32),
        # Out:
        states_out: wp.array3d(dtype=wp.float32),
    ):
        blk, lane = wp.tid()
        lanes = wp.block_dim() // wp.static(samples)
        s = lane // lanes
        sub = lane - s * lanes
        k = blk * wp.static(samples) + s
        kk = wp.min(k, controls.shape[0] - 1)
        m = meta[0]
        pose, vel, att, fallback = m2_start(geom, x0, kk)
        mean = norm_vec(in_mean)  # the normalisation in registers for the whole rollout
        inv_std = recip_vec(in_std)
        scale = scale_vec(out_scale)
        t_w0 = wp.tile_load(w0, shape=(hidden, N_FEATURES), storage="shared")
        t_w1 = wp.tile_load(w1, shape=(hidden, hidden), storage="shared")
        t_w2 = wp.tile_load(w2, shape=(N_OUTPUTS, hidden), storage="shared")
        t_b0 = wp.tile_broadcast(wp.tile_reshape(wp.tile_load(b0, shape=hidden, storage="shared"), shape=(hidden, 1)),
                                 shape=(hidden, samples))
        t_b1 = wp.tile_broadcast(wp.tile_reshape(wp.tile_load(b1, shape=hidden, storage="shared"), shape=(hidden, 1)),
                                 shape=(hidden, samples))
        t_f = wp.tile_zeros(shape=(N_FEATURES, samples), dtype=wp.float32, storage="shared")
        t_c = wp.tile_zeros(shape=wp.static(4 * samples), dtype=wp.vec2, storage="shared")  # each sample's contact lookups
        row = wp.where(sub == 0 and k == kk, k, -1)  # a sample's first thread writes its states
        for t in range(controls.shape[1]):
            speed = controls[kk, t, SPEED]
            steer = wp.clamp(controls[kk, t, STEER], -geom.max_steer, geom.max_steer)
            prior = bicycle_rates(speed, steer, geom.wheelbase)
            f = m2_features(vel, att[0], att[1], speed, steer, prior, mean, inv_std)
            for r in range((N_FEATURES + lanes - 1) // lanes):  # column s of the features tile
                i = r * lanes + sub
                ii = wp.min(i, N_FEATURES - 1)
                wp.tile_scatter_masked(t_f, ii, s, f[ii], i < N_FEATURES)
            z0 = wp.tile_map(wp.static(fn), wp.tile_matmul(t_w0, t_f) + t_b0)
            z1 = wp.tile_map(wp.static(fn), wp.tile_matmul(t_w1, z0) + t_b1)
            o = wp.tile_matmul(t_w2, z1)
            residual = vec_out()
            for n in range(N_OUTPUTS):
                residual[n] = o[n, s] + b2[n]
            vel = m2_rates(prior, residual, scale)
            pose = integrate_planar(pose, vel, dt)
            # the four contact lookups shared out over the sample's threads (one barrier)
            fit = plane_fit_shared(heights, m, geom, pose[0], pose[1], pose[2], fallback, t_c, 4 * s, sub, lanes)
            att = m2_write_row(fit, pose, vel, residual, scale, row, t, states_out)

    return m2_rollout_block


@functools.cache
def m2_warp_kernel(hidden: int, act: str, lanes: int):
    """The whole M2 rollout in one kernel, each sample on ``lanes`` threads of one warp (a
    compile-time count dividing 32; 1 on a CPU, whose blocks are one thread): every one of them
    holds the sample's state and runs its physics; the dense layers are shared out over them,
    :func:`ado_warp.kernels.nn.dense_lanes` (``hidden / lanes`` outputs a thread, each from all of
    the layer's inputs, handed round the sample's threads by register shuffles) and
    :func:`ado_warp.kernels.nn.dense_lanes_sum` (the residual, a butterfly of partial sums), the
    plane fit's contact lookups too (:func:`~ado_warp.kernels.terrain.plane_fit_lanes`). No block
    barrier and no shared memory: a step's threads wait only on their own warp. The weights are
    read-only global loads at constant offsets (the transposed copies of
    :meth:`~ado_warp.models.base.LearnedModel.transposed`, as addresses), cached on chip.

    The hidden layers sum in the order of ``fused-scalar``, the residual in the butterfly's order
    (rounding only); tanh is :func:`ado_warp.kernels.nn.tanh_fast` (absolute error under 3e-7).

    Launch: ``wp.launch(dim=T, block_dim=B)`` with T = ceil(K lanes / B) B threads and B a
    multiple of 32 on CUDA (whole warps: every shuffle meets all 32 lanes); thread i runs sample
    i // lanes, the threads past K lanes compute sample K - 1 again and write nothing. Same
    arguments as :func:`m2_fused_kernel`'s kernel but the six weights and biases, which are
    addresses (:func:`ado_warp.kernels.nn.flat_weights`) of the transposed weights (n_in, n_out)
    and of the biases.
    """
    fc0, _, _ = nn.dense_lanes(N_FEATURES, hidden, act, lanes, spread_in=False, fast_act=True)
    fc1, _, _ = nn.dense_lanes(hidden, hidden, act, lanes, fast_act=True)
    fc2, _, _ = nn.dense_lanes_sum(hidden, N_OUTPUTS, lanes)

    @wp.kernel(module="unique", enable_backward=False)
    def m2_rollout_warp(
        # Params:
        geom: VehicleGeom,
        dt: float,
        # In:
        heights: wp.array2d(dtype=wp.float32),
        meta: wp.array(dtype=MapMeta),
        x0: wp.array2d(dtype=wp.float32),
        controls: wp.array3d(dtype=wp.float32),
        w0: wp.uint64,
        b0: wp.uint64,
        w1: wp.uint64,
        b1: wp.uint64,
        w2: wp.uint64,
        b2: wp.uint64,
        in_mean: wp.array(dtype=wp.float32),
        in_std: wp.array(dtype=wp.float32),
        out_scale: wp.array(dtype=wp.float32),
        # Out:
        states_out: wp.array3d(dtype=wp.float32),
    ):
        tid = wp.tid()
        k = tid // wp.static(lanes)
        sub = tid - k * wp.static(lanes)
        first = tid % 32 - sub  # the warp lane of the sample's first thread
        kk = wp.min(k, controls.shape[0] - 1)
        m = meta[0]
        pose, vel, att, fallback = m2_start(geom, x0, kk)
        mean = norm_vec(in_mean)  # the normalisation in registers for the whole rollout
        inv_std = recip_vec(in_std)
        scale = scale_vec(out_scale)
        row = wp.where(sub == 0 and k == kk, k, -1)  # a sample's first thread writes its states
        horizon = controls.shape[1]
        u = wp.vec2(0.0, 0.0)
        if horizon > 0:  # (an empty horizon computes nothing, as the other rollouts)
            u = wp.vec2(controls[kk, 0, SPEED], controls[kk, 0, STEER])
        for t in range(horizon):
            speed = u[0]
            steer = wp.clamp(u[1], -geom.max_steer, geom.max_steer)
            # the next step's control, loaded a step ahead: its latency is not on the chain of steps
            tn = wp.min(t + 1, horizon - 1)
            u = wp.vec2(controls[kk, tn, SPEED], controls[kk, tn, STEER])
            prior = bicycle_rates(speed, steer, geom.wheelbase)
            f = m2_features(vel, att[0], att[1], speed, steer, prior, mean, inv_std)
            z0 = fc0(f, w0, b0, first, sub)
            z1 = fc1(z0, w1, b1, first, sub)
            residual = fc2(z1, w2, b2, first, sub)
            vel = m2_rates(prior, residual, scale)
            pose = integrate_planar(pose, vel, dt)
            fit = plane_fit_lanes(heights, m, geom, pose[0], pose[1], pose[2], fallback, first, sub, wp.static(lanes))
            att = m2_write_row(fit, pose, vel, residual, scale, row, t, states_out)

    return m2_rollout_warp


# --------------------------------------------------------------------------- model


class M2(LearnedModel):
    """Bicycle + learned residual MLP (paper Sec. V-B2); see the module docstring for the maths.

    Args:
        vehicle: a :class:`ado_warp.config.VehicleConfig` (geometry, steering limit).
        dt: model step [s]; must match the ``dt`` the weights were trained for.
        device: Warp device.
        weights: a ``.npz`` path (:mod:`ado_warp.models.weights` format), a dict of arrays with
            the same names (``fc0.weight``, ..., ``norm.in_mean``, ...), or None for
            :data:`DEFAULT_WEIGHTS` (FileNotFoundError naming :data:`TRAIN_SCRIPT` if absent).
        impl: rollout structure, one of :data:`IMPLS`, or "auto" (:data:`AUTO_IMPL`).
        block_threads: threads per block of ``impl="fused-block"`` and ``"fused-warp"`` (default:
            the impl's in :data:`BLOCK_SHAPES`; a multiple of 32 for ``fused-warp``).
        block_samples: samples per block of those impls (default: the impl's in
            :data:`BLOCK_SHAPES`); ``block_threads`` must be a multiple of it, and for
            ``fused-warp`` the threads a sample (``block_threads / block_samples``) must divide 32
            and 64 / 4. One sample per block on a CPU whose blocks are one thread.

    Attributes:
        arch: the architecture (:func:`m2_arch`).
        params: Warp arrays of the weights, by name.
    """

    name = "m2"
    sequential = True

    IMPLS = IMPLS
    AUTO_IMPL = AUTO_IMPL
    DEFAULT_WEIGHTS = DEFAULT_WEIGHTS
    TRAIN_SCRIPT = TRAIN_SCRIPT

    def __init__(self, vehicle, *, dt: float, device=None, weights=None, impl: str = "auto",
                 block_threads: int | None = None, block_samples: int | None = None):
        self._setup(vehicle, dt=dt, device=device, weights=weights, impl=impl, arch=m2_arch(float(dt)))
        threads, samples = BLOCK_SHAPES.get(self.impl, BLOCK_SHAPES["fused-block"])
        self._set_block(threads if block_threads is None else block_threads, samples if block_samples is None else block_samples)
        layers = self.arch["layers"]
        if self.impl in ("fused-scalar", "fused-tile"):
            self._kernel = m2_fused_kernel(layers[0]["out"], layers[0]["act"], self.impl == "fused-tile")
        if self.impl == "fused-warp":
            threads, samples = self.block
            if threads % 32:
                raise ValueError(f"block_threads = {threads}: impl 'fused-warp' runs whole warps, a multiple of 32 threads")
            nn.lane_layout(layers[0]["out"], threads // samples, "hidden")  # a sample's threads share the layers
            # each layer's (transposed weight, bias) by address (nn.flat_weights), in the kernel's argument order
            self._flat = [nn.flat_weights(self.transposed(f"{n}.weight") if w == "weight" else self.params[f"{n}.bias"], f"{n}.{w}",
                                          align=16) for n in ("fc0", "fc1", "fc2") for w in ("weight", "bias")]

    def prepare(self, k: int) -> None:
        """Allocate the scratch buffers for K samples (done by the first rollout with this K)."""
        if k in self._bufs or self.impl.startswith("fused"):
            return
        d = self.device
        bufs = {"feat": wp.zeros((k, N_FEATURES), dtype=wp.float32, device=d)}
        for layer in self.arch["layers"]:
            bufs[layer["name"]] = wp.zeros((k, layer["out"]), dtype=wp.float32, device=d)
        self._bufs[k] = bufs

    def rollout(self, x0: wp.array, controls: wp.array, terrain, out: wp.array) -> None:
        """See :meth:`ado_warp.models.base.DynamicsModel.rollout`; writes out (K, H, NX).

        Only launches kernels (after the first call for a given K, which allocates the scratch
        buffers of the layer-by-layer path), so it can be captured in a CUDA graph. One rollout
        per (model, K) may be in flight at a time: the scratch buffers are shared.
        """
        k, h = controls.shape[0], controls.shape[1]
        x0 = start_states(x0, k)
        p, d = self.params, self.device
        if self.impl.startswith("fused"):
            args = [
                self.geom, self.dt, terrain.heights, terrain.meta, x0, controls,
                p["fc0.weight"], p["fc0.bias"], p["fc1.weight"], p["fc1.bias"], p["fc2.weight"], p["fc2.bias"],
                p["norm.in_mean"], p["norm.in_std"], p["norm.out_scale"],
            ]  # fmt: skip
            if self.impl == "fused-block":
                blocks, threads, samples, _ = self._block_launch(k)
                layers = self.arch["layers"]
                kernel = m2_block_kernel(layers[0]["out"], layers[0]["act"], samples)
                wp.launch_tiled(kernel, dim=blocks, inputs=args, outputs=[out], block_dim=threads, device=d)
            elif self.impl == "fused-warp":
                blocks, threads, _, lanes = self._block_launch(k)
                args[6:12] = self._flat
                kernel = m2_warp_kernel(self.arch["layers"][0]["out"], self.arch["layers"][0]["act"], lanes)
                wp.launch(kernel, dim=blocks * threads, inputs=args, outputs=[out], block_dim=threads, device=d)
            else:
                n = (k + FUSED_BLOCK - 1) // FUSED_BLOCK * FUSED_BLOCK
                wp.launch(self._kernel, dim=n, inputs=args, outputs=[out], block_dim=FUSED_BLOCK, device=d)
            return
        self.prepare(k)
        bufs = self._bufs[k]
        tile = self.impl == "layers-tile"
        for t in range(h):
            wp.launch(
                m2_features_kernel,
                dim=k,
                inputs=[self.geom, t, x0, controls, out, p["norm.in_mean"], p["norm.in_std"]],
                outputs=[bufs["feat"]],
                device=d,
            )
            x = bufs["feat"]
            for layer in self.arch["layers"]:
                y = bufs[layer["name"]]
                nn.dense(x, p[layer["name"] + ".weight"], p[layer["name"] + ".bias"], y, act=layer["act"], tile=tile, device=d)
                x = y
            wp.launch(
                m2_integrate_kernel,
                dim=k,
                inputs=[self.geom, self.dt, t, terrain.heights, terrain.meta, x0, controls, x, p["norm.out_scale"]],
                outputs=[out],
                device=d,
            )


def random_m2_arrays(rng: np.random.Generator, *, scale: float = 1.0) -> dict[str, np.ndarray]:
    """Random M2 weights (torch's default Linear init scaled by ``scale``) with unit normalisation.

    For tests and benchmarks only: the dynamics are meaningless.
    """
    arrays = {}
    for layer in m2_arch(0.1)["layers"]:
        bound = scale / np.sqrt(layer["in"])
        arrays[layer["name"] + ".weight"] = rng.uniform(-bound, bound, (layer["out"], layer["in"])).astype(np.float32)
        arrays[layer["name"] + ".bias"] = rng.uniform(-bound, bound, layer["out"]).astype(np.float32)
    arrays["norm.in_mean"] = np.zeros(N_FEATURES, np.float32)
    arrays["norm.in_std"] = np.ones(N_FEATURES, np.float32)
    arrays["norm.out_scale"] = np.full(N_OUTPUTS, 0.1, np.float32)
    return arrays
