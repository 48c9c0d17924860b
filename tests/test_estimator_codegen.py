"""The compiled EKF prediction step is FeatureEKF's own, to rounding."""

from __future__ import annotations

import numpy as np
import pytest

from shared.estimator import EKFConfig, FeatureEKF
from shared.estimator_codegen import compiled_features, compiled_propagate
from shared.tactile_model import TactileModel


@pytest.mark.parametrize("config", [EKFConfig(), EKFConfig(max_curvature=20.0)])
def test_compiled_propagate_matches_the_filter(config: EKFConfig) -> None:
    ekf = FeatureEKF(TactileModel(), config)
    fast = compiled_propagate(ekf)
    if fast is None:
        pytest.skip("no C compiler: the compiled prediction is off")
    rng = np.random.default_rng(4)
    for k in range(20):
        # Points near the columns and the rest depth, beta sometimes past its range, a curvature
        # sometimes past its limit: every branch of the step.
        x = np.array([80.0, 120.0, 0.022, 240.0, 125.0, 0.0219, 0.001, 0.02, 0.01, 0.0003, 0.0])
        x += rng.normal(0.0, [2.0, 10.0, 3e-4, 2.0, 10.0, 3e-4, 1e-3, 0.5, 0.05, 1e-4, 0.0])
        x[7] = rng.uniform(-2.5, 2.5)
        x[10] = rng.normal(0.0, 30.0)
        L = rng.normal(size=(11, 11)) * 10.0 ** rng.uniform(-4, -1, size=11)
        P = L @ L.T
        nu = rng.normal(0.0, [0.02, 0.005, 0.002, 0.05, 0.05, 0.3])
        h = 0.02 if k % 2 else 0.004
        x_fast, P_fast = fast(x, P, nu, h)
        x_ref, P_ref = FeatureEKF._propagate(ekf, x, P, nu, h)  # the class's: numpy's step
        assert x_fast.shape == x_ref.shape and P_fast.shape == P_ref.shape
        np.testing.assert_allclose(x_fast, x_ref, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(P_fast, P_ref, rtol=1e-10, atol=1e-14 * np.abs(P_ref).max())


def test_compiled_features_equal_the_casadi_call() -> None:
    """The same expression graph compiled: the same numbers, bit for bit, and the filter uses it."""
    ekf = FeatureEKF(TactileModel(), EKFConfig())
    fast = compiled_features(ekf)
    if fast is None:
        pytest.skip("no C compiler: the compiled features are off")
    assert FeatureEKF(TactileModel(), EKFConfig(codegen=False))._features.__func__ is FeatureEKF._features
    rng = np.random.default_rng(5)
    for _ in range(50):
        s = np.array([80.0, 120.0, 0.022, 240.0, 125.0, 0.0219]) + rng.normal(0.0, [2, 30, 1e-3, 2, 30, 1e-3])
        xi, dE_ds = fast(s)
        xi_ref, dE_ds_ref = FeatureEKF._features(ekf, s)
        assert xi.shape == xi_ref.shape == (4,) and dE_ds.shape == dE_ds_ref.shape == (4, 6)
        np.testing.assert_array_equal(xi, xi_ref)
        np.testing.assert_array_equal(dE_ds, dE_ds_ref)
        np.testing.assert_array_equal(ekf._features(s)[0], xi_ref)
