"""Foxglove views of the pipeline's messages: what the Foxglove app shows with no extension.

Foxglove decodes JSON and protobuf, not our msgpack, so the logger writes (and serves live) a view
of each message beside its raw bytes. :class:`Views` turns one recorded message into its views:

- ``/<service>/<stream>``: a JSON object per message (message encoding ``json``) with a JSON
  Schema made from the pydantic model (:func:`json_view_schema`), for measurements, estimates,
  twists, applied twists, safety states, joint states, health and the referee's status and report.
  Arrays are JSON arrays, flattened row-major (``/estimator/estimate.P[34]`` is P[3][4]);
  enums are their strings; a value inside an array or a map that is NaN or infinite is ``null``;
  a named field without a value (None, NaN, infinite) is left out of its object.
- ``/sensor/frame/rgb`` and ``/sensor/frame/depth``: ``foxglove.RawImage`` (rgb8, and 32FC1 in
  metres), frame id ``gelsight``.
- ``/tf``: ``foxglove.FrameTransforms``, base -> sensor from the joint states through
  :class:`~shared.kinematics.Gen3Kinematics`, and sensor -> gelsight (the identity: the images'
  frame is the sensor camera's), at most ``tf_max_hz`` (by capture stamp). The ros2 service's
  ``/tf`` names the same frames: one frame tree for every view.
- ``/scene``: ``foxglove.SceneUpdate`` with the contour as a line strip in the base frame
  (:meth:`Views.scene`; the logger writes it at the start of each file).
- ``/log``: ``foxglove.Log``, every service's log lines (:class:`~shared.messages.LogLine`).

Why the JSON is shaped so: Foxglove reads a JSON Schema with its own parser (``parseJsonSchema``
of ``@mcap/support``), which takes exactly one ``type`` per field (no ``["number", "null"]``, no
``anyOf``) and no arrays of arrays; a schema it cannot parse leaves the whole topic undecoded. So
matrices are flat, and a field that may have no value is optional rather than nullable. Array
elements that may be null get ``prefixItems`` (JSON Schema 2020-12: they are what validates those
positions) beside a plain ``items`` type, which is the part Foxglove reads. Every schema here is
both: valid JSON Schema that describes the JSON exactly, and one Foxglove parses. The JSON of a
plain payload is made straight from its msgpack (:meth:`JsonView.from_payload`), the rest through
the model.

``publish_time`` of a view is its message's capture stamp, as the raw message's; ``sequence`` is
the raw message's number, except on ``/tf``, ``/scene`` and ``/log`` (several sources, or a
thinned stream), which number their own messages so that ``vbt info`` sees no false gaps.
"""

from __future__ import annotations

import enum
import json
import math
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
import orjson
from foxglove import messages as fg
from pydantic import BaseModel

from shared.kinematics import N_JOINTS, Gen3Kinematics
from shared.messages import (
    MAX_IMAGE_SIDE,
    MAX_STAMP_NS,
    AppliedTwist,
    ContourMeasurement,
    FeatureEstimate,
    Health,
    JointState,
    LogLevel,
    LogLine,
    Message,
    RefereeStatus,
    SafetyStatus,
    TactileFrame,
    TrialReport,
    TwistCommand,
    decode,
)

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"  # prefixItems is 2020-12's
# The models with a JSON view (TactileFrame and LogLine have Foxglove's own schemas instead).
JSON_MODELS: tuple[type[Message], ...] = (
    ContourMeasurement,
    FeatureEstimate,
    TwistCommand,
    AppliedTwist,
    SafetyStatus,
    JointState,
    Health,
    RefereeStatus,
    TrialReport,
)
# A JSON view's schema name: "vbt.FeatureEstimate" (the raw channel's schema is the bare model name,
# and describes the msgpack, not this JSON).
VIEW_SCHEMA_PREFIX = "vbt."
IMAGE_FRAME = "gelsight"  # the sensor's frames' own frame id (services/sensor.py)
BASE_FRAME = "base"
SENSOR_FRAME = "sensor"  # C, the sensor camera frame (the twists' and estimates' frame id)
TF_TOPIC, SCENE_TOPIC, LOG_TOPIC = "/tf", "/scene", "/log"
TF_MAX_HZ = 30.0  # the 3D panel needs no more; joint states come at 125 Hz
CONTOUR_RGBA = (1.0, 0.55, 0.0, 1.0)
CONTOUR_THICKNESS_PX = 3.0
_LOG_LEVELS = {
    LogLevel.DEBUG: fg.LogLevel.Debug,
    LogLevel.INFO: fg.LogLevel.Info,
    LogLevel.WARNING: fg.LogLevel.Warning,
    LogLevel.ERROR: fg.LogLevel.Error,
}


@dataclass(frozen=True)
class ViewChannel:
    """A view topic: its message encoding and its schema (name, encoding, text)."""

    topic: str
    message_encoding: str  # "json" or "protobuf"
    schema_name: str
    schema_encoding: str  # "jsonschema" or "protobuf"
    schema_data: bytes


@dataclass(frozen=True)
class ViewMessage:
    channel: ViewChannel
    data: bytes
    publish_time: int  # [ns] the capture stamp
    sequence: int


# --- JSON views --------------------------------------------------------------------------------------

_ABSENT: Any = object()  # a converter's "no value": the field is left out of its object
_MISSING: Any = object()  # a field not in a msgpack map
Convert = Callable[[Any], Any]


def _finite_or_absent(value: float) -> Any:
    return value if math.isfinite(value) else _ABSENT


def _enum_value(value: enum.Enum) -> Any:
    return value.value


def _clean(value: Any) -> Any:
    """Any value of a map or an ``Any`` field as JSON: non-finite floats null, enums their values."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, enum.Enum):
        return _clean(value.value)
    if isinstance(value, Mapping):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
    if isinstance(value, np.generic):
        return _clean(value.item())
    return str(value)  # nothing the models allow gets here; a string is still valid JSON


# memoryview's formats that are numpy's dtype chars too (C's types: both follow the platform's).
_MEMORYVIEW_FORMATS = frozenset("?bBhHiIlLqQfd")


def _array_spec(metadata: tuple[Any, ...]) -> Any:
    """The ``shared.messages`` array spec behind an ``Array(...)`` annotation, if it is one."""
    for item in metadata:
        func = getattr(item, "func", None)
        spec = getattr(func, "__self__", None)
        if spec is not None and hasattr(spec, "dtype") and hasattr(spec, "shape"):
            return spec
    return None


class _NotPlainError(Exception):
    """A wire value the fast path does not take as it is: the full decode decides."""


def _not_plain() -> Any:
    raise _NotPlainError


def _array_view(spec: Any) -> tuple[dict[str, Any], Convert, Convert]:
    shape: tuple[int | None, ...] = spec.shape
    size = math.prod(shape) if all(s is not None for s in shape) else None
    kind = spec.dtype.kind
    item = "number" if kind == "f" else "boolean" if kind == "b" else "integer"
    schema: dict[str, Any] = {"type": "array", "items": {"type": item}}
    if size is not None:
        schema["minItems"] = schema["maxItems"] = size
    if len(shape) > 1:
        dims = " x ".join("n" if s is None else str(s) for s in shape)
        schema["description"] = f"a {dims} array, row-major (flat: Foxglove reads no arrays of arrays)"
    nullable = kind == "f" and not spec.finite
    if nullable:
        # Positions matter in an array: a NaN stays in its place, as null.
        if size is None:
            schema["items"] = {"type": ["number", "null"]}  # correct, though Foxglove cannot read it
        else:
            schema["prefixItems"] = [{"type": ["number", "null"]}] * size

    def finish(values: list[Any]) -> list[Any]:
        # A finite sum says every value is finite (one that overflows is checked value by value),
        # and costs far less than numpy's isfinite on the few values a message holds.
        if kind == "f" and not math.isfinite(sum(values)):
            if not all(math.isfinite(v) for v in values):
                if not nullable:
                    _not_plain()  # a finite array that is not: pydantic refuses it (and says why)
                values = [v if math.isfinite(v) else None for v in values]
        return values

    def convert(arr: np.ndarray) -> Any:
        return finish(arr.ravel().tolist())

    dtype_str = spec.dtype.str  # as messages write it ("<f8"): compared as a string first
    itemsize = spec.dtype.itemsize
    # Every dimension declared: the shape is one comparison (and its items' types one more).
    fixed = None if size is None else list(shape)
    int_dims = [int] * len(shape)
    # A dtype in this machine's byte order with a C type of its own reads as a memoryview of the
    # bytes (the same Python values as numpy's tolist, in a fifth of its time on a few values).
    cast = spec.dtype.char if spec.dtype.isnative and spec.dtype.char in _MEMORYVIEW_FORMATS else None

    def wire(value: Any) -> Any:
        # {dtype, shape, data} as it travelled: exactly the declared dtype and shape, or not plain.
        if type(value) is not dict or type(data := value.get("data")) is not bytes:
            _not_plain()
        dims = value.get("shape")
        dtype = value.get("dtype")
        if (dtype != dtype_str and np.dtype(str(dtype)) != spec.dtype) or type(dims) is not list:
            _not_plain()
        if fixed is not None:
            if dims != fixed or list(map(type, dims)) != int_dims or len(data) != size * itemsize:
                _not_plain()
        else:
            if len(dims) != len(shape) or any(
                type(d) is not int or d < 0 or (want is not None and d != want)
                for d, want in zip(dims, shape, strict=True)
            ):
                _not_plain()
            if len(data) != math.prod(dims) * itemsize:
                _not_plain()
        if cast is not None:
            return finish(memoryview(data).cast(cast).tolist())
        return convert(np.frombuffer(data, dtype=spec.dtype))

    return schema, convert, wire


def _typed(kind: type) -> Convert:
    def wire(value: Any) -> Any:
        return value if type(value) is kind else _not_plain()

    return wire


def _float_wire(bounded: bool) -> Convert:
    def wire(value: Any) -> Any:
        if type(value) is not float and type(value) is not int:
            _not_plain()
        value = float(value)
        if math.isfinite(value):
            return value
        return _not_plain() if bounded else _ABSENT  # a bounded float is never NaN: pydantic says why

    return wire


def _optional_wire(present: Convert) -> Convert:
    def wire(value: Any) -> Any:
        return _ABSENT if value is None else present(value)

    return wire


def _enum_wire(values: frozenset[str]) -> Convert:
    def wire(value: Any) -> Any:
        return value if type(value) is str and value in values else _not_plain()

    return wire


def _value_schema(annotation: Any) -> dict[str, Any]:
    """The schema of a map's values or a list's items (null where a float may be NaN)."""
    if annotation is Any:
        return {}
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        kinds: list[str] = []
        for arg in args:
            for kind in _value_schema(arg).get("type", []):
                if kind not in kinds:
                    kinds.append(kind)
        return {"type": kinds}
    if annotation is type(None):
        return {"type": ["null"]}
    if annotation is bool:
        return {"type": ["boolean"]}
    if annotation is int:
        return {"type": ["integer"]}
    if annotation is float:
        return {"type": ["number", "null"]}
    if annotation is str:
        return {"type": ["string"]}
    raise TypeError(f"no JSON view for a map or list of {annotation!r}")


def _single(schema: dict[str, Any]) -> dict[str, Any]:
    """A value schema with a one-element type list as a plain type (what Foxglove reads)."""
    kinds = schema.get("type")
    if isinstance(kinds, list) and len(kinds) == 1:
        return {**schema, "type": kinds[0]}
    return schema


def _bounded(metadata: list[Any]) -> bool:
    """Whether a float field's bounds make it finite (NaN fails any bound; infinity one side)."""
    # pydantic's Field(ge=...) gives annotated-types' Ge, Gt, Le, Lt: read by their attributes.
    low = any(getattr(m, "ge", None) is not None or getattr(m, "gt", None) is not None for m in metadata)
    high = any(getattr(m, "le", None) is not None or getattr(m, "lt", None) is not None for m in metadata)
    return low and high


@dataclass(frozen=True)
class _FieldView:
    schema: dict[str, Any]
    convert: Convert | None  # the model's value to JSON (None: as it is)
    always: bool  # in every message (else left out without a value)
    wire: Convert | None  # the msgpack value to JSON, checked (None: this field has no fast path)


def _field_view(annotation: Any, metadata: list[Any]) -> _FieldView:
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Annotated:
        spec = _array_spec(args[1:])
        if spec is None:
            return _field_view(args[0], [*metadata, *args[1:]])
        schema, convert, wire = _array_view(spec)
        return _FieldView(schema, convert, True, wire)
    spec = _array_spec(tuple(metadata))
    if spec is not None:
        schema, convert, wire = _array_view(spec)
        return _FieldView(schema, convert, True, wire)
    if origin in (typing.Union, types.UnionType):
        present = [a for a in args if a is not type(None)]
        if len(present) != 1:
            raise TypeError(f"no JSON view for a union of {present}")
        inner = _field_view(present[0], metadata)
        wire = None if inner.wire is None else _optional_wire(inner.wire)
        return _FieldView(inner.schema, inner.convert, False, wire)  # None: left out
    if isinstance(annotation, type) and issubclass(annotation, enum.Enum):
        values = [m.value for m in annotation]
        return _FieldView(
            {"type": "string", "enum": values}, _enum_value, True, _enum_wire(frozenset(values))
        )
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        view = JsonView(annotation)
        return _FieldView(view.schema, view.object, True, view.wire_object if view.has_fast_path else None)
    if annotation is bool:
        return _FieldView({"type": "boolean"}, None, True, _typed(bool))
    if annotation is int:
        return _FieldView({"type": "integer"}, None, True, _typed(int))
    if annotation is float:
        bounded = _bounded(metadata)
        return _FieldView(
            {"type": "number"}, None if bounded else _finite_or_absent, bounded, _float_wire(bounded)
        )
    if annotation is str:
        return _FieldView({"type": "string"}, None, True, _typed(str))
    if annotation is Any:
        return _FieldView({}, _clean, False, None)
    if origin is dict:
        values = _single(_value_schema(args[1]))
        schema = {"type": "object", "properties": {}, "additionalProperties": values}
        return _FieldView(schema, _clean, True, None)
    if origin is list:
        return _FieldView({"type": "array", "items": _single(_value_schema(args[0]))}, _clean, True, None)
    raise TypeError(f"no JSON view for a field of type {annotation!r}")


class JsonView:
    """A model's JSON view: its schema and the converter of its messages (built once).

    Two ways to a view: from the decoded model (:meth:`encode`), or straight from the payload
    (:meth:`from_payload`, the fast path: msgpack, then each field checked against what the
    schema says, which is all a view needs; no pydantic model, whose validation costs more than
    the view). A payload the fast path does not take as it is (a missing or extra field, another
    dtype, a value the model refuses) goes the slow way, which raises MessageError if it is no
    valid message. Maps, lists and ``Any`` fields have no fast path (Health, TrialReport: rare).
    """

    def __init__(self, model: type[BaseModel]) -> None:
        self.model = model
        self._fields: list[tuple[str, Convert | None]] = []
        self._wire: list[tuple[str, Convert]] = []
        properties: dict[str, Any] = {}
        required: list[str] = []
        self.has_fast_path = True
        for name, info in model.model_fields.items():
            field = _field_view(info.annotation, list(info.metadata))
            properties[name] = field.schema
            if field.always:
                required.append(name)
            self._fields.append((name, field.convert))
            if field.wire is None:
                self.has_fast_path = False
            else:
                self._wire.append((name, field.wire))
        self.schema: dict[str, Any] = {
            "title": model.__name__,
            "type": "object",
            "properties": properties,
            "required": required,
            "additionalProperties": False,
        }
        if model.__doc__:
            self.schema["description"] = " ".join(model.__doc__.split())

    def object(self, message: BaseModel) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, convert in self._fields:
            value = getattr(message, name)
            if value is None:
                continue  # an optional field without a value
            if convert is not None:
                value = convert(value)
                if value is _ABSENT:
                    continue
            out[name] = value
        return out

    def wire_object(self, data: Any) -> dict[str, Any]:
        """The JSON object of a message's msgpack map (_NotPlainError if it is not plainly one)."""
        if type(data) is not dict or len(data) != len(self._wire):
            _not_plain()  # a field missing (pydantic may fill a default) or one too many
        out: dict[str, Any] = {}
        for name, wire in self._wire:
            value = data.get(name, _MISSING)
            if value is _MISSING:
                _not_plain()
            value = wire(value)
            if value is not _ABSENT:
                out[name] = value
        return out

    def from_payload(self, payload: bytes) -> tuple[dict[str, Any], bytes] | None:
        """(object, JSON) straight from a payload; None where the slow way must decide."""
        if not self.has_fast_path:
            return None
        try:
            obj = self.wire_object(msgpack.unpackb(payload, raw=False))
            return obj, _dumps(obj)
        except (_NotPlainError, ValueError, TypeError):
            return None
        except Exception:  # msgpack raises several unrelated types for bad bytes
            return None

    def encode(self, message: BaseModel) -> bytes:
        return _dumps(self.object(message))


# The views' objects hold JSON's types only, their non-finite floats already null or left out
# (orjson would write a stray NaN as null). orjson writes them 15 to 25 times faster than the
# standard encoder (an estimate with its covariance: 1.4 against 34 us), compact, in UTF-8. What
# orjson refuses (an int past 64 bits) goes to the standard encoder, which writes it or says why.
_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False, check_circular=False)


def _dumps(obj: dict[str, Any]) -> bytes:
    try:
        return orjson.dumps(obj)
    except orjson.JSONEncodeError:
        return _ENCODER.encode(obj).encode()


def json_view_schema(model: type[BaseModel]) -> dict[str, Any]:
    """The JSON Schema of a model's JSON view (a document: with its ``$schema``)."""
    return {"$schema": JSON_SCHEMA_DIALECT, **JsonView(model).schema}


# --- Foxglove's own schemas --------------------------------------------------------------------------


def _protobuf_channel(topic: str, kind: Any) -> ViewChannel:
    schema = kind.get_schema()
    return ViewChannel(topic, "protobuf", schema.name, schema.encoding, bytes(schema.data))


def _timestamp(stamp_ns: int) -> Any:
    return fg.Timestamp(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)


def quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix, w >= 0 (Shepperd's method: stable for every angle)."""
    m = np.asarray(R, dtype=float)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s)
    x, y, z, w = (float(v) for v in q)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    sign = 1.0 if w >= 0 else -1.0
    return (sign * x / norm, sign * y / norm, sign * z / norm, sign * w / norm)


_BYTES_PER_PIXEL = {"rgb8": 3, "32FC1": 4}
_RGB, _DEPTH = np.dtype("|u1"), np.dtype("<f4")  # 32FC1 is little-endian in Foxglove


def raw_image(data: bytes, width: int, height: int, encoding: str, stamp_ns: int) -> bytes:
    """Pixels (rows first: rgb8, or 32FC1 depths [m]) as a ``foxglove.RawImage``."""
    return fg.RawImage(
        timestamp=_timestamp(stamp_ns),
        frame_id=IMAGE_FRAME,
        width=width,
        height=height,
        encoding=encoding,
        step=_BYTES_PER_PIXEL[encoding] * width,
        data=data,
    ).encode()


def _pixels(array: Any, dtype: np.dtype, shape: tuple[int, ...]) -> bytes | None:
    """An array map's bytes if it is exactly ``dtype`` and ``shape``; else None."""
    if not isinstance(array, dict) or not isinstance(array.get("data"), bytes):
        return None
    try:
        if np.dtype(str(array["dtype"])) != dtype or tuple(int(s) for s in array["shape"]) != shape:
            return None
    except (KeyError, TypeError, ValueError):
        return None
    data: bytes = array["data"]
    return data if len(data) == math.prod(shape) * dtype.itemsize else None


def _frame_pixels(payload: bytes) -> tuple[int, int, int, bytes, bytes | None] | None:
    """(stamp, height, width, rgb bytes, depth bytes or None) of a TactileFrame's payload, read
    without building the model (its pydantic decode costs more than the whole view); None if it
    is not the plain layout (the caller then decodes it in full). Only what an image needs is
    checked: its size, type and byte count."""
    try:
        data = msgpack.unpackb(payload, raw=False)
        header, rgb = data["header"], data["rgb"]
        stamp = int(header["stamp_ns"])
        h, w, c = (int(s) for s in rgb["shape"])
    except Exception:  # msgpack raises several unrelated types for bad bytes
        return None
    if (
        c != 3
        or not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE)
        or not 0 <= stamp <= MAX_STAMP_NS
    ):
        return None
    pixels = _pixels(rgb, _RGB, (h, w, 3))
    if pixels is None:
        return None
    depth_map = data.get("depth_m")
    depth = None if depth_map is None else _pixels(depth_map, _DEPTH, (h, w))
    if depth_map is not None and depth is None:
        return None
    return stamp, h, w, pixels, depth


def _frame_transform(T: np.ndarray, stamp_ns: int, parent: str, child: str) -> Any:
    x, y, z, w = quaternion(T[:3, :3])
    tx, ty, tz = (float(v) for v in T[:3, 3])
    return fg.FrameTransform(
        timestamp=_timestamp(stamp_ns),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=fg.Vector3(x=tx, y=ty, z=tz),
        rotation=fg.Quaternion(x=x, y=y, z=z, w=w),
    )


def frame_transform(T: np.ndarray, stamp_ns: int, parent: str, child: str) -> bytes:
    """A 4 x 4 transform (the child frame in the parent) as ``foxglove.FrameTransforms``."""
    return fg.FrameTransforms(transforms=[_frame_transform(T, stamp_ns, parent, child)]).encode()


def sensor_transforms(T_BC: np.ndarray, stamp_ns: int) -> bytes:
    """The frame tree of every view: base -> sensor (T_BC) and sensor -> gelsight, the identity
    (the tactile images are the pictures of the camera whose frame is C), so that a panel that
    places an image by its frame id finds "gelsight" in the same tree as the arm."""
    transforms = [
        _frame_transform(T_BC, stamp_ns, BASE_FRAME, SENSOR_FRAME),
        _frame_transform(np.eye(4), stamp_ns, SENSOR_FRAME, IMAGE_FRAME),
    ]
    return fg.FrameTransforms(transforms=transforms).encode()


def contour_scene(points: np.ndarray, closed: bool, stamp_ns: int) -> bytes:
    """A contour (N x 3 [m], in the base frame) as a ``foxglove.SceneUpdate`` line strip."""
    r, g, b, a = CONTOUR_RGBA
    line = fg.LinePrimitive(
        type=fg.LinePrimitiveLineType.LineLoop if closed else fg.LinePrimitiveLineType.LineStrip,
        pose=fg.Pose(position=fg.Vector3(x=0.0, y=0.0, z=0.0), orientation=fg.Quaternion(w=1.0)),
        thickness=CONTOUR_THICKNESS_PX,
        scale_invariant=True,  # pixels on screen: a millimetre line vanishes when zoomed out
        points=[fg.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in np.asarray(points)],
        color=fg.Color(r=r, g=g, b=b, a=a),
    )
    entity = fg.SceneEntity(
        timestamp=_timestamp(stamp_ns), frame_id=BASE_FRAME, id="contour", frame_locked=True, lines=[line]
    )
    return fg.SceneUpdate(entities=[entity]).encode()


def log_entry(line: LogLine) -> bytes:
    return fg.Log(
        timestamp=_timestamp(line.header.stamp_ns),
        level=_LOG_LEVELS.get(line.level, fg.LogLevel.Unknown),
        message=line.text,
        name=line.service,
    ).encode()


# --- a recording's views -----------------------------------------------------------------------------


class Views:
    """The views of one recording's messages (state: the /tf rate, the own-numbered topics).

    ``contour``: the scenario's contour (points N x 3 in the base frame, closed) for ``/scene``;
    None where the graph has no scenario.
    """

    def __init__(self, contour: tuple[np.ndarray, bool] | None = None, tf_max_hz: float = TF_MAX_HZ) -> None:
        self.contour = contour
        self._tf_period_ns = round(1e9 / tf_max_hz)
        self._json: dict[type[BaseModel], JsonView] = {}
        self._channels: dict[str, ViewChannel] = {}
        self._kinematics: Gen3Kinematics | None = None
        self._tf_due_ns: int | None = None  # the next /tf at or after this stamp
        self._own_seq: dict[str, int] = {}

    def _channel(self, topic: str, make: Callable[[], ViewChannel]) -> ViewChannel:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = make()
        return channel

    def _json_channel(self, topic: str, model: type[BaseModel]) -> tuple[ViewChannel, JsonView]:
        view = self._json.get(model)
        if view is None:
            view = self._json[model] = JsonView(model)

        def make() -> ViewChannel:
            schema = json.dumps({"$schema": JSON_SCHEMA_DIALECT, **view.schema}).encode()
            return ViewChannel(topic, "json", VIEW_SCHEMA_PREFIX + model.__name__, "jsonschema", schema)

        return self._channel(topic, make), view

    def _next(self, topic: str) -> int:
        seq = self._own_seq.get(topic, 0)
        self._own_seq[topic] = seq + 1
        return seq

    def convert(
        self, stream: str, model: type[Message] | None, payload: bytes, publish_time_ns: int, seq: int
    ) -> list[ViewMessage]:
        """The views of one message of ``stream`` ("service/stream", of ``model``); none for a
        stream without a view. MessageError if the payload is not a valid ``model``."""
        if model is None:
            return []
        if model is TactileFrame:
            return self._images(stream, payload, publish_time_ns, seq)
        if model is LogLine:
            line = decode(LogLine, payload)
            log = self._channel(LOG_TOPIC, lambda: _protobuf_channel(LOG_TOPIC, fg.Log))
            return [ViewMessage(log, log_entry(line), publish_time_ns, self._next(LOG_TOPIC))]
        if model not in JSON_MODELS:
            return []
        channel, view = self._json_channel(f"/{stream}", model)
        fast = view.from_payload(payload)
        if fast is None:
            message = decode(model, payload)
            out = [ViewMessage(channel, view.encode(message), publish_time_ns, seq)]
            state = message if isinstance(message, JointState) else None
            q, stamp = (None, 0) if state is None else (state.q, state.header.stamp_ns)
        else:
            obj, data = fast
            out = [ViewMessage(channel, data, publish_time_ns, seq)]
            q, stamp = (obj["q"], obj["header"]["stamp_ns"]) if model is JointState else (None, 0)
        if q is not None:
            tf = self._transform(q, stamp, publish_time_ns)
            if tf is not None:
                out.append(tf)
        return out

    def _images(self, stream: str, payload: bytes, publish_time_ns: int, seq: int) -> list[ViewMessage]:
        rgb_topic, depth_topic = f"/{stream}/rgb", f"/{stream}/depth"
        rgb_channel = self._channel(rgb_topic, lambda: _protobuf_channel(rgb_topic, fg.RawImage))
        raw = _frame_pixels(payload)
        if raw is None:  # not the plain layout: the full decode says why, or makes the arrays
            frame = decode(TactileFrame, payload)
            stamp, h, w = frame.header.stamp_ns, *frame.rgb.shape[:2]
            rgb = np.ascontiguousarray(frame.rgb).tobytes()
            depth = None if frame.depth_m is None else np.ascontiguousarray(frame.depth_m, "<f4").tobytes()
        else:
            stamp, h, w, rgb, depth = raw
        out = [ViewMessage(rgb_channel, raw_image(rgb, w, h, "rgb8", stamp), publish_time_ns, seq)]
        if depth is not None:
            depth_channel = self._channel(depth_topic, lambda: _protobuf_channel(depth_topic, fg.RawImage))
            out.append(
                ViewMessage(depth_channel, raw_image(depth, w, h, "32FC1", stamp), publish_time_ns, seq)
            )
        return out

    def _transform(self, joints: Any, stamp: int, publish_time_ns: int) -> ViewMessage | None:
        due = self._tf_due_ns
        if due is not None and stamp < due and due - stamp <= self._tf_period_ns:
            return None  # thinned (a stamp going back further, a restart, is shown at once)
        # Only now the joints as an array: most states (125 Hz, to 30) are thinned above.
        q = np.asarray(joints, dtype=float)
        if q.shape != (N_JOINTS,) or not np.isfinite(q).all():
            return None  # another arm (or no state at all): no Gen3 pose to show
        # On a grid, so that 125 Hz thins to 30 Hz rather than to every fifth (25 Hz); a gap
        # starts the grid again.
        if due is None or stamp - due >= self._tf_period_ns or stamp < due:
            due = stamp
        self._tf_due_ns = due + self._tf_period_ns
        if self._kinematics is None:
            self._kinematics = Gen3Kinematics()
        T = self._kinematics.sensor_pose(q)
        channel = self._channel(TF_TOPIC, lambda: _protobuf_channel(TF_TOPIC, fg.FrameTransforms))
        data = sensor_transforms(T, stamp)
        return ViewMessage(channel, data, publish_time_ns, self._next(TF_TOPIC))

    def scene(self, stamp_ns: int, numbered: bool = True) -> ViewMessage | None:
        """The contour as a scene entity at ``stamp_ns``; None without a contour. ``numbered``:
        the next of /scene's numbers (a file's); else 0 (the live view's repeats)."""
        if self.contour is None:
            return None
        points, closed = self.contour
        channel = self._channel(SCENE_TOPIC, lambda: _protobuf_channel(SCENE_TOPIC, fg.SceneUpdate))
        seq = self._next(SCENE_TOPIC) if numbered else 0
        return ViewMessage(channel, contour_scene(points, closed, stamp_ns), stamp_ns, seq)

    @property
    def channels(self) -> list[ViewChannel]:
        """Every view channel made so far, in order (a new file registers them all again)."""
        return list(self._channels.values())
