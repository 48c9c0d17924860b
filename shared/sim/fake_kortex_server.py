"""The fake Gen3 as a process of its own, reached over TCP as a real Gen3 is:

    python -m shared.sim.fake_kortex_server --port 10000

and, in the graph, ``[bridge.kortex] client = "fake_process"``, ``address = "127.0.0.1"``,
``port = 10000``. The robot is a :class:`~shared.sim.fake_kortex.FakeGen3` on the wall clock (its
tool frame the flange's, ``tool_in_flange`` the identity), at ``--q0-deg``; the wire is
``shared.devices.kortex_socket``'s. One thread per connection, every call under one lock, and a
watchdog thread that integrates the arm every ``WATCH_S``, so the robot's own inactivity
timeouts end a silent session and stop the arm when nobody calls at all.

The timeouts are the session's (its CreateSession's); a session asking 0 ms gets the robot's
defaults (``--session-inactivity-timeout-s``, ``--connection-inactivity-timeout-s``). A socket its
client closed ends nothing by itself: the session lapses by its timeout, as when a cable is
pulled and no close ever arrives. The robot hears one client: a second session replaces the
first, and any connection's calls count as its activity (one arm, one commander).

Besides Kortex's calls it answers ``FakeGen3.State`` (:func:`fake_state`: what the arm holds, how
the last session ended), which counts as nobody's activity, so that a test or an operator may
watch the robot without keeping a session alive. It prints one line when it listens
(``listening on HOST:PORT``) and one per session it ends by a timeout, flushed.
"""

from __future__ import annotations

import argparse
import os
import socket
import socketserver
import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from shared.devices.kortex import KORTEX_TCP_PORT
from shared.devices.kortex_socket import (
    CreateSessionInfo,
    FrameReader,
    Link,
    RouterClientSendOptions,
    ServoingModeInformation,
    feedback_to_wire,
    send_frame,
    twist_command_from_wire,
)
from shared.sim.fake_kortex import (
    DEFAULT_CONNECTION_INACTIVITY_TIMEOUT_S,
    DEFAULT_SESSION_INACTIVITY_TIMEOUT_S,
    FAKE_HOME_Q_DEG,
    FakeGen3,
)

WATCH_S = 0.01  # how often the watchdog integrates the arm (and checks the timeouts)
KEEP_CALLS = 1000  # the calls a long run keeps on record (their counts are all kept)
STATE_CALL = "FakeGen3.State"


class FakeKortexServer(socketserver.ThreadingTCPServer):
    """A FakeGen3 behind a TCP socket (see the module docstring)."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(
        self,
        robot: FakeGen3,
        host: str = "127.0.0.1",
        port: int = KORTEX_TCP_PORT,
        say: Callable[[str], None] = print,
    ) -> None:
        super().__init__((host, port), _Connection)
        self.robot = robot
        robot.port = self.server_address[1]  # the port a client must name (0 picks one)
        self.lock = threading.Lock()
        self.say = say
        api = robot.api()
        self._transport = api.TCPTransport()
        self._session = api.SessionManager(None)
        self._base = api.BaseClient(None)
        self._cyclic = api.BaseCyclicClient(None)
        self._stopping = threading.Event()
        self._watchdog = threading.Thread(target=self._watch, name="fake-kortex-watchdog", daemon=True)
        self._watchdog.start()

    @property
    def port(self) -> int:
        return self.server_address[1]

    def server_close(self) -> None:
        self._stopping.set()
        super().server_close()

    def _watch(self) -> None:
        seen = 0
        while not self._stopping.wait(WATCH_S):
            with self.lock:
                self.robot.state()  # integrates the arm; a passed deadline ends the session
                stops, why = self.robot.inactivity_stops, self.robot.last_inactivity
                if len(self.robot.calls) > 2 * KEEP_CALLS:
                    del self.robot.calls[:-KEEP_CALLS]
            if stops != seen:
                seen = stops
                self.say(f"session ended: {why}; arm stopped")

    def connected(self, peer: tuple[str, int]) -> None:
        with self.lock:
            self._transport.connect(peer[0], self.robot.port)

    def answer(self, call: str, args: dict[str, Any]) -> Any:
        """The robot's answer to one call (its refusal raises)."""
        options = RouterClientSendOptions()
        with self.lock:
            if call == STATE_CALL:
                return self.robot.state()
            if call == "SessionManager.CreateSession":
                return self._session.CreateSession(CreateSessionInfo(**args))
            if call == "SessionManager.CloseSession":
                return self._session.CloseSession(options)
            if call == "SessionManager.KeepAlive":
                return self._session.KeepAlive(options=options)
            if call == "Base.SetServoingMode":
                return self._base.SetServoingMode(ServoingModeInformation(**args), options=options)
            if call == "Base.SendTwistCommand":
                return self._base.SendTwistCommand(twist_command_from_wire(args), options=options)
            if call == "Base.Stop":
                return self._base.Stop(options=options)
            if call == "BaseCyclic.RefreshFeedback":
                return feedback_to_wire(self._cyclic.RefreshFeedback(options=options))
        raise ValueError(f"{call}: no such call")


class _Connection(socketserver.BaseRequestHandler):
    server: FakeKortexServer

    def handle(self) -> None:
        sock: socket.socket = self.request
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        reader = FrameReader(sock)
        first = True
        while True:
            try:
                request = reader.read()
            except OSError:
                return  # closed or corrupt: the session, if any, lapses by its timeout
            call, args = str(request.get("call")), request.get("args") or {}
            reply: dict[str, Any] = {"id": request.get("id")}
            try:
                if first and call != STATE_CALL:
                    first = False
                    self.server.connected(self.client_address)
                reply["result"] = self.server.answer(call, dict(args))
            except Exception as error:  # the robot's refusal, sent back as Kortex's would be
                reply["error"] = f"{type(error).__name__}: {error}"
            try:
                send_frame(sock, reply)
            except OSError:
                return


def fake_state(address: str, port: int, timeout_s: float = 2.0) -> dict[str, Any]:
    """What the fake Gen3 process at ``address:port`` holds now (:meth:`FakeGen3.state`), on a
    connection of its own that opens no session."""
    link = Link(timeout_s)
    link.connect(address, port)
    try:
        return link.call(STATE_CALL, {}, timeout_s)
    finally:
        link.close()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m shared.sim.fake_kortex_server",
        description="A fake Kinova Gen3 (the simulated arm) answering Kortex calls over TCP.",
    )
    parser.add_argument("--host", default="127.0.0.1", help="the address to listen on")
    parser.add_argument("--port", type=int, default=KORTEX_TCP_PORT, help="0: any free port")
    parser.add_argument("--username", default="admin")
    parser.add_argument(
        "--password-env", default="KORTEX_PASSWORD", help="the password's variable (else admin)"
    )
    parser.add_argument(
        "--session-inactivity-timeout-s", type=float, default=DEFAULT_SESSION_INACTIVITY_TIMEOUT_S
    )
    parser.add_argument(
        "--connection-inactivity-timeout-s", type=float, default=DEFAULT_CONNECTION_INACTIVITY_TIMEOUT_S
    )
    parser.add_argument(
        "--q0-deg", type=float, nargs=7, default=FAKE_HOME_Q_DEG, help="the start's joint angles"
    )
    args = parser.parse_args(argv)

    def say(line: str) -> None:
        print(line, flush=True)

    try:
        robot = FakeGen3.at(
            np.radians(args.q0_deg),
            np.eye(4),
            username=args.username,
            password=os.environ.get(args.password_env) or "admin",
            session_inactivity_timeout_s=args.session_inactivity_timeout_s,
            connection_inactivity_timeout_s=args.connection_inactivity_timeout_s,
        )
        server = FakeKortexServer(robot, args.host, args.port, say)
    except (ValueError, OSError) as error:
        print(f"fake Gen3: {error}", file=sys.stderr)
        return 2
    say(f"listening on {args.host}:{server.port}")
    try:
        server.serve_forever(poll_interval=0.1)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
