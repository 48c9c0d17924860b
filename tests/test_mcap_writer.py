"""The logger's lean MCAP writer writes what mcap's Writer writes, byte for byte."""

from __future__ import annotations

import io
from collections.abc import Callable
from typing import Any

import lz4.frame
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from shared.mcap_writer import LeanMcapWriter

NEVER = 2**62


def script(writer: Any, rng: np.random.Generator) -> None:
    """The calls a logger makes: metadata, schemas and channels as streams appear, messages with
    log times a little out of order, chunks ended by the caller, a channel that stays empty."""
    writer.start(profile="", library="test")
    writer.add_metadata("graph", {"value": "{}"})
    writer.add_metadata("version", {"value": "1"})
    s1 = writer.register_schema("A", "jsonschema", b'{"type": "object"}')
    a = writer.register_channel(topic="vbt/sim/a", message_encoding="msgpack", schema_id=s1)
    writer.flush()  # nothing but records: no chunk yet
    t = 1_000_000_000
    for k in range(400):
        if k == 50:
            s2 = writer.register_schema("B", "jsonschema", b"{}")
            b = writer.register_channel(topic="/b", message_encoding="json", schema_id=s2)
            writer.register_channel(topic="/never", message_encoding="json", schema_id=s2)
        t += int(rng.integers(-2_000_000, 20_000_000))
        size = int(rng.choice([12, 300, 70_000]))
        channel = a if k < 50 or k % 3 else b
        writer.add_message(channel, log_time=t, data=rng.bytes(size), publish_time=t - 5, sequence=k % 7)
        if k % 97 == 96:
            writer.flush()
    writer.add_metadata("late", {"value": "x"})
    writer.finish()


@pytest.mark.parametrize(
    ("compression", "compress"),
    [(CompressionType.NONE, None), (CompressionType.LZ4, lz4.frame.compress)],
)
def test_the_same_bytes_as_mcaps_writer(compression: CompressionType, compress: Callable | None) -> None:
    ours, theirs = io.BytesIO(), io.BytesIO()
    script(LeanMcapWriter(ours, compress), np.random.default_rng(3))
    script(Writer(theirs, chunk_size=NEVER, compression=compression), np.random.default_rng(3))
    assert ours.getvalue() == theirs.getvalue()
    ours.seek(0)
    reader = make_reader(ours)
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 400
    assert summary.statistics.chunk_count == 5
    assert sum(1 for _ in reader.iter_messages()) == 400


def test_a_message_on_an_unknown_channel_is_refused() -> None:
    writer = LeanMcapWriter(io.BytesIO())
    writer.start()
    with pytest.raises(ValueError, match="channel 1 is not registered"):
        writer.add_message(1, log_time=1, data=b"x", publish_time=1, sequence=0)
    assert writer.chunk_bytes == 0
