"""Proactive ADO: the terrain-context kernels against NumPy references and hand-computed cases, the
per-cluster update and the Eq. 3 selection of ProactiveADO, the stack's colour-frame checks and the
closed loop with ``--ado proactive``."""

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp

from ado_warp.config import Config, MapConfig, VehicleConfig
from ado_warp.context import TerrainContext
from ado_warp.history import FLAG_NO_XI, History
from ado_warp.kernels.terrain import vehicle_geom
from ado_warp.models import M1
from ado_warp.planner import MPPIPlanner
from ado_warp.state import NX, X, Y, YAW
from ado_warp.terrain import TerrainMap
from rollout_helpers import planar_path

K = 3
VEH = VehicleConfig()
DT = 0.15


def _map(device, n_clusters=K):
    t = TerrainMap(MapConfig(), VehicleConfig(), centre=(0.0, 0.0), n_clusters=n_clusters, device=device)
    return t


def _set_semantics(t, cells, probs):
    """Mark cells (iy, ix) known (xi = 0) with the given responsibilities (K,) each."""
    xi = t.features.numpy().copy()
    resp = t.responsibilities.numpy().copy()
    for (iy, ix), p in zip(cells, probs):
        xi[:, iy, ix] = 0.0
        resp[:, iy, ix] = p
    t.features.assign(xi)
    t.responsibilities.assign(resp)


def _cell_xy(t, iy, ix):
    return t.origin[0] + ix * t.resolution, t.origin[1] + iy * t.resolution


def _planner(device, x0, controls):
    """A stand-in for the planner as the terrain context reads it: the cycle's start state (NX,),
    the nominal controls (H, NU), the vehicle geometry and the model step."""
    class P:
        pass

    p = P()
    p.x0 = wp.array(np.asarray(x0, np.float32), dtype=wp.float32, device=device)
    p.nominal = wp.array(np.asarray(controls, np.float32), dtype=wp.float32, device=device)
    p.geom = vehicle_geom(VEH)
    p.cfg = SimpleNamespace(mppi=SimpleNamespace(dt=DT))
    return p


def _straight(t, cell, steps, device):
    """A planner whose nominal drives ``steps`` steps along +x, one cell a step, from the cell before
    ``cell`` (iy, ix): step j at cell (iy, ix + j)."""
    x0 = np.zeros(NX)
    x0[X], x0[Y] = _cell_xy(t, cell[0], cell[1] - 1)
    controls = np.zeros((steps, 2))
    controls[:, 0] = t.resolution / DT
    return _planner(device, x0, controls)


def test_future_clusters_weigh_the_nominal_by_lambda_and_keep_the_unknown_share(device):
    t = _map(device)
    # the nominal's 4 steps: cells A (known, P = [1, 0, 0]), B (known, [0, 0.5, 0.5]), C (unknown), D (as A)
    a, b, d = (100, 120), (100, 121), (100, 123)
    _set_semantics(t, [a, b, d], [[1.0, 0.0, 0.0], [0.0, 0.5, 0.5], [1.0, 0.0, 0.0]])
    ctx = TerrainContext(t, History(8, xi_dim=K, device=device), lam=0.5, radius=0.0)  # each step its own cell
    ctx.update(_straight(t, a, 4, device))
    wp.synchronize_device(t.device)
    # weights 1, 0.5, 0.25, 0.125 (sum 1.875): p0 = (1 + 0.125) / 1.875 = 0.6, p1 = p2 = 0.25 / 1.875,
    # unknown = 0.25 / 1.875
    want = np.array([1.125, 0.25, 0.25, 0.25]) / 1.875
    np.testing.assert_allclose(ctx.p_future, want, rtol=1e-6)
    assert ctx.p_future.sum() == pytest.approx(1.0, abs=1e-6)
    # a nominal entirely off the map (or on unseen ground) is all unknown: the reactive score
    far = _straight(t, a, 4, device)
    far.x0.assign(np.array([1e4] + [0.0] * (NX - 1), np.float32))
    ctx.update(far)
    wp.synchronize_device(t.device)
    np.testing.assert_allclose(ctx.p_future, [0.0, 0.0, 0.0, 1.0], atol=1e-7)


def test_the_clusters_ahead_follow_the_nominal_controls_not_the_active_models_rollout(device):
    """The clusters ahead come from the planar bicycle's path of the planner's nominal controls from
    x0, whatever the active model's sample 0 says (a stand-in rollout with every step on cell A)."""
    t = _map(device)
    _set_semantics(t, [(100, 120), (100, 121), (100, 122)], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    planner = _straight(t, (100, 120), 3, device)  # A, B, C
    active = np.zeros((4, 3, NX), np.float32)
    active[0, :, X], active[0, :, Y] = _cell_xy(t, 100, 120)
    planner.states = wp.array(active, dtype=wp.float32, device=device)
    ctx = TerrainContext(t, History(8, xi_dim=K, device=device), lam=0.5, radius=0.0)
    ctx.update(planner)
    wp.synchronize_device(t.device)
    # cells A, B, C with weights 1, 0.5, 0.25 (sum 1.75)
    np.testing.assert_allclose(ctx.p_future, [1.0 / 1.75, 0.5 / 1.75, 0.25 / 1.75, 0.0], rtol=1e-6)


def test_the_newest_record_gets_the_context_of_its_cell(device):
    t = _map(device)
    cell = (140, 90)
    _set_semantics(t, [cell], [[0.2, 0.3, 0.5]])
    h = History(8, xi_dim=K, device=device)
    ctx = TerrainContext(t, h, lam=0.9, radius=0.0)
    s = np.zeros(NX)
    s[X], s[Y] = _cell_xy(t, *cell)
    h.append(0.0, s, [0.0, 0.0], 0, 1.0)
    ctx.update()
    s2 = s.copy()
    s2[X] += 5.0 * t.resolution  # unseen ground
    h.append(0.02, s2, [0.0, 0.0], 0, 1.0)
    ctx.update()
    wp.synchronize_device(t.device)
    xi, flags = h.xi.numpy(), h.flag.numpy()
    np.testing.assert_allclose(xi[0], [0.2, 0.3, 0.5], rtol=1e-6)
    assert flags[0] & FLAG_NO_XI == 0  # the context is recorded
    assert np.isnan(xi[1]).all() and flags[1] & FLAG_NO_XI  # no context: its windows update the reactive column only
    h.append(0.04, s2, [0.0, 0.0], 0, 1.0)
    w = h.windows(1, 0.02, 2)  # windows starting at the records of 0.00 and 0.02 s carry their context
    assert w.has_xi.numpy().tolist() == [1, 0]


def test_context_is_the_mean_over_the_seen_cells_within_the_radius(device):
    t = _map(device)
    centre = (128, 128)
    # seen: the centre cell, one 2 cells away (inside r = 2 cells = 0.1 m), one 3 cells away (outside)
    _set_semantics(t, [centre, (128, 130), (131, 128)], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    h = History(8, xi_dim=K, device=device)
    ctx = TerrainContext(t, h, lam=0.9, radius=0.1)
    assert ctx.radius_cells == 2
    s = np.zeros(NX)
    s[X], s[Y] = _cell_xy(t, *centre)
    h.append(0.0, s, [0.0, 0.0], 0, 1.0)
    ctx.update()
    wp.synchronize_device(t.device)
    np.testing.assert_allclose(h.xi.numpy()[0], [0.5, 0.5, 0.0], rtol=1e-6)  # (1, 0, 0) and (0, 1, 0) averaged


def _disc_context(known, resp, iy, ix, r):
    """NumPy float64 reference of one point's context: the mean P(k | xi) of the known cells
    within r cells of (iy, ix), or None."""
    acc, n = np.zeros(resp.shape[0]), 0
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            y, x = iy + dy, ix + dx
            if dx * dx + dy * dy <= r * r and 0 <= y < known.shape[0] and 0 <= x < known.shape[1] and known[y, x]:
                acc += resp[:, y, x]
                n += 1
    return acc / n if n else None


@pytest.mark.usefixtures("wide_cpu_blocks")
@pytest.mark.parametrize("r", [1, 7])
def test_the_launches_give_the_record_context_and_the_clusters_ahead_as_numpy(device, r):
    """The per-cycle launches (the stack's post-cycle hook) at the block widths they run with on
    CUDA, with more steps than the combining block's threads (each takes several) and, at r = 7,
    more disc cells (225) than a point's block has threads: the newest record's context and
    P(k | xi_future) against a float64 reference over a random semantic patch."""
    rng = np.random.default_rng(7)
    t = _map(device)
    h_steps = 45 if r == 1 else 70  # past the patch's end by more than the disc's radius
    cells = [(100 + dy, 110 + dx) for dy in range(6) for dx in range(40) if rng.random() < 0.6]
    probs = rng.dirichlet(np.ones(K), len(cells))
    _set_semantics(t, cells, probs)
    known = np.isfinite(t.features.numpy()[0])
    resp = t.responsibilities.numpy().astype(np.float64)
    # a nominal that weaves across the patch and runs off its end (unknown steps), steers past the
    # limit included; its cells from the float64 planar bicycle, none of them near a cell edge
    controls = np.stack([rng.uniform(0.8, 1.2, h_steps) * t.resolution / DT, rng.uniform(-0.7, 0.7, h_steps)], -1)
    x0 = np.zeros(NX)
    x0[X], x0[Y] = _cell_xy(t, 102, 108)
    x0[YAW] = 0.05
    xy = planar_path(x0, controls[None], VEH, DT)[0, :, :2]
    g = (xy - np.asarray(t.origin[:2])) / t.resolution
    assert np.abs(g - np.round(g)).max() < 0.5 - 1e-3  # nearest cells well defined in float32
    path = [(int(iy), int(ix)) for ix, iy in np.round(g)]
    assert len({iy for iy, _ in path}) > 1  # it weaves
    planner = _planner(device, x0, controls)
    h = History(2, xi_dim=K, device=device)  # four records: the head wraps round to 0, the newest is in slot 1
    ctx = TerrainContext(t, h, lam=0.93, radius=r * t.resolution)
    for i, cell in enumerate([(103, 120), (101, 135), (60, 60), (103, 120)]):  # seen, seen, unseen, seen ground
        s = np.zeros(NX)
        s[X], s[Y] = _cell_xy(t, *cell)
        h.append(0.02 * i, s, [0.0, 0.0], 0, 1.0)
        ctx.update(planner)
    wp.synchronize_device(t.device)
    want_p, unknown, total = np.zeros(K), 0.0, 0.0
    for j, (iy, ix) in enumerate(path):
        w = 0.93 ** j
        c = _disc_context(known, resp, iy, ix, r)
        if c is None:
            unknown += w
        else:
            want_p += w * c
        total += w
    assert 0.0 < unknown < total  # both kinds of step in the reference
    np.testing.assert_allclose(ctx.p_future, np.append(want_p, unknown) / total, rtol=2e-6, atol=1e-7)
    xi, flags = h.xi.numpy(), h.flag.numpy()
    assert not np.allclose(_disc_context(known, resp, 101, 135, r), _disc_context(known, resp, 103, 120, r))
    np.testing.assert_allclose(xi[1], _disc_context(known, resp, 103, 120, r), rtol=2e-6)  # the fourth record
    assert flags[1] & FLAG_NO_XI == 0
    assert np.isnan(xi[0]).all() and flags[0] & FLAG_NO_XI  # the third: unseen ground


@pytest.mark.parametrize("graph", [True, False], ids=["graph", "launches"])
def test_the_clusters_ahead_come_back_with_the_planners_command(device, graph):
    """As the control stack sets it up (the context's update a ``post_cycle`` hook of a planner
    with K + 1 extra read-back slots), P(k | xi_future) after real planner cycles (their graph,
    captured when the planner is built, or launched every cycle) is the one the context's own
    output gives for the last cycle's start state and nominal; the planner's command is unchanged
    by the extra slots."""
    cfg = Config()
    cfg = dataclasses.replace(cfg, mppi=dataclasses.replace(cfg.mppi, samples=32))
    t = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), n_clusters=K, device=device)
    t.fill_from(lambda x, y: 0.0 * x)
    rng = np.random.default_rng(5)
    # known ground (70% of the cells) from 0.4 m behind the start to 0.35 m ahead of it, unknown
    # beyond: the nominal's 4.5 s ahead reach past it at any speed over 0.08 m/s
    cells = [(iy, ix) for iy in range(120, 136) for ix in range(120, 136) if rng.random() < 0.7]
    _set_semantics(t, cells, rng.dirichlet(np.ones(K), len(cells)))
    x0 = np.zeros(NX)
    x0[X], x0[Y] = _cell_xy(t, 128, 128)
    cmds, ps = [], []
    for extra in (0, K + 1):
        ctx = TerrainContext(t, History(8, xi_dim=K, device=device), lam=0.9, radius=0.1)
        planner = MPPIPlanner(cfg, M1(cfg.vehicle, dt=cfg.mppi.dt, device=device), t, use_graph=graph,
                              post_cycle=(ctx.update,) if extra else (), extra_readout=extra)
        planner.set_path([[x0[X], x0[Y]], [x0[X] + 5.0, x0[Y]]])
        cmds.append([planner.step(x0).command for _ in range(3)])
        if extra:
            got = ctx.p_future.copy()
            own = TerrainContext(t, History(8, xi_dim=K, device=device), lam=0.9, radius=0.1)
            # the same start state and nominal, into the context's own output
            own.update(SimpleNamespace(x0=planner.x0, nominal=planner.nominal, geom=planner.geom, cfg=cfg))
            wp.synchronize_device(t.device)
            ps = (got, own.p_future)
    np.testing.assert_array_equal(cmds[0], cmds[1])
    assert 0.0 < ps[0][-1] < 1.0 and ps[0][:K].sum() > 0.1  # known and unknown ground ahead
    np.testing.assert_array_equal(ps[0], ps[1])
    with pytest.raises(ValueError, match="planner.extra_readout has 2 floats: the context needs K \\+ 1 = 4"):
        bad = MPPIPlanner(cfg, M1(cfg.vehicle, dt=cfg.mppi.dt, device=device), t, post_cycle=(ctx.update,), extra_readout=2,
                          use_graph=graph)
        bad.set_path([[x0[X], x0[Y]], [x0[X] + 5.0, x0[Y]]])
        bad.step(x0)  # (with a graph, its capture at construction already runs the hook and raises)
    with pytest.raises(AttributeError):
        planner.post_cycle = ()  # fixed at construction: every model's graph holds the hooks


def test_a_proactive_stack_captures_its_context_into_every_models_graph(device):
    """A proactive control stack with its models' cycles captured into graphs (CUDA graphs, or
    Warp's CPU graphs) gives the commands and the clusters ahead (``context.p_future``) of the
    same stack launching every cycle, for both models it switches between; the clusters ahead are
    the context's own output for each cycle's start state and nominal (seen ground ahead). On CUDA
    the command is copied out before the context's launches, which the clusters ahead wait for."""
    from ado_warp.config import make_config
    from ado_warp.models import M2
    from ado_warp.semantic_map import SemanticMap
    from ado_warp.semantics import OpenCVEncoder, SemanticCalibration
    from ado_warp.stack import ControlStack

    cfg = make_config(mppi={"samples": 16})
    rng = np.random.default_rng(3)
    enc = OpenCVEncoder(patch=8)
    cal = SemanticCalibration.fit(rng.normal(size=(200, enc.n_features)).astype(np.float32), enc, n_clusters=K)
    t0 = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), n_clusters=K, device=device)
    # known ground (70% of the cells) from 0.4 m behind the start to 0.35 m ahead of it, unknown
    # beyond: the nominal's 4.5 s ahead reach past it at any speed over 0.08 m/s
    cells = [(iy, ix) for iy in range(120, 136) for ix in range(120, 136) if rng.random() < 0.7]
    probs = rng.dirichlet(np.ones(K), len(cells))

    class Alternate:
        def choose(self, t, state):
            return ("m1", "m2")[int(round(t / cfg.mppi.dt)) % 2]

    runs = {}
    for graph in (False, True):
        t = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), n_clusters=K, device=device)
        _set_semantics(t, cells, probs)
        models = [M1(cfg.vehicle, dt=cfg.mppi.dt, device=device), M2(cfg.vehicle, dt=cfg.mppi.dt, device=device)]
        stack = ControlStack(cfg, models, t,
                             route=np.array([(0.0, 0.0), (5.0, 0.0)]), known_heights=lambda x, y: np.zeros_like(x),
                             semantics=SemanticMap(cal, enc, device=device), chooser=Alternate(), use_graph=graph)
        assert stack.planner.use_graph is graph
        x0 = np.zeros(NX)
        x0[X], x0[Y] = _cell_xy(t0, 128, 128)
        cmds, ps, own = [], [], []
        for i in range(4):
            cmds.append(stack.step(i * cfg.mppi.dt, x0).command)
            ps.append(stack.context.p_future.copy())
            ref = TerrainContext(t, History(8, xi_dim=K, device=device), lam=cfg.ado.future_discount,
                                 radius=cfg.ado.context_radius)
            p = stack.planner
            ref.update(SimpleNamespace(x0=p.x0, nominal=p.nominal, geom=p.geom, cfg=cfg))
            own.append(ref.p_future.copy())
        runs[graph] = (np.array(cmds), np.array(ps))
        np.testing.assert_array_equal(runs[graph][1], np.array(own))
        assert all(q[:K].sum() > 0.5 and q.sum() == pytest.approx(1.0, abs=1e-6) for q in ps)  # seen ground ahead
    np.testing.assert_array_equal(runs[True][0], runs[False][0])
    np.testing.assert_array_equal(runs[True][1], runs[False][1])


def test_context_needs_the_history_of_the_maps_cluster_count(device):
    with pytest.raises(ValueError, match="xi_dim = 1: the map has 3 cluster layers"):
        TerrainContext(_map(device), History(8, xi_dim=1, device=device), lam=0.9)


def test_proactive_window_weights_and_future_fallback():
    """Windows with a context weigh their clusters by it and the all-terrain column by 1; windows
    without one only the all-terrain column; a non-finite P(future) falls back to the reactive score."""
    from ado_warp.ado import ProactiveADO

    ado = ProactiveADO.__new__(ProactiveADO)  # the two helpers read only their arguments and the stack
    xi = np.array([[0.1, 0.2, 0.7], [np.nan, np.nan, np.nan], [1.0, 0.0, 0.0]], np.float32)
    w = ado._window_weights(xi, 2)  # the newest two windows
    np.testing.assert_allclose(w, [[0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 1.0]])

    class Ctx:
        p_future = np.array([np.nan, 0.0, 0.0, 0.0], np.float32)

    class Stack:
        context = Ctx()

    ado.stack = Stack()
    np.testing.assert_array_equal(ado._p_future(), [0.0, 0.0, 0.0, 1.0])
    Ctx.p_future = np.array([0.5, 0.25, 0.0, 0.25], np.float32)
    np.testing.assert_array_equal(ado._p_future(), [0.5, 0.25, 0.0, 0.25])


def test_proactive_selection_follows_the_terrain_ahead():
    """Eq. 3 by hand with K = 2 terrain clusters and the all-terrain column (orin_nx C, gamma 0.01):
    E (per model; clusters smooth, rough, all) m1 [0.05, 0.40, 0.20], m3 [0.04, 0.10, 0.08].
    Smooth ahead (p = [1, 0, 0]): J1 = 0.05 + 0.027 = 0.077 < J3 = 0.04 + 0.174 = 0.214 -> m1.
    Rough ahead (p = [0, 1, 0]): J1 = 0.40 + 0.027 = 0.427 > J3 = 0.10 + 0.174 = 0.274 -> m3.
    Unknown ahead (p = [0, 0, 1]): J1 = 0.227 < J3 = 0.254 -> m1 (the reactive score)."""
    from ado_warp.config import AdoConfig
    from ado_warp.orchestrator import Orchestrator

    o = Orchestrator(["m1", "m3"], AdoConfig(latency_profile="orin_nx", switch_margin=0.0, beta=0.0, cluster_prior=0.0),
                     clusters=3)
    o.E[:] = [[0.05, 0.40, 0.20], [0.04, 0.10, 0.08]]
    assert o.select([1.0, 0.0, 0.0])[0] == "m1"
    assert o.select([0.0, 1.0, 0.0])[0] == "m3"
    assert o.select([0.0, 0.0, 1.0])[0] == "m1"
    np.testing.assert_allclose(o.scores([0.0, 1.0, 0.0]), [0.427, 0.274], rtol=1e-12)


def test_stack_refuses_a_colour_frame_of_the_wrong_size_and_skips_non_finite_features(tmp_path):
    from ado_warp.config import make_config
    from ado_warp.models import M1
    from ado_warp.semantic_map import SemanticMap
    from ado_warp.semantics import NonFiniteFeatures, OpenCVEncoder, SemanticCalibration
    from ado_warp.stack import ControlStack, RGBFrame

    cfg = make_config(mppi={"samples": 16})
    rng = np.random.default_rng(0)
    enc = OpenCVEncoder(patch=8)
    cal = SemanticCalibration.fit(rng.normal(size=(200, enc.n_features)).astype(np.float32), enc, n_clusters=2)
    smap = SemanticMap(cal, enc, device="cpu")
    t = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), n_clusters=2, device="cpu")
    stack = ControlStack(cfg, [M1(cfg.vehicle, dt=cfg.mppi.dt, device="cpu")], t, route=np.array([(0.0, 0.0), (5.0, 0.0)]),
                         known_heights=lambda x, y: np.zeros_like(x), semantics=smap)
    img = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    pose = np.eye(4)
    with pytest.raises(ValueError, match=r"rgb.depth has shape \(10, 10\); the image is \(48, 64\)"):
        stack.step(0.0, np.zeros(NX), rgb=RGBFrame(img, np.ones((10, 10)), pose, (50.0, 50.0, 32.0, 24.0)))
    with pytest.raises(ValueError, match="image.dtype"):
        stack.step(0.0, np.zeros(NX), rgb=RGBFrame(img.astype(np.float32), np.ones((48, 64)), pose, (50.0, 50.0, 32.0, 24.0)))

    def bad(image):
        raise NonFiniteFeatures("encoder gave 1 non-finite features")

    enc.encode = bad
    out = stack.step(0.0, np.zeros(NX), rgb=RGBFrame(img, np.ones((48, 64)), pose, (50.0, 50.0, 32.0, 24.0)))
    assert np.isfinite(out.command).all() and stack.semantic_failures == 1 and stack.semantic_frames == 0


def test_sim_proactive_logs_the_semantic_pipeline_and_reuses_its_competence(tmp_path):
    from ado_warp.cli import main
    from ado_warp.mcap_log import grids, images

    out = tmp_path / "p"
    rc = main(["sim", "--course", "transition", "--ado", "proactive", "--samples", "16", "--max-time", "2",
               "--latency-profile", "orin_nx", "--no-progress", "--device", "cpu", "--out", str(out)])
    assert rc in (0, 1)
    s = json.loads((out / "summary.json").read_text())
    assert s["ado"] == "proactive" and s["semantic_frames"] > 0 and s["semantic_failures"] == 0
    assert (out / "semantics.png").is_file() and (out / "competence.json").is_file()
    frames = images(out / "run.mcap")
    assert frames and frames[0][1].shape == (48, 64, 3) and frames[0][1].dtype == np.uint8
    sem = grids(out / "run.mcap", "/map/semantics")
    assert sem and {"xi0", "xi1", "xi2", "p0"} <= set(sem[-1][3])
    comp = json.loads((out / "competence.json").read_text())
    k = comp["clusters"]
    assert k == 11  # the shipped calibration's 10 clusters and the all-terrain column
    # the next run starts from it (Table III's prior knowledge); a reactive file does not fit
    out2 = tmp_path / "p2"
    assert main(["sim", "--course", "transition", "--ado", "proactive", "--samples", "16", "--max-time", "1",
                 "--latency-profile", "orin_nx", "--no-progress", "--device", "cpu", "--competence",
                 str(out / "competence.json"), "--out", str(out2)]) in (0, 1)
    reactive = tmp_path / "r.json"
    from ado_warp.config import AdoConfig
    from ado_warp.orchestrator import Orchestrator

    Orchestrator(["m1", "m2", "m3"], AdoConfig()).save(reactive)
    assert main(["sim", "--course", "transition", "--ado", "proactive", "--samples", "16", "--max-time", "1",
                 "--no-progress", "--device", "cpu", "--competence", str(reactive), "--out", str(tmp_path / "p3")]) == 2


def test_cli_proactive_bad_inputs_exit_2(tmp_path, capsys):
    from ado_warp.cli import main

    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    assert main(["sim", "--ado", "proactive", "--semantics", str(bad), "--no-progress", "--device", "cpu",
                 "--max-time", "1", "--out", str(tmp_path / "x")]) == 2
    assert "bad.npz" in capsys.readouterr().err
    assert main(["sim", "--semantics", str(bad), "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert "--semantics" in err and "needs --ado proactive" in err
    assert main(["sim", "--ado", "proactive", "--semantics", str(tmp_path / "none.npz"), "--device", "cpu"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def _thin_cluster_table():
    """m1 with E [0.1, 0.0 | 0.3], V [0.01, 0.0 | 0.02], evidence [60, 0 | 60], n0 = 20."""
    from ado_warp.config import AdoConfig
    from ado_warp.orchestrator import Orchestrator

    o = Orchestrator(["m1"], AdoConfig(latency_profile="orin_nx", cluster_prior=20.0, beta=0.0, gamma=0.0), clusters=3)
    o.E[:] = [[0.1, 0.0, 0.3]]
    o.V[:] = [[0.01, 0.0, 0.02]]
    o.evidence[:] = [[60.0, 0.0, 60.0]]
    return o


def test_thin_clusters_shrink_towards_the_run_competence():
    """cluster_prior n0 = 20, by hand: E (m1) [0.1, 0.0 | 0.3], V [0.01, 0.0 | 0.02], evidence
    [60, 0 | 60]. The run's competence E_run = (60 * 0.1 + 20 * 0.3) / 80 = 0.15, V_run = (60 *
    (0.01 + 0.05^2) + 20 * (0.02 + 0.15^2)) / 80 = 0.02; cluster 0 keeps 3/4 of its own: E~0 = (60 *
    0.1 + 20 * 0.15) / 80 = 0.1125, V~0 = (0.6 + 0.4) / 80 = 0.0125; cluster 1, never driven on,
    scores as the run: 0.15, 0.02. With no cluster evidence at all the run is the all-terrain column."""
    from ado_warp.config import AdoConfig
    from ado_warp.orchestrator import Orchestrator

    o = _thin_cluster_table()
    E, V = o.cluster_competence()
    np.testing.assert_allclose(E, [[0.1125, 0.15, 0.3]], rtol=1e-12)
    np.testing.assert_allclose(V, [[0.0125, 0.02, 0.02]], rtol=1e-12)
    np.testing.assert_allclose(o.scores([0.5, 0.5, 0.0]), [0.5 * 0.1125 + 0.5 * 0.15], rtol=1e-12)
    o.evidence[:] = [[0.0, 0.0, 60.0]]
    E, V = o.cluster_competence()
    np.testing.assert_allclose(E, [[0.3, 0.3, 0.3]], rtol=1e-12)
    np.testing.assert_allclose(V, [[0.02, 0.02, 0.02]], rtol=1e-12)
    p = Orchestrator(["m1"], AdoConfig(latency_profile="orin_nx", cluster_prior=0.0, beta=0.0, gamma=0.0), clusters=3)
    p.E[:] = [[0.1, 0.0, 0.3]]
    np.testing.assert_allclose(p.scores([0.5, 0.5, 0.0]), [0.05], rtol=1e-12)  # the paper's form: E as learned


def test_scores_follow_every_change_of_the_competence():
    """The score matrix is kept between selections and rebuilt when E, V, the evidence, the recent
    shares or C change, also in place: after each change the scores are those of a fresh
    orchestrator with the same table, and the choice moves with them."""
    from ado_warp.config import AdoConfig
    from ado_warp.orchestrator import Orchestrator

    cfg = AdoConfig(latency_profile="orin_nx", switch_margin=0.0)
    o = Orchestrator(["m1", "m3"], cfg, clusters=3)
    p = [0.2, 0.7, 0.1]

    def fresh():
        f = Orchestrator(["m1", "m3"], cfg, clusters=3)
        for name in ("E", "V", "evidence", "recent", "C"):
            getattr(f, name)[...] = getattr(o, name)
        return f.scores(p)

    o.E[:] = [[0.05, 0.40, 0.20], [0.04, 0.10, 0.08]]
    o.evidence[:] = 50.0
    assert o.select(p)[0] == "m3"
    changes = [lambda: o.E.__setitem__((1, 1), 0.9), lambda: o.V.__setitem__((0, 1), 0.5),
               lambda: o.evidence.__setitem__((1, 1), 0.0), lambda: o.recent.__setitem__((1, 1), 1.0),
               lambda: o.C.__setitem__(0, 100.0)]
    for change in changes:
        before = o.scores(p)
        change()
        np.testing.assert_array_equal(o.scores(p), fresh())
        assert not np.array_equal(o.scores(p), before)
    o.V[:], o.C[:] = 0.0, 1.0
    for e_m1, want in ((0.01, "m1"), (0.9, "m3"), (0.01, "m1")):  # the choice follows each in-place change
        o.E[0, :] = e_m1
        assert o.select(p)[0] == want == ["m1", "m3"][int(np.argmin(fresh()))]


def test_the_cluster_under_the_robot_shrinks_towards_the_all_terrain_column():
    """Half the all-terrain column's recent windows started on cluster 1 (r = 0.5), which has no
    evidence of its own: its target mixes that column and the run's competence, by hand (numbers of
    the test above): T = 0.5 * 0.3 + 0.5 * 0.15 = 0.225, T^V = 0.5 * 0.02 + 0.5 * 0.02 + 0.25 *
    0.15^2 = 0.025625. The share r is the all-terrain column's EMA of P(k | xi), eta = 0.1: windows
    with P = [1, 0] then [0, 1] give r = [0.09, 0.1], the column's own 1 - 0.9^2 = 0.19; a window
    on unseen ground (P = [0, 0]) then decays the clusters' shares by 0.9."""
    from ado_warp.config import AdoConfig
    from ado_warp.orchestrator import Orchestrator

    o = _thin_cluster_table()
    o.recent[:] = [[0.0, 0.5, 1.0]]
    E, V = o.cluster_competence()
    np.testing.assert_allclose(E, [[0.1125, 0.225, 0.3]], rtol=1e-12)
    np.testing.assert_allclose(V, [[0.0125, 0.025625, 0.02]], rtol=1e-12)
    q = Orchestrator(["m1"], AdoConfig(latency_profile="orin_nx", eta=0.1), clusters=3)
    assert q.update("m1", [0.2, 0.4], [[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]]) == 2
    np.testing.assert_allclose(q.recent, [[0.09, 0.1, 0.19]], rtol=1e-12)
    q.update("m1", [0.3], [[0.0, 0.0, 1.0]])  # a window on unseen ground: the clusters' shares decay
    np.testing.assert_allclose(q.recent, [[0.081, 0.09, 0.271]], rtol=1e-12)
