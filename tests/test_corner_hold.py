"""Slow down, don't lose contact (shared/controllers/governor.py): the forward speed falls with
the newest measurement's age, and at a corner the sensor holds in place on a stale estimate until
a frame captured after the hold began arrives, then goes on. Scripted inputs: the core, each
controller, the controller node with a frame gap at a corner."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.controller import ControllerNode, ControllerNodeConfig, LatencyGovernorSection
from shared.controllers import CONTROLLERS, make_controller
from shared.controllers.corner import CornerObservation
from shared.controllers.governor import LatencyGovernor, LatencyGovernorConfig
from shared.messages import FeatureEstimate, Header
from shared.tactile_model import TactileModel

MODEL = TactileModel()
NS = 1_000_000_000
K = MODEL.intrinsics
HEXAGON_TURN = -math.pi / 3  # a gentle corner: followed by the law, told what the features do


def on_contour_state() -> np.ndarray:
    return MODEL.state_from_points(*MODEL.points_on_columns(np.array([0.0, 0.0, 0.0, 0.020])))


def corner_values(ahead_m: float) -> np.ndarray:
    """The hexagon's corner with its vertex ``ahead_m`` ahead of the optical axis, at 20 mm."""
    return np.array([K.cx + ahead_m * K.f / 0.02, K.cy, 0.02, HEXAGON_TURN, HEXAGON_TURN])


# --- the core ----------------------------------------------------------------------------------


def test_the_speed_falls_with_the_newest_measurements_age() -> None:
    governor = LatencyGovernor(LatencyGovernorConfig(full_speed_latency_s=0.1, full_speed_age_s=0.2))
    governor.observe(1.0, 0.96)  # 40 ms late: prompt
    assert governor.factor(1.0) == 1.0
    assert governor.factor(1.15) == 1.0  # 190 ms old: a frame period late, still full speed
    assert governor.age(1.26) == pytest.approx(0.3)
    assert governor.factor(1.26) == pytest.approx(0.2 / 0.3)  # no frame for a while: slower
    governor.observe(1.3, 1.26)  # then a prompt one: full speed again
    assert governor.factor(1.3) == 1.0
    off = LatencyGovernor(LatencyGovernorConfig(full_speed_latency_s=None, full_speed_age_s=None))
    off.observe(1.0, 0.5)
    assert off.factor(1.0) == 1.0
    with pytest.raises(ValueError):
        LatencyGovernorConfig(full_speed_age_s=-0.1)
    with pytest.raises(ValueError):
        LatencyGovernorConfig(corner_overdue_s=math.nan)


def test_the_corner_hold_waits_for_a_frame_captured_after_it_began() -> None:
    governor = LatencyGovernor(LatencyGovernorConfig(corner_overdue_s=0.25))
    governor.observe(1.0, 0.95)
    assert not governor.hold(1.0, at_corner=True)
    assert not governor.hold(1.3, at_corner=False)  # stale, but away from corners: the cap only
    assert governor.hold(1.3, at_corner=True) and governor.holding and governor.holds == 1
    governor.observe(1.32, 1.28)  # a late frame captured before the hold: the sensor was moving
    assert governor.hold(1.32, at_corner=True)
    governor.observe(1.5, 1.31)  # captured after the hold began, 190 ms late: go on
    assert not governor.hold(1.5, at_corner=True) and not governor.holding
    assert governor.holds == 1
    off = LatencyGovernor(LatencyGovernorConfig(corner_overdue_s=None))
    off.observe(1.0, 0.5)
    assert not off.hold(1.0, at_corner=True)


def test_a_latency_that_stays_high_holds_nothing() -> None:
    """Every 15 Hz frame 250 ms late: the latency cap slows the sensor for it; the newest frame
    is never overdue beyond that latency, so the sensor never stops (it would crawl through
    every corner, a frame at a time)."""
    governor = LatencyGovernor()
    for k in range(100):  # 50 Hz steps over 2 s
        t = 1.0 + k * 0.02
        governor.observe(t, math.floor((t - 0.25) * 15) / 15)
        assert not governor.hold(t, at_corner=True), t
    assert governor.factor(3.0) == pytest.approx(0.1 / governor.latency(3.0))


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_each_controller_holds_in_place_at_a_corner_and_only_there(name: str) -> None:
    x = on_contour_state()
    controller = make_controller(name, MODEL, vmax=0.01)
    controller.step(0.0, x)
    assert not controller.corner_in_view
    free = controller.step(0.02, x, hold=True)  # no corner tracked: the hold does nothing
    assert free.ok and free.twist[0] > 1e-3
    corner = CornerObservation(corner_values(5e-3), 0.03)
    moving = controller.step(0.04, x, corner=corner)
    assert moving.ok and moving.twist[0] > 1e-3 and controller.corner_in_view
    held = controller.step(0.06, x, corner=corner, hold=True)
    assert held.ok and not np.any(held.twist) and held.forward_speed_desired == 0.0, name
    assert controller.corner_in_view  # the corner is still tracked, where it was
    again = controller.step(0.08, x, corner=CornerObservation(corner_values(5e-3), 0.07))
    assert again.ok and again.twist[0] > 1e-3, name


# --- the controller node: a frame gap at a corner ------------------------------------------------


def node(enabled: bool = True) -> ControllerNode:
    governor = LatencyGovernorSection(enabled=enabled)  # a frame 0.15 s overdue holds at a corner
    config = ControllerNodeConfig(name="ibvs", vmax_mps=0.01, latency_governor=governor)
    n = ControllerNode(config, make_controller("ibvs", MODEL, vmax=0.01))
    n.start(0)
    return n


def estimate(t_s: float, capture_s: float, corner: np.ndarray | None) -> FeatureEstimate:
    stamp = round(capture_s * NS)
    return FeatureEstimate(
        header=Header(stamp_ns=round(t_s * NS)),
        initialized=True,
        x=on_contour_state(),
        P=np.eye(10) * 1e-6,
        last_measurement_stamp_ns=stamp,
        last_contact_stamp_ns=stamp,
        applied_measurement_stamp_ns=stamp,
        corner=corner,
        corner_stamp_ns=None if corner is None else stamp,
    )


LOST = range(153, 156)  # frames (15 Hz, numbered from t = 0) that never arrive: 10.2 to 10.33 s


def run(n: ControllerNode, corner: bool) -> list[tuple[float, float, float]]:
    """Estimates at 50 Hz from 10 s to 10.7 s, each on the newest 15 Hz frame that has arrived
    (40 ms after its capture), the frames of LOST never; the vertex 5 mm ahead in each frame
    (``corner``). Each step's (t, v_x, v_xd)."""
    out = []
    for k in range(1, 36):
        t = 10.0 + k * 0.02
        frame = math.floor((t - 0.04) * 15 + 1e-9)
        while frame in LOST:
            frame -= 1
        capture = frame / 15
        message = estimate(t, capture, corner_values(5e-3) if corner else None)
        emits = n.on_input("estimate", message, round(t * NS))
        twist = next(e.message for e in emits if e.stream == "twist")
        out.append((t, float(twist.twist[0]), float(twist.forward_speed_desired)))
    return out


def test_late_frames_at_a_corner_stop_the_sensor_in_place_then_it_goes_on() -> None:
    """Three frames lost (the newest grows 0.29 s old, under the safety monitor's 0.35 s): at the
    corner v_x falls to 0 once the newest frame is overdue and comes back when the first frame
    captured after that arrives; away from corners the sensor only slows down; with the governor
    off it drives on at full speed."""
    n = node()
    steps = run(n, corner=True)
    held = [t for t, v_x, _ in steps if v_x == 0.0]
    assert held, steps
    # The newest frame (10.13 s) 0.15 s overdue: older than the window's largest latency (the
    # 40 ms and up to two 50 Hz steps, 80 ms at most here) by more than 0.15 s, at 10.38 s.
    assert held[0] == pytest.approx(10.38)
    assert held[-1] == pytest.approx(10.42)  # frame 156 (10.4 s) arrives at 10.44 s: it goes on
    assert all(v_x > 1e-3 for t, v_x, _ in steps if t < held[0] or t > held[-1]), steps
    details = n.health_details()
    assert details["corner_holds"] == 1 and details["corner_held_steps"] == len(held) == 3
    assert not details["corner_holding"] and n.safety.running
    # Away from corners: slower (the age's cap, 0.2 s / 0.29 s at the worst) but never held.
    straight = run(node(), corner=False)
    assert all(v_x > 1e-3 for _, v_x, _ in straight)
    assert 0.006 < min(v_xd for _, _, v_xd in straight) < 0.0075
    off = run(node(enabled=False), corner=True)
    assert all(v_x > 1e-3 for _, v_x, _ in off)
