"""Reading recordings (the logger's MCAP files), pure of Zenoh: iterate, describe, recover.

A file the logger finished holds its summary and footer; one whose logger was killed (SIGKILL, a
power cut) ends wherever the last write stopped: no summary, no footer, perhaps a chunk torn in
two. ``mcap``'s indexed reader refuses such a file, so :class:`RecordingReader` reads record by
record from the start instead and keeps every complete chunk:

- a chunk whose bytes are all there and whose data decompresses (and matches its CRC) yields its
  messages; a damaged chunk in the middle (its framing intact) is skipped, and said so;
- the first record that is cut short, or whose framing cannot be trusted, ends the reading;
  :attr:`RecordingReader.ending` then says how the file ended and what was lost (the torn bytes,
  the log times a torn chunk's header names).

:func:`info` describes a file (channels, schemas, counts, time range, metadata, the gaps in each
channel's sequence numbers, how it ended); :func:`recover` writes what a cut-short file still
holds to a new, complete MCAP (chunked, LZ4, with a summary and footer) that any reader opens.
Bad input (a missing file, a file that is not MCAP) raises :class:`RecordingError`. Tactile
frames the logger packed (``shared/frame_codec.py``) come out of ``messages`` as they travelled.
"""

from __future__ import annotations

import contextlib
import io
import os
import struct
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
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
from mcap.writer import CompressionType, Writer

from shared.frame_codec import FRAME_ENCODING, FrameCodecError
from shared.frame_codec import unpack as unpack_frame

MAGIC = bytes((137, 77, 67, 65, 80, 48, 13, 10))
RECORD_HEAD = 9  # opcode (1 byte) and length (8)
U32 = 2**32
MAX_GAPS_LISTED = 100  # per channel; beyond, only counted
RECOVER_CHUNK_BYTES = 1 << 20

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


# --- info ------------------------------------------------------------------------------------------


@dataclass
class Gap:
    """Sequence numbers missing between two consecutive messages of a channel."""

    after: int  # the sequence number before the gap
    before: int  # the one after it
    missing: int
    log_time: int  # when the message after the gap was logged


@dataclass
class ChannelInfo:
    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    messages: int = 0
    first_log_time: int | None = None
    last_log_time: int | None = None
    first_sequence: int | None = None
    last_sequence: int | None = None
    missing: int = 0  # sequence numbers skipped, in all
    gap_count: int = 0
    gaps: list[Gap] = field(default_factory=list)  # the first MAX_GAPS_LISTED
    out_of_order: int = 0  # messages whose number did not move forward (a repeat, a restart)

    def add(self, sequence: int, log_time: int) -> None:
        if self.messages == 0:
            self.first_log_time, self.first_sequence = log_time, sequence
        else:
            assert self.last_sequence is not None
            # MCAP's numbers are 32 bits (the logger wraps them): a step is taken modulo 2**32.
            step = (sequence - self.last_sequence) % U32
            if step == 0 or step >= U32 // 2:
                self.out_of_order += 1
            elif step > 1:
                self.missing += step - 1
                self.gap_count += 1
                if len(self.gaps) < MAX_GAPS_LISTED:
                    self.gaps.append(Gap(self.last_sequence, sequence, step - 1, log_time))
        self.messages += 1
        self.last_sequence = sequence
        first = self.first_log_time
        self.first_log_time = log_time if first is None else min(first, log_time)
        self.last_log_time = log_time if self.last_log_time is None else max(self.last_log_time, log_time)


@dataclass
class RecordingInfo:
    path: str
    size_bytes: int
    profile: str
    library: str
    channels: list[ChannelInfo]
    metadata: dict[str, dict[str, str]]  # by name (a name written twice: its last)
    messages: int
    chunks: int
    start_ns: int | None  # the first and last log time
    end_ns: int | None
    orphans: int
    ending: Ending

    @property
    def missing(self) -> int:
        return sum(c.missing for c in self.channels)

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["missing"] = self.missing
        data["ending"]["lost_bytes"] = self.ending.lost_bytes
        data["ending"]["intact"] = self.ending.intact
        return data


def info(path: str | Path) -> RecordingInfo:
    """What a recording holds (one pass over the whole file); RecordingError for bad input."""
    reader = RecordingReader(path)
    channels: dict[int, ChannelInfo] = {}
    count = 0
    for record in reader.records():
        if isinstance(record, Channel):
            schema = reader.schemas.get(record.schema_id)
            channels[record.id] = ChannelInfo(
                record.id,
                record.topic,
                record.message_encoding,
                "" if schema is None else schema.name,
                "" if schema is None else schema.encoding,
            )
        elif isinstance(record, Message):
            channels[record.channel_id].add(record.sequence, record.log_time)
            count += 1
    assert reader.ending is not None
    firsts = [c.first_log_time for c in channels.values() if c.first_log_time is not None]
    lasts = [c.last_log_time for c in channels.values() if c.last_log_time is not None]
    header = reader.header
    return RecordingInfo(
        path=str(reader.path),
        size_bytes=reader.ending.size,
        profile="" if header is None else header.profile,
        library="" if header is None else header.library,
        channels=sorted(channels.values(), key=lambda c: c.topic),
        metadata={m.name: dict(m.metadata) for m in reader.metadata},
        messages=count,
        chunks=reader.chunks,
        start_ns=min(firsts) if firsts else None,
        end_ns=max(lasts) if lasts else None,
        orphans=reader.orphans,
        ending=reader.ending,
    )


# --- recover ---------------------------------------------------------------------------------------


@dataclass
class RecoverResult:
    out: Path
    messages: int
    chunks: int  # complete chunks of the input
    channels: int
    schemas: int
    metadata: int
    attachments: int
    orphans: int  # messages of channels the file never defined: left out
    ending: Ending  # how the input ended


def _same_file(a: Path, b: Path) -> bool:
    if b.exists():
        with contextlib.suppress(OSError):
            return a.samefile(b)
    return a.resolve() == b.resolve()


def recover(path: str | Path, out: str | Path, *, overwrite: bool = False) -> RecoverResult:
    """Write every message of every complete chunk of ``path``, with its schemas, channels,
    metadata and attachments, to a new MCAP file ``out`` (chunked, LZ4, summary and footer).

    Refuses (RecordingError) to write over its input, or over an existing ``out`` unless
    ``overwrite``; ``out`` appears only once it is whole (it is written beside, then renamed)."""
    source, target = Path(path), Path(out)
    reader = RecordingReader(source)  # bad input is reported before anything is written
    if _same_file(source, target):
        raise RecordingError(f"{target}: that is the input; recover writes a new file")
    if target.is_dir():
        raise RecordingError(f"{target}: a folder; give the new file's name")
    if target.exists() and not overwrite:
        raise RecordingError(f"{target}: exists (remove it, or overwrite it on purpose)")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise RecordingError(f"{target.parent}: cannot make the folder: {error.strerror or error}") from None
    partial = target.with_name(f".{target.name}.{os.getpid()}.partial")
    schemas: dict[int, int] = {}  # the input's ids -> the new file's
    channels: dict[int, int] = {}
    messages = metadata = attachments = 0
    try:
        with partial.open("wb") as f:
            writer = Writer(f, chunk_size=RECOVER_CHUNK_BYTES, compression=CompressionType.LZ4)
            started = False
            for record in reader.records():
                if not started:
                    # The input's header, if its first record is one (it should be), else a bare one.
                    profile = record.profile if isinstance(record, Header) else ""
                    library = record.library if isinstance(record, Header) else ""
                    writer.start(profile=profile, library=f"{library} (recovered by vbt-mpc)".lstrip())
                    started = True
                if isinstance(record, Schema):
                    schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    schema_id = schemas.get(record.schema_id, 0)
                    channels[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schema_id, record.metadata
                    )
                elif isinstance(record, Message):
                    writer.add_message(
                        channels[record.channel_id],
                        log_time=record.log_time,
                        data=record.data,
                        publish_time=record.publish_time,
                        sequence=record.sequence,
                    )
                    messages += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, record.metadata)
                    metadata += 1
                elif isinstance(record, Attachment):
                    writer.add_attachment(
                        record.create_time, record.log_time, record.name, record.media_type, record.data
                    )
                    attachments += 1
            if not started:
                writer.start(profile="", library="(recovered by vbt-mpc)")
            writer.finish()
            f.flush()
            os.fsync(f.fileno())
        os.replace(partial, target)
    except OSError as error:
        raise RecordingError(f"{target}: cannot write: {error.strerror or error}") from None
    finally:
        with contextlib.suppress(OSError):
            partial.unlink()
    assert reader.ending is not None
    return RecoverResult(
        target,
        messages,
        reader.chunks,
        len(channels),
        len(schemas),
        metadata,
        attachments,
        reader.orphans,
        reader.ending,
    )
