"""Orchestrator: EMA and J arithmetic against hand-computed values, the tie rule, overrun and exclusion
fallbacks, latency sources, save/load and its errors."""

import dataclasses
import json
import math

import numpy as np
import pytest

from ado_warp.config import AdoConfig
from ado_warp.history import History
from ado_warp.orchestrator import LATENCY_PROFILES, CompetenceFileError, NoModelAvailable, Orchestrator
from ado_warp.state import NU, NX, X

LIB = ("m1", "m2", "m3")


def cfg(**kw):
    return dataclasses.replace(AdoConfig(), **kw)


def test_ema_hand_computed():
    o = Orchestrator(LIB, cfg(eta=0.05))
    assert o.update("m1", [0.5, 0.4]) == 2
    # window 1: E = 0.95 * 0 + 0.05 * 0.5 = 0.025;  V = 0.95 * 0 + 0.05 * (0.5 - 0.025)^2 = 0.05 * 0.225625 = 0.01128125
    # window 2: E = 0.95 * 0.025 + 0.05 * 0.4 = 0.04375
    #           V = 0.95 * 0.01128125 + 0.05 * (0.4 - 0.04375)^2 = 0.0107171875 + 0.05 * 0.1269140625 = 0.017062890625
    c = o.competence()
    np.testing.assert_allclose(c["E"][:, 0], [0.04375, 0.0, 0.0], rtol=1e-14)
    np.testing.assert_allclose(c["V"][:, 0], [0.017062890625, 0.0, 0.0], rtol=1e-14)
    assert c["evidence"][:, 0].tolist() == [2.0, 0.0, 0.0]  # two windows of weight 1
    assert all(isinstance(a, np.ndarray) and a.dtype == np.float64 for a in (o.E, o.V, o.C, o.evidence))


def test_ema_per_cluster_hand_computed():
    o = Orchestrator(LIB, cfg(eta=0.5, initial_error=0.2, cluster_eta=0.0), clusters=2)  # the paper's single rate
    o.update("m2", [1.0, 0.0], weights=[[1.0, 0.0], [0.5, 0.5]])
    # cluster 0: w1 g = 0.5 * 1 = 0.5:  E = 0.5 * 0.2 + 0.5 * 1 = 0.6;   V = 0.5 * 0 + 0.5 * (1 - 0.6)^2 = 0.08
    #            w2 g = 0.5 * 0.5 = 0.25: E = 0.75 * 0.6 + 0.25 * 0 = 0.45; V = 0.75 * 0.08 + 0.25 * 0.45^2 = 0.06 + 0.050625 = 0.110625
    # cluster 1: w1 g = 0 (unchanged);  w2 g = 0.25: E = 0.75 * 0.2 = 0.15; V = 0.25 * 0.15^2 = 0.005625
    c = o.competence()
    np.testing.assert_allclose(c["E"][1], [0.45, 0.15], rtol=1e-14)
    np.testing.assert_allclose(c["V"][1], [0.110625, 0.005625], rtol=1e-14)
    np.testing.assert_allclose(c["evidence"][1], [1.5, 0.5])  # summed P: 1 + 0.5 and 0 + 0.5
    np.testing.assert_allclose(c["E"][[0, 2]], 0.2)  # other models untouched
    with pytest.raises(ValueError, match=r"weights has shape \(2, 3\), expected \(W, K\) = \(2, 2\)"):
        o.update("m2", [1.0, 0.0], weights=np.full((2, 3), 0.3))
    with pytest.raises(ValueError, match=r"weights must lie in \[0, 1\]"):
        o.update("m2", [1.0], weights=[[-0.5, 1.5]])
    with pytest.raises(ValueError, match=r"model 'm4' is not in the library \['m1', 'm2', 'm3'\]"):
        o.update("m4", [1.0])


def test_non_finite_error_never_changes_e_or_v():
    o = Orchestrator(LIB, cfg(initial_error=0.3, initial_variance=0.01, cluster_eta=0.0), clusters=2)
    before = o.competence()
    assert o.update("m3", [np.nan, np.inf, -np.inf]) == 0
    assert o.update("m3", [0.5], weights=[[np.nan, 1.0]]) == 0  # responsibilities not finite
    after = o.competence()
    for k in ("E", "V", "evidence"):
        np.testing.assert_array_equal(after[k], before[k])
    assert o.skipped.tolist() == [0, 0, 4]
    # mixed: only the finite one counts (eta = 0.05: E = 0.95 * 0.3 + 0.05 * 0.5 = 0.31)
    assert o.update("m3", [np.nan, 0.5]) == 1
    np.testing.assert_allclose(o.competence()["E"][2], 0.31, rtol=1e-14)
    assert o.skipped.tolist() == [0, 0, 5]


def test_scores_hand_computed():
    o = Orchestrator(LIB, cfg(alpha=1.0, beta=2.0, gamma=0.01, latency_profile="orin_nx", eta=1.0, initial_error=0.0,
                         cluster_prior=0.0), clusters=2)  # Eq. 3 as written
    # eta = 1 sets E = e and V = 0 in the clusters with weight 1
    o.update("m1", [0.4], weights=[[1.0, 0.0]])
    o.update("m1", [0.6], weights=[[0.0, 1.0]])
    o.V[:] = np.array([[0.01, 0.03], [0.0, 0.0], [0.0, 0.0]])
    # J_m1 = sum_k p_k (a E_k + b V_k) + g C = 0.25 (0.4 + 0.02) + 0.75 (0.6 + 0.06) + 0.01 * 2.70
    #      = 0.105 + 0.495 + 0.027 = 0.627;  J_m2 = 0.01 * 12.5 = 0.125;  J_m3 = 0.01 * 17.4 = 0.174
    # p_future (1, 3) is normalised to (0.25, 0.75)
    np.testing.assert_allclose(o.scores([1.0, 3.0]), [0.627, 0.125, 0.174], rtol=1e-12)
    # no p_future: uniform, J_m1 = 0.5 (0.42) + 0.5 (0.66) + 0.027 = 0.567
    np.testing.assert_allclose(o.scores()[0], 0.567, rtol=1e-12)
    assert o.select([1.0, 3.0])[0] == "m2"
    with pytest.raises(ValueError, match="p_future"):
        o.scores([0.0, 0.0])


def test_initial_choice_is_the_fastest_and_select_is_the_argmin():
    o = Orchestrator(LIB, cfg(latency_profile="orin_nx", budget_ms=100.0))
    # before any evidence E = V = 0, so J = gamma C and the fastest model wins
    name, why = o.select()
    assert name == "m1" and "argmin J" in why
    o.E[:] = np.array([[0.5], [0.3], [0.1]])
    # J = E + 0.01 C: m1 0.5 + 0.027 = 0.527, m2 0.3 + 0.125 = 0.425, m3 0.1 + 0.174 = 0.274
    assert o.select()[0] == "m3" and o.active == "m3"
    np.testing.assert_allclose(o.scores(), [0.527, 0.425, 0.274], rtol=1e-12)


def test_tie_rule_lower_c_then_library_order():
    o = Orchestrator(LIB, cfg(gamma=0.01))
    for m, ms in zip(LIB, (10.0, 5.0, 5.0)):
        o.record_latency(m, ms)
    # equal J: E_m1 + 0.01 * 10 = 0.2 + 0.1 = 0.3; E_m2 + 0.01 * 5 = 0.25 + 0.05 = 0.3; m3 the same as m2
    o.E[:] = np.array([[0.2], [0.25], [0.25]])
    name, why = o.select()
    assert name == "m2" and "tie" in why  # m1 has the higher C; m2 before m3 in library order
    o2 = Orchestrator(LIB, cfg())
    for m in LIB:
        o2.record_latency(m, 5.0)
    assert o2.select()[0] == "m1"  # everything equal: library order


def test_overrun_switches_to_the_fastest_model_within_budget():
    o = Orchestrator(LIB, cfg(budget_ms=20.0, gamma=0.001))
    for m, ms in zip(LIB, (3.0, 25.0, 12.0)):
        o.record_latency(m, ms)
    # m2 has the lowest J (E 0.1 + 0.025 = 0.125 vs m1 0.9 + 0.003, m3 0.5 + 0.012), but its 25 ms overrun
    # the 20 ms budget: the fastest model within the budget is m1 (3 ms), not the next best J (m3)
    o.E[:] = np.array([[0.9], [0.1], [0.5]])
    name, why = o.select()
    assert name == "m1" and why.startswith("overrun: m2 C = 25 ms > budget 20 ms")
    # the budget met by none: the fastest of all
    o3 = Orchestrator(LIB, cfg(budget_ms=1.0))
    for m, ms in zip(LIB, (3.0, 25.0, 12.0)):
        o3.record_latency(m, ms)
    o3.E[:] = np.array([[0.9], [0.1], [0.5]])
    name, why = o3.select()
    assert name == "m1" and "no model meets the budget" in why


def test_exclusion_falls_back_to_m1_for_that_cycle():
    o = Orchestrator(LIB, cfg(latency_profile="orin_nx"))
    o.E[:] = np.array([[0.9], [0.5], [0.1]])
    o.begin_cycle()
    assert o.select()[0] == "m3"
    o.exclude("m3", "returned non-finite states")
    name, why = o.select()
    assert name == "m1" and why.startswith("m3 excluded (returned non-finite states); fallback: m1 (J: m1 0.927")
    o.begin_cycle()  # the next cycle: m3 is back
    assert o.select()[0] == "m3" and o.excluded == {}
    o.exclude("m3", "raised")
    o.exclude("m1", "raised")
    assert o.select()[0] == "m2"  # M1 excluded too: the fastest one left
    o.exclude("m2", "raised")
    with pytest.raises(NoModelAvailable, match="every model is excluded"):
        o.select()


def test_latency_sources():
    o = Orchestrator(LIB, cfg(latency_eta=0.1))
    o.record_latency("m1", 4.0)
    with pytest.raises(RuntimeError, match=r"no inference time for model\(s\) \['m2', 'm3'\]"):
        o.select()
    o.record_latency("m1", 2.0)
    o.record_latency("m1", float("nan"))
    # first timing sets C = 4.0; then C = 0.9 * 4.0 + 0.1 * 2.0 = 3.8; the NaN is skipped
    np.testing.assert_allclose(o.C[0], 3.8, rtol=1e-14)
    assert o.latency_counts.tolist() == [2, 0, 0] and o.latency_skipped.tolist() == [1, 0, 0]
    p = Orchestrator(LIB, cfg(latency_profile="orin_nx"))
    p.record_latency("m3", 0.5)  # a big GPU's timing: kept for the logs, C stays the platform's
    np.testing.assert_allclose(p.C, [2.70, 12.5, 17.4])
    assert p.measured_ms[2] == 0.5
    assert LATENCY_PROFILES["orin_nx"] == {"m1": 2.70, "m2": 12.5, "m3": 17.4}
    with pytest.raises(ValueError, match=r"ado.latency_profile = 'tx2': known: \['measured', 'orin_nx'\]"):
        Orchestrator(LIB, cfg(latency_profile="tx2"))
    with pytest.raises(ValueError, match=r"has no latency for model\(s\) \['m4'\]"):
        Orchestrator(("m1", "m4"), cfg(latency_profile="orin_nx"))


def test_inactive_models_are_due_at_the_lower_rate():
    o = Orchestrator(LIB, cfg(inactive_rate_hz=5.0))
    assert o.due(0.0, active="m2") == ["m1", "m2", "m3"]
    # 0.02 s later only the active model; 0.2 s (1 / 5 Hz) after their last evaluation the others again
    assert o.due(0.02, active="m2") == ["m2"]
    assert o.due(0.18, active="m2") == ["m2"]
    assert o.due(0.20, active="m2") == ["m1", "m2", "m3"]


def test_windows_from_history_scored_update_competence(device):
    # a model that predicts every state 0.1 m off in x has e = 0.1 (the discount weights sum to 1)
    import warp as wp

    from ado_warp.replay import WindowScorer

    h = History(64, device=device)
    for c in range(40):
        s = np.zeros(NX)
        s[X] = 0.02 * c
        h.append(0.02 * c, s, np.zeros(NU), 0, 1.0)
    win = h.windows(3, 0.15, 4)
    assert win.valid.numpy().all()
    pred = win.truth.numpy().copy()
    pred[..., X] += 0.1

    class Preset:  # "predicts" the preset states
        name = "m2"

        def __init__(self):
            self.pred = wp.array(pred, dtype=wp.float32, device=device)

        def rollout(self, x0, controls, terrain, out):
            wp.copy(out, self.pred)

    model = Preset()
    scorer = WindowScorer(model, 4, 3, 0.9, device=device)
    o = Orchestrator(LIB, cfg(eta=1.0))
    _, e = scorer.run(win.x0, win.controls, None, win.truth)
    np.testing.assert_allclose(e.numpy(), 0.1, rtol=1e-6)
    assert o.update("m2", e) == 4
    np.testing.assert_allclose(o.competence()["E"][1, 0], 0.1, rtol=1e-6)
    pred[0] = np.nan  # a diverged rollout is skipped
    model.pred.assign(pred)
    _, e = scorer.run(win.x0, win.controls, None, win.truth)
    assert o.update("m2", e) == 3 and o.skipped[1] == 1
    with pytest.raises(ValueError, match="scorer holds 1 to 4 windows"):
        scorer.run(wp.zeros((5, NX), dtype=wp.float32, device=device), win.controls, None)


def test_save_load_round_trip(tmp_path):
    o = Orchestrator(LIB, cfg(), clusters=2)
    o.update("m1", [0.3, 0.2], weights=[[0.9, 0.1], [0.2, 0.8]])
    o.update("m3", [0.1], weights=[[0.5, 0.5]])
    path = o.save(tmp_path / "competence.json")
    back = Orchestrator.load(path, LIB, cfg())
    for k in ("E", "V", "evidence"):
        np.testing.assert_array_equal(back.competence()[k], o.competence()[k])
    assert back.clusters == 2
    # another library order: rows follow the library
    re = Orchestrator.load(path, ("m3", "m1", "m2"), cfg())
    np.testing.assert_array_equal(re.competence()["E"], o.competence()["E"][[2, 0, 1]])


def _corrupt(data, key, value):
    d = dict(data)
    if value is KeyError:
        del d[key]
    else:
        d[key] = value
    return d


@pytest.mark.parametrize(
    "key,value,match",
    [
        ("E", KeyError, "missing field 'E'"),
        ("models", ["m1", "m2"], r"the file holds models \['m1', 'm2'\], the library is \['m1', 'm2', 'm3'\]"),
        ("models", ["m1", "m2", "m4"], r"the file holds models \['m1', 'm2', 'm4'\]"),
        ("E", [[0.1], [0.2]], r"field 'E' has shape \(2, 1\), expected \(models, clusters\) = \(3, 1\)"),
        ("V", [[0.1], [-0.2], [0.0]], "field 'V' holds non-finite or negative values"),
        ("E", [["a"], [0.2], [0.1]], "field 'E': expected a 3 x 1 array"),
        ("evidence", [[1.5], [-1.0], [0]], "field 'evidence' holds non-finite or negative values"),
        ("lam", 0.8, r"field 'lam' = 0.8, but ado.lam = 0.9"),
        ("window_steps", 20, r"field 'window_steps' = 20, but ado.window_steps = 30"),
        ("format", "something", "field 'format'"),
        ("version", 7, "field 'version' = 7"),
        ("clusters", 0, "field 'clusters' = 0"),
    ],
)
def test_corrupt_or_mismatched_file_is_named(tmp_path, key, value, match):
    path = Orchestrator(LIB, cfg()).save(tmp_path / "c.json")
    data = _corrupt(json.loads(path.read_text()), key, value)
    path.write_text(json.dumps(data))
    with pytest.raises(CompetenceFileError, match=match):
        Orchestrator.load(path, LIB, cfg())


def test_unreadable_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="competence file not found"):
        Orchestrator.load(tmp_path / "none.json", LIB)
    p = tmp_path / "bad.json"
    p.write_text('{"format": "ado-warp comp')
    with pytest.raises(CompetenceFileError, match="not a valid JSON competence file"):
        Orchestrator.load(p, LIB)
    p.write_text("[1, 2]")
    with pytest.raises(CompetenceFileError, match="expected a JSON object, got list"):
        Orchestrator.load(p, LIB)
    good = json.loads(Orchestrator(LIB, cfg()).save(tmp_path / "g.json").read_text())
    p.write_text(json.dumps(good).replace("0.0", "NaN", 1))  # json.loads accepts NaN: still refused
    with pytest.raises(CompetenceFileError, match="non-finite"):
        Orchestrator.load(p, LIB)


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="names must be unique"):
        Orchestrator(("m1", "m1"))
    with pytest.raises(ValueError, match="non-empty list"):
        Orchestrator(())
    with pytest.raises(ValueError, match="clusters = 0"):
        Orchestrator(LIB, clusters=0)
    assert math.isnan(Orchestrator(LIB).C[0])  # measured: unknown until timed


def test_hysteresis_keeps_the_active_model_within_the_margin():
    # orin_nx C = 2.70 / 12.5 / 17.4 ms, gamma = 0.01: gamma C = 0.027 / 0.125 / 0.174
    o = Orchestrator(LIB, cfg(latency_profile="orin_nx", gamma=0.01, switch_margin=0.1))
    assert o.select()[0] == "m1"  # E = 0: J = C alone
    # E = 0.2 / 0.09 / 0.5: J = 0.227 / 0.215 / 0.674; m1 stays: 0.227 <= 0.215 + 0.1 * 0.215 = 0.2365
    o.E[:] = [[0.2], [0.09], [0.5]]
    name, why = o.select()
    assert name == "m1" and why.startswith("hysteresis: m1")
    # E(m2) = 0.07: J(m2) = 0.195, 0.195 + 0.0195 = 0.2145 < 0.227: switch
    o.E[1, 0] = 0.07
    assert o.select()[0] == "m2"
    # without the margin the first change already switches
    p = Orchestrator(LIB, cfg(latency_profile="orin_nx", gamma=0.01, switch_margin=0.0))
    p.select()
    p.E[:] = [[0.2], [0.09], [0.5]]
    assert p.select()[0] == "m2"
