"""The wire format of the run logs: frames, time base, and the JSON schemas of every topic.

Shared by the writer (:mod:`ado_warp.mcap_log`, :class:`~ado_warp.mcap_log.RunLogger`) and the
readers (:mod:`ado_warp.mcap_reader`); the topic table is in :mod:`ado_warp.mcap_log`. Foxglove
draws the topics whose schemas carry its standard names (``foxglove.*``, in its own
foxglove/schemas layout), so a log opens with no extension.
"""

from __future__ import annotations

from ado_warp.state import CONTROL_NAMES, STATE_NAMES

__all__ = [
    "WORLD_FRAME",
    "BODY_FRAME",
    "NS_PER_S",
    "NUMERIC_FLOAT32",
    "LINE_STRIP",
    "STATES_KEY",
    "SHAPE_KEY",
    "OTHER_PRIMITIVES",
    "SCHEMAS",
    "command_schema",
]

WORLD_FRAME = "world"
"""Fixed frame of every pose, grid and trajectory."""
BODY_FRAME = "base_link"
"""Child frame of the ``/tf`` transform (the body origin of :mod:`ado_warp.state`)."""

NS_PER_S = 1_000_000_000
NUMERIC_FLOAT32 = 7  # foxglove.PackedElementField.NumericType.FLOAT32
LINE_STRIP = 0  # foxglove.LinePrimitive.Type.LINE_STRIP
STATES_KEY = "states_f32_b64"  # SceneEntity metadata key holding the raw plan states
SHAPE_KEY = "states_shape"
OTHER_PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "triangles", "texts", "models")  # SceneEntity arrays left empty

# ---------------------------------------------------------------------------------------------
# JSON schemas: the fields Foxglove reads, in its own (foxglove/schemas) layout.
# ---------------------------------------------------------------------------------------------
_NUM = {"type": "number"}
_TIME = {"type": "object", "title": "time", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "title": "foxglove.Vector3", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_POINT3 = {"type": "object", "title": "foxglove.Point3", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_QUAT = {"type": "object", "title": "foxglove.Quaternion", "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}}
_POSE = {"type": "object", "title": "foxglove.Pose", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "title": "foxglove.Color", "properties": {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}}
_KEY_VALUE = {
    "type": "object",
    "title": "foxglove.KeyValuePair",
    "properties": {"key": {"type": "string"}, "value": {"type": "string"}},
}
_LINE = {
    "type": "object",
    "title": "foxglove.LinePrimitive",
    "properties": {
        "type": {
            "title": "foxglove.LineType",
            "oneOf": [{"title": "LINE_STRIP", "const": 0}, {"title": "LINE_LOOP", "const": 1}, {"title": "LINE_LIST", "const": 2}],
        },
        "pose": _POSE,
        "thickness": _NUM,
        "scale_invariant": {"type": "boolean"},
        "points": {"type": "array", "items": _POINT3},
        "color": _COLOR,
        "colors": {"type": "array", "items": _COLOR},
        "indices": {"type": "array", "items": {"type": "integer"}},
    },
}
_ENTITY = {
    "type": "object",
    "title": "foxglove.SceneEntity",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": {"type": "object", "title": "duration", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame_locked": {"type": "boolean"},
        "metadata": {"type": "array", "items": _KEY_VALUE},
        **{k: {"type": "array", "items": {"type": "object"}} for k in OTHER_PRIMITIVES},
        "lines": {"type": "array", "items": _LINE},
    },
}

SCHEMAS: dict[str, dict] = {
    "foxglove.PoseInFrame": {
        "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE},
    },
    "foxglove.FrameTransform": {
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _VEC3,
            "rotation": _QUAT,
        },
    },
    "foxglove.Grid": {
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "pose": _POSE,
            "column_count": {"type": "integer", "minimum": 0},
            "cell_size": {"type": "object", "title": "foxglove.Vector2", "properties": {"x": _NUM, "y": _NUM}},
            "row_stride": {"type": "integer", "minimum": 0},
            "cell_stride": {"type": "integer", "minimum": 0},
            "fields": {
                "type": "array",
                "items": {
                    "type": "object",
                    "title": "foxglove.PackedElementField",
                    "properties": {
                        "name": {"type": "string"},
                        "offset": {"type": "integer", "minimum": 0},
                        "type": {"title": "foxglove.NumericType", "oneOf": [{"title": "FLOAT32", "const": NUMERIC_FLOAT32}]},
                    },
                },
            },
            "data": {"type": "string", "contentEncoding": "base64"},
        },
    },
    "foxglove.SceneUpdate": {
        "type": "object",
        "properties": {
            "deletions": {"type": "array", "items": {"type": "object"}},
            "entities": {"type": "array", "items": _ENTITY},
        },
    },
    "foxglove.CompressedImage": {
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"},
        },
    },
    "ado_warp.State": {
        "type": "object",
        "properties": {"timestamp": _TIME, **{name: _NUM for name in STATE_NAMES}},
    },
    "ado_warp.Command": {
        "type": "object",
        # The critic names are filled in by command_schema (they live beside the Warp kernels).
        "properties": {
            "timestamp": _TIME,
            **{name: _NUM for name in CONTROL_NAMES},
            "model": {"type": "string"},
            "latency_ms": _NUM,
        },
        "patternProperties": {"^cost_[A-Za-z0-9_]+$": _NUM},
        "additionalProperties": True,
    },
}
for _name, _schema in SCHEMAS.items():
    _schema["title"] = _name
del _name, _schema


def command_schema() -> dict:
    """The /command schema with one ``cost_<critic>`` [-] per critic of the MPPI cost kernel.

    Built on first use: the critic names come from :mod:`ado_warp.kernels.mppi`, which imports
    Warp, and the readers (:mod:`ado_warp.mcap_reader`) should not pay for that.
    """
    schema = SCHEMAS["ado_warp.Command"]
    if "cost_path" not in schema["properties"]:
        from ado_warp.kernels.mppi import CRITIC_NAMES

        schema["properties"].update({f"cost_{name}": _NUM for name in CRITIC_NAMES})
    return schema
