"""Reading recordings (the logger's MCAP files), pure of Zenoh: the one place that parses MCAP.

Two ways in, by what a reader needs:

- :class:`RecordingReader`, for any file, finished or not. A file the logger finished holds its
  summary and footer; one whose logger was killed (SIGKILL, a power cut) ends wherever the last
  write stopped: no summary, no footer, perhaps a chunk torn in two. ``mcap``'s indexed reader
  refuses such a file, so this reads record by record from the start instead and keeps every
  complete chunk: a chunk whose bytes are all there and whose data decompresses (and matches its
  CRC) yields its messages; a damaged chunk in the middle (its framing intact) is skipped, and
  said so; the first record that is cut short, or whose framing cannot be trusted, ends the
  reading, and :attr:`RecordingReader.ending` says how the file ended and what was lost (the torn
  bytes, the log times a torn chunk's header names).
- :func:`read_index`, for a finished file only (`vbt replay`): its summary (channels, counts, time
  range, metadata) without reading a message, and :meth:`RecordingIndex.messages`, the messages of
  chosen topics in log-time order through the file's index (only the chunks that hold them).

Describing a file in full is ``shared/recording_info.py``; recovering one cut short,
``shared/recording_recover.py``. Bad input (a missing file, a file that is not MCAP, for the
index one not finished) raises :class:`RecordingError`. Tactile frames the logger packed
(``shared/frame_codec.py``) come out of both as they travelled.
"""

from __future__ import annotations

import io
import os
import struct
from collections.abc import Collection, Generator, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
    Statistics,
)
from mcap.stream_reader import breakup_chunk

from shared.frame_codec import FRAME_ENCODING, FrameCodecError
from shared.frame_codec import unpack as unpack_frame

MAGIC = bytes((137, 77, 67, 65, 80, 48, 13, 10))
RECORD_HEAD = 9  # opcode (1 byte) and length (8)
UNFINISHED = (
    "its writer did not finish it (a logger killed?); `vbt recover FILE -o OUT` restores what it holds"
)

# Records of the data section whose content the reader keeps; the rest (indexes, the summary's
# statistics and offsets) it can rebuild or does without.
_READERS = {
    Opcode.HEADER: Header.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.CHUNK: Chunk.read,
    Opcode.METADATA: Metadata.read,
    Opcode.ATTACHMENT: Attachment.read,
    Opcode.DATA_END: DataEnd.read,
    Opcode.STATISTICS: Statistics.read,
    Opcode.FOOTER: Footer.read,
}


class RecordingError(ValueError):
    """Not a recording that can be read: a missing file, not MCAP (the reason in the text)."""


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return f"opcode 0x{opcode:02x}"


@dataclass(frozen=True)
class RecordedMessage:
    """One message as recorded: its channel's topic and schema, its times and number, its bytes."""

    channel_id: int
    topic: str
    schema_name: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


@dataclass
class DamagedChunk:
    offset: int
    length: int
    reason: str
    start_ns: int
    end_ns: int


@dataclass
class Ending:
    """How a file ended: ``clean`` with a footer and the closing magic; otherwise ``detail``
    says where it stopped and what was lost."""

    clean: bool = False
    summary: bool = False  # a summary section was read (a finished writer's)
    data_end: bool = False  # the data section's end record was read: no data was cut off
    detail: str = ""
    size: int = 0  # the file's bytes
    complete_bytes: int = 0  # up to the end of the last complete record
    torn_record: str | None = None  # the kind of the record cut short, if one was
    torn_start_ns: int | None = None  # a torn chunk's log times, where its header survived
    torn_end_ns: int | None = None
    damaged_chunks: list[DamagedChunk] = field(default_factory=list)

    @property
    def lost_bytes(self) -> int:
        """Bytes of the file that held nothing readable: the cut-off end, the damaged chunks."""
        return self.size - self.complete_bytes + sum(d.length for d in self.damaged_chunks)

    @property
    def intact(self) -> bool:
        return self.clean and not self.damaged_chunks


class RecordingReader:
    """One pass over an MCAP file, record by record, keeping every complete chunk.

    Construction checks the file (RecordingError if it is missing or not MCAP). ``records()``
    yields the content records in file order (Header, Schema, Channel, Message, Metadata,
    Attachment; each schema and channel once, though a finished file repeats them in its
    summary); ``messages()`` only the messages, with their channel's topic and schema name. After
    either has run to its end, :attr:`ending` says how the file ended, :attr:`chunks` how many
    complete chunks were read, :attr:`orphans` how many messages named an unknown channel."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            with self.path.open("rb") as f:
                head = f.read(len(MAGIC))
        except FileNotFoundError:
            raise RecordingError(f"{self.path}: no such file") from None
        except IsADirectoryError:
            raise RecordingError(f"{self.path}: a folder, not a recording") from None
        except OSError as error:
            raise RecordingError(f"{self.path}: cannot read: {error.strerror or error}") from None
        if head != MAGIC:
            what = "an empty file" if not head else "not an MCAP file (no MCAP magic at its start)"
            raise RecordingError(f"{self.path}: {what}")
        self.header: Header | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: list[Metadata] = []
        self.statistics: Statistics | None = None  # a finished file's, from its summary
        self.chunks = 0
        self.orphans = 0
        self.ending: Ending | None = None
        self.undecodable = 0  # packed frames that did not unpack (messages())

    def messages(self, unpack_frames: bool = True) -> Iterator[RecordedMessage]:
        """Every message in file order. A packed tactile frame (``FRAME_ENCODING``) comes back as
        the bytes that travelled, unless ``unpack_frames`` is false (a reader with no use for its
        pixels saves the decoding); one that does not unpack is skipped and counted in
        ``undecodable``."""
        self.undecodable = 0
        for record in self.records():
            if isinstance(record, Message):
                channel = self.channels[record.channel_id]
                schema = self.schemas.get(channel.schema_id)
                data = record.data
                if unpack_frames and channel.message_encoding == FRAME_ENCODING:
                    try:
                        data = unpack_frame(data)
                    except FrameCodecError:
                        self.undecodable += 1
                        continue
                yield RecordedMessage(
                    channel_id=record.channel_id,
                    topic=channel.topic,
                    schema_name="" if schema is None else schema.name,
                    log_time=record.log_time,
                    publish_time=record.publish_time,
                    sequence=record.sequence,
                    data=data,
                )

    def records(self) -> Iterator[McapRecord]:
        ending = Ending()
        self.ending, self.header, self.statistics = None, None, None
        self.schemas, self.channels, self.metadata = {}, {}, []
        self.chunks = self.orphans = 0
        try:
            with self.path.open("rb") as f:
                ending.size = os.fstat(f.fileno()).st_size
                f.seek(len(MAGIC))
                yield from self._scan(f, ending)
        except OSError as error:  # the file vanished or the disk failed mid-read
            ending.detail = f"reading stopped at byte {ending.complete_bytes}: {error}"
        finally:
            self.ending = ending

    def _scan(self, f: io.BufferedReader, ending: Ending) -> Iterator[McapRecord]:
        offset = ending.complete_bytes = len(MAGIC)
        last = "the file's magic"
        while True:
            head = f.read(RECORD_HEAD)
            if not head:
                lost = "the data section is whole" if ending.data_end else "what the writer held is lost"
                ending.detail = f"cut short after {last} at byte {offset}: no footer ({lost})"
                return
            if len(head) < RECORD_HEAD:
                ending.torn_record = "record header"
                ending.detail = f"cut short in a record's header at byte {offset}"
                return
            opcode, length = struct.unpack("<BQ", head)
            kind = _opcode_name(opcode)
            present = ending.size - offset - RECORD_HEAD
            if length > present:
                self._torn(f, ending, offset, opcode, kind, length, max(present, 0))
                return
            read = _READERS.get(opcode)
            if read is None:  # an index, or a record of no use here: skipped unread
                f.seek(length, io.SEEK_CUR)
                body = b""
            else:
                body = f.read(length)
                if len(body) < length:  # the file shrank while it was read
                    self._torn(f, ending, offset, opcode, kind, length, len(body))
                    return
            try:
                record = None if read is None else read(ReadDataStream(io.BytesIO(body)))
            except Exception as error:  # a record whose fields do not parse: nothing after it is sure
                ending.detail = (
                    f"a corrupt {kind} record at byte {offset} ({type(error).__name__}): reading stopped"
                )
                return
            end = offset + RECORD_HEAD + length
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as error:  # a bad CRC or compressed data: its framing held, go on
                    ending.damaged_chunks.append(
                        DamagedChunk(
                            offset,
                            RECORD_HEAD + length,
                            f"{type(error).__name__}: {error}"[:200],
                            record.message_start_time,
                            record.message_end_time,
                        )
                    )
                    inner = None
                if inner is not None:
                    self.chunks += 1
                    for item in inner:
                        yield from self._content(item)
            elif isinstance(record, Footer):
                ending.summary = ending.summary or record.summary_start != 0
                closing = f.read(len(MAGIC))
                ending.complete_bytes = end
                if closing == MAGIC:
                    ending.complete_bytes = end + len(MAGIC)
                    ending.clean = True
                    ending.detail = "clean: " + ("a summary and footer" if ending.summary else "a footer")
                else:
                    ending.detail = f"a footer at byte {offset}, but the closing magic is missing"
                return
            elif isinstance(record, DataEnd):
                ending.data_end = True
            elif isinstance(record, Statistics):
                self.statistics = record
                ending.summary = True
            elif record is not None:
                yield from self._content(record)
            elif ending.data_end and opcode in (Opcode.CHUNK_INDEX, Opcode.SUMMARY_OFFSET):
                ending.summary = True
            offset = ending.complete_bytes = end
            last = f"a {kind} record"

    def _torn(
        self,
        f: io.BufferedReader,
        ending: Ending,
        offset: int,
        opcode: int,
        kind: str,
        length: int,
        present: int,
    ) -> None:
        ending.torn_record = kind
        lost = f"{present} of its {length} bytes there"
        if opcode == Opcode.CHUNK and present >= 16:
            # A chunk's record starts with its messages' first and last log times.
            f.seek(offset + RECORD_HEAD)
            ending.torn_start_ns, ending.torn_end_ns = struct.unpack("<QQ", f.read(16))
            lost += f", messages logged from {ending.torn_start_ns} to {ending.torn_end_ns} ns lost"
        where = f"at byte {offset}"
        if ending.data_end:
            where = "after the data section (nothing recorded was lost)"
        ending.detail = f"cut short in a {kind} record {where}: {lost}"

    def _content(self, record: McapRecord) -> Iterator[McapRecord]:
        if isinstance(record, Schema):
            if record.id not in self.schemas:  # a finished file repeats it in its summary
                self.schemas[record.id] = record
                yield record
        elif isinstance(record, Channel):
            if record.id not in self.channels:
                self.channels[record.id] = record
                yield record
        elif isinstance(record, Message):
            if record.channel_id in self.channels:
                yield record
            else:
                self.orphans += 1
        elif isinstance(record, Header):
            self.header = record
            yield record
        elif isinstance(record, Metadata):
            self.metadata.append(record)
            yield record
        elif isinstance(record, Attachment):
            yield record


# --- a finished file, through its index --------------------------------------------------------------


@dataclass(frozen=True)
class IndexedChannel:
    """One channel as a finished file's summary lists it."""

    id: int
    topic: str
    message_encoding: str
    schema_name: str
    messages: int


@dataclass(frozen=True)
class RecordingIndex:
    """A finished recording as its summary describes it (see :func:`read_index`)."""

    path: Path
    channels: tuple[IndexedChannel, ...]
    metadata: dict[str, dict[str, str]]  # by name (a name written twice: its last)
    start_ns: int  # the first and last log time (0 for a file without messages)
    end_ns: int

    @property
    def span_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    def counts(self) -> dict[str, int]:
        """Messages per topic (a topic of several channels: their sum)."""
        counts: dict[str, int] = {}
        for c in self.channels:
            counts[c.topic] = counts.get(c.topic, 0) + c.messages
        return counts

    def value(self, name: str) -> str | None:
        """A metadata item as the logger writes it (a record of its own: ``{"value": text}``)."""
        item = self.metadata.get(name)
        return None if item is None else item.get("value", "")

    def messages(self, topics: Collection[str]) -> Generator[RecordedMessage, None, None]:
        """The messages of ``topics``, lazily, in log-time order (the recorded order within one
        log time), through the index: only the chunks that hold them are read. A packed tactile
        frame comes back as the bytes that travelled; one that does not unpack, or a file that
        cannot be read on, raises RecordingError."""
        wanted = sorted(set(topics) & {c.topic for c in self.channels})
        if not wanted:
            return
        try:
            with self.path.open("rb") as f:
                for schema, channel, message in make_reader(f).iter_messages(
                    topics=wanted, log_time_order=True
                ):
                    data = bytes(message.data)
                    if channel.message_encoding == FRAME_ENCODING:
                        try:
                            data = unpack_frame(data)
                        except FrameCodecError as error:
                            raise RecordingError(
                                f"{self.path}: a packed frame at {message.log_time} ns: {error}"
                            ) from None
                    yield RecordedMessage(
                        channel_id=channel.id,
                        topic=channel.topic,
                        schema_name="" if schema is None else schema.name,
                        log_time=message.log_time,
                        publish_time=message.publish_time,
                        sequence=message.sequence,
                        data=data,
                    )
        except (McapError, OSError, EOFError, ValueError) as error:
            if isinstance(error, RecordingError):
                raise
            raise RecordingError(
                f"{self.path}: cannot read its messages ({type(error).__name__}: {error})"
            ) from None


def read_index(path: str | Path) -> RecordingIndex:
    """A finished recording's summary: its channels with their message counts, the time range
    of its messages and its metadata, read without a message. RecordingError for a file that is
    missing, not an MCAP, or not finished (no footer, no summary: :class:`RecordingReader`
    reads such a file, and `vbt recover` restores it)."""
    p = Path(path).expanduser()
    if not p.exists():
        raise RecordingError(f"{p}: no such file")
    if not p.is_file():
        raise RecordingError(f"{p}: not a file")
    try:
        with p.open("rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(len(MAGIC))
            f.seek(max(0, size - len(MAGIC)))
            tail = f.read(len(MAGIC))
            if head != MAGIC:
                raise RecordingError(f"{p}: not an MCAP file (it does not start with MCAP's magic bytes)")
            if tail != MAGIC or size < 2 * len(MAGIC):
                raise RecordingError(f"{p}: the MCAP file ends before its footer: {UNFINISHED}")
            f.seek(0)
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise RecordingError(f"{p}: the MCAP file has no summary: {UNFINISHED}")
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except RecordingError:
        raise
    except (McapError, OSError, EOFError, ValueError, KeyError, IndexError, struct.error) as error:
        # The mcap package raises several types for bytes that are not an MCAP file.
        raise RecordingError(f"{p}: not a readable MCAP file ({type(error).__name__}: {error})") from None
    stats = summary.statistics
    counts = dict(stats.channel_message_counts) if stats is not None else {}
    channels = []
    for channel_id, channel in summary.channels.items():
        schema = summary.schemas.get(channel.schema_id)
        channels.append(
            IndexedChannel(
                channel_id,
                channel.topic,
                channel.message_encoding,
                "" if schema is None else schema.name,
                counts.get(channel_id, 0),
            )
        )
    start = end = 0
    if stats is not None and stats.message_count:
        start, end = stats.message_start_time, stats.message_end_time
    return RecordingIndex(p, tuple(channels), metadata, start, end)
