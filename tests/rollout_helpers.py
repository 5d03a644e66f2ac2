"""Helpers shared by the model tests (not a test module)."""

import numpy as np
import warp as wp

from ado_warp.config import MapConfig, VehicleConfig
from ado_warp.data_io import bilinear_heights
from ado_warp.state import NX, PITCH, ROLL, VX, VY, WZ, X, Y, YAW, Z
from ado_warp.terrain import TerrainMap


def planar_path(x0, controls, veh, dt):
    """float64 planar bicycle of M1 (axle-midpoint origin, kinematic slip, midpoint heading rule,
    steer clamped): (K, H, 6) x, y, yaw, vx, vy, wz after each step of ``controls`` (K, H, NU)."""
    K, H, _ = controls.shape
    out = np.zeros((K, H, 6))
    for k in range(K):
        x, y, yaw = float(x0[X]), float(x0[Y]), float(x0[YAW])
        for t in range(H):
            v, d = (float(c) for c in controls[k, t])
            d = np.clip(d, -veh.max_steer, veh.max_steer)
            beta = np.arctan(0.5 * np.tan(d))
            vx, vy, wz = v * np.cos(beta), v * np.sin(beta), v * np.cos(beta) * np.tan(d) / veh.wheelbase
            ym = yaw + 0.5 * wz * dt
            x += (np.cos(ym) * vx - np.sin(ym) * vy) * dt
            y += (np.sin(ym) * vx + np.cos(ym) * vy) * dt
            yaw += wz * dt
            out[k, t] = [x, y, yaw, vx, vy, wz]
    return out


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


# --------------------------------------------------------------------------- shipped weights, full horizon


def rough_terrain(rng, relief=0.25):
    """Rough but drivable random relief: 12 random plane waves of 0.4..2.5 m wavelength, ``relief`` [m]
    peak to peak, on a 6.4 m map at 0.05 m. (On the cell-scale white noise of ``random_terrain`` the
    trained models amplify float32 round-off to ~1e-2 in 30 steps: float32 and float64 torch rollouts
    differ that much too, so that terrain tests the model's sensitivity, not the Warp port.)"""
    m = TerrainMap(MapConfig(size=6.4, resolution=0.05), VehicleConfig(), centre=(0.0, 0.0), device="cpu")
    g = (np.arange(m.n) - m.n / 2) * 0.05
    gx, gy = np.meshgrid(g, g)
    h = np.zeros((m.n, m.n))
    for _ in range(12):
        wavelength, heading, phase = rng.uniform(0.4, 2.5), rng.uniform(0, np.pi), rng.uniform(0, 2 * np.pi)
        h += rng.uniform(0.3, 1.0) * np.sin(2 * np.pi / wavelength * (np.cos(heading) * gx + np.sin(heading) * gy) + phase)
    m.set_heights((h * relief / np.ptp(h)).astype(np.float32))
    return m


def realistic_starts(rng, terrain, k):
    """(K, NX) start states as the car drives: on the ground (z = terrain + ride height), small tilt,
    forward speed 0.3..1.5 m/s with some side slip and yaw rate, anywhere in the inner 3 m x 3 m."""
    x0 = np.zeros((k, NX), np.float32)
    x0[:, X], x0[:, Y] = rng.uniform(-1.5, 1.5, k), rng.uniform(-1.5, 1.5, k)
    ground = bilinear_heights(terrain.heights.numpy(), terrain.origin, terrain.resolution, x0[:, X], x0[:, Y])
    x0[:, Z] = ground + VehicleConfig().ride_height
    x0[:, ROLL], x0[:, PITCH] = rng.normal(0.0, 0.05, k), rng.normal(0.0, 0.05, k)
    x0[:, YAW] = rng.uniform(-np.pi, np.pi, k)
    x0[:, VX], x0[:, VY], x0[:, WZ] = rng.uniform(0.3, 1.5, k), rng.normal(0.0, 0.05, k), rng.normal(0.0, 0.2, k)
    return x0


def smooth_controls(rng, k, h):
    """(K, H, NU) commands as MPPI sends them: a speed random walk in [-1, 2] m/s, steering in [-0.5, 0.5] rad."""
    speed = np.clip(rng.uniform(0.3, 1.5, (k, 1)) + np.cumsum(rng.normal(0.0, 0.15, (k, h)), axis=1), -1.0, 2.0)
    steer = np.clip(np.cumsum(rng.normal(0.0, 0.08, (k, h)), axis=1), -0.5, 0.5)
    return np.stack([speed, steer], -1).astype(np.float32)


def torch_terrain64(terrain):
    """The map as a float64 :class:`TorchTerrain` (for a float64 reference rollout)."""
    from ado_warp.models.train import TorchTerrain

    t = TorchTerrain.from_map(terrain)
    return TorchTerrain(t.heights.double(), t.origin.double(), t.resolution.double())


# Warp float32 vs the torch mirror (float32 and float64) over 30 sequential steps with the trained
# weights: each step feeds the last state back through the network and the terrain lookups, so the
# ~1e-7 round-off of one step compounds. Observed after 30 steps on this terrain (7 seeds, every
# impl): <= 1.3e-5 (M2), 1.4e-5 (M3); float32 torch vs float64 torch: the same order. 3e-4 is round-off with a wide
# margin; 1% on the output layer's weights moves the 30-step states by 0.1..0.4.
ATOL_H30 = 3e-4
H30 = 30


def cpu_rollouts_at_h30(rng, *models, k=6):
    """The same k realistic starts and smooth H = 30 controls on a rough map through each model (CPU)."""
    terrain = rough_terrain(rng)
    x0 = realistic_starts(rng, terrain, k)
    controls = smooth_controls(rng, k, H30)
    return [warp_rollout(m, x0, controls, terrain, "cpu") for m in models]
