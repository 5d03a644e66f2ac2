"""Elevation-map kernels: bilinear height lookup, wheel-contact plane fit, map update, recentring.

Grid convention (as in :mod:`ado_warp.course`): ``heights[iy, ix]`` is the height [m] of the cell
centred at world ``origin + (ix, iy) * resolution``. Unknown cells hold NaN.

The map metadata lives in a one-element array of :class:`MapMeta` so that a captured CUDA graph
reads the *current* origin after a recentring step (a struct passed by value would be frozen into
the graph).
"""

from typing import Any

import warp as wp

from ado_warp.kernels.layout import at2, warp_broadcast

wp.set_module_options({"enable_backward": False})

vec5 = wp.types.vector(length=5, dtype=wp.float32)
"""Plane-fit result: (z_body [m], roll [rad], pitch [rad], twist [m], known fraction [0..1])."""

PLANE_Z = wp.constant(0)
PLANE_ROLL = wp.constant(1)
PLANE_PITCH = wp.constant(2)
PLANE_TWIST = wp.constant(3)
PLANE_KNOWN = wp.constant(4)


@wp.struct
class MapMeta:
    """Placement of a height grid in the world.

    Attributes:
        origin: world (x, y) of the centre of cell [0, 0] [m].
        resolution: cell side [m].
        nx: cells along x (columns).
        ny: cells along y (rows).
    """

    origin: wp.vec2
    resolution: float
    nx: int
    ny: int


@wp.struct
class VehicleGeom:
    """Vehicle geometry used by models and critics (from :class:`ado_warp.config.VehicleConfig`).

    Attributes:
        wheelbase: front-to-rear axle distance [m]; axles at +-wheelbase/2 from the body origin.
        track: left-to-right wheel distance [m].
        ride_height: body origin above the wheel-contact plane [m].
        clearance: ground clearance under the chassis centre [m].
        length: chassis length [m].
        max_steer: steering limit [rad].
        wheel_radius: tyre radius [m].
    """

    wheelbase: float
    track: float
    ride_height: float
    clearance: float
    length: float
    max_steer: float
    wheel_radius: float


def vehicle_geom(vehicle) -> VehicleGeom:
    """:class:`VehicleGeom` from a vehicle config (any object with the VehicleConfig attributes)."""
    g = VehicleGeom()
    g.wheelbase = float(vehicle.wheelbase)
    g.track = float(vehicle.track)
    g.ride_height = float(vehicle.ride_height)
    g.clearance = float(vehicle.clearance)
    g.length = float(vehicle.length)
    g.max_steer = float(vehicle.max_steer)
    g.wheel_radius = float(vehicle.wheel_radius)
    return g


@wp.func
def height_bilinear(heights: wp.array2d(dtype=wp.float32), meta: MapMeta, x: float, y: float, fallback: float) -> wp.vec2:
    """Bilinear height at world (x, y), skipping unknown (NaN) corners; outside the grid is unknown.

    A corner that lies outside the grid counts as unknown, like a NaN cell: the map says nothing
    about ground it does not cover (it is never extruded from the border).

    Returns:
        (height [m], known weight in [0, 1]). Known corners are re-weighted to sum to one; when
        all four corners are unknown the height is ``fallback`` and the weight is 0.
    """
    # clamping to one cell beyond the grid keeps the int conversion finite; corners out there are unknown
    fx = wp.clamp((x - meta.origin[0]) / meta.resolution, -2.0, float(meta.nx + 1))
    fy = wp.clamp((y - meta.origin[1]) / meta.resolution, -2.0, float(meta.ny + 1))
    ix = int(wp.floor(fx))
    iy = int(wp.floor(fy))
    tx = fx - float(ix)
    ty = fy - float(iy)
    acc = float(0.0)
    wsum = float(0.0)
    for c in range(4):
        dx = c % 2
        dy = c // 2
        cx = ix + dx
        cy = iy + dy
        if cx >= 0 and cy >= 0 and cx < meta.nx and cy < meta.ny:
            w = wp.where(dx == 1, tx, 1.0 - tx) * wp.where(dy == 1, ty, 1.0 - ty)
            h = at2(heights, cy, cx)  # on the grid: checked above
            if wp.isfinite(h):
                acc += w * h
                wsum += w
    if wsum > 1.0e-6:
        return wp.vec2(acc / wsum, wsum)
    return wp.vec2(fallback, 0.0)


@wp.func
def _partner_height(axle: wp.vec2, side: wp.vec2, diagonal: wp.vec2) -> float:
    """Height of an unknown contact from its neighbours' lookups (height, known weight): its axle
    partner's if known, else its side partner's, else the diagonal one's."""
    if axle[1] > 0.0:
        return axle[0]
    if side[1] > 0.0:
        return side[0]
    return diagonal[0]


@wp.func
def contact_heights(fl: wp.vec2, fr: wp.vec2, rl: wp.vec2, rr: wp.vec2) -> wp.vec4:
    """The four wheel contacts' heights (front-left, front-right, rear-left, rear-right) from their
    lookups (height, known weight), an unknown contact (weight 0) placed on the ground the known
    ones describe rather than at the lookup's fallback height.

    With three known, the unknown one completes their parallelogram (the plane through them: no
    twist); with one or two, it takes its axle partner's height if that is known, else its side
    partner's, else the diagonal one's (no twist either); with none, all keep the fallback. A
    fallback height under a known neighbour would read an occluded dip or the far side of a crest
    as a hole below the other three wheels: a phantom twist and a phantom chassis strike.
    """
    nk = wp.where(fl[1] > 0.0, 1, 0) + wp.where(fr[1] > 0.0, 1, 0) + wp.where(rl[1] > 0.0, 1, 0) + wp.where(rr[1] > 0.0, 1, 0)
    h = wp.vec4(fl[0], fr[0], rl[0], rr[0])
    if nk == 3:
        if fl[1] == 0.0:
            h[0] = fr[0] + rl[0] - rr[0]
        elif fr[1] == 0.0:
            h[1] = fl[0] + rr[0] - rl[0]
        elif rl[1] == 0.0:
            h[2] = fl[0] + rr[0] - fr[0]
        else:
            h[3] = fr[0] + rl[0] - fl[0]
    elif nk > 0 and nk < 3:
        if fl[1] == 0.0:
            h[0] = _partner_height(fr, rl, rr)
        if fr[1] == 0.0:
            h[1] = _partner_height(fl, rr, rl)
        if rl[1] == 0.0:
            h[2] = _partner_height(rr, fl, fr)
        if rr[1] == 0.0:
            h[3] = _partner_height(rl, fr, fl)
    return h


@wp.func
def wheel_point(geom: VehicleGeom, x: float, y: float, cy: float, sy: float, wheel: int) -> wp.vec2:
    """Contact ``wheel`` (0 front-left, 1 front-right, 2 rear-left, 3 rear-right) of a vehicle at
    (x, y) with heading cosine ``cy`` and sine ``sy``: at (+-wheelbase/2, +-track/2) in the
    yaw-aligned frame. Each contact's own expression, so a call with a run-time ``wheel`` gives
    the same floats as one with a constant (on the CPU; on CUDA the compiler may fuse a branch's
    products differently, so :func:`plane_fit_shared` computes all four with constants)."""
    hl = 0.5 * geom.wheelbase
    hw = 0.5 * geom.track
    if wheel == 0:
        return wp.vec2(x + cy * hl - sy * hw, y + sy * hl + cy * hw)
    if wheel == 1:
        return wp.vec2(x + cy * hl + sy * hw, y + sy * hl - cy * hw)
    if wheel == 2:
        return wp.vec2(x - cy * hl - sy * hw, y - sy * hl + cy * hw)
    return wp.vec2(x - cy * hl + sy * hw, y - sy * hl - cy * hw)


@wp.func
def fit_contacts(geom: VehicleGeom, fl: wp.vec2, fr: wp.vec2, rl: wp.vec2, rr: wp.vec2) -> vec5:
    """The plane of :func:`plane_fit` from its four contact lookups (height [m], known weight)."""
    h = contact_heights(fl, fr, rl, rr)
    c = 0.25 * (h[0] + h[1] + h[2] + h[3])
    a = (h[0] + h[1] - h[2] - h[3]) / (2.0 * geom.wheelbase)
    b = (h[0] - h[1] + h[2] - h[3]) / (2.0 * geom.track)
    twist = 0.25 * (h[0] - h[1] - h[2] + h[3])
    pitch = -wp.atan(a)
    roll = wp.atan(b * wp.cos(pitch))
    z = c + geom.ride_height * wp.sqrt(1.0 + a * a + b * b)
    known = 0.25 * (fl[1] + fr[1] + rl[1] + rr[1])
    return vec5(z, roll, pitch, twist, known)


@wp.func
def plane_fit(
    heights: wp.array2d(dtype=wp.float32), meta: MapMeta, geom: VehicleGeom, x: float, y: float, yaw: float, fallback: float
) -> vec5:
    """Least-squares plane through the four wheel contacts of a vehicle at (x, y, yaw).

    The contacts sit at (+-wheelbase/2, +-track/2) in the yaw-aligned frame (:func:`wheel_point`).
    For this symmetric layout the least-squares normal equations decouple, giving the exact solution
    ``c = mean(h)``, ``a = (h_fl + h_fr - h_rl - h_rr) / (2 wheelbase)`` (slope along the heading),
    ``b = (h_fl - h_fr + h_rl - h_rr) / (2 track)`` (slope to the left), and the residual
    ``twist = (h_fl - h_fr - h_rl + h_rr) / 4`` at every contact (+-). Unknown contacts take the
    heights :func:`contact_heights` gives them (``fallback`` only when all four are unknown).

    With body axes R = Rz(yaw) Ry(pitch) Rx(roll) and body z along the plane normal
    n ~ (-a, -b, 1): pitch = -atan(a), roll = atan(b cos(pitch)), and the body origin, ride_height
    along the normal above the plane, is at z = c + ride_height * sqrt(1 + a^2 + b^2)
    (:func:`fit_contacts`).

    Returns:
        vec5 (z [m], roll [rad], pitch [rad], twist [m], known fraction of the contacts [0..1]).
    """
    return plane_fit_cs(heights, meta, geom, x, y, wp.cos(yaw), wp.sin(yaw), fallback)


@wp.func
def plane_fit_cs(heights: wp.array2d(dtype=wp.float32), meta: MapMeta, geom: VehicleGeom, x: float, y: float, cy: float,
                 sy: float, fallback: float) -> vec5:
    """:func:`plane_fit` from the heading's cosine ``cy`` and sine ``sy`` (for a caller that has them already)."""
    p0 = wheel_point(geom, x, y, cy, sy, 0)
    p1 = wheel_point(geom, x, y, cy, sy, 1)
    p2 = wheel_point(geom, x, y, cy, sy, 2)
    p3 = wheel_point(geom, x, y, cy, sy, 3)
    fl = height_bilinear(heights, meta, p0[0], p0[1], fallback)
    fr = height_bilinear(heights, meta, p1[0], p1[1], fallback)
    rl = height_bilinear(heights, meta, p2[0], p2[1], fallback)
    rr = height_bilinear(heights, meta, p3[0], p3[1], fallback)
    return fit_contacts(geom, fl, fr, rl, rr)


@wp.func
def plane_fit_shared(heights: wp.array2d(dtype=wp.float32), meta: MapMeta, geom: VehicleGeom, x: float, y: float, yaw: float,
                     fallback: float, contacts: Any, o: int, sub: int, lanes: int) -> vec5:
    """:func:`plane_fit` by the ``lanes`` threads of one sample in a block, the four contact
    lookups shared out: thread ``sub`` < 4 looks up contact ``sub`` and hands it round through the
    shared tile ``contacts`` (vec2 entries ``o`` .. ``o + 3``, one barrier), so a warp runs the
    lookup code once for all four contacts instead of four times; every thread then fits the same
    plane from the same floats as :func:`plane_fit`. Call it with every thread of the block (the
    barrier); a sample of fewer than 4 threads fits alone. The next write to ``contacts`` must
    follow another barrier of the block (the readers of this one are done by then)."""
    if lanes < 4:
        return plane_fit(heights, meta, geom, x, y, yaw, fallback)
    w = wp.min(sub, 3)
    wp.tile_scatter_masked(contacts, o + w, own_contact(heights, meta, geom, x, y, yaw, fallback, w), sub < 4)
    return fit_contacts(geom, wp.tile_extract(contacts, o), wp.tile_extract(contacts, o + 1), wp.tile_extract(contacts, o + 2),
                        wp.tile_extract(contacts, o + 3))


@wp.func
def own_contact(heights: wp.array2d(dtype=wp.float32), meta: MapMeta, geom: VehicleGeom, x: float, y: float, yaw: float,
                fallback: float, w: int) -> wp.vec2:
    """Contact ``w``'s lookup (height, known weight) of a vehicle at (x, y, yaw), with the point
    computed as :func:`plane_fit` computes it (all four with constant wheels, then contact ``w``'s:
    the same contractions on CUDA), for the fits that share the lookups out over threads."""
    cy = wp.cos(yaw)
    sy = wp.sin(yaw)
    p = wp.where(w < 2, wp.where(w == 0, wheel_point(geom, x, y, cy, sy, 0), wheel_point(geom, x, y, cy, sy, 1)),
                 wp.where(w == 2, wheel_point(geom, x, y, cy, sy, 2), wheel_point(geom, x, y, cy, sy, 3)))
    return height_bilinear(heights, meta, p[0], p[1], fallback)


@wp.func
def plane_fit_lanes(heights: wp.array2d(dtype=wp.float32), meta: MapMeta, geom: VehicleGeom, x: float, y: float, yaw: float,
                    fallback: float, first: int, sub: int, lanes: int) -> vec5:
    """:func:`plane_fit` by the ``lanes`` threads of one sample in a warp (warp lanes ``first`` ..
    ``first + lanes - 1``, this one ``sub``), the four contact lookups shared out as in
    :func:`plane_fit_shared` but handed round by register shuffles
    (:func:`~ado_warp.kernels.layout.warp_broadcast`) instead of a shared tile and a block barrier:
    every thread fits the same plane from the same floats as :func:`plane_fit`. Call it with every
    thread of the warp; a sample of fewer than 4 threads fits alone."""
    if lanes < 4:
        return plane_fit(heights, meta, geom, x, y, yaw, fallback)
    c = own_contact(heights, meta, geom, x, y, yaw, fallback, sub % 4)
    fl = wp.vec2(warp_broadcast(c[0], first), warp_broadcast(c[1], first))
    fr = wp.vec2(warp_broadcast(c[0], first + 1), warp_broadcast(c[1], first + 1))
    rl = wp.vec2(warp_broadcast(c[0], first + 2), warp_broadcast(c[1], first + 2))
    rr = wp.vec2(warp_broadcast(c[0], first + 3), warp_broadcast(c[1], first + 3))
    return fit_contacts(geom, fl, fr, rl, rr)


@wp.kernel
def sample_heights_kernel(
    # In:
    heights: wp.array2d(dtype=wp.float32),
    meta: wp.array(dtype=MapMeta),
    points: wp.array(dtype=wp.vec2),
    fallback: float,
    # Out:
    height_out: wp.array(dtype=wp.vec2),
):
    """Bilinear lookup at many points: height_out[i] = (height [m], known weight)."""
    i = wp.tid()
    p = points[i]
    height_out[i] = height_bilinear(heights, meta[0], p[0], p[1], fallback)


@wp.kernel
def plane_fit_kernel(
    # Params:
    geom: VehicleGeom,
    # In:
    heights: wp.array2d(dtype=wp.float32),
    meta: wp.array(dtype=MapMeta),
    poses: wp.array(dtype=wp.vec3),
    fallback: float,
    # Out:
    fit_out: wp.array(dtype=vec5),
):
    """Plane fit at many (x [m], y [m], yaw [rad]) poses; see :func:`plane_fit`."""
    i = wp.tid()
    p = poses[i]
    fit_out[i] = plane_fit(heights, meta[0], geom, p[0], p[1], p[2], fallback)


@wp.func
def cell_index(meta: MapMeta, x: float, y: float) -> wp.vec2i:
    """Cell (ix, iy) whose centre is nearest world (x [m], y [m]); (-1, -1) when it lies outside the grid."""
    ix = int(wp.floor((x - meta.origin[0]) / meta.resolution + 0.5))
    iy = int(wp.floor((y - meta.origin[1]) / meta.resolution + 0.5))
    if ix < 0 or iy < 0 or ix >= meta.nx or iy >= meta.ny:
        return wp.vec2i(-1, -1)
    return wp.vec2i(ix, iy)


Z_FIXED = wp.constant(1.0e-6)
"""Unit of the per-cell height sums of :func:`accumulate_points_kernel` [m] (fixed point)."""


@wp.kernel
def accumulate_points_kernel(
    # In:
    points: wp.array(dtype=wp.vec3),
    meta: wp.array(dtype=MapMeta),
    # Out:
    sum_out: wp.array2d(dtype=wp.int64),
    count_out: wp.array2d(dtype=wp.int32),
):
    """Bin world points into cells: sums of z in :data:`Z_FIXED` units and counts.

    Cells outside the window are dropped. The sums are integers, so the order in which the threads'
    atomic adds land (which varies from run to run on CUDA) cannot change them: the map, and with it
    the closed loop, is reproducible.
    """
    i = wp.tid()
    p = points[i]
    if not (wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])):
        return
    c = cell_index(meta[0], p[0], p[1])
    if c[0] < 0:
        return
    wp.atomic_add(sum_out, c[1], c[0], wp.int64(wp.round(p[2] / Z_FIXED)))
    wp.atomic_add(count_out, c[1], c[0], 1)


@wp.kernel
def fuse_cells_kernel(
    # Params:
    measurement_var: float,
    # In:
    sums: wp.array2d(dtype=wp.int64),
    counts: wp.array2d(dtype=wp.int32),
    # Out:
    estimate_out: wp.array2d(dtype=wp.float32),
    variance_out: wp.array2d(dtype=wp.float32),
):
    """Fuse the binned measurement of each cell into the map (scalar Kalman update).

    A cell with n returns of mean z gets a measurement of variance measurement_var / n; an unknown
    cell takes it as is, a known one blends by the ratio of variances.
    """
    iy, ix = wp.tid()
    n = counts[iy, ix]
    if n == 0:
        return
    z = float(wp.float64(sums[iy, ix]) * wp.float64(Z_FIXED) / wp.float64(n))
    r = measurement_var / float(n)
    h = estimate_out[iy, ix]
    v = variance_out[iy, ix]
    if wp.isfinite(h) and wp.isfinite(v):
        k = v / (v + r)
        estimate_out[iy, ix] = h + k * (z - h)
        variance_out[iy, ix] = (1.0 - k) * v
    else:
        estimate_out[iy, ix] = z
        variance_out[iy, ix] = r


@wp.kernel
def process_noise_kernel(
    # Params:
    added_var: float,
    # Out:
    variance_out: wp.array2d(dtype=wp.float32),
):
    """Kalman prediction of a random-walk terrain: every known cell's variance grows by ``added_var`` [m^2]."""
    iy, ix = wp.tid()
    v = variance_out[iy, ix]
    if wp.isfinite(v):
        variance_out[iy, ix] = v + added_var


@wp.kernel
def publish_kernel(
    # Params:
    max_variance: float,
    # In:
    estimate: wp.array2d(dtype=wp.float32),
    variance: wp.array2d(dtype=wp.float32),
    # Out:
    heights_out: wp.array2d(dtype=wp.float32),
):
    """The elevation the planner reads: the estimate where its variance is at most ``max_variance``, else NaN (unknown)."""
    iy, ix = wp.tid()
    h = estimate[iy, ix]
    v = variance[iy, ix]
    if wp.isfinite(h) and v <= max_variance:
        heights_out[iy, ix] = h
    else:
        heights_out[iy, ix] = wp.nan


@wp.func
def footprint_height(geom: VehicleGeom, width: float, m: MapMeta, pose: wp.array(dtype=wp.float32), ix: int, iy: int) -> float:
    """Height [m] of the wheel-contact plane implied by the pose (x, y, z, roll, pitch, yaw in the
    state layout: origin minus ride_height along the body normal) at cell (ix, iy), NaN outside
    the vehicle footprint (length x ``width``)."""
    cx = m.origin[0] + float(ix) * m.resolution - pose[0]
    cy = m.origin[1] + float(iy) * m.resolution - pose[1]
    yaw = pose[5]
    fwd = wp.cos(yaw) * cx + wp.sin(yaw) * cy
    left = -wp.sin(yaw) * cx + wp.cos(yaw) * cy
    if wp.abs(fwd) > 0.5 * geom.length or wp.abs(left) > 0.5 * width:
        return wp.nan
    roll = pose[3]
    pitch = pose[4]
    # plane slopes along heading / left from pitch = -atan(a), roll = atan(b cos(pitch))
    a = -wp.tan(pitch)
    b = wp.tan(roll) / wp.cos(pitch)
    c = pose[2] - geom.ride_height * wp.sqrt(1.0 + a * a + b * b)
    return c + a * fwd + b * left


@wp.kernel
def footprint_mismatch_kernel(
    # Params:
    geom: VehicleGeom,
    width: float,
    # In:
    meta: wp.array(dtype=MapMeta),
    pose: wp.array(dtype=wp.float32),
    estimate: wp.array2d(dtype=wp.float32),
    # Out:
    mismatch_out: wp.array(dtype=wp.float32),
):
    """The largest |known height - the pose's plane| over the *known* cells under the footprint
    (``mismatch_out[0]``) and their count (``mismatch_out[1]``), both zeroed before the launch."""
    iy, ix = wp.tid()
    h = estimate[iy, ix]
    if not wp.isfinite(h):
        return
    p = footprint_height(geom, width, meta[0], pose, ix, iy)
    if wp.isfinite(p):
        wp.atomic_max(mismatch_out, 0, wp.abs(h - p))
        wp.atomic_add(mismatch_out, 1, 1.0)
    elif not wp.isnan(p):
        wp.atomic_max(mismatch_out, 0, float(wp.inf))  # a non-finite pose inside the footprint
        wp.atomic_add(mismatch_out, 1, 1.0)


@wp.func
def footprint_accepted(pose: wp.array(dtype=wp.float32), mismatch: wp.array(dtype=wp.float32), z_ref: float,
                       tolerance: float, min_up: float) -> bool:
    """Whether :func:`footprint_kernel` lays the footprint of ``pose``: the vehicle is on its wheels
    (its up axis at least ``min_up`` = cos(largest tilt) upright: cos(roll) cos(pitch)), its plane
    is within ``tolerance`` [m] of every known cell under it (``mismatch``, from
    :func:`footprint_mismatch_kernel`) and, where no known cell lies under it, its height is within
    ``tolerance`` of the last pose laid (``z_ref``; NaN: none yet), which a vehicle cannot leave
    by that much in one map update."""
    up = wp.cos(pose[3]) * wp.cos(pose[4])
    if not (up >= min_up and mismatch[0] <= tolerance):
        return False
    if mismatch[1] > 0.0 or wp.isnan(z_ref):
        return True
    return wp.abs(pose[2] - z_ref) <= tolerance


@wp.kernel
def footprint_kernel(
    # Params:
    geom: VehicleGeom,
    width: float,
    variance: float,
    tolerance: float,
    min_up: float,
    # In:
    meta: wp.array(dtype=MapMeta),
    pose: wp.array(dtype=wp.float32),
    mismatch: wp.array(dtype=wp.float32),
    z_ref: wp.array(dtype=wp.float32),
    # Out:
    estimate_out: wp.array2d(dtype=wp.float32),
    variance_out: wp.array2d(dtype=wp.float32),
):
    """Fill *unknown* cells under the vehicle footprint from its own pose (proprioceptive update):
    the wheel-contact plane of :func:`footprint_height`, only where :func:`footprint_accepted`
    holds: the map's measurements and the vehicle's own continuity win over a pose that disagrees
    with them (a state estimate of z = 1e6 m must not lay ground a kilometre up, nor a roll of
    1000 rad a slope). :func:`footprint_reference_kernel` then moves ``z_ref``."""
    iy, ix = wp.tid()
    if wp.isfinite(estimate_out[iy, ix]) or not footprint_accepted(pose, mismatch, z_ref[0], tolerance, min_up):
        return
    p = footprint_height(geom, width, meta[0], pose, ix, iy)
    if wp.isfinite(p):
        estimate_out[iy, ix] = p
        variance_out[iy, ix] = variance


@wp.kernel
def footprint_reference_kernel(
    # Params:
    tolerance: float,
    min_up: float,
    # In:
    pose: wp.array(dtype=wp.float32),
    mismatch: wp.array(dtype=wp.float32),
    # In/out:
    z_ref: wp.array(dtype=wp.float32),
):
    """``z_ref[0]`` = the pose's height where :func:`footprint_accepted` held (one thread, after
    :func:`footprint_kernel`, which read the old value)."""
    if footprint_accepted(pose, mismatch, z_ref[0], tolerance, min_up):
        z_ref[0] = pose[2]


@wp.kernel
def shift_grid_kernel(
    # Params:
    di: int,
    dj: int,
    fill: float,
    # In:
    src: wp.array2d(dtype=wp.float32),
    # Out:
    dst_out: wp.array2d(dtype=wp.float32),
):
    """dst[iy, ix] = src[iy + di, ix + dj], ``fill`` where that falls outside the grid."""
    iy, ix = wp.tid()
    sy = iy + di
    sx = ix + dj
    if sy < 0 or sx < 0 or sy >= src.shape[0] or sx >= src.shape[1]:
        dst_out[iy, ix] = fill
    else:
        dst_out[iy, ix] = src[sy, sx]


@wp.kernel
def count_known_kernel(
    # In:
    heights: wp.array2d(dtype=wp.float32),
    # Out:
    count_out: wp.array(dtype=wp.int32),
):
    """count_out[0] += number of finite cells."""
    iy, ix = wp.tid()
    if wp.isfinite(heights[iy, ix]):
        wp.atomic_add(count_out, 0, 1)
