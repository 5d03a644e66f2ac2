"""Helpers shared by the model tests (not a test module)."""

import numpy as np
import warp as wp

from ado_warp.config import MapConfig, VehicleConfig
from ado_warp.state import NX, PITCH, ROLL, VX, VY, WZ, X, Y, YAW, Z
from ado_warp.terrain import TerrainMap


def random_controls(rng, k, h):
    """(K, H, NU) commands; steer beyond max_steer = 0.5 rad (clamped by the models) and reverse included."""
    return np.stack([rng.uniform(-0.8, 2.0, (k, h)), rng.uniform(-0.7, 0.7, (k, h))], -1).astype(np.float32)


def start_state():
    """A moving, slightly tilted start state (NX,)."""
    x0 = np.zeros(NX, np.float32)
    x0[[X, Y, Z, ROLL, PITCH, YAW, VX, VY, WZ]] = [0.1, -0.2, 0.15, 0.03, -0.02, 0.4, 0.6, 0.05, 0.1]
    return x0


def warp_rollout(model, x0, controls, terrain, device):
    """model.rollout from NumPy inputs; returns the (K, H, NX) states as NumPy."""
    out = wp.zeros((controls.shape[0], controls.shape[1], NX), dtype=wp.float32, device=device)
    model.rollout(wp.array(x0, dtype=wp.float32, device=device), wp.array(controls, dtype=wp.float32, device=device), terrain, out)
    return out.numpy()


def random_terrain(rng, device, *, holes=True):
    """Rough random relief (+-0.1 m) on a 6.4 m map at 0.05 m, with a patch of unknown cells."""
    m = TerrainMap(MapConfig(size=6.4, resolution=0.05), VehicleConfig(), centre=(0.0, 0.0), device=device)
    n = m.n
    gx, gy = np.meshgrid(np.arange(n) * 0.05, np.arange(n) * 0.05)
    h = 0.08 * np.sin(2.1 * gx) * np.cos(1.7 * gy + 0.3) + 0.03 * rng.standard_normal((n, n))
    if holes:
        h[62:70, 55:75] = np.nan
    m.set_heights(h.astype(np.float32))
    return m
