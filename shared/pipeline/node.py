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
# How far ahead of the receiver's clock a message's stamp may be [ns] (clock skew between
# processes, or hosts whose clocks are synchronised); a stamp further ahead is rejected.
FUTURE_TOLERANCE_NS = 20_000_000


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
    # The largest payload taken [bytes], checked before it is copied or decoded (None: the
    # message type's own cap, Message.max_bytes).
    max_bytes: int | None = None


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
    # On the control path (bridge, controller, estimator) a handler's unexpected exception is a
    # safety stop (``on_fault``), not only an error in health: see :func:`handle_fault`.
    control_path: ClassVar[bool] = False
    # Services whose sessions the executor tells this node about (``on_sessions``).
    watches: ClassVar[tuple[str, ...]] = ()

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

    def input_max_bytes(self, port: str) -> int:
        """The size cap of an input port [bytes] (a node may know better: a frame's declared size)."""
        spec = self.inputs[port]
        return spec.max_bytes if spec.max_bytes is not None else spec.message.max_bytes

    def on_sessions(self, service: str, sessions: Mapping[str, int], now_ns: int) -> Emits:
        """The live sessions of a watched ``service`` changed: sender id -> epoch (empty: gone).
        Called before ``on_graph_ready`` with what is known then, and at each change after."""
        return []

    def on_fault(self, reason: str, now_ns: int) -> Emits:
        """A handler raised unexpectedly (``reason`` says where and what); a control-path node
        latches a safety stop here. Must not raise."""
        return []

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


def handle_fault(node: Node, where: str, error: BaseException, now_ns: int) -> tuple[str, Emits]:
    """The one policy of both executors for a handler that raised: the text goes to the node's
    errors, and a control-path node is told (``on_fault``) so that it latches a stop. Returns the
    text and what to publish. Whatever ``on_fault`` itself raises is swallowed (reported)."""
    text = f"{where} raised {type(error).__name__}: {error}"
    node.report_error(text)
    if not node.control_path:
        return text, []
    try:
        emits = node.on_fault(text, now_ns)
    except Exception as inner:
        node.report_error(f"on_fault raised {type(inner).__name__}: {inner}")
        return text, []
    return text, list(emits) if isinstance(emits, list | tuple) else []
