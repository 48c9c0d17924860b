"""The executors' one core: what running a node means, whatever the clock and the transport.

A :class:`NodeRunner` runs one node. It owns what both executors do alike:

- calling a handler under the one error policy (:meth:`NodeRunner.call`): a handler that raises
  is counted (``handler_errors``), its text is kept for health, and
  :func:`~shared.pipeline.node.handle_fault` tells a control-path node (``on_fault``), whose
  stop is published; the run goes on;
- checking an input before the node sees it (:meth:`NodeRunner.take`): its payload within the
  port's size cap and decodable (the transport says, :meth:`NodeRunner.refuse`), from the one live
  session of the service its source names, in that session's epoch, stamped at most
  ``FUTURE_TOLERANCE_NS`` ahead and numbered above the last one taken on the port
  (:mod:`shared.pipeline.trust`); anything else is counted as rejected, by reason;
- checking what a handler returns and publishing it through a :class:`Transport`;
- the timer's grid and its overruns (:class:`TimerGrid`);
- the health counters and the health answer (:meth:`NodeRunner.health`).

The executors differ only in the clock and the transport: the in-process executor
(:mod:`shared.pipeline.sim_executor`) gives simulated time and an in-memory transport, the Zenoh
executor (:mod:`shared.pipeline.zenoh_executor`) :class:`SteadyClock` and Zenoh.

One difference is chosen, not incidental: with ``strict_emits`` (the in-process executor) an emit
on a stream the node does not have, of the wrong type or with a bad delay raises (as does a
transport that fails), so that the test running a graph fails on the wiring bug; on the robot it
is counted (``emit_errors``, ``publish_errors``) and the node goes on. A handler's exception is
never raised: both executors follow the one policy above.
"""

from __future__ import annotations

import math
import os
import time
import traceback
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from pydantic import ValidationError

from shared.messages import Header, Health, LogLevel, Message, ServiceState
from shared.pipeline.node import NS, Emit, Node, handle_fault
from shared.pipeline.trust import SequenceCheck, input_problem

MAX_ERRORS = 8  # the executor's own latest errors kept for the health answer
DEGRADED_WINDOW_S = 10.0  # a handler fault this recent turns READY into DEGRADED

Details = dict[str, float | int | str | bool | None]


class Clock(Protocol):
    def now_ns(self) -> int: ...


class SteadyClock:
    """Wall-clock time [ns] that never jumps: the wall clock read once, advanced by the monotonic
    clock, so that every watchdog is immune to a step of the wall clock while stamps stay
    comparable across processes. ``wall_ns`` and ``mono_ns`` are injectable for tests."""

    def __init__(
        self, wall_ns: Callable[[], int] = time.time_ns, mono_ns: Callable[[], int] = time.monotonic_ns
    ) -> None:
        self._mono_ns = mono_ns
        self._offset = wall_ns() - mono_ns()

    def now_ns(self) -> int:
        return self._offset + self._mono_ns()


class Transport(Protocol):
    def publish(self, stream: str, message: Message, delay_s: float) -> None:
        """Send ``message`` on the node's output ``stream`` (the runner checked both), available
        ``delay_s`` [s] from now (finite, >= 0). May raise: counted as ``publish_errors``."""


@dataclass(frozen=True)
class Problem:
    """Something the runner counted: for the executor's log (say each ``once`` key once)."""

    counter: str  # "handler_errors", "emit_errors", "publish_errors" or "rejected"
    text: str
    once: tuple[object, ...]
    level: LogLevel
    error: BaseException | None = None


class TimerGrid:
    """A timer's ticks on a fixed grid, ``anchor + k / rate_hz``. A tick more than a period late
    fires once and the grid skips to the next point; the skipped ticks are overruns."""

    def __init__(self, rate_hz: float, anchor_ns: int) -> None:
        self.rate_hz = rate_hz
        self.anchor_ns = anchor_ns
        self.tick = 0
        self.overruns = 0

    @property
    def next_ns(self) -> int:
        return self.anchor_ns + round(self.tick * NS / self.rate_hz)

    def advance(self, now_ns: int) -> None:
        """The tick due at ``next_ns`` fires at ``now_ns``: on to the next grid point."""
        period_ns = NS / self.rate_hz
        late = now_ns - self.next_ns
        self.tick += 1
        if late > period_ns:
            skipped = int(late // period_ns)  # grid points passed without a call
            self.overruns += skipped
            self.tick += skipped


def _where_raised(error: BaseException) -> tuple[str, int] | None:
    """Where an exception was raised (file, line): a log says each place once."""
    last = traceback.extract_tb(error.__traceback__)[-1:]
    return (last[0].filename, last[0].lineno or 0) if last else None


class NodeRunner:
    """One node under the executors' one policy (see the module docstring).

    ``sessions(service)``: the live sessions of a service (sender id -> epoch), whom its messages
    are taken from. ``report``: each problem counted, for the executor's log (None: kept only).
    """

    def __init__(
        self,
        node: Node,
        clock: Clock,
        transport: Transport,
        sessions: Callable[[str], Mapping[str, int]],
        *,
        strict_emits: bool = False,
        report: Callable[[Problem], None] | None = None,
    ) -> None:
        self.node = node
        self.clock = clock
        self.transport = transport
        self.sessions = sessions
        self.strict_emits = strict_emits
        self._report = report
        self.counts = {"handler_errors": 0, "emit_errors": 0, "publish_errors": 0, "timer_overruns": 0}
        self.rejections: Counter[str] = Counter()  # "port.reason"
        self.rejected: Counter[str] = Counter()  # per port (a sender unknown before graph-ready: not)
        self.errors: deque[str] = deque(maxlen=MAX_ERRORS)
        self.graph_ready_done = False
        self.timer: TimerGrid | None = None
        self.last_fault_ns: int | None = None
        self._sequences = SequenceCheck()
        self._health_seq = 0

    # --- the node's life ------------------------------------------------------------------------

    def start(self) -> None:
        """``node.start``: what it raises ends the node (and propagates); what it emits goes out."""
        self.publish(self.node.start(self.clock.now_ns()), "start")

    def tell_sessions(self) -> None:
        """The live sessions of each service the node watches, to the node."""
        for service in self.node.watches:
            self.call(
                "on_sessions", self.node.on_sessions, service, self.sessions(service), self.clock.now_ns()
            )

    def graph_ready(self) -> None:
        self.graph_ready_done = True
        self.call("on_graph_ready", self.node.on_graph_ready, self.clock.now_ns())

    def start_timer(self, anchor_ns: int) -> TimerGrid | None:
        """The node's timer grid from ``anchor_ns`` (None for a node with no rate)."""
        if self.node.rate_hz is not None:
            self.timer = TimerGrid(self.node.rate_hz, anchor_ns)
        return self.timer

    def timer_due(self, now_ns: int) -> bool:
        return self.timer is not None and now_ns >= self.timer.next_ns

    def fire_timer(self) -> None:
        """The due tick: the grid moves on (overruns counted), then ``on_timer``."""
        assert self.timer is not None
        self.timer.advance(self.clock.now_ns())
        self.counts["timer_overruns"] = self.timer.overruns
        self.call("on_timer", self.node.on_timer, self.clock.now_ns())

    def record(self, stream: str, payload: bytes, log_time_ns: int, publish_time_ns: int, seq: int) -> None:
        """A recorder's sample, under the same policy as any handler."""
        on_record = self.node.on_record
        self.call(
            "on_record", lambda *a: on_record(*a) or [], stream, payload, log_time_ns, publish_time_ns, seq
        )

    def answer(self, name: str) -> dict[str, Any]:
        """A request's answer; a handler that raises (or answers no dict) is counted as a handler
        error and answered ``{"error": ...}``."""
        try:
            answer = self.node.on_request(name, self.clock.now_ns())
            if not isinstance(answer, dict):
                raise TypeError(f"on_request returned a {type(answer).__name__}, not a dict")
            return answer
        except Exception as error:
            self.fault(
                "handler_errors", f"on_request({name!r}) raised {type(error).__name__}: {error}", error
            )
            return {"error": f"{type(error).__name__}: {error}"}

    # --- the one error policy -------------------------------------------------------------------

    def call(self, where: str, handler: Callable[..., Any], *args: Any) -> None:
        """Call a handler and publish what it returns; if it raises: :func:`handle_fault` (kept,
        and a control-path node's ``on_fault``, whose emits are published), counted, and on."""
        try:
            emits = handler(*args)
        except Exception as error:
            text, emits = handle_fault(self.node, where, error, self.clock.now_ns())
            self.fault("handler_errors", text, error)
            if emits:
                self.publish(emits, "on_fault")
            return
        self.publish(emits, where)

    def fault(self, counter: str, text: str, error: BaseException | None = None) -> None:
        """A fault of the node's own (it raised, or emitted wrongly): counted, kept, reported."""
        self.counts[counter] += 1
        self.errors.append(text[:300])
        self.last_fault_ns = self.clock.now_ns()
        once = (counter, type(error), _where_raised(error)) if error is not None else (counter, text[:60])
        self._tell(Problem(counter, text, once, LogLevel.ERROR, error))

    def note(self, text: str) -> None:
        """An error of the executor's own, kept for health (answering a query failed)."""
        self.errors.append(text[:300])

    def _tell(self, problem: Problem) -> None:
        if self._report is not None:
            self._report(problem)

    # --- inputs ---------------------------------------------------------------------------------

    def refuse(self, port: str, source: str, error: Exception, oversize: bool) -> None:
        """A payload that is no message of the port's type, or over its size cap: rejected."""
        text = f"input {port!r} ({source}) rejected: {error}"
        self.errors.append(text[:300])
        self.rejections[f"{port}.{'oversize' if oversize else 'invalid'}"] += 1
        self.rejected[port] += 1
        self._tell(Problem("rejected", text, ("rejected", port, str(error)[:40]), LogLevel.WARNING))

    def take(self, port: str, message: Message) -> None:
        """A decoded input: to the node if it is to be trusted (see the module docstring)."""
        source = self.node.sources[port]
        service = source.split("/", 1)[0]
        now_ns = self.clock.now_ns()
        header = message.header
        why = input_problem(service, self.sessions(service), header, now_ns) or self._sequences.problem(
            port, header
        )
        if why is not None:
            reason, detail = why
            self.rejections[f"{port}.{reason}"] += 1
            if reason == "no_session" and not self.graph_ready_done:
                return  # the sender's token is on its way: counted, but no fault of anyone's
            self.rejected[port] += 1
            text = f"input {port!r} ({source}) rejected: {detail}"
            self.errors.append(text[:300])
            self._tell(Problem("rejected", text, ("untrusted", port, reason), LogLevel.WARNING))
            return
        self._sequences.admit(port, header)
        self.call(f"on_input({port!r})", self.node.on_input, port, message, now_ns)

    # --- publishing -----------------------------------------------------------------------------

    def publish(self, emits: Any, where: str) -> None:
        """What a handler returned: each valid emit to the transport (see ``strict_emits``)."""
        outputs = self.node.outputs
        if not isinstance(emits, list | tuple):
            self._emit_error(TypeError, f"{where} returned {type(emits).__name__}, not a list of Emit")
            return
        for emit in emits:
            if not isinstance(emit, Emit):
                self._emit_error(TypeError, f"{where} returned a {type(emit).__name__}, not an Emit")
                continue
            spec = outputs.get(emit.stream)
            if spec is None:
                self._emit_error(
                    ValueError,
                    f"{where} emitted on {emit.stream!r}, not one of its outputs {sorted(outputs)}",
                )
                continue
            if not isinstance(emit.message, spec.message):
                self._emit_error(
                    TypeError,
                    f"{where} emitted a {type(emit.message).__name__} on {emit.stream!r}, "
                    f"which carries {spec.message.__name__}",
                )
                continue
            delay = emit.delay_s
            if not (isinstance(delay, int | float) and math.isfinite(delay) and delay >= 0):
                self._emit_error(ValueError, f"{where} emitted on {emit.stream!r} with delay_s {delay!r}")
                continue
            try:
                self.transport.publish(emit.stream, emit.message, float(delay))
            except Exception as error:
                if self.strict_emits:
                    raise  # in one process a transport that fails is a bug of ours
                self.publish_failed(f"{self.node.service}/{emit.stream}", error)

    def _emit_error(self, kind: type[Exception], text: str) -> None:
        if self.strict_emits:
            raise kind(f"{self.node.service}: {text}")
        self.fault("emit_errors", text)

    def publish_failed(self, key: str, error: Exception) -> None:
        """The transport could not send (now, or a delayed emit falling due): counted, kept."""
        self.counts["publish_errors"] += 1
        text = f"publishing on {key} failed: {type(error).__name__}: {error}"
        self.errors.append(text[:300])
        self._tell(Problem("publish_errors", text, ("publish", key, type(error)), LogLevel.ERROR))

    # --- health ---------------------------------------------------------------------------------

    def fault_recent(self) -> bool:
        return self.last_fault_ns is not None and (
            self.clock.now_ns() - self.last_fault_ns < DEGRADED_WINDOW_S * NS
        )

    def state(self) -> ServiceState:
        """The node's state, but READY reads DEGRADED while a fault is recent."""
        try:
            state = ServiceState(self.node.health_state())
        except Exception as error:
            state = ServiceState.DEGRADED
            self.fault("handler_errors", f"health_state raised {type(error).__name__}: {error}", error)
        return ServiceState.DEGRADED if state is ServiceState.READY and self.fault_recent() else state

    def details(self) -> Details:
        """The runner's own numbers, as ``executor.*`` health details."""
        details: Details = {f"executor.{name}": count for name, count in self.counts.items()}
        details["executor.graph_ready"] = self.graph_ready_done
        for key, count in self.rejections.items():
            details[f"executor.rejected.{key}"] = count
        return details

    def health(
        self,
        *,
        starting: bool,
        uptime_s: float,
        received: Mapping[str, int],
        published: Mapping[str, int],
        rates_hz: Mapping[str, float],
        transport_details: Details,
        ports: Sequence[str] | None = None,
    ) -> Health:
        """The health answer. ``starting``: asked before the node runs (from another thread: the
        node is not touched). ``ports``: the input ports to count (all of the node's)."""
        details: Details = {}
        errors: list[str] = []
        if starting:
            state = ServiceState.STARTING
            rates_hz = {}
        else:
            state = self.state()
            try:
                details.update(self.node.health_details())
            except Exception as error:
                self.fault("handler_errors", f"health_details raised {type(error).__name__}: {error}", error)
            errors.extend(self.node.errors)
        own = {**self.details(), **transport_details}
        details.update(own)
        errors.extend(self.errors)
        self._health_seq += 1
        names = list(self.node.sources) if ports is None else list(ports)
        fields: dict[str, Any] = {
            "header": Header(stamp_ns=self.clock.now_ns(), seq=self._health_seq),
            "service": self.node.service,
            "pid": os.getpid(),
            "state": state,
            "uptime_s": max(0.0, uptime_s),
            "received": {p: received.get(p, 0) for p in names},
            "rejected": {p: self.rejected[p] for p in names},
            "published": dict(published),
            "rates_hz": dict(rates_hz),
            "errors": errors,
            "details": details,
        }
        try:
            return Health(**fields)
        except ValidationError as error:  # the node's details of a type the wire does not carry
            fields["details"] = own
            fields["errors"] = [*errors, f"health_details is not a map of numbers and strings: {error}"[:300]]
            return Health(**fields)
