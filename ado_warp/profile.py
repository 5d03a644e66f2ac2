"""Where a planning cycle's time goes: per-kernel, host-side and whole-cycle times of an MPPIPlanner.

:func:`profile_cycle` runs ``repeats`` rounds of a planner's cycle from one state and returns a
:class:`CycleProfile`. Each round runs the cycle several ways:

1. ``planner.step(state)`` itself: its ``latency`` is the whole cycle as the planner runs it (the
   captured graph, the direct launches where the planner has none).
2. The same steps as :meth:`ado_warp.planner.MPPIPlanner.step`, with a host timer between them:
   state check and staging, path window and staging (the staged inputs are copied in by the
   cycle's first launch, inside the graph on CUDA), the launch (``wp.capture_launch`` of the
   graph, or the cycle's launches without one), and waiting for and reading back the command.
3. CUDA with a graph only: the graph cycle again under Warp's CUDA activity timing
   (``wp.timing_begin``), for the graph's time on the device. Warp records no kernel *inside* a
   captured graph (its timing ranges skip capturing streams and a graph launch is one "graph"
   record), so the kernels are timed from an uncaptured cycle:
4. The cycle's launches run directly (uncaptured, ``planner._launch_cycle``) with ``wp.launch`` and
   ``wp.launch_tiled`` wrapped by a recorder that notes each launch's kernel, launch dimensions,
   stage (pre-cycle hooks, sampling, rollout, critics, weights, update, post-cycle hooks) and the
   host wall time of the launch call. On the CPU a Warp launch runs the kernel before it returns,
   so **CPU kernel times are host wall times of each launch** (kernel plus launch overhead); on
   CUDA this time is only the enqueue cost.
5. CUDA only: the uncaptured cycle again under Warp's CUDA activity timing; each kernel record is
   matched, in launch order, to the recorded launch, which gives each kernel's device time, and
   the copies (memcpy HtoD of the staged state and path, DtoH of the read-out) and memsets come with
   their device times too.

On CUDA each kernel also gets its :class:`KernelResources` from the driver (registers and local
memory per thread, shared memory, resident blocks per SM at its launch's block size): what a
kernel's time is bounded by when it runs far from the device's throughput.

Times are grouped per cycle: a kernel launched n times per cycle (e.g. once per horizon step) is
one row with ``calls = n`` and the sum of its n times per cycle; means and medians are over the
repeats [us].

The planner's own state (warm start, noise counter, temperature, buffers, read-outs, path index) is
saved before and restored after, so the planner's next ``step`` gives what it would have given
without the profiling. Work of the pre- and post-cycle hooks on other objects (e.g. the control
stack's history append) is not undone: profile a planner without hooks, or accept that they ran
3 to 5 times per round (``repeats + warmup`` rounds) more.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import statistics
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import warp as wp

from ado_warp.kernels import mppi as mk
from ado_warp.kernels import weights as wk
from ado_warp.planner import check_state

PLANNER_STAGES = {
    mk.sample_controls_kernel.key: "sampling",
    mk.path_critic_kernel.key: "critics",
    mk.step_critics_kernel.key: "critics",
    mk.critics_kernel.key: "critics",
    wk.softmax_weights_kernel.key: "weights",
    wk.update_nominal_kernel.key: "update",
}
"""Stage of each of the planner's own kernels (the model's kernels are "rollout", the hooks'
"pre_cycle" / "post_cycle")."""

STAGE_ORDER = ("pre_cycle", "sampling", "rollout", "critics", "weights", "update", "post_cycle", "cycle")

HOST_PARTS = ("state check + staging", "path window + staging", "launch", "wait + read back command")
"""The host-side parts of :meth:`ado_warp.planner.MPPIPlanner.step`, in order."""

_PLANNER_ARRAYS = ("x0", "nominal", "controls", "states", "cost", "critic", "weights", "_readout", "temperature", "seed",
                   "path", "path_length")  # fmt: skip


@dataclass
class Timing:
    """Mean and median of a time per cycle over the repeats [us]."""

    mean_us: float
    median_us: float

    @classmethod
    def of(cls, seconds) -> Timing:
        """From per-repeat times [s]."""
        us = [float(s) * 1e6 for s in seconds]
        return cls(statistics.fmean(us), statistics.median(us))


@dataclass
class KernelResources:
    """What one compiled CUDA kernel asks of a streaming multiprocessor (SM), from the CUDA driver
    (``cuFuncGetAttribute``, ``cuOccupancyMaxActiveBlocksPerMultiprocessor``).

    Attributes:
        block_dim: threads per block of the launch.
        registers: registers per thread.
        local_bytes: local memory per thread [bytes]: register spills and arrays the compiler could
            not keep in registers (0 is what a fast kernel shows).
        static_smem_bytes: statically allocated shared memory per block [bytes].
        dynamic_smem_bytes: dynamic shared memory the launch asks for per block [bytes] (Warp's tiles).
        blocks_per_sm: blocks of this size resident on one SM at once (the occupancy limit of
            registers, shared memory and threads).
        occupancy: resident warps over the most an SM holds (``blocks_per_sm`` x warps per block
            / max threads per SM x 32).
    """

    block_dim: int
    registers: int
    local_bytes: int
    static_smem_bytes: int
    dynamic_smem_bytes: int
    blocks_per_sm: int
    occupancy: float


_CU_FUNC_ATTRIBUTE = {"static_smem_bytes": 1, "local_bytes": 3, "registers": 4}
_CU_DEVICE_ATTRIBUTE_MAX_THREADS_PER_MULTIPROCESSOR = 39


def _cuda_driver():
    try:
        return ctypes.CDLL("libcuda.so.1")
    except OSError:
        return ctypes.CDLL("nvcuda.dll")  # Windows


def _cu_check(code: int, what: str) -> None:
    if code != 0:
        raise RuntimeError(f"{what} returned CUDA error {code}")


def kernel_resources(kernel, device, block_dim: int | None = None) -> KernelResources:
    """The :class:`KernelResources` of ``kernel`` compiled for ``device`` at ``block_dim`` threads
    per block (None: its module's default), loading its module there if it is not loaded yet.

    Raises:
        ValueError: ``device`` is not a CUDA device.
        RuntimeError: a CUDA driver call failed (the call and its error code).
    """
    device = wp.get_device(device)
    if not device.is_cuda:
        raise ValueError(f"device = {device}: kernel resources exist only for a CUDA device")
    module_exec = kernel.module.load(device, block_dim)
    hooks = module_exec.get_kernel_hooks(kernel)
    threads = int(module_exec.block_dim)
    func = ctypes.c_void_p(hooks.forward)
    cu = _cuda_driver()
    attrs = {}
    for name, attr in _CU_FUNC_ATTRIBUTE.items():
        v = ctypes.c_int(0)
        _cu_check(cu.cuFuncGetAttribute(ctypes.byref(v), ctypes.c_int(attr), func), f"cuFuncGetAttribute({name})")
        attrs[name] = int(v.value)
    dyn = int(hooks.forward_smem_bytes)
    with wp.ScopedDevice(device):  # the occupancy query runs in the current context
        blocks = ctypes.c_int(0)
        _cu_check(cu.cuOccupancyMaxActiveBlocksPerMultiprocessor(ctypes.byref(blocks), func, ctypes.c_int(threads),
                                                                 ctypes.c_size_t(dyn)),
                  "cuOccupancyMaxActiveBlocksPerMultiprocessor")  # fmt: skip
        dev, per_sm = ctypes.c_int(0), ctypes.c_int(0)
        _cu_check(cu.cuDeviceGet(ctypes.byref(dev), ctypes.c_int(device.ordinal)), "cuDeviceGet")
        _cu_check(cu.cuDeviceGetAttribute(ctypes.byref(per_sm), ctypes.c_int(_CU_DEVICE_ATTRIBUTE_MAX_THREADS_PER_MULTIPROCESSOR),
                                          dev), "cuDeviceGetAttribute")  # fmt: skip
    warps = -(-threads // 32)
    return KernelResources(block_dim=threads, dynamic_smem_bytes=dyn, blocks_per_sm=int(blocks.value),
                           occupancy=int(blocks.value) * warps / (per_sm.value // 32), **attrs)  # fmt: skip


def _kernel_name(kernel) -> str:
    """A kernel's Warp key, a factory's inner kernel as ``factory.inner``."""
    return kernel.key.replace("__locals__", ".")


def launch_resources(fn, device) -> dict[str, KernelResources]:
    """Run ``fn()`` (launches on CUDA ``device``, not captured) with its ``wp.launch`` /
    ``wp.launch_tiled`` calls recorded, and return the :class:`KernelResources` of each kernel it
    launched, by key (factory kernels ``factory.inner``), at the block size of its first launch.

    Raises:
        ValueError: ``device`` is not a CUDA device.
        RuntimeError: a CUDA driver call failed.
    """
    device = wp.get_device(device)
    if not device.is_cuda:
        raise ValueError(f"device = {device}: kernel resources exist only for a CUDA device")
    rec = _Recorder()
    with rec.active():
        fn()
    out = {}
    for ln in rec.launches:
        key = _kernel_name(ln.kernel)
        if key not in out:
            out[key] = kernel_resources(ln.kernel, device, ln.block_dim)
    return out


@dataclass
class KernelTime:
    """One kernel of the cycle (or, in ``CycleProfile.transfers``, one kind of copy / memset).

    Attributes:
        name: the kernel's Warp key (factory kernels: ``factory.inner``; a ``#2`` suffix tells a
            second kernel of the same key apart, e.g. a dense layer of other sizes), or Warp's
            activity name for a transfer ("memcpy HtoD", ...).
        stage: "pre_cycle", "sampling", "rollout", "critics", "weights", "update", "post_cycle",
            or "transfer".
        dim: launch dimensions (of every call, or "varies").
        calls: launches per cycle.
        time: per cycle, all its calls together [us]: the device time on CUDA, the host wall time
            of the launches on the CPU.
        launch_host: per cycle, host wall time of the launch calls [us] (on CUDA the enqueue cost;
            on the CPU equal to ``time``); None for transfers.
        resources: CUDA only: the kernel's :class:`KernelResources` at its launch's block size
            (None on the CPU, for transfers, and where the driver could not be asked: see
            ``CycleProfile.resources_error``).
    """

    name: str
    stage: str
    dim: str
    calls: float
    time: Timing
    launch_host: Timing | None = None
    resources: KernelResources | None = None


@dataclass
class CycleProfile:
    """Where one planner cycle's time goes (see the module docstring for how each time is taken).

    Attributes:
        model: the planner's active model; ``impl`` its implementation ("kernel" for M1).
        device: Warp device ("cpu", "cuda:0") and ``device_name`` its name.
        samples: K; ``horizon``: H; ``repeats``: rounds timed; ``graph``: whether the planner runs a
            captured graph (CUDA, or Warp's CPU graph); ``timing``: "cuda-activity" (kernel times on the device) or
            "host" (kernel times are host wall times of each launch); ``warp``: Warp's version.
        kernels: per kernel, in launch order of first appearance.
        transfers: CUDA only: copies and memsets of the uncaptured cycle, with device times.
        host: the parts of ``step`` (:data:`HOST_PARTS`) and their "total" [us].
        cycle: whole-cycle times: "step latency" (``MPPIPlanner.step``, graph where it has one),
            "graph on device" (CUDA graph only), "uncaptured wall" (copies in, the launches run
            directly with each timed, read back), "kernels sum" (sum of ``kernels`` times).
        resources_error: CUDA only: why the kernels' resources could not be read (None: they were).
    """

    model: str
    impl: str
    device: str
    device_name: str
    samples: int
    horizon: int
    repeats: int
    graph: bool
    timing: str
    warp: str
    kernels: list[KernelTime] = field(default_factory=list)
    transfers: list[KernelTime] = field(default_factory=list)
    host: dict[str, Timing] = field(default_factory=dict)
    cycle: dict[str, Timing] = field(default_factory=dict)
    resources_error: str | None = None

    def to_dict(self) -> dict:
        """Plain-data form (times in us)."""
        return asdict(self)

    def to_json(self, indent: int = 1) -> str:
        """JSON text of :meth:`to_dict`."""
        return json.dumps(self.to_dict(), indent=indent)

    def table(self) -> str:
        """Markdown: the kernels, the host side of ``step`` and the whole cycle [us]."""
        cuda = self.timing == "cuda-activity"
        what = "device time (Warp CUDA activity timing)" if cuda else "host wall time of each launch (CPU)"
        lines = [
            f"### {self.model} ({self.impl}) on {self.device} ({self.device_name}), K = {self.samples}, "
            f"H = {self.horizon}, {self.repeats} repeats, graph: {'yes' if self.graph else 'no'}",
            "",
            f"Kernels of one uncaptured cycle; time per cycle = {what}, all calls together.",
            "",
        ]
        head = "| stage | kernel | dim | calls | mean us | median us | % of kernels |"
        if cuda:
            head += " launch (host) mean us |"
        lines += [head, "|" + "---|" * (head.count("|") - 1)]
        total = sum(k.time.mean_us for k in self.kernels) or 1.0
        for k in self.kernels:
            row = (f"| {k.stage} | {k.name} | {k.dim} | {_num(k.calls)} | {k.time.mean_us:.1f} | {k.time.median_us:.1f} | "
                   f"{100.0 * k.time.mean_us / total:.1f} |")  # fmt: skip
            if cuda:
                row += f" {k.launch_host.mean_us:.1f} |"
            lines.append(row)
        s = self.cycle["kernels sum"]
        row = f"| | **kernels, sum** | | {_num(sum(k.calls for k in self.kernels))} | {s.mean_us:.1f} | {s.median_us:.1f} | 100.0 |"
        if cuda:
            row += f" {sum(k.launch_host.mean_us for k in self.kernels):.1f} |"
        lines.append(row)
        if any(k.resources is not None for k in self.kernels):
            lines += ["", "Kernel resources (CUDA driver; local bytes are spills, blocks per SM the occupancy limit).", "",
                      "| kernel | block | registers | local bytes | shared bytes (static + dynamic) | blocks per SM | occupancy |",
                      "|---|---|---|---|---|---|---|"]  # fmt: skip
            for k in self.kernels:
                r = k.resources
                if r is not None:
                    lines.append(f"| {k.name} | {r.block_dim} | {r.registers} | {r.local_bytes} | "
                                 f"{r.static_smem_bytes} + {r.dynamic_smem_bytes} | {r.blocks_per_sm} | {r.occupancy:.2f} |")
        if self.resources_error:
            lines += ["", f"Kernel resources not read: {self.resources_error}"]
        if self.transfers:
            lines += ["", "Copies and memsets of the uncaptured cycle (device time per cycle).", "",
                      "| transfer | calls | mean us | median us |", "|---|---|---|---|"]  # fmt: skip
            lines += [f"| {t.name} | {_num(t.calls)} | {t.time.mean_us:.1f} | {t.time.median_us:.1f} |" for t in self.transfers]
        launch = "graph launch call" if self.graph else "cycle launches (uncaptured)"
        lines += ["", "Host side of `MPPIPlanner.step` (host wall time per cycle).", "",
                  "| part | mean us | median us |", "|---|---|---|"]  # fmt: skip
        for name, t in self.host.items():
            label = launch if name == "launch" else name
            lines.append(f"| {label} | {t.mean_us:.1f} | {t.median_us:.1f} |")
        lines += ["", "Whole cycle.", "", "| cycle | mean us | median us |", "|---|---|---|"]
        labels = {
            "step latency": "`MPPIPlanner.step` latency" + (" (graph)" if self.graph else " (no graph)"),
            "graph on device": "captured graph on the device",
            "uncaptured wall": "uncaptured cycle, host wall (launches timed one by one)",
            "kernels sum": "kernels, sum" + (" (device)" if cuda else " (host)"),
        }
        for name, t in self.cycle.items():
            lines.append(f"| {labels.get(name, name)} | {t.mean_us:.1f} | {t.median_us:.1f} |")
        return "\n".join(lines) + "\n"


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:.2f}"


def _dim(dim) -> str:
    if isinstance(dim, int):
        return str(dim)
    return "(" + ", ".join(str(int(d)) for d in dim) + ")"


@dataclass
class _Launch:
    kernel: object
    stage: str
    dim: str
    host_s: float
    block_dim: int | None = None


class _Recorder:
    """Replaces ``wp.launch`` / ``wp.launch_tiled`` while active; notes every launch."""

    def __init__(self):
        self.stage = "cycle"
        self.launches: list[_Launch] = []
        self._depth = 0

    def _wrap(self, real):
        def launch(kernel, *args, **kw):  # arguments passed on as given (launch_tiled wants dim= by keyword)
            if self._depth:  # a launch from inside a launch: count the outer one only
                return real(kernel, *args, **kw)
            stage = self.stage if self.stage != "cycle" else PLANNER_STAGES.get(kernel.key, "cycle")
            dim = kw["dim"] if "dim" in kw else args[0]
            self._depth += 1
            try:
                t = time.perf_counter()
                out = real(kernel, *args, **kw)
                dt = time.perf_counter() - t
            finally:
                self._depth -= 1
            self.launches.append(_Launch(kernel, stage, _dim(dim), dt, kw.get("block_dim")))
            return out

        return launch

    @contextlib.contextmanager
    def active(self):
        real = wp.launch, wp.launch_tiled
        wp.launch, wp.launch_tiled = self._wrap(real[0]), self._wrap(real[1])
        try:
            yield self
        finally:
            wp.launch, wp.launch_tiled = real

    @contextlib.contextmanager
    def staged(self, stage: str):
        old, self.stage = self.stage, stage
        try:
            yield
        finally:
            self.stage = old


class _StagedModel:
    """The model, with its rollout's launches labelled "rollout"."""

    def __init__(self, model, rec: _Recorder):
        self._model, self._rec = model, rec

    def rollout(self, *args, **kw):
        with self._rec.staged("rollout"):
            return self._model.rollout(*args, **kw)

    def __getattr__(self, name):
        return getattr(self._model, name)


def _staged_hook(hook, rec: _Recorder, stage: str):
    def run(*args):
        with rec.staged(stage):
            return hook(*args)

    return run


def _save(planner) -> dict:
    wp.synchronize_device(planner.device)
    saved = {n: getattr(planner, n).numpy().copy() for n in _PLANNER_ARRAYS}
    if planner._pinned:
        saved["_readout_h"] = planner._readout_h.numpy().copy()
        saved["_input_h"] = planner._input_h.numpy().copy()
    saved["_path_index"] = planner._path_index
    return saved


def _restore(planner, saved: dict) -> None:
    for n in _PLANNER_ARRAYS:
        getattr(planner, n).assign(saved[n])
    if planner._pinned:
        wp.synchronize_device(planner.device)
        planner._readout_h.numpy()[...] = saved["_readout_h"]  # host memory: write in place (views stay valid)
        planner._input_h.numpy()[...] = saved["_input_h"]
    planner._path_index = saved["_path_index"]
    wp.synchronize_device(planner.device)


def _timed_cycle(planner, x: np.ndarray, *, graph: bool, rec: _Recorder | None = None) -> tuple[list[float], np.ndarray]:
    """The steps of ``MPPIPlanner.step`` with a host timer between them; (part times [s], command)."""
    t0 = time.perf_counter()
    xs = check_state(x)
    planner._state_in(xs)
    t1 = time.perf_counter()
    planner._path_in(xs)
    t2 = time.perf_counter()
    if rec is None:
        planner._run(graph)
    else:
        model = planner.models[planner.active]
        hooks = planner._hooks  # wrapped for this uncaptured cycle only (the graphs keep the originals)
        planner._hooks = tuple(tuple(_staged_hook(h, rec, stage) for h in hs)
                               for hs, stage in zip(hooks, ("pre_cycle", "post_cycle")))
        try:
            planner._launch_cycle(_StagedModel(model, rec))
        finally:
            planner._hooks = hooks
    t3 = time.perf_counter()
    cmd = planner._read("command").astype(np.float64)
    t4 = time.perf_counter()
    return [t1 - t0, t2 - t1, t3 - t2, t4 - t3], cmd


def _kernel_rows(per_repeat: list[list[_Launch]], device_s: list[list[float]] | None, device=None) -> tuple[list[KernelTime], str | None]:
    """Group each repeat's launches by (stage, kernel); sums per cycle. With a CUDA ``device``, each
    row's :class:`KernelResources` too; returns (rows, why the resources could not be read or None)."""
    groups: dict[tuple, dict] = {}
    for r, launches in enumerate(per_repeat):
        for i, ln in enumerate(launches):
            g = groups.setdefault((ln.stage, id(ln.kernel)), {"kernel": ln.kernel, "stage": ln.stage, "dims": [],
                                                             "block_dim": ln.block_dim,
                                                             "calls": [0] * len(per_repeat),
                                                             "host": [0.0] * len(per_repeat),
                                                             "dev": [0.0] * len(per_repeat)})  # fmt: skip
            g["dims"].append(ln.dim)
            g["calls"][r] += 1
            g["host"][r] += ln.host_s
            if device_s is not None:
                g["dev"][r] += device_s[r][i]
    rows, seen, error = [], {}, None
    for g in groups.values():
        key = _kernel_name(g["kernel"])
        n = seen[key] = seen.get(key, 0) + 1
        dims = set(g["dims"])
        host = Timing.of(g["host"])
        rows.append(KernelTime(
            name=key if n == 1 else f"{key}#{n}",
            stage=g["stage"],
            dim=g["dims"][0] if len(dims) == 1 else "varies",
            calls=statistics.fmean(g["calls"]),
            time=Timing.of(g["dev"]) if device_s is not None else host,
            launch_host=host,
        ))  # fmt: skip
        if device is not None and error is None:
            try:
                rows[-1].resources = kernel_resources(g["kernel"], device, g["block_dim"])
            except (OSError, AttributeError, KeyError, RuntimeError) as e:  # no driver library, another Warp's internals
                error = f"{type(e).__name__}: {e}"
    if error is not None:
        for k in rows:
            k.resources = None
    order = {s: i for i, s in enumerate(STAGE_ORDER)}
    rows.sort(key=lambda k: order.get(k.stage, len(order)))  # stable: launch order within a stage
    return rows, error


def _match_device_times(launches: list[_Launch], results) -> tuple[list[float], list]:
    """Device time [s] of each launch (0 where Warp recorded none, e.g. an empty launch), and the
    other records (copies, memsets, builtin kernels).

    Warp names a kernel record "forward kernel <key>_<hash>" (or "unknown_kernel" for a function it
    did not register); with one record per launch they are matched by position, else by key.
    """
    kernel_recs = [r for r in results if r.filter == wp.TIMING_KERNEL]
    others = [r for r in results if r.filter not in (wp.TIMING_KERNEL, wp.TIMING_GRAPH)]
    if len(kernel_recs) == len(launches):  # one record per launch, in launch order (one stream)
        return [r.elapsed * 1e-3 for r in kernel_recs], others  # ms -> s
    times, j = [], 0  # else by name: a launch Warp skipped (empty grid) has no record
    for ln in launches:
        if j < len(kernel_recs) and kernel_recs[j].name.startswith("forward kernel " + ln.kernel.key):
            times.append(kernel_recs[j].elapsed * 1e-3)  # ms -> s
            j += 1
        else:
            times.append(0.0)
    if j != len(kernel_recs):
        extra = [r.name for r in kernel_recs[j:]]
        raise RuntimeError(f"CUDA activity timing recorded kernels that no wp.launch of the cycle accounts for: {extra[:5]}")
    return times, others


def profile_cycle(planner, state, repeats: int = 20, *, warmup: int = 1) -> CycleProfile:
    """Profile ``planner``'s cycle from ``state`` (see the module docstring).

    Args:
        planner: an :class:`ado_warp.planner.MPPIPlanner` with a path set (``set_path``); its
            active model is profiled.
        state: the state (NX,) every cycle starts from.
        repeats: rounds timed (>= 1); each runs 3 cycles on the CPU, 4 on CUDA without a graph,
            5 with one.
        warmup: untimed rounds first (>= 0; loads modules on first use).

    Returns:
        The :class:`CycleProfile`; the planner's state is as it was before the call.

    Raises:
        ValueError: ``repeats`` < 1, ``warmup`` < 0, or a bad ``state`` (naming the field).
        RuntimeError: no path set.
    """
    if int(repeats) != repeats or repeats < 1:
        raise ValueError(f"repeats = {repeats}: need an integer >= 1")
    if int(warmup) != warmup or warmup < 0:
        raise ValueError(f"warmup = {warmup}: need an integer >= 0")
    x = check_state(state)
    if planner._path is None:
        raise RuntimeError("no global path: call planner.set_path first")
    cuda = planner.device.is_cuda
    graph = planner.use_graph
    saved = _save(planner)
    step_s, parts_s, graph_dev_s, wall_s = [], [], [], []
    host_launches, dev_launches, dev_times, others = [], [], [], []
    try:
        for r in range(warmup + int(repeats)):
            timed = r >= warmup
            lat = planner.step(x).latency  # 1. the cycle as the planner runs it
            parts, _ = _timed_cycle(planner, x, graph=graph)  # 2. its host-side parts
            if graph and cuda:  # 3. the graph on the device
                wp.timing_begin(cuda_filter=wp.TIMING_GRAPH)
                _timed_cycle(planner, x, graph=True)
                res = wp.timing_end()
                g = sum(t.elapsed for t in res if t.filter == wp.TIMING_GRAPH) * 1e-3
            rec = _Recorder()  # 4. uncaptured, every launch host-timed
            with rec.active():
                p4, _ = _timed_cycle(planner, x, graph=False, rec=rec)
            if cuda:  # 5. uncaptured, device times
                rec5 = _Recorder()
                wp.timing_begin(cuda_filter=wp.TIMING_ALL)
                with rec5.active():
                    _timed_cycle(planner, x, graph=False, rec=rec5)
                res = wp.timing_end()
                t5, o5 = _match_device_times(rec5.launches, res)
            if not timed:
                continue
            step_s.append(lat)
            parts_s.append(parts)
            wall_s.append(sum(p4))
            host_launches.append(rec.launches)
            if graph and cuda:
                graph_dev_s.append(g)
            if cuda:
                dev_launches.append(rec5.launches)
                dev_times.append(t5)
                others.append(o5)
    finally:
        _restore(planner, saved)

    resources_error = None
    if cuda:
        rows, resources_error = _kernel_rows(dev_launches, dev_times, planner.device)
        host_rows = {(k.stage, k.name): k.launch_host for k in _kernel_rows(host_launches, None)[0]}
        for k in rows:  # enqueue times from the run without CUDA timing
            k.launch_host = host_rows.get((k.stage, k.name), k.launch_host)
    else:
        rows = _kernel_rows(host_launches, None)[0]
    transfers = []
    if cuda:
        names = list(dict.fromkeys(o.name for rep in others for o in rep))
        for name in names:
            per = [[o.elapsed * 1e-3 for o in rep if o.name == name] for rep in others]
            transfers.append(KernelTime(name=name, stage="transfer", dim="", calls=statistics.fmean(len(p) for p in per),
                                        time=Timing.of(sum(p) for p in per)))  # fmt: skip
    host = {name: Timing.of(p[i] for p in parts_s) for i, name in enumerate(HOST_PARTS)}
    host["total"] = Timing.of(sum(p) for p in parts_s)
    cycle = {"step latency": Timing.of(step_s)}
    if graph and cuda:
        cycle["graph on device"] = Timing.of(graph_dev_s)
    cycle["uncaptured wall"] = Timing.of(wall_s)
    sums = [sum(t) for t in dev_times] if cuda else [sum(ln.host_s for ln in rep) for rep in host_launches]
    cycle["kernels sum"] = Timing.of(sums)
    model = planner.models[planner.active]
    d = planner.device
    return CycleProfile(
        model=planner.active,
        impl=getattr(model, "impl", "kernel"),
        device=str(d),
        device_name=d.name,
        samples=planner.K,
        horizon=planner.H,
        repeats=int(repeats),
        graph=graph,
        timing="cuda-activity" if cuda else "host",
        warp=wp.config.version,
        kernels=rows,
        transfers=transfers,
        host=host,
        cycle=cycle,
        resources_error=resources_error,
    )


def rough_scene(device, samples: int, horizon: int, seed: int = 0, n_clusters: int = 1, map_size: float | None = None):
    """The scene of the cycle benchmarks and of this profiler: a rough random map (smooth bumps,
    0.3 m relief) around the origin and the car at rest on it.

    Args:
        device: Warp device.
        samples, horizon: K and H of the config.
        seed: seed of the relief.
        n_clusters: terrain clusters of the map's semantic layers (proactive ADO).
        map_size: ``map.size`` [m] (None: the default); a long horizon needs a larger map to cover
            the rollouts' reach (:func:`ado_warp.config.check_map_reach`).

    Returns:
        (cfg, terrain, x0, rng): the config, the :class:`~ado_warp.terrain.TerrainMap`, the state
        (NX,) float32, and the generator after drawing the relief (for what a caller draws next).
    """
    from ado_warp.config import make_config
    from ado_warp.state import NX, Z
    from ado_warp.terrain import TerrainMap

    cfg = make_config(mppi={"samples": samples, "horizon": horizon}, **({} if map_size is None else {"map": {"size": map_size}}))
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), n_clusters=n_clusters, device=device)
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(4, 2)) * 2.0
    terrain.fill_from(lambda X, Y: 0.15 * np.sin(f[0, 0] * X + f[0, 1] * Y) + 0.15 * np.cos(f[1, 0] * X - f[1, 1] * Y))
    x0 = np.zeros(NX, np.float32)
    x0[Z] = cfg.vehicle.ride_height
    return cfg, terrain, x0, rng
