"""ado-warp: Adaptive Dynamics Orchestration for MPPI on rough terrain, in NVIDIA Warp."""

__version__ = "0.1.0"
