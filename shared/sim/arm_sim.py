"""A kinematic Kinova Gen3 driven by sensor-twist commands, as Kortex's twist command drives it.

The simulated arm holds the last commanded twist of the sensor camera frame C (expressed in C) and
turns it into joint velocities at its internal rate: damped least squares on J_C(q), recomputed at
every internal step, plus any active push (an extra base-frame linear velocity of the sensor, e.g.
someone shoving the arm), then a uniform scaling to the joint velocity limits and clamping at the
joint position limits. No dynamics, no threads: the caller advances time explicitly with ``step``.

Each internal step is one call into a compiled C function of the whole midpoint step
(``shared/sim/arm_step.py``, ~5 us) where a C compiler is found, else the numpy code below
(~170 us), which stays the reference; the two agree to rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.devices.arm import Arm, ArmError
from shared.kinematics import (
    Gen3Kinematics,
    check_joint_vector,
    damped_least_squares,
    scale_to_velocity_limits,
    wrap_joint_angles,
)
from shared.sim.arm_step import ArmStep, joint_centering


@dataclass(frozen=True)
class Push:
    """A disturbance: the sensor gets an extra base-frame linear velocity [m/s] during a window."""

    start_s: float
    duration_s: float
    velocity: tuple[float, float, float]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_s) and math.isfinite(self.duration_s) and self.duration_s >= 0.0):
            raise ValueError(f"Push needs a finite start and a finite duration >= 0, got {self}")
        v = np.asarray(self.velocity, dtype=float)
        if v.shape != (3,) or not np.isfinite(v).all():
            raise ValueError(f"Push.velocity must be 3 finite numbers [m/s], got {self.velocity!r}")

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s


@dataclass(frozen=True)
class ArmSimConfig:
    """Internal integration rate [Hz] (>= 250), DLS damping (SI units), scheduled pushes, and the
    gain [1/s] that keeps the joints with position limits near the middle of their range in the
    Jacobian's null space (0: none).

    The Gen3 has seven joints for a six-axis twist: the minimum-norm solution alone lets the
    redundant motion drift, and on a closed contour (a full turn of the sensor) it drove joint 6 to
    its limit, where the arm no longer realises the twist. The centering motion
    ``q_dot_0 = -gain (q - middle) / half-range`` on the limited joints, projected onto the null
    space, does not move the sensor (to within the damping's leak); it acts only while a twist is
    commanded, so that a stopped arm holds still.
    """

    rate_hz: float = 500.0
    damping: float = 1e-3
    pushes: tuple[Push, ...] = ()
    centering_gain: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz >= 250.0):
            raise ValueError(f"rate_hz must be finite and >= 250, got {self.rate_hz}")
        if not (math.isfinite(self.damping) and self.damping >= 0.0):
            raise ValueError(f"damping must be finite and >= 0, got {self.damping}")
        if not (math.isfinite(self.centering_gain) and self.centering_gain >= 0.0):
            raise ValueError(f"centering_gain must be finite and >= 0, got {self.centering_gain}")
        if not all(isinstance(p, Push) for p in self.pushes):
            raise ValueError(f"pushes must be Push instances, got {self.pushes!r}")


class SimulatedArm:
    """Kinematic Gen3 integrating a held sensor-twist command from explicit time stamps [s]."""

    def __init__(
        self,
        kinematics: Gen3Kinematics,
        q0: np.ndarray,
        config: ArmSimConfig | None = None,
        t0: float = 0.0,
        compiled: bool = True,
    ) -> None:
        """``compiled``: integrate with the compiled step where there is one (False: numpy)."""
        self.kinematics = kinematics
        self.config = config = config or ArmSimConfig()
        q = check_joint_vector(q0, "q0").copy()
        params = kinematics.params
        self._lower, self._upper, self._q_dot_max = params.lower, params.upper, params.q_dot_max
        if np.any(q < self._lower) or np.any(q > self._upper):
            raise ValueError(f"q0 {q} is outside the joint limits [{self._lower}, {self._upper}]")
        if not math.isfinite(t0):
            raise ValueError(f"t0 must be finite, got {t0}")
        self._q = q
        self._q_dot = np.zeros_like(q)
        self._t = float(t0)
        self._twist = np.zeros(6)
        self._dt = 1.0 / config.rate_hz
        self._push_windows = [(p.start_s, p.end_s, np.asarray(p.velocity, float)) for p in config.pushes]
        # Window edges, so that internal steps never straddle the start or end of a push.
        self._edges = sorted({e for p in config.pushes for e in (p.start_s, p.end_s)})
        self._centering = joint_centering(params.lower, params.upper, config.centering_gain)
        self._compiled = ArmStep.build(params, config.damping, config.centering_gain) if compiled else None

    @property
    def compiled(self) -> bool:
        """Whether the internal steps run the compiled midpoint step (settable: False for numpy,
        as a benchmark compares the two; True where there is a compiled step)."""
        return self._compiled is not None

    @compiled.setter
    def compiled(self, on: bool) -> None:
        params, config = self.kinematics.params, self.config
        self._compiled = ArmStep.build(params, config.damping, config.centering_gain) if on else None

    # --- state ----------------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """Simulation time [s]."""
        return self._t

    @property
    def q(self) -> np.ndarray:
        """Joint positions [rad] (a copy)."""
        return self._q.copy()

    @property
    def q_dot(self) -> np.ndarray:
        """Joint velocities [rad/s] applied over the last internal step (a copy)."""
        return self._q_dot.copy()

    @property
    def commanded_twist(self) -> np.ndarray:
        """The held sensor-twist command in C (a copy)."""
        return self._twist.copy()

    def sensor_pose(self) -> np.ndarray:
        """T_BC (4 x 4) at the current joint positions."""
        return self.kinematics.sensor_pose(self._q)

    # --- commands -------------------------------------------------------------------------------

    def command_twist(self, twist_C: np.ndarray) -> None:
        """Hold a new sensor twist (v_x, v_y, v_z, w_x, w_y, w_z) in C [m/s, rad/s] from now on.

        Not clamped here (the controller bounds its twists); the joint velocity limits still apply.
        """
        twist = np.asarray(twist_C, dtype=float)
        if twist.shape != (6,):
            raise ValueError(f"twist_C must have shape (6,), got {twist.shape}")
        if not np.isfinite(twist).all():
            raise ValueError(f"twist_C must be finite, got {twist}")
        self._twist = twist.copy()

    def stop(self) -> None:
        """Zero the command (pushes, being external, still act)."""
        self._twist = np.zeros(6)

    # --- integration ----------------------------------------------------------------------------

    def _push_velocity(self, t_mid: float) -> np.ndarray | None:
        v = None
        for start, end, vel in self._push_windows:
            if start <= t_mid < end:
                v = vel if v is None else v + vel
        return v

    def _joint_velocity(self, q: np.ndarray, push: np.ndarray | None) -> np.ndarray:
        T, _, J_C = self.kinematics.sensor_pose_and_jacobians(q)
        twist = self._twist
        if push is not None:
            # DLS is equivariant under the orthogonal change of frame diag(R, R), so adding the
            # push rotated into C and solving once on J_C equals adding DLS(J_B) (push, 0).
            twist = twist.copy()
            twist[:3] += T[:3, :3].T @ push
        q_dot = damped_least_squares(J_C, twist, self.config.damping)
        # Centering only while a twist is commanded: a stopped arm holds still.
        if self._centering is not None and self._twist.any():
            middle, inverse_half_range, gain = self._centering
            q_dot_0 = -gain * (q - middle) * inverse_half_range
            # The null-space projection of q_dot_0 with the same damped inverse: I - J^+ J.
            q_dot = q_dot + q_dot_0 - damped_least_squares(J_C, J_C @ q_dot_0, self.config.damping)
        return scale_to_velocity_limits(q_dot, self._q_dot_max)

    def step(self, t_until: float) -> None:
        """Integrate from ``t`` to ``t_until`` [s] at the internal rate.

        Each internal step re-solves the joint velocities at the step's midpoint configuration
        (explicit midpoint rule: second order, so a held twist is tracked closely), then clamps the
        joints at their position limits, zeroing the velocity of a joint that hits one.
        """
        if not math.isfinite(t_until):
            raise ValueError(f"t_until must be finite, got {t_until}")
        if t_until < self._t:
            raise ValueError(f"t_until {t_until} is before the current time {self._t}")
        lower, upper = self._lower, self._upper
        t = self._t
        while t_until - t > 1e-12:
            t_next = min(t + self._dt, t_until)
            for edge in self._edges:
                if t < edge < t_next:
                    t_next = edge
                    break
            h = t_next - t
            push = self._push_velocity(t + 0.5 * h)
            if self._compiled is not None:
                self._q, self._q_dot = self._compiled(self._q, self._twist, push, h)
                t = t_next
                continue
            q = self._q
            q_mid = np.clip(q + 0.5 * h * self._joint_velocity(q, push), lower, upper)
            q_dot = self._joint_velocity(q_mid, push)
            q_new = q + h * q_dot
            at_limit = (q_new < lower) | (q_new > upper)
            if at_limit.any():
                q_new = np.clip(q_new, lower, upper)
                q_dot[at_limit] = 0.0
            self._q, self._q_dot = q_new, q_dot
            t = t_next
        self._t = float(t_until)


class SimulatedGen3(Arm):
    """The bridge's view of a :class:`SimulatedArm`: time starts when the run starts.

    Before ``begin(t)`` the arm holds still at its start posture and ignores time; after, its own
    clock is ``t - t_begin``, so the scenario's pushes happen at their times from the start of
    the motion, however long the services took to come up.
    """

    name = "sim-gen3"

    def __init__(self, arm: SimulatedArm) -> None:
        self.arm = arm
        self._t0: float | None = None

    def connect(self) -> None:
        pass

    def disconnect(self) -> None:
        self.arm.stop()

    def begin(self, t: float) -> None:
        if self._t0 is None:
            self._t0 = t - self.arm.t

    def _advance(self, t: float) -> None:
        if self._t0 is not None and t - self._t0 > self.arm.t:
            self.arm.step(t - self._t0)

    def read(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The joints as a Gen3 reports them: angles in (-pi, pi] (a continuous joint that has
        turned round a closed contour many times stays within a JointState's range)."""
        self._advance(t)
        return wrap_joint_angles(self.arm.q), self.arm.q_dot

    def send_twist(self, t: float, twist_C: np.ndarray) -> None:
        self._advance(t)
        if self._t0 is None:
            raise ArmError("the run has not started: the simulated arm holds still")
        self.arm.command_twist(twist_C)

    def stop(self, t: float) -> None:
        self._advance(t)
        self.arm.stop()
