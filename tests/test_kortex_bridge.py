"""The bridge on a Kinova Gen3 through the Kortex API, against the fake Kortex client.

Everything here runs without ``kortex_api``: the bridge's KortexArm is the robot-side code, the
fake (shared/sim/fake_kortex.py) answers its calls with a simulated Gen3 on the test's clock.
"""

from __future__ import annotations

import importlib.util
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zenoh
from pydantic import ValidationError

from services.bridge import BridgeConfig, BridgeNode
from services.graph import FEATURE_GRAPH, GraphConfig, build_node, load_graph
from shared.bus import query_health
from shared.devices.arm import ArmConnectionError
from shared.devices.kortex import (
    KortexArm,
    KortexConfig,
    actuator_feedback_to_si,
    sensor_twist_to_tool,
    tool_twist_to_kortex,
    tool_twist_to_sensor,
)
from shared.devices.kortex_socket import CARTESIAN_REFERENCE_FRAME_TOOL, SINGLE_LEVEL_SERVOING
from shared.kinematics import Gen3Kinematics, Gen3Parameters, rotation_vector
from shared.messages import (
    AppliedReason,
    AppliedTwist,
    Header,
    Health,
    JointState,
    SafetyStatus,
    ServiceState,
    TwistCommand,
)
from shared.pipeline.config import BusConfig
from shared.pipeline.node import NS, Emit
from shared.safety import SafetyMode, StopReason
from shared.sim.fake_kortex import FAKE_HOME_Q_DEG, FakeGen3
from tests.helpers import running, wait_until

ROOT = Path(__file__).resolve().parents[1]
REAL_ROBOT = ROOT / "config" / "real-robot.toml"
Q0 = np.radians(FAKE_HOME_Q_DEG)
RATE_HZ = 125.0


def rigid(rng: np.random.Generator, reach_m: float) -> np.ndarray:
    """A random rigid transform (a rotation from a random unit quaternion, an offset)."""
    w, x, y, z = (q := rng.normal(size=4)) / np.linalg.norm(q)
    T = np.eye(4)
    T[:3, :3] = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )
    T[:3, 3] = rng.uniform(-reach_m, reach_m, 3)
    return T


def rows(T: np.ndarray) -> tuple[tuple[float, ...], ...]:
    return tuple(map(tuple, T.tolist()))


# --- frames and units ----------------------------------------------------------------------------------


def test_units_at_the_kortex_edge() -> None:
    # Kortex reports actuator positions in [0, 360) deg: back to (-pi, pi] rad, velocities deg/s -> rad/s.
    q, q_dot = actuator_feedback_to_si(
        np.array([0.0, 90.0, 180.0, 270.0, 359.0, 45.0, 200.0]), np.full(7, 57.0)
    )
    np.testing.assert_allclose(np.degrees(q), [0.0, 90.0, 180.0, -90.0, -1.0, 45.0, -160.0], atol=1e-12)
    np.testing.assert_allclose(q_dot, np.full(7, math.radians(57.0)))
    linear, angular = tool_twist_to_kortex(np.array([0.01, -0.02, 0.003, math.pi / 180, 0.0, -math.pi / 2]))
    assert linear == (0.01, -0.02, 0.003)  # m/s as they are
    np.testing.assert_allclose(angular, (1.0, 0.0, -90.0))  # rad/s -> deg/s


def test_sensor_twist_to_tool_matches_finite_differences_of_poses() -> None:
    rng = np.random.default_rng(7)
    T_FT, T_TC = rigid(rng, 0.05), rigid(rng, 0.12)
    kin_T = Gen3Kinematics(Gen3Parameters(flange_to_sensor=rows(T_FT)))  # its "sensor" is the tool
    kin_C = Gen3Kinematics(Gen3Parameters(flange_to_sensor=rows(T_FT @ T_TC)))
    q = np.radians([10.0, 40.0, -20.0, 100.0, 15.0, 50.0, -30.0])

    def body_twist(kin: Gen3Kinematics, q_dot: np.ndarray, h: float = 1e-5) -> np.ndarray:
        """The frame's twist in itself, by central differences of its poses along q + s q_dot."""
        T0, Tp, Tm = (kin.sensor_pose(q + s * h * q_dot) for s in (0.0, 1.0, -1.0))
        R0 = T0[:3, :3]
        v = R0.T @ (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        w = (rotation_vector(R0.T @ Tp[:3, :3]) - rotation_vector(R0.T @ Tm[:3, :3])) / (2 * h)
        return np.r_[v, w]

    for _ in range(5):
        twist_C = rng.normal(size=6) * (0.02, 0.02, 0.02, 0.3, 0.3, 0.3)
        q_dot = np.linalg.pinv(kin_C.sensor_jacobian(q)) @ twist_C  # a motion giving C that twist
        np.testing.assert_allclose(body_twist(kin_C, q_dot), twist_C, atol=1e-8)
        expected_T = body_twist(kin_T, q_dot)
        np.testing.assert_allclose(sensor_twist_to_tool(twist_C, T_TC), expected_T, atol=1e-8)
        np.testing.assert_allclose(tool_twist_to_sensor(expected_T, T_TC), twist_C, atol=1e-8)
        # The lever arm matters: rotating both parts alone is wrong by about |p| |omega|.
        R = T_TC[:3, :3]
        rotated_only = np.r_[R @ twist_C[:3], R @ twist_C[3:]]
        assert np.abs(rotated_only - expected_T).max() > 1e-3


# --- a bridge on a fake Gen3, driven by hand --------------------------------------------------------


RIG = "rig-controller"  # the controller's session the rig's bridge binds to


class Rig:
    """A BridgeNode with a KortexArm on a FakeGen3, all on the test's clock ``t`` [s]."""

    def __init__(self, **kortex: object) -> None:
        self.t = 0.0
        settings = {"client": "fake", "connection_inactivity_timeout_s": 0.2, **kortex}
        self.kortex = KortexConfig.model_validate(settings)
        self.config = BridgeConfig(arm="kortex", kortex=self.kortex, reconnect_s=0.2, rate_hz=RATE_HZ)
        self.fake = FakeGen3.at(Q0, self.kortex.T_FT, clock=lambda: self.t)
        self.arm = KortexArm(self.kortex, self.config.bounds, self.fake.api)
        # resume "auto": a RUNNING status releases a stop (the latch's own rules: test_command_gate.py)
        self.node = BridgeNode(self.config, self.arm, resume="auto")
        self.kinematics = self.kortex.kinematics()
        self.emitted: list[tuple[float, Emit]] = []
        self.seq = 0
        self.tick_index = 0

    def _ns(self, t: float) -> int:
        self.t = t
        return round(t * NS)

    def _keep(self, t: float, emits: list[Emit]) -> list[Emit]:
        self.emitted += [(t, e) for e in emits]
        return emits

    def start(self) -> None:
        self._keep(0.0, self.node.start(0))
        self._keep(0.0, self.node.on_sessions("controller", {RIG: 1}, 0))
        self._keep(0.0, self.node.on_graph_ready(0))

    def command(self, t: float, twist: object) -> list[Emit]:
        ns = self._ns(t)
        self.seq += 1
        header = Header(stamp_ns=ns, seq=self.seq, sender=RIG, epoch=1)
        message = TwistCommand(header=header, twist=np.asarray(twist, dtype=float))
        return self._keep(t, self.node.on_input("twist", message, ns))

    def safety(self, t: float, mode: SafetyMode) -> list[Emit]:
        ns = self._ns(t)
        reason = StopReason.NO_CONTACT if mode is SafetyMode.STOPPED else None
        self.seq += 1
        header = Header(stamp_ns=ns, seq=self.seq, sender=RIG, epoch=1)
        status = SafetyStatus(header=header, mode=mode, reason=reason, since_ns=ns)
        return self._keep(t, self.node.on_input("safety", status, ns))

    def run(self, until: float, twist: object = None, every_s: float = 0.04) -> None:
        """Timer ticks on the bridge's grid up to ``until``, a command every ``every_s`` if given."""
        next_command = self.t
        while (t := self.tick_index / RATE_HZ) <= until + 1e-12:
            if twist is not None and t >= next_command - 1e-12:
                self.command(t, twist)
                next_command = t + every_s
            self._keep(t, self.node.on_timer(self._ns(t)))
            self.tick_index += 1

    def applied(self, reason: AppliedReason | None = None, after: float = -1.0) -> list[AppliedTwist]:
        return [
            e.message
            for t, e in self.emitted
            if e.stream == "applied_twist" and t > after and (reason is None or e.message.reason is reason)
        ]

    def joint_states(self, after: float) -> list[JointState]:
        return [e.message for t, e in self.emitted if e.stream == "joint_state" and t > after]

    def sensor_position(self) -> np.ndarray:
        return self.kinematics.sensor_pose(self.fake.arm.q)[:3, 3]

    def health(self) -> tuple[ServiceState, dict[str, object], list[str]]:
        return self.node.health_state(), self.node.health_details(), self.node.errors


FORWARD = (0.01, 0.0, 0.0, 0.0, 0.0, 0.1)  # along the contour, turning a little


def test_connect_opens_a_session_in_single_level_servoing_and_holds_still() -> None:
    rig = Rig(session_inactivity_timeout_s=20.0, connection_inactivity_timeout_s=0.5)
    rig.start()
    names = [c.name for c in rig.fake.calls]
    assert names == [
        "TCPTransport.connect",
        "SessionManager.CreateSession",
        "Base.SetServoingMode",
        "Base.Stop",
        "BaseCyclic.RefreshFeedback",
        "BaseCyclic.RefreshFeedback",  # the first joint state
    ]
    assert rig.fake.calls[0].args == ("192.168.1.10", 10000)
    assert rig.fake.session_timeouts_ms == (20000, 500)  # Kortex takes ms
    assert rig.fake.servoing_mode == SINGLE_LEVEL_SERVOING
    assert rig.health()[0] is ServiceState.READY
    np.testing.assert_allclose(rig.joint_states(-1.0)[0].q, Q0, atol=1e-9)


def test_a_robot_that_cannot_be_reached_is_a_clear_degraded_state_and_retried() -> None:
    rig = Rig(port=10001)  # nothing listens there
    rig.start()
    state, details, errors = rig.health()
    assert state is ServiceState.DEGRADED and not details["connected"]
    assert "cannot connect to the Gen3 at 192.168.1.10:10001" in str(details["arm_fault"])
    assert "ConnectionRefusedError" in errors[-1]
    rig.run(0.5)
    assert rig.fake.count("TCPTransport.connect") == 3  # at 0, 0.2 and 0.4 s
    assert not rig.joint_states(-1.0)  # no feedback, no joint state
    bad = Rig(password="wrong")
    bad.start()
    assert "wrong user name or password" in str(bad.health()[1]["arm_fault"])


def test_twists_go_out_in_the_tool_frame_in_m_per_s_and_deg_per_s() -> None:
    rng = np.random.default_rng(3)
    T_TC = rigid(rng, 0.08)
    rig = Rig(sensor_in_tool=rows(T_TC), max_tool_speed_mps=0.5, max_tool_angular_speed_deg_s=90.0)
    rig.start()
    twist_C = np.array([0.01, -0.02, 0.005, 0.0, 0.05, -0.3])
    (applied,) = [e.message for e in rig.command(0.01, twist_C)]
    assert applied.reason is AppliedReason.COMMAND
    call = rig.fake.calls[-1]
    assert call.name == "Base.SendTwistCommand" and call.ok
    frame, linear, angular_deg_s = call.args
    assert frame == CARTESIAN_REFERENCE_FRAME_TOOL
    expected = sensor_twist_to_tool(twist_C, T_TC)
    np.testing.assert_allclose(linear, expected[:3], atol=1e-12)
    np.testing.assert_allclose(angular_deg_s, np.degrees(expected[3:]), atol=1e-9)


def test_twists_are_clamped_to_the_bounds_then_to_the_tool_speed_limits() -> None:
    rig = Rig(max_tool_speed_mps=0.03, max_tool_angular_speed_deg_s=10.0)
    rig.start()
    # v_z beyond the bounds (0.01 m/s) and roll (held at 0): clamped, reported as such.
    (applied,) = [e.message for e in rig.command(0.01, (0.02, 0.0, 0.05, 0.3, 0.0, 0.0))]
    assert applied.reason is AppliedReason.CLAMPED
    np.testing.assert_allclose(applied.twist, (0.02, 0.0, 0.01, 0.0, 0.0, 0.0))
    _, linear, _ = rig.fake.calls[-1].args
    np.testing.assert_allclose(linear, (0.02, 0.0, 0.01))  # C and T parallel here, no rotation
    # A fast turn: the tool's angular speed is held to 10 deg/s, the whole twist scaled with it.
    (applied,) = [e.message for e in rig.command(0.02, (0.01, 0.0, 0.0, 0.0, 0.0, 1.0))]
    _, linear, angular_deg_s = rig.fake.calls[-1].args
    assert np.linalg.norm(angular_deg_s) == pytest.approx(10.0)
    scale = math.radians(10.0) / 1.0
    np.testing.assert_allclose(applied.twist, np.array([0.01, 0, 0, 0, 0, 1.0]) * scale, atol=1e-12)
    assert applied.reason is AppliedReason.CLAMPED
    np.testing.assert_allclose(rig.fake.tool_twist(), sensor_twist_to_tool(applied.twist, rig.kortex.T_TC))


def test_every_call_is_recorded_with_its_outcome() -> None:
    rig = Rig()
    rig.start()
    rig.run(0.1, FORWARD)
    rig.node.close()
    counts = {name: rig.fake.count(name) for name in {c.name for c in rig.fake.calls}}
    assert counts["Base.SendTwistCommand"] == 3  # at 0, 0.04, 0.08 s
    assert counts["BaseCyclic.RefreshFeedback"] == 1 + 1 + 13  # connect, start, 13 ticks
    assert all(c.ok for c in rig.fake.calls)
    assert [c.t for c in rig.fake.calls] == sorted(c.t for c in rig.fake.calls)


def test_the_deadman_stops_the_arm_with_base_stop() -> None:
    rig = Rig()
    rig.start()
    rig.run(0.2, FORWARD)
    assert np.any(rig.fake.tool_twist() != 0.0)
    stops = rig.fake.count("Base.Stop")
    last = rig.t
    rig.run(last + 0.2)  # commands stop
    (deadman,) = rig.applied(AppliedReason.DEADMAN)
    assert np.all(deadman.twist == 0.0)
    assert rig.fake.count("Base.Stop") == stops + 1
    assert np.all(rig.fake.tool_twist() == 0.0)
    assert rig.node.deadman_stops == 1


def test_a_safety_stop_stops_the_arm_and_blocks_motion_until_running() -> None:
    rig = Rig()
    rig.start()
    rig.run(0.2, FORWARD)
    stops = rig.fake.count("Base.Stop")
    (applied,) = [e.message for e in rig.safety(rig.t, SafetyMode.STOPPED)]
    assert applied.reason is AppliedReason.STOPPED and np.all(applied.twist == 0.0)
    assert rig.fake.count("Base.Stop") == stops + 1
    assert np.all(rig.fake.tool_twist() == 0.0)
    sent = rig.fake.count("Base.SendTwistCommand")
    (refused,) = [e.message for e in rig.command(rig.t + 0.01, FORWARD)]  # a late twist: not sent
    assert refused.reason is AppliedReason.STOPPED
    assert rig.fake.count("Base.SendTwistCommand") == sent
    rig.safety(rig.t + 0.02, SafetyMode.STOPPED)  # still stopped: no second stop needed
    assert rig.node.safety_stops == 1
    rig.safety(rig.t + 0.03, SafetyMode.RUNNING)
    (moved,) = [e.message for e in rig.command(rig.t + 0.04, FORWARD)]
    assert moved.reason is AppliedReason.COMMAND and np.any(rig.fake.tool_twist() != 0.0)


def test_shutdown_stops_the_arm_and_closes_the_session() -> None:
    rig = Rig()
    rig.start()
    rig.run(0.1, FORWARD)
    n = len(rig.fake.calls)
    rig.node.close()
    assert [c.name for c in rig.fake.calls[n:]] == [
        "Base.Stop",
        "SessionManager.CloseSession",
        "TCPTransport.disconnect",
    ]
    assert np.all(rig.fake.tool_twist() == 0.0) and not rig.fake.session_open
    rig.node.close()  # idempotent, and never raises
    assert len(rig.fake.calls) == n + 3


def test_an_api_error_stops_the_arm_reports_and_recovers_without_moving() -> None:
    rig = Rig()
    rig.start()
    rig.run(0.2, FORWARD)
    rig.fake.fail("Base.SendTwistCommand", text="the arm is in fault")
    (applied,) = [e.message for e in rig.command(0.21, FORWARD)]
    assert applied.reason is AppliedReason.STOPPED
    failed = rig.fake.calls[-4:]
    assert [c.name for c in failed] == [
        "Base.SendTwistCommand",
        "Base.Stop",
        "SessionManager.CloseSession",
        "TCPTransport.disconnect",
    ]
    assert not failed[0].ok and failed[1].ok
    assert np.all(rig.fake.tool_twist() == 0.0)
    state, details, errors = rig.health()
    assert state is ServiceState.DEGRADED and details["connected"] is False
    assert "Base.SendTwistCommand" in str(details["arm_fault"]) and "the arm is in fault" in errors[-1]
    # Commands while disconnected reach nothing; after reconnect_s it is back, holding still.
    sent = rig.fake.count("Base.SendTwistCommand")
    assert rig.command(0.3, FORWARD)[0].message.reason is AppliedReason.STOPPED
    rig.run(0.5)
    assert rig.fake.count("Base.SendTwistCommand") == sent
    assert rig.node.connected and rig.node.reconnects == 1 and rig.health()[0] is ServiceState.READY
    q = rig.fake.arm.q
    rig.run(0.6)
    np.testing.assert_array_equal(rig.fake.arm.q, q)  # no motion until commands resume
    rig.run(0.8, FORWARD)
    assert np.any(rig.fake.arm.q != q)


def test_the_workspace_box_stops_the_arm_before_the_sensor_leaves_it() -> None:
    p0 = Rig().sensor_position()
    floor = p0[2] - 0.01  # 1 cm below the sensor, which points down (C's z is B's -z here)
    rig = Rig(workspace_min_m=(0.2, -0.3, floor), workspace_max_m=(0.8, 0.3, 0.6), lookahead_s=0.25)
    rig.start()
    lowest = p0[2]
    down = (0.0, 0.0, 0.01, 0.0, 0.0, 0.0)  # pressing at 1 cm/s
    t = 0.0
    while rig.node.refusal is None and t < 3.0:
        t += 0.1
        rig.run(t, down)
        lowest = min(lowest, rig.sensor_position()[2])
    assert rig.node.refusal is not None and "workspace" in rig.node.refusal and "along z" in rig.node.refusal
    assert lowest >= floor  # stopped before it left
    assert lowest < floor + 0.01 * 0.25 + 0.01 / RATE_HZ + 1e-4  # and not long before
    assert np.all(rig.fake.tool_twist() == 0.0)
    assert rig.applied(AppliedReason.STOPPED)
    state, details, _ = rig.health()
    assert state is ServiceState.DEGRADED and details["refusals"] >= 1
    # Further down is refused outright, no twist sent; back up is accepted.
    sent = rig.fake.count("Base.SendTwistCommand")
    assert rig.command(t + 0.01, down)[0].message.reason is AppliedReason.STOPPED
    assert rig.fake.count("Base.SendTwistCommand") == sent
    assert rig.command(t + 0.02, (0.0, 0.0, -0.01, 0.0, 0.0, 0.0))[0].message.reason is AppliedReason.COMMAND
    assert rig.health()[0] is ServiceState.READY


def test_a_twist_toward_a_joint_limit_is_refused() -> None:
    q4 = math.degrees(Q0[3] - 2 * math.pi) if Q0[3] > math.pi else math.degrees(Q0[3])
    lower = [-math.inf, -128.9, -math.inf, q4 - 0.5, -math.inf, -120.3, -math.inf]
    upper = [math.inf, 128.9, math.inf, q4 + 0.5, math.inf, 120.3, math.inf]
    rig = Rig(joint_lower_deg=lower, joint_upper_deg=upper, joint_margin_deg=0.0)
    rig.start()
    # Reaching forward (C's y is B's x here) bends the elbow, joint 4, by about 0.9 deg in 0.25 s.
    (applied,) = [e.message for e in rig.command(0.01, (0.0, 0.02, 0.0, 0.0, 0.0, 0.0))]
    assert applied.reason is AppliedReason.STOPPED
    assert "joint limit: joint 4" in str(rig.node.refusal)
    assert rig.fake.count("Base.SendTwistCommand") == 0


def test_a_dropped_connection_stops_reports_and_recovers() -> None:
    rig = Rig(connection_inactivity_timeout_s=0.2)
    rig.start()
    rig.run(0.3, FORWARD)
    rig.fake.drop_connection()
    dropped_at = rig.t
    rig.run(dropped_at + 0.05, FORWARD)
    after = [c for c in rig.fake.calls if c.t > dropped_at]
    assert after[0].name in ("Base.SendTwistCommand", "BaseCyclic.RefreshFeedback") and not after[0].ok
    assert after[1].name == "Base.Stop" and not after[1].ok  # tried; the network is gone
    state, details, _ = rig.health()
    assert state is ServiceState.DEGRADED
    assert "connection to the robot is lost" in str(details["arm_fault"])
    assert rig.applied(AppliedReason.STOPPED, after=dropped_at)
    assert not rig.joint_states(after=dropped_at)
    # The robot's own backstop: its session times out and it stops, within the inactivity timeout.
    rig.run(dropped_at + 0.5)
    assert rig.fake.inactivity_stops == 1 and np.all(rig.fake.arm.commanded_twist == 0.0)
    assert rig.fake.count("TCPTransport.connect", ok=False) >= 2  # retried, every reconnect_s
    rig.fake.restore_connection()
    back = rig.t
    rig.run(back + 0.3)
    assert rig.node.connected and rig.health()[0] is ServiceState.READY and rig.node.reconnects == 1
    assert rig.joint_states(after=back)
    assert np.all(rig.fake.tool_twist() == 0.0)  # holding still until commands resume
    rig.run(rig.t + 0.1, FORWARD)
    assert np.any(rig.fake.tool_twist() != 0.0)


@pytest.mark.parametrize("how", ["frozen feedback", "hanging calls"])
def test_a_stall_stops_reports_and_recovers(how: str) -> None:
    rig = Rig(stall_s=0.1, rpc_timeout_s=0.05)
    rig.start()
    rig.run(0.3, FORWARD)
    rig.fake.stall(feedback=how == "frozen feedback", hang=how == "hanging calls")
    stalled_at = rig.t
    rig.run(stalled_at + 0.3, FORWARD)
    state, details, _ = rig.health()
    assert state is ServiceState.DEGRADED and details["connected"] is False
    if how == "frozen feedback":
        assert "feedback stalled" in str(details["arm_fault"])
        # Detected within stall_s and a tick, and Base.Stop went through.
        stop = next(c for c in rig.fake.calls if c.t > stalled_at and c.name == "Base.Stop")
        assert stop.ok and stop.t <= stalled_at + 0.1 + 2 / RATE_HZ
        assert np.all(rig.fake.arm.commanded_twist == 0.0)
    else:
        assert "timed out" in str(details["arm_fault"])
        stop = next(c for c in rig.fake.calls if c.t > stalled_at and c.name == "Base.Stop")
        assert not stop.ok and "TimeoutError" in stop.outcome  # tried; the robot does not answer
        rig.run(rig.t + 0.3)
        assert rig.fake.inactivity_stops == 1 and np.all(rig.fake.arm.commanded_twist == 0.0)
    assert rig.applied(AppliedReason.STOPPED, after=stalled_at)
    rig.fake.unstall()
    back = rig.t
    rig.run(back + 0.3)
    assert rig.node.connected and rig.health()[0] is ServiceState.READY
    assert np.all(rig.fake.tool_twist() == 0.0)
    rig.run(rig.t + 0.5, FORWARD)
    assert np.any(rig.fake.tool_twist() != 0.0) and rig.node.connected  # and no false stall


# --- the graph on the fake --------------------------------------------------------------------------


def fake_kortex_graph() -> GraphConfig:
    data = load_graph(FEATURE_GRAPH).with_changes(scenario="straight-edge").model_dump(mode="json")
    data["bridge"]["arm"] = "kortex"
    data["bridge"]["kortex"] = {"client": "fake", "workspace_min_m": [0.2, -0.4, 0.0]}
    return GraphConfig.model_validate(data)


def test_the_pipeline_follows_the_contour_on_the_fake_gen3_as_on_the_simulated_arm() -> None:
    from services.tools.run import SimTrial

    def follow(graph: GraphConfig, fake: bool) -> tuple[SimTrial, BridgeNode, list[SafetyStatus]]:
        trial = SimTrial(graph)
        bridge = trial.nodes["bridge"]
        assert isinstance(bridge, BridgeNode)
        assert isinstance(bridge.arm, KortexArm) is fake  # built as `vbt run` builds it
        safety: list[SafetyStatus] = []
        trial.executor.tap(lambda stream, m, t: safety.append(m) if stream == "controller/safety" else None)
        trial.run(until_s=4.0)
        trial.close()
        return trial, bridge, safety

    baseline, _, _ = follow(load_graph(FEATURE_GRAPH).with_changes(scenario="straight-edge"), fake=False)
    trial, bridge, safety = follow(fake_kortex_graph(), fake=True)
    assert isinstance(bridge.arm, KortexArm)
    fake_calls = bridge.arm.api_factory.__self__.calls  # the fake robot's record (a bound method's)
    reads = [c.t for c in fake_calls if c.name == "BaseCyclic.RefreshFeedback"]
    per_second = [sum(k <= t < k + 1 for t in reads) for k in range(4)]
    progress, expected = trial.referee.progress, baseline.referee.progress
    print(
        f"RefreshFeedback per simulated second: {per_second}; "
        f"progress {progress:.4f} m (sim arm {expected:.4f})"
    )
    assert min(per_second) >= 100
    assert bridge.feedback_hz() == pytest.approx(RATE_HZ, rel=1e-6)
    assert [c.name for c in fake_calls[-3:]] == [
        "Base.Stop",
        "SessionManager.CloseSession",
        "TCPTransport.disconnect",
    ]
    assert sum(c.name == "Base.SendTwistCommand" for c in fake_calls) > 150  # 50 Hz after contact
    assert all(c.ok for c in fake_calls)
    assert bridge.refusals == 0 and bridge.arm_faults == 0
    assert sum(s.mode is SafetyMode.RUNNING for s in safety) > 0.5 * len(safety)
    assert not [s for s in safety if s.mode is SafetyMode.STOPPED]
    # The loop closed through the tool-frame twists as well as through the simulated arm's own.
    assert progress == pytest.approx(expected, rel=0.2) and progress > 0.005


def test_over_zenoh_the_bridge_health_says_when_the_fake_gen3_is_lost_and_back(
    bus: BusConfig, tool: zenoh.Session, robot: str
) -> None:
    data = load_graph(REAL_ROBOT).model_dump(mode="json")
    data["robot"] = robot
    data["bridge"]["kortex"]["client"] = "fake"  # the real-robot graph, no robot
    bridge = build_node("bridge", GraphConfig.model_validate(data))
    assert isinstance(bridge, BridgeNode) and isinstance(bridge.arm, KortexArm)
    fake = bridge.arm.api_factory.__self__

    def health() -> Health | None:
        return query_health(tool, robot, "bridge", timeout_s=10.0)

    def state_is(wanted: ServiceState) -> bool:
        answer = health()
        return answer is not None and answer.state is wanted

    with running([bridge], robot, bus, ["bridge"], tool=tool):
        assert wait_until(lambda: state_is(ServiceState.READY), 20.0, 0.05)
        fake.drop_connection()
        assert wait_until(lambda: state_is(ServiceState.DEGRADED), 20.0, 0.05)
        answer = health()
        assert answer is not None and answer.details["connected"] is False
        assert "connection to the robot is lost" in str(answer.details["arm_fault"])
        fake.restore_connection()
        ok = wait_until(lambda: state_is(ServiceState.READY), 20.0, 0.05)
        assert ok, health().model_dump()
        answer = health()
        assert answer is not None and answer.details["reconnects"] == 1
    assert [c.name for c in fake.calls[-3:]] == [
        "Base.Stop",
        "SessionManager.CloseSession",
        "TCPTransport.disconnect",
    ]


# --- configuration ----------------------------------------------------------------------------------


def test_bad_kortex_settings_are_clear_errors() -> None:
    with pytest.raises(ValidationError, match="rotation"):
        KortexConfig(sensor_in_tool=((2.0, 0, 0, 0), (0, 1.0, 0, 0), (0, 0, 1.0, 0), (0, 0, 0, 1.0)))
    with pytest.raises(ValidationError, match="workspace_min_m"):
        KortexConfig(workspace_min_m=(0.5, 0.0, 0.0), workspace_max_m=(0.4, 0.3, 0.3))
    with pytest.raises(ValidationError, match="address"):
        KortexConfig(address="192.168.1.10:10000")
    with pytest.raises(ValidationError, match="100 Hz or more"):
        BridgeConfig(arm="kortex", rate_hz=50.0)
    with pytest.raises(ValidationError, match="extra"):
        KortexConfig.model_validate({"adress": "192.168.1.10"})
    with pytest.raises(ArmConnectionError, match="not connected"):
        Rig().arm.read(0.0)


def test_the_real_robot_graph_loads_without_a_simulation() -> None:
    graph = load_graph(REAL_ROBOT)
    assert graph.simulation is None and graph.bridge.arm == "kortex"
    assert graph.bridge.kortex.client == "kortex_api"
    assert graph.controller.safety.resume == "on_request"
    assert graph.sensor.source == "gelsight" and "logger" in graph.nodes
    sim_bounds = BridgeConfig().bounds
    upper, sim_upper = np.abs(graph.bridge.bounds.upper_array), np.abs(sim_bounds.upper_array)
    assert np.all(upper <= 0.5 * sim_upper) and upper[0] <= 0.05 * sim_upper[0]  # forward: 1/50
    assert graph.vmax_mps() <= 0.02


@pytest.mark.skipif(importlib.util.find_spec("kortex_api") is not None, reason="kortex_api is installed")
def test_the_real_robot_bridge_without_kortex_api_is_one_clear_line() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "services.cli", "service", "bridge", "--config", str(REAL_ROBOT)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert "kortex_api" in lines[0] and "pip install kortex_api-" in lines[0]


def test_a_stopped_controllers_repeated_status_keeps_the_operators_resume() -> None:
    # on_request: the controller is lost, a new one comes up STOPPED and says so at every step;
    # the operator's resume, made while it still does, must count when it goes RUNNING.
    rig = Rig()
    rig.node.latch.resume = "on_request"
    rig.start()
    rig.run(0.2, FORWARD)
    rig.node.on_sessions("controller", {}, rig._ns(rig.t + 0.01))
    assert rig.node.latch.latched and rig.node.latch.reason.value == "controller_lost"
    rig.node.on_sessions("controller", {"new": 2}, rig._ns(rig.t + 0.01))
    seq = iter(range(1, 100))

    def status(mode: SafetyMode) -> None:
        ns = rig._ns(rig.t + 0.02)
        reason = StopReason.NO_CONTACT if mode is SafetyMode.STOPPED else None
        header = Header(stamp_ns=ns, seq=next(seq), sender="new", epoch=2)
        rig.node.on_input("safety", SafetyStatus(header=header, mode=mode, reason=reason, since_ns=ns), ns)

    for _ in range(5):
        status(SafetyMode.STOPPED)
    rig.node.on_request("resume", rig._ns(rig.t + 0.01))
    for _ in range(3):
        status(SafetyMode.STOPPED)  # still stopped after the request
    assert rig.node.latch.latched
    status(SafetyMode.RUNNING)
    assert not rig.node.latch.latched


def test_a_controller_replaced_in_one_change_is_latched_and_bound_anew() -> None:
    rig = Rig()
    rig.start()
    rig.run(0.2, FORWARD)
    rig.node.on_sessions("controller", {"successor": 2}, rig._ns(rig.t + 0.01))  # gone and back at once
    assert rig.node.latch.latched and rig.node.latch.reason.value == "controller_lost"
    assert rig.node.gate.binding is not None and rig.node.gate.binding.sender == "successor"
    rig.node.on_sessions("controller", {"older": 1}, rig._ns(rig.t + 0.01))  # an earlier epoch: never
    assert rig.node.gate.binding is None
