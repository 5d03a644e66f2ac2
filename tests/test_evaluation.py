"""Evaluation of the model library: the discounted error, rotation error, and the eval path end to end."""

import csv
import json
import math

import cv2
import numpy as np
import pytest

from ado_warp.cli import main as cli_main
from ado_warp.config import VehicleConfig
from ado_warp.evaluation import (
    collect_windows,
    discount_weights,
    discounted_error,
    evaluate_models,
    grid_terrain,
    library_entries,
    record_benchmark_latency,
    record_library,
    rotation_error,
    trajectory_errors,
    write_model_cards,
)
from ado_warp.state import NX, PITCH, ROLL, X, YAW, Z

# float64 throughout; the quaternion formula is exact to round-off
TOL = 1e-12


def test_discounted_error_of_a_constant_is_the_constant():
    # the weights (1-lam)/(1-lam^N) lam^(j-1) sum to 1, so a constant error c gives e = c
    assert discounted_error(np.full(30, 0.37), 0.9) == pytest.approx(0.37, abs=TOL)
    assert discount_weights(30, 0.9).sum() == pytest.approx(1.0, abs=TOL)
    assert discounted_error(np.full(7, 2.0), 1.0) == pytest.approx(2.0, abs=TOL)  # lam = 1: the plain mean


def test_discounted_error_of_a_single_step():
    # lam = 0.9, N = 30: 0.9^30 = 0.0423911583, (1 - 0.9) / (1 - 0.0423911583) = 0.1044267718
    err = np.zeros(30)
    err[0] = 1.0
    assert discounted_error(err, 0.9) == pytest.approx(0.1044267718, abs=1e-9)
    # the same error at step j = 3 is weighted lam^2 = 0.81 times that: 0.0845856852
    err = np.zeros(30)
    err[2] = 1.0
    assert discounted_error(err, 0.9) == pytest.approx(0.81 * 0.1044267718, abs=1e-9)
    # batched over leading axes
    assert discounted_error(np.ones((4, 5, 30)), 0.9).shape == (4, 5)


def _rot(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


@pytest.mark.parametrize(
    "a, b, angle",
    [
        ((0.0, 0.0, 0.3), (0.0, 0.0, 0.0), 0.3),  # pure yaw
        ((0.2, 0.0, 1.0), (0.0, 0.0, 1.0), 0.2),  # pure roll at any yaw
        ((0.0, 3.1, 0.0), (0.0, 0.0, 0.0), 3.1),  # large pitch
        ((0.0, 0.0, 3.1), (0.0, 0.0, -3.1), 2 * math.pi - 6.2),  # across the yaw wrap: 0.0831853
        ((0.1, 0.2, 0.5), (0.1 + math.pi, math.pi - 0.2, 0.5 + math.pi), 0.0),  # the same rotation, other Euler angles
    ],
)
def test_rotation_error_of_known_rotations(a, b, angle):
    assert rotation_error(np.array(a), np.array(b)) == pytest.approx(angle, abs=1e-9)


def test_rotation_error_matches_the_rotation_matrix_angle(rng):
    # reference: angle = arccos((trace(R1^T R2) - 1) / 2), fine away from 0 and pi
    a = rng.uniform(-0.8, 0.8, (50, 3))
    b = a + rng.uniform(-0.5, 0.5, (50, 3))
    ref = [math.acos(np.clip((np.trace(_rot(*p).T @ _rot(*q)) - 1) / 2, -1, 1)) for p, q in zip(a, b)]
    np.testing.assert_allclose(rotation_error(a, b), ref, atol=1e-7)


def test_trajectory_errors_split_into_position_and_rotation():
    truth = np.zeros((2, 30, NX))
    pred = truth.copy()
    pred[0, :, X] += 0.3
    pred[0, :, Z] += 0.4  # 3-D distance 0.5 m at every step
    pred[1, :, YAW] += 0.25
    pred[1, :, ROLL] += 0.0
    err = trajectory_errors(pred, truth, 0.9)
    np.testing.assert_allclose(err["e_pos"], [0.5, 0.0], atol=TOL)
    np.testing.assert_allclose(err["e_rot"], [0.0, 0.25], atol=1e-9)
    np.testing.assert_allclose(err["e"], err["e_pos"] + err["e_rot"], atol=TOL)
    pred[1, 3, PITCH] = np.nan  # a diverged prediction is an infinite error, never silently small
    assert np.isinf(trajectory_errors(pred, truth, 0.9)["e"][1])


# ----------------------------------------------------------------------------------------------
# end to end on a small generated data set

N_SMALL = 8  # window length of the library-call test (more windows than 30)


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory):
    from ado_warp.models.m2 import m2_arch, random_m2_arrays
    from ado_warp.models.m3 import m3_arch, random_m3_arrays
    from ado_warp.models.weights import save_weights

    rng = np.random.default_rng(7)
    wdir = tmp_path_factory.mktemp("weights")
    save_weights(wdir / "m2.npz", model="m2", arch=m2_arch(0.15), arrays=random_m2_arrays(rng, scale=0.2),
                 meta={"val": {"e": 0.5}, "date": "2026-01-01"})
    save_weights(wdir / "m3.npz", model="m3", arch=m3_arch(0.15), arrays=random_m3_arrays(rng, out_std=0.02),
                 meta={"val": {"e": 0.7}})
    return wdir


def test_grid_terrain_lookup_equals_the_course_grid(small_data):
    import warp as wp

    from ado_warp.dataset import bilinear_heights, load_split
    from ado_warp.kernels.terrain import MapMeta, height_bilinear

    data = load_split(small_data, "test")
    h, origin, res = data["grids"][0]
    m = grid_terrain((h, origin, res), VehicleConfig(), device="cpu")
    np.testing.assert_array_equal(m.heights.numpy(), h)
    np.testing.assert_allclose(m.origin, origin)
    pts = np.random.default_rng(0).uniform(-0.5, 5.5, (64, 2))

    @wp.kernel
    def lookup(heights: wp.array2d(dtype=wp.float32), meta: wp.array(dtype=MapMeta), p: wp.array(dtype=wp.vec2), out: wp.array(dtype=float)):
        i = wp.tid()
        out[i] = height_bilinear(heights, meta[0], p[i][0], p[i][1], 0.0)[0]

    out = wp.zeros(64, dtype=float, device="cpu")
    wp.launch(lookup, dim=64, inputs=[m.heights, m.meta, wp.array(pts, dtype=wp.vec2, device="cpu"), out], device="cpu")
    # float32 kernel vs float64 NumPy: ~1e-7 m
    np.testing.assert_allclose(out.numpy(), bilinear_heights(h, origin, res, pts[:, 0], pts[:, 1]), atol=1e-5)


def test_windows_carry_their_groups(small_data):
    from ado_warp.dataset import load_split

    data = load_split(small_data, "test")
    ws = collect_windows(data, data_dir=small_data, length=N_SMALL)
    assert ws.controls.shape == (len(ws), N_SMALL, 2) and ws.truth.shape == (len(ws), N_SMALL, NX)
    # the small set has single-class courses at reliefs 0, 0.15, 0.3 m: relief from the course meta
    assert {i["relief_source"] for i in ws.infos} == {"meta"}
    assert set(ws.groups["relief"]) <= {"flat", "moderate", "steep"}
    rough = ws.groups["rough"] == "rough"
    np.testing.assert_array_equal(rough, (ws.groups["class"] == "rock") | (ws.groups["relief"] == "steep"))
    assert len(ws.grids) <= len(set(data["episode_file"].tolist()))


def test_evaluate_models_small_end_to_end(small_data, random_weights, tmp_path):
    w = {m: str(random_weights / f"{m}.npz") for m in ("m2", "m3")}
    rep = evaluate_models(small_data, tmp_path / "ev", device="cpu", samples=64, horizon=N_SMALL, weights=w,
                          latency_repeats=2, progress=False)
    assert set(rep["models"]) == {"m1", "m2", "m3"}
    for name, r in rep["models"].items():
        assert r["latency"]["median_ms"] > 0 and r["latency"]["samples"] == 64
        allrow = next(g for g in r["groups"] if g["group_type"] == "all")
        assert allrow["n"] == rep["settings"]["windows"] and np.isfinite(allrow["e_mean"]) and allrow["e_var"] >= 0
    assert rep["models"]["m1"]["sequential"] is False and rep["models"]["m3"]["sequential"] is True
    files = rep["files"]
    md = open(files["markdown"]).read()
    assert "| all |" in md and "M3 var" in md and "rollout latency" in md
    rows = list(csv.DictReader(open(files["csv"])))
    assert {r["model"] for r in rows} == {"m1", "m2", "m3"} and all(float(r["e_var"]) >= 0 for r in rows)
    assert json.loads(open(files["json"]).read())["settings"]["lambda"] == 0.9
    for key in ("errors_png", "pareto_png"):
        img = cv2.imread(files[key])
        assert img is not None and img.shape[0] > 200 and img.shape[1] > 300 and img.std() > 5

    # the record beside the weights feeds the cards and `ado-warp models`
    imported = {"GPU Y": {"device": "cuda:0", "date": "2026-12-15", "K": 2000, "H": 30, "graph": True,
                          "median_ms": {"m1": 0.1, "m2": 0.2}, "impl": {"m1": "a", "m2": "b"}}}
    (random_weights / "library.json").write_text(json.dumps({"rollout_benchmarks": imported}))
    record_library(rep, random_weights, command="test")
    # the record keeps rollout latencies imported from benchmark runs (`ado-warp models --record-bench`)
    assert json.loads((random_weights / "library.json").read_text())["rollout_benchmarks"] == imported
    cards = write_model_cards(random_weights)
    assert [c.name for c in cards] == ["m2.md", "m3.md"]
    card = cards[0].read_text()
    assert "rollout latency" in card and "GPU Y (cuda:0, 2026-12-15" in card and "Not evaluated yet" not in card
    lib = json.loads((random_weights / "library.json").read_text())
    del lib["rollout_benchmarks"]
    (random_weights / "library.json").write_text(json.dumps(lib))
    card = write_model_cards(random_weights)[0].read_text()
    assert "rollout latency" in card and "other devices" not in card and "Not evaluated yet" not in card
    entries = {e["name"]: e for e in library_entries(random_weights)}
    assert entries["m1"]["params"] == 0 and entries["m1"]["weights"] is None
    assert entries["m2"]["params"] == 10 * 64 + 64 + 64 * 64 + 64 + 64 * 5 + 5  # 5,189
    assert entries["m2"]["val_e"] == 0.5 and entries["m3"]["latency_ms"] > 0


def test_cli_eval_models_and_models(small_data, random_weights, tmp_path, capsys):
    out = tmp_path / "cli"
    rc = cli_main(["eval-models", "--out", str(out), "--data", str(small_data), "--device", "cpu", "--samples", "32",
                   "--repeats", "1", "--weights-dir", str(random_weights), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "| all |" in text and (out / "eval.csv").is_file() and (out / "eval_pareto.png").is_file()
    assert cli_main(["models", "--weights-dir", str(random_weights)]) == 0
    listing = capsys.readouterr().out.splitlines()
    assert listing[0].split()[:3] == ["model", "rollout", "params"]
    body = {line.split()[0]: line for line in listing[2:]}
    assert "parallel" in body["m1"] and "sequential" in body["m3"] and "m2.npz" in body["m2"]


def _bench_record(name, model, median_s, device_name="GPU X"):
    return {"name": name, "stats": {"median": median_s},
            "extra_info": {"device": "cuda:0", "device_name": device_name, "K": 2000, "H": 30, "model": model,
                           "impl": f"warp-{model}-impl", "graph": True}}


def test_record_bench_adds_device_latency_to_library_and_cards(random_weights, tmp_path, capsys):
    bench = tmp_path / "bench.json"
    bench.write_text(json.dumps({"datetime": "2026-12-15T01:38:17", "benchmarks": [
        _bench_record("test_rollout_warp[cuda:0-m1-auto]", "m1", 62.6e-6),
        _bench_record("test_rollout_warp[cuda:0-m2-auto]", "m2", 0.7183e-3),
        _bench_record("test_rollout_warp[cuda:0-m3-auto]", "m3", 2.1625e-3),
        _bench_record("test_rollout_warp[cuda:0-m2-fused-scalar]", "m2", 1.7e-3),  # not the auto path: ignored
        _bench_record("test_rollout_torch[cuda:0-m2-eager]", "m2", 0.13),  # the peer: ignored
    ]}))
    assert cli_main(["models", "--weights-dir", str(random_weights), "--record-bench", str(bench)]) == 0
    lib = json.loads((random_weights / "library.json").read_text())
    rec = lib["rollout_benchmarks"]["GPU X"]
    assert rec["median_ms"] == {"m1": 0.0626, "m2": 0.7183, "m3": 2.1625} and rec["date"] == "2026-12-15"
    card = (random_weights / "m3.md").read_text()
    assert "GPU X (cuda:0, 2026-12-15" in card and "M3 2.163 ms" in card and "M1 < M2 < M3: yes" in card
    # bad input names the file
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json.*not a pytest-benchmark JSON"):
        record_benchmark_latency(tmp_path / "bad.json", random_weights)
    (tmp_path / "empty.json").write_text(json.dumps({"benchmarks": []}))
    with pytest.raises(ValueError, match="holds no test_rollout_warp"):
        record_benchmark_latency(tmp_path / "empty.json", random_weights)


@pytest.mark.parametrize(
    "argv, match",
    [
        (["eval-models", "--out", "x", "--data", "/nonexistent-data-set"], "no such data-set folder"),
        (["eval-models", "--out", "x", "--models", "m9"], "unknown"),
    ],
)
def test_cli_eval_models_bad_input(argv, match, capsys):
    assert cli_main(argv) == 2
    assert match in capsys.readouterr().err
