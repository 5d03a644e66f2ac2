"""Kernels of proactive ADO (paper Sec. IV-B, Eq. 3): the terrain context of the executed cycles and
of the trajectory ahead, read from the semantic layers of the terrain map.

A map cell is **known** semantically when its xi layer (``features[0]``) is finite (the semantic
map has projected a patch onto it); its responsibilities ``P(k | xi)`` are then the mixture's. A
patch lands in one cell (5 cm) while it shows the ground of a much larger footprint (an 8 px
patch at 1-2 m is 0.2-0.4 m wide), so the context of a point is the mean ``P(k | xi)`` of the
known cells within ``radius`` cells of it (``ado.context_radius``), unknown only if none is.

One launch per planner cycle, :func:`context_kernel` (a block of :data:`CONTEXT_BLOCK` threads,
inside the planner's graph after the nominal update), does both:

* the context of the newest history record, at its recorded position (x, y), written into the
  record's ``xi`` slot; unknown ground (or a point outside the map) writes NaN and sets the
  record's no-context flag, so the record's windows update only the reactive column of the
  competence (the record of the previous cycle, appended in this cycle's graph; the map of this
  cycle);
* ``P(k | xi_future)`` along the planner's nominal trajectory: the planar bicycle's path of the
  updated nominal controls from the cycle's start state (M1's x, y, yaw, which need no terrain),
  the H predicted positions weighted by ``lam^j`` (j = 0..H-1, the discount of the replay error e,
  so the near future counts most, as in the errors the competence was learned from), normalised;
  the weight of unknown cells goes into a last entry (index K), for which the orchestrator uses
  the reactive competence. Output (K + 1,), summing to 1. The threads share the steps out in runs
  (each integrates the cheap planar pose up to its run, as M1's rollout does) and one block
  reduction of a (K + 2)-vector (K weighted sums, the unknown weight, the total weight) combines
  them.

Why one path for every model: the nominal controls are shared by every model, their predicted
paths are not. Read along the active model's rollout, the terrain ahead changes with the choice it
informs: near a boundary M3 and M1 place the same plan on different cells, so each can make the
other look better, and the choice flips from cycle to cycle (seen in closed loop). The kinematic
path makes ``P(k | xi_future)`` a function of the plan and the map only, and computing it here
needs no rollout launch of its own.
"""

import functools

import warp as wp

from ado_warp.kernels.bicycle import commanded_rates, integrate_planar
from ado_warp.kernels.layout import SPEED, STEER, X, Y, YAW, step_run
from ado_warp.kernels.terrain import MapMeta, VehicleGeom, cell_index

wp.set_module_options({"enable_backward": False})

FLAG_NO_XI = wp.constant(16)
"""The history's no-context flag (:data:`ado_warp.history.FLAG_NO_XI`)."""


CONTEXT_BLOCK = 32
"""Threads of :func:`context_kernel`'s block (CUDA; the CPU runs a block as one thread): one warp,
a thread per step at H <= 32, the record's context in the last thread (idle for the steps at H < 32)."""


@functools.cache
def context_kernel(k: int):
    """The per-cycle terrain-context kernel for K = ``k`` clusters (module docstring).

    Launch: ``wp.launch_tiled(dim=1, block_dim=CONTEXT_BLOCK)``. ``future`` = 0 leaves out the
    clusters ahead (``x0``, ``nominal`` and ``p_out`` are then not touched; ``nominal`` may be
    empty). ``x0`` (NX,) is the cycle's start state, ``nominal`` (H, NU) the updated nominal
    controls, ``geom`` and ``dt`` the planner's. Each point's context is summed
    in registers (a (K + 1)-vector: the responsibilities' sums and the known-cell count), so the
    kernel needs no scratch memory.
    """
    disc_t = wp.types.vector(length=k + 1, dtype=wp.float32)
    acc_t = wp.types.vector(length=k + 2, dtype=wp.float32)

    @wp.func(name=f"disc_context_{k}", module="unique")
    def disc_context(
        meta: MapMeta,
        features: wp.array3d(dtype=wp.float32),
        responsibilities: wp.array3d(dtype=wp.float32),
        x: float,
        y: float,
        radius: int,
    ):
        """[sum of P(k | xi) over the known cells within ``radius`` cells of world (x, y) (k < K),
        their number] in one pass over the disc; all zero off the map."""
        s = disc_t()
        c = cell_index(meta, x, y)
        if c[0] >= 0:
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
                        s[wp.static(k)] = s[wp.static(k)] + 1.0
                        for q in range(wp.static(k)):
                            s[q] = s[q] + responsibilities[q, iy, ix]
        return s

    @wp.kernel(module="unique", enable_backward=False)
    def context_kernel(
        # Params:
        radius: int,
        lam: float,
        future: int,
        geom: VehicleGeom,
        dt: float,
        # In:
        meta: wp.array(dtype=MapMeta),
        features: wp.array3d(dtype=wp.float32),
        responsibilities: wp.array3d(dtype=wp.float32),
        ring: wp.array(dtype=wp.int32),
        hist_state: wp.array2d(dtype=wp.float32),
        x0: wp.array(dtype=wp.float32),
        nominal: wp.array2d(dtype=wp.float32),
        # Out:
        xi_out: wp.array2d(dtype=wp.float32),
        flag_out: wp.array(dtype=wp.int32),
        p_out: wp.array(dtype=wp.float32),
    ):
        _block, lane = wp.tid()
        nb = wp.block_dim()
        m = meta[0]
        if lane == nb - 1 and ring[1] > 0:
            cap = hist_state.shape[0]
            slot = (ring[0] - 1 + cap) % cap
            s = disc_context(m, features, responsibilities, hist_state[slot, X], hist_state[slot, Y], radius)
            n = s[wp.static(k)]
            if n > 0.0:
                for q in range(wp.static(k)):
                    xi_out[slot, q] = s[q] / n
                flag_out[slot] = flag_out[slot] & ~FLAG_NO_XI
            else:
                for q in range(wp.static(k)):
                    xi_out[slot, q] = wp.nan
                flag_out[slot] = flag_out[slot] | FLAG_NO_XI
        if future != 0:  # every thread of the block (the reduction), as ``future`` is the block's
            part = acc_t()  # K weighted sums, the unknown weight, the total weight
            run = step_run(nominal.shape[0], lane, nb)
            pose = wp.vec3(x0[X], x0[Y], x0[YAW])
            for j in range(run[1]):
                pose = integrate_planar(pose, commanded_rates(nominal[j, SPEED], nominal[j, STEER], geom), dt)
                if j >= run[0]:
                    w = wp.pow(lam, float(j))
                    s = disc_context(m, features, responsibilities, pose[0], pose[1], radius)
                    n = s[wp.static(k)]
                    if n > 0.0:
                        for q in range(wp.static(k)):
                            part[q] = part[q] + w * (s[q] / n)
                    else:
                        part[wp.static(k)] = part[wp.static(k)] + w
                    part[wp.static(k + 1)] = part[wp.static(k + 1)] + w
            total = wp.tile_extract(wp.tile_sum(wp.tile(part, preserve_type=True)), 0)
            if lane == 0:
                for q in range(wp.static(k + 1)):
                    p_out[q] = total[q] / total[wp.static(k + 1)]

    return context_kernel
