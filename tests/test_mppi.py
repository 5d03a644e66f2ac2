"""MPPI kernels and planner: weights, critics on hand-computed cases, convergence, reproducibility."""

import math

import numpy as np
import pytest
import warp as wp

from ado_warp.config import make_config
from ado_warp.kernels import mppi as mk
from ado_warp.kernels.terrain import vehicle_geom
from ado_warp.models import M1
from ado_warp.planner import MPPIPlanner, resample_path
from ado_warp.planner import critic_params as planner_critic_params
from ado_warp.state import NX, PITCH, ROLL, VX, X, Y, Z
from ado_warp.terrain import TerrainMap


# block sizes of the reduction kernels under test: the planner's, one that leaves threads with
# fewer samples than others, and one thread (CPU blocks at full width: conftest.wide_cpu_blocks)
BLOCKS = [mk.REDUCE_BLOCK, 48, 1]


def softmax_weights(cost, temperature, device, block_dim=mk.REDUCE_BLOCK):
    c = wp.array(np.asarray(cost, np.float32), device=device)
    w = wp.zeros(len(cost), dtype=wp.float32, device=device)
    stats = wp.zeros(3, dtype=wp.float32, device=device)
    wp.launch_tiled(mk.softmax_weights_kernel, dim=1, inputs=[temperature, c], outputs=[w, stats], block_dim=block_dim, device=device)
    return w.numpy(), stats.numpy()


@pytest.mark.parametrize("block_dim", BLOCKS)
@pytest.mark.parametrize("scale", [1.0, 1e3, 1e6])
def test_weights_sum_to_one_and_match_float64_softmax(device, rng, scale, block_dim, wide_cpu_blocks):
    cost = rng.uniform(0, 10, 500) * scale
    w, stats = softmax_weights(cost, 2.0 * scale, device, block_dim)
    e = np.exp(-(cost - cost.min()) / (2.0 * scale))
    ref = e / e.sum()
    assert np.all(np.isfinite(w))
    assert w.sum() == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(w, ref, rtol=1e-4, atol=1e-9)
    assert stats[2] == pytest.approx(1.0 / np.sum(ref**2), rel=1e-4)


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
    wp.launch_tiled(mk.update_nominal_kernel, dim=H + mk.N_CRITICS, inputs=[shift, f32(w), f32(controls), f32(critic)],
                    outputs=[nominal, command, critic_mean], block_dim=block_dim, device=device)
    u = np.einsum("k,khc->hc", w, controls)
    u_next = np.concatenate([u[1:], u[-1:]])
    np.testing.assert_allclose(nominal.numpy(), (1 - shift) * u + shift * u_next, atol=1e-5)
    np.testing.assert_allclose(command.numpy(), u[0], atol=1e-5)
    np.testing.assert_allclose(critic_mean.numpy(), w @ critic, rtol=1e-5)


def critic_params(**over):
    cfg = make_config(mppi={"slow_radius": 1.0, **over})
    return cfg, planner_critic_params(cfg.mppi)


def run_critics(cfg, cp, states, controls, heights, device, path=((0, 0), (10, 0))):
    K, H, _ = states.shape
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), device=device)
    terrain.set_heights(heights(terrain))
    p = resample_path(path)[:48]
    x0 = np.zeros(NX, np.float32)
    x0[Z] = cfg.vehicle.ride_height
    cost = wp.zeros(K, dtype=wp.float32, device=device)
    critic = wp.zeros((K, mk.N_CRITICS), dtype=wp.float32, device=device)
    wp.launch(
        mk.critics_kernel, dim=K,
        inputs=[cp, vehicle_geom(cfg.vehicle), terrain.heights, terrain.meta, wp.array(x0, device=device),
                wp.array(p.astype(np.float32), dtype=wp.vec3, device=device),
                wp.array([resample_path(path)[-1, 2]], dtype=wp.float32, device=device),
                wp.array(controls.astype(np.float32), device=device), wp.array(states.astype(np.float32), device=device)],
        outputs=[cost, critic], device=device)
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
    assert unknown[3] == pytest.approx(cfg.mppi.w_unknown)  # all four contacts unknown
    assert unknown[0] == 0.0


def test_critics_step_detection_threshold(device):
    """Twist of a single raised contact is dh / 4: 0.4 m -> 0.1 m > max_step 0.08; 0.2 m -> 0.05 m."""
    for dh, crashed in ((0.4, True), (0.2, False)):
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
