"""MPPI planner host object: allocates once, captures one CUDA graph per model, runs a cycle.

The planner knows nothing of the orchestrator: it runs the model it is given. On CUDA each model's
whole cycle (seed, sampling, rollout, critics, weights, update) is one captured graph; the cycle
copies the state and path window in, launches the graph and reads back the command (the only
host synchronisation). On CPU the same kernels are launched directly.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from ado_warp.config import Config, check_map_reach
from ado_warp.kernels import mppi as mk
from ado_warp.kernels import weights as wk
from ado_warp.kernels.terrain import vehicle_geom
from ado_warp.state import NU, NX, STATE_NAMES

PATH_WINDOW = 48
"""Global-path points handed to the critics each cycle (the nearest one and those after it)."""
PATH_SPACING = 0.2
"""Spacing of the resampled global path [m]."""


def resample_path(path_xy, spacing: float = PATH_SPACING) -> np.ndarray:
    """Resample a polyline at fixed arc-length spacing; returns (P, 3) of (x, y, s) [m], float64."""
    p = np.asarray(path_xy, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2:
        raise ValueError(f"path must be (P >= 2, 2) points [m], got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("path contains non-finite points")
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    if s[-1] <= 0:
        raise ValueError("path has zero length")
    n = max(int(math.ceil(s[-1] / spacing)) + 1, 2)
    si = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(si, s, p[:, 0]), np.interp(si, s, p[:, 1]), si], axis=1)


def check_state(state) -> np.ndarray:
    """Validate a state vector (NX,) and return it as float64; names the first bad field."""
    x = np.asarray(state, dtype=np.float64).reshape(-1)
    if x.shape != (NX,):
        raise ValueError(f"state must have {NX} entries {STATE_NAMES}, got shape {np.shape(state)}")
    if not all(map(math.isfinite, x.tolist())):  # (every cycle: a fraction of np.isfinite's call cost)
        i = int(np.argmax(~np.isfinite(x)))
        raise ValueError(f"state.{STATE_NAMES[i]} = {x[i]} is not finite")
    return x


def critic_params(mp) -> mk.CriticParams:
    """The critics' kernel struct from an :class:`ado_warp.config.MPPIConfig`."""
    c = mk.CriticParams()
    c.w_path = mp.w_path
    c.w_speed = mp.w_speed
    c.target_speed = mp.target_speed
    c.slow_radius = mp.slow_radius
    c.w_progress = mp.w_progress
    c.w_attitude = mp.w_attitude
    c.rollover_limit = mp.rollover_limit
    c.crash_cost = mp.crash_cost
    c.max_step = mp.max_step_height
    c.w_unknown = mp.w_unknown
    c.goal_radius = mp.goal_radius
    c.w_control = mp.w_control
    return c


def weight_params(mp, samples: int) -> wk.WeightParams:
    """The importance weights' kernel struct from an :class:`ado_warp.config.MPPIConfig` and K."""
    p = wk.WeightParams()
    p.temperature_min = mp.temperature_min
    p.temperature_max = mp.temperature_max
    p.ess_min = mp.ess_min * samples
    p.ess_max = mp.ess_max * samples
    return p


@dataclass
class CycleResult:
    """What one planning cycle produced.

    Attributes:
        command: (speed [m/s], steer [rad]) to apply now.
        latency: wall time of the cycle [s] (copy in, launch, read back).
    """

    command: np.ndarray
    latency: float


class MPPIPlanner:
    """MPPI over a dynamics model on a terrain map (paper Sec. III-A, V-A2).

    Args:
        cfg: settings (``cfg.mppi`` sizes and critics, ``cfg.vehicle`` bounds and geometry).
        model: a :class:`ado_warp.models.DynamicsModel` (its ``dt`` must equal ``cfg.mppi.dt``).
        terrain: a :class:`ado_warp.terrain.TerrainMap` on the same device.
        device: Warp device (default: the terrain map's).
        use_graph: capture each model's cycle into a graph when it is registered (default: yes; a
            CUDA graph on CUDA, on the CPU Warp's recorded CPU graph, replayed in C++), so every
            device runs the captured cycle (and the CPU tests exercise what capture fixes:
            the hooks, the arrays, no host read-back inside); False launches every cycle anew.
        pre_cycle: callables that enqueue device work at the start of every cycle, inside its
            captured graph (e.g. the control stack's history append,
            :meth:`ado_warp.history.History.launch_append`): capturable, no host synchronisation.
        post_cycle: callables that enqueue device work after the nominal update, inside the graph
            (e.g. the terrain context along the new nominal); ``post_cycle(planner)`` gets the
            planner. On CUDA the command is copied to the host before them and :meth:`step`
            returns without waiting for them: they lengthen the cycle's device work, not its
            latency (and a fault in their kernels surfaces at the next read, not in that
            ``step``). Both are fixed here: every model's graph captures them (read-only attributes).
        extra_readout: floats that such work may write into :attr:`extra_readout` (device; None
            for 0) to have them come back in the cycle's graph after the post-cycle hooks
            (:meth:`read_extra` waits for them).
        fused_critics: both critics in one kernel (:func:`ado_warp.kernels.mppi.critics_kernel`;
            the same costs bit for bit, one graph node fewer; the default) or, with False, the path
            critic's and the step critics' kernels one after the other. On an H100 (twentieth
            session, BENCHMARKS.md) the one kernel took 42.8 us against 47.2 for the two, M1's
            whole cycle 100.3 us against 105.2. ``build-kernels`` prebuilds the default's kernels.
    """

    def __init__(self, cfg: Config, model, terrain, *, device=None, use_graph: bool | None = None, pre_cycle=(),
                 post_cycle=(), extra_readout: int = 0, fused_critics: bool = True):
        self.cfg = cfg
        self.fused_critics = bool(fused_critics)
        mp = cfg.mppi
        self.device = wp.get_device(device if device is not None else terrain.device)
        if str(terrain.device) != str(self.device):
            raise ValueError(f"terrain: the map is on device {terrain.device} but device = {self.device}; "
                             "a planner, its map and its models live on one device")
        self._check_model(model)
        self.terrain = terrain
        self._hooks = (tuple(pre_cycle), tuple(post_cycle))  # (pre, post); captured into every graph
        self.models = {}
        self.graphs = {}
        self.use_graph = True if use_graph is None else bool(use_graph)
        self.K, self.H = mp.samples, mp.horizon
        if self.K < 2:
            raise ValueError(f"mppi.samples = {self.K}: need at least 2 (the nominal and a stop)")
        check_map_reach(terrain.cfg, mp)  # the map it was given, which need not be cfg.map
        d = self.device
        # the cycle's inputs, contiguous (state, then the path window's (x, y, s) points) so that one
        # copy brings them in: x0 and path are views of it
        self._input = wp.zeros(NX + 3 * PATH_WINDOW, dtype=wp.float32, device=d)
        self.x0 = self._input[:NX]
        self.path = wp.array(ptr=self._input.ptr + NX * 4, dtype=wp.vec3, shape=PATH_WINDOW, device=d, copy=False)
        self.nominal = wp.zeros((self.H, NU), dtype=wp.float32, device=d)
        self.controls = wp.zeros((self.K, self.H, NU), dtype=wp.float32, device=d)
        self.states = wp.zeros((self.K, self.H, NX), dtype=wp.float32, device=d)
        self.cost = wp.zeros(self.K, dtype=wp.float32, device=d)
        self.critic = wp.zeros((self.K, mk.N_CRITICS), dtype=wp.float32, device=d)
        self._remaining = wp.zeros((self.K, self.H), dtype=wp.float32, device=d)  # critics' scratch
        self._counted = wp.zeros(self.K, dtype=wp.int32, device=d)
        self.weights = wp.zeros(self.K, dtype=wp.float32, device=d)
        # the cycle's outputs for the host, contiguous so that one copy brings them back
        if int(extra_readout) < 0:
            raise ValueError(f"extra_readout = {extra_readout}: need a count >= 0")
        n_own = NU + 4 + mk.N_CRITICS
        self._readout = wp.zeros(n_own + int(extra_readout), dtype=wp.float32, device=d)
        self.command = self._readout[:NU]
        self.stats = self._readout[NU : NU + 4]
        self.critic_mean = self._readout[NU + 4 : n_own]
        self.extra_readout = self._readout[n_own:] if extra_readout else None  # (Warp has no empty slice)
        self.temperature = wp.array([mp.temperature], dtype=wp.float32, device=d)
        self.seed = wp.array([mp.seed], dtype=wp.int32, device=d)
        self.path_length = wp.zeros(1, dtype=wp.float32, device=d)
        # on CUDA the inputs are written into pinned host memory and copied in as the graph's first
        # node; the command and the readouts go to pinned host memory inside the cycle (graph), and
        # the cycle waits on its own stream only: a ``.numpy()`` read would use CUDA's default stream,
        # which also waits for other streams' work (the orchestrator's replays)
        self._pinned = d.is_cuda
        self._n_own = n_own
        if self._pinned:
            # recorded (external event nodes in the graphs) once the command is in pinned memory,
            # before the post-cycle hooks (the command does not wait for work it does not need), and
            # once the extra read-back is (its reader waits for this cycle's graph only, not for
            # what other work has since queued on the stream, e.g. the orchestrator's replay gather)
            self._command_ready = wp.Event(d)
            self._extra_ready = wp.Event(d)
            self._input_h = wp.zeros(self._input.shape, dtype=wp.float32, device="cpu", pinned=True)
            self._input_np = self._input_h.numpy()
            self._readout_h = wp.zeros(self._readout.shape, dtype=wp.float32, device="cpu", pinned=True)
            r = self._readout_h.numpy()  # views of the pinned memory
            self._host_np = {"command": r[:NU], "stats": r[NU : NU + 4], "critic_mean": r[NU + 4 : n_own],
                             "extra_readout": r[n_own:]}
        else:
            self._input_np = self._input.numpy()  # on the CPU an array's numpy view is its memory
        self._path = self._path_xy = self._path_rows = None  # set_path
        self._path_index = 0
        self.geom = vehicle_geom(cfg.vehicle)
        self.sampling = self._sampling_params()
        self.critics = critic_params(cfg.mppi)
        self.weighting = weight_params(cfg.mppi, self.K)
        self.shift = 1.0 / (mp.rate_hz * mp.dt)  # model steps per control period (> 1 below 1 / dt Hz)
        self.active = None
        self.add_model(model)
        self.active = model.name

    @property
    def pre_cycle(self) -> tuple:
        """The callables enqueued at each cycle's start (fixed at construction: the graphs hold them)."""
        return self._hooks[0]

    @property
    def post_cycle(self) -> tuple:
        """The callables enqueued after each cycle's nominal update (fixed at construction)."""
        return self._hooks[1]

    # ------------------------------------------------------------- setup
    def _check_model(self, model) -> None:
        if abs(model.dt - self.cfg.mppi.dt) > 1e-9:
            raise ValueError(f"model {model.name} has dt = {model.dt} s but mppi.dt = {self.cfg.mppi.dt} s")
        if str(model.device) != str(self.device):
            # a kernel on one device reading another's arrays is an illegal access (CUDA) at best
            raise ValueError(f"model {model.name} is on device {model.device} but the planner and its map are on "
                             f"{self.device}; make the model with device={str(self.device)!r}")

    def _sampling_params(self) -> mk.SamplingParams:
        mp, v = self.cfg.mppi, self.cfg.vehicle
        p = mk.SamplingParams()
        p.sigma = wp.vec2(mp.sigma_speed, mp.sigma_steer)
        p.smoothing = mp.noise_smoothing
        p.u_min = wp.vec2(v.min_speed, -v.max_steer)
        p.u_max = wp.vec2(v.max_speed, v.max_steer)
        return p

    def add_model(self, model) -> None:
        """Register a model (and, with graphs, compile and capture its cycle graph now)."""
        self._check_model(model)
        self.models[model.name] = model
        if self.use_graph:
            # compile every module with one real launch before capture, then restore the
            # warm start and the noise counter that launch advanced
            seed, nominal, lam = self.seed.numpy().copy(), self.nominal.numpy().copy(), self.temperature.numpy().copy()
            self._launch_cycle(model)
            wp.synchronize_device(self.device)
            with wp.ScopedCapture(device=self.device) as capture:
                self._launch_cycle(model)
            self.graphs[model.name] = capture.graph
            self.seed.assign(seed)
            self.nominal.assign(nominal)
            self.temperature.assign(lam)

    def set_model(self, name: str) -> None:
        """Make a registered model the one the next cycle runs."""
        if name not in self.models:
            raise ValueError(f"model {name!r} is not registered with the planner; registered: {sorted(self.models)}")
        self.active = name

    def set_path(self, path_xy) -> None:
        """Set the global path (P, 2) [m] from the robot's position to the goal."""
        self._path = resample_path(path_xy)
        self._path_index = 0
        self.path_length.assign([self._path[-1, 2]])
        # per cycle only a slice of these is read (the host part of the cycle counts: tens of us)
        self._path_xy = np.ascontiguousarray(self._path[:, :2])  # the nearest-point search's points
        pad = np.repeat(self._path[-1:], PATH_WINDOW - 1, axis=0)  # a window past the end holds the last point
        self._path_rows = np.vstack([self._path, pad]).astype(np.float32).reshape(-1)  # (x, y, s) rows, flat

    def reset(self) -> None:
        """Forget the warm start (nominal = standstill), restart the noise sequence and the temperature."""
        self.nominal.zero_()
        self.seed.assign([self.cfg.mppi.seed])
        self.temperature.assign([self.cfg.mppi.temperature])

    @property
    def goal(self) -> np.ndarray:
        """The last point of the global path (x, y) [m]."""
        if self._path is None:
            raise RuntimeError("no global path: call set_path first")
        return self._path[-1, :2].copy()

    # ------------------------------------------------------------- cycle
    def _launch_cycle(self, model) -> None:
        d = self.device
        if self._pinned:
            wp.copy(self._input, self._input_h)
        pre, post = self._hooks
        for hook in pre:
            hook()
        wp.launch_tiled(mk.sample_controls_kernel, dim=self.K, inputs=[self.sampling, self.seed, self.nominal],
                        outputs=[self.controls], block_dim=mk.SAMPLE_BLOCK, device=d)
        model.rollout(self.x0, self.controls, self.terrain, self.states)
        mk.launch_critics(self.critics, self.geom, self.terrain.heights, self.terrain.meta, self.x0, self.path, self.path_length,
                          self.controls, self.states, self._remaining, self._counted, self.cost, self.critic, device=d,
                          fused=self.fused_critics)
        wp.launch_tiled(
            wk.softmax_weights_kernel,
            dim=1,
            inputs=[self.weighting, self.cost],
            outputs=[self.temperature, self.weights, self.stats],
            block_dim=wk.REDUCE_BLOCK,
            device=d,
        )
        wp.launch_tiled(
            wk.update_nominal_kernel,
            dim=self.H + mk.N_CRITICS,
            inputs=[self.shift, self.weights, self.controls, self.critic],
            outputs=[self.nominal, self.command, self.critic_mean, self.seed],
            block_dim=wk.REDUCE_BLOCK,
            device=d,
        )
        if self._pinned:
            n = self._n_own
            wp.copy(self._readout_h, self._readout, count=n)
            wp.get_stream(d).record_event(self._command_ready, external=True)
        for hook in post:
            hook(self)
        if self._pinned and self.extra_readout is not None:
            n = self._n_own
            wp.copy(self._readout_h, self._readout, dest_offset=n, src_offset=n, count=self.extra_readout.shape[0])
            wp.get_stream(d).record_event(self._extra_ready, external=True)

    def _path_start(self, xy) -> int:
        """Index of the path point nearest to xy among the PATH_WINDOW from the last one (never
        moving backwards; the first of equally near points); it becomes the window's start."""
        lo = self._path_index
        d = self._path_xy[lo : lo + PATH_WINDOW] - xy
        d *= d
        i = lo + int((d[:, 0] + d[:, 1]).argmin())
        self._path_index = i
        return i

    def step(self, state) -> CycleResult:
        """Run one MPPI cycle from ``state`` (NX,) and return the command to apply now."""
        x = check_state(state)
        if self._path is None:
            raise RuntimeError("no global path: call set_path first")
        t0 = time.perf_counter()
        self._state_in(x)
        self._path_in(x)
        self._run()
        cmd = self._read("command").astype(np.float64)
        latency = time.perf_counter() - t0
        if not all(map(math.isfinite, cmd.tolist())):
            raise FloatingPointError(f"MPPI produced a non-finite command {cmd} with model {self.active}; state {x}")
        return CycleResult(command=cmd, latency=latency)

    # the parts of step (ado_warp.profile times each of them)
    # (CUDA: into the pinned staging buffer, which the cycle's graph copies in; CPU: the arrays themselves)
    def _state_in(self, x: np.ndarray) -> None:
        self._input_np[:NX] = x

    def _path_in(self, x: np.ndarray) -> None:
        i = self._path_start(x[:2])
        self._input_np[NX:] = self._path_rows[3 * i : 3 * (i + PATH_WINDOW)]

    def _run(self, graph: bool | None = None) -> None:
        """The cycle: its captured graph (``graph`` None: when the planner uses graphs) or its launches."""
        if self.use_graph if graph is None else graph:
            wp.capture_launch(self.graphs[self.active])
        else:
            self._launch_cycle(self.models[self.active])

    def _read(self, name: str) -> np.ndarray:
        """The last cycle's ``command``, ``stats``, ``critic_mean`` or ``extra_readout`` on the host
        (CUDA: the pinned copy, once the cycle's graph has copied it: the first three before
        its post-cycle hooks, the extra read-back after them)."""
        if not self._pinned:
            return getattr(self, name).numpy()
        wp.synchronize_event(self._extra_ready if name == "extra_readout" else self._command_ready)
        return self._host_np[name]

    # ------------------------------------------------------------- readouts (for logs; valid after step)
    def read_extra(self) -> np.ndarray:
        """The last cycle's :attr:`extra_readout` on the host, (extra_readout,) float32: on CUDA a view
        of the pinned read-back once the cycle's post-cycle work is done (this waits for it), on the
        CPU of the array itself (valid once :meth:`step` has returned; the next cycle overwrites
        it); empty without extra slots."""
        if self.extra_readout is None:
            return np.zeros(0, np.float32)
        return self._read("extra_readout")

    def critic_costs(self) -> dict[str, float]:
        """Weighted mean cost of each critic in the last cycle."""
        return dict(zip(mk.CRITIC_NAMES, (float(v) for v in self._read("critic_mean"))))

    def weight_stats(self) -> dict[str, float]:
        """(min cost, softmax normaliser, effective sample size, temperature) of the last cycle."""
        s = self._read("stats")
        return {"min_cost": float(s[0]), "normaliser": float(s[1]), "ess": float(s[2]), "temperature": float(s[3])}

    def nominal_plan(self) -> np.ndarray:
        """States of sample 0 (the warm-started nominal) of the last cycle, (H, NX)."""
        return self.states.numpy()[0].copy()

    def nominal_controls(self) -> np.ndarray:
        """The warm start for the next cycle, (H, NU)."""
        return self.nominal.numpy().copy()
