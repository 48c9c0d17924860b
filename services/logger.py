"""logger: records every stream of the robot to MCAP, one channel per key.

Each message is written as it travelled (msgpack bytes), on the channel of its key
(``vbt/<robot>/<service>/<stream>``), with the JSON Schema of its message model; ``log_time`` is
when the logger received it, ``publish_time`` its capture stamp, ``sequence`` its header's (modulo
2**32, MCAP's width). The file's metadata hold the graph, the scenario, the package version and the
git commit. A logger that starts again (a restart) opens a new file rather than overwrite the last
one: ``DIR/<robot>-<n>.mcap``.

Inputs: every stream (the executor hands the logger everything it sees on the bus).
"""

from __future__ import annotations

import json
import subprocess
from collections.abc import Mapping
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


class LoggerConfig(NodeConfig):
    out_dir: str = "runs/recording"
    chunk_size_bytes: int = Field(1 << 20, ge=1024)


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
        super().__init__(config.rate_hz, config.inputs)
        self.config = config
        self.robot = robot
        self.stream_types = dict(stream_types)
        self.metadata = dict(metadata)
        self.path: Path | None = None
        self._file: BinaryIO | None = None
        self._writer: Writer | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        self.bytes = 0

    def on_start(self, now_ns: int) -> Emits:
        out = Path(self.config.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        n = 0
        while True:
            path = out / f"{self.robot}-{n}.mcap"
            try:
                # Exclusive creation: a logger starting beside another never truncates its file.
                self._file = path.open("xb")
                break
            except FileExistsError:
                n += 1
        self.path = path
        self._writer = Writer(
            self._file, chunk_size=self.config.chunk_size_bytes, compression=CompressionType.LZ4
        )
        self._writer.start(profile="", library="vbt-mpc logger")
        for name, value in self.metadata.items():
            self._writer.add_metadata(name, {"value": value})
        return []

    def on_record(
        self, stream: str, payload: bytes, log_time_ns: int, publish_time_ns: int, seq: int
    ) -> None:
        """One message seen on the bus (``stream`` is "service/stream")."""
        writer = self._writer
        if writer is None:
            return
        channel = self._channels.get(stream)
        if channel is None:
            channel = self._channels[stream] = writer.register_channel(
                topic=f"vbt/{self.robot}/{stream}",
                message_encoding=MESSAGE_ENCODING,
                schema_id=self._schema(self.stream_types.get(stream)),
            )
        # The header is read unvalidated, and MCAP's fields are uint32 and uint64: a number the
        # writer cannot pack raises halfway through the record and corrupts the chunk. So the
        # sequence wraps, as a 32-bit counter does, and a time out of range is the arrival time.
        log_time_ns = min(max(log_time_ns, 0), MAX_U64)
        if not 0 <= publish_time_ns <= MAX_U64:
            publish_time_ns = log_time_ns
        writer.add_message(
            channel, log_time=log_time_ns, data=payload, publish_time=publish_time_ns, sequence=seq & MAX_U32
        )
        self.messages += 1
        self.bytes += len(payload)

    def _schema(self, model: type[Message] | None) -> int:
        assert self._writer is not None
        name = "unknown" if model is None else model.__name__
        if name not in self._schemas:
            schema = b"" if model is None else json.dumps(model.model_json_schema()).encode()
            self._schemas[name] = self._writer.register_schema(name, "jsonschema" if schema else "", schema)
        return self._schemas[name]

    def close(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._writer = None
        if self._file is not None:
            self._file.close()
            self._file = None

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        return {"file": str(self.path), "messages": self.messages, "bytes": self.bytes}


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
