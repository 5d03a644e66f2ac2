"""Warp NN layers (dense, conv2d; scalar and tile paths) against torch on random inputs."""

import numpy as np
import pytest
import warp as wp

from ado_warp.kernels import nn

torch = pytest.importorskip("torch")
F = torch.nn.functional

# float32 sums of up to 256 products of O(1) terms: round-off ~1e-6, far below this bound
ATOL = 1e-4

TORCH_ACT = {"none": lambda z: z, "tanh": torch.tanh, "elu": F.elu, "relu": F.relu}


def _wp(a, device):
    return wp.array(np.ascontiguousarray(a, dtype=np.float32), dtype=wp.float32, device=device)


@pytest.mark.usefixtures("wide_cpu_blocks")
@pytest.mark.parametrize("tile", [False, True], ids=["scalar", "tile"])
@pytest.mark.parametrize("n_in,n_out,act", [(10, 64, "tanh"), (64, 64, "elu"), (64, 3, "none"), (144, 16, "relu"), (25, 64, "elu")])
def test_dense_matches_torch(device, rng, tile, n_in, n_out, act):
    k = 37  # not a multiple of the tile rows: the last block is partial
    x = rng.standard_normal((k, n_in)).astype(np.float32)
    w = (rng.uniform(-1, 1, (n_out, n_in)) / np.sqrt(n_in)).astype(np.float32)
    b = rng.uniform(-1, 1, n_out).astype(np.float32)
    y = wp.zeros((k, n_out), dtype=wp.float32, device=device)
    nn.dense(_wp(x, device), _wp(w, device), _wp(b, device), y, act=act, tile=tile)
    ref = TORCH_ACT[act](F.linear(torch.from_numpy(x), torch.from_numpy(w), torch.from_numpy(b))).numpy()
    np.testing.assert_allclose(y.numpy(), ref, atol=ATOL)


@pytest.mark.usefixtures("wide_cpu_blocks")
@pytest.mark.parametrize("tile", [False, True], ids=["scalar", "tile"])
def test_dense_reads_and_writes_column_slices(device, rng, tile):
    """The M3 head input is [embedding | features] in one array: layers work on column views."""
    k = 20
    wide_in = rng.standard_normal((k, 12)).astype(np.float32)
    w = rng.standard_normal((5, 7)).astype(np.float32)
    b = rng.standard_normal(5).astype(np.float32)
    src = _wp(wide_in, device)
    dst = wp.full((k, 9), 7.0, dtype=wp.float32, device=device)
    nn.dense(src[:, 3:10], _wp(w, device), _wp(b, device), dst[:, 2:7], act="none", tile=tile)
    got = dst.numpy()
    np.testing.assert_allclose(got[:, 2:7], wide_in[:, 3:10] @ w.T + b, atol=ATOL)
    # columns outside the slice are untouched
    np.testing.assert_array_equal(got[:, [0, 1, 7, 8]], 7.0)


@pytest.mark.usefixtures("wide_cpu_blocks")
@pytest.mark.parametrize("tile", [False, True], ids=["scalar", "tile"])
@pytest.mark.parametrize(
    "c_in,hw,c_out,kernel,stride,padding,act",
    [
        (1, (15, 15), 8, 3, 2, 0, "elu"),  # M3 conv0
        (8, (7, 7), 16, 3, 2, 0, "elu"),  # M3 conv1
        (1, (16, 16), 8, 3, 2, 1, "elu"),  # stride 2 with padding
        (3, (9, 6), 5, 3, 1, 1, "tanh"),  # non-square input, "same" padding
        (2, (8, 8), 4, 5, 1, 2, "none"),  # larger kernel, padding 2
        (4, (7, 9), 6, 1, 1, 0, "relu"),  # 1x1 convolution
    ],
)
def test_conv2d_matches_torch(device, rng, tile, c_in, hw, c_out, kernel, stride, padding, act):
    k = 7
    h, w_ = hw
    x = rng.standard_normal((k, c_in * h * w_)).astype(np.float32)
    w = (rng.uniform(-1, 1, (c_out, c_in, kernel, kernel)) / np.sqrt(c_in * kernel * kernel)).astype(np.float32)
    b = rng.uniform(-1, 1, c_out).astype(np.float32)
    ho, wo = nn.conv_out_size(h, kernel, stride, padding), nn.conv_out_size(w_, kernel, stride, padding)
    y = wp.zeros((k, c_out * ho * wo), dtype=wp.float32, device=device)
    nn.conv2d(_wp(x, device), _wp(w, device), _wp(b, device), y, in_hw=hw, stride=stride, padding=padding, act=act, tile=tile)
    ref = F.conv2d(torch.from_numpy(x).view(k, c_in, h, w_), torch.from_numpy(w), torch.from_numpy(b), stride=stride, padding=padding)
    ref = TORCH_ACT[act](ref).reshape(k, -1).numpy()  # channel-major flatten, as the Warp layout
    np.testing.assert_allclose(y.numpy(), ref, atol=ATOL)


def test_dense_vec_func_matches_torch(device, rng):
    layer, vin, _ = nn.dense_vec(6, 4, "elu")

    @wp.kernel(module="unique", enable_backward=False)
    def apply(x: wp.array2d(dtype=wp.float32), w: wp.array2d(dtype=wp.float32), b: wp.array1d(dtype=wp.float32), y_out: wp.array2d(dtype=wp.float32)):
        i = wp.tid()
        v = vin()
        for j in range(6):
            v[j] = x[i, j]
        r = layer(v, w, b)
        for j in range(4):
            y_out[i, j] = r[j]

    x = rng.standard_normal((9, 6)).astype(np.float32)
    w = rng.standard_normal((4, 6)).astype(np.float32)
    b = rng.standard_normal(4).astype(np.float32)
    y = wp.zeros((9, 4), dtype=wp.float32, device=device)
    wp.launch(apply, dim=9, inputs=[_wp(x, device), _wp(w, device), _wp(b, device)], outputs=[y], device=device)
    ref = F.elu(F.linear(torch.from_numpy(x), torch.from_numpy(w), torch.from_numpy(b))).numpy()
    np.testing.assert_allclose(y.numpy(), ref, atol=ATOL)



# one sample's conv -> conv -> dense chain (M3's encoder sizes), shared out over a block whose threads
# a sample the convolutions know at compile time (``lanes``: 1, or the block's width, as M3's fused kernel)
_CHAINS = {}


def _shared_chain(lanes):
    if lanes not in _CHAINS:
        conv0 = nn.conv2d_shared(1, 15, 15, 8, 3, 2, "elu", lanes)
        conv1 = nn.conv2d_shared(8, 7, 7, 16, 3, 2, "elu", lanes)
        dense = nn.dense_shared(144, 16, "none")

        @wp.kernel(module="unique", enable_backward=False)
        def chain(x: wp.array2d(dtype=wp.float32), w0: wp.uint64, b0: wp.uint64, w1: wp.uint64, b1: wp.uint64, w2t: wp.uint64,
                  b2: wp.uint64, y_out: wp.array2d(dtype=wp.float32)):
            k, lane = wp.tid()
            nb = wp.block_dim()
            t_x = wp.tile_zeros(shape=225, dtype=wp.float32, storage="shared")
            t_a = wp.tile_zeros(shape=392, dtype=wp.float32, storage="shared")
            t_b = wp.tile_zeros(shape=144, dtype=wp.float32, storage="shared")
            t_y = wp.tile_zeros(shape=16, dtype=wp.float32, storage="shared")
            for r in range((225 + nb - 1) // nb):
                i = wp.min(r * nb + lane, 224)
                wp.tile_scatter_masked(t_x, i, x[k, i], r * nb + lane < 225)
            conv0(t_x, 0, w0, b0, t_a, 0, lane, nb)
            conv1(t_a, 0, w1, b1, t_b, 0, lane, nb)
            dense(t_b, 0, w2t, b2, t_y, 0, lane, nb)
            if lane == 0:
                for j in range(16):
                    y_out[k, j] = t_y[j]

        _CHAINS[lanes] = chain
    return _CHAINS[lanes]


@pytest.mark.usefixtures("wide_cpu_blocks")
@pytest.mark.parametrize(("block_dim", "lanes"), [(1, 1), (7, 1), (64, 1), (16, 16), (64, 64)])
def test_shared_layers_match_torch(device, rng, block_dim, lanes):
    """The block-shared conv and dense funcs (a block per sample, outputs shared out over its
    threads in rounds, handed on through shared tiles) against torch, at any block size, with the
    convolutions' threads a sample known at compile time (16: two threads a channel of the first
    convolution, one of the second; 64: eight and four) or not (1: channel after channel)."""
    k = 5
    x = rng.standard_normal((k, 225)).astype(np.float32)
    w0, b0 = rng.uniform(-0.5, 0.5, (8, 1, 3, 3)).astype(np.float32), rng.uniform(-0.5, 0.5, 8).astype(np.float32)
    w1, b1 = rng.uniform(-0.2, 0.2, (16, 8, 3, 3)).astype(np.float32), rng.uniform(-0.5, 0.5, 16).astype(np.float32)
    w2, b2 = rng.uniform(-0.1, 0.1, (16, 144)).astype(np.float32), rng.uniform(-0.5, 0.5, 16).astype(np.float32)
    y = wp.zeros((k, 16), dtype=wp.float32, device=device)
    params = [_wp(a, device) for a in (w0, b0, w1, b1, np.ascontiguousarray(w2.T), b2)]  # alive through the launch
    wp.launch_tiled(_shared_chain(lanes), dim=k, inputs=[_wp(x, device)] + [nn.flat_weights(a) for a in params],
                    outputs=[y], block_dim=block_dim, device=device)
    t = lambda a: torch.from_numpy(a)  # noqa: E731
    a = F.elu(F.conv2d(t(x).reshape(k, 1, 15, 15), t(w0), t(b0), stride=2))
    a = F.elu(F.conv2d(a, t(w1), t(b1), stride=2))
    ref = F.linear(a.flatten(1), t(w2), t(b2)).numpy()
    np.testing.assert_allclose(y.numpy(), ref, atol=ATOL)


@wp.kernel(module="unique", enable_backward=False)
def _tanh_fast(x: wp.array(dtype=wp.float32), y_out: wp.array(dtype=wp.float32)):
    i = wp.tid()
    y_out[i] = nn.tanh_fast(x[i])


def test_tanh_fast_is_within_3e7_of_float64(device):
    """The branch-free tanh of the warp-lane layers against float64 over +-60 (past the
    exponential's overflow), densely near 0, where its error is largest relative to tanh, and NaN."""
    x = np.concatenate([np.linspace(-60, 60, 200_001), np.linspace(-1e-3, 1e-3, 20_001), [0.0, -0.0, np.inf, -np.inf]]).astype(np.float32)
    y = wp.zeros(len(x), dtype=wp.float32, device=device)
    wp.launch(_tanh_fast, dim=len(x), inputs=[_wp(x, device)], outputs=[y], device=device)
    got = y.numpy().astype(np.float64)
    assert np.abs(got - np.tanh(x.astype(np.float64))).max() < 3e-7
    nan = wp.zeros(1, dtype=wp.float32, device=device)
    wp.launch(_tanh_fast, dim=1, inputs=[_wp(np.array([np.nan], np.float32), device)], outputs=[nan], device=device)
    assert np.isnan(nan.numpy()[0])


_LANE_MLPS = {}


def _lane_mlp(lanes):
    """A 12 -> 32 -> 32 -> 3 tanh MLP of one sample on ``lanes`` threads of a warp (the M2 layers' chain)."""
    if lanes not in _LANE_MLPS:
        l0, _, _ = nn.dense_lanes(12, 32, "tanh", lanes, spread_in=False)
        l1, _, _ = nn.dense_lanes(32, 32, "tanh", lanes, fast_act=True)
        l2, _, _ = nn.dense_lanes_sum(32, 3, lanes)
        vin = wp.types.vector(length=12, dtype=wp.float32)

        @wp.kernel(module="unique", enable_backward=False)
        def mlp(x: wp.array2d(dtype=wp.float32), w0: wp.uint64, b0: wp.uint64, w1: wp.uint64, b1: wp.uint64, w2: wp.uint64,
                b2: wp.uint64, y_out: wp.array3d(dtype=wp.float32)):
            tid = wp.tid()
            k = tid // wp.static(lanes)
            sub = tid - k * wp.static(lanes)
            kk = wp.min(k, x.shape[0] - 1)
            v = vin()
            for j in range(12):
                v[j] = x[kk, j]
            y = l2(l1(l0(v, w0, b0, tid % 32 - sub, sub), w1, b1, tid % 32 - sub, sub), w2, b2, tid % 32 - sub, sub)
            if k == kk:
                for j in range(3):
                    y_out[k, sub, j] = y[j]  # every thread of the sample: all must hold the same floats

        _LANE_MLPS[lanes] = mlp
    return _LANE_MLPS[lanes]


@pytest.mark.usefixtures("wide_cpu_blocks")
@pytest.mark.parametrize("lanes", [1, 2, 4, 8])
def test_lane_layers_match_torch_in_every_thread(device, rng, lanes):
    """The warp-lane dense layers (a sample's outputs in runs over its threads, the inputs handed
    round by shuffles, the output layer a butterfly of partial sums) against torch, in 32-thread
    blocks (on the CPU as fibers): every thread of a sample returns the whole output, the same floats."""
    k = 9  # the last warp's samples past K compute on sample K - 1 and write nothing
    x = rng.standard_normal((k, 12)).astype(np.float32)
    w0, b0 = rng.uniform(-0.5, 0.5, (32, 12)).astype(np.float32), rng.uniform(-0.5, 0.5, 32).astype(np.float32)
    w1, b1 = rng.uniform(-0.3, 0.3, (32, 32)).astype(np.float32), rng.uniform(-0.5, 0.5, 32).astype(np.float32)
    w2, b2 = rng.uniform(-0.3, 0.3, (3, 32)).astype(np.float32), rng.uniform(-0.5, 0.5, 3).astype(np.float32)
    params = [_wp(np.ascontiguousarray(a), device) for a in (w0.T, b0, w1.T, b1, w2.T, b2)]  # alive through the launch
    y = wp.zeros((k, lanes, 3), dtype=wp.float32, device=device)
    n = (k * lanes + 31) // 32 * 32
    wp.launch(_lane_mlp(lanes), dim=n, inputs=[_wp(x, device)] + [nn.flat_weights(a) for a in params], outputs=[y], block_dim=32,
              device=device)
    t = lambda a: torch.from_numpy(a)  # noqa: E731
    ref = F.linear(torch.tanh(F.linear(torch.tanh(F.linear(t(x), t(w0), t(b0))), t(w1), t(b1))), t(w2), t(b2)).numpy()
    got = y.numpy()
    np.testing.assert_allclose(got[:, 0], ref, atol=ATOL)
    np.testing.assert_array_equal(got, np.repeat(got[:, :1], lanes, axis=1))


def test_lane_layout_rejects_lanes_that_do_not_fit():
    assert nn.lane_layout(64, 8) == 8
    with pytest.raises(ValueError, match="lanes = 3: a sample's threads must divide a 32-thread warp"):
        nn.lane_layout(64, 3)
    with pytest.raises(ValueError, match="hidden = 40 is not a multiple of 4 x lanes = 32"):
        nn.lane_layout(40, 8, "hidden")


def test_factories_are_cached_and_reject_bad_sizes():
    assert nn.dense_kernel(10, 64, "tanh") is nn.dense_kernel(10, 64, "tanh")
    with pytest.raises(ValueError, match="unknown activation 'gelu'"):
        nn.dense_kernel(4, 4, "gelu")
    with pytest.raises(ValueError, match="must be positive integers"):
        nn.dense_kernel(0, 4, "none")
    with pytest.raises(ValueError, match="is empty"):
        nn.conv2d_kernel(1, 2, 2, 1, 3, 1, 0, "none")
    # (15 + 0 - 3) // 2 + 1 = 7; (7 - 3) // 2 + 1 = 3; (16 + 2 - 3) // 2 + 1 = 8
    assert nn.conv_out_size(15, 3, 2, 0) == 7
    assert nn.conv_out_size(7, 3, 2, 0) == 3
    assert nn.conv_out_size(16, 3, 2, 1) == 8


def test_launcher_rejects_mismatched_shapes(device):
    x = wp.zeros((4, 5), dtype=wp.float32, device=device)
    w = wp.zeros((3, 6), dtype=wp.float32, device=device)
    b = wp.zeros(3, dtype=wp.float32, device=device)
    y = wp.zeros((4, 3), dtype=wp.float32, device=device)
    with pytest.raises(ValueError, match="dense 6 -> 3"):
        nn.dense(x, w, b, y, act="none")


def test_flat_weights_refuse_a_strided_view_or_another_dtype():
    w = wp.zeros((4, 6), dtype=wp.float32, device="cpu")
    assert nn.flat_weights(w) == w.ptr
    with pytest.raises(ValueError, match=r"head.fc1.weight: a contiguous float32 array is needed, got dtype float32, not contiguous"):
        nn.flat_weights(w.transpose(), "head.fc1.weight")
    with pytest.raises(ValueError, match="got dtype float64"):
        nn.flat_weights(wp.zeros(3, dtype=wp.float64, device="cpu"))
    v = wp.zeros(8, dtype=wp.float32, device="cpu")
    assert nn.flat_weights(v, align=16) == v.ptr  # an allocation is aligned
    with pytest.raises(ValueError, match=r"fc1.weight: its address 0x[0-9a-f]+ is not a multiple of 16 bytes"):
        nn.flat_weights(v[1:], "fc1.weight", align=16)
