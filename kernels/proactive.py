"""Kernels of proactive ADO (paper Sec. IV-B, Eq. 3): the terrain context of the executed cycles and
of the trajectory ahead, read from the semantic layers of the terrain map.

A map cell is **known** semantically when its xi layer (``features[0]``) is finite (the semantic
map has projected a patch onto it); its responsibilities ``P(k | xi)`` are then the mixture's.

* :func:`record_context_kernel`: the context of the newest history record, the responsibilities
  of the cell under its recorded position (x, y), written into the record's ``xi`` slot; an
  unknown cell (or one outside the map) writes NaN and sets the record's no-context flag, so the
  record's windows update only the reactive column of the competence. One thread; it runs inside
  the planner's graph after the history append (the record of the previous cycle, the map of
  this one).
* :func:`future_clusters_kernel`: ``P(k | xi_future)`` along the planner's nominal trajectory
  (sample 0 of the rollout: the warm-started plan), the H predicted positions weighted by
  ``lam^j`` (j = 0..H-1, the discount of the replay error e, so the near future counts most, as
  in the errors the competence was learned from), normalised; the weight of unknown cells goes
  into a last entry (index K), for which the orchestrator uses the reactive competence. Output
  (K + 1,), summing to 1. One thread: H x K reads.
"""

import warp as wp

from ado_warp.kernels.layout import X, Y
from ado_warp.kernels.terrain import MapMeta, cell_index

wp.set_module_options({"enable_backward": False})

FLAG_NO_XI = wp.constant(16)
"""The history's no-context flag (:data:`ado_warp.history.FLAG_NO_XI`)."""


@wp.func
def _known(features: wp.array3d(dtype=wp.float32), c: wp.vec2i) -> bool:
    if c[0] < 0:
        return False
    return wp.isfinite(features[0, c[1], c[0]])


@wp.kernel
def record_context_kernel(
    # In:
    meta: wp.array(dtype=MapMeta),
    features: wp.array3d(dtype=wp.float32),
    responsibilities: wp.array3d(dtype=wp.float32),
    ring: wp.array(dtype=wp.int32),
    state: wp.array2d(dtype=wp.float32),
    # Out:
    xi_out: wp.array2d(dtype=wp.float32),
    flag_out: wp.array(dtype=wp.int32),
):
    """xi of the newest record (ring slot head - 1) = P(k | xi) of the cell under its (x, y)."""
    if ring[1] == 0:
        return
    cap = state.shape[0]
    slot = (ring[0] - 1 + cap) % cap
    c = cell_index(meta[0], state[slot, X], state[slot, Y])
    k_n = xi_out.shape[1]
    if _known(features, c):
        for k in range(k_n):
            xi_out[slot, k] = responsibilities[k, c[1], c[0]]
        flag_out[slot] = flag_out[slot] & ~FLAG_NO_XI
    else:
        for k in range(k_n):
            xi_out[slot, k] = wp.nan
        flag_out[slot] = flag_out[slot] | FLAG_NO_XI


@wp.kernel
def future_clusters_kernel(
    # Params:
    lam: float,
    # In:
    meta: wp.array(dtype=MapMeta),
    features: wp.array3d(dtype=wp.float32),
    responsibilities: wp.array3d(dtype=wp.float32),
    states: wp.array3d(dtype=wp.float32),
    # Out:
    p_out: wp.array(dtype=wp.float32),
):
    """p_out[k] = sum_j lam^j P(k | xi at nominal step j) over known cells / sum_j lam^j, k < K;
    p_out[K] = the weight share of unknown cells (module docstring)."""
    k_n = p_out.shape[0] - 1
    for k in range(k_n + 1):
        p_out[k] = 0.0
    w = float(1.0)
    total = float(0.0)
    unknown = float(0.0)
    for j in range(states.shape[1]):
        c = cell_index(meta[0], states[0, j, X], states[0, j, Y])
        if _known(features, c):
            for k in range(k_n):
                p_out[k] = p_out[k] + w * responsibilities[k, c[1], c[0]]
        else:
            unknown += w
        total += w
        w *= lam
    for k in range(k_n):
        p_out[k] = p_out[k] / total
    p_out[k_n] = unknown / total
