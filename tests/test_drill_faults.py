"""Drill (b), short: SIGKILL and SIGSTOP of each service of the feature-level pipeline under `vbt up`,
once each, while the arm moves. No applied twist outside the bridge's bounds, none built on a stale
measurement, and (``resume = "auto"``) motion again after every restart; with ``resume =
"on_request"`` never before the operator's resume. How soon motion comes back is the benchmark's
figure (``python benchmarks/drill_faults.py``), not asserted: a loaded machine lags."""

from __future__ import annotations

from tests.helpers import load_benchmark


def test_kills_and_stops_of_every_service_never_move_the_arm_out_of_bounds_or_on_stale_features() -> None:
    drill = load_benchmark("drill_faults")
    result = drill.run(False, level="feature", resume="auto")
    assert result["why"] is None, result
    assert result["faults"] == 2 * len(result["services"]) and "controller" in result["services"], result
    assert result["out_of_bounds"] == 0, result["out_of_bounds_first"]
    assert result["stale_motion"] == 0, result["stale_motion_first"]
    assert result["watch_errors"] == 0
    assert all(f["resume_s"] is not None for f in result["per_fault"]), result["per_fault"]


def test_with_resume_on_request_a_restarted_controller_never_moves_the_arm_by_itself() -> None:
    drill = load_benchmark("drill_faults")
    result = drill.run(False, level="feature", resume="on_request", services=("controller", "estimator"))
    assert result["why"] is None, result
    assert result["moved_before_resume"] == [], result["per_fault"]
    assert result["out_of_bounds"] == 0 and result["stale_motion"] == 0, result
    # And the operator's resume does move it again.
    assert all(f["moved_after_resume_s"] is not None for f in result["per_fault"]), result["per_fault"]
