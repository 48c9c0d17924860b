"""The Kortex calls :class:`~shared.devices.kortex.KortexArm` makes, over a plain TCP socket: how
the bridge reaches the fake Gen3 process (``python -m shared.sim.fake_kortex_server``) as it
reaches a real Gen3 through Kortex's TCP transport (``bridge.kortex.client = "fake_process"``).

The messages are attribute bags shaped like Kortex's protobuf messages (Kortex's names and
units: m/s, deg/s, ms); the enum values are this module's own. :func:`socket_kortex_api` gives
them, with the clients, as a :class:`~shared.devices.kortex.KortexApi`, so that KortexArm runs on
it unchanged.

The wire: each frame is a 4-byte big-endian length and a msgpack map. A request is
``{"id", "call", "args"}``; its reply ``{"id", "result"}`` or ``{"id", "error"}`` (the robot's
refusal: :class:`KortexServerError`, the role of Kortex's KServerException). One call at a time
on a connection; a reply to a call that already timed out is recognised by its id and dropped.

What it keeps of Kortex's client:

- every call waits at most its ``RouterClientSendOptions.timeout_ms`` (waiting for the link, the
  send and the answer together) and then raises TimeoutError, whatever the other end does, and
  so does the connect (the transport's ``timeout_s``): a robot that stops answering (a SIGSTOPped
  fake) never holds the caller longer;
- the session manager sends a KeepAlive whenever nothing was sent for ``KEEP_ALIVE_INTERVAL_S``
  (Kortex's SessionManager does so every 150 ms), so a living client keeps its session and a
  dead one's lapses by the robot's connection inactivity timeout.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from types import SimpleNamespace
from typing import Any

import msgpack

from shared.devices.kortex import KortexApi

# Enum values (Kortex's names; the numbers mean nothing outside this project).
SINGLE_LEVEL_SERVOING = 2
LOW_LEVEL_SERVOING = 3
CARTESIAN_REFERENCE_FRAME_BASE = 3
CARTESIAN_REFERENCE_FRAME_TOOL = 2

KEEP_ALIVE_INTERVAL_S = 0.15  # Kortex's SessionManager's keep-alive interval
KEEP_ALIVE_POLL_S = 0.01
MAX_FRAME_BYTES = 1 << 20  # a frame's length beyond this is a corrupt stream, not a message
_LENGTH = struct.Struct(">I")


class KortexServerError(Exception):
    """A call the robot refused (the role of Kortex's KServerException)."""


# --- messages ---------------------------------------------------------------------------------------


@dataclass
class Twist:
    linear_x: float = 0.0  # [m/s]
    linear_y: float = 0.0
    linear_z: float = 0.0
    angular_x: float = 0.0  # [deg/s]
    angular_y: float = 0.0
    angular_z: float = 0.0


@dataclass
class TwistCommand:
    reference_frame: int = 0
    duration: int = 0
    twist: Twist = field(default_factory=Twist)


@dataclass
class ServoingModeInformation:
    servoing_mode: int = 0


@dataclass
class CreateSessionInfo:
    username: str = ""
    password: str = ""
    session_inactivity_timeout: int = 0  # [ms]
    connection_inactivity_timeout: int = 0  # [ms]


@dataclass
class ActuatorFeedback:
    position: float = 0.0  # [deg], 0 to 360
    velocity: float = 0.0  # [deg/s]


@dataclass
class Feedback:
    frame_id: int = 0
    actuators: list[ActuatorFeedback] = field(default_factory=list)


@dataclass
class RouterClientSendOptions:
    andForget: bool = False  # noqa: N815 (Kortex's name)
    delay_ms: int = 0
    timeout_ms: int = 10000  # Kortex's default


BASE_PB2 = SimpleNamespace(
    TwistCommand=TwistCommand,
    ServoingModeInformation=ServoingModeInformation,
    SINGLE_LEVEL_SERVOING=SINGLE_LEVEL_SERVOING,
    LOW_LEVEL_SERVOING=LOW_LEVEL_SERVOING,
    CARTESIAN_REFERENCE_FRAME_TOOL=CARTESIAN_REFERENCE_FRAME_TOOL,
    CARTESIAN_REFERENCE_FRAME_BASE=CARTESIAN_REFERENCE_FRAME_BASE,
)
SESSION_PB2 = SimpleNamespace(CreateSessionInfo=CreateSessionInfo)


def twist_command_from_wire(args: dict[str, Any]) -> TwistCommand:
    return TwistCommand(
        reference_frame=int(args["reference_frame"]),
        duration=int(args["duration"]),
        twist=Twist(**{k: float(v) for k, v in args["twist"].items()}),
    )


def feedback_to_wire(feedback: Feedback) -> dict[str, Any]:
    return {
        "frame_id": feedback.frame_id,
        "actuators": [[a.position, a.velocity] for a in feedback.actuators],
    }


def feedback_from_wire(data: dict[str, Any]) -> Feedback:
    return Feedback(
        frame_id=int(data["frame_id"]),
        actuators=[ActuatorFeedback(float(p), float(v)) for p, v in data["actuators"]],
    )


# --- frames ------------------------------------------------------------------------------------------


def _remaining(deadline: float | None) -> float | None:
    if deadline is None:
        return None
    left = deadline - time.monotonic()
    if left <= 0.0:
        raise TimeoutError("no answer within the call's timeout")
    return left


def send_frame(sock: socket.socket, message: dict[str, Any], deadline: float | None = None) -> None:
    """Send one frame by ``deadline`` (monotonic [s]; None: block): TimeoutError if none of it
    went, ConnectionResetError if the deadline cut it short (the stream is broken then)."""
    body = msgpack.packb(message, use_bin_type=True)
    frame = memoryview(_LENGTH.pack(len(body)) + body)
    view = frame
    while view:
        try:
            sock.settimeout(_remaining(deadline))
            sent = sock.send(view)
        except TimeoutError:
            if len(view) < len(frame):
                raise ConnectionResetError(
                    "a frame cut short by its deadline: the stream is broken"
                ) from None
            raise
        view = view[sent:]


class FrameReader:
    """Frames out of a stream, across calls: a frame half read when a deadline passes is finished
    by the next read, so a timeout never leaves the stream out of step."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self._buffer = bytearray()

    def read(self, deadline: float | None = None) -> dict[str, Any]:
        """The next frame by ``deadline`` (TimeoutError); ConnectionResetError at the stream's end."""
        while True:
            if len(self._buffer) >= _LENGTH.size:
                (length,) = _LENGTH.unpack_from(self._buffer)
                if length > MAX_FRAME_BYTES:
                    raise ConnectionResetError(f"a frame of {length} bytes: the stream is corrupt")
                end = _LENGTH.size + length
                if len(self._buffer) >= end:
                    body = bytes(self._buffer[_LENGTH.size : end])
                    del self._buffer[:end]
                    try:
                        message = msgpack.unpackb(body, raw=False)
                    except Exception as error:  # msgpack's own errors, whatever the bytes
                        raise ConnectionResetError(
                            f"an undecodable frame ({error}): the stream is corrupt"
                        ) from None
                    if not isinstance(message, dict):
                        raise ConnectionResetError("a frame that is not a map: the stream is corrupt")
                    return message
            self.sock.settimeout(_remaining(deadline))
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionResetError("the other end closed the connection")
            self._buffer += chunk


# --- the client ---------------------------------------------------------------------------------------


class Link:
    """One connection to the robot, one call at a time (the bridge's and the keep-alive thread's)."""

    def __init__(self, timeout_s: float) -> None:
        self.timeout_s = timeout_s  # the connect's
        self._lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._reader: FrameReader | None = None
        self._id = 0
        self.last_sent = time.monotonic()  # when a request last went out [s, monotonic]

    @property
    def open(self) -> bool:
        return self._sock is not None

    def connect(self, address: str, port: int) -> None:
        sock = socket.create_connection((address, port), timeout=self.timeout_s)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            self._sock, self._reader = sock, FrameReader(sock)
            self.last_sent = time.monotonic()

    def close(self) -> None:
        # No lock: a call blocked on a stalled robot must not hold up the close (its socket
        # operations then fail at once).
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)  # wakes a thread blocked on it
            except OSError:
                pass
            sock.close()

    def call(self, name: str, args: dict[str, Any], timeout_s: float) -> Any:
        """The robot's answer to ``name`` within ``timeout_s`` (TimeoutError otherwise)."""
        deadline = time.monotonic() + timeout_s
        if not self._lock.acquire(timeout=max(0.0, timeout_s)):
            raise TimeoutError(f"{name}: the link stayed busy for {timeout_s * 1000:.0f} ms")
        try:
            sock, reader = self._sock, self._reader
            if sock is None or reader is None:
                raise ConnectionResetError(f"{name}: not connected")
            self._id += 1
            request_id = self._id
            send_frame(sock, {"id": request_id, "call": name, "args": args}, deadline)
            self.last_sent = time.monotonic()
            while True:
                try:
                    reply = reader.read(deadline)
                except TimeoutError as error:
                    raise TimeoutError(f"{name}: no answer within {timeout_s * 1000:.0f} ms") from error
                if reply.get("id") == request_id:
                    break  # older ones answer calls that timed out
        except TimeoutError:
            raise  # the connection stays: a late answer is dropped by its id
        except OSError:
            self.close()  # reset, refused or corrupt: the connection is gone
            raise
        finally:
            self._lock.release()
        if "error" in reply:
            raise KortexServerError(str(reply["error"]))
        return reply.get("result")


def _timeout_s(options: RouterClientSendOptions | None) -> float:
    return (options or RouterClientSendOptions()).timeout_ms / 1000.0


def socket_kortex_api(timeout_s: float) -> KortexApi:
    """The Kortex API over this module's socket (see the module docstring); ``timeout_s`` [s]
    bounds the connect (each call has its options' timeout)."""

    class TCPTransport:
        def __init__(self) -> None:
            self.link = Link(timeout_s)

        def connect(self, ip: str, port: int) -> None:
            self.link.connect(ip, port)

        def disconnect(self) -> None:
            self.link.close()

    class RouterClient:
        def __init__(self, transport: TCPTransport, error_callback: Callable[[Any], None]) -> None:
            self.transport, self.error_callback = transport, error_callback
            self.link = transport.link

    class SessionManager:
        def __init__(self, router: RouterClient) -> None:
            self.router = router
            self._stop = threading.Event()
            self._thread: threading.Thread | None = None

        def CreateSession(  # noqa: N802
            self, info: CreateSessionInfo, deviceId: int = 0, options: Any = None
        ) -> None:
            self.router.link.call("SessionManager.CreateSession", asdict(info), _timeout_s(options))
            self._thread = threading.Thread(target=self._keep_alive, name="kortex-keep-alive", daemon=True)
            self._thread.start()

        def CloseSession(self, options: Any = None) -> None:  # noqa: N802
            self._stop.set()
            self.router.link.call("SessionManager.CloseSession", {}, _timeout_s(options))

        def KeepAlive(self, deviceId: int = 0, options: Any = None) -> None:  # noqa: N802
            self.router.link.call("SessionManager.KeepAlive", {}, _timeout_s(options))

        def _keep_alive(self) -> None:
            link = self.router.link
            timeout_s = 0.8 * KEEP_ALIVE_INTERVAL_S  # as Kortex's: within the interval
            while not self._stop.wait(KEEP_ALIVE_POLL_S) and link.open:
                if time.monotonic() - link.last_sent < KEEP_ALIVE_INTERVAL_S:
                    continue
                try:
                    link.call("SessionManager.KeepAlive", {}, timeout_s)
                except TimeoutError:
                    pass  # the robot is slow or stalled: the caller's own calls find out
                except (OSError, KortexServerError) as error:
                    self.router.error_callback(f"keep-alive: {type(error).__name__}: {error}")
                    return

    class BaseClient:
        def __init__(self, router: RouterClient) -> None:
            self.router = router

        def SetServoingMode(  # noqa: N802
            self, info: ServoingModeInformation, deviceId: int = 0, options: Any = None
        ) -> None:
            self.router.link.call("Base.SetServoingMode", asdict(info), _timeout_s(options))

        def SendTwistCommand(self, command: TwistCommand, deviceId: int = 0, options: Any = None) -> None:  # noqa: N802
            self.router.link.call("Base.SendTwistCommand", asdict(command), _timeout_s(options))

        def Stop(self, deviceId: int = 0, options: Any = None) -> None:  # noqa: N802
            self.router.link.call("Base.Stop", {}, _timeout_s(options))

    class BaseCyclicClient:
        def __init__(self, router: RouterClient) -> None:
            self.router = router

        def RefreshFeedback(self, deviceId: int = 0, options: Any = None) -> Feedback:  # noqa: N802
            return feedback_from_wire(
                self.router.link.call("BaseCyclic.RefreshFeedback", {}, _timeout_s(options))
            )

    return KortexApi(
        TCPTransport=TCPTransport,
        RouterClient=RouterClient,
        RouterClientSendOptions=RouterClientSendOptions,
        SessionManager=SessionManager,
        BaseClient=BaseClient,
        BaseCyclicClient=BaseCyclicClient,
        Base_pb2=BASE_PB2,
        Session_pb2=SESSION_PB2,
    )
