"""A CasADi function compiled to C and called through ctypes gives what CasADi gives."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from shared.compiled_function import CompiledFunction
from shared.estimator import FeatureEKF
from shared.tactile_model import TactileModel


def _build(fn: ca.Function) -> CompiledFunction:
    compiled = CompiledFunction.build(fn)
    if compiled is None:
        pytest.skip("no C compiler: compiled functions are off")
    return compiled


def test_matrix_inputs_and_sparse_outputs_match_casadi() -> None:
    M = ca.SX.sym("M", 3, 2)
    v = ca.SX.sym("v", 2)
    h = ca.SX.sym("h")
    y = ca.mtimes(M, v) * h
    # A Jacobian with structural zeros, a diagonal matrix and a dense matrix output.
    fn = ca.Function("test_mixed", [M, v, h], [y, ca.jacobian(y, v), ca.diag(v), ca.sin(M)])
    compiled = _build(fn)
    rng = np.random.default_rng(1)
    for _ in range(3):
        args = (rng.normal(size=(3, 2)), rng.normal(size=2), float(rng.normal()))
        got = compiled(*args)
        want = [np.asarray(o) for o in fn(*args)]
        assert len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            assert g.shape == w.shape
            np.testing.assert_allclose(g, w, rtol=0.0, atol=1e-15)
    with pytest.raises(ValueError, match="takes 3 arguments"):
        compiled(np.zeros((3, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="shape"):
        compiled(np.zeros(5), np.zeros(2), 1.0)


def test_the_ekf_features_function_is_reproduced_exactly() -> None:
    ekf = FeatureEKF(TactileModel())
    fn = ekf._features_fn
    compiled = _build(fn)
    s = np.array([80.0, 118.0, 0.0221, 240.0, 126.0, 0.0219])
    for got, want in zip(compiled(s), fn(s), strict=True):
        np.testing.assert_array_equal(got, np.asarray(want))  # the same operations, in the same order


def test_without_a_compiler_there_is_no_compiled_function(caplog: pytest.LogCaptureFixture) -> None:
    x = ca.SX.sym("x", 2)
    fn = ca.Function("test_no_compiler", [x], [2.0 * x])
    assert CompiledFunction.build(fn, compiler="/nonexistent/cc") is None
    assert "code generation off" in caplog.text
