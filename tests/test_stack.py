"""The control stack: one cycle (map update, model choice, MPPI) that every driver drives.

The stack never sees the world here: the tests move the state themselves with a kinematic
bicycle in NumPy (the reference), on a known flat map or a camera map fed with points of a plane.
"""

import math

import numpy as np
import pytest
import warp as wp

from ado_warp.config import make_config
from ado_warp.models.m1 import M1
from ado_warp.stack import ControlStack, FixedModel, ModelChooser
from ado_warp.state import NX, VX, X, Y, YAW
from ado_warp.terrain import TerrainMap

GOAL = (3.0, 0.0)


def _cfg():
    # replanning once per model step (0.15 s), a few samples: fast on the CPU
    return make_config(mppi={"samples": 64, "rate_hz": 1.0 / 0.15})


def _flat(X_, Y_):
    return np.zeros_like(X_)


def _bicycle(state: np.ndarray, command: np.ndarray, dt: float, wheelbase: float) -> np.ndarray:
    """The NumPy reference motion: the car takes the commanded speed at once and turns at
    v tan(steer) / wheelbase (no slip), for ``dt`` seconds."""
    s = state.copy()
    v, steer = float(command[0]), float(command[1])
    s[X] += v * math.cos(s[YAW]) * dt
    s[Y] += v * math.sin(s[YAW]) * dt
    s[YAW] += v * math.tan(steer) / wheelbase * dt
    s[VX] = v
    return s


@wp.kernel(module="unique", enable_backward=False)
def _count(counter: wp.array(dtype=wp.int32)):
    counter[0] = counter[0] + 1


class _Counting:
    """A dynamics model under another name that counts its rollouts on the device (it runs M1;
    the count is a launch of its own, so the planner's captured graph counts each replay)."""

    def __init__(self, name, vehicle, dt):
        self._m = M1(vehicle, dt=dt, device="cpu")
        self.name, self.dt, self.sequential, self.device = name, self._m.dt, self._m.sequential, self._m.device
        self._counter = wp.zeros(1, dtype=wp.int32, device="cpu")

    @property
    def rollouts(self) -> int:
        return int(self._counter.numpy()[0])

    def rollout(self, x0, controls, terrain, out):
        wp.launch(_count, dim=1, outputs=[self._counter], device=out.device)
        self._m.rollout(x0, controls, terrain, out)


def test_stack_on_a_known_flat_map_drives_to_the_goal():
    cfg = _cfg()
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), device="cpu")
    stack = ControlStack(cfg, [M1(cfg.vehicle, dt=cfg.mppi.dt, device="cpu")], terrain,
                         route=np.array([(0.0, 0.0), GOAL]), known_heights=_flat)
    assert np.all(terrain.heights_numpy() == 0.0)  # the whole window filled from the known map
    period = 1.0 / cfg.mppi.rate_hz
    s = np.zeros(NX)
    dist = [math.dist(s[:2], GOAL)]
    for c in range(40):  # 6 s: the 3 m at up to the 1.2 m/s target speed, with margin
        assert not stack.camera_due(c * period)  # a known map takes no depth frames
        out = stack.step(c * period, s)
        assert out.model == "m1" and out.command.shape == (2,) and np.all(np.isfinite(out.command))
        assert out.weight_stats["ess"] >= 1.0 and set(out.critic_costs) and not out.camera_frame
        s = _bicycle(s, out.command, period, cfg.vehicle.wheelbase)
        dist.append(math.dist(s[:2], GOAL))
        if dist[-1] < cfg.sim.goal_tolerance:
            break
    assert dist[-1] < cfg.sim.goal_tolerance, dist
    assert abs(s[Y]) < 0.3  # on the straight route, not around it
    assert stack.cycles == len(dist) - 1
    with pytest.raises(ValueError, match="known map"):
        stack.step(0.0, s, np.zeros((1, 3)))


def test_stack_refuses_an_empty_camera_map_at_start_up():
    cfg = _cfg()
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), device="cpu")
    stack = ControlStack(cfg, [M1(cfg.vehicle, dt=cfg.mppi.dt, device="cpu")], terrain, route=np.array([(0.0, 0.0), GOAL]))
    assert stack.camera_due(0.0)
    with pytest.raises(ValueError, match=r"terrain map is empty: all \d+ cells are unknown"):
        stack.step(0.0, np.zeros(NX))  # the frame is due but no depth came: nothing to plan on
    assert stack.cycles == 0


def test_stack_integrates_depth_frames_at_the_camera_rate():
    """A frame of points on the plane z = 0.1 m makes the cells it hits known at 0.1 m; the next
    frame is due one camera period (1 / 10 Hz = 0.1 s) later."""
    cfg = _cfg()
    terrain = TerrainMap(cfg.map, cfg.vehicle, centre=(0.0, 0.0), device="cpu")
    stack = ControlStack(cfg, [M1(cfg.vehicle, dt=cfg.mppi.dt, device="cpu")], terrain, route=np.array([(0.0, 0.0), GOAL]))
    g = np.arange(0.5, 1.5, 0.02)
    px, py = np.meshgrid(g, g - 0.5)
    pts = np.column_stack([px.ravel(), py.ravel(), np.full(px.size, 0.1)])
    out = stack.step(0.0, np.zeros(NX), pts)
    assert out.camera_frame and stack.frames == 1
    h = terrain.heights_numpy()
    o, r = terrain.origin, terrain.resolution
    assert h[int(round((0.0 - o[1]) / r)), int(round((1.0 - o[0]) / r))] == pytest.approx(0.1, abs=1e-5)
    assert not stack.camera_due(0.099) and stack.camera_due(0.1)


def test_the_chosen_model_is_the_one_that_runs():
    cfg = _cfg()

    class Alternate:
        """A fake orchestrator: "a" on even cycles, "b" on odd ones; records what it was asked."""

        def __init__(self):
            self.asked = []

        def choose(self, t, state):
            self.asked.append((t, state.copy()))
            return "a" if len(self.asked) % 2 == 1 else "b"

    a, b = _Counting("a", cfg.vehicle, cfg.mppi.dt), _Counting("b", cfg.vehicle, cfg.mppi.dt)
    chooser = Alternate()
    assert isinstance(chooser, ModelChooser) and isinstance(FixedModel("a"), ModelChooser)
    terrain = TerrainMap(cfg.map, cfg.vehicle, device="cpu")
    stack = ControlStack(cfg, {"a": a, "b": b}, terrain, route=np.array([(0.0, 0.0), GOAL]), known_heights=_flat,
                         chooser=chooser)
    assert stack.model_names == ["a", "b"]
    s = np.zeros(NX)
    ran = []
    for c in range(4):
        before = (a.rollouts, b.rollouts)
        out = stack.step(0.25 * c, s)
        ran.append(out.model)
        # exactly the chosen model rolled out this cycle (its graph replayed)
        assert (a.rollouts - before[0], b.rollouts - before[1]) == ((1, 0) if out.model == "a" else (0, 1))
    assert ran == ["a", "b", "a", "b"]
    assert [t for t, _ in chooser.asked] == [0.0, 0.25, 0.5, 0.75] and np.array_equal(chooser.asked[0][1], s)

    # a chooser naming a model the stack does not hold is refused by name
    stack.chooser = FixedModel("m9")
    with pytest.raises(ValueError, match=r"'m9' is not registered.*\['a', 'b'\]"):
        stack.step(0.6, s)


def test_stack_refuses_no_models_and_duplicate_names():
    cfg = _cfg()
    terrain = TerrainMap(cfg.map, cfg.vehicle, device="cpu")
    route = np.array([(0.0, 0.0), GOAL])
    with pytest.raises(ValueError, match="at least one"):
        ControlStack(cfg, [], terrain, route=route)
    m = M1(cfg.vehicle, dt=cfg.mppi.dt, device="cpu")
    with pytest.raises(ValueError, match=r"distinct.*\['m1', 'm1'\]"):
        ControlStack(cfg, [m, m], terrain, route=route)


def test_the_command_is_published_before_the_choosers_after_cycle_work():
    """on_command gets the cycle's command before after_cycle (the replays) runs: an onboard
    process publishes it there, so the counterfactual work never delays the car."""
    cfg = _cfg()
    events = []

    class Slow(FixedModel):
        def after_cycle(self, t):
            events.append(("after_cycle", t))

    terrain = TerrainMap(cfg.map, cfg.vehicle, device="cpu")
    stack = ControlStack(cfg, [M1(cfg.vehicle, dt=cfg.mppi.dt, device="cpu")], terrain,
                         route=np.array([(0.0, 0.0), GOAL]), known_heights=_flat, chooser=Slow("m1"))
    published = []
    for c in range(2):
        out = stack.step(0.15 * c, np.zeros(NX), on_command=lambda u: (published.append(u), events.append(("command", None))))
        assert np.array_equal(published[-1], out.command)
    assert events == [("command", None), ("after_cycle", 0.0), ("command", None), ("after_cycle", 0.15)]
