"""Training of the learned models M2 and M3 in PyTorch (CPU, seeded, deterministic).

Data: a data set of :mod:`ado_warp.dataset` (train split for fitting, val split for model
selection; the test split is left to :mod:`ado_warp.evaluation`).

Stages (each shows a tqdm bar over its epochs):

* **M2** (:class:`~ado_warp.models.train.nets.ResidualMLP`): ``m2_step``, per-step regression
  of the residual to the bicycle prior and to the terrain plane's attitude at the next pose
  (:func:`~ado_warp.models.train.nets.m2_residual_targets`,
  MSE in units of ``norm.out_scale``, the targets' std); then ``m2_rollout``, fine-tuning through
  :func:`~ado_warp.models.train.nets.m2_rollout` on ``horizon``-step windows with the paper's
  discounted open-loop error as the loss (:func:`rollout_loss`).
* **M3** (:class:`~ado_warp.models.train.nets.M3Net`): ``m3_autoencoder``, the terrain
  autoencoder on the elevation patches of the training states (reconstruction MSE); its encoder
  initialises the M3 encoder; ``m3_step``, encoder + head on the per-step targets
  (:func:`~ado_warp.models.train.nets.m3_targets`, MSE in units of ``norm.out_std``);
  ``m3_rollout``, fine-tuning through :func:`~ado_warp.models.train.nets.m3_rollout`.

The training data (course mosaics, camera maps, the mirrored train split) are prepared by
:mod:`ado_warp.models.train.data` (:func:`load_training_data`); the settings are
:mod:`ado_warp.models.train.settings` (:class:`TrainSettings`, :data:`SMALL`). Both modules'
public names are re-exported here.

Model selection: each stage keeps the epoch with the lowest validation metric (per-step stages:
the val loss; autoencoder: the val reconstruction loss; rollout stages: the val discounted error
e of an exponential moving average of the weights, the pre-fine-tuning network included), with
early stopping after ``patience`` epochs without improvement.

Measured with the defaults on the 82k / 19k record data set (``scripts/gen_data.py`` defaults),
2 torch threads of a 2-core CPU: M2 about 6.3 min (per-step 25 s, rollout 25 epochs of 14 s), M3
about 10 min (patches and autoencoder 70 s, per-step 140 s, rollout 10 epochs of 39 s); ``small``
mode about 2 s for both.
"""

from __future__ import annotations

import copy
import datetime as _dt
import platform
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch
from torch import nn

from ado_warp.models.train import data as _data  # the public names of these two are re-exported (__all__)
from ado_warp.models.train import settings as _settings
from ado_warp.models.train.data import (
    PAD_M,
    StepData,
    TerrainBank,
    WindowData,
    camera_choice,
    load_training_data,
    mirror_split,
)
from ado_warp.models.train.nets import (
    M3Net,
    ResidualMLP,
    TerrainAutoencoder,
    TorchTerrain,
    export_weights,
    m2_features,
    m2_residual_targets,
    m2_rollout,
    m3_features,
    m3_patch,
    m3_rollout,
    m3_targets,
    plane_fit,
)
from ado_warp.models.train.settings import SMALL, TrainSettings
from ado_warp.state import PITCH, ROLL, X, Y, YAW, Z

__all__ = [
    "set_determinism",
    "discount_weights",
    "rotation_error",
    "rollout_loss",
    "train_m2",
    "train_m3",
    "train_models",
    "param_count",
    *_settings.__all__,  # re-exported: TrainSettings, SMALL
    *_data.__all__,  # re-exported: TerrainBank, StepData, WindowData, load_training_data, mirror_split, ...
]

STD_FLOOR = 1e-2
"""Smallest normalisation std (inputs and outputs), so a constant input does not blow up."""
VAL_CHUNK = 1024
"""Windows per no-grad val rollout."""


def set_determinism(seed: int, threads: int) -> None:
    """Seed torch, fix its threads and ask for deterministic algorithms."""
    torch.manual_seed(int(seed))
    torch.set_num_threads(int(threads))
    torch.use_deterministic_algorithms(True)


def param_count(module: nn.Module) -> int:
    """Trainable parameters (the normalisation buffers are not counted)."""
    return int(sum(p.numel() for p in module.parameters()))


# ----------------------------------------------------------------------------------------------
# the error, differentiable


def discount_weights(n: int, lam: float) -> torch.Tensor:
    """``(1 - lam) / (1 - lam^n) * lam^(j - 1)``, j = 1..n, shape (n,) (sums to 1)."""
    if lam == 1.0:
        return torch.full((n,), 1.0 / n)
    return (1.0 - lam) / (1.0 - lam**n) * lam ** torch.arange(n, dtype=torch.float32)


def _quat(roll, pitch, yaw) -> torch.Tensor:
    r, p, y = 0.5 * roll, 0.5 * pitch, 0.5 * yaw
    cr, sr, cp, sp, cy, sy = torch.cos(r), torch.sin(r), torch.cos(p), torch.sin(p), torch.cos(y), torch.sin(y)
    return torch.stack(
        [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy],
        dim=-1,
    )


def rotation_error(pred: torch.Tensor, truth: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Geodesic angle [rad] between ZYX orientations, states (..., NX) -> (...) (as :mod:`ado_warp.evaluation`)."""
    q1 = _quat(pred[..., ROLL], pred[..., PITCH], pred[..., YAW])
    q2 = _quat(truth[..., ROLL], truth[..., PITCH], truth[..., YAW])
    s = torch.where((q1 * q2).sum(-1, keepdim=True) < 0.0, -1.0, 1.0)
    q2 = s * q2
    a = torch.sqrt(((q1 - q2) ** 2).sum(-1) + eps)
    b = torch.sqrt(((q1 + q2) ** 2).sum(-1) + eps)
    return 4.0 * torch.atan2(a, b)


def rollout_loss(pred: torch.Tensor, truth: torch.Tensor, lam: float, *, reduce: bool = True):
    """The paper's discounted open-loop error e of predicted states against the truth, both (W, N, NX).

    Returns:
        The mean e over windows (``reduce``) or e per window (W,); position part: 3-D distance [m],
        rotation part: geodesic angle [rad].
    """
    pos = torch.sqrt(((pred[..., X : Z + 1] - truth[..., X : Z + 1]) ** 2).sum(-1) + 1e-10)
    e = (pos + rotation_error(pred, truth)) @ discount_weights(pred.shape[1], lam).to(pred.dtype)
    return e.mean() if reduce else e


# ----------------------------------------------------------------------------------------------
# helpers


def _std(x: torch.Tensor) -> torch.Tensor:
    return x.std(0).clamp_min(STD_FLOOR)


def _batches(n: int, batch: int, gen: torch.Generator):
    perm = torch.randperm(n, generator=gen)
    for i in range(0, n, batch):
        yield perm[i : i + batch]


def _window_batches(wd: WindowData, batch: int, gen: torch.Generator, stride_sub: torch.Tensor | None = None):
    """Shuffled batches of window indices, each from one mosaic (the rollout reads one terrain)."""
    idx = torch.arange(len(wd)) if stride_sub is None else stride_sub
    batches = []
    for t in torch.unique(wd.terrain[idx]).tolist():
        sel = idx[wd.terrain[idx] == t]
        sel = sel[torch.randperm(len(sel), generator=gen)]
        batches += [sel[i : i + batch] for i in range(0, len(sel), batch)]
    order = torch.randperm(len(batches), generator=gen).tolist()
    return [batches[i] for i in order]


def _rollout_e(rollout, net, wd: WindowData, terrains, vehicle, lam: float) -> dict:
    """Mean val e (and parts) of the torch rollout over windows, no grad."""
    es = torch.zeros(len(wd))
    with torch.no_grad():
        for t in torch.unique(wd.terrain).tolist():
            sel = torch.nonzero(wd.terrain == t).flatten()
            for i in range(0, len(sel), VAL_CHUNK):
                j = sel[i : i + VAL_CHUNK]
                pred = rollout(net, wd.x0[j], wd.controls[j], terrains[t], vehicle)
                es[j] = rollout_loss(pred, wd.truth[j], lam, reduce=False)
    return {"e": float(es.mean()), "e_std": float(es.std()) if len(es) > 1 else 0.0, "windows": len(wd)}


def _adamw(params, lr, wd):
    return torch.optim.AdamW(params, lr=lr, weight_decay=wd)


def _bar(total: int, desc: str, progress: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="epoch", disable=not progress, dynamic_ncols=True)


class _Selector:
    """Keeps the best state (lowest val metric) and says when to stop."""

    def __init__(self, module: nn.Module, val: float, patience: int):
        self.best = val
        self.state = copy.deepcopy(module.state_dict())
        self.best_epoch = 0
        self.patience = patience
        self.bad = 0

    def update(self, module: nn.Module, val: float, epoch: int) -> bool:
        """Record an epoch's val metric; returns True to stop."""
        if val < self.best:
            self.best, self.best_epoch, self.bad = val, epoch, 0
            self.state = copy.deepcopy(module.state_dict())
        else:
            self.bad += 1
        return self.bad >= self.patience

    def restore(self, module: nn.Module) -> None:
        module.load_state_dict(self.state)


def _rollout_stage(name, net, rollout, td, settings, vehicle, progress, epochs, batch, lr, stride) -> dict:
    """Fine-tune a network through its torch rollout with :func:`rollout_loss`.

    The weights evaluated on val (and kept) are an exponential moving average of the optimised
    ones (decay ``settings.ema``, per optimiser step), which smooths the epoch-to-epoch noise of
    the rollout gradients; the best val epoch is kept (epoch 0: the network the stage started from).
    """
    gen = torch.Generator().manual_seed(settings.seed + 7)
    terrains = td["bank"].terrains
    wd, vd = td["train_windows"], td["val_windows"]
    sub = torch.arange(0, len(wd), max(1, stride))
    params = list(net.parameters())
    opt = _adamw(params, lr, settings.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs), eta_min=0.1 * lr)
    avg = copy.deepcopy(net)
    avg_params = list(avg.parameters())
    val0 = _rollout_e(rollout, net, vd, terrains, vehicle, settings.lam)
    hist = {"initial": {"val_e": val0["e"]}, "epochs": []}
    sel = _Selector(net, val0["e"], settings.patience)
    bar = _bar(epochs, name, progress)
    bar.set_postfix_str(f"val e {val0['e']:.4f}")
    t0 = time.perf_counter()
    for ep in range(1, epochs + 1):
        net.train()
        tot, n = 0.0, 0
        for j in _window_batches(wd, batch, gen, sub):
            pred = rollout(net, wd.x0[j], wd.controls[j], terrains[int(wd.terrain[j[0]])], vehicle)
            loss = rollout_loss(pred, wd.truth[j], settings.lam)
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(params, settings.grad_clip)
            opt.step()
            with torch.no_grad():
                for pa, p in zip(avg_params, params):
                    pa.mul_(settings.ema).add_(p.detach(), alpha=1.0 - settings.ema)
            tot += float(loss.detach()) * len(j)
            n += len(j)
        sched.step()
        avg.eval()
        v = _rollout_e(rollout, avg, vd, terrains, vehicle, settings.lam)
        hist["epochs"].append({"epoch": ep, "train_e": tot / max(n, 1), "val_e": v["e"]})
        stop = sel.update(avg, v["e"], ep)
        bar.set_postfix_str(f"train e {tot / max(n, 1):.4f}  val e {v['e']:.4f}  best {sel.best:.4f}@{sel.best_epoch}")
        bar.update(1)
        if stop:
            break
    bar.close()
    sel.restore(net)
    hist.update(best_epoch=sel.best_epoch, best_val_e=sel.best, windows=len(sub), seconds=round(time.perf_counter() - t0, 1))
    return hist


def _regression_stage(name, net, forward, inputs_train, y_train, inputs_val, y_val, settings, progress, epochs, batch, params_groups):
    """Per-step MSE regression with AdamW + cosine decay; keeps the best val loss.

    ``forward(net, *inputs)`` gives the normalised prediction; ``y`` the normalised targets.
    """
    gen = torch.Generator().manual_seed(settings.seed + 3)
    opt = torch.optim.AdamW(params_groups, weight_decay=settings.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs), eta_min=0.05 * params_groups[0]["lr"])

    def full_loss(inputs, y):
        net.eval()
        with torch.no_grad():
            tot = 0.0
            for i in range(0, len(y), 8192):
                sl = slice(i, i + 8192)
                tot += float(((forward(net, *[a[sl] for a in inputs]) - y[sl]) ** 2).mean(1).sum())
        return tot / len(y)

    hist = {"initial": {"train": full_loss(inputs_train, y_train), "val": full_loss(inputs_val, y_val)}, "epochs": []}
    sel = _Selector(net, hist["initial"]["val"], settings.patience)
    bar = _bar(epochs, name, progress)
    t0 = time.perf_counter()
    for ep in range(1, epochs + 1):
        net.train()
        tot = 0.0
        for j in _batches(len(y_train), batch, gen):
            loss = ((forward(net, *[a[j] for a in inputs_train]) - y_train[j]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            tot += float(loss.detach()) * len(j)
        sched.step()
        tr, va = full_loss(inputs_train, y_train), full_loss(inputs_val, y_val)
        hist["epochs"].append({"epoch": ep, "train_batches": tot / len(y_train), "train": tr, "val": va})
        stop = sel.update(net, va, ep)
        bar.set_postfix_str(f"train {tr:.4f}  val {va:.4f}  best {sel.best:.4f}@{sel.best_epoch}")
        bar.update(1)
        if stop:
            break
    bar.close()
    sel.restore(net)
    hist.update(best_epoch=sel.best_epoch, best_val=sel.best, seconds=round(time.perf_counter() - t0, 1))
    return hist


# ----------------------------------------------------------------------------------------------
# M2


def _plane_attitude(sd: StepData, terrains, vehicle) -> torch.Tensor:
    """Roll and pitch [rad] of the wheel-contact plane at every record's next pose, (N, 2)
    (unknown cells fall back to the ground under the record's start, as in a rollout)."""
    out = torch.zeros(len(sd), 2)
    with torch.no_grad():
        for t in torch.unique(sd.terrain).tolist():
            j = torch.nonzero(sd.terrain == t).flatten()
            s, n = sd.states[j], sd.next_states[j]
            _, roll, pitch, _, _ = plane_fit(terrains[t], vehicle, n[:, X], n[:, Y], n[:, YAW], s[:, Z] - vehicle.ride_height)
            out[j] = torch.stack([roll, pitch], dim=1)
    return out


def train_m2(td: dict, settings: TrainSettings, vehicle, *, progress: bool = True) -> tuple[ResidualMLP, dict]:
    """Train M2's residual MLP: per-step residual regression, then rollout fine-tuning.

    Args:
        td: :func:`load_training_data` output.
        settings: the settings.
        vehicle: a :class:`ado_warp.config.VehicleConfig`.
        progress: tqdm bars.

    Returns:
        (the network, training info: per-stage histories, val errors, times).
    """
    set_determinism(settings.seed, settings.threads)
    t0 = time.perf_counter()
    net = ResidualMLP(td["dt"])
    tr, va = td["train"], td["val"]
    f_tr, f_va = m2_features(tr.states, tr.controls, vehicle), m2_features(va.states, va.controls, vehicle)
    terrains = td["bank"].terrains
    r_tr = m2_residual_targets(tr.states, tr.controls, tr.next_states, vehicle, _plane_attitude(tr, terrains, vehicle))
    r_va = m2_residual_targets(va.states, va.controls, va.next_states, vehicle, _plane_attitude(va, terrains, vehicle))
    net.norm.in_mean.copy_(f_tr.mean(0))
    net.norm.in_std.copy_(_std(f_tr))
    net.norm.out_scale.copy_(_std(r_tr))
    with torch.no_grad():  # a small last layer: the network starts close to the bicycle prior (M1)
        net.fc2.weight.mul_(0.1)
        net.fc2.bias.zero_()
    scale = net.norm.out_scale
    xn_tr = (f_tr - net.norm.in_mean) / net.norm.in_std
    xn_va = (f_va - net.norm.in_mean) / net.norm.in_std
    step = _regression_stage(
        "m2 step", net, lambda m, x: m.mlp(x), [xn_tr], r_tr / scale, [xn_va], r_va / scale, settings, progress,
        settings.m2_step_epochs, settings.m2_step_batch, [{"params": list(net.parameters()), "lr": settings.m2_step_lr}],
    )  # fmt: skip
    roll = _rollout_stage(
        "m2 rollout", net, m2_rollout, td, settings, vehicle, progress, settings.m2_roll_epochs, settings.m2_roll_batch,
        settings.m2_roll_lr, settings.m2_roll_stride,
    )  # fmt: skip
    net.eval()
    val = _rollout_e(m2_rollout, net, td["val_windows"], td["bank"].terrains, vehicle, settings.lam)
    info = {"stages": {"m2_step": step, "m2_rollout": roll}, "val": {**val, "step_loss": step["best_val"]},
            "seconds": round(time.perf_counter() - t0, 1), "params": param_count(net)}
    return net, info


# ----------------------------------------------------------------------------------------------
# M3


def m3_patches(sd: StepData, terrains, vehicle, patch: dict, camera_maps: list | None = None) -> torch.Tensor:
    """Relative patch heights [m] at every record's state, (N, rows, cols): from the record's camera
    map where ``sd.camera >= 0`` (unknown cells 0, as at run time), else from its course mosaic."""
    out = torch.zeros(len(sd), patch["rows"], patch["cols"])
    course = sd.camera < 0
    with torch.no_grad():
        for t in torch.unique(sd.terrain[course]).tolist():
            sel = torch.nonzero(course & (sd.terrain == t)).flatten()
            for i in range(0, len(sel), 4096):
                j = sel[i : i + 4096]
                out[j] = m3_patch(sd.states[j], terrains[t], vehicle, patch)
        cam = torch.nonzero(~course).flatten()
        if len(cam):
            order = cam[torch.argsort(sd.camera[cam], stable=True)]
            ids = sd.camera[order]
            bounds = torch.nonzero(torch.diff(ids)).flatten() + 1
            for j in torch.tensor_split(order, bounds.tolist()):
                h, origin, res = camera_maps[int(sd.camera[j[0]])]
                out[j] = m3_patch(sd.states[j], TorchTerrain.from_numpy(h, origin, res), vehicle, patch)
    return out


def train_m3(td: dict, settings: TrainSettings, vehicle, *, progress: bool = True) -> tuple[M3Net, dict]:
    """Train M3: terrain autoencoder, then encoder + head per step, then rollout fine-tuning.

    Args / Returns: as :func:`train_m2`.
    """
    set_determinism(settings.seed, settings.threads)
    t0 = time.perf_counter()
    net = M3Net(td["dt"])
    terrains = td["bank"].terrains
    tr, va = td["train"], td["val"]
    p_tr = m3_patches(tr, terrains, vehicle, net.arch["patch"], td["camera_maps"])
    p_va = m3_patches(va, terrains, vehicle, net.arch["patch"], td["camera_maps"])
    f_tr, f_va = m3_features(tr.states, tr.controls, vehicle), m3_features(va.states, va.controls, vehicle)
    y_tr, y_va = m3_targets(tr.states, tr.next_states), m3_targets(va.states, va.next_states)
    net.norm.patch_scale.copy_(p_tr.std().clamp_min(STD_FLOOR).reshape(1))
    net.norm.in_mean.copy_(f_tr.mean(0))
    net.norm.in_std.copy_(_std(f_tr))
    net.norm.out_mean.copy_(y_tr.mean(0))
    net.norm.out_std.copy_(_std(y_tr) if len(y_tr) > 1 else torch.ones(9))
    prep_s = time.perf_counter() - t0

    # --- autoencoder on the normalised patches
    ae = TerrainAutoencoder(net.arch)
    pn_tr = (p_tr / net.norm.patch_scale).unsqueeze(1)
    pn_va = (p_va / net.norm.patch_scale).unsqueeze(1)
    ae_hist = _regression_stage(
        "m3 autoencoder", ae, lambda m, x: m(x)[0].flatten(1), [pn_tr], pn_tr.flatten(1), [pn_va], pn_va.flatten(1),
        settings, progress, settings.ae_epochs, settings.ae_batch, [{"params": list(ae.parameters()), "lr": settings.ae_lr}],
    )  # fmt: skip
    net.encoder.load_state_dict(ae.encoder.state_dict())

    # --- encoder + head on per-step targets (normalised units)
    yn_tr = (y_tr - net.norm.out_mean) / net.norm.out_std
    yn_va = (y_va - net.norm.out_mean) / net.norm.out_std
    groups = [
        {"params": list(net.head.parameters()), "lr": settings.m3_step_lr},
        {"params": list(net.encoder.parameters()), "lr": settings.m3_step_lr * settings.m3_encoder_lr_scale},
    ]
    step = _regression_stage(
        "m3 step", net, lambda m, p, f: m.normalised(p, f), [p_tr, f_tr], yn_tr, [p_va, f_va], yn_va, settings, progress,
        settings.m3_step_epochs, settings.m3_step_batch, groups,
    )  # fmt: skip

    # --- rollout fine-tuning
    roll = _rollout_stage(
        "m3 rollout", net, m3_rollout, td, settings, vehicle, progress, settings.m3_roll_epochs, settings.m3_roll_batch,
        settings.m3_roll_lr, settings.m3_roll_stride,
    )  # fmt: skip
    net.eval()
    val = _rollout_e(m3_rollout, net, td["val_windows"], terrains, vehicle, settings.lam)
    info = {
        "stages": {"m3_autoencoder": ae_hist, "m3_step": step, "m3_rollout": roll},
        "val": {**val, "step_loss": step["best_val"], "autoencoder_loss": ae_hist["best_val"]},
        "seconds": round(time.perf_counter() - t0, 1),
        "prepare_seconds": round(prep_s, 1),
        "params": param_count(net),
    }
    return net, info


# ----------------------------------------------------------------------------------------------
# the whole job


def train_models(
    data_dir: str | Path,
    out_dir: str | Path,
    *,
    models=("m2", "m3"),
    settings: TrainSettings | None = None,
    small: bool = False,
    cfg=None,
    command: str = "",
    data_command: str = "",
    progress: bool = True,
) -> dict:
    """Train the learned models on a data set and export their weights files.

    Args:
        data_dir: the data set (:mod:`ado_warp.data_io` layout).
        out_dir: where ``<model>.npz`` is written.
        models: which of "m2", "m3".
        settings: training settings (default :class:`TrainSettings`).
        small: apply :data:`SMALL` on top of ``settings`` (a few hundred records, one epoch).
        cfg: :class:`ado_warp.config.Config` (vehicle, ``mppi.dt``; default the defaults).
        command: the command line that ran this (stored in the manifest).
        data_command: the command that generated the data set (stored in the manifest).
        progress: tqdm bars.

    Returns:
        {model: {"path", "info"}} plus ``"data"`` (split sizes, data summary).

    Raises:
        ValueError: unknown model, or the data set's step differs from ``cfg.mppi.dt``.
    """
    import json

    from ado_warp.config import Config, config_to_dict

    cfg = cfg if cfg is not None else Config()
    settings = settings if settings is not None else TrainSettings()
    if small:
        settings = replace(settings, **SMALL)
    bad = [m for m in models if m not in ("m2", "m3")]
    if bad:
        raise ValueError(f"cannot train {bad}: trainable models are m2 and m3")
    set_determinism(settings.seed, settings.threads)
    t0 = time.perf_counter()
    td = load_training_data(data_dir, settings)
    if abs(td["dt"] - cfg.mppi.dt) > 1e-9:
        raise ValueError(f"data set step dt = {td['dt']} s, but the models run at mppi.dt = {cfg.mppi.dt} s")
    load_s = time.perf_counter() - t0
    summary_path = Path(data_dir) / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    data_meta = {
        "dir": Path(data_dir).name,
        "gen_data_command": data_command,
        "sizes_used": td["sizes"],
        "splits": {s: {k: v for k, v in d.items() if k in ("records", "episodes", "courses", "records_by_class")}
                   for s, d in summary.get("splits", {}).items()},
        "load_seconds": round(load_s, 1),
    }
    out = {"data": data_meta}
    for name in models:
        fn = train_m2 if name == "m2" else train_m3
        net, info = fn(td, settings, cfg.vehicle, progress=progress)
        meta = {
            "model": name,
            "date": _dt.date.today().isoformat(),
            "command": command,
            "data": data_meta,
            "settings": asdict(settings),
            "small": bool(small),
            "vehicle": config_to_dict(cfg)["vehicle"],
            "val": info["val"],
            "params": info["params"],
            "train_seconds": info["seconds"],
            "stages": info["stages"],
            "software": {"torch": torch.__version__, "python": platform.python_version(), "threads": settings.threads},
        }
        path = export_weights(net, Path(out_dir) / f"{name}.npz", meta=meta)
        out[name] = {"path": str(path), "info": info}
    return out
