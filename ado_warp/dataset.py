"""The dynamics data set: the MuJoCo car driven on many courses, one MCAP file per run.

Used to train and evaluate the learned models M2 and M3 (paper Sec. V-B2, V-B3) at the model step
``dt = cfg.mppi.dt`` (0.15 s).

Courses, splits and runs are planned by :mod:`ado_warp.dataset_plan` (:func:`data_courses`,
:func:`assign_splits`, :func:`plan_runs`; re-exported here); this module drives the runs.

Runs (:func:`generate`): each run drives one course for ``steps`` model steps in episodes. An
episode starts from a fresh :meth:`World.reset` and ends at rollover, off_map, stuck, goal, when
the body comes within ``EDGE_MARGIN`` of the course edge (outcome "edge": beyond it a wheel may
leave the heightfield, which is no terrain interaction), at ``episode_steps`` ("timeout"), when
the run's step budget is spent ("budget") or if MPPI returns a non-finite command
("planner_error"). Every recorded step up to the end is valid data (a stuck or rolled car's too).
A step applies one command for exactly ``dt`` (zero-order hold), under one of two policies:

* ``explore``: smooth random commands (:class:`ExplorePolicy`) from a random drivable start;
* ``mppi``: the control stack (:class:`ado_warp.stack.ControlStack`) with M1 following the course route
  (:func:`ado_warp.courses.global_route`), replanning once per ``dt`` (``rate_hz = 1 / dt``, so the
  warm start shifts by one step). Its map is the ground truth, not the depth camera: each cell of
  the robot-centric window is filled by :func:`bilinear_heights` of the course (NaN off the
  course; the stack's known map), which is enough to produce realistic closed-loop driving for data collection. The
  camera map below is recorded beside it and never planned on.

The recorded camera map (:class:`_CameraMapper`) is built with the sim's map update
(:func:`ado_warp.stack.camera_update`): a robot-centric :class:`ado_warp.terrain.TerrainMap` on the
run's Warp device, created all-unknown at each episode start and updated at every depth-camera
frame (``sim.camera_rate_hz`` of simulated time from the episode start: ``integrate_points(
world.depth_points())``, ``integrate_footprint``, ``recentre`` and, after a shift,
``integrate_footprint`` again), without the ageing between frames (``elapsed = 0``) that
:func:`ado_warp.sim.run_sim` applies. The physics is stepped in pieces
that end at the camera frames, which leaves the driven trajectory bit-identical (the command is held
and the physics steps are the same). Every ``MAP_EVERY`` records its window is logged on ``/map``.

File layout under ``out_dir``: ``<split>/<course id>/run<NN>.mcap`` (written to a ``.tmp`` name and
renamed when complete, so an interrupted generation resumes and finished runs are skipped), in the
format of :mod:`ado_warp.data_io` (its topic table), which also reads it back (:func:`load_split`,
:func:`windows`). This module only generates.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ado_warp import dataset_plan as _plan  # its public names are re-exported (__all__)
from ado_warp.config import Config, config_to_dict, replace_in
from ado_warp.course import Course
from ado_warp.data_io import DATASET_VERSION, MAP_TOPIC, SPLITS, bilinear_heights
from ado_warp.dataset_plan import (
    DEFAULT_RELIEFS,
    POLICIES,
    SMALL_RELIEFS,
    VERTI_BENCH_RELIEF,
    CourseSpec,
    RunSpec,
    assign_splits,
    data_courses,
    plan_runs,
)
from ado_warp.state import NU, NX, X, Y, YAW
from ado_warp.terrain_classes import CLASSES, NUM_CLASSES

__all__ = [
    "MAP_EVERY",
    "GenerationReport",
    "ExplorePolicy",
    "data_config",
    "report_dict",
    "generate",
    "generate_run",
    *_plan.__all__,  # the plan's names (courses, splits, runs), re-exported
]

MAP_EVERY = 5
"""The camera map is logged at every record whose step is a multiple of this (0.75 s at 0.15 s)."""
EDGE_MARGIN = 0.55
"""An episode ends once the body origin is this close to the course edge [m]: at up to 2 m/s the
car moves 0.3 m in one step, and the wheels reach 0.22 m ahead of the origin, so every recorded
step keeps all four wheels on the terrain."""
START_MARGIN = 0.8
"""Random starts lie at least this far inside the course edge [m]."""
MAX_START_TRIES = 20
"""Starts tried before a run gives up on a further episode."""


def _course_height_fn(course: Course):
    """(X, Y) arrays [m] -> ground-truth heights [m], NaN outside the course extent."""
    xmin, xmax, ymin, ymax = course.extent

    def fn(X, Y):
        h = bilinear_heights(course.heights, course.origin, course.resolution, X, Y)
        inside = (X >= xmin) & (X <= xmax) & (Y >= ymin) & (Y <= ymax)
        return np.where(inside, h, np.nan)

    return fn


# ----------------------------------------------------------------------------------------------
# policies


class ExplorePolicy:
    """Smooth random commands, one per model step: an Ornstein-Uhlenbeck process towards random holds.

    Each channel follows ``u += theta (target - u) dt + sigma sqrt(dt) N(0, 1)`` towards a target
    held for a random time; when a new target is drawn the command jumps to it with probability
    ``jump`` (step inputs excite the transient response M2 must learn). Speed targets: uniform in
    [0.2, max_speed] with probability 0.8, reverse uniform in [min_speed, -0.2] with 0.1, stop
    with 0.1, held 0.5-3 s (theta 1.5 /s, sigma 0.3 m/s/sqrt(s)). Steering targets: uniform over
    the full range, held 0.3-2 s (theta 3 /s, sigma 0.25 rad/sqrt(s)). Both are clipped to the
    vehicle limits.

    Args:
        rng: random generator.
        vehicle: a :class:`ado_warp.config.VehicleConfig` (limits).
        dt: model step [s].
        jump: probability that a new target is applied as a step.
    """

    def __init__(self, rng: np.random.Generator, vehicle, dt: float, *, jump: float = 0.3):
        self.rng, self.v, self.dt, self.jump = rng, vehicle, float(dt), float(jump)
        self.u = np.zeros(NU)
        self._target = np.zeros(NU)
        self._hold = np.zeros(NU)

    def _draw(self, ch: int) -> None:
        rng, v = self.rng, self.v
        if ch == 0:
            p = rng.uniform()
            self._target[0] = rng.uniform(0.2, v.max_speed) if p < 0.8 else rng.uniform(v.min_speed, -0.2) if p < 0.9 else 0.0
            self._hold[0] = rng.uniform(0.5, 3.0)
        else:
            self._target[1] = rng.uniform(-v.max_steer, v.max_steer)
            self._hold[1] = rng.uniform(0.3, 2.0)
        if rng.uniform() < self.jump:
            self.u[ch] = self._target[ch]

    def __call__(self) -> np.ndarray:
        """The next command (speed [m/s], steer [rad]), shape (NU,), float64."""
        dt, rng = self.dt, self.rng
        for ch, (theta, sigma) in enumerate(((1.5, 0.3), (3.0, 0.25))):
            self._hold[ch] -= dt
            if self._hold[ch] <= 0.0:
                self._draw(ch)
            self.u[ch] += theta * (self._target[ch] - self.u[ch]) * dt + sigma * math.sqrt(dt) * rng.standard_normal()
        self.u[0] = min(max(self.u[0], self.v.min_speed), self.v.max_speed)
        self.u[1] = min(max(self.u[1], -self.v.max_steer), self.v.max_steer)
        return self.u.copy()


class _CameraMapper:
    """The planner's map of :func:`ado_warp.sim.run_sim`, built from the depth camera while a run drives.

    A :class:`ado_warp.terrain.TerrainMap` (``cfg.map``) created all-unknown around the car at
    :meth:`reset` (the episode start); camera frame ``j`` falls on the first physics step at or
    after ``j / sim.camera_rate_hz`` of simulated time and runs the sim's update sequence. The
    world is advanced with :meth:`step`, which splits the physics at the frames (the command is
    the same, so the trajectory is unchanged).

    Args:
        cfg: settings (``map``, ``vehicle``, ``sim``).
        device: Warp device of the map.
    """

    def __init__(self, cfg: Config, device: str):
        self.cfg, self.device = cfg, device
        self.timestep = float(cfg.sim.timestep)
        self.period = 1.0 / float(cfg.sim.camera_rate_hz)
        self.terrain = None
        self._substep = 0
        self._frame = 0

    def _frame_substep(self, j: int) -> int:
        """Physics steps from the episode start to camera frame ``j``: the first at or after ``j * period``."""
        return int(math.ceil(j * self.period / self.timestep - 1e-6))

    def _capture(self, world) -> None:
        from ado_warp.stack import camera_update

        # elapsed 0: the recorded camera maps of this data-set version are not aged between frames
        camera_update(self.terrain, world.state(), world.depth_points(), elapsed=0.0)
        self._frame += 1

    def reset(self, world) -> None:
        """A fresh all-unknown map centred on the car (after ``world.reset``) and camera frame 0."""
        from ado_warp.terrain import TerrainMap

        self.terrain = TerrainMap(self.cfg.map, self.cfg.vehicle, centre=world.state()[:2], device=self.device)
        self._substep = self._frame = 0
        self._capture(world)

    def step(self, world, command, duration: float) -> None:
        """``world.step(command, duration)`` in pieces ending at the camera frames, each then captured."""
        n = int(round(float(duration) / self.timestep))
        end = self._substep + n
        while True:
            nxt = self._frame_substep(self._frame)
            if nxt > end:
                break
            if nxt > self._substep:
                world.step(command, (nxt - self._substep) * self.timestep)
                self._substep = nxt
            self._capture(world)
        if end > self._substep:
            world.step(command, (end - self._substep) * self.timestep)
            self._substep = end

    def window(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The map now: heights [m] rounded to float16 (n, n) float32 with NaN, origin (2,) [m], resolution [m]."""
        t = self.terrain
        return t.heights_numpy().astype(np.float16).astype(np.float32), t.origin, t.resolution


def _mppi_stack(cfg: Config, course: Course, route: np.ndarray, start_xy, *, seed: int, target_speed: float, device: str):
    """The MPPI data driver: a :class:`ado_warp.stack.ControlStack` with M1 on a ground-truth map,
    replanning once per model step.

    The planner's map is the course itself (:func:`bilinear_heights` in the robot-centric window,
    a known map of the stack), not the camera map: the camera map of :class:`_CameraMapper` is only
    recorded.
    """
    from ado_warp.models.m1 import M1
    from ado_warp.stack import ControlStack
    from ado_warp.terrain import TerrainMap

    # its ground-truth window covers the rollouts' reach at this episode's target speed
    reach = float(target_speed) * cfg.mppi.horizon * cfg.mppi.dt
    size = max(cfg.map.size, math.ceil(2 * reach / cfg.map.resolution) * cfg.map.resolution)
    cfg = replace_in(cfg, "map", size=size)
    cfg = replace_in(cfg, "mppi", seed=int(seed) % (2**31 - 1), target_speed=float(target_speed))
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=start_xy, device=device)
    model = M1(cfg.vehicle, dt=cfg.mppi.dt, device=device)
    return ControlStack(cfg, [model], terrain, route=route, known_heights=_course_height_fn(course))


# ----------------------------------------------------------------------------------------------
# generation


DATA_TARGET_SPEEDS = (0.6, 1.8)
"""Range [m/s] of the MPPI data driver's target speed, drawn per episode."""


def data_config(cfg: Config | None = None, *, samples: int = 256) -> Config:
    """The settings of data generation: ``cfg`` (defaults if None) with MPPI replanning once per
    ``dt`` (``rate_hz = 1 / dt``) and ``samples`` MPPI samples (small, to be fast on a CPU). The
    map settings are the planner's (the camera maps of the data are the sim's)."""
    cfg = cfg if cfg is not None else Config()
    return replace_in(cfg, "mppi", samples=int(samples), rate_hz=1.0 / cfg.mppi.dt)


def _near_edge(course: Course, xy, margin: float) -> bool:
    xmin, xmax, ymin, ymax = course.extent
    return not (xmin + margin <= xy[0] <= xmax - margin and ymin + margin <= xy[1] <= ymax - margin)


def _random_start(rng: np.random.Generator, course: Course, ok: np.ndarray) -> tuple[float, float, float]:
    """A random drivable cell at least ``START_MARGIN`` inside the edge, yaw within 90 deg of the
    bearing to the course centre (so an episode does not start by driving off the course)."""
    ny, nx = ok.shape
    ys, xs = np.nonzero(ok)
    px = course.origin[0] + xs * course.resolution
    py = course.origin[1] + ys * course.resolution
    xmin, xmax, ymin, ymax = course.extent
    m = START_MARGIN
    keep = (px >= xmin + m) & (px <= xmax - m) & (py >= ymin + m) & (py <= ymax - m)
    if not keep.any():  # nothing drivable that far inside: any cell that far inside
        g = np.stack(np.meshgrid(np.arange(nx), np.arange(ny)), -1).reshape(-1, 2)
        px = course.origin[0] + g[:, 0] * course.resolution
        py = course.origin[1] + g[:, 1] * course.resolution
        keep = (px >= xmin + m) & (px <= xmax - m) & (py >= ymin + m) & (py <= ymax - m)
        if not keep.any():
            keep[:] = True
    i = int(rng.choice(np.flatnonzero(keep)))
    x, y = float(px[i]), float(py[i])
    cx, cy = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
    yaw = math.atan2(cy - y, cx - x) + rng.uniform(-0.5 * math.pi, 0.5 * math.pi)
    return x, y, math.atan2(math.sin(yaw), math.cos(yaw))


def _route_start(rng: np.random.Generator, route: np.ndarray) -> tuple[tuple[float, float, float], np.ndarray]:
    """A random point on the first 70% of the route (by arc length), facing along it, and the
    route from there on."""
    seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    q = rng.uniform(0.0, 0.7) * s[-1]
    j = min(int(np.searchsorted(s, q, side="right")) - 1, len(route) - 2)
    t = (q - s[j]) / max(seg[j], 1e-9)
    p = route[j] + t * (route[j + 1] - route[j])
    d = route[j + 1] - route[j]
    yaw = math.atan2(d[1], d[0]) + rng.normal(0.0, 0.15)
    rest = np.vstack([p[None], route[j + 1 :]])
    if len(rest) < 2 or np.linalg.norm(rest[-1] - rest[0]) < 1e-6:
        rest = route
    return (float(p[0]), float(p[1]), math.atan2(math.sin(yaw), math.cos(yaw))), rest


def generate_run(run: RunSpec, out_dir: str | Path, *, cfg: Config | None = None, device: str = "cpu") -> dict:
    """Drive one run and write it to ``out_dir / run.path`` (atomically: a ``.tmp`` file, then rename).

    Args:
        run: the run.
        out_dir: data-set folder.
        cfg: settings (default :func:`data_config`); ``cfg.mppi.dt`` is the model step.
        device: Warp device of the MPPI planner and of the camera map.

    Returns:
        A summary: ``path``, ``policy`` (after a fallback), ``steps``, ``episodes``,
        ``outcomes`` {outcome: count}, ``classes`` {class name: records}.
    """
    from ado_warp.courses import drivable_mask, global_route
    from ado_warp.mcap_log import RunLogger
    from ado_warp.provenance import run_provenance
    from ado_warp.world import World

    cfg = cfg if cfg is not None else data_config()
    dt = cfg.mppi.dt
    course = run.course.build()
    world = World(course, cfg.vehicle, cfg.sim)
    rng = np.random.default_rng(run.seed)
    policy = run.policy
    route = None
    if policy == "mppi":
        try:
            route = global_route(course)
        except ValueError:
            policy = "explore"
    ok = drivable_mask(course)
    u_lo = (cfg.vehicle.min_speed, -cfg.vehicle.max_steer)
    u_hi = (cfg.vehicle.max_speed, cfg.vehicle.max_steer)
    final = Path(out_dir) / run.path
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(final.name + ".tmp")
    meta = {
        "dataset_version": DATASET_VERSION,
        "course_id": run.course.id,
        "split": run.split,
        "run": run.index,
        "policy": policy,
        "seed": run.seed,
        "dt": dt,
        "course_spec": run.course.to_json(),
        "config": config_to_dict(cfg),
        "provenance": run_provenance(),
    }
    outcomes: dict[str, int] = {}
    class_n = np.zeros(NUM_CLASSES, np.int64)
    total, base, episode, failures = 0, 0, 0, 0
    course_meta = {k: v for k, v in course.meta.items() if k != "route"}
    mapper = _CameraMapper(cfg, device)
    with RunLogger(tmp, metadata=meta) as log:
        log.log_grid(
            0.0,
            {"elevation": course.heights, "label": course.labels.astype(np.float32)},
            course.origin,
            course.resolution,
            topic="/terrain",
        )
        while total < run.steps and failures < MAX_START_TRIES:
            # --- a start the car can begin from
            if policy == "mppi":
                start, path = (course.start, route) if episode == 0 and failures == 0 else _route_start(rng, route)
            else:
                start, path = _random_start(rng, course, ok), None
            world.reset(start)
            s = world.state()
            if world.status() is not None or _near_edge(course, s[:2], EDGE_MARGIN):
                failures += 1
                continue
            failures = 0
            ep_seed = int(rng.integers(0, 2**31 - 1))
            if policy == "mppi":
                driver = _mppi_stack(cfg, course, path, s[:2], seed=ep_seed, target_speed=rng.uniform(*DATA_TARGET_SPEEDS), device=device)
            else:
                driver = ExplorePolicy(np.random.default_rng(ep_seed), cfg.vehicle, dt)
            mapper.reset(world)
            n_max = min(run.episode_steps, run.steps - total)
            t0 = base * dt

            def record(k: int, state: np.ndarray) -> None:
                t = (base + k) * dt
                log.log_state(t, state)
                body = course.label_at(state[X], state[Y])
                log.log_json("/labels", t, {"body": body, "wheels": world.wheel_contacts()})

            record(0, s)
            outcome = "timeout" if n_max == run.episode_steps else "budget"
            steps = n_max
            for k in range(n_max):
                try:
                    u = driver.step((base + k) * dt, s).command if policy == "mppi" else driver()
                except FloatingPointError:  # MPPI produced a non-finite command: end here, keep the steps so far
                    outcome, steps = "planner_error", k
                    break
                # quantise to float32 before applying, so the logged command is exactly the applied one
                u = np.clip(np.asarray(u, np.float64), u_lo, u_hi).astype(np.float32).astype(np.float64)
                class_n[course.label_at(s[X], s[Y])] += 1
                if k % MAP_EVERY == 0:
                    h, origin, res = mapper.window()
                    log.log_grid((base + k) * dt, h, origin, res, topic=MAP_TOPIC)
                log.log_command((base + k) * dt, u)
                mapper.step(world, u, dt)
                s = world.state()
                record(k + 1, s)
                status = world.status()
                if status is None and _near_edge(course, s[:2], EDGE_MARGIN):
                    status = "edge"
                if status is not None:
                    outcome, steps = status, k + 1
                    break
            log.log_json(
                "/episode",
                t0,
                {
                    "episode": episode,
                    "policy": policy,
                    "seed": ep_seed,
                    "start": list(start),
                    "steps": steps,
                    "outcome": outcome,
                    "dt": dt,
                    "course_id": run.course.id,
                    "course": course.name,
                    "course_meta": course_meta,
                    "course_spec": run.course.to_json(),
                    "target_speed": float(driver.planner.cfg.mppi.target_speed) if policy == "mppi" else None,
                },
            )
            outcomes[outcome] = outcomes.get(outcome, 0) + 1
            total += steps
            base += steps + 1
            episode += 1
    os.replace(tmp, final)
    return {
        "path": run.path,
        "policy": policy,
        "steps": total,
        "episodes": episode,
        "outcomes": outcomes,
        "classes": {CLASSES[i].name: int(n) for i, n in enumerate(class_n) if n},
    }


@dataclass
class GenerationReport:
    """What :func:`generate` did.

    Attributes:
        out_dir: the data-set folder.
        runs: runs planned.
        written: runs written now.
        skipped: finished runs found and skipped.
        steps_written: model steps written now.
        wall_time: wall-clock time [s].
        outcomes: episode outcomes of the runs written now {outcome: count}.
        courses: courses per split {split: [course ids]}.
    """

    out_dir: str
    runs: int
    written: int
    skipped: int
    steps_written: int
    wall_time: float
    outcomes: dict = field(default_factory=dict)
    courses: dict = field(default_factory=dict)


def _worker_init() -> None:
    """Worker processes: no Warp start-up banner."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING


def _job(args) -> dict:
    run, out_dir, cfg, device = args
    return generate_run(run, out_dir, cfg=cfg, device=device)


def _warm_up(cfg: Config, device: str) -> None:
    """Compile the planner's kernels once (they are cached on disk for the worker processes)."""
    from ado_warp.courses import flat_course

    c = flat_course()
    d = _mppi_stack(cfg, c, np.array([c.start[:2], c.goal]), c.start[:2], seed=0, target_speed=1.0, device=device)
    s = np.zeros(NX)
    s[[X, Y, YAW]] = c.start
    d.step(0.0, s)


def generate(
    out_dir: str | Path,
    *,
    runs_per_course: int = 2,
    steps: int = 500,
    episode_steps: int = 200,
    seed: int = 0,
    verti_bench: str | Path | None = None,
    small: bool = False,
    samples: int = 256,
    workers: int = 1,
    device: str = "cpu",
    cfg: Config | None = None,
    progress: bool = True,
    courses: Sequence[CourseSpec] | None = None,
) -> GenerationReport:
    """Generate (or resume) a data set in ``out_dir``.

    Runs whose file exists are skipped; the others are driven (in ``workers`` processes) and
    written atomically, with a progress bar over runs.

    Args:
        out_dir: data-set folder (created).
        runs_per_course: runs per course.
        steps: model steps per run.
        episode_steps: most steps of one episode.
        seed: base seed of courses and runs.
        verti_bench: Verti-Bench data root; None or absent: no Verti-Bench worlds.
        small: the small course set (:func:`data_courses`).
        samples: MPPI samples K.
        workers: processes (1: in this process).
        device: Warp device of the MPPI planner.
        cfg: base settings (default: the defaults); see :func:`data_config`.
        progress: show the progress bar.
        courses: course specs to use instead of :func:`data_courses`.

    Returns:
        The report.
    """
    from tqdm import tqdm

    wall0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = data_config(cfg, samples=samples)
    specs = list(courses) if courses is not None else data_courses(seed=seed, small=small, verti_bench=verti_bench)
    splits = assign_splits(specs)
    runs = plan_runs(specs, splits, runs_per_course=runs_per_course, steps=steps, episode_steps=episode_steps, seed=seed)
    todo = [r for r in runs if not (out / r.path).is_file()]
    report = GenerationReport(str(out), len(runs), 0, len(runs) - len(todo), 0, 0.0)
    for s in SPLITS:
        report.courses[s] = [c.id for c in specs if splits[c.id] == s]
    (out / "courses.json").write_text(
        json.dumps(
            {"dataset_version": DATASET_VERSION, "seed": seed, "splits": splits, "courses": [c.to_json() for c in specs]},
            indent=1,
        )
    )
    bar = tqdm(total=len(runs), initial=report.skipped, desc="runs", unit="run", disable=not progress, dynamic_ncols=True)

    def done(res: dict) -> None:
        report.written += 1
        report.steps_written += res["steps"]
        for k, v in res["outcomes"].items():
            report.outcomes[k] = report.outcomes.get(k, 0) + v
        bar.set_postfix_str(f"{report.steps_written} steps", refresh=False)
        bar.update(1)

    if todo and any(r.policy == "mppi" for r in todo):
        _warm_up(cfg, device)
    jobs = [(r, str(out), cfg, device) for r in todo]
    if workers <= 1 or len(jobs) <= 1:
        for j in jobs:
            done(_job(j))
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(workers, len(jobs)), initializer=_worker_init) as pool:
            for res in pool.imap_unordered(_job, jobs):
                done(res)
    bar.close()
    report.wall_time = time.perf_counter() - wall0
    return report


def report_dict(report: GenerationReport) -> dict:
    """The report as a plain dict (for JSON)."""
    return dataclasses.asdict(report)
