"""The control cycle with the orchestrator off and on (issue: orchestrator overhead on the M1 cycle).

Run: ``pytest benchmarks/test_bench_ado.py --benchmark-json=bench.json``. Three scenarios at K = 2000,
H = 30, M1 in control on a rough map:

* ``planner``: the MPPI cycle alone (``MPPIPlanner.step``: copy in, graph, command back);
* ``stack``: the control stack with a fixed model (history append, model choice, the cycle);
* ``ado``: the stack with reactive ADO choosing every cycle (history, the selection) and the
  counterfactual replays of M1, M2, M3 (M1 every cycle, the others at ``ado.inactive_rate_hz``;
  on CUDA on a second stream, so the control cycle does not wait for them);
* ``proactive``: as ``ado`` with proactive ADO over the shipped calibration's K clusters, every map
  cell seen (random responsibilities): each cycle adds the context of its record and the clusters
  along the nominal (two kernels in the planner's graph, after the command's copy) and Eq. 3 over
  K + 1 clusters. Its ``planner_ms`` and ``choose_ms`` beside ``ado``'s are the per-cycle cost of the proactive score;
  :func:`test_proactive_part_of_the_cycle_interleaved` measures that difference with the two
  stacks' cycles interleaved in one process (no drift between runs).

Each timed call is one cycle 20 ms of robot time after the last, the car moving at 1 m/s over the
scene's fixed map (no depth frames), after a warm-up drive that fills the history with more than
one counterfactual window. ``back-to-back`` runs the cycles one after the other (with ADO the
replays overlap the next cycles on the GPU: the worst case); ``paced`` starts each cycle 20 ms of
wall time after the previous one, as on the robot (the untimed wait is pytest-benchmark's setup),
so the replays run in the gap. Each timed call is the cycle plus the driver's ``set_applied``
(which stages the record between cycles). ``extra_info`` holds the medians of the stack's parts:
``planner_ms`` (the MPPI cycle), ``history_ms`` (staging at the cycle's start: nothing left once
``set_applied`` staged it; its device append runs in the planner's graph), ``choose_ms`` (picking
up the selection) and ``post_ms`` (after the command: folding in the returned errors, launching
the replays, selecting the next model).
"""

import time

import numpy as np
import pytest

from ado_warp.ado import ProactiveADO, ReactiveADO
from ado_warp.config import replace_in
from ado_warp.models import make_model
from ado_warp.orchestrator import Orchestrator
from ado_warp.semantic_map import SemanticMap
from ado_warp.semantics import DEFAULT_SEMANTICS, SemanticCalibration, encoder_for
from ado_warp.stack import ControlStack
from ado_warp.state import VX, X

from .conftest import H_FULL, K_FULL, device_info
from .test_bench_mppi import make_scene

PACED_ROUNDS = 250
"""Timed cycles of ``ado-paced`` (5 s of wall time at 50 Hz)."""
WARMUP_CYCLES = 300
"""Cycles driven before timing (6 s at 50 Hz: more than one 4.5 s window in the history)."""


class _Drive:
    """Feeds the stack cycle after cycle: time advances 1 / rate_hz, x at 1 m/s; keeps the outputs."""

    def __init__(self, stack, x0, rate_hz):
        self.stack, self.x, self.t, self.dt = stack, x0.astype(np.float64).copy(), 0.0, 1.0 / rate_hz
        self.x[VX] = 1.0
        self.outputs = []
        self._next = 0.0

    def __call__(self):
        out = self.stack.step(self.t, self.x)
        self.stack.set_applied(out.command)  # as the simulator's driver: the record is staged between cycles
        self.t += self.dt
        self.x[X] += self.dt
        self.outputs.append(out)
        return out

    def wait_for_period(self):
        """Wait until one control period after the previous cycle started (wall time), spinning:
        a sleeping process wakes with cold caches and clocks, which would time the wake-up."""
        while time.perf_counter() < self._next:
            pass
        self._next = time.perf_counter() + self.dt


def _scenario(device, scenario):
    """(stack, its drive warmed up, the model names) of one scenario (module docstring)."""
    ado = scenario in ("ado", "proactive")
    smap = None
    if scenario == "proactive":
        cal = SemanticCalibration.load(DEFAULT_SEMANTICS)
        smap = SemanticMap(cal, encoder_for(cal), device=device)
    k = smap.calibration.n_clusters if smap is not None else 1
    cfg, terrain, _, x0 = make_scene(device, n_clusters=k)
    if smap is not None:  # every cell seen, with random responsibilities: the kernels read them all
        rng = np.random.default_rng(1)
        terrain.features.assign(rng.normal(size=terrain.features.shape).astype(np.float32))
        p = rng.dirichlet(np.ones(k), size=terrain.responsibilities.shape[1:]).transpose(2, 0, 1)
        terrain.responsibilities.assign(np.ascontiguousarray(p, np.float32))
    cfg = replace_in(cfg, "ado", gamma=1e3)  # J is dominated by C: M1 stays in control
    names = ["m1", "m2", "m3"] if ado else ["m1"]
    models = [make_model(n, cfg.vehicle, dt=cfg.mppi.dt, device=device) for n in names]
    # the scene's map stays put (no depth frames, no recentring): the timing is the cycle's alone
    stack = ControlStack(cfg, models, terrain, route=np.array([[0.0, 0.0], [60.0, 0.0]]), semantics=smap)
    if ado:
        orch = Orchestrator(names, replace_in(cfg, "ado", latency_profile="orin_nx").ado, clusters=k + 1 if smap else 1)
        chooser = ProactiveADO if smap is not None else ReactiveADO
        stack.chooser = chooser(orch, stack, [make_model(n, cfg.vehicle, dt=cfg.mppi.dt, device=device) for n in names])
    drive = _Drive(stack, x0, cfg.mppi.rate_hz)
    for _ in range(WARMUP_CYCLES if ado else 20):
        drive()
    drive.outputs.clear()
    return stack, drive, names


def _context_device_us(stack, rounds: int = 50) -> float:
    """Median device time of one cycle's terrain-context launches (``TerrainContext.update`` on the
    stack's planner, uncaptured, Warp's CUDA kernel timing) [us]: the proactive part's device work,
    which the planner's graph runs after the command has been copied out (so it is not in
    ``planner_ms``). The launches rewrite what the last cycle wrote (same map, record and nominal)."""
    import warp as wp

    ctx, planner = stack.context, stack.planner
    wp.synchronize_device(planner.device)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    for _ in range(rounds):
        ctx.update(planner)
    res = wp.timing_end()
    per_launch = [r.elapsed * 1e3 for r in res if "context_" in r.name]  # ms -> us, the launches in order
    assert len(per_launch) == 2 * rounds, f"{len(per_launch)} context kernel records for {rounds} updates"
    n = 2
    return float(np.median([sum(per_launch[i * n : (i + 1) * n]) for i in range(rounds)]))


def _median_ms(xs):
    return round(float(np.median(xs)) * 1e3, 4)


PARTS = {"planner_ms": "latency", "history_ms": "history_time", "choose_ms": "choose_time", "post_ms": "post_time"}
"""``extra_info`` keys of the stack's parts and the ``StackOutput`` fields they are the medians of."""


@pytest.mark.parametrize("paced", [False, True], ids=["back-to-back", "paced"])
@pytest.mark.parametrize("scenario", ["planner", "stack", "ado", "proactive"])
def test_control_cycle_with_and_without_orchestrator(benchmark, device, scenario, paced):
    ado = scenario in ("ado", "proactive")
    if device == "cpu" and (ado or paced):
        pytest.skip("the M2/M3 replays take a CPU second per window set: benchmarked on CUDA")
    stack, drive, names = _scenario(device, scenario)
    x = drive.x.copy()
    target = (lambda: stack.planner.step(x)) if scenario == "planner" else drive
    if paced:
        benchmark.pedantic(target, setup=drive.wait_for_period, rounds=PACED_ROUNDS, iterations=1, warmup_rounds=5)
    else:
        benchmark(target)
    info = {}
    if drive.outputs:
        info = {part: _median_ms([getattr(o, attr) for o in drive.outputs]) for part, attr in PARTS.items()}
        if ado:
            info.update(launches=stack.chooser.launches, deferred=stack.chooser.deferred,
                        replay_gpu_ms=round(stack.chooser.replay_time * 1e3, 4))
    benchmark.extra_info.update(device_info(device), K=K_FULL, H=H_FULL, scenario=scenario, models=names, **info)


def test_proactive_part_of_the_cycle_interleaved(benchmark, device):
    """Reactive and proactive ADO stacks side by side in one process, their cycles interleaved
    (each round one cycle, of the two stacks in turn, 20 ms of wall time after the last of either,
    so each stack's replays and post-command work finish in the gap as on the robot; a round of
    both stacks back to back charged the second the first's leftover device work, +21.4 us for
    proactive on an H100 where the paced scenarios differ by -2.3 us): the per-cycle cost of the proactive score on the command's latency as the difference of the
    two planners' medians (the context's two launches run in the graph after the command is copied
    out; the clusters ahead come back after them) plus that of their selections, free of the
    drift between separate benchmark runs. ``extra_info``: both planners' and both selections'
    medians, the difference and its share of the reactive (M1) cycle (``share_of_m1_cycle``), and
    the context launches' device time and its share of the same (``context_device_us``,
    ``context_device_share``): the device work the proactive part adds to each cycle."""
    if device == "cpu":
        pytest.skip("the M2/M3 replays take a CPU second per window set: benchmarked on CUDA")
    _, r_drive, _ = _scenario(device, "ado")
    _, p_drive, _ = _scenario(device, "proactive")
    turn = [0]

    def one_cycle():
        (r_drive, p_drive)[turn[0] % 2]()
        turn[0] += 1

    # each cycle 20 ms after the last of either stack (the reactive drive's clock)
    benchmark.pedantic(one_cycle, setup=r_drive.wait_for_period, rounds=2 * PACED_ROUNDS, iterations=1, warmup_rounds=10)
    parts = {part: {n: _median_ms([getattr(o, attr) for o in d.outputs]) for n, d in (("reactive", r_drive), ("proactive", p_drive))}
             for part, attr in PARTS.items()}  # fmt: skip
    lat, sel = parts["planner_ms"], parts["choose_ms"]
    # on the critical path: the planner's cycle and picking up the selection (Eq. 3 itself runs after the command)
    extra_us = (lat["proactive"] - lat["reactive"] + sel["proactive"] - sel["reactive"]) * 1e3
    context_us = _context_device_us(p_drive.stack)
    benchmark.extra_info.update(device_info(device), K=K_FULL, H=H_FULL, **parts, proactive_extra_us=round(extra_us, 2),
                                share_of_m1_cycle=round(extra_us / (lat["reactive"] * 1e3), 4),
                                context_device_us=round(context_us, 2),
                                context_device_share=round(context_us / (lat["reactive"] * 1e3), 4))  # fmt: skip
    assert all(np.isfinite(o.command).all() for d in (r_drive, p_drive) for o in d.outputs)
