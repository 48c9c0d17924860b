"""Recordings: a logger killed outright is recovered, a long run loses nothing and splits into
files, every channel reads back with its encoding and schema, and bad input is refused.

Over Zenoh the logger is its own process (`vbt service logger` under the shipped graph, pointed at
the test's router), fed by publishers in the test at the pipeline's rates with messages of the
real sizes; `vbt info` and `vbt recover` run as commands. In one process the logger node is driven
directly, on made-up times (chunk ages, rotation by size, torn and damaged files).
"""

from __future__ import annotations

import contextlib
import hashlib
import heapq
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from services.cli import main
from services.graph import DEFAULT_GRAPH, load_graph
from services.logger import LoggerConfig, LoggerNode
from shared.bus import Publisher, alive_services, data_key, open_session, query_health
from shared.frame_codec import FRAME_ENCODING
from shared.frame_codec import unpack as unpack_frame
from shared.messages import (
    MESSAGE_TYPES,
    ContourMeasurement,
    FeatureEstimate,
    Header,
    Message,
    TactileFrame,
    TwistCommand,
    decode,
    encode,
)
from shared.pipeline.config import BusConfig
from shared.pipeline.node import StreamKind
from shared.recording_info import info
from shared.recording_recover import recover
from tests.helpers import free_port, unique_robot, wait_until

ROOT = Path(__file__).resolve().parents[1]
NS = 1_000_000_000
LONG_RUN_S = 30.0
FILE_S = 10.0  # the long run's max_file_s
KILL_AFTER_S = 3.5
# A SIGKILL of a logger that has written all it received loses the open chunk: at most
# chunk_max_s (1 s) of data before the last message, plus the delivery; loose, for a shared machine.
LOSS_BOUND_S = 1.6
METADATA = {"graph", "scenario", "version", "git_commit"}


# --- a logger process over Zenoh, and publishers at rates ---------------------------------------------


def write_graph(tmp: Path, robot: str, bus: BusConfig, **logger: Any) -> Path:
    """The shipped image-level graph (frames, measurements, estimates, twists: their models give
    the schemas), with this robot, this bus and these logger settings, as JSON (as `vbt up` does)."""
    data = load_graph(DEFAULT_GRAPH).model_dump(mode="json")
    data["robot"] = robot
    data["bus"] = {"connect": bus.connect, "connect_timeout_s": 10.0}
    # Every frame recorded (frames_hz unset): the checks count each message sent.
    data["logger"] |= {"out_dir": str(tmp / "rec"), "views": False, "frames_hz": None, **logger}
    path = tmp / "graph.json"
    path.write_text(json.dumps(data))
    load_graph(path)  # valid before a process is started on it
    return path


@contextlib.contextmanager
def logger_process(graph: Path, robot: str, tool: zenoh.Session) -> Iterator[subprocess.Popen[bytes]]:
    """`vbt service logger` on ``graph``, alive on the bus; killed if the block fails."""
    log_path = graph.parent / "logger.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "service", "logger", "--config", str(graph)],
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        try:
            up = wait_until(
                lambda: proc.poll() is not None or "logger" in alive_services(tool, robot, 0.3), 30.0
            )
            assert up and proc.poll() is None, f"the logger did not start:\n{log_path.read_text()}"
            yield proc
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(10)


def recorder_drained(tool: zenoh.Session, robot: str) -> bool:
    """Whether the logger has handed its node every sample it received: two health answers in a
    row with nothing queued and nothing received in between (its own log lines count too, so a
    count alone cannot say that the last message sent has arrived)."""
    answers = []
    for _ in range(2):
        health = query_health(tool, robot, "logger", 2.0)
        if health is None:
            return False
        answers.append(
            (
                health.details.get("executor.received.recording"),
                health.details.get("executor.queued.recording"),
            )
        )
        time.sleep(0.2)
    (received, queued), (again, queued_again) = answers
    return received is not None and received == again and queued == 0 and queued_again == 0


def cpu_seconds(pid: int) -> float:
    """User and system CPU time of a process (every thread), from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class Feed:
    stream: str  # "service/stream"
    rate_hz: float
    messages: Sequence[Message]  # published in turn
    kind: StreamKind = StreamKind.STATE
    sent: list[tuple[int, int]] = field(default_factory=list)  # (seq, stamp) of each put


def publish(tool: zenoh.Session, robot: str, feeds: Sequence[Feed], duration_s: float) -> None:
    """Each feed at its rate for ``duration_s`` (on a grid: a late put does not lose a message),
    every message stamped with the wall clock as it goes."""
    publishers = [
        Publisher(tool, data_key(robot, *f.stream.split("/")), type(f.messages[0]), f.kind) for f in feeds
    ]
    try:
        assert wait_until(lambda: all(p.matched for p in publishers), 10.0)
        # Counted, not compared in time: (start + k / rate) - start can fall a hair below the
        # duration in floating point and put one message more (seen in CI: 901 frames, not 900).
        counts = [round(duration_s * f.rate_hz) for f in feeds]
        start = time.monotonic()
        due = [(start, i) for i in range(len(feeds)) if counts[i] > 0]
        while due:
            t, i = heapq.heappop(due)
            time.sleep(max(0.0, t - time.monotonic()))
            feed = feeds[i]
            message = feed.messages[len(feed.sent) % len(feed.messages)]
            message.header.stamp_ns = time.time_ns()
            publishers[i].put(message)
            feed.sent.append((message.header.seq, message.header.stamp_ns))
            if len(feed.sent) < counts[i]:
                heapq.heappush(due, (start + len(feed.sent) / feed.rate_hz, i))
    finally:
        for p in publishers:
            p.close()


def frames(n: int = 4, seed: int = 0) -> list[TactileFrame]:
    """Frames of a GelSight Mini's size (320 x 240 RGB and a float32 depth map): a smooth
    background, a press, the sensor's noise (so they compress about as real ones do)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:240, 0:320]
    out = []
    for k in range(n):
        base = 120 + 40 * np.sin((xx + 7 * k) / 50.0)[..., None] + np.array([10.0, 0.0, -10.0])
        rgb = np.clip(base + rng.normal(0, 3, (240, 320, 3)), 0, 255).astype(np.uint8)
        press = np.exp(-((xx - 160 - 5 * k) ** 2 + (yy - 120) ** 2) / 800.0)
        depth = (0.03 + 0.001 * press + rng.normal(0, 1e-6, press.shape)).astype(np.float32)
        out.append(TactileFrame(header=Header(stamp_ns=0), rgb=rgb, depth_m=depth, source="test"))
    return out


def estimate() -> FeatureEstimate:
    return FeatureEstimate(
        header=Header(stamp_ns=0), initialized=True, x=np.linspace(0, 0.1, 10), P=np.eye(10) * 1e-4
    )


def measurement() -> ContourMeasurement:
    return ContourMeasurement(
        header=Header(stamp_ns=0),
        contact=True,
        s1=np.array([100.0, 60.0, 0.02]),
        s2=np.array([200.0, 180.0, 0.02]),
        xi=np.array([0.001, 0.1, 0.05, 0.02]),
        covariance=np.eye(6),
    )


def twist() -> TwistCommand:
    return TwistCommand(header=Header(stamp_ns=0), twist=np.array([0.01, 0, 0, 0, 0, 0.1]))


def vbt(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=60
    )


def by_topic(path: Path) -> dict[str, list[int]]:
    """Sequence numbers per topic, read with mcap's own (indexed) reader: the file must be whole."""
    out: dict[str, list[int]] = defaultdict(list)
    with path.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None, f"{path}: no summary"
        for _, channel, message in reader.iter_messages():
            out[channel.topic].append(message.sequence)
    return out


# --- 1: SIGKILL ------------------------------------------------------------------------------------


def test_a_logger_killed_outright_is_recovered_but_for_its_last_second(
    tmp_path: Path, bus: BusConfig, tool: zenoh.Session
) -> None:
    robot = unique_robot()
    # Chunks far bigger than what flows: only their age (chunk_max_s = 1 s) ends them, checked as
    # each message comes (the timer's check, every 20 s, never comes): the chunk open when the
    # last message came is still open at the kill, however long the logger takes to catch up.
    graph = write_graph(tmp_path, robot, bus, chunk_size_bytes=1 << 30, rate_hz=0.05)
    feeds = [
        Feed("sensor/frame", 15.0, frames(), StreamKind.FRAME),
        Feed("segmenter/measurement", 15.0, [measurement()]),
        Feed("estimator/estimate", 50.0, [estimate()]),
    ]
    with logger_process(graph, robot, tool) as proc:
        publish(tool, robot, feeds, KILL_AFTER_S)
        # What the logger has not taken from its queue yet is lost too, whatever its chunks: on a
        # busy machine (it runs at nice 10) that can be seconds. The bound is the open chunk's,
        # so the kill comes once it has written all it received.
        assert wait_until(lambda: recorder_drained(tool, robot), 60.0), "the logger never caught up"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    last_sent_ns = max(f.sent[-1][1] for f in feeds)
    (path,) = (tmp_path / "rec").iterdir()
    assert path.name == f"{robot}-0.mcap"

    shown = vbt("info", str(path), "--json")
    assert shown.returncode == 0, shown.stderr
    ending = json.loads(shown.stdout)["ending"]
    assert not ending["clean"] and not ending["summary"], ending
    table = vbt("info", str(path))
    assert table.returncode == 0 and "cut short" in table.stdout, table.stdout

    out = tmp_path / "recovered.mcap"
    done = vbt("recover", str(path), "-o", str(out))
    assert done.returncode == 0, done.stderr
    got = by_topic(out)  # the normal reader reads it
    kept = sum(len(s) for s in got.values())
    assert f"kept {kept} messages" in done.stdout, done.stdout
    oldest_lost_s = 0.0
    for feed in feeds:
        sequences = got[f"vbt/{robot}/{feed.stream}"]
        assert sequences, f"{feed.stream}: nothing recovered"
        if feed.kind is StreamKind.FRAME:
            # A frame input's queue keeps the newest frames (the design): a busy logger may drop
            # some, so up to the cut they are in order, each one sent, none twice.
            assert sequences == sorted(set(sequences)), feed.stream
            assert set(sequences) <= {seq for seq, _ in feed.sent}, feed.stream
        else:
            # Everything up to the cut, in order, nothing missing; then only the last second's.
            assert sequences == list(range(len(sequences))), feed.stream
        lost = [sent for sent in feed.sent if sent[0] > sequences[-1]]
        if lost:
            oldest_lost_s = max(oldest_lost_s, (last_sent_ns - lost[0][1]) / NS)
    assert oldest_lost_s <= LOSS_BOUND_S, (
        f"lost messages published {oldest_lost_s:.2f} s before the last one it received"
    )
    sent = sum(len(f.sent) for f in feeds)
    print(
        f"\nSIGKILL: kept {kept} of {sent};"
        f" the oldest lost was published {oldest_lost_s:.2f} s before the last sent"
    )


# --- 2 and 3: a long run over Zenoh ---------------------------------------------------------------


@dataclass
class LongRun:
    robot: str
    files: list[Path]
    feeds: list[Feed]
    details: dict[str, Any]
    returncode: int
    cpu_share: float
    publish_s: float  # how long the feeds took: longer on a loaded machine, and so more files


@pytest.fixture(scope="module")
def long_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LongRun]:
    """30 s of 15 Hz frames and 50 Hz estimates and twists into a logger that starts a new file
    every 10 s; the logger stopped with SIGTERM once it has every message."""
    tmp = tmp_path_factory.mktemp("long-run")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(BusConfig(router_listen=[endpoint]), "router"):
        bus = BusConfig(connect=[endpoint], connect_timeout_s=5.0)
        with open_session(bus, "tool") as tool:
            robot = unique_robot()
            graph = write_graph(tmp, robot, bus, max_file_s=FILE_S)
            feeds = [
                Feed("sensor/frame", 15.0, frames(), StreamKind.FRAME),
                Feed("estimator/estimate", 50.0, [estimate()]),
                Feed("controller/twist", 50.0, [twist()], StreamKind.COMMAND),
            ]
            with logger_process(graph, robot, tool) as proc:
                cpu, wall = cpu_seconds(proc.pid), time.monotonic()
                publish(tool, robot, feeds, LONG_RUN_S)
                publish_s = time.monotonic() - wall
                cpu_share = (cpu_seconds(proc.pid) - cpu) / publish_s
                total = sum(len(f.sent) for f in feeds)
                answers: list[dict[str, Any]] = []

                def recorded_all() -> bool:
                    answer = query_health(tool, robot, "logger", timeout_s=2.0)
                    answers.append({} if answer is None else dict(answer.details))
                    return answers[-1].get("messages") == total

                # Generous: beside busy processes the logger may still be writing, or answer late.
                wait_until(recorded_all, 60.0, 0.2)
                proc.send_signal(signal.SIGTERM)
                returncode = proc.wait(30)
    files = sorted((tmp / "rec").glob("*.mcap"), key=lambda p: int(p.stem.rsplit("-", 1)[1]))
    print(f"\nlogger CPU at 15 Hz frames + 2 x 50 Hz: {cpu_share:.1%} of a core")
    yield LongRun(robot, files, feeds, answers[-1], returncode, cpu_share, publish_s)
    shutil.rmtree(tmp, ignore_errors=True)  # half a gigabyte of frames


def test_a_long_run_loses_nothing_and_splits_into_valid_files(long_run: LongRun) -> None:
    robot, feeds = long_run.robot, long_run.feeds
    total = sum(len(f.sent) for f in feeds)
    assert [len(f.sent) for f in feeds] == [450, 1500, 1500]
    details = long_run.details
    assert details.get("messages") == total, f"the logger recorded {details.get('messages')} of {total}"
    assert details["executor.dropped.recording"] == 0
    assert long_run.returncode == 0  # SIGTERM: the last file closed properly
    files = long_run.files
    assert [p.name for p in files] == [f"{robot}-{n}.mcap" for n in range(len(files))]
    # 30 s in files of 10 s: three, or one more for a file begun at a boundary (more if it lagged).
    assert 3 <= len(files) <= math.ceil(long_run.publish_s / FILE_S) + 1, [p.name for p in files]
    assert details["files"] == len(files) and details["chunks"] >= len(files)
    topics = {f"vbt/{robot}/{f.stream}" for f in feeds}

    counted: dict[str, list[int]] = defaultdict(list)
    for path in files:
        rec = info(path)
        assert rec.ending.intact and rec.ending.summary, f"{path.name}: {rec.ending.detail}"
        assert {c.topic for c in rec.channels} == topics  # every channel in every file
        assert METADATA <= set(rec.metadata), sorted(rec.metadata)
        assert rec.missing == 0 and all(c.gap_count == c.out_of_order == 0 for c in rec.channels), path.name
        assert rec.start_ns is not None and rec.end_ns is not None
        assert rec.end_ns - rec.start_ns < FILE_S * NS, path.name
        read = by_topic(path)  # mcap's own reader agrees, message for message
        assert sum(map(len, read.values())) == rec.messages
        for topic, sequences in read.items():
            counted[topic] += sequences
    # Across the files, each stream whole: every number once, in order (counted, not only gaps).
    for feed in feeds:
        assert counted[f"vbt/{robot}/{feed.stream}"] == [seq for seq, _ in feed.sent], feed.stream
    assert long_run.cpu_share < 0.5, f"the logger took {long_run.cpu_share:.0%} of a core"


def test_every_channel_reads_back_msgpack_with_its_models_json_schema(long_run: LongRun) -> None:
    stamps = {f"vbt/{long_run.robot}/{f.stream}": dict(f.sent) for f in long_run.feeds}
    streams = {f"vbt/{long_run.robot}/{f.stream}": type(f.messages[0]) for f in long_run.feeds}
    checked = 0
    for path in long_run.files:
        with path.open("rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None
            for channel in summary.channels.values():
                schema = summary.schemas[channel.schema_id]
                model = streams[channel.topic]
                # Frames are packed without loss (shared/frame_codec.py); the rest as they travelled.
                packed = model is TactileFrame
                assert channel.message_encoding == (FRAME_ENCODING if packed else "msgpack")
                assert (schema.name, schema.encoding) == (model.__name__, "jsonschema")
                assert MESSAGE_TYPES[schema.name] is model
                assert json.loads(schema.data) == model.model_json_schema()
            for schema, channel, message in reader.iter_messages():
                # No jsonschema package here: the model the schema was made from validates it.
                data = (
                    unpack_frame(message.data) if channel.message_encoding == FRAME_ENCODING else message.data
                )
                decoded = decode(MESSAGE_TYPES[schema.name], data)
                assert type(decoded) is streams[channel.topic]
                assert decoded.header.seq == message.sequence
                sent_stamp = stamps[channel.topic][message.sequence]
                assert decoded.header.stamp_ns == message.publish_time == sent_stamp
                assert message.log_time >= message.publish_time  # received after it was stamped
                checked += 1
    assert checked == sum(len(f.sent) for f in long_run.feeds)


# --- 4: bad input ------------------------------------------------------------------------------------


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def small_recording(path: Path, n: int = 50) -> Path:
    types = {"controller/twist": TwistCommand}
    node = LoggerNode(LoggerConfig(out_dir=str(path), views=False), "r", types, {"graph": "{}"})
    node.start(0)
    for i in range(n):
        message = twist()
        stamp = NS + i * 20_000_000
        message.header = Header(stamp_ns=stamp, seq=i)
        node.on_record("controller/twist", encode(message), stamp, stamp, i)
    node.close()
    assert node.path is not None
    return node.path


def test_bad_input_is_refused_clearly(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "missing.mcap"
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for bad, reason in ((missing, "no such file"), (text, "not an MCAP file"), (empty, "an empty file")):
        for argv in (["info", str(bad)], ["info", str(bad), "--json"], ["recover", str(bad), "-o", "x.mcap"]):
            assert main(argv) == 2, argv
            err = capsys.readouterr().err
            assert reason in err and str(bad) in err, err
    assert not (tmp_path / "x.mcap").exists() and not Path("x.mcap").exists()

    good = small_recording(tmp_path / "rec")
    before = digest(good)
    for same in (good, good.parent / ".." / good.parent.name / good.name):
        assert main(["recover", str(good), "-o", str(same)]) == 2
        assert "that is the input" in capsys.readouterr().err
    assert main(["recover", str(good), "-o", str(good), "--force"]) == 2  # not even on purpose
    capsys.readouterr()
    assert digest(good) == before and sorted(p.name for p in good.parent.iterdir()) == [good.name]
    # Another existing file is kept unless asked.
    other = tmp_path / "other.mcap"
    other.write_text("keep me")
    assert main(["recover", str(good), "-o", str(other)]) == 2
    assert "exists" in capsys.readouterr().err and other.read_text() == "keep me"
    assert main(["recover", str(good), "-o", str(other), "--force"]) == 0
    assert "kept 50 messages" in capsys.readouterr().out
    assert sum(map(len, by_topic(other).values())) == 50
    # As a command: the exit status and one line, no traceback.
    done = vbt("recover", str(text), "-o", str(tmp_path / "y.mcap"))
    assert done.returncode == 2 and "Traceback" not in done.stderr
    expected = f"vbt recover: {text}: not an MCAP file (no MCAP magic at its start)"
    assert done.stderr.strip().splitlines() == [expected]


# --- the logger node in one process: chunk ages, rotation, torn and damaged files ---------------------


def test_a_chunk_holds_at_most_chunk_max_s_even_when_the_bus_goes_quiet(tmp_path: Path) -> None:
    node = LoggerNode(
        LoggerConfig(out_dir=str(tmp_path), views=False), "r", {"controller/twist": TwistCommand}, {}
    )
    assert node.rate_hz == 10.0  # the age is checked ten times per chunk_max_s
    node.start(0)
    payload = encode(twist())
    t = 0
    for i in range(500):  # 5 s at 100 Hz, small messages: the byte size is never reached
        t = NS + i * 10_000_000
        node.on_record("controller/twist", payload, t, t, i)
        if i % 10 == 0:
            node.on_timer(t)
    flushed = node.chunks
    assert 4 <= flushed <= 5
    node.on_timer(t + NS)  # quiet for a second: the timer writes the open chunk
    assert node.chunks == flushed + 1
    node.close()
    with node.path.open("rb") as f:  # type: ignore[union-attr]
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == flushed + 1
    for chunk in summary.chunk_indexes:
        assert chunk.message_end_time - chunk.message_start_time < NS


def test_files_rotate_by_size_each_complete_with_every_channel(tmp_path: Path) -> None:
    limit = 1 << 16
    config = LoggerConfig(out_dir=str(tmp_path), max_file_bytes=limit, chunk_size_bytes=8192, views=False)
    types = {"controller/twist": TwistCommand, "estimator/estimate": FeatureEstimate}
    node = LoggerNode(config, "r", types, {"graph": "{}", "version": "1"})
    node.start(0)
    rng = np.random.default_rng(1)
    noisy = estimate()
    for i in range(400):  # twists first, then only estimates (random numbers: they do not compress)
        stream = "controller/twist" if i < 100 else "estimator/estimate"
        noisy.x, noisy.P = rng.normal(size=10), rng.normal(size=(10, 10))
        payload = encode(twist() if i < 100 else noisy)
        t = NS + i * 1_000_000
        node.on_record(stream, payload, t, t, i if i < 100 else i - 100)
    node.close()
    files = sorted(tmp_path.iterdir(), key=lambda p: int(p.stem.split("-")[1]))
    assert len(files) >= 3 and node.files == len(files)
    counts: dict[str, list[int]] = defaultdict(list)
    both = {"vbt/r/controller/twist", "vbt/r/estimator/estimate"}
    for k, path in enumerate(files):
        rec = info(path)
        assert rec.ending.intact and set(rec.metadata) == {"graph", "version"}
        # Every channel seen so far is registered again, with its schema, in each new file.
        assert k == 0 or {c.topic for c in rec.channels} == both
        assert all(c.schema_encoding == "jsonschema" for c in rec.channels)
        summary_allowance = 16 * 1024  # the summary repeats the schemas and indexes every chunk
        assert path.stat().st_size <= limit + summary_allowance, path.name
        for topic, sequences in by_topic(path).items():
            counts[topic] += sequences
    assert counts["vbt/r/controller/twist"] == list(range(100))
    assert counts["vbt/r/estimator/estimate"] == list(range(300))


def test_a_torn_chunk_ends_the_reading_and_a_damaged_one_is_skipped(tmp_path: Path) -> None:
    config = LoggerConfig(out_dir=str(tmp_path / "rec"), chunk_size_bytes=4096, views=False)
    node = LoggerNode(config, "r", {"controller/twist": TwistCommand}, {"graph": "{}"})
    node.start(0)
    originals = []
    for i in range(300):
        message = twist()
        message.header = Header(stamp_ns=NS + i * 1_000_000, seq=i)
        originals.append(encode(message))
        node.on_record("controller/twist", originals[-1], NS + i * 1_000_000, NS + i * 1_000_000, i)
    node.close()
    assert node.path is not None
    data = node.path.read_bytes()
    with node.path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 5

    # Cut in the middle of the fourth chunk: the first three come back, the torn one is named.
    torn = chunks[3]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: torn.chunk_start_offset + torn.chunk_length // 2])
    rec = info(cut)
    assert not rec.ending.clean and rec.ending.torn_record == "chunk"
    assert rec.ending.torn_start_ns == torn.message_start_time
    before = [m for i, m in enumerate(originals) if NS + i * 1_000_000 < torn.message_start_time]
    assert rec.messages == len(before) and rec.chunks == 3
    result = recover(cut, tmp_path / "cut-recovered.mcap")
    assert result.messages == len(before)
    with result.out.open("rb") as f:
        assert [m.data for _, _, m in make_reader(f).iter_messages()] == before  # byte for byte

    # One flipped byte in the second chunk's data: that chunk is skipped, the rest read.
    damaged = chunks[1]
    broken = bytearray(data)
    broken[damaged.chunk_start_offset + damaged.chunk_length - 20] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(broken))
    rec = info(bad)
    assert rec.ending.clean and not rec.ending.intact
    assert [d.offset for d in rec.ending.damaged_chunks] == [damaged.chunk_start_offset]
    inside = [
        m
        for i, m in enumerate(originals)
        if damaged.message_start_time <= NS + i * 1_000_000 <= damaged.message_end_time
    ]
    assert rec.messages == len(originals) - len(inside)
    assert rec.channels[0].missing == len(inside) and rec.channels[0].gap_count == 1  # info sees the hole
    assert recover(bad, tmp_path / "bad-recovered.mcap").messages == len(originals) - len(inside)


def test_a_file_that_cannot_be_opened_is_retried_and_what_it_missed_counted(tmp_path: Path) -> None:
    out = tmp_path / "rec"
    node = LoggerNode(
        LoggerConfig(out_dir=str(out), max_file_s=1.0, views=False),
        "r",
        {"controller/twist": TwistCommand},
        {},
    )
    node.start(0)
    payload = encode(twist())
    for i in range(10):
        node.on_record("controller/twist", payload, NS + i * 50_000_000, 0, i)
    out.rename(tmp_path / "moved")
    out.write_text("in the way")  # the next file's folder cannot be made
    with pytest.raises(OSError):
        node.on_record("controller/twist", payload, 2 * NS, 0, 10)  # rotates: the open fails, it raises
    for i in range(11, 15):  # within the second after: not tried again, counted
        node.on_record("controller/twist", payload, 2 * NS + (i - 10) * 100_000_000, 0, i)
    assert node.unwritten == 5 and node.messages == 10
    out.unlink()
    (tmp_path / "moved").rename(out)
    node.on_record("controller/twist", payload, 3 * NS + 1, 0, 15)  # a second later: a new file
    node.close()
    assert node.health_details()["unwritten"] == 5 and node.messages == 11
    files = sorted(out.iterdir())
    assert [p.name for p in files] == ["r-0.mcap", "r-1.mcap"]
    assert [info(p).ending.intact for p in files] == [True, True]
    assert by_topic(files[1]) == {"vbt/r/controller/twist": [15]}
