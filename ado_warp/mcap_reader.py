"""Readers of the run logs of :class:`ado_warp.mcap_log.RunLogger` (the topic table is there).

Times read back are simulated time t [s], quantised to 1 ns (``log_time / 1e9``); JSON ``null``
(a non-finite number when written) reads back as NaN in the arrays; grid layers and plan states
are binary and read back bit-exact.

A damaged log (a chunk that does not decompress or fails its CRC) raises :class:`LogReadError`,
which names the file, the byte offset and topics of the damaged chunk and carries the messages read
before it; ``strict=False`` returns those with a warning instead. A log that was never finished
(the writer died) is read up to its break, with a warning.

This module imports neither the writer nor Warp, so offline tools (:mod:`ado_warp.data_io`) read
logs without them.
"""

from __future__ import annotations

import base64
import json
import struct
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from ado_warp.mcap_schemas import NS_PER_S, NUMERIC_FLOAT32, SHAPE_KEY, STATES_KEY
from ado_warp.state import CONTROL_NAMES, NU, NX, STATE_NAMES, X, Y, Z

__all__ = [
    "LogReadError",
    "read_run",
    "states",
    "commands",
    "grids",
    "trajectories",
    "polylines",
    "images",
]


class LogReadError(ValueError):
    """A run log that cannot be read: not an MCAP file, or damaged.

    Attributes:
        path: the file.
        offset: byte offset of the damaged chunk in the file, or None (not an MCAP file, a bad
            message).
        topics: topics of the damaged chunk or message (messages of these may be missing).
        messages: [(topic, t [s], schema name, decoded JSON), ...] read before the damage, in
            time order (empty when nothing could be read).
        metadata: {key: str} of the "run" metadata record read before the damage.
    """

    def __init__(self, path: str | Path, reason: str, *, offset: int | None = None, topics: Sequence[str] = (),
                 messages: Sequence[tuple[str, float, str, dict]] = (), metadata: Mapping[str, str] | None = None):
        self.path = Path(path)
        self.offset = offset
        self.topics = tuple(topics)
        self.messages = list(messages)
        self.metadata = dict(metadata or {})
        where = f" at byte {offset}" if offset is not None else ""
        what = f" (topics {list(self.topics)})" if self.topics else ""
        kept = ""
        if self.messages:
            kept = f"; the {len(self.messages)} messages before it are in .messages (or read with strict=False)"
        super().__init__(f"{self.path}: {reason}{where}{what}{kept}")


def _nan_array(values: list, dtype=np.float32) -> np.ndarray:
    """Nested list with None (JSON null) -> array with NaN."""
    arr = np.array(values, dtype=object)
    arr[np.equal(arr, None)] = np.nan
    return arr.astype(dtype)


def _load(
    path: str | Path, topics: Sequence[str] | None, strict: bool = True
) -> tuple[dict[str, str], list[tuple[str, float, str, dict]]]:
    """Read the "run" metadata and the JSON messages of ``topics`` (all if None) of one file.

    A finished file is read chunk by chunk through its index (CRCs checked), messages in
    log-time order. A file that was never finished (the writer crashed) is read front to back in
    write order (per topic that is time order) up to its truncated or damaged tail, with a warning.

    Args:
        path: run log.
        topics: topics to read, None for all.
        strict: a damaged chunk of a finished file raises :class:`LogReadError`; False returns the
            messages before the damage with a warning.

    Returns:
        (metadata {key: str}, [(topic, t [s], schema name, decoded JSON), ...]).

    Raises:
        FileNotFoundError: no such file.
        LogReadError: not an MCAP file, a message that is not JSON, or (strict) a damaged chunk.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"run log {str(p)!r} does not exist")
    if p.stat().st_size == 0:
        raise LogReadError(p, "not an MCAP file (the file is empty)")
    metadata: dict[str, str] = {}
    messages: list[tuple[str, float, str, dict]] = []

    def take(schema, channel, message) -> None:
        if channel.message_encoding != "json":
            return
        try:
            body = json.loads(message.data)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise LogReadError(p, f"a message is not valid JSON ({e})", topics=[channel.topic], messages=messages,
                               metadata=metadata) from None
        messages.append((channel.topic, message.log_time / NS_PER_S, schema.name if schema else "", body))

    with open(p, "rb") as f:
        try:
            reader = SeekingReader(f)
            reader.get_header()
        except (McapError, struct.error, EOFError, ValueError) as e:
            raise LogReadError(p, f"not an MCAP file ({e})") from None
        try:
            summary = reader.get_summary()
        except (McapError, struct.error, EOFError, ValueError):
            summary = None
        if summary is not None:
            try:
                for record in reader.iter_metadata():
                    if record.name == "run":
                        metadata.update(record.metadata)
            except (McapError, struct.error, EOFError, ValueError) as e:
                raise LogReadError(p, f"corrupt metadata ({e})") from None
            if not summary.chunk_indexes:  # an unchunked file (not one of RunLogger's)
                try:
                    for schema, channel, message in reader.iter_messages(topics=topics):
                        take(schema, channel, message)
                except (McapError, struct.error, EOFError) as e:
                    raise LogReadError(p, f"corrupt MCAP file ({e})", messages=messages, metadata=metadata) from None
                return metadata, messages
            wanted = {cid for cid, ch in summary.channels.items() if topics is None or ch.topic in topics}
            for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                if ci.message_index_offsets and not (ci.message_index_offsets.keys() & wanted):
                    continue  # the chunk holds none of the wanted topics
                try:
                    f.seek(ci.chunk_start_offset + 1 + 8)  # past the record's opcode and length
                    records = breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True)
                except Exception as e:  # noqa: BLE001 -- the decompressors (zstd, lz4) raise their own classes
                    messages.sort(key=lambda m: m[1])
                    in_chunk = sorted({summary.channels[c].topic for c in ci.message_index_offsets if c in summary.channels})
                    err = LogReadError(p, f"damaged chunk ({type(e).__name__}: {e})", offset=ci.chunk_start_offset,
                                       topics=in_chunk, messages=messages, metadata=metadata)
                    if strict:
                        raise err from None
                    warnings.warn(f"{err}; returning those", stacklevel=3)
                    return metadata, messages
                for record in records:
                    if isinstance(record, Message) and record.channel_id in wanted:
                        channel = summary.channels[record.channel_id]
                        take(summary.schemas.get(channel.schema_id), channel, record)
            messages.sort(key=lambda m: m[1])  # stable: ties keep file order, as the indexed reader does
            return metadata, messages
        f.seek(0)
        wanted_topics = None if topics is None else set(topics)
        schemas_by_id: dict[int, Schema] = {}
        channels_by_id: dict[int, Channel] = {}
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Metadata) and record.name == "run":
                    metadata.update(record.metadata)
                elif isinstance(record, Schema):
                    schemas_by_id[record.id] = record
                elif isinstance(record, Channel):
                    channels_by_id[record.id] = record
                elif isinstance(record, Message):
                    channel = channels_by_id.get(record.channel_id)
                    if channel is not None and (wanted_topics is None or channel.topic in wanted_topics):
                        take(schemas_by_id.get(channel.schema_id), channel, record)
        except LogReadError:
            raise
        except Exception as e:  # noqa: BLE001 -- truncation (EOF, struct) or damage (zstd, CRC)
            warnings.warn(
                f"{p}: the log ends early (never closed?) or is damaged near byte {f.tell()}; read {len(messages)} "
                f"messages before the break ({type(e).__name__}: {e})",
                stacklevel=3,
            )
    return metadata, messages


def read_run(path: str | Path, *, strict: bool = True) -> dict[str, Any]:
    """Read a whole run log.

    Args:
        path: an MCAP file written by :class:`RunLogger` (or any JSON-encoded MCAP).
        strict: a damaged log raises :class:`LogReadError`; False returns what was read before
            the damage, with a warning.

    Returns:
        ``{"metadata": {key: str} of the "run" record, "schemas": {topic: schema name},
        "topics": {topic: [(t [s], decoded JSON dict), ...]}}``, each topic in time order.

    Raises:
        FileNotFoundError: the file does not exist.
        LogReadError: (a ValueError) the file is not an MCAP file or is damaged; it carries the
            messages read before the damage.
    """
    metadata, messages = _load(path, None, strict)
    topics: dict[str, list[tuple[float, dict]]] = {}
    schemas: dict[str, str] = {}
    for topic, t, schema_name, body in messages:
        topics.setdefault(topic, []).append((t, body))
        schemas.setdefault(topic, schema_name)
    return {"metadata": metadata, "schemas": schemas, "topics": topics}


def _iter_topic(path: str | Path, topics: Sequence[str], strict: bool = True):
    """(topic, t [s], schema name, decoded JSON) of the given topics."""
    return _load(path, topics, strict)[1]


def states(path: str | Path, *, topic: str = "/state", strict: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """States logged by :meth:`RunLogger.log_state`.

    Args:
        path: run log.
        topic: state topic.
        strict: a damaged log raises :class:`LogReadError`; False returns what was read before
            the damage, with a warning.

    Returns:
        (times [s] float64 shape (N,), states float32 shape (N, NX)); null values read as NaN.
    """
    rows = [(t, [b.get(n) for n in STATE_NAMES]) for _, t, _, b in _iter_topic(path, [topic], strict)]
    times = np.array([r[0] for r in rows], dtype=np.float64)
    xs = _nan_array([r[1] for r in rows]) if rows else np.zeros((0, NX), np.float32)
    return times, xs.reshape(-1, NX)


def commands(path: str | Path, *, topic: str = "/command", strict: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Commands logged by :meth:`RunLogger.log_command`.

    Args:
        path: run log.
        topic: command topic.
        strict: a damaged log raises :class:`LogReadError`; False returns what was read before
            the damage, with a warning.

    Returns:
        (times [s] float64 shape (N,), commands (speed [m/s], steer [rad]) float32 shape (N, NU)).
    """
    rows = [(t, [b.get(n) for n in CONTROL_NAMES]) for _, t, _, b in _iter_topic(path, [topic], strict)]
    times = np.array([r[0] for r in rows], dtype=np.float64)
    us = _nan_array([r[1] for r in rows]) if rows else np.zeros((0, NU), np.float32)
    return times, us.reshape(-1, NU)


def _decode_grid(path: str | Path, topic: str, body: dict) -> tuple[tuple[float, float], float, dict[str, np.ndarray]]:
    try:
        nx = int(body["column_count"])
        cell_stride = int(body["cell_stride"])
        row_stride = int(body["row_stride"])
        res = float(body["cell_size"]["x"])
        raw = base64.b64decode(body["data"])
        if "cell_center_origin" in body:
            origin = (float(body["cell_center_origin"]["x"]), float(body["cell_center_origin"]["y"]))
        else:
            pos = body["pose"]["position"]
            origin = (float(pos["x"]) + 0.5 * res, float(pos["y"]) + 0.5 * float(body["cell_size"]["y"]))
        ny = len(raw) // row_stride if row_stride else 0
        layers = {}
        for fld in body["fields"]:
            if int(fld["type"]) != NUMERIC_FLOAT32:
                raise ValueError(f"field {fld['name']!r} has numeric type {fld['type']}, only FLOAT32 (7) is read")
            view = np.ndarray((ny, nx), dtype="<f4", buffer=raw, offset=int(fld["offset"]), strides=(row_stride, cell_stride))
            layers[fld["name"]] = view.astype(np.float32)
    except (KeyError, TypeError, ValueError) as e:
        raise LogReadError(path, f"topic {topic!r}: not a readable foxglove.Grid ({e})", topics=[topic]) from None
    return origin, res, layers


def grids(
    path: str | Path, topic: str = "/map", *, strict: bool = True
) -> list[tuple[float, tuple[float, float], float, dict[str, np.ndarray]]]:
    """Grids logged by :meth:`RunLogger.log_grid`.

    Args:
        path: run log.
        topic: grid topic.
        strict: a damaged log raises :class:`LogReadError`; False returns what was read before
            the damage, with a warning.

    Returns:
        A list of (t [s], origin (x, y) of the centre of cell [0, 0] [m], resolution [m],
        {field name: float32 array of shape (ny, nx)}), in time order.
    """
    out = []
    for _, t, _, body in _iter_topic(path, [topic], strict):
        origin, res, layers = _decode_grid(path, topic, body)
        out.append((t, origin, res, layers))
    return out


def trajectories(path: str | Path, topic: str = "/plan", *, strict: bool = True) -> list[tuple[float, np.ndarray]]:
    """Trajectories logged by :meth:`RunLogger.log_trajectory`.

    Args:
        path: run log.
        topic: trajectory topic.
        strict: a damaged log raises :class:`LogReadError`; False returns what was read before
            the damage, with a warning.

    Returns:
        A list of (t [s], states float32 shape (H, NX)), in time order. Scene updates without
        the raw-state metadata fall back to the line points (x, y, z; other entries NaN).
    """
    out = []
    for _, t, _, body in _iter_topic(path, [topic], strict):
        try:
            for entity in body["entities"]:
                meta = {kv["key"]: kv["value"] for kv in entity.get("metadata", [])}
                if STATES_KEY in meta:
                    shape = tuple(json.loads(meta[SHAPE_KEY]))
                    xs = np.frombuffer(base64.b64decode(meta[STATES_KEY]), dtype="<f4").reshape(shape).astype(np.float32)
                else:
                    pts = [p for line in entity.get("lines", []) for p in line["points"]]
                    xs = np.full((len(pts), NX), np.nan, np.float32)
                    xs[:, [X, Y, Z]] = _nan_array([[p.get("x"), p.get("y"), p.get("z")] for p in pts]).reshape(-1, 3)
                out.append((t, xs))
        except (KeyError, TypeError, ValueError) as e:
            raise LogReadError(path, f"topic {topic!r}: not a readable trajectory SceneUpdate ({e})", topics=[topic]) from None
    return out


def polylines(path: str | Path, topic: str = "/route", *, strict: bool = True) -> list[tuple[float, np.ndarray]]:
    """Polylines logged by :meth:`RunLogger.log_polyline` (the global route of ``ado-warp sim``).

    Args:
        path: run log.
        topic: polyline topic.
        strict: a damaged log raises :class:`LogReadError`; False returns what was read before
            the damage, with a warning.

    Returns:
        A list of (t [s], points float64 shape (N, 3) (x, y, z) [m]), in time order; the points
        of all lines of a message, in order.
    """
    out = []
    for _, t, _, body in _iter_topic(path, [topic], strict):
        try:
            pts = [p for entity in body["entities"] for line in entity["lines"] for p in line["points"]]
            xyz = _nan_array([[p["x"], p["y"], p["z"]] for p in pts], dtype=np.float64).reshape(-1, 3)
        except (KeyError, TypeError, ValueError) as e:
            raise LogReadError(path, f"topic {topic!r}: not a readable line SceneUpdate ({e})", topics=[topic]) from None
        out.append((t, xyz))
    return out


IMAGE_FORMATS = ("png", "jpeg", "webp")
"""The foxglove.CompressedImage formats :func:`images` decodes (those Foxglove supports)."""


def images(path: str | Path, topic: str = "/camera/rgb", *, strict: bool = True) -> list[tuple[float, np.ndarray]]:
    """Images logged by :meth:`RunLogger.log_image` (any foxglove.CompressedImage in a format of
    ``IMAGE_FORMATS``).

    Args:
        path: run log.
        topic: image topic.
        strict: a damaged log raises :class:`LogReadError`; False returns what was read before
            the damage, with a warning.

    Returns:
        A list of (t [s], image uint8 of shape (H, W, 3), channels red, green, blue), in time
        order; a PNG reads back exactly as it was logged.

    Raises:
        LogReadError: a message that is not a decodable compressed image (the topic named).
    """
    import cv2

    out = []
    for _, t, _, body in _iter_topic(path, [topic], strict):
        try:
            fmt = body["format"]
            if fmt not in IMAGE_FORMATS:
                raise ValueError(f"format {fmt!r} is none of {IMAGE_FORMATS}")
            raw = np.frombuffer(base64.b64decode(body["data"], validate=True), np.uint8)
            bgr = cv2.imdecode(raw, cv2.IMREAD_COLOR) if raw.size else None
            if bgr is None:
                raise ValueError(f"OpenCV cannot decode the {len(raw)} bytes of data as {fmt}")
        except (KeyError, TypeError, ValueError) as e:
            raise LogReadError(path, f"topic {topic!r}: not a readable foxglove.CompressedImage ({e})", topics=[topic]) from None
        out.append((t, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
    return out
