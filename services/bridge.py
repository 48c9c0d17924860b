"""bridge: the arm's side of the pipeline.

Sends each twist command to the arm (clamped to the twist bounds again, whatever the controller
did), tells the controller what it applied, publishes the joint states at ``rate_hz``, and stops
the arm when no command arrived for ``deadman_s`` (an arm keeps the last twist forever
otherwise) and when the controller's safety state turns STOPPED. Until the graph is ready (every
service up) it holds the arm still.

The arm is ``arm`` (:data:`ARMS`): "sim", the simulated Gen3, or "kortex", a real Gen3 through
Kinova's Kortex API (``[bridge.kortex]``, shared/devices/kortex.py; ``client = "fake"`` puts the
simulated Gen3 of shared/sim/fake_kortex.py behind the same code, ``"fake_process"`` that Gen3 as a
process of its own, reached over a socket). An arm that loses its
connection or stalls is stopped, the bridge's health turns DEGRADED with what happened, no joint
state is published (there is none), and it reconnects every ``reconnect_s``; once back it holds
still until the next twist command. A twist the arm refuses (its workspace box, its joint
limits) stops it and is reported the same way, the connection kept.

The bridge is the safety kernel (shared/command_gate.py): at graph-ready it binds to the
controller's session (seen through its session token) and applies commands from that session
only, fresh (stamped within two control periods, not ahead of its clock) and in order (each
stream's sequence number increasing); every rejection is counted by reason in health. It owns
the latch: the controller's STOPPED, the loss of the controller's session or a fault of its own
stops the arm and latches; with ``resume = "on_request"`` (the controller's setting, every
real-robot graph) only an operator's resume (``vbt resume``, its ``resume`` request) followed by
the bound controller's RUNNING releases it, so a restarted controller never moves the arm by
itself; with ``"auto"`` the RUNNING alone does.

Inputs: ``twist`` (TwistCommand, controller/twist), ``safety`` (SafetyStatus, controller/safety,
optional). Outputs: ``joint_state`` (JointState), ``applied_twist`` (AppliedTwist). Request:
``resume``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from services.safety_limits import BRIDGE_BOX, task_bounds
from shared.command_gate import CommandGate, Latch, LatchReason
from shared.controllers.base import TwistBounds
from shared.devices.arm import Arm, ArmConnectionError, ArmError
from shared.devices.kortex import KortexArm, KortexConfig, load_kortex_api
from shared.devices.kortex_socket import socket_kortex_api
from shared.kinematics import Gen3Kinematics
from shared.messages import (
    AppliedReason,
    AppliedTwist,
    JointState,
    SafetyStatus,
    ServiceState,
    TwistCommand,
)
from shared.pipeline.config import NodeConfig
from shared.pipeline.node import FUTURE_TOLERANCE_NS, NS, Emit, Emits, Input, Node, Output, StreamKind
from shared.pipeline.zenoh_executor import run_node
from shared.safety import SafetyMode
from shared.sim.arm_sim import ArmSimConfig, SimulatedArm, SimulatedGen3
from shared.sim.fake_kortex import FAKE_HOME_Q_DEG, FakeGen3
from shared.sim.touch_world import TouchWorld
from shared.sim.trial import trial_pushes, trial_start
from shared.tactile_model import TactileModel

if TYPE_CHECKING:
    from services.graph import GraphConfig

_DEFAULT = BRIDGE_BOX  # services/safety_limits.py
# v_y, v_z [m/s] and w_x, w_y, w_z [rad/s] per m/s of the graph's vmax (services/safety_limits.py).
DEFAULT_VMAX_MULTIPLES = (3.0, 2.5, 0.0, 25.0, 250.0)
MIN_KORTEX_RATE_HZ = 100.0  # the Kortex arm's joint states are read on the bridge's timer


class BridgeConfig(NodeConfig):
    arm: Literal["sim", "kortex"] = "sim"  # see ARMS
    rate_hz: float = Field(125.0, gt=0.0)  # joint states
    deadman_s: float = Field(0.1, gt=0.0)  # stop when no command came for this long
    twist_lower: tuple[float, float, float, float, float, float] = _DEFAULT.lower
    twist_upper: tuple[float, float, float, float, float, float] = _DEFAULT.upper
    # Inside that box: v_x within +-vmax and the other axes within these multiples of vmax.
    vmax_multiples: tuple[float, float, float, float, float] = DEFAULT_VMAX_MULTIPLES
    arm_rate_hz: float = Field(250.0, ge=250.0)  # the simulated arm's integration rate
    reconnect_s: float = Field(1.0, gt=0.0, le=60.0)  # between tries to reach a lost arm
    # A command stamped more than this many control periods ago is refused as stale.
    max_command_age_periods: int = Field(2, ge=1, le=5)
    kortex: KortexConfig = KortexConfig()  # arm = "kortex" only

    @field_validator("twist_upper")
    @classmethod
    def _bounds(cls, upper: tuple[float, ...], info) -> tuple[float, ...]:
        TwistBounds(info.data.get("twist_lower", _DEFAULT.lower), upper)  # raises if inconsistent
        return upper

    @field_validator("vmax_multiples")
    @classmethod
    def _multiples(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if not all(math.isfinite(m) and m >= 0.0 for m in value):
            raise ValueError(f"vmax_multiples must be finite and >= 0, got {list(value)}")
        return value

    @model_validator(mode="after")
    def _kortex(self) -> BridgeConfig:
        if self.arm == "kortex" and self.rate_hz < MIN_KORTEX_RATE_HZ:
            raise ValueError(
                f"rate_hz = {self.rate_hz:g}: arm = 'kortex' reads its joint states on the bridge's "
                f"timer, which must run at {MIN_KORTEX_RATE_HZ:g} Hz or more"
            )
        if self.arm == "kortex" and self.deadman_s > 0.5:
            raise ValueError(f"deadman_s = {self.deadman_s:g}: a real arm needs a deadman of 0.5 s or less")
        return self

    @property
    def bounds(self) -> TwistBounds:
        return TwistBounds(self.twist_lower, self.twist_upper)


class BridgeNode(Node):
    service = "bridge"
    inputs: ClassVar[Mapping[str, Input]] = {
        "twist": Input(TwistCommand, "controller/twist", queue=4),
        "safety": Input(SafetyStatus, "controller/safety", queue=4, required=False),
    }
    outputs: ClassVar[Mapping[str, Output]] = {
        "joint_state": Output(JointState, StreamKind.STATE),
        "applied_twist": Output(AppliedTwist, StreamKind.STATE),
    }
    requests = ("resume", "stop")
    control_path = True
    watches = ("controller",)

    def __init__(
        self,
        config: BridgeConfig,
        arm: Arm,
        control_period_s: float = 0.02,
        resume: Literal["auto", "on_request"] = "on_request",
        bounds: TwistBounds | None = None,
    ) -> None:
        super().__init__(config.rate_hz, config.inputs)
        self.config = config
        max_age_ns = round(config.max_command_age_periods * control_period_s * NS)
        self.gate = CommandGate(max_age_ns, FUTURE_TOLERANCE_NS)
        self.latch = Latch(resume)
        self.controller_sessions: dict[str, int] = {}
        self.controller_stopped = False  # the bound controller's latest status is STOPPED
        self.bounds = config.bounds if bounds is None else bounds  # the graph's: safety_limits.task_bounds
        self.arm = arm
        self.running = False  # the graph is ready: commands move the arm
        self.moving = False  # the arm holds a non-zero twist
        self.connected = False
        self.arm_fault: str | None = None  # why the arm is not connected (None: it is)
        self.refusal: str | None = None  # the arm's last refusal, until a motion is accepted
        self.next_connect_t = 0.0
        self.last_command_t: float | None = None
        self.deadman_stops = 0
        self.safety_stops = 0
        self.arm_faults = 0
        self.reconnects = 0
        self.refusals = 0
        self.commands = 0
        self._pending: Emits = []  # emits of a request (an operator's stop), published on the next tick
        self._reads: deque[float] = deque(maxlen=64)  # times of the latest joint-state reads [s]

    def on_start(self, now_ns: int) -> Emits:
        if not self._connect(self.seconds(now_ns)):
            return []  # reported; tried again on the timer
        try:
            return [self._joint_state(now_ns)]
        except ArmConnectionError as error:
            return [self._lost(now_ns, f"no feedback: {error}", None)]

    def on_graph_ready(self, now_ns: int) -> Emits:
        begin: Callable[[float], None] | None = getattr(self.arm, "begin", None)
        if begin is not None:
            begin(self.seconds(now_ns))
        self.running = True
        if self.gate.bind(self.controller_sessions) is None:
            live = self.controller_sessions
            return self._latch(now_ns, LatchReason.NO_CONTROLLER, f"controller sessions {live}")
        return []

    def on_sessions(self, service: str, sessions: Mapping[str, int], now_ns: int) -> Emits:
        self.controller_sessions = dict(sessions)
        if not self.running:
            return []  # bound at graph-ready
        binding = self.gate.binding
        if binding is not None and binding.sender in sessions and len(sessions) == 1:
            return []
        out: Emits = []
        if binding is not None:  # its session went, or another one came beside it
            self.gate.unbind()
            out = self._latch(now_ns, LatchReason.CONTROLLER_LOST, f"sessions now {dict(sessions)}")
        # A (restarted) controller's session, bound if it is the only one and newer (its loss and
        # its return may come in one change); the latch stays until released as usual.
        if self.gate.bind(sessions) is not None:
            self.controller_stopped = False
        return out

    def on_request(self, name: str, now_ns: int) -> dict[str, Any]:
        if name == "stop":  # an operator's: latch and stop the arm now, whatever the controller does
            self._pending.extend(self._latch(now_ns, LatchReason.OPERATOR, "an operator's stop"))
            return {"stopped": True, "latched": self.latch.latched, "reason": str(self.latch.reason)}
        if name != "resume":
            return super().on_request(name, now_ns)
        self.latch.request_resume(now_ns)
        return {
            "latched": self.latch.latched,
            "reason": None if self.latch.reason is None else self.latch.reason.value,
            "bound": self.gate.binding is not None,
            "blocked_by": self.latch.blocker(),
        }

    def on_fault(self, reason: str, now_ns: int) -> Emits:
        return self._latch(now_ns, LatchReason.FAULT, reason)

    def _latch(self, now_ns: int, reason: LatchReason, detail: str) -> Emits:
        """Latch a stop and stop the arm at once, moving or not."""
        if self.latch.latch(reason, now_ns):
            self.report_error(f"latched {reason.value}: {detail}")
        if reason is LatchReason.SAFETY_STOP:
            self.safety_stops += 1
        return [self._stop(now_ns, AppliedReason.STOPPED, None)]

    def on_input(self, port: str, message: TwistCommand | SafetyStatus, now_ns: int) -> Emits:  # type: ignore[override]
        if isinstance(message, SafetyStatus):
            return self._on_safety(message, now_ns)
        t = self.seconds(now_ns)
        if not self.running:
            return [self._applied(now_ns, np.zeros(6), AppliedReason.NOT_STARTED, message)]
        if self.gate.check("twist", message.header, now_ns) is not None:
            return []  # counted by reason; nothing reaches the arm, nothing is said to anyone
        self.commands += 1
        if not self.connected:  # nothing reaches the arm; it was stopped when it was lost
            return [self._applied(now_ns, np.zeros(6), AppliedReason.STOPPED, message)]
        twist = self.bounds.clamp(message.twist)
        # Six numbers: compared in Python, several times cheaper than numpy's calls on them.
        values = twist.tolist()
        if self.latch.latched and any(values):
            return [self._stop(now_ns, AppliedReason.STOPPED, message)]
        try:
            held = self.arm.send_twist(t, twist)
        except ArmConnectionError as error:
            return [self._lost(now_ns, f"twist not sent: {error}", message)]
        except ArmError as error:
            self._refused(f"twist refused: {error}")
            return [self._stop(now_ns, AppliedReason.STOPPED, message)]
        if held is not None:  # the arm's own speed limits scaled it down
            twist = held
            values = twist.tolist()
        reason = AppliedReason.COMMAND if values == message.twist.tolist() else AppliedReason.CLAMPED
        self.last_command_t = t
        self.moving = any(values)
        if self.moving:
            self.refusal = None
        return [self._applied(now_ns, twist, reason, message)]

    def _on_safety(self, status: SafetyStatus, now_ns: int) -> Emits:
        if not self.running:
            return []  # bound at graph-ready: nothing to check against before
        stopped = status.mode is SafetyMode.STOPPED
        # A stop of the bound controller is honoured however late it comes; a RUNNING must be fresh.
        if self.gate.check("safety", status.header, now_ns, fresh=not stopped) is not None:
            return []
        was_stopped, self.controller_stopped = self.controller_stopped, stopped
        if stopped:
            if was_stopped:
                return []  # still stopped (it says so every step): stopped already, the latch's time kept
            # Stop at once, moving or not: the controller's zero twists may be late or lost.
            return self._latch(now_ns, LatchReason.SAFETY_STOP, status.reason or "")
        if status.mode is SafetyMode.RUNNING:
            self.latch.on_running(status.header.stamp_ns)
        return []

    def on_timer(self, now_ns: int) -> Emits:
        t = self.seconds(now_ns)
        out, self._pending = self._pending, []  # what a request could not publish (its stop's)
        self.arm.tick(t)
        if not self.connected:
            if t < self.next_connect_t or not self._connect(t):
                return out  # no feedback, no joint state
        silent = self.last_command_t is not None and t - self.last_command_t > self.config.deadman_s
        if self.moving and silent:
            self.deadman_stops += 1
            out.append(self._stop(now_ns, AppliedReason.DEADMAN, None))
            if not self.connected:
                return out
        try:
            state = self._joint_state(now_ns)
        except ArmConnectionError as error:
            out.append(self._lost(now_ns, f"no feedback: {error}", None))
            return out
        if self.moving:
            try:
                why = self.arm.guard(t)
            except ArmConnectionError as error:
                out.append(self._lost(now_ns, f"stop failed: {error}", None))
                return [*out, state]
            if why is not None:
                self._refused(why)
                self.moving = False
                out.append(self._applied(now_ns, np.zeros(6), AppliedReason.STOPPED, None))
        out.append(state)
        return out

    def close(self) -> None:
        self.arm.disconnect()

    def health_state(self) -> ServiceState:
        if self.arm_fault is not None or self.refusal is not None:
            return ServiceState.DEGRADED
        return ServiceState.READY if self.running else ServiceState.STARTING

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        return {
            "arm": self.arm.name,
            "running": self.running,
            "connected": self.connected,
            "arm_fault": self.arm_fault,
            "refusal": self.refusal,
            "moving": self.moving,
            "safety_stopped": self.latch.latched,
            "latched": self.latch.latched,
            "latch_reason": None if self.latch.reason is None else self.latch.reason.value,
            "latches": self.latch.count,
            "bound": None if self.gate.binding is None else self.gate.binding.sender,
            **{f"rejected.{reason}": count for reason, count in sorted(self.gate.rejections.items())},
            "commands": self.commands,
            "deadman_stops": self.deadman_stops,
            "safety_stops": self.safety_stops,
            "arm_faults": self.arm_faults,
            "reconnects": self.reconnects,
            "refusals": self.refusals,
            "feedback_hz": self.feedback_hz(),
            **self.arm.details(),
        }

    def feedback_hz(self) -> float | None:
        """The rate of the latest joint-state reads [Hz] (on the node's clock)."""
        if len(self._reads) < 2 or self._reads[-1] <= self._reads[0]:
            return None
        return (len(self._reads) - 1) / (self._reads[-1] - self._reads[0])

    # --- helpers --------------------------------------------------------------------------------

    def _connect(self, t: float) -> bool:
        """Try to (re)connect; True if connected. A fresh connection holds the arm still."""
        self.arm.tick(t)
        try:
            self.arm.connect()
        except ArmConnectionError as error:
            if self.arm_fault is None:
                self.arm_faults += 1
            self.arm_fault = str(error)
            self.report_error(f"arm: {error}")
            self.next_connect_t = t + self.config.reconnect_s
            return False
        if self.arm_fault is not None and self.started:
            self.reconnects += 1
        self.connected, self.arm_fault, self.moving = True, None, False
        self._reads.clear()
        return True

    def _lost(self, now_ns: int, text: str, command: TwistCommand | None) -> Emit:
        """The arm's connection failed (it stopped the arm as far as it could): say so, retry later."""
        self.connected, self.moving = False, False
        self.arm_faults += 1
        self.arm_fault = text
        self.report_error(f"arm lost: {text}")
        self.next_connect_t = self.seconds(now_ns) + self.config.reconnect_s
        return self._applied(now_ns, np.zeros(6), AppliedReason.STOPPED, command)

    def _refused(self, text: str) -> None:
        self.refusals += 1
        self.refusal = text
        self.report_error(text)

    def _stop(self, now_ns: int, reason: AppliedReason, command: TwistCommand | None) -> Emit:
        if self.connected:
            try:
                self.arm.stop(self.seconds(now_ns))
            except ArmConnectionError as error:
                return self._lost(now_ns, f"stop failed: {error}", command)
            except ArmError as error:  # nothing more the bridge can do than say so
                self.report_error(f"stop failed: {error}")
        self.moving = False
        return self._applied(now_ns, np.zeros(6), reason, command)

    def _applied(
        self, now_ns: int, twist: np.ndarray, reason: AppliedReason, command: TwistCommand | None
    ) -> Emit:
        message = AppliedTwist(
            header=self.header(now_ns, "sensor"),
            twist=twist,
            reason=reason,
            command_seq=None if command is None else command.header.seq,
        )
        return Emit("applied_twist", message)

    def _joint_state(self, now_ns: int) -> Emit:
        t = self.seconds(now_ns)
        q, q_dot = self.arm.read(t)
        self._reads.append(t)
        return Emit("joint_state", JointState(header=self.header(now_ns, "base"), q=q, q_dot=q_dot))


def sim_arm(graph: GraphConfig) -> Arm:
    """The simulated Gen3 at the trial's start."""

    sim = graph.require_simulation("the simulated arm")
    scenario = sim.load_scenario()
    kinematics = Gen3Kinematics()
    world = TouchWorld(scenario.build_object(), TactileModel())
    start = trial_start(scenario, world, sim.trial, sim.seed, graph.xi_desired(), kinematics)
    config = ArmSimConfig(rate_hz=graph.bridge.arm_rate_hz, pushes=trial_pushes(scenario, sim.trial))
    return SimulatedGen3(SimulatedArm(kinematics, start.q, config))


def kortex_arm(graph: GraphConfig) -> Arm:
    """A Gen3 through the Kortex API: Kinova's (checked now, so that a missing package is one
    clear line before the bus is even joined); with ``client = "fake_process"``, the fake Gen3
    process at ``address:port`` over a socket (its own clock and timeouts, as a robot's); or,
    with ``client = "fake"``, the fake one in this process, at the trial's start if the graph has
    a [simulation], on the bridge's own clock (simulated time in `vbt run`, the wall clock over
    Zenoh)."""
    k = graph.bridge.kortex
    if k.client == "kortex_api":
        load_kortex_api()  # KortexUnavailableError (a ValueError: `vbt service` exits 2)
        return KortexArm(k, task_bounds(graph), load_kortex_api)
    if k.client == "fake_process":
        return KortexArm(k, task_bounds(graph), lambda: socket_kortex_api(k.connect_timeout_s))

    q0 = np.radians(FAKE_HOME_Q_DEG)
    if graph.simulation is not None:
        sim = graph.simulation
        scenario = sim.load_scenario()
        kinematics = k.kinematics()
        world = TouchWorld(scenario.build_object(), TactileModel())
        q0 = trial_start(scenario, world, sim.trial, sim.seed, graph.xi_desired(), kinematics).q
    now = [0.0]  # the bridge's latest time [s], the fake robot's clock

    def tell(t: float) -> None:
        now[0] = max(now[0], t)

    fake = FakeGen3.at(q0, k.T_FT, clock=lambda: now[0], username=k.username, password=k.resolved_password())
    return KortexArm(k, task_bounds(graph), fake.api, on_time=tell)


# The arms a graph may name (bridge.arm).
ARMS: dict[str, Callable[[GraphConfig], Arm]] = {"sim": sim_arm, "kortex": kortex_arm}


def build(graph: GraphConfig) -> BridgeNode:
    """The bridge of a graph, with the arm ``bridge.arm`` names, the controller's period and its
    resume rule, held to the task's bounds."""

    return BridgeNode(
        graph.bridge,
        ARMS[graph.bridge.arm](graph),
        control_period_s=1.0 / graph.controller.rate_hz,
        resume=graph.controller.safety.resume,
        bounds=task_bounds(graph),
    )


def main(graph: GraphConfig) -> None:
    run_node(build(graph), graph.robot, graph.bus, graph.nodes)
