"""A course: the ground-truth terrain the simulated world is built on, with start and goal.

Grid convention (shared with the terrain map and its kernels): ``heights[iy, ix]`` is the height of
the cell centred at world ``(origin[0] + ix * resolution, origin[1] + iy * resolution)``; rows run
along +y, columns along +x.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ado_warp.terrain_classes import NUM_CLASSES


@dataclass
class Course:
    """Ground-truth terrain of one course.

    Attributes:
        name: course name (shown in summaries and logs).
        heights: terrain heights [m], shape (ny, nx), float32.
        labels: terrain class per cell (:mod:`ado_warp.terrain_classes`), shape (ny, nx), int32.
        resolution: cell side [m].
        origin: world (x, y) of the centre of cell [0, 0] [m].
        start: start pose (x [m], y [m], yaw [rad]).
        goal: goal position (x [m], y [m]).
        meta: free-form description (generator settings, source files, scale used).
    """

    name: str
    heights: np.ndarray
    labels: np.ndarray
    resolution: float
    origin: tuple[float, float]
    start: tuple[float, float, float]
    goal: tuple[float, float]
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.heights = np.ascontiguousarray(self.heights, dtype=np.float32)
        self.labels = np.ascontiguousarray(self.labels, dtype=np.int32)
        if self.heights.ndim != 2 or min(self.heights.shape) < 2:
            raise ValueError(f"course {self.name!r}: heights must be a 2D grid of at least 2x2, got shape {self.heights.shape}")
        if self.labels.shape != self.heights.shape:
            raise ValueError(f"course {self.name!r}: labels shape {self.labels.shape} != heights shape {self.heights.shape}")
        if not np.all(np.isfinite(self.heights)):
            raise ValueError(f"course {self.name!r}: heights contain {int((~np.isfinite(self.heights)).sum())} non-finite values")
        bad = (self.labels < 0) | (self.labels >= NUM_CLASSES)
        if bad.any():
            raise ValueError(f"course {self.name!r}: labels must lie in [0, {NUM_CLASSES - 1}], found {np.unique(self.labels[bad])[:5]}")
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"course {self.name!r}: resolution = {self.resolution!r} must be > 0")
        for what, p in (("start", self.start[:2]), ("goal", self.goal)):
            if not self.contains(p[0], p[1]):
                raise ValueError(f"course {self.name!r}: {what} {tuple(p)} lies outside the course extent {self.extent}")
        self.origin = (float(self.origin[0]), float(self.origin[1]))
        self.start = tuple(float(v) for v in self.start)
        self.goal = tuple(float(v) for v in self.goal)

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx) cells."""
        return self.heights.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the cell centres [m]."""
        ny, nx = self.heights.shape
        x0, y0 = self.origin
        return (x0, x0 + (nx - 1) * self.resolution, y0, y0 + (ny - 1) * self.resolution)

    def contains(self, x: float, y: float) -> bool:
        """Whether world (x, y) lies inside the course extent."""
        xmin, xmax, ymin, ymax = self.extent
        return bool(xmin <= x <= xmax and ymin <= y <= ymax)

    def cell(self, x: float, y: float) -> tuple[int, int]:
        """(iy, ix) of the cell nearest to world (x, y), clamped to the grid."""
        ny, nx = self.heights.shape
        ix = int(np.clip(round((x - self.origin[0]) / self.resolution), 0, nx - 1))
        iy = int(np.clip(round((y - self.origin[1]) / self.resolution), 0, ny - 1))
        return iy, ix

    def height_at(self, x: float, y: float) -> float:
        """Bilinear ground-truth height at world (x, y) [m] (NumPy, float64; clamped at the border)."""
        ny, nx = self.heights.shape
        fx = np.clip((x - self.origin[0]) / self.resolution, 0.0, nx - 1.0)
        fy = np.clip((y - self.origin[1]) / self.resolution, 0.0, ny - 1.0)
        ix, iy = min(int(fx), nx - 2), min(int(fy), ny - 2)
        tx, ty = fx - ix, fy - iy
        h = self.heights.astype(np.float64)
        return float(
            (1 - ty) * ((1 - tx) * h[iy, ix] + tx * h[iy, ix + 1]) + ty * ((1 - tx) * h[iy + 1, ix] + tx * h[iy + 1, ix + 1])
        )

    def label_at(self, x: float, y: float) -> int:
        """Terrain class of the cell nearest to world (x, y)."""
        return int(self.labels[self.cell(x, y)])
