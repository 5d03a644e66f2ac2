"""MPPI kernels (paper Sec. III-A, V-A2): noise sampling, critics, importance weights, update.

One cycle, every step a kernel (captured as one CUDA graph per model on GPU):
``sample_controls -> model.rollout -> critics (path, then per step) -> softmax_weights ->
update_nominal`` (which also advances the noise counter). The host reads back only the command.
"""

from typing import Any

import warp as wp

from ado_warp.kernels.layout import PITCH, ROLL, SPEED, STEER, VX, X, Y, YAW, Z, at3, on_cuda, step_run, vec3_at, warp_broadcast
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
NONFINITE_COST = 1.0e9
"""A sample whose cost is not finite (its rollout has NaN or inf states) costs at least this
(``1e3 crash_cost + 1e9`` in :func:`step_critics_kernel`): a minimum cost at or above it means no
sample of the cycle had a finite rollout."""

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
        max_step: untraversable step [m]: a wheel contact this far off the plane of the other
            three (4 |twist| of the plane fit), or a jump of the ground this high between
            neighbouring samples along a leading wheel's track (see :func:`track_step`).
        w_unknown: per metre driven, times the unknown fraction of the wheel contacts [1/m];
            below ``w_progress``, so driving on through unseen ground always beats standing still.
        goal_radius: a rollout within this path length of the goal has arrived [m]: the goal is
            absorbing, its later steps cost nothing, so arriving sooner is cheaper.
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
    goal_radius: float
    w_control: float


SAMPLE_BLOCK = 64
"""Threads per sample of :func:`sample_controls_kernel` on CUDA (half per control channel; a
horizon longer than half the block gives each thread a run of consecutive steps)."""


@wp.func
def noise_draw(seed: int, k: int, c: int, t: int, horizon: int, sigma: float) -> float:
    """The normal draw [sigma units scaled to sigma] of sample k, channel c, step t: its own
    counter-based stream (offset (k NU + c) H + t), so any thread can draw any step."""
    rng = wp.rand_init(seed, (k * 2 + c) * horizon + t)
    return wp.randn(rng) * sigma


@wp.kernel(module="unique", enable_backward=False)
def sample_controls_kernel(
    # Params:
    params: SamplingParams,
    # In:
    seed: wp.array(dtype=wp.int32),
    nominal: wp.array2d(dtype=wp.float32),
    # Out:
    controls_out: wp.array3d(dtype=wp.float32),
):
    """controls[k, t, c] = clip(nominal[t, c] + eps[k, t, c]) with AR(1)-smoothed Gaussian noise
    eps: eps[0] = n[0], eps[t] = a eps[t - 1] + sqrt(1 - a^2) n[t], n ~ N(0, sigma_c^2).

    Launch: ``wp.launch_tiled(dim=K, block_dim=SAMPLE_BLOCK)``, a block per sample, half its threads
    per control channel (a one-thread block loops over both), each thread a run of consecutive
    steps (:func:`~ado_warp.kernels.layout.step_run`). Every step has its own counter-based draw
    (:func:`noise_draw`), so the draws are parallel over the horizon; the recurrence is not: each
    thread runs it over its run from zero (``eps_end = A eps_in + B``, A = a^len, or 0 when the run
    holds step 0), hands (A, B) on through shared memory, and starts its run from the fold of the
    runs before it. With one step per thread the fold is the sequential recurrence's own
    arithmetic, so the noise is bit for bit that of one thread running it over the horizon.
    Sample 0 is the nominal itself and sample 1 a full stop, so the update can always keep them.
    The noise of a cycle is drawn with the counter ``seed[0] + 1``, which
    :func:`update_nominal_kernel` stores at the end of the cycle: each cycle draws new noise,
    reproducibly.
    """
    k, lane = wp.tid()
    nb = wp.block_dim()
    horizon = nominal.shape[0]
    lpc = wp.max(nb // 2, 1)  # threads per channel
    groups = nb // lpc  # channels handled side by side (1 or 2)
    g = lane // lpc
    sub = lane - g * lpc
    a = params.smoothing
    b = wp.sqrt(1.0 - a * a)
    s = seed[0] + 1
    ends = wp.tile_zeros(shape=wp.static(2 * SAMPLE_BLOCK), dtype=wp.float32, storage="shared")
    for it in range((2 + groups - 1) // groups):
        c = wp.min(it * groups + g, 1)
        active = it * groups + g < 2 and lane < groups * lpc
        sigma = params.sigma[c]
        run = step_run(horizon, sub, lpc)
        # this run's recurrence from zero: eps_end = A eps_in + B
        big_a = float(1.0)
        big_b = float(0.0)
        n_last = float(0.0)
        for t in range(run[0], run[1]):
            n = noise_draw(s, k, c, t, horizon, sigma)
            n_last = n
            if t == 0:
                big_a = 0.0
                big_b = n
            else:
                big_a = a * big_a
                big_b = a * big_b + b * n
        wp.tile_scatter_masked(ends, 2 * lane, big_a, active)
        wp.tile_scatter_masked(ends, 2 * lane + 1, big_b, active)
        if active:
            eps = float(0.0)
            # the runs before this one, in step order: a loop of constant length with the runs
            # after this one masked out, so the shared loads need not wait on the fold
            for jr in range(wp.static(SAMPLE_BLOCK // 2)):
                j = g * lpc + jr
                if j < lane:
                    eps = wp.tile_extract(ends, 2 * j) * eps + wp.tile_extract(ends, 2 * j + 1)
            lo = params.u_min[c]
            hi = params.u_max[c]
            for t in range(run[0], run[1]):
                n = n_last  # a one-step run (H <= lpc, the planner's case) draws once
                if run[1] - run[0] > 1:
                    n = noise_draw(s, k, c, t, horizon, sigma)
                if t == 0:
                    eps = n
                else:
                    eps = a * eps + b * n
                u = nominal[t, c]
                if k == 1 and c == SPEED:
                    u = 0.0
                elif k > 1:
                    u = u + eps
                controls_out[k, t, c] = wp.clamp(u, lo, hi)


@wp.func
def segment_candidate(path: wp.array(dtype=wp.vec3), i: int, p: wp.vec2) -> wp.vec3:
    """The point of path segment [i, i + 1] nearest to p: (squared distance [m^2], arc length s [m],
    i as a float). path[i] = (x [m], y [m], arc length s [m])."""
    a = vec3_at(path, i)  # on the chain of dependent searches
    b = vec3_at(path, i + 1)
    ab = wp.vec2(b[0] - a[0], b[1] - a[1])
    ap = wp.vec2(p[0] - a[0], p[1] - a[1])
    ll = wp.dot(ab, ab)
    u = float(0.0)
    if ll > 1.0e-12:
        u = wp.clamp(wp.dot(ap, ab) / ll, 0.0, 1.0)
    d = ap - u * ab
    return wp.vec3(wp.dot(d, d), a[2] + u * (b[2] - a[2]), float(i))


@wp.func
def nearer(a: wp.vec3, b: wp.vec3) -> wp.vec3:
    """The nearer of two :func:`segment_candidate` results; between equal distances the lower
    segment (the first minimum of a search in segment order); a NaN candidate ``b`` never wins.
    Associative and commutative over non-NaN distances, so a block reduction with it gives the
    sequential search's pick; the partials it reduces never hold a NaN distance (each thread's
    starts at 1e30 and only non-NaN candidates replace it)."""
    if b[0] < a[0] or (b[0] == a[0] and b[2] < a[2]):
        return b
    return a


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    if (lanes == 32 || lanes == 16) {
        wp::vec3 b = best;
        #pragma unroll
        for (int off = 16; off > 0; off >>= 1) {
            if (off >= lanes) continue;  // (uniform) the first round only in a 32-thread group
            const float d = __shfl_xor_sync(0xffffffffu, b[0], off);
            const float s = __shfl_xor_sync(0xffffffffu, b[1], off);
            const float i = __shfl_xor_sync(0xffffffffu, b[2], off);
            if (d < b[0] || (d == b[0] && i < b[2]))
                b = wp::vec3(d, s, i);
        }
        return b;
    }
#endif
    return best;
""")
def warp_nearest(best: wp.vec3, lanes: int) -> wp.vec3:
    """:func:`nearer` over each aligned group of ``lanes`` threads of a warp (16 or 32), returned to
    every thread of the group: a butterfly of register shuffles (``__shfl_xor_sync``; an offset
    below the group's width never leaves it), no shared memory and no barrier. Call it with every
    thread of the warp and on CUDA only (:func:`on_cuda`; any other ``lanes``, and the CPU, return
    ``best`` unchanged). The snippet repeats :func:`nearer`'s comparison (a native snippet cannot
    call a Warp function); the path critic's bit-for-bit test against a sequential search holds it
    to it on CUDA. The pick is the first minimum whatever the order of the pairings, because
    :func:`nearer` is a total order over the non-NaN partials it meets."""
    ...


TRACK_SAMPLES = wp.constant(8)
"""Most samples along a wheel's track in one rollout step (a longer step is sampled more sparsely)."""


@wp.func
def track_step(heights: wp.array2d(dtype=wp.float32), meta: MapMeta, ax: float, ay: float, ha: float, bx: float, by: float,
               fallback: float) -> wp.vec2:
    """Largest jump of the ground between neighbouring samples on the segment a -> b [m].

    The segment is sampled every two cells (at most :data:`TRACK_SAMPLES` samples): a ledge, which
    the bilinear lookup spreads over one cell, shows its full height between two samples, while a
    slope of angle s shows only 2 * resolution * tan(s) (7 cm at 35 deg on a 5 cm grid). Unknown
    samples are skipped. ``ha`` is the height at a (the previous step's sample, reused; NaN: looked
    up here).

    Returns:
        (largest |jump| [m], height at b [m]).
    """
    dx = bx - ax
    dy = by - ay
    dist = wp.sqrt(dx * dx + dy * dy)
    n = wp.clamp(int(wp.ceil(dist / (2.0 * meta.resolution))), 1, TRACK_SAMPLES)
    prev = ha
    prev_known = wp.isfinite(ha)
    if not prev_known:
        s0 = height_bilinear(heights, meta, ax, ay, fallback)
        prev = s0[0]
        prev_known = s0[1] > 0.5
    jump = float(0.0)
    hb = float(wp.nan)
    for i in range(1, n + 1):
        f = float(i) / float(n)
        s = height_bilinear(heights, meta, ax + f * dx, ay + f * dy, fallback)
        if s[1] > 0.5:
            if prev_known:
                jump = wp.max(jump, wp.abs(s[0] - prev))
            prev = s[0]
            prev_known = True
        else:
            prev_known = False
        if i == n:
            hb = wp.where(s[1] > 0.5, s[0], wp.nan)
    return wp.vec2(jump, hb)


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


step_sums = wp.types.vector(length=5, dtype=wp.float32)
"""The step critics' per-thread sums reduced together (speed, attitude, crash, unknown, control)."""


@wp.func
def track_end_height(heights: wp.array2d(dtype=wp.float32), meta: MapMeta, ax: float, ay: float, bx: float, by: float,
                     fallback: float) -> float:
    """The height :func:`track_step` returns for the segment a -> b (its last sample, NaN where unknown),
    computed the same way, so that a step can start its tracks without the previous step's lookups."""
    s = height_bilinear(heights, meta, ax + 1.0 * (bx - ax), ay + 1.0 * (by - ay), fallback)
    return wp.where(s[1] > 0.5, s[0], wp.nan)


PATH_BLOCK = 32
"""Threads of a block of :func:`path_critic_kernel` on CUDA (one warp)."""
PATH_LANES = 16
"""Threads per sample of :func:`path_critic_kernel` in the one-warp CUDA block (two samples a
warp): a step's window after the first (2 PATH_SEARCH + 1 = 9 segments) fits, and the pick is a
4-round butterfly, for half the warps of one sample a warp."""


def path_samples_per_block(device, block_dim: int = PATH_BLOCK) -> int:
    """Samples of one block of :func:`path_critic_kernel`: PATH_BLOCK / PATH_LANES in the one-warp
    CUDA block, else one (the CPU, where a block is one thread, and the other block sizes tests use)."""
    return PATH_BLOCK // PATH_LANES if wp.get_device(device).is_cuda and block_dim == PATH_BLOCK else 1


def launch_path_critic(cp, path, path_length, states, remaining, counted, critic_out, *, device,
                       block_dim: int = PATH_BLOCK) -> None:
    """:func:`path_critic_kernel` over the K samples of ``states`` (K, H, NX) at ``block_dim``
    threads a block (:func:`path_samples_per_block` samples a block)."""
    spb = path_samples_per_block(device, block_dim)
    k = states.shape[0]
    wp.launch_tiled(path_critic_kernel, dim=(k + spb - 1) // spb, inputs=[cp, spb, path, path_length, states],
                    outputs=[remaining, counted, critic_out], block_dim=block_dim, device=device)


@wp.kernel(module="unique", enable_backward=False)
def path_critic_kernel(
    # Params:
    cp: CriticParams,
    samples_per_block: int,
    # In:
    path: wp.array(dtype=wp.vec3),
    path_length: wp.array(dtype=wp.float32),
    states: wp.array3d(dtype=wp.float32),
    # Out:
    remaining_out: wp.array2d(dtype=wp.float32),
    counted_out: wp.array(dtype=wp.int32),
    critic_out: wp.array2d(dtype=wp.float32),
):
    """The path-following part of sample k's cost (launch: :func:`launch_path_critic`; the only
    part of the critics that is sequential over the horizon), each sample on block_dim /
    ``samples_per_block`` threads: each step's nearest path point is searched near the previous
    step's (the path is monotone), the window's segments shared out over the sample's threads and
    the nearest picked by one reduction (:func:`nearer`: the first minimum, as a search in segment
    order picks it; in the one-warp CUDA block register shuffles over PATH_LANES threads,
    :func:`warp_nearest`, else a tile reduction over a one-sample block), so the result does not
    depend on the block. In the one-warp block the step positions are loaded PATH_LANES steps at a
    time, one a thread, and handed round by :func:`warp_broadcast` (the search chain waits on no
    load of the states); both samples of a warp run the same steps, so every shuffle meets the
    whole warp, and a second sample past K computes on the last one and writes nothing.

    Writes the remaining path length at every step (``remaining_out`` (K, H) [m]), the number of steps
    that cost anything (``counted_out``: the goal is absorbing, so the steps after the first one within
    ``goal_radius`` of it are free), the path cost over those steps and the terminal progress cost
    (``critic_out[k, C_PATH]``, ``critic_out[k, C_PROGRESS]``). See :func:`step_critics_kernel`.
    Needs H >= 1 (``mppi.horizon``).
    """
    blk, lane = wp.tid()
    nb = wp.block_dim()
    lanes = nb // samples_per_block  # threads per sample
    g = lane // lanes
    sub = lane - g * lanes
    k = blk * samples_per_block + g
    kk = wp.min(k, states.shape[0] - 1)
    owner = sub == 0 and k == kk  # the thread that writes the sample's results
    horizon = states.shape[1]
    n_seg = path.shape[0] - 1
    total = path_length[0]
    c_path = float(0.0)
    seg = int(0)
    remaining = total
    counted = horizon
    one_warp = nb == 32 and on_cuda() and (lanes == 16 or lanes == 32)  # CUDA's launch: register shuffles
    for c0 in range(0, horizon, lanes):
        # one warp: the chunk's step positions loaded at once, one step a thread, and handed to the
        # sample's threads step by step (the search chain then waits on no global load of the states)
        own_x = float(0.0)
        own_y = float(0.0)
        if one_warp and c0 + sub < horizon:
            own_x = states[kk, c0 + sub, X]
            own_y = states[kk, c0 + sub, Y]
        for t in range(c0, wp.min(c0 + lanes, horizon)):
            first = int(0)
            last = n_seg
            if t > 0:
                first = wp.max(seg - PATH_SEARCH, 0)
                last = wp.min(seg + PATH_SEARCH + 1, n_seg)
            p = wp.vec2(0.0, 0.0)
            if one_warp:
                src = g * lanes + t - c0
                p = wp.vec2(warp_broadcast(own_x, src), warp_broadcast(own_y, src))
            else:
                p = wp.vec2(states[kk, t, X], states[kk, t, Y])
            best = wp.vec3(1.0e30, 0.0, float(first))  # no segment nearer: (1e30, 0, first)
            for i in range(first + sub, last, lanes):
                best = nearer(best, segment_candidate(path, i, p))
            near = best
            if one_warp:
                near = warp_nearest(best, lanes)
            elif nb > 1:  # any other block (tests; one sample a block): a tile reduction; every thread gets the pick
                near = wp.tile_extract(wp.tile_reduce(nearer, wp.tile(best, preserve_type=True)), 0)
            seg = int(near[2])
            remaining = total - near[1]
            if owner:
                remaining_out[k, t] = remaining
            if t < counted:
                c_path += cp.w_path * near[0]
                if remaining <= cp.goal_radius:
                    counted = t + 1
    if owner:
        counted_out[k] = counted
        critic_out[k, C_PATH] = c_path
        critic_out[k, C_PROGRESS] = cp.w_progress * remaining


CRITIC_BLOCK = 32
"""Threads per sample of :func:`step_critics_kernel` on CUDA (one warp; a horizon longer than the
block gives each thread a run of consecutive steps). The kernel is a module of its own, so this
block size does not compile the rest of this module a second time."""
CRITIC_MIN_BLOCKS = 16
"""Resident blocks per SM the step critics' launch bounds ask the compiler for: it then keeps to
128 registers a thread (sm_90; 207 unbounded, 8 one-warp blocks an SM, so K = 2000 samples ran
in two waves on a 132-SM H100) and spills 280 bytes to local memory. Measured on an H100
(fifteenth session, the kernel alone as a graph): 26.3 us against 32.1 unbounded; asking for 12
or 21 blocks gave 33.5 and 45.3 us."""


@wp.kernel(module="unique", enable_backward=False, launch_bounds=(CRITIC_BLOCK, CRITIC_MIN_BLOCKS))
def step_critics_kernel(
    # Params:
    cp: CriticParams,
    geom: VehicleGeom,
    # In:
    heights: wp.array2d(dtype=wp.float32),
    meta: wp.array(dtype=MapMeta),
    x0: wp.array(dtype=wp.float32),
    controls: wp.array3d(dtype=wp.float32),
    states: wp.array3d(dtype=wp.float32),
    remaining: wp.array2d(dtype=wp.float32),
    counted: wp.array(dtype=wp.int32),
    # Out:
    cost_out: wp.array(dtype=wp.float32),
    critic_out: wp.array2d(dtype=wp.float32),
):
    """The per-step critics of sample k and its total cost, one block per sample, its threads sharing
    the steps (launch: ``wp.launch_tiled(dim=K, block_dim=CRITIC_BLOCK)``, after
    :func:`path_critic_kernel`, whose columns of ``critic_out`` it adds in).

    Each thread takes a run of consecutive steps; a run that starts after step 0 starts its
    leading-wheel tracks from the heights the step before would have handed on (the same lookups,
    :func:`track_end_height`), so the result does not depend on the block size but for the order of
    the sums. A non-finite total becomes a large finite cost, so one bad rollout never poisons the
    weights.
    """
    k, lane = wp.tid()
    nb = wp.block_dim()
    m = meta[0]
    horizon = states.shape[1]
    fallback = x0[Z] - geom.ride_height
    hl = 0.5 * geom.wheelbase
    hw = 0.5 * geom.track
    run = step_run(horizon, lane, nb)
    t0 = run[0]
    t1 = wp.min(run[1], counted[k])
    c_speed = float(0.0)
    c_att = float(0.0)
    c_crash = float(0.0)
    c_unknown = float(0.0)
    c_control = float(0.0)
    if t0 < t1:
        # leading wheels' tracks (front wheels forward, rear wheels in reverse), from the pose before t0
        prev_x = x0[X]
        prev_y = x0[Y]
        prev_yaw = x0[YAW]
        h_left = float(wp.nan)
        h_right = float(wp.nan)
        if t0 > 0:
            # the heights at the end of step t0 - 1's tracks, which run from the pose before it
            bx = at3(states, k, t0 - 1, X)
            by = at3(states, k, t0 - 1, Y)
            byaw = at3(states, k, t0 - 1, YAW)
            if t0 > 1:
                prev_x = at3(states, k, t0 - 2, X)
                prev_y = at3(states, k, t0 - 2, Y)
                prev_yaw = at3(states, k, t0 - 2, YAW)
            lead = wp.where(at3(controls, k, t0 - 1, SPEED) >= 0.0, hl, -hl)
            c0 = wp.cos(prev_yaw)
            s0 = wp.sin(prev_yaw)
            c1 = wp.cos(byaw)
            s1 = wp.sin(byaw)
            h_left = track_end_height(heights, m, prev_x + c0 * lead - s0 * hw, prev_y + s0 * lead + c0 * hw,
                                      bx + c1 * lead - s1 * hw, by + s1 * lead + c1 * hw, fallback)
            h_right = track_end_height(heights, m, prev_x + c0 * lead + s0 * hw, prev_y + s0 * lead - c0 * hw,
                                       bx + c1 * lead + s1 * hw, by + s1 * lead - c1 * hw, fallback)
            prev_x = bx
            prev_y = by
            prev_yaw = byaw
        for t in range(t0, t1):
            px = at3(states, k, t, X)
            py = at3(states, k, t, Y)
            yaw = at3(states, k, t, YAW)
            # target speed tapers to zero near the goal
            vt = cp.target_speed * wp.clamp(remaining[k, t] / cp.slow_radius, 0.0, 1.0)
            dv = at3(states, k, t, VX) - vt
            c_speed += cp.w_speed * dv * dv
            roll = at3(states, k, t, ROLL)
            pitch = at3(states, k, t, PITCH)
            c_att += cp.w_attitude * (roll * roll + pitch * pitch)
            if wp.abs(roll) > cp.rollover_limit or wp.abs(pitch) > cp.rollover_limit:
                c_crash += cp.crash_cost
            fit = plane_fit(heights, m, geom, px, py, yaw, fallback)
            # a wheel off the plane of the other three by more than max_step (4 |twist|: one raised wheel's height)
            if 4.0 * wp.abs(fit[3]) > cp.max_step:
                c_crash += cp.crash_cost
            # a ledge along the leading wheels' tracks since the previous step
            lead = wp.where(at3(controls, k, t, SPEED) >= 0.0, hl, -hl)
            c0 = wp.cos(prev_yaw)
            s0 = wp.sin(prev_yaw)
            c1 = wp.cos(yaw)
            s1 = wp.sin(yaw)
            tl = track_step(heights, m, prev_x + c0 * lead - s0 * hw, prev_y + s0 * lead + c0 * hw, h_left,
                            px + c1 * lead - s1 * hw, py + s1 * lead + c1 * hw, fallback)
            tr = track_step(heights, m, prev_x + c0 * lead + s0 * hw, prev_y + s0 * lead - c0 * hw, h_right,
                            px + c1 * lead + s1 * hw, py + s1 * lead - c1 * hw, fallback)
            if wp.max(tl[0], tr[0]) > cp.max_step:
                c_crash += cp.crash_cost
            h_left = tl[1]
            h_right = tr[1]
            step_len = wp.sqrt((px - prev_x) * (px - prev_x) + (py - prev_y) * (py - prev_y))
            c_unknown += cp.w_unknown * (1.0 - fit[4]) * step_len
            prev_x = px
            prev_y = py
            prev_yaw = yaw
            # chassis strike: terrain under the centre or the front bumper above the chassis bottom
            a = -wp.tan(fit[2])
            b = wp.tan(fit[1]) / wp.cos(fit[2])
            plane_c = fit[0] - geom.ride_height * wp.sqrt(1.0 + a * a + b * b)
            hc = height_bilinear(heights, m, px, py, plane_c)
            hf = height_bilinear(heights, m, px + 0.5 * geom.length * c1, py + 0.5 * geom.length * s1, plane_c)
            if hc[0] - plane_c > geom.clearance or hf[0] - (plane_c + a * 0.5 * geom.length) > geom.clearance:
                c_crash += cp.crash_cost
            if t > 0:
                du = at3(controls, k, t, SPEED) - at3(controls, k, t - 1, SPEED)
                ds = at3(controls, k, t, STEER) - at3(controls, k, t - 1, STEER)
                c_control += cp.w_control * (du * du + ds * ds)
    sums = block_sums(step_sums(c_speed, c_att, c_crash, c_unknown, c_control))  # one reduction
    c_speed = sums[0]
    c_att = sums[1]
    c_crash = sums[2]
    c_unknown = sums[3]
    c_control = sums[4]
    if lane == 0:
        c_path = critic_out[k, C_PATH]
        c_progress = critic_out[k, C_PROGRESS]
        cost = c_path + c_speed + c_progress + c_att + c_crash + c_unknown + c_control
        if not wp.isfinite(cost):
            cost = 1.0e3 * cp.crash_cost + 1.0e9
        cost_out[k] = cost
        critic_out[k, C_SPEED] = c_speed
        critic_out[k, C_ATTITUDE] = c_att
        critic_out[k, C_CRASH] = c_crash
        critic_out[k, C_UNKNOWN] = c_unknown
        critic_out[k, C_CONTROL] = c_control


def launch_critics(cp, geom, heights, meta, x0, path, path_length, controls, states, remaining, counted, cost_out, critic_out,
                   *, device, block_dim: int = CRITIC_BLOCK) -> None:
    """Total cost of each sample (running costs over the horizon + terminal cost), per critic too.

    ``path`` holds a window of the global path (x, y, s), ``path_length[0]`` its total length [m];
    ``remaining`` (K, H) float32 and ``counted`` (K,) int32 are scratch. Two launches, each one
    block per sample: :func:`path_critic_kernel` (sequential over the horizon, each step's search
    shared by the block's threads), then :func:`step_critics_kernel` (the steps shared by its
    threads). ``block_dim`` is the step critics' block (tests vary it).
    """
    launch_path_critic(cp, path, path_length, states, remaining, counted, critic_out, device=device)
    wp.launch_tiled(step_critics_kernel, dim=states.shape[0],
                    inputs=[cp, geom, heights, meta, x0, controls, states, remaining, counted],
                    outputs=[cost_out, critic_out], block_dim=block_dim, device=device)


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
    n = controls.shape[0]
    v0 = float(0.0)
    s0 = float(0.0)
    v1 = float(0.0)
    s1 = float(0.0)
    for c in range(lane, n, nb * SAMPLE_UNROLL):
        w = strided_loads(weights, c, nb)
        a0 = unrolled()
        b0 = unrolled()
        a1 = unrolled()
        b1 = unrolled()
        for j in range(SAMPLE_UNROLL):  # every load first (SAMPLE_UNROLL)
            k = wp.min(c + j * nb, n - 1)
            a0[j] = controls[k, t0, SPEED]
            b0[j] = controls[k, t0, STEER]
            a1[j] = controls[k, t1, SPEED]
            b1[j] = controls[k, t1, STEER]
        for j in range(SAMPLE_UNROLL):
            if c + j * nb < n:
                v0 += w[j] * a0[j]
                s0 += w[j] * b0[j]
                v1 += w[j] * a1[j]
                s1 += w[j] * b1[j]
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
        n = controls.shape[0]
        acc = float(0.0)
        for c0 in range(lane, n, nb * SAMPLE_UNROLL):
            w = strided_loads(weights, c0, nb)
            v = unrolled()
            for j in range(SAMPLE_UNROLL):
                v[j] = critic[wp.min(c0 + j * nb, n - 1), c]
            for j in range(SAMPLE_UNROLL):
                if c0 + j * nb < n:
                    acc += w[j] * v[j]
        total = block_sum(acc)
        if lane == 0:
            critic_mean_out[c] = total
