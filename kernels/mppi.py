"""MPPI kernels (paper Sec. III-A, V-A2): noise sampling and critics.

One cycle, every step a kernel (captured as one CUDA graph per model on GPU):
``sample_controls -> model.rollout -> critics (path, then per step) -> softmax_weights ->
update_nominal`` (the last two in :mod:`ado_warp.kernels.weights`; the update also advances the
noise counter). The host reads back only the command.
"""

import warp as wp

from ado_warp.kernels.layout import (PITCH, ROLL, SPEED, STEER, VX, X, Y, YAW, Z, at3, block_barrier, on_cuda, step_run,
                                     vec3_at, warp_broadcast)
from ado_warp.kernels.terrain import MapMeta, VehicleGeom, height_bilinear, plane_fit_cs
from ado_warp.kernels.weights import block_sums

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


@wp.func
def path_critic_sample(cp: CriticParams, samples_per_block: int, path: wp.array(dtype=wp.vec3),
                       path_length: wp.array(dtype=wp.float32), states: wp.array3d(dtype=wp.float32), blk: int,
                       lane: int, nb: int, remaining_out: wp.array2d(dtype=wp.float32),
                       counted_out: wp.array(dtype=wp.int32), critic_out: wp.array2d(dtype=wp.float32)):
    """:func:`path_critic_kernel`'s work for thread ``lane`` of block ``blk`` of ``nb`` threads
    (also :func:`critics_kernel`'s first part)."""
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
    path_critic_sample(cp, samples_per_block, path, path_length, states, blk, lane, wp.block_dim(), remaining_out,
                       counted_out, critic_out)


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


@wp.func
def step_critics_sample(cp: CriticParams, geom: VehicleGeom, heights: wp.array2d(dtype=wp.float32),
                        meta: wp.array(dtype=MapMeta), x0: wp.array(dtype=wp.float32),
                        controls: wp.array3d(dtype=wp.float32), states: wp.array3d(dtype=wp.float32),
                        remaining: wp.array2d(dtype=wp.float32), counted: wp.array(dtype=wp.int32),
                        cost_out: wp.array(dtype=wp.float32), critic_out: wp.array2d(dtype=wp.float32), k: int,
                        lane: int, nb: int):
    """:func:`step_critics_kernel`'s work for thread ``lane`` of sample k's block of ``nb`` threads
    (also :func:`critics_kernel`'s second part)."""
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
        c0 = float(0.0)  # cos and sin of prev_yaw
        s0 = float(0.0)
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
            c0 = c1
            s0 = s1
        else:
            c0 = wp.cos(prev_yaw)
            s0 = wp.sin(prev_yaw)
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
            c1 = wp.cos(yaw)  # each heading's cosine and sine once: the plane fit, the tracks and the strike
            s1 = wp.sin(yaw)
            fit = plane_fit_cs(heights, m, geom, px, py, c1, s1, fallback)
            # a wheel off the plane of the other three by more than max_step (4 |twist|: one raised wheel's height)
            if 4.0 * wp.abs(fit[3]) > cp.max_step:
                c_crash += cp.crash_cost
            # a ledge along the leading wheels' tracks since the previous step
            lead = wp.where(at3(controls, k, t, SPEED) >= 0.0, hl, -hl)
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
            c0 = c1
            s0 = s1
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
    step_critics_sample(cp, geom, heights, meta, x0, controls, states, remaining, counted, cost_out, critic_out, k, lane,
                        wp.block_dim())


@wp.kernel(module="unique", enable_backward=False, launch_bounds=(CRITIC_BLOCK, CRITIC_MIN_BLOCKS))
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
    remaining: wp.array2d(dtype=wp.float32),
    counted: wp.array(dtype=wp.int32),
    cost_out: wp.array(dtype=wp.float32),
    critic_out: wp.array2d(dtype=wp.float32),
):
    """Both critics of sample k in one kernel, one block per sample (launch: ``wp.launch_tiled(dim=K,
    block_dim=CRITIC_BLOCK)``, or :func:`launch_critics` with ``fused=True``): the path critic's
    search over the block's threads (:func:`path_critic_sample`, one sample a block), a barrier,
    then the step critics (:func:`step_critics_sample`), which read the remaining lengths and the
    counted steps the first part wrote. The same outputs bit for bit as :func:`path_critic_kernel`
    then :func:`step_critics_kernel` (the path critic's picks do not depend on its threads a
    sample), in one graph node instead of two and without the second kernel's start."""
    k, lane = wp.tid()
    nb = wp.block_dim()
    sync = wp.tile_zeros(shape=1, dtype=wp.float32, storage="shared")
    path_critic_sample(cp, 1, path, path_length, states, k, lane, nb, remaining, counted, critic_out)
    block_barrier(sync)  # the remaining lengths and the counted steps, visible to the whole block
    step_critics_sample(cp, geom, heights, meta, x0, controls, states, remaining, counted, cost_out, critic_out, k, lane, nb)

def launch_critics(cp, geom, heights, meta, x0, path, path_length, controls, states, remaining, counted, cost_out, critic_out,
                   *, device, block_dim: int = CRITIC_BLOCK, fused: bool = False) -> None:
    """Total cost of each sample (running costs over the horizon + terminal cost), per critic too.

    ``path`` holds a window of the global path (x, y, s), ``path_length[0]`` its total length [m];
    ``remaining`` (K, H) float32 and ``counted`` (K,) int32 are scratch. Two launches, each one
    block per sample: :func:`path_critic_kernel` (sequential over the horizon, each step's search
    shared by the block's threads), then :func:`step_critics_kernel` (the steps shared by its
    threads); with ``fused``, both in one launch (:func:`critics_kernel`, the same outputs bit for
    bit). ``block_dim`` is the step critics' block (tests vary it), and with ``fused`` the path part's too.
    """
    if fused:
        wp.launch_tiled(critics_kernel, dim=states.shape[0], inputs=[cp, geom, heights, meta, x0, path, path_length, controls, states],
                        outputs=[remaining, counted, cost_out, critic_out], block_dim=block_dim, device=device)
        return
    launch_path_critic(cp, path, path_length, states, remaining, counted, critic_out, device=device)
    wp.launch_tiled(step_critics_kernel, dim=states.shape[0],
                    inputs=[cp, geom, heights, meta, x0, controls, states, remaining, counted],
                    outputs=[cost_out, critic_out], block_dim=block_dim, device=device)
