"""MPPI kernels and planner: weights, critics on hand-computed cases, convergence, reproducibility."""

import math

import numpy as np
import pytest
import warp as wp

from ado_warp.config import make_config
from ado_warp.kernels import mppi as mk
from ado_warp.kernels import weights as wk
from ado_warp.kernels.terrain import vehicle_geom
from ado_warp.models import M1
from ado_warp.planner import MPPIPlanner, resample_path
from ado_warp.planner import critic_params as planner_critic_params
from ado_warp.state import NX, PITCH, ROLL, VX, X, Y, Z
from ado_warp.terrain import TerrainMap


# block sizes of the reduction kernels under test: the planner's, one that leaves threads with
# fewer samples than others, and one thread (CPU blocks at full width: conftest.wide_cpu_blocks)
BLOCKS = [wk.REDUCE_BLOCK, 48, 1]


def softmax_weights(cost, temperature, device, block_dim=wk.REDUCE_BLOCK, *, band=None, bounds=None):
    """Run the weights kernel; a fixed ``temperature`` unless ``band`` = (ess_min, ess_max) samples.

    Returns (weights, stats = (min cost, normaliser, ESS, lambda)).
    """
    p = wk.WeightParams()
    lo, hi = bounds if bounds is not None else ((temperature, temperature) if band is None else (1e-3, 1e9))
    p.temperature_min, p.temperature_max = lo, hi
    p.ess_min, p.ess_max = band if band is not None else (0.0, 1e9)
    c = wp.array(np.asarray(cost, np.float32), device=device)
    lam = wp.array([temperature], dtype=wp.float32, device=device)
    w = wp.zeros(len(cost), dtype=wp.float32, device=device)
    stats = wp.zeros(4, dtype=wp.float32, device=device)
    wp.launch_tiled(wk.softmax_weights_kernel, dim=1, inputs=[p, c], outputs=[lam, w, stats], block_dim=block_dim, device=device)
    return w.numpy(), stats.numpy()


def softmax64(cost, lam):
    e = np.exp(-(np.asarray(cost, np.float64) - np.min(cost)) / lam)
    return e / e.sum()


@pytest.mark.parametrize("block_dim", BLOCKS)
@pytest.mark.parametrize("scale", [1.0, 1e3, 1e6])
def test_weights_sum_to_one_and_match_float64_softmax(device, rng, scale, block_dim, wide_cpu_blocks):
    cost = rng.uniform(0, 10, 500) * scale
    w, stats = softmax_weights(cost, 2.0 * scale, device, block_dim)
    ref = softmax64(cost, 2.0 * scale)
    assert np.all(np.isfinite(w))
    assert w.sum() == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(w, ref, rtol=1e-4, atol=1e-9)
    assert stats[2] == pytest.approx(1.0 / np.sum(ref**2), rel=1e-4)
    assert stats[3] == pytest.approx(2.0 * scale)


def test_weights_stable_for_huge_costs_and_tiny_temperature(device):
    """Costs of 1e6 with lambda = 1: exp(-1e6) underflows to 0, the best sample keeps weight 1."""
    cost = np.array([1e6, 1e6 + 5.0, 2e6, 1e6 + 1.0], np.float32)
    w, stats = softmax_weights(cost, 1.0, device)
    assert np.all(np.isfinite(w))
    # float32 resolution at 1e6 is 0.0625, so the offsets 1 and 5 survive:
    # weights proportional to (1, e^-5, 0, e^-1)
    ref = np.array([1.0, math.exp(-5), 0.0, math.exp(-1)])
    np.testing.assert_allclose(w, ref / ref.sum(), rtol=1e-5, atol=1e-12)
    assert stats[0] == pytest.approx(1e6)


@pytest.mark.parametrize("block_dim", BLOCKS)
def test_adaptive_temperature_puts_ess_in_band_and_is_scale_free(device, rng, block_dim, wide_cpu_blocks):
    """Costs spread over tens (as on a course) with lambda starting at 1: the ESS of a fixed lambda
    = 1 is below the band; the adapted lambda brings it to the band's centre, and scaling every
    cost by 1000 scales lambda by 1000 and leaves the weights unchanged."""
    K = 2000
    cost = rng.gamma(2.0, 15.0, K)
    band = (0.025 * K, 0.10 * K)  # 50 .. 200
    assert 1.0 / np.sum(softmax64(cost, 1.0) ** 2) < band[0]  # the collapse a fixed lambda = 1 gives
    w, stats = softmax_weights(cost, 1.0, device, block_dim, band=band)
    ess = 1.0 / np.sum(w.astype(np.float64) ** 2)
    assert band[0] <= ess <= band[1]
    assert ess == pytest.approx(math.sqrt(band[0] * band[1]), rel=0.02)  # bisection to the centre, 100
    np.testing.assert_allclose(w, softmax64(cost, stats[3]), rtol=1e-3, atol=1e-8)
    w2, stats2 = softmax_weights(cost * 1e3, 1.0, device, block_dim, band=band)
    assert stats2[3] == pytest.approx(1e3 * stats[3], rel=1e-3)
    np.testing.assert_allclose(w2, w, rtol=2e-3, atol=1e-7)


@wp.kernel(module="unique", enable_backward=False)
def _sequential_bisection_kernel(params: wk.WeightParams, cost: wp.array(dtype=wp.float32), lam_out: wp.array(dtype=wp.float32)):
    """Reference: the plain bisection (one pass over the samples and one reduction per step) on
    log(lambda) the weights kernel re-solves with, from the same block sums."""
    _block, lane = wp.tid()
    nb = wp.block_dim()
    m = float(1.0e30)
    for i in range(lane, cost.shape[0], nb):
        m = wp.min(m, cost[i])
    cmin = wk.block_min(m)
    target = wp.log(wp.sqrt(params.ess_min * params.ess_max))
    lo = wp.log(params.temperature_min)
    hi = wp.log(params.temperature_max)
    for _step in range(24):
        mid = 0.5 * (lo + hi)
        sm = wk.weight_sums(cost, lane, nb, cmin, wp.exp(mid))
        if wp.log(sm[0] * sm[0] / sm[1]) < target:
            lo = mid
        else:
            hi = mid
    if lane == 0:
        lam_out[0] = wp.exp(0.5 * (lo + hi))


@wp.kernel(module="unique", enable_backward=False)
def _block_sums_kernel(x: wp.array2d(dtype=wp.float32), vec_out: wp.array(dtype=wp.float32), each_out: wp.array(dtype=wp.float32)):
    _block, lane = wp.tid()
    nb = wp.block_dim()
    acc = mk.step_sums()
    for i in range(lane, x.shape[0], nb):  # each thread's partial sums, as the kernels make them
        for c in range(5):
            acc[c] = acc[c] + x[i, c]
    v = wk.block_sums(acc)
    e = mk.step_sums(wk.block_sum(acc[0]), wk.block_sum(acc[1]), wk.block_sum(acc[2]), wk.block_sum(acc[3]),
                     wk.block_sum(acc[4]))
    if lane == 0:
        for c in range(5):
            vec_out[c] = v[c]
            each_out[c] = e[c]


@pytest.mark.parametrize("block_dim", BLOCKS + [mk.CRITIC_BLOCK, 7])
def test_one_vector_reduction_sums_each_component_as_the_scalar_one(device, rng, block_dim, wide_cpu_blocks):
    """The cycle's kernels reduce several sums at once (``block_sums`` of a vector); each component
    must come out bit for bit as its own ``block_sum`` gives it, or merging reductions would change
    the commands. Values over 12 orders of magnitude, so the order of the additions shows."""
    x = (rng.normal(size=(1000, 5)) * 10.0 ** rng.uniform(-6, 6, (1000, 5))).astype(np.float32)
    got = [wp.zeros(5, dtype=wp.float32, device=device) for _ in range(2)]
    wp.launch_tiled(_block_sums_kernel, dim=1, inputs=[wp.array(x, device=device)], outputs=got, block_dim=block_dim,
                    device=device)
    vec, each = (g.numpy() for g in got)
    np.testing.assert_array_equal(vec, each)
    assert not np.array_equal(each, x.sum(0, dtype=np.float32)) or block_dim == 1  # the order matters at these scales


@pytest.mark.parametrize("block_dim", BLOCKS)
def test_re_solved_temperature_is_the_sequential_bisections_bit_for_bit(device, rng, block_dim, wide_cpu_blocks):
    """The weights kernel decides three bisection steps per pass (the tree of midpoints below the
    interval); it must land on the very lambda of one step per pass, or the closed loop changes."""
    assert wk.BISECT_STEPS == 24
    lams = []
    for trial in range(6):
        K = int(rng.integers(300, 3000))
        cost = rng.gamma(0.5 + trial, 5.0, K) * 10.0 ** rng.uniform(0, 3)
        cost[rng.integers(0, K, K // 10)] += 1e4  # a crashing tenth
        band = (float(rng.uniform(5, 60)), 0.0)
        band = (band[0], band[0] * float(rng.uniform(1.5, 6)))
        if trial == 5:
            band = (1.5 * K, 3.0 * K)  # out of reach: lambda runs up to its bound
        # from the lower bound (ESS about 1, below every band): the kernel re-solves
        _, stats = softmax_weights(cost, 1e-9, device, block_dim, band=band, bounds=(1e-4, 1e6))
        p = wk.WeightParams()
        p.temperature_min, p.temperature_max, p.ess_min, p.ess_max = 1e-4, 1e6, band[0], band[1]
        lam = wp.zeros(1, dtype=wp.float32, device=device)
        c = wp.array(cost.astype(np.float32), device=device)
        wp.launch_tiled(_sequential_bisection_kernel, dim=1, inputs=[p, c], outputs=[lam], block_dim=block_dim, device=device)
        assert stats[3] == lam.numpy()[0], (trial, K, band)
        lams.append(float(stats[3]))
    # the random bands were re-solved inside the bounds, the last one up to its bound
    assert all(1e-3 < v < 1e5 for v in lams[:5]) and lams[5] > 0.999e6, lams


def test_adaptive_temperature_is_kept_while_in_band(device, rng):
    """A previous lambda whose ESS lies in the band is used as it is (no re-solve)."""
    K = 1000
    cost = rng.uniform(0, 50, K)
    ess_at = lambda lam: 1.0 / np.sum(softmax64(cost, lam) ** 2)  # noqa: E731
    lam = 3.0
    band = (0.5 * ess_at(lam), 2.0 * ess_at(lam))
    _, stats = softmax_weights(cost, lam, device, band=band)
    assert stats[3] == pytest.approx(lam)


def test_adaptive_temperature_keeps_crashing_samples_out(device):
    """Three samples without a crash and 997 with one (cost + 1e4): the band is out of reach below
    temperature_max = 1e4 / 10, so lambda stops at the bound and a crashing sample's weight stays
    below exp(-1e4 / 1e3) = e^-10 of the best one."""
    cost = np.full(1000, 1e4 + 5.0)
    cost[:3] = [1.0, 2.0, 3.0]
    w, stats = softmax_weights(cost, 1.0, device, band=(25.0, 100.0), bounds=(1e-3, 1e3))
    assert stats[3] == pytest.approx(1e3, rel=1e-3)
    assert w[3:].max() / w[0] < math.exp(-10)


@pytest.mark.parametrize("block_dim", BLOCKS)
@pytest.mark.parametrize(("K", "H", "shift"), [(500, 30, 0.1333), (7, 4, 0.0), (300, 1, 0.5)])
def test_update_nominal_matches_float64_weighted_average(device, rng, K, H, shift, block_dim, wide_cpu_blocks):
    w = rng.uniform(0, 1, K)
    w /= w.sum()
    controls = rng.normal(size=(K, H, 2))
    critic = rng.uniform(0, 100, (K, mk.N_CRITICS))
    nominal = wp.zeros((H, 2), dtype=wp.float32, device=device)
    command = wp.zeros(2, dtype=wp.float32, device=device)
    critic_mean = wp.zeros(mk.N_CRITICS, dtype=wp.float32, device=device)
    f32 = lambda a: wp.array(a.astype(np.float32), device=device)  # noqa: E731
    seed = wp.array([41], dtype=wp.int32, device=device)
    wp.launch_tiled(wk.update_nominal_kernel, dim=H + mk.N_CRITICS, inputs=[shift, f32(w), f32(controls), f32(critic)],
                    outputs=[nominal, command, critic_mean, seed], block_dim=block_dim, device=device)
    assert seed.numpy()[0] == 42  # the noise counter advances once per cycle, whatever the block size
    u = np.einsum("k,khc->hc", w, controls)
    np.testing.assert_allclose(nominal.numpy(), shifted(u, shift), atol=1e-5)
    np.testing.assert_allclose(command.numpy(), u[0], atol=1e-5)
    np.testing.assert_allclose(critic_mean.numpy(), w @ critic, rtol=1e-5)


def shifted(u, shift):
    """float64 reference: u interpolated at t + shift for t = 0..H-1, held at the last step."""
    H = len(u)
    pos = np.minimum(np.arange(H) + shift, H - 1)
    i0 = np.floor(pos).astype(int)
    i1 = np.minimum(i0 + 1, H - 1)
    f = (pos - i0)[:, None]
    return (1 - f) * u[i0] + f * u[i1]


@pytest.mark.parametrize("shift", [1.0, 4.0 / 3.0, 2.5, 40.0])
def test_warm_start_shift_above_one_step_stays_within_bounds(device, rng, shift):
    """rate_hz * dt < 1 (e.g. 5 Hz with 0.15 s steps: shift 1.333): the warm start interpolates
    between the two model steps around t + shift and holds the last one; it never extrapolates, so
    a nominal built from controls within the bounds stays within them."""
    K, H = 64, 30
    w = np.full(K, 1.0 / K)
    controls = rng.uniform(-1.0, 2.0, (K, H, 2))
    nominal = wp.zeros((H, 2), dtype=wp.float32, device=device)
    command = wp.zeros(2, dtype=wp.float32, device=device)
    critic_mean = wp.zeros(mk.N_CRITICS, dtype=wp.float32, device=device)
    f32 = lambda a: wp.array(a.astype(np.float32), device=device)  # noqa: E731
    wp.launch_tiled(wk.update_nominal_kernel, dim=H + mk.N_CRITICS, inputs=[shift, f32(w), f32(controls), f32(np.zeros((K, mk.N_CRITICS)))],
                    outputs=[nominal, command, critic_mean, wp.zeros(1, dtype=wp.int32, device=device)],
                    block_dim=wk.REDUCE_BLOCK, device=device)
    u = controls.mean(0)
    np.testing.assert_allclose(nominal.numpy(), shifted(u, shift), atol=1e-5)
    np.testing.assert_allclose(command.numpy(), u[0], atol=1e-5)
    assert nominal.numpy().min() >= u.min() - 1e-6 and nominal.numpy().max() <= u.max() + 1e-6


def critic_params(**over):
    if "crash_cost" in over:  # the temperature bound follows the crash cost (config check)
        over.setdefault("temperature_max", over["crash_cost"] / 10)
        over.setdefault("temperature", over["temperature_max"])
    cfg = make_config(mppi={"slow_radius": 1.0, **over})
    return cfg, planner_critic_params(cfg.mppi)


def run_critics(cfg, cp, states, controls, heights, device, path=((0, 0), (10, 0)), block_dim=mk.CRITIC_BLOCK, fused=False):
    K, H, _ = states.shape
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), device=device)
    terrain.set_heights(heights(terrain))
    p = resample_path(path)[:48]
    x0 = np.zeros(NX, np.float32)
    x0[Z] = cfg.vehicle.ride_height
    cost = wp.zeros(K, dtype=wp.float32, device=device)
    critic = wp.zeros((K, mk.N_CRITICS), dtype=wp.float32, device=device)
    mk.launch_critics(cp, vehicle_geom(cfg.vehicle), terrain.heights, terrain.meta, wp.array(x0, device=device),
                      wp.array(p.astype(np.float32), dtype=wp.vec3, device=device),
                      wp.array([resample_path(path)[-1, 2]], dtype=wp.float32, device=device),
                      wp.array(controls.astype(np.float32), device=device), wp.array(states.astype(np.float32), device=device),
                      wp.zeros((K, H), dtype=wp.float32, device=device), wp.zeros(K, dtype=wp.int32, device=device),
                      cost, critic, device=device, block_dim=block_dim, fused=fused)
    return cost.numpy(), critic.numpy()


def flat(terrain):
    return np.zeros((terrain.n, terrain.n), np.float32)


def test_critics_hand_computed(device):
    """Two steps along y = 0.5 at 1 m/s on flat ground, path along the x axis of length 10 m.

    path: w_path * 0.5^2 per step = 4 * 0.25 * 2 = 2.0
    speed: target 1.2 (far from the goal), w_speed * (1 - 1.2)^2 * 2 = 0.5 * 0.04 * 2 = 0.04
    progress: w_progress * (10 - 0.3) = 6 * 9.7 = 58.2 (terminal x = 0.3)
    attitude: roll 0.1, pitch -0.2 at step 1: 8 * (0.01 + 0.04) = 0.4
    control: (0.2^2 + 0.1^2) * 0.05 = 0.0025
    """
    cfg, cp = critic_params(w_unknown=0.0)
    states = np.zeros((1, 2, NX))
    states[0, :, X] = [0.15, 0.3]
    states[0, :, Y] = 0.5
    states[0, :, VX] = 1.0
    states[0, 1, ROLL], states[0, 1, PITCH] = 0.1, -0.2
    controls = np.array([[[1.0, 0.0], [1.2, 0.1]]])
    cost, critic = run_critics(cfg, cp, states, controls, flat, device)
    expect = dict(path=2.0, speed=0.04, progress=58.2, attitude=0.4, crash=0.0, unknown=0.0, control=0.0025)
    for i, name in enumerate(mk.CRITIC_NAMES):
        assert critic[0, i] == pytest.approx(expect[name], rel=1e-5, abs=1e-6), name
    assert cost[0] == pytest.approx(sum(expect.values()), rel=1e-5)


@wp.kernel(module="unique", enable_backward=False)
def _sequential_path_critic_kernel(cp: mk.CriticParams, path: wp.array(dtype=wp.vec3), path_length: wp.array(dtype=wp.float32),
                                   states: wp.array3d(dtype=wp.float32), remaining_out: wp.array2d(dtype=wp.float32),
                                   counted_out: wp.array(dtype=wp.int32), critic_out: wp.array2d(dtype=wp.float32)):
    """Reference: the path critic as one thread per sample searching each step's window in segment
    order and keeping the first strictly nearer segment."""
    k = wp.tid()
    horizon = states.shape[1]
    n_seg = path.shape[0] - 1
    total = path_length[0]
    c_path = float(0.0)
    seg = int(0)
    remaining = total
    counted = horizon
    for t in range(horizon):
        first = int(0)
        last = n_seg
        if t > 0:
            first = wp.max(seg - mk.PATH_SEARCH, 0)
            last = wp.min(seg + mk.PATH_SEARCH + 1, n_seg)
        p = wp.vec2(states[k, t, X], states[k, t, Y])
        best_d2 = float(1.0e30)
        best_s = float(0.0)
        best_i = int(first)
        for i in range(first, last):
            c = mk.segment_candidate(path, i, p)
            if c[0] < best_d2:
                best_d2 = c[0]
                best_s = c[1]
                best_i = i
        seg = best_i
        remaining = total - best_s
        remaining_out[k, t] = remaining
        if t < counted:
            c_path += cp.w_path * best_d2
            if remaining <= cp.goal_radius:
                counted = t + 1
    counted_out[k] = counted
    critic_out[k, mk.C_PATH] = c_path
    critic_out[k, mk.C_PROGRESS] = cp.w_progress * remaining


@pytest.mark.parametrize("block_dim", [mk.PATH_BLOCK, 5, 1])
def test_path_critic_is_the_sequential_searchs_bit_for_bit(device, rng, block_dim, wide_cpu_blocks):
    """The path critic shares each step's search out over a block and reduces: at any block width
    it picks the segment a search in segment order picks, ties included (a point nearest to a path
    vertex is as near to both segments that meet there, and the lower one must win, or the next
    step's window moves), so remaining length, counted steps and costs are bit for bit those of
    one thread per sample. Random bent paths; rollouts that wander, reach the goal, stop exactly
    at vertices, and one with NaN states."""
    cfg, cp = critic_params()
    reached = []
    for trial in range(6):  # the last two: paths of 2 to 6 points and horizons of 1 to 6 steps
        pts = np.cumsum(rng.uniform(-1.0, 1.0, (6, 2)) + [1.5, 0.0], axis=0)
        short = trial >= 4
        path = resample_path(np.vstack([[0.0, 0.0], pts]))[: rng.integers(2, 7) if short else rng.integers(10, 30)]
        K, H = 67, int(rng.integers(1, 7) if short else rng.integers(20, 45))
        # states: random walks along the path's points plus noise; some steps exactly on vertices
        idx = np.clip(np.cumsum(rng.integers(-1, 6, (K, H)), axis=1), 0, len(path) - 1)  # jumps up to the window
        states = np.zeros((K, H, NX))
        states[..., X] = path[idx, 0] + rng.normal(0, 0.05, (K, H)) * (rng.random((K, H)) < 0.7)
        states[..., Y] = path[idx, 1] + rng.normal(0, 0.05, (K, H)) * (rng.random((K, H)) < 0.7)
        states[3, H // 2:, X] = np.nan
        f32 = lambda a, **kw: wp.array(np.asarray(a, np.float32), device=device, **kw)  # noqa: E731
        args = [cp, f32(path, dtype=wp.vec3), f32([path[-1, 2] + trial * 0.1]), f32(states)]
        outs = []
        for seq in (True, False):
            o = [wp.zeros((K, H), dtype=wp.float32, device=device), wp.zeros(K, dtype=wp.int32, device=device),
                 wp.zeros((K, mk.N_CRITICS), dtype=wp.float32, device=device)]
            if seq:
                wp.launch(_sequential_path_critic_kernel, dim=K, inputs=args, outputs=o, device=device)
            else:
                mk.launch_path_critic(*args, *o, block_dim=block_dim, device=device)
            outs.append([a.numpy() for a in o])
        for want, got in zip(*outs):
            np.testing.assert_array_equal(got, want)
        # NaN states: no segment is nearer than the search's start, the remaining length is the whole path's
        np.testing.assert_array_equal(outs[0][0][3, H // 2:], np.float32(path[-1, 2] + trial * 0.1))
        reached.append((outs[0][1] < H).any())
    assert any(reached)  # some samples reached the goal (the absorbing end) too


def test_critics_hard_limits_and_unknown(device):
    """Rollover past the limit, a rock under the front bumper, a rock under the chassis, unknown cells."""
    cfg, cp = critic_params(crash_cost=1000.0)
    K = 4
    states = np.zeros((K, 1, NX))
    states[:, 0, X] = 1.0
    states[0, 0, ROLL] = 0.7  # > rollover_limit 0.6
    states[2, 0, X] = 2.0  # chassis over the rock at x = 2 (between the wheels)
    states[3, 0, X] = -1.5  # over unknown cells (left half of the map)

    def terrain(t):
        h = np.zeros((t.n, t.n), np.float32)
        xs = t.origin[0] + np.arange(t.n) * t.resolution
        X_, Y_ = np.meshgrid(xs, xs)
        # rocks of 0.3 m > clearance 0.07 m, narrower than the track (wheels at y = +-0.125 stay flat)
        h[(np.abs(X_ - 0.75) < 0.06) & (np.abs(Y_) < 0.06)] = 0.3  # under sample 1's front bumper (x = 0.5 + 0.25)
        h[(np.abs(X_ - 2.0) < 0.06) & (np.abs(Y_) < 0.06)] = 0.3  # under sample 2's centre
        h[X_ < -1.0] = np.nan
        return h

    states[1, 0, X] = 0.5
    controls = np.zeros((K, 1, 2))
    _, critic = run_critics(cfg, cp, states, controls, terrain, device)
    crash = critic[:, mk.CRITIC_NAMES.index("crash")]
    assert crash[0] == 1000.0  # rollover only (flat there)
    assert crash[1] == 1000.0
    assert crash[2] == 1000.0
    assert crash[3] == 0.0
    unknown = critic[:, mk.CRITIC_NAMES.index("unknown")]
    assert unknown[3] == pytest.approx(cfg.mppi.w_unknown * 1.5)  # all four contacts unknown, 1.5 m from the start
    assert unknown[0] == 0.0


def test_critics_single_raised_wheel_is_a_step(device):
    """A rock under the front-left contact only: the wheel stands dh off the plane of the other three,
    which is 4 |twist| (twist = dh / 4 at every contact). 0.2 m > max_step 0.08 m is untraversable;
    0.06 m is not. (The old critic compared the twist itself, dh / 4 = 0.05 m, and let 0.2 m pass.)"""
    for dh, crashed in ((0.2, True), (0.06, False)):
        cfg, cp = critic_params(crash_cost=1.0, w_unknown=0.0)
        states = np.zeros((1, 1, NX))

        def terrain(t, dh=dh):
            h = np.zeros((t.n, t.n), np.float32)
            xs = t.origin[0] + np.arange(t.n) * t.resolution
            X_, Y_ = np.meshgrid(xs, xs)
            h[(np.abs(X_ - 0.16) < 0.06) & (np.abs(Y_ - 0.125) < 0.06)] = dh
            return h

        _, critic = run_critics(cfg, cp, states, np.zeros((1, 1, 2)), terrain, device)
        assert (critic[0, mk.CRITIC_NAMES.index("crash")] > 0) == crashed, dh


def ledge_or_ramp(t, *, ledge=None, slope_deg=None):
    h = np.zeros((t.n, t.n), np.float32)
    xs = t.origin[0] + np.arange(t.n) * t.resolution
    X_, _ = np.meshgrid(xs, xs)
    if ledge is not None:
        h[X_ >= 0.25] = ledge
    if slope_deg is not None:
        h[:] = (np.maximum(X_, 0.0) * math.tan(math.radians(slope_deg))).astype(np.float32)
    return h


@pytest.mark.parametrize(("kind", "value", "crashed"), [("ledge", 0.10, True), ("ledge", 0.05, False), ("ramp", 20.0, False),
                                                        ("ramp", 30.0, False)])
def test_critics_ledge_under_both_front_wheels(device, kind, value, crashed):
    """The car drives 0.18 m forward (x 0 -> 0.18) while its front wheels (0.16 m ahead of the body)
    cross a ledge at x = 0.25 m. Both front contacts rise together, so the plane fit's twist is 0 (the
    old critic saw nothing); the jump along the front wheels' tracks is the ledge height: 0.10 m >
    0.08 m is untraversable, 0.05 m is not. A uniform ramp of 20 or 30 deg is no step: between track
    samples 0.1 m apart it rises 0.1 tan(30 deg) = 0.058 m < 0.08 m, and its twist is 0."""
    cfg, cp = critic_params(crash_cost=1.0, w_unknown=0.0, w_attitude=0.0)
    states = np.zeros((1, 1, NX))
    states[0, 0, X] = 0.18
    states[0, 0, VX] = 1.2
    controls = np.array([[[1.2, 0.0]]])
    fn = (lambda t: ledge_or_ramp(t, ledge=value)) if kind == "ledge" else (lambda t: ledge_or_ramp(t, slope_deg=value))
    _, critic = run_critics(cfg, cp, states, controls, fn, device)
    assert (critic[0, mk.CRITIC_NAMES.index("crash")] > 0) == crashed



@pytest.mark.parametrize("block_dim", [mk.CRITIC_BLOCK, 7])
def test_critics_do_not_depend_on_how_the_block_shares_the_steps(device, rng, block_dim, wide_cpu_blocks):
    """The per-step critics split the horizon into runs of steps, one per thread of a sample's block;
    a run after step 0 restarts the leading-wheel tracks from the heights the step before hands on.
    Against one thread per sample (the horizon in order), on M1 rollouts of noisy forward and reverse
    controls over rocks, ledges and unknown cells, some reaching the goal: every critic agrees up to
    the order of the sums (block 7: runs of 5 steps; block 32: one step each, threads left over).
    Both critics in one kernel (``fused``) give the two kernels' costs bit for bit."""
    cfg, cp = critic_params(crash_cost=50.0, goal_radius=0.3)
    K, H = 64, 30
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), device=device)
    xs = terrain.origin[0] + np.arange(terrain.n) * terrain.resolution
    X_, Y_ = np.meshgrid(xs, xs)
    h = 0.04 * np.sin(3.0 * X_) * np.cos(2.0 * Y_) + np.where(X_ > 1.0, 0.09, 0.0)  # a ledge at x = 1 m
    h = h + rng.uniform(0.0, 0.05, h.shape) * (rng.uniform(size=h.shape) < 0.1)  # scattered rocks
    h[(np.abs(X_ - 1.6) < 0.3) & (Y_ > 0.0)] = np.nan  # unknown ground
    terrain.set_heights(h.astype(np.float32))
    controls = np.stack([rng.uniform(-0.6, 2.0, (K, H)), rng.uniform(-0.4, 0.4, (K, H))], axis=-1).astype(np.float32)
    controls[: K // 4, :, 0] = np.where(np.arange(H) % 7 < 4, 1.5, -0.8)  # reversals: the leading wheels change
    x0 = np.zeros(NX, np.float32)
    x0[Z] = cfg.vehicle.ride_height
    out = wp.zeros((K, H, NX), dtype=wp.float32, device=device)
    M1(cfg.vehicle, dt=cfg.mppi.dt, device=device).rollout(wp.array(x0, device=device), wp.array(controls, device=device),
                                                           terrain, out)
    states = out.numpy()
    path = ((0.0, 0.0), (2.0, 0.0))  # 2 m: the fast samples arrive
    ref_cost, ref = run_critics(cfg, cp, states, controls, lambda t: h.astype(np.float32), device, path=path, block_dim=1)
    cost, got = run_critics(cfg, cp, states, controls, lambda t: h.astype(np.float32), device, path=path, block_dim=block_dim)
    crash = mk.CRITIC_NAMES.index("crash")
    assert 0 < np.count_nonzero(ref[:, crash]) < K  # some samples hit the ledge or the rocks, some do not
    assert np.count_nonzero(ref[:, mk.CRITIC_NAMES.index("unknown")]) > 0
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(cost, ref_cost, rtol=1e-5)
    fused_cost, fused = run_critics(cfg, cp, states, controls, lambda t: h.astype(np.float32), device, path=path,
                                    block_dim=block_dim, fused=True)
    np.testing.assert_array_equal(fused, got)
    np.testing.assert_array_equal(fused_cost, cost)


def make_planner(device, samples=256, seed=0, **mppi):
    cfg = make_config(mppi=dict(samples=samples, seed=seed, **mppi))
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), device=device)
    terrain.fill_from(lambda X_, Y_: 0.0 * X_)
    planner = MPPIPlanner(cfg, M1(cfg.vehicle, dt=cfg.mppi.dt, device=device), terrain)
    planner.set_path([[0.0, 0.0], [6.0, 0.0]])
    return cfg, planner


def nominal_cost(planner):
    return float(planner.cost.numpy()[0])


def test_mppi_lowers_cost_over_iterations(device):
    """From standstill with a path 6 m ahead, repeated cycles from the same state lower the
    nominal's cost (sample 0 is the warm-started nominal) and speed it up toward the target."""
    cfg, planner = make_planner(device)
    x0 = np.zeros(NX)
    x0[Z] = cfg.vehicle.ride_height
    costs = []
    for _ in range(15):
        planner.step(x0)
        costs.append(nominal_cost(planner))
    assert costs[-1] < 0.7 * costs[0]
    assert all(np.isfinite(costs))
    assert planner.nominal_controls()[:, 0].mean() > 0.5  # it drives forward


def test_mppi_reproducible_under_fixed_seed(device):
    x0 = np.zeros(NX)
    runs = []
    for _ in range(2):
        _, planner = make_planner(device, seed=7)
        cmds = [planner.step(x0).command for _ in range(3)]
        runs.append(np.array(cmds))
    np.testing.assert_array_equal(runs[0], runs[1])
    _, other = make_planner(device, seed=8)
    assert not np.array_equal(np.array([other.step(x0).command for _ in range(3)]), runs[0])


def test_planner_turns_toward_an_offset_path(device):
    """Path along y = 1: the command steers left (positive) from the origin heading +x."""
    cfg, planner = make_planner(device)
    planner.set_path([[0.0, 1.0], [6.0, 1.0]])
    x0 = np.zeros(NX)
    x0[VX] = 1.0
    for _ in range(10):
        cmd = planner.step(x0).command
    assert cmd[1] > 0.05


@pytest.mark.parametrize("field,value", [("x", np.nan), ("yaw", np.inf), ("vx", -np.inf)])
def test_planner_rejects_non_finite_state(device, field, value):
    _, planner = make_planner(device, samples=8)
    x0 = np.zeros(NX)
    x0[("x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "wz").index(field)] = value
    with pytest.raises(ValueError, match=f"state.{field} = .* is not finite"):
        planner.step(x0)


def test_planner_never_returns_nan_on_unknown_map(device):
    """An all-unknown map falls back to the current ground height: the command stays finite."""
    cfg = make_config(mppi=dict(samples=32))
    terrain = TerrainMap(cfg.map, cfg.vehicle, device=device)
    planner = MPPIPlanner(cfg, M1(cfg.vehicle, dt=cfg.mppi.dt, device=device), terrain)
    planner.set_path([[0.0, 0.0], [3.0, 0.0]])
    cmd = planner.step(np.zeros(NX)).command
    assert np.all(np.isfinite(cmd))
    with pytest.raises(ValueError, match="terrain map is empty"):
        terrain.check_usable()


def test_path_window_is_the_nearest_points_window_padded_with_the_goal(rng):
    """Each cycle's path window (the staged input after the state) against a float64 reference:
    the nearest of the PATH_WINDOW points from the last window's start (never backwards, the
    first of equal distances), its PATH_WINDOW points, the last point repeated past the path's end,
    as float32; the start carries over from cycle to cycle. Positions exactly on points (ties
    between neighbours do not arise there, the distance is 0) and off the path, to past its end."""
    from ado_warp.planner import PATH_WINDOW

    cfg = make_config(mppi=dict(samples=2))
    terrain = TerrainMap(cfg.map, cfg.vehicle, device="cpu")
    planner = MPPIPlanner(cfg, M1(cfg.vehicle, dt=cfg.mppi.dt, device="cpu"), terrain, use_graph=False)
    for trial in range(3):
        route = np.cumsum(rng.uniform(-1.0, 1.0, (8, 2)) + [2.0, 0.5], axis=0)
        planner.set_path(route)
        path = resample_path(route)
        start = 0
        for c in range(60):
            j = min(int(c * rng.uniform(0.5, 3.0)), len(path) - 1)
            xy = path[j, :2] + (0.0 if c % 3 == 0 else rng.normal(0.0, 0.3, 2))
            if c == 59:
                xy = path[-1, :2] + [5.0, 5.0]  # far past the end
            near = path[start : start + PATH_WINDOW, :2]
            start += int(np.argmin(np.sum((near - xy) ** 2, axis=1)))
            want = path[start : start + PATH_WINDOW]
            want = np.vstack([want, np.repeat(path[-1:], PATH_WINDOW - len(want), axis=0)]).astype(np.float32)
            x = np.zeros(NX)
            x[X], x[Y] = xy
            planner._path_in(x)
            np.testing.assert_array_equal(planner._input_np[NX:].reshape(PATH_WINDOW, 3), want)
            assert planner._path_index == start
        assert start > len(path) - PATH_WINDOW  # the window ran into the padding


def test_resample_path_errors():
    with pytest.raises(ValueError, match="path must be"):
        resample_path([[0, 0]])
    with pytest.raises(ValueError, match="zero length"):
        resample_path([[1, 1], [1, 1]])
    p = resample_path([[0, 0], [1, 0]], spacing=0.25)
    np.testing.assert_allclose(p[:, 0], [0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(p[:, 2], p[:, 0])


def test_model_dt_mismatch_is_rejected(device):
    cfg = make_config(mppi=dict(samples=8))
    terrain = TerrainMap(cfg.map, cfg.vehicle, device=device)
    with pytest.raises(ValueError, match="dt = 0.1 s but mppi.dt = 0.15 s"):
        MPPIPlanner(cfg, M1(cfg.vehicle, dt=0.1, device=device), terrain)


def test_a_model_or_map_on_another_device_is_rejected():
    """A planner, its map and its models on one device: a model made on another (its kernels would
    read the map's memory from the wrong device: an illegal access on CUDA) is named, at
    construction and at add_model. The model here only claims another device, so this runs on any
    machine."""
    cfg = make_config(mppi=dict(samples=8))
    terrain = TerrainMap(cfg.map, cfg.vehicle, device="cpu")
    elsewhere = M1(cfg.vehicle, dt=cfg.mppi.dt, device="cpu")
    elsewhere.device = "cuda:7"
    with pytest.raises(ValueError, match="model m1 is on device cuda:7 but the planner and its map are on cpu"):
        MPPIPlanner(cfg, elsewhere, terrain)
    planner = MPPIPlanner(cfg, M1(cfg.vehicle, dt=cfg.mppi.dt, device="cpu"), terrain, use_graph=False)
    with pytest.raises(ValueError, match="model m1 is on device cuda:7"):
        planner.add_model(elsewhere)
    terrain.device = "cuda:7"
    with pytest.raises(ValueError, match="terrain: the map is on device cuda:7 but device = cpu"):
        MPPIPlanner(cfg, M1(cfg.vehicle, dt=cfg.mppi.dt, device="cpu"), terrain, device="cpu")


def test_graph_capture_matches_direct_launches():
    """On CUDA, the captured cycle gives the same commands as launching the kernels directly."""
    if not wp.is_cuda_available():
        pytest.skip("no CUDA device")
    x0 = np.zeros(NX)
    cmds = []
    for use_graph in (True, False):
        cfg = make_config(mppi=dict(samples=256, seed=3))
        terrain = TerrainMap(cfg.map, cfg.vehicle, device="cuda:0")
        terrain.fill_from(lambda X_, Y_: 0.0 * X_)
        planner = MPPIPlanner(cfg, M1(cfg.vehicle, dt=cfg.mppi.dt, device="cuda:0"), terrain, use_graph=use_graph)
        planner.set_path([[0.0, 0.0], [6.0, 0.0]])
        cmds.append(np.array([planner.step(x0).command for _ in range(4)]))
    np.testing.assert_allclose(cmds[0], cmds[1], atol=1e-6)


def test_fused_critics_plan_the_same_cycles_bit_for_bit(device, rng, wide_cpu_blocks):
    """A planner with both critics in one kernel (``fused_critics``) gives the two-kernel planner's
    commands, warm starts, costs and weight statistics bit for bit, cycle after cycle, on rough
    ground with the robot moving along a bent path (CPU blocks at their launch width, as on CUDA)."""
    cfg = make_config(mppi=dict(samples=300, seed=5))
    xs = np.linspace(-6.4, 6.4, 9)
    bumps = rng.uniform(0.0, 0.12, (9, 9))
    out = []
    for fused in (False, True):
        terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), device=device)
        terrain.fill_from(lambda X_, Y_: 0.3 * np.sin(1.3 * X_) * np.cos(0.9 * Y_)
                          + bumps[np.clip(np.searchsorted(xs, X_), 0, 8), np.clip(np.searchsorted(xs, Y_), 0, 8)])
        planner = MPPIPlanner(cfg, M1(cfg.vehicle, dt=cfg.mppi.dt, device=device), terrain, fused_critics=fused)
        planner.set_path([[0.0, 0.0], [2.0, 0.5], [4.0, -0.5]])
        x = np.zeros(NX)
        x[Z] = cfg.vehicle.ride_height
        rows = []
        for i in range(5):
            x[X], x[VX] = 0.1 * i, 0.8
            cmd = planner.step(x).command
            rows.append(np.concatenate([cmd, planner.nominal.numpy().ravel(), planner.cost.numpy(),
                                        planner.stats.numpy(), planner.critic_mean.numpy()]))
        out.append(np.array(rows))
    np.testing.assert_array_equal(out[1], out[0])
    assert not np.array_equal(out[0][0], out[0][-1])  # the cycles differ from each other


def test_planner_effective_sample_size_stays_in_band(device):
    """Cycles on a straight path from standstill: every cycle's ESS lies in the configured band (the
    fixed temperature 1 gave ESS of a few samples on the default course)."""
    cfg, planner = make_planner(device, samples=400)
    lo, hi = cfg.mppi.ess_min * 400, cfg.mppi.ess_max * 400
    x = np.zeros(NX)
    x[Z] = cfg.vehicle.ride_height
    ess = []
    for i in range(12):
        planner.step(x)
        ess.append(planner.weight_stats()["ess"])
        x[X] += 0.02 * i
    assert all(lo * 0.98 <= e <= hi * 1.02 for e in ess), ess


def test_unknown_cells_cost_per_metre_driven(device):
    """Ground unknown from x = 1 m on: a rollout that drives 0.5 m over it pays w_unknown * 0.5, one
    that stands on it pays nothing for it. (Before, the cost was per step, so standing still cost
    nothing while any motion into unseen ground cost more than its progress was worth.)"""
    cfg, cp = critic_params(w_unknown=2.0)
    H = 6
    states = np.zeros((2, H, NX))
    x0 = 1.6
    states[0, :, X] = x0 + np.linspace(0.1, 0.6, H)  # 0.1 m per step, all wheels on unknown ground
    states[1, :, X] = x0  # standing (x0 of the critics is the origin: the first step moves 1.6 m onto it)

    def terrain(t):
        h = np.zeros((t.n, t.n), np.float32)
        xs = t.origin[0] + np.arange(t.n) * t.resolution
        h[:, xs >= 1.0] = np.nan
        return h

    _, critic = run_critics(cfg, cp, states, np.zeros((2, H, 2)), terrain, device)
    unknown = critic[:, mk.CRITIC_NAMES.index("unknown")]
    # sample 0: 1.7 m in the first step (from the origin) + 5 x 0.1 m, all four contacts unknown
    assert unknown[0] == pytest.approx(2.0 * (1.7 + 0.5), rel=1e-5)
    assert unknown[1] == pytest.approx(2.0 * 1.6, rel=1e-5)  # the first step's move only


def test_goal_is_absorbing(device):
    """Steps after a rollout reaches the goal (within goal_radius of the path's end) cost nothing:
    one that arrives at step 1 and stays pays only step 0 and 1's speed cost."""
    cfg, cp = critic_params(w_unknown=0.0, goal_radius=0.1, slow_radius=1.0)
    states = np.zeros((1, 4, NX))
    states[0, :, X] = [4.5, 4.95, 4.95, 4.95]
    _, critic = run_critics(cfg, cp, states, np.zeros((1, 4, 2)), flat, device, path=((0, 0), (5, 0)))
    speed = critic[0, mk.CRITIC_NAMES.index("speed")]
    # step 0: remaining 0.5, vt = 1.2 * 0.5 = 0.6 -> 0.5 * 0.36 = 0.18; step 1: remaining 0.05 -> vt = 0.06,
    # 0.5 * 0.0036 = 0.0018; steps 2, 3: arrived, nothing
    assert speed == pytest.approx(0.18 + 0.0018, rel=1e-4)
    assert critic[0, mk.CRITIC_NAMES.index("progress")] == pytest.approx(6.0 * 0.05, rel=1e-3)
