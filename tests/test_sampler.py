"""The MPPI sampler: the parallel AR(1) fold against the step-by-step recurrence, the noise's
statistics, the nominal and stop samples, clipping."""

import math

import numpy as np
import pytest
import warp as wp

from ado_warp.kernels import mppi as mk


def sampling_params(sigma=(0.4, 0.25), smoothing=0.6, u_min=(-50.0, -50.0), u_max=(50.0, 50.0)):
    p = mk.SamplingParams()
    p.sigma = wp.vec2(*sigma)
    p.smoothing = smoothing
    p.u_min = wp.vec2(*u_min)
    p.u_max = wp.vec2(*u_max)
    return p


def sample_controls(device, nominal, *, K=4000, seed=11, block_dim=mk.SAMPLE_BLOCK, **params):
    H = len(nominal)
    out = wp.zeros((K, H, 2), dtype=wp.float32, device=device)
    wp.launch_tiled(mk.sample_controls_kernel, dim=K, inputs=[sampling_params(**params), wp.array([seed], dtype=wp.int32, device=device),
                    wp.array(np.asarray(nominal, np.float32), device=device)], outputs=[out], block_dim=block_dim, device=device)
    return out.numpy().astype(np.float64)


@wp.kernel(module="unique", enable_backward=False)
def _sequential_sampler_kernel(params: mk.SamplingParams, seed: wp.array(dtype=wp.int32), nominal: wp.array2d(dtype=wp.float32),
                               controls_out: wp.array3d(dtype=wp.float32)):
    """Reference: one thread per sample and channel running the AR(1) recurrence over the horizon
    on the sampler's draws (``mk.noise_draw``)."""
    k, c = wp.tid()
    horizon = nominal.shape[0]
    a = params.smoothing
    b = wp.sqrt(1.0 - a * a)
    eps = float(0.0)
    for t in range(horizon):
        n = mk.noise_draw(seed[0] + 1, k, c, t, horizon, params.sigma[c])
        if t == 0:
            eps = n
        else:
            eps = a * eps + b * n
        u = nominal[t, c]
        if k == 1 and c == 0:
            u = 0.0
        elif k > 1:
            u = u + eps
        controls_out[k, t, c] = wp.clamp(u, params.u_min[c], params.u_max[c])


@pytest.mark.parametrize(("block_dim", "H"), [(mk.SAMPLE_BLOCK, 30), (mk.SAMPLE_BLOCK, 75), (1, 30), (7, 12), (2, 5)],
                         ids=["cuda-block-h30", "cuda-block-h75-runs", "one-thread", "odd-block-runs", "one-thread-per-channel"])
def test_sampler_is_the_sequential_recurrence(device, rng, wide_cpu_blocks, block_dim, H):
    """The sampler draws every step in parallel and folds the AR(1) recurrence over the threads'
    runs: against one thread per sample and channel running it step by step on the same draws,
    bit for bit with one step per thread (H <= half the block), to rounding with runs of steps
    (H = 75 over 32 threads per channel, 12 steps over 3, one thread for all)."""
    K = 37
    nominal = rng.uniform(-0.5, 0.5, (H, 2))
    got = sample_controls(device, nominal, K=K, block_dim=block_dim, seed=5)
    want = wp.zeros((K, H, 2), dtype=wp.float32, device=device)
    wp.launch(_sequential_sampler_kernel, dim=(K, 2), inputs=[sampling_params(), wp.array([5], dtype=wp.int32, device=device),
              wp.array(np.asarray(nominal, np.float32), device=device)], outputs=[want], device=device)
    want = want.numpy().astype(np.float64)
    if block_dim == mk.SAMPLE_BLOCK and H <= block_dim // 2:
        np.testing.assert_array_equal(got, want)
    else:
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert np.std(got[2:] - nominal) > 0.1  # noise was drawn


def test_sampled_noise_has_the_configured_std_and_ar1_correlation(device):
    """eps[t] = a eps[t-1] + sqrt(1 - a^2) n[t], eps[0] = n[0], n ~ N(0, sigma^2): stationary, so every
    step has std sigma and the correlation between steps t and t + l is a^l. With K - 2 = 3998
    samples the standard error of a std is sigma / sqrt(2 K) (1.1%) and of a correlation
    (1 - rho^2) / sqrt(K) (<= 1.6%): tolerances of 5% of sigma and 0.05 are over 3 standard errors."""
    H, a, sigma = 30, 0.6, np.array([0.4, 0.25])
    nominal = np.tile([0.8, -0.1], (H, 1))
    u = sample_controls(device, nominal, sigma=tuple(sigma), smoothing=a)
    eps = u[2:] - nominal  # samples 0 and 1 are the nominal and the stop
    np.testing.assert_allclose(eps.mean(0), 0.0, atol=4 * sigma.max() / math.sqrt(len(eps)))
    np.testing.assert_allclose(eps.std(0), np.broadcast_to(sigma, (H, 2)), rtol=0.05)
    for lag in (1, 2, 5):
        for c in range(2):
            rho = np.mean([np.corrcoef(eps[:, t, c], eps[:, t + lag, c])[0, 1] for t in range(0, H - lag, 3)])
            assert rho == pytest.approx(a**lag, abs=0.05), (lag, c)
    assert abs(np.corrcoef(eps[:, 5, 0], eps[:, 5, 1])[0, 1]) < 0.05  # speed and steer noise independent
    # and independent across samples (each sample and channel its own stream: no stream shared or shifted)
    for c0, c1 in ((1, 0), (0, 1), (0, 0)):
        assert abs(np.corrcoef(eps[:-1, 5, c0], eps[1:, 5, c1])[0, 1]) < 0.05, (c0, c1)
    # every first draw distinct but for float32 coincidences (~2 expected among 8,000 normals; a
    # stream shared by two samples or channels would repeat thousands)
    assert len(np.unique(eps[:, 0, :])) >= eps[:, 0, :].size - 10


def test_sampled_controls_nominal_stop_and_clipping(device):
    """Sample 0 is the nominal, sample 1 the stop (speed 0, the nominal's steering); every sample is
    clipped to the bounds, and a nominal at the speed limit has about half its samples at the limit."""
    H = 30
    nominal = np.tile([2.0, 0.3], (H, 1))  # speed at u_max
    u = sample_controls(device, nominal, K=2000, u_min=(-1.0, -0.5), u_max=(2.0, 0.5))
    np.testing.assert_allclose(u[0], nominal, atol=1e-6)
    np.testing.assert_allclose(u[1, :, 0], 0.0)
    np.testing.assert_allclose(u[1, :, 1], nominal[:, 1], atol=1e-6)
    assert u[..., 0].min() >= -1.0 and u[..., 0].max() <= 2.0
    assert u[..., 1].min() >= -0.5 and u[..., 1].max() <= 0.5
    at_limit = np.mean(u[2:, :, 0] == np.float32(2.0))
    assert at_limit == pytest.approx(0.5, abs=0.03)
