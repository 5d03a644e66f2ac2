"""The cycle breakdown (ado_warp.profile, scripts/profile_cycle.py) on the CPU, at small sizes."""

import collections
import ctypes
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from ado_warp.config import make_config
from ado_warp.kernels import mppi as mk
from ado_warp.models import make_model
from ado_warp.planner import MPPIPlanner
from ado_warp.profile import (HOST_PARTS, _cuda_driver, _kernel_rows, _Launch, _match_device_times, _timed_cycle, kernel_resources,
                              launch_resources, profile_cycle)
from ado_warp.state import NX, VX, X, Y, Z
from ado_warp.terrain import TerrainMap

ROOT = Path(__file__).resolve().parents[1]
K, H = 16, 3


def make_planner(name="m1", **opts):
    cfg = make_config(mppi={"samples": K, "horizon": H})
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), device="cpu")
    terrain.fill_from(lambda X_, Y_: 0.1 * np.sin(1.3 * X_) + 0.05 * np.cos(0.7 * Y_))
    model = make_model(name, cfg.vehicle, dt=cfg.mppi.dt, device="cpu")
    planner = MPPIPlanner(cfg, model, terrain, device="cpu", **opts)
    planner.set_path([[0.0, 0.0], [6.0, 0.5]])
    return planner, terrain


def start(planner, x=0.0, vx=0.0):
    s = np.zeros(NX)
    s[Z] = planner.cfg.vehicle.ride_height
    s[X], s[VX] = x, vx
    return s


@pytest.fixture
def record_launches(monkeypatch):
    """Counts kernel keys launched through wp.launch / wp.launch_tiled (independent of the profiler)."""
    seen = collections.Counter()
    real = wp.launch, wp.launch_tiled

    def launch(kernel, *a, **kw):
        seen[kernel.key] += 1
        return real[0](kernel, *a, **kw)

    def launch_tiled(kernel, *a, **kw):
        seen[kernel.key] += 1
        return real[1](kernel, *a, **kw)

    def start_recording():
        seen.clear()
        monkeypatch.setattr(wp, "launch", launch)
        monkeypatch.setattr(wp, "launch_tiled", launch_tiled)
        return seen

    def stop():
        monkeypatch.setattr(wp, "launch", real[0])
        monkeypatch.setattr(wp, "launch_tiled", real[1])

    return start_recording, stop


def test_breakdown_files_the_two_critics_kernels_under_critics():
    """With the path and step critics in two kernels (``fused_critics=False``; the default runs
    both in one, ``critics_kernel``) the breakdown's critics stage is those two, once a cycle each,
    and the one kernel is not launched."""
    planner, _ = make_planner("m1", fused_critics=False)
    x = start(planner)
    planner.step(x)
    prof = profile_cycle(planner, x, repeats=1)
    stages = {k.name: (k.stage, k.calls) for k in prof.kernels}
    assert stages["path_critic_kernel"] == stages["step_critics_kernel"] == ("critics", 1)
    assert "critics_kernel" not in stages


@pytest.mark.parametrize("name", ["m1", "m2", "m3"])
def test_breakdown_lists_every_kernel_of_a_step_with_its_calls_per_cycle(name, record_launches):
    planner, terrain = make_planner(name)
    x = start(planner)
    planner.step(x)  # modules loaded
    begin, stop = record_launches
    in_step = begin()
    planner._run(graph=False)  # the cycle's launches (``step`` replays them as one graph)
    in_step = collections.Counter(in_step)
    in_rollout = begin()  # the model's kernels alone: the profile's "rollout" stage
    planner.models[name].rollout(planner.x0, planner.controls, terrain, planner.states)
    in_rollout = collections.Counter(in_rollout)
    stop()

    prof = profile_cycle(planner, x, repeats=2)
    by_key = collections.Counter()
    rollout = collections.Counter()
    for k in prof.kernels:
        key = k.name.split("#")[0].replace(".", "__locals__")
        by_key[key] += k.calls
        if k.stage == "rollout":
            rollout[key] += k.calls
    assert by_key == in_step
    assert rollout == in_rollout
    # M3 launches each layer once per step: H calls of its input kernel per cycle
    if name == "m3":
        assert in_step["m3_inputs_kernel"] == H
    stages = {k.name: k.stage for k in prof.kernels}
    assert stages["critics_kernel"] == "critics" and stages["update_nominal_kernel"] == "update"
    assert "path_critic_kernel" not in stages and "step_critics_kernel" not in stages  # the default: one kernel
    assert stages["sample_controls_kernel"] == "sampling" and stages["softmax_weights_kernel"] == "weights"


def test_times_are_finite_and_the_kernels_fit_in_the_uncaptured_cycle():
    planner, _ = make_planner("m1")
    prof = profile_cycle(planner, start(planner), repeats=3)
    times = [k.time for k in prof.kernels] + [k.launch_host for k in prof.kernels]
    times += list(prof.host.values()) + list(prof.cycle.values())
    for t in times:
        for v in (t.mean_us, t.median_us):
            assert math.isfinite(v) and v >= 0.0
    assert prof.timing == "host" and prof.graph and prof.transfers == []  # Warp's CPU graph; no device timing
    assert "graph on device" not in prof.cycle
    assert list(prof.host) == [*HOST_PARTS, "total"]
    assert set(prof.cycle) == {"step latency", "uncaptured wall", "kernels sum"}
    # the per-repeat kernel sums are measured inside the uncaptured cycle's wall time, repeat by repeat
    assert prof.cycle["kernels sum"].mean_us <= prof.cycle["uncaptured wall"].mean_us
    assert prof.cycle["kernels sum"].mean_us == pytest.approx(sum(k.time.mean_us for k in prof.kernels), rel=1e-9)
    assert prof.host["total"].mean_us == pytest.approx(sum(prof.host[p].mean_us for p in HOST_PARTS), rel=1e-9)
    # on the CPU the kernel time is the host wall time of its launches
    assert all(k.time == k.launch_host for k in prof.kernels)


def test_profiling_leaves_the_planners_next_steps_unchanged():
    a, _ = make_planner("m1")
    b, _ = make_planner("m1")
    states = [start(a, x, vx) for x, vx in ((0.0, 0.0), (0.3, 0.5), (0.6, 0.8), (0.9, 1.0))]
    ra = [a.step(s).command for s in states]
    rb = [b.step(states[0]).command, b.step(states[1]).command]
    # profiled from far along the path: without the restore, the path index (never moving
    # backwards), the warm start, the noise counter and the temperature would all differ
    profile_cycle(b, start(b, 3.0, 1.0), repeats=2)
    rb += [b.step(states[2]).command, b.step(states[3]).command]
    for ca, cb in zip(ra, rb):
        np.testing.assert_array_equal(ca, cb)
    np.testing.assert_array_equal(a.nominal_controls(), b.nominal_controls())
    np.testing.assert_array_equal(a.nominal_plan(), b.nominal_plan())
    assert a.weight_stats() == b.weight_stats() and a.critic_costs() == b.critic_costs()
    assert a._path_index == b._path_index


def test_profiling_restores_the_readouts_of_the_last_step():
    p, _ = make_planner("m1")
    p.step(start(p, 0.2, 0.5))
    before = (p.nominal_plan(), p.nominal_controls(), p.weight_stats(), p.critic_costs())
    profile_cycle(p, start(p, 2.0, 1.0), repeats=2)
    after = (p.nominal_plan(), p.nominal_controls(), p.weight_stats(), p.critic_costs())
    np.testing.assert_array_equal(before[0], after[0])
    np.testing.assert_array_equal(before[1], after[1])
    assert before[2:] == after[2:]


def test_the_timed_cycle_is_the_planners_step():
    """The host-part breakdown runs what step runs: same command from the same planner state."""
    a, _ = make_planner("m1")
    b, _ = make_planner("m1")
    for x, vx in ((0.0, 0.0), (0.4, 0.7), (0.8, 1.0)):
        s = start(a, x, vx)
        parts, cmd = _timed_cycle(b, s, graph=False)
        np.testing.assert_array_equal(a.step(s).command, cmd)
        assert len(parts) == len(HOST_PARTS) and all(t >= 0.0 for t in parts)
    np.testing.assert_array_equal(a.nominal_controls(), b.nominal_controls())


class _Rec:
    """A stand-in for warp's TimingResult."""

    def __init__(self, name, flt, ms):
        self.name, self.filter, self.elapsed = name, flt, ms


class _Kernel:
    def __init__(self, key):
        self.key = key


def test_cuda_records_are_matched_to_launches_in_order():
    """The CUDA branch's matching, fed records shaped as Warp 1.19 names them (no GPU needed)."""
    crit, dense = _Kernel("step_critics_kernel"), _Kernel("dense_kernel__locals__dense")
    launches = [_Launch(dense, "rollout", "(4, 8)", 1e-6), _Launch(dense, "rollout", "(4, 8)", 1e-6),
                _Launch(crit, "critics", "4", 2e-6)]  # fmt: skip
    recs = [
        _Rec("memcpy HtoD", wp.TIMING_MEMCPY, 0.001),
        _Rec("forward kernel dense_kernel__locals__dense_1a2b3c4d", wp.TIMING_KERNEL, 0.010),
        _Rec("forward kernel dense_kernel__locals__dense_1a2b3c4d", wp.TIMING_KERNEL, 0.020),
        _Rec("forward kernel step_critics_kernel_0f0f0f0f", wp.TIMING_KERNEL, 0.030),
        _Rec("memcpy DtoH", wp.TIMING_MEMCPY, 0.002),
    ]
    times, others = _match_device_times(launches, recs)
    assert times == pytest.approx([10e-6, 20e-6, 30e-6])  # ms -> s
    assert [o.name for o in others] == ["memcpy HtoD", "memcpy DtoH"]
    rows, error = _kernel_rows([launches, launches], [times, times])
    assert error is None and all(r.resources is None for r in rows)  # no device given: none asked for
    assert [(r.name, r.stage, r.calls) for r in rows] == [("dense_kernel.dense", "rollout", 2), ("step_critics_kernel", "critics", 1)]
    assert rows[0].time.mean_us == pytest.approx(30.0)  # 10 + 20 us per cycle
    assert rows[0].launch_host.mean_us == pytest.approx(2.0)
    # a launch Warp recorded nothing for (empty grid) gets 0; the others keep their records
    skipped = [_Launch(crit, "critics", "0", 1e-6), *launches]
    times, _ = _match_device_times(skipped, recs)
    assert times == pytest.approx([0.0, 10e-6, 20e-6, 30e-6])
    # one record per launch: matched by position, whatever Warp named them
    unnamed = [_Rec("unknown_kernel", wp.TIMING_KERNEL, 0.5 * (i + 1)) for i in range(3)]
    times, others = _match_device_times(launches, unnamed)
    assert times == pytest.approx([0.5e-3, 1.0e-3, 1.5e-3]) and others == []
    with pytest.raises(RuntimeError, match="no wp.launch"):
        _match_device_times(launches[:1], recs)


def test_table_and_json_carry_every_kernel():
    planner, _ = make_planner("m1")
    prof = profile_cycle(planner, start(planner), repeats=2)
    table = prof.table()
    for k in prof.kernels:
        assert f"| {k.stage} | {k.name} |" in table
    assert "host wall time of each launch" in table and "`MPPIPlanner.step` latency" in table
    d = json.loads(prof.to_json())
    assert d["model"] == "m1" and d["samples"] == K and d["horizon"] == H and d["repeats"] == 2
    assert [k["name"] for k in d["kernels"]] == [k.name for k in prof.kernels]
    assert set(d["kernels"][0]["time"]) == {"mean_us", "median_us"}
    # kernel resources are a CUDA driver's: none on the CPU, and no table for them
    assert all(k.resources is None for k in prof.kernels) and prof.resources_error is None
    assert "Kernel resources" not in table
    with pytest.raises(ValueError, match="device = cpu"):
        kernel_resources(mk.sample_controls_kernel, "cpu")
    with pytest.raises(ValueError, match="device = cpu"):
        launch_resources(lambda: None, "cpu")


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("name", ["m1", "m2", "m3"])
def test_cuda_kernel_resources_fit_the_device(name):
    """Every kernel of a CUDA cycle gets its resources at the block size it was launched with, and
    they fit the SM the driver reports: registers x threads x resident blocks within the register
    file, shared memory x resident blocks within the SM's, at least one block resident."""
    cfg = make_config(mppi={"samples": 64, "horizon": 5})
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), device="cuda:0")
    terrain.fill_from(lambda X_, Y_: 0.1 * np.sin(1.3 * X_))
    planner = MPPIPlanner(cfg, make_model(name, cfg.vehicle, dt=cfg.mppi.dt, device="cuda:0"), terrain, device="cuda:0")
    planner.set_path([[0.0, 0.0], [6.0, 0.5]])
    blocks = {}
    real = wp.launch_tiled

    def launch_tiled(kernel, *a, **kw):
        blocks[kernel.key.replace("__locals__", ".")] = kw.get("block_dim")
        return real(kernel, *a, **kw)

    wp.launch_tiled = launch_tiled
    try:
        planner.step(start(planner))
    finally:
        wp.launch_tiled = real
    prof = profile_cycle(planner, start(planner), repeats=1)
    assert prof.resources_error is None
    cu, dev = _cuda_driver(), ctypes.c_int(0)
    assert cu.cuDeviceGet(ctypes.byref(dev), 0) == 0

    def attr(a):
        v = ctypes.c_int(0)
        assert cu.cuDeviceGetAttribute(ctypes.byref(v), a, dev) == 0
        return v.value

    regs_per_sm, smem_per_sm = attr(82), attr(81)  # MAX_REGISTERS_PER_MULTIPROCESSOR, MAX_SHARED_MEMORY_PER_MULTIPROCESSOR
    for k in prof.kernels:
        r = k.resources
        assert r is not None, k.name
        if k.name in blocks and blocks[k.name] is not None:
            assert r.block_dim == blocks[k.name], k.name
        assert r.registers > 0 and r.local_bytes >= 0 and r.blocks_per_sm >= 1, (k.name, r)
        assert r.registers * r.block_dim * r.blocks_per_sm <= regs_per_sm, (k.name, r)
        assert (r.static_smem_bytes + r.dynamic_smem_bytes) * r.blocks_per_sm <= smem_per_sm, (k.name, r)
        assert 0.0 < r.occupancy <= 1.0, (k.name, r)
    assert f"| {prof.kernels[0].name} | {prof.kernels[0].resources.block_dim} |" in prof.table()
    model = planner.models[name]
    res = launch_resources(lambda: model.rollout(planner.x0, planner.controls, terrain, planner.states), "cuda:0")
    rollout = {k.name: k.resources for k in prof.kernels if k.stage == "rollout"}
    assert res == rollout


def test_bad_arguments_are_refused():
    planner, _ = make_planner("m1")
    with pytest.raises(ValueError, match="repeats = 0"):
        profile_cycle(planner, start(planner), repeats=0)
    bad = start(planner)
    bad[Y] = np.nan
    with pytest.raises(ValueError, match="state.y"):
        profile_cycle(planner, bad)
    planner._path = None
    with pytest.raises(RuntimeError, match="set_path"):
        profile_cycle(planner, start(planner))


def test_the_cli_writes_a_breakdown_per_model(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "profile_cycle.py"), "--model", "m1,m2", "--device", "cpu",
                        "--samples", "8", "--horizon", "3", "--repeats", "2", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    for name in ("m1", "m2"):
        d = json.loads((tmp_path / name / "breakdown.json").read_text())
        assert d["model"] == name and d["samples"] == 8 and d["horizon"] == 3
        md = (tmp_path / name / "breakdown.md").read_text()
        assert md in r.stdout and "critics_kernel" in md
        assert f"{name}: wrote" in r.stderr
    assert "[1/2] m1" in r.stderr and "[2/2] m2" in r.stderr


def test_the_cli_profiles_a_chosen_implementation(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "profile_cycle.py"), "--model", "m2", "--impl", "m2=fused-block",
                        "--device", "cpu", "--samples", "8", "--horizon", "3", "--repeats", "1", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    d = json.loads((tmp_path / "m2-fused-block" / "breakdown.json").read_text())
    assert d["model"] == "m2" and d["impl"] == "fused-block"
    assert any(k["name"] == "m2_block_kernel.m2_rollout_block" for k in d["kernels"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--model", "m9"], "--model 'm9'"),
        (["--model", ""], "--model ''"),
        (["--samples", "1"], "--samples 1"),
        (["--horizon", "0"], "--horizon 0"),
        (["--repeats", "0"], "--repeats 0"),
        (["--samples", "many"], "--samples"),
        (["--impl", "m3=quantum"], "--impl 'm3=quantum'"),
        (["--impl", "m1=fused"], "--impl 'm1=fused'"),
        (["--impl", "fused"], "--impl 'fused'"),
    ],
)
def test_the_cli_refuses_bad_options_with_exit_code_2(tmp_path, args, message):
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "profile_cycle.py"), "--device", "cpu", "--out", str(tmp_path), *args],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 2, (r.stdout[-500:], r.stderr[-500:])
    assert message in r.stderr
    assert not any(tmp_path.iterdir())
