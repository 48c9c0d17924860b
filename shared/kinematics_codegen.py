"""The Gen3 sensor's pose and twist as one compiled CasADi function (for every node that calls them
at each tick: the estimator, on a real robot as in simulation, and the simulator's nodes).

``Gen3Kinematics`` (shared/kinematics.py) stays the reference in numpy: a dozen small array
operations a call (60-120 us); here the same chain is one expression graph, generated as C and
compiled once per arm chain by ``shared.compiled_function`` (cached on disk), ~10 us a call. The
chain (``sensor_pose_and_jacobian``) is also what the simulated arm's compiled step integrates
(shared/sim/arm_step.py). Where no C compiler is found, the numpy code runs.
"""

from __future__ import annotations

import ctypes
import functools
import math

import casadi as ca
import numpy as np

from shared.codegen import compile_library
from shared.compiled_function import CompiledFunction, load_library
from shared.kinematics import N_JOINTS, Gen3Kinematics, Gen3Parameters


def _snap(value: float) -> float:
    """cos/sin of the DH table's multiples of pi/2 as exact 0 (as ``Gen3Kinematics`` does)."""
    return 0.0 if abs(value) < 1e-12 else value


def sensor_pose_and_jacobian(params: Gen3Parameters, q: ca.SX, T_FC: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(T_BC (4 x 4), J_C (6 x 7)) at q, the same chain as ``Gen3Kinematics``, the sensor at T_FC
    on the flange."""
    T = ca.SX(np.asarray(params.base_to_frame0, dtype=float))
    axes, origins = [], []
    for i, (alpha, a, d, offset) in enumerate(params.dh_table):
        axes.append(T[:3, 2])
        origins.append(T[:3, 3])
        theta = q[i] + offset
        c, s = ca.cos(theta), ca.sin(theta)
        c_a, s_a = _snap(math.cos(alpha)), _snap(math.sin(alpha))
        link = ca.vertcat(
            ca.horzcat(c, -s * c_a, s * s_a, a * c),
            ca.horzcat(s, c * c_a, -c * s_a, a * s),
            ca.horzcat(0.0, s_a, c_a, d),
            ca.horzcat(0.0, 0.0, 0.0, 1.0),
        )
        T = ca.mtimes(T, link)
    T = ca.mtimes(T, T_FC)
    R, p = T[:3, :3], T[:3, 3]
    J_B = ca.vertcat(
        ca.horzcat(*(ca.cross(z, p - o) for z, o in zip(axes, origins, strict=True))),
        ca.horzcat(*axes),
    )
    J_C = ca.vertcat(ca.mtimes(R.T, J_B[:3, :]), ca.mtimes(R.T, J_B[3:, :]))
    return T, J_C


def sensor_kinematics(params: Gen3Parameters) -> ca.Function:
    """``sensor_kinematics(q, q_dot, T_FC) -> (T_BC, twist)``: ``Gen3Kinematics.sensor_pose`` and
    ``sensor_twist`` (J_C(q) q_dot, in C) in one function of the same chain."""
    q = ca.SX.sym("q", N_JOINTS)
    q_dot = ca.SX.sym("q_dot", N_JOINTS)
    T_FC = ca.SX.sym("T_FC", 4, 4)
    T, J_C = sensor_pose_and_jacobian(params, q, T_FC)
    return ca.Function("sensor_kinematics", [q, q_dot, T_FC], [T, ca.mtimes(J_C, q_dot)])


@functools.cache
def _kinematics_library(
    dh_table: tuple, base_to_frame0: tuple, q_dot_max: tuple
) -> tuple[ca.Function, ctypes.CDLL] | None:
    fn = sensor_kinematics(
        Gen3Parameters(dh_table=dh_table, base_to_frame0=base_to_frame0, joint_velocity_limits=q_dot_max)
    )
    fallback = "numpy kinematics"
    path = compile_library(fn, fallback=fallback)
    lib = None if path is None else load_library(path, fn.name(), fallback)
    return None if lib is None else (fn, lib)


class SensorKinematics:
    """``sensor_pose(q)`` and ``sensor_twist(q, q_dot)`` of a :class:`Gen3Kinematics`, compiled
    (one call of :func:`sensor_kinematics`, ~10 us against ~60-120 us of numpy's dozen small array
    operations); where no library is built, the numpy ones. Equal to them to rounding
    (``tests/test_arm_sim.py``). For the nodes that take the joint states they are
    given (validated messages: finite) and call these at every tick; a vector that is not 7
    joints goes to numpy's, which says what is wrong. One per node (its own call buffers)."""

    def __init__(self, kinematics: Gen3Kinematics | None = None) -> None:
        self.kinematics = kinematics or Gen3Kinematics()
        p = self.kinematics.params
        built = _kinematics_library(p.dh_table, p.base_to_frame0, p.joint_velocity_limits)
        self._fn = None if built is None else CompiledFunction(*built)
        self._T_FC = np.asarray(p.flange_to_sensor, dtype=float)
        self._zero = np.zeros(N_JOINTS)

    @property
    def compiled(self) -> bool:
        return self._fn is not None

    def sensor_pose(self, q: np.ndarray) -> np.ndarray:
        """T_BC (4 x 4) at q."""
        if self._fn is None or np.shape(q) != (N_JOINTS,):  # numpy's checks say what is wrong
            return self.kinematics.sensor_pose(q)
        return self._fn(q, self._zero, self._T_FC)[0]

    def sensor_twist(self, q: np.ndarray, q_dot: np.ndarray) -> np.ndarray:
        """The sensor camera's twist in C for joint velocities q_dot (6,)."""
        if self._fn is None or np.shape(q) != (N_JOINTS,) or np.shape(q_dot) != (N_JOINTS,):
            return self.kinematics.sensor_twist(q, q_dot)
        return self._fn(q, q_dot, self._T_FC)[1].ravel()
