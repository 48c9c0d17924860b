"""One internal step of the simulated arm as a single CasADi function, compiled to C when it can be.

:class:`shared.sim.arm_sim.SimulatedArm` integrates the held sensor twist with the explicit
midpoint rule at 250-500 Hz: at q and at the midpoint, the forward kinematics, J_C, damped least
squares, the uniform scaling to the velocity limits; then the joint position clamp. In numpy that
is some sixty small array calls a step (150-200 us); here it is one expression graph of the same
operations (``midpoint_step``), generated as C by CasADi and compiled once per arm chain with
``shared.compiled_function`` (cached on disk) and called through ctypes on buffers laid out once
(~5 us a step); where no compiler is found the numpy path in ``arm_sim`` runs instead. That path
stays the reference (``tests/test_arm_sim.py`` checks the two agree to rounding).

The linear solve is a Cholesky factorisation of J J^T + damping^2 I (symmetric positive definite
for damping > 0); damping 0 (the pseudo-inverse) has no compiled step.
"""

from __future__ import annotations

import ctypes
import functools
import math

import casadi as ca
import numpy as np

from shared.codegen import compile_library
from shared.compiled_function import load_library
from shared.kinematics import N_JOINTS, Gen3Parameters
from shared.kinematics_codegen import sensor_pose_and_jacobian


def _cholesky_solve(A: ca.SX, b: ca.SX) -> ca.SX:
    """x with A x = b for a symmetric positive definite A, by Cholesky (unrolled)."""
    n = A.shape[0]
    L = [[ca.SX(0.0)] * n for _ in range(n)]
    for j in range(n):
        diagonal = A[j, j] - sum((L[j][k] * L[j][k] for k in range(j)), ca.SX(0.0))
        L[j][j] = ca.sqrt(diagonal)
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), ca.SX(0.0))) / L[j][j]
    y: list[ca.SX] = []
    for i in range(n):
        y.append((b[i] - sum((L[i][k] * y[k] for k in range(i)), ca.SX(0.0))) / L[i][i])
    x: list[ca.SX] = [ca.SX(0.0)] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), ca.SX(0.0))) / L[i][i]
    return ca.vertcat(*x)


def joint_centering(
    lower: np.ndarray, upper: np.ndarray, gain: float
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(middle, 1 / half-range, gain) of the joints' centering motion (0 for a joint without
    limits), or None where there is none to do (gain 0, or no joint has limits)."""
    limited = np.isfinite(lower) & np.isfinite(upper)
    if gain == 0.0 or not limited.any():
        return None
    middle = np.where(limited, 0.5 * (np.where(limited, lower, 0.0) + np.where(limited, upper, 0.0)), 0.0)
    half = np.where(limited, 0.5 * (np.where(limited, upper, 1.0) - np.where(limited, lower, -1.0)), 1.0)
    return middle, np.where(limited, 1.0 / half, 0.0), float(gain)


def _clip(x: ca.SX, lower: ca.SX, upper: ca.SX) -> ca.SX:
    return ca.fmin(ca.fmax(x, lower), upper)


def midpoint_step(params: Gen3Parameters) -> ca.Function:
    """``arm_step(q, twist, push, h, damping, lower, upper, T_FC, centering) -> (q_new, q_dot)``.

    The DH chain and the velocity limits are the function's constants, the rest its inputs (so
    that one library serves every sensor mounting ``T_FC``, flange to sensor, 4 x 4).

    One explicit midpoint step of length h [s] holding ``twist`` (in C) plus ``push`` (a base-frame
    linear velocity of C's origin, rotated into C at each evaluation), each joint velocity from
    damped least squares on J_C scaled uniformly to the velocity limits, the midpoint and the end
    clamped to [lower, upper], the velocity of a joint that ends beyond a limit zeroed.
    ``centering`` (middle, 1 / half-range and the gain, 7 + 7 + 1: arm_sim.joint_centering's; zeros
    for none) adds the joints' centering motion projected onto the null space, as the numpy path.
    """
    q = ca.SX.sym("q", N_JOINTS)
    twist = ca.SX.sym("twist", 6)
    push = ca.SX.sym("push", 3)
    h = ca.SX.sym("h")
    damping = ca.SX.sym("damping")
    lower = ca.SX.sym("lower", N_JOINTS)
    upper = ca.SX.sym("upper", N_JOINTS)
    T_FC = ca.SX.sym("T_FC", 4, 4)
    centering = ca.SX.sym("centering", 2 * N_JOINTS + 1)
    middle, inverse_half, gain = centering[:N_JOINTS], centering[N_JOINTS : 2 * N_JOINTS], centering[-1]
    q_dot_max = ca.DM(np.asarray(params.joint_velocity_limits, dtype=float))

    def joint_velocity(q_: ca.SX) -> ca.SX:
        T, J = sensor_pose_and_jacobian(params, q_, T_FC)
        R = T[:3, :3]
        v = ca.vertcat(twist[:3] + ca.mtimes(R.T, push), twist[3:])
        A = ca.mtimes(J, J.T) + damping * damping * ca.SX.eye(6)
        # Only while a twist is commanded: a stopped arm holds still.
        moving = ca.if_else(ca.dot(twist, twist) > 0.0, 1.0, 0.0)
        q_dot_0 = -gain * moving * (q_ - middle) * inverse_half
        # One factorisation for both solves: the task's and the centering's null-space projection.
        q_dot = ca.mtimes(J.T, _cholesky_solve(A, v - ca.mtimes(J, q_dot_0))) + q_dot_0
        ratio = ca.mmax(ca.fabs(q_dot) / q_dot_max)
        return ca.if_else(ratio > 1.0, q_dot / ratio, q_dot)

    q_mid = _clip(q + 0.5 * h * joint_velocity(q), lower, upper)
    q_dot = joint_velocity(q_mid)
    q_new = q + h * q_dot
    at_limit = ca.logic_or(q_new < lower, q_new > upper)
    return ca.Function(
        "arm_step",
        [q, twist, push, h, damping, lower, upper, T_FC, centering],
        [_clip(q_new, lower, upper), ca.if_else(at_limit, 0.0, q_dot)],
        ["q", "twist", "push", "h", "damping", "lower", "upper", "T_FC", "centering"],
        ["q_new", "q_dot"],
    )


@functools.cache
def _library(dh_table: tuple, base_to_frame0: tuple, q_dot_max: tuple) -> ctypes.CDLL | None:
    """The compiled step of this arm's chain and velocity limits, loaded (once per process), or None."""
    fn = midpoint_step(
        Gen3Parameters(dh_table=dh_table, base_to_frame0=base_to_frame0, joint_velocity_limits=q_dot_max)
    )
    fallback = "the numpy arm simulation"
    path = compile_library(fn, fallback=fallback)
    return None if path is None else load_library(path, fn.name(), fallback)


# The inputs' slices in one float64 buffer, in the function's argument order.
_Q, _TWIST, _PUSH, _H, _DAMPING, _LOWER, _UPPER, _T_FC, _CENTERING = (
    slice(0, 7),
    slice(7, 13),
    slice(13, 16),
    slice(16, 17),
    slice(17, 18),
    slice(18, 25),
    slice(25, 32),
    slice(32, 48),
    slice(48, 63),
)


class ArmStep:
    """The compiled :func:`midpoint_step` of one arm, called through ctypes on preallocated
    buffers (a few microseconds; CasADi's own call converting numpy costs ~40 times that).

    ``ArmStep.build(params, damping)`` is None where there is no compiled step (no compiler,
    damping 0): the caller then integrates with numpy.
    """

    def __init__(
        self, lib: ctypes.CDLL, params: Gen3Parameters, damping: float, centering_gain: float = 0.0
    ) -> None:
        sizes = [ctypes.c_longlong() for _ in range(4)]
        lib.arm_step_work(*(ctypes.byref(s) for s in sizes))
        n_arg, n_res, n_iw, n_w = (max(int(s.value), 1) for s in sizes)
        self._lib = lib
        self._in = np.zeros(63)
        self._out = np.zeros(2 * N_JOINTS)
        self._iw = np.zeros(n_iw, dtype=np.int64)
        self._w = np.zeros(n_w)
        self._in[_DAMPING] = damping
        self._in[_LOWER] = params.lower
        self._in[_UPPER] = params.upper
        self._in[_T_FC] = np.asarray(params.flange_to_sensor, dtype=float).ravel(order="F")  # CasADi's order
        centering = joint_centering(params.lower, params.upper, centering_gain)
        if centering is not None:  # zeros: no centering
            middle, inverse_half, gain = centering
            self._in[_CENTERING] = np.concatenate([middle, inverse_half, [gain]])
        base_in = self._in.ctypes.data
        base_out = self._out.ctypes.data
        double = ctypes.POINTER(ctypes.c_double)
        args = (double * n_arg)()
        for i, part in enumerate((_Q, _TWIST, _PUSH, _H, _DAMPING, _LOWER, _UPPER, _T_FC, _CENTERING)):
            args[i] = ctypes.cast(base_in + 8 * part.start, double)
        res = (double * n_res)()
        res[0] = ctypes.cast(base_out, double)
        res[1] = ctypes.cast(base_out + 8 * N_JOINTS, double)
        self._args = (
            ctypes.cast(args, ctypes.POINTER(double)),
            ctypes.cast(res, ctypes.POINTER(double)),
            self._iw.ctypes.data_as(ctypes.POINTER(ctypes.c_longlong)),
            self._w.ctypes.data,
            0,
        )
        self._keep = (args, res)  # the pointer arrays live as long as the step

    @classmethod
    def build(cls, params: Gen3Parameters, damping: float, centering_gain: float = 0.0) -> ArmStep | None:
        if not (math.isfinite(damping) and damping > 0.0):
            return None  # the pseudo-inverse (damping 0) is numpy's lstsq
        lib = _library(params.dh_table, params.base_to_frame0, params.joint_velocity_limits)
        return None if lib is None else cls(lib, params, damping, centering_gain)

    def __call__(
        self, q: np.ndarray, twist: np.ndarray, push: np.ndarray | None, h: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(q_new, q_dot) after one step of h [s] from q (new arrays)."""
        buf = self._in
        buf[_Q] = q
        buf[_TWIST] = twist
        if push is None:
            buf[_PUSH] = 0.0
        else:
            buf[_PUSH] = push
        buf[16] = h
        if self._lib.arm_step(*self._args) != 0:
            raise RuntimeError("the compiled arm step failed")
        out = self._out
        return out[:N_JOINTS].copy(), out[N_JOINTS:].copy()
