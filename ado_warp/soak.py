"""The control cycle under stress: many :class:`~ado_warp.stack.ControlStack` cycles with seeded faults.

A soak drives one stack (one dynamics model) with a synthetic robot over a procedural course
(:func:`ado_warp.courses.make_mixed_course`): no physics engine, no camera. The robot is a
kinematic bicycle (the commanded speed reached with a 0.2 s lag, no slip) whose height, roll and
pitch follow the course's ground; each depth frame is the course's own grid cells in the camera's
view (0.4 to 3 m ahead, +-37.5 deg), subsampled to the 64 x 48 returns of the default camera,
with the range-dependent depth noise of ``cfg.sim`` on their height. An episode ends at the goal,
after 200 cycles off the course, when the robot stalls (under ``sim.stuck_distance`` in
``sim.stuck_time``) or after ``sim.max_time``; the robot then restarts at the course's start
(the planner gets the route again and its warm start is reset).

Each cycle after the first, with probability ``fault_rate``, one fault of :data:`FAULT_KINDS` is
injected (drawn uniformly, seeded), or a test passes a fixed ``schedule``:

* ``nonfinite_state``: one state entry is NaN, +inf or -inf (the robot itself is unharmed);
* ``absurd_state``: a position of 1e6 m, a speed of 1e3 m/s or an angle (rate) of 1e3 rad (/s);
* ``map_hole``: a disc of 0.2-1.0 m radius within 2 m ahead of the robot becomes unknown
  (:meth:`~ado_warp.terrain.TerrainMap.set_heights` of the published heights with NaN there; the
  other known cells keep their heights, their variance reset to one return's);
* ``empty_map``: every cell becomes unknown;
* ``dropped_frame``: the next depth frame due has no points (an empty array, or every return
  non-finite);
* ``map_edge``: the robot is teleported to within 0.05-0.5 m of the map window's edge (it drives
  on from there), so its path window and rollouts run off the map until a frame recentres it (a
  window that an absurd position moved far from the robot counts as centred on the robot).

A cycle must give a finite command or raise an *expected* error: a :data:`EXPECTED_ERRORS` type
whose message names the bad input (for a non-finite state the field, ``state.<name>``; otherwise
one of :data:`INPUT_NAMES`). Anything else (a non-finite command, another exception type, an
expected type whose message names no input) is a failure: counted in :class:`SoakReport`, and
``SoakReport.ok`` is False.

Latency is the wall time of :meth:`~ado_warp.stack.ControlStack.step` (map update, choice,
MPPI cycle: what a driver waits for) of the cycles that returned a command; memory is the host's
resident set (``/proc/self/statm``) and, on CUDA, Warp's memory pool and the device's used memory,
at the start (after the first cycle, so compilation and first allocations are behind it), at 20
points through the run and at the end.
"""

from __future__ import annotations

import json
import math
import os
import resource
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import warp as wp

from ado_warp.config import make_config
from ado_warp.courses import global_route, make_mixed_course
from ado_warp.models import REGISTRY, make_model
from ado_warp.stack import ControlStack
from ado_warp.state import NX, PITCH, ROLL, STATE_NAMES, VX, VY, WZ, X, Y, YAW, Z
from ado_warp.terrain import TerrainMap

FAULT_KINDS = ("nonfinite_state", "absurd_state", "map_hole", "empty_map", "dropped_frame", "map_edge")
"""The faults a soak injects (module docstring)."""
EXPECTED_ERRORS = (ValueError, FloatingPointError)
"""Exception types the stack's checks raise for an invalid input (anything else is a failure)."""
INPUT_NAMES = ("state.", "terrain map", "depth_points", "points", "elapsed", "heights", "from state x = ")
"""What an expected error's message must name (the bad input, or the planner's no-finite-rollout check)."""

FRAME_POINTS = 64 * 48
"""Depth returns per synthetic frame (the default camera's 64 x 48 pixels)."""
CAMERA_RANGE = (0.4, 3.0)
"""Ground seen by the synthetic camera: distance ahead of the robot [m]."""
CAMERA_HALF_FOV = math.radians(37.5)
"""Half the horizontal field of view of the synthetic camera [rad] (75 deg, ``sim.camera_fov``)."""
SPEED_LAG = 0.2
"""Time constant of the synthetic robot's speed response [s]."""
OFF_COURSE_CYCLES = 200
"""Cycles off the course after which an episode ends (4 s at 50 Hz)."""
MEMORY_SAMPLES = 20
"""Memory readings through a run (besides start and end)."""


@dataclass
class SoakReport:
    """What a soak measured (all plain data: :meth:`to_json` / :meth:`from_json` round-trip).

    Attributes:
        model: dynamics model name.
        device: Warp device.
        samples: K, MPPI samples.
        cycles: cycles run.
        seed: seed of the course, the robot's noise and the faults.
        fault_rate: probability of a fault per cycle (0 with a fixed schedule).
        commands: cycles that returned a command.
        nonfinite_commands: returned commands with a non-finite entry (must be 0).
        fallbacks: cycles the stack reran with M1.
        errors: expected errors raised, by type name: ``{"count": n, "example": message, "by_fault":
            {fault kind or "none": n}, "unfaulted": [...]}``; ``unfaulted`` holds up to 5 of those
            raised in a cycle with no fault, each ``{"cycle", "last_fault", "cycles_since", "state",
            "message"}`` (the last fault injected before it and how many cycles before; the state handed
            to the stack), to tell an error the last fault left behind from one of the cycle itself.
        unexpected: failures other than non-finite commands: ``{"count": n, "examples": [...]}``
            (each example ``{"cycle", "fault", "type", "message"}``, at most 10).
        faults: faults injected, by kind (every kind of :data:`FAULT_KINDS` present).
        latency_ms: wall time of the stack's step over the cycles with a command [ms]:
            ``p50``, ``p99``, ``p99.9``, ``max``, ``mean``.
        planner_latency_ms: the same statistics of the planner's part (``StackOutput.latency``).
        memory: ``start`` and ``end`` readings and ``samples`` through the run, each
            ``{"cycle", "host_rss_mb", "device_pool_mb", "device_used_mb"}`` (device entries None on CPU);
            ``host_peak_mb``: the peak resident set of the process; ``host_growth_after_warmup_mb``: the
            end's resident set less the first sample's (after ``cycles / 20`` cycles of warm-up).
        episodes: episodes driven (restarts at the course start + 1).
        goals: episodes that reached the goal.
        frames: depth frames the stack integrated (a frame of a cycle that raised first is handed again).
        wall_s: wall time of the run [s].
    """

    model: str
    device: str
    samples: int
    cycles: int
    seed: int
    fault_rate: float
    commands: int = 0
    nonfinite_commands: int = 0
    fallbacks: int = 0
    errors: dict = field(default_factory=dict)
    unexpected: dict = field(default_factory=lambda: {"count": 0, "examples": []})
    faults: dict = field(default_factory=lambda: {k: 0 for k in FAULT_KINDS})
    latency_ms: dict = field(default_factory=dict)
    planner_latency_ms: dict = field(default_factory=dict)
    memory: dict = field(default_factory=dict)
    episodes: int = 0
    goals: int = 0
    frames: int = 0
    wall_s: float = 0.0

    @property
    def failures(self) -> int:
        """Non-finite commands plus unexpected errors."""
        return int(self.nonfinite_commands) + int(self.unexpected["count"])

    @property
    def ok(self) -> bool:
        """No non-finite command and no unexpected error."""
        return self.failures == 0

    def to_dict(self) -> dict:
        """Plain dict (JSON-ready), with ``ok`` and ``failures`` added."""
        d = asdict(self)
        d["ok"], d["failures"] = self.ok, self.failures
        return d

    def to_json(self) -> str:
        """The report as indented JSON."""
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, d: dict) -> "SoakReport":
        """Inverse of :meth:`to_dict` (the derived ``ok`` and ``failures`` are ignored)."""
        names = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in d.items() if k in names})

    @classmethod
    def from_json(cls, text: str) -> "SoakReport":
        """Inverse of :meth:`to_json`."""
        return cls.from_dict(json.loads(text))

    def table(self) -> str:
        """A readable summary (one line per figure)."""

        def mb(v):
            return "-" if v is None else f"{v:.1f} MB"

        lat, pl = self.latency_ms, self.planner_latency_ms
        rows = [
            ("model / device / K", f"{self.model} / {self.device} / {self.samples}"),
            ("cycles", f"{self.cycles} ({self.episodes} episodes, {self.goals} at the goal, {self.frames} depth frames)"),
            ("commands issued", str(self.commands)),
            ("non-finite commands", str(self.nonfinite_commands)),
            ("fallbacks to M1", str(self.fallbacks)),
            ("faults injected", ", ".join(f"{k} {v}" for k, v in self.faults.items())),
        ]
        if self.errors:
            for name, e in sorted(self.errors.items()):
                faults = ", ".join(f"{k} {v}" for k, v in sorted(e["by_fault"].items()))
                rows.append((f"error {name}", f"{e['count']} ({faults}), e.g. {e['example'][:100]}"))
                for u in e.get("unfaulted", [])[:3]:
                    after = f"{u['cycles_since']} cycles after {u['last_fault']}" if u["last_fault"] else "no fault before"
                    rows.append(("  with no fault", f"cycle {u['cycle']}, {after}: {u['message'][:80]}"))
        else:
            rows.append(("errors raised", "0"))
        rows.append(("unexpected errors", str(self.unexpected["count"])))
        for ex in self.unexpected["examples"][:3]:
            rows.append(("  unexpected", f"cycle {ex['cycle']} ({ex['fault'] or 'no fault'}): {ex['type']}: {ex['message'][:90]}"))
        if lat:
            rows.append(("step latency p50/p99/p99.9/max", f"{lat['p50']:.2f} / {lat['p99']:.2f} / {lat['p99.9']:.2f} / {lat['max']:.2f} ms"))
        if pl:
            rows.append(("planner latency p50/p99/p99.9/max", f"{pl['p50']:.2f} / {pl['p99']:.2f} / {pl['p99.9']:.2f} / {pl['max']:.2f} ms"))
        s, e = self.memory.get("start", {}), self.memory.get("end", {})
        if s and e:
            rows.append(("host RSS start / end", f"{mb(s['host_rss_mb'])} / {mb(e['host_rss_mb'])} (peak "
                         f"{mb(self.memory.get('host_peak_mb'))}, {self.memory.get('host_growth_after_warmup_mb', 0):+.1f} MB "
                         "after warm-up)"))
            if s.get("device_used_mb") is not None:
                rows.append(("device pool start / end", f"{mb(s['device_pool_mb'])} / {mb(e['device_pool_mb'])}"))
                rows.append(("device used start / end", f"{mb(s['device_used_mb'])} / {mb(e['device_used_mb'])}"))
        rows.append(("wall time", f"{self.wall_s:.1f} s"))
        rows.append(("result", "OK" if self.ok else f"FAILED ({self.failures} failures)"))
        w = max(len(r[0]) for r in rows)
        return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def _percentiles(values) -> dict:
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return {}
    p = np.percentile(a, [50, 99, 99.9])
    return {"p50": float(p[0]), "p99": float(p[1]), "p99.9": float(p[2]), "max": float(a.max()), "mean": float(a.mean())}


def host_rss_mb() -> float:
    """Resident set size of this process [MB] (``/proc/self/statm``; elsewhere the peak from ``resource``)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return _host_peak_mb()


def _host_peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def memory_reading(device, cycle: int) -> dict:
    """Host RSS and, on CUDA, Warp's memory-pool use and the device's used memory [MB]."""
    d = wp.get_device(device)
    pool = used = None
    if d.is_cuda:
        wp.synchronize_device(d)
        if wp.is_mempool_enabled(d):
            pool = wp.get_mempool_used_mem_current(d) / 2**20
        used = (d.total_memory - d.free_memory) / 2**20
    return {"cycle": int(cycle), "host_rss_mb": host_rss_mb(), "device_pool_mb": pool, "device_used_mb": used}


def error_names_input(err: BaseException, fault: str, detail: str) -> bool:
    """Whether an expected-type error's message names the bad input of the cycle.

    A non-finite state must be named by its field (``state.<name>``, the field of ``detail``);
    any other error must name one of :data:`INPUT_NAMES`.
    """
    msg = str(err)
    if fault == "nonfinite_state":
        return f"state.{detail}" in msg
    return any(n in msg for n in INPUT_NAMES)


class _Robot:
    """The synthetic robot on a course: a kinematic bicycle whose z, roll and pitch follow the ground."""

    def __init__(self, course, cfg):
        self.course = course
        self.cfg = cfg
        self.state = np.zeros(NX)
        ny, nx = course.heights.shape
        ix, iy = np.meshgrid(np.arange(nx), np.arange(ny))
        self._cx = (course.origin[0] + ix * course.resolution).ravel()
        self._cy = (course.origin[1] + iy * course.resolution).ravel()
        self._cz = course.heights.ravel().astype(np.float64)
        self.reset()

    def reset(self) -> None:
        x, y, yaw = self.course.start
        self.state[:] = 0.0
        self.state[[X, Y, YAW]] = x, y, yaw
        self._ground()

    def _ground(self) -> None:
        """z, roll and pitch from the course under the pose (central differences over 0.15 m)."""
        s, c = self.state, self.course
        x, y, yaw = s[X], s[Y], s[YAW]
        d = 0.15
        cf, sf = math.cos(yaw), math.sin(yaw)
        fwd = (c.height_at(x + d * cf, y + d * sf) - c.height_at(x - d * cf, y - d * sf)) / (2 * d)
        left = (c.height_at(x - d * sf, y + d * cf) - c.height_at(x + d * sf, y - d * cf)) / (2 * d)
        s[PITCH] = -math.atan(fwd)  # positive = nose down (the footprint kernel's a = -tan(pitch))
        s[ROLL] = math.atan(left * math.cos(s[PITCH]))  # b = tan(roll) / cos(pitch)
        s[Z] = c.height_at(x, y) + self.cfg.vehicle.ride_height

    def move(self, command, dt: float) -> None:
        s = self.state
        v, steer = float(command[0]), float(command[1])
        s[VX] += (v - s[VX]) * min(1.0, dt / SPEED_LAG)
        s[WZ] = s[VX] * math.tan(steer) / self.cfg.vehicle.wheelbase
        s[VY] = 0.0
        s[X] += s[VX] * math.cos(s[YAW]) * dt
        s[Y] += s[VX] * math.sin(s[YAW]) * dt
        s[YAW] = math.remainder(s[YAW] + s[WZ] * dt, 2 * math.pi)
        self._ground()

    def on_course(self) -> bool:
        return self.course.contains(self.state[X], self.state[Y])

    def depth_points(self, rng: np.random.Generator) -> np.ndarray:
        """World points (N, 3) [m] of the course cells in the camera's view, with depth noise."""
        s = self.state
        dx, dy = self._cx - s[X], self._cy - s[Y]
        fwd = math.cos(s[YAW]) * dx + math.sin(s[YAW]) * dy
        left = -math.sin(s[YAW]) * dx + math.cos(s[YAW]) * dy
        r = np.hypot(fwd, left)
        seen = np.flatnonzero((r >= CAMERA_RANGE[0]) & (r <= CAMERA_RANGE[1]) & (np.abs(np.arctan2(left, fwd)) <= CAMERA_HALF_FOV))
        if seen.size > FRAME_POINTS:
            seen = rng.choice(seen, FRAME_POINTS, replace=False)
        sim = self.cfg.sim
        std = sim.depth_noise_base + sim.depth_noise_quadratic * r[seen] ** 2
        z = self._cz[seen] + rng.normal(0.0, 1.0, seen.size) * std
        return np.column_stack([self._cx[seen], self._cy[seen], z])


def _absurd(state: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, str]:
    s = state.copy()
    group = int(rng.integers(3))
    sign = float(rng.choice([-1.0, 1.0]))
    if group == 0:
        i = int(rng.choice([X, Y, Z]))
        s[i] = sign * 1e6
    elif group == 1:
        i = int(rng.choice([VX, VY]))
        s[i] = sign * 1e3
    else:
        i = int(rng.choice([ROLL, PITCH, YAW, WZ]))
        s[i] = sign * 1e3
    return s, f"{STATE_NAMES[i]} = {s[i]:g}"


def soak(
    model: str,
    cycles: int,
    *,
    device=None,
    samples: int | None = None,
    seed: int = 0,
    fault_rate: float = 0.05,
    progress: bool = True,
    schedule: dict[int, str] | None = None,
) -> SoakReport:
    """Run ``cycles`` control cycles of one model with seeded random faults and report.

    Args:
        model: registered model name ("m1", "m2", "m3").
        cycles: control cycles to run (>= 1); the first is never faulted.
        device: Warp device (default: Warp's default device).
        samples: K, MPPI samples (default ``mppi.samples`` of the default config, 2000).
        seed: seed of the course (:func:`~ado_warp.courses.make_mixed_course`), the robot's noise
            and the fault draws.
        fault_rate: probability of one fault per cycle, in [0, 1].
        progress: show a tqdm bar over the cycles.
        schedule: test-only fixed faults {cycle: kind} replacing the random draws (``fault_rate``
            is then unused and reported as 0); a ``dropped_frame`` on a cycle with no frame due
            applies to the next frame.

    Returns:
        The :class:`SoakReport`.

    Raises:
        ValueError: an argument is out of range or names an unknown model or fault kind.
    """
    from tqdm import tqdm

    if model not in REGISTRY:
        raise ValueError(f"model = {model!r}: expected one of {sorted(REGISTRY)}")
    if isinstance(cycles, bool) or not isinstance(cycles, (int, np.integer)) or cycles < 1:
        raise ValueError(f"cycles = {cycles!r}: expected an integer >= 1")
    if not (isinstance(fault_rate, (int, float)) and 0.0 <= fault_rate <= 1.0):
        raise ValueError(f"fault_rate = {fault_rate!r}: expected a probability in [0, 1]")
    if schedule is not None:
        bad = {c: k for c, k in schedule.items() if k not in FAULT_KINDS}
        if bad:
            raise ValueError(f"schedule: unknown fault kinds {bad}; known: {list(FAULT_KINDS)}")
        fault_rate = 0.0
    cfg = make_config(mppi={} if samples is None else {"samples": int(samples)})
    dev = str(wp.get_device(device))
    rng = np.random.default_rng(seed)
    course = make_mixed_course(seed)
    route = global_route(course)
    robot = _Robot(course, cfg)
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=robot.state[:2], device=dev)
    dyn = make_model(model, cfg.vehicle, dt=cfg.mppi.dt, device=dev)
    stack = ControlStack(cfg, [dyn], terrain, route=route, device=dev)
    rep = SoakReport(model=model, device=dev, samples=cfg.mppi.samples, cycles=int(cycles), seed=int(seed),
                     fault_rate=float(fault_rate), episodes=1)
    period = 1.0 / cfg.mppi.rate_hz
    goal = np.asarray(course.goal)
    stuck_cycles = int(round(cfg.sim.stuck_time / period))
    max_cycles = int(round(cfg.sim.max_time / period))
    episode_start, off_course, trail = 0, 0, [robot.state[:2].copy()]
    drop_pending = None  # variant of a dropped frame waiting for the next frame due
    # per-cycle latencies [ms] in arrays written through now, so that their pages count from the start
    latencies, planner_lat = np.full(cycles, np.nan), np.full(cycles, np.nan)
    samples_mem = []
    every = max(1, cycles // MEMORY_SAMPLES)
    t0 = time.perf_counter()
    bar = tqdm(total=cycles, desc=f"soak {model} K={cfg.mppi.samples}", unit="cycle", disable=not progress, dynamic_ncols=True)

    def unexpected(c, fault, err_type, message):
        rep.unexpected["count"] += 1
        if len(rep.unexpected["examples"]) < 10:
            rep.unexpected["examples"].append({"cycle": int(c), "fault": fault, "type": err_type, "message": str(message)[:400]})

    last_fault = ("", -1)  # (kind, cycle) of the last fault injected
    kind = ""
    for c in range(cycles):
        t = c * period
        if kind:
            last_fault = (kind, c - 1)
        kind = ""
        if c > 0:
            if schedule is not None:
                kind = schedule.get(c, "")
            elif rng.random() < fault_rate:
                kind = FAULT_KINDS[int(rng.integers(len(FAULT_KINDS)))]
        state = robot.state.copy()
        detail = ""
        if kind == "nonfinite_state":
            i = int(rng.integers(NX))
            state[i] = float(rng.choice([math.nan, math.inf, -math.inf]))
            detail = STATE_NAMES[i]
        elif kind == "absurd_state":
            state, detail = _absurd(state, rng)
        elif kind == "map_hole":
            h = terrain.heights_numpy()
            a = rng.uniform(-CAMERA_HALF_FOV, CAMERA_HALF_FOV) + robot.state[YAW]
            d = rng.uniform(0.0, 2.0)
            cx, cy = robot.state[X] + d * math.cos(a), robot.state[Y] + d * math.sin(a)
            radius = rng.uniform(0.2, 1.0)
            ij = np.arange(terrain.n) * terrain.resolution
            gx, gy = np.meshgrid(terrain.origin[0] + ij, terrain.origin[1] + ij)
            h[(gx - cx) ** 2 + (gy - cy) ** 2 <= radius**2] = np.nan
            terrain.set_heights(h)
            detail = f"r = {radius:.2f} m at ({cx:.2f}, {cy:.2f})"
        elif kind == "empty_map":
            terrain.set_heights(np.full((terrain.n, terrain.n), np.nan, dtype=np.float32))
        elif kind == "dropped_frame":
            drop_pending = "empty" if rng.random() < 0.5 else "nonfinite"
        elif kind == "map_edge":
            a = rng.uniform(-math.pi, math.pi)
            half = (terrain.n - 1) / 2 * terrain.resolution
            reach = half - rng.uniform(0.05, 0.5)
            # the edge of the window, or, where an absurd position moved the window away from the
            # robot, of the window as it would be centred on the robot (never to the absurd place)
            centre = terrain.centre
            if np.max(np.abs(robot.state[:2] - centre)) > half:
                centre = robot.state[:2].copy()
            robot.state[X] = centre[0] + reach * math.cos(a)
            robot.state[Y] = centre[1] + reach * math.sin(a)
            robot._ground()
            state = robot.state.copy()
            trail = [state[:2].copy()]
            detail = f"to ({state[X]:.2f}, {state[Y]:.2f})"
        if kind and kind != "dropped_frame":
            rep.faults[kind] += 1
        points = None
        if stack.camera_due(t):
            if drop_pending is not None:
                rep.faults["dropped_frame"] += 1
                points = np.zeros((0, 3)) if drop_pending == "empty" else np.full((FRAME_POINTS, 3), np.nan)
                if not kind:
                    kind, detail = "dropped_frame", drop_pending
                drop_pending = None
            else:
                points = robot.depth_points(rng)
        command = np.zeros(2)  # on an error the driver stops the car
        s0 = time.perf_counter()
        try:
            out = stack.step(t, state, points)
        except EXPECTED_ERRORS as e:
            if error_names_input(e, kind, detail):
                entry = rep.errors.setdefault(type(e).__name__, {"count": 0, "example": str(e)[:400], "by_fault": {},
                                                                 "unfaulted": []})
                entry["count"] += 1
                entry["by_fault"][kind or "none"] = entry["by_fault"].get(kind or "none", 0) + 1
                if not kind and len(entry["unfaulted"]) < 5:
                    entry["unfaulted"].append({"cycle": c, "last_fault": last_fault[0], "cycles_since": c - last_fault[1],
                                               "state": state.tolist(), "message": str(e)[:400]})
            else:
                unexpected(c, kind, type(e).__name__, f"message names no input: {e}")
        except Exception as e:  # noqa: BLE001 - a crash deep in a kernel or a host bug: the failure counted
            unexpected(c, kind, type(e).__name__, e)
        else:
            wall = time.perf_counter() - s0
            cmd = np.asarray(out.command, dtype=np.float64)
            rep.commands += 1
            if cmd.shape != (2,) or not np.all(np.isfinite(cmd)):
                rep.nonfinite_commands += 1
                if len(rep.unexpected["examples"]) < 10:
                    rep.unexpected["examples"].append({"cycle": c, "fault": kind, "type": "non-finite command",
                                                       "message": f"command {cmd.tolist()} from state {state.tolist()}"})
            else:
                command = cmd
                latencies[c] = wall * 1e3
                planner_lat[c] = out.latency * 1e3
            rep.fallbacks += bool(out.fallback)
        if c == 0:
            rep.memory["start"] = memory_reading(dev, c)
        elif c % every == 0:
            samples_mem.append(memory_reading(dev, c))
        robot.move(command, period)
        # episode bookkeeping: restart at the goal, off the course for long, stalled, or out of time
        off_course = 0 if robot.on_course() else off_course + 1
        trail.append(robot.state[:2].copy())
        if len(trail) > stuck_cycles:
            trail.pop(0)
        at_goal = math.dist(robot.state[:2], goal) < cfg.sim.goal_tolerance
        stalled = len(trail) >= stuck_cycles and math.dist(trail[0], trail[-1]) < cfg.sim.stuck_distance
        if at_goal or off_course > OFF_COURSE_CYCLES or stalled or c - episode_start >= max_cycles:
            rep.goals += at_goal
            rep.episodes += 1
            robot.reset()
            stack.planner.set_path(route)
            stack.planner.reset()
            episode_start, off_course, trail = c + 1, 0, [robot.state[:2].copy()]
        bar.update(1)
        if c % 50 == 0:
            bar.set_postfix(failures=rep.failures, errors=sum(e["count"] for e in rep.errors.values()), refresh=False)
    bar.close()
    rep.wall_s = time.perf_counter() - t0
    rep.memory["end"] = memory_reading(dev, cycles)
    rep.memory["samples"] = samples_mem
    rep.memory["host_peak_mb"] = _host_peak_mb()
    warm = samples_mem[0] if samples_mem else rep.memory["start"]
    rep.memory["host_growth_after_warmup_mb"] = rep.memory["end"]["host_rss_mb"] - warm["host_rss_mb"]
    rep.frames = stack.frames
    rep.latency_ms = _percentiles(latencies[np.isfinite(latencies)])
    rep.planner_latency_ms = _percentiles(planner_lat[np.isfinite(planner_lat)])
    return rep


__all__ = ["FAULT_KINDS", "EXPECTED_ERRORS", "INPUT_NAMES", "SoakReport", "soak", "host_rss_mb", "memory_reading",
           "error_names_input"]
