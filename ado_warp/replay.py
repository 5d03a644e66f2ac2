"""Windows of recorded driving and their replay through the Warp models: the computation that the
offline evaluation (:mod:`ado_warp.evaluation`) and the orchestrator's counterfactual replay share.

:func:`collect_windows` cuts a split of the data set (:func:`ado_warp.data_io.load_split`) into
``N``-step windows (:class:`WindowSet`: true start state, recorded commands, true states after each
command, the course grid or the camera map each is replayed on, and its terrain groups);
:func:`replay` rolls a model out over them (``model.rollout``, the runtime Warp path, one start
state per row), :func:`grid_terrain` / :func:`camera_terrain` load the terrain the replay reads,
and :func:`rollout_latency` times one K x H rollout. The error of a replay is
:func:`ado_warp.metrics.trajectory_errors`; the statistics are :mod:`ado_warp.evaluation`, the
tables and plots :mod:`ado_warp.report`, the model cards :mod:`ado_warp.model_cards`. Imports:
numpy, :mod:`ado_warp.data_io`, the state layout and the terrain classes at module level; warp,
tqdm, the config and the terrain map where used.

Groups of windows (``WindowSet.groups``):

* ``class``: terrain class under the body at the window start (the paper's per-class competence
  is updated with the context at the window start, Sec. IV-B);
* ``relief``: the relief of the window's course from the course meta of its episode record
  (``relief`` of :func:`~ado_warp.terrain_courses.make_terrain_course` and mixed courses,
  ``source_relief * scale_z`` of Verti-Bench worlds, else the grid's height span), binned by
  :data:`RELIEF_BINS`;
* ``kind``: course kind (single-class terrain, mixed, Verti-Bench);
* ``rough``: rock windows or steep-relief windows (:data:`ROUGH`), and ``flat concrete``
  (concrete windows on flat courses), the groups of the library's Pareto targets.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ado_warp.data_io import windows
from ado_warp.state import NX
from ado_warp.terrain_classes import CLASSES

__all__ = [
    "HORIZON",
    "RELIEF_BINS",
    "ROUGH",
    "LATENCY_REPEATS",
    "MAP_SOURCES",
    "REPLAY_CHUNK",
    "WindowScorer",
    "WindowSet",
    "course_infos",
    "collect_windows",
    "grid_terrain",
    "camera_terrain",
    "replay",
    "rollout_latency",
]

HORIZON = 30
"""Window length N [model steps], the MPPI horizon H (4.5 s at 0.15 s)."""
RELIEF_BINS = (("flat", 0.0, 0.05), ("moderate", 0.05, 0.3), ("steep", 0.3, math.inf))
"""Relief groups (name, lower bound [m] inclusive, upper bound [m] exclusive) of a course."""
ROUGH = {"class": ("rock",), "relief": ("steep",)}
"""The rough groups: rock windows, and windows on steep-relief courses."""
LATENCY_REPEATS = 7
"""Timed rollouts per model (after a compile/warm-up run); the median is reported."""


# ----------------------------------------------------------------------------------------------
# windows and their courses


def _relief_bin(relief: float) -> str:
    for name, lo, hi in RELIEF_BINS:
        if lo <= relief < hi:
            return name
    return RELIEF_BINS[-1][0]


def _read_episode_meta(path: Path) -> list[dict]:
    """The ``/episode`` JSON records of one run file, in episode order."""
    from mcap.reader import make_reader

    out = []
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/episode"]):
            out.append(json.loads(message.data))
    return sorted(out, key=lambda e: int(e["episode"]))


def course_infos(data: dict, data_dir: str | Path | None = None) -> list[dict]:
    """Per episode of a split: course id, kind, dominant class, relief [m] and relief group.

    The relief comes from the course meta of the episode record in the run file (``data_dir``
    given and the file readable), else from the height span of the episode's grid.

    Args:
        data: a split from :func:`ado_warp.data_io.load_split`.
        data_dir: the data-set folder that ``data["episode_file"]`` is relative to.

    Returns:
        One dict per episode: ``course``, ``kind`` ("terrain", "mixed", "verti_bench" or
        "other"), ``dominant`` (class name or None), ``relief`` [m], ``relief_group``,
        ``relief_source`` ("meta" or "grid").
    """
    metas: dict[str, list[dict]] = {}
    infos = []
    for e, course in enumerate(data["episode_course"].tolist()):
        meta = None
        if data_dir is not None:
            f = str(data["episode_file"][e])
            if f not in metas:
                p = Path(data_dir) / f
                try:
                    metas[f] = _read_episode_meta(p) if p.is_file() else []
                except (OSError, ValueError, KeyError):
                    metas[f] = []
            idx = int(data["episode_index"][e])
            recs = metas[f]
            if idx < len(recs):
                meta = recs[idx].get("course_meta")
        meta = meta or {}
        gen = meta.get("generator", "")
        kind = {"make_terrain_course": "terrain", "make_mixed_course": "mixed", "load_verti_bench": "verti_bench"}.get(gen)
        if kind is None:
            kind = "terrain" if course.startswith("terrain-") else "mixed" if course.startswith("mixed") else (
                "verti_bench" if course.startswith("verti-bench") else "other")
        relief, source = None, "meta"
        if "relief" in meta:
            relief = float(meta["relief"])
        elif "source_relief" in meta and "scale_z" in meta:
            relief = float(meta["source_relief"]) * float(meta["scale_z"])
        if relief is None:
            h = data["grids"][e][0]
            relief, source = float(np.nanmax(h) - np.nanmin(h)), "grid"
        dominant = meta.get("label") if kind == "terrain" else None
        infos.append({"course": course, "kind": kind, "dominant": dominant, "relief": relief,
                      "relief_group": _relief_bin(relief), "relief_source": source})
    return infos


@dataclass
class WindowSet:
    """Windows of a split as arrays, with their course grids.

    Attributes:
        x0: true start states, shape (W, NX), float32.
        controls: recorded commands, shape (W, N, NU), float32.
        truth: recorded states after each command, shape (W, N, NX), float32.
        label: class index under the body at the window start, shape (W,).
        episode: episode id, shape (W,).
        grid: index into ``grids`` of each window's course grid, shape (W,).
        grids: distinct course grids (heights [m] (ny, nx), origin (x, y) [m], resolution [m]).
        groups: group type -> group name per window, e.g. ``groups["class"][i] = "rock"``.
        infos: per-episode course info (:func:`course_infos`).
        maps: "course" (each window on its course grid) or "camera" (each window on the camera
            map of its start, ``camera``).
        camera: the distinct camera maps of the windows (heights [m] (n, n) float32 with NaN =
            unknown, origin (x, y) [m], resolution [m]); empty for ``maps="course"``.
        camera_index: per window the index into ``camera`` of the latest map at or before its
            start, (W,) int64 (-1 for ``maps="course"``).
        camera_record: per window the record index that map was taken at, (W,) int64 (-1 for
            ``maps="course"``).
    """

    x0: np.ndarray
    controls: np.ndarray
    truth: np.ndarray
    label: np.ndarray
    episode: np.ndarray
    grid: np.ndarray
    grids: list
    groups: dict[str, np.ndarray] = field(default_factory=dict)
    infos: list = field(default_factory=list)
    maps: str = "course"
    camera: list = field(default_factory=list)
    camera_index: np.ndarray | None = None
    camera_record: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.x0)


def _grid_key(grid) -> tuple:
    h, o, r = grid
    return (h.shape, float(o[0]), float(o[1]), float(r), hash(np.ascontiguousarray(h).tobytes()))


def collect_windows(
    data: dict,
    *,
    data_dir: str | Path | None = None,
    length: int = HORIZON,
    stride: int = 1,
    max_windows: int | None = None,
    maps: str = "course",
) -> WindowSet:
    """All ``length``-step windows of a split (every ``stride`` records), optionally thinned evenly.

    Args:
        data: a split from :func:`ado_warp.data_io.load_split`.
        data_dir: its folder (for the course meta of :func:`course_infos`).
        length: window length N [steps].
        stride: records between window starts within an episode.
        max_windows: keep at most this many windows, evenly spaced over the split (deterministic).
        maps: terrain of the replay: "course" (the whole course grid) or "camera" (the latest
            recorded camera map at or before the window start, ``data["map_index"]``: the map the
            planner had then).

    Raises:
        ValueError: no window of that length in the split, an unknown ``maps``, or a window
            without a camera map.
    """
    if maps not in MAP_SOURCES:
        raise ValueError(f"maps = {maps!r}; known: {list(MAP_SOURCES)}")

    ws = list(windows(data, length, stride=stride))
    if not ws:
        raise ValueError(f"no {length}-step window in the split (episodes too short)")
    if max_windows is not None and len(ws) > max_windows:
        keep = np.unique(np.linspace(0, len(ws) - 1, max_windows).round().astype(int))
        ws = [ws[i] for i in keep]
    infos = course_infos(data, data_dir)
    grids, key_of, grid_idx = [], {}, []
    for w in ws:
        g = data["grids"][w.episode]
        k = _grid_key(g)
        if k not in key_of:
            key_of[k] = len(grids)
            grids.append(g)
        grid_idx.append(key_of[k])
    label = np.array([w.label for w in ws], np.int32)
    episode = np.array([w.episode for w in ws], np.int64)
    cls = np.array([CLASSES[i].name for i in label])
    relief = np.array([infos[e]["relief_group"] for e in episode])
    kind = np.array([infos[e]["kind"] for e in episode])
    rough = np.isin(cls, ROUGH["class"]) | np.isin(relief, ROUGH["relief"])
    groups = {
        "all": np.full(len(ws), "all"),
        "class": cls,
        "relief": relief,
        "kind": kind,
        "rough": np.where(rough, "rough", "not rough"),
        "flat concrete": np.where((cls == "concrete") & (relief == "flat"), "flat concrete", ""),
    }
    camera, camera_index, camera_record = [], np.full(len(ws), -1, np.int64), np.full(len(ws), -1, np.int64)
    if maps == "camera":
        idx = np.array([data["map_index"][w.index] for w in ws], np.int64)
        if (idx < 0).any():
            w = ws[int(np.flatnonzero(idx < 0)[0])]
            raise ValueError(f"window at record {w.index} (episode {w.episode}) has no camera map at or before its start")
        distinct, camera_index = np.unique(idx, return_inverse=True)
        camera = [(data["map_heights"][j].astype(np.float32), np.asarray(data["map_origin"][j], np.float64),
                   float(data["map_resolution"][j])) for j in distinct]
        camera_index = camera_index.astype(np.int64).reshape(-1)
        camera_record = np.asarray(data["map_record"], np.int64)[idx]
    return WindowSet(
        maps=maps,
        camera=camera,
        camera_index=camera_index,
        camera_record=camera_record,
        x0=np.stack([w.start_state for w in ws]).astype(np.float32),
        controls=np.stack([w.commands for w in ws]).astype(np.float32),
        truth=np.stack([w.states for w in ws]).astype(np.float32),
        label=label,
        episode=episode,
        grid=np.array(grid_idx, np.int64),
        grids=grids,
        groups=groups,
        infos=infos,
    )


# ----------------------------------------------------------------------------------------------
# replay and latency on the Warp models


def grid_terrain(grid, vehicle, *, device=None):
    """A :class:`ado_warp.terrain.TerrainMap` holding a whole course grid at its own resolution.

    The map is square with the grid's longer side (a non-square grid is padded with unknown cells,
    as the lookup treats ground outside a grid), its cell [0, 0] at the grid origin, so every
    lookup equals the course's own bilinear lookup.

    Args:
        grid: (heights [m] (ny, nx), origin (x, y) [m], resolution [m]).
        vehicle: a :class:`ado_warp.config.VehicleConfig`.
        device: Warp device.
    """
    from ado_warp.config import MapConfig
    from ado_warp.terrain import TerrainMap

    h, origin, res = grid
    h = np.asarray(h, np.float32)
    n = max(h.shape)
    if h.shape != (n, n):
        h = np.pad(h, ((0, n - h.shape[0]), (0, n - h.shape[1])), constant_values=np.nan)
    # size a little under n cells, so round(size / res) is n whatever the float rounding
    m = TerrainMap(MapConfig(size=(n - 0.25) * float(res), resolution=float(res)), vehicle, device=device)
    if m.n != n:
        raise ValueError(f"grid of {n} cells at {res} m gave a {m.n}-cell map")
    m.set_heights(h, origin=np.asarray(origin, np.float64))
    return m


REPLAY_CHUNK = 1024
"""Windows per batched rollout in :func:`replay` (one start state per row)."""
MAP_SOURCES = ("course", "camera")
"""Terrain sources of :func:`collect_windows` (``maps``)."""


def camera_terrain(camera, cfg_map, vehicle, *, device=None):
    """A :class:`ado_warp.terrain.TerrainMap` of ``cfg_map``'s size holding one recorded camera map.

    Args:
        camera: (heights [m] (n, n) with NaN = unknown, origin (x, y) [m], resolution [m]).
        cfg_map: the :class:`ado_warp.config.MapConfig` of the data set (its size and resolution
            give the n x n window).
        vehicle: a :class:`ado_warp.config.VehicleConfig`.
        device: Warp device.

    Raises:
        ValueError: the map's resolution or shape differs from ``cfg_map``'s.
    """
    from ado_warp.terrain import TerrainMap

    h, origin, res = camera
    m = TerrainMap(cfg_map, vehicle, centre=(0.0, 0.0), device=device)
    if abs(float(res) - m.resolution) > 1e-9 or np.shape(h) != (m.n, m.n):
        raise ValueError(f"camera map of shape {np.shape(h)} at {res} m does not fit map.size / map.resolution "
                         f"= {m.n} cells of {m.resolution} m")
    m.set_heights(np.asarray(h, np.float32), origin=np.asarray(origin, np.float64))
    return m


class WindowScorer:
    """Roll recorded windows out through one model and score them, into buffers allocated once.

    The one replay-and-score step of the project: the orchestrator's counterfactual replay
    (:class:`ado_warp.ado.ReactiveADO`, on CUDA captured in a graph), the offline sweep
    (:func:`ado_warp.sweep.replay_errors`) and the evaluation (:func:`replay`) call it. Each
    :meth:`run` is ``model.rollout`` from one start state per window with the recorded commands
    (the runtime Warp path) and, given the recorded states, the paper's discounted error e per
    window (:func:`ado_warp.kernels.competence.discounted_errors`, lambda weights from
    :func:`ado_warp.metrics.discount_weights`). It launches on the current stream and neither
    allocates nor synchronises, so it can be captured.

    Args:
        model: a Warp dynamics model (:class:`ado_warp.models.base.DynamicsModel`).
        capacity: the most windows per call (W).
        n_steps: N, model steps per window.
        lam: lambda, the discount per step of e.
        device: Warp device (default: Warp's default).

    Attributes:
        pred: predicted states (capacity, N, NX), float32; ``pred[:rows]`` after a call of ``rows``.
        e: discounted error per window [m + rad], (capacity,), float64 (NaN: a non-finite window).
    """

    def __init__(self, model, capacity: int, n_steps: int, lam: float, *, device=None):
        import warp as wp

        from ado_warp.metrics import discount_weights

        for name, v in (("capacity", capacity), ("n_steps", n_steps)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} = {v!r}: expected an integer >= 1")
        self.model, self.capacity, self.n_steps = model, int(capacity), int(n_steps)
        self.device = wp.get_device(device)
        d = self.device
        self.pred = wp.zeros((self.capacity, self.n_steps, NX), dtype=wp.float32, device=d)
        self.e = wp.zeros(self.capacity, dtype=wp.float64, device=d)
        self.weights = wp.array(discount_weights(self.n_steps, lam), dtype=wp.float64, device=d)

    def run(self, x0, controls, terrain, truth=None):
        """Replay ``rows = x0.shape[0]`` windows (Warp arrays on the scorer's device).

        Args:
            x0: start states (rows, NX), float32.
            controls: commands per model step (rows, N, NU), float32.
            terrain: the map the model reads (``heights`` and ``meta``, e.g. a TerrainMap).
            truth: recorded states after each step (rows, N, NX), float32; None = no errors.

        Returns:
            (pred, e): views of the first ``rows`` entries of :attr:`pred` and :attr:`e` (e is
            not written when ``truth`` is None).

        Raises:
            ValueError: more rows than ``capacity``.
        """
        from ado_warp.kernels import competence as ck

        rows = int(x0.shape[0])
        if not 1 <= rows <= self.capacity:
            raise ValueError(f"x0 has {rows} rows: the scorer holds 1 to {self.capacity} windows")
        pred, e = self.pred[:rows], self.e[:rows]
        self.model.rollout(x0, controls, terrain, pred)
        if truth is not None:
            ck.discounted_errors(pred, truth, self.weights, e)
        return pred, e


def replay(model, ws: WindowSet, vehicle, *, device=None, progress: bool = False, cfg_map=None) -> np.ndarray:
    """Roll the model out over every window (its own start state, commands and terrain).

    ``ws.maps == "course"``: the windows of one course grid run as batched rollouts of up to
    :data:`REPLAY_CHUNK` rows, each row from its own start state (the (K, NX) form of ``x0`` of
    the model interface). ``"camera"``: the windows sharing one camera map (the same record) run
    as one batch on that map (:func:`camera_terrain`), unknown cells as the planner meets them.

    Args:
        model: a Warp dynamics model (:class:`ado_warp.models.base.DynamicsModel`).
        ws: the windows.
        vehicle: the vehicle config (for the terrain maps).
        device: Warp device.
        progress: show a progress bar over windows.
        cfg_map: the map settings of the camera maps (default ``MapConfig()``).

    Returns:
        Predicted states (W, N, NX), float32.
    """
    import warp as wp
    from tqdm import tqdm

    d = wp.get_device(device)
    w, n = ws.controls.shape[:2]
    pred = np.zeros((w, n, NX), np.float32)
    bar = tqdm(total=w, desc=f"replay {model.name}", unit="win", disable=not progress, dynamic_ncols=True, leave=False)
    if ws.maps == "camera":
        from ado_warp.config import MapConfig

        cfg_map = cfg_map if cfg_map is not None else MapConfig()
        sets = [np.flatnonzero(ws.camera_index == c) for c in range(len(ws.camera))]
        cam = camera_terrain(ws.camera[0], cfg_map, vehicle, device=d) if ws.camera else None

        def terrain_of(rows):  # one map, refilled per camera map
            h, origin, _ = ws.camera[ws.camera_index[rows[0]]]
            cam.set_heights(h, origin=origin)
            return cam
    else:
        sets = [np.flatnonzero(ws.grid == g) for g in range(len(ws.grids))]
        terrain_of = lambda rows: grid_terrain(ws.grids[ws.grid[rows[0]]], vehicle, device=d)  # noqa: E731
    scorer = WindowScorer(model, min(REPLAY_CHUNK, max(1, w)), n, 1.0, device=d)
    for rows in sets:
        if len(rows) == 0:
            continue
        terrain = terrain_of(rows)
        for i in range(0, len(rows), REPLAY_CHUNK):
            r = rows[i : i + REPLAY_CHUNK]
            x0 = wp.array(ws.x0[r], dtype=wp.float32, device=d)
            u = wp.array(ws.controls[r], dtype=wp.float32, device=d)
            out, _ = scorer.run(x0, u, terrain)
            pred[r] = out.numpy()
            bar.update(len(r))
    bar.close()
    return pred


def rollout_latency(
    model, terrain, x0: np.ndarray, *, samples: int = 2000, horizon: int = HORIZON, repeats: int = LATENCY_REPEATS,
    device=None, seed: int = 0,
) -> dict:
    """Median wall time of one ``samples x horizon`` rollout, after a warm-up (compile) run.

    On CUDA the rollout is captured once in a CUDA graph and each timed run is
    ``wp.capture_launch`` + ``wp.synchronize_device``; on the CPU each timed run is the rollout
    call + synchronize.

    Args:
        model: a Warp dynamics model.
        terrain: the map it reads.
        x0: start state (NX,).
        samples: K.
        horizon: H [steps].
        repeats: timed runs (median reported).
        device: Warp device.
        seed: seed of the random controls (uniform within speed [-1, 2] m/s, steer [-0.5, 0.5] rad).

    Returns:
        ``median_ms``, ``min_ms``, ``times_ms`` (list), ``first_call_s`` (the warm-up, incl. compile),
        ``samples``, ``horizon``, ``graph`` (whether a CUDA graph was timed), ``device``.
    """
    import warp as wp

    d = wp.get_device(device)
    rng = np.random.default_rng(seed)
    u = np.stack([rng.uniform(-1.0, 2.0, (samples, horizon)), rng.uniform(-0.5, 0.5, (samples, horizon))], -1)
    u_wp = wp.array(u.astype(np.float32), dtype=wp.float32, device=d)
    x_wp = wp.array(np.asarray(x0, np.float32), dtype=wp.float32, device=d)
    out = wp.zeros((samples, horizon, NX), dtype=wp.float32, device=d)
    t0 = time.perf_counter()
    model.rollout(x_wp, u_wp, terrain, out)
    wp.synchronize_device(d)
    first = time.perf_counter() - t0
    graph = None
    if d.is_cuda:
        with wp.ScopedCapture(device=d) as cap:
            model.rollout(x_wp, u_wp, terrain, out)
        graph = cap.graph
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        if graph is not None:
            wp.capture_launch(graph)
        else:
            model.rollout(x_wp, u_wp, terrain, out)
        wp.synchronize_device(d)
        times.append((time.perf_counter() - t0) * 1e3)
    return {
        "median_ms": float(np.median(times)),
        "min_ms": float(np.min(times)),
        "times_ms": [round(t, 4) for t in times],
        "first_call_s": round(first, 3),
        "samples": int(samples),
        "horizon": int(horizon),
        "graph": graph is not None,
        "device": str(d),
    }
