"""What `vbt replay` takes from a recording: its bus traffic, the graph it was made with, its robot.

The file is read by ``shared/recording.py`` (:func:`shared.recording.read_index`: a finished
file's summary, and its messages in log-time order). Bus traffic is what the logger recorded as
it travelled: its channels of data keys ``vbt/<robot>/<service>/<stream>``, msgpack or a packed
frame; the rest (the Foxglove views) is left out, and said so.
"""

from __future__ import annotations

import json

from pydantic import ValidationError

from services.graph import GraphConfig
from shared.bus import parse_data_key
from shared.frame_codec import FRAME_ENCODING
from shared.recording import RecordingIndex

MESSAGE_ENCODING = "msgpack"  # the logger's: the bytes as they travelled


class ReplayError(ValueError):
    """Bad input: a file, an option or a graph that cannot be replayed (exit status 2)."""


def _is_traffic(topic: str, encoding: str) -> bool:
    return encoding in (MESSAGE_ENCODING, FRAME_ENCODING) and parse_data_key(topic) is not None


def bus_topics(recording: RecordingIndex) -> dict[str, str]:
    """The recording's bus traffic: data key -> its message model's name (the channel's schema)."""
    return {c.topic: c.schema_name for c in recording.channels if _is_traffic(c.topic, c.message_encoding)}


def skipped_topics(recording: RecordingIndex) -> list[str]:
    """The channels that are not bus traffic (another encoding, another key)."""
    return sorted(c.topic for c in recording.channels if not _is_traffic(c.topic, c.message_encoding))


def recorded_streams(topics: dict[str, str]) -> dict[str, str]:
    """``service/stream`` -> data key, of the data keys ``topics``."""
    return {topic.split("/", 2)[2]: topic for topic in topics}


def recording_graph(recording: RecordingIndex) -> GraphConfig:
    """The graph the recording was made with (its metadata)."""
    text = recording.value("graph")
    if not text:
        raise ReplayError(f"{recording.path}: the recording holds no graph; give one with --config")
    try:
        return GraphConfig.model_validate(json.loads(text))
    except (json.JSONDecodeError, ValidationError) as error:
        first = " ".join(str(error).splitlines()[:3])
        raise ReplayError(
            f"{recording.path}: the recording's graph does not validate here ({first}); "
            "give one with --config"
        ) from None


def recorded_robot(recording: RecordingIndex) -> str | None:
    """The robot of the recording's graph, else of its keys."""
    graph_text = recording.value("graph")
    if graph_text:
        try:
            robot = json.loads(graph_text).get("robot")
            if isinstance(robot, str):
                return robot
        except (json.JSONDecodeError, AttributeError):
            pass
    robots = {topic.split("/")[1] for topic in bus_topics(recording)}
    return robots.pop() if len(robots) == 1 else None
