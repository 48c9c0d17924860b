"""Ending with the run: each process of a graph with ``end_with_referee = true`` stops by itself
once the referee has reported (``vbt/<robot>/referee/report``), as `vbt up` stops its children.

That is how `docker compose up` (config/compose.toml) ends by itself: every container exits.
The referee goes first (``EXIT_DELAY_S``), with the verdict as its exit status (``verdict_code``:
0 when the contour was completed, 1 for any other end), so that `docker compose up
--exit-code-from referee` returns it; the logger last, so that the recording holds everyone's last
messages before it is closed; the router once no service is alive (or after ``ROUTER_WAIT_S``).

A process stops the way a signal stops it (SIGTERM to itself: the executor closes the node, the
logger its recording, and exits 0). The report is watched on a session of its own, so no node
changes. Only a message that validates as a ``TrialReport`` on the referee's key counts; anything
else is counted as rejected and ignored.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack

import zenoh

from services.referee import COMPLETED
from shared.bus import (
    AliveWatcher,
    RawSample,
    data_key,
    log,
    open_session,
    set_watchdog_status,
    subscribe_robot,
)
from shared.messages import LogLevel, MessageError, TrialReport, decode
from shared.pipeline.config import BusConfig

VERDICT_COMPLETED, VERDICT_NOT_COMPLETED = 0, 1
# [s] from the report to the stop: the referee first, the logger last.
EXIT_DELAY_S = {"referee": 0.5, "logger": 3.0}
DEFAULT_EXIT_DELAY_S = 1.5
ROUTER_WAIT_S = 20.0  # [s] the router waits at most this long for the services to leave


def verdict_code(end_reason: str) -> int:
    """The exit status of a run that ended with ``end_reason``."""
    return VERDICT_COMPLETED if end_reason == COMPLETED else VERDICT_NOT_COMPLETED


def signal_self() -> None:
    """Stop this process as SIGTERM does (the executor's clean stop)."""
    os.kill(os.getpid(), signal.SIGTERM)


class ReportWatch:
    """The referee's first valid report; ``on_report`` runs once, ``delay_s`` [s] after it, on a
    timer thread. ``on_sample`` is called from Zenoh's threads."""

    def __init__(self, robot: str, delay_s: float, on_report: Callable[[], None]) -> None:
        self.key = data_key(robot, "referee", "report")
        self.delay_s = delay_s
        self.on_report = on_report
        self.report: TrialReport | None = None
        self.rejected = 0
        self._lock = threading.Lock()

    def on_sample(self, sample: RawSample) -> None:
        try:
            if sample.key != self.key:
                return
            try:
                report = decode(TrialReport, sample.payload)
            except MessageError as error:
                with self._lock:
                    self.rejected += 1
                log(f"ignoring a referee report that does not validate: {error}", LogLevel.WARNING)
                return
            with self._lock:
                if self.report is not None:
                    return
                self.report = report
            log(f"the referee says: {report.end_reason}; stopping in {self.delay_s:g} s")
            timer = threading.Timer(self.delay_s, self.on_report)
            timer.daemon = True
            timer.start()
        except BaseException as error:  # on a Zenoh thread: nothing may escape
            try:
                log(f"report watch: {type(error).__name__}: {error}", LogLevel.ERROR)
            except BaseException:
                pass

    def exit_code(self) -> int | None:
        """The verdict's exit status; None before a report."""
        with self._lock:
            return None if self.report is None else verdict_code(self.report.end_reason)


def watch_for_end(stack: ExitStack, bus: BusConfig, robot: str, service: str) -> ReportWatch:
    """A watch on a session of its own (closed with ``stack``) that stops this process after the
    report; ``service`` picks the delay. The referee's process keeps its verdict as its exit
    status even if its closing hangs and the exit watchdog ends it."""

    def stop() -> None:
        code = watch.exit_code()
        if service == "referee" and code is not None:
            set_watchdog_status(code)
        signal_self()

    watch = ReportWatch(robot, EXIT_DELAY_S.get(service, DEFAULT_EXIT_DELAY_S), stop)
    session = stack.enter_context(open_session(bus, "tool", user=service))  # as itself, under access control
    subscriber = subscribe_robot(session, robot, watch.on_sample, pattern="referee/report")
    stack.callback(subscriber.close)
    return watch


def router_end(session: zenoh.Session, robot: str, stop: threading.Event) -> Callable[[], None]:
    """For `vbt router`: after the report, ``stop`` is set once no service of ``robot`` is alive
    (or after ``ROUTER_WAIT_S``). Returns what undeclares the subscriber and the watcher."""
    alive = AliveWatcher(session, robot)

    def when_empty() -> None:
        deadline = time.monotonic() + ROUTER_WAIT_S
        with alive.condition:
            alive.condition.wait_for(lambda: not alive.alive or stop.is_set(), deadline - time.monotonic())
        log("the services have left: stopping" if not alive.alive else "services still alive: stopping")
        stop.set()

    def start_waiting() -> None:
        threading.Thread(target=when_empty, name="router-end", daemon=True).start()

    watch = ReportWatch(robot, 0.0, start_waiting)
    subscriber = subscribe_robot(session, robot, watch.on_sample, pattern="referee/report")

    def close() -> None:
        subscriber.close()
        alive.close()

    return close
