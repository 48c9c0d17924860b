"""Foxglove's views in the recording, and live: what the Foxglove app opens with no extension.

A short simulated run (the in-process ``SimTrial``, the logger in the graph, at feature and at
image level) must hold the raw channels as before and, beside them, the view channels: JSON with
a JSON Schema that every message validates against (a small 2020-12 validator below) and that
Foxglove's own schema reader would parse (its rules replayed below), with the raw message's
numbers; ``foxglove.RawImage`` with the frame's very bytes; ``/tf`` with the sensor's pose;
``/scene`` with the contour; all with the raw message's log time and its capture stamp as publish
time. Protobuf views are read back with a small wire-format reader and the file's own descriptors.
Over Zenoh: services' log lines reach the recording as ``/log``, and the live server answers the
WebSocket handshake, advertises the views, sends them, and is gone once the logger has stopped.
"""

from __future__ import annotations

import base64
import contextlib
import enum
import json
import math
import os
import socket
import struct
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lz4.frame
import msgpack
import numpy as np
import pytest
import zenoh
from foxglove import messages as fg
from mcap.reader import make_reader
from pydantic import BaseModel

from services.graph import DEFAULT_GRAPH, FEATURE_GRAPH, GraphConfig, load_graph
from services.logger import (
    LZ4_STORED_BLOCK,
    LoggerConfig,
    LoggerNode,
    adaptive_lz4,
    scenario_contour,
    stored_lz4,
)
from services.tools.run import SimTrial
from shared.bus import Publisher, data_key, install_log_sink, log, query_health
from shared.foxglove_views import (
    JSON_MODELS,
    VIEW_SCHEMA_PREFIX,
    JsonView,
    Views,
    json_view_schema,
    quaternion,
)
from shared.frame_codec import FRAME_ENCODING
from shared.frame_codec import unpack as unpack_frame
from shared.kinematics import Gen3Kinematics
from shared.messages import (
    MESSAGE_TYPES,
    FeatureEstimate,
    Header,
    Health,
    JointState,
    LogLevel,
    LogLine,
    Message,
    MessageError,
    RefereeStatus,
    ServiceState,
    TactileFrame,
    TrialReport,
    TwistCommand,
    decode,
    encode,
)
from shared.pipeline.config import BusConfig
from shared.pipeline.node import Emits, Node
from shared.recording_info import info
from tests.helpers import running, unique_robot, wait_until
from tests.test_messages import examples

NS = 1_000_000_000
RUN_S = 1.2  # simulated seconds of each level's run
PROTOBUF_VIEWS = {
    "/sensor/frame/rgb": "foxglove.RawImage",
    "/sensor/frame/depth": "foxglove.RawImage",
    "/tf": "foxglove.FrameTransforms",
    "/scene": "foxglove.SceneUpdate",
    "/log": "foxglove.Log",
}
SCHEMAS = {"foxglove.RawImage": fg.RawImage, "foxglove.FrameTransforms": fg.FrameTransforms}
SCHEMAS |= {"foxglove.SceneUpdate": fg.SceneUpdate, "foxglove.Log": fg.Log}


# --- a JSON Schema validator (2020-12, the keywords the views use; any other one fails) ----------------

_KEYWORDS = {"$schema", "title", "description", "type", "enum", "properties", "required"}
_KEYWORDS |= {"additionalProperties", "items", "prefixItems", "minItems", "maxItems"}


def _is(value: Any, kind: str) -> bool:
    if kind == "null":
        return value is None
    if kind == "boolean":
        return isinstance(value, bool)
    if kind == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == "number":
        return isinstance(value, int | float) and not isinstance(value, bool)
    if kind == "string":
        return isinstance(value, str)
    if kind == "array":
        return isinstance(value, list)
    if kind == "object":
        return isinstance(value, dict)
    raise AssertionError(f"unknown type {kind!r}")


def validate(value: Any, schema: dict[str, Any], path: str = "$") -> None:
    """AssertionError (naming where) unless ``value`` is valid against ``schema``."""
    unknown = set(schema) - _KEYWORDS
    assert not unknown, f"{path}: the validator knows no {sorted(unknown)}"
    if "type" in schema:
        kinds = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        assert any(_is(value, k) for k in kinds), f"{path}: {value!r} is not {kinds}"
    if "enum" in schema:
        assert value in schema["enum"], f"{path}: {value!r} not in {schema['enum']}"
    if isinstance(value, dict):
        properties = schema.get("properties", {})
        for name in schema.get("required", []):
            assert name in value, f"{path}: {name!r} is missing"
        extra = schema.get("additionalProperties", True)
        for name, item in value.items():
            if name in properties:
                validate(item, properties[name], f"{path}.{name}")
            else:
                assert extra is not False, f"{path}: {name!r} is not allowed"
                if isinstance(extra, dict):
                    validate(item, extra, f"{path}.{name}")
    if isinstance(value, list):
        prefix = schema.get("prefixItems", [])
        for i, item in enumerate(value):
            validate(item, prefix[i] if i < len(prefix) else schema.get("items", {}), f"{path}[{i}]")
        assert len(value) >= schema.get("minItems", 0), f"{path}: too short"
        assert len(value) <= schema.get("maxItems", len(value)), f"{path}: too long"


def foxglove_parses(schema: dict[str, Any], path: str = "$") -> None:
    """The rules of Foxglove's JSON Schema reader (``parseJsonSchema`` of ``@mcap/support``): an
    object with properties, one type per field, arrays of scalars or objects; else it throws."""
    assert schema.get("type") == "object", f"{path}: not an object"
    assert isinstance(schema.get("properties"), dict), f"{path}: no properties"
    scalars = ("boolean", "string", "number", "integer")
    for name, field in schema["properties"].items():
        where = f"{path}.{name}"
        if "oneOf" in field:
            assert all(isinstance(a.get("const"), int | float) for a in field["oneOf"]), where
            continue
        kind = field.get("type")
        assert kind in (*scalars, "object", "array"), f"{where}: type {kind!r}"
        if kind == "string":
            assert field.get("contentEncoding") in (None, "base64"), where
        elif kind == "object":
            foxglove_parses(field, where)
        elif kind == "array":
            item = field["items"].get("type")
            assert item in (*scalars, "object"), f"{where}: items of type {item!r}"
            if item == "object":
                foxglove_parses(field["items"], where)


def test_the_validator_refuses_what_a_schema_does_not_describe() -> None:
    schema = json_view_schema(FeatureEstimate)
    good = {
        "header": {"stamp_ns": 1, "seq": 0, "frame_id": "", "sender": "", "epoch": 0},
        "initialized": False,
    }
    good |= {"x": [None] * 10, "P": [None] * 100, "missing_frames": 0}
    validate(good, schema)
    for bad in (
        {**good, "x": [None] * 9},  # too short
        {**good, "x": ["a"] * 10},
        {**good, "extra": 1},
        {k: v for k, v in good.items() if k != "P"},
        {**good, "missing_frames": None},
        {**good, "header": {**good["header"], "seq": 1.5}},
    ):
        with pytest.raises(AssertionError):
            validate(bad, schema)
    with pytest.raises(AssertionError):
        foxglove_parses({"type": "object", "properties": {"x": {"type": ["number", "null"]}}})
    with pytest.raises(AssertionError):
        foxglove_parses(
            {"type": "object", "properties": {"P": {"type": "array", "items": {"type": "array"}}}}
        )


# --- protobuf, read by hand --------------------------------------------------------------------------


def _varint(data: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        b = data[i]
        i += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, i


def proto_fields(data: bytes) -> dict[int, list[Any]]:
    """Every field of a protobuf message by number: ints (varint), bytes (length-delimited),
    raw 8 or 4 bytes (fixed)."""
    out: dict[int, list[Any]] = defaultdict(list)
    i = 0
    while i < len(data):
        key, i = _varint(data, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(data, i)
        elif wire == 2:
            n, i = _varint(data, i)
            value, i = data[i : i + n], i + n
        elif wire == 1:
            value, i = data[i : i + 8], i + 8
        elif wire == 5:
            value, i = data[i : i + 4], i + 4
        else:
            raise AssertionError(f"wire type {wire}")
        out[number].append(value)
    return out


def descriptor_fields(descriptor_set: bytes) -> dict[str, dict[str, int]]:
    """Field numbers by message ("foxglove.RawImage") and field name, from a FileDescriptorSet."""
    messages: dict[str, dict[str, int]] = {}
    for file in proto_fields(descriptor_set)[1]:
        f = proto_fields(file)
        package = f[2][0].decode() if f.get(2) else ""
        for message in f.get(4, []):
            m = proto_fields(message)
            name = f"{package}.{m[1][0].decode()}".lstrip(".")
            messages[name] = {proto_fields(fd)[1][0].decode(): proto_fields(fd)[3][0] for fd in m.get(2, [])}
    return messages


@dataclass
class Proto:
    """A protobuf message read with its descriptors: fields by name (a missing one is its default)."""

    fields: dict[int, list[Any]]
    numbers: dict[str, int]
    descriptors: dict[str, dict[str, int]]

    def all(self, name: str) -> list[Any]:
        return self.fields.get(self.numbers[name], [])

    def one(self, name: str, default: Any = None) -> Any:
        values = self.all(name)
        return values[-1] if values else default

    def uint(self, name: str) -> int:
        """An unsigned integer, varint or fixed32 (RawImage's sizes are fixed32)."""
        raw = self.one(name, 0)
        return raw if isinstance(raw, int) else struct.unpack("<I", raw)[0]

    def text(self, name: str) -> str:
        return bytes(self.one(name, b"")).decode()

    def double(self, name: str) -> float:
        raw = self.one(name)
        return 0.0 if raw is None else struct.unpack("<d", raw)[0]

    def sub(self, name: str, message: str) -> Proto:
        return read_proto(bytes(self.one(name, b"")), message, self.descriptors)

    def subs(self, name: str, message: str) -> list[Proto]:
        return [read_proto(bytes(v), message, self.descriptors) for v in self.all(name)]

    def stamp_ns(self) -> int:
        t = self.sub("timestamp", "google.protobuf.Timestamp")
        return t.one("seconds", 0) * NS + t.one("nanos", 0)


def read_proto(data: bytes, message: str, descriptors: dict[str, dict[str, int]]) -> Proto:
    return Proto(proto_fields(data), descriptors[message], descriptors)


# --- the recording, read back ------------------------------------------------------------------------


@dataclass
class Channel:
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes


@dataclass
class Record:
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


def read(path: Path) -> tuple[dict[str, Channel], dict[str, list[Record]]]:
    """Channels and messages by topic, with mcap's indexed reader (the file must be whole)."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, f"{path}: no summary"
        channels = {}
        for c in summary.channels.values():
            s = summary.schemas[c.schema_id]
            channels[c.topic] = Channel(c.topic, c.message_encoding, s.name, s.encoding, s.data)
        by_topic: dict[str, list[Record]] = defaultdict(list)
        for _, channel, m in reader.iter_messages(log_time_order=False):
            by_topic[channel.topic].append(Record(m.log_time, m.publish_time, m.sequence, m.data))
    assert len(channels) == len(summary.channels), "a topic on two channels"
    return channels, by_topic


def nan_to_none(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: nan_to_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [nan_to_none(v) for v in value]
    if isinstance(value, enum.Enum):
        return value.value
    return value


def check_matches(view: dict[str, Any], message: BaseModel, path: str = "$") -> None:
    """The JSON view holds the message's numbers: arrays flat (null where NaN), enums as their
    values, a field without a value (None, NaN, infinite) left out."""
    assert set(view) <= set(type(message).model_fields), f"{path}: {sorted(view)}"
    for name, value in message:
        where = f"{path}.{name}"
        if value is None or (isinstance(value, float) and not math.isfinite(value)):
            assert name not in view, where
        elif isinstance(value, BaseModel):
            check_matches(view[name], value, where)
        elif isinstance(value, np.ndarray):
            got = np.array([np.nan if v is None else v for v in view[name]], dtype=float)
            expected = value.ravel().astype(float)
            expected[~np.isfinite(expected)] = np.nan  # infinities are null too
            np.testing.assert_array_equal(got, expected, err_msg=where)
        elif isinstance(value, enum.Enum):
            assert view[name] == value.value, where
        else:
            assert view[name] == nan_to_none(value), where


def check_raw_channels(
    channels: dict[str, Channel], by_topic: dict[str, list[Record]], graph: GraphConfig
) -> None:
    """The raw channels as before: one per key, msgpack, the model's JSON Schema, the bytes as
    they travelled (decoding to the model, stamp and number as publish time and sequence)."""
    raw = {t: c for t, c in channels.items() if t.startswith("vbt/")}
    assert raw, "no raw channel"
    for topic, channel in raw.items():
        model = graph.stream_types[topic.split("/", 2)[2]]
        # Frames packed without loss (services/frame_recording.py), the rest as they travelled.
        packed = channel.message_encoding == FRAME_ENCODING
        assert channel.message_encoding == (FRAME_ENCODING if model is TactileFrame else "msgpack")
        assert (channel.schema_name, channel.schema_encoding) == (model.__name__, "jsonschema")
        assert json.loads(channel.schema_data) == model.model_json_schema()
        for record in by_topic[topic]:
            message = decode(model, unpack_frame(record.data) if packed else record.data)
            assert record.publish_time == message.header.stamp_ns
            assert record.sequence == message.header.seq


def check_json_views(
    channels: dict[str, Channel], by_topic: dict[str, list[Record]], graph: GraphConfig
) -> set[str]:
    """Every raw message of a JSON model has its JSON view, once, which validates and matches."""
    seen = set()
    for topic in [t for t in channels if t.startswith("vbt/")]:
        stream = topic.split("/", 2)[2]
        model = graph.stream_types[stream]
        if model not in JSON_MODELS:
            continue
        view_topic = f"/{stream}"
        view = channels[view_topic]
        assert view.message_encoding == "json"
        assert (view.schema_name, view.schema_encoding) == (VIEW_SCHEMA_PREFIX + model.__name__, "jsonschema")
        schema = json.loads(view.schema_data)
        assert schema == json_view_schema(model)
        foxglove_parses(schema)
        raw = {(r.sequence, r.log_time): r for r in by_topic[topic]}
        views = by_topic[view_topic]
        assert len(views) == len(raw) and {(v.sequence, v.log_time) for v in views} == set(raw), view_topic
        for v in views:
            value = json.loads(v.data)
            validate(value, schema, view_topic)
            message = decode(model, raw[(v.sequence, v.log_time)].data)
            check_matches(value, message, view_topic)
            assert v.publish_time == message.header.stamp_ns
        seen.add(view_topic)
    return seen


def check_protobuf_channel(channel: Channel, schema_name: str) -> dict[str, dict[str, int]]:
    assert channel.message_encoding == "protobuf"
    assert (channel.schema_name, channel.schema_encoding) == (schema_name, "protobuf")
    assert channel.schema_data == bytes(SCHEMAS[schema_name].get_schema().data)
    descriptors = descriptor_fields(channel.schema_data)
    assert schema_name in descriptors, sorted(descriptors)
    return descriptors


def check_tf_and_scene(
    channels: dict[str, Channel], by_topic: dict[str, list[Record]], graph: GraphConfig
) -> None:
    # /tf: the sensor's pose at a joint state's stamp, through the arm's kinematics, thinned.
    descriptors = check_protobuf_channel(channels["/tf"], "foxglove.FrameTransforms")
    states = {}
    for r in by_topic["vbt/sim/bridge/joint_state"]:
        state = decode(JointState, r.data)
        states[state.header.stamp_ns] = (r.log_time, state)
    kinematics = Gen3Kinematics()
    tfs = by_topic["/tf"]
    assert 0 < len(tfs) <= RUN_S * 30 + 2 and len(tfs) < len(states) / 3
    for record in tfs:
        message = read_proto(record.data, "foxglove.FrameTransforms", descriptors)
        # One frame tree for every view: base -> sensor, and sensor -> gelsight (the images' frame).
        transform, image_frame = message.subs("transforms", "foxglove.FrameTransform")
        assert transform.text("parent_frame_id") == "base" and transform.text("child_frame_id") == "sensor"
        image_parent, image_child = image_frame.text("parent_frame_id"), image_frame.text("child_frame_id")
        assert (image_parent, image_child) == ("sensor", "gelsight")
        assert image_frame.sub("rotation", "foxglove.Quaternion").double("w") == 1.0
        log_time, state = states[transform.stamp_ns()]
        assert (record.log_time, record.publish_time) == (log_time, state.header.stamp_ns)
        T = kinematics.sensor_pose(state.q)
        t = transform.sub("translation", "foxglove.Vector3")
        q = transform.sub("rotation", "foxglove.Quaternion")
        x, y, z, w = (q.double(k) for k in "xyzw")
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        np.testing.assert_allclose([t.double("x"), t.double("y"), t.double("z")], T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-9)
    assert [r.sequence for r in tfs] == list(range(len(tfs)))

    # /scene: the contour, once, at the file's start, in the base frame.
    descriptors = check_protobuf_channel(channels["/scene"], "foxglove.SceneUpdate")
    (record,) = by_topic["/scene"]
    first = min(r.log_time for records in by_topic.values() for r in records)
    assert record.log_time == first
    (entity,) = read_proto(record.data, "foxglove.SceneUpdate", descriptors).subs(
        "entities", "foxglove.SceneEntity"
    )
    assert entity.text("frame_id") == "base" and entity.text("id") == "contour"
    (line,) = entity.subs("lines", "foxglove.LinePrimitive")
    points = [(p.double("x"), p.double("y"), p.double("z")) for p in line.subs("points", "foxglove.Point3")]
    contour = scenario_contour(graph)
    assert contour is not None
    np.testing.assert_allclose(points, contour[0], atol=1e-12)
    assert line.one("type", 0) == (1 if contour[1] else 0)  # LineLoop for a closed contour, else LineStrip


def check_images(channels: dict[str, Channel], by_topic: dict[str, list[Record]]) -> None:
    """Frames as two RawImages: their RGB bytes (rgb8) and their depths (32FC1), as they were; at
    most one in frame_views_hz's period, so the views are of some of the recorded frames."""
    packed = channels["vbt/sim/sensor/frame"].message_encoding == FRAME_ENCODING
    frames = {
        (r.sequence, r.log_time): decode(TactileFrame, unpack_frame(r.data) if packed else r.data)
        for r in by_topic["vbt/sim/sensor/frame"]
    }
    assert frames
    for topic, encoding in (("/sensor/frame/rgb", "rgb8"), ("/sensor/frame/depth", "32FC1")):
        descriptors = check_protobuf_channel(channels[topic], "foxglove.RawImage")
        records = by_topic[topic]
        assert records and {(r.sequence, r.log_time) for r in records} <= set(frames)
        for record in records:
            frame = frames[(record.sequence, record.log_time)]
            h, w = frame.rgb.shape[:2]
            raw = read_proto(record.data, "foxglove.RawImage", descriptors)
            assert (raw.uint("width"), raw.uint("height"), raw.text("encoding")) == (w, h, encoding)
            assert raw.text("frame_id") == "gelsight"
            assert raw.stamp_ns() == record.publish_time == frame.header.stamp_ns
            if encoding == "rgb8":
                assert raw.uint("step") == 3 * w and bytes(raw.one("data")) == frame.rgb.tobytes()
            else:
                assert frame.depth_m is not None
                assert raw.uint("step") == 4 * w
                assert bytes(raw.one("data")) == frame.depth_m.astype("<f4").tobytes()


@pytest.mark.parametrize("level", ["feature", "image"])
def test_a_recording_has_the_raw_channels_and_foxglove_views(level: str, tmp_path: Path) -> None:
    graph = load_graph(FEATURE_GRAPH if level == "feature" else DEFAULT_GRAPH)
    nodes = graph.nodes if "logger" in graph.nodes else [*graph.nodes, "logger"]
    graph = graph.with_changes(scenario="straight-edge", out_dir=str(tmp_path), nodes=nodes)
    trial = SimTrial(graph)
    try:
        trial.run(until_s=RUN_S)
    finally:
        trial.close()
    channels, by_topic = read(tmp_path / "sim-0.mcap")
    check_raw_channels(channels, by_topic, graph)
    json_views = check_json_views(channels, by_topic, graph)
    check_tf_and_scene(channels, by_topic, graph)
    expected = {"/bridge/joint_state", "/bridge/applied_twist", "/estimator/estimate", "/controller/twist"}
    expected |= {"/controller/safety", "/referee/status"}
    if level == "image":
        check_images(channels, by_topic)
        expected |= {"/segmenter/measurement"}
    else:
        expected |= {"/features/measurement"}
    assert json_views == expected
    views = {t for t in channels if not t.startswith("vbt/")}
    assert views == json_views | {"/tf", "/scene"} | (
        {"/sensor/frame/rgb", "/sensor/frame/depth"} if level == "image" else set()
    )
    # Both kinds of estimate made it: before the first contact (NaN: null) and after.
    estimates = [json.loads(r.data) for r in by_topic["/estimator/estimate"]]
    assert any(e["x"][0] is None for e in estimates) and any(e["x"][0] is not None for e in estimates)


# --- the views of every model, in one process --------------------------------------------------------


def nan_examples() -> list[Message]:
    """Messages with what JSON has no number for: NaN, infinity, None, in fields and maps."""
    h = Header(stamp_ns=5, seq=2)
    return [
        FeatureEstimate(
            header=h, initialized=True, x=np.array([np.inf, *range(9)]), P=np.full((10, 10), np.nan)
        ),
        RefereeStatus(
            header=h,
            t_s=math.nan,
            contact=False,
            xi_true=np.full(4, np.nan),
            contact_point=np.array([0.4, -np.inf, 0.05]),
            path_error_m=math.inf,
            progress_m=0.0,
            length_m=0.1,
            end_reason=None,
        ),
        Health(
            header=h,
            service="x",
            pid=1,
            state=ServiceState.DEGRADED,
            uptime_s=math.inf,
            rates_hz={"a": math.nan},
            details={"n": None, "f": -math.inf, "s": "NaN"},
        ),
        TrialReport(header=h, end_reason="x", metrics={"rmse": {"r": math.nan}, "list": [1.0, math.inf]}),
    ]


def test_every_models_view_validates_against_a_schema_foxglove_reads() -> None:
    views = Views()
    checked = set()
    for message in [*examples(), *nan_examples()]:
        model = type(message)
        out = views.convert(f"s/{model.__name__}", model, encode(message), 7, message.header.seq)
        if model not in JSON_MODELS:
            assert model in (TactileFrame, LogLine), model  # Foxglove's own schemas
            continue
        (view,) = [v for v in out if v.channel.message_encoding == "json"]
        schema = json.loads(view.channel.schema_data)
        foxglove_parses(schema)
        value = json.loads(view.data)  # strict JSON: no NaN tokens
        validate(value, schema, model.__name__)
        check_matches(value, message, model.__name__)
        assert (view.publish_time, view.sequence) == (7, message.header.seq)
        checked.add(model)
    assert checked == set(JSON_MODELS)
    assert set(JSON_MODELS) | {TactileFrame, LogLine} == set(MESSAGE_TYPES.values())
    assert (
        json.loads(views.convert("r/s", RefereeStatus, encode(nan_examples()[1]), 0, 0)[0].data)["xi_true"]
        == [None] * 4
    )


def test_the_fast_path_gives_the_same_views_and_leaves_the_rest_to_the_full_decode() -> None:
    fast = 0
    for message in [*examples(), *nan_examples()]:
        model = type(message)
        if model not in JSON_MODELS:
            continue
        view = JsonView(model)
        payload = encode(message)
        got = view.from_payload(payload)
        assert (got is None) == (model in (Health, TrialReport)), model  # maps and Any: no fast path
        if got is not None:
            assert got[1] == view.encode(decode(model, payload)), model  # byte for byte
            fast += 1
    assert fast >= 8
    # Not plainly a message: the fast path declines, and the full decode refuses it (or fills in).
    state = JointState(header=Header(stamp_ns=1), q=np.zeros(7), q_dot=np.zeros(7)).model_dump(mode="python")
    bad_q = {**state, "q": {**state["q"], "data": np.full(7, np.nan).tobytes()}}  # finite arrays only
    no_seq = {**state, "header": {"stamp_ns": 1, "frame_id": ""}}  # seq has a default
    wrong_dtype = {**state, "q": {"dtype": "<f4", "shape": [7], "data": np.zeros(7, "<f4").tobytes()}}
    # The shape in integers and the bytes it says, in the declared byte order: a shape that only
    # compares equal (7.0), bytes short of the shape or another byte order are not plain.
    odd_shapes = [
        {**state, "q": {**state["q"], "shape": [7.0]}},
        {**state, "q": {**state["q"], "data": np.zeros(6).tobytes()}},
        {**state, "q": {**state["q"], "dtype": ">f8", "data": np.zeros(7, ">f8").tobytes()}},
    ]
    for data in (bad_q, no_seq, wrong_dtype, *odd_shapes, {**state, "extra": 1}, {"header": state["header"]}):
        assert JsonView(JointState).from_payload(msgpack.packb(data)) is None
    # A declared length (a twist's 6) is exactly that, or not plain either.
    twist = TwistCommand(header=Header(stamp_ns=1), twist=np.zeros(6)).model_dump(mode="python")
    assert JsonView(TwistCommand).from_payload(msgpack.packb(twist)) is not None
    for n in (5, 7):
        short = {**twist, "twist": {**twist["twist"], "shape": [n], "data": np.zeros(n).tobytes()}}
        assert JsonView(TwistCommand).from_payload(msgpack.packb(short)) is None
    views = Views()
    with pytest.raises(MessageError):
        views.convert("bridge/joint_state", JointState, msgpack.packb(bad_q), 0, 0)
    (filled, _) = views.convert("bridge/joint_state", JointState, msgpack.packb(no_seq), 0, 0)
    assert json.loads(filled.data)["header"] == {
        "stamp_ns": 1,
        "seq": 0,
        "frame_id": "",
        "sender": "",
        "epoch": 0,
    }


def test_views_are_written_by_orjson_and_what_it_refuses_by_the_standard_encoder() -> None:
    from shared.foxglove_views import _dumps

    for message in examples():
        model = type(message)
        if model in JSON_MODELS:
            obj = JsonView(model).object(message)
            data = _dumps(obj)
            assert json.loads(data) == json.loads(json.dumps(obj)), model  # the same JSON value
    # An int past 64 bits (a model's int has no bound): orjson refuses it, the standard one writes it.
    assert _dumps({"seq": 2**70, "x": [0.5]}) == b'{"seq":1180591620717411303424,"x":[0.5]}'
    with pytest.raises(ValueError):
        _dumps({"x": float("nan"), "big": 2**70})  # and refuses a NaN, as before


def test_quaternions_round_trip_every_kind_of_rotation() -> None:
    rng = np.random.default_rng(3)
    rotations = [
        np.eye(3),
        np.diag([1.0, -1.0, -1.0]),
        np.diag([-1.0, 1.0, -1.0]),
        np.diag([-1.0, -1.0, 1.0]),
    ]
    for _ in range(50):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        rotations.append(q * np.sign(np.linalg.det(q)))
    for R in rotations:
        x, y, z, w = quaternion(R)
        assert w >= 0 and math.isclose(x * x + y * y + z * z + w * w, 1.0)
        back = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        np.testing.assert_allclose(back, R, atol=1e-12)


def test_views_off_leave_a_raw_recording_and_a_bad_payload_only_its_raw_message(tmp_path: Path) -> None:
    types: dict[str, type[Message]] = {"controller/twist": TwistCommand, "bridge/joint_state": JointState}
    twist = encode(TwistCommand(header=Header(stamp_ns=NS, seq=0), twist=np.zeros(6)))
    state = encode(JointState(header=Header(stamp_ns=NS, seq=0), q=np.zeros(7), q_dot=np.zeros(7)))
    junk = b"\x81\xa6header\x82\xa8stamp_ns\x01\xa3seq\x01"  # a header, and nothing a twist needs
    contour = (np.array([[0.4, 0.0, 0.05], [0.5, 0.0, 0.05]]), False)
    for views in (False, True):
        out = tmp_path / str(views)
        node = LoggerNode(LoggerConfig(out_dir=str(out), views=views), "r", types, {}, contour)
        node.start(NS)
        node.on_record("controller/twist", twist, NS, NS, 0)
        node.on_record("bridge/joint_state", state, NS, NS, 0)
        node.on_record("controller/twist", junk, NS + 1, 1, 1)
        node.close()
        channels, by_topic = read(out / "r-0.mcap")
        raw = {"vbt/r/controller/twist", "vbt/r/bridge/joint_state"}
        assert [r.data for r in by_topic["vbt/r/controller/twist"]] == [twist, junk]
        assert node.messages == 3
        if views:
            assert set(channels) == raw | {"/controller/twist", "/bridge/joint_state", "/tf", "/scene"}
            assert len(by_topic["/controller/twist"]) == 1 and node.view_failures == 1
            assert "no view of controller/twist" in node.errors[0]
        else:
            assert set(channels) == raw and node.view_messages == 0 and node.view_failures == 0


def test_sensor_noise_is_stored_what_compresses_is_compressed_and_files_read_back(
    tmp_path: Path,
) -> None:
    rng = np.random.default_rng(0)
    depth = (0.022 + rng.normal(0, 2e-6, (240, 320))).astype(np.float32).tobytes()  # a depth map's noise
    text = json.dumps([{"x": i, "twist": [0.01 * i, 0.0, 0.0]} for i in range(20000)]).encode()
    for data in (depth, text, b"short"):
        assert lz4.frame.decompress(adaptive_lz4(data)) == data
    assert len(adaptive_lz4(text)) == len(lz4.frame.compress(text)) < 0.5 * len(text)
    # Noise is stored: LZ4's header, a block size, the bytes, the end mark.
    assert len(adaptive_lz4(depth)) == len(depth) + 7 + 4 + 4
    # A frame and its view: the same noise twice, half the chunk apart, is noise all the same.
    assert len(adaptive_lz4(depth + depth)) == 2 * len(depth) + 7 + 4 + 4
    # Stored frames of several blocks, and of none, read back with LZ4's own reader too.
    for size in (0, 1, LZ4_STORED_BLOCK, LZ4_STORED_BLOCK + 3, 2 * LZ4_STORED_BLOCK + 1):
        data = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
        assert lz4.frame.decompress(stored_lz4(data)) == data
    # Frames as they travelled, each with its views: noise on noise, what adaptive_lz4 is for.
    config = LoggerConfig(out_dir=str(tmp_path), frames="raw", frames_hz=None, frame_views_hz=None)
    node = LoggerNode(config, "r", {"sensor/frame": TactileFrame}, {})
    node.start(NS)
    frame = TactileFrame(
        header=Header(stamp_ns=NS),
        rgb=rng.integers(0, 256, (240, 320, 3), dtype=np.uint8),
        depth_m=np.frombuffer(depth, np.float32).reshape(240, 320),
    )
    for i in range(6):
        frame.header.seq = i
        node.on_record("sensor/frame", encode(frame), NS + i, NS + i, i)
    node.close()
    # The frames' chunks went to the file stored, not compressed.
    size = (tmp_path / "r-0.mcap").stat().st_size
    assert size > 6 * 2 * len(depth)
    _, by_topic = read(tmp_path / "r-0.mcap")
    assert [r.sequence for r in by_topic["vbt/r/sensor/frame"]] == list(range(6))
    assert len(by_topic["/sensor/frame/depth"]) == 6 and node.chunks >= 3
    recorded = info(tmp_path / "r-0.mcap")  # every chunk whole, its CRC right
    assert recorded.ending.intact and recorded.messages == 6 * 3 and not recorded.ending.damaged_chunks


# --- log lines over Zenoh ----------------------------------------------------------------------------


class Talker(Node):
    """Logs a line per tick (warnings and plain lines in turn); raises once, when told to."""

    service = "talker"

    def __init__(self) -> None:
        super().__init__(rate_hz=20.0)
        self.ticks = 0
        self.boom = threading.Event()
        self.raised = threading.Event()

    def on_timer(self, now_ns: int) -> Emits:
        self.ticks += 1
        log(f"tick {self.ticks}", LogLevel.WARNING if self.ticks % 2 else LogLevel.INFO)
        if self.boom.is_set() and not self.raised.is_set():
            self.raised.set()
            raise RuntimeError("boom")  # the executor's own line about it: an error, with a traceback
        return []


def test_log_lines_travel_the_bus_into_the_recording(
    tmp_path: Path, bus: BusConfig, tool: zenoh.Session, capsys: pytest.CaptureFixture[str]
) -> None:
    robot = unique_robot()
    logger = LoggerNode(LoggerConfig(out_dir=str(tmp_path)), robot, {}, {})
    talker = Talker()
    with running([logger, talker], robot, bus, ["logger", "talker"], tool=tool):
        # Lines logged before the logger's subscription reached the talker are gone (dropped,
        # not queued): wait for the first to arrive, then have the talker fail.
        assert wait_until(lambda: logger.view_messages >= 2, 10.0), logger.health_details()
        talker.boom.set()
        assert talker.raised.wait(5.0)
        after = logger.view_messages
        assert wait_until(lambda: logger.view_messages >= after + 3, 10.0)  # the error line, and on
        answer = query_health(tool, robot, "talker", timeout_s=10.0)
        assert answer is not None and int(answer.details["executor.log_lines"]) >= logger.view_messages
    channels, by_topic = read(tmp_path / f"{robot}-0.mcap")
    raw_topic = f"vbt/{robot}/talker/log"
    # Only the talker's lines: the logger's own stay on its stderr (it would record itself).
    assert set(channels) == {raw_topic, "/log"}
    assert (channels[raw_topic].schema_name, channels[raw_topic].message_encoding) == ("LogLine", "msgpack")
    lines = [decode(LogLine, r.data) for r in by_topic[raw_topic]]
    assert all(line.service == "talker" for line in lines)
    descriptors = check_protobuf_channel(channels["/log"], "foxglove.Log")
    entries = [read_proto(r.data, "foxglove.Log", descriptors) for r in by_topic["/log"]]
    assert len(entries) == len(lines)
    levels = {LogLevel.INFO: 2, LogLevel.WARNING: 3, LogLevel.ERROR: 4}
    for line, entry, record in zip(lines, entries, by_topic["/log"], strict=True):
        assert (entry.text("message"), entry.text("name"), entry.one("level", 0)) == (
            line.text,
            "talker",
            levels[line.level],
        )
        assert entry.stamp_ns() == record.publish_time == line.header.stamp_ns
    ticks = [line for line in lines if line.text.startswith("tick ")]
    assert len(ticks) >= 2
    for line in ticks:
        assert line.level == (LogLevel.WARNING if int(line.text.split()[1]) % 2 else LogLevel.INFO)
    (boom,) = [line for line in lines if "boom" in line.text]
    assert boom.level == LogLevel.ERROR and "Traceback" in boom.text
    assert [r.sequence for r in by_topic["/log"]] == list(range(len(lines)))  # numbered by the logger
    assert ticks[0].text in capsys.readouterr().err  # still on stderr too


def test_log_lines_never_recurse_and_never_raise() -> None:
    calls: list[str] = []

    def sink(text: str, level: LogLevel) -> None:
        calls.append(text)
        log(f"about {text}")  # a sink that logs: stderr only, not back into the sink
        raise RuntimeError("a broken sink")

    remove = install_log_sink(sink)
    try:
        log("one")
        log("two", LogLevel.ERROR)
    finally:
        remove()
    log("three")
    assert calls == ["one", "two"]


# --- the live view -----------------------------------------------------------------------------------


class WebSocket:
    """A bare WebSocket client (RFC 6455) with Foxglove's subprotocol, on a raw socket."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(1)
            assert chunk, f"closed during the handshake: {head!r}"
            head += chunk
        assert head.startswith(b"HTTP/1.1 101"), head

    def _exact(self, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            assert chunk, "the server closed the connection"
            data += chunk
        return data

    def receive(self) -> tuple[int, bytes]:
        """The next frame: (opcode, payload): 1 text, 2 binary."""
        b0, b1 = self._exact(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack(">H", self._exact(2))[0]
        elif n == 127:
            n = struct.unpack(">Q", self._exact(8))[0]
        return b0 & 0x0F, self._exact(n)

    def send_text(self, text: str) -> None:
        data, mask = text.encode(), os.urandom(4)  # a client masks what it sends
        head = bytes([0x81]) + (
            bytes([0x80 | len(data)]) if len(data) < 126 else struct.pack(">BH", 0x80 | 126, len(data))
        )
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.sendall(bytes([0x88, 0x80]) + os.urandom(4))  # a close frame, empty and masked
        self.sock.close()


def frames_until(ws: WebSocket, done: Any, timeout_s: float = 10.0) -> Iterator[tuple[int, bytes]]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        frame = ws.receive()
        yield frame
        if done():
            return
    raise AssertionError("timed out waiting for the server")


def test_the_live_view_serves_the_views_and_is_gone_once_the_logger_stops(
    tmp_path: Path, bus: BusConfig, tool: zenoh.Session
) -> None:
    robot = unique_robot()
    contour = (np.array([[0.4, 0.0, 0.05], [0.45, 0.01, 0.05]]), False)
    config = LoggerConfig(out_dir=str(tmp_path), foxglove_port=0, views=False)  # live only
    logger = LoggerNode(config, robot, {"controller/twist": TwistCommand}, {}, contour)
    with running([logger], robot, bus, ["logger"], tool=tool):
        port = logger.live_port
        assert port
        answer = query_health(tool, robot, "logger", timeout_s=10.0)
        assert (
            answer is not None and answer.details["live_port"] == port and answer.state == ServiceState.READY
        )
        ws = WebSocket(port)
        try:
            opcode, hello = ws.receive()
            assert opcode == 1 and json.loads(hello)["op"] == "serverInfo"
            publisher = Publisher(tool, data_key(robot, "controller", "twist"), TwistCommand)
            assert wait_until(lambda: publisher.matched)
            twist = TwistCommand(
                header=Header(stamp_ns=time.time_ns()), twist=np.array([0.01, 0, 0, 0, 0, 0.1])
            )
            publisher.put(twist)
            advertised: dict[str, dict[str, Any]] = {}
            for opcode, data in frames_until(ws, lambda: {"/controller/twist", "/scene"} <= set(advertised)):
                if opcode == 1 and json.loads(data)["op"] == "advertise":
                    advertised.update({c["topic"]: c for c in json.loads(data)["channels"]})
            channel = advertised["/controller/twist"]
            assert (channel["encoding"], channel["schemaName"], channel["schemaEncoding"]) == (
                "json",
                "vbt.TwistCommand",
                "jsonschema",
            )
            assert json.loads(channel["schema"]) == json_view_schema(TwistCommand)  # as in the file
            scene = advertised["/scene"]
            assert (scene["encoding"], scene["schemaName"]) == ("protobuf", "foxglove.SceneUpdate")
            assert base64.b64decode(scene["schema"]) == bytes(fg.SceneUpdate.get_schema().data)
            # Subscribed, the next twist comes as a binary message: op 1, subscription id, time, JSON.
            ws.send_text(
                json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channel["id"]}]})
            )
            got: list[bytes] = []
            deadline = time.monotonic() + 10.0
            while not got and time.monotonic() < deadline:
                twist.header.stamp_ns = time.time_ns()
                publisher.put(twist)
                ws.sock.settimeout(0.5)
                try:
                    for opcode, data in frames_until(ws, lambda: bool(got), 0.5):
                        if opcode == 2 and data[0] == 1 and struct.unpack("<I", data[1:5])[0] == 7:
                            got.append(data[13:])
                except (TimeoutError, AssertionError):
                    continue
            assert got, "no message on the subscribed channel"
            value = json.loads(got[0])
            assert value["twist"] == [0.01, 0, 0, 0, 0, 0.1] and value["status"] == "ok"
            publisher.close()
        finally:
            ws.close()

    def refused() -> bool:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
        except OSError:
            return True
        return False

    assert wait_until(refused, 5.0)  # the server's stop is asynchronous: gone within milliseconds
    channels, _ = read(tmp_path / f"{robot}-0.mcap")
    assert set(channels) == {f"vbt/{robot}/controller/twist"}  # views off: the file stays raw


def test_a_live_view_that_cannot_start_leaves_the_recording_going(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        node = LoggerNode(LoggerConfig(out_dir=str(tmp_path), foxglove_port=port), "r", {}, {})
        node.start(NS)
        node.on_record(
            "controller/twist", encode(TwistCommand(header=Header(stamp_ns=NS), twist=np.zeros(6))), NS, NS, 0
        )
        node.close()
    assert node.messages == 1 and node.live_port is None
    assert node.health_state() == ServiceState.DEGRADED and "live view" in (node.live_error or "")
