"""One control cycle for every driver: state and sensor data in -> map update -> model choice ->
MPPI cycle -> command and record out.

The simulator driver (:func:`ado_warp.sim.run_sim`), the data generator
(:func:`ado_warp.dataset.generate_run`) and, later, the onboard process drive the same
:class:`ControlStack`. The stack knows nothing of the world: a driver reads the robot (or the
simulated world), hands the state and, when a depth frame is due (:meth:`ControlStack.camera_due`),
its world-frame points to :meth:`ControlStack.step`, applies the returned command and logs what it
returns. Imports: numpy, the planner and the config (the terrain map comes in); never the world.

The planner's map is either the camera map (the default: built from the depth frames and the
vehicle footprint by :func:`camera_update`, the one map-update sequence) or a known map
(``known_heights``: every cell filled from a function of world (x, y), refilled after each
recentring, as the data generator plans on the ground truth).

The model that runs each cycle is chosen by a :class:`ModelChooser` (``choose(t, state) -> name``);
the default :class:`FixedModel` always picks the first model. The orchestrator plugs in there
(:class:`ado_warp.ado.ReactiveADO`). A chooser may also offer ``exclude(name, why)`` (told when a
model's cycle produced a non-finite command), ``observe(name, latency)`` (each cycle's planner
time [s]) and ``after_cycle(t)`` (called once the command is ready and the history appended: the
orchestrator's counterfactual work, off the cycle's critical path).

**History.** The stack appends every executed cycle to :attr:`ControlStack.history`
(:class:`ado_warp.history.History`): the state estimate at the cycle time, the command actually
applied over the cycle, the index of the model that ran and the planner latency [ms] (no visual
context). A cycle's record is appended during the next cycle (or by :meth:`ControlStack.flush`),
because only then is the applied command known: a driver that applies the command late (compute
latency) reports what the car got with :meth:`ControlStack.set_applied`; otherwise the returned
command counts as applied from the cycle time on. The record is staged on the host
(:meth:`ado_warp.history.History.stage`) by ``set_applied``, between cycles, or else at the next
cycle's start, and the next planner graph appends it on the device (the history's append is the
planner's ``pre_cycle`` work): no launch or copy of its own.

**Critical path.** The command's latency is the record staging, the map update, the chooser's
``choose`` and the MPPI cycle (:attr:`StackOutput.latency` is the planner's part,
:attr:`StackOutput.choose_time` the chooser's); the chooser's ``after_cycle`` follows the command
(:attr:`StackOutput.post_time`).

**Safety.** A cycle whose command is non-finite (``FloatingPointError`` of the planner), in which
no sample had a finite rollout (minimum cost at :data:`ado_warp.kernels.mppi.NONFINITE_COST`: the
command would be the mean of random samples), or whose model raised, with a model other than the library's first is run again with the first (M1) from the warm start, noise counter
and temperature the failed cycle started from; the chooser is told to exclude the model. A
non-finite command of M1 itself is raised: never a NaN command.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import logging
import math
import time

import numpy as np
import warp as wp

from ado_warp.config import Config
from ado_warp.context import TerrainContext
from ado_warp.history import History
from ado_warp.kernels.mppi import NONFINITE_COST
from ado_warp.planner import MPPIPlanner, check_state
from ado_warp.semantics import NonFiniteFeatures, check_image

_log = logging.getLogger(__name__)

HISTORY_MARGIN_S = 1.0
"""History held beyond one counterfactual window plus one inactive-model period [s]."""

__all__ = ["ModelChooser", "FixedModel", "RGBFrame", "StackOutput", "ControlStack", "camera_update"]


@runtime_checkable
class ModelChooser(Protocol):
    """Picks the dynamics model of the next cycle (the orchestrator's seam)."""

    def choose(self, t: float, state: np.ndarray) -> str:
        """The registered model name to run at time ``t`` [s] from ``state`` (NX,)."""
        ...


@dataclass(frozen=True)
class FixedModel:
    """A :class:`ModelChooser` that always picks ``name``."""

    name: str

    def choose(self, t: float, state: np.ndarray) -> str:
        return self.name


@dataclass
class StackOutput:
    """What one cycle of the stack produced (what the drivers apply and log).

    Attributes:
        command: (speed [m/s], steer [rad]) to apply now, shape (NU,), float64.
        latency: wall time of the planner cycle [s] (copy in, launch, read back).
        model: name of the model that ran.
        weight_stats: ``min_cost``, ``normaliser``, ``ess`` [samples] and ``temperature`` of the
            MPPI weights (:meth:`ado_warp.planner.MPPIPlanner.weight_stats`).
        critic_costs: weighted mean cost of each critic {name: cost}.
        camera_frame: whether a depth frame was integrated into the map this cycle.
        chosen: the model the chooser picked (differs from ``model`` after a fallback to M1).
        choose_time: wall time of the chooser's call [s] (the orchestrator's work on this cycle).
        fallback: why the cycle was rerun with M1 ("" when it was not).
        post_time: wall time after the command was ready [s]: the chooser's ``after_cycle``.
        history_time: wall time of staging the last cycle's record into the history [s] (its
            device append runs inside the planner's graph).
    """

    command: np.ndarray
    latency: float
    model: str
    weight_stats: dict = field(default_factory=dict)
    critic_costs: dict = field(default_factory=dict)
    camera_frame: bool = False
    chosen: str = ""
    choose_time: float = 0.0
    fallback: str = ""
    post_time: float = 0.0
    history_time: float = 0.0


@dataclass(frozen=True)
class RGBFrame:
    """A colour frame and what projects it onto the map.

    Attributes:
        image: RGB, (H, W, 3) uint8.
        depth: depth along the optical axis [m] of the same pixels, (H, W) (inf: no return).
        pose: world-from-camera transform (4, 4) (camera x right, y down, z forward).
        intrinsics: (fx, fy, cx, cy) [px].
    """

    image: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    intrinsics: tuple


def camera_update(terrain, state: np.ndarray, points, *, elapsed: float) -> None:
    """The map update of one depth frame: age the map, fuse the points and the vehicle footprint,
    keep the window centred on the robot (and lay the footprint again after a shift).

    Args:
        terrain: the :class:`ado_warp.terrain.TerrainMap` to update.
        state: the robot state (NX,) at the frame.
        points: world-frame depth points [m], shape (N, 3).
        elapsed: time since the previous frame [s] (0 at the first frame): the process noise
            :meth:`~ado_warp.terrain.TerrainMap.predict` adds before the frame.
    """
    terrain.predict(elapsed)
    terrain.integrate_points(points)
    terrain.integrate_footprint(state)
    if terrain.recentre(state[:2]):
        terrain.integrate_footprint(state)


class ControlStack:
    """The control cycle: map update, model choice, MPPI cycle.

    Args:
        cfg: settings (``mppi``, ``vehicle``, ``map``; ``sim.camera_rate_hz`` is the depth-frame rate).
        models: the dynamics models (a sequence, or a mapping name -> model); all are registered
            with one :class:`~ado_warp.planner.MPPIPlanner` (each gets its captured graph).
        terrain: the planner's :class:`~ado_warp.terrain.TerrainMap` (robot-centric, on ``device``).
        route: global path (P, 2) [m] from the start to the goal.
        device: Warp device of the planner (default: the terrain map's).
        chooser: picks the model of each cycle (default: :class:`FixedModel` of the first model).
        known_heights: None (plan on the camera map the depth frames build) or a function of world
            (x, y) arrays [m] -> heights [m] (NaN = unknown) that fills the whole map now and after
            every recentring (a known map; depth frames are then refused).
        camera_rate_hz: depth-frame rate [Hz] of :meth:`camera_due` (default ``cfg.sim.camera_rate_hz``).
        history_capacity: records of :attr:`history` (default: one counterfactual window
            ``ado.window_steps * mppi.dt``, one inactive-model period and :data:`HISTORY_MARGIN_S`
            at the control rate).
        semantics: a :class:`ado_warp.semantic_map.SemanticMap` (proactive ADO): each RGB frame given
            to :meth:`step` is projected onto the map's semantic layers (``terrain`` must have its
            K cluster layers), every history record gets the context of its cell (``xi_dim`` = K)
            and :attr:`context` the clusters along each new nominal (:mod:`ado_warp.context`).
        use_graph: capture each model's cycle into a graph when the planner is built (default: yes,
            on the CPU too: :class:`~ado_warp.planner.MPPIPlanner`); False launches every cycle.

    Raises:
        ValueError: no model, or two models of one name.
    """

    def __init__(
        self,
        cfg: Config,
        models: Sequence | Mapping,
        terrain,
        *,
        route,
        device=None,
        chooser: ModelChooser | None = None,
        known_heights: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        camera_rate_hz: float | None = None,
        history_capacity: int | None = None,
        semantics=None,
        use_graph: bool | None = None,
    ):
        models = list(models.values()) if isinstance(models, Mapping) else list(models)
        if not models:
            raise ValueError("models: need at least one dynamics model")
        names = [m.name for m in models]
        if len(set(names)) != len(names):
            raise ValueError(f"models: names must be distinct, got {names}")
        self.cfg = cfg
        self.terrain = terrain
        self.known_heights = known_heights
        if known_heights is not None:
            terrain.fill_from(known_heights)
        dev = wp.get_device(device if device is not None else terrain.device)
        if history_capacity is None:
            span = cfg.ado.window_steps * cfg.mppi.dt + 1.0 / cfg.ado.inactive_rate_hz + HISTORY_MARGIN_S
            history_capacity = int(math.ceil(span * cfg.mppi.rate_hz))
        self.semantics = semantics
        k = int(terrain.responsibilities.shape[0]) if semantics is not None else 1
        self.history = History(history_capacity, xi_dim=k, device=dev)
        # the record staged at a cycle's start reaches the device ring inside that cycle's graph
        pre, post = [self.history.launch_append], []
        self.context = None
        if semantics is not None:
            self.context = TerrainContext(terrain, self.history, cfg.ado.future_discount, cfg.ado.context_radius)
            post.append(self.context.update)
        self.semantic_frames = 0
        self.semantic_failures = 0
        self.planner = MPPIPlanner(cfg, models[0], terrain, device=dev, pre_cycle=pre, post_cycle=post, use_graph=use_graph,
                                   extra_readout=k + 1 if semantics is not None else 0)  # P(k | xi_future) back after the command
        for m in models[1:]:
            self.planner.add_model(m)
        self.planner.set_path(route)
        self.chooser = chooser if chooser is not None else FixedModel(names[0])
        rate = float(camera_rate_hz if camera_rate_hz is not None else cfg.sim.camera_rate_hz)
        self.camera_period = 1.0 / rate
        self.cycles = 0
        self.frames = 0
        self._next_frame = 0.0
        self._pending: dict | None = None
        self._unlaunched = False  # a staged record whose planner cycle has not run yet
        self._steps = 0  # steps started
        self._staged_step = 0  # the step count when the last record was staged
        p = self.planner
        # the warm start, noise counter and temperature a cycle starts from (restored for a rerun)
        self._saved = [(a, wp.empty_like(a)) for a in (p.nominal, p.seed, p.temperature)]

    @property
    def model_names(self) -> list[str]:
        """Names of the registered models."""
        return list(self.planner.models)

    def camera_due(self, t: float) -> bool:
        """Whether a depth frame is due at time ``t`` [s] (frame j at ``j / camera_rate_hz``; the
        first cycle at or after that time takes it). Always False on a known map."""
        return self.known_heights is None and t >= self._next_frame

    def model_index(self, name: str) -> int:
        """Index of a registered model in the library order (the first is M1)."""
        return self.model_names.index(name)

    def set_applied(self, command) -> None:
        """The command the car actually got over the last cycle (NU,), e.g. the time average of
        the held and the new command under compute latency; recorded in :attr:`history`."""
        if self._pending is None:
            raise RuntimeError("set_applied: no cycle has run since the last record")
        self._pending["command"] = np.asarray(command, dtype=np.float64).reshape(-1).copy()
        self._stage_pending()  # the record is complete: staged now, between cycles

    def flush(self) -> None:
        """Append the last cycle's record to :attr:`history` now (done by the next :meth:`step`)."""
        self._stage_pending()
        self._launch_staged()

    def _launch_staged(self) -> None:
        """Append a staged record on the device now (its planner cycle did not run)."""
        if self._unlaunched:
            self.history.launch_append()
            if self.history.device.is_cuda:  # a CPU launch has finished (and has no stream)
                wp.synchronize_stream(wp.get_stream(self.history.device))
            self._unlaunched = False

    def _stage_pending(self) -> None:
        """Stage the last cycle's record (the next planner graph appends it on the device)."""
        if self._unlaunched and self._staged_step < self._steps - 1:
            self._launch_staged()  # a cycle stopped before its planner ran: append its record first
        if self._pending is not None:
            p, self._pending = self._pending, None
            self.history.stage(p["t"], p["state"], p["command"], p["model"], p["latency_ms"])
            self._unlaunched, self._staged_step = True, self._steps

    def _semantic_update(self, rgb: RGBFrame) -> None:
        if self.semantics is None:
            raise ValueError("rgb: this stack has no semantic map (semantics=None)")
        check_image(rgb.image)
        depth = np.asarray(rgb.depth)
        if depth.shape != rgb.image.shape[:2]:
            raise ValueError(f"rgb.depth has shape {depth.shape}; the image is {rgb.image.shape[:2]}")
        try:
            self.semantics.update_image(self.terrain, rgb.image, depth, rgb.pose, rgb.intrinsics)
        except NonFiniteFeatures as e:
            self.semantic_failures += 1
            _log.warning("stack: colour frame skipped (%s); %d skipped so far", e, self.semantic_failures)
            return
        self.semantic_frames += 1

    def _run_planner(self, name: str, state: np.ndarray):
        if name != self.planner.active:
            self.planner.set_model(name)
        res = self.planner.step(state)
        self._unlaunched = False
        stats = self.planner.weight_stats()
        if not stats["min_cost"] < NONFINITE_COST:
            path = self.planner._path[:, :2]
            off = float(np.min(np.hypot(path[:, 0] - state[0], path[:, 1] - state[1])))
            raise FloatingPointError(f"no sample of model {name} had a usable rollout (min cost {stats['min_cost']:.3g}) "
                                     f"from state x = {state[0]:.6g} m, y = {state[1]:.6g} m ({off:.3g} m from the "
                                     f"global path): its command {res.command} would be meaningless")
        return res, stats

    def step(self, t: float, state, depth_points=None, rgb=None, on_command=None) -> StackOutput:
        """One cycle at time ``t`` [s] from ``state`` (NX,), with the depth frame's world points
        (N, 3) [m] when one is due (:meth:`camera_due`), else None; with a semantic map, ``rgb``
        is the same frame's :class:`RGBFrame` (or None).

        ``on_command(command)`` (optional) is called with the (2,) command as soon as it is ready,
        before the chooser's ``after_cycle`` (the orchestrator's replays): an onboard process
        publishes there, so that the counterfactual work never delays the command.

        A colour frame the semantic pipeline cannot use (non-finite features) is logged and
        skipped (counted in :attr:`semantic_failures`): the cells it would have reached stay as
        they were, unknown ground falls back to the reactive score. A frame of the wrong shape
        is an error of the driver and raises.

        The first cycle refuses a map with no known cell (the message of
        :meth:`~ado_warp.terrain.TerrainMap.check_usable`). The previous cycle's record is
        appended to :attr:`history` by this cycle's planner graph.

        Raises:
            ValueError: an empty map at the first cycle, depth points on a known map, or a chooser
                naming an unregistered model.
            FloatingPointError: MPPI produced a non-finite command, or no finite rollout, with M1 (the
                library's first model);
                whatever M1's cycle raised is raised too.
        """
        state = check_state(state)  # before the map update: a non-finite pose must not reach recentre
        self._steps += 1
        h0 = time.perf_counter()
        self._stage_pending()  # nothing to do when the driver reported the applied command (set_applied)
        history_time = time.perf_counter() - h0
        frame = depth_points is not None
        if frame:
            if self.known_heights is not None:
                raise ValueError("depth_points: this stack plans on a known map (known_heights), not on depth frames")
            camera_update(self.terrain, state, depth_points, elapsed=self.camera_period if self.frames > 0 else 0.0)
            self.frames += 1
            self._next_frame += self.camera_period
        if rgb is not None:
            self._semantic_update(rgb)
        elif self.known_heights is not None and self.terrain.recentre(state[:2]):
            self.terrain.fill_from(self.known_heights)
        if self.cycles == 0:
            self.terrain.check_usable()
        c0 = time.perf_counter()
        name = self.chooser.choose(t, state)
        choose_time = time.perf_counter() - c0
        if name not in self.planner.models:
            raise ValueError(f"model {name!r} is not registered with the planner (named by the model chooser); "
                             f"registered: {self.model_names}")
        first = self.model_names[0]
        fallback = ""
        if name != first:
            for src, dst in self._saved:
                wp.copy(dst, src)
        p0 = time.perf_counter()
        try:
            res, stats = self._run_planner(name, state)
        except Exception as e:  # a non-finite command (FloatingPointError) or a model that raised
            lost = time.perf_counter() - p0  # the failed cycle's time counts towards this cycle's latency
            if name == first:
                raise
            what = "non-finite command" if isinstance(e, FloatingPointError) else f"raised {type(e).__name__}"
            fallback = f"{name}: {what} ({e}); cycle rerun with {first}"
            _log.warning("stack: %s", fallback)
            exclude = getattr(self.chooser, "exclude", None)
            if exclude is not None:
                exclude(name, what)
            for src, dst in self._saved:
                wp.copy(src, dst)
            res, stats = self._run_planner(first, state)
            res.latency += lost
        observe = getattr(self.chooser, "observe", None)
        if observe is not None and not fallback:
            observe(self.planner.active, res.latency)
        self.cycles += 1
        q0 = time.perf_counter()  # the command is ready: what follows is off the critical path
        self._pending = {"t": float(t), "state": state.copy(), "command": res.command.copy(),
                         "model": self.model_index(self.planner.active), "latency_ms": res.latency * 1e3}
        if on_command is not None:
            on_command(res.command.copy())
        after = getattr(self.chooser, "after_cycle", None)
        if after is not None:
            after(float(t))
        post_time = time.perf_counter() - q0
        return StackOutput(
            command=res.command,
            latency=res.latency,
            model=self.planner.active,
            weight_stats=stats,
            critic_costs=self.planner.critic_costs(),
            camera_frame=frame,
            chosen=name,
            choose_time=choose_time,
            fallback=fallback,
            post_time=post_time,
            history_time=history_time,
        )
