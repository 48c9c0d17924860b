"""Everything Zenoh: key names, session configs, typed publishers and subscribers, tool helpers.

Keys (``KEY_ROOT`` = ``vbt``):

- data: ``vbt/<robot>/<service>/<stream>`` (no ``@``: Zenoh reserves it);
- log lines: ``vbt/<robot>/<service>/log`` (:class:`LogLine`, what :func:`log` printed; so no
  node's stream may be called ``log``: the Zenoh executor refuses one);
- liveliness tokens: ``vbt/<robot>/alive/<service>`` (declared once a node has started: alive
  means ready);
- the health queryable: ``vbt/<robot>/<service>/health`` (answers :class:`Health`);
- request queryables: ``vbt/<robot>/<service>/<request>`` (answer a msgpack map).

``alive`` is therefore no service name, and ``health`` no stream or request name.

Threads: Zenoh calls subscribers' and queryables' callbacks on its own threads. Every callback
here catches everything (an exception must never reach Zenoh), does as little as it can (copy
the bytes into a bounded queue, notify a condition) and leaves decoding to the consumer's thread.

Exit: a process with an open session and a declared callback subscriber or queryable hangs at
exit, so sessions are only handed out by :func:`open_session` (a context manager that closes).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, Generic, Literal, TypeVar

import msgpack
import zenoh

from shared.bus_security import security_config
from shared.credentials import CredentialsError
from shared.messages import (
    MAX_LOG_TEXT,
    Header,
    Health,
    LogLevel,
    LogLine,
    Message,
    MessageError,
    decode,
    encode,
)
from shared.pipeline.config import BusConfig, check_robot_name
from shared.pipeline.node import NS, StreamKind

KEY_ROOT = "vbt"
ALIVE = "alive"  # the key segment of liveliness tokens (so no service may be called that)
HEALTH = "health"  # the health queryable's last segment (so no stream or request may be)
LOG_STREAM = "log"  # every service's log lines: vbt/<robot>/<service>/log (LogLine)

Role = Literal["service", "router", "tool"]
M = TypeVar("M", bound=Message)

# Clients retry their router this often while they wait for it (and after losing it): a client
# started before its router then joins within about 0.2 to 1 s of it coming up.
RETRY_PERIOD_INIT_MS = 200
RETRY_PERIOD_MAX_MS = 1000

# How each kind of stream travels (see StreamKind): commands first and never dropped; states
# never dropped; frames dropped rather than queued when a subscriber falls behind.
STREAM_QOS: dict[StreamKind, tuple[zenoh.Priority, zenoh.CongestionControl]] = {
    StreamKind.COMMAND: (zenoh.Priority.REAL_TIME, zenoh.CongestionControl.BLOCK),
    StreamKind.STATE: (zenoh.Priority.DATA_HIGH, zenoh.CongestionControl.BLOCK),
    StreamKind.FRAME: (zenoh.Priority.DATA, zenoh.CongestionControl.DROP),
}


class BusError(RuntimeError):
    """The bus could not be joined, or a peer answered with an error."""


class OpenCancelledError(BusError):
    """Opening a session was given up (``cancelled()`` became true while it waited)."""


# --- keys ------------------------------------------------------------------------------------------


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


# --- sessions --------------------------------------------------------------------------------------


def _timeout_ms(seconds: float) -> int:
    return -1 if seconds < 0 else round(seconds * 1000)


def zenoh_config(
    bus: BusConfig, role: Role, *, user: str | None = None, acl: dict[str, Any] | None = None
) -> zenoh.Config:
    """The Zenoh configuration of a session in ``role``.

    - ``router``: router mode, listening on ``bus.router_listen`` (an endpoint in use fails at
      once), connecting to nothing.
    - ``service`` or ``tool`` with ``bus.mode = "client"``: a client of the routers at
      ``bus.connect``; ``open`` waits up to ``bus.connect_timeout_s`` for one (negative: forever),
      retrying every 0.2 to 1 s, and fails after that.
    - ``service`` with ``bus.mode = "peer"``: a peer listening on ``bus.listen`` and connecting to
      ``bus.connect`` in the background, retrying forever (peers may start in any order).
    - ``tool`` with ``bus.mode = "peer"``: a peer that listens nowhere and waits up to
      ``connect_timeout_s`` for one of ``bus.connect`` (a tool alone on the bus sees nothing).

    Multicast scouting is off everywhere: sessions meet only where they are told to. The scouting
    delay is 0: without multicast it only made ``open`` wait half a second.

    With ``bus.access_control`` a client authenticates as ``user`` and the router enforces ``acl``
    (:func:`shared.bus_security.security_config`; CredentialsError when something is missing).
    """
    retry = {
        "period_init_ms": RETRY_PERIOD_INIT_MS,
        "period_max_ms": RETRY_PERIOD_MAX_MS,
        "period_increase_factor": 2,
    }
    config: dict[str, Any] = {"scouting": {"multicast": {"enabled": False}, "delay": 0}}
    if role == "router":
        config["mode"] = "router"
        config["listen"] = {"endpoints": list(bus.router_listen), "timeout_ms": 0, "exit_on_failure": True}
        config["connect"] = {"endpoints": []}
    elif role in ("service", "tool"):
        connect: dict[str, Any] = {"endpoints": list(bus.connect), "retry": retry}
        if bus.mode == "peer" and role == "service":
            connect |= {"timeout_ms": -1, "exit_on_failure": False}  # -1 + no exit: in the background
            listen = list(bus.listen)
        else:
            connect |= {"timeout_ms": _timeout_ms(bus.connect_timeout_s), "exit_on_failure": True}
            listen = []
        config["mode"] = bus.mode
        config["connect"] = connect
        config["listen"] = {"endpoints": listen, "timeout_ms": 0, "exit_on_failure": True}
    else:
        raise ValueError(f"a session's role is 'service', 'router' or 'tool', got {role!r}")
    config |= security_config(bus, role == "router", user, acl)
    return zenoh.Config.from_json5(json.dumps(config))


def describe_session(bus: BusConfig, role: Role) -> str:
    """How a session of ``role`` joins the bus, in words (for logs and errors)."""
    if role == "router":
        return f"router listening on {', '.join(bus.router_listen)}"
    if bus.mode == "client":
        wait = "forever" if bus.connect_timeout_s < 0 else f"{bus.connect_timeout_s:g} s"
        return f"client of {', '.join(bus.connect)} (waiting {wait})"
    listen, connect = ", ".join(bus.listen) or "nothing", ", ".join(bus.connect) or "nothing"
    return f"peer listening on {listen}, connecting to {connect}"


# The longest a main thread blocks in one wait: CPython runs a signal's handler in the main thread,
# and a signal the kernel delivers to another thread (Zenoh's) does not interrupt an untimed wait.
SIGNAL_POLL_S = 0.2


def _open_interruptibly(
    config: zenoh.Config, wake: threading.Condition | None, cancelled: Callable[[], bool] | None
) -> zenoh.Session:
    """``zenoh.open`` on a helper thread, so that a signal (which Python handles only in the main
    thread, between bytecodes, never during a Rust call) or ``cancelled()`` can end the wait
    (OpenCancelledError). A session opened after the wait was given up is closed by the helper."""
    cond = wake if wake is not None else threading.Condition()
    box: dict[str, Any] = {}

    def opener() -> None:
        try:
            session: zenoh.Session | None = zenoh.open(config)
            error = None
        except BaseException as e:  # ZError, or anything: hand it to the waiter
            session, error = None, e
        with cond:
            abandoned = bool(box.get("abandoned"))
            if not abandoned:
                box["session"], box["error"], box["done"] = session, error, True
                cond.notify_all()
        if abandoned and session is not None:
            session.close()  # outside the lock: closing may wait on Zenoh's threads

    threading.Thread(target=opener, name="zenoh-open", daemon=True).start()
    try:
        with cond:
            while not box.get("done"):
                if cancelled is not None and cancelled():
                    box["abandoned"] = True
                    raise OpenCancelledError("opening the session was cancelled")
                cond.wait(SIGNAL_POLL_S)  # timed: a signal on another thread wakes no untimed wait
    except BaseException:
        with cond:
            box["abandoned"] = True
            opened = box.pop("session", None)
        if opened is not None:
            opened.close()
        raise
    if box["error"] is not None:
        raise box["error"]
    return box["session"]


@contextlib.contextmanager
def open_session(
    bus: BusConfig,
    role: Role,
    *,
    wake: threading.Condition | None = None,
    cancelled: Callable[[], bool] | None = None,
    user: str | None = None,
    acl: dict[str, Any] | None = None,
) -> Iterator[zenoh.Session]:
    """A Zenoh session for ``role`` (see :func:`zenoh_config`), closed on exit.

    Raises :class:`BusError` when the session cannot be opened (no router within the timeout, an
    endpoint in use). While it waits, a signal still interrupts it; with ``wake`` and
    ``cancelled`` another thread can give up the wait too: it notifies ``wake`` once
    ``cancelled()`` is true, and :class:`OpenCancelledError` is raised. ``user``: who the session
    authenticates as under access control (a refused login is a BusError); ``acl``: the router's
    rules.
    """
    try:
        config = zenoh_config(bus, role, user=user, acl=acl)
    except CredentialsError as error:
        raise BusError(f"cannot join the bus as {describe_session(bus, role)}: {error}") from None
    try:
        session = _open_interruptibly(config, wake, cancelled)
    except zenoh.ZError as error:
        who = f" as user {user!r}" if user and bus.access_control else ""
        raise BusError(f"cannot join the bus{who} as {describe_session(bus, role)}: {error}") from None
    try:
        yield session
    finally:
        session.close()


# --- bookkeeping -----------------------------------------------------------------------------------


class RateMeter:
    """Events per second over the last ``window_s`` (0 once they stop). One thread only."""

    def __init__(self, window_s: float = 5.0, maxlen: int = 4096) -> None:
        self.window_ns = round(window_s * NS)
        self._times: deque[int] = deque(maxlen=maxlen)

    def tick(self, t_ns: int | None = None) -> None:
        self._times.append(time.monotonic_ns() if t_ns is None else t_ns)

    def rate_hz(self, now_ns: int | None = None) -> float:
        now = time.monotonic_ns() if now_ns is None else now_ns
        cutoff = now - self.window_ns
        n = 0
        for t in reversed(self._times):
            if t < cutoff:
                break
            n += 1
        if n == len(self._times):
            # Everything kept is within the window (early on, or saturated): the rate since the
            # oldest event, so that a young stream reads its rate, not its rate times its age.
            span = now - self._times[0] if n else 0
            return (n - 1) * NS / span if n >= 2 and span > 0 else 0.0
        return n * NS / self.window_ns


class OnceLog:
    """Prints each distinct problem to stderr once (a handler failing at 50 Hz must not flood)."""

    def __init__(self, limit: int = 64) -> None:
        self._seen: set[object] = set()
        self._limit = limit
        self._lock = threading.Lock()

    def first(self, key: object) -> bool:
        with self._lock:
            if key in self._seen or len(self._seen) >= self._limit:
                return False
            self._seen.add(key)
            return True


def log(text: str, level: LogLevel = LogLevel.INFO) -> None:
    """A plain line on stderr (the supervisor prefixes the service's name) and, in a service the
    Zenoh executor runs, on the bus too (:class:`LogPublisher`: dropped rather than queued)."""
    try:
        print(text, file=sys.stderr, flush=True)
    except Exception:  # a closed stderr, or a print a signal handler interrupted: never fatal
        pass
    if getattr(_log_guard, "active", False):
        return  # a line logged while this thread publishes one (a signal handler's): stderr only
    try:
        sink = _log_sinks.get(threading.get_ident(), _NO_SINK)
        if sink is _NO_SINK:
            # A thread no executor owns (Zenoh's callbacks, a watchdog): the newest executor's sink.
            sink = next(reversed(_log_fallback.values()), None)
    except RuntimeError:  # another thread changed the sinks just then: this line stays on stderr
        return
    if sink is None:
        return
    _log_guard.active = True
    try:
        sink(text, level)
    except BaseException:  # never fatal, and never logged (that would come back here)
        pass
    finally:
        _log_guard.active = False


LogSink = Callable[[str, LogLevel], None]
_NO_SINK: Any = object()
_log_guard = threading.local()
# Where each executor's thread sends its lines (None: stderr only, as a recorder's do), and the
# sinks in the order they were installed, for the threads no executor owns. Dicts: a line read
# under the GIL sees either the old or the new entry, never a torn one.
_log_sinks: dict[int, LogSink | None] = {}
_log_fallback: dict[int, LogSink] = {}


def install_log_sink(sink: LogSink | None) -> Callable[[], None]:
    """Send the calling thread's :func:`log` lines to ``sink`` too (None: stderr only; other
    threads' lines then never come here); returns what undoes it. One per thread."""
    ident = threading.get_ident()
    _log_sinks[ident] = sink
    if sink is not None:
        _log_fallback[ident] = sink

    def remove() -> None:
        _log_sinks.pop(ident, None)
        _log_fallback.pop(ident, None)

    return remove


class LogPublisher:
    """A service's log lines as :class:`LogLine` on ``vbt/<robot>/<service>/log``, so that a
    recorder has them: background priority and congestion DROP (a line must never hold up the
    service), numbered per service. Called from any thread; what fails is counted, never logged."""

    def __init__(self, session: zenoh.Session, robot: str, service: str) -> None:
        self.key = data_key(robot, service, LOG_STREAM)
        self.service = service
        self.published = 0
        self.failed = 0
        self._seq = itertools.count()  # next() is atomic under the GIL: threads get distinct numbers
        self._publisher = session.declare_publisher(
            self.key, priority=zenoh.Priority.BACKGROUND, congestion_control=zenoh.CongestionControl.DROP
        )

    def __call__(self, text: str, level: LogLevel) -> None:
        try:
            line = LogLine(
                header=Header(stamp_ns=time.time_ns(), seq=next(self._seq)),
                level=level,
                text=text[:MAX_LOG_TEXT],
                service=self.service,
            )
            # A fresh buffer, not the thread's shared packer: this may run inside a signal handler.
            self._publisher.put(msgpack.packb(line.model_dump(mode="python"), use_bin_type=True))
            self.published += 1
        except Exception:
            self.failed += 1

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._publisher.undeclare()


_watchdog_started = False
EXIT_DEADLINE_S = 3.0


_exit_status = 0  # what the watchdog's os._exit says (set_watchdog_status)


def set_watchdog_status(code: int) -> None:
    """The exit status of a process the exit watchdog ends (0 by default): a process whose status
    means something (the referee's verdict) keeps it even if its closing hangs."""
    global _exit_status
    _exit_status = code


def exit_watchdog(seconds: float = EXIT_DEADLINE_S) -> None:
    """Make sure a stopping process is gone within ``seconds``: a daemon thread ends it with
    os._exit (status 0, or set_watchdog_status's) if closing the session hangs (seen when a
    router and all its clients get SIGTERM at the same instant, as when their supervisor is
    killed). Started once; call it on a stop."""
    global _watchdog_started
    if _watchdog_started:
        return
    _watchdog_started = True

    def watch() -> None:
        time.sleep(seconds)
        log(f"still closing after {seconds:g} s: exiting now", LogLevel.WARNING)
        os._exit(_exit_status)

    threading.Thread(target=watch, name="exit-watchdog", daemon=True).start()


# --- publishing ------------------------------------------------------------------------------------


class Publisher(Generic[M]):
    """A typed publisher: priority and congestion control from the stream's kind, the header's
    ``seq`` numbered per stream, counts and a measured rate. ``put`` from one thread."""

    def __init__(
        self, session: zenoh.Session, key: str, message: type[M], kind: StreamKind = StreamKind.STATE
    ) -> None:
        priority, congestion = STREAM_QOS[kind]
        self.key = key
        self.message = message
        self.kind = kind
        self.seq = 0
        self.published = 0
        self.rate = RateMeter()
        # Who publishes (Header.sender, Header.epoch): set by the executor; "" leaves the header's.
        self.sender = ""
        self.epoch = 0
        self._publisher = session.declare_publisher(key, priority=priority, congestion_control=congestion)

    @property
    def priority(self) -> zenoh.Priority:
        return self._publisher.priority

    @property
    def congestion_control(self) -> zenoh.CongestionControl:
        return self._publisher.congestion_control

    @property
    def matched(self) -> bool:
        """Whether some subscriber matches the key now (a tool may wait for one before putting)."""
        # The status object itself is always truthy: its ``matching`` flag is the answer.
        return bool(self._publisher.matching_status.matching)

    def put(self, message: M) -> None:
        """Number and publish ``message`` (TypeError if it is not of the stream's type)."""
        if not isinstance(message, self.message):
            raise TypeError(f"{self.key} carries {self.message.__name__}, not {type(message).__name__}")
        # As the simulated executor does: the publisher numbers the stream, in the message itself.
        message.header.seq = self.seq
        if self.sender:
            message.header.sender, message.header.epoch = self.sender, self.epoch
        payload = encode(message)
        self._publisher.put(payload)
        self.seq += 1
        self.published += 1
        self.rate.tick()

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._publisher.undeclare()


# --- subscribing -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RawSample:
    key: str
    payload: bytes
    received_ns: int  # wall clock at arrival
    oversize: int = 0  # the size of a payload over the cap [bytes], dropped unread (payload b"")


class SampleQueue:
    """A bounded queue filled from Zenoh's threads: when full, the oldest item goes (and is
    counted). Waiting uses ``condition`` (one condition may serve many queues); a push wakes its
    waiters when it is the first item waiting or when ``notify_at`` items wait (1: every push;
    more: a reader that batches is spared a wake-up per item, and learns from the first that a
    batch began, so that it can set its own deadline for it)."""

    def __init__(
        self, maxlen: int, condition: threading.Condition | None = None, *, notify_at: int = 1
    ) -> None:
        if maxlen < 1:
            raise ValueError(f"a queue holds at least one item, got {maxlen}")
        if not 1 <= notify_at <= maxlen:
            raise ValueError(f"notify_at must be within 1..{maxlen}, got {notify_at}")
        self.condition = condition if condition is not None else threading.Condition()
        self.notify_at = notify_at
        self._items: deque[RawSample] = deque(maxlen=maxlen)
        self.received = 0  # items that arrived
        self.dropped = 0  # items pushed out, unread, by newer ones

    def push(self, item: RawSample) -> None:
        with self.condition:
            if len(self._items) == self._items.maxlen:
                self.dropped += 1
            self._items.append(item)
            self.received += 1
            waiting = len(self._items)
            if waiting == 1 or waiting >= self.notify_at:
                self.condition.notify_all()

    def pop(self) -> RawSample | None:
        with self.condition:
            return self._items.popleft() if self._items else None

    def get(self, timeout_s: float | None = None) -> RawSample | None:
        """The oldest item, waiting up to ``timeout_s`` (None: forever) for one; None on timeout."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self.condition:
            while not self._items:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self.condition.wait(remaining)
            return self._items.popleft()

    def drain(self) -> list[RawSample]:
        with self.condition:
            items = list(self._items)
            self._items.clear()
            return items

    def oldest_received_ns(self) -> int | None:
        """When the oldest item waiting arrived (wall clock); None if none waits."""
        with self.condition:
            return self._items[0].received_ns if self._items else None

    def __len__(self) -> int:
        return len(self._items)


class RawSubscriber:
    """Samples of any keys matching ``key_expr``, as :class:`RawSample`: handed to ``callback``
    (on a Zenoh thread; what it raises is counted and logged once, never passed on) or, without
    one, kept in a bounded :class:`SampleQueue` (``queue``) for another thread to read."""

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        callback: Callable[[RawSample], None] | None = None,
        *,
        maxlen: int = 1024,
        condition: threading.Condition | None = None,
        notify_at: int = 1,
        max_bytes: int | None = None,
    ) -> None:
        self.key_expr = key_expr
        self.queue = SampleQueue(maxlen, condition, notify_at=notify_at)
        self.callback = callback
        # A payload over this many bytes is counted and dropped before it is copied or decoded.
        self.max_bytes = max_bytes
        self.oversize = 0
        self.callback_errors = 0
        self.last_error: str | None = None
        self._log = OnceLog()
        self._subscriber = session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # On a Zenoh thread: nothing may escape.
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return  # publishers here never delete
            size = len(sample.payload)
            if self.max_bytes is not None and size > self.max_bytes:
                # Not copied: the reader is told of it (a marker in the queue), rejects and counts it.
                self.oversize += 1
                item = RawSample(str(sample.key_expr), b"", time.time_ns(), oversize=size)
            else:
                item = RawSample(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
            if self.callback is None:
                self.queue.push(item)
            else:
                self.callback(item)
        except BaseException as error:
            try:
                self.callback_errors += 1
                self.last_error = f"{type(error).__name__}: {error}"[:300]
                if self._log.first((type(error), str(error)[:80])):
                    log(
                        f"subscriber {self.key_expr}: {''.join(traceback.format_exception(error)).rstrip()}",
                        LogLevel.ERROR,
                    )
            except BaseException:
                pass

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._subscriber.undeclare()


class Subscriber(Generic[M]):
    """A typed subscriber of one key: raw bytes into a bounded queue (``maxlen``; 1 keeps only
    the newest), decoded in the reading thread, rejections counted."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        message: type[M],
        *,
        maxlen: int = 16,
        condition: threading.Condition | None = None,
        max_bytes: int | None = None,
    ) -> None:
        self.key = key
        self.message = message
        self.rejected = 0
        self.last_rejection: str | None = None
        self._raw = RawSubscriber(
            session, key, maxlen=maxlen, condition=condition, max_bytes=max_bytes or message.max_bytes
        )
        self.queue = self._raw.queue

    @property
    def received(self) -> int:
        return self.queue.received

    @property
    def dropped(self) -> int:
        return self.queue.dropped

    @property
    def callback_errors(self) -> int:
        return self._raw.callback_errors

    @property
    def oversize(self) -> int:
        """Payloads over the size cap, dropped unread."""
        return self._raw.oversize

    def decode(self, payload: bytes, oversize: int = 0) -> M:
        """The message in ``payload``; MessageError (counted as a rejection) if it is not one
        (``oversize``: the size of a payload the cap dropped)."""
        if oversize:
            self.rejected += 1
            self.last_rejection = f"payload of {oversize} bytes, over the cap of {self._raw.max_bytes}"
            raise MessageError(self.last_rejection)
        try:
            return decode(self.message, payload)
        except MessageError as error:
            self.rejected += 1
            self.last_rejection = str(error)
            raise

    def receive(self, timeout_s: float | None = None) -> M | None:
        """The next valid message, waiting up to ``timeout_s``; None on timeout. Invalid ones
        are counted and skipped."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
            item = self.queue.get(remaining)
            if item is None:
                return None
            with contextlib.suppress(MessageError):
                return self.decode(item.payload, item.oversize)

    def close(self) -> None:
        self._raw.close()


def subscribe_robot(
    session: zenoh.Session,
    robot: str,
    callback: Callable[[RawSample], None] | None = None,
    *,
    pattern: str = "**",
    maxlen: int = 1024,
) -> RawSubscriber:
    """Every data sample of ``robot`` (``vbt/<robot>/**``, or ``pattern`` under it) to ``callback``
    or into a bounded queue (a recorder, the supervisor); close it (or the session) when done."""
    return RawSubscriber(session, robot_pattern(robot, pattern), callback, maxlen=maxlen)


# --- liveliness ------------------------------------------------------------------------------------


class AliveWatcher:
    """The services of a robot whose liveliness token is up, kept current from Zenoh's threads
    (tokens already up are reported at once). ``condition`` is notified at each change."""

    def __init__(
        self, session: zenoh.Session, robot: str, condition: threading.Condition | None = None
    ) -> None:
        self.condition = condition if condition is not None else threading.Condition()
        self.changes = 0
        self.callback_errors = 0
        self._alive: set[str] = set()
        self._subscriber = session.liveliness().declare_subscriber(
            alive_pattern(robot), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            service = str(sample.key_expr).rsplit("/", 1)[-1]
            with self.condition:
                if sample.kind == zenoh.SampleKind.PUT:
                    self._alive.add(service)
                else:
                    self._alive.discard(service)
                self.changes += 1
                self.condition.notify_all()
        except BaseException as error:  # on a Zenoh thread: nothing may escape
            try:
                self.callback_errors += 1
                log(f"liveliness watcher: {type(error).__name__}: {error}", LogLevel.ERROR)
            except BaseException:
                pass

    @property
    def alive(self) -> frozenset[str]:
        with self.condition:
            return frozenset(self._alive)

    def wait_for(self, services: Iterable[str], timeout_s: float | None = None) -> bool:
        """True once every one of ``services`` is alive; False if ``timeout_s`` passes first."""
        wanted = set(services)
        with self.condition:
            return self.condition.wait_for(lambda: wanted <= self._alive, timeout_s)

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._subscriber.undeclare()


class SessionWatcher:
    """The sessions of a robot's ready services, from their session tokens (:func:`session_key`):
    service -> {zid: epoch}, kept current from Zenoh's threads; ``condition`` is notified at each
    change. A malformed token is ignored (counted)."""

    def __init__(
        self, session: zenoh.Session, robot: str, condition: threading.Condition | None = None
    ) -> None:
        self.condition = condition if condition is not None else threading.Condition()
        self.changes = 0
        self.malformed = 0
        self._sessions: dict[str, dict[str, int]] = {}
        self._subscriber = session.liveliness().declare_subscriber(
            session_pattern(robot), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            service, zid, epoch_text = str(sample.key_expr).rsplit("/", 3)[-3:]
            if not epoch_text.isdigit() or len(epoch_text) > 19:
                with self.condition:
                    self.malformed += 1
                return
            with self.condition:
                live = self._sessions.setdefault(service, {})
                if sample.kind == zenoh.SampleKind.PUT:
                    live[zid] = int(epoch_text)
                else:
                    live.pop(zid, None)
                self.changes += 1
                self.condition.notify_all()
        except BaseException:  # on a Zenoh thread: nothing may escape
            with contextlib.suppress(BaseException):
                self.malformed += 1

    def sessions(self, service: str) -> dict[str, int]:
        """The live sessions of ``service``: zid -> epoch (one, normally)."""
        with self.condition:
            return dict(self._sessions.get(service, {}))

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._subscriber.undeclare()


# --- tools -----------------------------------------------------------------------------------------


def alive_services(session: zenoh.Session, robot: str, timeout_s: float = 1.0) -> set[str]:
    """The services of ``robot`` whose liveliness token is up now."""
    services = set()
    for reply in session.liveliness().get(alive_pattern(robot), timeout=timeout_s):
        if reply.ok is not None:
            services.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
    return services


def _first_reply(
    session: zenoh.Session, key: str, timeout_s: float
) -> zenoh.Sample | zenoh.ReplyError | None:
    for reply in session.get(key, timeout=timeout_s):
        return reply.ok if reply.ok is not None else reply.err
    return None


def query_health(session: zenoh.Session, robot: str, service: str, timeout_s: float = 1.0) -> Health | None:
    """The service's health; None if nothing answered within ``timeout_s``. MessageError if the
    answer is not a valid :class:`Health`, BusError if it is an error reply."""
    reply = _first_reply(session, health_key(robot, service), timeout_s)
    if reply is None:
        return None
    if isinstance(reply, zenoh.ReplyError):
        raise BusError(f"{service} health: {_error_text(reply.payload.to_bytes())}")
    return decode(Health, reply.payload.to_bytes())


def query_all_health(session: zenoh.Session, robot: str, timeout_s: float = 1.0) -> dict[str, Health]:
    """The health of every service of ``robot`` that answers within ``timeout_s``, by service
    (one query on ``vbt/<robot>/*/health``; answers that are not a valid Health are left out)."""
    answers: dict[str, Health] = {}
    for reply in session.get(robot_pattern(robot, f"*/{HEALTH}"), timeout=timeout_s):
        if reply.ok is None:
            continue
        with contextlib.suppress(MessageError):
            answers[str(reply.ok.key_expr).split("/")[2]] = decode(Health, reply.ok.payload.to_bytes())
    return answers


def request(session: zenoh.Session, robot: str, service: str, name: str, timeout_s: float = 2.0) -> dict:
    """Ask ``service`` for ``name`` (`vbt resume`: ``name = "resume"``); its answer, a dict (one
    with an ``"error"`` key when the service's handler failed). TimeoutError if nothing answered
    within ``timeout_s``, BusError for an error reply or an answer that is not a msgpack map."""
    reply = _first_reply(session, request_key(robot, service, name), timeout_s)
    if reply is None:
        raise TimeoutError(f"no answer from {service!r} to {name!r} within {timeout_s:g} s (is it running?)")
    payload = reply.payload.to_bytes()
    if isinstance(reply, zenoh.ReplyError):
        raise BusError(f"{service} {name}: {_error_text(payload)}")
    try:
        answer = msgpack.unpackb(payload, raw=False)
    except Exception as error:  # msgpack raises several unrelated types for bad bytes
        raise BusError(f"{service} {name}: the answer is not msgpack ({type(error).__name__})") from None
    if not isinstance(answer, dict):
        raise BusError(f"{service} {name}: the answer is a {type(answer).__name__}, not a map")
    return answer


def _error_text(payload: bytes) -> str:
    try:
        answer = msgpack.unpackb(payload, raw=False)
        if isinstance(answer, dict) and "error" in answer:
            return str(answer["error"])
    except Exception:  # not msgpack: show it as text
        pass
    return payload.decode("utf-8", "replace")[:300]


def pack_answer(answer: dict) -> bytes:
    """A request's answer on the wire (msgpack, binary-safe)."""
    return msgpack.packb(answer, use_bin_type=True)
