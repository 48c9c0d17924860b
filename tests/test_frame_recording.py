"""The logger stores tactile frames packed without loss, and every reader gives them back as they
travelled (services/frame_recording.py, shared/frame_codec.py)."""

from __future__ import annotations

from pathlib import Path

from services.frame_recording import FramePolicy
from services.graph import DEFAULT_GRAPH, GraphConfig, build_node, load_graph
from shared.frame_codec import FRAME_ENCODING
from shared.messages import Header, JointState, TactileFrame, encode
from shared.recording import RecordingReader, read_index
from shared.recording_info import info
from tests.test_frame_codec import rendered_frame

NS = 1_000_000_000
FRAME_HZ = 15


def logger_graph(out_dir: Path, **logger: object) -> GraphConfig:
    data = load_graph(DEFAULT_GRAPH).model_dump(mode="json")
    data["logger"].update(out_dir=str(out_dir), **logger)
    return GraphConfig.model_validate(data)


def record(graph: GraphConfig, seconds: float) -> tuple[Path, list[bytes], list[bytes]]:
    """``seconds`` of frames at 15 Hz and joint states at 125 Hz through a logger; the file and
    the frames' and joint states' payloads as sent."""
    node = build_node("logger", graph)
    node.start(0)
    frames = [rendered_frame(seed) for seed in range(3)]  # three distinct frames, repeated
    sent_frames, sent_joints = [], []
    t_frames = [round(i * NS / FRAME_HZ) for i in range(int(seconds * FRAME_HZ))]
    t_joints = [round(i * NS / 125) for i in range(int(seconds * 125))]
    events = sorted(
        [(t, "frame", i) for i, t in enumerate(t_frames)] + [(t, "joint", i) for i, t in enumerate(t_joints)]
    )
    for t, kind, i in events:
        if kind == "frame":
            payload = frames[i % 3]
            node.on_record("sensor/frame", payload, 10 * NS + t, t, i)
            sent_frames.append(payload)
        else:
            joint = JointState(header=Header(stamp_ns=t, seq=i), q=[0.1 * i % 1] * 7, q_dot=[0.0] * 7)
            payload = encode(joint)
            node.on_record("bridge/joint_state", payload, 10 * NS + t, t, i)
            sent_joints.append(payload)
    node.close()
    return node.path, sent_frames, sent_joints


def test_frames_are_packed_and_read_back_byte_for_byte(tmp_path: Path) -> None:
    path, frames, joints = record(logger_graph(tmp_path, frames_hz=None, frame_views_hz=1.0), 2.0)
    summary = info(path)
    encodings = {c.topic: c.message_encoding for c in summary.channels}
    assert encodings["vbt/sim/sensor/frame"] == FRAME_ENCODING
    assert encodings["vbt/sim/bridge/joint_state"] == "msgpack"
    reader = RecordingReader(path)
    by_topic: dict[str, list[bytes]] = {}
    for m in reader.messages():
        by_topic.setdefault(m.topic, []).append(m.data)
    assert by_topic["vbt/sim/sensor/frame"] == frames
    assert by_topic["vbt/sim/bridge/joint_state"] == joints
    replayed = read_index(path).messages(["vbt/sim/sensor/frame"])  # `vbt replay`'s way in
    assert [r.data for r in replayed] == frames
    # Stored once and small: the frames' raw bytes dominate the input, not the file.
    assert path.stat().st_size < 0.4 * sum(len(f) for f in frames)
    # The frames' Foxglove views at 1 Hz: two seconds, two or three of each.
    counts = {c.topic: c.messages for c in summary.channels}
    assert 2 <= counts["/sensor/frame/rgb"] <= 3


def test_by_default_every_second_frame_is_kept_and_a_view_every_5_s(tmp_path: Path) -> None:
    path, frames, _ = record(logger_graph(tmp_path), 6.0)
    kept = [m.data for m in RecordingReader(path).messages() if m.topic == "vbt/sim/sensor/frame"]
    assert kept == frames[::2]  # 15 Hz sent, 7.5 Hz kept, each byte for byte
    counts = {c.topic: c.messages for c in info(path).channels}
    assert 1 <= counts["/sensor/frame/rgb"] <= 2
    # A view is of a recorded frame: its number is one of theirs.
    numbers: dict[str, set[int]] = {}
    for m in RecordingReader(path).messages():
        numbers.setdefault(m.topic, set()).add(m.sequence)
    assert numbers["/sensor/frame/rgb"] <= numbers["vbt/sim/sensor/frame"]


def test_raw_frames_a_lower_rate_and_no_views_are_options(tmp_path: Path) -> None:
    raw, frames, _ = record(
        logger_graph(tmp_path / "raw", frames="raw", frames_hz=None, frame_views_hz=None), 1.0
    )
    summary = info(raw)
    encodings = {c.topic: c.message_encoding for c in summary.channels}
    counts = {c.topic: c.messages for c in summary.channels}
    assert encodings["vbt/sim/sensor/frame"] == "msgpack"
    assert counts["vbt/sim/sensor/frame"] == len(frames) == counts["/sensor/frame/rgb"]
    assert [m.data for m in RecordingReader(raw).messages() if m.topic == "vbt/sim/sensor/frame"] == frames

    slow, frames, _ = record(logger_graph(tmp_path / "slow", frames_hz=5.0, frame_views_hz=0.0), 2.0)
    counts = {c.topic: c.messages for c in info(slow).channels}
    assert 9 <= counts["vbt/sim/sensor/frame"] <= 11  # 5 of the 15 a second
    assert "/sensor/frame/rgb" not in counts or counts["/sensor/frame/rgb"] == 0


def test_the_policy_leaves_other_streams_alone() -> None:
    policy = FramePolicy("png", frames_hz=1.0, frame_views_hz=0.0)
    assert policy.store(JointState, b"abc", 0) == b"abc"
    assert policy.views_due(JointState, 0)
    assert policy.encoding(JointState, "msgpack") == "msgpack"
    assert policy.encoding(TactileFrame, "msgpack") == FRAME_ENCODING
    assert policy.store(TactileFrame, b"abc", 0) is not None
    assert policy.store(TactileFrame, b"abc", NS // 2) is None and policy.skipped == 1
    assert not policy.views_due(TactileFrame, 0)
