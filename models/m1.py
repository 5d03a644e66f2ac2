"""M1: SE(3) bicycle with the wheel-contact plane fit, parallel over the horizon (paper Sec. V-B1)."""

from __future__ import annotations

import warp as wp

from ado_warp.kernels import bicycle as bk
from ado_warp.kernels.terrain import vehicle_geom
from ado_warp.models.base import start_states


class M1:
    """Planar kinematic bicycle for x, y, yaw; plane fit at the four wheel contacts for z, roll, pitch.

    Two launches: one thread per sample integrates the planar pose (no terrain), then one thread
    per (sample, step) fits the terrain plane, so terrain queries run parallel over the horizon.
    """

    name = "m1"
    sequential = False

    def __init__(self, vehicle, *, dt: float, device=None):
        """Args: vehicle: a :class:`ado_warp.config.VehicleConfig`; dt: model step [s]."""
        self.dt = float(dt)
        self.geom = vehicle_geom(vehicle)
        self.device = wp.get_device(device)

    def rollout(self, x0: wp.array, controls: wp.array, terrain, out: wp.array) -> None:
        """See :meth:`ado_warp.models.base.DynamicsModel.rollout`."""
        k, h = controls.shape[0], controls.shape[1]
        x0 = start_states(x0, k)
        wp.launch(bk.bicycle_planar_kernel, dim=k, inputs=[self.geom, self.dt, x0, controls], outputs=[out], device=self.device)
        wp.launch(
            bk.terrain_pose_kernel,
            dim=(k, h),
            inputs=[self.geom, terrain.heights, terrain.meta, x0],
            outputs=[out],
            device=self.device,
        )
