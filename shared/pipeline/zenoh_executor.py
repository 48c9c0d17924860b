"""The Zenoh executor: one node on the wall clock, as one service of a graph spread over processes.

:func:`run_node` gives a node the semantics of :class:`~shared.pipeline.sim_executor.SimExecutor`
with real time (:class:`SteadyClock`) and real transport:

1. it opens a session (:func:`shared.bus.open_session`; a client waits for its router), declares
   a publisher per output, a bounded subscriber per input (``Input.queue`` messages, or only the
   newest), the health queryable and one queryable per request; from then on the service's
   :func:`shared.bus.log` lines also go on ``vbt/<robot>/<service>/log`` (``LogLine``,
   dropped rather than queued; a recorder's stay on stderr, or it would record its own);
2. calls ``node.start(now)``, then declares the liveliness token ``vbt/<robot>/alive/<service>``:
   alive means ready, so a node that loads a network for seconds is not alive until it has;
3. watches the robot's liveliness tokens and calls ``on_graph_ready(now)`` once every service of
   ``graph_services`` is alive;
4. runs one loop in the calling thread, which sleeps on a condition until the earliest of: an
   input, the next timer tick, a delayed emit falling due, a request or health query, ``stop``.
   All of the node's handlers run in this thread, one at a time; Zenoh's threads only queue raw
   bytes and queries. Each turn handles due emits, queries, graph readiness, at most one input per
   port (so a busy port cannot starve the others or the timer) and the timer;
5. a handler that raises is counted, its text goes to the health answer and its traceback to
   stderr (once per distinct place), and the loop goes on; an invalid input (bad bytes, the wrong
   type, an out-of-range value) is counted as rejected for its port, with the reason, and never
   reaches the node; an emit on an unknown stream or of the wrong type is an error in health;
6. on exit (``stop``, a signal, an exception) it undeclares everything, closes the session (an
   open session with callback subscribers hangs the process at exit) and calls ``node.close()``.

Timer: ticks lie on a fixed grid, ``k / rate_hz`` from the start of the loop (after ``start``, so
a slow start is no overrun). A tick more than a period late fires once and the timer skips to the
next grid point; the skipped ticks are counted as overruns (``executor.timer_overruns``).

Signals (``install_signal_handlers``, main thread only): SIGINT and SIGTERM raise SystemExit in
the loop (or in whatever the node is doing: a signal must end the process within a second even
during a long ``start``); the declarations, the session and the node are closed, and
``run_node`` returns normally, so the process exits 0: a stop on request is no failure. A signal
that arrives while closing is ignored (closing takes milliseconds).

Time: handlers are given :class:`SteadyClock` time, the wall clock read once at the start and
advanced by the monotonic clock, so that every watchdog (deadman, estimate and measurement ages,
stop durations) is immune to a step of the wall clock while stamps stay comparable across
processes; a process started after a step is off by the step, and its stamps are refused as out
of date or ahead (a stop, never a motion).

Senders: every message published carries its session's Zenoh id and the service's epoch (the
start's time) in ``Header.sender`` / ``Header.epoch``, and the service declares the session token
``vbt/<robot>/alive/<service>/<zid>/<epoch>`` beside its liveliness token. An input is taken
only from the live session of the service its source names (one session; two are refused as
ambiguous), with a stamp at most ``FUTURE_TOLERANCE_NS`` ahead of this clock, a sequence number
above the last one taken from that session on that port (no replay), and a payload
within the port's size cap (dropped before it is even copied): anything else is counted as
rejected, by reason (``executor.rejected.<port>.<reason>``), and never reaches the node. A node
that ``watches`` services is told their sessions (``on_sessions``).

Faults: a handler that raises follows :func:`~shared.pipeline.node.handle_fault`, the policy of
both executors: counted, kept for health, and on the control path a latched stop.

Health (``vbt/<robot>/<service>/health``): answered in the loop's thread between handlers, so the
numbers are consistent; before the loop runs (during ``start``) Zenoh's thread answers
``starting`` without touching the node. The state is the node's ``health_state()``, but READY
reads DEGRADED while a handler raised or emitted wrongly in the last 10 s.
"""

from __future__ import annotations

import heapq
import io
import math
import os
import signal
import threading
import time
import traceback
from collections import Counter, deque
from collections.abc import Callable, Collection
from dataclasses import dataclass
from types import FrameType
from typing import Any

import msgpack
import zenoh
from pydantic import ValidationError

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
    exit_watchdog,
    health_key,
    install_log_sink,
    log,
    open_session,
    pack_answer,
    parse_data_key,
    request_key,
    robot_pattern,
    session_key,
    source_key,
)
from shared.messages import (
    Header,
    Health,
    LogLevel,
    Message,
    MessageError,
    ServiceState,
    TactileFrame,
    encode,
)
from shared.pipeline.config import BusConfig, check_robot_name
from shared.pipeline.heartbeat import Heartbeat
from shared.pipeline.node import NS, Emit, Node, handle_fault
from shared.pipeline.priority import current_priority
from shared.pipeline.trust import SequenceCheck, input_problem

RECORDING_QUEUE = 4096  # samples a recorder may fall behind by before the oldest go
# A recorder's loop wakes for a batch of samples, not for each (a wake-up per sample was a third of
# a logger's CPU): once this many wait, or the oldest has waited RECORDING_LATENCY_NS.
RECORDING_BATCH = 64
RECORDING_LATENCY_NS = 100_000_000
HEADER_READ_BYTES = 256  # a recorder reads a message's header from this many bytes at a time
MAX_ERRORS = 8  # the executor's own latest errors kept for the health answer
MAX_PENDING_QUERIES = 64  # queries waiting for the loop; beyond, answered "busy" at once
DEGRADED_WINDOW_S = 10.0  # a handler fault this recent turns READY into DEGRADED


class SteadyClock:
    """Wall-clock time [ns] that never jumps: the wall clock read once, advanced by the monotonic
    clock (see the module docstring). ``wall_ns`` and ``mono_ns`` are injectable for tests."""

    def __init__(
        self, wall_ns: Callable[[], int] = time.time_ns, mono_ns: Callable[[], int] = time.monotonic_ns
    ) -> None:
        self._mono_ns = mono_ns
        self._offset = wall_ns() - mono_ns()

    def now_ns(self) -> int:
        return self._offset + self._mono_ns()


class _SignalStop(SystemExit):
    """SIGINT or SIGTERM, raised in the main thread to end the node (and caught by run_node)."""


@dataclass
class _Port:
    name: str
    source: str
    subscriber: Subscriber[Message]

    @property
    def sender_service(self) -> str:
        return self.source.split("/", 1)[0]


@dataclass(frozen=True)
class _Query:
    kind: str  # "health" or "request"
    name: str  # the request's name ("" for health)
    key: str  # the queryable's key: replies go there (the query's own may be a wildcard)
    query: zenoh.Query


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
        # state shared with Zenoh's threads (under cond)
        self._queries: deque[_Query] = deque()
        self._looping = False
        self._closing = False
        self._signalled = False
        # the loop's own state
        self._publishers: dict[str, Publisher[Message]] = {}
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
        self._rejections: Counter[str] = Counter()  # "port.reason"
        self._sequences = SequenceCheck()
        self._delayed: list[tuple[int, int, Publisher[Message], Message]] = []  # (due, order, ...)
        self._order = 0
        self._graph_ready_done = False
        self._errors: deque[str] = deque(maxlen=MAX_ERRORS)
        self._log = OnceLog()
        self._counts = {"handler_errors": 0, "emit_errors": 0, "publish_errors": 0, "timer_overruns": 0}
        self._last_fault_mono: float | None = None
        self._health_seq = 0
        self._health_key = health_key(robot, self.service)
        self._heartbeat = Heartbeat.from_env(self.service)  # for a container's healthcheck

    # --- lifecycle ------------------------------------------------------------------------------

    def run(self, install_signal_handlers: bool, on_ready: Callable[[], None] | None) -> None:
        previous: dict[int, Any] = {}
        try:
            try:
                if install_signal_handlers:
                    if threading.current_thread() is not threading.main_thread():
                        raise ValueError("install_signal_handlers needs the main thread (Python's rule)")
                    for sig in (signal.SIGINT, signal.SIGTERM):
                        previous[sig] = signal.signal(sig, self._on_signal)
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
                        self._closing = True
                        self._undeclare()
                        self._record_rest()
            finally:
                self._closing = True
                try:
                    self.node.close()
                except Exception as error:
                    trace = "".join(traceback.format_exception(error)).rstrip()
                    log(f"close() raised: {trace}", LogLevel.ERROR)
        except (_SignalStop, OpenCancelledError):
            pass  # a stop on request (the process exits 0), or before the bus was even joined
        finally:
            self._heartbeat.write("stopped", time.monotonic())
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        log("stopped")

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        if self._closing:
            return  # closing takes milliseconds: let it finish
        log(f"{signal.Signals(signum).name}: stopping")
        exit_watchdog()  # a stop on a signal must end the process, however the closing goes
        # The flag too: should the exception be swallowed (a callback Zenoh runs inline in this
        # thread catches everything), the loop still sees the stop when it wakes.
        self._signalled = True
        with self.cond:  # reentrant: this thread may hold it already
            self.cond.notify_all()
        if self._looping:
            # The loop sees the flag between handlers (each takes milliseconds); raising here
            # could surface inside a C extension's call as a SystemError instead.
            return
        raise _SignalStop(0)

    def _watch_stop(self) -> None:
        assert self.stop is not None
        self.stop.wait()
        with self.cond:
            self.cond.notify_all()

    def _stop_requested(self) -> bool:
        return self._signalled or (self.stop is not None and self.stop.is_set())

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
            self._publishers[stream] = publisher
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
        self._declared.append(
            session.declare_queryable(
                self._health_key, lambda q: self._on_query("health", "", self._health_key, q)
            )
        )
        for name in node.requests:
            key = request_key(self.robot, self.service, name)
            self._declared.append(
                session.declare_queryable(key, lambda q, n=name, k=key: self._on_query("request", n, k, q))
            )
        self._publish(node.start(self.clock.now_ns()), "start")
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
        with self.cond:
            pending = list(self._queries)
            self._queries.clear()
        for item in pending:
            self._finish(item.key, item.query, None)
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
        closers += [publisher.close for publisher in self._publishers.values()]
        if self._log_publisher is not None:
            closers.append(self._log_publisher.close)
        for close in closers:
            try:
                close()
            except Exception as error:  # the session's close, next, ends the rest anyway
                log(f"undeclaring: {type(error).__name__}: {error}", LogLevel.WARNING)

    # --- the loop -------------------------------------------------------------------------------

    def _loop(self) -> None:
        rate = self.node.rate_hz
        anchor = time.monotonic_ns()
        period_ns = NS / rate if rate else 0.0
        tick = 0
        next_tick: int | None = anchor if rate else None
        with self.cond:
            self._looping = True
        try:
            while True:
                work = self._wait_for_work(next_tick)
                if work is None:
                    return
                queries, inputs, graph_ready = work
                # The work, outside the lock: Zenoh's threads keep queueing meanwhile.
                self._publish_due()
                for query in queries:
                    self._answer(query)
                self._tell_sessions()
                if graph_ready:
                    self._graph_ready_done = True
                    log(f"graph ready: {sorted(self.graph)} alive")
                    self._call("on_graph_ready", self.node.on_graph_ready, self.clock.now_ns())
                for port, item in inputs:
                    self._deliver(port, item)
                if self._recording is not None:
                    for sample in self._recording.queue.drain():
                        self._record(sample)
                if next_tick is not None and time.monotonic_ns() >= next_tick:
                    late = time.monotonic_ns() - next_tick
                    tick += 1
                    if late > period_ns:
                        skipped = int(late // period_ns)  # grid points passed without a call
                        self._counts["timer_overruns"] += skipped
                        tick += skipped
                    next_tick = anchor + round(tick * period_ns)
                    self._call("on_timer", self.node.on_timer, self.clock.now_ns())
                if self._heartbeat.due(time.monotonic()):
                    self._heartbeat.write(self._state().value, time.monotonic())
        finally:
            with self.cond:
                self._closing = True
                self._looping = False

    def _wait_for_work(
        self, next_tick: int | None
    ) -> tuple[list[_Query], list[tuple[_Port, RawSample]], bool] | None:
        """Sleep until there is something to do; then take the queries, one input per port and
        whether the graph just became ready. None once ``stop`` is set."""
        with self.cond:
            while True:
                if self._stop_requested():
                    return None
                if self._queries or self._graph_due() or any(p.subscriber.queue for p in self._ports):
                    break
                if self._sessions_due():
                    break
                if self._recording is not None and len(self._recording.queue) >= RECORDING_BATCH:
                    break
                deadline = next_tick
                if self._delayed:
                    due = self._delayed[0][0]
                    deadline = due if deadline is None else min(deadline, due)
                now = time.monotonic_ns()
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
            queries = list(self._queries)
            self._queries.clear()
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
        for service in self.node.watches:
            live = self._sessions.sessions(service)
            self._call("on_sessions", self.node.on_sessions, service, live, self.clock.now_ns())

    def _graph_due(self) -> bool:
        if self._graph_ready_done or self._watcher is None:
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
        record = self.node.on_record
        self._call(
            "on_record",
            lambda *a: record(*a) or [],
            f"{service}/{stream}",
            sample.payload,
            sample.received_ns,
            stamp,
            seq,
        )

    def _deliver(self, port: _Port, item: RawSample) -> None:
        try:
            message = port.subscriber.decode(item.payload, item.oversize)
        except MessageError as error:
            text = f"input {port.name!r} ({port.source}) rejected: {error}"
            self._errors.append(text[:300])
            if self._log.first(("rejected", port.name, str(error)[:40])):
                log(text, LogLevel.WARNING)
            self._rejections[f"{port.name}.{'oversize' if item.oversize else 'invalid'}"] += 1
            return
        now_ns = self.clock.now_ns()
        why = self._untrusted(port, message.header, now_ns) or self._sequences.problem(
            port.name, message.header
        )
        if why is not None:
            reason, detail = why
            self._rejections[f"{port.name}.{reason}"] += 1
            if reason == "no_session" and not self._graph_ready_done:
                return  # the sender's token is on its way: counted, but no fault of anyone's
            port.subscriber.rejected += 1
            text = f"input {port.name!r} ({port.source}) rejected: {detail}"
            self._errors.append(text[:300])
            if self._log.first(("untrusted", port.name, reason)):
                log(text, LogLevel.WARNING)
            return
        self._sequences.admit(port.name, message.header)
        self._call(f"on_input({port.name!r})", self.node.on_input, port.name, message, now_ns)

    def _untrusted(self, port: _Port, header: Header, now_ns: int) -> tuple[str, str] | None:
        """Why a decoded input is not taken (reason, text), or None: it comes from the one live
        session of its source's service, in that session's epoch, and is not stamped ahead."""
        service = port.sender_service
        live = {} if self._sessions is None else self._sessions.sessions(service)
        return input_problem(service, live, header, now_ns)

    def _call(self, where: str, handler: Callable[..., Any], *args: Any) -> None:
        try:
            emits = handler(*args)
        except Exception as error:
            text, emits = handle_fault(self.node, where, error, self.clock.now_ns())
            self._fault("handler_errors", text, error)
            if emits:
                self._publish(emits, "on_fault")
            return
        self._publish(emits, where)

    def _fault(self, counter: str, text: str, error: BaseException | None = None) -> None:
        """A fault of the node's own (it raised, or emitted wrongly): counted, kept, logged once."""
        self._counts[counter] += 1
        self._errors.append(text[:300])
        self._last_fault_mono = time.monotonic()
        if error is not None:
            last = traceback.extract_tb(error.__traceback__)[-1:] or [None]
            place = (last[0].filename, last[0].lineno) if last[0] is not None else None
            if self._log.first((counter, type(error), place)):
                log(f"{text}\n{''.join(traceback.format_exception(error)).rstrip()}", LogLevel.ERROR)
        elif self._log.first((counter, text[:60])):
            log(text, LogLevel.ERROR)

    # --- publishing -----------------------------------------------------------------------------

    def _publish(self, emits: Any, where: str) -> None:
        if not isinstance(emits, list | tuple):
            self._fault("emit_errors", f"{where} returned {type(emits).__name__}, not a list of Emit")
            return
        for emit in emits:
            if not isinstance(emit, Emit):
                self._fault("emit_errors", f"{where} returned a {type(emit).__name__}, not an Emit")
                continue
            publisher = self._publishers.get(emit.stream)
            if publisher is None:
                self._fault(
                    "emit_errors",
                    f"{where} emitted on {emit.stream!r}, not one of its outputs {sorted(self._publishers)}",
                )
                continue
            if not isinstance(emit.message, publisher.message):
                self._fault(
                    "emit_errors",
                    f"{where} emitted a {type(emit.message).__name__} on {emit.stream!r}, "
                    f"which carries {publisher.message.__name__}",
                )
                continue
            delay = emit.delay_s
            if not (isinstance(delay, int | float) and math.isfinite(delay) and delay >= 0):
                self._fault("emit_errors", f"{where} emitted on {emit.stream!r} with delay_s {delay!r}")
                continue
            if delay > 0:
                self._order += 1
                due = time.monotonic_ns() + round(delay * NS)
                heapq.heappush(self._delayed, (due, self._order, publisher, emit.message))
            else:
                self._put(publisher, emit.message)

    def _publish_due(self) -> None:
        now = time.monotonic_ns()
        while self._delayed and self._delayed[0][0] <= now:
            _, _, publisher, message = heapq.heappop(self._delayed)
            self._put(publisher, message)

    def _put(self, publisher: Publisher[Message], message: Message) -> None:
        try:
            publisher.put(message)
        except Exception as error:
            self._counts["publish_errors"] += 1
            text = f"publishing on {publisher.key} failed: {type(error).__name__}: {error}"
            self._errors.append(text[:300])
            if self._log.first(("publish", publisher.key, type(error))):
                log(text, LogLevel.ERROR)

    # --- queries --------------------------------------------------------------------------------

    def _on_query(self, kind: str, name: str, key: str, query: zenoh.Query) -> None:
        # On a Zenoh thread: nothing may escape, and the node is not touched here.
        try:
            with self.cond:
                queue_it = not self._closing and len(self._queries) < MAX_PENDING_QUERIES
                # Requests wait for the loop; health before the loop is answered here.
                if queue_it and (self._looping or kind == "request"):
                    self._queries.append(_Query(kind, name, key, query))
                    self.cond.notify_all()
                    return
                answer_now = kind == "health" and not self._looping and not self._closing
            if answer_now:
                self._finish(key, query, encode(self._health(starting=True)))
            else:
                self._finish(key, query, None, "stopping" if self._closing else "busy")
        except BaseException:
            try:
                query.drop()
            except BaseException:
                pass

    def _finish(self, key: str, query: zenoh.Query, payload: bytes | None, error: str = "stopping") -> None:
        """Reply (``payload`` on ``key``, or an error) and release the query (the caller's
        ``get`` waits until every instance is released)."""
        try:
            if payload is None:
                query.reply_err(pack_answer({"error": error}))
            else:
                query.reply(key, payload)
        except Exception as e:
            self._errors.append(f"answering {key}: {type(e).__name__}: {e}"[:300])
        finally:
            try:
                query.drop()
            except Exception:
                pass

    def _answer(self, item: _Query) -> None:
        if item.kind == "health":
            try:
                payload = encode(self._health(starting=False))
            except Exception as error:  # a bug here must not end the node
                self._fault("handler_errors", f"health answer failed: {type(error).__name__}: {error}", error)
                self._finish(item.key, item.query, None, "health answer failed")
                return
            self._finish(item.key, item.query, payload)
            return
        try:
            answer = self.node.on_request(item.name, self.clock.now_ns())
            if not isinstance(answer, dict):
                raise TypeError(f"on_request returned a {type(answer).__name__}, not a dict")
            payload = pack_answer(answer)
        except Exception as error:
            text = f"on_request({item.name!r}) raised {type(error).__name__}: {error}"
            self._fault("handler_errors", text, error)
            payload = pack_answer({"error": f"{type(error).__name__}: {error}"})
        self._finish(item.key, item.query, payload)

    # --- health ---------------------------------------------------------------------------------

    def _health(self, starting: bool) -> Health:
        """The health answer; ``starting``: from a Zenoh thread, before the loop (no node calls)."""
        details: dict[str, float | int | str | bool | None] = {}
        errors: list[str] = []
        rates: dict[str, float] = {}
        if starting:
            state = ServiceState.STARTING
        else:
            try:
                state = ServiceState(self.node.health_state())
            except Exception as error:
                state = ServiceState.DEGRADED
                self._fault("handler_errors", f"health_state raised {type(error).__name__}: {error}", error)
            try:
                details.update(self.node.health_details())
            except Exception as error:
                self._fault("handler_errors", f"health_details raised {type(error).__name__}: {error}", error)
            errors.extend(self.node.errors)
            recent = self._last_fault_mono is not None and (
                time.monotonic() - self._last_fault_mono < DEGRADED_WINDOW_S
            )
            if state is ServiceState.READY and recent:
                state = ServiceState.DEGRADED
            rates = {stream: round(p.rate.rate_hz(), 3) for stream, p in self._publishers.items()}
        details.update(self._executor_details())
        errors.extend(self._errors)
        self._health_seq += 1
        fields: dict[str, Any] = {
            "header": Header(stamp_ns=time.time_ns(), seq=self._health_seq),
            "service": self.service,
            "pid": os.getpid(),
            "state": state,
            "uptime_s": time.monotonic() - self.started_mono,
            "received": {p.name: p.subscriber.received for p in self._ports},
            "rejected": {p.name: p.subscriber.rejected for p in self._ports},
            "published": {stream: p.published for stream, p in self._publishers.items()},
            "rates_hz": rates,
            "errors": errors,
            "details": details,
        }
        try:
            return Health(**fields)
        except ValidationError as error:  # the node's details of a type the wire does not carry
            fields["details"] = self._executor_details()
            fields["errors"] = [*errors, f"health_details is not a map of numbers and strings: {error}"[:300]]
            return Health(**fields)

    def _state(self) -> ServiceState:
        """The node's state, but READY reads DEGRADED while a fault is recent (loop thread only)."""
        try:
            state = ServiceState(self.node.health_state())
        except Exception as error:
            state = ServiceState.DEGRADED
            self._fault("handler_errors", f"health_state raised {type(error).__name__}: {error}", error)
        recent = self._last_fault_mono is not None and (
            time.monotonic() - self._last_fault_mono < DEGRADED_WINDOW_S
        )
        return ServiceState.DEGRADED if state is ServiceState.READY and recent else state

    def _executor_details(self) -> dict[str, float | int | str | bool | None]:
        details: dict[str, float | int | str | bool | None] = {
            f"executor.{name}": count for name, count in self._counts.items()
        }
        details["executor.graph_ready"] = self._graph_ready_done
        details["executor.delayed_emits"] = len(self._delayed)
        details["executor.callback_errors"] = sum(p.subscriber.callback_errors for p in self._ports)
        for port in self._ports:
            details[f"executor.dropped.{port.name}"] = port.subscriber.dropped
            details[f"executor.queued.{port.name}"] = len(port.subscriber.queue)  # a soak watches these
        for key, count in self._rejections.items():
            details[f"executor.rejected.{key}"] = count
        if self._log_publisher is not None:
            details["executor.log_lines"] = self._log_publisher.published
        if self._recording is not None:
            # A recorder that falls behind loses the oldest samples: its health must say so.
            details["executor.dropped.recording"] = self._recording.queue.dropped
            details["executor.received.recording"] = self._recording.queue.received
            details["executor.queued.recording"] = len(self._recording.queue)
        details.update(current_priority())  # what the process runs at (`vbt status` shows it)
        return details
