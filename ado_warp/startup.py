"""Start-up time of the planner: from a new process to every model's first command.

Three ways a process can start (each in a child process of its own, so nothing of the parent's
Warp state is reused):

* ``cold``: an empty Warp kernel cache (``WARP_CACHE_PATH`` set to a new folder): every module the
  planner launches is JIT-compiled (first start after an install or a source change);
* ``warm``: the same cache again, now holding what ``cold`` compiled (every later start);
* ``prebuilt`` (CUDA only): a new empty cache and the modules of an ``ado-warp build-kernels``
  folder loaded with :func:`ado_warp.aot.use_prebuilt` (the robot's start without compiling).

The child times its phases: ``import`` (``import warp``, ``wp.init()`` and the project's modules),
``prebuilt`` (loading the kernels folder), then per model the model and planner construction (on
CUDA it compiles or loads, and captures the cycle's graph) and the first ``step``; ``total`` is
the child's wall time from interpreter start-up to its last command, measured by the parent. It
also counts the modules that landed in its cache (``compiled``: what it JIT-compiled).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MODES = ("cold", "warm", "prebuilt")

_CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import numpy as np
import warp as wp
wp.config.quiet = True
wp.init()
from ado_warp.config import make_config
from ado_warp.models import make_model
from ado_warp.planner import MPPIPlanner
from ado_warp.terrain import TerrainMap
device, models, samples, kernels = sys.argv[1], sys.argv[2].split(","), int(sys.argv[3]), sys.argv[4]
out = {"import_s": time.perf_counter() - t0}
cfg = make_config(mppi={"samples": samples})
t = time.perf_counter()
if kernels:
    from ado_warp import aot
    rep = aot.use_prebuilt(kernels, device, cfg, tuple(models))
    out["loaded"], out["missing"] = len(rep.loaded), [m for m, _ in rep.missing]
out["prebuilt_s"] = time.perf_counter() - t
tmap = TerrainMap(cfg.map, cfg.vehicle, centre=np.zeros(2), device=device)
for name in models:
    t = time.perf_counter()
    planner = MPPIPlanner(cfg, make_model(name, cfg.vehicle, dt=cfg.mppi.dt, device=device), tmap)
    planner.set_path([[0.0, 0.0], [5.0, 0.0]])
    t1 = time.perf_counter()
    cmd = planner.step(np.zeros(9)).command
    out[name] = {"construct_s": t1 - t, "first_step_s": time.perf_counter() - t1, "command": cmd.tolist()}
print(json.dumps(out))
"""


def _cache_modules(cache: Path) -> int:
    """Compiled modules in a Warp kernel cache folder (one ``wp_<name>_<hash>`` folder each)."""
    return sum(1 for p in cache.rglob("wp_*") if p.is_dir())


def run_child(mode: str, cache: Path, device: str, models, samples: int, kernels: str | None = None) -> dict:
    """One start-up in a new process with the kernel cache ``cache``; its phases (see the module doc).

    Raises:
        RuntimeError: the child failed (its stderr's last lines in the message).
    """
    env = dict(os.environ, WARP_CACHE_PATH=str(cache))
    env.pop("ADO_WARP_KERNELS", None)
    before = _cache_modules(cache)
    t = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", _CHILD, device, ",".join(models), str(samples), kernels or ""],
                          capture_output=True, text=True, env=env)  # fmt: skip
    total = time.perf_counter() - t
    if done.returncode != 0:
        tail = "\n".join(done.stderr.strip().splitlines()[-5:])
        raise RuntimeError(f"start-up ({mode}) failed with exit code {done.returncode}:\n{tail}")
    res = json.loads(done.stdout.strip().splitlines()[-1])
    return res | {"mode": mode, "total_s": total, "compiled": _cache_modules(cache) - before}


def measure(device: str, models=("m1", "m2", "m3"), samples: int = 2000, *, modes=MODES, kernels: str | None = None,
            workdir: str | Path | None = None, progress=None) -> list[dict]:
    """Start-up rows for each of ``modes`` (in order; ``warm`` reuses ``cold``'s cache, or a new
    cache filled by an untimed start when ``cold`` is not among them).

    Args:
        device: Warp device string (``prebuilt`` needs a CUDA one).
        models: the planner's models, in the order they are built.
        samples: K of the planner.
        modes: a subset of :data:`MODES`.
        kernels: a ``build-kernels`` folder for ``prebuilt`` (default: one built now, for the
            device's arch, into ``workdir``, untimed).
        workdir: where the caches (and a built kernels folder) go (default: a temporary folder).
        progress: callable(str) told of each start (e.g. ``print`` to stderr).

    Raises:
        ValueError: an unknown mode, or ``prebuilt`` on a device that is not CUDA.
    """
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise ValueError(f"modes {bad}: expected some of {', '.join(MODES)}")
    if "prebuilt" in modes and not device.startswith("cuda"):
        raise ValueError(f"device = {device}: prebuilt kernels are CUDA binaries (modes cold and warm run on any device)")
    say = progress or (lambda _s: None)
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        tmp = Path(tmp)
        jit = tmp / "cache-jit"
        jit.mkdir()
        rows = []
        for mode in modes:
            if mode == "warm" and _cache_modules(jit) == 0:
                say("start-up: filling a cache for warm (untimed)")
                run_child("fill", jit, device, models, samples)
            if mode == "prebuilt":
                if kernels is None:
                    from ado_warp import aot
                    from ado_warp.config import make_config
                    import warp as wp

                    cfg = make_config(mppi={"samples": samples})
                    say("start-up: building the kernels for prebuilt (untimed)")
                    kernels = str(tmp / "kernels")
                    aot.build([wp.get_device(device).arch], kernels, cfg, tuple(models))
                cache = tmp / "cache-prebuilt"
                cache.mkdir()
            else:
                cache = jit
            say(f"start-up: {mode}")
            rows.append(run_child(mode, cache, device, models, samples, kernels if mode == "prebuilt" else None))
        return rows


def table(rows: list[dict], models, meta: dict) -> str:
    """Markdown table of :func:`measure`'s rows."""
    head = "| start | total s | import s | prebuilt load s | " + " | ".join(
        f"{m} construct + first step s" for m in models) + " | modules compiled |"
    lines = [f"Start-up on {meta.get('device', '?')}, K = {meta.get('samples', '?')} "
             "(a new process each; total = interpreter start to the last model's first command)", "",
             head, "|" + "---|" * (head.count("|") - 1)]  # fmt: skip
    for r in rows:
        per = " | ".join(f"{r[m]['construct_s']:.2f} + {r[m]['first_step_s']:.3f}" for m in models)
        pre = f"{r['prebuilt_s']:.2f}" if r["mode"] == "prebuilt" else ""
        lines.append(f"| {r['mode']} | {r['total_s']:.2f} | {r['import_s']:.2f} | {pre} | {per} | {r['compiled']} |")
    return "\n".join(lines) + "\n"
