"""Trial metrics: what `summary.json` reports for each trial, computed from a trial's time series."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.tactile_model import FEATURE_NAMES

# A trial has settled once every true feature error stays inside these bounds for the rest of the
# trial. They are the precision the paper reports (sub-millimetre r, a few hundredths of a radian),
# with room for the measurement noise the controller reacts to.
SETTLING_TOLERANCE = {"r": 1.0e-3, "beta": 0.08, "alpha": 0.05, "delta": 0.3e-3}
# The errors are smoothed over this window before the test, so that one noisy sample does not
# reset the settling time (the controllers react to 15 Hz measurements).
SETTLING_SMOOTHING_S = 0.2


@dataclass(frozen=True)
class TrialMetrics:
    completed: bool
    completion: float
    contact_lost: bool
    settling_time_s: float | None
    mean_forward_speed: float | None
    rmse: dict[str, float]
    max_abs_error: dict[str, float]
    delta_range_m: tuple[float, float]
    path_error_rms_m: float
    solve_time_ms: dict[str, float]
    duration_s: float

    def to_json(self) -> dict:
        return {
            "completed": self.completed,
            "completion": self.completion,
            "contact_lost": self.contact_lost,
            "settling_time_s": self.settling_time_s,
            "mean_forward_speed": self.mean_forward_speed,
            "rmse": self.rmse,
            "max_abs_error": self.max_abs_error,
            "delta_range_m": list(self.delta_range_m),
            "path_error_rms_m": self.path_error_rms_m,
            "solve_time_ms": self.solve_time_ms,
            "duration_s": self.duration_s,
        }


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average along axis 0 (the first samples average what there is)."""
    if window <= 1:
        return values
    cumulative = np.cumsum(values, axis=0)
    out = cumulative.copy()
    out[window:] = cumulative[window:] - cumulative[:-window]
    counts = np.minimum(np.arange(1, len(values) + 1), window).reshape(-1, *([1] * (values.ndim - 1)))
    return out / counts


def settling_time(times: np.ndarray, feature_errors: np.ndarray, dt: float) -> float | None:
    """First time after which every smoothed |error| stays within SETTLING_TOLERANCE to the end."""
    if len(times) == 0:
        return None
    tolerance = np.array([SETTLING_TOLERANCE[name] for name in FEATURE_NAMES])
    smoothed = moving_average(np.abs(feature_errors), max(1, round(SETTLING_SMOOTHING_S / dt)))
    inside = np.all(smoothed <= tolerance, axis=1)
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    first = 0 if len(outside) == 0 else outside[-1] + 1
    return float(times[first] - times[0])


def trial_metrics(
    *,
    times: np.ndarray,
    feature_errors: np.ndarray,
    true_delta: np.ndarray,
    arc_progress: np.ndarray,
    covered_length: float,
    path_errors: np.ndarray,
    solve_times_s: np.ndarray,
    contour_length: float,
    contact_lost: bool,
    dt: float,
) -> TrialMetrics:
    """Metrics of one trial from its time series, all in SI units.

    `feature_errors` are the true errors xi_d - xi (N x 4) from first contact on, `arc_progress` the
    arc length covered along the contour at each sample (m, from the start), `covered_length` the
    arc length covered by the end of the trial, `contour_length` the length there was to cover,
    `path_errors` the contact point's distance from the true contour (m).
    """
    completion = float(np.clip(covered_length / contour_length, 0.0, 1.0))
    t_settle = settling_time(times, feature_errors, dt)
    mean_speed = None
    if t_settle is not None:
        i = int(np.searchsorted(times - times[0], t_settle))
        if i < len(times) - 1 and times[-1] > times[i]:
            mean_speed = float((arc_progress[-1] - arc_progress[i]) / (times[-1] - times[i]))
    rmse = {name: float(np.sqrt(np.mean(feature_errors[:, j] ** 2))) for j, name in enumerate(FEATURE_NAMES)}
    max_abs = {name: float(np.max(np.abs(feature_errors[:, j]))) for j, name in enumerate(FEATURE_NAMES)}
    solve_ms = solve_times_s * 1e3
    return TrialMetrics(
        completed=bool(not contact_lost and completion >= 0.999),
        completion=completion,
        contact_lost=contact_lost,
        settling_time_s=t_settle,
        mean_forward_speed=mean_speed,
        rmse=rmse,
        max_abs_error=max_abs,
        delta_range_m=(float(np.min(true_delta)), float(np.max(true_delta))),
        path_error_rms_m=float(np.sqrt(np.mean(path_errors**2))),
        solve_time_ms={
            "median": float(np.median(solve_ms)) if len(solve_ms) else 0.0,
            "p99": float(np.percentile(solve_ms, 99)) if len(solve_ms) else 0.0,
        },
        duration_s=float(times[-1] - times[0]) if len(times) else 0.0,
    )
