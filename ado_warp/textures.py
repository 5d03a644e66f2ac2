"""Ground textures per terrain class for the simulated RGB camera (:meth:`ado_warp.world.World.rgbd_frame`).

A texture set holds one square RGB tile per class of :mod:`ado_warp.terrain_classes`, repeated over
the ground in world metres: the texel of world (x, y) is at tile coordinates (x / tile, y / tile)
modulo 1 (image column along +x, row along +y, the course grid convention). Two sources:

* :func:`procedural_textures`: seeded procedural tiles, so every course renders without data. Each
  class has a base colour (what the surface looks like in daylight) and a class-typical pattern:
  a fine isotropic grain on concrete, grass blades (streaks along +y in two greens), fractal noise
  with scattered grains on stone dust, wind ripples on sand, cells with dark cracks on rock and
  fractal noise with dark wet patches on mud. Every pattern is periodic over the tile (built by
  filtering white noise in the Fourier domain, or on a wrapped lattice), so tiling shows no seams.
* :func:`photo_textures`: photographs of a Verti-Bench data folder (``<root>/textures/rigid/<name>/``
  and ``<root>/textures/deformable/<name>/``, files found by class and stem whatever their image
  extension), mapped to our classes by :data:`PHOTO_TEXTURES`; a class without a photo keeps its
  procedural tile (logged). A photo is not periodic, so it is mirrored into a 2 x 2 tile (seamless).

:func:`sample_texture` looks colours up for many world points at once (bilinear, wrapped).
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ado_warp.terrain_classes import CLASSES, CONCRETE, GRASS, MUD, NUM_CLASSES, ROCK, SAND, STONE_DUST

log = logging.getLogger(__name__)

TEXTURE_SIZE = 256
"""Texels per side of a tile."""
TILE_SIZE = 1.0
"""m, side of the ground square one tile covers (3.9 mm per texel at 256 texels)."""

BASE_RGB = {
    CONCRETE: (0.63, 0.63, 0.61),  # light grey cement
    GRASS: (0.27, 0.47, 0.17),  # mid green
    STONE_DUST: (0.72, 0.64, 0.52),  # pale grey-beige crushed stone
    SAND: (0.86, 0.76, 0.53),  # light yellow sand
    ROCK: (0.42, 0.40, 0.39),  # dark grey stone
    MUD: (0.36, 0.26, 0.17),  # dark brown wet soil
}
"""Mean RGB in [0, 1] of each class's procedural tile (the pattern varies about it)."""

PHOTO_TEXTURES = {
    CONCRETE: ("rigid", "concrete", "concrete1"),
    GRASS: ("rigid", "grass", "grass1"),
    STONE_DUST: ("rigid", "gravel", "gravel1"),  # fine grey-beige gravel: the look of stone dust
    SAND: ("deformable", "sand", "sand1"),
    ROCK: ("rigid", "rock", "rock2"),  # a bare rock surface (rock1 is a boulder pile)
    MUD: ("deformable", "mud", "mud1"),
}
"""Our class -> (group, Verti-Bench terrain name, file stem) of its photo under ``<root>/textures/``."""

_PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
_SEED_TAG = 0x7E47  # mixed into the seed so texture streams differ from every other use of the seed


@dataclass(frozen=True)
class Textures:
    """One RGB tile per terrain class.

    Attributes:
        images: RGB in [0, 1], shape (NUM_CLASSES, S, S, 3), float32, read-only; ``images[k, r, c]``
            is the texel at tile coordinates ((c + 0.5) / S, (r + 0.5) / S), row r along world +y.
        tile: side of the ground square one tile covers [m].
        sources: per class, "procedural" or the path of the photo it was made from.
    """

    images: np.ndarray
    tile: float
    sources: tuple[str, ...]


# ----------------------------------------------------------------------------------------------
# procedural tiles


def _band_noise(rng: np.random.Generator, n: int, fmin: float, fmax: float, beta: float = 0.0,
                stretch: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Periodic zero-mean unit-std noise, shape (n, n), float64: white noise band-passed in Fourier space.

    Args:
        rng: the generator.
        n: texels per side.
        fmin, fmax: pass band of the (stretched) radial frequency [cycles per tile].
        beta: power spectrum ~ f^-beta inside the band (0 white, 2 brown/fractal).
        stretch: (x, y) factors on the frequencies before the band test: (1, 8) keeps only waves
            that vary slowly along y, i.e. streaks along +y.
    """
    f = np.fft.fftfreq(n, 1.0 / n)
    fx, fy = np.meshgrid(f * stretch[0], f * stretch[1])
    r = np.hypot(fx, fy)
    amp = np.where((r >= fmin) & (r <= fmax), np.maximum(r, 1e-9) ** (-beta / 2.0), 0.0)
    field = np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((n, n))) * amp))
    field -= field.mean()
    return field / max(field.std(), 1e-12)


def _voronoi(rng: np.random.Generator, n: int, cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Periodic Voronoi cells of ``cells`` random sites: (cell index, F2 - F1 distance in tile units), each (n, n)."""
    sites = rng.random((cells, 2))
    c = (np.arange(n) + 0.5) / n
    px, py = np.meshgrid(c, c)
    # wrapped distance to every site (the tile repeats)
    dx = np.abs(px[..., None] - sites[:, 0])
    dy = np.abs(py[..., None] - sites[:, 1])
    dx, dy = np.minimum(dx, 1.0 - dx), np.minimum(dy, 1.0 - dy)
    d = np.hypot(dx, dy)
    two = np.partition(d, 1, axis=-1)[..., :2]
    return np.argmin(d, axis=-1), two[..., 1] - two[..., 0]


def _pattern(k: int, rng: np.random.Generator, n: int) -> np.ndarray:
    """Procedural RGB tile of class ``k``, shape (n, n, 3), float64 (before re-centring on its base colour)."""
    base = np.array(BASE_RGB[k], dtype=np.float64)
    one = np.ones(3)
    if k == CONCRETE:  # fine isotropic grain, faint mottling
        lum = 0.035 * _band_noise(rng, n, 40, n / 2) + 0.02 * _band_noise(rng, n, 1, 8, beta=2.0)
        return base + lum[..., None] * one
    if k == GRASS:  # blades: streaks along +y, dark and light green, in clumps
        blades = _band_noise(rng, n, 12, n / 2, stretch=(1.0, 10.0))
        clumps = _band_noise(rng, n, 1, 6, beta=2.0)
        t = 1.0 / (1.0 + np.exp(-2.5 * (blades + 0.4 * clumps)))  # 0 dark, 1 light blade
        dark, light = np.array([0.13, 0.30, 0.08]), np.array([0.45, 0.62, 0.24])
        return dark + t[..., None] * (light - dark)
    if k == STONE_DUST:  # fractal noise and scattered light and dark grains
        lum = 0.05 * _band_noise(rng, n, 2, n / 2, beta=2.0)
        u = rng.random((n, n))
        lum += np.where(u < 0.03, -0.18, 0.0) + np.where(u > 0.97, 0.12, 0.0)
        return base + lum[..., None] * one
    if k == SAND:  # wind ripples (12 per tile, warped) over a faint fine grain
        c = (np.arange(n) + 0.5) / n
        px, py = np.meshgrid(c, c)
        warp = 0.08 * _band_noise(rng, n, 1, 3, beta=2.0)
        ripples = np.sin(2.0 * np.pi * (12.0 * px + 2.0 * py + 12.0 * warp))
        lum = 0.045 * ripples + 0.015 * _band_noise(rng, n, 30, n / 2)
        return base + lum[..., None] * np.array([1.0, 1.0, 1.1])
    if k == ROCK:  # stone cells of their own shade, dark cracks along the cell borders
        cell, gap = _voronoi(rng, n, 50)
        shade = rng.normal(0.0, 0.1, 50)[cell]
        crack = np.clip(gap / 0.012, 0.0, 1.0)  # 0 on a border, 1 beyond 12 mm of it
        lum = shade + 0.035 * _band_noise(rng, n, 8, n / 2, beta=1.0)
        return (base + lum[..., None] * one) * (0.45 + 0.55 * crack)[..., None]
    if k == MUD:  # smooth fractal soil, darker glossy wet patches
        low = _band_noise(rng, n, 1, 16, beta=3.0)
        wet = np.clip((low - 0.6) / 0.4, 0.0, 1.0)
        lum = 0.06 * low + 0.004 * _band_noise(rng, n, 16, n / 2)
        return (base + lum[..., None] * one) * (1.0 - 0.35 * wet)[..., None]
    raise ValueError(f"no procedural texture for terrain class {k}")


@functools.lru_cache(maxsize=8)
def procedural_textures(seed: int = 0, size: int = TEXTURE_SIZE) -> Textures:
    """Seeded procedural tiles of every class (same seed and size -> the same tiles; cached).

    Args:
        seed: texture seed (the world passes ``sim.seed``); each class draws from its own stream.
        size: texels per tile side, >= 16.

    Returns:
        Textures with ``tile`` = :data:`TILE_SIZE` and every source "procedural".
    """
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 16:
        raise ValueError(f"size = {size!r} must be an integer >= 16 texels")
    streams = np.random.SeedSequence([int(seed), _SEED_TAG]).spawn(NUM_CLASSES)
    images = np.empty((NUM_CLASSES, size, size, 3), np.float32)
    for k in range(NUM_CLASSES):
        rgb = _pattern(k, np.random.default_rng(streams[k]), int(size))
        rgb += np.array(BASE_RGB[k]) - rgb.reshape(-1, 3).mean(0)  # the pattern varies about the base colour
        images[k] = np.clip(rgb, 0.0, 1.0)
    images.setflags(write=False)
    return Textures(images, TILE_SIZE, ("procedural",) * NUM_CLASSES)


# ----------------------------------------------------------------------------------------------
# photo tiles


def texture_folder(root: str | Path) -> Path:
    """The ``textures`` folder of a Verti-Bench data folder ``root``; ValueError naming the path if absent.

    ``root`` may also be the ``textures`` folder itself (it holds ``rigid/`` or ``deformable/``).
    """
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"sim.texture_root = {str(root)!r}: no such folder")
    for cand in (root / "textures", root):
        if (cand / "rigid").is_dir() or (cand / "deformable").is_dir():
            return cand
    raise ValueError(
        f"sim.texture_root = {str(root)!r}: not a Verti-Bench data folder (expected {str(root / 'textures')!r} "
        "with rigid/<terrain>/ and deformable/<terrain>/ photo folders)"
    )


def _find_photo(folder: Path, group: str, name: str, stem: str) -> Path | None:
    """The photo ``folder/group/name/stem.<image suffix>``, or None."""
    d = folder / group / name
    for suffix in _PHOTO_SUFFIXES:
        for cand in (d / (stem + suffix), d / (stem + suffix.upper())):
            if cand.is_file():
                return cand
    return None


def _read_photo(path: Path, size: int) -> np.ndarray:
    """A photo as a seamless mirrored RGB tile in [0, 1], shape (size, size, 3), float32."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None or img.ndim != 3 or min(img.shape[:2]) < 2:
        raise ValueError(f"{path}: not a readable colour image")
    half = size // 2
    # centre square crop (photos are not square), down to half a tile, then mirrored 2 x 2
    h, w = img.shape[:2]
    s = min(h, w)
    img = img[(h - s) // 2 : (h - s) // 2 + s, (w - s) // 2 : (w - s) // 2 + s]
    small = cv2.resize(img, (half, half), interpolation=cv2.INTER_AREA)
    rgb = cv2.cvtColor(small, cv2.COLOR_BGR2RGB).astype(np.float32) / np.float32(np.iinfo(img.dtype).max)
    top = np.concatenate([rgb, rgb[:, ::-1]], axis=1)
    return np.concatenate([top, top[::-1]], axis=0)


def photo_textures(root: str | Path, seed: int = 0, size: int = TEXTURE_SIZE) -> Textures:
    """Tiles from the photos of a Verti-Bench data folder (:data:`PHOTO_TEXTURES`), procedural where missing.

    Each photo is centre-cropped to a square, scaled to half a tile (0.5 m of ground at the
    default 1 m tile) and mirrored into a seamless 2 x 2 tile.

    Args:
        root: the data folder holding ``textures/`` (or that ``textures`` folder).
        seed: seed of the procedural tiles of classes without a photo.
        size: texels per tile side, even, >= 16.

    Raises:
        ValueError: ``root`` is not a folder, holds no ``textures/rigid`` or ``textures/deformable``,
            none of the mapped photos is there, or a photo cannot be read (each naming the path).
    """
    folder = texture_folder(root)
    if size % 2:
        raise ValueError(f"size = {size!r} must be even (photos are mirrored 2 x 2)")
    proc = procedural_textures(seed, size)
    images = proc.images.copy()
    sources = list(proc.sources)
    for k, (group, name, stem) in PHOTO_TEXTURES.items():
        path = _find_photo(folder, group, name, stem)
        if path is None:
            log.info("no photo %s/%s/%s.* under %s: terrain class %s keeps its procedural texture",
                     group, name, stem, folder, CLASSES[k].name)
            continue
        images[k] = _read_photo(path, size)
        sources[k] = str(path)
    if all(s == "procedural" for s in sources):
        raise ValueError(
            f"sim.texture_root = {str(root)!r}: none of the photos of PHOTO_TEXTURES found under {str(folder)!r} "
            "(e.g. {}/{}/{}.jpg)".format(*PHOTO_TEXTURES[CONCRETE])
        )
    images.setflags(write=False)
    return Textures(images, proc.tile, tuple(sources))


def load_textures(root: str | Path = "", seed: int = 0, size: int = TEXTURE_SIZE) -> Textures:
    """Photo tiles of ``root`` (:func:`photo_textures`), or the procedural ones where ``root`` is ""."""
    if str(root) == "":
        return procedural_textures(seed, size)
    return photo_textures(root, seed, size)


# ----------------------------------------------------------------------------------------------
# lookup


def sample_texture(textures: Textures, class_ids, x, y) -> np.ndarray:
    """Texture colour of each world point on its class's tile, bilinear with wrap-around.

    Texel (r, c) of a tile has its centre at tile coordinates ((c + 0.5) / S, (r + 0.5) / S); the
    tile repeats every ``textures.tile`` metres along x and y.

    Args:
        textures: the texture set.
        class_ids: terrain class per point, shape (N,), ints in [0, NUM_CLASSES).
        x, y: world coordinates of the points [m], shape (N,).

    Returns:
        RGB in [0, 1], shape (N, 3), float32.
    """
    k = np.asarray(class_ids)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if not (k.shape == x.shape == y.shape and k.ndim == 1):
        raise ValueError(f"class_ids, x, y must be 1D of one length, got shapes {k.shape}, {x.shape}, {y.shape}")
    if k.size and (k.min() < 0 or k.max() >= textures.images.shape[0]):
        raise ValueError(f"class_ids must lie in [0, {textures.images.shape[0] - 1}], got {k.min()}..{k.max()}")
    k = k.astype(np.intp)
    n = textures.images.shape[1]
    u = x * (n / textures.tile) - 0.5  # texel coordinates (column), texel centres at integers
    v = y * (n / textures.tile) - 0.5
    u0, v0 = np.floor(u), np.floor(v)
    tu, tv = (u - u0)[:, None], (v - v0)[:, None]
    c0 = np.mod(u0.astype(np.int64), n)
    r0 = np.mod(v0.astype(np.int64), n)
    c1, r1 = (c0 + 1) % n, (r0 + 1) % n
    img = textures.images
    top = (1.0 - tu) * img[k, r0, c0] + tu * img[k, r0, c1]
    bot = (1.0 - tu) * img[k, r1, c0] + tu * img[k, r1, c1]
    return ((1.0 - tv) * top + tv * bot).astype(np.float32)
