"""History ring buffer: wrap-around, windows at the model step against a NumPy reference and a hand-computed
case, flagged non-finite records."""

import math

import numpy as np
import pytest

from ado_warp.history import FLAG_COMMAND, FLAG_NO_XI, FLAG_STATE, FLAG_XI, TIME_TOL, History
from ado_warp.state import NU, NX, PITCH, ROLL, X, YAW

ATOL = 2e-5
"""The kernel stores and interpolates states and commands in float32 (values up to ~10): a few ulp."""


def wrap(a):
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def reference_windows(t, S, U, n, dt, count, end, stride=1):
    """Independent float64 reference of the module's window definition, records t (R,), S (R, NX), U (R, NU)
    oldest first. Returns a list of (x0, controls, truth) or None for a window that does not fit."""
    r = len(t)
    fits = np.flatnonzero(t <= end - n * dt + TIME_TOL)
    out = []
    for w in range(count):
        s = (fits[-1] if len(fits) else -1) - (count - 1 - w) * stride
        if s < 0:
            out.append(None)
            continue
        t0 = t[s]
        controls, truth = np.zeros((n, NU)), np.zeros((n, NX))
        for j in range(n):
            a, b = t0 + j * dt, t0 + (j + 1) * dt
            acc, cov = np.zeros(NU), 0.0
            for c in range(r):  # every record's overlap with [a, b)
                lo, hi = max(t[c], a), min(t[c + 1] if c + 1 < r else t[c], b)
                if hi > lo:
                    acc += U[c] * (hi - lo)
                    cov += hi - lo
            controls[j] = acc / cov
            i0 = np.flatnonzero(t <= b + TIME_TOL)[-1]
            if abs(t[i0] - b) <= TIME_TOL or i0 == r - 1:
                truth[j] = S[i0]
            else:
                f = (b - t[i0]) / (t[i0 + 1] - t[i0])
                d = S[i0 + 1] - S[i0]
                d[ROLL : YAW + 1] = wrap(d[ROLL : YAW + 1])
                truth[j] = S[i0] + f * d
                truth[j, ROLL : YAW + 1] = wrap(truth[j, ROLL : YAW + 1])
        out.append((S[s], controls, truth))
    return out


def fill(h, rng, n, t0=0.0):
    """Append n records at 50 Hz with +-4 ms jitter; returns the arrays appended (float32 values, as stored)."""
    t = t0 + 0.02 * np.arange(n) + rng.uniform(-0.004, 0.004, n)
    S = rng.normal(0.0, 1.0, (n, NX)).astype(np.float32)
    S[:, YAW] = rng.uniform(-3.14, 3.14, n).astype(np.float32)  # yaw crosses +-pi between records
    U = rng.normal(0.0, 1.0, (n, NU)).astype(np.float32)
    xi = rng.uniform(0.0, 1.0, (n, 3)).astype(np.float32)
    for c in range(n):
        assert h.append(t[c], S[c], U[c], c % 3, 1.5, xi=xi[c]) == 0
    return t, S.astype(np.float64), U.astype(np.float64), xi


def test_wrap_around_windows_match_numpy_reference(device, rng):
    h = History(10, device=device)
    t, S, U, xi = fill(h, rng, 25)
    assert h.size == 10 and h.appended == 25
    np.testing.assert_array_equal(h.times(), t[15:])
    np.testing.assert_array_equal(h.models(), np.arange(15, 25) % 3)  # the host mirror of the model index
    np.testing.assert_array_equal(h.model.numpy()[h.order()], np.arange(15, 25) % 3)  # = the device ring's
    np.testing.assert_array_equal(h.state.numpy()[h.order()], S[15:].astype(np.float32))
    # 2 steps of 0.05 s span 0.1 s = about 5 records: the last 10 records hold 5 or 6 window starts;
    # ask for 8, so the oldest ones do not fit and must come back invalid
    n, dt, count = 2, 0.05, 8
    win = h.windows(n, dt, count)
    ref = reference_windows(t[15:], S[15:], U[15:], n, dt, count, t[-1])
    valid = win.valid.numpy()
    assert valid.tolist() == [int(r is not None) for r in ref]
    assert h.available(n, dt) == sum(r is not None for r in ref) >= 4
    x0, ctrl, truth, xiw, t0 = (win.x0.numpy(), win.controls.numpy(), win.truth.numpy(), win.xi.numpy(), win.t0.numpy())
    for w, r in enumerate(ref):
        if r is None:
            assert np.isnan(x0[w]).all() and np.isnan(ctrl[w]).all() and np.isnan(truth[w]).all() and np.isnan(t0[w])
            continue
        np.testing.assert_allclose(x0[w], r[0], atol=ATOL)
        np.testing.assert_allclose(ctrl[w], r[1], atol=ATOL)
        d = truth[w] - r[2]
        d[:, ROLL : YAW + 1] = wrap(d[:, ROLL : YAW + 1])  # -pi and pi are the same yaw
        np.testing.assert_allclose(d, 0.0, atol=ATOL)
        s = 15 + int(np.flatnonzero(t[15:] == t0[w])[0])
        np.testing.assert_allclose(xiw[w], xi[s])
    # an earlier end and a stride: still the reference
    end = t[-1] - 0.03
    win = h.windows(n, dt, 2, end=end, stride=2)
    ref = reference_windows(t[15:], S[15:], U[15:], n, dt, 2, end, stride=2)
    for w, r in enumerate(ref):
        assert win.valid.numpy()[w] == 1
        np.testing.assert_allclose(win.controls.numpy()[w], r[1], atol=ATOL)
        assert win.t0.numpy()[w] + n * dt <= end + TIME_TOL


def test_resampling_to_the_model_step_hand_computed(device):
    # records every 0.02 s, model step 0.05 s = 2.5 records; record c has x = c^2, command (c, -c)
    h = History(16, device=device)
    yaw = {2: 3.0, 3: -3.1}  # yaw crosses +pi between records 2 and 3 (0.04 s and 0.06 s)
    for c in range(8):
        s = np.zeros(NX)
        s[X] = c * c
        s[YAW] = yaw.get(c, 0.0)
        h.append(0.02 * c, s, [c, -c], 0, 1.0)
    win = h.windows(2, 0.05, 1, end=0.10)
    assert win.valid.numpy()[0] == 1 and win.t0.numpy()[0] == 0.0
    ctrl, truth = win.controls.numpy()[0], win.truth.numpy()[0]
    # step 0, [0, 0.05): records 0 [0, .02), 1 [.02, .04), 2 [.04, .05) half covered:
    #   (0 * 0.02 + 1 * 0.02 + 2 * 0.01) / 0.05 = 0.04 / 0.05 = 0.8
    # step 1, [0.05, 0.10): records 2 [.05, .06), 3 [.06, .08), 4 [.08, .10):
    #   (2 * 0.01 + 3 * 0.02 + 4 * 0.02) / 0.05 = 0.16 / 0.05 = 3.2
    np.testing.assert_allclose(ctrl, [[0.8, -0.8], [3.2, -3.2]], atol=ATOL)
    # state at 0.05 s: halfway between records 2 (x = 4) and 3 (x = 9): 6.5; yaw halfway along the
    # shorter arc from 3.0 to -3.1: 3.0 + (2 pi - 6.1) / 2 = 3.0 + 0.09159 = 3.09159
    # state at 0.10 s: record 5 exactly, x = 25, yaw 0
    np.testing.assert_allclose(truth[:, X], [6.5, 25.0], atol=ATOL)
    np.testing.assert_allclose(truth[:, YAW], [3.0 + (2 * math.pi - 6.1) / 2, 0.0], atol=ATOL)
    np.testing.assert_allclose(win.x0.numpy()[0, X], 0.0)
    # the latest window ending by the last record (0.14 s) starts at record 2 (0.04 s + 0.10 s = 0.14 s)
    assert h.windows(2, 0.05, 1).t0.numpy()[0] == pytest.approx(0.04)
    assert h.available(2, 0.05) == 3  # starts at records 0, 1, 2


def test_non_finite_records_are_flagged_never_used(device, rng):
    h = History(40, device=device)
    good = np.zeros(NX)
    for c in range(30):
        state, cmd, xi = good.copy(), [1.0, 0.0], [0.1, 0.2, 0.3]
        if c == 12:
            state[PITCH] = np.nan
        if c == 20:
            cmd = [np.inf, 0.0]
        if c == 25:
            xi = [np.nan, 0.0, 0.0]
        flags = h.append(0.02 * c, state, cmd, 0, 1.0, xi=None if c == 26 else xi)
        assert flags == {12: FLAG_STATE, 20: FLAG_COMMAND, 25: FLAG_XI, 26: FLAG_NO_XI}.get(c, 0)
    assert h.flagged == 3  # the state, the command and the xi; a missing xi is not an error
    # 1-step windows of 0.05 s, one per start record 0..26 (0.52 s + 0.05 s <= 0.58 s, the last record)
    win = h.windows(1, 0.05, 27)
    valid, t0 = win.valid.numpy(), win.t0.numpy()
    # the window starting at record s (0.02 s s) reads the state of s (x0) and of s + 2, s + 3 (its end
    # 0.02 s s + 0.05 lies between them), and the commands of s, s + 1, s + 2 (s + 2 for half its 0.02 s).
    # Record 12's state spoils the starts 12, 10, 9; record 20's command the starts 18, 19, 20.
    reads_bad = [12 in (s, s + 2, s + 3) or 20 in (s, s + 1, s + 2) for s in range(27)]
    assert valid.tolist() == [int(not b) for b in reads_bad]
    assert np.isnan(win.truth.numpy()[~valid.astype(bool)]).all()
    assert np.isfinite(win.truth.numpy()[valid.astype(bool)]).all()
    # a non-finite or missing xi leaves the window valid but without context
    has = win.has_xi.numpy()
    assert has[25] == 0 and has[26] == 0 and has[24] == 1 and valid[25] == 1
    assert np.isnan(win.xi.numpy()[25]).all()
    np.testing.assert_allclose(win.xi.numpy()[24], [0.1, 0.2, 0.3], atol=1e-7)
    assert np.isnan(t0[12]) and t0[24] == pytest.approx(0.48)


def test_bad_input_is_named(device):
    h = History(4, device=device)
    h.append(0.0, np.zeros(NX), np.zeros(NU), 0, 1.0)
    with pytest.raises(ValueError, match="not after the previous"):
        h.append(0.0, np.zeros(NX), np.zeros(NU), 0, 1.0)
    with pytest.raises(ValueError, match="t = nan"):
        h.append(float("nan"), np.zeros(NX), np.zeros(NU), 0, 1.0)
    with pytest.raises(ValueError, match=r"state has shape \(8,\)"):
        h.append(1.0, np.zeros(8), np.zeros(NU), 0, 1.0)
    with pytest.raises(ValueError, match=r"xi has shape \(2,\), expected \(3,\)"):
        h.append(1.0, np.zeros(NX), np.zeros(NU), 0, 1.0, xi=[1.0, 2.0])
    with pytest.raises(ValueError, match="model_index = -1"):
        h.append(1.0, np.zeros(NX), np.zeros(NU), -1, 1.0)
    with pytest.raises(ValueError, match="at least 2"):
        h.windows(1, 0.05, 1)
    h.append(0.1, np.zeros(NX), np.zeros(NU), 0, 1.0)
    with pytest.raises(ValueError, match="end = 5.0 s lies outside"):
        h.windows(1, 0.05, 1, end=5.0)
    with pytest.raises(ValueError, match="dt = 0.0"):
        h.windows(1, 0.0, 1)
    with pytest.raises(ValueError, match="capacity = 1"):
        History(1, device=device)
    with pytest.raises(ValueError, match="xi_dim = 0"):
        History(4, xi_dim=0, device=device)
    win = h.windows(1, 0.05, 2)
    with pytest.raises(ValueError, match=r"out.controls has shape \(2, 1, 2\), expected \(2, 3, 2\)"):
        h.windows(3, 0.02, 2, out=win)
    assert h.windows(1, 0.05, 2, out=win) is win


def test_clear_forgets_the_records(device):
    h = History(8, device=device)
    for c in range(5):
        h.append(0.02 * c, np.full(NX, c), [c, 0.0], 1, 1.0)
    h.clear()
    assert h.size == 0 and h.times().size == 0
    # after a reset the clock may start again
    for c in range(3):
        h.append(0.02 * c, np.full(NX, 10.0 + c), [1.0, 0.0], 2, 1.0)
    win = h.windows(1, 0.04, 1)
    assert win.valid.numpy()[0] == 1
    np.testing.assert_allclose(win.truth.numpy()[0, 0, 0], 12.0)  # the state at 0.04 s of the new records
    np.testing.assert_array_equal(h.model.numpy()[h.order()], [2, 2, 2])


def test_a_staged_record_is_appended_once_however_often_the_append_runs(device):
    import warp as wp

    h = History(4, xi_dim=1, device=device)
    s = np.arange(NX, dtype=np.float64)
    h.stage(0.0, s, [0.5, 0.1], 2, 3.0)
    assert h.size == 1 and h.times().tolist() == [0.0]  # counted on the host at once
    for _ in range(3):  # e.g. a captured planner cycle replayed, or a rerun after a fallback
        h.launch_append()
    h.stage(0.02, s + 1.0, [0.6, 0.2], 1, 4.0)
    h.launch_append()
    h.launch_append()
    wp.synchronize_device(h.device)
    ring = h._ring.numpy()
    assert ring.tolist() == [2, 2, 2]  # head, size, last sequence written: two records, each once
    np.testing.assert_allclose(h.state.numpy()[:2], [s, s + 1.0], atol=1e-6)
    np.testing.assert_allclose(h.command.numpy()[:2], [[0.5, 0.1], [0.6, 0.2]], atol=1e-6)
    assert h.model.numpy()[:2].tolist() == [2, 1] and h.t.numpy()[:2].tolist() == [0.0, 0.02]
    # append() = stage + launch; after clear() the old staged record is not written again
    h.append(0.04, s, [0.0, 0.0], 0, 1.0)
    h.clear()
    h.launch_append()
    wp.synchronize_device(h.device)
    assert h.size == 0 and h._ring.numpy().tolist() == [0, 0, 3]
