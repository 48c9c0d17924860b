"""The feature EKF (section III.C) with delayed updates, against truth from the tactile model itself.

Truth: fine-step RK4 of ``model.dynamics`` (h = 1/300 s) from a state on the columns, driven by
a contour-following twist (v_x about 1 cm/s, sinusoidal corrections and a weak feedback on the
true features, held over each 20 ms control period as a controller would command it). The truth
also carries the disturbances the filter models as process noise: white noise on the twist (the
filter is told only the commanded twist) and a random walk of the points' (v, Z) (contour shape
and gel compliance), with xi recomputed as E(s1, s2). Measurements: every 1/15 s, a line
extractor's noise (common offset, orientation, Z), arriving 40-70 ms after capture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np
import pytest

from shared.estimator import EKFConfig, FeatureEKF, UpdateResult, chi2_quantile
from shared.tactile_model import N_INPUTS, N_STATES, S1, S2, XI, TactileModel

MODEL = TactileModel()
# The filter's process noise matches the truth's disturbances (below), so that its covariance can be
# checked: points' random walk 3.2 px/sqrt(s) on v and 45 um/sqrt(s) on Z, twist noise at 0.3 times
# the defaults' densities (55 um/sqrt(s) on v, 1.7 mrad/sqrt(s) on omega).
CONFIG = EKFConfig(
    point_noise_density=(0.0, 10.0, 2e-9),
    twist_noise_density=(3e-9, 3e-9, 3e-9, 3e-6, 3e-6, 3e-6),
)

FINE_STEP = 1.0 / 300.0  # truth integration step [s]
CONTROL_PERIOD = 0.02  # 50 Hz predicts
FRAME_PERIOD = 1.0 / 15.0  # 15 Hz measurements
FINE_PER_CONTROL = 6
FINE_PER_FRAME = 20
LATENCY = (0.040, 0.070)  # [s]
XI_D = np.array([0.0, 0.0, 0.0, 0.020])


def _truth_step_function() -> ca.Function:
    """FINE_PER_CONTROL fine steps: RK4 of the model with a noisy twist, then the points' random walk."""
    x = ca.SX.sym("x", N_STATES)
    nu = ca.SX.sym("nu", N_INPUTS)
    w = ca.SX.sym("w", N_INPUTS)  # twist noise
    e = ca.SX.sym("e", 4)  # increments of (v1, Z1, v2, Z2)
    x_next = MODEL.rk4_step_fn(x, nu + w, FINE_STEP)
    s1 = x_next[0:3] + ca.vertcat(0, e[0], e[1])
    s2 = x_next[3:6] + ca.vertcat(0, e[2], e[3])
    step = ca.Function(
        "truth_step", [x, ca.vertcat(nu, w, e)], [ca.vertcat(s1, s2, MODEL.contour_features_fn(s1, s2))]
    )
    return step.mapaccum("truth_period", FINE_PER_CONTROL)


TRUTH_PERIOD = _truth_step_function()


@dataclass(frozen=True)
class Run:
    ticks: np.ndarray  # control times t_k [s]
    truth: np.ndarray  # (n_ticks, 10) true state at t_k
    twists: np.ndarray  # (n_ticks - 1, 6) commanded twist held over [t_k, t_k+1]
    # (capture time, arrival time, y) sorted by arrival
    measurements: list[tuple[float, float, np.ndarray]]


def commanded_twist(t: float, x: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """Contour following: v_x about 1 cm/s, sinusoidal corrections plus a weak feedback on xi.

    The omega_z corrections (0.5 rad/s, within the authors' 1 rad/s bound) turn beta by about 0.4
    rad, as on a curved contour; the feedback keeps the contour in the image and in the band.
    """
    r, beta, alpha, delta = x[XI]
    p = phases
    return np.array(
        [
            0.010 + 0.002 * math.sin(0.5 * t + p[0]),
            3.0 * r + 1.0e-3 * math.sin(0.9 * t + p[1]),
            0.5 * (delta - XI_D[3]) + 2.0e-4 * math.sin(0.7 * t + p[2]),
            0.0,
            -0.5 * alpha + 0.02 * math.sin(0.6 * t + p[3]),
            0.5 * beta + 0.5 * math.sin(1.1 * t + p[4]),
        ]
    )


def measure(rng: np.random.Generator, x: np.ndarray, config: EKFConfig) -> np.ndarray:
    """A line extractor's (s1, s2), as shared.sim.measurement_sim corrupts them.

    The line is offset perpendicular to itself and rotated about the columns' midpoint; each
    point's Z gets independent noise; the points stay on their columns.
    """
    y = x[:6].copy()
    du = y[3] - y[0]
    theta = math.atan2(y[4] - y[1], du)
    offset = rng.normal(0.0, config.meas_std_offset_px) / math.cos(theta)
    slope_change = math.tan(theta + rng.normal(0.0, config.meas_std_orientation_rad)) - math.tan(theta)
    y[[1, 4]] += offset + np.array([-du / 2, du / 2]) * slope_change
    y[[2, 5]] += rng.normal(0.0, config.meas_std_z_m, 2)
    return y


def simulate(seed: int, duration: float, config: EKFConfig = CONFIG) -> Run:
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0.0, 2 * np.pi, 5)
    xi0 = np.array([rng.uniform(-3e-4, 3e-4), rng.uniform(-0.1, 0.1), rng.uniform(-0.02, 0.02), 0.020])
    x = MODEL.state_from_points(*MODEL.points_on_columns(xi0))
    n_ticks = round(duration / CONTROL_PERIOD) + 1
    ticks = np.arange(n_ticks) * CONTROL_PERIOD
    q_twist = np.array(config.twist_noise_density)
    q_points = np.array(config.point_noise_density)[[1, 2, 1, 2]]
    fine = [x]
    truth = [x]
    twists = []
    for t in ticks[:-1]:
        nu = commanded_twist(t, x, phases)
        w = rng.normal(size=(N_INPUTS, FINE_PER_CONTROL)) * np.sqrt(q_twist / FINE_STEP)[:, None]
        e = rng.normal(size=(4, FINE_PER_CONTROL)) * np.sqrt(q_points * FINE_STEP)[:, None]
        inputs = np.vstack([np.repeat(nu[:, None], FINE_PER_CONTROL, axis=1), w, e])
        states = np.asarray(TRUTH_PERIOD(x, inputs))
        fine.extend(states.T)
        x = states[:, -1]
        truth.append(x)
        twists.append(nu)
    fine_states = np.array(fine)
    measurements = []
    for i in range(0, len(fine_states), FINE_PER_FRAME):
        capture = i * FINE_STEP
        arrival = capture + rng.uniform(*LATENCY)
        y = measure(rng, fine_states[i], config)
        measurements.append((capture, arrival, y))
    measurements.sort(key=lambda m: m[1])
    return Run(ticks, np.array(truth), np.array(twists), measurements)


def run_filter(
    run: Run, config: EKFConfig = CONFIG, results: list[UpdateResult] | None = None
) -> tuple[FeatureEKF, np.ndarray, np.ndarray]:
    """The loop of the estimator service: at each tick predict, then apply what arrived.

    The filter starts from the first frame (captured at t = 0). Returns the filter and its
    estimates and covariances at each tick; appends the update results to ``results``.
    """
    ekf = FeatureEKF(MODEL, config)
    first = run.measurements[0]
    assert first[0] == 0.0
    ekf.initialize(0.0, first[2])
    pending = list(run.measurements[1:])
    estimates = [ekf.x]
    covariances = [ekf.P]
    for k in range(1, len(run.ticks)):
        ekf.predict(run.ticks[k], run.twists[k - 1])
        while pending and pending[0][1] <= run.ticks[k]:
            capture, _, y = pending.pop(0)
            result = ekf.update(capture, y)
            if results is not None:
                results.append(result)
        x, P = ekf.estimate()
        estimates.append(x)
        covariances.append(P)
    return ekf, np.array(estimates), np.array(covariances)


def feature_errors(run: Run, estimates: np.ndarray) -> np.ndarray:
    error = estimates[:, XI] - run.truth[:, XI]
    return error


# --- the comparisons -------------------------------------------------------------------------------

SETTLE_S = 1.0  # ignore the start-up transient in the statistics


def rms_xi(run: Run, estimates: np.ndarray) -> np.ndarray:
    mask = run.ticks >= SETTLE_S
    return np.sqrt(np.mean(feature_errors(run, estimates)[mask] ** 2, axis=0))


def test_delayed_updates_beat_updates_at_arrival() -> None:
    """Applying each frame at its capture time lowers the RMS error of r and beta (several seeds).
    The paper's 10 states: the truth's contour is straight, and a curvature state's own random
    walk lets beta wander where the delay is what is compared."""
    delayed_rms = []
    arrival_rms = []
    config = replace(CONFIG, curvature_state=False)
    for seed in range(3):
        run = simulate(seed, duration=20.0)
        _, delayed, _ = run_filter(run, config)
        _, at_arrival, _ = run_filter(run, replace(config, delayed_update=False))
        delayed_rms.append(rms_xi(run, delayed))
        arrival_rms.append(rms_xi(run, at_arrival))
    delayed_rms = np.array(delayed_rms)
    arrival_rms = np.array(arrival_rms)
    pooled = np.sqrt(np.mean(delayed_rms**2, axis=0) / np.mean(arrival_rms**2, axis=0))
    print("\nRMS of (r, beta, alpha, delta), delayed updates:\n", delayed_rms)
    print("at arrival:\n", arrival_rms, "\nratio per seed:\n", delayed_rms / arrival_rms, "\npooled:", pooled)
    # r and beta, per seed and pooled over the seeds, with a margin.
    assert np.all(delayed_rms[:, 0] < 0.85 * arrival_rms[:, 0])
    assert np.all(delayed_rms[:, 1] < 0.8 * arrival_rms[:, 1])
    assert pooled[0] < 0.8 and pooled[1] < 0.7
    # alpha and delta change slowly here: the delay costs little, but applying frames at their
    # capture time must not make them worse.
    assert np.all(pooled[2:] < 1.05)


def nees_of_features(run: Run, estimates: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """e^T P^-1 e of xi at each tick (4 degrees of freedom)."""
    error = feature_errors(run, estimates)
    return np.einsum("ki,ki->k", error, np.linalg.solve(covariances[:, XI, XI], error[:, :, None])[:, :, 0])


def test_nees_is_consistent_with_delayed_updates() -> None:
    """Monte-Carlo average NEES of xi inside the chi-square 95 % bounds; the NIS averages 4 too."""
    n_runs = 12
    nees = []
    nis = []
    for seed in range(100, 100 + n_runs):
        run = simulate(seed, duration=10.0)
        results: list[UpdateResult] = []
        _, estimates, covariances = run_filter(run, CONFIG, results)
        nees.append(nees_of_features(run, estimates, covariances))
        nis.extend(r.nis for r in results if r.accepted)
    mask = run.ticks >= SETTLE_S
    average = np.mean(nees, axis=0)[mask]  # over the runs, at each tick
    dof = 4
    lower = chi2_quantile(0.025, dof * n_runs) / n_runs
    upper = chi2_quantile(0.975, dof * n_runs) / n_runs
    inside = np.mean((average >= lower) & (average <= upper))
    print(f"NEES: mean {average.mean():.3f}, bounds [{lower:.3f}, {upper:.3f}], inside {inside:.3f}")
    print(f"NIS: mean {np.mean(nis):.3f} over {len(nis)} updates")
    assert lower <= average.mean() <= upper
    assert inside >= 0.9
    assert 3.5 <= np.mean(nis) <= 4.5  # 4 informative degrees of freedom


# --- robustness ------------------------------------------------------------------------------------


def started_filter(config: EKFConfig = CONFIG, seconds: float = 2.0) -> tuple[FeatureEKF, Run]:
    run = simulate(7, duration=seconds)
    ekf, _, _ = run_filter(run, config)
    return ekf, run


def assert_state_unchanged(ekf: FeatureEKF, x: np.ndarray, P: np.ndarray) -> None:
    np.testing.assert_array_equal(ekf.x, x)
    np.testing.assert_array_equal(ekf.P, P)


def test_gate_rejects_a_gross_outlier_and_counts_it() -> None:
    ekf, _ = started_filter()
    x, P = ekf.estimate()
    capture = ekf.t - 0.05
    y = x[:6].copy()
    y[[1, 4]] += 100.0  # the whole line 100 px off (about 10 sigma of the offset)
    result = ekf.update(capture, y)
    assert not result.accepted
    assert result.reason == "outlier"
    assert result.nis > ekf.gate_threshold
    assert ekf.n_outliers == 1
    assert ekf.counts["outlier"] == 1
    assert_state_unchanged(ekf, x, P)
    # A plausible measurement still goes through afterwards.
    assert ekf.update(capture, x[:6]).accepted


def test_gate_counts_outliers_in_at_arrival_mode_too() -> None:
    ekf, _ = started_filter(replace(CONFIG, delayed_update=False))
    x, P = ekf.estimate()
    y = x[:6].copy()
    y[2] += 2e-3  # 40 sigma on Z1
    assert ekf.update(ekf.t, y).reason == "outlier"
    assert_state_unchanged(ekf, x, P)


@pytest.mark.parametrize(
    "corrupt",
    [lambda y: np.where(np.arange(6) == 1, np.nan, y), lambda y: np.where(np.arange(6) == 5, np.inf, y)],
)
def test_non_finite_measurement_is_rejected(corrupt) -> None:
    ekf, _ = started_filter()
    x, P = ekf.estimate()
    result = ekf.update(ekf.t - 0.05, corrupt(x[:6]))
    assert not result.accepted and result.reason == "not_finite"
    result = ekf.update(math.nan, x[:6])
    assert not result.accepted and result.reason == "not_finite"
    assert_state_unchanged(ekf, x, P)
    assert ekf.counts["not_finite"] == 2


def test_measurements_out_of_the_window_are_rejected() -> None:
    ekf, run = started_filter()
    x, P = ekf.estimate()
    too_old = ekf.update(ekf.t - CONFIG.history_s - 0.01, x[:6])
    assert not too_old.accepted and too_old.reason == "too_old"
    future = ekf.update(ekf.t + 0.01, x[:6])
    assert not future.accepted and future.reason == "future"
    assert_state_unchanged(ekf, x, P)
    # The edge of the window is still in (a noise-free frame of then).
    edge = ekf.t - CONFIG.history_s
    assert ekf.update(edge + 1e-6, run.truth[np.argmin(np.abs(run.ticks - edge)), :6]).accepted


def test_measurement_before_the_start_is_too_old() -> None:
    ekf = FeatureEKF(MODEL, CONFIG)
    y = np.concatenate(MODEL.points_on_columns(np.array([0.0, 0.0, 0.0, 0.02])))
    ekf.initialize(1.0, y)
    ekf.predict(1.02, np.array([0.01, 0, 0, 0, 0, 0]))
    assert ekf.update(0.99, y).reason == "too_old"


def test_unusable_points_are_rejected() -> None:
    ekf, _ = started_filter()
    x, P = ekf.estimate()
    y = x[:6].copy()
    y[2] = -0.01  # negative depth
    assert ekf.update(ekf.t, y).reason == "invalid"
    y = x[:6].copy()
    y[3] = y[0] + 1.0  # both points on one column
    assert ekf.update(ekf.t, y).reason == "invalid"
    assert_state_unchanged(ekf, x, P)


def test_wrong_shapes_and_bad_inputs_raise() -> None:
    ekf, _ = started_filter()
    x = ekf.x
    with pytest.raises(ValueError, match="nu"):
        ekf.predict(ekf.t + 0.02, np.zeros(5))
    with pytest.raises(ValueError, match="nu"):
        ekf.predict(ekf.t + 0.02, np.zeros((6, 1)))
    with pytest.raises(ValueError, match="nu"):
        ekf.predict(ekf.t + 0.02, np.full(6, np.nan))
    with pytest.raises(ValueError, match="backwards"):
        ekf.predict(ekf.t - 0.1, np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        ekf.predict(math.inf, np.zeros(6))
    with pytest.raises(ValueError, match="y"):
        ekf.update(ekf.t, np.zeros(5))
    with pytest.raises(ValueError, match="y"):
        ekf.update(ekf.t, x[:6].reshape(2, 3))
    with pytest.raises(ValueError, match="y"):
        ekf.initialize(0.0, np.zeros(7))
    with pytest.raises(ValueError, match="finite"):
        ekf.initialize(0.0, np.full(6, np.nan))
    np.testing.assert_array_equal(ekf.x, x)


def test_use_before_initialize_raises() -> None:
    ekf = FeatureEKF(MODEL, CONFIG)
    assert not ekf.initialized
    with pytest.raises(RuntimeError):
        ekf.predict(0.02, np.zeros(6))
    with pytest.raises(RuntimeError):
        ekf.update(0.0, np.zeros(6))
    with pytest.raises(RuntimeError):
        ekf.estimate()


@pytest.mark.parametrize(
    "changes",
    [
        {"history_s": 0.0},
        {"max_step_s": -1.0},
        {"meas_std_z_m": 0.0},
        {"point_noise_density": (0.0, -1.0, 0.0)},
        {"twist_noise_density": (1.0, 1.0)},
        {"gate_probability": 1.5},
        {"initial_std": (1.0,) * 9},
    ],
)
def test_bad_config_raises(changes: dict) -> None:
    with pytest.raises(ValueError):
        EKFConfig(**changes)


# --- the mechanics of the delayed update ------------------------------------------------------------


def test_out_of_order_arrivals_give_the_in_order_estimate() -> None:
    """Reprocessing is exact: frames arriving out of order end in the same estimate."""
    run = simulate(3, duration=3.0)
    in_order, _, _ = run_filter(run, CONFIG)
    swapped = list(run.measurements)
    for i in range(2, len(swapped) - 1, 4):  # some frames arrive after their successor
        (c1, _, y1), (c2, a2, y2) = swapped[i], swapped[i + 1]
        swapped[i], swapped[i + 1] = (c2, a2, y2), (c1, a2, y1)
    shuffled = replace(run, measurements=swapped)
    out_of_order, _, _ = run_filter(shuffled, CONFIG)
    # All frames that arrived before the end (the first initialized the filter).
    arrived = sum(1 for _, arrival, _ in run.measurements[1:] if arrival <= run.ticks[-1])
    assert out_of_order.counts["accepted"] == in_order.counts["accepted"] == arrived
    np.testing.assert_allclose(out_of_order.x, in_order.x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(out_of_order.P, in_order.P, rtol=1e-7, atol=1e-18)


def test_without_latency_both_modes_agree() -> None:
    run = simulate(4, duration=2.0)
    at_capture = [(c, c, y) for c, _, y in run.measurements]
    # Frames at multiples of 1/15 s are applied at the next tick, so give them the tick as capture.
    at_ticks = [(math.ceil(c / CONTROL_PERIOD - 1e-9) * CONTROL_PERIOD, 0.0, y) for c, _, y in at_capture]
    at_ticks = [(c, c, y) for c, _, y in at_ticks]
    zero_latency = replace(run, measurements=at_ticks)
    delayed, _, _ = run_filter(zero_latency, CONFIG)
    at_arrival, _, _ = run_filter(zero_latency, replace(CONFIG, delayed_update=False))
    np.testing.assert_allclose(delayed.x, at_arrival.x, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(delayed.P, at_arrival.P, rtol=1e-9, atol=1e-20)


def test_long_predictions_are_sub_stepped() -> None:
    y = np.concatenate(MODEL.points_on_columns(np.array([2e-4, 0.1, 0.02, 0.0195])))
    nu = np.array([0.01, 1e-3, 2e-4, 0.0, 0.01, 0.2])
    one = FeatureEKF(MODEL, CONFIG)
    many = FeatureEKF(MODEL, CONFIG)
    one.initialize(0.0, y)
    many.initialize(0.0, y)
    one.predict(0.1, nu)
    for k in range(1, 6):
        many.predict(0.02 * k, nu)
    np.testing.assert_allclose(one.x, many.x, rtol=1e-12)
    np.testing.assert_allclose(one.P, many.P, rtol=1e-10, atol=1e-22)
    assert one.t == many.t == 0.1


def test_predict_and_update_keep_the_state_consistent() -> None:
    """u on the columns with zero variance, xi = E(s1, s2) after an update, P symmetric PSD."""
    ekf, _ = started_filter()
    x, P = ekf.estimate()
    np.testing.assert_array_equal(x[[0, 3]], MODEL.intrinsics.columns)
    assert np.all(P[[0, 3], :] == 0.0) and np.all(P[:, [0, 3]] == 0.0)
    np.testing.assert_allclose(x[XI], MODEL.contour_features(x[S1], x[S2]), rtol=1e-6, atol=1e-9)
    np.testing.assert_array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > -1e-12 * np.abs(P).max()
    assert ekf.last_update_capture_time is not None and ekf.last_update_capture_time < ekf.t


def test_points_off_the_columns_are_slid_onto_them() -> None:
    """The extractor may return any two points of the line: the filter intersects it with the columns."""
    ekf, _ = started_filter()
    twin, _ = started_filter()
    s1, s2 = MODEL.points_on_columns(ekf.x[XI] + np.array([5e-5, 0.01, 0.0, 1e-5]))
    X1, X2 = MODEL.back_project(s1), MODEL.back_project(s2)
    # Two other points of the same 3D line, in the reverse order.
    elsewhere = np.concatenate([MODEL.project(X1 + 0.8 * (X2 - X1)), MODEL.project(X1 + 0.3 * (X2 - X1))])
    capture = ekf.t - 0.05
    on = ekf.update(capture, np.concatenate([s1, s2]))
    off = twin.update(capture, elsewhere)
    assert on.accepted and off.accepted
    np.testing.assert_allclose(twin.x, ekf.x, rtol=1e-9, atol=1e-12)


def test_history_stays_bounded() -> None:
    ekf, _ = started_filter(seconds=5.0)
    periods = CONFIG.history_s / CONTROL_PERIOD
    assert len(ekf._history.checkpoints) <= periods + 2
    assert len(ekf._history.measurements) <= CONFIG.history_s / FRAME_PERIOD + 2


def test_update_result_reports_the_lag_and_the_replay() -> None:
    ekf, _ = started_filter()
    result = ekf.update(ekf.t - 0.055, ekf.x[:6])
    assert isinstance(result, UpdateResult)
    assert result.accepted and result.lag_s == pytest.approx(0.055)
    assert result.innovation is not None and result.innovation.shape == (6,)
    assert result.reprocessed_steps >= 3  # 55 ms of 20 ms segments, one of them split


def test_chi2_quantiles() -> None:
    assert chi2_quantile(0.95, 1) == pytest.approx(3.841459, rel=1e-6)
    assert chi2_quantile(0.999, 4) == pytest.approx(18.466827, rel=1e-6)
    assert chi2_quantile(0.999, 6) == pytest.approx(22.457744, rel=1e-6)
    # Even degrees of freedom have a closed-form CDF: 1 - exp(-x/2) sum_{i < k/2} (x/2)^i / i!.
    for p, dof in ((0.025, 48), (0.975, 48), (0.5, 4)):
        half = chi2_quantile(p, dof) / 2
        cdf = 1.0 - math.exp(-half) * sum(half**i / math.factorial(i) for i in range(dof // 2))
        assert cdf == pytest.approx(p, abs=1e-9)


def test_consecutive_outliers_reacquire_the_contour() -> None:
    """A real jump (a corner, a push) fails the gate frame after frame: the filter must restart from
    the measurements instead of drifting away, while a single bad frame is still rejected."""
    model = TactileModel()
    ekf = FeatureEKF(model, EKFConfig(max_consecutive_outliers=2))
    before = np.concatenate(model.points_on_columns(np.array([0.0, 0.0, 0.0, 0.020])))
    after = np.concatenate(model.points_on_columns(np.array([-2e-3, -0.4, 0.0, 0.020])))
    nu = np.zeros(6)
    ekf.initialize(0.0, before)
    t = 0.0
    for _ in range(15):  # settle on the first contour
        t += 1 / 15
        ekf.predict(t, nu)
        assert ekf.update(t - 0.05, before).accepted
    t += 1 / 15
    ekf.predict(t, nu)
    first = ekf.update(t - 0.05, after)
    assert not first.accepted and first.reason == "outlier"
    t += 1 / 15
    ekf.predict(t, nu)
    second = ekf.update(t - 0.05, after)
    assert second.accepted and second.reason == "reacquired"
    assert ekf.t == pytest.approx(t)
    np.testing.assert_allclose(ekf.x[6:8], [-2e-3, -0.4], atol=1e-9)
    assert ekf.counts["reacquired"] == 1 and ekf.counts["outlier"] == 1


# --- the contour's curvature -------------------------------------------------------------------------


def follow_circle(
    config: EKFConfig, radius: float, speed: float, duration: float, seed: int = 0
) -> tuple[FeatureEKF, float, float]:
    """The filter while the sensor follows a circle of ``radius`` exactly (x along the tangent,
    yaw rate speed / radius): the contour's arc stands still in the image, so every frame shows
    the same two points (with a line extractor's noise); only the curvature explains that beta
    does not drift under the yaw rate. With the mean curvature and beta over the last 2 s."""
    rng = np.random.default_rng(seed)
    xi = np.array([3e-4, 0.0, 0.0, 0.0205])
    y_true = np.concatenate(MODEL.points_on_columns(xi))
    nu = np.array([speed, 0.0, 0.0, 0.0, 0.0, speed / radius])
    ekf = FeatureEKF(MODEL, config)
    ekf.initialize(0.0, y_true)
    frames = 0
    late: list[tuple[float, float]] = []
    for k in range(1, round(duration / CONTROL_PERIOD) + 1):
        t = k * CONTROL_PERIOD
        ekf.predict(t, nu)
        if t > duration - 2.0:
            late.append((ekf.curvature, ekf.x[7]))
        while (frames + 1) * FRAME_PERIOD <= t - 0.05:  # frames 50 ms old on arrival
            frames += 1
            y = y_true.copy()
            y[[1, 4]] += rng.normal(0.0, 3.0) + rng.normal(0.0, 1.0, 2)
            ekf.update(frames * FRAME_PERIOD, y)
    curvature, beta = np.mean(late, axis=0)
    return ekf, float(curvature), float(beta)


def test_the_curvature_state_converges_on_a_circle_and_keeps_beta_unbiased() -> None:
    radius, speed = 0.03, 0.01
    _, curvature, beta = follow_circle(EKFConfig(), radius, speed, duration=5.0)
    assert curvature == pytest.approx(1.0 / radius, rel=0.1)
    assert abs(beta) < 0.01  # the arc's chord between the columns is level
    # The other way round (a left-hand curve) and faster: the same, mirrored.
    _, curvature, beta_mirrored = follow_circle(EKFConfig(), -radius, 2 * speed, duration=5.0, seed=1)
    assert curvature == pytest.approx(-1.0 / radius, rel=0.1)
    assert abs(beta_mirrored) < 0.01
    # The paper's 10 states (and its point noise): beta lags the yaw rate for good.
    straight, curvature, beta_straight = follow_circle(
        EKFConfig(curvature_state=False, point_noise_density=(0.0, 500.0, 1e-8)), radius, speed, 5.0
    )
    assert curvature == 0.0 and straight.curvature_variance == 0.0
    assert abs(beta_straight) > 3 * abs(beta) and abs(beta_straight) > 0.02


def test_the_curvature_stays_near_zero_on_a_straight_contour_and_the_public_state_is_the_papers() -> None:
    ekf, curvature, beta = follow_circle(EKFConfig(), math.inf, 0.01, duration=5.0)
    assert abs(curvature) < 3.0 and abs(beta) < 0.01  # [1/m]: a radius beyond 30 cm
    x, P = ekf.estimate()
    assert x.shape == (N_STATES,) and P.shape == (N_STATES, N_STATES)
    assert np.all(np.linalg.eigvalsh(P) > -1e-12)
    with pytest.raises(ValueError, match="curvature_noise_density"):
        EKFConfig(curvature_noise_density=-1.0)
    with pytest.raises(ValueError, match="max_curvature"):
        EKFConfig(max_curvature=0.0)


def test_a_reacquisition_keeps_the_curvature() -> None:
    ekf, _, _ = follow_circle(EKFConfig(), 0.03, 0.01, duration=3.0)
    before = ekf.curvature
    t = ekf.t
    jumped = np.concatenate(MODEL.points_on_columns(np.array([2e-3, 0.3, 0.0, 0.0205])))
    results = [ekf.update(t - 0.01 * i, jumped) for i in (2, 1)]
    assert [r.reason for r in results] == ["outlier", "reacquired"]
    assert ekf.curvature == pytest.approx(before, rel=0.05)


def test_measurement_covariance_is_the_line_model() -> None:
    """R (built in Python floats) equals the line model written with numpy: offset and orientation
    of the line on the two v's (the orientation through the columns' lever about their midpoint,
    both growing with sec(theta)), the points' own v, u and Z noise; bit for bit."""
    model = TactileModel()
    columns = np.array(model.intrinsics.columns, dtype=float)
    lever = columns - columns.mean()
    for config in (EKFConfig(), EKFConfig(meas_std_offset_px=0.7, meas_std_orientation_rad=0.012)):
        for theta in (0.0, 0.3, -1.2, 1.5):
            secant2 = 1.0 / math.cos(theta) ** 2
            expected = np.zeros((6, 6))
            expected[np.ix_([1, 4], [1, 4])] = (
                config.meas_std_offset_px**2 * secant2 * np.ones((2, 2))
                + (config.meas_std_orientation_rad * secant2) ** 2 * np.outer(lever, lever)
                + config.meas_std_v_point_px**2 * np.eye(2)
            )
            expected[0, 0] = expected[3, 3] = config.meas_std_u_px**2
            expected[2, 2] = expected[5, 5] = config.meas_std_z_m**2
            np.testing.assert_array_equal(config.measurement_covariance(model, theta), expected)
