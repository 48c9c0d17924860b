"""The pipeline's typed messages: pydantic v2 models, msgpack on the wire.

Every stream of the pipeline carries one of the models below. Each has a :class:`Header` (the
capture time stamp in nanoseconds, a per-stream sequence number, the frame the numbers are
expressed in). Arrays travel as ``{"dtype", "shape", "data"}`` maps whose dtype and shape are
checked on decode against the field's declaration; values are checked too (finite twists,
positive depths, symmetric covariances), so a decoded message is one a node may act on.

``encode(message) -> bytes`` and ``decode(Model, bytes) -> Model`` are the wire format;
``decode`` raises :class:`MessageError` (with the reason) for anything that is not a valid
message of that model, never anything else. Decoded arrays are read-only views of the payload.

Units are SI (m, rad, s) except where a name says otherwise (``_ns``, ``_px``), and images are
the sensor's pixels (uint8 RGB, rows first).
"""

from __future__ import annotations

import enum
import math
import threading
from collections.abc import Mapping
from typing import Annotated, Any, ClassVar, TypeVar

import msgpack
import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    ValidationError,
    model_validator,
)

from shared.safety import SafetyMode, StopReason

MAX_STAMP_NS = 2**63 - 1
# Physical sanity limits on the wire: beyond these a value is not a command or a state but a bug
# (the controller's twist bounds are far tighter; the bridge clamps to those).
MAX_LINEAR_SPEED = 2.0  # [m/s]
MAX_ANGULAR_SPEED = 10.0  # [rad/s]
MAX_JOINT_ANGLE = 100.0  # [rad] (continuous joints wind up, but not this far)
MAX_JOINT_SPEED = 10.0  # [rad/s]
MAX_IMAGE_SIDE = 4096  # [px]


class MessageError(ValueError):
    """A payload that is not a valid message of the expected model (the reason in the text)."""


# Arrays up to this many values are checked value by value in Python: a numpy reduction costs
# several microseconds by itself, ten times a Python loop over a message's few numbers.
_SMALL = 64


def _all_finite(arr: np.ndarray) -> bool:
    if arr.size <= _SMALL:
        return all(map(math.isfinite, arr.ravel().tolist()))
    return bool(np.isfinite(arr).all())


def _max_abs(arr: np.ndarray) -> float:
    """max |value| of a finite array (0 for no values)."""
    if arr.size > _SMALL:
        return float(np.abs(arr).max())
    return max(map(abs, arr.ravel().tolist()), default=0.0)


# --- arrays ------------------------------------------------------------------------------------


class _ArraySpec:
    """A numpy array field: its dtype, shape (None for any length on an axis) and whether every
    value must be finite."""

    def __init__(self, dtype: str, shape: tuple[int | None, ...], finite: bool = False) -> None:
        self.dtype = np.dtype(dtype)
        self.shape = shape
        self.finite = finite
        self._fixed = None if None in shape else shape  # a shape compared at once

    def _check(self, arr: np.ndarray) -> np.ndarray:
        if arr.shape != self._fixed and (
            arr.ndim != len(self.shape)
            or any(w is not None and h != w for h, w in zip(arr.shape, self.shape, strict=True))
        ):
            shape = tuple("any" if s is None else s for s in self.shape)
            raise ValueError(f"expected an array of shape {shape}, got {arr.shape}")
        if self.finite and arr.dtype.kind == "f" and not _all_finite(arr):
            raise ValueError("expected finite values, got NaN or infinity")
        return arr

    def validate(self, value: object) -> np.ndarray:
        if isinstance(value, Mapping):  # the wire form
            try:
                dtype = np.dtype(str(value["dtype"]))
                shape = tuple(int(s) for s in value["shape"])
                data = value["data"]
            except (KeyError, TypeError, ValueError) as error:
                raise ValueError(f"an array needs dtype, shape and data: {error}") from None
            if dtype != self.dtype:
                raise ValueError(f"expected dtype {self.dtype}, got {dtype}")
            if not isinstance(data, bytes | bytearray | memoryview):
                raise ValueError("array data must be bytes")
            if any(s < 0 for s in shape) or math.prod(shape) * dtype.itemsize != len(data):
                raise ValueError(f"{len(data)} bytes do not make a {dtype} array of shape {shape}")
            return self._check(np.frombuffer(data, dtype=dtype).reshape(shape))
        if isinstance(value, np.ndarray) and value.dtype == self.dtype:  # what nodes build: no cast
            arr = value
            if arr.flags.writeable or not arr.flags.c_contiguous:
                arr = np.array(arr, order="C")  # a copy
                arr.setflags(write=False)  # messages are values: nobody changes them in flight
            return self._check(arr)
        if isinstance(value, np.ndarray | list | tuple):  # built in Python
            arr = np.asarray(value)
            if arr.dtype == object or not np.can_cast(arr.dtype, self.dtype, "same_kind"):
                raise ValueError(f"expected {self.dtype} values, got {arr.dtype}")
            arr = np.ascontiguousarray(arr, dtype=self.dtype)
            if arr.flags.writeable:
                arr = arr.copy()
                arr.setflags(write=False)  # messages are values: nobody changes them in flight
            return self._check(arr)
        raise ValueError(f"expected an array, got {type(value).__name__}")

    @staticmethod
    def serialize(arr: np.ndarray) -> dict[str, Any]:
        arr = np.ascontiguousarray(arr)
        return {"dtype": arr.dtype.str, "shape": list(arr.shape), "data": arr.tobytes()}


def Array(dtype: str, *shape: int | None, finite: bool = False) -> Any:  # noqa: N802 (a type)
    """An annotated numpy array type for a message field (see :class:`_ArraySpec`)."""
    spec = _ArraySpec(dtype, shape, finite)
    return Annotated[
        np.ndarray,
        PlainValidator(spec.validate),
        PlainSerializer(spec.serialize, return_type=dict),
    ]


# --- the models ------------------------------------------------------------------------------------


class Header(BaseModel):
    """What every message carries: when its data was captured, its number, its frame."""

    model_config = ConfigDict(extra="forbid")

    stamp_ns: int = Field(ge=0, le=MAX_STAMP_NS)  # capture time [ns] (wall clock, or simulated)
    seq: int = Field(0, ge=0, le=MAX_STAMP_NS)  # per stream, set by the publisher
    frame_id: str = Field("", max_length=64)
    # Who published it: the publisher's session (its Zenoh id, hex) and the epoch of that
    # service's start (wall clock [ns]), both set by the executor, never by a node; a subscriber
    # checks them against the session it trusts for the stream (docs/safety.md). Empty and 0
    # for a message that never crossed a process.
    sender: str = Field("", max_length=64)
    epoch: int = Field(0, ge=0, le=MAX_STAMP_NS)


class Message(BaseModel):
    """Base of every stream's model."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)
    stream_doc: ClassVar[str] = ""
    # The largest payload a subscriber takes [bytes], checked before it is copied or decoded.
    max_bytes: ClassVar[int] = 16_384

    header: Header


class TactileFrame(Message):
    """One tactile image at its capture stamp: RGB, and the gel's depth map [m] where the sensor
    gives one (a simulated sensor does; a real Mini's depth comes from the RGB)."""

    # Without a declared size (a segmenter knows its sensor's): a 1280 x 960 frame with depth.
    max_bytes: ClassVar[int] = 1280 * 960 * (3 + 4) + 4096

    rgb: Array("uint8", None, None, 3)
    depth_m: Array("float32", None, None) | None = None
    source: str = Field("", max_length=256)  # where the frame came from (a file name, "sim")

    @model_validator(mode="after")
    def _check(self) -> TactileFrame:
        h, w = self.rgb.shape[:2]
        if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE):
            raise ValueError(f"image size {w} x {h} is out of range")
        if self.depth_m is not None:
            if self.depth_m.shape != (h, w):
                raise ValueError(f"depth map {self.depth_m.shape} does not match the image {(h, w)}")
            finite = self.depth_m[np.isfinite(self.depth_m)]
            if finite.size and float(finite.min()) <= 0.0:
                raise ValueError("depths must be positive")
        return self


def _symmetric(name: str, m: np.ndarray) -> None:
    if not _all_finite(m):
        raise ValueError(f"{name} must be finite")
    atol = 1e-12 * max(1.0, _max_abs(m))
    rows = m.tolist()  # a covariance's few numbers: Python is faster than numpy's reductions here
    n = len(rows)
    # np.allclose(m, m.T, rtol=1e-6, atol), element by element
    if any(abs(rows[i][j] - rows[j][i]) > atol + 1e-6 * abs(rows[j][i]) for i in range(n) for j in range(n)):
        raise ValueError(f"{name} must be symmetric")
    if any(rows[i][i] < 0 for i in range(n)):
        raise ValueError(f"{name} must have a non-negative diagonal")


class ContourMeasurement(Message):
    """The segmenter's output for one frame: the tactile points s1, s2 = (u [px], v [px], Z [m])
    on the image columns, the contour features xi = E(s1, s2) = (r [m], beta, alpha [rad],
    delta [m]), and the covariance of (s1, s2). The stamp is the frame's capture time. Without a
    contour, ``contact`` is False and the arrays are NaN."""

    contact: bool
    s1: Array("float64", 3)
    s2: Array("float64", 3)
    xi: Array("float64", 4)
    covariance: Array("float64", 6, 6)
    processing_time_s: float = Field(0.0, ge=0.0, le=60.0)
    method: str = Field("", max_length=32)
    # A corner of the contour in the image (docs/design.md, "Curves and corners"): (u [px], v [px],
    # Z [m] of the vertex, turn [rad] from the incoming to the outgoing edge, heading [rad] of the
    # outgoing edge away from the vertex; angles from +u toward +v). None: no corner seen (and in
    # every recording made before corners were measured).
    corner: Array("float64", 5, finite=True) | None = None
    # Whether one of s1, s2 lies on the other's edge extended past the corner (its column crosses
    # no contour there).
    extrapolated: bool = False

    @model_validator(mode="after")
    def _check(self) -> ContourMeasurement:
        if self.contact:
            for name in ("s1", "s2", "xi"):
                if not _all_finite(getattr(self, name)):
                    raise ValueError(f"{name} must be finite when in contact")
            if self.s1[2] <= 0 or self.s2[2] <= 0 or self.xi[3] <= 0:
                raise ValueError("depths Z and delta must be positive")
            if max(_max_abs(self.s1[:2]), _max_abs(self.s2[:2])) > 1e4:
                raise ValueError("pixel coordinates out of range")
            _symmetric("covariance", self.covariance)
        _check_corner(self.corner)
        return self


def _check_corner(corner: np.ndarray | None) -> None:
    if corner is None:
        return
    if not (corner[2] > 0.0 and max(abs(corner[0]), abs(corner[1])) <= 1e4):
        raise ValueError("corner: its depth must be positive and its pixel in range")
    if max(abs(corner[3]), abs(corner[4])) > math.pi + 1e-9:
        raise ValueError("corner: its turn and heading must lie in [-pi, pi]")


class FeatureEstimate(Message):
    """The EKF's state x = (s1, s2, xi) and covariance P at the stamp, with what the safety monitor
    needs of the measurements behind it. Before the first contact, ``initialized`` is False and
    x, P are NaN. Non-finite numbers in an initialized estimate are allowed on the wire: they are
    the controller's to catch (a numerical failure must stop the arm, not vanish as a bad
    message)."""

    initialized: bool
    x: Array("float64", 10)
    P: Array("float64", 10, 10)
    last_measurement_stamp_ns: int | None = Field(None, ge=0, le=MAX_STAMP_NS)  # newest frame seen
    last_contact_stamp_ns: int | None = Field(None, ge=0, le=MAX_STAMP_NS)  # newest frame with a contour
    missing_frames: int = Field(0, ge=0)  # consecutive newest frames without a contour
    applied_measurement_stamp_ns: int | None = Field(None, ge=0, le=MAX_STAMP_NS)  # newest in x
    # The contour's curvature under the sensor [1/m] and its variance [1/m^2], the estimator's
    # 11th state (0 and 0 from a filter without it, as the paper's).
    curvature: float = 0.0
    curvature_var: float = 0.0
    # The newest measurement's corner (ContourMeasurement.corner) and that frame's capture stamp:
    # None when the newest frame shows none (and in recordings made before corners).
    corner: Array("float64", 5, finite=True) | None = None
    corner_stamp_ns: int | None = Field(None, ge=0, le=MAX_STAMP_NS)

    @model_validator(mode="after")
    def _check(self) -> FeatureEstimate:
        _check_corner(self.corner)
        if (self.corner is None) != (self.corner_stamp_ns is None):
            raise ValueError("a corner needs its capture stamp, and only a corner has one")
        return self


class ControlStatusName(enum.StrEnum):
    OK = "ok"
    STOPPED = "stopped"  # a safety stop (or waiting for contact): a zero twist
    SOLVER_FAILURE = "solver_failure"
    INVALID_INPUT = "invalid_input"


def _check_twist(twist: np.ndarray) -> None:
    if _max_abs(twist[:3]) > MAX_LINEAR_SPEED or _max_abs(twist[3:]) > MAX_ANGULAR_SPEED:
        raise ValueError(
            f"twist {twist.tolist()} is out of range ({MAX_LINEAR_SPEED} m/s, {MAX_ANGULAR_SPEED} rad/s)"
        )


class TwistCommand(Message):
    """The controller's twist of the sensor camera frame C, in C: (v_x, v_y, v_z [m/s],
    w_x, w_y, w_z [rad/s]). Stamped when computed; ``estimate_stamp_ns`` and
    ``measurement_stamp_ns`` trace it back to its inputs (the capture-to-twist latency)."""

    twist: Array("float64", 6, finite=True)
    status: ControlStatusName = ControlStatusName.OK
    solve_time_s: float = Field(0.0, ge=0.0, le=60.0)
    forward_speed_desired: float = Field(0.0, ge=0.0, le=MAX_LINEAR_SPEED)
    estimate_stamp_ns: int | None = Field(None, ge=0, le=MAX_STAMP_NS)
    measurement_stamp_ns: int | None = Field(None, ge=0, le=MAX_STAMP_NS)

    @model_validator(mode="after")
    def _check(self) -> TwistCommand:
        _check_twist(self.twist)
        return self


class AppliedReason(enum.StrEnum):
    COMMAND = "command"  # the command as sent
    CLAMPED = "clamped"  # the command, clamped to the bridge's bounds
    DEADMAN = "deadman"  # no command for too long: stopped
    NOT_STARTED = "not_started"  # the run has not started: held still
    STOPPED = "stopped"  # the bridge stopped the arm itself (a limit, an error)


class AppliedTwist(Message):
    """The twist the bridge actually applied (in C, as TwistCommand), and why."""

    twist: Array("float64", 6, finite=True)
    reason: AppliedReason
    command_seq: int | None = Field(None, ge=0, le=MAX_STAMP_NS)  # the command it answers

    @model_validator(mode="after")
    def _check(self) -> AppliedTwist:
        _check_twist(self.twist)
        return self


class JointState(Message):
    """The arm's joint positions q [rad] and velocities q_dot [rad/s] at the stamp."""

    q: Array("float64", None, finite=True)
    q_dot: Array("float64", None, finite=True)

    @model_validator(mode="after")
    def _check(self) -> JointState:
        if self.q.shape != self.q_dot.shape or not 1 <= self.q.size <= 16:
            raise ValueError(f"q {self.q.shape} and q_dot {self.q_dot.shape} must match (1 to 16 joints)")
        if _max_abs(self.q) > MAX_JOINT_ANGLE or _max_abs(self.q_dot) > MAX_JOINT_SPEED:
            raise ValueError("joint positions or velocities out of range")
        return self


class SafetyStatus(Message):
    """The controller's safety state: waiting (no contact yet), running, or stopped with a reason."""

    mode: SafetyMode
    reason: StopReason | None = None
    since_ns: int = Field(ge=0, le=MAX_STAMP_NS)  # when this mode began
    detail: str = Field("", max_length=256)

    @model_validator(mode="after")
    def _check(self) -> SafetyStatus:
        if (self.mode is SafetyMode.STOPPED) != (self.reason is not None):
            raise ValueError("a stop needs a reason, and only a stop has one")
        return self


class ServiceState(enum.StrEnum):
    STARTING = "starting"
    READY = "ready"
    DEGRADED = "degraded"  # running, but something is wrong (see errors)


class Health(Message):
    """A service's health, as its health queryable answers it."""

    service: str = Field(max_length=64)
    pid: int = Field(ge=0)
    state: ServiceState
    uptime_s: float = Field(ge=0.0)
    received: dict[str, int] = Field(default_factory=dict)  # per input port
    rejected: dict[str, int] = Field(default_factory=dict)  # per input port: malformed or invalid
    published: dict[str, int] = Field(default_factory=dict)  # per output stream
    rates_hz: dict[str, float] = Field(default_factory=dict)  # measured, per output stream
    errors: list[str] = Field(default_factory=list)  # the latest few
    details: dict[str, float | int | str | bool | None] = Field(default_factory=dict)


class RefereeStatus(Message):
    """Simulation only: the ground truth of the run as the referee sees it, and its progress."""

    t_s: float  # time since the run started [s]
    contact: bool
    xi_true: Array("float64", 4)  # NaN without contact
    contact_point: Array("float64", 3)  # the gel centre in the base frame [m]
    path_error_m: float
    progress_m: float
    length_m: float = Field(ge=0.0)
    done: bool = False
    end_reason: str | None = Field(None, max_length=64)


class TrialReport(Message):
    """Simulation only: the referee's metrics of the finished run (the fields of summary.json)."""

    max_bytes: ClassVar[int] = 65_536

    end_reason: str = Field(max_length=64)
    metrics: dict[str, Any]


class LogLevel(enum.StrEnum):
    DEBUG = "debug"
    INFO = "info"
    WARNING = "warning"
    ERROR = "error"


MAX_LOG_TEXT = 8192  # [characters] a traceback fits; a runaway line is cut, not dropped


class LogLine(Message):
    """A line a service logged (``shared.bus.log``): it goes to the service's stderr and, from the
    Zenoh executor, on ``vbt/<robot>/<service>/log`` too, so that the recording has it. Stamped
    when logged."""

    max_bytes: ClassVar[int] = 4 * MAX_LOG_TEXT + 1024  # UTF-8: up to 4 bytes a character

    level: LogLevel = LogLevel.INFO
    text: str = Field(max_length=MAX_LOG_TEXT)
    service: str = Field(max_length=64)


# --- the wire --------------------------------------------------------------------------------------

_local = threading.local()


def _packer() -> msgpack.Packer:
    packer = getattr(_local, "packer", None)
    if packer is None:  # one per thread: reusing its buffer is several times faster
        packer = _local.packer = msgpack.Packer(use_bin_type=True)
    return packer


def encode(message: Message) -> bytes:
    """The message as msgpack bytes."""
    return _packer().pack(message.model_dump(mode="python"))


M = TypeVar("M", bound=Message)


def decode(model: type[M], payload: bytes | bytearray | memoryview) -> M:
    """A validated message of ``model`` from msgpack bytes; MessageError if it is not one."""
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as error:  # msgpack raises several unrelated types for bad bytes
        raise MessageError(f"not msgpack: {type(error).__name__}: {error}") from None
    if not isinstance(data, dict):
        raise MessageError(f"expected a map, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as error:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'message'}: {e['msg']}" for e in error.errors()[:3]
        )
        raise MessageError(f"not a valid {model.__name__}: {problems}") from None
    except (ValueError, TypeError) as error:
        raise MessageError(f"not a valid {model.__name__}: {error}") from None


def nan_array(*shape: int) -> np.ndarray:
    return np.full(shape, np.nan)


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (
        TactileFrame,
        ContourMeasurement,
        FeatureEstimate,
        TwistCommand,
        AppliedTwist,
        JointState,
        SafetyStatus,
        Health,
        RefereeStatus,
        TrialReport,
        LogLine,
    )
}
