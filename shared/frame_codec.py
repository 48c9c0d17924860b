"""Tactile frames stored compressed without loss, and given back byte for byte.

A TactileFrame as it travels is msgpack (``shared.messages``): about 230 KB of RGB and 307 KB of
float32 depth per 320 x 240 frame, some 8 MB/s at 15 Hz. The camera noise defeats a general
compressor (LZ4 and zlib keep 80-100 % of the RGB); PNG's row filters with Huffman coding keep
about half, at a few milliseconds a frame. ``pack`` finds the frame's arrays in the msgpack bytes
and replaces each by its compressed form: uint8 images (H x W x 3 or H x W) as PNG, any other
2-D map of 32-bit values (the depth) as its 2-D second difference, modulo 2**32 (a smooth
surface leaves small residuals), any other array as its bytes; both regrouped by significance
(the high bytes of neighbouring values are alike and compress; interleaved with the low ones, they
do not) and zlib-compressed.
Everything else of the message is kept as it is. ``unpack`` puts the decoded bytes back at their
offsets: the result is the original payload, bit for bit, so a replay publishes what was sent.

The packed form (``FRAME_ENCODING``, an MCAP channel's message encoding): ``MAGIC``, the number of
parts, per part (codec, offset in the original, original length, packed length, item size), the
parts' packed bytes, then the original with the parts cut out. A payload that is not a frame
with arrays (any bytes at all) packs as zero parts: the same bytes behind a header.
"""

from __future__ import annotations

import struct
import zlib

import cv2
import msgpack
import numpy as np

FRAME_ENCODING = "msgpack+vbt-frame"
MAGIC = b"VBF1"
PNG, SHUFFLED_ZLIB, PLANAR_ZLIB = 1, 2, 3
_HEADER = struct.Struct("<4sB")
_PART = struct.Struct("<BIIIB")  # codec, offset, raw length, packed length, item size
_MIN_PART_BYTES = 1024  # smaller arrays stay in the rest as they are
_PNG_PARAMS = [
    cv2.IMWRITE_PNG_COMPRESSION,
    1,
    cv2.IMWRITE_PNG_STRATEGY,
    cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
]


class FrameCodecError(ValueError):
    """Packed bytes that cannot be unpacked (not this format, or damaged)."""


def _arrays(payload: bytes) -> list[dict]:
    """The ``{"dtype", "shape", "data"}`` maps at the message's top level; none for other bytes."""
    try:
        message = msgpack.unpackb(payload, raw=False)
    except Exception:  # any bytes at all may arrive: they are stored as they are
        return []
    if not isinstance(message, dict):
        return []
    return [
        v
        for v in message.values()
        if isinstance(v, dict)
        and isinstance(v.get("data"), bytes)
        and isinstance(v.get("dtype"), str)
        and isinstance(v.get("shape"), list)
        and len(v["data"]) >= _MIN_PART_BYTES
    ]


def _encode(array: dict) -> tuple[int, bytes, int] | None:
    """(codec, packed bytes, item size) of one array, or None to keep it as it is."""
    data: bytes = array["data"]
    try:
        dtype = np.dtype(array["dtype"])
        shape = tuple(int(n) for n in array["shape"])
    except (TypeError, ValueError):
        return None
    if int(np.prod(shape)) * dtype.itemsize != len(data):
        return None
    if dtype == np.uint8 and (len(shape) == 2 or (len(shape) == 3 and shape[2] in (1, 3, 4))):
        image = np.frombuffer(data, np.uint8).reshape(shape)
        ok, png = cv2.imencode(".png", image, _PNG_PARAMS)
        return (PNG, png.tobytes(), 1) if ok else None
    size = dtype.itemsize
    if size == 4 and len(shape) == 2 and min(shape) >= 1:
        # A 2-D map of 32-bit values (the depth): each value's bits less the plane through its
        # three neighbours (the 2-D second difference, modulo 2**32: exactly invertible by two
        # cumulative sums); a smooth surface leaves small residuals, whose high bytes are zero.
        x = np.frombuffer(data, np.uint32).reshape(shape)
        r = x.copy()
        r[:, 1:] -= x[:, :-1]
        r[1:, :] -= r[:-1, :].copy()
        planes = r.view(np.uint8).reshape(-1, 4).T.tobytes()
        header = struct.pack("<II", *shape)
        return PLANAR_ZLIB, header + zlib.compress(planes, 1), size
    planes = np.frombuffer(data, np.uint8).reshape(-1, size).T.tobytes()
    return SHUFFLED_ZLIB, zlib.compress(planes, 1), size


def _decode(codec: int, packed: bytes, length: int, size: int) -> bytes:
    if codec == PNG:
        image = cv2.imdecode(np.frombuffer(packed, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise FrameCodecError("a PNG part does not decode")
        raw = image.tobytes()
    elif codec == PLANAR_ZLIB:
        if len(packed) < 8:
            raise FrameCodecError("a planar part is cut short")
        rows, cols = struct.unpack_from("<II", packed)
        try:
            planes = zlib.decompress(packed[8:])
        except zlib.error as error:
            raise FrameCodecError(f"a planar part does not decompress: {error}") from None
        if rows * cols * 4 != len(planes) or size != 4:
            raise FrameCodecError("a planar part's shape does not match its bytes")
        r = np.frombuffer(planes, np.uint8).reshape(4, -1).T.copy().view(np.uint32).reshape(rows, cols)
        raw = np.cumsum(np.cumsum(r, axis=1, dtype=np.uint32), axis=0, dtype=np.uint32).tobytes()
    elif codec == SHUFFLED_ZLIB:
        try:
            planes = zlib.decompress(packed)
        except zlib.error as error:
            raise FrameCodecError(f"a zlib part does not decompress: {error}") from None
        if size < 1 or len(planes) % size:
            raise FrameCodecError("a zlib part's length is not a multiple of its item size")
        raw = np.frombuffer(planes, np.uint8).reshape(size, -1).T.tobytes()
    else:
        raise FrameCodecError(f"unknown part codec {codec}")
    if len(raw) != length:
        raise FrameCodecError(f"a part decodes to {len(raw)} bytes, not {length}")
    return raw


def pack(payload: bytes) -> bytes:
    """``payload`` (a TactileFrame's msgpack bytes, or anything) in the packed form."""
    parts: list[tuple[int, int, int, bytes, int]] = []  # offset, length, codec, packed, size
    start = 0
    for array in _arrays(payload):
        data = array["data"]
        encoded = _encode(array)
        if encoded is None:
            continue
        # The bytes are in the payload (msgpack stores bin data as it is); where, is found from the
        # last part on (the maps come in order). Any place holding the same bytes restores the same.
        offset = payload.find(data, start)
        if offset < 0:
            continue
        codec, packed, size = encoded
        parts.append((offset, len(data), codec, packed, size))
        start = offset + len(data)
    out = [_HEADER.pack(MAGIC, len(parts))]
    out += [
        _PART.pack(codec, offset, length, len(packed), size) for offset, length, codec, packed, size in parts
    ]
    out += [packed for *_, packed, _size in parts]
    cursor = 0
    for offset, length, *_ in parts:
        out.append(payload[cursor:offset])
        cursor = offset + length
    out.append(payload[cursor:])
    return b"".join(out)


def unpack(packed: bytes) -> bytes:
    """The original payload of ``pack``'s bytes; FrameCodecError for bytes that are not."""
    view = memoryview(packed)
    if len(view) < _HEADER.size:
        raise FrameCodecError("too short for a packed frame")
    magic, n = _HEADER.unpack_from(view)
    if magic != MAGIC:
        raise FrameCodecError("not a packed frame (no magic)")
    pos = _HEADER.size
    if len(view) < pos + n * _PART.size:
        raise FrameCodecError("cut short in its part table")
    table = [_PART.unpack_from(view, pos + i * _PART.size) for i in range(n)]
    pos += n * _PART.size
    pieces = []
    for codec, _offset, length, packed_length, size in table:
        if len(view) < pos + packed_length:
            raise FrameCodecError("cut short in its parts")
        pieces.append(_decode(codec, bytes(view[pos : pos + packed_length]), length, size))
        pos += packed_length
    rest = view[pos:]
    out = []
    cursor = 0  # in the original
    taken = 0  # of the rest
    for (_codec, offset, length, _packed, _size), raw in zip(table, pieces, strict=True):
        if offset < cursor or offset - cursor > len(rest) - taken:
            raise FrameCodecError("its parts' offsets are out of order or beyond the payload")
        out.append(bytes(rest[taken : taken + offset - cursor]))
        taken += offset - cursor
        out.append(raw)
        cursor = offset + length
    out.append(bytes(rest[taken:]))
    return b"".join(out)
