"""The main job, run small: closed loop on a flat course, its outputs, and its error paths."""

import json
import re

import cv2
import numpy as np
import pytest

from ado_warp.cli import main
from ado_warp.config import make_config
from ado_warp.courses import flat_course
from ado_warp.mcap_log import grids, read_run, states, trajectories
from ado_warp.sim import run_sim

SMALL = dict(mppi={"samples": 128}, sim={"max_time": 12.0})


def test_closed_loop_reaches_goal_on_flat_ground_and_writes_outputs(tmp_path):
    cfg = make_config(**SMALL)
    course = flat_course(size=4.0)
    res = run_sim(cfg, course=course, device="cpu", out_dir=tmp_path, progress=False)
    assert res.outcome == "goal", res.table()
    # 3 m straight at up to 1.2 m/s: at least 2.5 s, well under the 12 s limit
    assert 2.5 < res.traversal_time < 10.0
    assert res.path_length == pytest.approx(3.0, abs=0.5)
    assert res.max_abs_roll < 0.05 and res.max_abs_pitch < 0.1
    # log: states from start to goal, plans and the map, the summary
    t, s = states(tmp_path / "run.mcap")
    assert len(t) == res.cycles + 1 and np.all(np.diff(t) > 0)
    assert np.linalg.norm(s[-1, :2] - np.array(course.goal)) < cfg.sim.goal_tolerance + 0.05
    assert len(trajectories(tmp_path / "run.mcap")) >= res.cycles // 5
    g = grids(tmp_path / "run.mcap")
    assert g and np.isfinite(g[-1][3]["elevation"]).sum() > 100  # the camera mapped the ground
    assert "/summary" in read_run(tmp_path / "run.mcap")["topics"]
    img = cv2.imread(str(tmp_path / "course.png"))
    assert img is not None and img.shape[0] > 200
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["outcome"] == "goal" and summary["samples"] == 128
    assert "goal reached" in res.table()


def test_cli_sim_small_run(tmp_path, capsys):
    rc = main(["sim", "--course", "flat", "--samples", "64", "--max-time", "12", "--out", str(tmp_path), "--no-progress", "--device", "cpu"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "goal reached" in out and "planner latency" in out and str(tmp_path) in out
    assert (tmp_path / "run.mcap").is_file() and (tmp_path / "course.png").is_file()


@pytest.mark.parametrize(
    "argv,match",
    [
        (["--course", "missing/world.npz"], "no such .npz file"),
        (["--course", "moon"], "unknown course 'moon'"),
        (["--samples", "0"], r"mppi.samples = 0 is out of range"),
        (["--model", "m9"], "--model 'm9': known models"),
        (["--config", "nope.toml"], "config file not found: nope.toml"),
    ],
)
def test_cli_bad_input_is_a_clear_error(tmp_path, capsys, argv, match):
    rc = main(["sim", "--out", str(tmp_path), "--no-progress", *argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert "ado-warp: error:" in err
    assert re.search(match, err), err
