"""The three contour-following controllers, in closed loop with the tactile model as the plant."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from shared.controllers import (
    CONTROLLERS,
    ControllerConfig,
    ControlStatus,
    DecoupledServoingConfig,
    IbvsConfig,
    TwistBounds,
    VbtMpc,
    VbtMpcConfig,
    desired_forward_speed,
    make_controller,
)
from shared.controllers.base import SPEED_SCALES, Controller
from shared.tactile_model import S1, S2, XI, TactileModel

MODEL = TactileModel()
DT = 0.02
XI_D = np.array([0.0, 0.0, 0.0, 0.020])
BAND = (0.0182, 0.022)
FEATURE_SCALES = np.array([1e-3, 0.1, 0.1, 1e-3])
# One offset per feature (index, offset from xi_d): r 1 mm, beta 0.3 rad, alpha 0.08 rad,
# delta 1 mm too shallow and 1 mm too deep.
OFFSETS = {
    "r": (0, 1e-3),
    "beta": (1, 0.3),
    "alpha": (2, 0.08),
    "delta_shallow": (3, 1e-3),
    "delta_deep": (3, -1e-3),
}
NAMES = ("vbt-mpc", "ibvs", "decoupled")


def initial_state(xi0: np.ndarray) -> np.ndarray:
    return MODEL.state_from_points(*MODEL.points_on_columns(np.asarray(xi0, dtype=float)))


def closed_loop(controller: Controller, xi0: np.ndarray, steps: int) -> tuple[np.ndarray, list]:
    """x_{k+1} = model.rk4_step(x_k, twist_k, dt): the model is the plant."""
    controller.reset()
    x = initial_state(xi0)
    states, outputs = [x], []
    for k in range(steps):
        out = controller.step(k * DT, x)
        outputs.append(out)
        x = MODEL.rk4_step(x, out.twist, DT)
        states.append(x)
    return np.array(states), outputs


@pytest.fixture(scope="module")
def controllers() -> dict[str, Controller]:
    return {name: make_controller(name, MODEL) for name in NAMES}


# --- registry and configuration ------------------------------------------------------------------


def test_registry_names_and_factory() -> None:
    assert set(CONTROLLERS) == {"vbt-mpc", "ibvs", "decoupled"}
    for name, cls in CONTROLLERS.items():
        assert cls.name == name
    controller = make_controller("ibvs", MODEL, vmax=0.01, gain=3.0)
    assert isinstance(controller.config, IbvsConfig)
    assert controller.config.vmax == 0.01 and controller.config.gain == 3.0
    with pytest.raises(ValueError, match=r"decoupled.*ibvs.*vbt-mpc"):
        make_controller("pid", MODEL)
    with pytest.raises(ValueError, match="unknown"):
        make_controller("ibvs", MODEL, not_a_field=1.0)
    with pytest.raises(ValueError, match="IbvsConfig"):
        make_controller("ibvs", MODEL, config=DecoupledServoingConfig())
    config = DecoupledServoingConfig(k_r=1.0)
    assert make_controller("decoupled", MODEL, config=config, k_beta=3.0).config.k_beta == 3.0


def test_default_bounds_and_config_validation() -> None:
    bounds = TwistBounds()
    assert bounds.upper == (1.0, 0.1, 0.01, 0.0, 0.1, 1.0)
    assert bounds.lower == (-1.0, -0.1, -0.01, 0.0, -0.1, -1.0)
    config = ControllerConfig()
    assert config.xi_desired == (0.0, 0.0, 0.0, 0.020) and config.dt == 0.02
    with pytest.raises(ValueError):
        TwistBounds(lower=(0, 0, 0, 0, 0, 1), upper=(0, 0, 0, 0, 0, 0))
    with pytest.raises(ValueError):
        TwistBounds(lower=(0, 0, 0))
    with pytest.raises(ValueError):
        ControllerConfig(vmax=-1.0)
    with pytest.raises(ValueError):
        ControllerConfig(xi_desired=(0, 0, 0))
    with pytest.raises(ValueError):
        VbtMpcConfig(solver="bfgs")
    with pytest.raises(ValueError):
        VbtMpcConfig(delta_band=(0.022, 0.018))
    with pytest.raises(ValueError):
        IbvsConfig(gain=0.0)


def test_desired_forward_speed_eq10() -> None:
    config = ControllerConfig(vmax=0.02)
    assert desired_forward_speed(XI_D, config) == pytest.approx(0.02)
    # One scale of error in one feature halves the speed.
    for i, scale in enumerate(SPEED_SCALES):
        xi = XI_D.copy()
        xi[i] += scale
        assert desired_forward_speed(xi, config) == pytest.approx(0.01)


def test_interaction_matrix_signs_at_the_desired_state() -> None:
    """The signs every law's comments derive from: dr/dt = -v_y + Z w_x, dbeta/dt = -w_z,
    dalpha/dt = +w_y, ddelta/dt = -v_z."""
    x = initial_state(XI_D)
    J = MODEL.contour_interaction_matrix(x[S1], x[S2])
    expected = np.zeros((4, 6))
    expected[0, 1], expected[0, 3] = -1.0, XI_D[3]
    expected[1, 5] = -1.0
    expected[2, 4] = 1.0
    expected[3, 2] = -1.0
    np.testing.assert_allclose(J, expected, atol=1e-9)


# --- each controller shrinks each feature error ---------------------------------------------------


@pytest.mark.parametrize("feature", list(OFFSETS))
@pytest.mark.parametrize("name", NAMES)
def test_each_feature_error_shrinks_and_contact_is_kept(
    controllers: dict[str, Controller], name: str, feature: str
) -> None:
    index, offset = OFFSETS[feature]
    xi0 = XI_D.copy()
    xi0[index] += offset
    states, outputs = closed_loop(controllers[name], xi0, steps=125)  # 2.5 s
    assert all(out.status is ControlStatus.OK for out in outputs)
    errors = (states[:, XI] - XI_D) / FEATURE_SCALES
    assert abs(errors[-1, index]) < 0.1 * abs(errors[0, index]), errors[-1]
    # The others may move on the way but end small too.
    assert np.max(np.abs(errors[-1])) < 0.1 * abs(errors[0, index]), errors[-1]
    delta = states[:, XI][:, 3]
    assert np.all((delta >= BAND[0]) & (delta <= BAND[1])), (delta.min(), delta.max())


@pytest.mark.parametrize("name", ["ibvs", "decoupled"])
@pytest.mark.parametrize("feature", list(OFFSETS))
def test_servoing_first_step_moves_each_feature_toward_its_target(
    controllers: dict[str, Controller], name: str, feature: str
) -> None:
    """With xi_dot = J_E nu, the commanded twist must shrink the offset feature's error."""
    index, offset = OFFSETS[feature]
    xi0 = XI_D.copy()
    xi0[index] += offset
    x = initial_state(xi0)
    controller = controllers[name]
    controller.reset()
    out = controller.step(0.0, x)
    xi_dot = MODEL.contour_interaction_matrix(x[S1], x[S2]) @ out.twist
    assert xi_dot[index] * offset < 0


def test_decoupled_null_space_targets_have_the_fixed_signs(controllers: dict[str, Controller]) -> None:
    controller = controllers["decoupled"]
    # Too shallow (delta > delta_d): press, v_z > 0, since ddelta/dt = -v_z.
    controller.reset()
    assert controller.step(0.0, initial_state([0, 0, 0, 0.021])).twist[2] > 0
    controller.reset()
    assert controller.step(0.0, initial_state([0, 0, 0, 0.019])).twist[2] < 0
    # alpha > alpha_d: w_y < 0, since dalpha/dt = +w_y.
    controller.reset()
    assert controller.step(0.0, initial_state([0, 0, 0.05, 0.020])).twist[4] < 0
    # r > r_d: v_y > 0 (dr/dt = -v_y); beta > beta_d: w_z > 0 (dbeta/dt = -w_z).
    controller.reset()
    assert controller.step(0.0, initial_state([1e-3, 0, 0, 0.020])).twist[1] > 0
    controller.reset()
    assert controller.step(0.0, initial_state([0, 0.2, 0, 0.020])).twist[5] > 0


def test_decoupled_with_the_papers_depth_sign_retreats() -> None:
    """The paper's v_zd = delta_d - delta, with delta a depth, drives the sensor off the object."""
    controller = make_controller("decoupled", MODEL, paper_depth_sign=True)
    states, _ = closed_loop(controller, np.array([0, 0, 0, 0.021]), steps=50)
    assert states[-1, 9] > BAND[1]  # out of contact within a second


# --- VBT-MPC ---------------------------------------------------------------------------------------


def test_mpc_reaches_forward_speed_within_bounds(controllers: dict[str, Controller]) -> None:
    controller = controllers["vbt-mpc"]
    assert isinstance(controller, VbtMpc)
    cfg = controller.config
    lower, upper = cfg.bounds.lower_array, cfg.bounds.upper_array
    states, outputs = closed_loop(controller, np.array([5e-4, 0.15, 0.03, 0.0205]), steps=150)
    twists = np.array([out.twist for out in outputs])
    assert np.all(twists >= lower - 1e-12) and np.all(twists <= upper + 1e-12)
    settled = twists[-25:, 0]  # the last 0.5 s
    assert np.all(settled >= 0.9 * cfg.vmax), settled.min()
    assert outputs[-1].forward_speed_desired >= 0.9 * cfg.vmax
    planned = controller.predicted_twists()
    assert planned is not None and planned.shape == (cfg.horizon, 6)
    assert np.all(planned >= lower - 1e-9) and np.all(planned <= upper + 1e-9)
    predicted = outputs[-1].predicted_states
    assert predicted is not None and predicted.shape == (cfg.horizon + 1, 10)
    np.testing.assert_allclose(predicted[0], states[-2], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("delta0", [0.0235, 0.017])
def test_mpc_soft_constraints_keep_it_feasible_outside_the_band(
    controllers: dict[str, Controller], delta0: float
) -> None:
    controller = controllers["vbt-mpc"]
    states, outputs = closed_loop(controller, np.array([0, 0, 0, delta0]), steps=60)
    assert all(out.status is ControlStatus.OK for out in outputs)
    first = outputs[0].twist
    # Back toward the band: press when too shallow, retreat when too deep (ddelta/dt = -v_z).
    assert first[2] * (delta0 - XI_D[3]) > 0
    delta = states[:, 9]
    inside = (delta >= BAND[0] - 1e-6) & (delta <= BAND[1] + 1e-6)
    assert inside[-1] and np.all(inside[np.argmax(inside) :])  # once in, it stays in
    assert np.argmax(inside) * DT < 0.5


def test_mpc_stays_feasible_near_the_field_of_view() -> None:
    """beta 0.85 rad puts the points near the image edges (v close to the margin)."""
    controller = make_controller("vbt-mpc", MODEL)
    states, outputs = closed_loop(controller, np.array([1e-3, 0.85, 0.0, 0.0215]), steps=75)
    assert all(out.status is ControlStatus.OK for out in outputs)
    assert abs(states[-1, 7]) < 0.1


def test_mpc_solvers_agree() -> None:
    """SQP (to convergence) and IPOPT solve the same NLP; one RTI is close to it."""
    x = initial_state([1e-3, 0.2, 0.05, 0.0205])
    first = {}
    for solver in ("rti", "sqp", "ipopt"):
        controller = make_controller("vbt-mpc", MODEL, solver=solver)
        out = controller.step(0.0, x)
        assert out.status is ControlStatus.OK, solver
        first[solver] = out.twist / np.array([0.01, 0.01, 0.01, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(first["sqp"], first["ipopt"], atol=1e-4)
    np.testing.assert_allclose(first["rti"], first["ipopt"], atol=2e-2)


def test_mpc_qp_solvers_agree(controllers: dict[str, Controller]) -> None:
    x0 = np.array([1e-3, 0.2, 0.05, 0.0205])
    _, reference = closed_loop(controllers["vbt-mpc"], x0, steps=10)
    _, outputs = closed_loop(make_controller("vbt-mpc", MODEL, qp_solver="osqp"), x0, steps=10)
    for a, b in zip(reference, outputs, strict=True):
        np.testing.assert_allclose(a.twist, b.twist, atol=1e-6)


def test_mpc_follows_a_curve_without_steady_beta_error() -> None:
    """On a circle of radius R the contour turns under the sensor at v_x / R. The plant here is
    the model plus that turn; the MPC's yaw disturbance estimate removes the steady beta error
    that a model of straight contours keeps (with the estimate off it stays)."""
    radius = 0.05

    def run(**overrides: float) -> tuple[np.ndarray, np.ndarray]:
        controller = make_controller("vbt-mpc", MODEL, **overrides)
        x = initial_state(XI_D)
        for k in range(150):
            out = controller.step(k * DT, x)
            x = MODEL.rk4_step(x, out.twist, DT)
            xi = x[XI].copy()
            xi[1] += out.twist[0] * DT / radius
            x = initial_state(xi)
        return x, out.twist

    x, twist = run()
    assert abs(x[7]) < 5e-3
    assert twist[0] >= 0.9 * 0.02 and twist[5] == pytest.approx(twist[0] / radius, rel=0.05)
    x_off, _ = run(yaw_disturbance_gain=0.0)
    assert abs(x_off[7]) > 0.03


@pytest.mark.parametrize("prediction", ["turn_rate", "per_stage"])
def test_mpc_predicts_with_the_estimated_curvature(prediction: str) -> None:
    """Given the contour's curvature (the estimator's state), the MPC turns with the curve from
    its first step: no steady beta error, a smaller transient than the learned disturbance's,
    which learns nothing meanwhile (it is the curvature's turn rate, or zero per stage)."""
    radius = 0.05

    def run(curvature: float | None, **overrides: str) -> tuple[np.ndarray, np.ndarray, float, VbtMpc]:
        controller = make_controller("vbt-mpc", MODEL, **overrides)
        assert isinstance(controller, VbtMpc)
        x = initial_state(XI_D)
        worst = 0.0
        for k in range(150):
            out = controller.step(k * DT, x, curvature=curvature)
            assert out.ok
            x = MODEL.rk4_step(x, out.twist, DT)
            xi = x[XI].copy()
            xi[1] += out.twist[0] * DT / radius
            x = initial_state(xi)
            worst = max(worst, abs(x[7]))
        return x, out.twist, worst, controller

    x, twist, worst, controller = run(1.0 / radius, curvature_prediction=prediction)
    assert abs(x[7]) < 2e-3
    assert twist[5] == pytest.approx(twist[0] / radius, rel=0.05)
    if prediction == "turn_rate":  # the turn rate at the speed of the step before
        assert controller.yaw_disturbance == pytest.approx(controller.last_twist[0] / radius, rel=0.05)
    else:
        assert controller.yaw_disturbance == 0.0
    _, _, worst_learned, _ = run(None)
    assert worst < 0.7 * worst_learned
    # A wrong sign is worse than none: the curvature really steers the predictions.
    x_wrong, _, _, _ = run(-1.0 / radius, curvature_prediction=prediction)
    assert abs(x_wrong[7]) > 0.01
    assert controller.step(0.0, initial_state(XI_D), curvature=math.nan).status is ControlStatus.INVALID_INPUT
    with pytest.raises(ValueError, match="curvature_prediction"):
        VbtMpcConfig(curvature_prediction="ahead")


# --- clamping and bad input ----------------------------------------------------------------------


@pytest.mark.parametrize(("name", "gains"), [("ibvs", {"gain": 50.0}), ("decoupled", {"k_beta": 50.0})])
def test_servoing_outputs_are_clamped(name: str, gains: dict[str, float]) -> None:
    controller = make_controller(name, MODEL, **gains)
    out = controller.step(0.0, initial_state([1e-3, 0.8, 0.05, 0.021]))
    bounds = controller.config.bounds
    assert out.status is ControlStatus.OK
    assert np.all(out.twist >= bounds.lower_array) and np.all(out.twist <= bounds.upper_array)
    assert out.twist[5] == bounds.upper[5]  # w_z saturated (dbeta/dt = -w_z, beta > 0)
    assert out.twist[3] == 0.0  # w_x held at 0


@pytest.mark.parametrize("name", NAMES)
def test_custom_bounds_are_respected(name: str) -> None:
    bounds = TwistBounds(
        lower=(-0.01, -0.002, -0.001, 0.0, -0.02, -0.1), upper=(0.01, 0.002, 0.001, 0.0, 0.02, 0.1)
    )
    controller = make_controller(name, MODEL, vmax=0.01, bounds=bounds)
    _, outputs = closed_loop(controller, np.array([1e-3, 0.4, 0.08, 0.021]), steps=20)
    twists = np.array([out.twist for out in outputs])
    assert all(out.ok for out in outputs)
    assert np.all(twists >= bounds.lower_array - 1e-9) and np.all(twists <= bounds.upper_array + 1e-9)


# Off the contour and near the view's edge: r 4 mm, beta -0.7 rad, alpha 0.2 rad, delta near the
# band's floor; within the authors' box alone the MPC asks 15 times vmax of v_x here.
FAR_OFF = (4e-3, -0.7, 0.2, 0.0185)


@pytest.mark.parametrize("name", NAMES)
def test_forward_speed_is_held_within_vmax_either_way(name: str) -> None:
    vmax = 0.01
    controller = make_controller(name, MODEL, vmax=vmax)
    held = controller.config.twist_bounds
    assert (held.lower[0], held.upper[0]) == (-vmax, vmax)
    grid = [(r, b, 0.2, d) for r in (-4e-3, 4e-3) for b in (-0.7, 0.7) for d in (0.0185, 0.0215)]
    for xi0 in [FAR_OFF, *grid]:
        controller.reset()
        out = controller.step(0.0, initial_state(np.array(xi0)))
        assert out.ok and abs(out.twist[0]) <= vmax + 1e-12, (xi0, out.twist)
    _, outputs = closed_loop(controller, np.array(FAR_OFF), steps=25)
    assert all(out.ok and abs(out.twist[0]) <= vmax + 1e-12 for out in outputs)


def test_the_authors_box_alone_lets_the_mpc_race_ahead() -> None:
    """What the bound guards against (``bound_forward_speed = false``: the paper's box only)."""
    controller = make_controller("vbt-mpc", MODEL, vmax=0.01, bound_forward_speed=False)
    assert controller.config.twist_bounds == controller.config.bounds
    out = controller.step(0.0, initial_state(np.array(FAR_OFF)))
    assert out.ok and abs(out.twist[0]) > 5 * 0.01, out.twist
    with pytest.raises(ValueError, match="bound_forward_speed"):
        make_controller("ibvs", MODEL, bound_forward_speed="yes")


@pytest.mark.parametrize("name", NAMES)
def test_bad_input_gives_invalid_input_and_zero_twist(controllers: dict[str, Controller], name: str) -> None:
    controller = controllers[name]
    controller.reset()
    good = initial_state([5e-4, 0.1, 0.0, 0.0205])
    nan_state = good.copy()
    nan_state[7] = np.nan
    no_depth = good.copy()
    no_depth[2] = 0.0
    bad_inputs = [
        (0.0, nan_state),
        (0.0, good[:9]),
        (0.0, None),
        (0.0, "x"),
        (float("nan"), good),
        (0.0, no_depth),
    ]
    for t, x in bad_inputs:
        out = controller.step(t, x)
        assert out.status is ControlStatus.INVALID_INPUT
        assert out.twist.shape == (6,) and np.all(out.twist == 0.0)
        assert not out.ok
    # It recovers on the next good estimate.
    out = controller.step(0.02, good)
    assert out.status is ControlStatus.OK and np.any(out.twist != 0.0)


def test_control_output_is_read_only(controllers: dict[str, Controller]) -> None:
    out = controllers["ibvs"].step(0.0, initial_state(XI_D))
    with pytest.raises(ValueError):
        out.twist[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.status = ControlStatus.OK  # type: ignore[misc]


def test_a_gap_in_time_resets_the_controllers_memory() -> None:
    """Skipped periods (e.g. a safety stop in between) make the warm start and estimates stale."""
    controller = make_controller("vbt-mpc", MODEL)
    assert isinstance(controller, VbtMpc)
    x = initial_state([5e-4, 0.1, 0.0, 0.0205])
    controller.step(0.0, x)
    controller.yaw_disturbance = 0.3
    controller.step(DT, x)  # on time: the estimate is kept (and updated)
    assert controller.yaw_disturbance != 0.0
    assert np.any(controller.last_twist != 0.0)
    controller.yaw_disturbance = 0.3
    out = controller.step(1.0, x)  # 49 periods late: memory dropped, then a cold start
    assert out.ok and controller.yaw_disturbance == 0.0
    controller.yaw_disturbance = 0.3
    controller.step(0.5, x)  # time went backwards
    assert controller.yaw_disturbance == 0.0
