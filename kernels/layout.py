"""State/control indices of :mod:`ado_warp.state` as Warp compile-time constants."""

from typing import Any

import warp as wp

from ado_warp import state as _s

X = wp.constant(_s.X)
Y = wp.constant(_s.Y)
Z = wp.constant(_s.Z)
ROLL = wp.constant(_s.ROLL)
PITCH = wp.constant(_s.PITCH)
YAW = wp.constant(_s.YAW)
VX = wp.constant(_s.VX)
VY = wp.constant(_s.VY)
WZ = wp.constant(_s.WZ)
NX = wp.constant(_s.NX)

SPEED = wp.constant(_s.SPEED)
STEER = wp.constant(_s.STEER)
NU = wp.constant(_s.NU)


@wp.func
def start_row(x0: wp.array2d(dtype=wp.float32), k: int) -> int:
    """Row of the start states ``x0`` (1 or K, NX) that sample k starts from: k, or 0 when shared."""
    return wp.min(k, x0.shape[0] - 1)


@wp.func
def step_run(horizon: int, lane: int, nb: int) -> wp.vec2i:
    """The steps [first, end) of thread ``lane`` when a block of ``nb`` threads shares a horizon:
    runs of ceil(horizon / nb) consecutive steps, in thread order; the threads left over get the
    empty run [horizon, horizon), so neither bound ever passes the horizon."""
    chunk = (horizon + nb - 1) // nb
    first = wp.min(lane * chunk, horizon)
    return wp.vec2i(first, wp.min(first + chunk, horizon))


@wp.func
def block_barrier(sync: Any):
    """A barrier of the whole block (every thread must call it, the same number of times): a masked
    write to the one-element shared tile ``sync`` (``wp.tile_zeros(shape=1, ..., storage="shared")``)
    that writes nothing. Global-memory writes before it are visible to the block's threads after it."""
    wp.tile_scatter_masked(sync, 0, sync[0], False)


# Reading arrays where an index is known to lie in the array (none negative) and the array is under
# 2 GiB: the byte offset in 32-bit arithmetic. Warp's own indexing wraps negative indices and
# multiplies by the strides in 64 bits: about a dozen instructions an access against four in the
# sm_90 code, which counts where an access is not in a loop the compiler strength-reduces (a
# kernel's one-step-a-thread reads, the map lookups, a chain of dependent searches).


@wp.func_native("""
return *reinterpret_cast<const wp::vec3*>(reinterpret_cast<const char*>(a.data) + i * a.strides[0]);
""")
def vec3_at(a: wp.array(dtype=wp.vec3), i: int) -> wp.vec3:
    """``a[i]`` (see above)."""
    ...


@wp.func_native("""
return *reinterpret_cast<const float*>(reinterpret_cast<const char*>(a.data) + (i * a.strides[0] + j * a.strides[1]));
""")
def at2(a: wp.array2d(dtype=wp.float32), i: int, j: int) -> float:
    """``a[i, j]`` (see above)."""
    ...


@wp.func_native("""
return *reinterpret_cast<const float*>(reinterpret_cast<const char*>(a.data) + (i * a.strides[0] + j * a.strides[1] + k * a.strides[2]));
""")
def at3(a: wp.array3d(dtype=wp.float32), i: int, j: int, k: int) -> float:
    """``a[i, j, k]`` (see above)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return true;
#else
    return false;
#endif
""")
def on_cuda() -> bool:
    """Whether the calling kernel runs on a CUDA device (compile-time in the generated code)."""
    ...


# A CPU block of several threads (``wp.config.enable_cpu_blocks``) runs them as fibers on one OS
# thread, switching at the block barrier: the register shuffles below become a write to a static
# buffer of the block, a barrier, the read and a second barrier (so the buffer's next writer waits
# for every reader). A one-thread CPU block is its own warp.
_CPU_EXCHANGE = """
    if (WP_TILE_BLOCK_DIM == 1)
        return value;
    static float exchange[WP_TILE_BLOCK_DIM];
    const int me = WP_TILE_THREAD_IDX;
    exchange[me] = value;
    WP_TILE_SYNC();
    const float got = exchange[{src}];
    WP_TILE_SYNC();
    return got;
"""


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __shfl_sync(0xffffffffu, value, src);
#else
""" + _CPU_EXCHANGE.format(src="(me & ~31) + src") + """
#endif
""")
def warp_broadcast(value: float, src: int) -> float:
    """Warp lane ``src``'s ``value`` (0 <= src < 32) to the calling thread: a register shuffle
    (``__shfl_sync``). Call it with every thread of the warp (all 32: launch whole warps, a block of a
    multiple of 32 threads; the CPU's exchange would read past its buffer otherwise); on a CPU block of several threads an exchange through memory with two
    barriers (every thread of the block must call it), on a one-thread CPU block the caller's own
    ``value``."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __shfl_xor_sync(0xffffffffu, value, mask);
#else
""" + _CPU_EXCHANGE.format(src="me ^ mask") + """
#endif
""")
def warp_xor(value: float, mask: int) -> float:
    """The ``value`` of warp lane ``lane ^ mask`` (0 < mask < 32): a butterfly shuffle
    (``__shfl_xor_sync``), called like :func:`warp_broadcast`."""
    ...
