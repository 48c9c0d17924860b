"""The pipeline's messages: every model round-trips the wire, and bad payloads are refused."""

import msgpack
import numpy as np
import pytest
from pydantic import ValidationError

from shared.messages import (
    MESSAGE_TYPES,
    AppliedReason,
    AppliedTwist,
    ContourMeasurement,
    FeatureEstimate,
    Header,
    Health,
    JointState,
    LogLevel,
    LogLine,
    Message,
    MessageError,
    RefereeStatus,
    SafetyStatus,
    ServiceState,
    TactileFrame,
    TrialReport,
    TwistCommand,
    decode,
    encode,
)
from shared.safety import SafetyMode, StopReason


def h(stamp: int = 1_700_000_000_000_000_000, seq: int = 3) -> Header:
    return Header(stamp_ns=stamp, seq=seq, frame_id="sensor")


def examples() -> list[Message]:
    rng = np.random.default_rng(0)
    s1, s2 = np.array([80.0, 121.0, 0.0199]), np.array([240.0, 118.5, 0.0201])
    return [
        TactileFrame(
            header=h(),
            rgb=rng.integers(0, 256, (240, 320, 3), dtype=np.uint8),
            depth_m=np.full((240, 320), 0.022, np.float32),
            source="sim",
        ),
        TactileFrame(header=h(), rgb=np.zeros((240, 320, 3), np.uint8)),
        ContourMeasurement(
            header=h(),
            contact=True,
            s1=s1,
            s2=s2,
            xi=np.array([1e-4, 0.01, 0.001, 0.02]),
            covariance=np.diag(np.arange(1.0, 7.0)),
            processing_time_s=0.011,
            method="nnalf",
        ),
        ContourMeasurement(
            header=h(),
            contact=False,
            s1=np.full(3, np.nan),
            s2=np.full(3, np.nan),
            xi=np.full(4, np.nan),
            covariance=np.full((6, 6), np.nan),
        ),
        FeatureEstimate(
            header=h(),
            initialized=True,
            x=np.arange(10.0),
            P=np.eye(10),
            last_measurement_stamp_ns=5,
            last_contact_stamp_ns=4,
            missing_frames=1,
            applied_measurement_stamp_ns=4,
        ),
        TwistCommand(header=h(), twist=np.array([0.01, 0.0, 0.001, 0.0, 0.02, -0.3]), solve_time_s=0.002),
        AppliedTwist(header=h(), twist=np.zeros(6), reason=AppliedReason.DEADMAN, command_seq=7),
        JointState(header=h(), q=np.linspace(-1, 1, 7), q_dot=np.zeros(7)),
        SafetyStatus(header=h(), mode=SafetyMode.STOPPED, reason=StopReason.NO_CONTACT, since_ns=9),
        Health(
            header=h(),
            service="controller",
            pid=123,
            state=ServiceState.READY,
            uptime_s=1.5,
            received={"estimate": 5},
            rates_hz={"twist": 50.0},
            details={"safety": "running", "steps": 3, "ok": True, "none": None},
        ),
        RefereeStatus(
            header=h(),
            t_s=1.0,
            contact=True,
            xi_true=np.zeros(4),
            contact_point=np.array([0.4, 0.0, 0.05]),
            path_error_m=1e-4,
            progress_m=0.01,
            length_m=0.17,
        ),
        TrialReport(header=h(), end_reason="completed", metrics={"rmse": {"r": 1e-4}, "completed": True}),
        LogLine(header=h(), level=LogLevel.WARNING, text="input 'frame' rejected", service="segmenter"),
    ]


def test_every_model_has_an_example() -> None:
    assert {type(m).__name__ for m in examples()} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("message", examples(), ids=lambda m: type(m).__name__)
def test_round_trip_is_exact(message: Message) -> None:
    back = decode(type(message), encode(message))
    assert encode(back) == encode(message)
    for name, value in message:
        if isinstance(value, np.ndarray):
            got = getattr(back, name)
            assert got.dtype == value.dtype and got.shape == value.shape
            np.testing.assert_array_equal(got, value)
            assert not got.flags.writeable  # decoded arrays are views of the payload


def test_arrays_built_in_python_are_frozen_copies() -> None:
    q = np.zeros(7)
    m = JointState(header=h(), q=q, q_dot=q)
    q[0] = 1.0
    assert m.q[0] == 0.0 and not m.q.flags.writeable


def _raw(message: Message) -> dict:
    return msgpack.unpackb(encode(message), raw=False)


def _repack(data: dict) -> bytes:
    return msgpack.packb(data, use_bin_type=True)


def test_wrong_dtype_shape_or_size_is_refused() -> None:
    twist = TwistCommand(header=h(), twist=np.zeros(6))
    data = _raw(twist)
    data["twist"]["dtype"] = "<f4"
    with pytest.raises(MessageError, match="dtype"):
        decode(TwistCommand, _repack(data))
    data = _raw(twist)
    data["twist"]["shape"] = [3, 2]
    with pytest.raises(MessageError, match="shape"):
        decode(TwistCommand, _repack(data))
    data = _raw(twist)
    data["twist"]["data"] = data["twist"]["data"][:-8]
    with pytest.raises(MessageError, match="bytes"):
        decode(TwistCommand, _repack(data))
    data = _raw(twist)
    data["extra"] = 1
    with pytest.raises(MessageError):
        decode(TwistCommand, _repack(data))


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1",
        b"\x93\x01\x02\x03",
        msgpack.packb({"header": 1}),
        encode(JointState(header=h(), q=[0.0], q_dot=[0.0])),
    ],
)
def test_garbage_and_other_messages_are_refused(payload: bytes) -> None:
    with pytest.raises(MessageError):
        decode(TwistCommand, payload)


def test_out_of_range_values_are_refused() -> None:
    def twist(values: list[float]) -> bytes:
        data = _raw(TwistCommand(header=h(), twist=np.zeros(6)))
        data["twist"]["data"] = np.array(values, dtype="<f8").tobytes()
        return _repack(data)

    with pytest.raises(MessageError, match="finite"):
        decode(TwistCommand, twist([np.nan, 0, 0, 0, 0, 0]))
    with pytest.raises(MessageError, match="out of range"):
        decode(TwistCommand, twist([5.0, 0, 0, 0, 0, 0]))
    with pytest.raises(ValidationError):
        JointState(header=h(), q=np.zeros(7), q_dot=np.full(7, 50.0))
    with pytest.raises(ValidationError):
        JointState(header=h(), q=np.zeros(7), q_dot=np.zeros(6))
    with pytest.raises(ValidationError, match="finite when in contact"):
        ContourMeasurement(
            header=h(),
            contact=True,
            s1=np.full(3, np.nan),
            s2=np.ones(3),
            xi=np.ones(4),
            covariance=np.eye(6),
        )
    with pytest.raises(ValidationError, match="symmetric"):
        ContourMeasurement(
            header=h(),
            contact=True,
            s1=np.ones(3),
            s2=np.ones(3),
            xi=np.ones(4),
            covariance=np.triu(np.ones((6, 6))),
        )
    with pytest.raises(ValidationError, match="positive"):
        TactileFrame(header=h(), rgb=np.zeros((4, 4, 3), np.uint8), depth_m=np.full((4, 4), -1.0, np.float32))
    with pytest.raises(ValidationError):
        TactileFrame(header=h(), rgb=np.zeros((4, 4, 3), np.float32))  # images are uint8
    with pytest.raises(ValidationError):
        Header(stamp_ns=-1)
    with pytest.raises(ValidationError, match="reason"):
        SafetyStatus(header=h(), mode=SafetyMode.STOPPED, since_ns=0)


def test_a_nan_estimate_travels_for_the_controller_to_catch() -> None:
    x = np.full(10, np.nan)
    m = FeatureEstimate(header=h(), initialized=True, x=x, P=np.eye(10))
    assert np.isnan(decode(FeatureEstimate, encode(m)).x).all()
