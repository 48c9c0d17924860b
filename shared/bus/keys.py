"""Key names: building and parsing every key of the bus (``KEY_ROOT`` = ``vbt``).

- data: ``vbt/<robot>/<service>/<stream>`` (no ``@``: Zenoh reserves it);
- log lines: ``vbt/<robot>/<service>/log`` (:class:`~shared.messages.LogLine`, what
  :func:`shared.bus.logs.log` printed; so no node's stream may be called ``log``: the Zenoh
  executor refuses one);
- liveliness tokens: ``vbt/<robot>/alive/<service>`` (declared once a node has started: alive
  means ready);
- the health queryable: ``vbt/<robot>/<service>/health`` (answers :class:`~shared.messages.Health`);
- request queryables: ``vbt/<robot>/<service>/<request>`` (answer a msgpack map).

``alive`` is therefore no service name, and ``health`` no stream or request name.
"""

from __future__ import annotations

from shared.pipeline.config import check_robot_name

KEY_ROOT = "vbt"
ALIVE = "alive"  # the key segment of liveliness tokens (so no service may be called that)
HEALTH = "health"  # the health queryable's last segment (so no stream or request may be)
LOG_STREAM = "log"  # every service's log lines: vbt/<robot>/<service>/log (LogLine)


def check_name(name: str, what: str = "name") -> str:
    """A key segment: letters, digits, '-', '_' (no '/', '*', '$', '@' or '#'); ValueError otherwise."""
    if not name or not all(c.isalnum() or c in "-_" for c in name) or not name.isascii():
        raise ValueError(f"a {what} is ASCII letters, digits, '-', '_', got {name!r}")
    return name


def check_service_name(service: str) -> str:
    check_name(service, "service name")
    if service == ALIVE:
        raise ValueError(f"{ALIVE!r} is reserved for liveliness keys; it is no service name")
    return service


def check_stream_name(stream: str, what: str = "stream name") -> str:
    check_name(stream, what)
    if stream == HEALTH:
        raise ValueError(f"{HEALTH!r} is the health queryable's key; it is no {what}")
    return stream


def robot_prefix(robot: str) -> str:
    return f"{KEY_ROOT}/{check_robot_name(robot)}"


def data_key(robot: str, service: str, stream: str) -> str:
    """``vbt/<robot>/<service>/<stream>``."""
    return f"{robot_prefix(robot)}/{check_service_name(service)}/{check_stream_name(stream)}"


def source_key(robot: str, source: str) -> str:
    """The data key of a stream reference ``"service/stream"`` (a node's input source)."""
    service, _, stream = source.partition("/")
    return data_key(robot, service, stream)


def alive_key(robot: str, service: str) -> str:
    """``vbt/<robot>/alive/<service>``: the liveliness token of a ready service."""
    return f"{robot_prefix(robot)}/{ALIVE}/{check_service_name(service)}"


def alive_pattern(robot: str) -> str:
    """Every liveliness token of a robot."""
    return f"{robot_prefix(robot)}/{ALIVE}/*"


def session_key(robot: str, service: str, zid: str, epoch: int) -> str:
    """``vbt/<robot>/alive/<service>/<zid>/<epoch>``: the liveliness token naming the session of a
    ready service (its Zenoh id, hex) and the epoch of its start; what the headers of its messages
    say (``Header.sender``, ``Header.epoch``), so that a subscriber knows whom to trust."""
    check_name(zid, "session id")
    if not isinstance(epoch, int) or epoch < 0:
        raise ValueError(f"an epoch is a non-negative integer, got {epoch!r}")
    return f"{alive_key(robot, service)}/{zid}/{epoch}"


def session_pattern(robot: str) -> str:
    """Every session token of a robot."""
    return f"{robot_prefix(robot)}/{ALIVE}/*/*/*"


def health_key(robot: str, service: str) -> str:
    """``vbt/<robot>/<service>/health``."""
    return f"{robot_prefix(robot)}/{check_service_name(service)}/{HEALTH}"


def request_key(robot: str, service: str, request: str) -> str:
    """``vbt/<robot>/<service>/<request>`` (e.g. ``vbt/sim/controller/resume``)."""
    return f"{robot_prefix(robot)}/{check_service_name(service)}/{check_stream_name(request, 'request name')}"


def robot_pattern(robot: str, pattern: str = "**") -> str:
    """``vbt/<robot>/<pattern>``: every data key of a robot by default."""
    return f"{robot_prefix(robot)}/{pattern}"


def parse_data_key(key: str) -> tuple[str, str, str] | None:
    """(robot, service, stream) of a data key; None for anything else."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != KEY_ROOT or parts[2] == ALIVE:
        return None
    return parts[1], parts[2], parts[3]
