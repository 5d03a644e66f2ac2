"""The dynamics-model library (installed as ``ado_warp.models``)."""
