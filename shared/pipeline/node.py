"""What a node is: one service's logic, with typed inputs and outputs and explicit time.

A node declares its input ports (:class:`Input`: the message type and the stream it comes from,
``"service/stream"``, which a graph file may rewire) and its output streams (:class:`Output`: the
message type and the stream's kind, which sets its priority on the bus). An executor calls it:

- ``start(now_ns)`` once, before anything else;
- ``on_graph_ready(now_ns)`` once every node of the graph is up (at once in simulation; when
  every service's liveliness token is seen over Zenoh);
- ``on_input(port, message, now_ns)`` for each message that arrives (already decoded and
  validated: a node never sees bad bytes);
- ``on_timer(now_ns)`` at ``rate_hz``, if the node has a rate;
- ``on_request(name, now_ns)`` for a request (``vbt resume``) on one of ``requests``;
- ``on_record(stream, payload, ...)`` for every message on the bus, if ``records_all`` (a logger);
- ``close()`` at the end.

Each handler returns the messages to publish as :class:`Emit` (stream, message, an optional
delay). Time is always passed in (nanoseconds, simulated or wall clock); a node owns core
objects and nothing else: no sockets, no clock, no threads, no files but its own device's.
"""

from __future__ import annotations

import abc
import enum
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from shared.messages import Header, Message, ServiceState

NS = 1_000_000_000


class StreamKind(enum.Enum):
    """How a stream travels: its priority, and whether it may be dropped under congestion."""

    COMMAND = "command"  # to the arm: real-time priority, never dropped
    STATE = "state"  # small and regular: never dropped
    FRAME = "frame"  # large images: dropped rather than queued when a subscriber is slow


@dataclass(frozen=True)
class Input:
    """An input port: its message type, the stream it comes from by default, its queue."""

    message: type[Message]
    source: str  # "service/stream"
    queue: int = 16  # messages kept while the node is busy (the oldest go first)
    newest_only: bool = False  # keep only the newest (a segmenter works on the newest frame)
    required: bool = True  # a graph must have the service that publishes it


@dataclass(frozen=True)
class Output:
    message: type[Message]
    kind: StreamKind = StreamKind.STATE


@dataclass(frozen=True)
class Emit:
    """A message to publish on one of the node's streams.

    ``delay_s``: it becomes available this long after the handler returned (a simulated device
    models its latency this way; 0 for everything real).
    """

    stream: str
    message: Message
    delay_s: float = 0.0


Emits = list[Emit]


def check_source(source: str) -> str:
    """A stream reference "service/stream" (letters, digits, '-', '_'), or ValueError."""
    parts = source.split("/")
    if len(parts) != 2 or not all(p and all(c.isalnum() or c in "-_" for c in p) for p in parts):
        raise ValueError(f"a stream is 'service/stream' (letters, digits, '-', '_'), got {source!r}")
    return source


class Node(abc.ABC):
    """Base of every service's node (see the module docstring)."""

    service: ClassVar[str]
    inputs: ClassVar[Mapping[str, Input]] = {}
    outputs: ClassVar[Mapping[str, Output]] = {}
    requests: ClassVar[tuple[str, ...]] = ()
    # A recorder: the executor hands it every message on the bus, as bytes (``on_record``).
    records_all: ClassVar[bool] = False

    MAX_ERRORS: ClassVar[int] = 8

    def __init__(self, rate_hz: float | None = None, sources: Mapping[str, str] | None = None) -> None:
        if rate_hz is not None and not rate_hz > 0:
            raise ValueError(f"{self.service}: rate_hz must be positive, got {rate_hz}")
        self.rate_hz = rate_hz
        unknown = sorted(set(sources or {}) - set(self.inputs))
        if unknown:
            raise ValueError(f"{self.service}: no input port {unknown}; its ports: {sorted(self.inputs)}")
        self.sources: dict[str, str] = {
            port: check_source((sources or {}).get(port, spec.source)) for port, spec in self.inputs.items()
        }
        self.epoch_ns = 0
        self.started = False
        self._errors: deque[str] = deque(maxlen=self.MAX_ERRORS)

    # --- what executors call -------------------------------------------------------------------

    def start(self, now_ns: int) -> Emits:
        """Called once, first. Sets the node's time origin (see :meth:`seconds`)."""
        self.epoch_ns = now_ns
        self.started = True
        return self.on_start(now_ns)

    def on_start(self, now_ns: int) -> Emits:
        return []

    def on_graph_ready(self, now_ns: int) -> Emits:
        return []

    def on_input(self, port: str, message: Message, now_ns: int) -> Emits:
        return []

    def on_timer(self, now_ns: int) -> Emits:
        return []

    def on_request(self, name: str, now_ns: int) -> dict[str, Any]:
        raise ValueError(f"{self.service} answers no request {name!r}")

    def close(self) -> None:  # noqa: B027 (a hook)
        """Release the node's device (a camera, an arm connection)."""

    # --- health ---------------------------------------------------------------------------------

    def health_state(self) -> ServiceState:
        return ServiceState.READY

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        return {}

    def report_error(self, text: str) -> None:
        """Remember a problem for the health answer (the latest few are kept)."""
        self._errors.append(text[:300])

    @property
    def errors(self) -> list[str]:
        return list(self._errors)

    # --- helpers --------------------------------------------------------------------------------

    def seconds(self, stamp_ns: int) -> float:
        """A stamp as seconds since the node started (float64 keeps microseconds exact here)."""
        return (stamp_ns - self.epoch_ns) / NS

    def stamp(self, t_s: float) -> int:
        """The inverse of :meth:`seconds`."""
        return self.epoch_ns + round(t_s * NS)

    def header(self, stamp_ns: int, frame_id: str = "") -> Header:
        return Header(stamp_ns=stamp_ns, frame_id=frame_id)
