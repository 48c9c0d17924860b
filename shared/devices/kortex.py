"""The real Kinova Gen3 through Kinova's Kortex API (``kortex_api``, an optional dependency).

:class:`KortexArm` is the :class:`~shared.devices.arm.Arm` the bridge drives on a real robot:

- **Connection** (``connect``): a TCP transport to ``address:port`` (10000, Kortex's TCP port), a
  RouterClient, a session (SessionManager.CreateSession with the session and connection
  inactivity timeouts, which the API takes in ms), a BaseClient and a BaseCyclicClient; then
  SINGLE_LEVEL_SERVOING (high-level twist commands) and a Base.Stop(), so a fresh connection
  never moves by itself. Every call carries RouterClientSendOptions with ``rpc_timeout_s``
  (CreateSession ``connect_timeout_s``): a robot that stops answering is a timeout, not a hung
  bridge, and the bridge's stop path waits at most that long on it.
- **Twists** (``send_twist``): the controller's twist of the sensor camera frame C, in C
  [m/s, rad/s], clamped to the twist bounds, checked against the workspace box and the joint
  limits over a short look-ahead, turned into the twist of the Gen3's tool frame T in T
  (:func:`sensor_twist_to_tool`), scaled down to the tool speed limits, and sent as a
  Base.SendTwistCommand in CARTESIAN_REFERENCE_FRAME_TOOL with ``duration`` 0 (held until the
  next command). Kortex wants m/s and deg/s: the conversion happens here and nowhere else.
- **Joint states** (``read``): BaseCyclic.RefreshFeedback, the actuators' position [deg, 0 to
  360] and velocity [deg/s] as rad (wrapped to (-pi, pi]) and rad/s. The bridge calls it on its
  timer (``rate_hz`` >= 100 Hz with this arm).
- **Stops**: Base.Stop() on ``stop`` (the bridge's deadman, a safety STOPPED, a refused twist),
  on ``disconnect`` and after ANY failing API call; a failing call then raises
  :class:`~shared.devices.arm.ArmConnectionError` (the bridge reports it and reconnects later).
  A stall is a call that times out, or joint positions that stay bit-identical for ``stall_s``
  while a non-zero twist is held (an arm that moves always changes its encoder readings). The
  session's connection inactivity timeout is the robot's own backstop: a Gen3 whose client went
  silent stops by itself.

The API comes through a factory (``api_factory``: :func:`load_kortex_api` on a robot, the fake
of ``shared.sim.fake_kortex`` in tests and in runs without one, or
:func:`~shared.devices.kortex_socket.socket_kortex_api` to reach that fake run as a process of its
own), so the same code runs on all three.

Frames (``docs/design.md``, "Frames and units"): B the base, F the flange (frame 7 of the DH
chain), T the Gen3's tool frame (the robot's tool configuration: ``tool_in_flange`` = T_FT, the
identity when it is left at zero), C the sensor camera (``sensor_in_tool`` = T_TC, the pose of C
in T: p_T = R_TC p_C + p_TC).
"""

from __future__ import annotations

import math
import os
import re
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from shared.controllers.base import TwistBounds
from shared.devices.arm import Arm, ArmConnectionError, ArmLimitError
from shared.kinematics import (
    DEFAULT_FLANGE_TO_SENSOR,
    N_JOINTS,
    Gen3Kinematics,
    Gen3Parameters,
    check_transform,
    damped_least_squares,
    wrap_joint_angles,
)
from shared.pipeline.config import Strict

KORTEX_TCP_PORT = 10000
KORTEX_PACKAGE = "kortex_api"
KORTEX_INSTALL_HINT = (
    "install Kinova's wheel from the Kortex releases (github.com/Kinovarobotics/kortex), e.g. "
    "`pip install kortex_api-2.6.0.post3-py3-none-any.whl`"
)
_HOSTNAME = re.compile(r"[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?")
_IDENTITY4 = ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))
Matrix4 = tuple[
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
]
Vector3 = tuple[float, float, float]
Vector7 = tuple[float, float, float, float, float, float, float]
# A held twist must turn some joint by more than this before frozen readings count as a stall
# (the Gen3's readings resolve far finer; a near-zero twist may legitimately show no change).
STALL_MIN_ANGLE_RAD = math.radians(0.05)


class KortexUnavailableError(ValueError):
    """``kortex_api`` is not installed: a configuration that cannot run here (exit 2, one line)."""


@dataclass(frozen=True)
class KortexApi:
    """The parts of ``kortex_api`` that :class:`KortexArm` uses, under their Kortex names."""

    TCPTransport: Callable[[], Any]
    RouterClient: Callable[[Any, Callable[[Any], None]], Any]
    RouterClientSendOptions: Callable[[], Any]
    SessionManager: Callable[[Any], Any]
    BaseClient: Callable[[Any], Any]
    BaseCyclicClient: Callable[[Any], Any]
    Base_pb2: Any
    Session_pb2: Any


def load_kortex_api() -> KortexApi:
    """Kinova's ``kortex_api`` (imported only now); :class:`KortexUnavailableError` naming the
    package and how to install it when it is missing."""
    try:
        from kortex_api.autogen.client_stubs.BaseClientRpc import BaseClient
        from kortex_api.autogen.client_stubs.BaseCyclicClientRpc import BaseCyclicClient
        from kortex_api.autogen.messages import Base_pb2, Session_pb2
        from kortex_api.RouterClient import RouterClient, RouterClientSendOptions
        from kortex_api.SessionManager import SessionManager
        from kortex_api.TCPTransport import TCPTransport
    except ImportError as error:
        missing = error.name or KORTEX_PACKAGE
        raise KortexUnavailableError(
            f"bridge.arm = 'kortex' needs Kinova's {KORTEX_PACKAGE!r} package, which cannot be imported "
            f"here (missing: {missing}); {KORTEX_INSTALL_HINT} (or set bridge.kortex.client = 'fake' "
            "to run on the simulated Gen3)"
        ) from None
    except Exception as error:
        # Installed but broken: its wheel pins protobuf 3.5.1, whose import fails on Python 3.10
        # and later with an AttributeError (collections.MutableMapping), not an ImportError.
        raise KortexUnavailableError(
            f"bridge.arm = 'kortex': Kinova's {KORTEX_PACKAGE!r} package is installed but fails to "
            f"import ({type(error).__name__}: {error}; its wheel pins protobuf 3.5.1, which Python 3.10 "
            f"and later cannot import); {KORTEX_INSTALL_HINT} (or set bridge.kortex.client = 'fake' "
            "to run on the simulated Gen3)"
        ) from None
    return KortexApi(
        TCPTransport=TCPTransport,
        RouterClient=RouterClient,
        RouterClientSendOptions=RouterClientSendOptions,
        SessionManager=SessionManager,
        BaseClient=BaseClient,
        BaseCyclicClient=BaseCyclicClient,
        Base_pb2=Base_pb2,
        Session_pb2=Session_pb2,
    )


# --- frames and units ---------------------------------------------------------------------------------


def sensor_twist_to_tool(twist_C: np.ndarray, T_TC: np.ndarray) -> np.ndarray:
    """The twist of the tool frame T, in T [m/s, rad/s], of a rigid body whose sensor frame C has
    the twist ``twist_C`` = (v_C, omega_C) in C (v_C: the velocity of C's origin).

    omega_T = R_TC omega_C (one body, one angular velocity, rotated into T), and the velocity of
    T's origin is that of C's origin plus omega x (T's origin - C's origin): in T,
    v_T = R_TC v_C + omega_T x (-p_TC) = R_TC v_C + p_TC x omega_T (the lever arm).
    """
    R, p = T_TC[:3, :3], T_TC[:3, 3]
    omega_T = R @ twist_C[3:]
    out = np.empty(6)
    out[:3] = R @ twist_C[:3] + np.cross(p, omega_T)
    out[3:] = omega_T
    return out


def tool_twist_to_sensor(twist_T: np.ndarray, T_TC: np.ndarray) -> np.ndarray:
    """The inverse of :func:`sensor_twist_to_tool`: the sensor twist in C of a tool twist in T."""
    R, p = T_TC[:3, :3], T_TC[:3, 3]
    out = np.empty(6)
    out[3:] = R.T @ twist_T[3:]
    out[:3] = R.T @ (twist_T[:3] - np.cross(p, twist_T[3:]))
    return out


def tool_twist_to_kortex(twist_T: np.ndarray) -> tuple[Vector3, Vector3]:
    """(linear [m/s], angular [deg/s]): what Base_pb2.Twist's fields take."""
    lin = twist_T[:3]
    ang_deg_s = np.degrees(twist_T[3:])
    return (float(lin[0]), float(lin[1]), float(lin[2])), (
        float(ang_deg_s[0]),
        float(ang_deg_s[1]),
        float(ang_deg_s[2]),
    )


def actuator_feedback_to_si(
    position_deg: np.ndarray, velocity_deg_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Actuator positions [deg, Kortex reports 0 to 360] and velocities [deg/s] as joint
    positions [rad, wrapped to (-pi, pi]] and velocities [rad/s]."""
    return wrap_joint_angles(np.radians(position_deg)), np.radians(velocity_deg_s)


# --- configuration ---------------------------------------------------------------------------------------

_GEN3 = Gen3Parameters()


def _deg(values: np.ndarray) -> Vector7:
    return tuple(float(math.degrees(v)) for v in values)  # type: ignore[return-value]


class KortexConfig(Strict):
    """``[bridge.kortex]``: how the bridge reaches the Gen3 and the limits it keeps it in."""

    # "kortex_api": Kinova's package (a robot); "fake": shared.sim.fake_kortex's simulated Gen3 in
    # this process; "fake_process": that Gen3 run as a process of its own
    # (shared.sim.fake_kortex_server) at address:port, over shared.devices.kortex_socket.
    client: Literal["kortex_api", "fake", "fake_process"] = "kortex_api"
    address: str = "192.168.1.10"  # the Gen3's factory address
    port: int = Field(KORTEX_TCP_PORT, ge=1, le=65535)
    username: str = Field("admin", min_length=1, max_length=64)
    # The password: this environment variable's value when it is set, else ``password``.
    password_env: str = "KORTEX_PASSWORD"
    password: str = Field("admin", max_length=64)  # the factory default: change it on the robot
    session_inactivity_timeout_s: float = Field(10.0, ge=1.0, le=3600.0)
    # The robot stops a client silent this long: the backstop if this process dies.
    connection_inactivity_timeout_s: float = Field(1.0, ge=0.1, le=60.0)
    rpc_timeout_s: float = Field(0.1, gt=0.0, le=10.0)  # each call's RouterClientSendOptions.timeout_ms
    # CreateSession's, and the socket connect's with the fake process (the arm is stopped
    # meanwhile; opening a session may take a robot longer than answering a call).
    connect_timeout_s: float = Field(2.0, gt=0.0, le=10.0)
    stall_s: float = Field(0.1, gt=0.0, le=5.0)  # positions frozen this long while moving: stalled
    # Frames: T_FT, the robot's tool configuration (identity if left at zero), and T_TC.
    tool_in_flange: Matrix4 = _IDENTITY4
    sensor_in_tool: Matrix4 = DEFAULT_FLANGE_TO_SENSOR  # type: ignore[assignment]
    # What the tool frame may do at most, after the transform (the lever arm adds to v).
    max_tool_speed_mps: float = Field(0.05, gt=0.0, le=0.5)
    max_tool_angular_speed_deg_s: float = Field(20.0, gt=0.0, le=90.0)
    # The sensor's position in B stays in this box; a twist that would leave it (or a joint
    # limit, less the margin) within the look-ahead is refused and the arm stopped.
    workspace_min_m: Vector3 = (0.25, -0.35, 0.02)
    workspace_max_m: Vector3 = (0.75, 0.35, 0.60)
    lookahead_s: float = Field(0.25, gt=0.0, le=2.0)
    joint_lower_deg: Vector7 = _deg(_GEN3.lower)
    joint_upper_deg: Vector7 = _deg(_GEN3.upper)
    joint_margin_deg: float = Field(5.0, ge=0.0, le=30.0)

    @field_validator("address")
    @classmethod
    def _address(cls, value: str) -> str:
        if not _HOSTNAME.fullmatch(value):
            raise ValueError(f"the Gen3's address is an IP address or a host name, got {value!r}")
        return value

    @field_validator("tool_in_flange", "sensor_in_tool")
    @classmethod
    def _transform(cls, value: Matrix4, info: Any) -> Matrix4:
        check_transform(value, info.field_name)
        return value

    @model_validator(mode="after")
    def _limits(self) -> KortexConfig:
        lo, hi = np.asarray(self.workspace_min_m), np.asarray(self.workspace_max_m)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ValueError(
                f"workspace_min_m {self.workspace_min_m} must be below workspace_max_m "
                f"{self.workspace_max_m} on every axis (finite, metres, base frame)"
            )
        jlo, jhi = np.asarray(self.joint_lower_deg), np.asarray(self.joint_upper_deg)
        if np.any(np.isnan(jlo)) or np.any(np.isnan(jhi)) or not np.all(jlo < jhi):
            raise ValueError(
                "joint_lower_deg must be below joint_upper_deg for every joint (+-inf: continuous)"
            )
        span = np.where(np.isfinite(jhi - jlo), jhi - jlo, np.inf)
        if np.any(span <= 2.0 * self.joint_margin_deg):
            raise ValueError(f"joint_margin_deg {self.joint_margin_deg} leaves a joint no range")
        return self

    # --- derived ------------------------------------------------------------------------------------

    @property
    def T_FT(self) -> np.ndarray:  # noqa: N802 (the transform's name)
        return np.asarray(self.tool_in_flange, dtype=float)

    @property
    def T_TC(self) -> np.ndarray:  # noqa: N802 (the transform's name)
        return np.asarray(self.sensor_in_tool, dtype=float)

    def kinematics(self) -> Gen3Kinematics:
        """The Gen3 with C where the two transforms put it: T_FC = T_FT T_TC."""
        T_FC = self.T_FT @ self.T_TC
        return Gen3Kinematics(Gen3Parameters(flange_to_sensor=tuple(map(tuple, T_FC.tolist()))))

    def resolved_password(self) -> str:
        return os.environ.get(self.password_env) or self.password


# --- the arm -----------------------------------------------------------------------------------------------


class KortexArm(Arm):
    """A Gen3 driven by sensor twists through the Kortex API (see the module docstring).

    ``api_factory`` gives the API at each connection (:func:`load_kortex_api`, or a fake's
    ``api``); ``bounds`` are the bridge's twist bounds (clamped again here: this is the last code
    before the robot).
    """

    name = "kortex-gen3"

    def __init__(
        self,
        config: KortexConfig,
        bounds: TwistBounds,
        api_factory: Callable[[], KortexApi],
        kinematics: Gen3Kinematics | None = None,
        on_time: Callable[[float], None] | None = None,
    ) -> None:
        self.config = config
        # Told the bridge's time [s] before each timed call: a simulated robot behind the API
        # (whose calls carry no time) keeps the bridge's clock with it. None on a real robot.
        self.on_time = on_time
        self.bounds = bounds
        self.api_factory = api_factory
        self.kinematics = kinematics or config.kinematics()
        self.T_TC = config.T_TC
        self._box_lo = np.asarray(config.workspace_min_m, dtype=float)
        self._box_hi = np.asarray(config.workspace_max_m, dtype=float)
        margin = math.radians(config.joint_margin_deg)
        self._q_lo = np.radians(np.asarray(config.joint_lower_deg, dtype=float)) + margin
        self._q_hi = np.radians(np.asarray(config.joint_upper_deg, dtype=float)) - margin
        self._max_v = config.max_tool_speed_mps
        self._max_w = math.radians(config.max_tool_angular_speed_deg_s)
        self._timeout_ms = max(1, round(config.rpc_timeout_s * 1000.0))
        self._connect_timeout_ms = max(1, round(config.connect_timeout_s * 1000.0))
        # connection
        self._api: KortexApi | None = None
        self._transport: Any = None
        self._session: Any = None
        self._base: Any = None
        self._cyclic: Any = None
        self.connected = False
        self.router_errors: deque[str] = deque(maxlen=8)  # from the API's own threads
        # state
        self._q: np.ndarray | None = None
        self._held_C = np.zeros(6)  # the sensor twist the arm holds now
        self._last_position_deg: np.ndarray | None = None
        self._changed_t = 0.0  # when the joint readings last changed [s]
        self._motion_since: float | None = None  # when the held non-zero twist began [s]
        self._expected_q_dot = 0.0  # the fastest joint's speed the held twist asks for [rad/s]
        self.stops = 0
        self.twists_sent = 0
        self.feedback_reads = 0

    # --- connection ---------------------------------------------------------------------------

    def connect(self) -> None:
        if self.connected:
            return
        c = self.config
        where = f"the Gen3 at {c.address}:{c.port}"
        # A missing kortex_api raises its ValueError from here: a configuration error, no retry.
        self._api = api = self.api_factory()
        try:
            self._transport = api.TCPTransport()
            router = api.RouterClient(self._transport, self._on_router_error)
            self._transport.connect(c.address, c.port)
            info = api.Session_pb2.CreateSessionInfo()
            info.username = c.username
            info.password = c.resolved_password()
            info.session_inactivity_timeout = round(c.session_inactivity_timeout_s * 1000.0)  # [ms]
            info.connection_inactivity_timeout = round(c.connection_inactivity_timeout_s * 1000.0)  # [ms]
            self._session = api.SessionManager(router)
            self._session.CreateSession(info, options=self._options(self._connect_timeout_ms))
            self._base = api.BaseClient(router)
            self._cyclic = api.BaseCyclicClient(router)
            mode = api.Base_pb2.ServoingModeInformation()
            mode.servoing_mode = api.Base_pb2.SINGLE_LEVEL_SERVOING
            self._base.SetServoingMode(mode, options=self._options())
            self._base.Stop(options=self._options())  # a fresh connection holds still
            self.stops += 1
            feedback = self._cyclic.RefreshFeedback(options=self._options())
            count = len(feedback.actuators)
            if count != N_JOINTS:
                raise ValueError(f"the arm reports {count} actuators, not the Gen3's {N_JOINTS}")
            self._q, _ = actuator_feedback_to_si(
                np.array([a.position for a in feedback.actuators], dtype=float), np.zeros(N_JOINTS)
            )
        except Exception as error:
            self._close()
            raise ArmConnectionError(f"cannot connect to {where}: {_describe(error)}") from error
        self.connected = True
        self._held_C = np.zeros(6)
        self._last_position_deg = None
        self._motion_since, self._expected_q_dot = None, 0.0

    def disconnect(self) -> None:
        if self.connected:
            try:
                self._base.Stop(options=self._options())
                self.stops += 1
            except Exception as error:  # closing anyway; the session timeout stops the robot
                self.router_errors.append(f"Base.Stop on disconnect failed: {_describe(error)}")
        self._close()

    def _close(self) -> None:
        """Close the session and the transport, whatever state they are in (never raises)."""
        self.connected = False
        self._held_C = np.zeros(6)
        self._motion_since, self._expected_q_dot = None, 0.0
        if self._session is not None and self._api is not None:
            try:
                options = self._api.RouterClientSendOptions()
                options.timeout_ms = self._timeout_ms
                self._session.CloseSession(options)
            except Exception as error:
                self.router_errors.append(f"CloseSession failed: {_describe(error)}")
        if self._transport is not None:
            try:
                self._transport.disconnect()
            except Exception as error:
                self.router_errors.append(f"transport disconnect failed: {_describe(error)}")
        self._session = self._transport = self._base = self._cyclic = None

    def _on_router_error(self, error: Any) -> None:
        # Called on the API's thread: only a thread-safe append.
        self.router_errors.append(f"router: {error}"[:300])

    def _options(self, timeout_ms: int | None = None) -> Any:
        assert self._api is not None
        options = self._api.RouterClientSendOptions()
        options.timeout_ms = self._timeout_ms if timeout_ms is None else timeout_ms
        return options

    def _fail(self, what: str, error: BaseException | str) -> ArmConnectionError:
        """Stop (best effort), close, and the error to raise: any failing call ends the connection."""
        text = f"{what}: {error if isinstance(error, str) else _describe(error)}"
        if self._base is not None and what != "Base.Stop":
            try:
                self._base.Stop(options=self._options())
                self.stops += 1
            except Exception as stop_error:
                text += (
                    f"; Base.Stop failed too ({_describe(stop_error)}): the session timeout stops the robot"
                )
        self._close()
        return ArmConnectionError(text)

    def _tell(self, t: float) -> None:
        if self.on_time is not None:
            self.on_time(t)

    def _require(self) -> None:
        if not self.connected:
            raise ArmConnectionError(f"not connected to the Gen3 at {self.config.address}:{self.config.port}")

    # --- Arm ----------------------------------------------------------------------------------

    def read(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        self._tell(t)
        self._require()
        try:
            feedback = self._cyclic.RefreshFeedback(options=self._options())
            position_deg = np.array([a.position for a in feedback.actuators], dtype=float)
            velocity_deg_s = np.array([a.velocity for a in feedback.actuators], dtype=float)
        except Exception as error:
            raise self._fail("BaseCyclic.RefreshFeedback", error) from error
        if position_deg.shape != (N_JOINTS,) or not (
            np.all(np.isfinite(position_deg)) and np.all(np.isfinite(velocity_deg_s))
        ):
            raise self._fail("BaseCyclic.RefreshFeedback", f"malformed feedback {position_deg.tolist()}")
        self.feedback_reads += 1
        if self._last_position_deg is None or not np.array_equal(position_deg, self._last_position_deg):
            self._changed_t = t
        self._last_position_deg = position_deg
        # Stalled: the held twist should have turned some joint by a resolvable angle since the
        # readings last changed (or since the motion began), and none did.
        if self._motion_since is not None:
            frozen_s = t - max(self._changed_t, self._motion_since)
            if frozen_s >= self.config.stall_s and self._expected_q_dot * frozen_s > STALL_MIN_ANGLE_RAD:
                raise self._fail(
                    "feedback stalled",
                    f"joint positions unchanged for {frozen_s:.3f} s while the arm should move",
                )
        q, q_dot = actuator_feedback_to_si(position_deg, velocity_deg_s)
        self._q = q
        return q, q_dot

    def send_twist(self, t: float, twist_C: np.ndarray) -> np.ndarray | None:
        self._tell(t)
        self._require()
        twist_C = self.bounds.clamp(np.asarray(twist_C, dtype=float))
        if np.any(twist_C != 0.0):
            reason = self.limit_violation(twist_C)
            if reason is not None:
                self.stop(t)
                raise ArmLimitError(reason)
        twist_T = self.tool_twist(twist_C)
        api = self._api
        assert api is not None
        command = api.Base_pb2.TwistCommand()
        command.reference_frame = api.Base_pb2.CARTESIAN_REFERENCE_FRAME_TOOL
        command.duration = 0  # held until the next command
        (vx, vy, vz), (wx_deg_s, wy_deg_s, wz_deg_s) = tool_twist_to_kortex(twist_T)
        twist = command.twist
        twist.linear_x, twist.linear_y, twist.linear_z = vx, vy, vz
        twist.angular_x, twist.angular_y, twist.angular_z = wx_deg_s, wy_deg_s, wz_deg_s
        try:
            self._base.SendTwistCommand(command, options=self._options())
        except Exception as error:
            raise self._fail("Base.SendTwistCommand", error) from error
        self.twists_sent += 1
        held_C = tool_twist_to_sensor(twist_T, self.T_TC)  # what the arm holds, in C
        if np.allclose(held_C, twist_C, rtol=0.0, atol=1e-12):
            self._hold(t, twist_C)
            return None
        self._hold(t, held_C)
        return held_C

    def stop(self, t: float) -> None:
        self._tell(t)
        self._require()
        try:
            self._base.Stop(options=self._options())
        except Exception as error:
            raise self._fail("Base.Stop", error) from error
        self.stops += 1
        self._hold(t, np.zeros(6))

    def _hold(self, t: float, twist_C: np.ndarray) -> None:
        """The twist the arm holds from t on, and what the stall check expects of it."""
        if not np.any(twist_C != 0.0):
            self._motion_since, self._expected_q_dot = None, 0.0
        else:
            if self._motion_since is None:
                self._motion_since = t
            if self._q is not None:
                J_C = self.kinematics.sensor_jacobian(self._q)
                self._expected_q_dot = float(np.max(np.abs(damped_least_squares(J_C, twist_C, 1e-3))))
        self._held_C = twist_C

    def tick(self, t: float) -> None:
        self._tell(t)

    def guard(self, t: float) -> str | None:
        self._tell(t)
        if not self.connected or not np.any(self._held_C != 0.0):
            return None
        reason = self.limit_violation(self._held_C)
        if reason is not None:
            self.stop(t)
        return reason

    def details(self) -> dict[str, float | int | str | bool | None]:
        return {
            "kortex.address": f"{self.config.address}:{self.config.port}",
            "kortex.connected": self.connected,
            "kortex.twists_sent": self.twists_sent,
            "kortex.stops": self.stops,
            "kortex.feedback_reads": self.feedback_reads,
            "kortex.router_error": self.router_errors[-1] if self.router_errors else None,
        }

    # --- the pure parts -------------------------------------------------------------------------

    def tool_twist(self, twist_C: np.ndarray) -> np.ndarray:
        """The tool-frame twist [m/s, rad/s] sent for a (clamped) sensor twist: transformed, then
        scaled down uniformly to the tool speed limits (the direction, hence C's, is kept)."""
        twist_T = sensor_twist_to_tool(twist_C, self.T_TC)
        ratio = max(
            float(np.linalg.norm(twist_T[:3])) / self._max_v,
            float(np.linalg.norm(twist_T[3:])) / self._max_w,
        )
        return twist_T / ratio if ratio > 1.0 else twist_T

    def limit_violation(self, twist_C: np.ndarray) -> str | None:
        """Why holding ``twist_C`` for the look-ahead from the newest joint state would leave the
        workspace box or a joint's limits (None: it stays inside). Without a joint state yet,
        every motion is refused."""
        if self._q is None:
            return "no joint state yet: the arm may not move before its feedback was read"
        tau = self.config.lookahead_s
        T_BC, _, J_C = self.kinematics.sensor_pose_and_jacobians(self._q)
        p = T_BC[:3, 3]
        p_ahead = p + tau * (T_BC[:3, :3] @ twist_C[:3])
        for i, axis in enumerate("xyz"):
            if not self._box_lo[i] <= p_ahead[i] <= self._box_hi[i]:
                return (
                    f"workspace: the sensor would leave the box within {tau:g} s along {axis} "
                    f"({axis} = {p[i]:.3f} m now, {p_ahead[i]:.3f} m ahead; the box is "
                    f"[{self._box_lo[i]:.3f}, {self._box_hi[i]:.3f}] m): twist refused, arm stopped"
                )
        q_ahead = self._q + tau * damped_least_squares(J_C, twist_C, 1e-3)
        for j in range(N_JOINTS):
            if not self._q_lo[j] <= q_ahead[j] <= self._q_hi[j]:
                return (
                    f"joint limit: joint {j + 1} would reach {math.degrees(q_ahead[j]):.1f} deg within "
                    f"{tau:g} s (limits [{math.degrees(self._q_lo[j]):.1f}, "
                    f"{math.degrees(self._q_hi[j]):.1f}] deg with the margin): twist refused, arm stopped"
                )
        return None


def _describe(error: BaseException) -> str:
    if isinstance(error, TimeoutError):
        return f"timed out (no answer within the call's timeout): {error}".rstrip(": ")
    return f"{type(error).__name__}: {error}"
