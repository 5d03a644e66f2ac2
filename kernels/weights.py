"""The cycle's reductions over the samples (paper Sec. III-A): block-wide sums, the importance
weights with an adapted temperature, and the nominal update.

``softmax_weights`` (one block: the minimum cost, the temperature, the weights) then
``update_nominal`` (a block per step and per critic: the weighted controls, the command, the warm
start, the weighted critics, the noise counter). Every reduction sums in an order set by the
block size alone, so a cycle is reproducible on a device.
"""

from typing import Any

import warp as wp

from ado_warp.kernels.layout import SPEED, STEER

wp.set_module_options({"enable_backward": False})


REDUCE_BLOCK = 256
"""Threads of a block that reduces over the K samples (CUDA; CPU runs a block as one thread).

Launch the reduction kernels with ``wp.launch_tiled(..., block_dim=REDUCE_BLOCK)``: each thread
accumulates a fixed strided subset of the samples, then a tile reduction combines the threads. The
order of the sums depends only on the block size, so the cycle is reproducible on a device.
"""


@wp.func
def block_min(x: float) -> float:
    """Minimum of ``x`` over the threads of the block, returned to every thread."""
    return wp.tile_extract(wp.tile_min(wp.tile(x)), 0)


@wp.func
def block_sum(x: float) -> float:
    """Sum of ``x`` over the threads of the block, returned to every thread."""
    return wp.tile_extract(wp.tile_sum(wp.tile(x)), 0)


@wp.func
def block_sums(x: Any):
    """Sum of the vector ``x`` over the threads of the block, returned to every thread: one
    reduction for every component, each summed in :func:`block_sum`'s order."""
    return wp.tile_extract(wp.tile_sum(wp.tile(x, preserve_type=True)), 0)


SAMPLE_UNROLL = 8
"""Samples a thread of a reduction block loads at once, before it sums them in its order (i = lane,
lane + nb, ...): the loads wait on each other's latency no longer (a 256-thread block's pass over
K = 2000 costs was eight L2 round trips one after another), and the sums are the same bit for bit."""
unrolled = wp.types.vector(length=SAMPLE_UNROLL, dtype=wp.float32)


@wp.func
def strided_loads(a: wp.array(dtype=wp.float32), c: int, nb: int) -> unrolled:
    """a[c + j nb] for j < SAMPLE_UNROLL, each index clamped into the array (the caller skips those past its end)."""
    last = a.shape[0] - 1
    v = unrolled()
    for j in range(SAMPLE_UNROLL):
        v[j] = a[wp.min(c + j * nb, last)]
    return v


@wp.struct
class WeightParams:
    """Temperature adaptation of the importance weights (see :func:`softmax_weights_kernel`).

    Attributes:
        temperature_min: lower bound of lambda [cost units].
        temperature_max: upper bound of lambda [cost units].
        ess_min: lower end of the effective-sample-size band [samples].
        ess_max: upper end of the band [samples].
    """

    temperature_min: float
    temperature_max: float
    ess_min: float
    ess_max: float


BISECT_STEPS = 24
"""Bisection steps on log(lambda) when the effective sample size leaves its band."""
BISECT_LEVELS = wp.constant(3)
"""Bisection steps decided per pass over the samples: a pass evaluates the 2^3 - 1 = 7 midpoints
the next three steps can visit (the tree below the current interval), so the 24 steps take 8
passes and 8 block reductions instead of 24 passes and 48."""
BISECT_PASSES = wp.constant(BISECT_STEPS // BISECT_LEVELS)
assert BISECT_PASSES * BISECT_LEVELS == BISECT_STEPS
BISECT_NODES = wp.constant(2**BISECT_LEVELS - 1)
bisect_sums = wp.types.vector(length=2 * BISECT_NODES, dtype=wp.float32)
"""(sum w, sum w^2) at each tree node's lambda, interleaved."""
bisect_mids = wp.types.vector(length=BISECT_NODES, dtype=wp.float32)


@wp.func
def bisect_tree(lo: float, hi: float) -> bisect_mids:
    """The midpoints bisection visits below [lo, hi] in the next BISECT_LEVELS steps, in heap order
    (node i's halves: 2i + 1 below its midpoint, 2i + 2 above), each computed as the sequential
    bisection computes it (0.5 * (lo + hi) of its own interval), so the path taken is the same."""
    mids = bisect_mids()
    los = bisect_mids()
    his = bisect_mids()
    los[0] = lo
    his[0] = hi
    for i in range(BISECT_NODES):
        m = 0.5 * (los[i] + his[i])
        mids[i] = m
        if 2 * i + 2 < BISECT_NODES:
            los[2 * i + 1] = los[i]
            his[2 * i + 1] = m
            los[2 * i + 2] = m
            his[2 * i + 2] = his[i]
    return mids


@wp.func
def weight_sums(cost: wp.array(dtype=wp.float32), lane: int, nb: int, cmin: float, temperature: float) -> wp.vec2:
    """(sum_k w_k, sum_k w_k^2) over the block, w_k = exp(-(c_k - min c) / lambda): one pass, one reduction."""
    n = cost.shape[0]
    s1 = float(0.0)
    s2 = float(0.0)
    for c in range(lane, n, nb * SAMPLE_UNROLL):
        v = strided_loads(cost, c, nb)
        for j in range(SAMPLE_UNROLL):
            if c + j * nb < n:
                w = wp.exp(-(v[j] - cmin) / temperature)
                s1 += w
                s2 += w * w
    return block_sums(wp.vec2(s1, s2))


@wp.kernel
def softmax_weights_kernel(
    # Params:
    params: WeightParams,
    # In:
    cost: wp.array(dtype=wp.float32),
    # Out:
    temperature_out: wp.array(dtype=wp.float32),
    weights_out: wp.array(dtype=wp.float32),
    stats_out: wp.array(dtype=wp.float32),
):
    """w_k = exp(-(c_k - min c) / lambda) / sum_j exp(-(c_j - min c) / lambda), with an adapted lambda; one block.

    Launch: ``wp.launch_tiled(dim=1, block_dim=REDUCE_BLOCK)``. Subtracting the minimum keeps every
    exponent <= 0 and the best sample's term at 1, so the sum is in [1, K] for any cost scale.

    The temperature is scale-free: ``temperature_out[0]`` holds last cycle's lambda; while the
    effective sample size ESS = (sum w)^2 / sum w^2 (Kish) stays in [ess_min, ess_max] it is kept,
    otherwise it is re-solved by bisection on log(lambda) over [temperature_min, temperature_max]
    for ESS = sqrt(ess_min * ess_max) (ESS grows monotonically with lambda): BISECT_STEPS steps,
    BISECT_LEVELS of them decided per pass over the samples from the tree of midpoints below the
    interval (one vector block reduction per pass), landing on the lambda of one step per pass.
    Multiplying every cost by s multiplies lambda by s and leaves the weights unchanged (inside the
    bounds). Where even
    temperature_max cannot reach the band (all but a few samples crash) lambda stays at the bound:
    the band yields to keeping crashing samples out of the average.

    stats_out = (min cost, sum of terms, effective sample size, lambda). The sums at the lambda
    used give the normaliser and the ESS, so the weights are written in one last pass with no
    reduction of their own (two passes and two block reductions per cycle while lambda stays: the
    minimum and the sums). Every branch depends only on block-reduced values, so all threads take
    it together.
    """
    _block, lane = wp.tid()
    nb = wp.block_dim()
    n = cost.shape[0]
    m = float(1.0e30)
    for c in range(lane, n, nb * SAMPLE_UNROLL):
        v = strided_loads(cost, c, nb)
        for j in range(SAMPLE_UNROLL):
            if c + j * nb < n:
                m = wp.min(m, v[j])
    cmin = block_min(m)
    lam = wp.clamp(temperature_out[0], params.temperature_min, params.temperature_max)
    sums = weight_sums(cost, lane, nb, cmin, lam)
    ess = sums[0] * sums[0] / sums[1]
    if ess < params.ess_min or ess > params.ess_max:
        target = wp.log(wp.sqrt(params.ess_min * params.ess_max))
        lo = wp.log(params.temperature_min)
        hi = wp.log(params.temperature_max)
        passes = int(BISECT_PASSES)  # a run-time bound: the passes stay a loop, not eight copies of one
        for _pass in range(passes):
            mids = bisect_tree(lo, hi)
            lams = bisect_mids()
            for j in range(BISECT_NODES):
                lams[j] = wp.exp(mids[j])
            part = bisect_sums()
            for c in range(lane, n, nb * SAMPLE_UNROLL):
                v = strided_loads(cost, c, nb)
                for u in range(SAMPLE_UNROLL):
                    if c + u * nb < n:
                        for j in range(BISECT_NODES):
                            w = wp.exp(-(v[u] - cmin) / lams[j])
                            part[2 * j] = part[2 * j] + w
                            part[2 * j + 1] = part[2 * j + 1] + w * w
            sums_all = block_sums(part)  # one reduction of all nodes' sums
            node = int(0)
            for _level in range(BISECT_LEVELS):
                if wp.log(sums_all[2 * node] * sums_all[2 * node] / sums_all[2 * node + 1]) < target:
                    lo = mids[node]
                    node = 2 * node + 2
                else:
                    hi = mids[node]
                    node = 2 * node + 1
        lam = wp.exp(0.5 * (lo + hi))
        sums = weight_sums(cost, lane, nb, cmin, lam)  # at the lambda bisection landed on
    total = sums[0]  # the normaliser at lam (sums in the order a pass over the weights would)
    for c in range(lane, n, nb * SAMPLE_UNROLL):
        v = strided_loads(cost, c, nb)
        for j in range(SAMPLE_UNROLL):
            if c + j * nb < n:
                weights_out[c + j * nb] = wp.exp(-(v[j] - cmin) / lam) / total
    if lane == 0:
        temperature_out[0] = lam
        stats_out[0] = cmin
        stats_out[1] = total
        stats_out[2] = total * total / sums[1]
        stats_out[3] = lam


@wp.func
def weighted_controls(weights: wp.array(dtype=wp.float32), controls: wp.array3d(dtype=wp.float32), t0: int, t1: int,
                      lane: int, nb: int) -> wp.vec4:
    """(sum_k w_k controls[k, t0], sum_k w_k controls[k, t1]) over the block (speed, steer of each):
    one pass over the samples, one reduction."""
    v0 = float(0.0)
    s0 = float(0.0)
    v1 = float(0.0)
    s1 = float(0.0)
    # one sample at a time: loading eight at once (strided_loads) took 156 registers a thread, one
    # block of 256 an SM, and 1 us more on an H100 (nineteenth session); the softmax keeps it
    for k in range(lane, controls.shape[0], nb):
        w = weights[k]
        v0 += w * controls[k, t0, SPEED]
        s0 += w * controls[k, t0, STEER]
        v1 += w * controls[k, t1, SPEED]
        s1 += w * controls[k, t1, STEER]
    return block_sums(wp.vec4(v0, s0, v1, s1))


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
    seed_out: wp.array(dtype=wp.int32),
):
    """Weighted control average, the command, the shifted warm start and the weighted critics.

    Launch: ``wp.launch_tiled(dim=H + N_CRITICS, block_dim=REDUCE_BLOCK)``. With u[t] = sum_k w_k
    controls[k, t], block t < H writes the next cycle's nominal u at t + shift (``shift`` = control
    period / model step >= 0, any size), linearly interpolated between the two model steps around
    it and held at the last step: it never extrapolates, so it stays within the control bounds.
    Block 0 also writes the command u[0] and advances the noise counter ``seed_out[0]`` by one (the
    sampling of this cycle read it before). Block H + c writes the weighted mean of critic c.
    """
    b, lane = wp.tid()
    nb = wp.block_dim()
    horizon = controls.shape[1]
    if b < horizon:
        pos = float(b) + shift
        i0 = wp.min(int(wp.floor(pos)), horizon - 1)
        f = wp.where(i0 == horizon - 1, 0.0, pos - wp.floor(pos))
        i1 = wp.min(i0 + 1, horizon - 1)
        u01 = weighted_controls(weights, controls, i0, i1, lane, nb)
        u0 = wp.vec2(u01[0], u01[1])
        u1 = wp.vec2(u01[2], u01[3])
        if b == 0:
            first = u0
            if i0 != 0:  # (block-uniform: every thread reduces)
                u00 = weighted_controls(weights, controls, 0, 0, lane, nb)
                first = wp.vec2(u00[0], u00[1])
            if lane == 0:
                command_out[SPEED] = first[0]
                command_out[STEER] = first[1]
                seed_out[0] = seed_out[0] + 1
        if lane == 0:
            u = (1.0 - f) * u0 + f * u1
            nominal_out[b, SPEED] = u[0]
            nominal_out[b, STEER] = u[1]
    else:
        c = b - horizon
        acc = float(0.0)
        for k in range(lane, controls.shape[0], nb):
            acc += weights[k] * critic[k, c]
        total = block_sum(acc)
        if lane == 0:
            critic_mean_out[c] = total
