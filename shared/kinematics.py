"""Kinematics of the Kinova Gen3 7-DoF arm carrying the GelSight Mini.

The chain is the classic Denavit-Hartenberg model of the Kinova Gen3 user guide ("Classic DH
parameters", 7 DoF, the table also used by Kinova's Kortex examples):

====  ==========  =====  ==========================  =============
i     alpha_i     a_i    d_i [m]                      theta_i
====  ==========  =====  ==========================  =============
base  pi          0      0                            0
1     pi/2        0      -(0.1564 + 0.1284)           q1
2     pi/2        0      -(0.0054 + 0.0064)           q2 + pi
3     pi/2        0      -(0.2104 + 0.2104)           q3 + pi
4     pi/2        0      -(0.0064 + 0.0064)           q4 + pi
5     pi/2        0      -(0.2084 + 0.1059)           q5 + pi
6     pi/2        0      0                            q6 + pi
7     pi          0      -(0.1059 + 0.0615)           q7 + pi
====  ==========  =====  ==========================  =============

with T_{i-1,i} = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i). Joint i turns about z_{i-1}; frame 7 is
the tool flange (the interface module's face, z out of the tool). At q = 0 the arm stands straight
up with the flange about 1.187 m above the base.

The sensor camera frame C (see ``docs/conventions.md``) is fixed to the flange by
``Gen3Parameters.flange_to_sensor``. Twists are (v, omega) stacked: for C they are expressed in C
(what the tactile model and the EKF use); for the flange they are expressed in the base frame B.

Everything is numpy and allocation-light: ``sensor_jacobian`` runs in a 500 Hz Python loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

N_JOINTS = 7

_INF = math.inf


def _rx(angle: float) -> tuple[tuple[float, ...], ...]:
    c, s = round(math.cos(angle), 15), round(math.sin(angle), 15)
    return ((1.0, 0.0, 0.0, 0.0), (0.0, c, -s, 0.0), (0.0, s, c, 0.0), (0.0, 0.0, 0.0, 1.0))


# Rows (alpha_i, a_i [m], d_i [m], theta offset_i [rad]) of the user guide's classic DH table.
GEN3_DH_TABLE: tuple[tuple[float, float, float, float], ...] = (
    (math.pi / 2, 0.0, -(0.1564 + 0.1284), 0.0),
    (math.pi / 2, 0.0, -(0.0054 + 0.0064), math.pi),
    (math.pi / 2, 0.0, -(0.2104 + 0.2104), math.pi),
    (math.pi / 2, 0.0, -(0.0064 + 0.0064), math.pi),
    (math.pi / 2, 0.0, -(0.2084 + 0.1059), math.pi),
    (math.pi / 2, 0.0, 0.0, math.pi),
    (math.pi, 0.0, -(0.1059 + 0.0615), math.pi),
)

# The guide's base row (alpha = pi, a = d = theta = 0): frame 0 is the base turned over about x.
BASE_TO_FRAME0: tuple[tuple[float, ...], ...] = _rx(math.pi)

# A GelSight Mini on a short bracket: C's axes parallel to the flange's, origin 6 cm out along z.
DEFAULT_FLANGE_TO_SENSOR: tuple[tuple[float, ...], ...] = (
    (1.0, 0.0, 0.0, 0.0),
    (0.0, 1.0, 0.0, 0.0),
    (0.0, 0.0, 1.0, 0.06),
    (0.0, 0.0, 0.0, 1.0),
)


def check_transform(T: object, name: str) -> np.ndarray:
    """A 4 x 4 homogeneous transform with a proper rotation, as a float array."""
    try:
        M = np.asarray(T, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a 4 x 4 homogeneous transform, got {T!r}") from exc
    if M.shape != (4, 4):
        raise ValueError(f"{name} must be 4 x 4, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name} must be finite, got {M}")
    if not np.allclose(M[3], (0.0, 0.0, 0.0, 1.0), atol=1e-9):
        raise ValueError(f"{name} must have last row (0, 0, 0, 1), got {M[3]}")
    R = M[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.0:
        raise ValueError(f"{name} must have a proper rotation (orthonormal, det +1), got {R}")
    return M


@dataclass(frozen=True)
class Gen3Parameters:
    """Geometry and limits of a Gen3 7-DoF arm with a sensor on its flange (SI units).

    ``dh_table`` rows are (alpha_i, a_i, d_i, theta offset_i), classic DH; ``base_to_frame0`` is
    the guide's base row (a rotation by pi about x). Joint position limits are +-inf for the
    continuous joints 1, 3, 5, 7. Limits are from the Gen3 user guide's joint range table (software
    limits); velocity limits are the Kortex description's (1.3963 rad/s = 80 deg/s for the large
    actuators 1-4, 1.2218 rad/s = 70 deg/s for the small ones 5-7).
    """

    dh_table: tuple[tuple[float, float, float, float], ...] = GEN3_DH_TABLE
    base_to_frame0: tuple[tuple[float, ...], ...] = BASE_TO_FRAME0
    joint_position_lower: tuple[float, ...] = (
        -_INF,
        -math.radians(128.9),
        -_INF,
        -math.radians(147.8),
        -_INF,
        -math.radians(120.3),
        -_INF,
    )
    joint_position_upper: tuple[float, ...] = (
        _INF,
        math.radians(128.9),
        _INF,
        math.radians(147.8),
        _INF,
        math.radians(120.3),
        _INF,
    )
    joint_velocity_limits: tuple[float, ...] = (1.3963, 1.3963, 1.3963, 1.3963, 1.2218, 1.2218, 1.2218)
    flange_to_sensor: tuple[tuple[float, ...], ...] = DEFAULT_FLANGE_TO_SENSOR

    def __post_init__(self) -> None:
        dh = np.asarray(self.dh_table, dtype=float)
        if dh.shape != (N_JOINTS, 4) or not np.all(np.isfinite(dh)):
            raise ValueError(f"dh_table must be {N_JOINTS} finite rows (alpha, a, d, theta_offset), got {dh}")
        check_transform(self.base_to_frame0, "base_to_frame0")
        check_transform(self.flange_to_sensor, "flange_to_sensor")
        lower = np.asarray(self.joint_position_lower, dtype=float)
        upper = np.asarray(self.joint_position_upper, dtype=float)
        vel = np.asarray(self.joint_velocity_limits, dtype=float)
        for name, arr in (("joint_position_lower", lower), ("joint_position_upper", upper)):
            if arr.shape != (N_JOINTS,) or np.any(np.isnan(arr)):
                raise ValueError(f"{name} must be {N_JOINTS} numbers (+-inf allowed), got {arr}")
        if not np.all(lower < upper):
            raise ValueError(f"joint_position_lower must be below joint_position_upper: {lower} vs {upper}")
        if vel.shape != (N_JOINTS,) or not np.all(np.isfinite(vel)) or not np.all(vel > 0.0):
            raise ValueError(f"joint_velocity_limits must be {N_JOINTS} positive finite numbers, got {vel}")

    @property
    def lower(self) -> np.ndarray:
        """Joint position lower limits [rad], -inf for continuous joints."""
        return np.asarray(self.joint_position_lower, dtype=float)

    @property
    def upper(self) -> np.ndarray:
        """Joint position upper limits [rad], +inf for continuous joints."""
        return np.asarray(self.joint_position_upper, dtype=float)

    @property
    def q_dot_max(self) -> np.ndarray:
        """Joint velocity limits [rad/s]."""
        return np.asarray(self.joint_velocity_limits, dtype=float)


def check_joint_vector(q: object, name: str = "q") -> np.ndarray:
    """A finite float vector of the 7 joints, or ValueError."""
    try:
        arr = np.asarray(q, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be {N_JOINTS} numbers, got {q!r}") from exc
    if arr.shape != (N_JOINTS,):
        raise ValueError(f"{name} must have shape ({N_JOINTS},), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


def wrap_joint_angles(q: np.ndarray) -> np.ndarray:
    """Joint angles [rad] in (-pi, pi], as a Gen3 reports them (Kortex: 0 to 360 degrees): the same
    posture (the kinematics is periodic in each joint), and a continuous joint's angle stays
    bounded however many turns it has made. The limited joints' ranges lie inside it already."""
    return np.pi - np.mod(np.pi - np.asarray(q, dtype=float), 2.0 * np.pi)


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """The rotation vector (axis * angle, angle in [0, pi]) of a rotation matrix: log(R)."""
    w = np.array((R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]))
    cos_theta = min(1.0, max(-1.0, 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)))
    sin_theta = 0.5 * math.sqrt(float(w @ w))
    theta = math.atan2(sin_theta, cos_theta)
    if theta < 1e-9:
        return 0.5 * w  # first order: R ~ I + skew(w / 2)
    if math.pi - theta > 1e-4:
        return (theta / (2.0 * sin_theta)) * w
    # Near pi the antisymmetric part vanishes: take the axis from (R + I) / 2 ~ a a^T.
    B = 0.5 * (R + np.eye(3))
    k = int(np.argmax(np.diag(B)))
    axis = B[:, k] / math.sqrt(max(B[k, k], 1e-300))
    axis /= np.linalg.norm(axis)
    if axis @ w < 0.0:
        axis = -axis
    return theta * axis


def damped_least_squares(J: np.ndarray, twist: np.ndarray, damping: float) -> np.ndarray:
    """J^T (J J^T + damping^2 I)^-1 twist (pseudo-inverse for damping 0); inputs unchecked, for loops."""
    if damping == 0.0:
        return np.linalg.lstsq(J, twist, rcond=None)[0]
    JJt = J @ J.T
    JJt.flat[:: JJt.shape[0] + 1] += damping * damping
    return J.T @ np.linalg.solve(JJt, twist)


def scale_to_velocity_limits(q_dot: np.ndarray, q_dot_max: np.ndarray) -> np.ndarray:
    """q_dot scaled down uniformly so that no joint exceeds its limit (keeps the direction); unchecked."""
    ratio = float(np.max(np.abs(q_dot) / q_dot_max))
    if ratio > 1.0:
        return q_dot / ratio
    return q_dot


def twist_to_joint_velocities(
    J: np.ndarray, twist: np.ndarray, damping: float, q_dot_max: np.ndarray
) -> np.ndarray:
    """Joint velocities realising a twist: damped least squares, then uniform velocity scaling.

    q_dot = J^T (J J^T + damping^2 I)^-1 twist (``damping`` in the units of J's rows; 0 gives the
    pseudo-inverse), then scaled by a common factor so that |q_dot_i| <= q_dot_max_i, which keeps
    the direction of the realised twist.
    """
    J = np.asarray(J, dtype=float)
    twist = np.asarray(twist, dtype=float)
    q_dot_max = np.asarray(q_dot_max, dtype=float)
    if J.shape != (6, N_JOINTS):
        raise ValueError(f"J must have shape (6, {N_JOINTS}), got {J.shape}")
    if twist.shape != (6,):
        raise ValueError(f"twist must have shape (6,), got {twist.shape}")
    if q_dot_max.shape != (N_JOINTS,):
        raise ValueError(f"q_dot_max must have shape ({N_JOINTS},), got {q_dot_max.shape}")
    if not (np.isfinite(J).all() and np.isfinite(twist).all()):
        raise ValueError("J and twist must be finite")
    if np.isnan(q_dot_max).any() or not np.all(q_dot_max > 0.0):
        raise ValueError(f"q_dot_max must be positive (inf allowed), got {q_dot_max}")
    if not (math.isfinite(damping) and damping >= 0.0):
        raise ValueError(f"damping must be finite and >= 0, got {damping}")
    return scale_to_velocity_limits(damped_least_squares(J, twist, float(damping)), q_dot_max)


class Gen3Kinematics:
    """Forward kinematics, Jacobians and inverse kinematics of the Gen3 with its sensor.

    Not thread-safe (it reuses internal buffers); make one per thread.
    """

    def __init__(self, params: Gen3Parameters | None = None) -> None:
        self.params = p = params or Gen3Parameters()
        dh = np.asarray(p.dh_table, dtype=float)
        alpha, a, d, self._theta_offset = dh[:, 0], dh[:, 1], dh[:, 2], dh[:, 3].copy()
        ca, sa = np.cos(alpha), np.sin(alpha)
        # Snap cos/sin of the table's multiples of pi/2 to exact 0/+-1, so q = 0 is exactly upright.
        ca[np.abs(ca) < 1e-12] = 0.0
        sa[np.abs(sa) < 1e-12] = 0.0
        # T_{i-1,i} rows 0-1 are cos(theta) * P_c + sin(theta) * P_s; rows 2-3 are constant.
        self._P_c = np.zeros((N_JOINTS, 2, 4))
        self._P_s = np.zeros((N_JOINTS, 2, 4))
        self._P_c[:, 0, 0] = 1.0
        self._P_c[:, 0, 3] = a
        self._P_c[:, 1, 1] = ca
        self._P_c[:, 1, 2] = -sa
        self._P_s[:, 0, 1] = -ca
        self._P_s[:, 0, 2] = sa
        self._P_s[:, 1, 0] = 1.0
        self._P_s[:, 1, 3] = a
        self._links = np.zeros((N_JOINTS, 4, 4))
        self._links[:, 2, 1] = sa
        self._links[:, 2, 2] = ca
        self._links[:, 2, 3] = d
        self._links[:, 3, 3] = 1.0
        # _frames[0] = base -> frame 0, _frames[i] = base -> frame i, _frames[7] = flange.
        self._frames = np.empty((N_JOINTS + 1, 4, 4))
        self._frames[0] = np.asarray(p.base_to_frame0, dtype=float)
        self._T_FC = np.asarray(p.flange_to_sensor, dtype=float)
        # Skew-matrix builder: skew(z) flattened = z @ _SKEW, for batched cross products.
        self._skew = np.zeros((3, 9))
        self._skew[2, 1], self._skew[1, 2] = -1.0, 1.0
        self._skew[2, 3], self._skew[0, 5] = 1.0, -1.0
        self._skew[1, 6], self._skew[0, 7] = -1.0, 1.0
        self._lower = p.lower
        self._upper = p.upper
        self._q_dot_max = p.q_dot_max

    # --- forward kinematics ---------------------------------------------------------------------

    def _forward(self, q: np.ndarray) -> np.ndarray:
        """Fill and return the internal (8, 4, 4) stack of base-to-frame transforms (unchecked q)."""
        theta = q + self._theta_offset
        links = self._links
        links[:, :2, :] = np.cos(theta)[:, None, None] * self._P_c + np.sin(theta)[:, None, None] * self._P_s
        F = self._frames
        for i in range(N_JOINTS):
            np.matmul(F[i], links[i], out=F[i + 1])
        return F

    def _point_jacobian(self, F: np.ndarray, point: np.ndarray) -> np.ndarray:
        """Geometric Jacobian (6 x 7, base frame) of a point moving with the flange."""
        z = F[:N_JOINTS, :3, 2]
        r = point - F[:N_JOINTS, :3, 3]
        S = (z @ self._skew).reshape(N_JOINTS, 3, 3)
        J = np.empty((6, N_JOINTS))
        J[:3] = np.matmul(S, r[:, :, None])[:, :, 0].T
        J[3:] = z.T
        return J

    def flange_pose(self, q: np.ndarray) -> np.ndarray:
        """T_BF (4 x 4): the flange frame in the base frame."""
        return self._forward(check_joint_vector(q))[N_JOINTS].copy()

    def sensor_pose(self, q: np.ndarray) -> np.ndarray:
        """T_BC (4 x 4): the sensor camera frame C in the base frame."""
        return self._forward(check_joint_vector(q))[N_JOINTS] @ self._T_FC

    def flange_jacobian(self, q: np.ndarray) -> np.ndarray:
        """Geometric Jacobian (6 x 7) of the flange: (v of its origin; omega), in the base frame."""
        F = self._forward(check_joint_vector(q))
        return self._point_jacobian(F, F[N_JOINTS, :3, 3])

    def sensor_pose_and_jacobians(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(T_BC, J_B, J_C) at q, sharing one forward pass.

        J_B (6 x 7) maps q_dot to the twist of C's origin in the base frame; J_C (6 x 7) to the
        same twist expressed in C: J_C = diag(R_BC^T, R_BC^T) J_B.
        """
        F = self._forward(check_joint_vector(q))
        T = F[N_JOINTS] @ self._T_FC
        J_B = self._point_jacobian(F, T[:3, 3])
        J_C = np.matmul(T[:3, :3].T, J_B.reshape(2, 3, N_JOINTS)).reshape(6, N_JOINTS)
        return T, J_B, J_C

    def sensor_jacobian_base(self, q: np.ndarray) -> np.ndarray:
        """J_B (6 x 7): q_dot to (v of C's origin; omega), both in the base frame."""
        F = self._forward(check_joint_vector(q))
        return self._point_jacobian(F, F[N_JOINTS, :3, :] @ self._T_FC[:, 3])

    def sensor_jacobian(self, q: np.ndarray) -> np.ndarray:
        """J_C (6 x 7): q_dot to the sensor camera's twist (v of C's origin; omega) expressed in C."""
        F = self._forward(check_joint_vector(q))
        R_BF = F[N_JOINTS, :3, :3]
        p_C = F[N_JOINTS, :3, :] @ self._T_FC[:, 3]
        J_B = self._point_jacobian(F, p_C)
        R_BC = R_BF @ self._T_FC[:3, :3]
        return np.matmul(R_BC.T, J_B.reshape(2, 3, N_JOINTS)).reshape(6, N_JOINTS)

    def sensor_twist(self, q: np.ndarray, q_dot: np.ndarray) -> np.ndarray:
        """The sensor camera's twist (v, omega) in C for joint velocities q_dot: J_C(q) q_dot."""
        return self.sensor_jacobian(q) @ check_joint_vector(q_dot, "q_dot")

    # --- inverse kinematics ---------------------------------------------------------------------

    def _pose_error(self, T: np.ndarray, T_target: np.ndarray) -> np.ndarray:
        """(position error, rotation vector of R_target R^T), both in the base frame."""
        e = np.empty(6)
        e[:3] = T_target[:3, 3] - T[:3, 3]
        e[3:] = rotation_vector(T_target[:3, :3] @ T[:3, :3].T)
        return e

    def inverse_kinematics(
        self,
        T_target_sensor: np.ndarray,
        q0: np.ndarray,
        *,
        max_iterations: int = 500,
        position_tolerance: float = 1e-5,
        orientation_tolerance: float = 1e-4,
    ) -> np.ndarray:
        """Joint angles placing the sensor camera frame C at T_target_sensor (T_BC), from q0.

        Levenberg-Marquardt damped least squares on the pose error, each step clipped to the joint
        limits (joints pinned at a limit are frozen for that step). Continuous joints are left
        unwrapped, near q0. Raises ValueError if the target is not reached within the tolerances
        (position [m], orientation [rad]), e.g. out of reach or blocked by the limits.
        """
        T_target = check_transform(T_target_sensor, "T_target_sensor")
        q = np.clip(check_joint_vector(q0, "q0"), self._lower, self._upper)
        lower, upper = self._lower, self._upper
        T, J_B, _ = self.sensor_pose_and_jacobians(q)
        e = self._pose_error(T, T_target)
        cost = float(e @ e)
        lam = 1e-2
        for _ in range(max_iterations):
            if np.linalg.norm(e[:3]) < position_tolerance and np.linalg.norm(e[3:]) < orientation_tolerance:
                return q
            dq = damped_least_squares(J_B, e, lam)
            # Freeze joints at a limit that the step would push further out, and re-solve.
            blocked = ((q <= lower) & (dq < 0.0)) | ((q >= upper) & (dq > 0.0))
            if blocked.any():
                J_free = J_B.copy()
                J_free[:, blocked] = 0.0
                dq = damped_least_squares(J_free, e, lam)
            step = float(np.max(np.abs(dq)))
            if step > 0.5:  # rad; keeps the linearisation honest far from the target
                dq *= 0.5 / step
            q_new = np.clip(q + dq, lower, upper)
            T_new, J_new, _ = self.sensor_pose_and_jacobians(q_new)
            e_new = self._pose_error(T_new, T_target)
            cost_new = float(e_new @ e_new)
            if cost_new < cost:
                q, J_B, e, cost = q_new, J_new, e_new, cost_new
                lam = max(lam * 0.3, 1e-6)
            else:
                lam *= 5.0
                if lam > 1e3:
                    break
        raise ValueError(
            "inverse_kinematics did not converge: position error "
            f"{np.linalg.norm(e[:3]):.3g} m (tolerance {position_tolerance:g}), orientation error "
            f"{np.linalg.norm(e[3:]):.3g} rad (tolerance {orientation_tolerance:g}); the target may be "
            "out of reach or blocked by the joint limits, or q0 too far from a solution"
        )
