"""Shared helpers of the course generators: the cell grid, smooth random fields and rounded rocks.

Used by :mod:`ado_warp.courses` (mixed, transition and flat courses) and
:mod:`ado_warp.terrain_courses` (the data set's single-class courses). Plain NumPy; the blur is the
one of the route search (:func:`ado_warp.routes._blur`), so relief and drivability smooth alike.
"""

from __future__ import annotations

import math

import numpy as np

from ado_warp.routes import _blur

__all__ = ["grid", "smooth_noise", "bump", "scatter_bumps"]


def grid(size: float, resolution: float) -> tuple[np.ndarray, np.ndarray, int]:
    """World X, Y of the cell centres, shape (n, n), for a square course of side ``size``.

    Args:
        size: side of the square course [m], > 0.
        resolution: cell side [m], in (0, size / 2].

    Returns:
        ``(X, Y, n)``: X and Y [m], float64, shape (n, n) (``X[i, j] = j * resolution``,
        ``Y[i, j] = i * resolution``), and ``n = round(size / resolution) + 1``.

    Raises:
        ValueError: ``size`` or ``resolution`` is out of range (names it).
    """
    if not (np.isfinite(size) and size > 0):
        raise ValueError(f"size = {size!r} must be > 0 m")
    if not (np.isfinite(resolution) and 0 < resolution <= size / 2):
        raise ValueError(f"resolution = {resolution!r} must lie in (0, size / 2] m")
    n = int(round(size / resolution)) + 1
    xs = np.arange(n, dtype=np.float64) * resolution
    X, Y = np.meshgrid(xs, xs)
    return X, Y, n


def smooth_noise(rng: np.random.Generator, n: int, sigma_cells: float) -> np.ndarray:
    """Zero-mean, unit-std smooth random field, shape (n, n).

    Args:
        rng: random generator; draws ``n * n`` standard normals.
        n: side of the field [cells].
        sigma_cells: Gaussian blur standard deviation [cells].

    Returns:
        float64 array (n, n), mean 0 and std 1 (all zero if the blurred field is constant).
    """
    f = _blur(rng.standard_normal((n, n)), sigma_cells)
    f -= f.mean()
    std = f.std()
    return f / std if std > 0 else f


def bump(X: np.ndarray, Y: np.ndarray, cx: float, cy: float, radius: float, height: float) -> np.ndarray:
    """A rounded rock: ``height * (1 - (r / radius)^2)^0.75`` inside ``radius``, 0 outside.

    Args:
        X, Y: world coordinates of the cells [m], same shape.
        cx, cy: rock centre [m].
        radius: rock radius [m], > 0.
        height: rock height at its centre [m].

    Returns:
        Heights [m], the shape of ``X``.
    """
    r2 = ((X - cx) ** 2 + (Y - cy) ** 2) / radius**2
    return height * np.clip(1.0 - r2, 0.0, None) ** 0.75


def scatter_bumps(rng: np.random.Generator, X: np.ndarray, Y: np.ndarray, cells: np.ndarray, count: int,
                  radius: tuple[float, float], height: tuple[float, float], resolution: float,
                  out: np.ndarray, *, jitter: bool = False) -> None:
    """Add ``count`` rocks (:func:`bump`) centred on random ``cells`` (flat indices into X) to ``out``
    (the maximum of overlapping rocks), radius and height uniform in the given ranges [m];
    ``jitter`` moves each centre by up to half a cell. Draws, in order: the cells, then per rock
    radius, height (and the two jitters)."""
    nx = X.shape[1]
    for c in rng.choice(cells, size=count):
        iy, ix = divmod(int(c), nx)
        r, h = rng.uniform(*radius), rng.uniform(*height)
        w = int(math.ceil(r / resolution)) + 1
        sl = (slice(max(iy - w, 0), iy + w + 1), slice(max(ix - w, 0), ix + w + 1))
        cx, cy = X[iy, ix], Y[iy, ix]
        if jitter:
            cx = cx + rng.uniform(-0.5, 0.5) * resolution
            cy = cy + rng.uniform(-0.5, 0.5) * resolution
        out[sl] = np.maximum(out[sl], bump(X[sl], Y[sl], cx, cy, r, h))
