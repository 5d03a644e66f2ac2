"""Training data of M2 and M3: the train and val splits as per-step records and open-loop windows.

Patches come from each episode's course grid through the runtime's bilinear lookup
(:func:`~ado_warp.models.train.nets.m3_patch` on a :class:`~ado_warp.models.train.nets.TorchTerrain`).
To batch states of many courses, the distinct course grids of a resolution are tiled into one
mosaic height grid (:class:`TerrainBank`), each grid padded with unknown (NaN) cells (the runtime's
lookup reads ground outside a grid as unknown) and every episode's x, y shifted onto its tile; the models
are invariant to that shift (M2 reads no x, y; M3 reads heights relative to the vehicle).

Camera maps: for a fraction ``m3_camera_fraction`` of the train and val records (drawn with a
seeded generator, so the choice is deterministic), the M3 patch of the per-step stages (autoencoder
and ``m3_step``) is read from the camera map the planner had at that record (``map_index`` of
:func:`ado_warp.data_io.load_split`: the latest recorded map at or before it), with its unknown
cells as at run time (0 in the patch); the other records read the course grid, so M3 learns both.
The rollout stage reads the course grids.

Augmentation: the train split is used together with its left-right mirror image
(:func:`mirror_split`, an exact symmetry of the car and the physics), which lowered M3's val error
from 0.244 to 0.236 in the rollout stage (M2 unchanged within noise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ado_warp.models.train.nets import TorchTerrain
from ado_warp.models.train.settings import TrainSettings
from ado_warp.state import NX, ROLL, X, Y, YAW

__all__ = [
    "TerrainBank",
    "StepData",
    "WindowData",
    "camera_choice",
    "load_training_data",
    "mirror_split",
    "PAD_M",
]

PAD_M = 3.0
"""Edge padding of each course grid in the mosaic [m]: beyond the patch reach (0.86 m ahead of the
body) plus the 0.55 m edge margin of the data, with room for prediction drift."""


class TerrainBank:
    """Course grids tiled into one mosaic :class:`TorchTerrain` per grid resolution.

    Args:
        splits: splits from :func:`ado_warp.data_io.load_split`; every grid of their episodes is tiled.
        pad_m: edge padding around each grid [m].

    Attributes:
        terrains: one mosaic per resolution.
        resolutions: the resolution [m] of each mosaic.
    """

    def __init__(self, splits: list[dict], *, pad_m: float = PAD_M):
        grids: dict[tuple, tuple] = {}
        for data in splits:
            for g in data["grids"].values():
                grids.setdefault(self.key(g), g)
        by_res: dict[float, list[tuple]] = {}
        for k, g in grids.items():
            by_res.setdefault(round(float(g[2]), 9), []).append((k, g))
        self.terrains: list[TorchTerrain] = []
        self.resolutions: list[float] = []
        self._place: dict[tuple, tuple[int, np.ndarray]] = {}
        for res in sorted(by_res):
            items = by_res[res]
            pad = int(math.ceil(pad_m / res))
            side = max(max(g[0].shape) for _, g in items) + 2 * pad
            cols = int(math.ceil(math.sqrt(len(items))))
            rows = int(math.ceil(len(items) / cols))
            mosaic = np.full((rows * side, cols * side), np.nan, np.float32)
            for i, (k, (h, origin, _)) in enumerate(items):
                r0, c0 = (i // cols) * side, (i % cols) * side
                ny, nx = h.shape
                tile = np.pad(np.asarray(h, np.float32), ((pad, side - ny - pad), (pad, side - nx - pad)), constant_values=np.nan)
                mosaic[r0 : r0 + side, c0 : c0 + side] = tile
                # grid cell [0, 0] lands on mosaic cell (r0 + pad, c0 + pad), whose centre is at
                # ((c0 + pad) res, (r0 + pad) res) with the mosaic origin at (0, 0)
                shift = np.array([(c0 + pad) * res - float(origin[0]), (r0 + pad) * res - float(origin[1])])
                self._place[k] = (len(self.terrains), shift)
            self.terrains.append(TorchTerrain.from_numpy(mosaic, (0.0, 0.0), res))
            self.resolutions.append(res)

    @staticmethod
    def key(grid) -> tuple:
        h, o, r = grid
        return (h.shape, float(o[0]), float(o[1]), float(r), hash(np.ascontiguousarray(h).tobytes()))

    def placement(self, data: dict) -> tuple[np.ndarray, np.ndarray]:
        """Per episode of a split: mosaic index (E,) and x, y shift [m] (E, 2)."""
        n = len(data["episode_steps"])
        idx = np.zeros(n, np.int64)
        shift = np.zeros((n, 2))
        for e in range(n):
            idx[e], shift[e] = self._place[self.key(data["grids"][e])]
        return idx, shift


def _shifted(states: np.ndarray, shift: np.ndarray) -> np.ndarray:
    out = np.array(states, np.float64)
    out[..., X] += shift[..., 0]
    out[..., Y] += shift[..., 1]
    return out.astype(np.float32)


@dataclass
class StepData:
    """Per-step records of a split, on the mosaics.

    Attributes:
        states, next_states: (N, NX) float32, x/y shifted onto the mosaic.
        controls: (N, NU) float32.
        terrain: mosaic index per record (N,).
        camera: per record the index into the camera-map list of :func:`load_training_data`
            (``camera_maps``) whose map gives the record's M3 patch, -1: the course grid (N,).
    """

    states: torch.Tensor
    controls: torch.Tensor
    next_states: torch.Tensor
    terrain: torch.Tensor
    camera: torch.Tensor

    def __len__(self) -> int:
        return len(self.states)


@dataclass
class WindowData:
    """Open-loop windows of a split, on the mosaics.

    Attributes:
        x0: start states (W, NX); controls (W, N, NU); truth (W, N, NX); terrain: mosaic index (W,).
    """

    x0: torch.Tensor
    controls: torch.Tensor
    truth: torch.Tensor
    terrain: torch.Tensor

    def __len__(self) -> int:
        return len(self.x0)


def _truncate(data: dict, max_records: int | None) -> dict:
    if max_records is None or max_records >= len(data["states"]):
        return data
    out = dict(data)
    for k in ("states", "commands", "next_states", "labels", "wheel_labels", "episode", "step", "time", "map_index"):
        out[k] = data[k][:max_records]
    return out


def mirror_split(data: dict) -> dict:
    """The split mirrored left-right (world y -> -y): an exact symmetry of the vehicle and the physics.

    States: y, roll, yaw, vy, wz change sign (x, z, pitch, vx stay); commands: the steering changes
    sign; every course grid is flipped along y with its origin moved so that world (x, -y) of the
    mirrored grid holds the height of (x, y) of the original. Training uses it to double the
    terrain and manoeuvre variety seen by M2 and M3.
    """
    from ado_warp.state import STEER, VY, WZ

    out = dict(data)
    for k in ("states", "next_states"):
        a = np.array(data[k], np.float32)
        for i in (Y, ROLL, YAW, VY, WZ):
            a[:, i] = -a[:, i]
        out[k] = a
    u = np.array(data["commands"], np.float32)
    u[:, STEER] = -u[:, STEER]
    out["commands"] = u
    flipped = {}
    grids = {}
    for e, (h, origin, res) in data["grids"].items():
        key = id(h)
        if key not in flipped:
            ny = h.shape[0]
            flipped[key] = (np.ascontiguousarray(h[::-1, :]), np.array([origin[0], -(origin[1] + (ny - 1) * res)]), res)
        grids[e] = flipped[key]
    out["grids"] = grids
    if "map_heights" in data:  # camera maps, flipped the same way (a view, no copy)
        mh = data["map_heights"]
        n = mh.shape[1] if mh.ndim == 3 else 0
        out["map_heights"] = mh[:, ::-1, :]
        o = np.asarray(data["map_origin"], np.float64)
        out["map_origin"] = np.stack([o[:, 0], -(o[:, 1] + (n - 1) * np.asarray(data["map_resolution"]))], axis=1)
    return out


def _cat(a, b):
    return type(a)(*[torch.cat([x, y]) for x, y in zip(vars(a).values(), vars(b).values())])


def camera_choice(data: dict, fraction: float, seed) -> np.ndarray:
    """Records whose M3 patch comes from their camera map: ``round(fraction * n)`` of the n records
    that have one (``map_index >= 0``), drawn without replacement by ``default_rng(seed)``; (N,) bool."""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"m3_camera_fraction = {fraction}: must be in [0, 1]")
    n_rec = len(data["states"])
    mi = np.asarray(data.get("map_index", np.full(n_rec, -1)))[:n_rec]
    have = np.flatnonzero(mi >= 0)
    pick = np.zeros(n_rec, bool)
    k = int(round(fraction * len(have)))
    if k:
        pick[np.random.default_rng(seed).choice(have, size=k, replace=False)] = True
    return pick


def _step_data(data: dict, bank: TerrainBank, camera_maps: list | None = None, pick: np.ndarray | None = None) -> StepData:
    """Step data on the mosaics; the camera maps of the ``pick``ed records are appended to
    ``camera_maps`` as (heights [m] (n, n) float16 view, origin shifted like the states (2,), resolution)."""
    idx, shift = bank.placement(data)
    ep = data["episode"]
    cam = np.full(len(ep), -1, np.int64)
    if pick is not None and pick.any():
        maps = np.asarray(data["map_index"])[: len(ep)]
        sel = np.flatnonzero(pick)
        used, inv = np.unique(maps[sel], return_inverse=True)
        base = len(camera_maps)
        for j in used:
            e = int(ep[int(data["map_record"][j])])
            camera_maps.append((data["map_heights"][j], np.asarray(data["map_origin"][j], np.float64) + shift[e],
                                float(data["map_resolution"][j])))
        cam[sel] = base + inv.reshape(-1)
    return StepData(
        torch.from_numpy(_shifted(data["states"], shift[ep])),
        torch.from_numpy(np.asarray(data["commands"], np.float32)),
        torch.from_numpy(_shifted(data["next_states"], shift[ep])),
        torch.from_numpy(idx[ep]),
        torch.from_numpy(cam),
    )


def _window_data(data: dict, bank: TerrainBank, length: int, stride: int, max_windows: int | None = None) -> WindowData:
    from ado_warp.data_io import windows

    ws = list(windows(data, length, stride=stride))
    if max_windows is not None and len(ws) > max_windows:
        keep = np.unique(np.linspace(0, len(ws) - 1, max_windows).round().astype(int))
        ws = [ws[i] for i in keep]
    if not ws:
        return WindowData(torch.zeros(0, NX), torch.zeros(0, length, 2), torch.zeros(0, length, NX), torch.zeros(0, dtype=torch.long))
    idx, shift = bank.placement(data)
    ep = np.array([w.episode for w in ws])
    return WindowData(
        torch.from_numpy(_shifted(np.stack([w.start_state for w in ws]), shift[ep])),
        torch.from_numpy(np.stack([w.commands for w in ws]).astype(np.float32)),
        torch.from_numpy(_shifted(np.stack([w.states for w in ws]), shift[ep][:, None, :])),
        torch.from_numpy(idx[ep]),
    )


def load_training_data(data_dir: str | Path, settings: TrainSettings) -> dict:
    """Train and val splits as step and window data on a shared :class:`TerrainBank`.

    Returns:
        ``bank``, ``dt``, ``train`` / ``val`` (:class:`StepData`; train with its mirror image when
        ``settings.mirror``), ``train_windows`` (stride 1, likewise; stages subsample), ``val_windows`` (``val_stride``, at most ``val_max_windows``), ``sizes``
        (records per split, records used for training with the mirror images, windows).
    """
    from ado_warp.data_io import load_split

    raw = {s: _truncate(load_split(data_dir, s), settings.max_records) for s in ("train", "val")}
    dt = float(raw["train"]["dt"])
    mirrored = mirror_split(raw["train"]) if settings.mirror else None
    bank = TerrainBank(list(raw.values()) + ([mirrored] if mirrored is not None else []))
    frac = settings.m3_camera_fraction
    picks = {s: camera_choice(raw[s], frac, [settings.seed, i]) for i, s in enumerate(("train", "val"))}
    camera_maps: list = []
    out = {
        "bank": bank,
        "dt": dt,
        "camera_maps": camera_maps,
        "train": _step_data(raw["train"], bank, camera_maps, picks["train"]),
        "val": _step_data(raw["val"], bank, camera_maps, picks["val"]),
        "train_windows": _window_data(raw["train"], bank, settings.horizon, 1),
        "val_windows": _window_data(raw["val"], bank, settings.horizon, settings.val_stride, settings.val_max_windows),
    }
    if mirrored is not None:
        out["train"] = _cat(out["train"], _step_data(mirrored, bank, camera_maps, picks["train"]))
        out["train_windows"] = _cat(out["train_windows"], _window_data(mirrored, bank, settings.horizon, 1))
    if len(out["train_windows"]) == 0 or len(out["val_windows"]) == 0:
        raise ValueError(f"{data_dir}: no {settings.horizon}-step window in the train or val split (episodes too short)")
    out["sizes"] = {
        "train_records": len(raw["train"]["states"]),
        "mirrored": bool(settings.mirror),
        "train_records_used": len(out["train"]),
        "val_records": len(out["val"]),
        "m3_camera_fraction": frac,
        "train_camera_records": int((out["train"].camera >= 0).sum()),
        "val_camera_records": int((out["val"].camera >= 0).sum()),
        "train_windows": len(out["train_windows"]),
        "val_windows": len(out["val_windows"]),
    }
    return out
