"""`vbt export FILE.mcap --ros2 OUT`: the rosbag2 reads back with rosbags, message for message."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from services.cli import main
from services.logger import LoggerConfig, LoggerNode
from services.tools.ros2_export import MODELS, RAW_ENCODINGS, export_ros2
from shared.messages import Health, ServiceState, decode, encode
from shared.recording import RecordingReader
from shared.ros2 import wire
from shared.ros2.convert import TOPICS, Converter
from shared.ros2.types import ros_types
from tests.test_logger import logged_graph, simulated_recording
from tests.test_ros2 import STAMP, pipeline_messages


def expected_bag(recording: Path, distro: str, namespace: str) -> dict[str, list[tuple[int, bytes]]]:
    """What the bag must hold: each raw message of a ROS 2 topic, converted, at its log time."""
    types, converter = ros_types(distro), Converter(ros_types(distro))
    out: dict[str, list[tuple[int, bytes]]] = {}
    reader = RecordingReader(recording)
    for m in reader.messages():
        model = MODELS.get(m.schema_name)
        if model is None or reader.channels[m.channel_id].message_encoding not in RAW_ENCODINGS:
            continue
        try:
            message = decode(model, m.data)
        except ValueError:
            continue
        robot = m.topic.split("/")[1]
        if isinstance(message, Health):
            pairs = [("diagnostics", converter.diagnostics(robot, [message], message.header.stamp_ns))]
        else:
            pairs = converter.convert(message)
        for topic_id, ros_message in pairs:
            name = wire.resolve(TOPICS[topic_id].name, namespace)
            out.setdefault(name, []).append(
                (m.log_time, types.serialize(ros_message, TOPICS[topic_id].ros_type))
            )
    return out


def read_bag(path: Path) -> tuple[dict[str, list[tuple[int, bytes]]], dict[str, object]]:
    from rosbags.rosbag2 import Reader

    got: dict[str, list[tuple[int, bytes]]] = {}
    with Reader(path) as reader:
        connections = {c.topic: c for c in reader.connections}
        for connection, timestamp, data in reader.messages():
            got.setdefault(connection.topic, []).append((timestamp, bytes(data)))
    return got, connections


@pytest.mark.parametrize("distro", ["kilted", "jazzy"])
def test_a_simulated_runs_bag_reads_back_message_for_message(tmp_path: Path, distro: str) -> None:
    simulated_recording(logged_graph(tmp_path / "rec"), until_s=1.0)
    recording = tmp_path / "rec" / "sim-0.mcap"
    result = export_ros2(recording, tmp_path / "bag", distro=distro)
    got, connections = read_bag(tmp_path / "bag")
    expected = expected_bag(recording, distro, "/sim")
    assert got == expected
    assert {
        "/sim/joint_states",
        "/tf",
        "/sim/cmd_twist",
        "/sim/contour_features",
        "/sim/contact_pose",
    } <= set(got)
    assert result.written == {topic: len(messages) for topic, messages in expected.items()}
    types = ros_types(distro)
    for topic, connection in connections.items():
        spec = next(s for s in TOPICS.values() if wire.resolve(s.name, "/sim") == topic)
        assert connection.msgtype == spec.ros_type
        assert connection.digest == types.type_hash(spec.ros_type)  # RIHS01 in the bag's metadata
        assert connection.ext.serialization_format == "cdr"
    assert (tmp_path / "bag" / "metadata.yaml").is_file()
    (file,) = (tmp_path / "bag").glob("*.mcap")
    # The storage: MCAP with ros2msg schemas (full definitions) and CDR channels, as rosbag2 writes.
    with file.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    schemas = {s.name: s.data.decode() for s in summary.schemas.values()}
    assert "float64[16] covariance" in schemas["vbt_msgs/msg/ContourFeatures"]
    assert "MSG: std_msgs/Header" in schemas["vbt_msgs/msg/ContourFeatures"]


def test_frames_health_and_bad_bytes(tmp_path: Path) -> None:
    frame, state, twist, estimate = pipeline_messages()
    health = Health(
        header=frame.header.model_copy(update={"frame_id": ""}),
        service="bridge",
        pid=12,
        state=ServiceState.READY,
        uptime_s=3.0,
    )
    streams = {
        "sensor/frame": type(frame),
        "bridge/joint_state": type(state),
        "controller/twist": type(twist),
        "estimator/estimate": type(estimate),
        "supervisor/health": Health,
    }
    logger = LoggerNode(LoggerConfig(out_dir=str(tmp_path / "rec"), views=False), "lab-arm", streams, {})
    logger.start(STAMP)
    for i, (stream, message) in enumerate(zip(streams, [frame, state, twist, estimate, health], strict=True)):
        logger.on_record(stream, encode(message), STAMP + i, message.header.stamp_ns, 0)
    logger.on_record("controller/twist", b"\x93not a twist", STAMP + 9, STAMP + 9, 1)
    logger.close()
    recording = tmp_path / "rec" / "lab-arm-0.mcap"
    result = export_ros2(recording, tmp_path / "bag")
    assert result.undecodable == 1 and result.namespace == "/lab_arm"
    got, _ = read_bag(tmp_path / "bag")
    assert got == expected_bag(recording, "kilted", "/lab_arm")
    assert set(got) == {
        "/lab_arm/tactile/image",
        "/lab_arm/tactile/depth",
        "/lab_arm/joint_states",
        "/tf",
        "/lab_arm/cmd_twist",
        "/lab_arm/contour_features",
        "/lab_arm/contact_pose",
        "/diagnostics",
    }
    types = ros_types("kilted")
    image = types.deserialize(got["/lab_arm/tactile/image"][0][1], "sensor_msgs/msg/Image")
    assert np.array_equal(np.asarray(image.data).reshape(frame.rgb.shape), frame.rgb)

    # The command: an existing OUT is refused without --force, replaced with it.
    assert main(["export", str(recording), "--ros2", str(tmp_path / "bag")]) == 2
    assert (
        main(["export", str(recording), "--ros2", str(tmp_path / "bag"), "--force", "--namespace", "/arm"])
        == 0
    )
    assert "/arm/cmd_twist" in read_bag(tmp_path / "bag")[0]
    assert not list(tmp_path.glob(".*partial"))


def test_bad_input_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "none.mcap"
    assert main(["export", str(missing), "--ros2", str(tmp_path / "bag")]) == 2
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "x.mcap").write_bytes(b"not mcap")
    assert main(["export", str(tmp_path / "x.mcap"), "--ros2", str(tmp_path / "bag")]) == 2
    assert main(["export", str(tmp_path / "x.mcap")]) == 2
    assert not (tmp_path / "bag").exists()
