"""The in-process executor: every node of a graph in one process, on simulated time.

A discrete-event loop. Events are timer ticks (each node with a rate, at ``k / rate_hz``) and
deliveries (a published message reaching a subscriber's port). A delivery's time is the publish
time plus the emit's own delay plus the stream's :class:`Link` latency; a link may drop messages.
All randomness comes from one seeded generator, so a run is reproducible.

Order at one instant: deliveries first (in publish order), then timers (in graph order), so a
message published with no latency reaches its subscribers before any of their timers at the same
instant; a message published by a timer reaches its subscribers before the next node's timer.

``wire=True`` sends every message through the wire format (``encode`` then ``decode``), as the
Zenoh executor does; by default messages are passed as they are (they are immutable values).

Senders: every message's header names its node's session as ``sim-<service>``, epoch 1, and each
node is told the sessions of the services it ``watches`` before the graph is ready. A handler
that raises follows the Zenoh executor's policy (:func:`~shared.pipeline.node.handle_fault`): the
error is kept (``faults``), a control-path node latches a stop, and the run goes on.
"""

from __future__ import annotations

import heapq
import math
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from shared.messages import Message, decode, encode
from shared.pipeline.node import NS, Emit, Node, handle_fault

_DELIVERY, _TIMER = 0, 1

Tap = Callable[[str, Message, int], None]  # (stream "service/stream", message, time [ns])


@dataclass(frozen=True)
class Link:
    """How one stream's messages travel in simulation: a uniform latency and a drop chance."""

    latency_s: tuple[float, float] = (0.0, 0.0)
    drop_probability: float = 0.0

    def __post_init__(self) -> None:
        lo, hi = self.latency_s
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi):
            raise ValueError(f"Link.latency_s must be 0 <= lo <= hi [s], got {self.latency_s}")
        if not 0.0 <= self.drop_probability < 1.0:
            raise ValueError(f"Link.drop_probability must be in [0, 1), got {self.drop_probability}")


@dataclass
class StreamStats:
    published: Counter[str] = field(default_factory=Counter)  # per stream
    delivered: Counter[str] = field(default_factory=Counter)  # per "service.port"
    dropped: Counter[str] = field(default_factory=Counter)  # per stream, by its link


class SimExecutor:
    """Runs ``nodes`` (in graph order) on simulated time from t = 0, which is ``epoch_ns`` on the
    stamps (0 by default; a recorded run passes its wall-clock start, so that its recording is
    dated as the run was, not 1970)."""

    def __init__(
        self,
        nodes: Sequence[Node],
        links: Mapping[str, Link] | None = None,
        seed: int | Sequence[int] = 0,
        wire: bool = False,
        epoch_ns: int = 0,
    ) -> None:
        if epoch_ns < 0:
            raise ValueError(f"epoch_ns must not be negative, got {epoch_ns}")
        names = [n.service for n in nodes]
        if len(set(names)) != len(names):
            raise ValueError(f"two nodes of one service in a graph: {names}")
        self.nodes = list(nodes)
        self.by_name = {n.service: n for n in nodes}
        self.links = dict(links or {})
        self.rng = np.random.default_rng(seed)
        self.wire = wire
        self.epoch_ns = epoch_ns
        self.now_ns = epoch_ns
        self.stats = StreamStats()
        self._queue: list[tuple[int, int, int, int, Callable[[], None]]] = []
        self._order = 0
        self._seq: Counter[str] = Counter()
        self._taps: list[Tap] = []
        # stream -> subscribers (node, port)
        self._subscribers: dict[str, list[tuple[Node, str]]] = {}
        for node in self.nodes:
            for port, source in node.sources.items():
                self._subscribers.setdefault(source, []).append((node, port))
        self._recorders = [n for n in self.nodes if n.records_all]
        for stream in self.links:
            service = stream.split("/")[0]
            if service not in self.by_name:
                raise ValueError(f"a link for {stream!r}, but the graph has no node {service!r}")
        self._started = False
        self.faults: list[str] = []  # handlers that raised: "service: where raised ..."

    def tap(self, callback: Tap) -> None:
        """Call ``callback`` with every published message (a recorder, a test's probe)."""
        self._taps.append(callback)

    # --- scheduling -----------------------------------------------------------------------------

    def _push(self, t_ns: int, rank: int, position: int, action: Callable[[], None]) -> None:
        self._order += 1
        heapq.heappush(self._queue, (t_ns, rank, position, self._order, action))

    def _schedule_timer(self, index: int, node: Node, tick: int) -> None:
        assert node.rate_hz is not None
        t_ns = self.epoch_ns + round(tick * NS / node.rate_hz)

        def fire() -> None:
            self._schedule_timer(index, node, tick + 1)
            self._call(node, "on_timer", node.on_timer, self.now_ns)

        self._push(t_ns, _TIMER, index, fire)

    def _publish(self, node: Node, emits: Iterable[Emit]) -> None:
        outputs = node.outputs
        for emit in emits:
            spec = outputs.get(emit.stream)
            if spec is None:
                raise ValueError(f"{node.service} emitted on {emit.stream!r}, not one of its outputs")
            stream = f"{node.service}/{emit.stream}"
            message = emit.message
            if not isinstance(message, spec.message):
                raise TypeError(f"{stream} carries {spec.message.__name__}")
            seq = self._seq[stream]
            message.header.seq = seq
            message.header.sender, message.header.epoch = sim_sender(node.service), 1
            self._seq[stream] = seq + 1
            if self.wire:
                message = decode(type(message), encode(message))
            self.stats.published[stream] += 1
            link = self.links.get(stream)
            delay_s = emit.delay_s
            if link is not None:
                lo, hi = link.latency_s
                u = self.rng.random(2)
                if u[0] < link.drop_probability:
                    self.stats.dropped[stream] += 1
                    continue
                delay_s += lo + u[1] * (hi - lo)
            t_ns = self.now_ns + round(delay_s * NS) if delay_s else self.now_ns
            if self._recorders:
                payload = encode(message)
                for recorder in self._recorders:
                    self._push(t_ns, _DELIVERY, 0, self._recording(recorder, stream, payload, message))
            for tap in self._taps:
                tap(stream, message, t_ns)
            for subscriber, port in self._subscribers.get(stream, ()):
                self._push(t_ns, _DELIVERY, 0, self._delivery(subscriber, port, message))

    def _delivery(self, node: Node, port: str, message: Message) -> Callable[[], None]:
        key = f"{node.service}.{port}"

        def deliver() -> None:
            self.stats.delivered[key] += 1
            self._call(node, f"on_input({port!r})", node.on_input, port, message, self.now_ns)

        return deliver

    def _call(self, node: Node, where: str, handler: Callable[..., list[Emit]], *args: object) -> None:
        try:
            emits = handler(*args)
        except Exception as error:
            text, emits = handle_fault(node, where, error, self.now_ns)
            self.faults.append(f"{node.service}: {text}")
        self._publish(node, emits)

    def _recording(self, node: Node, stream: str, payload: bytes, message: Message) -> Callable[[], None]:
        def record() -> None:
            node.on_record(stream, payload, self.now_ns, message.header.stamp_ns, message.header.seq)

        return record

    # --- running --------------------------------------------------------------------------------

    def start(self) -> None:
        """Start every node at t = 0 (once); the graph is ready at once."""
        if self._started:
            return
        self._started = True
        for node in self.nodes:
            self._publish(node, node.start(self.epoch_ns))
        for node in self.nodes:
            for service in node.watches:
                live = {sim_sender(service): 1} if service in self.by_name else {}
                self._call(node, "on_sessions", node.on_sessions, service, live, self.epoch_ns)
        for node in self.nodes:
            self._call(node, "on_graph_ready", node.on_graph_ready, self.epoch_ns)
        for index, node in enumerate(self.nodes):
            if node.rate_hz is not None:
                self._schedule_timer(index, node, 0)

    def run(
        self,
        until_s: float,
        stop: Callable[[], bool] | None = None,
        after_event: Callable[[int], None] | None = None,
    ) -> None:
        """Process events up to ``until_s`` [s] of simulated time (from the epoch), or until
        ``stop()`` is true (checked after each event); ``after_event(now_ns)`` is called after each event."""
        self.start()
        until_ns = self.epoch_ns + round(until_s * NS)
        while self._queue and self._queue[0][0] <= until_ns:
            t_ns, _, _, _, action = heapq.heappop(self._queue)
            self.now_ns = t_ns
            action()
            if after_event is not None:
                after_event(t_ns)
            if stop is not None and stop():
                return
        self.now_ns = max(self.now_ns, until_ns)

    @property
    def elapsed_s(self) -> float:
        """Simulated time so far [s], from the epoch."""
        return (self.now_ns - self.epoch_ns) / NS

    def request(self, service: str, name: str) -> dict:
        """A request to one node (as `vbt resume` makes over Zenoh), answered at the current time."""
        return self.by_name[service].on_request(name, self.now_ns)

    def close(self) -> None:
        for node in reversed(self.nodes):
            node.close()


def sim_sender(service: str) -> str:
    """The sender id of a service's messages in simulation."""
    return f"sim-{service}"
