"""The visual-semantic pipeline's host side (paper Sec. IV-B, V-A1): image encoders, the PCA +
mixture calibration file, image checks and report statistics.

An RGB frame goes through an :class:`Encoder` to features on a patch grid (gh, gw, F); a
:class:`SemanticCalibration` (fitted offline with scikit-learn on a representative set of frames,
stored as a plain ``.npz``) reduces them by PCA to the 3-channel visual context xi and soft-clusters
xi by a Gaussian mixture into ``P(k | xi)``. The per-frame update of the map's semantic layers with
these, as Warp kernels, is :class:`ado_warp.semantic_map.SemanticMap` (which imports this module,
never the reverse).

The planner's runtime path (encoding with OpenCV, the kernels) needs neither torch nor
scikit-learn: torch is imported only inside :class:`TorchEncoder`, scikit-learn only inside the
fitting and report functions.
"""

from __future__ import annotations

import abc
import json
import math
from dataclasses import dataclass
from importlib.util import find_spec
from pathlib import Path

import cv2
import numpy as np

DEFAULT_SEMANTICS = Path(find_spec("ado_warp.models").submodule_search_locations[0]) / "weights" / "semantics_opencv.npz"
"""The shipped calibration (OpenCV encoder), made by ``ado-warp calibrate-semantics`` (located
without importing the models)."""

FORMAT = "ado-warp-semantic-calibration"
"""Value of the ``format`` field of a calibration file."""

VERSION = 1
"""Version of the calibration file layout this module writes and reads."""

N_COMPONENTS = 3
"""PCA components of the visual context xi (paper Sec. V-A1)."""


# --------------------------------------------------------------------------------------- encoders
def check_image(image) -> np.ndarray:
    """The image as given, after checking it is an RGB frame: ndarray, uint8, shape (H, W, 3).

    Raises:
        ValueError: naming the field (type, dtype or shape) and its value.
    """
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image is a {type(image).__name__}: expected a numpy array (H, W, 3) of uint8 RGB")
    if image.dtype != np.uint8:
        raise ValueError(f"image.dtype = {image.dtype}: expected uint8 RGB (0..255)")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image.shape = {image.shape}: expected (H, W, 3) RGB")
    return image


class NonFiniteFeatures(ValueError):
    """An encoder returned non-finite features for a frame (the frame cannot be used)."""


def _check_features(features: np.ndarray, encoder: str) -> np.ndarray:
    bad = ~np.isfinite(features)
    if bad.any():
        r, c, f = (int(v) for v in np.argwhere(bad)[0])
        raise NonFiniteFeatures(f"encoder {encoder!r} gave {int(bad.sum())} non-finite features (first: patch row {r}, "
                         f"column {c}, feature {f} = {features[r, c, f]})")
    return features


class Encoder(abc.ABC):
    """Image encoder: an RGB frame to features on a grid of square patches.

    The image is cut into ``patch x patch`` pixel tiles from its top-left corner; a remainder of
    fewer than ``patch`` rows or columns at the bottom or right is not encoded. Patch (r, c) covers
    pixels u in [c p, c p + p - 1], v in [r p, r p + p - 1]; its centre is pixel
    ``(c p + (p - 1) / 2, r p + (p - 1) / 2)`` (pixel (u, v) has its centre at (u, v), as in
    :meth:`ado_warp.world.World.camera_intrinsics`).

    Attributes:
        name: identifies the encoder in a calibration file (a calibration fits one encoder only).
        patch: patch side [px].
    """

    name: str
    patch: int

    def __init__(self, *, patch: int):
        if isinstance(patch, bool) or not isinstance(patch, (int, np.integer)) or patch < 1:
            raise ValueError(f"patch = {patch!r}: expected a patch side of at least 1 px")
        self.patch = int(patch)

    @property
    @abc.abstractmethod
    def n_features(self) -> int | None:
        """Features per patch F, or None while unknown (a torch module tells on its first frame)."""

    @abc.abstractmethod
    def settings(self) -> dict:
        """Settings that change the features (JSON values), stored in and checked against a calibration."""

    @abc.abstractmethod
    def _encode(self, image: np.ndarray) -> np.ndarray:
        """Features (gh, gw, F) of an image already cropped to whole patches."""

    def grid_shape(self, image_shape) -> tuple[int, int]:
        """Patch grid (gh, gw) of an image of shape (H, W[, 3]).

        Raises:
            ValueError: the image is smaller than one patch.
        """
        h, w = int(image_shape[0]), int(image_shape[1])
        if h < self.patch or w < self.patch:
            raise ValueError(f"image of {h} x {w} px is smaller than one patch of {self.patch} px")
        return h // self.patch, w // self.patch

    def patch_centres(self, image_shape) -> np.ndarray:
        """Pixel centre (u, v) [px] of every patch of an image of shape (H, W[, 3]), shape (gh, gw, 2), float32."""
        gh, gw = self.grid_shape(image_shape)
        half = (self.patch - 1) / 2.0
        u = np.arange(gw) * self.patch + half
        v = np.arange(gh) * self.patch + half
        U, V = np.meshgrid(u, v)
        return np.stack([U, V], axis=-1).astype(np.float32)

    def encode(self, image) -> np.ndarray:
        """Features of an RGB frame, shape (gh, gw, F), float32.

        Args:
            image: RGB frame, shape (H, W, 3), uint8.

        Raises:
            ValueError: a wrong image type, dtype or shape, or non-finite features.
        """
        image = check_image(image)
        gh, gw = self.grid_shape(image.shape)
        feats = np.asarray(self._encode(image[: gh * self.patch, : gw * self.patch]), dtype=np.float32)
        return _check_features(feats, self.name)


def _tiles(x: np.ndarray, p: int) -> np.ndarray:
    """An image (gh p, gw p[, C]) as its patches, shape (gh, gw, p, p[, C]) (a view)."""
    h, w = x.shape[:2]
    return x.reshape(h // p, p, w // p, p, *x.shape[2:]).swapaxes(1, 2)


def _filter_per_patch(x: np.ndarray, p: int, fn) -> np.ndarray:
    """Apply a 3 x 3 OpenCV filter ``fn`` to every patch on its own, shape (gh, gw, p, p).

    Each patch is padded by one pixel reflected about its edge (BORDER_REFLECT_101: pixel -1 is
    pixel 1), the padded patches are laid side by side, filtered in one call, and cropped back, so
    no filtered value sees a neighbouring patch.
    """
    t = np.pad(_tiles(x, p), ((0, 0), (0, 0), (1, 1), (1, 1)), mode="reflect")
    gh, gw, q = t.shape[0], t.shape[1], p + 2
    out = fn(np.ascontiguousarray(t.swapaxes(1, 2).reshape(gh * q, gw * q)))
    return out.reshape(gh, q, gw, q).swapaxes(1, 2)[:, :, 1:-1, 1:-1]


class OpenCVEncoder(Encoder):
    """Colour and texture descriptor per patch, with OpenCV (no network, a few ms per frame).

    The frame is converted to CIE L*a*b* (``cv2.cvtColor`` of the float RGB image in [0, 1]:
    L* in [0, 100], a* and b* within about [-128, 127]). Texture statistics are taken on L*. The
    features of a patch, F = 11, all in L*a*b* units so that no one of them dominates the PCA by its
    unit alone:

    ====  ===================================================================  ==============
    idx   feature                                                              unit
    ====  ===================================================================  ==============
    0-2   mean L*, a*, b*                                                      L*a*b*
    3-5   std of L*, a*, b*                                                    L*a*b*
    6     mean gradient magnitude: 3 x 3 Sobel of L* / 8 (central difference)  L* / px
    7     std of that gradient magnitude                                       L* / px
    8     std of the 4-neighbour Laplacian of L* (the root of its variance)    L* / px^2
    9     local contrast: mean of abs(L* - 3 x 3 box mean of L*)               L*
    10    binary pattern rate: share of the right and lower neighbour          % (0-100)
          pairs whose L* differs by more than ``edge_threshold``
    ====  ===================================================================  ==============

    Every feature depends on the patch's own pixels only: the 3 x 3 filters see the patch with its
    edge reflected (BORDER_REFLECT_101), never the neighbouring patches, and the pattern rate counts
    the 2 p (p - 1) neighbour pairs inside the patch (0 for p = 1). A patch beside a terrain
    boundary thus describes its own ground, not the step to the next one.

    Attributes:
        edge_threshold: L* difference that counts as an edge in the pattern rate (about 2.3 is the
            just noticeable colour difference).
    """

    FEATURE_NAMES = ("L_mean", "a_mean", "b_mean", "L_std", "a_std", "b_std", "grad_mean", "grad_std",
                     "laplacian_std", "local_contrast", "pattern_rate")

    def __init__(self, *, patch: int = 8, edge_threshold: float = 2.0):
        """Args:
            patch: patch side [px].
            edge_threshold: L* step that counts as an edge in feature 10 [L* units], > 0.
        """
        super().__init__(patch=patch)
        if not (math.isfinite(edge_threshold) and edge_threshold > 0):
            raise ValueError(f"edge_threshold = {edge_threshold!r}: expected a finite L* difference > 0")
        self.edge_threshold = float(edge_threshold)
        self.name = "opencv-lab-texture"

    @property
    def n_features(self) -> int:
        return len(self.FEATURE_NAMES)

    def settings(self) -> dict:
        return {"patch": self.patch, "edge_threshold": self.edge_threshold}

    def _encode(self, image: np.ndarray) -> np.ndarray:
        p = self.patch
        lab = cv2.cvtColor(image.astype(np.float32) * np.float32(1.0 / 255.0), cv2.COLOR_RGB2Lab)
        L = np.ascontiguousarray(lab[..., 0])
        gx = _filter_per_patch(L, p, lambda im: cv2.Sobel(im, cv2.CV_32F, 1, 0, ksize=3)) * np.float32(0.125)
        gy = _filter_per_patch(L, p, lambda im: cv2.Sobel(im, cv2.CV_32F, 0, 1, ksize=3)) * np.float32(0.125)
        grad = np.sqrt(gx * gx + gy * gy, dtype=np.float64)
        lap = _filter_per_patch(L, p, lambda im: cv2.Laplacian(im, cv2.CV_32F, ksize=1)).astype(np.float64)
        tl = _tiles(L, p).astype(np.float64)
        contrast = np.abs(tl - _filter_per_patch(L, p, lambda im: cv2.blur(im, (3, 3))))
        t = self.edge_threshold
        edges = (np.abs(np.diff(tl, axis=3)) > t).sum(axis=(2, 3)) + (np.abs(np.diff(tl, axis=2)) > t).sum(axis=(2, 3))
        rate = 100.0 * edges / max(2 * p * (p - 1), 1)
        tlab = _tiles(lab, p).astype(np.float64)
        out = [
            tlab.mean(axis=(2, 3)),
            tlab.std(axis=(2, 3)),
            grad.mean(axis=(2, 3))[..., None],
            grad.std(axis=(2, 3))[..., None],
            lap.std(axis=(2, 3))[..., None],
            contrast.mean(axis=(2, 3))[..., None],
            rate[..., None],
        ]
        return np.concatenate(out, axis=-1)


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class TorchEncoder(Encoder):
    """A torch module from a local file as the encoder (e.g. an exported DINO ViT).

    The file is a TorchScript archive (``torch.jit.save``) or a full pickled module
    (``torch.save(module)``; loading it runs its pickle, so use only files you trust). The module gets
    the frame as a float tensor (1, 3, H, W), RGB scaled to [0, 1] then normalised by ``mean`` and
    ``std`` per channel, H and W cut to whole patches; it must return a feature map (1, F, gh, gw)
    with gh = H // patch, gw = W // patch. torch is imported here only.

    Attributes:
        path: the module file.
        device: torch device the module runs on.
    """

    def __init__(self, path, *, patch: int, name: str | None = None, mean=IMAGENET_MEAN, std=IMAGENET_STD,
                 device: str = "cpu"):
        """Args:
            path: module file (TorchScript or a full ``torch.save`` module).
            patch: the module's patch side [px] (its output stride).
            name: encoder name for calibrations; default ``"torch:<file name>"``.
            mean: per-channel normalisation mean (RGB in [0, 1]), 3 values.
            std: per-channel normalisation std, 3 values > 0.
            device: torch device name.

        Raises:
            FileNotFoundError: no such file.
            ValueError: the file holds no torch module, or bad mean / std.
        """
        import torch

        super().__init__(patch=patch)
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"torch encoder file {str(self.path)!r} does not exist")
        self.mean = tuple(float(v) for v in np.asarray(mean, dtype=np.float64).ravel())
        self.std = tuple(float(v) for v in np.asarray(std, dtype=np.float64).ravel())
        if len(self.mean) != 3 or not all(map(math.isfinite, self.mean)):
            raise ValueError(f"mean = {mean!r}: expected 3 finite values (R, G, B)")
        if len(self.std) != 3 or not all(math.isfinite(v) and v > 0 for v in self.std):
            raise ValueError(f"std = {std!r}: expected 3 finite values > 0 (R, G, B)")
        self.device = device
        try:
            module = torch.jit.load(str(self.path), map_location=device)
        except (RuntimeError, ValueError):
            try:
                module = torch.load(str(self.path), map_location=device, weights_only=False)
            except Exception as e:  # noqa: BLE001 - any unpickling failure means "not a module file"
                raise ValueError(f"{self.path.name}: not a TorchScript or torch.save file ({type(e).__name__}: {e})") from e
        if not isinstance(module, torch.nn.Module):  # a TorchScript module is one too
            raise ValueError(f"{self.path.name} holds a {type(module).__name__}, not a torch module (save the whole "
                             "module with torch.save(module) or torch.jit.save, not its state_dict)")
        self._module = module.eval()
        self._torch = torch
        self._n_features: int | None = None
        self.name = name if name is not None else f"torch:{self.path.name}"

    @property
    def n_features(self) -> int | None:
        return self._n_features

    def settings(self) -> dict:
        return {"patch": self.patch, "mean": list(self.mean), "std": list(self.std)}

    def _encode(self, image: np.ndarray) -> np.ndarray:
        torch = self._torch
        gh, gw = image.shape[0] // self.patch, image.shape[1] // self.patch
        x = torch.from_numpy(np.ascontiguousarray(image)).to(self.device, torch.float32).permute(2, 0, 1)[None] / 255.0
        mean = torch.tensor(self.mean, dtype=torch.float32, device=self.device).view(1, 3, 1, 1)
        std = torch.tensor(self.std, dtype=torch.float32, device=self.device).view(1, 3, 1, 1)
        with torch.no_grad():
            out = self._module((x - mean) / std)
        if not isinstance(out, torch.Tensor):
            raise ValueError(f"encoder {self.name!r} returned a {type(out).__name__}: expected a tensor (1, F, {gh}, {gw})")
        if out.ndim != 4 or out.shape[0] != 1 or tuple(out.shape[2:]) != (gh, gw):
            raise ValueError(f"encoder {self.name!r} output shape = {tuple(out.shape)}: expected (1, F, {gh}, {gw}) for "
                             f"a {image.shape[0]} x {image.shape[1]} px image and {self.patch} px patches")
        f = int(out.shape[1])
        if self._n_features is not None and f != self._n_features:
            raise ValueError(f"encoder {self.name!r} gave F = {f} features; it gave {self._n_features} before")
        self._n_features = f
        return out[0].permute(1, 2, 0).to("cpu", torch.float32).numpy()


# ------------------------------------------------------------------------------------ calibration
def encoder_for(calibration: SemanticCalibration, module_file=None) -> Encoder:
    """The encoder a calibration was fitted for: the OpenCV descriptor with its recorded settings,
    or, for a torch encoder, the module in ``module_file`` (its path is not part of the calibration).

    Raises:
        ValueError: a torch calibration without ``module_file``, or an encoder that does not match it.
        FileNotFoundError: no such module file.
    """
    s = dict(calibration.encoder_settings)
    if module_file is None:
        if calibration.encoder_name != "opencv-lab-texture":
            raise ValueError(f"the calibration was fitted with encoder {calibration.encoder_name!r}: give its "
                             "torch module file (--encoder FILE)")
        enc = OpenCVEncoder(**s)
    else:
        name = Path(module_file).name
        enc = TorchEncoder(module_file, patch=int(s.get("patch", 14)), mean=s.get("mean", IMAGENET_MEAN),
                           std=s.get("std", IMAGENET_STD), name=calibration.encoder_name if name in calibration.encoder_name else None)
    calibration.check_encoder(enc)
    return enc


class CalibrationError(ValueError):
    """A calibration file that cannot be used (names the file and the field)."""


def _json_settings(settings: dict) -> dict:
    return json.loads(json.dumps(settings, sort_keys=True))


@dataclass(frozen=True)
class SemanticCalibration:
    """PCA to the 3-channel visual context xi and a Gaussian mixture over xi (full covariances).

    Shapes use F = feature dimension, K = clusters. All arrays float64.

    Attributes:
        encoder_name: the encoder the features came from.
        encoder_settings: its :meth:`Encoder.settings`.
        n_features: F.
        n_clusters: K.
        n_samples: feature rows the calibration was fitted on.
        pca_mean: feature mean, (F,).
        pca_components: principal axes, rows orthonormal, (3, F); xi = (f - mean) @ components.T.
        pca_explained_variance: variance along each axis [feature units^2], (3,).
        pca_explained_variance_ratio: share of the total feature variance per axis, (3,).
        gmm_weights: mixture weights, (K,), sum 1.
        gmm_means: component means in xi, (K, 3).
        gmm_covariances: component covariances, (K, 3, 3), positive definite.
        gmm_precisions_cholesky: U_k with U_k U_k^T = covariances[k]^-1 (scikit-learn's
            ``precisions_cholesky_``, upper triangular), (K, 3, 3).
    """

    encoder_name: str
    encoder_settings: dict
    n_features: int
    n_clusters: int
    n_samples: int
    pca_mean: np.ndarray
    pca_components: np.ndarray
    pca_explained_variance: np.ndarray
    pca_explained_variance_ratio: np.ndarray
    gmm_weights: np.ndarray
    gmm_means: np.ndarray
    gmm_covariances: np.ndarray
    gmm_precisions_cholesky: np.ndarray

    ARRAYS = ("pca_mean", "pca_components", "pca_explained_variance", "pca_explained_variance_ratio",
              "gmm_weights", "gmm_means", "gmm_covariances", "gmm_precisions_cholesky")

    # ---------------------------------------------------------------- fit
    @classmethod
    def fit(cls, features, encoder: Encoder, *, n_clusters: int, seed: int = 0, n_init: int = 3) -> SemanticCalibration:
        """Fit PCA (3 components) and a K-component full-covariance mixture with scikit-learn.

        Args:
            features: encoder features, shape (..., F) (e.g. (frames, gh, gw, F)), finite.
            encoder: the encoder that made them (its name and settings are recorded).
            n_clusters: K >= 1.
            seed: random state of PCA and the mixture.
            n_init: mixture initialisations (the best likelihood is kept).

        Raises:
            ValueError: too few rows, F < 3, non-finite features, bad K.
        """
        from sklearn.decomposition import PCA
        from sklearn.mixture import GaussianMixture

        X = _feature_rows(features)
        n, f = X.shape
        if encoder.n_features is not None and f != encoder.n_features:
            raise ValueError(f"features have F = {f}; encoder {encoder.name!r} gives {encoder.n_features}")
        if f < N_COMPONENTS:
            raise ValueError(f"features have F = {f} < {N_COMPONENTS}: too few for {N_COMPONENTS} PCA components")
        if isinstance(n_clusters, bool) or not isinstance(n_clusters, (int, np.integer)) or n_clusters < 1:
            raise ValueError(f"n_clusters = {n_clusters!r}: expected an integer >= 1")
        if n < max(N_COMPONENTS + 1, int(n_clusters)):
            raise ValueError(f"{n} feature rows: too few to fit {N_COMPONENTS} components and {n_clusters} clusters")
        pca = PCA(n_components=N_COMPONENTS, random_state=seed).fit(X)
        xi = pca.transform(X)
        gmm = GaussianMixture(int(n_clusters), covariance_type="full", random_state=seed, n_init=n_init).fit(xi)
        return cls(
            encoder_name=encoder.name, encoder_settings=_json_settings(encoder.settings()), n_features=f,
            n_clusters=int(n_clusters), n_samples=n, pca_mean=pca.mean_.astype(np.float64),
            pca_components=pca.components_.astype(np.float64),
            pca_explained_variance=pca.explained_variance_.astype(np.float64),
            pca_explained_variance_ratio=pca.explained_variance_ratio_.astype(np.float64),
            gmm_weights=gmm.weights_.astype(np.float64), gmm_means=gmm.means_.astype(np.float64),
            gmm_covariances=gmm.covariances_.astype(np.float64),
            gmm_precisions_cholesky=gmm.precisions_cholesky_.astype(np.float64),
        )  # fmt: skip

    # ---------------------------------------------------------------- NumPy twins (float64)
    def transform(self, features) -> np.ndarray:
        """xi = (f - mean) @ components.T, NumPy float64, shape (N, 3) for features (..., F)."""
        X = np.asarray(features, dtype=np.float64).reshape(-1, self.n_features)
        return (X - self.pca_mean) @ self.pca_components.T

    def predict_proba(self, xi) -> np.ndarray:
        """P(k | xi), NumPy float64, shape (N, K) for xi (N, 3) (scikit-learn's formula)."""
        x = np.asarray(xi, dtype=np.float64).reshape(-1, N_COMPONENTS)
        y = np.einsum("nki,kij->nkj", x[:, None, :] - self.gmm_means[None], self.gmm_precisions_cholesky)
        logdet = np.log(np.diagonal(self.gmm_precisions_cholesky, axis1=1, axis2=2)).sum(axis=1)
        lp = np.log(self.gmm_weights) + logdet - 0.5 * N_COMPONENTS * math.log(2 * math.pi) - 0.5 * (y * y).sum(-1)
        lp -= lp.max(axis=1, keepdims=True)
        p = np.exp(lp)
        return p / p.sum(axis=1, keepdims=True)

    def log_const(self) -> np.ndarray:
        """Per component ``log w_k + sum_j log U_k[j, j] - 3/2 log(2 pi)``, shape (K,) (the kernels' constant)."""
        logdet = np.log(np.diagonal(self.gmm_precisions_cholesky, axis1=1, axis2=2)).sum(axis=1)
        return np.log(self.gmm_weights) + logdet - 0.5 * N_COMPONENTS * math.log(2 * math.pi)

    # ---------------------------------------------------------------- checks
    def check_encoder(self, encoder: Encoder) -> None:
        """Raise ValueError unless ``encoder`` is the one this calibration was fitted for.

        Compares the name, the settings and, once the encoder knows it, the feature dimension.
        """
        if encoder.name != self.encoder_name:
            raise ValueError(f"calibration is for encoder {self.encoder_name!r}, got encoder {encoder.name!r}")
        s = _json_settings(encoder.settings())
        if s != self.encoder_settings:
            raise ValueError(f"calibration's encoder settings {self.encoder_settings} differ from the encoder's {s}")
        if encoder.n_features is not None and encoder.n_features != self.n_features:
            raise ValueError(f"calibration has n_features = {self.n_features}; encoder {encoder.name!r} gives "
                             f"{encoder.n_features}")

    # ---------------------------------------------------------------- file
    def save(self, path) -> Path:
        """Write the calibration as a plain ``.npz`` (arrays only, readable with allow_pickle=False)."""
        path = Path(path)
        arrays = {
            "format": np.array(FORMAT),
            "version": np.array(VERSION, dtype=np.int64),
            "encoder_name": np.array(self.encoder_name),
            "encoder_settings": np.array(json.dumps(self.encoder_settings, sort_keys=True)),
            "n_features": np.array(self.n_features, dtype=np.int64),
            "n_clusters": np.array(self.n_clusters, dtype=np.int64),
            "n_samples": np.array(self.n_samples, dtype=np.int64),
        }
        arrays.update({k: np.asarray(getattr(self, k), dtype=np.float64) for k in self.ARRAYS})
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)
        return path

    @classmethod
    def load(cls, path, *, encoder: Encoder | None = None) -> SemanticCalibration:
        """Read and check a calibration file; with ``encoder``, also check it matches that encoder.

        Raises:
            FileNotFoundError: no such file.
            CalibrationError: not a readable ``.npz``, or a field missing, of the wrong format,
                version, type or shape, non-finite, or covariances / factors that are not valid
                (the message names the file and the field).
            ValueError: the encoder does not match (:meth:`check_encoder`).
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"semantic calibration {str(path)!r} does not exist")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (ValueError, OSError, EOFError) as e:
            raise CalibrationError(f"{path.name}: not a readable calibration .npz ({e})") from e
        calib = cls._from_arrays(data, path.name)
        if encoder is not None:
            calib.check_encoder(encoder)
        return calib

    @classmethod
    def _from_arrays(cls, data: dict, where: str) -> SemanticCalibration:
        def err(msg: str) -> CalibrationError:
            return CalibrationError(f"{where}: {msg}")

        def field(name: str) -> np.ndarray:
            if name not in data:
                raise err(f"missing field {name!r}")
            return data[name]

        def text(name: str) -> str:
            v = field(name)
            if v.shape != () or v.dtype.kind != "U":
                raise err(f"field {name!r} must be a text scalar, got dtype {v.dtype} shape {v.shape}")
            return str(v)

        def integer(name: str, low: int) -> int:
            v = field(name)
            if v.shape != () or v.dtype.kind not in "iu" or int(v) < low:
                raise err(f"field {name!r} = {v.tolist()!r}: expected an integer >= {low}")
            return int(v)

        fmt = text("format")
        if fmt != FORMAT:
            raise err(f"field 'format' = {fmt!r}: expected {FORMAT!r} (not a semantic calibration file)")
        version = field("version")
        if version.shape != () or version.dtype.kind not in "iu" or int(version) != VERSION:
            raise err(f"field 'version' = {version.tolist()!r}: this reader knows version {VERSION}")
        name = text("encoder_name")
        try:
            settings = json.loads(text("encoder_settings"))
        except json.JSONDecodeError as e:
            raise err(f"field 'encoder_settings' is not JSON ({e})") from e
        if not isinstance(settings, dict):
            raise err(f"field 'encoder_settings' = {settings!r}: expected a JSON object")
        f = integer("n_features", N_COMPONENTS)
        k = integer("n_clusters", 1)
        n = integer("n_samples", 1)
        c = N_COMPONENTS
        shapes = {"pca_mean": (f,), "pca_components": (c, f), "pca_explained_variance": (c,),
                  "pca_explained_variance_ratio": (c,), "gmm_weights": (k,), "gmm_means": (k, c),
                  "gmm_covariances": (k, c, c), "gmm_precisions_cholesky": (k, c, c)}
        arr = {}
        for key, shape in shapes.items():
            v = field(key)
            if v.dtype.kind not in "fiu":
                raise err(f"field {key!r} has dtype {v.dtype}: expected numbers")
            if v.shape != shape:
                raise err(f"field {key!r} has shape {v.shape}; expected {shape} (n_features = {f}, n_clusters = {k})")
            v = v.astype(np.float64)
            if not np.isfinite(v).all():
                raise err(f"field {key!r} has {int((~np.isfinite(v)).sum())} non-finite values")
            arr[key] = v
        gram = arr["pca_components"] @ arr["pca_components"].T
        if np.abs(gram - np.eye(c)).max() > 1e-6:
            raise err(f"field 'pca_components' rows are not orthonormal (max |C C^T - I| = {np.abs(gram - np.eye(c)).max():.3g})")
        if (arr["pca_explained_variance"] < 0).any():
            raise err(f"field 'pca_explained_variance' = {arr['pca_explained_variance'].tolist()}: must be >= 0")
        ratio = arr["pca_explained_variance_ratio"]
        if (ratio < 0).any() or ratio.sum() > 1 + 1e-9:
            raise err(f"field 'pca_explained_variance_ratio' = {ratio.tolist()}: shares must be >= 0 and sum to <= 1")
        w = arr["gmm_weights"]
        if (w <= 0).any() or abs(w.sum() - 1.0) > 1e-6:
            raise err(f"field 'gmm_weights' = {w.tolist()}: must be > 0 and sum to 1")
        for j in range(k):
            cov = arr["gmm_covariances"][j]
            if np.abs(cov - cov.T).max() > 1e-9 * max(1.0, np.abs(cov).max()):
                raise err(f"field 'gmm_covariances'[{j}] is not symmetric")
            ev = np.linalg.eigvalsh(cov)
            if ev.min() <= 0:
                raise err(f"field 'gmm_covariances'[{j}] is not positive definite (smallest eigenvalue {ev.min():.3g})")
            u = arr["gmm_precisions_cholesky"][j]
            if np.abs(np.tril(u, -1)).max() > 0 or (np.diag(u) <= 0).any():
                raise err(f"field 'gmm_precisions_cholesky'[{j}] must be upper triangular with a positive diagonal")
            resid = np.abs(u @ u.T @ cov - np.eye(c)).max()
            if resid > 1e-6:
                raise err(f"field 'gmm_precisions_cholesky'[{j}] is not the precision factor of gmm_covariances[{j}] "
                          f"(max |U U^T Sigma - I| = {resid:.3g})")
        return cls(encoder_name=name, encoder_settings=settings, n_features=f, n_clusters=k, n_samples=n, **arr)


def _feature_rows(features) -> np.ndarray:
    X = np.asarray(features, dtype=np.float64)
    if X.ndim < 2:
        raise ValueError(f"features.shape = {X.shape}: expected (..., F)")
    X = X.reshape(-1, X.shape[-1])
    if not np.isfinite(X).all():
        raise ValueError(f"features have {int((~np.isfinite(X)).sum())} non-finite values")
    return X


# ------------------------------------------------------------------------------ report statistics
def explained_variance_ratio(calibration: SemanticCalibration) -> np.ndarray:
    """Share of the feature variance along each of the 3 PCA axes, shape (3,); their sum is what xi keeps."""
    return calibration.pca_explained_variance_ratio.copy()


def bic_over_k(features_or_xi, ks, *, calibration: SemanticCalibration | None = None, seed: int = 0) -> dict[int, float]:
    """Bayesian information criterion of full-covariance mixtures over a range of K (lower is better).

    Args:
        features_or_xi: xi rows (N, 3), or encoder features (..., F) with ``calibration`` to reduce them.
        ks: cluster counts to try.
        calibration: PCA to apply first (its mixture is not used).
        seed: random state of each fit.

    Returns:
        {K: BIC}.
    """
    from sklearn.mixture import GaussianMixture

    X = _feature_rows(features_or_xi)
    if calibration is not None:
        X = calibration.transform(X)
    if X.shape[1] != N_COMPONENTS:
        raise ValueError(f"xi rows have {X.shape[1]} columns: expected {N_COMPONENTS} (pass calibration= for features)")
    return {int(k): float(GaussianMixture(int(k), covariance_type="full", random_state=seed).fit(X).bic(X)) for k in ks}


def confusion_table(true_labels, clusters, *, n_clusters: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Counts of true classes (rows) against assigned clusters (columns).

    Args:
        true_labels: true class per sample, shape (N,), integers.
        clusters: cluster per sample (e.g. argmax of P(k | xi)), shape (N,), integers in [0, K).
        n_clusters: K (default: the largest cluster + 1).

    Returns:
        (classes (C,) the sorted distinct true labels, table (C, K) int64 counts).
    """
    t = np.asarray(true_labels).ravel()
    c = np.asarray(clusters).ravel()
    if t.shape != c.shape:
        raise ValueError(f"true_labels has {t.size} samples, clusters {c.size}")
    if c.size and (c.min() < 0 or (n_clusters is not None and c.max() >= n_clusters)):
        raise ValueError(f"clusters range over [{c.min()}, {c.max()}]: expected [0, {n_clusters})")
    k = int(n_clusters) if n_clusters is not None else (int(c.max()) + 1 if c.size else 0)
    classes, ti = np.unique(t, return_inverse=True)
    table = np.zeros((len(classes), k), dtype=np.int64)
    np.add.at(table, (ti, c.astype(np.int64)), 1)
    return classes, table


def cluster_purity(true_labels, clusters) -> float:
    """Purity = sum over clusters of its majority-class count / N, in [0, 1] (1: no cluster mixes classes)."""
    _, table = confusion_table(true_labels, clusters)
    n = table.sum()
    if n == 0:
        raise ValueError("no samples: purity is undefined")
    return float(table.max(axis=0).sum() / n)
