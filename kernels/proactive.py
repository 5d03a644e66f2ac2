"""Kernels of proactive ADO (paper Sec. IV-B, Eq. 3): the terrain context of the executed cycles and
of the trajectory ahead, read from the semantic layers of the terrain map.

A map cell is **known** semantically when its xi layer (``features[0]``) is finite (the semantic
map has projected a patch onto it); its responsibilities ``P(k | xi)`` are then the mixture's. A
patch lands in one cell (5 cm) while it shows the ground of a much larger footprint (an 8 px
patch at 1-2 m is 0.2-0.4 m wide), so the context of a point is the mean ``P(k | xi)`` of the
known cells within ``radius`` cells of it (``ado.context_radius``), unknown only if none is.

Two launches per planner cycle (inside the planner's graph after the nominal update) do both:
:func:`context_kernels` gives them for K clusters.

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
  the reactive competence. Output (K + 1,), summing to 1.

The first launch, ``sums``, has one block of :data:`SUMS_BLOCK` threads per point (block 0 the
record, block 1 + j step j of the nominal): its threads share the point's disc of cells out, one
cell each at the default radius, and one block reduction gives the point's (K + 1)-vector (the
known cells' summed responsibilities and their count) in a scratch row. The second, ``combine``,
one block of :data:`COMBINE_BLOCK` threads, turns the record's row into its context and weighs the
steps' rows into ``P(k | xi_future)`` (a thread per step, one block reduction). Every global read
of the disc is then issued by its own thread: one thread walking a disc of 121 cells for K + 1
values each is a chain of some 1300 dependent-latency loads.

Why one path for every model: the nominal controls are shared by every model, their predicted
paths are not. Read along the active model's rollout, the terrain ahead changes with the choice it
informs: near a boundary M3 and M1 place the same plan on different cells, so each can make the
other look better, and the choice flips from cycle to cycle (seen in closed loop). The kinematic
path makes ``P(k | xi_future)`` a function of the plan and the map only, and computing it here
needs no rollout launch of its own.
"""

import functools
from typing import NamedTuple

import warp as wp

from ado_warp.kernels.bicycle import commanded_rates, integrate_planar
from ado_warp.kernels.layout import SPEED, STEER, X, Y, YAW
from ado_warp.kernels.weights import block_sums
from ado_warp.kernels.terrain import MapMeta, VehicleGeom, cell_index

wp.set_module_options({"enable_backward": False})

FLAG_NO_XI = wp.constant(16)
"""The history's no-context flag (:data:`ado_warp.history.FLAG_NO_XI`)."""


SUMS_BLOCK = 128
"""Threads per point of the ``sums`` kernel (CUDA; the CPU runs a block as one thread unless
``wp.config.enable_cpu_blocks``): one cell each of the disc at ``ado.context_radius`` up to 5 cells
(121 cells), several each beyond."""
COMBINE_BLOCK = 32
"""Threads of the ``combine`` kernel's one block: a step each at H <= 32."""


class ContextKernels(NamedTuple):
    """The two kernels of one cycle's terrain context (module docstring)."""

    sums: wp.Kernel
    combine: wp.Kernel


@functools.cache
def context_kernels(k: int) -> ContextKernels:
    """The per-cycle terrain-context kernels for K = ``k`` clusters (module docstring).

    ``sums``: ``wp.launch_tiled(dim=1 + H, block_dim=SUMS_BLOCK)`` with ``future`` = 1, or
    ``dim=1`` and ``future`` = 0 to leave out the clusters ahead (``x0`` and ``nominal`` are then
    not read; ``nominal`` may be empty); ``x0`` (NX,) is the cycle's start state, ``nominal`` (H,
    NU) the updated nominal controls, ``geom`` and ``dt`` the planner's; ``sums`` (>= 1 + H, K + 1)
    is scratch. ``combine``: ``wp.launch_tiled(dim=1, block_dim=COMBINE_BLOCK)`` with the same
    ``future``, ``horizon`` = H, and that scratch. Each thread sums its cells in registers (a
    (K + 1)-vector).
    """
    disc_t = wp.types.vector(length=k + 1, dtype=wp.float32)
    acc_t = wp.types.vector(length=k + 2, dtype=wp.float32)

    @wp.func(name=f"disc_part_{k}", module="unique")
    def disc_part(
        meta: MapMeta,
        features: wp.array3d(dtype=wp.float32),
        responsibilities: wp.array3d(dtype=wp.float32),
        x: float,
        y: float,
        radius: int,
        lane: int,
        nb: int,
    ):
        """Thread ``lane`` of ``nb``'s share of [sum of P(k | xi) over the known cells within
        ``radius`` cells of world (x, y) (k < K), their number]: the cells lane, lane + nb, ... of
        the disc's bounding square in row order; all zero off the map."""
        s = disc_t()
        c = cell_index(meta, x, y)
        if c[0] >= 0:
            side = 2 * radius + 1
            r2 = radius * radius
            for i in range(lane, side * side, nb):
                dy = i // side - radius
                dx = i - (i // side) * side - radius
                iy = c[1] + dy
                ix = c[0] + dx
                if dx * dx + dy * dy <= r2 and iy >= 0 and iy < meta.ny and ix >= 0 and ix < meta.nx:
                    if wp.isfinite(features[0, iy, ix]):
                        s[wp.static(k)] = s[wp.static(k)] + 1.0
                        for q in range(wp.static(k)):
                            s[q] = s[q] + responsibilities[q, iy, ix]
        return s

    @wp.kernel(module="unique", enable_backward=False)
    def context_sums_kernel(
        # Params:
        radius: int,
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
        sums: wp.array2d(dtype=wp.float32),
    ):
        block, lane = wp.tid()
        nb = wp.block_dim()
        m = meta[0]
        s = disc_t()
        if block == 0:  # the newest record (none yet: a zero row, which combine does not read)
            if ring[1] > 0:
                slot = (ring[0] - 1 + hist_state.shape[0]) % hist_state.shape[0]
                s = disc_part(m, features, responsibilities, hist_state[slot, X], hist_state[slot, Y], radius, lane, nb)
        elif future != 0:  # step j = block - 1: the planar pose after j + 1 model steps
            pose = wp.vec3(x0[X], x0[Y], x0[YAW])
            for j in range(block):
                pose = integrate_planar(pose, commanded_rates(nominal[j, SPEED], nominal[j, STEER], geom), dt)
            s = disc_part(m, features, responsibilities, pose[0], pose[1], radius, lane, nb)
        total = block_sums(s)  # every thread of the block
        if lane == 0:
            for q in range(wp.static(k + 1)):
                sums[block, q] = total[q]

    @wp.kernel(module="unique", enable_backward=False)
    def context_combine_kernel(
        # Params:
        lam: float,
        future: int,
        horizon: int,
        # In:
        ring: wp.array(dtype=wp.int32),
        sums: wp.array2d(dtype=wp.float32),
        # Out:
        xi_out: wp.array2d(dtype=wp.float32),
        flag_out: wp.array(dtype=wp.int32),
        p_out: wp.array(dtype=wp.float32),
    ):
        _block, lane = wp.tid()
        nb = wp.block_dim()
        if lane == nb - 1 and ring[1] > 0:
            cap = xi_out.shape[0]
            slot = (ring[0] - 1 + cap) % cap
            n = sums[0, wp.static(k)]
            if n > 0.0:
                for q in range(wp.static(k)):
                    xi_out[slot, q] = sums[0, q] / n
                flag_out[slot] = flag_out[slot] & ~FLAG_NO_XI
            else:
                for q in range(wp.static(k)):
                    xi_out[slot, q] = wp.nan
                flag_out[slot] = flag_out[slot] | FLAG_NO_XI
        if future != 0:  # every thread of the block (the reduction), as ``future`` is the block's
            part = acc_t()  # K weighted sums, the unknown weight, the total weight
            for j in range(lane, horizon, nb):
                w = wp.pow(lam, float(j))
                n = sums[j + 1, wp.static(k)]
                if n > 0.0:
                    for q in range(wp.static(k)):
                        part[q] = part[q] + w * (sums[j + 1, q] / n)
                else:
                    part[wp.static(k)] = part[wp.static(k)] + w
                part[wp.static(k + 1)] = part[wp.static(k + 1)] + w
            total = block_sums(part)
            if lane == 0:
                for q in range(wp.static(k + 1)):
                    p_out[q] = total[q] / total[wp.static(k + 1)]

    return ContextKernels(context_sums_kernel, context_combine_kernel)
