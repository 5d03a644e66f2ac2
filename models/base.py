"""The model interface that lets MPPI and counterfactual replay swap dynamics models."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import warp as wp

from ado_warp.kernels.layout import NX
from ado_warp.kernels.terrain import vehicle_geom
from ado_warp.models.weights import resolve_weights


@runtime_checkable
class DynamicsModel(Protocol):
    """A dynamics model of the library.

    Attributes:
        name: registry name ("m1", ...).
        dt: model step [s].
        sequential: whether step t needs step t-1's output (paper: Sequential Time Dependencies).
        device: the Warp device its kernels run on and its weights live on (the planner's and the
            map's: a planner refuses a model on another).
    """

    name: str
    dt: float
    sequential: bool
    device: wp.Device

    def rollout(self, x0: wp.array, controls: wp.array, terrain, out: wp.array) -> None:
        """Roll out K control sequences; only launches kernels.

        No host synchronisation and no allocation, so the call can be captured in a CUDA graph.

        Args:
            x0: initial state in the :mod:`ado_warp.state` layout, float32: shape (NX,) (or
                (1, NX)) for one state shared by all K samples, or (K, NX) for one per sample
                (counterfactual replay of many windows in one call); see :func:`start_states`.
            controls: (speed [m/s], steer [rad]) per sample and step, shape (K, H, NU), float32.
            terrain: an object with ``heights`` (n, n) float32 [m] (NaN = unknown) and ``meta``
                (one-element MapMeta array), e.g. :class:`ado_warp.terrain.TerrainMap`.
            out: predicted states after each step, shape (K, H, NX), float32.
        """
        ...


def start_states(x0: wp.array, k: int) -> wp.array:
    """The initial states of a rollout as the (1 or K, NX) array the kernels read.

    A (NX,) array becomes a (1, NX) view (no copy, so a captured graph sees later writes to it).

    Raises:
        ValueError: x0 is not (NX,), (1, NX) or (K, NX) float32, naming its shape.
    """
    shape = tuple(x0.shape)
    if x0.dtype != wp.float32 or not (shape == (NX,) or (len(shape) == 2 and shape[1] == NX and shape[0] in (1, k))):
        raise ValueError(
            f"x0 has shape {shape} and dtype {wp.types.type_repr(x0.dtype)}: need float32 of shape ({NX},), (1, {NX}) or (K={k}, {NX})"
        )
    return x0.reshape((1, NX)) if len(shape) == 1 else x0


class LearnedModel:
    """Set-up shared by the learned models (M2, M3): geometry, weights on the device, implementation.

    Subclasses set the class attributes and call :meth:`_setup` from their constructor.

    Attributes:
        IMPLS: implementations the subclass offers.
        AUTO_IMPL: implementation chosen by ``impl="auto"``, by device kind ("cpu" / "cuda").
        DEFAULT_WEIGHTS: weights file used when none is given.
        TRAIN_SCRIPT: the script that produces DEFAULT_WEIGHTS (named when it is missing).
    """

    IMPLS: tuple[str, ...] = ()
    AUTO_IMPL: dict[str, str] = {}
    DEFAULT_WEIGHTS: Path
    TRAIN_SCRIPT: str

    def _setup(self, vehicle, *, dt: float, device, weights, impl: str, arch: dict) -> None:
        """Store geometry and dt, load and check the weights against ``arch``, resolve ``impl``."""
        self.dt = float(dt)
        self.geom = vehicle_geom(vehicle)
        self.device = wp.get_device(device)
        self.arch = arch
        w = resolve_weights(weights, arch, self.DEFAULT_WEIGHTS, self.TRAIN_SCRIPT)
        self.weights_source = w.source
        self.params = {n: wp.array(a, dtype=wp.float32, device=self.device) for n, a in w.arrays.items()}
        if impl == "auto":
            impl = self.AUTO_IMPL["cuda" if self.device.is_cuda else "cpu"]
        if impl not in self.IMPLS:
            raise ValueError(f"impl = {impl!r}; choose one of {self.IMPLS} or 'auto'")
        self.impl = impl
        self._bufs: dict[int, dict] = {}
        self._transposed: dict[str, wp.array] = {}

    def transposed(self, name: str) -> wp.array:
        """A contiguous (n_in, n_out) copy of the dense weight ``name`` (n_out, n_in), made once:
        kernels whose threads compute neighbouring outputs read it along the threads (coalesced)."""
        if name not in self._transposed:
            self._transposed[name] = wp.array(np.ascontiguousarray(self.params[name].numpy().T), dtype=wp.float32, device=self.device)
        return self._transposed[name]

    def _set_block(self, threads: int, samples: int) -> None:
        """Shape of a block of the block-per-samples rollouts (``threads`` threads sharing out the
        work of ``samples`` samples, ``threads // samples`` each); checked here, so a bad shape is
        a clear error at construction, not a wrong result in a kernel."""
        for name, v in (("block_threads", threads), ("block_samples", samples)):
            if isinstance(v, bool) or int(v) != v or not 1 <= v <= 1024:
                raise ValueError(f"{name} = {v!r}: must be an integer in [1, 1024]")
        if threads % samples:
            raise ValueError(f"block_threads = {threads} is not a multiple of block_samples = {samples}: each sample needs the same number of threads")
        self.block = (int(threads), int(samples))

    def _block_launch(self, k: int) -> tuple[int, int, int, int]:
        """(blocks, threads per block, samples per block, threads a sample runs on) of a rollout of
        K samples. A CPU block is one thread unless ``wp.config.enable_cpu_blocks`` is set (Warp
        runs wider CPU blocks as fibers then): one sample per block, on its one thread, there (Warp
        launches a CPU kernel with one-thread blocks then, whatever ``block_dim`` it is given)."""
        threads, samples = self.block
        if not (self.device.is_cuda or wp.config.enable_cpu_blocks):
            return k, 1, 1, 1
        return (k + samples - 1) // samples, threads, samples, threads // samples
