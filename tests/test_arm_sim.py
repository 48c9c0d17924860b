"""The kinematic Gen3 simulation: held twists, pushes, limits, stopping, input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.kinematics import N_JOINTS, Gen3Kinematics, Gen3Parameters, rotation_vector, wrap_joint_angles
from shared.kinematics_codegen import SensorKinematics
from shared.messages import MAX_JOINT_ANGLE, Header, JointState
from shared.sim.arm_sim import ArmSimConfig, Push, SimulatedArm, SimulatedGen3

HOME = np.deg2rad([0.0, 15.0, 180.0, -130.0, 0.0, 55.0, 90.0])


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _se3_exp(twist: np.ndarray) -> np.ndarray:
    """exp of a body twist (v, w) held for unit time: the screw motion it produces."""
    v, w = np.asarray(twist[:3], float), np.asarray(twist[3:], float)
    theta = float(np.linalg.norm(w))
    W = _skew(w)
    if theta < 1e-12:
        R, V = np.eye(3) + W, np.eye(3) + 0.5 * W
    else:
        a = math.sin(theta) / theta
        b = (1.0 - math.cos(theta)) / theta**2
        c = (theta - math.sin(theta)) / theta**3
        R, V = np.eye(3) + a * W + b * W @ W, np.eye(3) + b * W + c * W @ W
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, V @ v
    return T


@pytest.fixture(scope="module")
def kin() -> Gen3Kinematics:
    return Gen3Kinematics()


@pytest.fixture(scope="module")
def q_contour(kin: Gen3Kinematics) -> np.ndarray:
    """A contour-following configuration: sensor pointing down, 0.5 m in front, 0.3 m high."""
    target = np.eye(4)
    target[:3, :3] = np.diag([1.0, -1.0, -1.0])  # x_C = x_B, z_C = -z_B
    target[:3, 3] = [0.5, 0.0, 0.3]
    return kin.inverse_kinematics(target, HOME)


def _pose_errors(T: np.ndarray, T_expected: np.ndarray) -> tuple[float, float]:
    position = float(np.linalg.norm(T[:3, 3] - T_expected[:3, 3]))
    orientation = float(np.linalg.norm(rotation_vector(T_expected[:3, :3].T @ T[:3, :3])))
    return position, orientation


def test_constant_twist_along_x_moves_the_sensor_along_its_own_x(
    kin: Gen3Kinematics, q_contour: np.ndarray
) -> None:
    arm = SimulatedArm(kin, q_contour)
    T0 = arm.sensor_pose()
    arm.command_twist(np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0]))
    arm.step(1.0)
    assert arm.t == 1.0
    T1 = arm.sensor_pose()
    expected = T0[:3, 3] + 0.01 * T0[:3, 0]
    np.testing.assert_allclose(T1[:3, 3], expected, atol=1e-4)
    position, orientation = _pose_errors(T1, T0 @ _se3_exp(np.array([0.01, 0, 0, 0, 0, 0])))
    assert position < 1e-5 and orientation < 1e-5


def test_rotation_about_the_camera_z_keeps_the_origin(kin: Gen3Kinematics, q_contour: np.ndarray) -> None:
    arm = SimulatedArm(kin, q_contour)
    T0 = arm.sensor_pose()
    arm.command_twist(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5]))
    for k in range(1, 11):  # in ten calls, as a controller would
        arm.step(0.1 * k)
    T1 = arm.sensor_pose()
    np.testing.assert_allclose(T1[:3, 3], T0[:3, 3], atol=1e-4)
    relative = T0[:3, :3].T @ T1[:3, :3]
    np.testing.assert_allclose(rotation_vector(relative), [0.0, 0.0, 0.5], atol=1e-4)


@pytest.mark.parametrize(
    "twist",
    [[0.0, 0.05, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.1, 0.0], [0.05, 0.02, 0.005, 0, 0.05, 0.3]],
)
def test_general_twist_follows_the_screw_motion(
    kin: Gen3Kinematics, q_contour: np.ndarray, twist: list[float]
) -> None:
    arm = SimulatedArm(kin, q_contour, ArmSimConfig(rate_hz=250.0))
    T0 = arm.sensor_pose()
    arm.command_twist(np.array(twist))
    arm.step(1.0)
    position, orientation = _pose_errors(arm.sensor_pose(), T0 @ _se3_exp(np.array(twist)))
    assert position < 1e-4 and orientation < 1e-4


def test_push_displaces_the_sensor_in_the_base_frame(kin: Gen3Kinematics, q_contour: np.ndarray) -> None:
    velocity = (0.0, 0.02, -0.01)
    push = Push(start_s=0.2003, duration_s=0.5, velocity=velocity)  # off the internal step grid
    arm = SimulatedArm(kin, q_contour, ArmSimConfig(pushes=(push,)))
    T0 = arm.sensor_pose()
    arm.step(0.2)
    np.testing.assert_allclose(arm.sensor_pose(), T0, atol=1e-12)  # nothing before the push
    arm.step(0.45)
    arm.step(1.0)
    T1 = arm.sensor_pose()
    np.testing.assert_allclose(T1[:3, 3], T0[:3, 3] + 0.5 * np.array(velocity), atol=1e-5)
    assert np.linalg.norm(rotation_vector(T0[:3, :3].T @ T1[:3, :3])) < 1e-5
    np.testing.assert_allclose(arm.q_dot, 0.0, atol=1e-15)  # over


def test_push_adds_to_the_command(kin: Gen3Kinematics, q_contour: np.ndarray) -> None:
    push = Push(start_s=0.0, duration_s=1.0, velocity=(0.0, 0.0, 0.01))
    arm = SimulatedArm(kin, q_contour, ArmSimConfig(pushes=(push,)))
    T0 = arm.sensor_pose()
    arm.command_twist(np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0]))
    arm.step(1.0)
    expected = T0[:3, 3] + 0.01 * T0[:3, 0] + np.array([0.0, 0.0, 0.01])
    np.testing.assert_allclose(arm.sensor_pose()[:3, 3], expected, atol=1e-5)


@pytest.mark.parametrize(("joint", "direction"), [(1, 1.0), (3, -1.0), (5, 1.0)])
def test_joint_limits_are_respected(
    kin: Gen3Kinematics, q_contour: np.ndarray, joint: int, direction: float
) -> None:
    lo, hi = kin.params.lower, kin.params.upper
    arm = SimulatedArm(kin, q_contour)
    e = np.zeros(N_JOINTS)
    e[joint] = direction
    arm.command_twist(kin.sensor_jacobian(q_contour) @ e)  # mostly drives this joint toward its limit
    for k in range(1, 151):
        arm.step(0.02 * k)
        q = arm.q
        assert np.all(q >= lo) and np.all(q <= hi)
    limit = hi[joint] if direction > 0 else lo[joint]
    assert arm.q[joint] == limit
    assert arm.q_dot[joint] == 0.0


def test_velocity_limits_are_respected(kin: Gen3Kinematics, q_contour: np.ndarray) -> None:
    arm = SimulatedArm(kin, q_contour)
    arm.command_twist(np.array([2.0, -1.0, 0.5, 0.0, 1.0, 3.0]))
    for k in range(1, 21):
        arm.step(0.01 * k)
        assert np.all(np.abs(arm.q_dot) <= kin.params.q_dot_max * (1 + 1e-12))
    assert np.max(np.abs(arm.q_dot) / kin.params.q_dot_max) == pytest.approx(1.0)


def test_stop_holds_still(kin: Gen3Kinematics, q_contour: np.ndarray) -> None:
    arm = SimulatedArm(kin, q_contour, t0=10.0)
    arm.command_twist(np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.2]))
    arm.step(10.5)
    arm.stop()
    np.testing.assert_array_equal(arm.commanded_twist, np.zeros(6))
    q_stopped, T_stopped = arm.q, arm.sensor_pose()
    arm.step(12.0)
    np.testing.assert_array_equal(arm.q, q_stopped)
    np.testing.assert_array_equal(arm.sensor_pose(), T_stopped)
    np.testing.assert_array_equal(arm.q_dot, np.zeros(N_JOINTS))
    assert arm.t == 12.0


def test_state_accessors_return_copies(kin: Gen3Kinematics, q_contour: np.ndarray) -> None:
    arm = SimulatedArm(kin, q_contour)
    q = arm.q
    q[:] = 0.0
    np.testing.assert_array_equal(arm.q, q_contour)
    arm.step(0.0)  # a zero-length step is fine
    assert arm.t == 0.0


def test_bad_inputs_raise(kin: Gen3Kinematics, q_contour: np.ndarray) -> None:
    arm = SimulatedArm(kin, q_contour, t0=1.0)
    for bad in (np.zeros(5), np.zeros((6, 1)), np.array([0, 0, np.nan, 0, 0, 0]), np.full(6, np.inf)):
        with pytest.raises(ValueError):
            arm.command_twist(bad)
    with pytest.raises(ValueError):
        arm.step(0.5)  # back in time
    with pytest.raises(ValueError):
        arm.step(math.nan)
    q_out = q_contour.copy()
    q_out[1] = 3.0  # beyond joint 2's limit
    with pytest.raises(ValueError):
        SimulatedArm(kin, q_out)
    with pytest.raises(ValueError):
        SimulatedArm(kin, np.zeros(6))
    with pytest.raises(ValueError):
        ArmSimConfig(rate_hz=100.0)
    with pytest.raises(ValueError):
        ArmSimConfig(damping=-1.0)
    with pytest.raises(ValueError):
        Push(start_s=0.0, duration_s=-1.0, velocity=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError):
        Push(start_s=0.0, duration_s=1.0, velocity=(0.0, math.nan, 0.0))


def _twin_runs(
    kin: Gen3Kinematics, q0: np.ndarray, config: ArmSimConfig
) -> tuple[SimulatedArm, SimulatedArm]:
    """The same commands to the compiled arm and to the numpy one, both returned at the end."""
    arms = (SimulatedArm(kin, q0, config), SimulatedArm(kin, q0, config, compiled=False))
    if not arms[0].compiled:
        pytest.skip("no C compiler: the compiled arm step is off")
    assert not arms[1].compiled
    rng = np.random.default_rng(3)
    for k in range(1, 31):
        twist = rng.normal(0.0, [0.02, 0.02, 0.01, 0.1, 0.1, 0.3])
        for arm in arms:
            arm.command_twist(twist)
            arm.step(0.0173 * k)  # not a multiple of the internal period: short last steps too
        np.testing.assert_allclose(arms[0].q, arms[1].q, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(arms[0].q_dot, arms[1].q_dot, rtol=0.0, atol=1e-10)
    return arms


def test_compiled_step_matches_numpy_with_a_push(kin: Gen3Kinematics, q_contour: np.ndarray) -> None:
    push = Push(start_s=0.1, duration_s=0.2, velocity=(0.0, 0.02, -0.01))
    _twin_runs(kin, q_contour, ArmSimConfig(rate_hz=250.0, pushes=(push,)))


def test_compiled_step_matches_numpy_at_the_limits_and_another_mounting(q_contour: np.ndarray) -> None:
    tool = np.eye(4)
    tool[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # turned 90 degrees about z
    tool[:3, 3] = (0.01, -0.02, 0.08)
    kin = Gen3Kinematics(Gen3Parameters(flange_to_sensor=tuple(map(tuple, tool.tolist()))))
    q0 = q_contour.copy()
    q0[1] = kin.params.upper[1] - 1e-3  # a joint next to its limit
    compiled, reference = _twin_runs(kin, q0, ArmSimConfig(damping=1e-2))
    assert compiled.kinematics.params.flange_to_sensor != Gen3Parameters().flange_to_sensor
    np.testing.assert_allclose(compiled.sensor_pose(), reference.sensor_pose(), atol=1e-12)


def test_compiled_sensor_kinematics_match_numpy() -> None:
    """The simulator nodes' compiled sensor pose and twist equal Gen3Kinematics' to rounding, on
    random postures and another mounting; a vector that is not 7 joints gets numpy's error."""
    tool = np.eye(4)
    tool[:3, 3] = (0.01, -0.02, 0.08)
    for kin in (
        Gen3Kinematics(),
        Gen3Kinematics(Gen3Parameters(flange_to_sensor=tuple(map(tuple, tool.tolist())))),
    ):
        fast = SensorKinematics(kin)
        if not fast.compiled:
            pytest.skip("no C compiler: the compiled kinematics are off")
        rng = np.random.default_rng(8)
        for _ in range(20):
            q, q_dot = rng.uniform(-3.0, 3.0, N_JOINTS), rng.normal(0.0, 0.5, N_JOINTS)
            np.testing.assert_allclose(fast.sensor_pose(q), kin.sensor_pose(q), rtol=0.0, atol=1e-14)
            np.testing.assert_allclose(
                fast.sensor_twist(q, q_dot), kin.sensor_twist(q, q_dot), rtol=0.0, atol=1e-14
            )
        with pytest.raises(ValueError, match="shape"):
            fast.sensor_pose(np.zeros(6))
        with pytest.raises(ValueError, match="shape"):
            fast.sensor_twist(np.zeros(N_JOINTS), np.zeros(1))


def test_a_continuous_joint_that_turns_many_times_is_reported_within_a_half_turn(
    kin: Gen3Kinematics, q_contour: np.ndarray
) -> None:
    """Round a closed contour the sensor turns once a lap, and so does a continuous joint: 17 laps
    of a soak took it past a JointState's 100 rad, and the bridge could publish no joint state
    again. The simulated Gen3 reports the angles as a real one does, in (-pi, pi] (the same
    posture), and a joint state of them is valid."""
    arm = SimulatedArm(kin, q_contour)
    gen3 = SimulatedGen3(arm)
    gen3.begin(0.0)
    gen3.send_twist(0.0, np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.8]))  # its turn rate bound
    t = 0.0
    for t in np.arange(0.5, 150.0, 0.5):  # about 19 turns
        q, q_dot = gen3.read(float(t))
        assert np.all(q > -math.pi) and np.all(q <= math.pi), q
        JointState(header=Header(stamp_ns=1), q=q, q_dot=q_dot)
    assert np.max(np.abs(arm.q)) > MAX_JOINT_ANGLE  # the integrated angle did wind up
    np.testing.assert_allclose(kin.sensor_pose(gen3.read(t)[0]), arm.sensor_pose(), atol=1e-9)
    np.testing.assert_allclose(
        wrap_joint_angles(np.array([math.pi, -math.pi, 3 * math.pi, 0.1])), [math.pi, math.pi, math.pi, 0.1]
    )
