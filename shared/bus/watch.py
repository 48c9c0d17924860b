"""Liveliness: who is up on the bus (services' tokens, and the sessions they name)."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterable

import zenoh

from shared.bus.keys import alive_pattern, session_pattern
from shared.bus.logs import log
from shared.messages import LogLevel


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


def alive_services(session: zenoh.Session, robot: str, timeout_s: float = 1.0) -> set[str]:
    """The services of ``robot`` whose liveliness token is up now."""
    services = set()
    for reply in session.liveliness().get(alive_pattern(robot), timeout=timeout_s):
        if reply.ok is not None:
            services.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
    return services
