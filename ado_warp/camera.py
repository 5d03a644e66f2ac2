"""The simulated RGB-D camera of :class:`ado_warp.world.World`: ray casting, depth noise and colour.

Geometry: a pinhole of ``camera_width`` x ``camera_height`` pixels and ``camera_fov`` horizontal
field of view (square pixels), mounted ``camera_offset_x`` ahead of and ``camera_offset_z`` above
the origin of the body it rides on, tilted ``camera_pitch`` down, ray-cast (``mj_multiRay``)
against the terrain only: a triangle mesh of the course in geom group ``RAY_GROUP``
(:func:`add_ray_mesh`), the one group the rays see (the car's own geoms are in other groups).

Time-of-flight noise: each valid depth d becomes d + sigma(d) N(0, 1) along its ray, sigma(d) =
``depth_noise_base`` + ``depth_noise_quadratic`` d^2 (the quadratic axial-noise form of Fankhauser
et al. 2015, "Kinect v2 for Mobile Robot Navigation: Evaluation and Modeling"; defaults 1 mm +
1 mm/m^2 d^2, 17 mm at the 4 m range limit, the Azure Kinect DK spec's random-error bound of 17 mm
std); drawn from a NumPy generator seeded with ``sim.seed`` and restarted by
:meth:`RGBDCamera.reset`.

Colour: the same rays give each pixel the texture of the terrain class at its (noise-free) hit
point, the class of the nearest course cell as for the wheels, looked up on that class's tile in
world metres (:mod:`ado_warp.textures`: procedural, seeded with ``sim.seed``, or the photos of a
Verti-Bench folder ``sim.texture_root``), times a Lambertian shade ``AMBIENT + (1 - AMBIENT)
max(0, n . SUN_DIRECTION)`` with n the normal of the hit mesh triangle (:func:`surface_normals`)
and a fixed sun (elevation ``SUN_ELEVATION`` = 55 deg, azimuth ``SUN_AZIMUTH`` = 135 deg from +x;
flat ground gets 0.35 + 0.65 sin 55 deg = 0.882). Pixels that hit nothing within
``camera_max_range`` show ``SKY_RGB``. Sensor noise: ``sim.rgb_noise`` x N(0, 1) added to every
channel of every pixel (sky included) before rounding to 8 bits, from a generator of its own
(seeded with ``sim.seed`` and a fixed tag, restarted by :meth:`RGBDCamera.reset`), so the depth
noise stream is the same with or without colour frames.

Imports run downwards: the world imports this module, never the other way.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from ado_warp.config import SimConfig
from ado_warp.course import Course
from ado_warp.textures import Textures, load_textures, sample_texture, texture_folder

RAY_GROUP = 3
"""Geom group of the terrain ray mesh (the only group the camera's rays see)."""
_RGB_STREAM = 0x5247  # mixed into sim.seed for the RGB noise generator (apart from the depth one)

SUN_ELEVATION = 55.0
"""deg, elevation of the sun over the horizon in the RGB camera's shading."""
SUN_AZIMUTH = 135.0
"""deg, azimuth of the sun, counter-clockwise from world +x (135: towards -x, +y)."""
SUN_DIRECTION = np.array(
    [
        math.cos(math.radians(SUN_ELEVATION)) * math.cos(math.radians(SUN_AZIMUTH)),
        math.cos(math.radians(SUN_ELEVATION)) * math.sin(math.radians(SUN_AZIMUTH)),
        math.sin(math.radians(SUN_ELEVATION)),
    ]
)
"""Unit vector from the ground towards the sun (world frame)."""
AMBIENT = 0.35
"""Ambient (sky) share of the light: shade = AMBIENT + (1 - AMBIENT) max(0, n . SUN_DIRECTION)."""
SKY_RGB = (0.62, 0.74, 0.90)
"""RGB in [0, 1] of pixels whose ray hits no terrain within ``camera_max_range``."""


def add_ray_mesh(spec: mujoco.MjSpec, course: Course) -> None:
    """Add ``course`` to ``spec`` as a triangle mesh that only rays see (group ``RAY_GROUP``, no contacts).

    MuJoCo's ray test against a heightfield visits every cell in the ray's bounding box, about
    100 ms per 64 x 48 depth image on an 8 m course with 0.7 m relief; against a mesh it walks
    a bounding-volume hierarchy (about 3 ms). The mesh has a vertex at every cell centre and
    splits each cell along the same diagonal as MuJoCo's heightfield, so rays see exactly the
    surface the wheels touch.
    """
    c = course
    ny, nx = c.heights.shape
    xs = c.origin[0] + np.arange(nx) * c.resolution
    ys = c.origin[1] + np.arange(ny) * c.resolution
    X, Y = np.meshgrid(xs, ys)
    verts = np.stack([X, Y, c.heights.astype(np.float64)], axis=-1).reshape(-1, 3)
    idx = np.arange(ny * nx).reshape(ny, nx)
    a, b, cc, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate([np.stack([a, b, cc], -1).reshape(-1, 3), np.stack([a, cc, d], -1).reshape(-1, 3)])
    mesh = spec.add_mesh()
    mesh.name = "terrain_rays"
    mesh.uservert = verts.ravel().tolist()
    mesh.userface = faces.ravel().tolist()
    mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    geom = spec.worldbody.add_geom()
    geom.name = "terrain_rays"
    geom.type = mujoco.mjtGeom.mjGEOM_MESH
    geom.meshname = "terrain_rays"
    geom.contype = geom.conaffinity = 0
    geom.group = RAY_GROUP


def surface_normals(course: Course, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Upward unit normal of the terrain triangle over each world point, shape (N, 3), float64.

    The triangles are those of the ray mesh (and of MuJoCo's heightfield): cell corners at the
    course cell centres, each cell split along its diagonal from (ix, iy) to (ix + 1, iy + 1).
    Points off the course take the nearest border triangle.

    Args:
        course: the course whose heights give the triangles.
        x, y: world coordinates [m], shape (N,).
    """
    c = course
    ny, nx = c.heights.shape
    h = c.heights
    fx = (np.asarray(x, dtype=np.float64) - c.origin[0]) / c.resolution
    fy = (np.asarray(y, dtype=np.float64) - c.origin[1]) / c.resolution
    ix = np.clip(np.floor(fx).astype(np.int64), 0, nx - 2)
    iy = np.clip(np.floor(fy).astype(np.int64), 0, ny - 2)
    h00 = h[iy, ix].astype(np.float64)
    h10 = h[iy, ix + 1].astype(np.float64)  # one cell along +x
    h11 = h[iy + 1, ix + 1].astype(np.float64)
    h01 = h[iy + 1, ix].astype(np.float64)  # one cell along +y
    lower = (fx - ix) >= (fy - iy)  # triangle (00, 10, 11); else (00, 11, 01)
    gx = np.where(lower, h10 - h00, h11 - h01) / c.resolution  # dz/dx of the triangle's plane
    gy = np.where(lower, h11 - h10, h01 - h00) / c.resolution  # dz/dy
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


class RGBDCamera:
    """The depth and colour camera on one body of a MuJoCo model (see the module docstring).

    Attributes:
        course: the course the ray mesh was built from (classes and heights for the colour).
        sim: the simulation settings (camera, noise, textures, seed).
        intrinsics: pinhole (fx, fy, cx, cy) [px]; pixel (u, v) has its centre at (u, v).
        shape: (h, w) of a frame [px].
        ray_group: geom-group mask of the rays, shape (6,), uint8 (``RAY_GROUP`` only).
    """

    def __init__(self, course: Course, sim: SimConfig, model: mujoco.MjModel, data: mujoco.MjData, body: int):
        """Set up the camera on body ``body`` of ``model`` / ``data`` (which holds :func:`add_ray_mesh`).

        Raises:
            ValueError: ``sim.rgb_noise`` outside [0, 0.5]; ``sim.texture_root`` not a texture folder.
        """
        self.course, self.sim = course, sim
        self._model, self._data, self._body = model, data, body
        self.ray_group = np.zeros(6, np.uint8)  # camera rays: the terrain mesh only
        self.ray_group[RAY_GROUP] = 1
        w, h = int(sim.camera_width), int(sim.camera_height)
        fx = 0.5 * w / math.tan(math.radians(sim.camera_fov) / 2)
        self.intrinsics = (fx, fx, (w - 1) / 2.0, (h - 1) / 2.0)
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays_cam = np.stack([(u - self.intrinsics[2]) / fx, (v - self.intrinsics[3]) / fx, np.ones_like(u)], axis=-1)
        self._rays_cam = rays_cam.reshape(-1, 3)  # z = 1: distance along the ray = depth along the axis
        p = math.radians(sim.camera_pitch)
        cp, sp = math.cos(p), math.sin(p)
        # body-from-camera rotation, camera axes x right, y down, z forward (optical axis)
        self._R_body_cam = np.array([[0.0, -sp, cp], [-1.0, 0.0, 0.0], [0.0, -cp, -sp]])
        self._t_body_cam = np.array([sim.camera_offset_x, 0.0, sim.camera_offset_z])
        self._ray_dist = np.zeros(w * h)
        self._ray_ids = np.zeros(w * h, np.int32)
        self.shape = (h, w)
        noise = float(sim.rgb_noise)
        if not (math.isfinite(noise) and 0.0 <= noise <= 0.5):
            raise ValueError(f"sim.rgb_noise = {sim.rgb_noise!r} must lie in [0, 0.5] (std in units of full scale)")
        if sim.texture_root:
            texture_folder(sim.texture_root)  # a bad folder fails here, the photos load with the first frame
        self._textures: Textures | None = None
        self.reset()

    def reset(self) -> None:
        """Restart the depth and the RGB noise streams."""
        self._rng = np.random.default_rng(int(self.sim.seed))
        self._rgb_rng = np.random.default_rng(np.random.SeedSequence([int(self.sim.seed), _RGB_STREAM]))

    def pose(self) -> np.ndarray:
        """World-from-camera transform, shape (4, 4); camera axes x right, y down, z forward."""
        d = self._data
        R_wb = d.xmat[self._body].reshape(3, 3)
        T = np.eye(4)
        T[:3, :3] = R_wb @ self._R_body_cam
        T[:3, 3] = d.xpos[self._body] + R_wb @ self._t_body_cam
        return T

    def cast(self) -> tuple[np.ndarray, np.ndarray]:
        """Depth per pixel (flat, inf where no hit, with noise) and the world-from-camera transform."""
        exact, T = self.cast_exact()
        return self.depth_noise(exact), T

    def cast_exact(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free depth per pixel (flat, inf where no hit) and the world-from-camera transform."""
        T = self.pose()
        vec = self._rays_cam @ T[:3, :3].T
        mujoco.mj_multiRay(
            self._model,
            self._data,
            T[:3, 3].copy(),
            vec.ravel(),
            self.ray_group,
            1,
            -1,
            self._ray_ids,
            self._ray_dist,
            None,
            len(self._ray_dist),
            self.sim.camera_max_range,
        )
        # distances are in units of the (unnormalised) ray vectors, whose camera z is 1: depth
        depth = self._ray_dist.copy()
        depth[(self._ray_ids < 0) | (depth > self.sim.camera_max_range) | (depth < 0)] = np.inf
        return depth, T

    def depth_noise(self, exact: np.ndarray) -> np.ndarray:
        """``exact`` depths (flat) with the time-of-flight noise of the module docstring (a new array)."""
        depth = exact.copy()
        s0, s2 = self.sim.depth_noise_base, self.sim.depth_noise_quadratic
        if s0 > 0.0 or s2 > 0.0:
            # time-of-flight noise along the ray: depth d -> d + sigma(d) N(0, 1), one draw per
            # pixel and frame (drawn for every pixel, so the stream does not depend on the scene)
            noise = self._rng.standard_normal(depth.shape)
            ok = np.isfinite(depth)
            d = depth[ok]
            depth[ok] = np.maximum(d + (s0 + s2 * d * d) * noise[ok], 1e-3)
        return depth

    def depth_image(self) -> np.ndarray:
        """A new noisy depth frame [m], inf where nothing is hit within range, shape (h, w), float32."""
        depth, _ = self.cast()
        return depth.reshape(self.shape).astype(np.float32)

    def frame_points(self, depth: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """World-frame points [m] of a depth frame's valid pixels (row-major pixel order), shape (N, 3), float32.

        Args:
            depth: depth image [m], shape (h, w), inf where nothing was hit.
            pose: world-from-camera transform of the frame, shape (4, 4).

        Raises:
            ValueError: a depth image of another shape than this camera's.
        """
        depth = np.asarray(depth, np.float64)
        if depth.shape != tuple(self.shape):
            raise ValueError(f"depth has shape {depth.shape}; this camera's frames are {tuple(self.shape)}")
        d = depth.reshape(-1)
        ok = np.isfinite(d)
        T = np.asarray(pose, np.float64)
        pts_cam = self._rays_cam[ok] * d[ok, None]
        return (pts_cam @ T[:3, :3].T + T[:3, 3]).astype(np.float32)

    def depth_points(self) -> np.ndarray:
        """World-frame points [m] of a new noisy frame's valid pixels (row-major), shape (N, 3), float32."""
        depth, T = self.cast()
        ok = np.isfinite(depth)
        pts_cam = self._rays_cam[ok] * depth[ok, None]
        return (pts_cam @ T[:3, :3].T + T[:3, 3]).astype(np.float32)

    @property
    def textures(self) -> Textures:
        """The ground textures of the colour camera (loaded with the first colour frame)."""
        if self._textures is None:
            self._textures = load_textures(self.sim.texture_root, int(self.sim.seed))
        return self._textures

    def colour(self, exact: np.ndarray, T: np.ndarray) -> np.ndarray:
        """RGB image (h, w, 3) uint8 of the noise-free flat depths ``exact`` of the camera at pose ``T``."""
        c = self.course
        ny, nx = c.heights.shape
        ok = np.isfinite(exact)
        rgb = np.empty((exact.size, 3))
        rgb[:] = SKY_RGB
        pts = (self._rays_cam[ok] * exact[ok, None]) @ T[:3, :3].T + T[:3, 3]
        px, py = pts[:, 0], pts[:, 1]
        # class of the nearest course cell, as under a wheel (World._update_terrain_contact)
        ix = np.clip(np.rint((px - c.origin[0]) / c.resolution).astype(np.int64), 0, nx - 1)
        iy = np.clip(np.rint((py - c.origin[1]) / c.resolution).astype(np.int64), 0, ny - 1)
        albedo = sample_texture(self.textures, c.labels[iy, ix], px, py)
        shade = AMBIENT + (1.0 - AMBIENT) * np.maximum(surface_normals(c, px, py) @ SUN_DIRECTION, 0.0)
        rgb[ok] = albedo * shade[:, None]
        if self.sim.rgb_noise > 0.0:
            # one draw per channel and pixel, sky included, so the stream does not depend on the scene
            rgb += self.sim.rgb_noise * self._rgb_rng.standard_normal(rgb.shape)
        return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8).reshape(*self.shape, 3)

    def rgbd_frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One RGB-D frame (rgb (h, w, 3) uint8, depth (h, w) float32 [m], pose (4, 4)) of the same rays.

        The depth has its noise (the same draw as a :meth:`depth_image` call in its place).
        """
        exact, T = self.cast_exact()
        depth = self.depth_noise(exact)
        return self.colour(exact, T), depth.reshape(self.shape).astype(np.float32), T

    def rgb_image(self) -> np.ndarray:
        """A new colour frame, shape (h, w, 3), uint8; draws no depth noise."""
        exact, T = self.cast_exact()
        return self.colour(exact, T)
