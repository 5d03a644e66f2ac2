"""Ahead-of-time (AOT) compilation of the planner's Warp modules, and loading them at start-up.

``ado-warp build-kernels --arch sm_87`` compiles, on any machine with Warp's NVRTC (no GPU
needed), every Warp module the CUDA planner launches, so the robot starts without JIT
compilation; ``ado-warp sim --kernels DIR`` (or the environment variable ``ADO_WARP_KERNELS``)
loads them before the first launch.

Design (from Warp 1.19's ``Module.load`` / ``compile_aot_module`` / ``load_aot_module``):

* **What is compiled.** The compile unit is a Warp *module* (a Python module's kernels, or one
  ``module="unique"`` kernel of a factory such as :func:`ado_warp.kernels.nn.dense_tile_kernel`)
  at one *block size*: Warp hashes and names a module per ``block_dim``, and a launch with
  ``block_dim=32`` looks for the 32-thread variant only. :func:`planner_modules` therefore
  records what a CUDA planner launches rather than listing it by hand: it builds the models with
  the implementation ``impl="auto"`` picks on CUDA (M2 fused-warp, M3 fused, the shipped weights),
  a planner and a terrain map of the configuration (K = 2000, H = 30 by default), and runs one
  planning cycle with ``wp.launch`` / ``wp.launch_tiled`` replaced by recorders (nothing is
  executed; the arrays live on the CPU). The per-configuration kernels (M2's block kernel, M3's
  fused kernel) come into existence exactly as the CUDA planner makes them, and each
  (module, block size) pair is taken with the block size a CUDA launch resolves to (256 when a
  launch gives none). The control stack's terrain-map update, its history append, which runs
  inside the planner's graph, and the competence kernel of the orchestrator's replays are added
  as whole modules (:data:`STACK_MODULES`, ``stack=True``); proactive ADO's (``clusters`` = the
  semantic calibration's K) add the semantic map's module and the two terrain-context kernels
  for that K at their block sizes (:data:`SEMANTIC_MODULES`). Modules without compilable kernels (``kernels.layout``, ``kernels.nn``:
  functions and factories only) never appear, as no launch names them.
* **Where artifacts go.** ``build`` writes ``OUT/<id>/<id>.sm<arch>.cubin`` (or ``.ptx`` where
  NVRTC cannot emit a cubin for the arch) plus ``OUT/<id>/<id>.meta``, ``<id>`` =
  ``wp_<module name>_<first 7 hex of the module hash>``: the layout of Warp's kernel cache, and
  ``OUT/manifest.json``.
* **How they are loaded.** Warp's normal load path cannot be pointed at that folder: on CUDA it
  JIT-compiles PTX for ``min(device arch, default PTX arch)`` (sm_75 with a recent driver), so a
  cubin for the device's own arch is never looked up, and pointing ``kernel_cache_dir`` at the
  folder would also make every JIT fallback write into it. :func:`use_prebuilt` therefore calls
  ``wp.load_aot_module`` for each module of the manifest (at its block size, for the device's
  arch) before the first launch; Warp keeps the loaded executable per (device, block size) and a
  later launch whose module hash still matches uses it without compiling. A module whose hash has
  changed (source edited, other weights shape or options), a Warp version or CUDA toolkit other
  than the one that built the folder (a Warp wheel built for CUDA 12, as a Jetson's driver needs,
  is another build: build the kernels with that wheel), or a device arch that was not built gives
  a warning naming the module (or the reason) and is left to Warp's JIT: never an error.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import warp as wp

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
"""File name of the manifest inside a kernels folder."""
MANIFEST_VERSION = 1
"""Layout version of :data:`MANIFEST`."""
ENV_VAR = "ADO_WARP_KERNELS"
"""Environment variable naming a kernels folder (``ado-warp sim`` uses it when ``--kernels`` is absent)."""
CUDA_DEFAULT_BLOCK = 256
"""Block size of a CUDA launch that gives none (Warp's default)."""
STACK_MODULES = ("ado_warp.kernels.terrain", "ado_warp.history", "ado_warp.kernels.competence")
"""Warp modules of the control stack launched around the planner, all at the default block size:
the terrain map's update (predict, depth points, recentring), the history append (inside the
planner's graph) and the replay error of the orchestrator."""
SEMANTIC_MODULES = ("ado_warp.kernels.semantics",)
"""Warp modules of proactive ADO's semantic map (PCA, mixture, projection; default block size). The
terrain-context kernel of the planner's graph is a factory per cluster count
(:func:`ado_warp.kernels.proactive.context_kernels`), added for the ``clusters`` given."""


@dataclass
class PlannerModule:
    """One Warp module at one block size that a CUDA planner launches.

    Attributes:
        module: the ``warp`` Module object.
        block_dim: threads per block of its CUDA launches.
        models: the models whose cycle launches it (``"stack"`` for :data:`STACK_MODULES`).
        kernels: names of the kernels launched from it.
    """

    module: object
    block_dim: int
    models: list[str] = field(default_factory=list)
    kernels: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        """The Warp module's name (e.g. ``ado_warp.kernels.mppi``)."""
        return self.module.name

    def _with_block(self):
        return _block_dim(self.module, self.block_dim)

    def hash(self) -> str:
        """The live module's content hash at :attr:`block_dim`, hex."""
        return self.module.get_module_hash(self.block_dim).hex()

    def identifier(self) -> str:
        """Warp's cache name of the module at :attr:`block_dim`, ``wp_<name>_<hash[:7]>``."""
        return self.module.get_module_identifier(block_dim=self.block_dim)


@contextlib.contextmanager
def _block_dim(module, block_dim: int):
    """Temporarily make ``block_dim`` the module's default (what compile/load_aot_module use)."""
    old = module.options["block_dim"]
    module.options["block_dim"] = int(block_dim)
    try:
        yield module
    finally:
        module.options["block_dim"] = old


@contextlib.contextmanager
def _record_launches(found: dict, model: str):
    """Replace ``wp.launch`` and ``wp.launch_tiled`` by recorders of (module, CUDA block size)."""
    real = wp.launch, wp.launch_tiled

    def note(kernel, block_dim):
        bd = CUDA_DEFAULT_BLOCK if block_dim is None or block_dim <= 0 else int(block_dim)
        key = (id(kernel.module), bd)
        entry = found.setdefault(key, PlannerModule(kernel.module, bd))
        if model not in entry.models:
            entry.models.append(model)
        if kernel.key not in entry.kernels:
            entry.kernels.append(kernel.key)

    def launch(kernel, dim, inputs=(), outputs=(), *args, block_dim=None, **kw):
        note(kernel, block_dim)

    def launch_tiled(kernel, dim, inputs=(), outputs=(), *args, block_dim=None, **kw):
        note(kernel, block_dim)

    # the models shape their launches as for wide CUDA blocks (a CPU block is otherwise one
    # thread, and the block-per-samples rollouts then put one sample in a block)
    real_cpu_blocks = wp.config.enable_cpu_blocks
    wp.launch, wp.launch_tiled = launch, launch_tiled
    wp.config.enable_cpu_blocks = True
    try:
        yield
    finally:
        wp.launch, wp.launch_tiled = real
        wp.config.enable_cpu_blocks = real_cpu_blocks


def planner_modules(cfg=None, models=("m1", "m2", "m3"), *, weights: dict | None = None, stack: bool = True,
                    clusters: int | None = None) -> list[PlannerModule]:
    """The Warp modules (with block sizes) that a CUDA planner launches for each model.

    Builds the models as on CUDA (``impl`` = the model's ``AUTO_IMPL["cuda"]``; the arrays stay on
    the CPU), a terrain map and a planner of ``cfg``, and records one planning cycle per model
    (see the module docstring); nothing runs on a device and nothing is compiled. The factory
    kernels are cached, so a CUDA planner built afterwards launches these very modules.

    Args:
        cfg: an :class:`ado_warp.config.Config` (default: the defaults: K = 2000, H = 30).
        models: registry names of the models.
        weights: ``{name: weights file or arrays}`` for the learned models (default: the shipped ones).
        stack: add :data:`STACK_MODULES`.
        clusters: with ``stack``, also proactive ADO's modules for a semantic calibration of this
            many clusters (:data:`SEMANTIC_MODULES` and the terrain-context kernel); None: none.

    Returns:
        One :class:`PlannerModule` per (module, block size), in first-launch order.

    Raises:
        ValueError: an unknown model name (named).
    """
    import numpy as np

    from ado_warp.config import Config
    from ado_warp.models import REGISTRY
    from ado_warp.planner import MPPIPlanner
    from ado_warp.terrain import TerrainMap

    cfg = Config() if cfg is None else cfg
    unknown = [m for m in models if m not in REGISTRY]
    if unknown:
        raise ValueError(f"models: unknown {unknown}; known models are {sorted(REGISTRY)}")
    if clusters is not None and (isinstance(clusters, bool) or not isinstance(clusters, int) or clusters < 1):
        raise ValueError(f"clusters = {clusters!r}: expected the semantic calibration's cluster count (an integer >= 1)")
    weights = weights or {}
    found: dict = {}
    planner = None
    for name in models:
        cls = REGISTRY[name]
        opts = {}
        if hasattr(cls, "AUTO_IMPL"):
            opts["impl"] = cls.AUTO_IMPL["cuda"]
            if name in weights:
                opts["weights"] = weights[name]
        model = cls(cfg.vehicle, dt=cfg.mppi.dt, device="cpu", **opts)
        if planner is None:
            with _record_launches(found, "map"):  # the terrain map's set-up launches, if any
                terrain = TerrainMap(cfg.map, cfg.vehicle, centre=np.zeros(2), device="cpu")
            with _record_launches(found, name):
                planner = MPPIPlanner(cfg, model, terrain, device="cpu", use_graph=False)
        with _record_launches(found, name):
            planner._launch_cycle(model)
    out = list(found.values())
    if stack:
        import importlib

        for mod in STACK_MODULES + (SEMANTIC_MODULES if clusters is not None else ()):
            m = wp.get_module(importlib.import_module(mod).__name__)
            if not any(p.module is m and p.block_dim == CUDA_DEFAULT_BLOCK for p in out):
                out.append(PlannerModule(m, CUDA_DEFAULT_BLOCK, ["stack"], sorted(m.kernels)))
        if clusters is not None:
            from ado_warp.kernels import proactive

            kern = proactive.context_kernels(clusters)
            for k, block in ((kern.sums, proactive.SUMS_BLOCK), (kern.combine, proactive.COMBINE_BLOCK)):
                out.append(PlannerModule(k.module, block, ["stack"], [k.key]))
    return out


def parse_arch(text) -> int:
    """A CUDA architecture from ``"sm_87"``, ``"sm87"``, ``"87"`` or 87.

    Raises:
        ValueError: anything else, or an arch below sm_50, naming the value.
    """
    m = re.fullmatch(r"(?:sm_?)?(\d{2,3})", str(text).strip().lower())
    if m is None or int(m.group(1)) < 50:
        raise ValueError(f"--arch {text!r}: expected a CUDA architecture such as sm_87, sm_90 or 87")
    return int(m.group(1))


def _artifact_files(folder: Path, ident: str, arch: int) -> list[Path]:
    return sorted(p for p in folder.glob(f"{ident}.sm{arch}*") if p.suffix in (".cubin", ".ptx"))


def build(archs, out_dir, cfg=None, models=("m1", "m2", "m3"), *, weights: dict | None = None, stack: bool = True,
          clusters: int | None = None, progress=None) -> dict:
    """Compile every planner module (:func:`planner_modules`) for each CUDA arch into ``out_dir``.

    Works without a GPU (Warp's NVRTC). Writes the kernel-cache layout described in the module
    docstring and ``out_dir/manifest.json``.

    Args:
        archs: CUDA architectures (e.g. ``[87, 90]`` or ``["sm_87"]``).
        out_dir: output folder (created).
        cfg, models, weights, stack, clusters: as :func:`planner_modules`.
        progress: ``progress(entry)`` called after each module with its manifest entry (or None).

    Returns:
        The manifest: ``{"manifest_version", "warp", "cuda_toolkit", "archs", "provenance", "config": {samples,
        horizon, models, stack, clusters}, "total_s", "modules": [{name, block_dim, hash, identifier, models, kernels,
        artifacts: {arch: [file names]}, bytes, compile_s}]}``; compile_s [s], bytes: every file of the
        module's folder (binaries, meta, the generated CUDA source).

    Raises:
        ValueError: a bad arch (named).
        RuntimeError: a module that fails to compile (named).
    """
    from ado_warp.config import Config
    from ado_warp.provenance import run_provenance

    archs = sorted({parse_arch(a) for a in archs})
    if not archs:
        raise ValueError("archs: give at least one CUDA architecture, e.g. sm_87")
    cfg = Config() if cfg is None else cfg
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    wp.init()
    t_all = time.perf_counter()
    mods = planner_modules(cfg, models, weights=weights, stack=stack, clusters=clusters)
    entries = []
    for pm in mods:
        ident = pm.identifier()
        folder = out / ident
        t0 = time.perf_counter()
        with pm._with_block():
            try:
                wp.compile_aot_module(pm.module, arch=archs, module_dir=folder)
            except Exception as e:
                raise RuntimeError(f"module {pm.name} (block_dim {pm.block_dim}): AOT compile failed: {e}") from e
        dt = time.perf_counter() - t0
        files = {str(a): [p.name for p in _artifact_files(folder, ident, a)] for a in archs}
        missing = [a for a, f in files.items() if not f]
        if missing:
            raise RuntimeError(f"module {pm.name}: no binary for sm_{missing[0]} in {folder}")
        size = sum(p.stat().st_size for p in folder.iterdir() if p.is_file())
        entry = {
            "name": pm.name, "block_dim": pm.block_dim, "hash": pm.hash(), "identifier": ident, "models": pm.models,
            "kernels": pm.kernels, "artifacts": files, "bytes": size, "compile_s": round(dt, 3),
        }  # fmt: skip
        entries.append(entry)
        if progress is not None:
            progress(entry)
    manifest = {
        "manifest_version": MANIFEST_VERSION,
        "warp": wp.__version__,
        "cuda_toolkit": _toolkit(),
        "archs": archs,
        "config": {"samples": cfg.mppi.samples, "horizon": cfg.mppi.horizon, "models": list(models), "stack": stack,
                   "clusters": clusters},
        "provenance": run_provenance(),
        "total_s": round(time.perf_counter() - t_all, 3),
        "modules": entries,
    }
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def _toolkit() -> str:
    """The CUDA toolkit (NVRTC) of this Warp build, "13.4"; its cubins need a driver of that major."""
    v = wp.get_cuda_toolkit_version()
    return ".".join(map(str, v)) if v else "none"


@dataclass
class PrebuiltReport:
    """What :func:`use_prebuilt` did.

    Attributes:
        loaded: identifiers of the modules loaded from the folder.
        missing: ``(module name, reason)`` of the planner modules left to Warp's JIT.
        warnings: the warnings logged.
    """

    loaded: list[str] = field(default_factory=list)
    missing: list[tuple[str, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """One line: counts and the missing modules."""
        s = f"prebuilt kernels: {len(self.loaded)} modules loaded, {len(self.missing)} left to JIT"
        if self.missing:
            s += " (" + "; ".join(f"{n}: {r}" for n, r in self.missing) + ")"
        return s


def match_manifest(out_dir, mods: list[PlannerModule], arch: int) -> tuple[list[tuple[PlannerModule, Path]], PrebuiltReport]:
    """Which of ``mods`` the folder ``out_dir`` holds for ``arch`` (host only: reads the manifest).

    Args:
        out_dir: a folder written by :func:`build`.
        mods: the live planner modules (:func:`planner_modules`).
        arch: the device's CUDA architecture (e.g. 87).

    Returns:
        ``([(module, its folder)], report)``: the modules to load, and a :class:`PrebuiltReport`
        whose ``missing`` and ``warnings`` name every module left to JIT and why (no manifest, a
        Warp version or arch not built, a module hash not built); nothing is logged or raised.
    """
    rep = PrebuiltReport()
    out = Path(out_dir)
    path = out / MANIFEST

    def none(reason):
        rep.warnings.append(f"prebuilt kernels {out}: {reason}; every module is JIT-compiled")
        rep.missing.extend((pm.name, reason) for pm in mods)
        return [], rep

    try:
        manifest = json.loads(path.read_text())
        built = {(m["identifier"], int(m["block_dim"])): m for m in manifest["modules"]}
        archs = [int(a) for a in manifest["archs"]]
        version = manifest["warp"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        return none(f"no readable manifest {path} ({type(e).__name__}: {e})")
    if version != wp.__version__:
        return none(f"built with Warp {version}, running Warp {wp.__version__}")
    if manifest.get("cuda_toolkit", _toolkit()) != _toolkit():
        return none(f"built with CUDA toolkit {manifest['cuda_toolkit']}, this Warp build has {_toolkit()}")
    if int(arch) not in archs:
        return none(f"built for {', '.join(f'sm_{a}' for a in archs)}, the device is sm_{arch}")
    todo = []
    for pm in mods:
        ident = pm.identifier()
        if (ident, pm.block_dim) in built:
            todo.append((pm, out / ident))
            continue
        names = [m["identifier"] for m in manifest["modules"] if m["name"] == pm.name]
        reason = (f"module hash changed (built {', '.join(names)}, now {ident})" if names
                  else "not in the manifest (other models or configuration at build time)")
        rep.warnings.append(f"prebuilt kernels: module {pm.name} (block_dim {pm.block_dim}): {reason}; JIT-compiled")
        rep.missing.append((pm.name, reason))
    return todo, rep


def use_prebuilt(out_dir, device=None, cfg=None, models=("m1", "m2", "m3"), *, weights: dict | None = None,
                 stack: bool = True, clusters: int | None = None) -> PrebuiltReport:
    """Load the prebuilt modules of ``out_dir`` (:func:`build`) for a CUDA device; never raises on a mismatch.

    Call before the planner (or anything else) first launches on ``device``. Every planner module
    of ``cfg`` and ``models`` (:func:`planner_modules`) whose current hash and block size are in
    the manifest and whose binary for the device's arch exists is loaded with
    ``wp.load_aot_module``; the others are reported missing (with a logged warning naming each,
    :func:`match_manifest`) and are JIT-compiled by Warp on first launch, as without prebuilt
    kernels.

    Args:
        out_dir: a folder written by :func:`build`.
        device: a CUDA Warp device (default: Warp's default device).
        cfg, models, weights, stack, clusters: as :func:`planner_modules` (the planner and stack
            about to be built; ``clusters`` for proactive ADO).

    Returns:
        A :class:`PrebuiltReport`.

    Raises:
        ValueError: ``device`` is not a CUDA device.
    """
    dev = wp.get_device(device)
    if not dev.is_cuda:
        raise ValueError(f"device = {dev}: prebuilt kernels are CUDA binaries; use a CUDA device or JIT on the CPU")
    todo, rep = match_manifest(out_dir, planner_modules(cfg, models, weights=weights, stack=stack, clusters=clusters),
                               dev.arch)
    for pm, folder in todo:
        try:
            with pm._with_block():
                wp.load_aot_module(pm.module, device=dev, arch=dev.arch, module_dir=folder)
        except Exception as e:  # a missing or unloadable binary: JIT instead
            reason = f"load failed ({type(e).__name__}: {e})"
            rep.warnings.append(f"prebuilt kernels: module {pm.name} (block_dim {pm.block_dim}): {reason}; JIT-compiled")
            rep.missing.append((pm.name, reason))
            continue
        rep.loaded.append(pm.identifier())
    for w in rep.warnings:
        log.warning(w)
    log.info(rep.summary())
    return rep


def kernels_dir_from_env() -> str | None:
    """The kernels folder named by :data:`ENV_VAR`, or None when unset or empty."""
    v = os.environ.get(ENV_VAR, "").strip()
    return v or None
