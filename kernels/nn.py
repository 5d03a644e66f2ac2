"""Neural-network layers as hand-written Warp kernels, batched over K rows (samples).

Layout: every activation is a row-major 2D float32 array of shape (K, F), one row per sample.
Convolution activations use torch's ``flatten`` order, ``f = (c * H + y) * W + x`` for channel c,
row y, column x, so a conv output feeds a dense layer (or the next conv) without a copy, and
weights exported from ``torch.nn.Linear`` / ``torch.nn.Conv2d`` are used as they are:
dense weights (n_out, n_in), conv weights (c_out, c_in, k, k), biases (n_out,) / (c_out,).

Two paths compute the same thing:

* **scalar** (CPU and CUDA): one thread per output element, ``dim = (K, n_out)`` for a dense layer
  and ``(K, c_out * h_out * w_out)`` for a convolution. On a GPU this spreads even K = 1000 rows
  over 64k+ threads, so small batches still fill the device.
* **tile** (written for CUDA, also runs on CPU): one thread block per ``rows`` batch rows. A dense
  layer loads the (rows, n_in) input tile and the (n_out, n_in) weight tile cooperatively
  (``wp.tile_load``), multiplies with ``wp.tile_matmul`` (see :data:`MATHDX_GEMM`), adds the broadcast
  bias, applies the activation with ``wp.tile_map`` and stores with ``wp.tile_store``. A
  convolution is an implicit GEMM: each thread gathers the receptive field of one (row, output
  pixel) into registers (im2col, zero padding), ``wp.tile`` assembles the (c_in k k, block) tile
  and one ``wp.tile_matmul`` with the (c_out, c_in k k) weights gives all output channels.
  Out-of-range rows of the last block load as zero and are not stored.

Layer sizes are compile-time constants: each factory below builds (and caches) one kernel per
size/activation in its own Warp module (``module="unique"``), with ``wp.static`` for the sizes and
the activation, so there are no per-size copies of the code and each variant compiles once.

The ``*_vec`` factories give the same dense layer as a ``@wp.func`` on a per-thread vector, for
models that fuse a small MLP into a larger per-sample kernel. The ``*_shared`` factories give a
layer as a ``@wp.func`` that a block of threads working on one sample calls together: its outputs
are shared out over the threads and written to a shared-memory tile.
"""

import functools
from typing import Any

import warp as wp

from ado_warp.kernels.layout import warp_broadcast, warp_xor

wp.set_module_options({"enable_backward": False})

ACTIVATIONS = ("none", "tanh", "elu", "relu")
"""Activation names accepted by the factories (ELU with alpha = 1)."""

TILE_ROWS = 32
"""Batch rows per block of the dense tile kernel."""
TILE_BLOCK = 64
"""Threads per block of the tile kernels (a multiple of the 32-lane warp)."""

MATHDX_GEMM = False
"""Whether ``tile_matmul`` uses cuBLASDx (libmathdx) on CUDA; read when a tile kernel is first built.

Off by default: its LTO compile took 130-160 s per kernel on an H200 for these small GEMMs
(against about 2 s for a scalar kernel), which a test run or a first planner start cannot afford.
Warp's own tile GEMM is used instead. Set it to True before the first model is built to trade
that one-off compile (cached on disk afterwards) for the faster GEMM."""

_KERNEL_OPTS = {"enable_backward": False}


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __ldg(reinterpret_cast<const float*>(ptr) + i);
#else
    return reinterpret_cast<const float*>(ptr)[i];
#endif
""")
def load_f32(ptr: wp.uint64, i: int) -> float:
    """Element ``i`` of the contiguous float32 buffer at address ``ptr`` (:func:`flat_weights`): a
    read-only load (``__ldg`` on CUDA) whose address is the pointer plus ``4 i``, so an index with a
    compile-time part folds into the load's offset (an array's index adds its run-time strides,
    two 64-bit additions a load). The block-shared layers read their weights this way."""
    ...


SHARED_CHUNK = 16
"""Inputs summed per unrolled run of :func:`dense_shared`'s dot product (Warp unrolls a
constant-range loop of at most 16 iterations): the weights' offsets within a run are constants."""


def flat_weights(a: wp.array, name: str = "weights", align: int = 4) -> int:
    """The address of a contiguous float32 array for the block-shared and warp-lane layers
    (``a.ptr``; the array must outlive every launch, and a captured graph, that uses it), a
    multiple of ``align`` bytes (16 for :func:`load_f32x4`'s loads; an allocation is, a view at
    an offset may not be).

    Raises:
        ValueError: another dtype, a non-contiguous array (a view with strides) or a misaligned one.
    """
    if a.dtype != wp.float32 or not a.is_contiguous:
        raise ValueError(f"{name}: a contiguous float32 array is needed, got dtype {wp.types.type_repr(a.dtype)}"
                         f"{'' if a.is_contiguous else ', not contiguous'} shape {a.shape}")
    if int(a.ptr) % align:
        raise ValueError(f"{name}: its address {int(a.ptr):#x} is not a multiple of {align} bytes (a view at an offset?); "
                         f"pass a fresh array")
    return int(a.ptr)


def tile_module_options() -> dict:
    """Module options of every kernel that calls ``tile_matmul`` (pass as ``module_options``)."""
    return {"enable_mathdx_gemm": MATHDX_GEMM}


@wp.func
def _identity(x: float) -> float:
    return x


@wp.func
def _tanh(x: float) -> float:
    return wp.tanh(x)


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return 1.0f - __fdividef(2.0f, 1.0f + __expf(2.0f * x));
#else
    return 1.0f - 2.0f / (1.0f + expf(2.0f * x));
#endif
""")
def tanh_fast(x: float) -> float:
    """tanh(x) as 1 - 2 / (1 + exp(2 x)), on CUDA with the hardware exponential and reciprocal
    (``__expf``, ``__fdividef``): five instructions and no branch, against ``tanhf``'s two
    branches and some twenty instructions. Its error is absolute (the subtraction from 1; 0 for
    |x| below about 3e-8, -0 gives +0): its largest measured, against float64 over +-60 on a grid
    of 6e-4 on each device (``test_tanh_fast_is_within_3e7_of_float64``), is under 3e-7 (1.8e-7
    on the CPU over every float32 in 2^-12 <= |x| < 4); the documented worst cases of ``__expf``
    and ``__fdividef`` add up to about 3e-7 near x = -1 on CUDA. So a layer's next sums move by
    about that times their weights. Exactly +-1 from |x| ~ 9, NaN for NaN."""
    ...


@wp.func
def _elu(x: float) -> float:
    return wp.where(x > 0.0, x, wp.exp(x) - 1.0)


@wp.func
def _relu(x: float) -> float:
    return wp.max(x, 0.0)


_ACT_FUNCS = {"none": _identity, "tanh": _tanh, "elu": _elu, "relu": _relu}


def activation(name: str, fast: bool = False):
    """The ``@wp.func`` (float -> float) of an activation name in :data:`ACTIVATIONS`; with ``fast``,
    tanh is :func:`tanh_fast`."""
    if fast and name == "tanh":
        return tanh_fast
    try:
        return _ACT_FUNCS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; known: {list(ACTIVATIONS)}") from None


def conv_out_size(size: int, kernel: int, stride: int, padding: int) -> int:
    """Output side of a convolution: ``(size + 2 padding - kernel) // stride + 1`` (torch's rule)."""
    out = (size + 2 * padding - kernel) // stride + 1
    if out < 1:
        raise ValueError(f"convolution of a side of {size} with kernel {kernel}, stride {stride}, padding {padding} is empty")
    return out


def _check_sizes(**sizes: int) -> None:
    for name, v in sizes.items():
        if int(v) != v or v < 1:
            raise ValueError(f"{name} = {v}: layer sizes must be positive integers")


# --------------------------------------------------------------------------- dense


@functools.cache
def dense_kernel(n_in: int, n_out: int, act: str):
    """Scalar dense layer ``y = act(x W^T + b)``; launch with ``dim = (K, n_out)``.

    Args:
        n_in: input features.
        n_out: output features.
        act: activation name (see :data:`ACTIVATIONS`).

    Returns:
        A kernel ``(x (K, n_in), w (n_out, n_in), b (n_out,), y_out (K, n_out))``.
    """
    _check_sizes(n_in=n_in, n_out=n_out)
    fn = activation(act)

    @wp.kernel(module="unique", **_KERNEL_OPTS)
    def dense(
        # In:
        x: wp.array2d(dtype=wp.float32),
        w: wp.array2d(dtype=wp.float32),
        b: wp.array1d(dtype=wp.float32),
        # Out:
        y_out: wp.array2d(dtype=wp.float32),
    ):
        k, j = wp.tid()
        acc = b[j]
        for i in range(wp.static(n_in)):
            acc += w[j, i] * x[k, i]
        y_out[k, j] = wp.static(fn)(acc)

    return dense


@functools.cache
def dense_tile_kernel(n_in: int, n_out: int, act: str, rows: int = TILE_ROWS):
    """Tile dense layer ``y = act(x W^T + b)``; launch with ``wp.launch_tiled(dim=ceil(K / rows))``.

    Args:
        n_in: input features.
        n_out: output features.
        act: activation name (see :data:`ACTIVATIONS`).
        rows: batch rows per block.

    Returns:
        A kernel ``(x (K, n_in), w (n_out, n_in), b (n_out,), y_out (K, n_out))``.
    """
    _check_sizes(n_in=n_in, n_out=n_out, rows=rows)
    fn = activation(act)

    @wp.kernel(module="unique", module_options=tile_module_options(), **_KERNEL_OPTS)
    def dense_tile(
        # In:
        x: wp.array2d(dtype=wp.float32),
        w: wp.array2d(dtype=wp.float32),
        b: wp.array1d(dtype=wp.float32),
        # Out:
        y_out: wp.array2d(dtype=wp.float32),
    ):
        blk = wp.tid()
        xt = wp.tile_load(x, shape=(wp.static(rows), wp.static(n_in)), offset=(blk * wp.static(rows), 0))
        wt = wp.tile_load(w, shape=(wp.static(n_out), wp.static(n_in)), storage="shared")
        bt = wp.tile_load(b, shape=wp.static(n_out))
        bias = wp.tile_broadcast(wp.tile_reshape(bt, shape=(1, wp.static(n_out))), shape=(wp.static(rows), wp.static(n_out)))
        z = wp.tile_matmul(xt, wp.tile_transpose(wt)) + bias
        wp.tile_store(y_out, wp.tile_map(wp.static(fn), z), offset=(blk * wp.static(rows), 0))

    return dense_tile


def dense(x: wp.array, w: wp.array, b: wp.array, y: wp.array, *, act: str, tile: bool = False, device=None) -> None:
    """Launch a dense layer ``y = act(x W^T + b)`` over all K rows (no allocation, no sync).

    Args:
        x: inputs, shape (K, n_in), float32 (may be a column slice of a wider array).
        w: weights, shape (n_out, n_in), float32 (``torch.nn.Linear.weight``).
        b: bias, shape (n_out,), float32.
        y: outputs, shape (K, n_out), float32 (may be a column slice of a wider array).
        act: activation name.
        tile: use the tile path (cooperative ``tile_matmul``) instead of the scalar path.
        device: Warp device (default: the device of ``x``).
    """
    n_out, n_in = w.shape
    k = x.shape[0]
    if tuple(x.shape) != (k, n_in) or tuple(y.shape) != (k, n_out) or tuple(b.shape) != (n_out,):
        raise ValueError(f"dense {n_in} -> {n_out}: got x {tuple(x.shape)}, b {tuple(b.shape)}, y {tuple(y.shape)}")
    device = x.device if device is None else device
    if tile:
        kern = dense_tile_kernel(n_in, n_out, act)
        grid = (k + TILE_ROWS - 1) // TILE_ROWS
        wp.launch_tiled(kern, dim=[grid], inputs=[x, w, b], outputs=[y], block_dim=TILE_BLOCK, device=device)
    else:
        wp.launch(dense_kernel(n_in, n_out, act), dim=(k, n_out), inputs=[x, w, b], outputs=[y], device=device)


@functools.cache
def dense_vec(n_in: int, n_out: int, act: str):
    """Per-thread dense layer as a ``@wp.func``: ``(x: vector(n_in), w, b) -> vector(n_out)``.

    Args:
        n_in: input features.
        n_out: output features.
        act: activation name.

    Returns:
        ``(func, vec_in_type, vec_out_type)``; ``func(x, w (n_out, n_in), b (n_out,))`` returns
        ``act(W x + b)``.
    """
    _check_sizes(n_in=n_in, n_out=n_out)
    fn = activation(act)
    vin = wp.types.vector(length=n_in, dtype=wp.float32)
    vout = wp.types.vector(length=n_out, dtype=wp.float32)

    @wp.func(name=f"dense_vec_{n_in}_{n_out}_{act}", module="unique")
    def layer(x: vin, w: wp.array2d(dtype=wp.float32), b: wp.array1d(dtype=wp.float32)):
        y = vout()
        for j in range(wp.static(n_out)):
            acc = b[j]
            for i in range(wp.static(n_in)):
                acc += w[j, i] * x[i]
            y[j] = wp.static(fn)(acc)
        return y

    return layer, vin, vout


@functools.cache
def dense_shared(n_in: int, n_out: int, act: str):
    """Dense layer of one sample shared out over some threads of a block, as a ``@wp.func``:
    ``func(x, x0, w_t, b, y, y0, sub, lanes)`` writes ``y[y0 + o] = act(b[o]
    + sum_n w_t[n, o] x[x0 + n])`` for o < n_out, one output per thread per round, summed in the
    order of :func:`dense_vec`.

    ``x`` is a shared-memory tile (read by ``wp.tile_extract``: ``x[i]`` on a tile wraps a negative
    run-time index, three instructions a read); ``y``
    a shared tile (written with ``wp.tile_scatter_masked``, whose barrier makes it visible to every
    thread when the call returns). ``x0``, ``y0`` are the sample's offsets in them (a block may
    hold several samples, each in its own slice of the tiles). ``w_t`` and ``b`` are the
    addresses (:func:`flat_weights`) of the weight transposed, (n_in, n_out) contiguous, so that threads
    computing neighbouring outputs read neighbouring addresses, and of the bias (n_out,); the sum runs in unrolled runs of
    :data:`SHARED_CHUNK` inputs, whose weight offsets are constants (:func:`load_f32`).
    ``sub`` is the thread's index among the ``lanes`` threads of its sample; every thread of the
    block must call it with the same ``lanes`` (one barrier per round). A thread past the last
    output of a round skips the sum (the round's masked write still needs it at the barrier).
    """
    _check_sizes(n_in=n_in, n_out=n_out)
    runs, tail = divmod(n_in, SHARED_CHUNK)

    @wp.func(name=f"dense_shared_out_{n_in}_{n_out}", module="unique")
    def output(x: Any, x0: int, w_t: wp.uint64, b: wp.uint64, o: int) -> float:
        acc = load_f32(b, o)
        for r in range(wp.static(runs)):
            for j in range(wp.static(SHARED_CHUNK)):
                n = r * wp.static(SHARED_CHUNK) + j
                acc += load_f32(w_t, n * wp.static(n_out) + o) * wp.tile_extract(x, x0 + n)
        for j in range(wp.static(tail)):
            n = wp.static(runs * SHARED_CHUNK) + j
            acc += load_f32(w_t, n * wp.static(n_out) + o) * wp.tile_extract(x, x0 + n)
        return acc

    return _shared_rounds(f"dense_shared_{n_in}_{n_out}_{act}", n_out, act, output)


def _shared_rounds(name: str, n_out: int, act: str, output):
    """The ``@wp.func`` ``(x, x0, w, b, y, y0, sub, lanes)`` of the block-shared layers: output o
    of the sample is ``act(output(x, x0, w, b, o))``, one per thread per round of ``lanes``
    outputs, written into ``y`` from ``y0`` with ``wp.tile_scatter_masked`` (one barrier per round,
    so every thread of the block calls it with the same ``lanes``); a thread past the round's last
    output skips ``output`` and only joins the barrier (see :func:`dense_shared`)."""
    fn = activation(act)

    @wp.func(name=name, module="unique")
    def layer(x: Any, x0: int, w: Any, b: Any, y: Any, y0: int, sub: int, lanes: int):
        for r in range((wp.static(n_out) + lanes - 1) // lanes):
            i = r * lanes + sub
            o = wp.min(i, wp.static(n_out) - 1)
            acc = float(0.0)
            if i < wp.static(n_out):
                acc = wp.static(output)(x, x0, w, b, o)
            wp.tile_scatter_masked(y, y0 + o, wp.static(fn)(acc), i < wp.static(n_out))

    return layer


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    wp::vec_t<4, float> v;
    asm volatile("ld.global.nc.v4.f32 {%0, %1, %2, %3}, [%4];"
                 : "=f"(v.c[0]), "=f"(v.c[1]), "=f"(v.c[2]), "=f"(v.c[3]) : "l"(reinterpret_cast<const float*>(ptr) + i));
    return v;
#else
    const float* p = reinterpret_cast<const float*>(ptr) + i;
    return wp::vec_t<4, float>(p[0], p[1], p[2], p[3]);
#endif
""")
def load_f32x4(ptr: wp.uint64, i: int) -> wp.vec4:
    """Elements ``i`` .. ``i + 3`` of the float32 buffer at ``ptr`` (:func:`flat_weights`; ``i`` a
    multiple of 4): one 16-byte read-only load on CUDA. A volatile load, so the compiler keeps it
    where it is written: the weights of a rollout's layers are the same at every step, and hoisted
    out of the step loop they would fill the registers (and spill)."""
    ...


LANE_RUN = 4
"""Consecutive outputs a thread owns in each run of the warp-lane layers (:func:`dense_lanes`): one
16-byte load of a transposed weight row (:func:`load_f32x4`) gives a thread a run's weights."""


def lane_layout(n: int, lanes: int, name: str = "n") -> int:
    """How many of ``n`` values each of a sample's ``lanes`` threads holds in the warp-lane layers
    (:func:`dense_lanes`): value ``j`` of the thread ``sub`` is value ``(j // 4) 4 lanes + 4 sub +
    j % 4`` of the sample (runs of :data:`LANE_RUN`, the threads side by side, so a warp's 16-byte
    weight loads are contiguous). Raises ValueError unless ``lanes`` divides 32 and ``4 lanes``
    divides ``n``."""
    if lanes < 1 or 32 % lanes:
        raise ValueError(f"lanes = {lanes}: a sample's threads must divide a 32-thread warp (1, 2, 4, 8, 16 or 32)")
    if n % (LANE_RUN * lanes):
        raise ValueError(f"{name} = {n} is not a multiple of {LANE_RUN} x lanes = {LANE_RUN * lanes}: "
                         f"each of the {lanes} threads of a sample holds whole runs of {LANE_RUN} values")
    return n // lanes


def _lane_value(j: int, lanes: int) -> tuple[int, int]:
    """(owner thread, its local index) of value ``j`` of a sample in :func:`lane_layout`."""
    run, q = divmod(j, LANE_RUN * lanes)
    return (q // LANE_RUN), run * LANE_RUN + q % LANE_RUN


@functools.cache
def dense_lanes(n_in: int, n_out: int, act: str, lanes: int, spread_in: bool = True, fast_act: bool = False):
    """Dense layer of one sample on ``lanes`` threads of a warp, as a ``@wp.func``
    ``func(x, w_t, b, first, sub) -> vector(n_out / lanes)``: thread ``sub`` (0 <= sub < lanes; the
    sample's threads are warp lanes ``first`` .. ``first + lanes - 1``) returns its share of
    ``act(W x + b)`` in :func:`lane_layout`. ``x`` is the thread's share of the input (a
    ``vector(n_in / lanes)`` in the same layout, handed round the sample's threads by register
    shuffles, :func:`~ado_warp.kernels.layout.warp_broadcast`) or, with ``spread_in=False``, the
    whole input (``vector(n_in)``, the same in every thread). ``w_t`` and ``b``: addresses
    (:func:`flat_weights`) of the weight transposed, (n_in, n_out) contiguous and 16-byte aligned,
    and of the bias. Each output sums ``b[o] + w[o, 0] x[0] + w[o, 1] x[1] + ...`` in that order, as
    :func:`dense_vec`; ``fast_act``: the activation of ``activation(act, fast=True)``. Call it with
    every thread of the warp (the shuffles)."""
    _check_sizes(n_in=n_in, n_out=n_out)
    p_out = lane_layout(n_out, lanes, "n_out")
    p_in = lane_layout(n_in, lanes, "n_in") if spread_in else n_in
    fn = activation(act, fast_act)
    vin = wp.types.vector(length=p_in, dtype=wp.float32)
    vout = wp.types.vector(length=p_out, dtype=wp.float32)
    runs = p_out // LANE_RUN
    src = [_lane_value(j, lanes) for j in range(n_in)]

    @wp.func(name=f"dense_lanes_{n_in}_{n_out}_{act}_{lanes}_{int(spread_in)}{'_fast' * fast_act}", module="unique")
    def layer(x: vin, w_t: wp.uint64, b: wp.uint64, first: int, sub: int) -> vout:
        o = sub * wp.static(LANE_RUN)
        y = vout()
        for r in range(wp.static(runs)):
            bias = load_f32x4(b, o + wp.static(r * LANE_RUN * lanes))
            for q in range(wp.static(LANE_RUN)):
                y[wp.static(r * LANE_RUN + q)] = bias[q]
        for n in range(wp.static(n_in)):
            xn = float(0.0)
            if wp.static(not spread_in):
                xn = x[n]
            elif wp.static(lanes == 1):
                xn = x[wp.static(src[n][1])]
            else:
                xn = warp_broadcast(x[wp.static(src[n][1])], first + wp.static(src[n][0]))
            for r in range(wp.static(runs)):
                w = load_f32x4(w_t, o + wp.static(n * n_out + r * LANE_RUN * lanes))
                for q in range(wp.static(LANE_RUN)):
                    y[wp.static(r * LANE_RUN + q)] += w[q] * xn
        for j in range(wp.static(p_out)):
            y[j] = wp.static(fn)(y[j])
        return y

    return layer, vin, vout


@functools.cache
def dense_lanes_sum(n_in: int, n_out: int, lanes: int):
    """The output layer of a sample on ``lanes`` threads (no activation), as a ``@wp.func``
    ``func(x, w_t, b, first, sub) -> vector(n_out)``: ``x`` is the thread's share of the input in
    :func:`lane_layout` (as :func:`dense_lanes` returns it), and every thread of the sample gets
    the whole ``W x + b``, the same floats: each thread sums its inputs' terms in order, the
    threads' partial sums are added in a butterfly (:func:`~ado_warp.kernels.layout.warp_xor`, the
    same additions in every thread), the bias last. So the sum order differs from
    :func:`dense_vec`'s (rounding only). ``w_t``: the weight transposed, (n_in, n_out), and ``b``,
    as addresses (:func:`flat_weights`). Call it with every thread of the warp."""
    _check_sizes(n_in=n_in, n_out=n_out)
    p_in = lane_layout(n_in, lanes, "n_in")
    vin = wp.types.vector(length=p_in, dtype=wp.float32)
    vout = wp.types.vector(length=n_out, dtype=wp.float32)
    # input j of thread sub is input (j // 4) 4 lanes + 4 sub + j % 4: its weight row, less the sub part
    rows = [(j // LANE_RUN) * LANE_RUN * lanes + j % LANE_RUN for j in range(p_in)]
    masks = [m for m in (16, 8, 4, 2, 1) if m < lanes]

    @wp.func(name=f"dense_lanes_sum_{n_in}_{n_out}_{lanes}", module="unique")
    def layer(x: vin, w_t: wp.uint64, b: wp.uint64, first: int, sub: int) -> vout:
        o = sub * wp.static(LANE_RUN * n_out)
        y = vout()
        for i in range(wp.static(n_out)):
            acc = float(0.0)
            for j in range(wp.static(p_in)):
                acc += load_f32(w_t, o + wp.static(rows[j] * n_out + i)) * x[j]
            for m in range(wp.static(len(masks))):
                acc += warp_xor(acc, wp.static(masks[m]))
            y[i] = acc + load_f32(b, i)
        return y

    return layer, vin, vout


# --------------------------------------------------------------------------- conv2d


@functools.cache
def conv2d_kernel(c_in: int, h_in: int, w_in: int, c_out: int, kernel: int, stride: int, padding: int, act: str):
    """Scalar 2D convolution (cross-correlation, as torch) + activation; ``dim = (K, c_out h_out w_out)``.

    Args:
        c_in: input channels.
        h_in: input rows.
        w_in: input columns.
        c_out: output channels.
        kernel: square kernel side.
        stride: stride (both axes).
        padding: zero padding (both axes).
        act: activation name.

    Returns:
        A kernel ``(x (K, c_in h_in w_in), w (c_out, c_in, kernel, kernel), b (c_out,),
        y_out (K, c_out h_out w_out))``, flattened channel-major.
    """
    _check_sizes(c_in=c_in, h_in=h_in, w_in=w_in, c_out=c_out, kernel=kernel, stride=stride)
    if padding < 0:
        raise ValueError(f"padding = {padding}: must be >= 0")
    fn = activation(act)
    output = conv2d_output(c_in, h_in, w_in, c_out, kernel, stride, padding)

    @wp.kernel(module="unique", **_KERNEL_OPTS)
    def conv2d(
        # In:
        x: wp.array2d(dtype=wp.float32),
        w: wp.array4d(dtype=wp.float32),
        b: wp.array1d(dtype=wp.float32),
        # Out:
        y_out: wp.array2d(dtype=wp.float32),
    ):
        k, o = wp.tid()
        y_out[k, o] = wp.static(fn)(wp.static(output)(x[k], 0, w, b, o))

    return conv2d


@functools.cache
def conv2d_output(c_in: int, h_in: int, w_in: int, c_out: int, kernel: int, stride: int, padding: int):
    """One output of a 2D convolution (cross-correlation, as torch, before the activation) as a
    ``@wp.func``: ``func(x, x0, w (c_out, c_in, k, k), b (c_out,), o)`` for output o (channel-major,
    c_out h_out w_out) of the input read from ``x`` (an array or a shared tile) at ``x0``, channel
    after channel, row after row (the order every conv path here sums in); terms in the zero
    padding are skipped (no bounds checks at all without padding)."""
    h_out = conv_out_size(h_in, kernel, stride, padding)
    w_out = conv_out_size(w_in, kernel, stride, padding)

    @wp.func(name=f"conv2d_out_{c_in}_{h_in}_{w_in}_{c_out}_{kernel}_{stride}_{padding}", module="unique")
    def output(x: Any, x0: int, w: wp.array4d(dtype=wp.float32), b: wp.array1d(dtype=wp.float32), o: int) -> float:
        co = o // wp.static(h_out * w_out)
        oy = (o // wp.static(w_out)) % wp.static(h_out)
        ox = o % wp.static(w_out)
        acc = b[co]
        for ci in range(wp.static(c_in)):
            for ky in range(wp.static(kernel)):
                iy = oy * wp.static(stride) - wp.static(padding) + ky
                for kx in range(wp.static(kernel)):
                    ix = ox * wp.static(stride) - wp.static(padding) + kx
                    inside = True
                    if wp.static(padding > 0):
                        inside = iy >= 0 and iy < wp.static(h_in) and ix >= 0 and ix < wp.static(w_in)
                    if inside:
                        acc += w[co, ci, ky, kx] * x[x0 + (ci * wp.static(h_in) + iy) * wp.static(w_in) + ix]
        return acc

    return output


@functools.cache
def conv2d_shared(c_in: int, h_in: int, w_in: int, c_out: int, kernel: int, stride: int, act: str, lanes: int = 1):
    """Unpadded 2D convolution of one sample shared out over its ``lanes`` threads of a block (a
    compile-time count), as a ``@wp.func``: ``func(x, x0, w, b, y, y0, sub, lanes)``, ``w`` and
    ``b`` the addresses (:func:`flat_weights`) of the (c_out, c_in, k, k) contiguous weights and
    the (c_out,) bias, reads the shared tile ``x`` from ``x0`` (c_in h_in w_in, channel-major as
    :func:`conv2d_kernel`) and writes the shared tile ``y`` from ``y0`` (c_out h_out w_out).

    Channel-major: a thread takes one output channel (``lanes >= c_out``: ``lanes // c_out``
    threads a channel, each every so many of its pixels; fewer lanes: channel after channel) and
    sums all its pixels at once, each weight read once and applied to every pixel, the pixels'
    sums independent of one another (where one output a thread a round reloads the channel's
    weights for every pixel and waits on one chain of multiply-adds). Each output is still summed
    in the order of :func:`conv2d_kernel` (bias, then channel after channel, row after row). The
    outputs are written one per thread per call of ``wp.tile_scatter_masked`` (its barrier makes
    them visible to every thread when the layer returns); every thread of the block calls it the
    same number of times, so every thread must call the layer, with ``lanes`` the threads of a
    sample (see :func:`dense_shared`).
    """
    _check_sizes(c_in=c_in, h_in=h_in, w_in=w_in, c_out=c_out, kernel=kernel, stride=stride, lanes=lanes)
    h_out = conv_out_size(h_in, kernel, stride, 0)
    w_out = conv_out_size(w_in, kernel, stride, 0)
    n_pix = h_out * w_out
    n_rf = c_in * kernel * kernel
    groups = max(lanes // c_out, 1)  # threads a channel (1: a thread takes whole channels in turn)
    per = (n_pix + groups - 1) // groups  # pixels a thread
    # the pixel loops are unrolled (Warp unrolls constant ranges of at most 16): per = qa x qb
    qb = min(per, 16)
    qa = (per + qb - 1) // qb
    vacc = wp.types.vector(length=qa * qb, dtype=wp.float32)
    vpix = wp.types.vector(length=qa * qb, dtype=wp.int32)
    fn = activation(act)

    @wp.func(name=f"conv2d_shared_{c_in}_{h_in}_{w_in}_{c_out}_{kernel}_{stride}_{act}_{lanes}", module="unique")
    def layer(x: Any, x0: int, w: wp.uint64, b: wp.uint64, y: Any, y0: int, sub: int, lanes_rt: int):
        rounds = int(1)
        if wp.static(lanes < c_out):
            rounds = (wp.static(c_out) + lanes_rt - 1) // lanes_rt
        for r in range(rounds):
            co = r * lanes_rt + sub
            gi = int(0)
            if wp.static(lanes >= c_out):
                co = sub % wp.static(c_out)
                gi = sub // wp.static(c_out)
            active = co < wp.static(c_out) and gi < wp.static(groups)
            co = wp.min(co, wp.static(c_out - 1))
            bias = load_f32(b, co)
            acc = vacc()
            pix = vpix()
            base = vpix()
            for a in range(wp.static(qa)):
                for q1 in range(wp.static(qb)):
                    q = a * wp.static(qb) + q1
                    p = wp.min(q * wp.static(groups) + gi, wp.static(n_pix - 1))
                    pix[q] = p
                    base[q] = x0 + (p // wp.static(w_out)) * wp.static(stride * w_in) + (p % wp.static(w_out)) * wp.static(stride)
                    acc[q] = bias
            for ci in range(wp.static(c_in)):
                for ky in range(wp.static(kernel)):
                    for kx in range(wp.static(kernel)):
                        wv = load_f32(w, co * wp.static(n_rf) + (ci * wp.static(kernel) + ky) * wp.static(kernel) + kx)
                        off = (ci * wp.static(h_in) + ky) * wp.static(w_in) + kx
                        for a in range(wp.static(qa)):
                            for q1 in range(wp.static(qb)):
                                q = a * wp.static(qb) + q1
                                acc[q] += wv * wp.tile_extract(x, base[q] + off)
            for a in range(wp.static(qa)):
                for q1 in range(wp.static(qb)):
                    q = a * wp.static(qb) + q1
                    ok = active and q < wp.static(per) and q * wp.static(groups) + gi < wp.static(n_pix)
                    wp.tile_scatter_masked(y, y0 + co * wp.static(n_pix) + pix[q], wp.static(fn)(acc[q]), ok)

    return layer


@functools.cache
def conv2d_tile_kernel(c_in: int, h_in: int, w_in: int, c_out: int, kernel: int, stride: int, padding: int, act: str):
    """Tile 2D convolution as an implicit GEMM; ``wp.launch(dim=K h_out w_out padded to TILE_BLOCK)``.

    Thread i handles batch row ``i // (h_out w_out)`` and output pixel ``i % (h_out w_out)``: it
    gathers its zero-padded receptive field (c_in kernel^2 values) into registers, ``wp.tile``
    builds the (c_in kernel^2, TILE_BLOCK) tile, and ``tile_matmul`` with the (c_out, c_in kernel^2)
    weight tile gives every output channel of every pixel of the block at once.

    Args: as :func:`conv2d_kernel`.

    Returns:
        A kernel ``(n_rows: int, x (K, c_in h_in w_in), w2 (c_out, c_in kernel^2), b (c_out,),
        y_out (K, c_out h_out w_out))``; ``w2`` is the conv weight viewed as 2D.
    """
    _check_sizes(c_in=c_in, h_in=h_in, w_in=w_in, c_out=c_out, kernel=kernel, stride=stride)
    if padding < 0:
        raise ValueError(f"padding = {padding}: must be >= 0")
    h_out = conv_out_size(h_in, kernel, stride, padding)
    w_out = conv_out_size(w_in, kernel, stride, padding)
    n_pix = h_out * w_out
    n_rf = c_in * kernel * kernel
    fn = activation(act)
    vrf = wp.types.vector(length=n_rf, dtype=wp.float32)

    @wp.kernel(module="unique", module_options=tile_module_options(), **_KERNEL_OPTS)
    def conv2d_tile(
        # Params:
        n_rows: int,
        # In:
        x: wp.array2d(dtype=wp.float32),
        w2: wp.array2d(dtype=wp.float32),
        b: wp.array1d(dtype=wp.float32),
        # Out:
        y_out: wp.array2d(dtype=wp.float32),
    ):
        i = wp.tid()
        k = i // wp.static(n_pix)
        p = i % wp.static(n_pix)
        oy = p // wp.static(w_out)
        ox = p % wp.static(w_out)
        rf = vrf()
        if k < n_rows:
            for ci in range(wp.static(c_in)):
                for ky in range(wp.static(kernel)):
                    iy = oy * wp.static(stride) - wp.static(padding) + ky
                    for kx in range(wp.static(kernel)):
                        ix = ox * wp.static(stride) - wp.static(padding) + kx
                        if iy >= 0 and iy < wp.static(h_in) and ix >= 0 and ix < wp.static(w_in):
                            rf[(ci * wp.static(kernel) + ky) * wp.static(kernel) + kx] = x[k, (ci * wp.static(h_in) + iy) * wp.static(w_in) + ix]
        a = wp.tile(rf)
        wt = wp.tile_load(w2, shape=(wp.static(c_out), wp.static(n_rf)), storage="shared")
        bt = wp.tile_load(b, shape=wp.static(c_out))
        z = wp.tile_matmul(wt, a)
        bias = wp.tile_broadcast(wp.tile_reshape(bt, shape=(wp.static(c_out), 1)), shape=z.shape)
        r = wp.untile(wp.tile_map(wp.static(fn), z + bias))
        if k < n_rows:
            for co in range(wp.static(c_out)):
                y_out[k, co * wp.static(n_pix) + p] = r[co]

    return conv2d_tile


def conv2d(
    x: wp.array,
    w: wp.array,
    b: wp.array,
    y: wp.array,
    *,
    in_hw: tuple[int, int],
    stride: int,
    padding: int,
    act: str,
    tile: bool = False,
    device=None,
) -> None:
    """Launch a 2D convolution + activation over all K rows (no allocation, no sync).

    Args:
        x: inputs, shape (K, c_in h_in w_in), float32, flattened channel-major.
        w: weights, shape (c_out, c_in, k, k), float32 (``torch.nn.Conv2d.weight``); contiguous.
        b: bias, shape (c_out,), float32.
        y: outputs, shape (K, c_out h_out w_out), float32, flattened channel-major.
        in_hw: input (rows, columns).
        stride: stride (both axes).
        padding: zero padding (both axes).
        act: activation name.
        tile: use the tile path (implicit GEMM with ``tile_matmul``) instead of the scalar path.
        device: Warp device (default: the device of ``x``).
    """
    c_out, c_in, kh, kw = w.shape
    if kh != kw:
        raise ValueError(f"conv2d: only square kernels, got {kh} x {kw}")
    h_in, w_in = in_hw
    h_out = conv_out_size(h_in, kh, stride, padding)
    w_out = conv_out_size(w_in, kh, stride, padding)
    k = x.shape[0]
    if tuple(x.shape) != (k, c_in * h_in * w_in) or tuple(y.shape) != (k, c_out * h_out * w_out) or tuple(b.shape) != (c_out,):
        raise ValueError(
            f"conv2d {c_in}x{h_in}x{w_in} -> {c_out}x{h_out}x{w_out}: got x {tuple(x.shape)}, b {tuple(b.shape)}, y {tuple(y.shape)}"
        )
    device = x.device if device is None else device
    if tile:
        kern = conv2d_tile_kernel(c_in, h_in, w_in, c_out, kh, stride, padding, act)
        n = k * h_out * w_out
        n = (n + TILE_BLOCK - 1) // TILE_BLOCK * TILE_BLOCK
        w2 = w.reshape((c_out, c_in * kh * kw))
        wp.launch(kern, dim=n, inputs=[k, x, w2, b], outputs=[y], block_dim=TILE_BLOCK, device=device)
    else:
        kern = conv2d_kernel(c_in, h_in, w_in, c_out, kh, stride, padding, act)
        wp.launch(kern, dim=(k, c_out * h_out * w_out), inputs=[x, w, b], outputs=[y], device=device)
