"""Drill (d), short: 40 s of the feature-level pipeline (with its logger) under `vbt up` on a
closed contour: no service's memory grows by 5 % after the warm-up, no queue grows, nothing is
restarted, and the recording is complete. No timing is asserted (a loaded machine lags; the
figures are the benchmark's: ``python benchmarks/drill_soak.py``)."""

from __future__ import annotations

from tests.helpers import load_benchmark


def test_a_short_soak_keeps_memory_and_queues_flat_and_records_everything() -> None:
    soak = load_benchmark("drill_soak")
    result = soak.run(False, level="feature", duration_s=40.0)
    assert result.get("why") is None, result
    assert result["samples"] >= 4, result
    assert result["rss_growth_worst"] < soak.RSS_GROWTH_LIMIT, result["rss_growth"]
    assert result["queues_growing"] == [], result["queues_growing"]
    assert result["restarts"] == {}, result["restarts"]
    record = result["recording"]
    assert record["complete"] and record["clean"] and record["sequence_gaps"] == {}, record
    assert result["passed"] is True
