"""Trial metrics: settling time, completion, forward speed."""

import numpy as np
import pytest

from shared.sim.metrics import SETTLING_TOLERANCE, moving_average, settling_time, trial_metrics


def test_moving_average_is_trailing() -> None:
    x = np.arange(6, dtype=float)
    np.testing.assert_allclose(moving_average(x, 2), [0.0, 0.5, 1.5, 2.5, 3.5, 4.5])


def test_settling_time_of_a_decaying_error() -> None:
    dt = 0.02
    t = np.arange(0, 10, dt)
    errors = np.zeros((len(t), 4))
    errors[:, 0] = 5e-3 * np.exp(-t)  # r decays from 5 mm: within 1 mm after ln 5 = 1.61 s
    settle = settling_time(t, errors, dt)
    assert settle == pytest.approx(np.log(5e-3 / SETTLING_TOLERANCE["r"]) + 0.1, abs=0.06)


def test_never_settles_when_it_ends_outside() -> None:
    t = np.arange(0, 5, 0.02)
    errors = np.zeros((len(t), 4))
    errors[-20:, 1] = 0.5
    assert settling_time(t, errors, 0.02) is None


def test_trial_metrics() -> None:
    dt = 0.02
    t = np.arange(0, 10, dt)
    errors = np.zeros((len(t), 4))
    errors[: len(t) // 10, 0] = 2e-3  # off for the first second
    arc = 0.01 * t
    m = trial_metrics(
        times=t,
        feature_errors=errors,
        true_delta=np.full(len(t), 0.02),
        arc_progress=arc,
        covered_length=0.1,
        path_errors=np.abs(errors[:, 0]),
        solve_times_s=np.full(len(t), 1e-3),
        contour_length=0.1,
        contact_lost=False,
        dt=dt,
    )
    assert m.completed and m.completion == 1.0
    assert m.settling_time_s == pytest.approx(1.0, abs=0.25)
    assert m.mean_forward_speed == pytest.approx(0.01, rel=1e-2)
    assert m.rmse["r"] == pytest.approx(np.sqrt(0.1) * 2e-3, rel=1e-6)
    assert m.solve_time_ms["median"] == pytest.approx(1.0)
    lost = trial_metrics(
        times=t,
        feature_errors=errors,
        true_delta=np.full(len(t), 0.02),
        arc_progress=arc,
        covered_length=0.05,
        path_errors=np.abs(errors[:, 0]),
        solve_times_s=np.full(len(t), 1e-3),
        contour_length=0.1,
        contact_lost=True,
        dt=dt,
    )
    assert not lost.completed and lost.completion == pytest.approx(0.5)
