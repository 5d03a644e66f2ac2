"""The dynamics-model library (installed as ``ado_warp.models``).

``make_model(name, vehicle, dt=..., device=...)`` builds a model by its registry name.
"""

from __future__ import annotations

from ado_warp.models.base import DynamicsModel
from ado_warp.models.m1 import M1
from ado_warp.models.m2 import M2
from ado_warp.models.m3 import M3

REGISTRY = {"m1": M1, "m2": M2, "m3": M3}
"""Model name -> class; every class implements :class:`DynamicsModel`."""


def make_model(name: str, vehicle, *, dt: float, device=None, **options) -> DynamicsModel:
    """Build the model registered as ``name`` (e.g. "m1") for a vehicle config and step dt [s].

    ``options`` go to the model's constructor (e.g. ``weights=`` or ``impl=`` for M2 and M3).
    """
    try:
        cls = REGISTRY[name.lower()]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; known models: {sorted(REGISTRY)}") from None
    return cls(vehicle, dt=dt, device=device, **options)


__all__ = ["DynamicsModel", "M1", "M2", "M3", "REGISTRY", "make_model"]
