"""Training-side code of the learned models (PyTorch); never imported by the runtime path.

:mod:`ado_warp.models.train.nets` holds the torch modules that mirror the Warp kernels layer for
layer, the torch rollouts (parity references and benchmark peers) and :func:`export_weights`.
"""

from ado_warp.models.train.nets import (
    M3Head,
    M3Net,
    Normalisation,
    ResidualMLP,
    TerrainAutoencoder,
    TerrainDecoder,
    TerrainEncoder,
    TorchTerrain,
    export_weights,
    load_arrays,
    m2_features,
    m2_residual_targets,
    m2_rollout,
    m2_step,
    m3_features,
    m3_integrate,
    m3_patch,
    m3_rollout,
    m3_step,
    m3_targets,
    module_arrays,
)

__all__ = [
    "M3Head",
    "M3Net",
    "Normalisation",
    "ResidualMLP",
    "TerrainAutoencoder",
    "TerrainDecoder",
    "TerrainEncoder",
    "TorchTerrain",
    "export_weights",
    "load_arrays",
    "m2_features",
    "m2_residual_targets",
    "m2_rollout",
    "m2_step",
    "m3_features",
    "m3_integrate",
    "m3_patch",
    "m3_rollout",
    "m3_step",
    "m3_targets",
    "module_arrays",
]
