"""Latency of one full MPPI cycle with each library model at K = 2000, H = 30.

Run: ``pytest benchmarks/test_bench_mppi.py --benchmark-json=bench.json``. On CUDA the cycle is one
captured graph; the time includes the state copy-in and the command read-back.
"""

import time

import numpy as np
import pytest
import warp as wp

from ado_warp.models import make_model
from ado_warp.planner import MPPIPlanner
from ado_warp.profile import launch_resources, rough_scene

from .conftest import H_FULL, K_FULL, device_info


def make_scene(device, K=K_FULL, H=H_FULL, seed=0, n_clusters=1):
    """A rough random map (smooth bumps, 0.3 m relief: :func:`ado_warp.profile.rough_scene`) and random controls."""
    cfg, terrain, x0, rng = rough_scene(device, K, H, seed, n_clusters)
    controls = np.stack([rng.uniform(-0.5, 2.0, (K, H)), rng.uniform(-0.5, 0.5, (K, H))], -1).astype(np.float32)
    return cfg, terrain, controls, x0


BENCH_PATH = [[0.0, 0.0], [6.0, 0.5]]
"""The global path of every benchmark's planner [m]."""


def scene_planner(device, name="m1", cycles=1, **model_opts):
    """A planner for model ``name`` (``model_opts`` to :func:`ado_warp.models.make_model`) on
    :func:`make_scene`'s map with :data:`BENCH_PATH`, after ``cycles`` cycles from the scene's
    start state (its modules compiled, its graph captured): (cfg, planner, start state)."""
    cfg, terrain, _, x0 = make_scene(device)
    planner = MPPIPlanner(cfg, make_model(name, cfg.vehicle, dt=cfg.mppi.dt, device=device, **model_opts), terrain)
    planner.set_path(BENCH_PATH)
    for _ in range(cycles):
        planner.step(x0)
    return cfg, planner, x0


@pytest.mark.parametrize("name", ["m1", "m2", "m3", "m1-two-critics"])
def test_mppi_cycle(benchmark, device, name):
    """One full cycle: state copy-in, graph launch (sample, rollout, critics, weights, update),
    command read-back; ``m1-two-critics`` with the path and step critics in two kernels
    (``MPPIPlanner(fused_critics=False)``) instead of the default's one."""
    fused = not name.endswith("-two-critics")
    name = name.removesuffix("-two-critics")
    cfg, terrain, _, x0 = make_scene(device)
    model = make_model(name, cfg.vehicle, dt=cfg.mppi.dt, device=device)
    t = time.perf_counter()
    planner = MPPIPlanner(cfg, model, terrain, fused_critics=fused)
    planner.set_path(BENCH_PATH)
    planner.step(x0)
    compile_s = time.perf_counter() - t
    benchmark.extra_info.update(device_info(device), K=K_FULL, H=H_FULL, model=name,
                                impl="warp-" + getattr(model, "impl", "kernel"), compile_s=compile_s,
                                graph=planner.use_graph, fused_critics=fused)
    if device == "cpu" and name != "m1":  # seconds per cycle: a few rounds
        benchmark.pedantic(lambda: planner.step(x0), rounds=3, warmup_rounds=0)
    else:
        benchmark(lambda: planner.step(x0))


CYCLE_BLOCK_CASES = [("m2", "fused-block", 128, 16), ("m2", "fused-block", 64, 8), ("m3", "fused", 64, 1), ("m3", "fused", 32, 1),
                     ("m2", "fused-warp", 128, 16), ("m2", "fused-warp", 64, 16)]
"""Whole cycles at shapes or rollouts other than the defaults (M2 fused-warp 128 x 8, M3 64 x 4): M2's
block rollout at its best shape and at its default before the nineteenth session (64 x 8), M3 at one
sample a block (its first default) and a runner-up of the fifteenth session's sweep, M2's warp
rollout at 8 and 4 threads a sample."""


@pytest.mark.parametrize(("name", "impl", "threads", "samples"), CYCLE_BLOCK_CASES,
                         ids=[f"{n}-{i.removeprefix('fused-')}-{t}x{s}" for n, i, t, s in CYCLE_BLOCK_CASES])
def test_mppi_cycle_block_shape(benchmark, device, name, impl, threads, samples):
    """The whole cycle as :func:`test_mppi_cycle`, with the learned model's block rollout at another
    block shape (threads per block x samples per block; CUDA only), for the default's choice."""
    if device == "cpu":
        pytest.skip("block shapes are a CUDA launch parameter")
    _, planner, x0 = scene_planner(device, name, impl=impl, block_threads=threads, block_samples=samples)
    benchmark.extra_info.update(device_info(device), K=K_FULL, H=H_FULL, model=name, impl="warp-" + planner.models[name].impl,
                                block_threads=threads, block_samples=samples, graph=planner.use_graph)
    benchmark(lambda: planner.step(x0))


@wp.kernel(module="unique", enable_backward=False)
def _touch_kernel(a: wp.array(dtype=wp.float32)):
    if wp.tid() == 0:
        a[0] = a[0] + 1.0


def test_cycle_launch_floor(benchmark, device):
    """The part of a cycle no kernel rewrite removes while the cycle keeps its shape: one captured
    graph of the cycle's nodes with no work in them (the copy of the inputs in, five kernels with the
    cycle's grids and blocks that do nothing, the event and the copy of the read-back out), launched
    and waited for as ``MPPIPlanner.step`` does. The difference to ``test_mppi_cycle[m1]`` is what
    the kernels' work costs."""
    if device == "cpu":
        pytest.skip("a CUDA graph's launch and node latency")
    from ado_warp.kernels import bicycle as bk
    from ado_warp.kernels import mppi as mk
    from ado_warp.kernels import weights as wk
    from ado_warp.planner import PATH_WINDOW
    from ado_warp.state import NU, NX

    K, H = K_FULL, H_FULL
    d = wp.get_device(device)
    inp = wp.zeros(NX + 3 * PATH_WINDOW, dtype=wp.float32, device=d)
    inp_h = wp.zeros(inp.shape, dtype=wp.float32, device="cpu", pinned=True)
    out = wp.zeros(NU + 4 + mk.N_CRITICS, dtype=wp.float32, device=d)
    out_h = wp.zeros(out.shape, dtype=wp.float32, device="cpu", pinned=True)
    done = wp.Event(d)
    grids = [(2 * K, 256), (K * bk.M1_BLOCK, bk.M1_BLOCK), (K * mk.CRITIC_BLOCK, mk.CRITIC_BLOCK), (wk.REDUCE_BLOCK, wk.REDUCE_BLOCK),
             ((H + mk.N_CRITICS) * wk.REDUCE_BLOCK, wk.REDUCE_BLOCK)]  # sampling .. update

    def cycle():
        wp.copy(inp, inp_h)
        for dim, block in grids:
            wp.launch(_touch_kernel, dim=dim, inputs=[out], block_dim=block, device=d)
        wp.copy(out_h, out)
        wp.get_stream(d).record_event(done, external=True)

    cycle()
    wp.synchronize_device(d)
    with wp.ScopedCapture(device=d) as capture:
        cycle()
    host = inp_h.numpy()

    def step():
        host[0] = 1.0
        wp.capture_launch(capture.graph)
        wp.synchronize_event(done)
        return out_h.numpy()[0]

    benchmark.extra_info.update(device_info(device), K=K, H=H, nodes=len(grids) + 3)
    benchmark(step)


MARGINAL_CASES = ("none", "sample_controls", "m1_rollout", "critics_kernel", "softmax_weights", "update_nominal", "all")
"""The kernels :func:`test_cycle_marginal` leaves out of M1's cycle graph, one at a time (by its key),
none, or all five."""


@pytest.mark.parametrize("skip", MARGINAL_CASES)
def test_cycle_marginal(benchmark, device, skip):
    """M1's whole cycle as :func:`test_mppi_cycle` times it (``MPPIPlanner.step``), its graph captured
    with one kernel left out: the difference to ``none`` is what that kernel adds to the cycle inside
    the graph (its work, its node, its start and drain), beside the uncaptured device times of the
    breakdown; ``all`` is the graph of the copies and the event alone. The kernels left in compute
    on the last cycle's arrays, so the timing is the cycle's but the command is not."""
    if device == "cpu":
        pytest.skip("the nodes of a CUDA graph")
    _, planner, x0 = scene_planner(device)
    real = wp.launch, wp.launch_tiled

    def leave_out(fn):
        def launch(kernel, *args, **kw):
            if skip == "all" or kernel.key.startswith(skip):
                return None
            return fn(kernel, *args, **kw)
        return launch

    wp.launch, wp.launch_tiled = leave_out(real[0]), leave_out(real[1])
    try:
        with wp.ScopedCapture(device=device) as cap:
            planner._launch_cycle(planner.models["m1"])
    finally:
        wp.launch, wp.launch_tiled = real
    planner.graphs["m1"] = cap.graph
    benchmark.extra_info.update(device_info(device), K=K_FULL, H=H_FULL, model="m1", left_out=skip, graph=True)
    benchmark(lambda: planner.step(x0))


def _time_one_node(benchmark, device, impl, res, launch):
    """Time ``launch`` (one kernel launch) captured as a graph of one node, with the kernel's
    resources (``res``, from :func:`ado_warp.profile.launch_resources`) in the extra info."""
    with wp.ScopedCapture(device=device) as cap:
        launch()
    (r,) = res.values()
    benchmark.extra_info.update(device_info(device), K=K_FULL, H=H_FULL, kernel=impl, graph=True, registers=r.registers,
                                local_bytes=r.local_bytes, blocks_per_sm=r.blocks_per_sm, occupancy=r.occupancy)
    benchmark(lambda: (wp.capture_launch(cap.graph), wp.synchronize_device(device)))


STEP_CRITICS_MIN_BLOCKS = (0, 12, 21)
"""Other launch bounds for the step critics in :func:`test_critic_kernel` (``step-critics-lbN``:
N resident blocks per SM asked of the compiler, 0 none) beside the planner's
(:data:`ado_warp.kernels.mppi.CRITIC_MIN_BLOCKS`, ``step-critics``)."""


@pytest.mark.parametrize("impl", ["empty", "warp", "step-critics"]
                         + [f"step-critics-lb{n}" for n in STEP_CRITICS_MIN_BLOCKS])
def test_critic_kernel(benchmark, device, impl):
    """One critics kernel alone, as a graph of one node, on one planner cycle's rollouts (K = 2000,
    H = 30, M1, the cycle's path window): the path critic (two samples a warp, a register-shuffle
    reduction per step; a one-thread-per-sample version took 57.0 us against its 32.6 on an H100 and was
    dropped) and the step critics (one warp per sample, a thread per step), also compiled with
    other launch bounds (``step-critics-lbN``: N resident blocks per SM asked for, fewer registers,
    more samples at once; the same outputs bit for bit, checked); "empty" is a kernel of the same grid that does nothing (the
    graph's launch and wait alone). Beside the cycle's breakdown, whose kernel times come from
    uncaptured launches. Each kernel's registers, spills and resident blocks go into the extra
    info."""
    if device == "cpu":
        pytest.skip("the critics' CUDA kernels in a graph")
    from ado_warp.kernels import mppi as mk

    _, p, _ = scene_planner(device)
    args = [p.critics, p.path, p.path_length, p.states]

    def outputs():  # (remaining, counted, critics, cost)
        return [wp.zeros_like(p._remaining), wp.zeros_like(p._counted), wp.zeros_like(p.critic), wp.zeros_like(p.cost)]

    def launch(o, which):
        if which == "warp":
            mk.launch_path_critic(*args, *o[:3], device=device)
        elif which == "empty":
            wp.launch(_touch_kernel, dim=K_FULL * mk.PATH_LANES, inputs=[o[2].flatten()], block_dim=mk.PATH_BLOCK, device=device)
        else:
            kernel = bounded if which == impl and bounded is not None else mk.step_critics_kernel
            wp.launch_tiled(kernel, dim=K_FULL,
                            inputs=[p.critics, p.geom, p.terrain.heights, p.terrain.meta, p.x0, p.controls, p.states,
                                    p._remaining, p._counted], outputs=[o[3], o[2]],
                            block_dim=mk.CRITIC_BLOCK, device=device)

    bounded = None
    if impl.startswith("step-critics-lb"):  # the same function, compiled with other launch bounds
        n = int(impl.rsplit("lb", 1)[1])
        opts = {"launch_bounds": (mk.CRITIC_BLOCK, n)} if n else {}
        bounded = wp.kernel(module="unique", enable_backward=False, **opts)(mk.step_critics_kernel.func)

    ref, out = outputs(), outputs()
    if impl.startswith("step-critics"):
        launch(ref, "warp")  # the path columns the step critics add in
        launch(out, "warp")
        launch(ref, "step-critics")
        res = launch_resources(lambda: launch(out, impl), device)
        for a, b in zip(out, ref):
            np.testing.assert_array_equal(a.numpy(), b.numpy())
    else:
        res = launch_resources(lambda: launch(out, impl), device)
    _time_one_node(benchmark, device, impl, res, lambda: launch(out, impl))


@pytest.mark.parametrize("impl", ["serial", "branches", "branches-join", "fused"])
def test_critics_overlap(benchmark, device, impl):
    """The path critic and the step critics of one planner cycle (K = 2000, H = 30, M1) as one
    graph: one after the other as the cycle runs them (``serial``), or on two branches of the graph
    that may run at once (``branches``; the step critics then read the previous launch's
    ``remaining`` and ``counted``, so the sums are not the cycle's: a timing of the overlap alone),
    ``branches-join`` with a third node of K threads after both (where a join of their sums would
    go), or ``fused``: both in one kernel (:func:`ado_warp.kernels.mppi.critics_kernel`, one node).
    Whether the overlap pays for the join node, and what one node fewer gives."""
    if device == "cpu":
        pytest.skip("graph branches of CUDA streams")
    from ado_warp.kernels import mppi as mk

    _, p, _ = scene_planner(device)
    d = wp.get_device(device)
    side = wp.Stream(d)

    def path():
        mk.launch_path_critic(p.critics, p.path, p.path_length, p.states, p._remaining, p._counted, p.critic, device=d)

    def step():
        wp.launch_tiled(mk.step_critics_kernel, dim=K_FULL,
                        inputs=[p.critics, p.geom, p.terrain.heights, p.terrain.meta, p.x0, p.controls, p.states,
                                p._remaining, p._counted], outputs=[p.cost, p.critic], block_dim=mk.CRITIC_BLOCK, device=d)

    def fused(o):  # (remaining, counted, cost, critics)
        mk.launch_critics(p.critics, p.geom, p.terrain.heights, p.terrain.meta, p.x0, p.path, p.path_length, p.controls,
                          p.states, *o, device=d, fused=True)

    path()
    step()
    fresh = [wp.zeros_like(a) for a in (p._remaining, p._counted, p.cost, p.critic)]
    fused(fresh)  # on zeroed scratch: the two kernels' costs bit for bit
    for a, b in zip(fresh, (p._remaining, p._counted, p.cost, p.critic)):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    with wp.ScopedCapture(device=d) as cap:
        if impl == "fused":
            fused((p._remaining, p._counted, p.cost, p.critic))
        elif impl == "serial":
            path()
            step()
        else:
            main = wp.get_stream(d)
            side.wait_stream(main)
            with wp.ScopedStream(side):
                step()
            path()
            main.wait_stream(side)
            if impl == "branches-join":
                wp.launch(_touch_kernel, dim=K_FULL, inputs=[p.cost], block_dim=256, device=d)
    benchmark.extra_info.update(device_info(device), K=K_FULL, H=H_FULL, kernel=impl, graph=True)
    benchmark(lambda: (wp.capture_launch(cap.graph), wp.synchronize_device(d)))


REDUCE_CASES = [f"softmax-{n}" for n in (256, 512, 1024)] + [f"softmax-bisect-{n}" for n in (256, 1024)] \
    + [f"update-{n}" for n in (256, 512, 1024)]
"""The cycle's two reduction kernels at block sizes other than the planner's
(:data:`ado_warp.kernels.weights.REDUCE_BLOCK`): ``softmax-N`` the importance weights with the
temperature kept (the ESS in its band, the usual cycle), ``softmax-bisect-N`` with the temperature
re-solved on every launch (a band no ESS is in), ``update-N`` the weighted control average."""


@pytest.mark.parametrize("impl", REDUCE_CASES)
def test_reduce_kernel(benchmark, device, impl):
    """One reduction kernel of the cycle alone, as a graph of one node, on one M1 cycle's costs, weights and
    controls (K = 2000, H = 30), at a block of N threads (a thread sums K / N samples, then one tile
    reduction per pass). The outputs agree with the planner's block size within float32 summation
    order (checked). 1024-thread blocks are compiled with launch bounds (at most 64 registers a
    thread), others as the planner compiles them."""
    if device == "cpu":
        pytest.skip("the block size of a CUDA launch")
    from ado_warp.kernels import mppi as mk
    from ado_warp.kernels import weights as wk
    from ado_warp.planner import weight_params

    cfg, p, _ = scene_planner(device, cycles=2)
    kind, block = impl.rsplit("-", 1)
    block = int(block)
    base = wk.update_nominal_kernel if kind == "update" else wk.softmax_weights_kernel
    kernel = base
    if block > 512:  # 120 registers x 1024 threads would not fit an SM's 64 K
        kernel = wp.kernel(module="unique", enable_backward=False, launch_bounds=(block, 1))(base.func)
    params = p.weighting
    if kind == "softmax-bisect":
        params = weight_params(cfg.mppi, p.K)
        params.ess_min = params.ess_max = 1.0  # no cost spread has ESS 1 exactly: bisection every launch
    temp0 = p.temperature.numpy()

    def outputs():
        if kind == "update":
            return [wp.zeros_like(p.nominal), wp.zeros_like(p.command), wp.zeros_like(p.critic_mean), wp.clone(p.seed)]
        return [wp.array(temp0, dtype=wp.float32, device=device), wp.zeros_like(p.weights), wp.zeros_like(p.stats)]

    def launch(k, n, o):
        if kind == "update":
            wp.launch_tiled(k, dim=p.H + mk.N_CRITICS, inputs=[p.shift, p.weights, p.controls, p.critic], outputs=o,
                            block_dim=n, device=device)
        else:
            wp.launch_tiled(k, dim=1, inputs=[params, p.cost], outputs=o, block_dim=n, device=device)

    ref, out = outputs(), outputs()
    launch(base, wk.REDUCE_BLOCK, ref)
    res = launch_resources(lambda: launch(kernel, block, out), device)
    for a, b in zip(out, ref):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-4, atol=1e-7)
    _time_one_node(benchmark, device, impl, res, lambda: launch(kernel, block, out))
