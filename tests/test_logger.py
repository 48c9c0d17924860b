"""The logger's MCAP recording, in one process on simulated time and over Zenoh.

A recording must open with the ``mcap`` reader and hold one channel per key
``vbt/<robot>/<service>/<stream>`` (msgpack, with the model's JSON schema), every message as it
travelled (it decodes to the channel's model; ``publish_time`` is its stamp, ``sequence`` its
number), the graph, scenario, version and commit as metadata; a restart writes a new file.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import time
from collections import defaultdict
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import msgpack
import numpy as np
import zenoh
from mcap.reader import make_reader
from mcap.records import Channel, Schema
from mcap.records import Message as McapMessage

from services.graph import FEATURE_GRAPH, GraphConfig, build_node, load_graph
from services.logger import MAX_U32, MESSAGE_ENCODING, LoggerNode
from services.tools.run import SimTrial
from shared.bus import Publisher, data_key, query_health
from shared.messages import (
    FeatureEstimate,
    Header,
    JointState,
    Message,
    SafetyStatus,
    TwistCommand,
    decode,
    encode,
)
from shared.pipeline.config import BusConfig
from shared.safety import SafetyMode
from tests.helpers import running, unique_robot, wait_until

ROOT = Path(__file__).resolve().parents[1]


def logged_graph(out_dir: Path, robot: str = "sim") -> GraphConfig:
    """The feature-level graph on the straight edge, with the logger recording into ``out_dir``."""
    graph = load_graph(FEATURE_GRAPH)
    graph = graph.with_changes(scenario="straight-edge", out_dir=str(out_dir), nodes=[*graph.nodes, "logger"])
    data = graph.model_dump(mode="json")
    data["logger"]["views"] = False  # the raw channels only: the views have their own tests (test_views.py)
    return GraphConfig.model_validate({**data, "robot": robot})


@dataclass
class Recording:
    channels: dict[int, Channel]
    schemas: dict[int, Schema]
    messages: list[tuple[Channel, McapMessage]]
    metadata: dict[str, dict[str, str]]

    def by_topic(self) -> dict[str, list[McapMessage]]:
        out: dict[str, list[McapMessage]] = defaultdict(list)
        for channel, message in self.messages:
            out[channel.topic].append(message)
        return out


def read_recording(path: Path) -> Recording:
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, f"{path} has no summary (the writer was not finished)"
        messages = [(channel, message) for _, channel, message in reader.iter_messages()]
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return Recording(dict(summary.channels), dict(summary.schemas), messages, metadata)


def check_channels(recording: Recording, robot: str, stream_types: dict[str, type[Message]]) -> None:
    """One channel per key, each of a known stream: msgpack, with its model's JSON schema; every
    payload decodes to that model, with the header's stamp and number as publish_time, sequence."""
    topics = [c.topic for c in recording.channels.values()]
    assert len(set(topics)) == len(topics), f"a key on several channels: {sorted(topics)}"
    for channel in recording.channels.values():
        root, robot_name, service, stream = channel.topic.split("/")
        assert (root, robot_name) == ("vbt", robot), channel.topic
        model = stream_types[f"{service}/{stream}"]
        assert channel.message_encoding == MESSAGE_ENCODING == "msgpack"
        schema = recording.schemas[channel.schema_id]
        assert (schema.name, schema.encoding) == (model.__name__, "jsonschema")
        assert json.loads(schema.data) == model.model_json_schema()
    for channel, message in recording.messages:
        model = stream_types[channel.topic.split("/", 2)[2]]
        decoded = decode(model, message.data)
        assert message.publish_time == decoded.header.stamp_ns, channel.topic
        assert message.sequence == decoded.header.seq & MAX_U32, channel.topic


def check_metadata(recording: Recording, graph: GraphConfig) -> None:
    meta = {name: values["value"] for name, values in recording.metadata.items()}
    assert set(meta) >= {"graph", "scenario", "version", "git_commit"}, sorted(meta)
    assert json.loads(meta["graph"]) == graph.model_dump(mode="json")
    assert json.loads(meta["scenario"])["name"] == "straight-edge"
    try:
        assert meta["version"] == version("vbt-mpc")
    except PackageNotFoundError:
        assert meta["version"] == "unknown"
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=False)
    assert meta["git_commit"] == (head.stdout.strip() if head.returncode == 0 else "unknown")


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# --- in one process ----------------------------------------------------------------------------------


def simulated_recording(graph: GraphConfig, until_s: float) -> dict[str, list[tuple[int, int]]]:
    """Run the graph for ``until_s`` of simulated time; what was delivered by then, per stream:
    (seq, delivery time) of each message, as the executor's tap saw it."""
    trial = SimTrial(graph)
    delivered: dict[str, list[tuple[int, int]]] = defaultdict(list)
    until_ns = trial.executor.epoch_ns + round(until_s * 1e9)  # a recorded run starts at its wall clock

    def tap(stream: str, message: Message, t_ns: int) -> None:
        if t_ns <= until_ns:
            delivered[stream].append((message.header.seq, t_ns))

    trial.executor.tap(tap)
    try:
        trial.run(until_s=until_s)
    finally:
        trial.close()
    return delivered


def test_a_simulated_run_is_recorded_whole(tmp_path: Path) -> None:
    graph = logged_graph(tmp_path)
    delivered = simulated_recording(graph, until_s=2.0)
    first = tmp_path / "sim-0.mcap"
    recording = read_recording(first)
    check_channels(recording, "sim", graph.stream_types)
    check_metadata(recording, graph)
    by_topic = recording.by_topic()
    # Every stream that travelled, on its own channel, each message once and nothing else.
    assert set(by_topic) == {f"vbt/sim/{s}" for s in delivered}
    assert {"vbt/sim/controller/twist", "vbt/sim/features/measurement", "vbt/sim/bridge/joint_state"} <= set(
        by_topic
    )
    for stream, expected in delivered.items():
        got = by_topic[f"vbt/sim/{stream}"]
        sequences = sorted(m.sequence for m in got)
        assert sequences == list(range(len(got))), f"{stream}: gaps in {sequences}"
        assert sorted((m.sequence, m.log_time) for m in got) == sorted(expected), stream
    assert len(by_topic["vbt/sim/bridge/joint_state"]) >= 2.0 * 125  # a stream at its rate, all of it

    # A second logger in the same folder writes a second file and leaves the first alone.
    before = digest(first)
    simulated_recording(graph, until_s=0.2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sim-0.mcap", "sim-1.mcap"]
    assert digest(first) == before
    second = read_recording(tmp_path / "sim-1.mcap")
    check_channels(second, "sim", graph.stream_types)
    assert 0 < len(second.messages) < len(recording.messages)


def test_numbers_mcap_cannot_hold_do_not_corrupt_the_recording(tmp_path: Path) -> None:
    # The executor reads the header without validating it: a recorder may be handed any integer.
    graph = logged_graph(tmp_path)
    logger = build_node("logger", graph)
    assert isinstance(logger, LoggerNode)
    logger.start(0)
    twist = TwistCommand(header=Header(stamp_ns=50, seq=2**40 + 3), twist=np.zeros(6))
    logger.on_record("controller/twist", encode(twist), 10, 50, 2**40 + 3)  # valid on the wire
    logger.on_record("controller/twist", b"\x81\xa6header\x80", 11, -1, -2)
    logger.on_record("controller/twist", b"\x00", 12, 2**64, 0)
    logger.close()
    recording = read_recording(tmp_path / "sim-0.mcap")
    got = [(m.log_time, m.publish_time, m.sequence, m.data) for _, m in recording.messages]
    assert got == [
        (10, 50, 3, encode(twist)),
        (11, 11, 2**32 - 2, b"\x81\xa6header\x80"),  # out of range: the arrival time, the number wrapped
        (12, 12, 0, b"\x00"),
    ]


# --- over Zenoh --------------------------------------------------------------------------------------


def test_the_logger_records_the_bus(tmp_path: Path, bus: BusConfig, tool: zenoh.Session) -> None:
    robot = unique_robot()
    graph = logged_graph(tmp_path, robot)
    logger = build_node("logger", graph)
    assert isinstance(logger, LoggerNode)
    n = 40
    base = time.time_ns()
    samples: dict[str, tuple[type[Message], Message]] = {
        "bridge/joint_state": (
            JointState,
            JointState(header=Header(stamp_ns=0), q=np.zeros(7), q_dot=np.zeros(7)),
        ),
        "controller/twist": (TwistCommand, TwistCommand(header=Header(stamp_ns=0), twist=np.zeros(6))),
        "estimator/estimate": (
            FeatureEstimate,
            FeatureEstimate(header=Header(stamp_ns=0), initialized=False, x=np.zeros(10), P=np.eye(10)),
        ),
    }
    # A message numbered beyond MCAP's 32 bits, from a raw publisher (a Publisher numbers from 0).
    far = SafetyStatus(header=Header(stamp_ns=base, seq=2**32 + 5), mode=SafetyMode.WAITING, since_ns=base)
    started = time.time_ns()
    with running([logger], robot, bus, ["logger"], tool=tool):
        publishers = {
            stream: Publisher(tool, data_key(robot, *stream.split("/")), model)
            for stream, (model, _) in samples.items()
        }
        assert wait_until(lambda: all(p.matched for p in publishers.values()))
        for i in range(n):
            for k, (stream, (_, message)) in enumerate(samples.items()):
                message.header.stamp_ns = base + i * 1_000_000 + k  # a distinct stamp per message
                publishers[stream].put(message)
            time.sleep(0.002)
        tool.put(data_key(robot, "controller", "safety"), encode(far))
        total = n * len(samples) + 1
        assert wait_until(lambda: logger.messages == total), f"{logger.messages} of {total} recorded"
        answer = query_health(tool, robot, "logger", timeout_s=10.0)
        assert answer is not None and answer.details["messages"] == total
        assert answer.details["executor.dropped.recording"] == 0  # it kept up
        assert str(answer.details["file"]).endswith(f"{robot}-0.mcap")
        for publisher in publishers.values():
            publisher.close()
    finished = time.time_ns()

    first = tmp_path / f"{robot}-0.mcap"
    recording = read_recording(first)
    check_channels(recording, robot, graph.stream_types)
    check_metadata(recording, graph)
    by_topic = recording.by_topic()
    assert set(by_topic) == {f"vbt/{robot}/{s}" for s in [*samples, "controller/safety"]}
    for stream in samples:
        got = by_topic[f"vbt/{robot}/{stream}"]
        assert [m.sequence for m in got] == list(range(n)), stream  # in order, no gaps
        assert all(started <= m.log_time <= finished for m in got)  # the arrival's wall clock
    (wrapped,) = by_topic[f"vbt/{robot}/controller/safety"]
    assert wrapped.data == encode(far) and wrapped.sequence == 5 and wrapped.publish_time == base

    # A logger started again in the same folder writes a second file and leaves the first alone.
    before = digest(first)
    again = build_node("logger", graph)
    with running([again], robot, bus, ["logger"], tool=tool):
        pass
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{robot}-0.mcap", f"{robot}-1.mcap"]
    assert digest(first) == before
    second = read_recording(tmp_path / f"{robot}-1.mcap")
    assert second.messages == [] and set(second.metadata) >= {"graph", "git_commit"}


def test_unknown_streams_and_bad_bytes_are_recorded_as_they_travelled(
    tmp_path: Path, bus: BusConfig, tool: zenoh.Session
) -> None:
    robot = unique_robot()
    logger = build_node("logger", logged_graph(tmp_path, robot))
    assert isinstance(logger, LoggerNode)
    junk = [b"\xc1 not msgpack", msgpack.packb({"header": {"stamp_ns": -1, "seq": 2**64 - 1}})]
    with running([logger], robot, bus, ["logger"], tool=tool):
        for payload in junk:
            tool.put(data_key(robot, "someone", "junk"), payload)
        assert wait_until(lambda: logger.messages == len(junk))
        answer = query_health(tool, robot, "logger", timeout_s=10.0)
    assert answer is not None and answer.details["executor.handler_errors"] == 0, answer
    recording = read_recording(tmp_path / f"{robot}-0.mcap")
    (channel,) = recording.channels.values()
    assert channel.topic == f"vbt/{robot}/someone/junk"
    schema = recording.schemas[channel.schema_id]  # no model: a named, empty schema
    assert (schema.name, schema.encoding, schema.data) == ("unknown", "", b"")
    # A header out of MCAP's range: recorded at its arrival time, its number wrapped to 32 bits.
    last = recording.messages[-1][1]
    assert last.publish_time == last.log_time and last.sequence == MAX_U32
    assert [m.data for _, m in recording.messages] == junk
