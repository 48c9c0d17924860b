"""The in-process executor: every node of a graph in one process, on simulated time.

A discrete-event loop. Events are timer ticks (each node with a rate, at ``k / rate_hz``) and
deliveries (a published message reaching a subscriber's port). A delivery's time is the publish
time plus the emit's own delay plus the stream's :class:`Link` latency; a link may drop messages.
All randomness comes from one seeded generator, so a run is reproducible.

Order at one instant: deliveries first (in publish order), then timers (in graph order), so a
message published with no latency reaches its subscribers before any of their timers at the same
instant; a message published by a timer reaches its subscribers before the next node's timer.

``wire=True`` sends every message through the wire format (``encode`` then ``decode``), as the
Zenoh executor does, and checks each payload against its subscriber's size cap; by default
messages are passed as they are (they are immutable values).

Each node runs in a :class:`~shared.pipeline.core.NodeRunner`, the core it shares with the Zenoh
executor: this executor supplies only the simulated clock and the in-memory transport. So a
handler that raises follows the one policy (counted, kept in ``faults``, a control-path node's
``on_fault`` stop published, the run goes on), and an input passes the same checks (sender,
epoch, stamp, sequence). Senders: every message's header names its node's session as
``sim-<service>``, epoch 1, the one live session of each service of the graph; each node is told
the sessions of the services it ``watches`` before the graph is ready. Unlike on the robot, an
emit on a wrong stream or of a wrong type raises (``strict_emits``): a test finds the bug.
"""

from __future__ import annotations

import heapq
import math
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from shared.messages import Health, Message, decode, encode
from shared.pipeline.core import NodeRunner, Problem
from shared.pipeline.node import NS, Node

_DELIVERY, _TIMER = 0, 1
_NO_SESSIONS: Mapping[str, int] = MappingProxyType({})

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


class _SimClock:
    """Simulated time [ns]: what the event loop last reached."""

    def __init__(self, t_ns: int) -> None:
        self.t_ns = t_ns

    def now_ns(self) -> int:
        return self.t_ns


@dataclass(frozen=True)
class _SimTransport:
    """One node's outputs, in memory: to the executor's event queue."""

    executor: SimExecutor
    node: Node

    def publish(self, stream: str, message: Message, delay_s: float) -> None:
        self.executor._send(self.node, stream, message, delay_s)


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
        self.clock = _SimClock(epoch_ns)
        self.stats = StreamStats()
        self._queue: list[tuple[int, int, int, int, Callable[[], None]]] = []
        self._order = 0
        self._seq: Counter[str] = Counter()
        self._taps: list[Tap] = []
        self.faults: list[str] = []  # handlers that raised: "service: where raised ..."
        self._live = {s: MappingProxyType({sim_sender(s): 1}) for s in self.by_name}
        self.runners = {
            n.service: NodeRunner(
                n,
                self.clock,
                _SimTransport(self, n),
                self._sessions,
                strict_emits=True,
                report=lambda problem, service=n.service: self._problem(service, problem),
            )
            for n in self.nodes
        }
        # stream -> subscribers (runner, port)
        self._subscribers: dict[str, list[tuple[NodeRunner, str]]] = {}
        for node in self.nodes:
            for port, source in node.sources.items():
                self._subscribers.setdefault(source, []).append((self.runners[node.service], port))
        self._recorders = [self.runners[n.service] for n in self.nodes if n.records_all]
        for stream in self.links:
            service = stream.split("/")[0]
            if service not in self.by_name:
                raise ValueError(f"a link for {stream!r}, but the graph has no node {service!r}")
        self._started = False

    @property
    def now_ns(self) -> int:
        """The simulated time [ns] (from 0 at ``epoch_ns``)."""
        return self.clock.t_ns

    def tap(self, callback: Tap) -> None:
        """Call ``callback`` with every published message (a recorder, a test's probe)."""
        self._taps.append(callback)

    def _sessions(self, service: str) -> Mapping[str, int]:
        """Each service of the graph has one session (see the module docstring)."""
        return self._live.get(service, _NO_SESSIONS)

    def _problem(self, service: str, problem: Problem) -> None:
        if problem.counter == "handler_errors":
            self.faults.append(f"{service}: {problem.text}")

    # --- scheduling -----------------------------------------------------------------------------

    def _push(self, t_ns: int, rank: int, position: int, action: Callable[[], None]) -> None:
        self._order += 1
        heapq.heappush(self._queue, (t_ns, rank, position, self._order, action))

    def _schedule_timer(self, index: int, runner: NodeRunner) -> None:
        assert runner.timer is not None

        def fire() -> None:
            runner.fire_timer()
            self._schedule_timer(index, runner)

        self._push(runner.timer.next_ns, _TIMER, index, fire)

    def _send(self, node: Node, local: str, message: Message, delay_s: float) -> None:
        """The in-memory transport: number, stamp the sender, and schedule every delivery."""
        stream = f"{node.service}/{local}"
        seq = self._seq[stream]
        message.header.seq = seq
        message.header.sender, message.header.epoch = sim_sender(node.service), 1
        self._seq[stream] = seq + 1
        payload = None
        if self.wire:
            payload = encode(message)
            message = decode(type(message), payload)
        self.stats.published[stream] += 1
        link = self.links.get(stream)
        if link is not None:
            lo, hi = link.latency_s
            u = self.rng.random(2)
            if u[0] < link.drop_probability:
                self.stats.dropped[stream] += 1
                return
            delay_s += lo + u[1] * (hi - lo)
        now_ns = self.clock.t_ns
        t_ns = now_ns + round(delay_s * NS) if delay_s else now_ns
        if self._recorders:
            recorded = payload if payload is not None else encode(message)
            for recorder in self._recorders:
                self._push(t_ns, _DELIVERY, 0, self._recording(recorder, stream, recorded, message))
        for tap in self._taps:
            tap(stream, message, t_ns)
        for subscriber, port in self._subscribers.get(stream, ()):
            self._push(t_ns, _DELIVERY, 0, self._delivery(subscriber, port, message, payload))

    def _delivery(
        self, runner: NodeRunner, port: str, message: Message, payload: bytes | None
    ) -> Callable[[], None]:
        key = f"{runner.node.service}.{port}"

        def deliver() -> None:
            self.stats.delivered[key] += 1
            if payload is not None and len(payload) > (cap := runner.node.input_max_bytes(port)):
                over = ValueError(f"payload of {len(payload)} bytes, over the cap of {cap}")
                runner.refuse(port, runner.node.sources[port], over, oversize=True)
                return
            runner.take(port, message)

        return deliver

    def _recording(
        self, runner: NodeRunner, stream: str, payload: bytes, message: Message
    ) -> Callable[[], None]:
        def record() -> None:
            runner.record(stream, payload, self.clock.t_ns, message.header.stamp_ns, message.header.seq)

        return record

    # --- running --------------------------------------------------------------------------------

    def start(self) -> None:
        """Start every node at t = 0 (once); the graph is ready at once."""
        if self._started:
            return
        self._started = True
        runners = [self.runners[n.service] for n in self.nodes]
        for runner in runners:
            runner.start()
        for runner in runners:
            runner.tell_sessions()
        for runner in runners:
            runner.graph_ready()
        for index, runner in enumerate(runners):
            if runner.start_timer(self.epoch_ns) is not None:
                self._schedule_timer(index, runner)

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
            self.clock.t_ns = t_ns
            action()
            if after_event is not None:
                after_event(t_ns)
            if stop is not None and stop():
                return
        self.clock.t_ns = max(self.clock.t_ns, until_ns)

    @property
    def elapsed_s(self) -> float:
        """Simulated time so far [s], from the epoch."""
        return (self.clock.t_ns - self.epoch_ns) / NS

    def request(self, service: str, name: str) -> dict[str, Any]:
        """A request to one node (as `vbt resume` makes over Zenoh), answered at the current time;
        a handler that raises is answered ``{"error": ...}``, as over Zenoh."""
        return self.runners[service].answer(name)

    def health(self, service: str) -> Health:
        """A node's health answer, as its health queryable over Zenoh gives it."""
        runner = self.runners[service]
        node = runner.node
        return runner.health(
            starting=not self._started,
            uptime_s=self.elapsed_s,
            received={p: self.stats.delivered[f"{service}.{p}"] for p in node.sources},
            published={s: self.stats.published[f"{service}/{s}"] for s in node.outputs},
            rates_hz={},
            transport_details={},
        )

    def close(self) -> None:
        for node in reversed(self.nodes):
            node.close()


def sim_sender(service: str) -> str:
    """The sender id of a service's messages in simulation."""
    return f"sim-{service}"
