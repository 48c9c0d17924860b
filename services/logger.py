"""logger: records every stream of the robot to MCAP, one channel per key.

Each message is written as it travelled (msgpack bytes), on the channel of its key
(``vbt/<robot>/<service>/<stream>``), with the JSON Schema of its message model; ``log_time`` is
when the logger received it, ``publish_time`` its capture stamp, ``sequence`` its header's (modulo
2**32, MCAP's width). The file's metadata hold the graph, the scenario, the package version and the
git commit. A logger that starts again (a restart) opens a new file rather than overwrite the last
one: ``DIR/<robot>-<n>.mcap``.

Chunks (LZ4) are written, and the file flushed to the OS, when they reach ``chunk_size_bytes``
(uncompressed) or when their oldest message is ``chunk_max_s`` old, whichever comes first; the
node's timer checks the age while the bus is quiet. A logger killed outright (SIGKILL, a power cut
aside) so loses at most its last chunk: about the last ``chunk_max_s`` of data (``vbt recover``
restores the rest). With ``max_file_bytes`` or ``max_file_s`` the recording goes on in the next
file, ``<robot>-<n+1>.mcap``, before the current one would grow beyond about that size (its data
section, counted uncompressed; a larger message gets a file of its own) or span that much log
time; each file is complete in itself: the metadata again, every channel and schema again.

Inputs: every stream (the executor hands the logger everything it sees on the bus).
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO, ClassVar

from mcap.writer import CompressionType, Writer
from pydantic import Field

from shared.messages import Message
from shared.pipeline.config import NodeConfig
from shared.pipeline.node import Emits, Node

if TYPE_CHECKING:
    from services.graph import GraphConfig

MESSAGE_ENCODING = "msgpack"
MAX_U32, MAX_U64 = 2**32 - 1, 2**64 - 1  # MCAP's sequence and times
# What a message adds to a file beside its data: its record's opcode, length and fields (31
# bytes) and its entry in the chunk's message index (16).
MESSAGE_RECORD_BYTES = 31 + 16
CHANNEL_RECORD_BYTES = 64  # a channel record beside its topic (and a schema's beside its text)
RETRY_OPEN_NS = 1_000_000_000  # a file that could not be opened is tried again this much later
NEVER = 2**62  # the writer's own chunk size: the node decides when a chunk ends
AGE_CHECKS_PER_CHUNK = 10  # timer ticks per chunk_max_s when the graph gives the logger no rate


class LoggerConfig(NodeConfig):
    out_dir: str = "runs/recording"
    chunk_size_bytes: int = Field(1 << 20, ge=1024)
    # A chunk's oldest message at most this old (rate_hz, if set, is how often that is checked).
    chunk_max_s: float = Field(1.0, gt=0.0, le=3600.0)
    max_file_bytes: int | None = Field(None, ge=1 << 16)  # then the next file
    max_file_s: float | None = Field(None, gt=0.0)  # log time one file may span


@dataclass
class _Stream:
    topic: str
    model: type[Message] | None


class LoggerNode(Node):
    service = "logger"
    records_all: ClassVar[bool] = True

    def __init__(
        self,
        config: LoggerConfig,
        robot: str,
        stream_types: Mapping[str, type[Message]],
        metadata: Mapping[str, str],
    ) -> None:
        # The timer only checks the open chunk's age: ten times per chunk_max_s by default.
        rate = config.rate_hz or min(AGE_CHECKS_PER_CHUNK / config.chunk_max_s, 100.0)
        super().__init__(rate, config.inputs)
        self.config = config
        self.robot = robot
        self.stream_types = dict(stream_types)
        self.metadata = dict(metadata)
        self.path: Path | None = None
        self._file: BinaryIO | None = None
        self._writer: Writer | None = None
        self._schemas: dict[str, int] = {}  # in the current file
        self._channels: dict[str, int] = {}  # in the current file
        self._streams: dict[str, _Stream] = {}  # every stream seen, in order (for the next file)
        self._next_n = 0  # the file number to try next
        self._chunk_bytes = 0  # the open chunk's messages, uncompressed
        self._chunk_first_ns: int | None = None  # its oldest message's log time
        self._file_messages = 0
        self._file_first_ns: int | None = None
        self.messages = 0
        self.bytes = 0
        self.files = 0
        self.chunks = 0
        self.unwritten = 0
        self._retry_ns = 0

    def on_start(self, now_ns: int) -> Emits:
        self._open()
        return []

    def _open(self) -> None:
        """The next free ``<robot>-<n>.mcap``: its metadata, and every stream seen so far."""
        out = Path(self.config.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        while True:
            path = out / f"{self.robot}-{self._next_n}.mcap"
            self._next_n += 1
            try:
                # Exclusive creation: a logger starting beside another never truncates its file.
                self._file = path.open("xb")
                break
            except FileExistsError:
                continue
        self.path = path
        self.files += 1
        self._file_messages, self._file_first_ns = 0, None
        self._chunk_bytes, self._chunk_first_ns = 0, None
        self._schemas, self._channels = {}, {}
        try:
            self._writer = Writer(self._file, chunk_size=NEVER, compression=CompressionType.LZ4)
            self._writer.start(profile="", library="vbt-mpc logger")
            for name, value in self.metadata.items():
                self._writer.add_metadata(name, {"value": value})
            for stream in self._streams:
                self._channel(stream)
            self._writer.flush()  # the header and metadata reach the disk before any data
        except BaseException:
            # A disk full or gone: no half-open writer; on_record tries again a second later.
            self._writer = None
            self._file.close()
            self._file = None
            raise

    def _reopen(self, log_time_ns: int) -> None:
        """The next file, for the message at hand (counted as unwritten if that fails)."""
        self._retry_ns = log_time_ns + RETRY_OPEN_NS
        try:
            self._open()
        except BaseException:
            self.unwritten += 1
            raise

    def _channel(self, stream: str) -> int:
        channel = self._channels.get(stream)
        if channel is None:
            assert self._writer is not None
            known = self._streams.get(stream)
            if known is None:
                known = self._streams[stream] = _Stream(
                    f"vbt/{self.robot}/{stream}", self.stream_types.get(stream)
                )
            channel = self._channels[stream] = self._writer.register_channel(
                topic=known.topic, message_encoding=MESSAGE_ENCODING, schema_id=self._schema(known.model)
            )
            self._chunk_bytes += CHANNEL_RECORD_BYTES + len(known.topic)  # they go in the open chunk
        return channel

    def _flush_chunk(self) -> None:
        """End the open chunk and hand everything to the OS (a SIGKILL keeps what is there)."""
        if self._writer is not None and self._chunk_first_ns is not None:
            self._writer.flush()
            self.chunks += 1
        self._chunk_bytes, self._chunk_first_ns = 0, None

    def _rotate_before(self, log_time_ns: int, record_bytes: int) -> bool:
        """Whether this message goes to a new file (never the first of a file)."""
        if self._file_messages == 0 or self._file is None:
            return False
        limit_s = self.config.max_file_s
        if limit_s is not None and self._file_first_ns is not None:
            if log_time_ns - self._file_first_ns >= limit_s * 1e9:
                return True
        limit_bytes = self.config.max_file_bytes
        # The file's bytes so far and the open chunk's, uncompressed (so an upper bound).
        return limit_bytes is not None and self._file.tell() + self._chunk_bytes + record_bytes > limit_bytes

    def _chunk_too_old(self, now_ns: int) -> bool:
        first = self._chunk_first_ns
        return first is not None and now_ns - first >= self.config.chunk_max_s * 1e9

    def on_timer(self, now_ns: int) -> Emits:
        if self._chunk_too_old(now_ns):
            self._flush_chunk()
        return []

    def on_record(
        self, stream: str, payload: bytes, log_time_ns: int, publish_time_ns: int, seq: int
    ) -> None:
        """One message seen on the bus (``stream`` is "service/stream")."""
        if self._writer is None:
            # The next file could not be opened (the error is in the health answer): try again
            # once a second, and count what goes unrecorded meanwhile.
            if self.files == 0 or log_time_ns < self._retry_ns:
                self.unwritten += 1
                return
            self._reopen(log_time_ns)
        # The header is read unvalidated, and MCAP's fields are uint32 and uint64: a number the
        # writer cannot pack raises halfway through the record and corrupts the chunk. So the
        # sequence wraps, as a 32-bit counter does, and a time out of range is the arrival time.
        log_time_ns = min(max(log_time_ns, 0), MAX_U64)
        if not 0 <= publish_time_ns <= MAX_U64:
            publish_time_ns = log_time_ns
        record_bytes = MESSAGE_RECORD_BYTES + len(payload)
        if self._rotate_before(log_time_ns, record_bytes):
            self._finish()
            self._reopen(log_time_ns)
        elif self._chunk_too_old(log_time_ns):
            self._flush_chunk()
        writer = self._writer
        assert writer is not None
        channel = self._channel(stream)
        writer.add_message(
            channel, log_time=log_time_ns, data=payload, publish_time=publish_time_ns, sequence=seq & MAX_U32
        )
        if self._chunk_first_ns is None:
            self._chunk_first_ns = log_time_ns
        if self._file_first_ns is None:
            self._file_first_ns = log_time_ns
        self._chunk_bytes += record_bytes
        self._file_messages += 1
        self.messages += 1
        self.bytes += len(payload)
        if self._chunk_bytes >= self.config.chunk_size_bytes:
            self._flush_chunk()

    def _schema(self, model: type[Message] | None) -> int:
        assert self._writer is not None
        name = "unknown" if model is None else model.__name__
        if name not in self._schemas:
            schema = b"" if model is None else json.dumps(model.model_json_schema()).encode()
            self._schemas[name] = self._writer.register_schema(name, "jsonschema" if schema else "", schema)
            self._chunk_bytes += CHANNEL_RECORD_BYTES + len(schema)
        return self._schemas[name]

    def _finish(self) -> None:
        """The summary and footer, and the file closed (its last chunk counted as flushed)."""
        writer, file = self._writer, self._file
        pending = self._chunk_first_ns is not None
        self._writer, self._file = None, None
        self._chunk_bytes, self._chunk_first_ns = 0, None
        try:
            if writer is not None:
                writer.finish()
                self.chunks += pending
        finally:
            if file is not None:
                file.close()

    def close(self) -> None:
        self._finish()

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        return {
            "file": str(self.path),
            "messages": self.messages,
            "bytes": self.bytes,
            "files": self.files,
            "chunks": self.chunks,
            "file_messages": self._file_messages,
            "unwritten": self.unwritten,
        }


def git_commit() -> str:
    """The commit of the checkout this runs from, or "unknown" (an installed copy has none)."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def recording_metadata(graph: GraphConfig) -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    try:
        package_version = version("vbt-mpc")
    except PackageNotFoundError:
        package_version = "unknown"
    scenario = graph.scenario()
    return {
        "graph": graph.to_json(),
        "scenario": "" if scenario is None else scenario.model_dump_json(),
        "version": package_version,
        "git_commit": git_commit(),
    }


def build(graph: GraphConfig) -> LoggerNode:
    return LoggerNode(graph.logger, graph.robot, graph.stream_types, recording_metadata(graph))


def main(graph: GraphConfig) -> None:
    from shared.pipeline.zenoh_executor import run_node

    run_node(build(graph), graph.robot, graph.bus, graph.nodes)
