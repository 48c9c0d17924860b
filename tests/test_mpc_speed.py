"""benchmarks/mpc_speed.py in small: its JSON line, with each variant's ratios to the code as it is."""

from __future__ import annotations

import json
import math

import pytest

from tests.helpers import load_benchmark


def test_the_benchmark_times_every_node_and_each_variant(capsys: pytest.CaptureFixture[str]) -> None:
    benchmark = load_benchmark("mpc_speed")
    benchmark.main(["--no-ipopt", "--repeats", "1", "--seconds", "1.5", "--noise", "white"])
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    per_step = result["closed_loop_ms_per_step"]
    assert set(per_step) == {"bridge", "features", "estimator", "controller", "referee", "executor"}
    assert all(v >= 0.0 for v in per_step.values())
    assert result["realtime_factor"] > 0.0 and result["trial"]["simulated_s"] == pytest.approx(1.5)
    assert set(result["estimator_ms_per_step"]) == {"predict", "update", "sensor_twist", "rest"}
    expected = {"numpy arm", "referee at 25 Hz", "recorded, as vbt run", "recorded, raw channels only"}
    if not benchmark.ekf_compiled_already():
        expected.add("compiled EKF prediction")
    assert set(result["variants"]) == expected
    for figures in result["variants"].values():
        for key in ("bridge_cost_over_as_is", "estimator_cost_over_as_is", "realtime_factor_over_as_is"):
            assert math.isfinite(figures[key]) and figures[key] > 0.0
        assert set(figures["rmse_over_as_is"]) == {"r", "beta", "alpha", "delta"}
