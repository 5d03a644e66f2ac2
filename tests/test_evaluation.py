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
    compare_models,
    discount_weights,
    discounted_mean,
    evaluate_models,
    group_stats,
    m3_worse_groups,
    m3_worse_sentence,
    paired_difference,
    pareto_targets,
    rotation_error,
    trajectory_errors,
)
from ado_warp.model_cards import library_entries, model_card, record_benchmark_latency, record_library, write_model_cards
from ado_warp.report import comparison_table
from ado_warp.replay import RELIEF_BINS, WindowSet, collect_windows, grid_terrain
from ado_warp.state import NX, PITCH, ROLL, X, YAW, Z
from ado_warp.terrain_classes import CLASSES

# float64 throughout; the quaternion formula is exact to round-off
TOL = 1e-12


def test_discounted_mean_of_a_constant_is_the_constant():
    # the weights (1-lam)/(1-lam^N) lam^(j-1) sum to 1, so a constant error c gives e = c
    assert discounted_mean(np.full(30, 0.37), 0.9) == pytest.approx(0.37, abs=TOL)
    assert discount_weights(30, 0.9).sum() == pytest.approx(1.0, abs=TOL)
    assert discounted_mean(np.full(7, 2.0), 1.0) == pytest.approx(2.0, abs=TOL)  # lam = 1: the plain mean


def test_discounted_mean_of_a_single_step():
    # lam = 0.9, N = 30: 0.9^30 = 0.0423911583, (1 - 0.9) / (1 - 0.0423911583) = 0.1044267718
    err = np.zeros(30)
    err[0] = 1.0
    assert discounted_mean(err, 0.9) == pytest.approx(0.1044267718, abs=1e-9)
    # the same error at step j = 3 is weighted lam^2 = 0.81 times that: 0.0845856852
    err = np.zeros(30)
    err[2] = 1.0
    assert discounted_mean(err, 0.9) == pytest.approx(0.81 * 0.1044267718, abs=1e-9)
    # batched over leading axes
    assert discounted_mean(np.ones((4, 5, 30)), 0.9).shape == (4, 5)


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

    from ado_warp.data_io import bilinear_heights, load_split
    from ado_warp.kernels.terrain import MapMeta, height_bilinear

    data = load_split(small_data, "test")
    h, origin, res = data["grids"][0]
    m = grid_terrain((h, origin, res), VehicleConfig(), device="cpu")
    np.testing.assert_array_equal(m.heights.numpy(), h)
    np.testing.assert_allclose(m.origin, origin)
    pts = np.random.default_rng(0).uniform(-0.5, 5.5, (64, 2))

    @wp.kernel(module="unique", enable_backward=False)
    def lookup(heights: wp.array2d(dtype=wp.float32), meta: wp.array(dtype=MapMeta), p: wp.array(dtype=wp.vec2), out: wp.array(dtype=float)):
        i = wp.tid()
        out[i] = height_bilinear(heights, meta[0], p[i][0], p[i][1], 0.0)[0]

    out = wp.zeros(64, dtype=float, device="cpu")
    wp.launch(lookup, dim=64, inputs=[m.heights, m.meta, wp.array(pts, dtype=wp.vec2, device="cpu"), out], device="cpu")
    # float32 kernel vs float64 NumPy: ~1e-7 m
    np.testing.assert_allclose(out.numpy(), bilinear_heights(h, origin, res, pts[:, 0], pts[:, 1], fallback=0.0), atol=1e-5)


def test_windows_carry_their_groups(small_data):
    from ado_warp.data_io import load_split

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
    # the paired differences resample the split's courses and list M2 - M3 on every class and relief group
    n_courses = next(c["courses"] for c in rep["comparisons"] if c["group_type"] == "all")
    assert 2 <= n_courses <= len(rep["settings"]["courses"])
    assert f"bootstrap over the {n_courses} courses" in md and "95% CI (course bootstrap)" in md
    assert all(f"| class: {c.name} |" in md for c in CLASSES) and m3_worse_sentence(rep["comparisons"]) in md
    assert all(c["courses"] <= n_courses for c in rep["comparisons"])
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
    assert "**M3 against M2**: " + m3_worse_sentence(rep["comparisons"]) in card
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


# ----------------------------------------------------------------------------------------------
# paired differences clustered by course, and every group where M3 is worse than M2


def _synthetic_windows(courses, classes, reliefs, episodes_per_course, windows_per_episode):
    """A WindowSet without trajectories: course c has ``episodes_per_course[c]`` episodes of
    ``windows_per_episode`` windows each, all on class ``classes[c]`` and relief group ``reliefs[c]``."""
    course, episode, infos = [], [], []
    for c, name in enumerate(courses):
        for _ in range(episodes_per_course[c]):
            infos.append({"course": name, "kind": "terrain", "dominant": classes[c], "relief": 0.0,
                          "relief_group": reliefs[c], "relief_source": "meta"})
            course += [c] * windows_per_episode
            episode += [len(infos) - 1] * windows_per_episode
    course, episode = np.array(course), np.array(episode)
    cls, rel = np.array(classes)[course], np.array(reliefs)[course]
    w = len(course)
    rough = (cls == "rock") | (rel == "steep")
    groups = {"all": np.full(w, "all"), "class": cls, "relief": rel, "kind": np.full(w, "terrain"),
              "rough": np.where(rough, "rough", "not rough"),
              "flat concrete": np.where((cls == "concrete") & (rel == "flat"), "flat concrete", "")}
    empty = np.zeros((w, 0, NX), np.float32)
    return WindowSet(x0=np.zeros((w, NX), np.float32), controls=np.zeros((w, 0, 2), np.float32), truth=empty,
                     label=np.zeros(w, np.int32), episode=episode, grid=np.zeros(w, np.int64), grids=[], groups=groups,
                     infos=infos), course


def _errors(e):
    e = np.asarray(e, np.float64)
    return {"e": e, "e_pos": e / 2, "e_rot": e / 2}


def test_course_bootstrap_is_wider_than_the_episode_bootstrap_and_covers_the_truth():
    # 4 courses x 10 episodes x 5 windows. The true mean difference e(M2) - e(M3) is 0.05; each
    # course adds its own offset (the population of courses has mean offset 0), here
    # +0.25, -0.15, +0.20, +0.02: their mean 0.08 is one standard error sd/sqrt(4) = 0.079 off,
    # an ordinary draw. Episodes add N(0, 0.02), windows N(0, 0.01).
    # Course means 0.30, -0.10, 0.25, 0.07 (sample mean 0.13): the course bootstrap's standard
    # error is sqrt(var_ddof0 / 4) = sqrt(0.0250 / 4) = 0.079, its interval about 0.13 -+ 0.15,
    # which contains 0.05. Treating the 40 episodes as independent gives a standard error of
    # about 0.16 / sqrt(40) = 0.025, an interval about 0.13 -+ 0.05 = [0.08, 0.18]: it misses 0.05.
    truth, offsets = 0.05, np.array([0.25, -0.15, 0.20, 0.02])
    ws, course = _synthetic_windows(["a", "b", "c", "d"], ["sand"] * 4, ["moderate"] * 4, [10] * 4, 5)
    rng = np.random.default_rng(3)
    d = truth + offsets[course] + rng.normal(0.0, 0.02, len(ws.infos))[ws.episode] + rng.normal(0.0, 0.01, len(ws))
    e2 = 0.5 + rng.normal(0.0, 0.05, len(ws))
    errors = {"m2": e2, "m3": e2 - d}
    rows = compare_models(errors, ws, ["m2", "m3"])
    c = next(r for r in rows if r["group_type"] == "all")
    assert c["courses"] == 4 and c["episodes"] == 40 and c["n"] == 200
    assert c["diff"] == pytest.approx(d.mean(), abs=1e-12)
    assert c["lo"] < truth < c["hi"]
    by_episode = paired_difference(e2, e2 - d, ws.episode)
    assert by_episode["clusters"] == 40 and not by_episode["lo"] < truth < by_episode["hi"]
    assert (c["hi"] - c["lo"]) > 2.0 * (by_episode["hi"] - by_episode["lo"])
    # the course interval equals paired_difference on the course ids (same seed, same draws)
    direct = paired_difference(e2, e2 - d, np.array(["a", "b", "c", "d"])[course])
    assert (direct["lo"], direct["hi"]) == (c["lo"], c["hi"])


def test_paired_difference_of_one_course_has_no_interval_and_checks_its_input():
    r = paired_difference([0.3, 0.4, 0.5], [0.2, 0.2, 0.2], ["x", "x", "x"])
    # (0.1 + 0.2 + 0.3) / 3 = 0.2; relative to mean e_a 0.4: 0.5
    assert r["diff"] == pytest.approx(0.2) and r["rel"] == pytest.approx(0.5)
    assert r["lo"] is None and r["hi"] is None and r["clusters"] == 1
    # two courses with windows 0.1, 0.2 (course x) and 0.3 (course y): draws xx, xy, yx, yy give
    # window-weighted means 0.15, 0.2, 0.2, 0.3, so the interval lies within [0.15, 0.3]
    r = paired_difference([0.1, 0.2, 0.3], [0.0, 0.0, 0.0], ["x", "x", "y"])
    assert 0.15 - 1e-12 <= r["lo"] <= r["hi"] <= 0.3 + 1e-12 and r["clusters"] == 2
    with pytest.raises(ValueError, match="e_a, e_b and clusters have lengths 3, 2, 3"):
        paired_difference([1, 2, 3], [1, 2], [0, 0, 1])
    with pytest.raises(ValueError, match="level = 1.5"):
        paired_difference([1.0], [1.0], [0], level=1.5)


# one course per class; (class, relief, e(M2), e(M3)) of each, 10 windows each, constant errors
HAND = [("concrete", "flat", 0.30, 0.20), ("sand", "flat", 0.25, 0.28), ("mud", "moderate", 0.24, 0.30),
        ("grass", "moderate", 0.20, 0.18), ("rock", "steep", 0.40, 0.32), ("stone_dust", "steep", 0.22, 0.20)]


def _hand_report():
    ws, course = _synthetic_windows([f"course-{c}" for c, *_ in HAND], [c for c, *_ in HAND], [r for _, r, *_ in HAND],
                                    [2] * len(HAND), 5)
    e2, e3 = np.array([h[2] for h in HAND])[course], np.array([h[3] for h in HAND])[course]
    errors = {"m1": e2 + 0.3, "m2": e2, "m3": e3}
    report = {"settings": {"courses": [f"course-{c}" for c, *_ in HAND]}, "models": {}}
    for i, m in enumerate(("m1", "m2", "m3")):
        report["models"][m] = {"latency": {"median_ms": 1.0 + i, "device": "cpu"}, "sequential": m != "m1",
                               "groups": group_stats(_errors(errors[m]), ws)}
    report["comparisons"] = compare_models(errors, ws, ["m1", "m2", "m3"])
    report["targets"] = pareto_targets(report)
    return report


def test_every_group_where_m3_is_worse_than_m2_is_listed():
    report = _hand_report()
    # e(M2) - e(M3) by hand: concrete +0.10, sand -0.03, mud -0.06, grass +0.02, rock +0.08,
    # stone dust +0.02; relief flat (0.10 - 0.03) / 2 = +0.035, moderate (-0.06 + 0.02) / 2 = -0.02,
    # steep (0.08 + 0.02) / 2 = +0.05; all (0.10 - 0.03 - 0.06 + 0.02 + 0.08 + 0.02) / 6 = +0.02167;
    # rough = rock + steep = steep: +0.05; flat concrete +0.10; kind terrain = all.
    worse = m3_worse_groups(report["comparisons"])
    assert [(c["group_type"], c["group"]) for c in worse] == [("class", "sand"), ("class", "mud"), ("relief", "moderate")]
    np.testing.assert_allclose([c["diff"] for c in worse], [-0.03, -0.06, -0.02], atol=1e-12)
    allc = next(c for c in report["comparisons"] if c["group"] == "all" and c["a"] == "m2" and c["b"] == "m3")
    assert allc["diff"] == pytest.approx(0.13 / 6, abs=1e-12) and allc["courses"] == 6
    # a class of one course has no interval; a relief group of two courses has one, spanning the two
    # course means (-0.06 and +0.02 for moderate)
    assert worse[0]["courses"] == 1 and worse[0]["lo"] is None
    assert worse[2]["courses"] == 2 and -0.06 - 1e-12 <= worse[2]["lo"] <= worse[2]["hi"] <= 0.02 + 1e-12
    sentence = m3_worse_sentence(report["comparisons"])
    assert sentence.startswith("M3 is worse than M2 (point estimate) on 3 of the ")
    for label in ("class: sand (e(M2) - e(M3) = -0.030, no interval: 1 course)", "class: mud (e(M2) - e(M3) = -0.060",
                  "relief: moderate (e(M2) - e(M3) = -0.020, 95% CI [-0.060, +0.020], 2 courses)"):
        assert label in sentence
    table = comparison_table(report)
    first = table.split("\n\n")[0]  # the M2 - M3 table (then the sentence, the other pairs, the targets)
    lines = {line.split(" | ")[0]: line for line in first.splitlines() if line.startswith("| ")}
    for c in CLASSES:  # every class and relief group gets a row
        assert f"| class: {c.name}" in lines
    for name, *_ in RELIEF_BINS:
        assert f"| relief: {name}" in lines
    flagged = sorted(k for k, line in lines.items() if "**yes**" in line)
    assert flagged == ["| class: mud", "| class: sand", "| relief: moderate"]
    assert "n/a: 1 course" in lines["| class: sand"] and sentence in table
    # the rough targets need intervals above zero: class rock has one course, so it cannot hold
    rock = next(t for t in report["targets"] if t["target"].startswith("class rock"))
    assert rock["holds"] is False and "n/a: 1 course" in rock["detail"]


def test_model_card_names_the_groups_where_m3_is_worse(random_weights, tmp_path):
    import shutil

    report = _hand_report()
    report["settings"].update({"data_dir": "synthetic", "split": "test", "windows": 60, "window_length": 30, "stride": 1,
                               "lambda": 0.9, "dt": 0.15, "device": "cpu", "device_name": "CPU", "latency_samples": 8,
                               "latency_horizon": 30, "latency_repeats": 1, "date": "2026-12-16",
                               "rough": {"class": ["rock"], "relief": ["steep"]},
                               "relief_bins_m": [["flat", 0.0, 0.05], ["moderate", 0.05, 0.3], ["steep", 0.3, None]]})
    shutil.copy(random_weights / "m2.npz", tmp_path / "m2.npz")
    record_library(report, tmp_path, command="test")
    card = model_card("m2", tmp_path)
    assert "bootstrap over the 6 courses of the split" in card
    assert "**M3 against M2**: " + m3_worse_sentence(report["comparisons"]) in card
    assert "class: sand" in card and "class: mud" in card and "relief: moderate" in card
    # a record from before the course clustering is labelled as such, not passed off as course-level
    lib = json.loads((tmp_path / "library.json").read_text())
    del lib["comparison_rows"]
    (tmp_path / "library.json").write_text(json.dumps(lib))
    assert "bootstrap over episodes, recorded before the intervals were clustered by course" in model_card("m2", tmp_path)
