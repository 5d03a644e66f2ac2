"""The whole MPPI cycle of each model run by ``pytorch_mppi`` (PyPI ``pytorch-mppi``), the peer a user would pick.

Run: ``pytest benchmarks/test_bench_pytorch_mppi.py benchmarks/test_bench_mppi.py --benchmark-json=peer.json``
(``pip install -e ".[bench]"``; the module skips when ``pytorch_mppi`` is absent). The ratio peer
time / Warp cycle time (``test_mppi_cycle`` of :mod:`benchmarks.test_bench_mppi`) is made from the
two records of one run: same scene (:func:`ado_warp.profile.rough_scene`), same K, H, model
weights and device.

The peer: ``pytorch_mppi.MPPI`` at K = 2000 (K = 64 on CPU, so the suite stays quick: see
``extra_info``), H = 30, eager PyTorch under ``torch.no_grad()``; ``command(state)`` is timed (noise
sampling, bounding, the H sequential dynamics + running-cost calls over all K samples, the
perturbation cost, the softmax weighting and the update of the nominal), followed by
``torch.cuda.synchronize()`` on CUDA. Dynamics, one batched step (K, NX), (K, NU) -> (K, NX):

- m1: the planar bicycle + wheel-contact plane fit of :func:`benchmarks.torch_peers.m1_rollout`,
  written as one step (:func:`m1_step`; the check below shows the two agree).
- m2: :func:`ado_warp.models.train.nets.m2_step` (residual MLP), shipped weights.
- m3: :func:`ado_warp.models.train.nets.m3_step` (robot-centric 15 x 15 map patch lookup + conv
  encoder + head), shipped weights.

The running cost (:class:`TorchCritics`, called with the step index t) does the work of the Warp
critics (:func:`ado_warp.kernels.mppi.launch_critics`) per step and sample:

- the same: path tracking (nearest point of the 48-point path window; all segments at t = 0, then
  +-4 segments around the previous step's nearest), target speed tapered near the goal, roll and
  pitch, rollover, plane-fit twist (a wheel off the plane), ledges along the leading wheels' tracks
  (up to 8 samples per step and wheel), unknown ground per metre driven, chassis strike (centre and
  front bumper), squared control change, the absorbing goal, and the terminal progress cost (added
  at t = H - 1). :func:`test_critics_match_warp` checks the total cost per sample against the Warp
  kernel. The state the kernel keeps in registers across its loop over t (previous pose, nearest
  segment, track heights, previous control, arrived) is kept by the critic object between the H
  calls.
- approximated, and why: the track check evaluates all 8 samples of a step and masks those past
  the step's own count, and looks up the track's start height every step (the kernel reuses the
  previous end height): tensor ops have no per-sample loop bounds. A non-finite cost is made
  finite per step (1e3 crash_cost + 1e9) rather than once per total. The per-critic columns and
  their weighted means (logging readouts of the Warp cycle) are not computed.

What pytorch_mppi does differently by design (its own algorithm, not a cost term): i.i.d. Gaussian
noise (the Warp sampler smooths it AR(1) and keeps the nominal as sample 0; pytorch_mppi's
``sample_null_action`` gives the stop sample), a fixed temperature lambda (Warp adapts it to an
effective-sample-size band, up to 24 bisection steps in 8 passes over K; the peer's lambda is
``mppi.temperature``, the Warp cycle's starting value) and its perturbation cost
lambda u^T Sigma^-1 eps. No CUDA graph and no ``torch.compile`` (both optional for a user; eager
is what the library runs by default).
"""

from __future__ import annotations

import importlib.metadata

import numpy as np
import pytest
import warp as wp

from ado_warp.models import make_model
from ado_warp.planner import PATH_WINDOW, critic_params, resample_path
from ado_warp.profile import rough_scene
from ado_warp.state import NU, NX, PITCH, ROLL, SPEED, STEER, VX, X, Y, YAW, Z

from .conftest import H_FULL, K_FULL, device_info

torch = pytest.importorskip("torch", reason="the pytorch_mppi peer needs torch")
pytorch_mppi = pytest.importorskip("pytorch_mppi", reason="pytorch_mppi is not installed (pip install -e '.[bench]')")

from ado_warp.models.m2 import DEFAULT_WEIGHTS as M2_WEIGHTS  # noqa: E402
from ado_warp.models.m2 import m2_arch  # noqa: E402
from ado_warp.models.m3 import DEFAULT_WEIGHTS as M3_WEIGHTS  # noqa: E402
from ado_warp.models.m3 import m3_arch  # noqa: E402
from ado_warp.models.train import nets  # noqa: E402
from ado_warp.models.weights import load_weights  # noqa: E402

from .torch_peers import m1_rollout, plane_pose  # noqa: E402

PEER = "pytorch_mppi"
PEER_VERSION = importlib.metadata.version("pytorch-mppi")
K_CPU = 64
"""K of the peer on CPU (seconds per cycle at K = 2000 in eager PyTorch on a small CPU)."""
GOAL_PATH = [[0.0, 0.0], [6.0, 0.5]]
"""The global path of :func:`benchmarks.test_bench_mppi.test_mppi_cycle` [m]."""
PATH_SEARCH = 4
"""Segments searched either side of the previous step's nearest (as ``kernels.mppi.PATH_SEARCH``)."""
TRACK_SAMPLES = 8
"""Most samples along a wheel's track per step (as ``kernels.mppi.TRACK_SAMPLES``)."""


def path_window(path_xy) -> np.ndarray:
    """The planner's path window at the start of the path (the nearest point of (0, 0) is the first), (48, 3)."""
    p = resample_path(path_xy)
    win = p[:PATH_WINDOW]
    return np.vstack([win, np.repeat(win[-1:], PATH_WINDOW - len(win), axis=0)])


def m1_step(state: torch.Tensor, control: torch.Tensor, heights: torch.Tensor, origin, res: float, veh, dt: float) -> torch.Tensor:
    """One M1 step, (K, NX), (K, NU) -> (K, NX): the step of :func:`benchmarks.torch_peers.m1_rollout`.

    Bicycle rates of the (clamped) control, midpoint-heading integration of x, y, yaw over dt [s],
    then z, roll, pitch from the wheel-contact plane fit at the new pose (heights clamped at the border).
    """
    speed = control[:, SPEED]
    steer = control[:, STEER].clamp(-veh.max_steer, veh.max_steer)
    beta = torch.atan(0.5 * torch.tan(steer))
    vx, vy = speed * torch.cos(beta), speed * torch.sin(beta)
    wz = vx * torch.tan(steer) / veh.wheelbase
    yaw = state[:, YAW] + wz * dt
    ym = yaw - 0.5 * wz * dt
    c, s = torch.cos(ym), torch.sin(ym)
    x = state[:, X] + (c * vx - s * vy) * dt
    y = state[:, Y] + (s * vx + c * vy) * dt
    z, roll, pitch = plane_pose(heights, origin, res, veh, x, y, yaw)
    return torch.stack([x, y, z, roll, pitch, yaw, vx, vy, wz], dim=-1)


class TorchCritics:
    """The planner's critics as a pytorch_mppi running cost ``(state (K, NX), u (K, NU), t) -> (K,)``.

    Called for t = 0 .. H - 1 in order within a cycle (pytorch_mppi's rollout loop); t = 0 restarts
    the carried per-sample quantities from the start state :attr:`x0`, to be set before each
    ``command``. See the module docstring for the terms.

    Args:
        cfg: the config (``cfg.mppi`` weights and limits, ``cfg.vehicle`` geometry).
        terrain: the height grid (NaN = unknown).
        path: the path window (P, 3) of (x [m], y [m], arc length s [m]).
        path_length: total length of the global path [m].
        horizon: H, the step at which the terminal progress cost is added is H - 1.
    """

    def __init__(self, cfg, terrain: nets.TorchTerrain, path: torch.Tensor, path_length: float, horizon: int):
        self.cp = critic_params(cfg.mppi)
        self.veh = cfg.vehicle
        self.tt = terrain
        self.path = path
        self.total = float(path_length)
        self.horizon = horizon
        self.res = float(terrain.resolution)
        self.x0 = None
        dev = path.device
        self._all = torch.arange(path.shape[0] - 1, device=dev)[None, :]
        self._window = torch.arange(-PATH_SEARCH, PATH_SEARCH + 1, device=dev)[None, :]
        self._track_i = torch.arange(1, TRACK_SAMPLES + 1, device=dev, dtype=path.dtype)[None, :]

    def _bilinear(self, x, y, fallback):
        return nets.height_bilinear(self.tt, x, y, fallback)

    def _nearest(self, px, py, t):
        """(squared distance [m^2], arc length [m], segment) of the nearest path point, each (K,)."""
        n_seg = self.path.shape[0] - 1
        k = px.shape[0]
        if t == 0:
            idx = self._all.expand(k, -1)
            valid = torch.ones_like(idx, dtype=torch.bool)
        else:
            idx = self.seg[:, None] + self._window
            valid = (idx >= 0) & (idx < n_seg)
            idx = idx.clamp(0, n_seg - 1)
        a, b = self.path[idx], self.path[idx + 1]  # (K, W, 3)
        abx, aby = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
        apx, apy = px[:, None] - a[..., 0], py[:, None] - a[..., 1]
        ll = abx * abx + aby * aby
        u = torch.where(ll > 1e-12, ((apx * abx + apy * aby) / torch.where(ll > 1e-12, ll, 1.0)).clamp(0.0, 1.0), 0.0)
        dx, dy = apx - u * abx, apy - u * aby
        d2 = torch.where(valid, dx * dx + dy * dy, torch.inf)
        j = torch.argmin(d2, dim=1, keepdim=True)  # first minimum, as the kernel's strict "<"
        s = a[..., 2] + u * (b[..., 2] - a[..., 2])
        return d2.gather(1, j)[:, 0], s.gather(1, j)[:, 0], idx.gather(1, j)[:, 0]

    def _track_step(self, ax, ay, ha, bx, by, fallback):
        """(largest ground jump [m], height at b [m] or NaN) along a -> b, as ``kernels.mppi.track_step``."""
        dx, dy = bx - ax, by - ay
        dist = torch.sqrt(dx * dx + dy * dy)
        n = torch.ceil(dist / (2.0 * self.res)).clamp(1, TRACK_SAMPLES)  # (K,), whole numbers
        f = self._track_i / n[:, None]  # (K, 8); samples past n are masked
        used = self._track_i <= n[:, None]
        hs, ws = self._bilinear(ax[:, None] + f * dx[:, None], ay[:, None] + f * dy[:, None], fallback)
        ks = ws > 0.5
        h_a, w_a = self._bilinear(ax, ay, fallback)
        h0 = torch.where(torch.isfinite(ha), ha, h_a)
        k0 = torch.isfinite(ha) | (w_a > 0.5)
        hseq = torch.cat([h0[:, None], hs], dim=1)
        kseq = torch.cat([k0[:, None], ks], dim=1)
        pair = kseq[:, :-1] & kseq[:, 1:] & used
        jump = torch.where(pair, (hseq[:, 1:] - hseq[:, :-1]).abs(), 0.0).amax(dim=1)
        last = (n.long() - 1)[:, None]
        hb = torch.where(ks.gather(1, last), hs.gather(1, last), torch.nan)[:, 0]
        return jump, hb

    def __call__(self, state: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        cp, veh = self.cp, self.veh
        k = state.shape[0]
        px, py, yaw = state[:, X], state[:, Y], state[:, YAW]
        fallback = self.x0[Z] - veh.ride_height
        if t == 0:
            self.prev_x = self.x0[X].expand(k)
            self.prev_y = self.x0[Y].expand(k)
            self.prev_yaw = self.x0[YAW].expand(k)
            self.h_left = torch.full((k,), torch.nan, device=state.device, dtype=state.dtype)
            self.h_right = self.h_left
            self.arrived = torch.zeros(k, dtype=torch.bool, device=state.device)
            self.prev_u = u
        d2, s, self.seg = self._nearest(px, py, t)
        remaining = self.total - s
        active = ~self.arrived  # the goal absorbs: steps after arriving cost nothing
        self.arrived = self.arrived | (remaining <= cp.goal_radius)
        c = cp.w_path * d2
        vt = cp.target_speed * (remaining / cp.slow_radius).clamp(0.0, 1.0)
        c = c + cp.w_speed * (state[:, VX] - vt) ** 2
        roll, pitch = state[:, ROLL], state[:, PITCH]
        c = c + cp.w_attitude * (roll * roll + pitch * pitch)
        crash = (roll.abs() > cp.rollover_limit) | (pitch.abs() > cp.rollover_limit)
        fz, froll, fpitch, twist, known = nets.plane_fit(self.tt, veh, px, py, yaw, fallback)
        n_crash = crash.to(c.dtype) + (4.0 * twist.abs() > cp.max_step).to(c.dtype)
        hl, hw = 0.5 * veh.wheelbase, 0.5 * veh.track
        lead = torch.where(u[:, SPEED] >= 0.0, hl, -hl)
        c0, s0 = torch.cos(self.prev_yaw), torch.sin(self.prev_yaw)
        c1, s1 = torch.cos(yaw), torch.sin(yaw)
        jl, self.h_left = self._track_step(self.prev_x + c0 * lead - s0 * hw, self.prev_y + s0 * lead + c0 * hw, self.h_left,
                                           px + c1 * lead - s1 * hw, py + s1 * lead + c1 * hw, fallback)
        jr, self.h_right = self._track_step(self.prev_x + c0 * lead + s0 * hw, self.prev_y + s0 * lead - c0 * hw, self.h_right,
                                            px + c1 * lead + s1 * hw, py + s1 * lead - c1 * hw, fallback)
        n_crash = n_crash + (torch.maximum(jl, jr) > cp.max_step).to(c.dtype)
        step_len = torch.sqrt((px - self.prev_x) ** 2 + (py - self.prev_y) ** 2)
        c = c + cp.w_unknown * (1.0 - known) * step_len
        self.prev_x, self.prev_y, self.prev_yaw = px, py, yaw
        # chassis strike: ground under the centre or the front bumper above the chassis bottom
        a = -torch.tan(fpitch)
        b = torch.tan(froll) / torch.cos(fpitch)
        plane_c = fz - veh.ride_height * torch.sqrt(1.0 + a * a + b * b)
        half = 0.5 * veh.length
        hc, _ = self._bilinear(px, py, plane_c)
        hf, _ = self._bilinear(px + half * c1, py + half * s1, plane_c)
        strike = (hc - plane_c > veh.clearance) | (hf - (plane_c + a * half) > veh.clearance)
        n_crash = n_crash + strike.to(c.dtype)
        c = c + cp.crash_cost * n_crash
        if t > 0:
            du = u - self.prev_u
            c = c + cp.w_control * (du * du).sum(dim=1)
        self.prev_u = u
        c = torch.where(active, c, 0.0)
        if t == self.horizon - 1:
            c = c + cp.w_progress * remaining
        return torch.where(torch.isfinite(c), c, 1.0e3 * cp.crash_cost + 1.0e9)


def torch_device(device: str) -> str:
    return "cuda" if device.startswith("cuda") else "cpu"


def build_peer(name: str, device: str, samples: int, horizon: int = H_FULL, terminal_state_cost=None):
    """pytorch_mppi.MPPI over the torch mirror of model ``name`` on the rough scene.

    Returns:
        (mppi, critics, x0 tensor (NX,), cfg, terrain): ``critics.x0`` is set to x0.
    """
    tdev = torch_device(device)
    cfg, terrain, x0, _ = rough_scene(device, samples, horizon)
    mp, veh = cfg.mppi, cfg.vehicle
    tt = nets.TorchTerrain.from_map(terrain, device=tdev)
    if name == "m1":
        h = torch.tensor(terrain.heights.numpy(), device=tdev)
        origin, res = terrain.origin, terrain.resolution
        step = lambda s, u, t: m1_step(s, u, h, origin, res, veh, mp.dt)  # noqa: E731
    elif name == "m2":
        net = nets.load_arrays(nets.ResidualMLP(mp.dt), load_weights(M2_WEIGHTS, m2_arch(mp.dt)).arrays).to(tdev).eval()
        fallback = torch.tensor(float(x0[Z]) - veh.ride_height, device=tdev)
        step = lambda s, u, t: nets.m2_step(net, s, u, tt, veh, fallback)  # noqa: E731
    elif name == "m3":
        net = nets.load_arrays(nets.M3Net(mp.dt), load_weights(M3_WEIGHTS, m3_arch(mp.dt)).arrays).to(tdev).eval()
        step = lambda s, u, t: nets.m3_step(net, s, u, tt, veh)  # noqa: E731
    else:
        raise ValueError(f"model name must be m1, m2 or m3, got {name!r}")
    win = torch.tensor(path_window(GOAL_PATH), dtype=torch.float32, device=tdev)
    critics = TorchCritics(cfg, tt, win, resample_path(GOAL_PATH)[-1, 2], horizon)
    tx0 = torch.tensor(x0, device=tdev)
    critics.x0 = tx0
    mppi = pytorch_mppi.MPPI(
        step, critics, NX,
        noise_sigma=torch.diag(torch.tensor([mp.sigma_speed**2, mp.sigma_steer**2], dtype=torch.float32)),
        num_samples=samples, horizon=horizon, device=tdev, lambda_=mp.temperature,
        u_min=torch.tensor([veh.min_speed, -veh.max_steer], dtype=torch.float32),
        u_max=torch.tensor([veh.max_speed, veh.max_steer], dtype=torch.float32),
        U_init=torch.zeros(horizon, NU, device=tdev), step_dependent_dynamics=True, sample_null_action=True,
        terminal_state_cost=terminal_state_cost,
    )  # fmt: skip
    return mppi, critics, tx0, cfg, terrain


# --------------------------------------------------------------------------- checks (not timed)


def test_m1_peer_rollout_matches_mirror():
    """The states pytorch_mppi rolls out inside ``command`` (and in ``get_rollouts``) are the mirror's M1 rollout."""
    torch.manual_seed(0)
    # a terminal cost makes pytorch_mppi keep the states of the command's rollouts (zero: same weights)
    mppi, critics, x0, cfg, terrain = build_peer("m1", "cpu", 16, terminal_state_cost=lambda s, a: torch.zeros(s.shape[1]))
    mppi.U[:, SPEED] = 1.0  # a nominal that drives (the shift in command keeps it for H - 1 steps)
    with torch.no_grad():
        mppi.command(x0)
        got = mppi.states[0]  # (K, H, NX)
        controls = mppi.perturbed_action  # (K, H, NU), bounded
        h = torch.tensor(terrain.heights.numpy())
        ref = m1_rollout(x0, controls, h, terrain.origin, terrain.resolution, cfg.vehicle, cfg.mppi.dt)
        one = mppi.get_rollouts(x0, U=controls[5])[0]
    # the samples drove: a stuck peer would also match a stuck mirror
    assert float((got[:, -1, :2] - x0[:2]).norm(dim=1).max()) > 1.0
    # float32: sequential sums here, cumsum in the mirror; observed <= 2e-6 [m, rad, m/s]
    np.testing.assert_allclose(got.numpy(), ref.numpy(), atol=1e-5, rtol=0)
    np.testing.assert_allclose(one.numpy(), ref[5].numpy(), atol=1e-5, rtol=0)


def test_critics_match_warp():
    """TorchCritics summed over the horizon equals the Warp critics kernel's total cost per sample."""
    from ado_warp.kernels import mppi as mk
    from ado_warp.kernels.terrain import vehicle_geom

    k, h = 256, H_FULL
    cfg, terrain, x0, rng = rough_scene("cpu", k, h)
    veh = cfg.vehicle
    # the rough relief plus what the hard limits are for: a 0.15 m ledge (> max_step 0.08 m) ahead
    # for y > 0.3 m and an unknown (NaN) block ahead for y < -0.3 m
    n = terrain.heights.shape[0]
    xs = terrain.origin[0] + np.arange(n) * terrain.resolution
    ys = terrain.origin[1] + np.arange(n) * terrain.resolution
    gx, gy = np.meshgrid(xs, ys)
    hmap = terrain.heights.numpy() + np.where((gx > 1.2) & (gy > 0.3), 0.15, 0.0)
    hmap[(gx > 1.0) & (gx < 2.0) & (gy < -0.3)] = np.nan
    terrain.set_heights(hmap.astype(np.float32))
    controls = np.stack([rng.uniform(veh.min_speed, veh.max_speed, (k, h)),
                         rng.uniform(-veh.max_steer, veh.max_steer, (k, h))], -1).astype(np.float32)  # fmt: skip
    tt = nets.TorchTerrain.from_map(terrain)
    # states of the Warp M1 (its lookups skip unknown cells, so every state is finite and the costs
    # compare term by term; a non-finite cost is made finite per step here, per total in Warp)
    out = wp.zeros((k, h, NX), dtype=wp.float32, device="cpu")
    make_model("m1", veh, dt=cfg.mppi.dt, device="cpu").rollout(wp.array(x0, device="cpu"), wp.array(controls, device="cpu"),
                                                                  terrain, out)
    states = torch.tensor(out.numpy())
    assert torch.all(torch.isfinite(states))
    win = path_window(GOAL_PATH)
    length = resample_path(GOAL_PATH)[-1, 2]
    cost = wp.zeros(k, dtype=wp.float32, device="cpu")
    critic = wp.zeros((k, mk.N_CRITICS), dtype=wp.float32, device="cpu")
    mk.launch_critics(critic_params(cfg.mppi), vehicle_geom(veh), terrain.heights, terrain.meta, wp.array(x0, device="cpu"),
                      wp.array(win.astype(np.float32), dtype=wp.vec3, device="cpu"),
                      wp.array([length], dtype=wp.float32, device="cpu"), wp.array(controls, device="cpu"), out,
                      wp.zeros((k, h), dtype=wp.float32, device="cpu"), wp.zeros(k, dtype=wp.int32, device="cpu"),
                      cost, critic, device="cpu")
    critics = TorchCritics(cfg, tt, torch.tensor(win, dtype=torch.float32), length, h)
    critics.x0 = torch.tensor(x0)
    tc = torch.tensor(controls)
    total = sum(critics(states[:, t], tc[:, t], t) for t in range(h)).numpy()
    want = cost.numpy()
    crit = critic.numpy()
    # the draw exercises the terms: some samples crash, some do not; all drove somewhere
    assert 0 < np.count_nonzero(crit[:, mk.C_CRASH]) < k
    assert 0 < np.count_nonzero(crit[:, mk.C_UNKNOWN]) < k
    assert np.all(crit[:, mk.C_PATH] > 0) and np.all(crit[:, mk.C_CONTROL] > 0)
    # float32 sums of the same terms in another order: observed <= 3e-7 relative, costs up to 3e5
    np.testing.assert_allclose(total, want, rtol=1e-5, atol=1e-3)


# --------------------------------------------------------------------------- timing


@pytest.mark.parametrize("name", ["m1", "m2", "m3"])
def test_pytorch_mppi_cycle(benchmark, device, name):
    """One ``pytorch_mppi.MPPI.command(state)`` with the torch mirror of the model and the planner's critics."""
    tdev = torch_device(device)
    samples = K_FULL if tdev == "cuda" else K_CPU
    torch.manual_seed(0)
    mppi, critics, x0, _, _ = build_peer(name, device, samples)
    sync = torch.cuda.synchronize if tdev == "cuda" else (lambda: None)

    def cycle():
        with torch.no_grad():
            critics.x0 = x0
            u = mppi.command(x0)
        sync()
        return u

    u = cycle()  # warm-up (first CUDA kernels, allocator)
    assert torch.all(torch.isfinite(u)), f"{name}: non-finite command {u}"
    benchmark.extra_info.update(device_info(device), K=samples, H=H_FULL, model=name, impl=f"{PEER}-eager", peer=PEER,
                                pytorch_mppi=PEER_VERSION, torch=torch.__version__,
                                note="" if samples == K_FULL else f"CPU: K = {K_CPU}, not {K_FULL}")  # fmt: skip
    benchmark.pedantic(cycle, rounds=5 if tdev == "cpu" else 12, warmup_rounds=1)  # eager cycles of 0.1-1 s on CUDA
