"""Closed-loop behaviour of the planner in the MuJoCo world: over relief, and into unseen ground."""

import math

import numpy as np
import pytest

from ado_warp.config import make_config
from ado_warp.course import Course
from ado_warp.courses import ramp_course
from ado_warp.mcap_log import states
from ado_warp.sim import run_sim
from ado_warp.terrain_classes import CONCRETE


def test_closed_loop_climbs_a_ramp(tmp_path):
    """A 15 deg concrete ramp after a 1.5 m run-up: M1-MPPI reaches the goal near the top, and the
    chassis pitch on the incline is the slope's (-15 deg, nose up), the roll small."""
    # no compute latency in the loop: the outcome must not depend on how fast this machine runs
    # the CPU planner (under a loaded test run a measured latency of 50+ ms changed the drive)
    cfg = make_config(mppi={"samples": 128}, sim={"max_time": 15.0, "latency": "off"})
    course = ramp_course(15.0, run_up=1.5, ramp_length=2.5)
    res = run_sim(cfg, course=course, device="cpu", out_dir=tmp_path, progress=False)
    assert res.outcome == "goal", res.table()
    _, s = states(tmp_path / "run.mcap")
    on_ramp = s[:, 0] > course.meta["ramp_start_x"] + 0.6
    assert on_ramp.sum() > 10
    np.testing.assert_allclose(np.median(s[on_ramp, 4]), -math.radians(15.0), atol=math.radians(2.5))
    assert res.max_abs_roll < math.radians(5.0)


def corner_course(size: float = 6.0, resolution: float = 0.05) -> Course:
    """Flat concrete; start at (1, size - 1) facing +x; the route turns 90 deg right after 0.3 m and
    runs 4 m towards -y, onto ground the forward camera has not seen at the start."""
    n = int(round(size / resolution)) + 1
    start = (1.0, size - 1.0, 0.0)
    corner = (1.3, size - 1.0)
    goal = (1.3, size - 5.0)
    return Course("corner", np.zeros((n, n), np.float32), np.full((n, n), CONCRETE, np.int32), resolution, (0.0, 0.0),
                  start, goal, meta={"route": [start[:2], corner, goal]})


def test_route_turning_into_unseen_ground_is_driven(tmp_path):
    """The planner must not stand still in front of unseen ground: within 4 s it follows the turn
    and covers over 2 m of the route. (With the unknown-cell cost on every step of the 4.5 s
    horizon, standing on the known footprint was cheaper than any motion into the unseen turn.)"""
    cfg = make_config(mppi={"samples": 128}, sim={"max_time": 4.0, "latency": "off"})
    course = corner_course()
    res = run_sim(cfg, course=course, device="cpu", out_dir=tmp_path, progress=False)
    _, s = states(tmp_path / "run.mcap")
    progress_down = course.start[1] - s[:, 1].min()  # distance covered along -y
    assert progress_down > 2.0, res.table()
    assert res.outcome in ("goal", "timeout")


def test_pose_estimate_arrives_at_the_pose_rate(tmp_path):
    """sim.pose_rate_hz = 10 with control at 50 Hz (no compute latency): the planner's state (logged
    on /state each cycle) is a new pose every fifth cycle and held in between; at 50 Hz every cycle
    gets a new one. (Before, sim.pose_rate_hz was read by nothing.)"""
    from ado_warp.courses import flat_course

    def held_runs(rate):
        cfg = make_config(mppi={"samples": 32}, sim={"max_time": 1.0, "pose_rate_hz": rate, "latency": "off"})
        run_sim(cfg, course=flat_course(size=4.0), device="cpu", out_dir=tmp_path / f"r{rate}", progress=False)
        _, s = states(tmp_path / f"r{rate}" / "run.mcap")
        s = s[:-1]  # the last record is the final true state
        changed = np.any(np.diff(s, axis=0) != 0.0, axis=1)
        return changed

    slow = held_runs(10.0)
    assert slow.sum() == pytest.approx(len(slow) / 5, abs=2)  # one new pose per 5 cycles
    assert np.all(held_runs(50.0)[5:])  # once moving, every cycle sees a new pose
