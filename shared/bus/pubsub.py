"""Typed publishers and subscribers of data keys, the bounded queue between Zenoh's threads and
their readers, and a rate meter.

Threads: Zenoh calls subscribers' and queryables' callbacks on its own threads. Every callback
here catches everything (an exception must never reach Zenoh), does as little as it can (copy
the bytes into a bounded queue, notify a condition) and leaves decoding to the consumer's thread.
"""

from __future__ import annotations

import contextlib
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

import zenoh

from shared.bus.keys import robot_pattern
from shared.bus.logs import OnceLog, log
from shared.messages import LogLevel, Message, MessageError, decode, encode
from shared.pipeline.node import NS, StreamKind

M = TypeVar("M", bound=Message)

# How each kind of stream travels (see StreamKind): commands first and never dropped; states
# never dropped; frames dropped rather than queued when a subscriber falls behind.
STREAM_QOS: dict[StreamKind, tuple[zenoh.Priority, zenoh.CongestionControl]] = {
    StreamKind.COMMAND: (zenoh.Priority.REAL_TIME, zenoh.CongestionControl.BLOCK),
    StreamKind.STATE: (zenoh.Priority.DATA_HIGH, zenoh.CongestionControl.BLOCK),
    StreamKind.FRAME: (zenoh.Priority.DATA, zenoh.CongestionControl.DROP),
}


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
