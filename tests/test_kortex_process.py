"""The fake Gen3 as a process of its own (shared/sim/fake_kortex_server.py), reached over a socket
(shared/devices/kortex_socket.py) as the real arm is: the robot's own inactivity timeouts stop the
arm when its client dies, and a robot that stops answering never holds up the bridge's stop path.

The robot's timeout rules are checked first on the in-process fake, on the test's clock.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest

from services.bridge import BridgeNode
from services.graph import GraphConfig, build_node, load_graph
from shared.devices.kortex import KortexArm
from shared.devices.kortex_socket import CreateSessionInfo, FrameReader, KortexServerError, Link
from shared.messages import AppliedReason, Header, ServiceState, TwistCommand
from shared.pipeline.node import Emit
from shared.sim.fake_kortex import (
    DEFAULT_CONNECTION_INACTIVITY_TIMEOUT_S,
    DEFAULT_SESSION_INACTIVITY_TIMEOUT_S,
    FAKE_HOME_Q_DEG,
    FakeGen3,
)
from shared.sim.fake_kortex_server import fake_state
from tests.helpers import wait_until

ROOT = Path(__file__).resolve().parents[1]
REAL_ROBOT = ROOT / "config" / "real-robot.toml"
FORWARD = (0.01, 0.0, 0.0, 0.0, 0.0, 0.1)  # along the contour, turning a little (in C)
LOCALHOST = "127.0.0.1"


# --- the robot's own timeouts, on the test's clock ------------------------------------------------------


def _session(fake: FakeGen3, session_ms: int, connection_ms: int) -> object:
    api = fake.api()
    transport = api.TCPTransport()
    transport.connect("192.168.1.10", fake.port)
    session = api.SessionManager(api.RouterClient(transport, lambda error: None))
    session.CreateSession(CreateSessionInfo("admin", "admin", session_ms, connection_ms))
    return session


def test_keep_alives_hold_the_connection_but_not_the_session() -> None:
    t = [0.0]
    fake = FakeGen3.at(np.radians(FAKE_HOME_Q_DEG), np.eye(4), clock=lambda: t[0])
    session = _session(fake, session_ms=1000, connection_ms=200)
    while t[0] < 0.9:  # KeepAlives only, well within the connection timeout
        t[0] += 0.1
        session.KeepAlive()
        assert fake.state()["session_open"]
    t[0] = 1.05  # a second with nothing but KeepAlives: the session lapses
    state = fake.state()
    assert not state["session_open"] and state["last_inactivity"] == "session inactivity timeout"
    with pytest.raises(KortexServerError, match="no session"):
        session.KeepAlive()
    # Silence: the connection's timeout comes first.
    session = _session(fake, session_ms=1000, connection_ms=200)
    t[0] += 0.25
    state = fake.state()
    assert not state["session_open"] and state["last_inactivity"] == "connection inactivity timeout"
    assert state["inactivity_stops"] == 2


def test_a_session_asking_no_timeouts_gets_the_robots_defaults() -> None:
    fake = FakeGen3.at(np.radians(FAKE_HOME_Q_DEG), np.eye(4), clock=lambda: 0.0)
    _session(fake, session_ms=0, connection_ms=0)
    assert fake.session_timeout_s == DEFAULT_SESSION_INACTIVITY_TIMEOUT_S
    assert fake.connection_timeout_s == DEFAULT_CONNECTION_INACTIVITY_TIMEOUT_S
    with pytest.raises(KortexServerError, match=">= 0 ms"):
        _session(fake, session_ms=-1, connection_ms=100)
    with pytest.raises(ValueError, match="> 0 s"):
        FakeGen3.at(np.radians(FAKE_HOME_Q_DEG), np.eye(4), connection_inactivity_timeout_s=0.0)


# --- the socket's calls ---------------------------------------------------------------------------------


def test_a_call_that_timed_out_leaves_the_stream_in_step() -> None:
    with socket.create_server((LOCALHOST, 0)) as server:
        link = Link(timeout_s=5.0)
        link.connect(LOCALHOST, server.getsockname()[1])
        robot, _ = server.accept()
        with robot:
            requests = FrameReader(robot)
            with pytest.raises(TimeoutError, match=r"Base\.Stop: no answer"):
                link.call("Base.Stop", {}, 0.05)  # nobody answers in time
            assert requests.read(time.monotonic() + 5.0) == {"id": 1, "call": "Base.Stop", "args": {}}

            def frame(message: dict[str, object]) -> bytes:
                body = msgpack.packb(message)
                return len(body).to_bytes(4, "big") + body

            late = frame({"id": 1, "result": "stopped late"})
            robot.sendall(late[:3])  # half a frame, then nothing
            with pytest.raises(TimeoutError):
                link.call("BaseCyclic.RefreshFeedback", {}, 0.05)
            robot.sendall(late[3:] + frame({"id": 2, "result": "old"}) + frame({"id": 3, "result": "mine"}))
            assert link.open and link.call("Base.Stop", {}, 5.0) == "mine"  # the late answers dropped
            robot.sendall(frame({"id": 4, "error": "KortexServerError: refused"}))
            with pytest.raises(KortexServerError, match="refused"):
                link.call("Base.Stop", {}, 5.0)
            robot.shutdown(socket.SHUT_RDWR)
            with pytest.raises(ConnectionError):  # reset, or a broken pipe
                link.call("Base.Stop", {}, 5.0)
            assert not link.open  # a closed stream closes the link


# --- the fake Gen3 process -----------------------------------------------------------------------------


class FakeProcess:
    def __init__(self, process: subprocess.Popen[bytes], port: int) -> None:
        self.process, self.port = process, port

    def state(self) -> dict[str, object]:
        return fake_state(LOCALHOST, self.port)

    def holds_still(self) -> bool:
        state = self.state()
        return not any(state["tool_twist"]) and not any(state["q_dot"])


@pytest.fixture
def fake_process(tmp_path: Path) -> Iterator[FakeProcess]:
    out = tmp_path / "fake-gen3.out"
    with out.open("wb") as sink:
        process = subprocess.Popen(
            [sys.executable, "-m", "shared.sim.fake_kortex_server", "--port", "0"],
            cwd=ROOT,
            stdout=sink,
            stderr=subprocess.STDOUT,
        )
    try:

        def listening() -> bool:
            return "listening on" in out.read_text() or process.poll() is not None

        assert wait_until(listening, 60.0, 0.05) and process.poll() is None, out.read_text()
        port = int(out.read_text().split("listening on", 1)[1].split()[0].rsplit(":", 1)[1])
        yield FakeProcess(process, port)
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGCONT)  # a test may leave it stopped
            process.terminate()
        process.wait(timeout=30)


# A client that connects, commands a velocity and then only lives (its keep-alives hold the session).
CLIENT = """
import sys, threading
import numpy as np
from shared.controllers.base import TwistBounds
from shared.devices.kortex import KortexArm, KortexConfig
from shared.devices.kortex_socket import socket_kortex_api

k = KortexConfig(client="fake_process", address="127.0.0.1", port=int(sys.argv[1]),
                 connection_inactivity_timeout_s=1.0)
arm = KortexArm(k, TwistBounds(), lambda: socket_kortex_api(k.connect_timeout_s))
arm.connect()
arm.read(0.0)
arm.send_twist(0.0, np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.1]))
threading.Event().wait()
"""


def test_a_killed_client_is_stopped_by_the_robots_own_timeout(
    fake_process: FakeProcess, tmp_path: Path
) -> None:
    log = (tmp_path / "client.err").open("wb")
    client = subprocess.Popen(
        [sys.executable, "-c", CLIENT, str(fake_process.port)], cwd=ROOT, stdout=log, stderr=log
    )
    try:

        def moving() -> bool:
            state = fake_process.state()
            return (bool(state["session_open"]) and any(state["tool_twist"])) or client.poll() is not None

        assert wait_until(moving, 60.0, 0.05) and client.poll() is None, (tmp_path / "client.err").read_text()
        assert fake_process.state()["inactivity_stops"] == 0
        assert wait_until(lambda: fake_process.state()["calls"].get("SessionManager.KeepAlive", 0) >= 2, 30.0)
    finally:
        client.kill()  # SIGKILL: no Base.Stop, no CloseSession, just silence
        client.wait(timeout=30)
    assert wait_until(lambda: fake_process.state()["inactivity_stops"] == 1, 30.0, 0.05)
    state = fake_process.state()
    assert not state["session_open"] and state["last_inactivity"] == "connection inactivity timeout"
    assert wait_until(fake_process.holds_still, 10.0, 0.05), fake_process.state()
    assert state["calls"].get("Base.Stop") == 1  # the connect's: the client sent none after


def _graph(port: int) -> GraphConfig:
    data = load_graph(REAL_ROBOT).model_dump(mode="json")
    data["bridge"]["kortex"].update(client="fake_process", address=LOCALHOST, port=port, rpc_timeout_s=0.1)
    data["bridge"]["reconnect_s"] = 0.2
    data["controller"]["safety"]["resume"] = "auto"
    return GraphConfig.model_validate(data)


def _state(process: subprocess.Popen[bytes]) -> str:
    """The process's state letter (T: stopped), from /proc."""
    return Path(f"/proc/{process.pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def test_a_stopped_robot_process_never_holds_up_the_bridges_deadman(fake_process: FakeProcess) -> None:
    bridge = build_node("bridge", _graph(fake_process.port))
    assert isinstance(bridge, BridgeNode) and isinstance(bridge.arm, KortexArm)
    sender, seq = "controller-session", iter(range(1, 10**6))

    def now() -> int:
        return time.monotonic_ns()

    def command() -> list[Emit]:
        ns = now()
        header = Header(stamp_ns=ns, seq=next(seq), sender=sender, epoch=1)
        return bridge.on_input("twist", TwistCommand(header=header, twist=np.asarray(FORWARD)), ns)

    bridge.start(now())
    bridge.on_sessions("controller", {sender: 1}, now())
    bridge.on_graph_ready(now())
    assert bridge.connected and bridge.health_state() is ServiceState.READY

    def moving() -> bool:
        (applied,) = [e.message for e in command()]
        bridge.on_timer(now())
        return applied.reason is AppliedReason.COMMAND and any(fake_process.state()["tool_twist"])

    assert wait_until(moving, 30.0, 0.02)
    fake_process.process.send_signal(signal.SIGSTOP)
    assert wait_until(lambda: _state(fake_process.process) == "T", 10.0)
    # No command for longer than the deadman, the robot not answering: the stop path must return
    # while the robot is still stopped (a watchdog continues it, should the bridge block).
    time.sleep(3 * bridge.config.deadman_s)
    continued = threading.Event()

    def rescue() -> None:
        continued.set()
        fake_process.process.send_signal(signal.SIGCONT)

    deadman_stops = bridge.deadman_stops
    watchdog = threading.Timer(60.0, rescue)
    watchdog.start()
    try:
        emits = bridge.on_timer(now())
        still_stopped = _state(fake_process.process) == "T"
    finally:
        watchdog.cancel()
    assert not continued.is_set() and still_stopped  # returned before the robot did anything
    assert bridge.deadman_stops == deadman_stops + 1
    applied = [e.message for e in emits if e.stream == "applied_twist"]
    assert applied and all(a.reason is AppliedReason.STOPPED and not any(a.twist) for a in applied)
    details = bridge.health_details()
    assert bridge.health_state() is ServiceState.DEGRADED and details["connected"] is False
    assert "Base.Stop" in str(details["arm_fault"]) and "timed out" in str(details["arm_fault"])
    # Back: the robot's own timeout (or the late Base.Stop) has stopped it; the bridge reconnects
    # and holds still.
    fake_process.process.send_signal(signal.SIGCONT)
    assert wait_until(fake_process.holds_still, 30.0, 0.05), fake_process.state()

    def reconnected() -> bool:
        bridge.on_timer(now())
        return bridge.connected

    assert wait_until(reconnected, 30.0, 0.05), bridge.health_details()
    assert bridge.health_state() is ServiceState.READY and bridge.reconnects == 1
    assert fake_process.holds_still()
    bridge.close()
    assert wait_until(lambda: not fake_process.state()["session_open"], 10.0)


def test_the_fake_process_refuses_what_the_robot_refuses(
    fake_process: FakeProcess, monkeypatch: pytest.MonkeyPatch
) -> None:
    data = _graph(fake_process.port).model_dump(mode="json")
    data["bridge"]["kortex"]["password"] = "wrong"
    monkeypatch.delenv("KORTEX_PASSWORD", raising=False)
    bridge = build_node("bridge", GraphConfig.model_validate(data))
    assert isinstance(bridge, BridgeNode)
    bridge.start(time.monotonic_ns())
    details = bridge.health_details()
    assert not details["connected"] and "wrong user name or password" in str(details["arm_fault"])
    assert not fake_process.state()["session_open"]
