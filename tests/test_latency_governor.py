"""The latency governor (shared/controllers/governor.py): the forward speed capped at
vmax * full_speed_latency_s / latency, in the core, in the controller node and in closed loop."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from services.controller import ControllerNode, ControllerNodeConfig, LatencyGovernorSection
from services.graph import FEATURE_GRAPH, load_graph
from shared.controllers import ControlStatus, make_controller
from shared.controllers.governor import LatencyGovernor, LatencyGovernorConfig
from shared.messages import FeatureEstimate, Header
from shared.tactile_model import TactileModel
from tests.helpers import load_benchmark

MODEL = TactileModel()
NS = 1_000_000_000
ON_CONTOUR = np.array([0.0, 0.0, 0.0, 0.020])


def on_contour_state() -> np.ndarray:
    return MODEL.state_from_points(*MODEL.points_on_columns(ON_CONTOUR))


# --- the core ----------------------------------------------------------------------------------


def test_prompt_measurements_leave_full_speed() -> None:
    governor = LatencyGovernor()
    for k in range(50):  # 15 Hz frames 90 ms old at their first step: under 0.1 s
        governor.observe(0.1 + k / 15, k / 15 + 0.01)
    assert governor.latency(0.1 + 49 / 15) == pytest.approx(0.09)
    assert governor.factor(0.1 + 49 / 15) == 1.0


def test_a_late_measurement_caps_the_speed_for_a_window_then_it_recovers() -> None:
    governor = LatencyGovernor(LatencyGovernorConfig(full_speed_latency_s=0.1, window_s=1.0))
    governor.observe(1.0, 0.95)
    governor.observe(1.3, 1.05)  # 250 ms late
    assert governor.factor(1.3) == pytest.approx(0.1 / 0.25)
    for k in range(1, 30):  # then prompt ones, 50 ms old
        governor.observe(1.3 + k / 15, 1.25 + k / 15)
    assert governor.factor(2.2) == pytest.approx(0.4)  # the late one is still within the window
    assert governor.factor(2.35) == 1.0  # it has left the window


def test_a_measurement_counts_once_and_nonsense_is_ignored() -> None:
    # The latency alone (the age's cap, 0.2 s / 0.83 s at 1.8 s: tests/test_corner_hold.py).
    governor = LatencyGovernor(LatencyGovernorConfig(full_speed_age_s=None))
    governor.observe(1.0, 0.97)
    governor.observe(1.5, 0.97)  # the same measurement, still the newest at a later step
    governor.observe(1.6, math.nan)
    governor.observe(1.7, None)
    governor.observe(1.8, 2.5)  # captured "after" the step: clocks apart, not a latency
    assert governor.latency(1.8) == pytest.approx(0.03) and governor.factor(1.8) == 1.0
    off = LatencyGovernor(LatencyGovernorConfig(full_speed_latency_s=None, full_speed_age_s=None))
    off.observe(1.0, 0.2)
    assert off.factor(1.0) == 1.0
    governor.reset()
    assert governor.latency(2.0) is None
    for bad in ({"full_speed_latency_s": 0.0}, {"full_speed_latency_s": math.inf}, {"window_s": -1.0}):
        with pytest.raises(ValueError):
            LatencyGovernorConfig(**bad)


@pytest.mark.parametrize("name", ["vbt-mpc", "ibvs", "decoupled"])
def test_each_controller_keeps_to_the_speed_limit_it_is_given(name: str) -> None:
    controller = make_controller(name, MODEL, vmax=0.01)
    x = on_contour_state()
    free = controller.step(0.0, x)
    assert free.ok and free.forward_speed_desired == pytest.approx(0.01)
    controller.reset()
    capped = controller.step(0.0, x, speed_limit=0.004)
    assert capped.ok and capped.forward_speed_desired == pytest.approx(0.004)
    assert capped.twist[0] <= 0.004 + 1e-9
    for bad in (math.nan, -0.001, "fast"):
        controller.reset()
        out = controller.step(0.0, x, speed_limit=bad)  # type: ignore[arg-type]
        assert out.status is ControlStatus.INVALID_INPUT and not np.any(out.twist)


# --- the controller node -----------------------------------------------------------------------


def node(enabled: bool = True) -> ControllerNode:
    governor = LatencyGovernorSection(enabled=enabled, full_speed_latency_s=0.1)
    config = ControllerNodeConfig(name="ibvs", vmax_mps=0.01, latency_governor=governor)
    controller = make_controller("ibvs", MODEL, vmax=0.01)
    n = ControllerNode(config, controller)
    n.start(0)
    return n


def estimate(t_s: float, capture_s: float) -> FeatureEstimate:
    stamp = round(t_s * NS)
    return FeatureEstimate(
        header=Header(stamp_ns=stamp),
        initialized=True,
        x=on_contour_state(),
        P=np.eye(10) * 1e-6,
        last_measurement_stamp_ns=round(capture_s * NS),
        last_contact_stamp_ns=round(capture_s * NS),
        applied_measurement_stamp_ns=round(capture_s * NS),
    )


def forward_speeds(n: ControllerNode, latency_s: float, steps: int = 50) -> list[float]:
    """Estimates at 50 Hz, each built on a frame of the 15 Hz stream ``latency_s`` old at its
    capture's first step: the commanded desired forward speeds."""
    out = []
    for k in range(1, steps + 1):
        t = 10.0 + k * 0.02  # the node started at 0
        capture = math.floor((t - latency_s) * 15) / 15
        emits = n.on_input("estimate", estimate(t, capture), round(t * NS))
        twist = next(e.message for e in emits if e.stream == "twist")
        out.append(twist.forward_speed_desired)
    return out


def test_the_node_slows_the_sensor_on_late_measurements_and_says_so() -> None:
    prompt, late, off = node(), node(), node(enabled=False)
    assert forward_speeds(prompt, 0.04)[-1] == pytest.approx(0.01)
    speeds = forward_speeds(late, 0.2)
    assert speeds[-1] == pytest.approx(0.01 * 0.1 / late.latency_s) and late.latency_s >= 0.2
    assert 0.003 < speeds[-1] < 0.005
    details = late.health_details()
    assert details["speed_factor"] == pytest.approx(0.1 / late.latency_s, abs=1e-3)
    assert forward_speeds(off, 0.2)[-1] == pytest.approx(0.01)  # off: the paper's behaviour


# --- closed loop -------------------------------------------------------------------------------


def test_late_measurements_on_the_hexagon_stay_within_the_papers_rmse_only_with_the_governor(
    tmp_path: Path,
) -> None:
    """Trial 1 of the hexagon at 1 cm/s with the measurements 150 to 200 ms late (feature level):
    over the paper's beta RMSE without the governor, within it with (benchmarks/latency_sweep.py
    is the whole sweep)."""
    sweep = load_benchmark("latency_sweep")
    scenario = str(sweep.delayed_scenario("hexagon", (0.15, 0.20), tmp_path))
    on = sweep.run_one(scenario, 0.01, "governor", 1)
    off = sweep.run_one(scenario, 0.01, "off", 1)
    assert on["completed"] == off["completed"] == 1
    assert on["within_paper"] and not off["within_paper"], (on, off)
    assert on["worst_rmse"]["beta"] < 0.8 * off["worst_rmse"]["beta"]
    assert on["duration_s"] > 1.2 * off["duration_s"]  # the price: a slower loop


def test_the_shipped_graph_has_the_governor_on() -> None:
    governor = load_graph(FEATURE_GRAPH).controller.latency_governor
    assert governor.enabled and governor.full_speed_latency_s == pytest.approx(0.1)


def test_the_sweep_rejects_bad_arguments() -> None:
    sweep = load_benchmark("latency_sweep")
    with pytest.raises(SystemExit):
        sweep.main(["--latencies-ms", "200-100"])
    with pytest.raises(SystemExit):
        sweep.main(["--scenarios", "nowhere:0.01"])
    assert sweep.parse_latency("150-200") == (0.15, 0.2)
