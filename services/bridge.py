"""bridge: the arm's side of the pipeline.

Sends each twist command to the arm (clamped to the twist bounds again, whatever the controller
did), tells the controller what it applied, publishes the joint states at ``rate_hz``, and stops
the arm when no command arrived for ``deadman_s`` (an arm keeps the last twist forever
otherwise). Until the graph is ready (every service up) it holds the arm still.

Inputs: ``twist`` (TwistCommand, controller/twist). Outputs: ``joint_state`` (JointState),
``applied_twist`` (AppliedTwist).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, ClassVar, Literal

import numpy as np
from pydantic import Field, field_validator

from shared.controllers.base import TwistBounds
from shared.devices.arm import Arm, ArmError
from shared.messages import AppliedReason, AppliedTwist, JointState, ServiceState, TwistCommand
from shared.pipeline.config import NodeConfig
from shared.pipeline.node import Emit, Emits, Input, Node, Output, StreamKind

if TYPE_CHECKING:
    from services.graph import GraphConfig

_DEFAULT = TwistBounds()


class BridgeConfig(NodeConfig):
    arm: Literal["sim"] = "sim"  # the simulated Gen3 (a real robot's arm comes with its driver)
    rate_hz: float = Field(125.0, gt=0.0)  # joint states
    deadman_s: float = Field(0.1, gt=0.0)  # stop when no command came for this long
    twist_lower: tuple[float, float, float, float, float, float] = _DEFAULT.lower
    twist_upper: tuple[float, float, float, float, float, float] = _DEFAULT.upper
    arm_rate_hz: float = Field(250.0, ge=250.0)  # the simulated arm's integration rate

    @field_validator("twist_upper")
    @classmethod
    def _bounds(cls, upper: tuple[float, ...], info) -> tuple[float, ...]:
        TwistBounds(info.data.get("twist_lower", _DEFAULT.lower), upper)  # raises if inconsistent
        return upper

    @property
    def bounds(self) -> TwistBounds:
        return TwistBounds(self.twist_lower, self.twist_upper)


class BridgeNode(Node):
    service = "bridge"
    inputs: ClassVar[Mapping[str, Input]] = {"twist": Input(TwistCommand, "controller/twist", queue=4)}
    outputs: ClassVar[Mapping[str, Output]] = {
        "joint_state": Output(JointState, StreamKind.STATE),
        "applied_twist": Output(AppliedTwist, StreamKind.STATE),
    }

    def __init__(self, config: BridgeConfig, arm: Arm) -> None:
        super().__init__(config.rate_hz, config.inputs)
        self.config = config
        self.bounds = config.bounds
        self.arm = arm
        self.running = False  # the graph is ready: commands move the arm
        self.moving = False  # the arm holds a non-zero twist
        self.last_command_t: float | None = None
        self.deadman_stops = 0
        self.commands = 0

    def on_start(self, now_ns: int) -> Emits:
        self.arm.connect()
        return [self._joint_state(now_ns)]

    def on_graph_ready(self, now_ns: int) -> Emits:
        begin = getattr(self.arm, "begin", None)
        if begin is not None:
            begin(self.seconds(now_ns))
        self.running = True
        return []

    def on_input(self, port: str, message: TwistCommand, now_ns: int) -> Emits:  # type: ignore[override]
        t = self.seconds(now_ns)
        self.commands += 1
        if not self.running:
            return [self._applied(now_ns, np.zeros(6), AppliedReason.NOT_STARTED, message)]
        twist = self.bounds.clamp(message.twist)
        reason = AppliedReason.COMMAND if np.array_equal(twist, message.twist) else AppliedReason.CLAMPED
        try:
            self.arm.send_twist(t, twist)
        except ArmError as error:
            self.report_error(f"twist refused: {error}")
            return [self._stop(now_ns, AppliedReason.STOPPED, message)]
        self.last_command_t = t
        self.moving = bool(np.any(twist != 0.0))
        return [self._applied(now_ns, twist, reason, message)]

    def on_timer(self, now_ns: int) -> Emits:
        t = self.seconds(now_ns)
        out: Emits = []
        silent = self.last_command_t is not None and t - self.last_command_t > self.config.deadman_s
        if self.moving and silent:
            self.deadman_stops += 1
            out.append(self._stop(now_ns, AppliedReason.DEADMAN, None))
        out.append(self._joint_state(now_ns))
        return out

    def close(self) -> None:
        self.arm.disconnect()

    def health_state(self) -> ServiceState:
        return ServiceState.READY if self.running else ServiceState.STARTING

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        return {
            "arm": self.arm.name,
            "running": self.running,
            "moving": self.moving,
            "commands": self.commands,
            "deadman_stops": self.deadman_stops,
        }

    # --- helpers --------------------------------------------------------------------------------

    def _stop(self, now_ns: int, reason: AppliedReason, command: TwistCommand | None) -> Emit:
        try:
            self.arm.stop(self.seconds(now_ns))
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
        q, q_dot = self.arm.read(self.seconds(now_ns))
        return Emit("joint_state", JointState(header=self.header(now_ns, "base"), q=q, q_dot=q_dot))


def build(graph: GraphConfig) -> BridgeNode:
    """The bridge of a graph: the simulated Gen3 at the trial's start."""
    from shared.kinematics import Gen3Kinematics
    from shared.sim.arm_sim import ArmSimConfig, SimulatedArm, SimulatedGen3
    from shared.sim.touch_world import TouchWorld
    from shared.sim.trial import trial_pushes, trial_start
    from shared.tactile_model import TactileModel

    sim = graph.require_simulation("the simulated arm")
    scenario = sim.load_scenario()
    kinematics = Gen3Kinematics()
    world = TouchWorld(scenario.build_object(), TactileModel())
    start = trial_start(scenario, world, sim.trial, sim.seed, graph.xi_desired(), kinematics)
    config = ArmSimConfig(rate_hz=graph.bridge.arm_rate_hz, pushes=trial_pushes(scenario, sim.trial))
    return BridgeNode(graph.bridge, SimulatedGen3(SimulatedArm(kinematics, start.q, config)))


def main(graph: GraphConfig) -> None:
    from shared.pipeline.zenoh_executor import run_node

    run_node(build(graph), graph.robot, graph.bus, graph.nodes)
