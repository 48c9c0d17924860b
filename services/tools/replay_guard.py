"""What keeps `vbt replay` from driving an arm: the command keys and the bridge's liveliness.

A recording holds the controller's twists and safety states; published again beside a live bridge
they would move the arm as the recorded run did, wherever it stands now. So the live replay leaves
the command keys out unless asked (``--allow-commands``), and even then refuses, before the first
message and before each command, while a bridge of the robot is alive on the bus.
"""

from __future__ import annotations

from collections.abc import Mapping

# The streams that command the arm (by name, whoever publishes them, and by message type).
COMMAND_STREAMS = frozenset({"twist", "safety", "resume"})
COMMAND_SCHEMAS = frozenset({"TwistCommand", "SafetyStatus", "ResumeRequest"})
BRIDGE = "bridge"


class CommandReplayError(ValueError):
    """A replay that would command the arm (the reason in the text)."""


def is_command(topic: str, schema: str) -> bool:
    """Whether the data key ``vbt/<robot>/<service>/<stream>`` (of ``schema``) commands the arm."""
    return topic.rsplit("/", 1)[-1] in COMMAND_STREAMS or schema in COMMAND_SCHEMAS


def command_topics(topics: Mapping[str, str]) -> set[str]:
    """The command keys of a recording's topics (data key -> schema name)."""
    return {t for t, schema in topics.items() if is_command(t, schema)}


def refuse_beside_bridge(alive: set[str] | frozenset[str], robot: str) -> None:
    """CommandReplayError if a bridge of ``robot`` is alive."""
    if BRIDGE in alive:
        raise CommandReplayError(
            f"a bridge of robot {robot!r} is alive on the bus: replaying command keys beside it "
            "would drive the arm; stop it (or replay as another --robot) first"
        )
