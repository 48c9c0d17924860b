"""Sessions: the Zenoh configuration of each role, and opening a session.

Exit: a process with an open session and a declared callback subscriber or queryable hangs at
exit, so sessions are only handed out by :func:`open_session` (a context manager that closes).
"""

from __future__ import annotations

import contextlib
import json
import threading
from collections.abc import Callable, Iterator
from typing import Any, Literal

import zenoh

from shared.bus.security import security_config
from shared.credentials import CredentialsError
from shared.pipeline.config import BusConfig

Role = Literal["service", "router", "tool"]


# Clients retry their router this often while they wait for it (and after losing it): a client
# started before its router then joins within about 0.2 to 1 s of it coming up.
RETRY_PERIOD_INIT_MS = 200
RETRY_PERIOD_MAX_MS = 1000


class BusError(RuntimeError):
    """The bus could not be joined, or a peer answered with an error."""


class OpenCancelledError(BusError):
    """Opening a session was given up (``cancelled()`` became true while it waited)."""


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
    (:func:`shared.bus.security.security_config`; CredentialsError when something is missing).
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
