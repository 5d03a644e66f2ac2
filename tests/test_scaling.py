"""The latency scaling sweep (ado_warp.scaling, scripts/scaling.py) on the CPU, at tiny sizes."""

import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from ado_warp import scaling
from ado_warp.config import ConfigError
from ado_warp.plot import MODEL_BGR
from ado_warp.provenance import device_info
from script_loader import load_script

ROOT = Path(__file__).resolve().parents[1]
KS, HS, K_FIXED, H_FIXED = (8, 16), (5, 10), 16, 5


@pytest.fixture(scope="module")
def rows():
    """m1: K sweep {8, 16} at H = 5, H sweep {5, 10} at K = 16 (the point (16, 5) in both), the
    MPPI-Generic point; one m2 point (K = 8, H = 5)."""
    lines = []
    m1 = scaling.measure(["m1"], KS, HS, "cpu", repeats=2, warmup=1, k_fixed=K_FIXED, h_fixed=H_FIXED, log=lines.append)
    m2 = scaling.measure(["m2"], [8], [], "cpu", repeats=2, warmup=0, k_fixed=K_FIXED, h_fixed=H_FIXED, mppi_generic=True,
                         log=lines.append)  # fmt: skip
    assert len(lines) == len(m1) + len(m2)  # one progress line per point
    return m1 + m2


def test_map_size_is_the_default_or_the_fewest_cells_that_cover_the_reach():
    # reach = 1.2 m/s * H * 0.15 s; the default 12.8 m map covers it up to H = 35 (6.3 m <= 6.4 m)
    assert scaling.map_size_for(30) == 12.8
    assert scaling.map_size_for(35) == 12.8
    assert scaling.map_size_for(36) == pytest.approx(13.0)  # 2 * 6.48 = 12.96 m -> 260 cells of 0.05 m = 13.0 m
    assert scaling.map_size_for(50) == pytest.approx(18.0)  # 2 * 9 m
    assert scaling.map_size_for(100) == pytest.approx(36.0)  # 2 * 18 m, 720 cells


def test_grid_runs_each_sweep_once_and_the_mppi_generic_point_for_m1_only():
    g = scaling.grid(["m1", "m2"], KS, HS, k_fixed=K_FIXED, h_fixed=H_FIXED)
    assert g == [("m1", 8, 5, ["K"]), ("m1", 16, 5, ["K", "H"]), ("m1", 16, 10, ["H"]),
                 ("m2", 8, 5, ["K"]), ("m2", 16, 5, ["K", "H"]), ("m2", 16, 10, ["H"]),
                 ("m1", 2048, 100, ["mppi-generic"])]  # fmt: skip
    assert all(p[0] != "m1" or "mppi-generic" not in p[3] for p in scaling.grid(["m1"], KS, HS, mppi_generic=False))
    assert all("mppi-generic" not in p[3] for p in scaling.grid(["m2", "m3"], KS, HS))
    default = scaling.grid(["m1"], scaling.K_GRID, scaling.H_GRID)
    assert len(default) == 7 + 4 + 1  # K = 2000, H = 30 is in both sweeps


def test_rows_are_complete_and_finite(rows):
    assert [(r.model, r.samples, r.horizon) for r in rows] == [("m1", 8, 5), ("m1", 16, 5), ("m1", 16, 10),
                                                               ("m1", 2048, 100), ("m2", 8, 5)]  # fmt: skip
    for r in rows:
        lat = np.asarray(r.latencies_ms, np.float64)
        assert lat.shape == (2,) and np.all(np.isfinite(lat)) and np.all(lat > 0)
        assert r.median_ms == pytest.approx(float(np.median(lat)))
        assert r.p90_ms == pytest.approx(lat.min() + 0.9 * (lat.max() - lat.min()))  # linear interpolation, 2 values
        assert r.mean_ms == pytest.approx(lat.mean()) and r.min_ms == pytest.approx(lat.min())
        assert r.min_ms <= r.median_ms <= r.p90_ms
        assert math.isfinite(r.build_s) and r.build_s >= 0 and math.isfinite(r.first_step_s) and r.first_step_s > 0
        assert r.graph is True  # the planner's captured cycle (Warp's CPU graph here)
        assert r.repeats == 2
        assert r.map_size / 2 >= 1.2 * r.horizon * 0.15 - 1e-9
    assert rows[0].impl == "kernel" and rows[-1].impl != "kernel"
    gen = rows[3]
    assert gen.sweeps == ["mppi-generic"] and gen.map_size == pytest.approx(36.0)
    assert gen.note == "MPPI-Generic point; their RTX 4090 figure 0.146 ms"
    assert all(r.note == "" for r in rows if r is not gen)


def test_table_lists_every_point(rows):
    md = scaling.table(rows, device_info("cpu"))
    for r in rows:
        line = (f"| {r.model} | {r.impl} | {r.samples} | {r.horizon} | {', '.join(r.sweeps)} | {r.map_size:g} | yes | "
                f"{r.median_ms:.3f} | {r.p90_ms:.3f} |")  # fmt: skip
        assert line in md, line
    assert md.count("\n| m1 |") + md.count("\n| m2 |") == len(rows)
    gen = rows[3]
    assert f"{gen.median_ms / 0.146:.2f} x their 0.146 ms" in md
    assert "Device: cpu" in md


def test_json_carries_every_row(rows, tmp_path):
    d = json.loads(scaling.to_json(rows, {"device": "cpu"}))
    assert d["meta"] == {"device": "cpu"}
    assert [(r["model"], r["samples"], r["horizon"], r["median_ms"]) for r in d["rows"]] == [
        (r.model, r.samples, r.horizon, r.median_ms) for r in rows]  # fmt: skip


def _count(img, area, bgr) -> int:
    x0, y0, x1, y1 = area
    return int(np.all(img[y0 + 1 : y1, x0 + 1 : x1] == np.array(bgr, np.uint8), axis=-1).sum())


def test_plot_is_a_png_with_lines_in_both_panels(rows, tmp_path):
    out = scaling.plot(rows, tmp_path / "sub" / "scaling.png", device_info("cpu"))
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = cv2.imread(str(out))
    assert img.shape == (scaling.PLOT_H, scaling.PLOT_W, 3)
    k_area, h_area = scaling.plot_areas()
    assert k_area[2] <= h_area[0]  # side by side
    assert _count(img, k_area, MODEL_BGR["m1"]) > 50 and _count(img, h_area, MODEL_BGR["m1"]) > 50
    assert _count(img, k_area, MODEL_BGR["m2"]) > 20  # m2's point is in the K sweep only
    assert _count(img, h_area, MODEL_BGR["m2"]) == 0
    assert _count(img, h_area, scaling.OURS_BGR) > 10 and _count(img, h_area, scaling.THEIRS_BGR) > 10
    assert _count(img, k_area, scaling.OURS_BGR) == 0
    with pytest.raises(ValueError, match="must end in .png"):
        scaling.plot(rows, tmp_path / "scaling.jpg")


def test_bad_arguments_are_refused_before_any_timing():
    lines = []
    for kw, message in [({"models": ["m9"]}, "models"), ({"ks": [1]}, "ks = "), ({"hs": [0]}, "hs = "),
                        ({"ks": [8.5]}, "ks = "), ({"repeats": 0}, "repeats = 0"), ({"warmup": -1}, "warmup = -1"),
                        ({"k_fixed": 1}, "k_fixed")]:  # fmt: skip
        args = {"models": ["m1"], "ks": [8], "hs": [5], "device": "cpu", "repeats": 1, "warmup": 0} | kw
        with pytest.raises(ValueError, match=message):
            scaling.measure(**args, log=lines.append)
    # H = 300: reach 54 m needs a 108 m map, above map.size's 100 m limit; K = 8 at H = 30 would run first
    with pytest.raises(ConfigError, match=r"H = 300 .*map.size = 108"):
        scaling.measure(["m1"], [8], [300], "cpu", repeats=1, warmup=0, log=lines.append)
    assert lines == []


def _cli():
    return load_script("scripts/scaling.py")


def test_the_cli_writes_the_table_json_and_plot(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "scaling.py"), "--models", "m1", "--k", "8,16", "--h", "5,10",
                        "--k-fixed", "16", "--h-fixed", "5", "--no-mppi-generic", "--device", "cpu", "--repeats", "2",
                        "--warmup", "0", "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    d = json.loads((tmp_path / "scaling.json").read_text())
    assert [(x["samples"], x["horizon"]) for x in d["rows"]] == [(8, 5), (16, 5), (16, 10)]
    assert d["meta"]["device"] == "cpu" and d["meta"]["repeats"] == 2
    md = (tmp_path / "scaling.md").read_text()
    assert md in r.stdout and md.count("\n| m1 |") == 3
    assert cv2.imread(str(tmp_path / "scaling.png")).shape == (scaling.PLOT_H, scaling.PLOT_W, 3)
    assert "[1/3] m1 K = 8 H = 5" in r.stderr and "[3/3] m1 K = 16 H = 10" in r.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--models", "m9"], "--models 'm9'"),
        (["--models", ""], "--models ''"),
        (["--k", "8,x"], "--k '8,x'"),
        (["--k", "1"], "--k '1'"),
        (["--h", "0,5"], "--h '0,5'"),
        (["--k-fixed", "1"], "--k-fixed 1"),
        (["--h-fixed", "0"], "--h-fixed 0"),
        (["--repeats", "0"], "--repeats 0"),
        (["--warmup", "-1"], "--warmup -1"),
        (["--repeats", "many"], "--repeats"),
        (["--device", "cuda:99"], "--device 'cuda:99'"),
        (["--h", "300"], "H = 300"),
    ],
)
def test_the_cli_refuses_bad_options_with_exit_code_2(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    try:
        rc = _cli().main(["--models", "m1", "--k", "8", "--h", "5", "--h-fixed", "5", "--k-fixed", "8", "--device", "cpu",
                          "--out", str(out), *args])  # fmt: skip
    except SystemExit as e:  # argparse's p.error
        rc = e.code
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not out.exists()
