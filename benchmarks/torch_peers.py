"""PyTorch peers of the Warp kernels, for latency ratios measured in the same run.

The same maths as the Warp rollouts, batched over samples with tensor ops (what a PyTorch MPPI
implementation such as pytorch_mppi would write). Benchmark-only code: the planner never imports it.
"""

from __future__ import annotations

import torch


def bilinear(heights: torch.Tensor, origin, res: float, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Bilinear height lookup clamped at the border (known map), like kernels.terrain.height_bilinear."""
    ny, nx = heights.shape
    fx = ((x - origin[0]) / res).clamp(0, nx - 1)
    fy = ((y - origin[1]) / res).clamp(0, ny - 1)
    ix = fx.floor().long().clamp(max=nx - 2)
    iy = fy.floor().long().clamp(max=ny - 2)
    tx, ty = fx - ix, fy - iy
    h00, h01 = heights[iy, ix], heights[iy, ix + 1]
    h10, h11 = heights[iy + 1, ix], heights[iy + 1, ix + 1]
    return (1 - ty) * ((1 - tx) * h00 + tx * h01) + ty * ((1 - tx) * h10 + tx * h11)


def m1_rollout(x0: torch.Tensor, controls: torch.Tensor, heights: torch.Tensor, origin, res: float, veh, dt: float) -> torch.Tensor:
    """M1 in PyTorch: cumulative planar bicycle over the horizon, then the plane fit for all steps.

    Args:
        x0: (9,) initial state; controls: (K, H, 2); heights: (n, n). Returns (K, H, 9).
    """
    speed = controls[..., 0]
    steer = controls[..., 1].clamp(-veh.max_steer, veh.max_steer)
    beta = torch.atan(0.5 * torch.tan(steer))
    vx, vy = speed * torch.cos(beta), speed * torch.sin(beta)
    wz = vx * torch.tan(steer) / veh.wheelbase
    yaw = x0[5] + torch.cumsum(wz * dt, dim=1)
    ym = yaw - 0.5 * wz * dt
    c, s = torch.cos(ym), torch.sin(ym)
    x = x0[0] + torch.cumsum((c * vx - s * vy) * dt, dim=1)
    y = x0[1] + torch.cumsum((s * vx + c * vy) * dt, dim=1)
    z, roll, pitch = plane_pose(heights, origin, res, veh, x, y, yaw)
    return torch.stack([x, y, z, roll, pitch, yaw, vx, vy, wz], dim=-1)


def plane_pose(heights, origin, res, veh, x, y, yaw):
    """M1's terrain pose at planar poses (x, y, yaw) (any shape): the plane through the heights at
    the four wheel contacts gives (z, roll, pitch)."""
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    hl, hw = 0.5 * veh.wheelbase, 0.5 * veh.track
    fl = bilinear(heights, origin, res, x + cy * hl - sy * hw, y + sy * hl + cy * hw)
    fr = bilinear(heights, origin, res, x + cy * hl + sy * hw, y + sy * hl - cy * hw)
    rl = bilinear(heights, origin, res, x - cy * hl - sy * hw, y - sy * hl + cy * hw)
    rr = bilinear(heights, origin, res, x - cy * hl + sy * hw, y - sy * hl - cy * hw)
    a = (fl + fr - rl - rr) / (2 * veh.wheelbase)
    b = (fl - fr + rl - rr) / (2 * veh.track)
    pitch = -torch.atan(a)
    roll = torch.atan(b * torch.cos(pitch))
    z = 0.25 * (fl + fr + rl + rr) + veh.ride_height * torch.sqrt(1 + a * a + b * b)
    return z, roll, pitch


def timed_call(fn, device: str, *, graph: bool):
    """A no-argument callable that runs ``fn`` and waits for it: eager, or replaying a torch CUDA graph.

    Args:
        fn: the work, a no-argument callable of torch ops.
        device: "cpu" or "cuda".
        graph: capture ``fn`` once (after three warm-up runs on a side stream) and replay it.
    """
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    if not graph:
        return lambda: (fn(), sync())
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        for _ in range(3):
            fn()
    torch.cuda.current_stream().wait_stream(s)
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        fn()
    return lambda: (g.replay(), sync())
