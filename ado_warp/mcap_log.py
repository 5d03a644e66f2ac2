"""Run logs as MCAP files that open in Foxglove: the writer :class:`RunLogger`.

The log format is defined in three modules: this one writes, :mod:`ado_warp.mcap_reader` reads
(its public names are re-exported here, so ``from ado_warp.mcap_log import states`` works) and
:mod:`ado_warp.mcap_schemas` holds the frames, the time base and the JSON schemas both share.

Every message is JSON (MCAP message encoding ``json``) with a ``jsonschema`` schema. Topics
that Foxglove draws use the standard Foxglove schema names, so a log opens with no extension:

=================  ========================  =================================================
topic              schema                    content
=================  ========================  =================================================
``/pose``          foxglove.PoseInFrame      body pose in frame ``world``
``/tf``            foxglove.FrameTransform   ``world`` -> ``base_link``
``/state``         ado_warp.State            the named state fields of :mod:`ado_warp.state`
``/command``       ado_warp.Command          ``speed``, ``steer``, ``model``, ``latency_ms``,
                                             ``cost_<critic>`` and any extra keys
``/plan``          foxglove.SceneUpdate      one LINE_STRIP entity; the raw (H, NX) float32
                                             states ride in its metadata (``states_f32_b64``)
``/route``         foxglove.SceneUpdate      one LINE_STRIP entity, float64 points (x, y, z)
``/map``           foxglove.Grid             float32 layers (NaN = unknown), interleaved
``/terrain``       foxglove.Grid             the true course (``elevation``, ``label``) at t = 0
``/camera/rgb``    foxglove.CompressedImage  an RGB image as PNG (lossless), base64 in JSON
anything else      ado_warp.<topic>          :meth:`RunLogger.log_json` (summary, ADO scores)
=================  ========================  =================================================

Times are simulated time t [s] >= 0: each message's MCAP ``log_time`` and ``publish_time`` are
``round(t * 1e9)`` [ns], and Foxglove ``timestamp`` fields are ``{sec, nsec}`` of the same
instant, so times read back are quantised to 1 ns. Numbers are written with Python's shortest
round-trip repr, so float32 arrays (states, commands, plans) read back bit-exact; JSON has no
NaN or infinity, so non-finite numbers in JSON bodies are written as ``null`` and read back by
the array readers as NaN. Grid layers are binary (base64) and keep NaN exactly; images are PNG,
so they read back exactly too.

A damaged log (a chunk that does not decompress or fails its CRC) raises :class:`LogReadError`,
which names the file, the byte offset and topics of the damaged chunk and carries the messages read
before it; ``strict=False`` returns those with a warning instead.

Example::

    with RunLogger("runs/r1.mcap", metadata=config_to_dict(cfg)) as log:
        log.log_grid(0.0, course.heights, course.origin, course.resolution)
        for t, x, u in run:
            log.log_state(t, x)
            log.log_command(t, u, extra={"model": "M2", "latency_ms": 3.1})
    times, xs = states("runs/r1.mcap")
"""

from __future__ import annotations

import base64
import json
import math
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from ado_warp import mcap_reader as _reader  # its public names are re-exported (__all__)
from ado_warp.mcap_reader import LogReadError, commands, grids, images, polylines, read_run, states, trajectories
from ado_warp.mcap_schemas import (
    BODY_FRAME,
    LINE_STRIP,
    NS_PER_S,
    NUMERIC_FLOAT32,
    OTHER_PRIMITIVES,
    SCHEMAS,
    SHAPE_KEY,
    STATES_KEY,
    WORLD_FRAME,
    command_schema,
)
from ado_warp.state import CONTROL_NAMES, NU, NX, PITCH, ROLL, STATE_NAMES, X, Y, YAW, Z

# the writer's names, and LogReadError and the readers of ado_warp.mcap_reader (re-exported)
__all__ = ["RunLogger", "euler_to_quaternion", "WORLD_FRAME", "BODY_FRAME", *_reader.__all__]


# ---------------------------------------------------------------------------------------------
# Small helpers
# ---------------------------------------------------------------------------------------------
def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Unit quaternion of ZYX Euler angles, R = Rz(yaw) @ Ry(pitch) @ Rx(roll).

    Pitch is the standard right-hand rotation about body y (positive = nose down), as in
    :mod:`ado_warp.state`.

    Args:
        roll: rotation about body x [rad].
        pitch: rotation about body y [rad].
        yaw: rotation about world z [rad].

    Returns:
        (x, y, z, w), Foxglove / ROS order, float64.
    """
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


def _time_ns(topic: str, t: float) -> int:
    """Simulated time t [s] -> MCAP log time [ns], rejecting NaN, inf and negative times."""
    try:
        tf = float(t)
    except (TypeError, ValueError):
        raise ValueError(f"topic {topic!r}: timestamp {t!r} is not a number") from None
    if not math.isfinite(tf) or tf < 0.0:
        raise ValueError(f"topic {topic!r}: timestamp t = {t!r} s must be finite and >= 0")
    return int(round(tf * NS_PER_S))


def _stamp(ns: int) -> dict[str, int]:
    """[ns] -> Foxglove time {sec, nsec}."""
    return {"sec": ns // NS_PER_S, "nsec": ns % NS_PER_S}


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _jsonable(obj: Any) -> Any:
    """Plain JSON value of obj: NumPy scalars/arrays to lists, non-finite floats to None."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, (str, int)):
        return obj
    if isinstance(obj, float):
        return _finite_or_none(obj)
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    raise TypeError(f"cannot write {type(obj).__name__} value {obj!r} as JSON")


def _f32_list(a: np.ndarray) -> list:
    """float32 array -> nested list of Python floats (exact), non-finite as None."""
    return _jsonable(np.asarray(a, dtype=np.float32).astype(np.float64))


def _flatten_metadata(d: Mapping, prefix: str = "") -> dict[str, str]:
    """Nested dict -> flat {"section.key": str}; non-str leaves as JSON text."""
    out: dict[str, str] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten_metadata(v, key + "."))
        elif isinstance(v, str):
            out[key] = v
        else:
            out[key] = json.dumps(_jsonable(v))
    return out


def _line_strip_update(topic: str, ns: int, xyz: list, color: Sequence[float], thickness: float, metadata: list) -> dict:
    """foxglove.SceneUpdate body with one LINE_STRIP entity (id = topic) in ``world``.

    Args:
        topic: topic name (the entity id, so each message replaces the previous line).
        ns: time [ns].
        xyz: points [[x, y, z], ...] [m] (None = non-finite).
        color: (r, g, b, a), each in [0, 1].
        thickness: line width [m].
        metadata: the entity's key-value pairs.
    """
    if len(color) != 4:
        raise ValueError(f"topic {topic!r}: color must be (r, g, b, a), got {color!r}")
    stamp = _stamp(ns)
    line = {
        "type": LINE_STRIP,
        "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "thickness": float(thickness),
        "scale_invariant": False,
        "points": [{"x": p[0], "y": p[1], "z": p[2]} for p in xyz],
        "color": dict(zip("rgba", (float(c) for c in color))),
        "colors": [],
        "indices": [],
    }
    entity = {
        "timestamp": stamp,
        "frame_id": WORLD_FRAME,
        "id": topic,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": metadata,
        **{k: [] for k in OTHER_PRIMITIVES},
        "lines": [line],
    }
    return {"deletions": [], "entities": [entity]}


# ---------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------
class RunLogger:
    """Writes one run as an MCAP file (JSON messages, Foxglove schemas).

    Use as a context manager (the file is finished and closed on exit, also on an exception) or
    call :meth:`close`. Methods may be called from several threads. Per topic, times must be
    non-decreasing.

    Args:
        path: output file (``.mcap``); parent folders are created.
        metadata: run description, e.g. ``config_to_dict(cfg)``; written as the MCAP metadata
            record ``"run"``. Nested dicts are flattened to ``"section.key"``; non-string
            values are stored as JSON text.
    """

    def __init__(self, path: str | Path, *, metadata: Mapping[str, Any] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="ado-warp")
        self._lock = threading.Lock()
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}  # topic -> (channel id, schema name)
        self._last_ns: dict[str, int] = {}
        self._closed = False
        self._writer.add_metadata("run", _flatten_metadata(metadata or {}))

    # -- context manager --------------------------------------------------------------------
    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Finish the MCAP file (summary and index) and close it; a second call does nothing."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()

    # -- plumbing ---------------------------------------------------------------------------
    def _channel(self, topic: str, schema_name: str, schema: dict) -> int:
        if topic in self._channels:
            cid, have = self._channels[topic]
            if have != schema_name:
                raise ValueError(f"topic {topic!r} already carries {have}, cannot also log {schema_name}")
            return cid
        if schema_name not in self._schema_ids:
            self._schema_ids[schema_name] = self._writer.register_schema(
                name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode()
            )
        cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=self._schema_ids[schema_name])
        self._channels[topic] = (cid, schema_name)
        return cid

    def _write(self, items: Sequence[tuple[str, str, dict, int, dict]]) -> None:
        """Write (topic, schema name, schema, ns, body) messages; all checks pass before any write."""
        with self._lock:
            if self._closed:
                raise ValueError(f"{self.path}: the run log is closed")
            for topic, schema_name, _, ns, _ in items:
                if topic in self._channels and self._channels[topic][1] != schema_name:
                    raise ValueError(f"topic {topic!r} already carries {self._channels[topic][1]}, cannot also log {schema_name}")
                last = self._last_ns.get(topic)
                if last is not None and ns < last:
                    raise ValueError(
                        f"topic {topic!r}: time {ns / NS_PER_S:.9f} s is before the previous message at {last / NS_PER_S:.9f} s"
                    )
            for topic, schema_name, schema, ns, body in items:
                cid = self._channel(topic, schema_name, schema)
                data = json.dumps(body, allow_nan=False, separators=(",", ":")).encode()
                self._writer.add_message(channel_id=cid, log_time=ns, data=data, publish_time=ns)
                self._last_ns[topic] = ns

    # -- public logging ---------------------------------------------------------------------
    def log_state(self, t: float, state: np.ndarray) -> None:
        """Log the body state on ``/pose``, ``/tf`` and ``/state``.

        Args:
            t: simulated time [s].
            state: one state row of :mod:`ado_warp.state`, shape (NX,); stored as float32.
        """
        ns = {topic: _time_ns(topic, t) for topic in ("/pose", "/tf", "/state")}
        x = np.asarray(state, dtype=np.float32).reshape(-1)
        if x.shape != (NX,):
            raise ValueError(f"topic '/state': state must have shape ({NX},), got {np.shape(state)}")
        v = [float(e) for e in x]
        q = euler_to_quaternion(v[ROLL], v[PITCH], v[YAW])
        position = {"x": _finite_or_none(v[X]), "y": _finite_or_none(v[Y]), "z": _finite_or_none(v[Z])}
        orientation = dict(zip("xyzw", (_finite_or_none(c) for c in q)))
        stamp = _stamp(ns["/pose"])
        pose = {"timestamp": stamp, "frame_id": WORLD_FRAME, "pose": {"position": position, "orientation": orientation}}
        tf = {
            "timestamp": stamp,
            "parent_frame_id": WORLD_FRAME,
            "child_frame_id": BODY_FRAME,
            "translation": position,
            "rotation": orientation,
        }
        named = {"timestamp": stamp, **{name: _finite_or_none(e) for name, e in zip(STATE_NAMES, v)}}
        self._write(
            [
                ("/pose", "foxglove.PoseInFrame", SCHEMAS["foxglove.PoseInFrame"], ns["/pose"], pose),
                ("/tf", "foxglove.FrameTransform", SCHEMAS["foxglove.FrameTransform"], ns["/tf"], tf),
                ("/state", "ado_warp.State", SCHEMAS["ado_warp.State"], ns["/state"], named),
            ]
        )

    def log_command(self, t: float, command: np.ndarray, *, extra: Mapping[str, Any] | None = None) -> None:
        """Log the applied command on ``/command``.

        Args:
            t: simulated time [s].
            command: (speed [m/s], steer [rad]), shape (NU,); stored as float32.
            extra: more keys for the same message (model name, latency_ms, per-critic costs, ...);
                they may not reuse ``speed``, ``steer`` or ``timestamp``.
        """
        ns = _time_ns("/command", t)
        u = np.asarray(command, dtype=np.float32).reshape(-1)
        if u.shape != (NU,):
            raise ValueError(f"topic '/command': command must have shape ({NU},), got {np.shape(command)}")
        body: dict[str, Any] = {"timestamp": _stamp(ns), **dict(zip(CONTROL_NAMES, _f32_list(u)))}
        if extra:
            clash = sorted(set(body) & {str(k) for k in extra})
            if clash:
                raise ValueError(f"topic '/command': extra keys {clash} clash with the command fields")
            body.update(_jsonable(dict(extra)))
        self._write([("/command", "ado_warp.Command", command_schema(), ns, body)])

    def log_trajectory(
        self,
        t: float,
        states: np.ndarray,
        *,
        topic: str = "/plan",
        color: tuple[float, float, float, float] = (1.0, 0.2, 1.0, 1.0),
        thickness: float = 0.02,
    ) -> None:
        """Log a trajectory as a foxglove.SceneUpdate with one LINE_STRIP entity in ``world``.

        The entity id is the topic, so each message replaces the previous line in Foxglove. The
        raw states travel in the entity metadata (key ``states_f32_b64``: little-endian float32
        base64, key ``states_shape``: JSON shape) so :func:`trajectories` gets them back exactly.

        Args:
            t: simulated time [s].
            states: states along the trajectory, shape (H, NX) (H >= 1); stored as float32.
            topic: topic name.
            color: line colour (r, g, b, a), each in [0, 1].
            thickness: line width [m].
        """
        ns = _time_ns(topic, t)
        xs = np.ascontiguousarray(states, dtype="<f4")
        if xs.ndim != 2 or xs.shape[1] != NX or xs.shape[0] < 1:
            raise ValueError(f"topic {topic!r}: states must have shape (H, {NX}) with H >= 1, got {np.shape(states)}")
        metadata = [
            {"key": STATES_KEY, "value": base64.b64encode(xs.tobytes()).decode("ascii")},
            {"key": SHAPE_KEY, "value": json.dumps(list(xs.shape))},
            {"key": "state_names", "value": ",".join(STATE_NAMES)},
        ]
        body = _line_strip_update(topic, ns, _f32_list(xs[:, [X, Y, Z]]), color, thickness, metadata)
        self._write([(topic, "foxglove.SceneUpdate", SCHEMAS["foxglove.SceneUpdate"], ns, body)])

    def log_polyline(
        self,
        t: float,
        points: np.ndarray,
        *,
        topic: str = "/route",
        color: tuple[float, float, float, float] = (0.1, 0.8, 0.2, 1.0),
        thickness: float = 0.03,
    ) -> None:
        """Log a polyline (the global route) as a foxglove.SceneUpdate with one LINE_STRIP entity.

        The points are written as float64 JSON numbers, so :func:`polylines` reads them back
        exactly. The entity id is the topic.

        Args:
            t: simulated time [s].
            points: world points, shape (N, 3) (x, y, z) or (N, 2) (x, y; z = 0) [m], N >= 2,
                finite.
            topic: topic name.
            color: line colour (r, g, b, a), each in [0, 1].
            thickness: line width [m].
        """
        ns = _time_ns(topic, t)
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] not in (2, 3) or pts.shape[0] < 2:
            raise ValueError(f"topic {topic!r}: points must have shape (N, 2) or (N, 3) with N >= 2, got {np.shape(points)}")
        if not np.all(np.isfinite(pts)):
            raise ValueError(f"topic {topic!r}: points must be finite")
        if pts.shape[1] == 2:
            pts = np.column_stack([pts, np.zeros(len(pts))])
        body = _line_strip_update(topic, ns, pts.tolist(), color, thickness, [])
        self._write([(topic, "foxglove.SceneUpdate", SCHEMAS["foxglove.SceneUpdate"], ns, body)])

    def log_grid(
        self,
        t: float,
        heights: np.ndarray | Mapping[str, np.ndarray],
        origin: tuple[float, float],
        resolution: float,
        *,
        topic: str = "/map",
        fields: tuple[str, ...] = ("elevation",),
    ) -> None:
        """Log grid layer(s) as a foxglove.Grid in ``world`` (float32 fields, NaN = unknown).

        Grid convention of :mod:`ado_warp.course`: ``layer[iy, ix]`` is the cell centred at
        ``origin + (ix, iy) * resolution``, so grid rows run along +y. Foxglove places the grid by
        its corner, so the message pose is ``origin - resolution / 2`` on x and y. Layers are
        interleaved per cell: cell_stride = 4 * nfields bytes, row_stride = nx * cell_stride,
        field ``i`` at byte offset ``4 * i``.

        Args:
            t: simulated time [s].
            heights: one layer, shape (ny, nx), named by ``fields[0]``; or a dict of
                name -> layer, all of one shape (ny, nx), whose keys name the fields. Values are
                stored as float32 (elevation [m], variance [m^2], class label, ...).
            origin: world (x, y) of the centre of cell [0, 0] [m].
            resolution: cell side [m], > 0.
            topic: topic name.
            fields: field name of a single-array ``heights`` (one name); with a dict it must be
                left at its default or equal the dict's keys.
        """
        ns = _time_ns(topic, t)
        if isinstance(heights, Mapping):
            names = tuple(str(k) for k in heights)
            if tuple(fields) not in (("elevation",), names):
                raise ValueError(f"topic {topic!r}: fields {tuple(fields)} do not match the layer names {names}")
            arrays = [np.asarray(a) for a in heights.values()]
        else:
            names = tuple(fields)
            if len(names) != 1:
                raise ValueError(f"topic {topic!r}: one array needs one field name, got fields={names}")
            arrays = [np.asarray(heights)]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"topic {topic!r}: field names must be unique and at least one, got {names}")
        shape = arrays[0].shape
        if len(shape) != 2 or min(shape) < 1 or any(a.shape != shape for a in arrays):
            raise ValueError(f"topic {topic!r}: layers must be 2D of one shape (ny, nx), got {[a.shape for a in arrays]}")
        res = float(resolution)
        if not (math.isfinite(res) and res > 0):
            raise ValueError(f"topic {topic!r}: resolution = {resolution!r} m must be > 0")
        ox, oy = (float(v) for v in origin)
        if not (math.isfinite(ox) and math.isfinite(oy)):
            raise ValueError(f"topic {topic!r}: origin {origin!r} must be finite")
        ny, nx = shape
        nf = len(names)
        data = np.ascontiguousarray(np.stack([a.astype("<f4") for a in arrays], axis=-1))  # (ny, nx, nf)
        body = {
            "timestamp": _stamp(ns),
            "frame_id": WORLD_FRAME,
            "pose": {
                "position": {"x": ox - 0.5 * res, "y": oy - 0.5 * res, "z": 0.0},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            },
            "column_count": nx,
            "cell_size": {"x": res, "y": res},
            "row_stride": nx * 4 * nf,
            "cell_stride": 4 * nf,
            "fields": [{"name": n, "offset": 4 * i, "type": NUMERIC_FLOAT32} for i, n in enumerate(names)],
            "data": base64.b64encode(data.tobytes()).decode("ascii"),
            # Exact cell-centre origin for offline readers (Foxglove ignores the extra key).
            "cell_center_origin": {"x": ox, "y": oy},
        }
        self._write([(topic, "foxglove.Grid", SCHEMAS["foxglove.Grid"], ns, body)])

    def log_image(self, t: float, rgb: np.ndarray, *, topic: str = "/camera/rgb", frame_id: str = "camera") -> None:
        """Log an RGB image as a foxglove.CompressedImage (PNG, lossless; base64 in the JSON body).

        The PNG is made by ``cv2.imencode`` from the image converted to OpenCV's BGR order, so the
        file holds standard RGB and :func:`~ado_warp.mcap_reader.images` reads it back exactly.

        Args:
            t: simulated time [s].
            rgb: image, uint8 of shape (H, W, 3) (H, W >= 1), channels red, green, blue.
            topic: topic name.
            frame_id: the camera's frame (optical centre; +x right, +y down in the image).

        Raises:
            ValueError: ``rgb`` not uint8 of shape (H, W, 3), a ``frame_id`` that is not a
                non-empty string, or a bad time.
        """
        import cv2

        ns = _time_ns(topic, t)
        img = np.asarray(rgb)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3 or min(img.shape[:2]) < 1:
            raise ValueError(
                f"topic {topic!r}: rgb must be a uint8 array of shape (H, W, 3) with H, W >= 1, "
                f"got shape {img.shape} dtype {img.dtype}"
            )
        if not isinstance(frame_id, str) or not frame_id:
            raise ValueError(f"topic {topic!r}: frame_id must be a non-empty string, got {frame_id!r}")
        ok, png = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR))
        if not ok:
            raise ValueError(f"topic {topic!r}: OpenCV could not encode the rgb image of shape {img.shape} as PNG")
        body = {
            "timestamp": _stamp(ns),
            "frame_id": frame_id,
            "data": base64.b64encode(png.tobytes()).decode("ascii"),
            "format": "png",
        }
        self._write([(topic, "foxglove.CompressedImage", SCHEMAS["foxglove.CompressedImage"], ns, body)])

    def log_json(self, topic: str, t: float, obj: Mapping[str, Any]) -> None:
        """Log a free-form JSON object (summary, events, ADO selections and scores).

        The schema is a plain ``object`` schema named ``ado_warp.<topic with / as .>``.

        Args:
            topic: topic name, e.g. ``"/ado"``.
            t: simulated time [s].
            obj: JSON-able dict (NumPy arrays and scalars allowed; non-finite floats -> null).
        """
        ns = _time_ns(topic, t)
        if not isinstance(obj, Mapping):
            raise TypeError(f"topic {topic!r}: log_json needs a dict, got {type(obj).__name__}")
        name = "ado_warp." + (topic.strip("/").replace("/", ".") or "root")
        schema = {"type": "object", "title": name}
        self._write([(topic, name, schema, ns, _jsonable(dict(obj)))])
