"""Settings of the training of M2 and M3 (:mod:`ado_warp.models.train.train`), and its small mode.

Plain data, shared by the data loading (:mod:`ado_warp.models.train.data`) and the stages.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["TrainSettings", "SMALL"]


@dataclass(frozen=True)
class TrainSettings:
    """Training settings (epochs are upper bounds: early stopping may end a stage sooner).

    Attributes:
        seed: seed of torch and NumPy (initialisation, shuffling).
        threads: torch intra-op threads (results are reproducible for a fixed thread count).
        horizon: window length N of the rollout stages and of the val error [steps].
        lam: discount of the rollout loss and val error (paper Sec. IV-A).
        patience: epochs without val improvement before a stage stops.
        val_stride: records between val window starts.
        val_max_windows: at most this many val windows (evenly spaced), to bound selection time.
        max_records: use only the first this many records of each split (None: all).
        m2_step_epochs, m2_step_batch, m2_step_lr: M2 per-step stage.
        m2_roll_epochs, m2_roll_batch, m2_roll_lr, m2_roll_stride: M2 rollout stage (stride:
            records between training window starts).
        ae_epochs, ae_batch, ae_lr: terrain autoencoder.
        m3_step_epochs, m3_step_batch, m3_step_lr: M3 per-step stage.
        m3_encoder_lr_scale: encoder learning rate relative to the head's in the M3 stages.
        m3_roll_epochs, m3_roll_batch, m3_roll_lr, m3_roll_stride: M3 rollout stage.
        grad_clip: gradient-norm clip of the rollout stages.
        ema: decay per optimiser step of the weight average evaluated and kept in the rollout stages.
        mirror: add the left-right mirrored train split (:func:`mirror_split`).
        weight_decay: AdamW weight decay.
        m3_camera_fraction: share of the train and val records whose M3 patch (per-step stages)
            is read from the record's camera map instead of the course grid, in [0, 1].
    """

    seed: int = 0
    threads: int = 2
    horizon: int = 30
    lam: float = 0.9
    patience: int = 6
    val_stride: int = 2
    val_max_windows: int = 2000
    max_records: int | None = None
    m2_step_epochs: int = 40
    m2_step_batch: int = 256
    m2_step_lr: float = 2e-3
    m2_roll_epochs: int = 25
    m2_roll_batch: int = 64
    m2_roll_lr: float = 5e-4
    m2_roll_stride: int = 8
    ae_epochs: int = 15
    ae_batch: int = 256
    ae_lr: float = 2e-3
    m3_step_epochs: int = 60
    m3_step_batch: int = 256
    m3_step_lr: float = 2e-3
    m3_encoder_lr_scale: float = 0.3
    m3_roll_epochs: int = 10
    m3_roll_batch: int = 64
    m3_roll_lr: float = 3e-4
    m3_roll_stride: int = 4
    grad_clip: float = 1.0
    weight_decay: float = 1e-4
    ema: float = 0.99
    mirror: bool = True
    m3_camera_fraction: float = 0.5


SMALL = dict(
    horizon=8, max_records=300, val_max_windows=64, patience=1,
    m2_step_epochs=1, m2_step_batch=32, m2_roll_epochs=1, m2_roll_batch=16, m2_roll_stride=4,
    ae_epochs=1, ae_batch=32, m3_step_epochs=1, m3_step_batch=32, m3_roll_epochs=1, m3_roll_batch=16, m3_roll_stride=4,
)  # fmt: skip
"""Overrides of the ``--small`` mode: a few hundred records, one epoch per stage, 8-step windows."""
