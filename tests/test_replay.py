"""`vbt replay`: a recording back on the bus (byte for byte, in order, on time), a fresh pipeline
running on it, the segmenter and the estimator re-run offline, and what it says about bad input.

The recordings are made once per module in one process (``SimTrial``, the logger in the graph):
two seconds of the feature-level graph and three of the image-level one, on the straight edge.
"""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from services.cli import main
from services.estimator import EstimatorNode
from services.graph import DEFAULT_GRAPH, FEATURE_GRAPH, GraphConfig, build_node, load_graph
from services.tools.replay_live import restamp
from services.tools.run import SimTrial
from shared.frame_codec import FRAME_ENCODING
from shared.frame_codec import unpack as unpack_frame
from shared.messages import MESSAGE_TYPES, ContourMeasurement, FeatureEstimate, decode
from shared.pipeline.config import BusConfig
from shared.pipeline.node import Emits
from shared.tactile_model import TactileModel
from tests.helpers import running, wait_until

ROOT = Path(__file__).resolve().parents[1]
FEATURE_SPAN_S = 2.0
IMAGE_SPAN_S = 3.0
# How each stream travels (the pipeline's priorities): what the replay must send them with.
QOS = {
    "controller/twist": (zenoh.Priority.REAL_TIME, zenoh.CongestionControl.BLOCK),
    "sensor/frame": (zenoh.Priority.DATA, zenoh.CongestionControl.DROP),
}
STATE_QOS = (zenoh.Priority.DATA_HIGH, zenoh.CongestionControl.BLOCK)


def record(graph_path: Path, out: Path, until_s: float) -> Path:
    graph = load_graph(graph_path)
    nodes = graph.nodes if "logger" in graph.nodes else [*graph.nodes, "logger"]
    graph = graph.with_changes(scenario="straight-edge", out_dir=str(out), nodes=nodes)
    # Every frame recorded (the default keeps every second one): a rerun compares each measurement.
    data = graph.model_dump(mode="json")
    data["logger"]["frames_hz"] = None
    graph = GraphConfig.model_validate(data)
    trial = SimTrial(graph)
    try:
        trial.run(until_s=until_s)
    finally:
        trial.close()
    return out / "sim-0.mcap"


@pytest.fixture(scope="module")
def feature_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record(FEATURE_GRAPH, tmp_path_factory.mktemp("features"), FEATURE_SPAN_S)


@pytest.fixture(scope="module")
def image_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record(DEFAULT_GRAPH, tmp_path_factory.mktemp("image"), IMAGE_SPAN_S)


@dataclass(frozen=True)
class Sent:
    stream: str  # service/stream
    log_time_ns: int
    payload: bytes


def recorded(path: Path) -> list[Sent]:
    """The recording's bus traffic in log-time order (the mcap package itself: the ground truth),
    its raw channels; the Foxglove views ("/...") are no bus traffic, and the replay leaves them.
    A packed frame (shared/frame_codec.py) is unpacked: what travelled is what the replay sends."""
    with path.open("rb") as f:
        return [
            Sent(
                channel.topic.split("/", 2)[2],
                message.log_time,
                unpack_frame(message.data) if channel.message_encoding == FRAME_ENCODING else message.data,
            )
            for _, channel, message in make_reader(f).iter_messages(log_time_order=True)
            if channel.topic.startswith("vbt/")
        ]


@dataclass(frozen=True)
class Got:
    key: str
    payload: bytes
    priority: zenoh.Priority
    congestion: zenoh.CongestionControl
    t: float  # monotonic, at arrival

    @property
    def stream(self) -> str:
        return self.key.split("/", 2)[2]


class Collector:
    """Every sample of a robot's keys, with how it travelled."""

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self.items: list[Got] = []
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber(f"vbt/{robot}/**", self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        item = Got(
            str(sample.key_expr),
            sample.payload.to_bytes(),
            sample.priority,
            sample.congestion_control,
            time.monotonic(),
        )
        with self._lock:
            self.items.append(item)

    def take(self) -> list[Got]:
        with self._lock:
            items, self.items = self.items, []
        return items

    def close(self) -> None:
        self._subscriber.undeclare()


@pytest.fixture
def collector(tool: zenoh.Session, robot: str) -> Iterator[Collector]:
    c = Collector(tool, robot)
    yield c
    c.close()


def tool_graph(bus: BusConfig, tmp_path: Path) -> Path:
    """The feature-level graph with the test router's bus (what --config points the replay at)."""
    data = load_graph(FEATURE_GRAPH).model_dump(mode="json")
    data["bus"] = bus.model_dump(mode="json")
    path = tmp_path / "graph.json"
    path.write_text(json.dumps(data))
    return path


def settle(collector: Collector, expected: int, timeout_s: float = 5.0) -> list[Got]:
    """What arrived, once ``expected`` messages have (or the timeout passed), and a moment more
    (anything beyond would be a duplicate)."""
    items: list[Got] = []
    deadline = time.monotonic() + timeout_s
    while len(items) < expected and time.monotonic() < deadline:
        time.sleep(0.05)
        items += collector.take()
    time.sleep(0.2)
    return items + collector.take()


def check_replayed(got: list[Got], sent: list[Sent], rate: float | None) -> None:
    """Every message once, byte for byte, each key in the recorded order and with its stream's
    priority; across keys, a message is only overtaken by one of a higher priority sent in the
    same burst (Zenoh's priorities: at a paced rate, within a generous 2 s of it, since a busy
    machine delays a message by as long as it likes, the very first most)."""
    by_stream: dict[str, list[int]] = defaultdict(list)
    for i, s in enumerate(sent):
        by_stream[s.stream].append(i)
    assert sorted({g.stream for g in got}) == sorted(by_stream)
    position: dict[str, int] = defaultdict(int)
    order = []
    for g in got:
        assert (g.priority, g.congestion) == QOS.get(g.stream, STATE_QOS), g.stream
        indices = by_stream[g.stream]
        assert position[g.stream] < len(indices), f"{g.stream}: more messages than recorded"
        index = indices[position[g.stream]]
        position[g.stream] += 1
        assert g.payload == sent[index].payload, f"{g.stream} message {position[g.stream]} differs"
        order.append(index)
    missing = {s: len(i) - position[s] for s, i in by_stream.items() if position[s] != len(i)}
    assert not missing, f"missing: {missing}"
    rank = {s: {"controller/twist": 0, "sensor/frame": 2}.get(s, 1) for s in by_stream}  # 0 goes first
    window_ns = None if rate is None else 2e9 * rate
    for a, i in enumerate(order):
        for j in order[a + 1 :]:
            if j < i:  # sent[j] was sent before sent[i] but arrived after it
                assert rank[sent[i].stream] < rank[sent[j].stream], (sent[j].stream, sent[i].stream)
                if window_ns is not None:
                    assert sent[i].log_time_ns - sent[j].log_time_ns <= window_ns


# --- live, into a subscriber ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "rate"), [(["--rate", "1"], 1.0), (["--rate", "4"], 4.0), (["--max"], None)]
)
def test_replay_is_byte_identical_in_order_and_on_time(
    feature_recording: Path,
    bus: BusConfig,
    collector: Collector,
    robot: str,
    tmp_path: Path,
    args: list[str],
    rate: float | None,
) -> None:
    sent = recorded(feature_recording)
    span_s = (sent[-1].log_time_ns - sent[0].log_time_ns) / 1e9
    assert span_s == pytest.approx(FEATURE_SPAN_S, abs=0.05) and len(sent) > 500
    config = tool_graph(bus, tmp_path)
    argv = ["replay", str(feature_recording), "--config", str(config), "--robot", robot, "--allow-commands"]
    t0 = time.monotonic()
    assert main([*argv, *args]) == 0
    lasted = time.monotonic() - t0
    got = settle(collector, len(sent))
    check_replayed(got, sent, rate)
    # Paced: the last message goes no sooner than the recording's span (at the rate) after the
    # first, so the replay lasts at least that. Load only lengthens it (and how much is a
    # benchmark's figure); the arrivals are not timed, since a late first one shortens their span.
    if rate is not None:
        assert lasted >= 0.99 * span_s / rate, (lasted, span_s / rate)


def test_keys_select_by_shorthand_and_by_key_expression(
    feature_recording: Path, bus: BusConfig, collector: Collector, robot: str, tmp_path: Path
) -> None:
    sent = recorded(feature_recording)
    config = tool_graph(bus, tmp_path)
    argv = [
        "replay",
        str(feature_recording),
        "--config",
        str(config),
        "--robot",
        robot,
        "--max",
        "--allow-commands",
    ]
    assert main([*argv, "--keys", "bridge/*", f"vbt/{robot}/**/twist"]) == 0
    wanted = [
        s for s in sent if s.stream in ("bridge/joint_state", "bridge/applied_twist", "controller/twist")
    ]
    got = settle(collector, len(wanted))
    check_replayed(got, wanted, None)


def test_restamp_shifts_the_stamps_and_nothing_else(feature_recording: Path, image_recording: Path) -> None:
    schemas = _schemas(feature_recording) | _schemas(image_recording)
    sent = recorded(feature_recording) + recorded(image_recording)[:40]
    offset = 1_700_000_000_123_456_789
    shifted_fields = 0
    for s in sent:
        assert restamp(s.payload, 0) == s.payload  # packed again, byte for byte
        model = MESSAGE_TYPES[schemas[f"vbt/sim/{s.stream}"]]
        before, after = decode(model, s.payload), decode(model, restamp(s.payload, offset))
        assert after.header.stamp_ns == before.header.stamp_ns + offset
        a, b = before.model_dump(), after.model_dump()
        for name, value in a.items():
            if name == "header":
                assert b[name] | {"stamp_ns": 0} == value | {"stamp_ns": 0}
            elif name.endswith("_ns") and value is not None:
                assert b[name] == value + offset
                shifted_fields += 1
            elif isinstance(value, np.ndarray):
                np.testing.assert_array_equal(b[name], value)
            else:
                assert b[name] == value, name
    assert shifted_fields > 100  # the estimates' and twists' stamps of their inputs, the safety's since


def _schemas(path: Path) -> dict[str, str]:
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}


# --- a fresh pipeline on the replay -----------------------------------------------------------------


def test_a_fresh_segmenter_and_estimator_run_on_the_replay(
    image_recording: Path,
    bus: BusConfig,
    tool: zenoh.Session,
    collector: Collector,
    robot: str,
    tmp_path: Path,
) -> None:
    with image_recording.open("rb") as f:
        reader = make_reader(f)
        graph = GraphConfig.model_validate(
            json.loads(next(m for m in reader.iter_metadata() if m.name == "graph").metadata["value"])
        )
    model = TactileModel()
    nodes = [build_node("segmenter", graph, model), build_node("estimator", graph, model)]
    sent = recorded(image_recording)
    frames = sum(s.stream == "sensor/frame" for s in sent)
    config = tool_graph(bus, tmp_path)
    with running(nodes, robot, bus, ["segmenter", "estimator"], tool=tool):
        # The recorded frames and joint states only: the live services publish the rest. The
        # estimator ignores joint states of a past run: the stamps are shifted to now.
        argv = ["replay", str(image_recording), "--config", str(config), "--robot", robot, "--restamp"]
        assert main([*argv, "--keys", "sensor/frame", "bridge/joint_state"]) == 0
        got: list[Got] = []

        def initialized_estimate() -> bool:  # the segmenter's and the estimator's work, however slow
            got.extend(collector.take())
            return any(
                g.stream == "estimator/estimate" and decode(FeatureEstimate, g.payload).initialized
                for g in got
            )

        assert wait_until(initialized_estimate, 30.0), "no estimate built on the replayed frames"
        time.sleep(0.5)  # the last frame's measurement, the last estimates
        got.extend(collector.take())
    by_stream: dict[str, list[Got]] = defaultdict(list)
    for g in got:
        by_stream[g.stream].append(g)
    # Frames are dropped rather than queued when the bus is congested (a busy machine): some, never
    # more than recorded.
    assert 0 < len(by_stream["sensor/frame"]) <= frames
    assert all((g.priority, g.congestion) == QOS["sensor/frame"] for g in by_stream["sensor/frame"])
    frame_stamps = {msgpack.unpackb(g.payload)["header"]["stamp_ns"] for g in by_stream["sensor/frame"]}
    assert min(frame_stamps) > time.time_ns() - 60e9  # stamped at the replay, not in the simulation
    measurements = [decode(ContourMeasurement, g.payload) for g in by_stream["segmenter/measurement"]]
    # The segmenter keeps only the newest frame: how many it skips is the machine's load.
    assert measurements and {m.header.stamp_ns for m in measurements} <= frame_stamps
    assert sum(m.contact for m in measurements) >= 0.9 * len(measurements)
    estimates = [decode(FeatureEstimate, g.payload) for g in by_stream["estimator/estimate"]]
    assert {e.last_contact_stamp_ns for e in estimates if e.initialized} <= frame_stamps


# --- offline re-run ----------------------------------------------------------------------------------


def read_diff(path: Path) -> dict[tuple[str, str], dict[str, str]]:
    with path.open() as f:
        return {(row["stream"], row["field"]): row for row in csv.DictReader(f)}


def test_rerun_reproduces_the_recording_and_shows_a_changed_method(
    image_recording: Path, tmp_path: Path
) -> None:
    same = tmp_path / "same"
    assert main(["replay", str(image_recording), "--rerun", "segmenter,estimator", "--out", str(same)]) == 0
    summary = json.loads((same / "summary.json").read_text())
    assert summary["services"] == ["segmenter", "estimator"] and summary["segmenter"]["method"] == "nnalf"
    sent = recorded(image_recording)
    frames = sum(s.stream == "sensor/frame" for s in sent)
    assert summary["frames"] == frames and summary["frames_per_second"] > 0
    m = summary["streams"]["segmenter/measurement"]
    # Same code, same frames: a measurement of every frame, each as recorded.
    assert m["rerun"] == frames
    assert m["matched"] == m["recorded"] == sum(s.stream == "segmenter/measurement" for s in sent)
    assert m["contact"]["agreement"] == 1.0 and m["contact"]["both"] > 0.9 * m["matched"]
    for name, stats in m["abs_diff"].items():
        tolerance = 1e-3 if stats["unit"] == "px" else 1e-6
        assert stats["n"] == m["contact"]["both"] and stats["max"] <= tolerance, name
    e = summary["streams"]["estimator/estimate"]
    assert e["matched"] == e["recorded"] and e["initialized"]["agreement"] == 1.0
    assert all(s["max"] <= 1e-6 for s in e["abs_diff"].values())
    diff = read_diff(same / "diff.csv")
    assert float(diff[("segmenter/measurement", "s1_v")]["max"]) <= 1e-3

    # A classical extractor through a changed graph: the new points differ measurably.
    graph = json.loads(_metadata(image_recording)["graph"])
    graph["segmenter"]["method"] = "ealf"
    config = tmp_path / "ealf.json"
    config.write_text(json.dumps(graph))
    changed = tmp_path / "ealf"
    argv = ["replay", str(image_recording), "--rerun", "segmenter,estimator", "--out", str(changed)]
    assert main([*argv, "--config", str(config)]) == 0
    diff = read_diff(changed / "diff.csv")
    assert int(diff[("segmenter/measurement", "s1_v")]["n"]) > 0.9 * frames
    assert float(diff[("segmenter/measurement", "s1_v")]["median"]) > 0.2  # px
    assert float(diff[("estimator/estimate", "xi_r")]["median"]) > 1e-5  # m
    summary = json.loads((changed / "summary.json").read_text())
    assert summary["streams"]["segmenter/measurement"]["methods"] == {
        "recorded": ["nnalf"],
        "rerun": ["ealf"],
    }


def test_rerun_of_the_estimator_alone_takes_the_recorded_measurements(
    feature_recording: Path, tmp_path: Path
) -> None:
    sent = recorded(feature_recording)
    counts = {s: sum(m.stream == s for m in sent) for s in ("features/measurement", "bridge/joint_state")}
    same = tmp_path / "same"
    assert main(["replay", str(feature_recording), "--rerun", "estimator", "--out", str(same)]) == 0
    summary = json.loads((same / "summary.json").read_text())
    assert summary["services"] == ["estimator"] and summary["inputs"] == counts
    e = summary["streams"]["estimator/estimate"]
    assert e["rerun"] == e["matched"] == e["recorded"] == sum(m.stream == "estimator/estimate" for m in sent)
    assert e["initialized"]["agreement"] == 1.0 and e["initialized"]["both"] > 0.9 * e["matched"]
    assert all(stats["max"] <= 1e-9 for stats in e["abs_diff"].values())

    # The filter changed (each measurement applied when it arrives, not at its capture): it shows.
    graph = json.loads(_metadata(feature_recording)["graph"])
    graph["estimator"]["delayed_update"] = False
    config = tmp_path / "arrival.json"
    config.write_text(json.dumps(graph))
    changed = tmp_path / "arrival"
    argv = [
        "replay",
        str(feature_recording),
        "--rerun",
        "estimator",
        "--out",
        str(changed),
        "--config",
        str(config),
    ]
    assert main(argv) == 0
    diff = read_diff(changed / "diff.csv")
    # 100 times the same filter's bound above. (It was 1e-6 under the paper's white noise, a depth
    # error of 0.05 mm; NNaLF's measured depth errors are about 1 micrometre: the filters differ less.)
    assert float(diff[("estimator/estimate", "xi_delta")]["median"]) > 1e-7  # m


def test_a_handler_that_raises_in_a_rerun_meets_the_executors_policy(
    feature_recording: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The re-run is the in-process executor's: a handler that raises is kept as a fault, the
    control-path estimator latches (no estimate after it), and the run goes on to its end."""
    real = EstimatorNode.on_timer
    calls = 0

    def breaks_once(self: EstimatorNode, now_ns: int) -> Emits:
        nonlocal calls
        calls += 1
        if calls == 40:
            raise RuntimeError("a broken filter")
        return real(self, now_ns)

    monkeypatch.setattr(EstimatorNode, "on_timer", breaks_once)
    out = tmp_path / "broken"
    assert main(["replay", str(feature_recording), "--rerun", "estimator", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["faults"] == ["estimator: on_timer raised RuntimeError: a broken filter"]
    e = summary["streams"]["estimator/estimate"]
    assert 0 < e["rerun"] < e["recorded"] and e["rerun"] == e["matched"]
    assert calls > 40  # the run went on
    assert "a handler raised: estimator: on_timer raised RuntimeError" in capsys.readouterr().err


def _metadata(path: Path) -> dict[str, str]:
    with path.open("rb") as f:
        return {m.name: m.metadata["value"] for m in make_reader(f).iter_metadata()}


# --- Ctrl-C and bad input ----------------------------------------------------------------------------


def test_ctrl_c_ends_a_looping_replay(
    feature_recording: Path, bus: BusConfig, collector: Collector, robot: str, tmp_path: Path
) -> None:
    config = tool_graph(bus, tmp_path)
    argv = ["replay", str(feature_recording), "--config", str(config), "--robot", robot, "--loop"]
    process = subprocess.Popen(
        [sys.executable, "-m", "services.cli", *argv], cwd=ROOT, stderr=subprocess.PIPE, text=True
    )
    try:
        assert wait_until(lambda: len(collector.items) > 50, 30.0), "the replay did not start"
        process.send_signal(signal.SIGINT)
        # It ends (a loop that ignored the signal never would); how soon is load's.
        assert process.wait(30.0) is not None
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 0
    assert "interrupted: replayed" in process.stderr.read()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["/nonexistent/run.mcap"], "no such file"),
        (["NOT_MCAP"], "not an MCAP file"),
        (["CUT_SHORT"], "ends before its footer"),
        (["DIR"], "not a file"),
        (["RECORDING", "--rerun", "segmenter,controller", "--out", "OUT"], "'controller' cannot be re-run"),
        (["RECORDING", "--rerun", "segmenter", "--out", "OUT"], "reads sensor/frame, which the recording"),
        (["RECORDING", "--rerun", "estimator"], "--rerun needs --out"),
        (["RECORDING", "--rate", "0"], "--rate must be a positive number"),
        (["RECORDING", "--rate", "nan"], "--rate must be a positive number"),
        (["RECORDING", "--rate", "2", "--restamp"], "--restamp needs --rate 1"),
        (["RECORDING", "--keys", "sensor/frame"], "matches no recorded key"),
        (["RECORDING", "--keys", "controller/twist"], "selects command keys"),
        (["RECORDING", "--rerun", "estimator", "--out", "OUT", "--allow-commands"], "belong to the live"),
        (["RECORDING", "--keys", "a//b"], "is no key expression"),
        (["RECORDING", "--robot", "Not A Name"], "a robot name is"),
    ],
)
def test_bad_input_is_a_clear_error_with_status_2(
    feature_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is no MCAP file, only some text that looks like nothing\n" * 4)
    out = tmp_path / "out"
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(feature_recording.read_bytes()[:20_000])  # a logger killed mid-run
    names = {
        "RECORDING": str(feature_recording),
        "NOT_MCAP": str(junk),
        "CUT_SHORT": str(cut),
        "DIR": str(tmp_path),
        "OUT": str(out),
    }
    assert main(["replay", *(names.get(a, a) for a in args)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not out.exists()


# --- commands: never beside a bridge ------------------------------------------------------------------

COMMAND_STREAMS = ("controller/twist", "controller/safety")


def test_replay_leaves_out_the_command_keys_unless_allowed(
    feature_recording: Path,
    bus: BusConfig,
    collector: Collector,
    robot: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    sent = recorded(feature_recording)
    assert {s.stream for s in sent} >= set(COMMAND_STREAMS)
    config = tool_graph(bus, tmp_path)
    assert main(["replay", str(feature_recording), "--config", str(config), "--robot", robot, "--max"]) == 0
    wanted = [s for s in sent if s.stream not in COMMAND_STREAMS]
    got = settle(collector, len(wanted))
    # Every other stream, each message once (the replay signs what it stands in for: the bytes
    # are the signer's test's); not one command.
    counts: dict[str, int] = defaultdict(int)
    for g in got:
        counts[g.stream] += 1
    expected: dict[str, int] = defaultdict(int)
    for s in wanted:
        expected[s.stream] += 1
    assert counts == expected
    assert "command keys left out" in capsys.readouterr().err


def test_command_keys_are_refused_beside_a_live_bridge(
    feature_recording: Path,
    bus: BusConfig,
    tool: zenoh.Session,
    collector: Collector,
    robot: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from shared.bus import alive_key

    config = tool_graph(bus, tmp_path)
    argv = ["replay", str(feature_recording), "--config", str(config), "--robot", robot, "--allow-commands"]
    token = tool.liveliness().declare_token(alive_key(robot, "bridge"))  # what a live bridge holds
    try:
        assert main([*argv, "--max"]) == 2
    finally:
        token.undeclare()
    assert "a bridge of robot" in capsys.readouterr().err
    time.sleep(0.3)
    assert collector.take() == []  # refused before the first message

    # A bridge that comes up during the replay stops it before its next command.
    result: list[int] = []
    replay = threading.Thread(target=lambda: result.append(main([*argv, "--loop"])))
    replay.start()
    try:
        assert wait_until(lambda: any(g.stream == "controller/twist" for g in collector.items), 30.0)
        token = tool.liveliness().declare_token(alive_key(robot, "bridge"))
        up = time.monotonic()
        replay.join(10.0)
        assert not replay.is_alive() and result == [2]
    finally:
        token.undeclare()
    # Nothing commanded once the token could have been seen (Zenoh delivers it within milliseconds).
    late = [g for g in collector.take() if g.stream in COMMAND_STREAMS and g.t > up + 0.5]
    assert late == []
