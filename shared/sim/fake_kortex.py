"""A fake Kortex API in front of a simulated Gen3: for tests, and for runs without a robot.

:class:`FakeGen3` is the robot: a :class:`~shared.sim.arm_sim.SimulatedArm` whose kinematics end
at the Gen3's *tool frame* T (``flange_to_sensor`` = the tool configuration T_FT), so that a
Kortex twist command in CARTESIAN_REFERENCE_FRAME_TOOL (m/s, deg/s) is exactly the twist the
simulated arm holds. ``FakeGen3.api()`` gives the subset of ``kortex_api`` that
:class:`~shared.devices.kortex.KortexArm` uses, under the same names and call signatures
(TCPTransport, RouterClient, RouterClientSendOptions, SessionManager, BaseClient,
BaseCyclicClient, Base_pb2, Session_pb2), so the robot-side code runs on it unchanged; the
messages are those of ``shared.devices.kortex_socket``, whose socket reaches the same robot run
as a process of its own (``shared.sim.fake_kortex_server``).

What it does like the robot: it reports actuator positions in degrees in [0, 360) and velocities
in deg/s; a session needs the right credentials; twists need SINGLE_LEVEL_SERVOING. Its own
backstop, the session's two inactivity timeouts (the ones CreateSession asks for, the robot's
defaults where it asks 0 ms): a client that sent nothing at all (no call, no KeepAlive) for the
connection inactivity timeout, or nothing but KeepAlives for the session inactivity timeout, has
its session closed and the arm stopped (``inactivity_stops``, ``last_inactivity``). What it adds
for tests: every call is recorded
(:class:`FakeCall`, with its outcome); a call can be made to fail (``fail``), the feedback to
freeze or every call to hang past its timeout (``stall``), and the network to drop
(``drop_connection``) and come back (``restore_connection``).

Time is ``clock()`` [s] (the wall clock by default; a test on simulated time passes its own);
the arm is integrated up to it at every call. A hanging call waits its timeout with ``sleep``
(None: it returns at once) and then raises TimeoutError, as the real API's future does.
"""

from __future__ import annotations

import copy
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared.devices.kortex import KORTEX_TCP_PORT, KortexApi
from shared.devices.kortex_socket import (
    BASE_PB2,
    CARTESIAN_REFERENCE_FRAME_TOOL,
    SESSION_PB2,
    SINGLE_LEVEL_SERVOING,
    ActuatorFeedback,
    CreateSessionInfo,
    Feedback,
    KortexServerError,
    RouterClientSendOptions,
    ServoingModeInformation,
    TwistCommand,
)
from shared.kinematics import Gen3Kinematics, Gen3Parameters
from shared.sim.arm_sim import ArmSimConfig, SimulatedArm

FRAME_ID_MODULO = 65536  # Kortex frame ids are 16-bit counters
# The robot's own inactivity timeouts for a session that asks for none (0 ms): the values of
# Kinova's examples.
DEFAULT_SESSION_INACTIVITY_TIMEOUT_S = 60.0
DEFAULT_CONNECTION_INACTIVITY_TIMEOUT_S = 2.0
# Where the fake Gen3 starts without a scenario (a real-robot graph run without the robot, the
# fake process): a bent posture with the sensor pointing down, inside the default workspace box.
FAKE_HOME_Q_DEG = (0.0, 20.0, 180.0, -100.0, 0.0, -60.0, 90.0)


@dataclass
class FakeCall:
    """One API call: when [s, the fake's clock], which, with what, and how it ended."""

    t: float
    name: str
    args: tuple[Any, ...] = ()
    outcome: str = "ok"

    @property
    def ok(self) -> bool:
        return self.outcome == "ok"


# --- the robot ---------------------------------------------------------------------------------------


class FakeGen3:
    """A simulated Gen3 answering Kortex calls (see the module docstring)."""

    def __init__(
        self,
        arm: SimulatedArm,
        *,
        username: str = "admin",
        password: str = "admin",
        port: int = KORTEX_TCP_PORT,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] | None = None,
        session_inactivity_timeout_s: float = DEFAULT_SESSION_INACTIVITY_TIMEOUT_S,
        connection_inactivity_timeout_s: float = DEFAULT_CONNECTION_INACTIVITY_TIMEOUT_S,
    ) -> None:
        if not (session_inactivity_timeout_s > 0.0 and connection_inactivity_timeout_s > 0.0):
            raise ValueError("the robot's default inactivity timeouts must be > 0 s")
        self.default_timeouts_s = (session_inactivity_timeout_s, connection_inactivity_timeout_s)
        self.arm = arm
        self.username, self.password, self.port = username, password, port
        self.clock = clock
        self.sleep = sleep
        self.calls: list[FakeCall] = []
        self.call_counts: Counter[str] = Counter()  # every call by name (``calls`` may be trimmed)
        self.reachable = True
        self.feedback_frozen = False
        self.hanging = False
        self.session_open = False
        self.servoing_mode: int | None = None
        self.connection_timeout_s: float | None = None  # the open session's
        self.session_timeout_s: float | None = None
        self.session_timeouts_ms: tuple[int, int] | None = None  # (session, connection), as sent
        self.inactivity_stops = 0
        self.last_inactivity: str | None = None  # which timeout ended the last session it ended
        self._failures: dict[str, list[str]] = {}
        self._t0: float | None = None  # clock time of the arm's t = 0
        self._heard_t: float | None = None  # when the robot last heard from its client
        self._called_t: float | None = None  # ... and last had a call other than KeepAlive
        self._frame_id = 0
        self._last_feedback: Feedback | None = None

    @classmethod
    def at(
        cls,
        q0: np.ndarray,
        tool_in_flange: np.ndarray,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] | None = None,
        username: str = "admin",
        password: str = "admin",
        port: int = KORTEX_TCP_PORT,
        session_inactivity_timeout_s: float = DEFAULT_SESSION_INACTIVITY_TIMEOUT_S,
        connection_inactivity_timeout_s: float = DEFAULT_CONNECTION_INACTIVITY_TIMEOUT_S,
    ) -> FakeGen3:
        """A fake Gen3 at joint positions q0 [rad] whose tool frame is T_FT = ``tool_in_flange``."""
        T_FT = tuple(map(tuple, np.asarray(tool_in_flange, dtype=float).tolist()))
        kinematics = Gen3Kinematics(Gen3Parameters(flange_to_sensor=T_FT))
        return cls(
            SimulatedArm(kinematics, q0, ArmSimConfig(rate_hz=500.0)),
            clock=clock,
            sleep=sleep,
            username=username,
            password=password,
            port=port,
            session_inactivity_timeout_s=session_inactivity_timeout_s,
            connection_inactivity_timeout_s=connection_inactivity_timeout_s,
        )

    # --- what a test does to it ---------------------------------------------------------------

    def fail(self, name: str, times: int = 1, text: str = "injected failure") -> None:
        """The next ``times`` calls of ``name`` (e.g. "Base.SendTwistCommand") raise KortexServerError."""
        self._failures.setdefault(name, []).extend([text] * times)

    def stall(self, *, feedback: bool = True, hang: bool = False) -> None:
        """Freeze the feedback (the same answer again, the arm moving on) and/or make every call
        hang past its timeout."""
        self.feedback_frozen, self.hanging = feedback, hang

    def unstall(self) -> None:
        self.feedback_frozen = self.hanging = False

    # These only flip flags, so that a test's thread may call them while the bridge's runs.

    def drop_connection(self) -> None:
        """The network goes: no call reaches the robot (its inactivity timeout will stop it)."""
        self.reachable = False

    def restore_connection(self) -> None:
        self.reachable = True

    def count(self, name: str, *, ok: bool | None = None) -> int:
        """How many calls of ``name`` (only those that succeeded, or failed, with ``ok``)."""
        return sum(c.name == name and (ok is None or c.ok is ok) for c in self.calls)

    def tool_twist(self) -> np.ndarray:
        """The tool twist the arm holds now, in T [m/s, rad/s]."""
        self._advance()
        return self.arm.commanded_twist

    def state(self) -> dict[str, Any]:
        """What the robot holds now (no Kortex call: nobody's activity, no record)."""
        self._advance()
        return {
            "session_open": self.session_open,
            "servoing_mode": self.servoing_mode,
            "tool_twist": self.arm.commanded_twist.tolist(),  # in T [m/s, rad/s]
            "q": self.arm.q.tolist(),  # [rad]
            "q_dot": self.arm.q_dot.tolist(),  # [rad/s]
            "calls": dict(self.call_counts),
            "inactivity_stops": self.inactivity_stops,
            "last_inactivity": self.last_inactivity,
        }

    # --- time and the robot's own rules ------------------------------------------------------------

    def _advance(self) -> None:
        """Integrate the arm up to now, ending the session at the first inactivity deadline passed."""
        now = self.clock()
        if self._t0 is None:
            self._t0 = now - self.arm.t
        if self.session_open:
            deadlines = []
            if self._heard_t is not None and self.connection_timeout_s is not None:
                deadlines.append((self._heard_t + self.connection_timeout_s, "connection inactivity timeout"))
            if self._called_t is not None and self.session_timeout_s is not None:
                deadlines.append((self._called_t + self.session_timeout_s, "session inactivity timeout"))
            deadline, why = min(deadlines, default=(math.inf, ""))
            if now > deadline:  # the robot drops a silent client: session closed, arm stopped
                if deadline - self._t0 > self.arm.t:
                    self.arm.step(deadline - self._t0)
                self.arm.stop()
                self.session_open = False
                self.servoing_mode = None
                self.inactivity_stops += 1
                self.last_inactivity = why
        if now - self._t0 > self.arm.t:
            self.arm.step(now - self._t0)

    def _enter(self, name: str, args: tuple[Any, ...], options: Any, *, session: bool = True) -> FakeCall:
        """Record the call and raise what the robot (or the network) would; the caller fills in
        the rest."""
        self._advance()
        call = FakeCall(self.clock(), name, args)
        self.calls.append(call)
        self.call_counts[name] += 1
        try:
            if not self.reachable:
                raise ConnectionResetError("the connection to the robot is lost")
            if self.hanging:
                timeout_ms = getattr(options, "timeout_ms", RouterClientSendOptions().timeout_ms)
                if self.sleep is not None:
                    self.sleep(timeout_ms / 1000.0)
                raise TimeoutError(f"{name}: no answer within {timeout_ms} ms")
            self._heard_t = call.t
            if name != "SessionManager.KeepAlive":
                self._called_t = call.t
            queued = self._failures.get(name)
            if queued:
                raise KortexServerError(f"{name}: {queued.pop(0)}")
            if session and not self.session_open:
                raise KortexServerError(f"{name}: no session (create one first)")
        except Exception as error:
            call.outcome = f"{type(error).__name__}: {error}"
            raise
        return call

    # --- the calls ------------------------------------------------------------------------------

    def _connect(self, address: str, port: int) -> None:
        self._enter("TCPTransport.connect", (address, port), None, session=False)
        if port != self.port:
            self.calls[-1].outcome = "refused"
            raise ConnectionRefusedError(f"nothing listens on port {port} (the robot's is {self.port})")

    def _create_session(self, info: CreateSessionInfo) -> None:
        call = self._enter("SessionManager.CreateSession", (info.username,), None, session=False)
        if (info.username, info.password) != (self.username, self.password):
            call.outcome = "refused: bad credentials"
            raise KortexServerError("SessionManager.CreateSession: wrong user name or password")
        if info.connection_inactivity_timeout < 0 or info.session_inactivity_timeout < 0:
            call.outcome = "refused: timeouts"
            raise KortexServerError("SessionManager.CreateSession: the inactivity timeouts must be >= 0 ms")
        self.session_open = True
        self.servoing_mode = None
        session_default_s, connection_default_s = self.default_timeouts_s
        self.session_timeout_s = info.session_inactivity_timeout / 1000.0 or session_default_s
        self.connection_timeout_s = info.connection_inactivity_timeout / 1000.0 or connection_default_s
        self.session_timeouts_ms = (info.session_inactivity_timeout, info.connection_inactivity_timeout)

    def _close_session(self, options: Any) -> None:
        self._enter("SessionManager.CloseSession", (), options, session=False)
        self.session_open = False
        self.arm.stop()  # a closed session holds no twist

    def _keep_alive(self, options: Any) -> None:
        self._enter("SessionManager.KeepAlive", (), options)

    def _set_servoing_mode(self, info: ServoingModeInformation, options: Any) -> None:
        self._enter("Base.SetServoingMode", (info.servoing_mode,), options)
        self.servoing_mode = info.servoing_mode

    def _send_twist(self, command: TwistCommand, options: Any) -> None:
        tw = command.twist
        linear = (tw.linear_x, tw.linear_y, tw.linear_z)
        angular_deg_s = (tw.angular_x, tw.angular_y, tw.angular_z)
        call = self._enter("Base.SendTwistCommand", (command.reference_frame, linear, angular_deg_s), options)
        if self.servoing_mode != SINGLE_LEVEL_SERVOING:
            call.outcome = "refused: servoing mode"
            raise KortexServerError("Base.SendTwistCommand: twist commands need SINGLE_LEVEL_SERVOING")
        if command.reference_frame != CARTESIAN_REFERENCE_FRAME_TOOL:
            call.outcome = "refused: reference frame"
            raise KortexServerError("Base.SendTwistCommand: the fake Gen3 takes tool-frame twists only")
        self.arm.command_twist(np.r_[np.asarray(linear, float), np.radians(np.asarray(angular_deg_s, float))])

    def _stop(self, options: Any) -> None:
        self._enter("Base.Stop", (), options)
        self.arm.stop()

    def _refresh_feedback(self, options: Any) -> Feedback:
        self._enter("BaseCyclic.RefreshFeedback", (), options)
        if self.feedback_frozen and self._last_feedback is not None:
            return copy.deepcopy(self._last_feedback)
        self._frame_id = (self._frame_id + 1) % FRAME_ID_MODULO
        position_deg = np.mod(np.degrees(self.arm.q), 360.0)
        velocity_deg_s = np.degrees(self.arm.q_dot)
        feedback = Feedback(
            frame_id=self._frame_id,
            actuators=[
                ActuatorFeedback(float(p), float(v))
                for p, v in zip(position_deg, velocity_deg_s, strict=True)
            ],
        )
        self._last_feedback = copy.deepcopy(feedback)
        return feedback

    # --- the API ------------------------------------------------------------------------------------

    def api(self) -> KortexApi:
        """The fake ``kortex_api`` (a new set of clients each time, one robot behind them)."""
        robot = self

        class TCPTransport:
            def connect(self, ip: str, port: int) -> None:
                robot._connect(ip, port)

            def disconnect(self) -> None:
                robot.calls.append(FakeCall(robot.clock(), "TCPTransport.disconnect"))

        class RouterClient:
            def __init__(self, transport: TCPTransport, error_callback: Callable[[Any], None]) -> None:
                self.transport, self.error_callback = transport, error_callback

        class SessionManager:
            def __init__(self, router: RouterClient) -> None:
                self.router = router

            def CreateSession(self, info: CreateSessionInfo, deviceId: int = 0, options: Any = None) -> None:  # noqa: N802
                robot._create_session(info)

            def CloseSession(self, options: Any = None) -> None:  # noqa: N802
                robot._close_session(options)

            def KeepAlive(self, deviceId: int = 0, options: Any = None) -> None:  # noqa: N802
                robot._keep_alive(options)

        class BaseClient:
            def __init__(self, router: RouterClient) -> None:
                self.router = router

            def SetServoingMode(  # noqa: N802
                self,
                info: ServoingModeInformation,
                deviceId: int = 0,
                options: Any = None,
            ) -> None:
                robot._set_servoing_mode(info, options)

            def SendTwistCommand(self, command: TwistCommand, deviceId: int = 0, options: Any = None) -> None:  # noqa: N802
                robot._send_twist(command, options)

            def Stop(self, deviceId: int = 0, options: Any = None) -> None:  # noqa: N802
                robot._stop(options)

        class BaseCyclicClient:
            def __init__(self, router: RouterClient) -> None:
                self.router = router

            def RefreshFeedback(self, deviceId: int = 0, options: Any = None) -> Feedback:  # noqa: N802
                return robot._refresh_feedback(options)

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
