"""What a recording holds, from one pass over the whole file (`vbt info`, `vbt report`).

:func:`info` reads a file with :class:`shared.recording.RecordingReader`, so a file cut short is
described as far as it goes: its channels and schemas, the messages of each, their time range,
the metadata, the gaps in each channel's sequence numbers (MCAP's 32-bit numbers, wrapped), and
how the file ended. Bad input raises :class:`shared.recording.RecordingError`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, Message

from shared.recording import Ending, RecordingReader

U32 = 2**32
MAX_GAPS_LISTED = 100  # per channel; beyond, only counted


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
