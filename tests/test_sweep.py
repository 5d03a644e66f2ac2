"""The (alpha, beta, gamma) sweep: counterfactual errors of a recorded drive, an orchestrator per
grid point, the Pareto front and the knee (CPU, small sizes)."""

import itertools
import json

import numpy as np
import pytest

from ado_warp.config import AdoConfig, replace_in
from ado_warp.sweep import (
    ErrorTable,
    applied_commands,
    config_from_run,
    knee,
    pareto_front,
    pareto_table,
    replay_errors,
    simulate,
    sweep,
    write_outputs,
)
from script_loader import load_script

ARGMIN = AdoConfig(switch_margin=0.0)
"""The paper's rule (no hysteresis), which the hand-computed selections follow."""

C = {"m1": 2.70, "m2": 12.5, "m3": 17.4}  # the orin_nx profile [ms]
W = 200  # cycles of the synthetic table at 50 Hz (4 s)


def _table(lag=0):
    """M1 good (0.05) in the first 100 cycles, bad (0.5) after; M2 always 0.3; M3 always 0.1 but slow."""
    m1 = np.where(np.arange(W) < 100, 0.05, 0.5)
    return ErrorTable.from_cycles({"m1": m1, "m2": np.full(W, 0.3), "m3": np.full(W, 0.1)}, 50.0, lag=lag)


def _reference_selection(tab, alpha, beta, gamma, eta=0.05, rate_hz=5.0):
    """NumPy float64 twin of the loop (Eqs. 1-3, due rule, tie to the lower C), for cross-checking."""
    c = np.array([C[m] for m in tab.models])
    m = len(tab.models)
    E, V, seen, last = np.zeros(m), np.zeros(m), np.full(m, -1), np.full(m, -np.inf)
    active, out = None, []
    for k, t in enumerate(tab.t_known):
        for i in range(m):
            if active is None or i == active or t - last[i] >= 1.0 / rate_hz - 1e-9:
                last[i] = t
                for e in tab.e[i, seen[i] + 1 : k + 1]:
                    E[i] = (1 - eta) * E[i] + eta * e
                    V[i] = (1 - eta) * V[i] + eta * (e - E[i]) ** 2
                seen[i] = k
        J = alpha * E + beta * V + gamma * c
        tied = np.flatnonzero(J <= J.min() + 1e-12 * max(1.0, abs(J.min())))
        active = min(tied, key=lambda i: (c[i], i))
        out.append(active)
    return np.array(out)


def test_a_large_gamma_always_selects_m1():
    # alpha dE <= 1 * 0.5 while gamma dC >= 1 * (12.5 - 2.7) = 9.8: C decides every cycle
    r = simulate(_table(), C, alpha=1.0, beta=0.0, gamma=1.0)
    assert (r.selected == 0).all()
    assert r.switches == 0 and r.share == {"m1": 1.0, "m2": 0.0, "m3": 0.0}
    assert r.C_mean == pytest.approx(2.70)
    # e of M1 on the windows scored (lag 0: each cycle's window): 100 x 0.05 + 100 x 0.5 -> 0.275
    assert r.e_mean == pytest.approx(0.275)


def test_gamma_zero_explores_then_settles_on_the_lowest_e_model_at_the_cycle_by_hand():
    """eta 0.05, E starts at 0 (optimistic), M1 active every cycle, the others every 10 (5 Hz at 50 Hz).

    Cycle 0: all models get window 0: E1 = 0.0025, E2 = 0.015, E3 = 0.005 -> M1 (lowest E).
    1: E1 = 0.95 * 0.0025 + 0.05 * 0.05 = 0.004875 -> M1. 2: E1 = 0.007131 > E3 -> M3.
    3: M3 folds windows 1-3 (0.1): E3 = 0.1 - 0.095 * 0.95^3 = 0.018549 > E1 -> M1.
    4, 5: M1 folds 3-4, then 5: E1 = 0.011311 -> M1. 6: E1 = 0.015083 > E2 -> M2.
    7: M2 folds 1-7 (0.3): E2 = 0.3 - 0.285 * 0.95^7 = 0.100974 -> M1. 8: M1 folds 7-8: 0.018488 -> M1.
    9: E1 = 0.020064 > E3 -> M3. 10: M3 folds 4-10: E3 = 0.1 - 0.081451 * 0.95^7 = 0.043120 -> M1; at
    cycle 20 M3 folds 11-20: E3 = 0.065944 > 0.05 > E1, so M1 stays while it is good.
    Cycle 99: E1 = 0.05 - 0.029936 * 0.95^90 = 0.049704; 100: 0.95 E1 + 0.05 * 0.5 = 0.072219;
    101: 0.093608; 102: 0.113928 > E3 = 0.1 - 0.034056 * 0.95^80 = 0.099438 (windows to 100) -> M3
    from cycle 102 on (M1, now inactive, only gets worse).
    """
    r = simulate(_table(), C, alpha=1.0, beta=0.0, gamma=0.0, eta=0.05, ado=ARGMIN)
    want = np.where(np.arange(W) < 102, 0, 2)
    want[[2, 9]] = 2
    want[6] = 1
    np.testing.assert_array_equal(r.selected, want)
    np.testing.assert_array_equal(r.selected, _reference_selection(_table(), 1.0, 0.0, 0.0))
    # scored on each cycle's window: M3 at 100 cycles x 0.1 = 10.0, M2 once 0.3, M1 97 x 0.05 + 2 x 0.5
    # (cycles 100, 101) = 5.85 -> 16.15 / 200; C: (99 x 2.7 + 12.5 + 100 x 17.4) / 200
    assert r.e_mean == pytest.approx(16.15 / 200)
    assert r.C_mean == pytest.approx((99 * 2.70 + 12.5 + 100 * 17.4) / 200)
    assert r.switches == 7 and r.scored == W


def test_a_lagged_table_scores_the_window_each_decision_drives():
    # lag 10: decision k is scored on window k + 10, so 190 decisions are scored; the selection is
    # that of the lag-0 table (it reads only the windows known by then)
    sel = simulate(_table(), C, alpha=1.0, beta=0.0, gamma=0.0).selected
    r = simulate(_table(lag=10), C, alpha=1.0, beta=0.0, gamma=0.0)
    np.testing.assert_array_equal(r.selected, sel)
    e = _table().e
    assert r.scored == W - 10
    assert r.e_mean == pytest.approx(np.mean([e[sel[k], k + 10] for k in range(W - 10)]))


def test_simulate_matches_the_numpy_reference_with_variance_and_cost():
    tab = _table()
    for a, b, g in [(1.0, 3.0, 0.005), (0.5, 1.0, 0.002), (2.0, 0.0, 0.01)]:
        np.testing.assert_array_equal(simulate(tab, C, a, b, g, ado=ARGMIN).selected, _reference_selection(tab, a, b, g))


def test_sweep_front_is_non_dominated_and_dominates_the_rest():
    grid = {"alpha": (0.25, 1.0, 4.0), "beta": (0.0, 3.0), "gamma": (0.0, 0.002, 0.005, 0.02, 1.0)}
    res = sweep(_table(lag=5), C, grid)
    rows = res["rows"]
    assert len(rows) == 3 * 2 * 5
    assert [(r["alpha"], r["beta"], r["gamma"]) for r in rows] == list(itertools.product(*grid.values()))
    pts = [(r["e_mean"], r["C_mean"]) for r in rows]

    def dominates(p, q):
        return p[0] <= q[0] and p[1] <= q[1] and (p[0] < q[0] or p[1] < q[1])

    for i, r in enumerate(rows):  # brute force: on the front iff no row dominates it
        assert r["pareto"] == (not any(dominates(pts[j], pts[i]) for j in range(len(rows)))), i
    assert set(res["pareto"]) == {i for i, r in enumerate(rows) if r["pareto"]}
    assert [rows[i]["C_mean"] for i in res["pareto"]] == sorted(rows[i]["C_mean"] for i in res["pareto"])
    assert res["knee"] in res["pareto"]
    # M1 alone and M3 alone, scored on the driven windows 5..199
    assert res["fixed"]["m3"] == {"e_mean": pytest.approx(0.1), "C_mean": 17.4}
    assert res["fixed"]["m1"]["e_mean"] == pytest.approx((95 * 0.05 + 100 * 0.5) / 195)
    table = pareto_table(res, {"alpha": 1.0, "beta": 3.0, "gamma": 0.005})
    assert "knee" in table and "defaults" in table and "m3 alone" in table


def test_pareto_front_and_knee_by_hand():
    pts = np.array([[1.0, 0.0], [0.4, 0.4], [0.0, 1.0], [0.5, 0.5], [0.4, 0.4], [np.nan, 0.0], [1.0, 0.1]])
    # (0.5, 0.5) and (1.0, 0.1) are dominated; the equal pair is kept; NaN is never on the front
    np.testing.assert_array_equal(pareto_front(pts), [True, True, True, False, True, False, False])
    rows = [{"e_mean": e, "C_mean": c} for e, c in pts]
    # scaled over the front both axes are already [0, 1]: distances 1, hypot(0.4, 0.4) = 0.566, 1
    assert knee(rows, [0, 1, 2, 4]) == 1
    assert knee(rows, []) is None


def test_applied_commands_average_the_held_command_over_each_cycle():
    ts = np.array([0.0, 0.02, 0.04])
    tu = np.array([0.005, 0.025])
    u = np.array([[1.0, 0.1], [2.0, 0.2]])
    got = applied_commands(ts, tu, u)
    # cycle 0: standstill 5 ms, u1 15 ms -> 0.75 u1; cycle 1: u1 5 ms, u2 15 ms -> 0.25 u1 + 0.75 u2;
    # the last record: the command in effect at its time, u2
    np.testing.assert_allclose(got, [[0.75, 0.075], [1.75, 0.175], [2.0, 0.2]], rtol=1e-12)


def test_bad_input_names_the_field():
    with pytest.raises(ValueError, match="C has no inference time"):
        simulate(_table(), {"m1": 1.0}, 1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="eta"):
        simulate(_table(), C, 1.0, 0.0, 0.0, eta=0.0)
    with pytest.raises(ValueError, match="grid\\['beta'\\]"):
        sweep(_table(), C, {"alpha": (1.0,), "gamma": (0.0,)})
    with pytest.raises(ValueError, match="lag"):
        ErrorTable.from_cycles({"m1": [0.1]}, lag=-1)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A 3 s drive on the flat course with 16 samples (the CLI, CPU)."""
    from ado_warp.cli import main

    out = tmp_path_factory.mktemp("sim")
    rc = main(["sim", "--course", "flat", "--samples", "16", "--max-time", "3", "--device", "cpu",
               "--no-progress", "--out", str(out)])
    assert rc in (0, 1)  # goal reached or timed out: either way a log
    return out / "run.mcap"


def test_replay_errors_of_a_recorded_drive_are_finite(tiny_run, tmp_path):
    # a 3 s drive holds no 4.5 s window: replay 10-step (1.5 s) windows
    cfg = replace_in(config_from_run(tiny_run), "ado", window_steps=10)
    tab = replay_errors(tiny_run, cfg, ["m1"], device="cpu", stride=10)
    assert tab.terrain == "course" and tab.models == ("m1",)
    assert len(tab) >= 5
    assert np.isfinite(tab.e).all() and (tab.e >= 0).all()
    assert (np.diff(tab.t0) == pytest.approx(10 * 0.02, abs=1e-6))  # one window every 10 cycles of 50 Hz
    # a window is known once its last boundary is recorded, and the driven window starts then
    assert (tab.t_known >= tab.t0 + 1.5 - 1e-9).all()
    d = tab.drive >= 0
    assert (tab.t0[tab.drive[d]] >= tab.t_known[d] - 1e-9).all()
    res = sweep(tab, {"m1": 2.7}, {"alpha": (1.0,), "beta": (0.0,), "gamma": (0.01,)})
    paths = write_outputs(res, tmp_path, defaults={"alpha": 1.0, "beta": 0.0, "gamma": 0.01})
    assert json.loads(paths["json"].read_text())["rows"][0]["share_m1"] in (1.0, None)
    assert paths["csv"].read_text().splitlines()[0].startswith("alpha,beta,gamma,switch_margin,e_mean,C_mean")
    assert paths["png"].stat().st_size > 0
    with pytest.raises(ValueError, match="stride"):
        replay_errors(tiny_run, cfg, ["m1"], device="cpu", stride=0)
    with pytest.raises(ValueError, match="shorter than one window"):
        replay_errors(tiny_run, config_from_run(tiny_run), ["m1"], device="cpu")


def test_sweep_script_runs_on_a_recorded_drive(tmp_path, capsys):
    """The README's command, small: a 6 s drive of the default course (16 samples, one 4.5 s window
    fits), then scripts/sweep_ado.py over m1 alone on a one-point grid writes its three outputs."""
    from ado_warp.cli import main

    run = tmp_path / "drive"
    assert main(["sim", "--samples", "16", "--max-time", "6", "--device", "cpu", "--no-progress", "--out", str(run)]) in (0, 1)
    script = load_script("scripts/sweep_ado.py")
    out = tmp_path / "sweep"
    rc = script.main(["--run", str(run / "run.mcap"), "--models", "m1", "--stride", "25", "--alpha", "1", "--beta", "0",
                      "--gamma", "0.01", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert {p.name for p in out.iterdir()} >= {"sweep.csv", "sweep.json", "sweep_pareto.png"}
    assert script.main(["--run", str(tmp_path / "missing.mcap")]) == 2


def test_sweep_pools_several_drives_over_their_decisions():
    # drive A: m2 is better by 0.1 on every window; drive B: the models are equal
    a = ErrorTable.from_cycles({"m1": [0.3] * 40, "m2": [0.2] * 40})
    b = ErrorTable.from_cycles({"m1": [0.1] * 20, "m2": [0.1] * 20})
    grid = {"alpha": (1.0,), "beta": (0.0,), "gamma": (0.0, 1.0)}
    one = [sweep(t, {"m1": 1.0, "m2": 2.0}, grid) for t in (a, b)]
    both = sweep([a, b], {"m1": 1.0, "m2": 2.0}, grid)
    assert both["drives"] == 2
    for i, row in enumerate(both["rows"]):
        ra, rb = one[0]["rows"][i], one[1]["rows"][i]
        assert row["scored"] == ra["scored"] + rb["scored"]
        # pooled over decisions: (e_A n_A + e_B n_B) / (n_A + n_B)
        want = (ra["e_mean"] * ra["scored"] + rb["e_mean"] * rb["scored"]) / (ra["scored"] + rb["scored"])
        assert row["e_mean"] == pytest.approx(want, rel=1e-12)
        assert row["switches"] == ra["switches"] + rb["switches"]
    # the fixed models pool their windows too: m1 alone (0.3 x 40 + 0.1 x 20) / 60
    assert both["fixed"]["m1"]["e_mean"] == pytest.approx((0.3 * 40 + 0.1 * 20) / 60, rel=1e-12)
    with pytest.raises(ValueError, match="different model libraries"):
        sweep([a, ErrorTable.from_cycles({"m1": [0.1], "m3": [0.1]})], {"m1": 1.0, "m2": 2.0, "m3": 3.0}, grid)
