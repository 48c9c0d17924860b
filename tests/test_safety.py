"""The safety rules: when the controller must stop the arm, and when it may move it again."""

import numpy as np
import pytest

from shared.safety import (
    EstimateView,
    SafetyConfig,
    SafetyMode,
    SafetyMonitor,
    StopReason,
    Verdict,
    assess,
)
from shared.tactile_model import TactileModel

MODEL = TactileModel()
CONFIG = SafetyConfig(resume="auto")


def state(delta: float = 0.020) -> np.ndarray:
    return MODEL.state_from_points(*MODEL.points_on_columns(np.array([0.0, 0.0, 0.0, delta])))


def view(
    t: float = 1.0,
    delta: float = 0.020,
    last_contact: float | None = 0.95,
    missing: int = 0,
    initialized: bool = True,
    x: np.ndarray | None = None,
) -> EstimateView:
    return EstimateView(initialized, state(delta) if x is None else x, t, last_contact, missing)


def test_waits_until_a_contour_was_seen() -> None:
    assert assess(CONFIG, 0.0, None, has_run=False) is Verdict.WAIT
    assert assess(CONFIG, 0.0, view(0.0, last_contact=None, initialized=False), has_run=False) is Verdict.WAIT
    assert assess(CONFIG, 1.0, view(), has_run=False) is Verdict.OK


def test_each_rule_stops() -> None:
    assert assess(CONFIG, 1.0, view(missing=3), True) is StopReason.NO_CONTACT
    assert assess(CONFIG, 1.0, view(missing=2), True) is Verdict.OK
    assert assess(CONFIG, 1.0, view(last_contact=0.6), True) is StopReason.STALE_MEASUREMENT
    assert assess(CONFIG, 1.0, view(last_contact=0.66), True) is Verdict.OK
    assert assess(CONFIG, 1.0, view(delta=0.0230), True) is StopReason.OUT_OF_BAND
    assert assess(CONFIG, 1.0, view(delta=0.0170), True) is StopReason.OUT_OF_BAND
    assert assess(CONFIG, 1.0, view(delta=0.0224), True) is Verdict.OK  # inside the tolerated margin
    bad = state()
    bad[3] = np.nan
    assert assess(CONFIG, 1.0, view(x=bad), True) is StopReason.INVALID_ESTIMATE
    assert assess(CONFIG, 1.0, view(x=np.zeros(5)), True) is StopReason.INVALID_ESTIMATE
    # The estimate itself is old: the estimator fell silent (3 periods at 50 Hz).
    assert assess(CONFIG, 1.07, view(t=1.0), True) is StopReason.NO_ESTIMATE
    assert assess(CONFIG, 1.05, view(t=1.0, last_contact=1.0), True) is Verdict.OK
    assert assess(CONFIG, 1.0, None, has_run=True) is StopReason.NO_ESTIMATE
    # Once the arm moved, an estimator that starts over (not initialised) is no contact.
    assert assess(CONFIG, 1.0, view(initialized=False, last_contact=None), True) is StopReason.NO_CONTACT


def test_monitor_latches_a_stop_and_resumes_on_fresh_contact() -> None:
    monitor = SafetyMonitor(CONFIG)
    assert monitor.mode is SafetyMode.WAITING
    assert monitor.update(0.0, Verdict.WAIT, None) is None
    start = monitor.update(0.1, Verdict.OK, 0.05)
    assert start is not None and start.mode is SafetyMode.RUNNING
    stop = monitor.update(1.0, StopReason.NO_CONTACT, 0.8)
    assert stop is not None and (stop.mode, stop.reason) == (SafetyMode.STOPPED, StopReason.NO_CONTACT)
    # OK again, but the newest contact is older than the stop: stay stopped.
    assert monitor.update(1.1, Verdict.OK, 0.9) is None and monitor.mode is SafetyMode.STOPPED
    assert monitor.resume_blocker(Verdict.OK, 0.9) == "no measurement in contact since the stop"
    resumed = monitor.update(1.2, Verdict.OK, 1.15)
    assert resumed is not None and resumed.mode is SafetyMode.RUNNING and monitor.reason is None


def test_resume_on_request_needs_a_request_after_the_stop() -> None:
    monitor = SafetyMonitor(SafetyConfig(resume="on_request"))
    monitor.update(0.0, Verdict.OK, 0.0)
    monitor.request_resume(0.5)  # before the stop: does not count
    monitor.update(1.0, StopReason.OUT_OF_BAND, 0.9)
    assert monitor.update(1.5, Verdict.OK, 1.4) is None
    assert "vbt resume" in (monitor.resume_blocker(Verdict.OK, 1.4) or "")
    monitor.request_resume(1.6)
    assert monitor.update(1.7, Verdict.OK, 1.65) is not None and monitor.running


def test_a_stop_while_stopped_reports_what_blocks_now() -> None:
    monitor = SafetyMonitor(CONFIG)
    monitor.update(0.0, Verdict.OK, 0.0)
    monitor.update(1.0, StopReason.NO_CONTACT, 0.9)
    assert monitor.update(1.1, StopReason.STALE_MEASUREMENT, 0.9) is None
    assert monitor.reason is StopReason.STALE_MEASUREMENT and monitor.since == 1.0


@pytest.mark.parametrize(
    "kwargs",
    [{"contact_band": (0.02, 0.01)}, {"max_missing_frames": 0}, {"resume": "never"}, {"band_margin": -1.0}],
)
def test_bad_config_is_an_error(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        SafetyConfig(**kwargs)


def test_before_the_first_motion_no_contact_is_waiting_and_the_default_resume_is_on_request() -> None:
    # A sensor that starts off the contour, or whose estimator is slow to start, waits.
    assert assess(CONFIG, 1.0, view(missing=5), has_run=False) is Verdict.WAIT
    assert assess(CONFIG, 1.2, view(t=1.0), has_run=False) is Verdict.WAIT
    # But a start pressed out of the band is a stop even before moving.
    assert assess(CONFIG, 1.0, view(delta=0.017), has_run=False) is StopReason.OUT_OF_BAND
    assert SafetyConfig().resume == "on_request"  # a robot resumes by itself only if told to
