"""Competence of ADO: the replay-error kernel e against the NumPy reference, and the orchestrator's EMA of E
and V and its score J against hand-computed values and a sequential reference."""

import dataclasses
import math
import warnings

import numpy as np
import pytest
import warp as wp
from rollout_helpers import random_terrain, warp_rollout

from ado_warp import metrics
from ado_warp.config import AdoConfig, VehicleConfig
from ado_warp.kernels import competence as ck
from ado_warp.models import make_model
from ado_warp.orchestrator import Orchestrator
from ado_warp.state import NX, PITCH, ROLL, SPEED, STEER, VX, X, Y, YAW, Z

# the kernel computes in float64 from the same float32 states the reference reads: only the
# round-off of the transcendentals (a few ulp of float64) separates them
KERNEL_TOL = 1e-10
# float64 sums of binary fractions (EMA, hand-computed cases): exact
EXACT = 0.0
# decimal inputs (0.1, 0.3, ...) are not binary fractions: a few ulp of float64
DECIMAL_TOL = 1e-12
# a float32 offset such as 0.3 is stored as 0.30000001192...: the hand value holds to float32 round-off
FLOAT32_TOL = 1e-7


def _f64(a, device):
    return wp.array(np.asarray(a, np.float64), dtype=wp.float64, device=device)


def kernel_errors(pred, truth, lam, device):
    """e (W,) of :func:`ck.discounted_errors` from NumPy (W, N, NX) states."""
    pred = np.asarray(pred, np.float32)
    e = wp.zeros(pred.shape[0], dtype=wp.float64, device=device)
    ck.discounted_errors(
        wp.array(pred, dtype=wp.float32, device=device),
        wp.array(np.asarray(truth, np.float32), dtype=wp.float32, device=device),
        _f64(metrics.discount_weights(pred.shape[1], lam), device),
        e,
    )
    return e.numpy()


def random_windows(rng, w, n):
    """Random true and predicted windows (W, N, NX), float32: angles over the whole circle, yaw across the wrap."""
    truth = np.zeros((w, n, NX))
    truth[..., X : Z + 1] = rng.normal(0.0, 2.0, (w, n, 3))
    truth[..., ROLL : YAW + 1] = rng.uniform(-math.pi, math.pi, (w, n, 3))
    truth[..., VX:] = rng.normal(0.0, 1.0, (w, n, NX - VX))
    pred = truth + rng.normal(0.0, 0.2, truth.shape)
    pred[0, :, YAW] += 2.0 * math.pi  # the same orientation: only the geodesic angle counts
    pred[1] = truth[1]  # a perfect prediction
    return pred.astype(np.float32), truth.astype(np.float32)


# ----------------------------------------------------------------------------------------------
# the discounted error


def test_discount_weights_of_three_steps():
    # N = 3, lam = 0.5: (1 - 0.5) / (1 - 0.5^3) = 0.5 / 0.875 = 4/7, times [1, 0.5, 0.25] = [4/7, 2/7, 1/7]
    np.testing.assert_allclose(metrics.discount_weights(3, 0.5), [4 / 7, 2 / 7, 1 / 7], rtol=0, atol=DECIMAL_TOL)


@pytest.mark.parametrize(("n", "lam", "field"), [(0, 0.9, "n"), (2.5, 0.9, "n"), (3, 0.0, "lam"), (3, 1.5, "lam")])
def test_discount_weights_reject_bad_arguments(n, lam, field):
    with pytest.raises(ValueError, match=f"{field} = "):
        metrics.discount_weights(n, lam)


def test_reference_rejects_mismatched_states():
    with pytest.raises(ValueError, match=r"pred has shape \(2, 5, 9\) and truth \(1, 5, 9\)"):
        metrics.discounted_error(np.zeros((2, 5, NX)), np.zeros((1, 5, NX)))  # no silent broadcasting
    with pytest.raises(ValueError, match="truth has shape"):
        metrics.step_errors(np.zeros((2, NX)), np.zeros((2, 6)))


def test_reference_marks_non_finite_steps_inf_without_warnings():
    pred = np.zeros((1, 3, NX))
    pred[0, 1, ROLL], pred[0, 2, X] = np.inf, np.inf
    truth = np.zeros_like(pred)
    truth[0, 2, X] = np.inf  # inf - inf
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pos, rot = metrics.step_errors(pred, truth)
    np.testing.assert_array_equal(pos, [[0.0, np.inf, np.inf]])
    np.testing.assert_array_equal(rot, [[0.0, np.inf, np.inf]])


def test_kernel_weights_the_steps_by_lambda(device):
    # a 1 m position error at step j only: e = w_j = 4/7, 2/7, 1/7 (N = 3, lam = 0.5)
    truth = np.zeros((3, 3, NX))
    pred = truth.copy()
    for j in range(3):
        pred[j, j, Y] = 1.0
    np.testing.assert_allclose(kernel_errors(pred, truth, 0.5, device), [4 / 7, 2 / 7, 1 / 7], rtol=0, atol=DECIMAL_TOL)


def test_kernel_matches_the_numpy_reference(device, rng):
    pred, truth = random_windows(rng, 64, 30)
    ref = metrics.discounted_error(pred, truth, 0.9)
    got = kernel_errors(pred, truth, 0.9, device)
    np.testing.assert_allclose(got, ref, rtol=0, atol=KERNEL_TOL)
    assert got[1] == 0.0  # a perfect prediction: exactly zero
    # lam = 1: the plain mean of the step errors
    pos, rot = metrics.step_errors(pred, truth)
    np.testing.assert_allclose(kernel_errors(pred, truth, 1.0, device), (pos + rot).mean(-1), rtol=0, atol=KERNEL_TOL)


def test_a_constant_position_offset_is_the_error(device, rng):
    # the weights sum to 1, so 0.3 m at every step gives e = 0.3 m whatever lam and N
    truth = np.zeros((2, 30, NX), np.float32)
    truth[..., ROLL : YAW + 1] = rng.uniform(-1.0, 1.0, (2, 30, 3))
    pred = truth.copy()
    pred[0, :, X] += 0.3
    pred[1, :, X] += 0.3  # 3-D: (0.3, 0, 0.4) -> 0.5 m
    pred[1, :, Z] += 0.4
    e = kernel_errors(pred, truth, 0.9, device)
    np.testing.assert_allclose(e, [0.3, 0.5], rtol=0, atol=FLOAT32_TOL)
    np.testing.assert_allclose(e, metrics.discounted_error(pred, truth, 0.9), rtol=0, atol=KERNEL_TOL)


def test_a_constant_yaw_offset_is_the_error_at_any_attitude(device, rng):
    # R = Rz(yaw) Ry(pitch) Rx(roll): a yaw offset a left-multiplies by Rz(a), and R1^T Rz(a) R1 is a
    # rotation by a, so e_rot = a at any roll and pitch; 3.1 + 0.25 crosses the yaw wrap at pi
    truth = np.zeros((3, 30, NX), np.float32)
    truth[0, :, YAW] = 3.1
    truth[1:, :, ROLL : YAW + 1] = rng.uniform(-1.2, 1.2, (2, 30, 3))
    pred = truth.copy()
    pred[:, :, YAW] += 0.25
    pred[2, :, YAW] -= 0.5  # -0.25: the angle is the magnitude
    e = kernel_errors(pred, truth, 0.9, device)
    np.testing.assert_allclose(e, 0.25, rtol=0, atol=FLOAT32_TOL)
    np.testing.assert_allclose(e, metrics.discounted_error(pred, truth, 0.9), rtol=0, atol=KERNEL_TOL)


def test_non_finite_windows_are_flagged_as_nan(device, rng):
    pred, truth = random_windows(rng, 6, 8)
    pred[2, 3, PITCH] = np.nan  # a diverged prediction
    pred[3, 7, X] = np.inf
    truth[4, 0, YAW] = -np.inf  # a bad record
    pred[5, 2, VX] = np.nan  # not part of the error: window 5 stays finite
    e = kernel_errors(pred, truth, 0.9, device)
    ref = metrics.discounted_error(pred, truth, 0.9)
    assert np.isnan(e[2:5]).all() and np.isinf(ref[2:5]).all()  # the reference: infinitely wrong
    np.testing.assert_allclose(e[[0, 1, 5]], ref[[0, 1, 5]], rtol=0, atol=KERNEL_TOL)


def test_a_trajectory_of_m1_replayed_through_m1_has_no_error(device, rng):
    """Counterfactual replay: every window of M1's own trajectory, from its recorded start, gives e = 0."""
    vehicle, t_len, n = VehicleConfig(), 36, 10
    terrain = random_terrain(rng, device, holes=False)  # 6.4 m map: the 2.7 m drive stays on known cells
    m1 = make_model("m1", vehicle, dt=0.15, device=device)
    x0 = np.zeros(NX, np.float32)
    x0[[X, Y, Z]] = [-1.4, -0.3, vehicle.ride_height]
    u = np.zeros((1, t_len, 2), np.float32)
    u[0, :, SPEED] = 0.5
    u[0, :, STEER] = 0.3 * np.sin(np.arange(t_len) / 5.0)
    traj = warp_rollout(m1, x0, u, terrain, device)[0]  # (T, NX): the "recorded" states
    # window w starts at the state before step w (x0 for w = 0) and replays commands w .. w + n - 1
    starts = np.arange(t_len - n + 1)
    x0s = np.concatenate([x0[None], traj[:-1]])[starts]
    controls = np.stack([u[0, s : s + n] for s in starts])
    truth = np.stack([traj[s : s + n] for s in starts])
    pred = warp_rollout(m1, x0s, controls, terrain, device)  # all windows in one rollout
    e = kernel_errors(pred, truth, 0.9, device)
    # the same float32 operations on the same inputs: zero up to float32 round-off of the states
    np.testing.assert_allclose(e, 0.0, rtol=0, atol=1e-6)
    # and not vacuously: the commands of the previous step give a clear error
    shifted = warp_rollout(m1, x0s[1:], controls[:-1], terrain, device)
    assert kernel_errors(shifted, truth[1:], 0.9, device).min() > 1e-3


def test_discounted_errors_rejects_bad_arrays(device):
    z = lambda *s, dt=wp.float32: wp.zeros(s, dtype=dt, device=device)  # noqa: E731
    w = z(5, dt=wp.float64)
    with pytest.raises(ValueError, match="truth has shape"):
        ck.discounted_errors(z(4, 5, NX), z(4, 6, NX), w, z(4, dt=wp.float64))
    with pytest.raises(ValueError, match="weights has shape"):
        ck.discounted_errors(z(4, 5, NX), z(4, 5, NX), z(5), z(4, dt=wp.float64))
    with pytest.raises(ValueError, match="pred has shape"):
        ck.discounted_errors(z(4, 5, 3), z(4, 5, 3), w, z(4, dt=wp.float64))


# ----------------------------------------------------------------------------------------------
# EMA (Eqs. 1-2, per cluster Sec. IV-B) and score J (Eq. 3): the orchestrator's host arithmetic


def _orch(m, k, eta=0.1, mean=None, var=None, weight=None, **ado):
    names = [f"m{i + 1}" for i in range(m)]
    # the arithmetic as the paper writes it: one rate eta for every column (cluster_eta = 0), no
    # shrinkage of thin clusters towards the last column (cluster_prior = 0)
    o = Orchestrator(names, dataclasses.replace(AdoConfig(), eta=eta, **{"cluster_prior": 0.0, "cluster_eta": 0.0, **ado}),
                     clusters=k)
    for attr, v in (("E", mean), ("V", var), ("evidence", weight)):
        if v is not None:
            getattr(o, attr)[:] = v
    return o


def ema(eta, errors, probs, mean=None, var=None, weight=None, skipped=None):
    """:meth:`Orchestrator.update` of each model's window errors; returns (E, V, evidence, skipped)."""
    errors, probs = np.asarray(errors, np.float64), np.asarray(probs, np.float64)
    o = _orch(errors.shape[0], probs.shape[1], eta, mean, var, weight)
    if skipped is not None:
        o.skipped[:] = skipped
    for i, name in enumerate(o.models):
        o.update(name, errors[i], weights=probs)
    return o.E.copy(), o.V.copy(), o.evidence.copy(), o.skipped.copy()


def ema_reference(eta, errors, probs, mean, var):
    """Eqs. 1-2 per (model, cluster), windows in order, float64; a non-finite e or P refuses the window."""
    mean, var = mean.copy(), var.copy()
    for i in range(errors.shape[0]):
        for k in range(probs.shape[1]):
            for w in range(errors.shape[1]):
                e, p = errors[i, w], probs[w, k]
                if np.isfinite(e) and np.isfinite(probs[w]).all():
                    a = eta * p
                    mean[i, k] = (1 - a) * mean[i, k] + a * e
                    var[i, k] = (1 - a) * var[i, k] + a * (e - mean[i, k]) ** 2
    return mean, var


def test_reactive_ema_by_hand():
    # eta = 0.5, E = V = 0, K = 1 (P = 1): Eq. 1 first, then Eq. 2 with the updated E
    # w0 e = 1: E = 0.5*0 + 0.5*1 = 0.5;     V = 0.5*0 + 0.5*(1 - 0.5)^2 = 0.125
    #           (E before the update would give V = 0.5*(1 - 0)^2 = 0.5)
    # w1 e = 3: E = 0.5*0.5 + 0.5*3 = 1.75;  V = 0.5*0.125 + 0.5*(3 - 1.75)^2 = 0.0625 + 0.78125 = 0.84375
    # w2 e = NaN: refused
    # w3 e = 2: E = 0.5*1.75 + 0.5*2 = 1.875; V = 0.5*0.84375 + 0.5*(2 - 1.875)^2 = 0.421875 + 0.0078125 = 0.4296875
    mean, var, weight, skipped = ema(0.5, [[1.0, 3.0, np.nan, 2.0]], np.ones((4, 1)))
    assert mean[0, 0] == 1.875 and var[0, 0] == 0.4296875
    assert weight[0, 0] == 3.0 and skipped[0] == 1


def test_per_cluster_ema_by_hand():
    # eta = 0.5, P(k | xi) of w0 = [1, 0], of w1 = [0.5, 0.5]; a = eta P
    # model 0, e = [2, 4]:
    #   k0: w0 a = 0.5:  E = 1,  V = 0.5*(2 - 1)^2 = 0.5
    #       w1 a = 0.25: E = 0.75*1 + 0.25*4 = 1.75, V = 0.75*0.5 + 0.25*(4 - 1.75)^2 = 0.375 + 1.265625 = 1.640625
    #   k1: w0 a = 0:    unchanged (E = V = 0)
    #       w1 a = 0.25: E = 0.25*4 = 1, V = 0.25*(4 - 1)^2 = 2.25
    # model 1, e = [inf, 4]: w0 refused, w1 as k1 above in both clusters: E = 1, V = 2.25
    mean, var, weight, skipped = ema(0.5, [[2.0, 4.0], [np.inf, 4.0]], [[1.0, 0.0], [0.5, 0.5]])
    np.testing.assert_array_equal(mean, [[1.75, 1.0], [1.0, 1.0]])
    np.testing.assert_array_equal(var, [[1.640625, 2.25], [2.25, 2.25]])
    np.testing.assert_array_equal(weight, [[1.5, 0.5], [0.5, 0.5]])  # summed P of the accepted windows
    np.testing.assert_array_equal(skipped, [0, 1])


def test_terrain_clusters_learn_at_the_map_rate_by_hand():
    """K = 3 (two terrain clusters + all terrain), eta = 0.5, cluster_eta = 0.25: the terrain
    columns take the weighted running mean until their evidence reaches 1 / 0.25 = 4, then an EMA
    at 0.25; the all-terrain column an EMA at eta."""
    o = _orch(1, 3, 0.5, cluster_eta=0.25)
    # e = [2, 4, 6, 8, 10, 12], P = [1, 0] for every window (all terrain: p = 1)
    # k0: g = max(0.25, 1/W): W = 1, 2, 3, 4 -> g = 1, 1/2, 1/3, 1/4 -> the running mean 2, 3, 4, 5
    #     W = 5: g = 0.25 -> E = 0.75*5 + 0.25*10 = 6.25;  W = 6: E = 0.75*6.25 + 0.25*12 = 7.6875
    # k1: P = 0 every window: untouched (E = 0, evidence 0)
    # k2 (all terrain): g = 0.5: 1, 2.5, 4.25, 6.125, 8.0625, 10.03125
    o.update("m1", [2.0, 4.0, 6.0, 8.0, 10.0, 12.0], weights=np.array([[1.0, 0.0, 1.0]] * 6))
    np.testing.assert_allclose(o.E[0], [7.6875, 0.0, 10.03125], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(o.evidence[0], [6.0, 0.0, 6.0])
    # V of k0 by hand: W=1: E=2, V = 0; W=2: E=3, V = 0.5*0 + 0.5*(4-3)^2 = 0.5;
    # W=3: E=4, V = (2/3)*0.5 + (1/3)*(6-4)^2 = 1/3 + 4/3 = 5/3; W=4: E=5, V = 0.75*5/3 + 0.25*9 = 1.25 + 2.25 = 3.5
    # W=5: E=6.25, V = 0.75*3.5 + 0.25*(10-6.25)^2 = 2.625 + 3.515625 = 6.140625
    # W=6: E=7.6875, V = 0.75*6.140625 + 0.25*(12-7.6875)^2 = 4.60546875 + 4.6494140625 = 9.2548828125
    assert abs(o.V[0, 0] - 9.2548828125) < 1e-12
    # a half-weighted window on a fresh cluster: W = 0.5, g = 0.5 * max(0.25, 1/0.5) = 1 -> E = e
    o.update("m1", [3.0], weights=np.array([[0.0, 0.5, 1.0]]))
    assert o.E[0, 1] == 3.0 and o.evidence[0, 1] == 0.5
    # the reactive form (K = 1) keeps eta whatever cluster_eta is: its only column is all terrain
    r = _orch(1, 1, 0.5, cluster_eta=0.25)
    r.update("m1", [2.0, 4.0])
    assert r.E[0, 0] == 0.5 * (0.5 * 2.0) + 0.5 * 4.0


def test_ema_matches_the_sequential_reference(rng):
    m, w, k = 3, 40, 4
    errors = rng.gamma(2.0, 0.1, (m, w))
    errors[0, 5], errors[2, 17], errors[1, 0] = np.nan, np.inf, -np.inf
    probs = rng.dirichlet(np.ones(k), w)
    probs[9, 2] = np.nan  # a bad classifier output: the window is refused for every model
    mean0, var0 = rng.uniform(0.0, 0.5, (m, k)), rng.uniform(0.0, 0.1, (m, k))
    mean, var, weight, skipped = ema(0.1, errors, probs, mean0, var0)
    ref_mean, ref_var = ema_reference(0.1, errors, probs, mean0, var0)
    np.testing.assert_allclose(mean, ref_mean, rtol=0, atol=DECIMAL_TOL)
    np.testing.assert_allclose(var, ref_var, rtol=0, atol=DECIMAL_TOL)
    np.testing.assert_array_equal(skipped, [2, 2, 2])
    ok = np.isfinite(errors)[:, :, None] & np.isfinite(probs).all(1)[None, :, None]
    np.testing.assert_allclose(weight, np.where(ok, probs[None], 0.0).sum(1), rtol=0, atol=DECIMAL_TOL)


def test_non_finite_errors_do_not_poison_the_ema(rng):
    errors = rng.gamma(2.0, 0.1, (2, 12))
    probs = rng.dirichlet(np.ones(3), 12)
    bad = errors.copy()
    bad[:, [3, 7]] = [[np.nan, np.inf], [-np.inf, np.nan]]
    keep = [i for i in range(12) if i not in (3, 7)]
    got = ema(0.2, bad, probs)
    want = ema(0.2, errors[:, keep], probs[keep])
    for g, r in zip(got[:3], want[:3]):
        np.testing.assert_array_equal(g, r)  # the same operations in the same order: bitwise equal
    assert np.isfinite(got[0]).all() and np.isfinite(got[1]).all()
    np.testing.assert_array_equal(got[3], [2, 2])


def test_ema_in_batches_equals_one_batch_and_is_reproducible(rng):
    errors = rng.gamma(2.0, 0.1, (2, 20))
    probs = rng.dirichlet(np.ones(3), 20)
    once = ema(0.3, errors, probs)
    assert all(np.array_equal(a, b) for a, b in zip(once, ema(0.3, errors, probs)))
    first = ema(0.3, errors[:, :8], probs[:8])
    second = ema(0.3, errors[:, 8:], probs[8:], *first)  # E, V, evidence, skipped carried on
    for a, b in zip(second, once):
        np.testing.assert_array_equal(a, b)


def test_replay_errors_feed_the_ema(device, rng):
    """The error kernel's NaN flag reaches the EMA as a refusal: one model, its W windows."""
    pred, truth = random_windows(rng, 5, 6)
    pred[3, 2, ROLL] = np.nan
    e = wp.zeros(5, dtype=wp.float64, device=device)
    ck.discounted_errors(
        wp.array(pred, device=device), wp.array(truth, device=device), _f64(metrics.discount_weights(6, 0.9), device), e
    )
    mean, var, weight, skipped = ema(0.25, e.numpy()[None], np.ones((5, 1)))
    ref = metrics.discounted_error(pred, truth, 0.9)
    ref_mean, ref_var = ema_reference(0.25, ref[None], np.ones((5, 1)), np.zeros((1, 1)), np.zeros((1, 1)))
    np.testing.assert_allclose(mean, ref_mean, rtol=0, atol=KERNEL_TOL)
    np.testing.assert_allclose(var, ref_var, rtol=0, atol=KERNEL_TOL)
    assert skipped[0] == 1 and weight[0, 0] == 4.0


def test_ema_rejects_bad_arrays():
    o = _orch(2, 3)
    with pytest.raises(ValueError, match="weights has shape"):
        o.update("m1", np.zeros(4), weights=np.zeros((5, 3)))
    with pytest.raises(ValueError, match="errors has shape"):
        o.update("m1", np.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"weights must lie in \[0, 1\]"):
        o.update("m1", np.zeros(1), weights=[[0.5, 1.5, 0.0]])


def score(alpha, beta, gamma, mean, var, cost, probs):
    mean = np.asarray(mean, np.float64)
    o = _orch(mean.shape[0], mean.shape[1], mean=mean, var=var, alpha=alpha, beta=beta, gamma=gamma)
    o.C[:] = cost
    return o.scores(probs)


def test_reactive_score_by_hand():
    # K = 1, P = [1]: J = alpha E + beta V + gamma C with alpha = 1, beta = 2, gamma = 10
    # m0: 0.3 + 2*0.02 + 10*0.001 = 0.3 + 0.04 + 0.01 = 0.35;  m1: 0.1 + 2*0.2 + 10*0.002 = 0.1 + 0.4 + 0.02 = 0.52
    j = score(1.0, 2.0, 10.0, [[0.3], [0.1]], [[0.02], [0.2]], [0.001, 0.002], [1.0])
    np.testing.assert_allclose(j, [0.35, 0.52], rtol=0, atol=DECIMAL_TOL)


def test_proactive_score_by_hand():
    # alpha = 1, beta = 2, gamma = 10; per cluster alpha E + beta V + gamma C:
    #   m0: k0 0.1 + 0.02 + 0.01 = 0.13, k1 0.5 + 0.2 + 0.01 = 0.71
    #   m1: k0 0.2 + 0.0 + 0.04 = 0.24, k1 0.2 + 0.1 + 0.04 = 0.34
    # P = [0.25, 0.75]: J0 = 0.25*0.13 + 0.75*0.71 = 0.0325 + 0.5325 = 0.565, J1 = 0.25*0.24 + 0.75*0.34 = 0.06 + 0.255 = 0.315
    args = ([[0.1, 0.5], [0.2, 0.2]], [[0.01, 0.1], [0.0, 0.05]], [0.001, 0.004])
    np.testing.assert_allclose(score(1.0, 2.0, 10.0, *args, [0.25, 0.75]), [0.565, 0.315], rtol=0, atol=DECIMAL_TOL)
    # the terrain ahead decides: all cluster 0 -> m0 (0.13 < 0.24), all cluster 1 -> m1 (0.34 < 0.71)
    np.testing.assert_allclose(score(1.0, 2.0, 10.0, *args, [1.0, 0.0]), [0.13, 0.24], rtol=0, atol=DECIMAL_TOL)
    assert np.argmin(score(1.0, 2.0, 10.0, *args, [0.0, 1.0])) == 1


@pytest.mark.parametrize(("field", "weights"), [("alpha", (-1.0, 0.0, 0.0)), ("beta", (1.0, math.inf, 0.0)), ("gamma", (1.0, 1.0, math.nan))])
def test_score_weights_reject_bad_values(field, weights):
    a, b, g = weights
    with pytest.raises(ValueError, match=f"ado.{field} = "):
        Orchestrator(["m1"], dataclasses.replace(AdoConfig(), alpha=a, beta=b, gamma=g))


def test_scores_reject_a_bad_cluster_distribution():
    o = _orch(2, 3)
    o.C[:] = 1.0
    with pytest.raises(ValueError, match="p_future has shape"):
        o.scores([0.5, 0.5])
    with pytest.raises(ValueError, match="p_future = "):
        o.scores([0.0, 0.0, 0.0])
