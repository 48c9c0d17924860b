"""The Zenoh executor: one node on the wall clock, as one service of a graph spread over processes.

:func:`run_node` runs a node in the core both executors share
(:class:`~shared.pipeline.core.NodeRunner`: the one handler-error policy, the input checks,
publishing, the timer grid, the health counters), with real time (:class:`SteadyClock`) and
Zenoh as its transport:

1. it opens a session (:func:`shared.bus.open_session`; a client waits for its router), declares
   a publisher per output, a bounded subscriber per input (``Input.queue`` messages, or only the
   newest), the health queryable and one queryable per request
   (:mod:`shared.pipeline.zenoh_queries`); from then on the service's :func:`shared.bus.log`
   lines also go on ``vbt/<robot>/<service>/log`` (``LogLine``, dropped rather than queued; a
   recorder's stay on stderr, or it would record its own);
2. calls ``node.start(now)``, then declares the liveliness token ``vbt/<robot>/alive/<service>``:
   alive means ready, so a node that loads a network for seconds is not alive until it has;
3. watches the robot's liveliness tokens and calls ``on_graph_ready(now)`` once every service of
   ``graph_services`` is alive;
4. runs one loop in the calling thread, which sleeps on a condition until the earliest of: an
   input, the next timer tick, a delayed emit falling due, a request or health query, ``stop``.
   All of the node's handlers run in this thread, one at a time; Zenoh's threads only queue raw
   bytes and queries. Each turn handles due emits, queries, graph readiness, at most one input per
   port (so a busy port cannot starve the others or the timer) and the timer;
5. a handler that raises follows the core's policy (counted, kept for health, on the control path
   a latched stop; its traceback goes to stderr once per distinct place), and the loop goes on;
   an input the core refuses (bad bytes, over the port's size cap, the wrong type, an
   out-of-range value, an untrusted sender) is counted as rejected for its port, by reason
   (``executor.rejected.<port>.<reason>``), and never reaches the node; an emit on an unknown
   stream or of the wrong type is an error in health;
6. on exit (``stop``, a signal, an exception) it undeclares everything, closes the session (an
   open session with callback subscribers hangs the process at exit) and calls ``node.close()``.

Timer: ticks lie on a fixed grid, ``k / rate_hz`` from the start of the loop (after ``start``, so
a slow start is no overrun). A tick more than a period late fires once and the timer skips to the
next grid point; the skipped ticks are counted as overruns (``executor.timer_overruns``).

Signals: :mod:`shared.pipeline.stop_signals` (``install_signal_handlers``, main thread only): a
stop on request, after which ``run_node`` returns normally and the process exits 0.

Time: handlers are given :class:`SteadyClock` time, the wall clock read once at the start and
advanced by the monotonic clock, so that every watchdog (deadman, estimate and measurement ages,
stop durations) is immune to a step of the wall clock while stamps stay comparable across
processes; a process started after a step is off by the step, and its stamps are refused as out
of date or ahead (a stop, never a motion).

Senders: every message published carries its session's Zenoh id and the service's epoch (the
start's time) in ``Header.sender`` / ``Header.epoch``, and the service declares the session token
``vbt/<robot>/alive/<service>/<zid>/<epoch>`` beside its liveliness token. The core takes an input
only from the live session of the service its source names (one session; two are refused as
ambiguous), as those tokens say. A node that ``watches`` services is told their sessions
(``on_sessions``).

Health (``vbt/<robot>/<service>/health``): the core's answer (READY reads DEGRADED for 10 s
after a fault) with this transport's numbers: dropped and queued per port, the recorder's queue.
"""

from __future__ import annotations

import io
import threading
import time
import traceback
from collections.abc import Callable, Collection
from dataclasses import dataclass

import msgpack
import zenoh

from shared.bus import (
    LOG_STREAM,
    SIGNAL_POLL_S,
    AliveWatcher,
    LogPublisher,
    OnceLog,
    OpenCancelledError,
    Publisher,
    RawSample,
    RawSubscriber,
    SessionWatcher,
    Subscriber,
    alive_key,
    check_service_name,
    check_stream_name,
    data_key,
    describe_session,
    health_key,
    install_log_sink,
    log,
    open_session,
    parse_data_key,
    request_key,
    robot_pattern,
    session_key,
    source_key,
)
from shared.messages import Health, LogLevel, Message, MessageError, ServiceState, TactileFrame
from shared.pipeline.config import BusConfig, check_robot_name
from shared.pipeline.core import Details, NodeRunner, Problem, SteadyClock
from shared.pipeline.heartbeat import Heartbeat
from shared.pipeline.node import NS, Node
from shared.pipeline.priority import current_priority
from shared.pipeline.stop_signals import SignalStop, StopSignals
from shared.pipeline.zenoh_queries import PendingQuery, QueryDesk
from shared.pipeline.zenoh_transport import ZenohTransport

RECORDING_QUEUE = 4096  # samples a recorder may fall behind by before the oldest go
# A recorder's loop wakes for a batch of samples, not for each (a wake-up per sample was a third of
# a logger's CPU): once this many wait, or the oldest has waited RECORDING_LATENCY_NS.
RECORDING_BATCH = 64
RECORDING_LATENCY_NS = 100_000_000
HEADER_READ_BYTES = 256  # a recorder reads a message's header from this many bytes at a time


@dataclass
class _Port:
    name: str
    source: str
    subscriber: Subscriber[Message]


def run_node(
    node: Node,
    robot: str,
    bus: BusConfig,
    graph_services: Collection[str],
    *,
    stop: threading.Event | None = None,
    install_signal_handlers: bool = True,
    on_ready: Callable[[], None] | None = None,
) -> None:
    """Run ``node`` as service ``node.service`` of robot ``robot`` until ``stop`` is set or a
    signal arrives (see the module docstring).

    ``graph_services``: the services whose liveliness ``on_graph_ready`` waits for (the node's
    own included or not). ``on_ready()`` is called in this thread once the node has started and
    its liveliness token is up. An exception from ``node.start`` or from joining the bus
    (:class:`~shared.bus.BusError`) ends the node and propagates; handler exceptions later do not.
    With ``stop``, a helper thread waits on it to wake the loop; it ends when ``stop`` is set.
    """
    _Executor(node, robot, bus, graph_services, stop).run(install_signal_handlers, on_ready)


class _Executor:
    def __init__(
        self,
        node: Node,
        robot: str,
        bus: BusConfig,
        graph_services: Collection[str],
        stop: threading.Event | None,
    ) -> None:
        self.node = node
        self.robot = check_robot_name(robot)
        self.service = check_service_name(node.service)
        self.bus = bus
        self.graph = frozenset(check_service_name(s) for s in graph_services)
        for stream in node.outputs:
            check_stream_name(stream)
        for name in node.requests:
            check_stream_name(name, "request name")
        if LOG_STREAM in node.outputs or LOG_STREAM in node.requests:
            raise ValueError(f"{self.service}: {LOG_STREAM!r} is the key of its log lines; it is no stream")
        clash = sorted(set(node.requests) & set(node.outputs))
        if clash:
            raise ValueError(f"{self.service}: {clash} are both requests and streams (one key each)")
        for source in node.sources.values():
            source_key(robot, source)  # a ValueError now rather than a bad key later
        self.stop = stop
        self.cond = threading.Condition()  # guards what Zenoh's threads touch; wakes the loop
        self.started_mono = time.monotonic()
        self.clock = SteadyClock()
        self.epoch = self.clock.now_ns()  # this start's epoch (Header.epoch of what it publishes)
        self.zid = ""  # the session's Zenoh id, once open
        self._log = OnceLog()
        self._transport = ZenohTransport(self.clock)
        self.runner = NodeRunner(node, self.clock, self._transport, self._live, report=self._report)
        self._desk = QueryDesk(self.cond, self.runner, self._health)
        self._signals = StopSignals(self.cond, lambda: self._desk.closing, lambda: self._desk.looping)
        self._ports: list[_Port] = []
        self._recording: RawSubscriber | None = None  # every data key, for a recorder (a logger)
        self._log_publisher: LogPublisher | None = None
        self._remove_log_sink: Callable[[], None] | None = None
        self._declared: list[zenoh.Queryable[None]] = []
        self._token: zenoh.LivelinessToken | None = None
        self._watcher: AliveWatcher | None = None
        self._sessions: SessionWatcher | None = None
        self._session_token: zenoh.LivelinessToken | None = None
        self._sessions_seen = -1  # the session watcher's change count last told to the node
        self._heartbeat = Heartbeat.from_env(self.service)  # for a container's healthcheck

    # --- lifecycle ------------------------------------------------------------------------------

    def run(self, install_signal_handlers: bool, on_ready: Callable[[], None] | None) -> None:
        try:
            try:
                if install_signal_handlers:
                    self._signals.install()
                if self.stop is not None:
                    threading.Thread(
                        target=self._watch_stop, name=f"{self.service}-stop", daemon=True
                    ).start()
                self._heartbeat.write(ServiceState.STARTING.value, time.monotonic())
                log(f"joining the bus as a {describe_session(self.bus, 'service')}")
                with open_session(
                    self.bus, "service", wake=self.cond, cancelled=self._stop_requested, user=self.service
                ) as s:
                    try:
                        self._serve(s, on_ready)
                    finally:
                        self._desk.closing = True
                        self._undeclare()
                        self._record_rest()
            finally:
                self._desk.closing = True
                try:
                    self.node.close()
                except Exception as error:
                    trace = "".join(traceback.format_exception(error)).rstrip()
                    log(f"close() raised: {trace}", LogLevel.ERROR)
        except (SignalStop, OpenCancelledError):
            pass  # a stop on request (the process exits 0), or before the bus was even joined
        finally:
            self._heartbeat.write("stopped", time.monotonic())
            self._signals.restore()
        log("stopped")

    def _watch_stop(self) -> None:
        assert self.stop is not None
        self.stop.wait()
        with self.cond:
            self.cond.notify_all()

    def _stop_requested(self) -> bool:
        return self._signals.signalled or (self.stop is not None and self.stop.is_set())

    def _live(self, service: str) -> dict[str, int]:
        """The live sessions of ``service``, as their tokens say (none before they are watched)."""
        return {} if self._sessions is None else self._sessions.sessions(service)

    def _report(self, problem: Problem) -> None:
        """A problem the runner counted, on stderr (and the bus) once per distinct one."""
        if not self._log.first(problem.once):
            return
        text = problem.text
        if problem.error is not None:
            text += "\n" + "".join(traceback.format_exception(problem.error)).rstrip()
        log(text, problem.level)

    def _serve(self, session: zenoh.Session, on_ready: Callable[[], None] | None) -> None:
        node = self.node
        self.zid = str(session.zid())
        # From here on this thread's log lines also go on the bus (start's included). A recorder's
        # stay on stderr: it would record its own lines, and a failing write log about itself.
        if node.records_all:
            self._remove_log_sink = install_log_sink(None)
        else:
            self._log_publisher = LogPublisher(session, self.robot, self.service)
            self._remove_log_sink = install_log_sink(self._log_publisher)
        for stream, spec in node.outputs.items():
            publisher: Publisher[Message] = Publisher(
                session, data_key(self.robot, self.service, stream), spec.message, spec.kind
            )
            publisher.sender, publisher.epoch = self.zid, self.epoch
            self._transport.publishers[stream] = publisher
        for port, source in node.sources.items():
            spec = node.inputs[port]
            subscriber: Subscriber[Message] = Subscriber(
                session,
                source_key(self.robot, source),
                spec.message,
                maxlen=1 if spec.newest_only else spec.queue,
                condition=self.cond,
                max_bytes=node.input_max_bytes(port),
            )
            self._ports.append(_Port(port, source, subscriber))
        if node.records_all:
            self._recording = RawSubscriber(
                session,
                robot_pattern(self.robot),
                maxlen=RECORDING_QUEUE,
                condition=self.cond,
                notify_at=RECORDING_BATCH,
                max_bytes=TactileFrame.max_bytes,  # the largest message there is
            )
        health = health_key(self.robot, self.service)
        self._declared.append(
            session.declare_queryable(health, lambda q: self._desk.on_query("health", "", health, q))
        )
        for name in node.requests:
            key = request_key(self.robot, self.service, name)
            self._declared.append(
                session.declare_queryable(
                    key, lambda q, n=name, k=key: self._desk.on_query("request", n, k, q)
                )
            )
        self.runner.start()
        self._sessions = SessionWatcher(session, self.robot, self.cond)
        # The session token first: whoever sees the service alive can find whom to trust.
        self._session_token = session.liveliness().declare_token(
            session_key(self.robot, self.service, self.zid, self.epoch)
        )
        self._token = session.liveliness().declare_token(alive_key(self.robot, self.service))
        self._watcher = AliveWatcher(session, self.robot, self.cond)
        log(
            f"ready: inputs {sorted(node.sources)}, outputs {sorted(node.outputs)}"
            + (f", requests {list(node.requests)}" if node.requests else "")
            + (f", {node.rate_hz:g} Hz" if node.rate_hz else "")
        )
        if on_ready is not None:
            on_ready()
        self._loop()

    def _undeclare(self) -> None:
        """Everything declared, token first (the others see this service go at once)."""
        self._desk.refuse_all()
        closers: list[Callable[[], None]] = []
        if self._remove_log_sink is not None:
            closers.append(self._remove_log_sink)  # first: a line logged while closing is stderr's
        if self._token is not None:
            closers.append(self._token.undeclare)
        if self._session_token is not None:
            closers.append(self._session_token.undeclare)
        if self._watcher is not None:
            closers.append(self._watcher.close)
        if self._sessions is not None:
            closers.append(self._sessions.close)
        closers += [queryable.undeclare for queryable in self._declared]
        closers += [port.subscriber.close for port in self._ports]
        if self._recording is not None:
            closers.append(self._recording.close)
        closers += [publisher.close for publisher in self._transport.publishers.values()]
        if self._log_publisher is not None:
            closers.append(self._log_publisher.close)
        for close in closers:
            try:
                close()
            except Exception as error:  # the session's close, next, ends the rest anyway
                log(f"undeclaring: {type(error).__name__}: {error}", LogLevel.WARNING)

    # --- the loop -------------------------------------------------------------------------------

    def _loop(self) -> None:
        runner = self.runner
        runner.start_timer(self.clock.now_ns())
        with self.cond:
            self._desk.looping = True
        try:
            while True:
                work = self._wait_for_work()
                if work is None:
                    return
                queries, inputs, graph_ready = work
                # The work, outside the lock: Zenoh's threads keep queueing meanwhile.
                self._transport.publish_due(runner.publish_failed)
                for query in queries:
                    self._desk.answer(query)
                self._tell_sessions()
                if graph_ready:
                    log(f"graph ready: {sorted(self.graph)} alive")
                    runner.graph_ready()
                for port, item in inputs:
                    self._deliver(port, item)
                if self._recording is not None:
                    for sample in self._recording.queue.drain():
                        self._record(sample)
                if runner.timer_due(self.clock.now_ns()):
                    runner.fire_timer()
                if self._heartbeat.due(time.monotonic()):
                    self._heartbeat.write(runner.state().value, time.monotonic())
        finally:
            with self.cond:
                self._desk.closing = True
                self._desk.looping = False

    def _wait_for_work(self) -> tuple[list[PendingQuery], list[tuple[_Port, RawSample]], bool] | None:
        """Sleep until there is something to do; then take the queries, one input per port and
        whether the graph just became ready. None once ``stop`` is set."""
        timer = self.runner.timer
        with self.cond:
            while True:
                if self._stop_requested():
                    return None
                if self._desk.waiting() or self._graph_due() or any(p.subscriber.queue for p in self._ports):
                    break
                if self._sessions_due():
                    break
                if self._recording is not None and len(self._recording.queue) >= RECORDING_BATCH:
                    break
                deadline = None if timer is None else timer.next_ns
                due = self._transport.next_due_ns()
                if due is not None:
                    deadline = due if deadline is None else min(deadline, due)
                now = self.clock.now_ns()
                oldest = None if self._recording is None else self._recording.queue.oldest_received_ns()
                if oldest is not None:  # the batch's deadline, from the wall clock's age
                    due = now + oldest + RECORDING_LATENCY_NS - time.time_ns()
                    deadline = due if deadline is None else min(deadline, due)
                if deadline is not None and deadline <= now:
                    break
                # At most SIGNAL_POLL_S: a signal on one of Zenoh's threads wakes no wait, and this
                # thread (the main one) must wake to run its handler (an input-driven node has no
                # deadline of its own).
                wait_s = SIGNAL_POLL_S if deadline is None else min((deadline - now) / NS, SIGNAL_POLL_S)
                self.cond.wait(wait_s)
            queries = self._desk.take()
            inputs = []
            for port in self._ports:
                item = port.subscriber.queue.pop()
                if item is not None:
                    inputs.append((port, item))
            return queries, inputs, self._graph_due()

    def _record_rest(self) -> None:
        """What the recorder was sent before its subscriber closed: recorded, not lost."""
        if self._recording is not None:
            for sample in self._recording.queue.drain():
                self._record(sample)

    def _sessions_due(self) -> bool:
        return (
            bool(self.node.watches)
            and self._sessions is not None
            and (self._sessions.changes != self._sessions_seen)
        )

    def _tell_sessions(self) -> None:
        """The watched services' sessions, to the node, once they changed (and once at first)."""
        if not self._sessions_due():
            return
        assert self._sessions is not None
        self._sessions_seen = self._sessions.changes
        self.runner.tell_sessions()

    def _graph_due(self) -> bool:
        if self.runner.graph_ready_done or self._watcher is None:
            return False
        if not self.graph <= self._watcher.alive | {self.service}:
            return False
        # A watched service's session token comes beside its liveliness token: wait for it too,
        # so that the node binds to it at graph-ready (a node with no watches waits for nothing).
        watched = [s for s in self.node.watches if s in self.graph]
        return self._sessions is not None and all(self._sessions.sessions(s) for s in watched)

    def _record(self, sample: RawSample) -> None:
        """Hand a recorder one sample of the robot's keys (data keys only), with its header's
        stamp and number, read without decoding the rest of the message."""
        parsed = parse_data_key(sample.key)
        if parsed is None:
            return
        _, service, stream = parsed
        stamp, seq = sample.received_ns, 0
        try:
            # From a view of the payload, a few hundred bytes at a time: feeding a frame whole
            # would copy its half a megabyte for a header of fifty bytes.
            unpacker = msgpack.Unpacker(io.BytesIO(sample.payload), raw=False, read_size=HEADER_READ_BYTES)
            if unpacker.read_map_header() > 0 and unpacker.unpack() == "header":
                header = unpacker.unpack()
                stamp, seq = int(header["stamp_ns"]), int(header["seq"])
        except Exception:  # not one of ours: record it with its arrival time
            pass
        self.runner.record(f"{service}/{stream}", sample.payload, sample.received_ns, stamp, seq)

    def _deliver(self, port: _Port, item: RawSample) -> None:
        try:
            message = port.subscriber.decode(item.payload, item.oversize)
        except MessageError as error:
            self.runner.refuse(port.name, port.source, error, oversize=bool(item.oversize))
            return
        self.runner.take(port.name, message)

    # --- health ---------------------------------------------------------------------------------

    def _health(self, starting: bool) -> Health:
        """The health answer; ``starting``: from a Zenoh thread, before the loop (no node calls)."""
        publishers = self._transport.publishers
        return self.runner.health(
            starting=starting,
            uptime_s=time.monotonic() - self.started_mono,
            received={p.name: p.subscriber.received for p in self._ports},
            published={stream: p.published for stream, p in publishers.items()},
            rates_hz={stream: round(p.rate.rate_hz(), 3) for stream, p in publishers.items()},
            transport_details=self._transport_details(),
            ports=[p.name for p in self._ports],
        )

    def _transport_details(self) -> Details:
        details: Details = {"executor.delayed_emits": len(self._transport.delayed)}
        details["executor.callback_errors"] = sum(p.subscriber.callback_errors for p in self._ports)
        for port in self._ports:
            details[f"executor.dropped.{port.name}"] = port.subscriber.dropped
            details[f"executor.queued.{port.name}"] = len(port.subscriber.queue)  # a soak watches these
        if self._log_publisher is not None:
            details["executor.log_lines"] = self._log_publisher.published
        if self._recording is not None:
            # A recorder that falls behind loses the oldest samples: its health must say so.
            details["executor.dropped.recording"] = self._recording.queue.dropped
            details["executor.received.recording"] = self._recording.queue.received
            details["executor.queued.recording"] = len(self._recording.queue)
        details.update(current_priority())  # what the process runs at (`vbt status` shows it)
        return details
