"""PyTorch mirrors of the M2 and M3 networks and rollouts.

Three uses: (1) the parity references of the Warp kernels (tests compare the two within float32
round-off), (2) training (everything here is differentiable, including the terrain lookups, so
multi-step rollout losses work), (3) the PyTorch peers of the latency benchmarks.

The modules mirror :mod:`ado_warp.models.m2` / :mod:`ado_warp.models.m3` layer for layer, and
their ``state_dict`` names are the weights-file names (``fc0.weight``, ``encoder.conv0.weight``,
``norm.in_mean``, ...), so :func:`export_weights` writes a file the Warp models load as is.

The rollout functions repeat the Warp maths in the same order: the bilinear lookup and plane fit of
:mod:`ado_warp.kernels.terrain`, the bicycle prior and midpoint integration of
:mod:`ado_warp.kernels.bicycle`, the patch sampling and integration of M3. All tensors are float32;
states follow :mod:`ado_warp.state` (K, NX), controls (K, NU).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ado_warp.kernels.nn import conv_out_size
from ado_warp.models import m2 as _m2
from ado_warp.models import m3 as _m3
from ado_warp.models.weights import check_arrays, save_weights
from ado_warp.state import NX, PITCH, ROLL, SPEED, STEER, VX, VY, WZ, X, Y, YAW, Z

_ACTS = {"none": nn.Identity, "tanh": nn.Tanh, "elu": nn.ELU, "relu": nn.ReLU}
_ONES = ("in_std", "out_scale", "patch_scale", "out_std")


def _act(name: str) -> nn.Module:
    return _ACTS[name]()


def _layer(spec: dict) -> nn.Module:
    if spec["type"] == "dense":
        return nn.Linear(spec["in"], spec["out"])
    return nn.Conv2d(spec["in"], spec["out"], spec["kernel"], stride=spec["stride"], padding=spec["padding"])


class Normalisation(nn.Module):
    """Normalisation constants as buffers (saved as ``norm.<name>``); scales start at 1, means at 0."""

    def __init__(self, sizes: dict[str, int]):
        super().__init__()
        for name, n in sizes.items():
            self.register_buffer(name, torch.ones(n) if name in _ONES else torch.zeros(n))


# --------------------------------------------------------------------------- M2


class ResidualMLP(nn.Module):
    """M2's residual MLP: raw features (N, 10) -> residual (N, 5): body rates [m/s, m/s, rad/s]
    and the chassis roll, pitch relative to the terrain plane [rad].

    ``forward`` normalises with ``norm.in_mean``/``norm.in_std``, runs ``fc0`` (tanh), ``fc1``
    (tanh), ``fc2`` (linear) and scales by ``norm.out_scale``, exactly as the Warp kernels.

    Args:
        dt: model step [s] the network is trained for.
    """

    def __init__(self, dt: float):
        super().__init__()
        self.arch = _m2.m2_arch(dt)
        self.dt = float(dt)
        specs = self.arch["layers"]
        for spec in specs:
            setattr(self, spec["name"], _layer(spec))
        self._names = [s["name"] for s in specs]
        self._acts = nn.ModuleList(_act(s["act"]) for s in specs)
        self.norm = Normalisation(self.arch["normalisation"])

    def mlp(self, xn: torch.Tensor) -> torch.Tensor:
        """The network on normalised features (N, 10) -> normalised residual (N, 5)."""
        for name, act in zip(self._names, self._acts):
            xn = act(getattr(self, name)(xn))
        return xn

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.mlp((features - self.norm.in_mean) / self.norm.in_std) * self.norm.out_scale


# --------------------------------------------------------------------------- M3


class TerrainEncoder(nn.Module):
    """Conv encoder: normalised patch (N, 1, rows, cols) -> embedding (N, 16).

    conv0 (1 -> 8, 3x3, stride 2) + ELU, conv1 (8 -> 16, 3x3, stride 2) + ELU, flatten, fc (linear).
    """

    def __init__(self, arch: dict | None = None):
        super().__init__()
        arch = arch or _m3.m3_arch(0.1)
        self.specs = [s for s in arch["layers"] if s["name"].startswith("encoder.")]
        for spec in self.specs:
            setattr(self, spec["name"].split(".", 1)[1], _layer(spec))
        self._acts = nn.ModuleList(_act(s["act"]) for s in self.specs)

    def forward(self, patch: torch.Tensor) -> torch.Tensor:
        x = patch
        for spec, act in zip(self.specs, self._acts):
            if spec["type"] == "dense" and x.dim() > 2:
                x = x.flatten(1)
            x = act(getattr(self, spec["name"].split(".", 1)[1])(x))
        return x


class TerrainDecoder(nn.Module):
    """Decoder half of the autoencoder (training only): embedding (N, 16) -> patch (N, 1, rows, cols).

    The encoder mirrored: fc (16 -> 144) + ELU, unflatten to (16, 3, 3), transposed convs
    16 -> 8 (+ ELU) and 8 -> 1 (linear), 3x3, stride 2: 3x3 -> 7x7 -> 15x15.
    """

    def __init__(self, arch: dict | None = None):
        super().__init__()
        arch = arch or _m3.m3_arch(0.1)
        convs = [s for s in arch["layers"] if s["name"].startswith("encoder.") and s["type"] == "conv2d"]
        fc = next(s for s in arch["layers"] if s["name"] == "encoder.fc")
        last = convs[-1]
        h = conv_out_size(last["in_hw"][0], last["kernel"], last["stride"], last["padding"])
        w = conv_out_size(last["in_hw"][1], last["kernel"], last["stride"], last["padding"])
        self.grid = (last["out"], h, w)
        self.fc = nn.Linear(fc["out"], fc["in"])
        layers = []
        size = (h, w)
        for i, spec in enumerate(reversed(convs)):
            k, s, p = spec["kernel"], spec["stride"], spec["padding"]
            target = spec["in_hw"]
            # output_padding recovers sides that the forward convolution's floor division dropped
            op = [target[j] - ((size[j] - 1) * s - 2 * p + k) for j in range(2)]
            layers.append(nn.ConvTranspose2d(spec["out"], spec["in"], k, stride=s, padding=p, output_padding=tuple(op)))
            if i < len(convs) - 1:
                layers.append(nn.ELU())
            size = tuple(target)
        self.deconv = nn.Sequential(*layers)

    def forward(self, embedding: torch.Tensor) -> torch.Tensor:
        x = nn.functional.elu(self.fc(embedding)).view(-1, *self.grid)
        return self.deconv(x)


class TerrainAutoencoder(nn.Module):
    """TAL's convolutional autoencoder: patch (N, 1, rows, cols) -> (reconstruction, embedding).

    Pre-train it on normalised patches, then load ``encoder`` into :class:`M3Net`.
    """

    def __init__(self, arch: dict | None = None):
        super().__init__()
        self.encoder = TerrainEncoder(arch)
        self.decoder = TerrainDecoder(arch)

    def forward(self, patch: torch.Tensor):
        e = self.encoder(patch)
        return self.decoder(e), e


class M3Head(nn.Module):
    """Head MLP: [embedding (16), normalised features (9)] -> normalised outputs (9); ELU hidden."""

    def __init__(self, arch: dict | None = None):
        super().__init__()
        arch = arch or _m3.m3_arch(0.1)
        self.specs = [s for s in arch["layers"] if s["name"].startswith("head.")]
        for spec in self.specs:
            setattr(self, spec["name"].split(".", 1)[1], _layer(spec))
        self._acts = nn.ModuleList(_act(s["act"]) for s in self.specs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for spec, act in zip(self.specs, self._acts):
            x = act(getattr(self, spec["name"].split(".", 1)[1])(x))
        return x


class M3Net(nn.Module):
    """M3's network: relative patch heights (N, rows, cols) [m] + raw features (N, 9) -> outputs (N, 9).

    The patch is divided by ``norm.patch_scale`` and encoded, the features are normalised with
    ``norm.in_mean``/``norm.in_std``, the head runs on the concatenation, and the outputs are
    de-normalised (``norm.out_mean + norm.out_std * head``) in :data:`ado_warp.models.m3.OUTPUTS` order.

    Args:
        dt: model step [s] the network is trained for.
    """

    def __init__(self, dt: float):
        super().__init__()
        self.arch = _m3.m3_arch(dt)
        self.dt = float(dt)
        self.encoder = TerrainEncoder(self.arch)
        self.head = M3Head(self.arch)
        self.norm = Normalisation(self.arch["normalisation"])

    def normalised(self, patch: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """Normalised head output (N, 9) (for losses in normalised units)."""
        e = self.encoder((patch / self.norm.patch_scale).unsqueeze(1))
        return self.head(torch.cat([e, (features - self.norm.in_mean) / self.norm.in_std], dim=1))

    def forward(self, patch: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        return self.norm.out_mean + self.norm.out_std * self.normalised(patch, features)


# --------------------------------------------------------------------------- weights I/O


def module_arrays(module: nn.Module) -> dict[str, np.ndarray]:
    """The module's weights as weights-file arrays (name -> float32 NumPy)."""
    return {k: v.detach().cpu().numpy().astype(np.float32) for k, v in module.state_dict().items()}


def load_arrays(module: nn.Module, arrays: dict) -> nn.Module:
    """Load weights-file arrays (checked against ``module.arch``) into a module; returns it."""
    checked = check_arrays(arrays, module.arch)
    module.load_state_dict({k: torch.from_numpy(v) for k, v in checked.items()}, strict=True)
    return module


def export_weights(module: nn.Module, path, *, meta: dict | None = None):
    """Write a :class:`ResidualMLP` or :class:`M3Net` in the :mod:`ado_warp.models.weights` format.

    Args:
        module: the trained module (its ``arch`` is the manifest's architecture).
        path: destination ``.npz``.
        meta: free-form JSON-able metadata (data set, epochs, losses).

    Returns:
        The path written.
    """
    arch = module.arch
    names = _m2.FEATURES if arch["model"] == "m2" else _m3.FEATURES
    outs = _m2.OUTPUTS if arch["model"] == "m2" else _m3.OUTPUTS
    doc = {
        "in_mean": f"subtracted from the raw inputs {list(names)}",
        "in_std": "divides the inputs after the mean",
        "out_scale": f"multiplies the network output into {list(outs)}",
        "out_mean": f"added to out_std * network output, giving {list(outs)}",
        "out_std": "multiplies the network output",
        "patch_scale": "divides the relative patch heights [m]",
    }
    doc = {k: v for k, v in doc.items() if k in arch["normalisation"]}
    return save_weights(path, model=arch["model"], arch=arch, arrays=module_arrays(module), normalisation_doc=doc, meta=meta)


# --------------------------------------------------------------------------- terrain and kinematics


@dataclass
class TorchTerrain:
    """A height grid for the torch rollouts (the Warp map convention, see :mod:`ado_warp.kernels.terrain`).

    Attributes:
        heights: heights [m], NaN = unknown, shape (ny, nx), float32.
        origin: world (x, y) of cell [0, 0] [m], shape (2,), float32.
        resolution: cell side [m], 0-d float32 tensor.
    """

    heights: torch.Tensor
    origin: torch.Tensor
    resolution: torch.Tensor

    @classmethod
    def from_numpy(cls, heights, origin, resolution, device=None) -> TorchTerrain:
        """From a (ny, nx) height array [m], origin (x, y) [m] and resolution [m]."""
        return cls(
            torch.as_tensor(np.asarray(heights, np.float32), device=device),
            torch.as_tensor(np.asarray(origin, np.float32), device=device),
            torch.as_tensor(np.float32(resolution), device=device),
        )

    @classmethod
    def from_map(cls, terrain, device=None) -> TorchTerrain:
        """From an :class:`ado_warp.terrain.TerrainMap` (copies its current heights and placement)."""
        meta = terrain.meta.numpy()[0]
        return cls.from_numpy(terrain.heights.numpy(), meta["origin"], meta["resolution"], device=device)


def height_bilinear(terrain: TorchTerrain, x: torch.Tensor, y: torch.Tensor, fallback: torch.Tensor):
    """Bilinear height at (x, y) [m], skipping NaN corners and corners outside the grid (as the Warp func).

    Returns:
        (height [m], known weight in [0, 1]), both shaped like ``x``; ``fallback`` where all four
        corners are unknown.
    """
    h = terrain.heights
    ny, nx = h.shape
    fx = ((x - terrain.origin[0]) / terrain.resolution).clamp(-2.0, float(nx + 1))
    fy = ((y - terrain.origin[1]) / terrain.resolution).clamp(-2.0, float(ny + 1))
    ix = torch.floor(fx).long()
    iy = torch.floor(fy).long()
    tx = fx - ix.to(fx.dtype)
    ty = fy - iy.to(fy.dtype)
    acc = torch.zeros_like(fx)
    wsum = torch.zeros_like(fx)
    for c in range(4):
        dx, dy = c % 2, c // 2
        cx, cy = ix + dx, iy + dy
        inside = (cx >= 0) & (cy >= 0) & (cx < nx) & (cy < ny)
        w = (tx if dx else 1.0 - tx) * (ty if dy else 1.0 - ty)
        hc = h[cy.clamp(0, ny - 1), cx.clamp(0, nx - 1)]
        known = inside & torch.isfinite(hc)
        acc = acc + w * torch.where(known, hc, torch.zeros_like(hc))
        wsum = wsum + torch.where(known, w, torch.zeros_like(w))
    ok = wsum > 1.0e-6
    height = torch.where(ok, acc / torch.where(ok, wsum, torch.ones_like(wsum)), fallback)
    return height, torch.where(ok, wsum, torch.zeros_like(wsum))


def contact_heights(fl, fr, rl, rr):
    """The four contacts' heights from their (height, known weight) lookups, unknown ones placed on
    the known ones' ground (as :func:`ado_warp.kernels.terrain.contact_heights`)."""
    look = (fl, fr, rl, rr)
    known = [w > 0.0 for _, w in look]
    nk = sum(k.to(torch.int64) for k in known)
    # each contact's axle partner, side partner and diagonal one (fl, fr, rl, rr = 0, 1, 2, 3)
    order = {0: (1, 2, 3), 1: (0, 3, 2), 2: (3, 0, 1), 3: (2, 1, 0)}
    out = []
    for i, (h, _) in enumerate(look):
        axle, side, diag = order[i]
        plane = look[axle][0] + look[side][0] - look[diag][0]  # the known three's parallelogram
        partner = torch.where(known[axle], look[axle][0], torch.where(known[side], look[side][0], look[diag][0]))
        filled = torch.where(nk == 3, plane, torch.where(nk > 0, partner, h))
        out.append(torch.where(known[i], h, filled))
    return out


def plane_fit(terrain: TorchTerrain, vehicle, x, y, yaw, fallback):
    """Wheel-contact plane fit (as :func:`ado_warp.kernels.terrain.plane_fit`).

    Returns:
        (z [m], roll [rad], pitch [rad], twist [m], known fraction), each shaped like ``x``.
    """
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    hl, hw = 0.5 * vehicle.wheelbase, 0.5 * vehicle.track
    fl = height_bilinear(terrain, x + cy * hl - sy * hw, y + sy * hl + cy * hw, fallback)
    fr = height_bilinear(terrain, x + cy * hl + sy * hw, y + sy * hl - cy * hw, fallback)
    rl = height_bilinear(terrain, x - cy * hl - sy * hw, y - sy * hl + cy * hw, fallback)
    rr = height_bilinear(terrain, x - cy * hl + sy * hw, y - sy * hl - cy * hw, fallback)
    h_fl, h_fr, h_rl, h_rr = contact_heights(fl, fr, rl, rr)
    c = 0.25 * (h_fl + h_fr + h_rl + h_rr)
    a = (h_fl + h_fr - h_rl - h_rr) / (2.0 * vehicle.wheelbase)
    b = (h_fl - h_fr + h_rl - h_rr) / (2.0 * vehicle.track)
    twist = 0.25 * (h_fl - h_fr - h_rl + h_rr)
    pitch = -torch.atan(a)
    roll = torch.atan(b * torch.cos(pitch))
    z = c + vehicle.ride_height * torch.sqrt(1.0 + a * a + b * b)
    known = 0.25 * (fl[1] + fr[1] + rl[1] + rr[1])
    return z, roll, pitch, twist, known


def bicycle_rates(speed: torch.Tensor, steer: torch.Tensor, wheelbase: float) -> torch.Tensor:
    """Kinematic bicycle body rates (vx, vy, wz), shape (..., 3) (as the Warp func)."""
    beta = torch.atan(0.5 * torch.tan(steer))
    vx = speed * torch.cos(beta)
    return torch.stack([vx, speed * torch.sin(beta), vx * torch.tan(steer) / wheelbase], dim=-1)


def integrate_planar(x, y, yaw, rates: torch.Tensor, dt: float):
    """Midpoint-heading integration of world (x, y, yaw) by body rates (..., 3) over dt [s]."""
    yaw_mid = yaw + 0.5 * rates[..., 2] * dt
    c, s = torch.cos(yaw_mid), torch.sin(yaw_mid)
    return (
        x + (c * rates[..., 0] - s * rates[..., 1]) * dt,
        y + (s * rates[..., 0] + c * rates[..., 1]) * dt,
        yaw + rates[..., 2] * dt,
    )


def _clamped_steer(control: torch.Tensor, vehicle) -> torch.Tensor:
    return control[:, STEER].clamp(-vehicle.max_steer, vehicle.max_steer)


def _batch_x0(x0: torch.Tensor, k: int) -> torch.Tensor:
    return x0.expand(k, NX) if x0.dim() == 1 else x0


# --------------------------------------------------------------------------- M2 rollout


def m2_features(state: torch.Tensor, control: torch.Tensor, vehicle) -> torch.Tensor:
    """Raw M2 features (K, 10) (:data:`ado_warp.models.m2.FEATURES`) from states (K, NX) and controls (K, NU)."""
    speed, steer = control[:, SPEED], _clamped_steer(control, vehicle)
    prior = bicycle_rates(speed, steer, vehicle.wheelbase)
    return torch.cat(
        [state[:, VX : WZ + 1], torch.sin(state[:, ROLL : ROLL + 1]), torch.sin(state[:, PITCH : PITCH + 1]),
         speed[:, None], steer[:, None], prior],
        dim=1,
    )  # fmt: skip


def m2_step(net: ResidualMLP, state: torch.Tensor, control: torch.Tensor, terrain: TorchTerrain, vehicle, fallback: torch.Tensor) -> torch.Tensor:
    """One M2 step: states (K, NX) and controls (K, NU) -> next states (K, NX).

    Args:
        net: the residual MLP (its ``dt`` is the step [s]).
        state: previous states (K, NX).
        control: (speed [m/s], steer [rad]) (K, NU).
        terrain: the height grid.
        vehicle: geometry (``wheelbase``, ``track``, ``ride_height``, ``max_steer``), e.g. a VehicleConfig.
        fallback: ground height [m] for unknown cells (K,), the Warp model uses x0's z - ride_height.
    """
    speed, steer = control[:, SPEED], _clamped_steer(control, vehicle)
    r = net(m2_features(state, control, vehicle))
    rates = bicycle_rates(speed, steer, vehicle.wheelbase) + r[:, :3]
    x, y, yaw = integrate_planar(state[:, X], state[:, Y], state[:, YAW], rates, net.dt)
    z, roll, pitch, _, _ = plane_fit(terrain, vehicle, x, y, yaw, fallback)
    return torch.stack([x, y, z, roll + r[:, 3], pitch + r[:, 4], yaw, rates[:, 0], rates[:, 1], rates[:, 2]], dim=1)


def m2_rollout(net: ResidualMLP, x0: torch.Tensor, controls: torch.Tensor, terrain: TorchTerrain, vehicle) -> torch.Tensor:
    """M2 rollout, the torch twin of :meth:`ado_warp.models.m2.M2.rollout`.

    Args:
        net: the residual MLP.
        x0: initial state (NX,) (or one per sample, (K, NX)).
        controls: (K, H, NU).
        terrain: the height grid.
        vehicle: geometry (see :func:`m2_step`).

    Returns:
        States after each step, (K, H, NX).
    """
    k, h = controls.shape[0], controls.shape[1]
    s = _batch_x0(x0, k)
    fallback = s[:, Z] - vehicle.ride_height
    out = []
    for t in range(h):
        s = m2_step(net, s, controls[:, t], terrain, vehicle, fallback)
        out.append(s)
    return torch.stack(out, dim=1)


def m2_residual_targets(
    states: torch.Tensor, controls: torch.Tensor, next_states: torch.Tensor, vehicle, plane_attitude: torch.Tensor
) -> torch.Tensor:
    """Training targets of the residual, (N, 5): next body rates minus the bicycle prior of the
    control, and next roll, pitch minus ``plane_attitude`` (N, 2), the plane fit's at the next pose."""
    prior = bicycle_rates(controls[:, SPEED], _clamped_steer(controls, vehicle), vehicle.wheelbase)
    return torch.cat([next_states[:, VX : WZ + 1] - prior, next_states[:, ROLL : PITCH + 1] - plane_attitude], dim=1)


# --------------------------------------------------------------------------- M3 rollout


def m3_patch(state: torch.Tensor, terrain: TorchTerrain, vehicle, patch: dict | None = None) -> torch.Tensor:
    """Robot-centric, yaw-aligned patch of heights relative to the ground under the vehicle, (K, rows, cols) [m].

    Unknown cells are 0 (see :mod:`ado_warp.models.m3`).
    """
    patch = patch or _m3.PATCH
    rows, cols = patch["rows"], patch["cols"]
    dev = state.device
    res = float(np.float32(patch["resolution"]))  # a Python scalar: no host-to-device copy (CUDA-graph safe)
    r = torch.arange(rows, dtype=torch.float32, device=dev)[:, None].expand(rows, cols)
    c = torch.arange(cols, dtype=torch.float32, device=dev)[None, :].expand(rows, cols)
    fwd = patch["ahead"] + (r - 0.5 * float(rows - 1)) * res
    left = (c - 0.5 * float(cols - 1)) * res
    x, y, yaw = state[:, X, None, None], state[:, Y, None, None], state[:, YAW, None, None]
    ground = (state[:, Z] - vehicle.ride_height)[:, None, None]
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    hk, _ = height_bilinear(terrain, x + cy * fwd - sy * left, y + sy * fwd + cy * left, ground.expand(-1, rows, cols))
    return hk - ground


def m3_features(state: torch.Tensor, control: torch.Tensor, vehicle) -> torch.Tensor:
    """Raw M3 head features (K, 9) (:data:`ado_warp.models.m3.FEATURES`)."""
    roll, pitch = state[:, ROLL], state[:, PITCH]
    return torch.stack(
        [state[:, VX], state[:, VY], state[:, WZ], torch.sin(roll), torch.cos(roll), torch.sin(pitch), torch.cos(pitch),
         control[:, SPEED], _clamped_steer(control, vehicle)],
        dim=1,
    )  # fmt: skip


def m3_integrate(state: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """Next states (K, NX) from states (K, NX) and de-normalised outputs (K, 9) (body-frame deltas + rates)."""
    yaw = state[:, YAW]
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    return torch.stack(
        [state[:, X] + cy * d[:, 0] - sy * d[:, 1], state[:, Y] + sy * d[:, 0] + cy * d[:, 1], state[:, Z] + d[:, 2],
         state[:, ROLL] + d[:, 3], state[:, PITCH] + d[:, 4], yaw + d[:, 5], d[:, 6], d[:, 7], d[:, 8]],
        dim=1,
    )  # fmt: skip


def m3_step(net: M3Net, state: torch.Tensor, control: torch.Tensor, terrain: TorchTerrain, vehicle) -> torch.Tensor:
    """One M3 step: states (K, NX), controls (K, NU) -> next states (K, NX); a new patch at ``state``."""
    patch = m3_patch(state, terrain, vehicle, net.arch["patch"])
    return m3_integrate(state, net(patch, m3_features(state, control, vehicle)))


def m3_rollout(net: M3Net, x0: torch.Tensor, controls: torch.Tensor, terrain: TorchTerrain, vehicle) -> torch.Tensor:
    """M3 rollout, the torch twin of :meth:`ado_warp.models.m3.M3.rollout`.

    Args:
        net: the M3 network (its ``dt`` is the step [s]).
        x0: initial state (NX,) (or one per sample, (K, NX)).
        controls: (K, H, NU).
        terrain: the height grid.
        vehicle: geometry (``ride_height``, ``max_steer``), e.g. a VehicleConfig.

    Returns:
        States after each step, (K, H, NX).
    """
    k, h = controls.shape[0], controls.shape[1]
    s = _batch_x0(x0, k)
    out = []
    for t in range(h):
        s = m3_step(net, s, controls[:, t], terrain, vehicle)
        out.append(s)
    return torch.stack(out, dim=1)


def m3_targets(states: torch.Tensor, next_states: torch.Tensor) -> torch.Tensor:
    """Training targets (N, 9) in :data:`ado_warp.models.m3.OUTPUTS` order from consecutive states.

    The inverse of :func:`m3_integrate`: world (dx, dy) rotated into the previous yaw frame,
    dz, droll, dpitch, dyaw wrapped to [-pi, pi), and the next body rates.
    """
    yaw = states[:, YAW]
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    dxw, dyw = next_states[:, X] - states[:, X], next_states[:, Y] - states[:, Y]
    dyaw = torch.remainder(next_states[:, YAW] - yaw + math.pi, 2.0 * math.pi) - math.pi
    return torch.stack(
        [cy * dxw + sy * dyw, -sy * dxw + cy * dyw, next_states[:, Z] - states[:, Z],
         next_states[:, ROLL] - states[:, ROLL], next_states[:, PITCH] - states[:, PITCH], dyaw,
         next_states[:, VX], next_states[:, VY], next_states[:, WZ]],
        dim=1,
    )  # fmt: skip
