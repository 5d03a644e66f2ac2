"""The terrain context of proactive ADO on the device: what the semantic layers of the map say about
the executed cycles and about the trajectory ahead (paper Sec. IV-B, Eq. 3).

:class:`TerrainContext` owns one launch a cycle that the control stack hands to its planner as a
``post_cycle`` hook, so it runs inside the planner's captured graph after the nominal update and
needs no launch or synchronisation of its own (:meth:`TerrainContext.update`,
:func:`ado_warp.kernels.proactive.context_kernel`):

* the newest history record's ``xi`` = ``P(k | xi)`` of the map cells around its position, or
  none (NaN and the no-context flag) where the semantic map has not seen the ground. The replay
  windows carry the context of their start record, which weighs the per-cluster update
  (Sec. IV-B). The record is the one the cycle's graph appended; the map does not change inside
  the graph, so reading it after the update gives what a read after the append would;
* ``P(k | xi_future)`` along the new nominal trajectory, the steps weighted by ``lam^j``, plus the
  share of unknown ground as a last entry, copied to pinned host memory in the same graph;
  :attr:`TerrainContext.p_future` reads it after the cycle (the next cycle's selection uses it).

Imports: numpy, warp, the proactive kernels and the state layout (the map and the history come in as objects).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ado_warp.kernels import proactive as pk
from ado_warp.state import NX

__all__ = ["TerrainContext"]


class TerrainContext:
    """The device-side terrain context of one control stack.

    Args:
        terrain: the planner's :class:`~ado_warp.terrain.TerrainMap` (its ``responsibilities`` have
            K layers, its ``features`` the xi layers).
        history: the stack's :class:`~ado_warp.history.History` (``xi_dim`` = K).
        lam: the discount per model step (``ado.lam``) that weighs the nominal's steps.
        radius: the neighbourhood of a point whose known cells give its context [m]
            (``ado.context_radius``; rounded to whole cells).
        reference: a dynamics model that rolls out the planner's nominal controls for the clusters
            ahead (:meth:`update`); the control stack gives its library's first model (M1, the
            cheapest). None reads the active model's rollout of sample 0 instead.

    Why a reference model: the nominal controls are shared by every model, their predicted paths
    are not. Read along the active model's rollout, the terrain ahead changes with the choice it
    informs: near a boundary M3 and M1 place the same plan on different cells, so each can make
    the other look better, and the choice flips from cycle to cycle (seen in closed loop). One
    model's projection of the plan makes P(k | xi_future) a function of the plan and the map only.

    Raises:
        ValueError: the history's xi_dim is not the map's cluster count, or a device mismatch.
    """

    def __init__(self, terrain, history, lam: float, radius: float = 0.25, reference=None):
        k = int(terrain.responsibilities.shape[0])
        if history.xi_dim != k:
            raise ValueError(f"history.xi_dim = {history.xi_dim}: the map has {k} cluster layers")
        if history.device != terrain.device:
            raise ValueError(f"history on {history.device}, map on {terrain.device}")
        self.terrain, self.history, self.clusters, self.lam = terrain, history, k, float(lam)
        self.device = terrain.device
        self.radius_cells = int(round(float(radius) / terrain.resolution))
        self._p = wp.zeros(k + 1, dtype=wp.float32, device=self.device)
        self._no_states = wp.zeros((1, 1, NX), dtype=wp.float32, device=self.device)  # no planner: not read
        self.reference = reference
        self._ref = None  # (the planner's nominal, its (1, H, NU) view, the rollout's states), at the first update(planner)
        self._pinned = self.device.is_cuda
        if self._pinned:
            self._p_h = wp.zeros(k + 1, dtype=wp.float32, device="cpu", pinned=True)
            self._p_np = self._p_h.numpy()

    def update(self, planner=None) -> None:
        """Enqueue the newest history record's context and, given a planner, ``P(k | xi_future)``
        along its nominal trajectory, in one launch (capturable; the stack's ``post_cycle`` hook)."""
        t, h = self.terrain, self.history
        states = self._future_states(planner) if planner is not None else self._no_states
        wp.launch_tiled(pk.context_kernel(self.clusters), dim=1,
                        inputs=[self.radius_cells, self.lam, int(planner is not None),
                                t.meta, t.features, t.responsibilities, h._ring, h.state, states],
                        outputs=[h.xi, h.flag, self._p], block_dim=pk.CONTEXT_BLOCK, device=self.device)
        if planner is not None and self._pinned:
            wp.copy(self._p_h, self._p)

    def _future_states(self, planner):
        """The states the clusters ahead are read along: the reference model's rollout of the
        planner's (updated) nominal controls from x0, enqueued here, or the planner's sample 0."""
        if self.reference is None:
            return planner.states
        nominal = planner.nominal
        if self._ref is None or self._ref[0] is not nominal:  # a view of this planner's nominal
            view = nominal.reshape((1, nominal.shape[0], nominal.shape[1]))
            self._ref = (nominal, view, wp.zeros((1, nominal.shape[0], planner.states.shape[2]), dtype=wp.float32,
                                                 device=self.device))
        _, view, states = self._ref
        self.reference.rollout(planner.x0, view, self.terrain, states)
        return states

    @property
    def p_future(self) -> np.ndarray:
        """``P(k | xi_future)`` (K,) and the unknown share, (K + 1,) float32, of the last planner
        cycle (read after it: on CUDA the pinned copy, no synchronisation)."""
        return self._p_np if self._pinned else self._p.numpy()
