"""Tests of ado_warp.mcap_log: exact round trips, Foxglove layouts, and clear errors."""

from __future__ import annotations

import base64
import json
import math
import struct
import zlib

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from ado_warp import mcap_log
from ado_warp.mcap_log import (
    LogReadError,
    RunLogger,
    commands,
    euler_to_quaternion,
    grids,
    images,
    polylines,
    read_run,
    states,
    trajectories,
)
from ado_warp.state import NX, PITCH, ROLL, YAW

# Quaternion vs rotation-matrix comparison: both are float64 trigonometry of a few terms, so
# they agree to a few ulp of 1.0.
QUAT_TOL = 1e-12


def _random_states(n: int, seed: int = 0) -> np.ndarray:
    """(n, NX) float32 states with a wide spread of magnitudes and signs."""
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, NX)) * rng.choice([1e-6, 1.0, 1e3], size=(n, NX))).astype(np.float32)


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _quat_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """Rotation matrix of a unit quaternion (Hamilton convention, as Foxglove and ROS use)."""
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_states_and_commands_round_trip_exactly(tmp_path):
    path = tmp_path / "runs" / "r.mcap"  # parent folder does not exist yet
    xs = _random_states(50)
    us = _random_states(50, seed=1)[:, :2]
    times = np.arange(50) * 0.02
    with RunLogger(path) as log:
        for t, x, u in zip(times, xs, us):
            log.log_state(t, x)
            log.log_command(t, u, extra={"model": "M2", "latency_ms": 3.25})
    t_x, got_x = states(path)
    t_u, got_u = commands(path)
    assert got_x.dtype == np.float32 and got_x.shape == (50, NX)
    assert np.array_equal(got_x, xs)  # bit-exact float32
    assert np.array_equal(got_u, us)
    # Times are quantised to 1 ns (log_time = round(t * 1e9)).
    np.testing.assert_allclose(t_x, times, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(t_x, t_u)


def test_command_extra_keys_and_non_finite_values(tmp_path):
    path = tmp_path / "c.mcap"
    with RunLogger(path) as log:
        log.log_command(0.5, np.array([1.5, -0.25]), extra={"model": "M1", "costs": {"goal": 2.0, "collision": float("inf")}})
        with pytest.raises(ValueError, match="clash"):
            log.log_command(0.6, np.array([1.0, 0.0]), extra={"speed": 3.0})
    (t, msg), = read_run(path)["topics"]["/command"]
    assert t == 0.5
    assert msg["timestamp"] == {"sec": 0, "nsec": 500_000_000}
    assert (msg["speed"], msg["steer"], msg["model"]) == (1.5, -0.25, "M1")
    assert msg["costs"] == {"goal": 2.0, "collision": None}  # JSON has no inf: written as null


def test_grid_round_trip_exact_with_nan_and_layers(tmp_path):
    path = tmp_path / "g.mcap"
    rng = np.random.default_rng(3)
    elev = rng.normal(size=(7, 11)).astype(np.float32)
    elev[2, 5] = np.nan  # unknown cell
    var = rng.random(size=(7, 11)).astype(np.float32)
    origin, res = (-3.975, 1.1), 0.05  # origin - res/2 does not round-trip in float64 arithmetic
    with RunLogger(path) as log:
        log.log_grid(0.0, elev, origin, res)
        log.log_grid(1.0, {"elevation": elev, "variance": var}, origin, res)
        log.log_grid(1.0, elev[:3, :4], (0.0, 0.0), 0.1, topic="/course", fields=("height",))
    got = grids(path)
    assert [g[0] for g in got] == [0.0, 1.0]
    for _, o, r, layers in got:
        assert o == origin and r == res
        assert layers["elevation"].dtype == np.float32
        assert np.array_equal(layers["elevation"], elev, equal_nan=True)
    assert list(got[1][3]) == ["elevation", "variance"]
    assert np.array_equal(got[1][3]["variance"], var)
    (_, o, r, layers), = grids(path, topic="/course")
    assert (o, r, list(layers)) == ((0.0, 0.0), 0.1, ["height"])
    assert np.array_equal(layers["height"], elev[:3, :4], equal_nan=True)


def test_grid_message_layout_is_foxglove_grid(tmp_path):
    path = tmp_path / "g.mcap"
    ny, nx = 4, 6
    a = np.arange(ny * nx, dtype=np.float32).reshape(ny, nx)
    b = -a
    c = a * 0.5
    with RunLogger(path) as log:
        log.log_grid(2.0, {"elevation": a, "variance": b, "label": c}, (1.0, -2.0), 0.25)
    (_, msg), = read_run(path)["topics"]["/map"]
    assert msg["frame_id"] == "world"
    assert msg["column_count"] == nx
    assert msg["cell_size"] == {"x": 0.25, "y": 0.25}
    assert msg["cell_stride"] == 3 * 4  # 3 float32 fields per cell
    assert msg["row_stride"] == nx * 4 * 3  # = 72 bytes
    assert msg["fields"] == [
        {"name": "elevation", "offset": 0, "type": 7},  # 7 = FLOAT32
        {"name": "variance", "offset": 4, "type": 7},
        {"name": "label", "offset": 8, "type": 7},
    ]
    # Foxglove places the grid by the corner of cell [0, 0]: origin - res / 2 = (0.875, -2.125).
    assert msg["pose"]["position"] == {"x": 0.875, "y": -2.125, "z": 0.0}
    assert msg["pose"]["orientation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    raw = base64.b64decode(msg["data"])
    assert len(raw) == ny * msg["row_stride"]
    # Row = y: cell (iy=3, ix=1), field "variance" sits at 3 * 72 + 1 * 12 + 4 = 232.
    assert np.frombuffer(raw[232:236], "<f4")[0] == b[3, 1] == -19.0


def test_grid_rejects_bad_layers(tmp_path):
    with RunLogger(tmp_path / "g.mcap") as log:
        with pytest.raises(ValueError, match="one shape"):
            log.log_grid(0.0, {"a": np.zeros((3, 4)), "b": np.zeros((4, 3))}, (0, 0), 0.1)
        with pytest.raises(ValueError, match="one field name"):
            log.log_grid(0.0, np.zeros((3, 4)), (0, 0), 0.1, fields=("a", "b"))
        with pytest.raises(ValueError, match="resolution"):
            log.log_grid(0.0, np.zeros((3, 4)), (0, 0), 0.0)


def test_plan_round_trip_exactly_and_scene_update_layout(tmp_path):
    path = tmp_path / "p.mcap"
    plans = [_random_states(20, seed=s) for s in range(3)]
    with RunLogger(path) as log:
        for i, plan in enumerate(plans):
            log.log_trajectory(0.1 * i, plan, color=(0.0, 1.0, 0.0, 0.5))
    got = trajectories(path)
    assert len(got) == 3
    for (t, xs), plan, i in zip(got, plans, range(3)):
        assert t == pytest.approx(0.1 * i, abs=1e-9)
        assert xs.dtype == np.float32 and np.array_equal(xs, plan)
    (_, msg), *_ = read_run(path)["topics"]["/plan"]
    (entity,) = msg["entities"]
    assert entity["frame_id"] == "world" and entity["id"] == "/plan"
    (line,) = entity["lines"]
    assert line["type"] == 0  # LINE_STRIP
    assert line["color"] == {"r": 0.0, "g": 1.0, "b": 0.0, "a": 0.5}
    assert len(line["points"]) == 20
    assert line["points"][4] == {"x": float(plans[0][4, 0]), "y": float(plans[0][4, 1]), "z": float(plans[0][4, 2])}


@pytest.mark.parametrize(
    "roll, pitch, yaw",
    [
        (0.0, 0.0, 0.0),
        (0.3, 0.0, 0.0),
        (0.0, -0.4, 0.0),
        (0.0, 0.0, 2.5),
        (0.2, -0.35, -1.2),
        (-0.6, 0.5, 3.0),
        (-1.0, -1.2, -3.1),
    ],
)
def test_quaternion_matches_zyx_rotation_matrix(roll, pitch, yaw):
    q = euler_to_quaternion(roll, pitch, yaw)
    assert math.isclose(sum(c * c for c in q), 1.0, abs_tol=QUAT_TOL)
    reference = _rot_z(yaw) @ _rot_y(pitch) @ _rot_x(roll)
    np.testing.assert_allclose(_quat_to_matrix(*q), reference, atol=QUAT_TOL)


def test_pose_and_tf_messages(tmp_path):
    path = tmp_path / "s.mcap"
    x = np.zeros(NX, np.float32)
    x[:3] = (1.0, 2.0, 0.5)
    x[PITCH] = 0.3  # positive pitch = nose down
    with RunLogger(path) as log:
        log.log_state(1.25, x)
        x2 = x.copy()
        x2[PITCH], x2[YAW], x2[ROLL] = 0.0, 0.5 * math.pi, 0.0
        log.log_state(1.5, x2)
    topics = read_run(path)["topics"]
    (_, pose), (_, pose2) = topics["/pose"]
    assert pose["frame_id"] == "world"
    assert pose["timestamp"] == {"sec": 1, "nsec": 250_000_000}
    assert pose["pose"]["position"] == {"x": 1.0, "y": 2.0, "z": 0.5}
    o = pose["pose"]["orientation"]
    nose = _quat_to_matrix(o["x"], o["y"], o["z"], o["w"]) @ np.array([1.0, 0.0, 0.0])
    # Body x after pitch 0.3 about y: (cos 0.3, 0, -sin 0.3): the nose points down.
    np.testing.assert_allclose(nose, [math.cos(0.3), 0.0, -math.sin(0.3)], atol=1e-7)  # float32 pitch
    # Yaw pi/2 alone: q = (0, 0, sin(pi/4), cos(pi/4)).
    o2 = pose2["pose"]["orientation"]
    np.testing.assert_allclose([o2["x"], o2["y"], o2["z"], o2["w"]], [0, 0, math.sqrt(0.5), math.sqrt(0.5)], atol=1e-7)
    (_, tf), _ = topics["/tf"]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "base_link")
    assert tf["translation"] == pose["pose"]["position"] and tf["rotation"] == o
    (_, named), _ = topics["/state"]
    assert named["pitch"] == float(np.float32(0.3)) and named["x"] == 1.0


def test_schemas_are_foxglove_json_schemas(tmp_path):
    path = tmp_path / "s.mcap"
    with RunLogger(path) as log:
        log.log_state(0.0, np.zeros(NX))
        log.log_command(0.0, np.zeros(2))
        log.log_trajectory(0.0, np.zeros((3, NX)))
        log.log_grid(0.0, np.zeros((2, 2)), (0.0, 0.0), 0.1)
        log.log_json("/ado/selection", 0.0, {"model": "M3", "scores": np.array([0.1, 0.2, 0.3])})
    expected = {
        "/pose": "foxglove.PoseInFrame",
        "/tf": "foxglove.FrameTransform",
        "/plan": "foxglove.SceneUpdate",
        "/map": "foxglove.Grid",
        "/state": "ado_warp.State",
        "/command": "ado_warp.Command",
        "/ado/selection": "ado_warp.ado.selection",
    }
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    by_id = summary.schemas
    seen = {}
    for ch in summary.channels.values():
        schema = by_id[ch.schema_id]
        assert ch.message_encoding == "json"
        assert schema.encoding == "jsonschema"
        body = json.loads(schema.data)
        assert body["type"] == "object" and body["title"] == schema.name
        seen[ch.topic] = schema.name
    assert seen == expected
    assert read_run(path)["schemas"] == expected
    grid_schema = json.loads(by_id[[c for c in summary.channels.values() if c.topic == "/map"][0].schema_id].data)
    assert grid_schema["properties"]["data"]["contentEncoding"] == "base64"
    assert read_run(path)["topics"]["/ado/selection"][0][1] == {"model": "M3", "scores": [0.1, 0.2, 0.3]}


def test_metadata_record_is_flattened_strings(tmp_path):
    path = tmp_path / "m.mcap"
    meta = {"mppi": {"samples": 256, "temperature": 0.5}, "course": "hills", "use_ado": True}
    with RunLogger(path, metadata=meta):
        pass
    run = read_run(path)
    assert run["metadata"] == {"mppi.samples": "256", "mppi.temperature": "0.5", "course": "hills", "use_ado": "true"}
    assert run["topics"] == {}


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), -0.5])
def test_bad_timestamp_names_the_topic(tmp_path, bad):
    with RunLogger(tmp_path / "t.mcap") as log:
        with pytest.raises(ValueError, match="'/command'"):
            log.log_command(bad, np.zeros(2))
        with pytest.raises(ValueError, match="'/pose'"):
            log.log_state(bad, np.zeros(NX))
        with pytest.raises(ValueError, match="'/events'"):
            log.log_json("/events", bad, {"e": 1})


def test_time_must_not_go_back_per_topic(tmp_path):
    path = tmp_path / "t.mcap"
    with RunLogger(path) as log:
        log.log_command(1.0, np.zeros(2))
        log.log_command(1.0, np.ones(2))  # equal times are fine
        log.log_state(0.5, np.zeros(NX))  # another topic may be behind
        with pytest.raises(ValueError, match="'/command'.*before"):
            log.log_command(0.9, np.zeros(2))
    t, u = commands(path)
    assert t.tolist() == [1.0, 1.0] and u.tolist() == [[0.0, 0.0], [1.0, 1.0]]


def test_topic_keeps_one_schema_and_closed_log_refuses(tmp_path):
    log = RunLogger(tmp_path / "t.mcap")
    log.log_state(0.0, np.zeros(NX))
    with pytest.raises(ValueError, match="'/pose' already carries foxglove.PoseInFrame"):
        log.log_json("/pose", 0.1, {"a": 1})
    log.close()
    log.close()  # idempotent
    with pytest.raises(ValueError, match="closed"):
        log.log_state(0.2, np.zeros(NX))


def test_missing_file_and_not_mcap(tmp_path):
    missing = tmp_path / "nope.mcap"
    with pytest.raises(FileNotFoundError, match="nope.mcap"):
        read_run(missing)
    with pytest.raises(FileNotFoundError, match="nope.mcap"):
        states(missing)
    junk = tmp_path / "junk.mcap"
    junk.write_text("this is not an mcap file, just text\n" * 4)
    with pytest.raises(LogReadError, match="junk.mcap.*not an MCAP"):
        read_run(junk)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.mcap.*empty"):
        grids(empty)


def test_truncated_log_reads_up_to_the_break(tmp_path):
    path = tmp_path / "full.mcap"
    xs = _random_states(3000)
    with RunLogger(path) as log:
        for i, x in enumerate(xs):
            log.log_state(0.02 * i, x)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])  # a writer that died mid-run
    with pytest.warns(UserWarning, match="ends early"):
        t, got = states(cut)
    n = len(t)
    assert 0 < n < len(xs)
    assert np.array_equal(got, xs[:n]) and np.all(np.diff(t) > 0)


def _chunk_indexes(path):
    with open(path, "rb") as f:
        return sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


@pytest.mark.parametrize("where", [0.5, 0.95])  # two places in the compressed records (zstd refuses them or the CRC fails)
def test_corrupt_chunk_is_a_clear_error_with_the_messages_before_it(tmp_path, where):
    path = tmp_path / "run.mcap"
    xs = _random_states(3000)
    with RunLogger(path, metadata={"course": "hills"}) as log:
        for i, x in enumerate(xs):
            log.log_state(0.02 * i, x)
    chunks = _chunk_indexes(path)
    assert len(chunks) >= 3  # 9000 messages of ~300 B overflow the writer's 1 MiB chunks
    second = chunks[1]
    data = bytearray(path.read_bytes())
    mid = second.chunk_start_offset + int(second.chunk_length * where)  # inside the compressed records
    data[mid : mid + 16] = bytes(b ^ 0xFF for b in data[mid : mid + 16])
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    # The messages before the damage: the /state messages of the intact first chunk, as mcap reads it.
    with open(path, "rb") as f:
        records = StreamReader(f, emit_chunks=True).records
        ids = {r.id: r.topic for r in records if isinstance(r, Channel)}
    with open(path, "rb") as f:
        first = next(r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk))
    n_before = sum(isinstance(r, Message) and ids[r.channel_id] == "/state" for r in breakup_chunk(first))
    assert 0 < n_before < len(xs)
    for reader in (read_run, states):
        with pytest.raises(LogReadError, match=rf"bad.mcap: damaged chunk .* at byte {second.chunk_start_offset}") as info:
            reader(bad)
    err = info.value
    assert isinstance(err, ValueError) and err.offset == second.chunk_start_offset
    assert set(err.topics) == {"/pose", "/tf", "/state"} and err.metadata == {"course": "hills"}
    got = np.array([[b[n] for n in mcap_log.STATE_NAMES] for topic, _, _, b in err.messages if topic == "/state"], np.float32)
    assert len(got) == n_before and np.array_equal(got, xs[:n_before])
    assert [t for topic, t, _, _ in err.messages if topic == "/state"] == pytest.approx(0.02 * np.arange(n_before), abs=1e-9)
    with pytest.warns(UserWarning, match="damaged chunk"):
        t, lenient = states(bad, strict=False)
    assert np.array_equal(lenient, xs[:n_before]) and len(t) == n_before
    with pytest.warns(UserWarning, match="damaged chunk"):
        run = read_run(bad, strict=False)
    assert len(run["topics"]["/state"]) == n_before and run["metadata"] == {"course": "hills"}
    assert np.array_equal(states(path)[1], xs)  # the intact file reads in full


def test_command_schema_declares_every_field_the_sim_logs(tmp_path):
    from ado_warp.kernels.mppi import CRITIC_NAMES

    path = tmp_path / "c.mcap"
    extra = {"model": "m1", "latency_ms": 1.5, **{f"cost_{k}": 0.25 for k in CRITIC_NAMES}}  # as ado_warp.sim logs it
    with RunLogger(path) as log:
        log.log_command(0.0, np.array([1.0, 0.1]), extra=extra)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    (schema,) = [summary.schemas[c.schema_id] for c in summary.channels.values() if c.topic == "/command"]
    props = json.loads(schema.data)["properties"]
    (_, body), = read_run(path)["topics"]["/command"]
    assert set(body) == {"timestamp", "speed", "steer", *extra}
    assert set(body) <= set(props)  # each field declared by name, costs included
    assert props["model"] == {"type": "string"} and props["latency_ms"] == {"type": "number"}
    assert all(props[f"cost_{k}"] == {"type": "number"} for k in CRITIC_NAMES)


def test_polyline_round_trip_exact_and_scene_update_layout(tmp_path):
    path = tmp_path / "r.mcap"
    pts = np.random.default_rng(3).normal(size=(40, 3)) * [10.0, 10.0, 0.3]  # float64, not float32-exact
    with RunLogger(path) as log:
        log.log_polyline(0.0, pts)
        log.log_polyline(1.0, pts[:5, :2], topic="/other")  # (N, 2): z = 0
        with pytest.raises(ValueError, match=r"'/route'.*\(N, 2\) or \(N, 3\)"):
            log.log_polyline(2.0, pts[:1])
        with pytest.raises(ValueError, match="'/route'.*finite"):
            log.log_polyline(2.0, np.full((3, 3), np.nan))
    ((t, got),) = polylines(path)
    assert t == 0.0 and got.dtype == np.float64 and np.array_equal(got, pts)
    ((_, flat),) = polylines(path, "/other")
    assert np.array_equal(flat, np.column_stack([pts[:5, :2], np.zeros(5)]))
    run = read_run(path)
    assert run["schemas"]["/route"] == "foxglove.SceneUpdate"
    ((_, body),) = run["topics"]["/route"]
    (entity,) = body["entities"]
    assert entity["frame_id"] == "world" and entity["id"] == "/route"
    (line,) = entity["lines"]
    assert line["type"] == 0 and line["points"][7] == {"x": pts[7, 0], "y": pts[7, 1], "z": pts[7, 2]}  # LINE_STRIP


def test_state_shape_is_checked(tmp_path):
    with RunLogger(tmp_path / "s.mcap") as log:
        with pytest.raises(ValueError, match=f"shape \\({NX},\\)"):
            log.log_state(0.0, np.zeros(NX - 1))
        with pytest.raises(ValueError, match="'/plan'"):
            log.log_trajectory(0.0, np.zeros((5, 3)))


def _png_chunks(png: bytes) -> dict[bytes, bytes]:
    """{chunk type: data} of a PNG file (IDAT chunks joined), read by the PNG specification."""
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    out: dict[bytes, bytes] = {}
    i = 8
    while i < len(png):
        (n,), kind = struct.unpack(">I", png[i : i + 4]), png[i + 4 : i + 8]
        out[kind] = out.get(kind, b"") + png[i + 8 : i + 8 + n]
        i += 12 + n  # length, type, data, CRC
    return out


def test_image_round_trip_is_exact(tmp_path):
    path = tmp_path / "i.mcap"
    rng = np.random.default_rng(5)
    a = rng.integers(0, 256, size=(6, 9, 3), dtype=np.uint8)
    b = rng.integers(0, 256, size=(4, 5, 3), dtype=np.uint8)
    with RunLogger(path) as log:
        log.log_image(0.25, a)
        log.log_image(0.5, b[:, ::-1])  # a non-contiguous view
        log.log_image(0.5, a, topic="/camera/left", frame_id="left_camera")
    got = images(path)
    assert [t for t, _ in got] == [0.25, 0.5]
    for (_, img), want in zip(got, (a, b[:, ::-1])):
        assert img.dtype == np.uint8 and img.shape == want.shape and np.array_equal(img, want)  # PNG is lossless
    ((_, left),) = images(path, "/camera/left")
    assert np.array_equal(left, a)
    (_, msg), _ = read_run(path)["topics"]["/camera/rgb"]
    assert msg["format"] == "png" and msg["frame_id"] == "camera"
    assert msg["timestamp"] == {"sec": 0, "nsec": 250_000_000}
    assert read_run(path)["topics"]["/camera/left"][0][1]["frame_id"] == "left_camera"


def test_image_png_holds_the_channels_in_rgb_order(tmp_path):
    # One pixel (R, G, B) = (200, 30, 7): whatever PNG row filter the encoder picks, a single
    # pixel has no left or upper neighbour (all predictors 0), so the inflated IDAT is the
    # filter byte followed by the raw R, G, B bytes.
    path = tmp_path / "p.mcap"
    with RunLogger(path) as log:
        log.log_image(0.0, np.array([[[200, 30, 7]]], np.uint8))
    ((_, msg),) = read_run(path)["topics"]["/camera/rgb"]
    chunks = _png_chunks(base64.b64decode(msg["data"]))
    width, height, depth, colour = struct.unpack(">IIBB", chunks[b"IHDR"][:10])
    assert (width, height, depth, colour) == (1, 1, 8, 2)  # colour type 2 = truecolour RGB
    assert zlib.decompress(chunks[b"IDAT"])[1:] == bytes([200, 30, 7])


@pytest.mark.parametrize(
    "bad, what",
    [
        (np.zeros((4, 5, 3), np.float32), r"shape \(4, 5, 3\) dtype float32"),
        (np.zeros((4, 5), np.uint8), r"shape \(4, 5\) dtype uint8"),
        (np.zeros((4, 5, 4), np.uint8), r"shape \(4, 5, 4\) dtype uint8"),
        (np.zeros((0, 5, 3), np.uint8), r"shape \(0, 5, 3\) dtype uint8"),
        (np.zeros((4, 5, 3), np.uint16), r"shape \(4, 5, 3\) dtype uint16"),
        ([[[1, 2, 3]]], r"shape \(1, 1, 3\) dtype int64"),  # a list is not silently narrowed to uint8
    ],
)
def test_image_rejects_bad_rgb_naming_shape_and_dtype(tmp_path, bad, what):
    path = tmp_path / "b.mcap"
    with RunLogger(path) as log:
        with pytest.raises(ValueError, match=rf"'/camera/rgb': rgb must be a uint8 array of shape \(H, W, 3\).*{what}"):
            log.log_image(0.0, bad)
        with pytest.raises(ValueError, match="frame_id"):
            log.log_image(0.0, np.zeros((2, 2, 3), np.uint8), frame_id="")
        with pytest.raises(ValueError, match="'/camera/rgb'"):
            log.log_image(float("nan"), np.zeros((2, 2, 3), np.uint8))
    assert images(path) == []  # nothing was written


def test_images_reader_names_the_topic_of_a_bad_message(tmp_path):
    path = tmp_path / "r.mcap"
    with RunLogger(path) as log:
        log.log_json("/camera/rgb", 0.0, {"format": "png", "data": base64.b64encode(b"not a png").decode()})
        log.log_json("/camera/bmp", 0.0, {"format": "bmp", "data": ""})
    with pytest.raises(LogReadError, match="'/camera/rgb'.*cannot decode the 9 bytes"):
        images(path)
    with pytest.raises(LogReadError, match="'/camera/bmp'.*format 'bmp'"):
        images(path, "/camera/bmp")


def test_image_schema_declares_every_field_written(tmp_path):
    path = tmp_path / "s.mcap"
    with RunLogger(path) as log:
        log.log_image(0.0, np.zeros((2, 3, 3), np.uint8))
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    ((ch, schema),) = [(c, summary.schemas[c.schema_id]) for c in summary.channels.values()]
    assert (ch.topic, ch.message_encoding, schema.name, schema.encoding) == (
        "/camera/rgb", "json", "foxglove.CompressedImage", "jsonschema")
    body_schema = json.loads(schema.data)
    assert body_schema["type"] == "object" and body_schema["title"] == "foxglove.CompressedImage"
    props = body_schema["properties"]
    ((_, body),) = read_run(path)["topics"]["/camera/rgb"]
    assert set(body) == {"timestamp", "frame_id", "data", "format"} == set(props)
    assert props["data"] == {"type": "string", "contentEncoding": "base64"}
    assert props["frame_id"] == props["format"] == {"type": "string"}
    assert set(props["timestamp"]["properties"]) == set(body["timestamp"]) == {"sec", "nsec"}


def test_public_names():
    for name in mcap_log.__all__:
        assert hasattr(mcap_log, name)
