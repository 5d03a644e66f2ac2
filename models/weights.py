"""The weights-file format of the learned models (M2, M3), and its checked loader.

A weights file is one ``.npz`` archive (NumPy only, no pickle) holding

* the named float32 arrays of the network, ``"<layer>.weight"`` / ``"<layer>.bias"`` in
  ``torch.nn`` shapes (dense (n_out, n_in), conv (c_out, c_in, k, k), bias (n,)), and the
  normalisation arrays ``"norm.<name>"`` (shapes given by the architecture);
* ``"__manifest__"``: a 0-d unicode array with a JSON object::

      {"format": "ado-warp-weights", "version": 1, "model": "m2",
       "arch": {...},            # the exact architecture (layers, activations, patch, dt)
       "normalisation": {...},   # what each norm.* array means, and its length
       "arrays": {"fc0.weight": [64, 10], ...},   # every array and its shape
       "meta": {...}}            # free-form: data set, training run, losses

An architecture is a JSON-able dict with a ``"layers"`` list (dense:
``{"name", "type": "dense", "in", "out", "act"}``; conv2d: ``{"name", "type": "conv2d", "in",
"out", "kernel", "stride", "padding", "in_hw", "act"}``) and a ``"normalisation"`` dict mapping
each normalisation array name to its length. :func:`expected_arrays` derives the exact array set
from it, so the loader checks a file against the architecture the model compiles its kernels for.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "ado-warp-weights"
VERSION = 1
MANIFEST_KEY = "__manifest__"


class WeightsError(ValueError):
    """A weights file or array set that does not fit the model (the message names file and problem)."""


@dataclass
class Weights:
    """Checked weights of one model.

    Attributes:
        model: model name ("m2", "m3").
        arch: the architecture the arrays fit.
        arrays: name -> float32 array (layers and ``norm.*``), shapes per :func:`expected_arrays`.
        meta: free-form metadata from the file (empty for in-memory weights).
        source: file path, or "<arrays>" for in-memory weights.
    """

    model: str
    arch: dict
    arrays: dict[str, np.ndarray]
    meta: dict = field(default_factory=dict)
    source: str = "<arrays>"


def _canonical(obj):
    """JSON round trip: tuples become lists, so in-memory and loaded architectures compare equal."""
    return json.loads(json.dumps(obj))


def expected_arrays(arch: dict) -> dict[str, tuple[int, ...]]:
    """Every array an architecture needs, name -> shape."""
    out: dict[str, tuple[int, ...]] = {}
    for layer in arch["layers"]:
        name, kind = layer["name"], layer["type"]
        if kind == "dense":
            out[f"{name}.weight"] = (int(layer["out"]), int(layer["in"]))
        elif kind == "conv2d":
            k = int(layer["kernel"])
            out[f"{name}.weight"] = (int(layer["out"]), int(layer["in"]), k, k)
        else:
            raise WeightsError(f"layer {name!r} has unknown type {kind!r} (known: dense, conv2d)")
        out[f"{name}.bias"] = (int(layer["out"]),)
    for name, n in arch.get("normalisation", {}).items():
        out[f"norm.{name}"] = (int(n),)
    return out


def _first_difference(a, b, where: str = "arch") -> str | None:
    """Path and values of the first difference between two JSON values, or None when equal."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if key not in a:
                return f"{where}.{key} is missing from the file (model expects {b[key]!r})"
            if key not in b:
                return f"{where}.{key} = {a[key]!r} in the file is unknown to the model"
            d = _first_difference(a[key], b[key], f"{where}.{key}")
            if d:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where} has {len(a)} entries in the file, the model expects {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            d = _first_difference(x, y, f"{where}[{i}]")
            if d:
                return d
        return None
    if a != b:
        return f"{where} = {a!r} in the file, the model expects {b!r}"
    return None


def check_arrays(arrays: dict, arch: dict, *, source: str = "<arrays>") -> dict[str, np.ndarray]:
    """Validate an array set against an architecture; returns contiguous float32 copies.

    Raises:
        WeightsError: an array is missing, unexpected, of the wrong shape, or not finite (the
            message names ``source`` and the array).
    """
    need = expected_arrays(arch)
    missing = [n for n in need if n not in arrays]
    if missing:
        raise WeightsError(f"{source}: array {missing[0]!r} is missing (the {arch.get('model', '?')} architecture needs {sorted(need)})")
    extra = sorted(n for n in arrays if n not in need and n != MANIFEST_KEY)
    if extra:
        raise WeightsError(f"{source}: unexpected array {extra[0]!r}, not part of the {arch.get('model', '?')} architecture")
    out = {}
    for name, shape in need.items():
        a = np.asarray(arrays[name])
        if a.dtype.kind not in "fiu":
            raise WeightsError(f"{source}: array {name!r} has dtype {a.dtype}, expected float32")
        if tuple(a.shape) != shape:
            raise WeightsError(f"{source}: array {name!r} has shape {tuple(a.shape)}, the architecture needs {shape}")
        a = np.ascontiguousarray(a, dtype=np.float32)
        bad = int(np.count_nonzero(~np.isfinite(a)))
        if bad:
            raise WeightsError(f"{source}: array {name!r} has {bad} non-finite value(s)")
        out[name] = a
    for name in arch.get("positive", []):
        if np.any(out[name] <= 0.0):
            raise WeightsError(f"{source}: array {name!r} must be > 0 (it divides or scales), got min {out[name].min()}")
    return out


def save_weights(path, *, model: str, arch: dict, arrays: dict, normalisation_doc: dict | None = None, meta: dict | None = None) -> Path:
    """Write a weights file (checked against ``arch`` first).

    Args:
        path: destination ``.npz`` path (parent folders are created).
        model: model name ("m2", "m3").
        arch: the architecture (see the module docstring).
        arrays: name -> array, exactly the set :func:`expected_arrays` gives.
        normalisation_doc: what each ``norm.*`` array means (stored in the manifest).
        meta: free-form JSON-able metadata (data set, training run, losses).

    Returns:
        The path written.
    """
    path = Path(path)
    checked = check_arrays(arrays, arch, source=str(path))
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "model": model,
        "arch": _canonical(arch),
        "normalisation": _canonical(normalisation_doc or {n: f"norm.{n}, length {k}" for n, k in arch.get("normalisation", {}).items()}),
        "arrays": {n: list(a.shape) for n, a in checked.items()},
        "meta": _canonical(meta or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.savez(f, **{MANIFEST_KEY: np.array(json.dumps(manifest, indent=1))}, **checked)
    return path


def load_weights(path, expected_arch: dict) -> Weights:
    """Read a weights file and check it against the architecture the model compiles.

    Args:
        path: ``.npz`` weights file.
        expected_arch: the model's architecture (``arch["model"]`` is the model name).

    Returns:
        The checked :class:`Weights`.

    Raises:
        FileNotFoundError: the file does not exist.
        WeightsError: not a readable ``.npz``, no or bad manifest, another model or format version,
            an architecture that differs, a missing/extra array, a wrong shape, non-finite values.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as e:
        raise WeightsError(f"{path}: not a readable .npz weights file ({type(e).__name__}: {e})") from e
    if MANIFEST_KEY not in arrays:
        raise WeightsError(f"{path}: no {MANIFEST_KEY!r} entry; not an ado-warp weights file (write it with save_weights)")
    try:
        manifest = json.loads(str(arrays.pop(MANIFEST_KEY)[()]))
    except (ValueError, TypeError) as e:
        raise WeightsError(f"{path}: the manifest is not valid JSON ({e})") from e
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise WeightsError(f"{path}: manifest format is {manifest.get('format') if isinstance(manifest, dict) else manifest!r}, expected {FORMAT!r}")
    if manifest.get("version") != VERSION:
        raise WeightsError(f"{path}: format version {manifest.get('version')!r}; this code reads version {VERSION}")
    want_model = expected_arch.get("model")
    if manifest.get("model") != want_model:
        raise WeightsError(f"{path}: weights are for model {manifest.get('model')!r}, not {want_model!r}")
    diff = _first_difference(manifest.get("arch"), _canonical(expected_arch))
    if diff:
        raise WeightsError(f"{path}: architecture mismatch: {diff}")
    checked = check_arrays(arrays, expected_arch, source=str(path))
    return Weights(model=want_model, arch=expected_arch, arrays=checked, meta=manifest.get("meta", {}), source=str(path))


def weights_from_arrays(arrays: dict, arch: dict) -> Weights:
    """Checked :class:`Weights` from an in-memory dict of arrays (same names as in a file)."""
    return Weights(model=arch.get("model", "?"), arch=arch, arrays=check_arrays(arrays, arch), source="<arrays>")


def resolve_weights(weights, arch: dict, default: Path, script: str) -> Weights:
    """Weights from a path, a dict of arrays, a :class:`Weights`, or the shipped default file."""
    if isinstance(weights, Weights):
        diff = _first_difference(_canonical(weights.arch), _canonical(arch))
        if diff:
            raise WeightsError(f"{weights.source}: architecture mismatch: {diff}")
        return weights
    if isinstance(weights, dict):
        return weights_from_arrays(weights, arch)
    path = default if weights is None else Path(weights)
    if weights is None and not path.is_file():
        raise FileNotFoundError(
            f"no {arch['model'].upper()} weights at {path}: train them with `python {script}` "
            f"(needs simulator data), or pass weights= a .npz path or a dict of arrays"
        )
    return load_weights(path, arch)
