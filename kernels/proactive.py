"""Kernels of proactive ADO (paper Sec. IV-B, Eq. 3): the terrain context of the executed cycles and
of the trajectory ahead, read from the semantic layers of the terrain map.

A map cell is **known** semantically when its xi layer (``features[0]``) is finite (the semantic
map has projected a patch onto it); its responsibilities ``P(k | xi)`` are then the mixture's. A
patch lands in one cell (5 cm) while it shows the ground of a much larger footprint (an 8 px
patch at 1-2 m is 0.2-0.4 m wide), so the context of a point is the mean ``P(k | xi)`` of the
known cells within ``radius`` cells of it (``ado.context_radius``), unknown only if none is.

* :func:`record_context_kernel`: the context of the newest history record, at its recorded
  position (x, y), written into the record's ``xi`` slot; unknown ground (or a point outside the
  map) writes NaN and sets the record's no-context flag, so the
  record's windows update only the reactive column of the competence. One thread; it runs inside
  the planner's graph after the history append (the record of the previous cycle, the map of
  this one).
* :func:`future_steps_kernel` (one thread per step) and :func:`future_clusters_kernel` (one
  thread): ``P(k | xi_future)`` along the planner's nominal trajectory
  (sample 0 of the rollout: the warm-started plan), the H predicted positions weighted by
  ``lam^j`` (j = 0..H-1, the discount of the replay error e, so the near future counts most, as
  in the errors the competence was learned from), normalised; the weight of unknown cells goes
  into a last entry (index K), for which the orchestrator uses the reactive competence. Output
  (K + 1,), summing to 1.
"""

import warp as wp

from ado_warp.kernels.layout import X, Y
from ado_warp.kernels.terrain import MapMeta, cell_index

wp.set_module_options({"enable_backward": False})

FLAG_NO_XI = wp.constant(16)
"""The history's no-context flag (:data:`ado_warp.history.FLAG_NO_XI`)."""


@wp.func
def context_into(
    meta: MapMeta,
    features: wp.array3d(dtype=wp.float32),
    responsibilities: wp.array3d(dtype=wp.float32),
    x: float,
    y: float,
    radius: int,
    out: wp.array2d(dtype=wp.float32),
    row: int,
) -> float:
    """out[row, k] = mean P(k | xi) over the known cells within ``radius`` cells of world (x, y),
    k < K (the responsibilities' layer count), in one pass over the disc; returns the number of
    known cells (0: unknown ground, out[row] untouched)."""
    k_n = responsibilities.shape[0]
    c = cell_index(meta, x, y)
    n = float(0.0)
    if c[0] < 0:
        return n
    for k in range(k_n):
        out[row, k] = 0.0
    r2 = radius * radius
    for dy in range(-radius, radius + 1):
        iy = c[1] + dy
        if iy < 0 or iy >= meta.ny:
            continue
        for dx in range(-radius, radius + 1):
            ix = c[0] + dx
            if ix < 0 or ix >= meta.nx or dx * dx + dy * dy > r2:
                continue
            if wp.isfinite(features[0, iy, ix]):
                n += 1.0
                for k in range(k_n):
                    out[row, k] = out[row, k] + responsibilities[k, iy, ix]
    if n > 0.0:
        for k in range(k_n):
            out[row, k] = out[row, k] / n
    return n


@wp.kernel
def record_context_kernel(
    # Params:
    radius: int,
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
    """xi of the newest record (ring slot head - 1) = mean P(k | xi) of the known cells within
    ``radius`` cells of its (x, y); NaN and the no-context flag where none is known."""
    if ring[1] == 0:
        return
    cap = state.shape[0]
    slot = (ring[0] - 1 + cap) % cap
    n = context_into(meta[0], features, responsibilities, state[slot, X], state[slot, Y], radius, xi_out, slot)
    if n > 0.0:
        flag_out[slot] = flag_out[slot] & ~FLAG_NO_XI
    else:
        for k in range(xi_out.shape[1]):
            xi_out[slot, k] = wp.nan
        flag_out[slot] = flag_out[slot] | FLAG_NO_XI


@wp.kernel
def future_steps_kernel(
    # Params:
    radius: int,
    # In:
    meta: wp.array(dtype=MapMeta),
    features: wp.array3d(dtype=wp.float32),
    responsibilities: wp.array3d(dtype=wp.float32),
    states: wp.array3d(dtype=wp.float32),
    # Out:
    step_out: wp.array2d(dtype=wp.float32),
):
    """One thread per nominal step j: step_out[j, k] = mean P(k | xi) of the known cells within
    ``radius`` cells of the step's position, step_out[j, K] = 1 if any cell there is known, else 0."""
    j = wp.tid()
    k_n = step_out.shape[1] - 1
    n = context_into(meta[0], features, responsibilities, states[0, j, X], states[0, j, Y], radius, step_out, j)
    if n > 0.0:
        step_out[j, k_n] = 1.0
    else:
        for k in range(k_n + 1):
            step_out[j, k] = 0.0


@wp.kernel
def future_clusters_kernel(
    # Params:
    lam: float,
    # In:
    step: wp.array2d(dtype=wp.float32),
    # Out:
    p_out: wp.array(dtype=wp.float32),
):
    """p_out[k] = sum_j lam^j step[j, k] [known] / sum_j lam^j (k < K); p_out[K] = the weight
    share of the steps with no known cell (module docstring). One thread."""
    k_n = p_out.shape[0] - 1
    for k in range(k_n + 1):
        p_out[k] = 0.0
    w = float(1.0)
    total = float(0.0)
    unknown = float(0.0)
    for j in range(step.shape[0]):
        if step[j, k_n] > 0.5:
            for k in range(k_n):
                p_out[k] = p_out[k] + w * step[j, k]
        else:
            unknown += w
        total += w
        w *= lam
    for k in range(k_n):
        p_out[k] = p_out[k] / total
    p_out[k_n] = unknown / total
