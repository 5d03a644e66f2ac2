"""The model interface that lets MPPI and counterfactual replay swap dynamics models."""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import warp as wp

from ado_warp.kernels.terrain import vehicle_geom
from ado_warp.models.weights import resolve_weights


@runtime_checkable
class DynamicsModel(Protocol):
    """A dynamics model of the library.

    Attributes:
        name: registry name ("m1", ...).
        dt: model step [s].
        sequential: whether step t needs step t-1's output (paper: Sequential Time Dependencies).
    """

    name: str
    dt: float
    sequential: bool

    def rollout(self, x0: wp.array, controls: wp.array, terrain, out: wp.array) -> None:
        """Roll out K control sequences from one initial state; only launches kernels.

        No host synchronisation and no allocation, so the call can be captured in a CUDA graph.

        Args:
            x0: initial state in the :mod:`ado_warp.state` layout, shape (NX,), float32.
            controls: (speed [m/s], steer [rad]) per sample and step, shape (K, H, NU), float32.
            terrain: an object with ``heights`` (n, n) float32 [m] (NaN = unknown) and ``meta``
                (one-element MapMeta array), e.g. :class:`ado_warp.terrain.TerrainMap`.
            out: predicted states after each step, shape (K, H, NX), float32.
        """
        ...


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
