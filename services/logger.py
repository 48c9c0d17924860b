"""logger: records every stream of the robot to MCAP, one channel per key.

Each message is written as it travelled (msgpack bytes; a tactile frame packed without loss, by
default: services/frame_recording.py), on the channel of its key
(``vbt/<robot>/<service>/<stream>``), with the JSON Schema of its message model; ``log_time`` is
when the logger received it, ``publish_time`` its capture stamp, ``sequence`` its header's (modulo
2**32, MCAP's width). The file's metadata hold the graph, the scenario, the package version and the
git commit. A logger that starts again (a restart) opens a new file rather than overwrite the last
one: ``DIR/<robot>-<n>.mcap``.

Chunks (LZ4) are written, and the file flushed to the OS, when they reach ``chunk_size_bytes``
(uncompressed) or when their oldest message is ``chunk_max_s`` old, whichever comes first; the
node's timer checks the age while the bus is quiet. A logger killed outright (SIGKILL, a power cut
aside) so loses at most its last chunk: about the last ``chunk_max_s`` of data it received (``vbt
recover`` restores the rest), and the samples still in its queue (a logger starved of the CPU falls
behind: ``executor.queued.recording`` in its health). With ``max_file_bytes`` or ``max_file_s`` the
recording goes on in the next file, ``<robot>-<n+1>.mcap``, before the current one would grow
beyond about that size (its data section, counted uncompressed; a larger message gets a file of its
own) or span that much log time; each file is complete in itself: the metadata again, every
channel and schema again.

Views (``views``, on by default): beside the raw channels, the Foxglove app's view of the same
messages, which it opens with no extension (``shared/foxglove_views.py``; the frames' views at most
``frame_views_hz``, one every 5 s by default: services/frame_recording.py): ``/<service>/<stream>``
as JSON with a JSON Schema (measurements, estimates, twists, applied twists, safety states, joint
states, health, the referee's status and report), the tactile frames as ``foxglove.RawImage``
(``/sensor/frame/rgb``, ``/sensor/frame/depth``), the sensor pose as ``foxglove.FrameTransforms``
(``/tf``, from the joint states, at most 30 Hz), the scenario's contour as a
``foxglove.SceneUpdate`` (``/scene``, at the start of each file) and every service's log lines as
``foxglove.Log`` (``/log``, from ``vbt/<robot>/<service>/log``). Their ``log_time`` and
``publish_time`` are their raw message's. A view that cannot be made (a payload that is not a valid
message) is counted, and its raw message recorded all the same. ``views = false``: raw channels
only, a leaner file. Under load the frames' views go first (``shed_views_after_s``: a frame that
waited longer than that to be recorded gets none, in the file and live, until the wait is back
under ``resume_views_below_s``; shared/pipeline/shedding.py); a raw message is always recorded,
and the health says how many frames were shed (``view_frames_shed``).

Live view (``foxglove_port``, None by default): the same view channels and schemas served over
Foxglove's WebSocket protocol (foxglove-sdk's server, on ``foxglove_host``; port 0 takes a free
one), for the Foxglove app to connect to while the pipeline runs; stopped when the logger closes.
A server that cannot start (the port in use) is an error in health; the recording goes on.

Speed: the file is written by ``shared/mcap_writer.py`` (what ``mcap``'s Writer writes, byte for
byte, at about 0.6 of its cost per message); a logger process keeps frame-sized buffers in its
heap (``keep_large_buffers``: glibc otherwise maps and faults in every one afresh) and stores a
chunk that is mostly sensor noise, which LZ4 cannot shrink, in LZ4's uncompressed blocks
(``adaptive_lz4``); its executor wakes for batches of samples, not for each;
``benchmarks/logger_speed.py`` measures what it keeps up with.

Inputs: every stream (the executor hands the logger everything it sees on the bus).
"""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, ClassVar

import foxglove
import lz4.frame
import numpy as np
from pydantic import Field, model_validator

from services.frame_recording import FramePolicy, FrameStorage
from services.live_control import LiveControl, SessionOperator
from shared.foxglove_views import ViewChannel, ViewMessage, Views
from shared.mcap_writer import LeanMcapWriter
from shared.messages import LogLine, Message, MessageError, ServiceState, TactileFrame
from shared.pipeline.config import NodeConfig
from shared.pipeline.node import NS, Emits, Node
from shared.pipeline.shedding import SheddingConfig, ViewShedder
from shared.pipeline.zenoh_executor import run_node

if TYPE_CHECKING:
    from services.graph import GraphConfig

MESSAGE_ENCODING = "msgpack"
MAX_U32, MAX_U64 = 2**32 - 1, 2**64 - 1  # MCAP's sequence and times
# What a message adds to a file beside its data: its record's opcode, length and fields (31
# bytes) and its entry in the chunk's message index (16).
MESSAGE_RECORD_BYTES = 31 + 16
CHANNEL_RECORD_BYTES = 64  # a channel record beside its topic (and a schema's beside its text)
RETRY_OPEN_NS = 1_000_000_000  # a file that could not be opened is tried again this much later
AGE_CHECKS_PER_CHUNK = 10  # timer ticks per chunk_max_s when the graph gives the logger no rate
LOG_SUFFIX = "/log"  # vbt/<robot>/<service>/log: the executor's LogLine stream of each service
LIVE_SCENE_PERIOD_NS = NS  # the live view sends the contour again this often: a late client sees it
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (<malloc.h>)
LZ4_PROBE_BYTES = 4096
LZ4_INCOMPRESSIBLE = 0.75  # a probe kept above this share of its size: the chunk is mostly sensor noise
# An LZ4 frame of stored blocks (the LZ4 frame format, v1.6.x): magic, FLG 0x60 (version 1,
# independent blocks, no checksums, no content size), BD 0x70 (blocks of at most 4 MB), the
# header's checksum byte (xxHash32 of FLG and BD, bits 8 to 15); each block's size with the top
# bit set says "uncompressed"; a zero size ends the frame.
LZ4_STORED_HEADER = bytes.fromhex("04224d18607073")
LZ4_STORED_BLOCK = 4 << 20
LZ4_UNCOMPRESSED_BIT = 1 << 31
LZ4_END_MARK = bytes(4)


class LoggerConfig(NodeConfig):
    out_dir: str = "runs/recording"
    chunk_size_bytes: int = Field(1 << 20, ge=1024)
    # A chunk's oldest message at most this old (rate_hz, if set, is how often that is checked).
    chunk_max_s: float = Field(1.0, gt=0.0, le=3600.0)
    max_file_bytes: int | None = Field(None, ge=1 << 16)  # then the next file
    max_file_s: float | None = Field(None, gt=0.0)  # log time one file may span
    views: bool = True  # Foxglove's view channels beside the raw ones (false: raw only)
    foxglove_port: int | None = Field(None, ge=0, le=65535)  # serve the views live (0: a free port)
    foxglove_host: str = "127.0.0.1"  # "0.0.0.0" for a Foxglove app on another machine
    # Tactile frames (services/frame_recording.py): packed without loss, or as they travelled; at
    # most frames_hz of them (a large value: all; the default keeps a recording under 2 MB per
    # second of run); their Foxglove views at most frame_views_hz (0: none).
    frames: FrameStorage = "png"
    frames_hz: float | None = Field(7.5, gt=0.0)  # every second frame of a 15 Hz sensor
    frame_views_hz: float | None = Field(0.2, ge=0.0)
    # Load shedding (shared/pipeline/shedding.py): a frame that waited longer than this to be
    # recorded gets no views (its raw message is recorded) until the wait is under resume_views_below_s.
    shed_views_after_s: float | None = Field(0.3, gt=0.0)  # None: never shed
    resume_views_below_s: float = Field(0.15, ge=0.0)

    @model_validator(mode="after")
    def _shedding(self) -> LoggerConfig:
        SheddingConfig(self.shed_views_after_s, self.resume_views_below_s)  # its checks, at load time
        return self


@dataclass
class _Stream:
    topic: str
    model: type[Message] | None


class _LiveView:
    """The view channels served over Foxglove's WebSocket protocol: foxglove-sdk's server, on a
    context of its own (so that two loggers in one process, as in tests, never share channels)."""

    def __init__(self, host: str, port: int, name: str, control: LiveControl | None = None) -> None:
        self.context = foxglove.Context()
        self.control = control
        extra: dict[str, Any] = {}
        if control is not None:  # Stop, Resume and the graph's parameters (services/live_control.py)
            extra = {
                "capabilities": list(control.capabilities),
                "server_listener": control,
                "services": control.services,
                "supported_encodings": ["json"],
            }
        self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context, **extra)
        self.port = self.server.port
        self._channels: dict[str, Any] = {}
        self.sent = 0

    def send(self, message: ViewMessage, log_time_ns: int) -> None:
        channel = self._channels.get(message.channel.topic)
        if channel is None:
            spec = message.channel
            channel = self._channels[spec.topic] = foxglove.Channel(
                spec.topic,
                schema=foxglove.Schema(
                    name=spec.schema_name, encoding=spec.schema_encoding, data=spec.schema_data
                ),
                message_encoding=spec.message_encoding,
                context=self.context,
            )
        channel.log(message.data, log_time=log_time_ns)
        self.sent += 1

    def close(self) -> None:
        try:
            for channel in self._channels.values():
                channel.close()
        finally:
            self.server.stop()
            if self.control is not None:
                self.control.close()


class LoggerNode(Node):
    service = "logger"
    records_all: ClassVar[bool] = True

    def __init__(
        self,
        config: LoggerConfig,
        robot: str,
        stream_types: Mapping[str, type[Message]],
        metadata: Mapping[str, str],
        contour: tuple[np.ndarray, bool] | None = None,
        control: LiveControl | None = None,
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
        self._writer: LeanMcapWriter | None = None
        self._schemas: dict[str, int] = {}  # in the current file
        self._channels: dict[str, int] = {}  # in the current file
        self._view_schemas: dict[tuple[str, str], int] = {}  # (name, encoding) -> id, in the current file
        self._view_channels: dict[str, int] = {}  # topic -> id, in the current file
        self._streams: dict[str, _Stream] = {}  # every stream seen, in order (for the next file)
        self._views = Views(contour)
        self._frames = FramePolicy(config.frames, config.frames_hz, config.frame_views_hz)
        self._live: _LiveView | None = None
        self._control = control  # the live view's Stop, Resume and parameters
        self._live_scene_ns: int | None = None  # when the live view last sent the contour
        self._next_n = 0  # the file number to try next
        self._chunk_bytes = 0  # the open chunk's messages, uncompressed
        self._chunk_first_ns: int | None = None  # its oldest message's log time
        self._file_messages = 0  # raw messages in the current file
        self._file_first_ns: int | None = None
        self.messages = 0  # raw messages recorded
        self.bytes = 0
        self.files = 0
        self.chunks = 0
        self.unwritten = 0
        self.view_messages = 0  # view messages written to the file
        self.view_failures = 0  # messages whose views could not be made (their raw one recorded)
        self.live_error: str | None = None  # the live view could not start
        self.live_failures = 0  # messages the live view could not send
        self._retry_ns = 0
        self._shedder = ViewShedder(SheddingConfig(config.shed_views_after_s, config.resume_views_below_s))
        # The clock of the arrival times (the Zenoh executor's wall clock, set by main): with it a
        # frame's wait to be recorded is known and the views shed under load; without it (on
        # simulated time, where nothing falls behind) never.
        self.clock: Callable[[], int] | None = None

    @property
    def live_port(self) -> int | None:
        """The live view's port (the one taken, where foxglove_port is 0); None without one."""
        return None if self._live is None else self._live.port

    def on_start(self, now_ns: int) -> Emits:
        if self.config.foxglove_port is not None:
            try:
                host, port = self.config.foxglove_host, self.config.foxglove_port
                self._live = _LiveView(host, port, f"vbt-mpc {self.robot}", self._control)
            except Exception as error:  # the port in use, say: the recording matters more
                self.live_error = (
                    f"live view on {self.config.foxglove_host}:{self.config.foxglove_port}: {error}"
                )
                self.report_error(self.live_error)
        self._open(now_ns)
        return []

    def _open(self, now_ns: int) -> None:
        """The next free ``<robot>-<n>.mcap``: its metadata, every stream seen so far, the scene."""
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
        self._view_schemas, self._view_channels = {}, {}
        try:
            self._writer = LeanMcapWriter(self._file, adaptive_lz4)
            self._writer.start(profile="", library="vbt-mpc logger")
            for name, value in self.metadata.items():
                self._writer.add_metadata(name, {"value": value})
            for stream in self._streams:
                self._channel(stream)
            if self.config.views:
                for view in self._views.channels:
                    self._view_channel(view)
            self._writer.flush()  # the header and metadata reach the disk before any data
            if self.config.views:
                scene = self._views.scene(now_ns)  # each file shows the object by itself
                if scene is not None:
                    self._write_view(scene, now_ns)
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
            self._open(log_time_ns)
        except BaseException:
            self.unwritten += 1
            raise

    def _model(self, stream: str) -> type[Message] | None:
        model = self.stream_types.get(stream)
        if model is None and stream.endswith(LOG_SUFFIX):
            return LogLine  # every service's log lines (the executor's, not a node's output)
        return model

    def _channel(self, stream: str) -> int:
        channel = self._channels.get(stream)
        if channel is None:
            assert self._writer is not None
            known = self._streams.get(stream)
            if known is None:
                known = self._streams[stream] = _Stream(f"vbt/{self.robot}/{stream}", self._model(stream))
            channel = self._channels[stream] = self._writer.register_channel(
                topic=known.topic,
                message_encoding=self._frames.encoding(known.model, MESSAGE_ENCODING),
                schema_id=self._schema(known.model),
            )
            self._chunk_bytes += CHANNEL_RECORD_BYTES + len(known.topic)  # they go in the open chunk
        return channel

    def _view_channel(self, view: ViewChannel) -> int:
        channel = self._view_channels.get(view.topic)
        if channel is None:
            assert self._writer is not None
            key = (view.schema_name, view.schema_encoding)
            schema = self._view_schemas.get(key)
            if schema is None:
                schema = self._view_schemas[key] = self._writer.register_schema(
                    view.schema_name, view.schema_encoding, view.schema_data
                )
                self._chunk_bytes += CHANNEL_RECORD_BYTES + len(view.schema_data)
            channel = self._view_channels[view.topic] = self._writer.register_channel(
                topic=view.topic, message_encoding=view.message_encoding, schema_id=schema
            )
            self._chunk_bytes += CHANNEL_RECORD_BYTES + len(view.topic)
        return channel

    def _write_view(self, view: ViewMessage, log_time_ns: int) -> None:
        writer = self._writer
        assert writer is not None
        writer.add_message(
            self._view_channel(view.channel),
            log_time=log_time_ns,
            data=view.data,
            publish_time=view.publish_time,
            sequence=view.sequence & MAX_U32,
        )
        if self._chunk_first_ns is None:
            self._chunk_first_ns = log_time_ns
        self._chunk_bytes += MESSAGE_RECORD_BYTES + len(view.data)
        self.view_messages += 1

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
        live = self._live
        if live is not None and (
            self._live_scene_ns is None or now_ns - self._live_scene_ns >= LIVE_SCENE_PERIOD_NS
        ):
            # A scene sent once would be lost on a client that connects later: send it again.
            self._live_scene_ns = now_ns
            scene = self._views.scene(now_ns, numbered=False)
            if scene is not None:
                self._send_live([scene], now_ns)
        return []

    def _make_views(self, stream: str, payload: bytes, publish_time_ns: int, seq: int) -> list[ViewMessage]:
        """The message's views, if views go anywhere; none (counted) if they cannot be made."""
        if not self.config.views and self._live is None:
            return []
        try:
            return self._views.convert(stream, self._model(stream), payload, publish_time_ns, seq)
        except MessageError as error:  # not a valid message: recorded raw, as it travelled
            self._view_failed(stream, str(error))
        except Exception as error:
            # A valid message the view cannot show (a stamp past 2106 overflows Foxglove's uint32
            # seconds, or any bug of a view): its raw message is recorded all the same.
            self._view_failed(stream, f"{type(error).__name__}: {error}")
        return []

    def _shed(self, log_time_ns: int) -> bool:
        """Whether this frame's views are dropped: the recorder has fallen behind (see shedding.py)."""
        clock = self.clock
        if clock is None or not (self.config.views or self._live is not None):
            return False
        return self._shedder.shed((clock() - log_time_ns) / 1e9)

    def _view_failed(self, stream: str, why: str) -> None:
        self.view_failures += 1
        if self.view_failures == 1:
            self.report_error(f"no view of {stream}: {why}")

    def _send_live(self, views: list[ViewMessage], log_time_ns: int) -> None:
        assert self._live is not None
        try:
            for view in views:
                self._live.send(view, log_time_ns)
        except Exception as error:  # the live view must never cost the recording a message
            self.live_failures += 1
            if self.live_failures == 1:
                self.report_error(f"live view: {type(error).__name__}: {error}")

    def on_record(
        self, stream: str, payload: bytes, log_time_ns: int, publish_time_ns: int, seq: int
    ) -> None:
        """One message seen on the bus (``stream`` is "service/stream")."""
        # The header is read unvalidated, and MCAP's fields are uint32 and uint64: a number the
        # writer cannot pack raises halfway through the record and corrupts the chunk. So the
        # sequence wraps, as a 32-bit counter does, and a time out of range is the arrival time.
        log_time_ns = min(max(log_time_ns, 0), MAX_U64)
        if not 0 <= publish_time_ns <= MAX_U64:
            publish_time_ns = log_time_ns
        model = self._model(stream)
        shed = model is TactileFrame and self._shed(log_time_ns)
        # A frame's views are made only where they go (live, or into the file when due), and not
        # at all while the logger sheds load.
        file_views = (
            not shed
            and self.config.views
            and self._frames.kept(model, log_time_ns)  # a frame not recorded has no view in the file
            and self._frames.views_due(model, log_time_ns)
        )
        made = not shed and (file_views or self._live is not None or not self._frames.is_frame(model))
        views = self._make_views(stream, payload, publish_time_ns, seq) if made else []
        if self._live is not None:
            self._send_live(views, log_time_ns)  # before the file: a full disk does not stop it
        if self._writer is None:
            # The next file could not be opened (the error is in the health answer): try again
            # once a second, and count what goes unrecorded meanwhile.
            if self.files == 0 or log_time_ns < self._retry_ns:
                self.unwritten += 1
                return
            self._reopen(log_time_ns)
        stored = self._frames.store(model, payload, log_time_ns)
        if stored is None:
            return  # a frame beyond frames_hz (counted)
        payload = stored
        if not file_views:
            views = []
        record_bytes = (
            MESSAGE_RECORD_BYTES + len(payload) + sum(MESSAGE_RECORD_BYTES + len(v.data) for v in views)
        )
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
        self._chunk_bytes += MESSAGE_RECORD_BYTES + len(payload)
        self._file_messages += 1
        self.messages += 1
        self.bytes += len(payload)
        for view in views:
            self._write_view(view, log_time_ns)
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
        live, self._live = self._live, None
        try:
            self._finish()
        finally:
            if live is not None:
                live.close()

    def health_state(self) -> ServiceState:
        return ServiceState.DEGRADED if self.live_error is not None else ServiceState.READY

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        return {
            "file": str(self.path),
            "messages": self.messages,
            "bytes": self.bytes,
            "files": self.files,
            "chunks": self.chunks,
            "file_messages": self._file_messages,
            "unwritten": self.unwritten,
            "views": self.config.views,
            "view_messages": self.view_messages,
            "view_failures": self.view_failures,
            "frames_skipped": self._frames.skipped,
            "frames_stored_share": (
                round(self._frames.stored_bytes / self._frames.raw_bytes, 4)
                if self._frames.raw_bytes
                else None
            ),
            "live_port": self.live_port,
            "live_sent": 0 if self._live is None else self._live.sent,
            "live_failures": self.live_failures,
            "view_frames_shed": self._shedder.frames_shed,
            "views_shedding": self._shedder.shedding,
            "shed_episodes": self._shedder.episodes,
            "record_lag_max_s": round(self._shedder.max_lag_s, 4),
        }


GIT_COMMIT_ENV = "VBT_GIT_COMMIT"  # set where there is no checkout (the image: a build argument)


def git_commit() -> str:
    """$VBT_GIT_COMMIT if set, else the commit of the checkout this runs from, else "unknown"."""
    explicit = os.environ.get(GIT_COMMIT_ENV, "").strip()
    if explicit and explicit != "unknown":
        return explicit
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


def scenario_contour(graph: GraphConfig) -> tuple[np.ndarray, bool] | None:
    """The scenario's contour (points N x 3 in the base frame, closed) for the scene; None without."""
    scenario = graph.scenario()
    if scenario is None:
        return None
    contour = scenario.object.contour()
    return np.asarray(contour.points, dtype=float), bool(contour.closed)


def build(graph: GraphConfig) -> LoggerNode:
    contour = (
        scenario_contour(graph) if graph.logger.views or graph.logger.foxglove_port is not None else None
    )
    control = None
    if graph.logger.foxglove_port is not None:
        operator = SessionOperator(graph.bus, graph.robot)
        control = LiveControl(graph.robot, graph.model_dump(mode="json"), operator)
    metadata = recording_metadata(graph)
    return LoggerNode(graph.logger, graph.robot, graph.stream_types, metadata, contour, control)


def keep_large_buffers() -> None:
    """Have glibc keep freed frame-sized buffers in the heap. By default a buffer above its mmap
    threshold (128 KB at first) is mapped fresh and unmapped on each free; every frame's payload
    and its images then fault in page by page: that made a depth image's encoding 8 times
    slower (170 against 22 us for 300 KB). Process-wide, so only the logger's own process."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None)
        libc.mallopt(M_MMAP_THRESHOLD, 16 << 20)
        libc.mallopt(M_TRIM_THRESHOLD, 128 << 20)
    except (OSError, AttributeError):  # another C library: only slower
        pass


def stored_lz4(data: bytes | bytearray) -> bytes:
    """``data`` as an LZ4 frame of uncompressed blocks (the frame format's own way to carry bytes
    it cannot shrink; every LZ4 reader reads it): one copy, no compressor's pass over the data."""
    view = memoryview(data)
    parts = [LZ4_STORED_HEADER]
    for start in range(0, len(data), LZ4_STORED_BLOCK):
        block = view[start : start + LZ4_STORED_BLOCK]
        parts += [(len(block) | LZ4_UNCOMPRESSED_BIT).to_bytes(4, "little"), block]
    parts.append(LZ4_END_MARK)
    return b"".join(parts)


def adaptive_lz4(data: bytes | bytearray) -> bytes:
    """A chunk as an LZ4 frame, at LZ4's default effort where that pays (small messages: about
    half the size) and stored where it does not: tactile images are sensor noise to LZ4 (its
    fast setting keeps 1.0001 of their size, at 0.2 ms a MB here, for nothing). Three slices of
    the chunk, each compressed alone first, say which it is (the images dominate its bytes).
    Alone: a chunk of a frame and its views holds every image twice, half a chunk apart, and
    slices a half apart compressed together found each other (which LZ4's 64 KB window, over
    the whole chunk, never does)."""
    n = len(data)
    if n >= 8 * LZ4_PROBE_BYTES:
        probes = [data[i : i + LZ4_PROBE_BYTES] for i in (n // 4, n // 2, 3 * n // 4)]
        kept = sum(len(lz4.frame.compress(probe)) for probe in probes)
        if kept > LZ4_INCOMPRESSIBLE * LZ4_PROBE_BYTES * len(probes):
            return stored_lz4(data)
    return lz4.frame.compress(data)


def main(graph: GraphConfig) -> None:
    keep_large_buffers()
    node = build(graph)
    node.clock = time.time_ns  # the executor's arrival times are the wall clock's
    run_node(node, graph.robot, graph.bus, graph.nodes)
