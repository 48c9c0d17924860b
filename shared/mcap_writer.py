"""A lean MCAP writer for the logger: the file that ``mcap``'s ``Writer`` writes, at about 0.6 of
its cost per message (``benchmarks/mcap_writer_speed.py``: 3.5 against 5.6 us).

``mcap.writer.Writer`` builds each message record field by field in a ``BytesIO`` (a dataclass,
a dozen calls and struct packs, a seek back for the length) and copies every chunk three times
on its way to the file; at a logger's ~600 records a second that was a quarter of its Python work
(profiled in one process). Here
a message is one ``struct.pack`` and one append to the open chunk's ``bytearray``, a chunk goes to
the stream as its header and its (compressed) records, and each message index is one pack. The
layout is ``Writer``'s exactly (what it writes with ``chunk_size`` never reached, ``flush()``
ending a chunk, every index, statistics and summary offsets, chunk CRCs, no data-section CRC):
``tests/test_mcap_writer.py`` compares the two byte for byte. The rarer records (header, schemas,
channels, metadata, the summary) are ``mcap``'s own record classes.

Writes to a binary stream it is given; it opens no file.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from typing import BinaryIO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

__all__ = ["LeanMcapWriter"]

MAGIC = b"\x89MCAP0\r\n"
# A message record's head: opcode, record length, channel id, sequence, log time, publish time.
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = 2 + 4 + 8 + 8
# A chunk record's head up to its compression string: opcode, length, start, end, size, crc.
_CHUNK_HEAD = struct.Struct("<BQQQQI")
_INDEX_HEAD = struct.Struct("<BQHI")  # a message index: opcode, length, channel id, records' bytes


def _record_bytes(record: McapRecord) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


class LeanMcapWriter:
    """Chunked MCAP to ``stream``: ``start``, then schemas, channels, metadata and messages, with
    ``flush`` to end the open chunk (the caller decides when), and ``finish`` for the summary.

    ``compress`` makes a chunk's LZ4 frame (``lz4.frame.compress`` or the logger's adaptive one);
    None writes chunks uncompressed.
    """

    def __init__(self, stream: BinaryIO, compress: Callable[[bytearray], bytes] | None = None) -> None:
        self._stream = stream
        self._compress = compress
        self._compression = b"" if compress is None else b"lz4"
        self._chunk = bytearray()
        self._chunk_messages = 0
        self._chunk_start = 0
        self._chunk_end = 0
        self._chunk_index: dict[int, list[int]] = {}  # channel id -> log time, offset, ...
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._message_counts: dict[int, int] = {}  # in the order of each channel's first message
        self._message_count = 0
        self._first_time = 0
        self._last_time = 0
        self._metadata_count = 0
        self._chunk_count = 0

    def start(self, profile: str = "", library: str = "") -> None:
        self._stream.write(MAGIC)
        self._stream.write(_record_bytes(Header(profile=profile, library=library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._chunk += _record_bytes(schema)  # in the chunk, as Writer puts it
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata={},
        )
        self._channels.append(channel)
        self._chunk += _record_bytes(channel)
        return channel.id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record, between chunks (the open chunk is not ended: Writer's order)."""
        record = _record_bytes(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(
            MetadataIndex(offset=self._stream.tell(), length=len(record), name=name)
        )
        self._metadata_count += 1
        self._stream.write(record)

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int
    ) -> None:
        """One message into the open chunk (times [ns] and sequence in MCAP's uint64 / uint32)."""
        chunk = self._chunk
        offsets = self._chunk_index.get(channel_id)
        if offsets is None:
            if not 0 < channel_id <= len(self._channels):
                raise ValueError(f"channel {channel_id} is not registered")
            offsets = self._chunk_index[channel_id] = []
            self._message_counts.setdefault(channel_id, 0)
        offsets += (log_time, len(chunk))
        chunk += _MESSAGE_HEAD.pack(
            Opcode.MESSAGE, _MESSAGE_FIELDS + len(data), channel_id, sequence, log_time, publish_time
        )
        chunk += data
        if self._chunk_messages == 0:
            self._chunk_start = self._chunk_end = log_time
        elif log_time < self._chunk_start:
            self._chunk_start = log_time
        elif log_time > self._chunk_end:
            self._chunk_end = log_time
        self._chunk_messages += 1
        if self._message_count == 0:
            self._first_time = self._last_time = log_time
        elif log_time < self._first_time:
            self._first_time = log_time
        elif log_time > self._last_time:
            self._last_time = log_time
        self._message_count += 1
        self._message_counts[channel_id] += 1

    @property
    def chunk_bytes(self) -> int:
        """The open chunk's records, uncompressed [bytes]."""
        return len(self._chunk)

    def _end_chunk(self) -> None:
        if self._chunk_messages == 0:
            return  # schemas and channels alone wait for the next message, as in Writer
        stream = self._stream
        records = self._chunk  # not copied: a fresh one is opened below
        data = records if self._compress is None else self._compress(records)
        compression = self._compression
        length = 8 + 8 + 8 + 4 + 4 + len(compression) + 8 + len(data)
        start = stream.tell()
        stream.write(
            _CHUNK_HEAD.pack(
                Opcode.CHUNK, length, self._chunk_start, self._chunk_end, len(records), zlib.crc32(records)
            )
            + struct.pack("<I", len(compression))
            + compression
            + struct.pack("<Q", len(data))
        )
        stream.write(data)
        index_start = stream.tell()
        index_offsets: dict[int, int] = {}
        position = index_start
        parts = []
        for channel_id, entries in self._chunk_index.items():
            index_offsets[channel_id] = position
            n = len(entries)
            part = _INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + 8 * n, channel_id, 8 * n) + struct.pack(
                f"<{n}Q", *entries
            )
            parts.append(part)
            position += len(part)
        stream.write(b"".join(parts))
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=self._chunk_start,
                message_end_time=self._chunk_end,
                chunk_start_offset=start,
                chunk_length=9 + length,
                message_index_offsets=index_offsets,
                message_index_length=position - index_start,
                compression=compression.decode(),
                compressed_size=len(data),
                uncompressed_size=len(records),
            )
        )
        self._chunk_count += 1
        self._chunk = bytearray()
        self._chunk_index = {}
        self._chunk_messages = 0

    def flush(self) -> None:
        """End the open chunk (if it holds a message) and flush the stream."""
        self._end_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """The last chunk, the data end, the summary and the footer (the stream stays open)."""
        self._end_chunk()
        stream = self._stream
        stream.write(_record_bytes(DataEnd(data_section_crc=0)))
        summary_start = stream.tell()
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list[McapRecord]) -> None:
            begin = summary.count
            for record in records:
                record.write(summary)
            offsets.append(SummaryOffset(opcode, summary_start + begin, summary.count - begin))

        group(Opcode.SCHEMA, list(self._schemas))
        group(Opcode.CHANNEL, list(self._channels))
        statistics = Statistics(
            message_count=self._message_count,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=0,
            metadata_count=self._metadata_count,
            chunk_count=self._chunk_count,
            message_start_time=self._first_time,
            message_end_time=self._last_time,
            channel_message_counts=dict(self._message_counts),
        )
        group(Opcode.STATISTICS, [statistics])
        group(Opcode.CHUNK_INDEX, list(self._chunk_indexes))
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, list(self._metadata_indexes))
        summary_offset_start = summary_start + summary.count
        for offset in offsets:
            offset.write(summary)
        data = summary.end()
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start),
            zlib.crc32(data),
        )
        stream.write(data)
        stream.write(
            _record_bytes(
                Footer(
                    summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc
                )
            )
        )
        stream.write(MAGIC)
