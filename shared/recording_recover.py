"""Recovering a recording cut short (`vbt recover`): what it still holds, as a new complete file.

:func:`recover` writes every message of every complete chunk (read by
:class:`shared.recording.RecordingReader`), with the schemas, channels, metadata and attachments,
to a new MCAP file (chunked, LZ4, with a summary and footer) that any reader opens. Bad input,
or an output that would overwrite the input, raises :class:`shared.recording.RecordingError`.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from shared.recording import Ending, RecordingError, RecordingReader

RECOVER_CHUNK_BYTES = 1 << 20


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
