"""The EKF's prediction step as one compiled C function (an optional fast path of ``FeatureEKF``).

``FeatureEKF._propagate`` makes one CasADi call (the RK4 step on the curved contour and its
Jacobians, ~260 us through CasADi's Python interface) and a dozen numpy operations on 11 x 11
matrices (F, Q, F P F^T + Q, the curvature clamp, beta's wrap, the pinned columns, ~100 us).
``propagate_function`` writes the same step as one CasADi expression graph of
(x, P, nu, h, parameters) -> (x_next, P_next), the filter's noise densities, curvature limit and
columns its parameters (so that one library, compiled once, serves every filter config);
``compiled_propagate`` compiles it to C (``shared.compiled_function``) and returns a drop-in
replacement of the method (~30 us), or None where no compiler is found.

The results equal the interpreted step's to rounding (the sums run in another order);
``tests/test_estimator_codegen.py`` checks it on random states, so that a change of
``_propagate`` that is not mirrored here fails there. ``FeatureEKF`` puts it in place of
its ``_propagate`` when ``EKFConfig.codegen`` is true (the default).
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from shared.codegen import compile_library
from shared.compiled_function import CompiledFunction, load_library
from shared.tactile_model import BETA_INDEX, CURVATURE_INDEX, N_AUG, N_INPUTS, N_STATES, U_INDICES, XI

if TYPE_CHECKING:
    from shared.estimator import FeatureEKF

Propagate = Callable[[np.ndarray, np.ndarray, np.ndarray, float], tuple[np.ndarray, np.ndarray]]


def propagate_function(ekf: FeatureEKF) -> ca.Function:
    """``ekf_propagate(x, P, nu, h, parameters) -> (x_next, P_next)``: ``FeatureEKF._propagate``
    with the tactile model of ``ekf`` and the config in ``parameters`` (:func:`parameters`)."""
    x = ca.SX.sym("x", N_AUG)
    P = ca.SX.sym("P", N_AUG, N_AUG)
    nu = ca.SX.sym("nu", N_INPUTS)
    h = ca.SX.sym("h")
    p = ca.SX.sym("parameters", N_PARAMETERS)
    q_points, q_twist, q_features = p[0:6], p[6:12], p[12:16]
    q_curvature, limit, columns = p[16], p[17], p[18:20]
    x_next, A, A_curvature, B, dE_ds = ekf._step_fn(x, nu, h)
    F = ca.SX.eye(N_AUG)
    F[:N_STATES, :N_STATES] = A
    F[:N_STATES, CURVATURE_INDEX] = A_curvature
    B_aug = ca.vertcat(B, ca.SX.zeros(N_AUG - N_STATES, N_INPUTS))
    # The manifold map G's first six columns (the points'), zero on the pinned u's.
    G = ca.SX.zeros(N_AUG, 6)
    G[:6, :6] = ca.SX.eye(6)
    G[XI, :6] = dE_ds
    for i in U_INDICES:
        G[:, i] = 0.0
        G[i, i] = 1.0
    # (1, 6) rows scaling G's and B's columns, as numpy broadcasts them.
    Q = ca.mtimes(G * ca.repmat((q_points * h).T, N_AUG, 1), G.T) + ca.mtimes(
        B_aug * ca.repmat((q_twist / h).T, N_AUG, 1), B_aug.T
    )
    Q[XI, XI] += ca.diag(q_features * h)
    Q[CURVATURE_INDEX, CURVATURE_INDEX] += q_curvature * ca.fabs(nu[0]) * h
    P_next = ca.mtimes(ca.mtimes(F, P), F.T) + Q
    x_out = ca.vertcat(x_next, ca.fmin(ca.fmax(x[CURVATURE_INDEX], -limit), limit))
    beta = x_out[BETA_INDEX]
    outside = ca.logic_or(beta > np.pi / 2, beta <= -np.pi / 2)
    x_out[BETA_INDEX] = ca.if_else(outside, beta - np.pi * ca.floor((beta + np.pi / 2) / np.pi), beta)
    for i, column in zip(U_INDICES, (columns[0], columns[1]), strict=True):
        x_out[i] = column
        P_next[i, :] = 0.0
        P_next[:, i] = 0.0
    return ca.Function("ekf_propagate", [x, P, nu, h, p], [x_out, 0.5 * (P_next + P_next.T)])


N_PARAMETERS = 20


def parameters(ekf: FeatureEKF) -> np.ndarray:
    """The filter's config as :func:`propagate_function`'s last argument."""
    values = np.concatenate(
        [
            ekf._q_points,
            ekf._q_twist,
            ekf._q_features,
            [ekf._q_curvature, ekf.config.max_curvature],
            ekf._columns,
        ]
    ).astype(float)
    assert values.shape == (N_PARAMETERS,)
    return values


def _build(ekf: FeatureEKF) -> tuple[ca.Function, ctypes.CDLL] | None:
    fn = propagate_function(ekf)
    # -O1: gcc compiles it in ~10 s (once a machine: the library is cached on disk), ~23 s at -O2,
    # and it runs as fast either way (~30 us).
    fallback = "the EKF's interpreted prediction"
    path = compile_library(fn, flags=("-O1",), fallback=fallback)
    lib = None if path is None else load_library(path, fn.name(), fallback)
    return None if lib is None else (fn, lib)


# Built steps by filter form: the generated C is 0.7 MB, making and hashing it ~0.1 s, so once a
# process rather than at every filter built (a tuning run builds hundreds).
_BUILT: dict[tuple[type, object, int], tuple[ca.Function, ctypes.CDLL] | None] = {}


def compiled_propagate(ekf: FeatureEKF) -> Propagate | None:
    """A replacement of ``ekf._propagate`` running :func:`propagate_function` compiled, or None.

    The expression graph depends on the filter's tactile model (its intrinsics) and on the form
    of its RK4 step (``_step_fn``, known by its size); each filter gets its own call buffers."""
    key = (type(ekf.model), ekf.model.intrinsics, ekf._step_fn.n_instructions())
    if key not in _BUILT:
        _BUILT[key] = _build(ekf)
    built = _BUILT[key]
    if built is None:
        return None
    compiled = CompiledFunction(*built)
    config = parameters(ekf)

    def propagate(x: np.ndarray, P: np.ndarray, nu: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
        if not (math.isfinite(h) and h > 0.0):
            raise ValueError(f"a prediction step needs a finite h > 0 [s], got {h}")
        x_next, P_next = compiled(x, P, nu, h, config)
        return x_next.ravel(), P_next

    return propagate


# --- the features and their Jacobian (the correction's re-projection) --------------------------------

Features = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
_FEATURES: dict[tuple[type, object], tuple[ca.Function, ctypes.CDLL] | None] = {}


def compiled_features(ekf: FeatureEKF) -> Features | None:
    """A replacement of ``ekf._features`` (xi = E(s1, s2) and dE/ds, which each correction
    re-projects onto: ~120 us a CasADi call, ~5 us compiled) running ``ekf._features_fn`` compiled,
    or None where no compiler is found. The same expression graph as the CasADi call's, the same
    operations in the same order."""
    key = (type(ekf.model), ekf.model.intrinsics)
    if key not in _FEATURES:
        fn = ekf._features_fn
        fallback = "the EKF's interpreted features"
        path = compile_library(fn, fallback=fallback)
        lib = None if path is None else load_library(path, fn.name(), fallback)
        _FEATURES[key] = None if lib is None else (fn, lib)
    built = _FEATURES[key]
    if built is None:
        return None
    compiled = CompiledFunction(*built)

    def features(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xi, dE_ds = compiled(s)
        return xi.ravel(), dE_ds

    return features
