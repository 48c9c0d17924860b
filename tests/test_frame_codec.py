"""Frames packed for a recording come back byte for byte, and much smaller (shared/frame_codec.py)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from shared.frame_codec import FrameCodecError, pack, unpack
from shared.messages import Header, TactileFrame, encode
from shared.perception.render import TactileRenderer
from shared.tactile_model import TactileModel


def rendered_frame(seed: int, contact: bool = True) -> bytes:
    """A simulated frame's msgpack bytes, camera noise and (with ``contact``) a ridge pressed in."""
    model = TactileModel()
    k = model.intrinsics
    renderer = TactileRenderer(k, rng=np.random.default_rng(seed), model=model)
    xx = np.mgrid[0 : k.height, 0 : k.width][1]
    depth = np.full((k.height, k.width), np.inf, np.float32)
    if contact:
        depth = (k.z_rest - 0.0006 + np.abs(xx - k.width / 2) * 2e-5).astype(np.float32)
    frame = renderer.render(depth)
    return encode(
        TactileFrame(header=Header(stamp_ns=123, seq=seed), rgb=frame.rgb, depth_m=frame.depth, source="sim")
    )


@pytest.mark.parametrize("seed,contact", [(0, True), (1, False)])
def test_a_rendered_frame_comes_back_byte_for_byte_and_smaller(seed: int, contact: bool) -> None:
    payload = rendered_frame(seed, contact)
    packed = pack(payload)
    assert unpack(packed) == payload
    assert len(packed) < 0.35 * len(payload), f"{len(packed)} of {len(payload)} bytes"


def special_floats(n: int) -> bytes:
    values = np.random.default_rng(5).normal(0.02, 1e-4, n).astype(np.float32)
    values[::7], values[::11], values[::13] = np.inf, np.nan, -0.0
    return values.tobytes()


def test_any_bytes_come_back_as_they_were() -> None:
    rng = np.random.default_rng(3)
    odd = [
        b"",
        b"not msgpack at all",
        msgpack.packb([1, 2, 3]),
        msgpack.packb(
            {"rgb": {"dtype": "|u1", "shape": [10, 10, 3], "data": b"x" * 300}}
        ),  # too small a part
        msgpack.packb({"rgb": {"dtype": "|u1", "shape": [40, 40, 3], "data": rng.bytes(4800)}}),
        msgpack.packb({"rgb": {"dtype": "|u1", "shape": [41, 40, 3], "data": rng.bytes(4800)}}),  # shape lies
        msgpack.packb({"a": {"dtype": "<f8", "shape": [300], "data": rng.bytes(2400)}, "b": 1}),
        msgpack.packb({"x": {"dtype": "bogus", "shape": [2048], "data": rng.bytes(2048)}}),
        msgpack.packb({"d": {"dtype": "<f4", "shape": [20, 30], "data": special_floats(600)}}),
        msgpack.packb({"d": {"dtype": "<i4", "shape": [1, 600], "data": rng.bytes(2400)}}),
    ]
    for payload in odd:
        assert unpack(pack(payload)) == payload


def test_two_identical_arrays_both_restore() -> None:
    image = np.random.default_rng(4).integers(0, 255, (60, 80, 3), dtype=np.uint8).tobytes()
    payload = msgpack.packb(
        {
            "a": {"dtype": "|u1", "shape": [60, 80, 3], "data": image},
            "b": {"dtype": "|u1", "shape": [60, 80, 3], "data": image},
        }
    )
    assert unpack(pack(payload)) == payload


def test_damaged_bytes_are_a_clear_error() -> None:
    packed = pack(rendered_frame(2))
    with pytest.raises(FrameCodecError, match="magic"):
        unpack(b"XXXX" + packed[4:])
    with pytest.raises(FrameCodecError):
        unpack(packed[:40])
    with pytest.raises(FrameCodecError):
        unpack(packed[:5])
    flipped = bytearray(packed)
    flipped[60:70] = bytes(10)  # inside the first part (the PNG)
    with pytest.raises(FrameCodecError):
        unpack(bytes(flipped))
