"""The terrain context of proactive ADO on the device: what the semantic layers of the map say about
the executed cycles and about the trajectory ahead (paper Sec. IV-B, Eq. 3).

:class:`TerrainContext` owns the cycle's launches that the control stack hands to its planner as a
``post_cycle`` hook, so it runs inside the planner's captured graph after the nominal update and
needs no launch or synchronisation of its own (:meth:`TerrainContext.update`, two launches:
:func:`ado_warp.kernels.proactive.context_kernels`):

* the newest history record's ``xi`` = ``P(k | xi)`` of the map cells around its position, or
  none (NaN and the no-context flag) where the semantic map has not seen the ground. The replay
  windows carry the context of their start record, which weighs the per-cluster update
  (Sec. IV-B). The record is the one the cycle's graph appended; the map does not change inside
  the graph, so reading it after the update gives what a read after the append would;
* ``P(k | xi_future)`` along the new nominal trajectory (the planar bicycle's path of the updated
  nominal controls from the cycle's start state, the same for every model in control), the steps
  weighted by ``lam^j``, plus the share of unknown ground as a last entry, written into the
  planner's extra read-back when it has K + 1 slots (the control stack's planner: its graph copies
  it to the host after the command, which does not wait for these launches), else into the
  context's own array (on CUDA copied to pinned host memory in the same graph);
  :attr:`TerrainContext.p_future` reads it after the cycle (the next cycle's selection uses it).

Imports: numpy, warp, the proactive kernels and the state layout (the map and the history come in as objects).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ado_warp.kernels import proactive as pk
from ado_warp.kernels.terrain import VehicleGeom
from ado_warp.state import NU, NX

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

    The clusters ahead are read along the planar bicycle's path of the planner's nominal controls
    (:mod:`ado_warp.kernels.proactive`: one path for every model, so the choice it informs does not
    move the terrain ahead), computed in the same two launches.

    A planner that has an extra read-back (``extra_readout``) gives it to this context: the control
    stack builds its planner with K + 1 extra floats for it and nothing else writes there.

    Raises:
        ValueError: the history's xi_dim is not the map's cluster count, or a device mismatch.
    """

    def __init__(self, terrain, history, lam: float, radius: float = 0.25):
        k = int(terrain.responsibilities.shape[0])
        if history.xi_dim != k:
            raise ValueError(f"history.xi_dim = {history.xi_dim}: the map has {k} cluster layers")
        if history.device != terrain.device:
            raise ValueError(f"history on {history.device}, map on {terrain.device}")
        self.terrain, self.history, self.clusters, self.lam = terrain, history, k, float(lam)
        self.device = terrain.device
        self.radius_cells = int(round(float(radius) / terrain.resolution))
        self._p = wp.zeros(k + 1, dtype=wp.float32, device=self.device)
        # without a planner the clusters ahead are left out and these are not read
        self._no_plan = (VehicleGeom(), 0.0, wp.zeros(NX, dtype=wp.float32, device=self.device),
                         wp.zeros((0, NU), dtype=wp.float32, device=self.device))
        # on CUDA the own output is copied to pinned host memory in the same launch sequence (graph)
        self._p_h = wp.zeros(k + 1, dtype=wp.float32, device="cpu", pinned=True) if self.device.is_cuda else None
        self._p_np = self._p_h.numpy() if self._p_h is not None else None
        self._p_ready = wp.Event(self.device) if self.device.is_cuda else None  # recorded after that copy
        self._reader = None  # the planner whose read-back brought the last P(k | xi_future), if any
        self._sums = {}  # horizon -> the scratch rows of the two launches (_scratch)

    def _scratch(self, steps: int):
        """The (1 + steps, K + 1) rows of per-point sums between the two launches, one array per
        horizon, made at the first (uncaptured) launch: the planner's warm-up cycle before its capture."""
        a = self._sums.get(steps)
        if a is None:
            a = self._sums[steps] = wp.zeros((1 + steps, self.clusters + 1), dtype=wp.float32, device=self.device)
        return a

    def _output(self, planner):
        """The array P(k | xi_future) goes to: ``planner.extra_readout`` when it has one (it must be
        K + 1 floats on the map's device), else the context's own."""
        out = getattr(planner, "extra_readout", None)
        if out is None:
            return self._p
        if out.shape[0] != self.clusters + 1:
            raise ValueError(f"planner.extra_readout has {out.shape[0]} floats: the context needs K + 1 = {self.clusters + 1}")
        if out.device != self.device:
            raise ValueError(f"planner on {out.device}, map on {self.device}")
        return out

    def update(self, planner=None) -> None:
        """Enqueue the newest history record's context and, given a planner, ``P(k | xi_future)``
        along its nominal trajectory (its ``x0``, ``nominal``, ``geom`` and ``cfg.mppi.dt``), in two
        launches (capturable once the planner's horizon has been seen; the stack's ``post_cycle``
        hook). A planner with an extra read-back (``extra_readout``, K + 1 floats) gets
        ``P(k | xi_future)`` there: its cycle's graph copies it to the host after the command (on
        CUDA the command does not wait for these launches), and :attr:`p_future` reads
        :meth:`planner.read_extra`.

        Raises:
            ValueError: the planner's extra read-back is not K + 1 floats, or on another device.
        """
        t, h = self.terrain, self.history
        plan = self._no_plan if planner is None else (planner.geom, planner.cfg.mppi.dt, planner.x0, planner.nominal)
        out = self._output(planner)
        future, steps = int(planner is not None), int(plan[3].shape[0])
        sums = self._scratch(steps)
        kern = pk.context_kernels(self.clusters)
        wp.launch_tiled(kern.sums, dim=1 + steps,
                        inputs=[self.radius_cells, future, plan[0], float(plan[1]), t.meta, t.features, t.responsibilities,
                                h._ring, h.state, plan[2], plan[3]],
                        outputs=[sums], block_dim=pk.SUMS_BLOCK, device=self.device)
        wp.launch_tiled(kern.combine, dim=1, inputs=[self.lam, future, steps, h._ring, sums],
                        outputs=[h.xi, h.flag, out], block_dim=pk.COMBINE_BLOCK, device=self.device)
        if out is not self._p:
            self._reader = planner  # its graphs write there every cycle (set when they were captured)
        elif planner is not None:
            self._reader = None  # the clusters ahead are in the context's own array now
            if self._p_h is not None:
                wp.copy(self._p_h, self._p)
                wp.get_stream(self.device).record_event(self._p_ready, external=True)

    @property
    def p_future(self) -> np.ndarray:
        """``P(k | xi_future)`` (K,) and the unknown share, (K + 1,) float32, of the last planner
        cycle (read after it: on CUDA the pinned copy, once the copy is done)."""
        if self._reader is not None:
            return self._reader.read_extra()
        if self._p_np is None:
            return self._p.numpy()
        wp.synchronize_event(self._p_ready)
        return self._p_np
