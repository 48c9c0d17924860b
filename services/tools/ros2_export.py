"""`vbt export FILE.mcap --ros2 OUT`: a recording as a rosbag2 that ROS 2 plays.

OUT is a rosbag2 folder (``metadata.yaml`` and one MCAP file; storage ``mcap``, serialization
``cdr``, each topic's ``ros2msg`` definition and RIHS01 hash), written by rosbags, with the topics
the ``ros2`` service publishes live (shared/ros2/convert.py) converted from the recording's raw
channels: tactile/image and tactile/depth from the frames, joint_states and /tf from the joint
states, cmd_twist from the twists, contour_features and contact_pose from the estimates, and
/diagnostics from any health messages the recording holds. Each message's bag time is its log
time (when the logger received it, what `ros2 bag play` paces by); its header stamp is the
capture stamp, as live.

A recording cut short (a logger killed) is read as far as it goes (shared/recording.py). A message
that does not decode is counted and left out; an existing OUT is refused unless ``--force``
(which replaces it); FILE is never written. ``--distro`` (kilted, jazzy) picks the type hashes and
the rosbag2 version (9 and 8) a ROS 2 machine of that distribution reads; ``--namespace`` the
namespace of the relative topics (default: the robot's, as live).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.commands import add_command
from services.ros2 import Ros2Config, namespace_of
from shared.frame_codec import FRAME_ENCODING
from shared.messages import (
    FeatureEstimate,
    Health,
    JointState,
    Message,
    MessageError,
    TactileFrame,
    TwistCommand,
    decode,
)
from shared.recording import RecordingError, RecordingReader
from shared.ros2 import wire
from shared.ros2.convert import TOPICS, Converter
from shared.ros2.types import ros_types

# The raw channels' schema names (the logger's: the model's name) that have ROS 2 topics.
MODELS: dict[str, type[Message]] = {
    m.__name__: m for m in (TactileFrame, JointState, TwistCommand, FeatureEstimate, Health)
}
BAG_VERSION = {"kilted": 9, "jazzy": 8}
# The raw channels' encodings: msgpack as it travelled, or a tactile frame packed without loss
# (shared/frame_codec.py), which the reader unpacks to the msgpack that travelled.
RAW_ENCODINGS = ("msgpack", FRAME_ENCODING)


@dataclass
class ExportResult:
    out: Path
    written: Counter[str] = field(default_factory=Counter)  # per ROS topic
    undecodable: int = 0
    robot: str = ""
    namespace: str = ""


def _robot_of(topic: str) -> str | None:
    parts = topic.split("/")
    return parts[1] if len(parts) == 4 and parts[0] == "vbt" else None


def export_ros2(
    path: str | Path,
    out: str | Path,
    *,
    distro: str = "kilted",
    namespace: str | None = None,
    overwrite: bool = False,
) -> ExportResult:
    """Write the rosbag2 OUT of recording ``path`` (see the module docstring); RecordingError
    (a ValueError) for bad input."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    source, target = Path(path), Path(out)
    reader = RecordingReader(source)
    if target.exists():
        if target.resolve() == source.resolve() or source.resolve().is_relative_to(target.resolve()):
            raise RecordingError(f"{target}: that is the recording itself")
        if not overwrite:
            raise RecordingError(f"{target} exists (--force replaces it)")
    types = ros_types(distro)
    converter = Converter(types)
    result = ExportResult(target)
    writer: Any = None
    connections: dict[str, Any] = {}
    if namespace is not None and namespace != "/":
        wire.check_name(namespace, "--namespace")
    # Written beside OUT under OUT's own name (the bag's file names follow it), moved in at the end.
    partial = target.parent / f".{target.name}.partial"
    tmp = partial / target.name
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(parents=True)
    try:
        for message in reader.messages():
            model = MODELS.get(message.schema_name)
            channel = reader.channels.get(message.channel_id)
            if model is None or channel is None or channel.message_encoding not in RAW_ENCODINGS:
                continue
            robot = _robot_of(message.topic)
            if robot is None:
                continue
            try:
                decoded = decode(model, message.data)
            except MessageError:
                result.undecodable += 1
                continue
            if writer is None:
                result.robot = robot
                try:
                    result.namespace = namespace or namespace_of(robot, Ros2Config())
                except ValueError as error:  # a robot name that makes no ROS name
                    raise RecordingError(f"{error}; give one with --namespace") from None
                writer = Writer(tmp, version=BAG_VERSION[distro], storage_plugin=StoragePlugin.MCAP)
                writer.open()
            if isinstance(decoded, Health):
                pairs = [
                    ("diagnostics", converter.diagnostics(result.robot, [decoded], decoded.header.stamp_ns))
                ]
            else:
                pairs = converter.convert(decoded)
            for topic_id, ros_message in pairs:
                spec = TOPICS[topic_id]
                connection = connections.get(topic_id)
                if connection is None:
                    name = wire.resolve(spec.name, result.namespace)
                    connection = connections[topic_id] = writer.add_connection(
                        name, spec.ros_type, typestore=types.store
                    )
                writer.write(connection, message.log_time, types.serialize(ros_message, spec.ros_type))
                result.written[wire.resolve(spec.name, result.namespace)] += 1
        result.undecodable += reader.undecodable  # packed frames that did not unpack
        if writer is None:
            raise RecordingError(
                f"{source}: no message of a ROS 2 topic (frames, joint states, twists, estimates)"
            )
        writer.close()
        writer = None
        if target.exists():
            shutil.rmtree(target) if target.is_dir() else target.unlink()
        tmp.rename(target)
    finally:
        if writer is not None:
            writer.close()
        shutil.rmtree(partial, ignore_errors=True)
    return result


def cmd_export(args: argparse.Namespace) -> int:
    if args.ros2 is None:
        print("vbt export: say what to export to (--ros2 OUT: a rosbag2)", file=sys.stderr)
        return 2
    try:
        result = export_ros2(
            args.file, args.ros2, distro=args.distro, namespace=args.namespace, overwrite=args.force
        )
    except ValueError as error:
        print(f"vbt export: {error}", file=sys.stderr)
        return 2
    total = sum(result.written.values())
    print(f"wrote {result.out} (rosbag2, MCAP, CDR, ROS 2 {args.distro}): {total} messages")
    for topic, n in sorted(result.written.items()):
        print(f"  {topic:<32} {n}")
    if result.undecodable:
        print(f"left out {result.undecodable} message(s) that did not decode")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    export = add_command(sub, "export")
    export.add_argument("file", help="an MCAP recording (the logger's)")
    export.add_argument("--ros2", metavar="OUT", default=None, help="the rosbag2 folder to write")
    export.add_argument(
        "--distro",
        choices=tuple(BAG_VERSION),
        default="kilted",
        help="the ROS 2 distribution (default kilted)",
    )
    export.add_argument("--namespace", default=None, help="of the relative topics (default: /<robot>)")
    export.add_argument("--force", action="store_true", help="replace OUT if it exists")
    export.set_defaults(func=cmd_export)
