"""Hand-written NVIDIA Warp kernels and ``@wp.func`` helpers (installed as ``ado_warp.kernels``).

This layer imports only warp, numpy and the state layout: no host objects, no I/O.
"""
