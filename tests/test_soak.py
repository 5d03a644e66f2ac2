"""The soak of the control cycle (``ado_warp.soak``, ``scripts/soak.py``) and the stack faults it found.

Short CPU soaks with small K: every fault kind is forced by a fixed schedule, the counts are
checked against the schedule, and a stack broken on purpose must be counted as failing.
"""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ado_warp import soak as soak_mod
from ado_warp.config import make_config
from ado_warp.models.m1 import M1
from ado_warp.soak import EXPECTED_ERRORS, FAULT_KINDS, SoakReport, error_names_input, soak
from ado_warp.stack import ControlStack
from ado_warp.state import NX, STATE_NAMES, X
from ado_warp.terrain import TerrainMap
from script_loader import load_script

ROOT = Path(__file__).resolve().parents[1]
K = 16
SCHEDULE_CYCLES = 300


def _schedule() -> dict[int, str]:
    """Each fault kind 4 times, 12 cycles apart (a dropped frame is due within 5 cycles at 10 Hz of 50 Hz)."""
    kinds = [FAULT_KINDS[i % len(FAULT_KINDS)] for i in range(4 * len(FAULT_KINDS))]
    return {12 * (i + 1): k for i, k in enumerate(kinds)}


@pytest.fixture(scope="module")
def scheduled():
    return soak("m1", SCHEDULE_CYCLES, device="cpu", samples=K, seed=0, progress=False, schedule=_schedule())


def test_a_short_soak_with_every_fault_gives_finite_commands_or_named_errors(scheduled):
    rep = scheduled
    assert rep.cycles == SCHEDULE_CYCLES and rep.samples == K and rep.device == "cpu" and rep.fault_rate == 0.0
    assert rep.faults == {k: 4 for k in FAULT_KINDS}  # the schedule: 24 faults, each kind 4 times
    assert rep.nonfinite_commands == 0 and rep.unexpected == {"count": 0, "examples": []}, rep.unexpected
    assert rep.ok and rep.failures == 0
    # every cycle gave a command or an expected error; the four non-finite states were refused,
    # each naming its field
    raised = sum(e["count"] for e in rep.errors.values())
    assert rep.commands + raised == SCHEDULE_CYCLES
    assert set(rep.errors) <= {t.__name__ for t in EXPECTED_ERRORS}
    assert rep.errors["ValueError"]["by_fault"] == {"nonfinite_state": 4}
    # a clean cycle or a map fault never raised (the absurd states may: "no usable rollout from state x = ...")
    assert all(set(e["by_fault"]) <= {"nonfinite_state", "absurd_state"} for e in rep.errors.values()), rep.errors
    assert re.fullmatch(rf"state\.({'|'.join(STATE_NAMES)}) = (nan|inf|-inf) is not finite", rep.errors["ValueError"]["example"])
    # 300 cycles at 50 Hz with frames at 10 Hz: 60 depth frames integrated, 4 of them dropped
    assert rep.frames == 60
    assert set(rep.latency_ms) == {"p50", "p99", "p99.9", "max", "mean"}
    assert rep.latency_ms["p50"] <= rep.latency_ms["p99"] <= rep.latency_ms["p99.9"] <= rep.latency_ms["max"]
    for when in ("start", "end"):
        m = rep.memory[when]
        assert m["host_rss_mb"] > 0 and m["device_pool_mb"] is None and m["device_used_mb"] is None  # CPU: host only
    assert len(rep.memory["samples"]) == soak_mod.MEMORY_SAMPLES - 1  # cycles 15, 30, ..., 285


@pytest.mark.parametrize("model", ["m2", "m3"])
def test_the_learned_models_take_every_fault_too(model):
    kinds = FAULT_KINDS * 2
    schedule = {8 * (i + 1): k for i, k in enumerate(kinds)}  # cycles 8..96, each kind twice
    rep = soak(model, 110, device="cpu", samples=K, seed=1, progress=False, schedule=schedule)
    assert rep.faults == {k: 2 for k in FAULT_KINDS}
    assert rep.ok, rep.unexpected
    assert rep.errors["ValueError"]["by_fault"] == {"nonfinite_state": 2}
    assert all(set(e["by_fault"]) <= {"nonfinite_state", "absurd_state"} for e in rep.errors.values()), rep.errors


def test_random_faults_are_seeded_and_counted():
    a = soak("m1", 150, device="cpu", samples=K, seed=3, fault_rate=0.3, progress=False)
    b = soak("m1", 150, device="cpu", samples=K, seed=3, fault_rate=0.3, progress=False)
    assert a.faults == b.faults and a.commands == b.commands and a.errors.keys() == b.errors.keys()
    # about 0.3 * 149 = 45 faults drawn (a dropped frame counts once its frame is due)
    assert 25 <= sum(a.faults.values()) <= 65, a.faults
    assert a.ok, a.unexpected


def test_the_report_round_trips_through_json(scheduled):
    text = scheduled.to_json()
    back = SoakReport.from_json(text)
    assert back == scheduled
    d = json.loads(text)
    assert d["ok"] is True and d["failures"] == 0 and d["faults"]["empty_map"] == 4
    table = scheduled.table()
    for label in ("commands issued", "non-finite commands", "step latency p50/p99/p99.9/max", "host RSS start / end", "result"):
        assert label in table


def test_a_stack_that_returns_nan_commands_or_crashes_is_counted_as_failing(monkeypatch, tmp_path):
    step = ControlStack.step

    def broken(self, t, state, depth_points=None, rgb=None):
        out = step(self, t, state, depth_points, rgb)
        if self.cycles % 10 == 0:  # cycles 10, 20, ..., 60 of 60: 6 NaN commands
            out.command = np.array([np.nan, 0.0])
        if self.cycles == 25:
            raise IndexError("deep in a kernel")
        return out

    monkeypatch.setattr(soak_mod.ControlStack, "step", broken)
    rep = soak("m1", 60, device="cpu", samples=K, fault_rate=0.0, progress=False)
    assert rep.nonfinite_commands == 6 and rep.unexpected["count"] == 1
    assert rep.failures == 7 and not rep.ok
    assert {"cycle": 24, "fault": "", "type": "IndexError", "message": "deep in a kernel"} in rep.unexpected["examples"]
    assert "FAILED (7 failures)" in rep.table()
    # and the CLI's exit code says so
    cli = load_script("scripts/soak.py")
    out = tmp_path / "cli"
    assert cli.main(["--cycles", "30", "--samples", str(K), "--device", "cpu", "--no-progress", "--out", str(out)]) == 1
    assert not SoakReport.from_json((out / "soak-m1.json").read_text()).ok


def test_an_error_in_a_cycle_without_a_fault_keeps_the_last_fault_and_the_state(monkeypatch):
    """An expected error raised in a cycle with no fault keeps, for up to 5 of them, the last fault
    injected before it, how many cycles before, and the state handed to the stack."""
    step = ControlStack.step
    seen = {}
    calls = [0]

    def failing(self, t, state, depth_points=None, rgb=None):
        c, calls[0] = calls[0], calls[0] + 1  # the soak's cycle
        if c in (13, 14):
            seen[c] = np.array(state)
            raise FloatingPointError(f"no sample of model m1 had a usable rollout from state x = {state[X]:.6g} m")
        return step(self, t, state, depth_points, rgb)

    monkeypatch.setattr(soak_mod.ControlStack, "step", failing)
    rep = soak("m1", 20, device="cpu", samples=K, progress=False, schedule={10: "map_hole"})
    e = rep.errors["FloatingPointError"]
    assert e["count"] == 2 and e["by_fault"] == {"none": 2} and rep.ok
    assert [(u["cycle"], u["last_fault"], u["cycles_since"]) for u in e["unfaulted"]] == [(13, "map_hole", 3), (14, "map_hole", 4)]
    np.testing.assert_array_equal(e["unfaulted"][0]["state"], seen[13])
    assert "cycle 13, 3 cycles after map_hole: no sample of model m1" in rep.table()
    assert SoakReport.from_json(rep.to_json()).errors == rep.errors


def test_an_error_that_names_no_input_is_not_expected():
    assert error_names_input(ValueError("state.x = nan is not finite"), "nonfinite_state", "x")
    assert not error_names_input(ValueError("state.y = nan is not finite"), "nonfinite_state", "x")  # the wrong field
    assert not error_names_input(ValueError("cannot convert float NaN to integer"), "nonfinite_state", "x")
    assert error_names_input(ValueError("terrain map is empty: all 65536 cells are unknown"), "empty_map", "")
    assert not error_names_input(ValueError("math domain error"), "", "")


def test_the_cli_runs_small_and_writes_its_outputs(tmp_path):
    out = tmp_path / "soak"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "soak.py"), "--model", "m1", "--cycles", "40", "--samples",
                        str(K), "--device", "cpu", "--seed", "2", "--fault-rate", "0.2", "--out", str(out), "--no-progress"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = SoakReport.from_json((out / "soak-m1.json").read_text())
    assert rep.cycles == 40 and rep.model == "m1" and rep.samples == K and rep.ok
    assert (out / "soak-m1.txt").read_text().strip() == rep.table()
    assert "commands issued" in r.stdout


@pytest.mark.parametrize("args", [["--model", "m4"], ["--cycles", "0"], ["--fault-rate", "1.5"], ["--samples", "1"],
                                  ["--device", "nodevice"], ["--cycles", "many"]])
def test_the_cli_refuses_bad_options_with_exit_code_2(tmp_path, args):
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "soak.py"), "--out", str(tmp_path / "o"), "--no-progress", *args],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2, (r.stdout[-500:], r.stderr[-500:])
    assert args[0] in r.stderr


# ----------------------------------------------------------------- stack faults the soak found


def _stack(known: bool):
    cfg = make_config(mppi={"samples": K})
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), device="cpu")
    flat = (lambda x, y: np.zeros_like(x)) if known else None
    stack = ControlStack(cfg, [M1(cfg.vehicle, dt=cfg.mppi.dt, device="cpu")], terrain,
                         route=np.array([(0.0, 0.0), (3.0, 0.0)]), known_heights=flat)
    return stack, terrain


def _plane_points():
    g = np.linspace(-2.0, 2.0, 41)
    X_, Y_ = np.meshgrid(g, g)
    return np.column_stack([X_.ravel(), Y_.ravel(), np.zeros(X_.size)])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("known", [True, False])
def test_a_non_finite_position_is_refused_by_name_before_it_reaches_the_map(bad, known):
    # Before the fix the map update ran first: recentre() raised "cannot convert float NaN to
    # integer" (ValueError naming nothing) or, for inf, an OverflowError.
    stack, terrain = _stack(known)
    s = np.zeros(NX)
    stack.step(0.0, s, None if known else _plane_points())
    before = terrain.heights_numpy()
    s_bad = s.copy()
    s_bad[X] = bad
    t = stack.camera_period  # a depth frame is due on the camera map
    with pytest.raises(ValueError, match=rf"state\.x = {re.escape(str(bad))} is not finite"):
        stack.step(t, s_bad, None if known else _plane_points())
    np.testing.assert_array_equal(terrain.heights_numpy(), before)  # the map was not touched
    out = stack.step(t, s, None if known else _plane_points())  # and the stack goes on
    assert np.all(np.isfinite(out.command))


def test_the_stack_on_cpu_goes_on_after_a_cycle_that_raised_after_staging():
    # A cycle that raised after staging its predecessor's record (here: depth points of the wrong
    # shape) left the record unlaunched; before the fix the next cycle's catch-up called
    # wp.get_stream("cpu") and raised RuntimeError, and so did every cycle after it.
    stack, _ = _stack(known=False)
    s = np.zeros(NX)
    stack.step(0.0, s, _plane_points())
    stack.step(0.02, s)
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        stack.step(stack.camera_period, s, np.zeros((5, 2)))
    for c in range(3):
        out = stack.step(stack.camera_period + 0.02 * c, s, _plane_points() if c == 0 else None)
        assert np.all(np.isfinite(out.command))
    stack.flush()
    # records of every cycle but the raising one, in order, on the host and on the device
    h = stack.history
    t = stack.camera_period
    expect = [0.0, 0.02, t, t + 0.02, t + 0.04]
    np.testing.assert_allclose(h.times(), expect)
    np.testing.assert_allclose(h.t.numpy()[h.order()], expect)
