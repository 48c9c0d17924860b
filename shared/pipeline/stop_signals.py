"""SIGINT and SIGTERM for a node's process: a stop on request, which ends it within a second.

Installed by the Zenoh executor (main thread only, Python's rule). A signal sets ``signalled``
and wakes the executor's loop, which sees the flag between handlers (each takes milliseconds:
raising inside one could surface in a C extension's call as a SystemError instead); before the
loop runs (during a long ``start``) it raises :class:`SignalStop` in whatever the node is doing.
Either way the executor closes its declarations, the session and the node, and returns
normally, so that the process exits 0. A signal that arrives while closing is ignored (closing
takes milliseconds); an exit watchdog ends the process should the closing hang.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import Any

from shared.bus import exit_watchdog, log


class SignalStop(SystemExit):
    """SIGINT or SIGTERM, raised in the main thread to end the node (and caught by its executor)."""


class StopSignals:
    """The handler of SIGINT and SIGTERM for one executor: ``wake`` is notified, ``closing()``
    and ``looping()`` say what the executor is doing (see the module docstring)."""

    def __init__(
        self, wake: threading.Condition, closing: Callable[[], bool], looping: Callable[[], bool]
    ) -> None:
        self.wake = wake
        self.closing = closing
        self.looping = looping
        self.signalled = False
        self._previous: dict[int, Any] = {}

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            raise ValueError("install_signal_handlers needs the main thread (Python's rule)")
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._on_signal)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        if self.closing():
            return  # closing takes milliseconds: let it finish
        log(f"{signal.Signals(signum).name}: stopping")
        exit_watchdog()  # a stop on a signal must end the process, however the closing goes
        # The flag too: should the exception be swallowed (a callback Zenoh runs inline in this
        # thread catches everything), the loop still sees the stop when it wakes.
        self.signalled = True
        with self.wake:  # reentrant: this thread may hold it already
            self.wake.notify_all()
        if self.looping():
            return  # the loop sees the flag between handlers
        raise SignalStop(0)
