"""Reactive ADO in the control stack and the closed loop: the history the stack records, a model
that fails (planner cycle or replay) never drives or poisons the competence, compute latency in
the loop, and the reactive choice on the transition course."""

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp

from ado_warp.ado import ReactiveADO
from ado_warp.cli import main
from ado_warp.config import make_config
from ado_warp.courses import flat_course
from ado_warp.mcap_log import commands, states
from ado_warp.models.m1 import M1
from ado_warp.orchestrator import LATENCY_PROFILES, Orchestrator
from ado_warp.sim import run_sim
from ado_warp.stack import ControlStack
from ado_warp.state import NX, VX, X, YAW
from ado_warp.terrain import TerrainMap

GOAL = (4.0, 0.0)


def _flat(X_, Y_):
    return np.zeros_like(X_)


class _Bad:
    """A model under another name: M1's rollout, then NaN states ("nan") or an exception ("raise")."""

    def __init__(self, name, vehicle, dt, mode):
        self._m = M1(vehicle, dt=dt)
        self.name, self.dt, self.sequential, self.mode = name, self._m.dt, self._m.sequential, mode
        self.device = self._m.device
        self.calls = 0

    def rollout(self, x0, controls, terrain, out):
        self.calls += 1
        if self.mode == "raise":
            raise RuntimeError("broken model")
        self._m.rollout(x0, controls, terrain, out)
        out.fill_(math.nan)


def _stack(cfg, models):
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0))
    return ControlStack(cfg, models, terrain, route=np.array([(0.0, 0.0), GOAL]), known_heights=_flat)


def _drive(stack, cycles, dt):
    """Run the stack from rest along +x; the state moves at the commanded speed (NumPy)."""
    state = np.zeros(NX)
    outs, seen = [], []
    for c in range(cycles):
        t = c * dt
        res = stack.step(t, state)
        outs.append(res)
        seen.append((t, state.copy()))
        state = state.copy()
        state[X] += res.command[0] * math.cos(state[YAW]) * dt
        state[VX] = res.command[0]
    return outs, seen


def test_stack_appends_every_executed_cycle_to_its_history():
    cfg = make_config(mppi={"samples": 32})
    stack = _stack(cfg, [M1(cfg.vehicle, dt=cfg.mppi.dt)])
    outs, seen = _drive(stack, 6, 0.02)
    # a cycle's record is appended when the next cycle starts (its applied command is known then)
    assert stack.history.size == 5
    applied = np.array([0.25, -0.1])
    stack.set_applied(applied)  # the driver reports what the car got over the last cycle
    stack.flush()
    h = stack.history
    assert h.size == 6
    order = h.order()
    np.testing.assert_array_equal(h.times(), [t for t, _ in seen])
    np.testing.assert_allclose(h.state.numpy()[order], np.array([s for _, s in seen]), atol=1e-6)
    want_cmd = np.array([o.command for o in outs[:-1]] + [applied])
    np.testing.assert_allclose(h.command.numpy()[order], want_cmd, atol=1e-6)
    assert np.all(h.model.numpy()[order] == 0)
    np.testing.assert_allclose(h.latency.numpy()[order], [o.latency * 1e3 for o in outs], rtol=1e-6)
    assert h.flagged == 0


@pytest.mark.parametrize("mode", ["nan", "raise"])
def test_a_failing_model_is_excluded_m1_drives_and_competence_is_untouched(monkeypatch, mode):
    # the broken model is the fastest, so J (E = V = 0 at the start) picks it every cycle
    monkeypatch.setitem(LATENCY_PROFILES, "test", {"m1": 5.0, "bad": 1.0})
    cfg = make_config(mppi={"samples": 32, "rate_hz": 10.0}, ado={"latency_profile": "test", "window_steps": 3})
    v, dt = cfg.vehicle, cfg.mppi.dt
    # the planner's "bad" returns NaN states (a model that raises cannot be captured in the planner's
    # CUDA graph: that is a start-up error); its replay twin fails in the given mode
    stack = _stack(cfg, [M1(v, dt=dt), _Bad("bad", v, dt, "nan")])
    ref = _stack(cfg, [M1(v, dt=dt)])  # M1 alone: what the fallback must command
    orch = Orchestrator(["m1", "bad"], cfg.ado)
    replay_bad = _Bad("bad", v, dt, mode)
    ado = ReactiveADO(orch, stack, [M1(v, dt=dt), replay_bad])
    stack.chooser = ado
    outs, _ = _drive(stack, 12, 0.1)
    ref_outs, _ = _drive(ref, 12, 0.1)
    for o, r in zip(outs, ref_outs):
        # before its replays fail, the planner cycle of "bad" fails and is rerun with M1; once a
        # replay failed, "bad" is excluded before the choice and M1 is chosen outright
        assert o.model == "m1"
        assert (o.chosen == "bad" and "rerun with m1" in o.fallback) or (o.chosen == "m1" and not o.fallback)
        assert np.all(np.isfinite(o.command))
        # the rerun starts from the warm start of the failed cycle: M1's own command
        np.testing.assert_allclose(o.command, r.command, atol=1e-6)
    assert {o.chosen for o in outs} == {"bad", "m1"}
    # 12 cycles at 10 Hz: windows of 3 x 0.15 s fit from 0.45 s on, so the replays ran
    assert ado.replays["bad"] > 0 and ado.replay_failures == ado.replays["bad"]
    comp = orch.competence()
    assert comp["E"][1, 0] == 0.0 and comp["V"][1, 0] == 0.0 and comp["evidence"][1, 0] == 0.0
    assert comp["evidence"][0, 0] > 0  # M1's windows counted
    assert np.all(stack.history.model.numpy()[stack.history.order()] == 0)  # M1 ran every cycle


def test_replay_models_and_map_on_another_device_are_named():
    cfg = make_config(mppi={"samples": 8}, ado={"window_steps": 3})
    v, dt = cfg.vehicle, cfg.mppi.dt
    stack = _stack(cfg, [M1(v, dt=dt)])
    elsewhere = M1(v, dt=dt)
    elsewhere.device = "cuda:7"
    with pytest.raises(ValueError, match=f"replay_models: m1 is on device cuda:7 but the stack is on {stack.history.device}"):
        ReactiveADO(Orchestrator(["m1"], cfg.ado), stack, [elsewhere])
    with pytest.raises(ValueError, match="replay_terrain is on device cuda:7"):
        ReactiveADO(Orchestrator(["m1"], cfg.ado), stack, [M1(v, dt=dt)],
                    replay_terrain=SimpleNamespace(heights=SimpleNamespace(device="cuda:7")))


def test_compute_latency_holds_the_command_and_slows_the_cycle(monkeypatch, tmp_path):
    monkeypatch.setitem(LATENCY_PROFILES, "test30", {"m1": 30.0})
    cfg = make_config(mppi={"samples": 32}, sim={"max_time": 1.0}, ado={"latency_profile": "test30"})
    res = run_sim(cfg, course=flat_course(size=4.0), device="cpu", out_dir=tmp_path, progress=False)
    ts, _ = states(tmp_path / "run.mcap")
    tc, _ = commands(tmp_path / "run.mcap")
    starts = ts[:-1]  # the last state is the end of the run
    # 30 ms per cycle (15 physics steps of 2 ms) > the 20 ms period: the next cycle waits for it
    np.testing.assert_allclose(np.diff(starts), 0.030, atol=1e-9)
    # each command reaches the car 30 ms after its cycle started
    np.testing.assert_allclose(tc - starts, 0.030, atol=1e-9)
    assert res.cycle_period_ms == pytest.approx(30.0, abs=1e-6)
    assert res.effective_inference_ms == pytest.approx(30.0)
    # 1 s of sim time at one cycle per 30 ms: 34 cycles (33 x 30 ms = 0.99 s < 1 s)
    assert res.cycles == 34


def test_ado_off_without_latency_drives_as_before(tmp_path):
    # the numbers of this run before the latency model and the orchestrator existed (commit ad57690),
    # but for the plane fit placing unseen wheel contacts on the seen ground instead of at the start's
    # ground height (the rollouts over the cells the camera has not seen yet at the start differ) and
    # for the sampler's noise streams (one per sample and control channel in the twelfth session,
    # one draw per sample, channel and step since the fourteenth: 134 cycles, 2.68 s before it); the
    # ESS statistic is (sum w)^2 / sum w^2 of the weights' own sums since the thirteenth (was
    # 1 / sum of the normalised weights squared: the same number up to rounding); the bicycle's rates
    # without the arctangent since the twentieth (the same maths: 2.6558947 m, 0.0265777 rad of roll before)
    cfg = make_config(mppi={"samples": 64}, sim={"max_time": 3.0, "latency": "off"})
    res = run_sim(cfg, course=flat_course(size=4.0), device="cpu", out_dir=tmp_path, progress=False)
    assert res.outcome == "goal" and res.cycles == 138
    assert res.traversal_time == pytest.approx(2.76, abs=1e-9)
    assert res.path_length == pytest.approx(2.6558954274089692, rel=1e-9)
    assert res.max_abs_roll == pytest.approx(0.02651664419374068, rel=1e-9)
    assert res.max_abs_pitch == pytest.approx(0.04462785117930858, rel=1e-9)
    assert res.mean_abs_pitch == pytest.approx(0.010186295824244683, rel=1e-9)
    assert res.ess_median == pytest.approx(3.200000524520874, rel=1e-9)
    assert res.cycle_period_ms == pytest.approx(20.0)


def _ado_log(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/ado"])]


@pytest.mark.parametrize("gamma", [1000.0, 0.0])
def test_reactive_on_the_transition_course(tmp_path, gamma):
    cfg = make_config(mppi={"samples": 32}, sim={"max_time": 6.0, "course": "transition"},
                      ado={"latency_profile": "orin_nx", "gamma": gamma, "switch_margin": 0.0})
    res = run_sim(cfg, device="cpu", out_dir=tmp_path, progress=False, ado="reactive")
    log = _ado_log(tmp_path / "run.mcap")
    names = ["m1", "m2", "m3"]
    assert len(log) == res.cycles and sum(res.cycles_per_model.values()) == res.cycles
    if gamma > 0:
        # J differences of errors (~0.1 m+rad) are dwarfed by 1000 x (12.5 - 2.7) ms
        assert res.cycles_per_model == {"m1": res.cycles, "m2": 0, "m3": 0} and res.switches == 0
    else:
        a, b = cfg.ado.alpha, cfg.ado.beta
        learned = 0
        for rec in log:
            # gamma = 0: J = alpha E + beta V (NumPy reference from the logged E, V); argmin, ties to lower C
            J = np.array([a * rec["E"][n] + b * rec["V"][n] for n in names])
            tied = [i for i in range(3) if J[i] <= J.min() * (1 + 1e-9) + 1e-15]
            want = min(tied, key=lambda i: (rec["C"][names[i]], i))
            assert rec["active"] == names[want], rec
            learned += any(rec["E"][n] > 0 for n in names)
        assert learned > 0  # windows of 4.5 s fit after 4.5 s: the competence was learned
    assert res.windows_active > 0 and 0.0 < res.mean_e < 1.0 and res.var_e >= 0.0
    assert res.effective_inference_ms >= 2.70
    comp = Orchestrator.load(tmp_path / "competence.json", names, cfg.ado)
    s = json.loads((tmp_path / "summary.json").read_text())
    # the windows one by one: as many as counted, their mean the summary's, starting where the car was
    w = s["ahead_windows"]
    assert len(w) == res.windows_ahead > 0 and np.mean([v[2] for v in w]) == pytest.approx(res.mean_e_ahead)
    assert all(v[1] in names and -2.0 < v[3] < 20.0 and v[5] >= 0.0 for v in w)
    assert s["ado"] == "reactive" and s["switches"] == res.switches and s["cycles_per_model"] == res.cycles_per_model
    # the file holds the competence after the last cycle's replays, the log what its selection saw:
    # every logged window is in the file's evidence, and the windows of the last record moved E by
    # at most their EMA weight, 1 - (1 - eta)^n of the way towards errors in [0, 1) m+rad
    replayed = [sum(rec["replayed"].get(n, 0) for rec in log) for n in names]
    np.testing.assert_array_equal(comp.evidence[:, 0], replayed)
    last_n = np.array([log[-1]["replayed"].get(n, 0) for n in names])
    keep = (1.0 - cfg.ado.eta) ** last_n
    e_log = np.array([log[-1]["E"][n] for n in names])
    assert np.all(comp.E[:, 0] >= keep * e_log - 1e-12)
    assert np.all(comp.E[:, 0] <= keep * e_log + (1.0 - keep) + 1e-12)
    np.testing.assert_allclose(comp.E[last_n == 0, 0], e_log[last_n == 0], rtol=1e-12)


def test_cli_reactive_loads_a_competence_file_and_refuses_bad_options(tmp_path, capsys):
    prior = Orchestrator(["m1", "m2", "m3"], make_config().ado)
    prior.update("m1", [0.5] * 40)  # M1 known to be poor: with gamma 0.01 and E(m2) = 0, m2 drives
    prior.save(tmp_path / "prior.json")
    out = tmp_path / "run"
    rc = main(["sim", "--course", "flat", "--samples", "32", "--max-time", "1", "--ado", "reactive", "--competence",
               str(tmp_path / "prior.json"), "--latency-profile", "orin_nx", "--no-latency", "--out", str(out),
               "--no-progress", "--device", "cpu"])
    text = capsys.readouterr().out
    assert rc in (0, 1) and "ADO" in text and "competence:" in text
    s = json.loads((out / "summary.json").read_text())
    assert s["latency"] == "off" and s["cycles_per_model"]["m2"] == s["cycles"]
    assert (out / "competence.json").is_file()
    assert main(["sim", "--competence", str(tmp_path / "prior.json"), "--device", "cpu"]) == 2
    assert "--ado reactive" in capsys.readouterr().err


class _Counting:
    """M1 under another name, counting its rollouts."""

    def __init__(self, name, vehicle, dt):
        self._m = M1(vehicle, dt=dt)
        self.name, self.dt, self.sequential, self.device = name, self._m.dt, self._m.sequential, self._m.device
        self.calls = 0

    def rollout(self, x0, controls, terrain, out):
        self.calls += 1
        self._m.rollout(x0, controls, terrain, out)


def test_every_model_is_replayed_as_soon_as_a_window_fits(monkeypatch):
    monkeypatch.setitem(LATENCY_PROFILES, "test", {"m1": 1.0, "b": 5.0})
    cfg = make_config(mppi={"samples": 32, "rate_hz": 10.0},
                      ado={"latency_profile": "test", "window_steps": 3, "inactive_rate_hz": 3.0})
    v, dt = cfg.vehicle, cfg.mppi.dt
    stack = _stack(cfg, [M1(v, dt=dt), _Counting("b", v, dt)])
    a_rep, b_rep = _Counting("m1", v, dt), _Counting("b", v, dt)
    stack.chooser = ado = ReactiveADO(Orchestrator(["m1", "b"], cfg.ado), stack, [a_rep, b_rep])
    # cycles at t = 0, 0.1, ...; at cycle c the history ends at 0.1 (c - 1) s; a window of
    # 3 x 0.15 = 0.45 s fits first at c = 6 (t = 0.6 s, history 0 .. 0.5 s)
    _drive(stack, 6, 0.1)
    assert ado.replays == {"m1": 0, "b": 0}
    res = stack.step(0.6, np.zeros(NX))
    assert res.model == "m1"
    # both replayed at once (before, the inactive one had been booked at t = 0 and waited for 0.67 s)
    assert ado.replays == {"m1": 1, "b": 1}


@pytest.mark.skipif(not wp.is_cuda_available(), reason="the replays run on a second stream on CUDA only")
@pytest.mark.parametrize("wait", [False, True], ids=["query", "replay_wait"])
def test_replay_wait_takes_a_batch_still_running_at_the_next_cycle(monkeypatch, wait):
    """On CUDA a batch of replays is taken once its event reports completion. A batch still
    running at the next cycle (as under another process's load on the GPU) is left for later
    without ``replay_wait`` (its models stay due, the launch deferred), and waited for and folded
    in at that cycle with it: the cycle its errors reach the selection does not depend on the load."""
    monkeypatch.setitem(LATENCY_PROFILES, "test", {"m1": 1.0, "b": 5.0})
    cfg = make_config(mppi={"samples": 32, "rate_hz": 10.0},
                      ado={"latency_profile": "test", "window_steps": 3, "inactive_rate_hz": 3.0})
    v, dt = cfg.vehicle, cfg.mppi.dt
    stack = _stack(cfg, [M1(v, dt=dt), _Counting("b", v, dt)])
    assert stack.history.device.is_cuda
    stack.chooser = ado = ReactiveADO(Orchestrator(["m1", "b"], cfg.ado), stack, [_Counting("m1", v, dt), _Counting("b", v, dt)],
                                      replay_wait=wait)  # fmt: skip
    _drive(stack, 7, 0.1)  # the first window fits at t = 0.6 s: both models' replays launched then
    assert ado.launches == 1 and len(ado._inflight) == 2
    monkeypatch.setattr(wp.Event, "is_complete", property(lambda self: False))  # never reported done
    stack.step(0.7, np.zeros(NX))
    if wait:
        assert sorted(r.model for r in ado.results) == ["b", "m1"]  # (the cycle's own launch may follow)
        assert all(np.isfinite(r.errors).all() and len(r.errors) >= 1 for r in ado.results)
        assert ado.deferred == 0
    else:
        assert ado.results == [] and len(ado._inflight) == 2 and ado.deferred == 1


def test_calibrate_times_every_model_and_leaves_the_run_as_without_it():
    cfg = make_config(mppi={"samples": 32, "rate_hz": 10.0}, ado={"latency_profile": "measured"})
    v, dt = cfg.vehicle, cfg.mppi.dt
    stack = _stack(cfg, [M1(v, dt=dt), _Counting("b", v, dt)])
    ref = _stack(cfg, [M1(v, dt=dt)])
    orch = Orchestrator(["m1", "b"], cfg.ado)
    ado = ReactiveADO(orch, stack, [M1(v, dt=dt), _Counting("b", v, dt)])
    stack.chooser = ado
    with pytest.raises(RuntimeError, match="no inference time"):
        orch.select()  # measured C needs the start-up timings
    ms = ado.calibrate(np.zeros(NX), cycles=3)
    assert set(ms) == {"m1", "b"} and all(m > 0 for m in ms.values())
    np.testing.assert_allclose(orch.C, [ms["m1"], ms["b"]])
    assert list(orch.latency_counts) == [1, 1]
    # warm start, noise counter and temperature restored: the first cycle commands what M1 alone does
    np.testing.assert_allclose(stack.step(0.0, np.zeros(NX)).command, ref.step(0.0, np.zeros(NX)).command, atol=1e-7)
    assert orch.latency_counts[orch.index(stack.planner.active)] == 2  # observed while active


class _Shifted:
    """M1 under another name whose predicted positions are all 3 m further along x: its
    discounted error (a weighted mean over the steps) is 3 m give or take M1's own (< 0.5 m here:
    the driven motion below has no motor lag)."""

    def __init__(self, name, vehicle, dt):
        self._m = M1(vehicle, dt=dt)
        self.name, self.dt, self.sequential, self.device = name, self._m.dt, self._m.sequential, self._m.device

    def rollout(self, x0, controls, terrain, out):
        self._m.rollout(x0, controls, terrain, out)
        wp.launch(_shift_x, dim=out.shape[:2], inputs=[out, 3.0], device=out.device)  # capturable (CUDA graph)


@wp.kernel(module="unique", enable_backward=False)
def _shift_x(out: wp.array3d(dtype=wp.float32), dx: float):
    k, j = wp.tid()
    out[k, j, X] = out[k, j, X] + dx


def test_windows_are_credited_to_the_model_in_control_at_their_start():
    """The summary's e "ahead" credits each replayed window to the model that ran the cycle at the
    window's start: m1 runs until t = 1.0 s, then b; windows that started under m1 but were
    replayed after the switch still count for m1 (replayed through m1, then inactive), those
    started under b for b, and none for a model not in control at its start."""
    cfg = make_config(mppi={"samples": 32, "rate_hz": 10.0}, ado={"window_steps": 3, "inactive_rate_hz": 10.0})
    v, dt = cfg.vehicle, cfg.mppi.dt
    stack = _stack(cfg, [M1(v, dt=dt), _Shifted("b", v, dt)])
    switch = 1.0

    class Scheduled(ReactiveADO):
        def _select(self):
            t = self.stack.cycles * 0.1  # the next cycle's time (cycles at 0, 0.1, ...)
            name = "m1" if t < switch - 1e-9 else "b"
            return name, "schedule", self._at_select

    ado = Scheduled(Orchestrator(["m1", "b"], cfg.ado), stack, [M1(v, dt=dt), _Shifted("b", v, dt)])
    stack.chooser = ado
    outs, _ = _drive(stack, 25, 0.1)
    assert [o.model for o in outs] == ["m1"] * 10 + ["b"] * 15
    starts = {round(t0, 6) for t0, _, _ in ado.ahead}
    assert ado.ahead and len(starts) == len(ado.ahead)  # each window once, for one model
    for t0, name, e in ado.ahead:
        assert name == ("m1" if t0 < switch - 1e-9 else "b"), (t0, name)
        assert (e > 2.0) if name == "b" else (e < 1.0), (t0, name, e)  # the 3 m offset at every step, or none
    late = [t0 for t0, name, _ in ado.ahead if name == "m1" and t0 > 0.5]
    assert late  # m1's windows started before the switch and scored after it still count for m1
    assert {name for _, name, _ in ado.ahead} == {"m1", "b"}
