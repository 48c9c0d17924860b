"""The logger's lean MCAP writer against mcap's Writer on the same messages, in the same run.

Writes, with each writer into memory, a logger's traffic shape: small messages (200 to 400 bytes)
with a frame-sized one (540 kB) every 300, each frame ending its chunk, chunks LZ4-compressed the
same way (``lz4.frame.compress``). The best of ``--repeats`` runs, per message. Ends with one line
of JSON: ``{"lean_us_per_message": .., "mcap_us_per_message": .., "speedup": ..}``.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import lz4.frame
from mcap.writer import CompressionType, Writer

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shared.mcap_writer import LeanMcapWriter

SMALL = [os.urandom(n) for n in (200, 400, 300)]
FRAME = os.urandom(540_000)


def per_message_us(writer: Any, messages: int, repeats: int) -> float:
    writer.start(library="bench")
    schema = writer.register_schema("a", "jsonschema", b"{}")
    channel = writer.register_channel(topic="t", message_encoding="msgpack", schema_id=schema)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for k in range(messages):
            writer.add_message(channel, log_time=k, data=SMALL[k % 3], publish_time=k, sequence=k)
            if k % 300 == 299:
                writer.add_message(channel, log_time=k, data=FRAME, publish_time=k, sequence=k)
                writer.flush()
        best = min(best, time.perf_counter() - start)
    return best / messages * 1e6


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=3000)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args(argv)
    if args.messages < 300 or args.repeats < 1:
        parser.error("--messages at least 300, --repeats at least 1")
    lean = per_message_us(LeanMcapWriter(io.BytesIO(), lz4.frame.compress), args.messages, args.repeats)
    theirs = per_message_us(
        Writer(io.BytesIO(), chunk_size=2**62, compression=CompressionType.LZ4), args.messages, args.repeats
    )
    print(
        json.dumps(
            {
                "lean_us_per_message": round(lean, 2),
                "mcap_us_per_message": round(theirs, 2),
                "speedup": round(theirs / lean, 2),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
