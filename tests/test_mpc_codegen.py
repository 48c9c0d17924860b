"""VBT-MPC's code generation: compiled and interpreted paths agree, the fallback without a
compiler, the library cache (shared/codegen.py, shared/controllers/codegen.py)."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from shared import codegen
from shared.controllers import codegen as controller_codegen
from shared.controllers import make_controller
from shared.controllers.base import ControllerError
from shared.controllers.vbt_mpc import TWIST_SCALES, VbtMpc, VbtMpcConfig
from shared.tactile_model import XI, TactileModel

MODEL = TactileModel()
XI0 = np.array([1.5e-3, 0.4, -0.1, 0.0212])  # the benchmark's offset start
needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="no C compiler")


def run(controller: VbtMpc, steps: int, curvature: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A closed loop with the model as the plant, from XI0: the twists (steps x 6) and the
    final features."""
    x = MODEL.state_from_points(*MODEL.points_on_columns(XI0))
    twists = []
    for k in range(steps):
        out = controller.step(k * controller.config.dt, x, curvature=curvature)
        assert out.ok, out.status
        twists.append(out.twist)
        x = MODEL.rk4_step(x, out.twist, controller.config.dt)
    return np.array(twists), x[XI]


def closed_loop(controller: VbtMpc, steps: int, curvature: float | None = None) -> np.ndarray:
    return run(controller, steps, curvature)[0]


def max_normalised_difference(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / TWIST_SCALES))


@needs_gcc
@pytest.mark.parametrize(
    ("overrides", "expected", "curvature"),
    [
        ({}, "qp", None),  # RTI, data and HPIPM compiled into one function
        ({}, "qp", 5.0),  # with a curvature estimate (the turn rate in the predictions)
        ({"hpipm_mode": "speed"}, "qp", None),  # the tighter exit test
        ({"solver": "sqp"}, "qp", None),  # exact Jacobians, iterated QPs
        ({"qp_solver": "osqp"}, "data", None),  # only the QP's data compiled
    ],
)
def test_compiled_and_interpreted_paths_give_the_same_twists(
    overrides: dict[str, str], expected: str, curvature: float | None
) -> None:
    # 80 steps: past the transient, into the steady state where HPIPM's exit test matters most
    # (with the uninitialised options of CasADi's generated code it ran to its iteration limit).
    steps = 80 if overrides.get("solver", "rti") == "rti" else 15
    compiled = make_controller("vbt-mpc", MODEL, **overrides)
    interpreted = make_controller("vbt-mpc", MODEL, codegen=False, **overrides)
    assert isinstance(compiled, VbtMpc) and isinstance(interpreted, VbtMpc)
    assert compiled.compiled == expected
    assert interpreted.compiled == "off"
    a = closed_loop(compiled, steps, curvature)
    b = closed_loop(interpreted, steps, curvature)
    assert max_normalised_difference(a, b) < 1e-8
    assert np.max(np.abs(a[:, 0])) > 0  # a real run: the sensor moves


def test_missing_compiler_falls_back_with_one_log_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setenv(codegen.CACHE_ENV, str(tmp_path / "cache"))
    missing = str(tmp_path / "no-such-cc")
    caplog.set_level(logging.WARNING, logger=codegen.__name__)
    controllers = [make_controller("vbt-mpc", MODEL, codegen_compiler=missing) for _ in range(2)]
    assert all(isinstance(c, VbtMpc) and c.compiled == "off" for c in controllers)
    lines = [r.getMessage() for r in caplog.records if r.name == codegen.__name__]
    assert len(lines) == 1, lines  # two controllers, two functions to compile: one line
    assert missing in lines[0]
    assert not list((tmp_path / "cache").glob("*.so"))
    reference = make_controller("vbt-mpc", MODEL, codegen=False)
    assert isinstance(reference, VbtMpc)
    assert max_normalised_difference(closed_loop(controllers[0], 20), closed_loop(reference, 20)) < 1e-12


def test_a_failing_qp_is_a_controller_error_on_both_paths() -> None:
    """A QP that HPIPM cannot solve (a NaN in the gradient) raises ControllerError, which
    ``step`` turns into a solver failure, compiled or not."""
    for codegen_on in (True, False):
        controller = make_controller("vbt-mpc", MODEL, codegen=codegen_on)
        assert isinstance(controller, VbtMpc)
        x = MODEL.state_from_points(*MODEL.points_on_columns(np.array(controller.config.xi_desired)))
        lbx, ubx = controller._bounds(x)
        w_bar = np.clip(controller._initial_guess(x), lbx, ubx)
        params = np.array([x[0], x[3], 0.0, 0.0])
        with pytest.raises(ControllerError):
            controller._solve_qp(w_bar, np.full(w_bar.size, np.nan), params, lbx, ubx)
        # The controller still works afterwards.
        assert controller.step(0.0, x).ok


@needs_gcc
def test_compiled_libraries_are_cached(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(codegen.CACHE_ENV, str(tmp_path))
    builds: list[Path] = []
    build = codegen.build_library

    def counting_build(source: str, command: list[str], libraries: list[str], library: Path) -> None:
        builds.append(library)
        build(source, command, libraries, library)

    monkeypatch.setattr(codegen, "build_library", counting_build)
    x = ca.SX.sym("x", 2)
    square = ca.Function("vbt_test_square", [x], [x**2 + 1])
    for _ in range(2):
        compiled = codegen.compile_functions([square], "vbt_test")
        assert compiled is not None
        np.testing.assert_allclose(compiled["vbt_test_square"]([2.0, -3.0]).full().ravel(), [5.0, 10.0])
    assert len(builds) == 1 and builds[0].parent == tmp_path and builds[0].exists()
    # Another function is another library.
    cube = ca.Function("vbt_test_square", [x], [x**3])
    assert codegen.compile_functions([cube], "vbt_test") is not None
    assert len(builds) == 2 and builds[1] != builds[0]


def test_cache_directory_follows_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(codegen.CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert codegen.cache_dir() == tmp_path / "xdg" / "vbt-mpc"
    monkeypatch.setenv(codegen.CACHE_ENV, str(tmp_path / "explicit"))
    assert codegen.cache_dir() == tmp_path / "explicit"


def test_hpipm_options_start_from_hpipm_defaults() -> None:
    source = "\n".join(
        [
            "int f() {",
            "  struct casadi_hpipm_prob p;",
            "  p.hpipm_options.mu0 = 10.;",
            "  p.hpipm_options.mode = 0;",
            "}",
        ]
    )
    patched = controller_codegen._init_hpipm_options(source)
    lines = patched.splitlines()
    assert lines[1] == "  struct casadi_hpipm_prob p;"
    assert lines[2] == "  d_ocp_qp_ipm_arg_set_default((enum hpipm_mode) 0, &p.hpipm_options);"
    assert lines[3:] == source.splitlines()[2:]  # CasADi's own settings follow, unchanged
    other = "int g() { return 0; }"
    assert controller_codegen._init_hpipm_options(other) == other


def test_codegen_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="codegen"):
        VbtMpcConfig(codegen="yes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="codegen_compiler"):
        VbtMpcConfig(codegen_compiler="")
    with pytest.raises(ValueError, match="hpipm_mode"):
        VbtMpcConfig(hpipm_mode="fastest")


def test_speed_abs_keeps_the_closed_loop() -> None:
    """HPIPM's "speed_abs" mode (an option) against the default, tighter "speed": the same closed
    loop within a few thousandths of the twists' scales, and the same final features."""
    fast = make_controller("vbt-mpc", MODEL, codegen=False, hpipm_mode="speed_abs")
    tight = make_controller("vbt-mpc", MODEL, codegen=False)
    assert isinstance(fast, VbtMpc) and isinstance(tight, VbtMpc)
    (twists_fast, final_fast), (twists_tight, final_tight) = run(fast, 100), run(tight, 100)
    assert max_normalised_difference(twists_fast, twists_tight) < 1e-2
    np.testing.assert_allclose(final_fast, final_tight, rtol=0, atol=1e-6)
