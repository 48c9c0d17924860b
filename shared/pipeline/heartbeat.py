"""A heartbeat file: a service's state, rewritten about once a second while its loop runs.

A container's healthcheck reads it with the shell alone (``deploy/healthcheck.sh``: the file's age
from ``stat``, its first word), so a check costs a few milliseconds and starts no Python and no
bus session. The file is where ``$VBT_HEARTBEAT_FILE`` says (the image sets it); unset, there is
no heartbeat. Each write goes to a temporary file first and is renamed into place, so a reader
never sees half a line. A file that cannot be written is logged once; the service runs on (a
healthcheck failing is what says so).
"""

from __future__ import annotations

import os
from pathlib import Path

from shared.bus import log
from shared.messages import LogLevel

HEARTBEAT_ENV = "VBT_HEARTBEAT_FILE"
HEARTBEAT_PERIOD_S = 1.0  # the file's age stays below this (plus one loop turn) while all is well


class Heartbeat:
    """Writes ``<state> <service>`` to ``path`` at most every ``period_s`` [s] (``beat``), or at once
    (``write``). With ``path`` None it does nothing."""

    def __init__(self, path: Path | None, service: str, period_s: float = HEARTBEAT_PERIOD_S) -> None:
        self.path = path
        self.service = service
        self.period_s = period_s
        self._last_s: float | None = None
        self._failed = False
        self.writes = 0

    @classmethod
    def from_env(cls, service: str) -> Heartbeat:
        value = os.environ.get(HEARTBEAT_ENV, "").strip()
        return cls(Path(value) if value else None, service)

    def due(self, now_s: float) -> bool:
        """``now_s``: a monotonic clock's reading [s]."""
        return self.path is not None and (self._last_s is None or now_s - self._last_s >= self.period_s)

    def beat(self, state: str, now_s: float) -> None:
        if self.due(now_s):
            self.write(state, now_s)

    def write(self, state: str, now_s: float) -> None:
        if self.path is None:
            return
        self._last_s = now_s
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        try:
            tmp.write_text(f"{state} {self.service}\n")
            os.replace(tmp, self.path)
            self.writes += 1
        except OSError as error:
            if not self._failed:
                self._failed = True
                log(f"heartbeat {self.path}: {error}", LogLevel.WARNING)
