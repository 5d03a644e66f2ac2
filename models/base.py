"""The model interface that lets MPPI and counterfactual replay swap dynamics models."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import warp as wp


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
