"""Logging: :func:`log` to stderr and, in a service, on the bus (:class:`LogPublisher`), problems
reported once (:class:`OnceLog`), and the exit watchdog of a stopping process."""

from __future__ import annotations

import contextlib
import itertools
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import msgpack
import zenoh

from shared.bus.keys import LOG_STREAM, data_key
from shared.messages import MAX_LOG_TEXT, Header, LogLevel, LogLine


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
