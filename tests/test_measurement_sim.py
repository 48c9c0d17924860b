"""Simulated feature measurements: noise statistics, latency, drops, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.sim import touch_world as tw
from shared.sim.measurement_sim import FeatureMeasurement, FeatureSensorSim
from shared.sim.scenarios import MeasurementConfig
from shared.sim.touch_world import TouchReading, TouchWorld
from shared.tactile_model import TactileModel

N = 20000


@pytest.fixture(scope="module")
def model() -> TactileModel:
    return TactileModel()


def reading_for(model: TactileModel, xi: np.ndarray) -> TouchReading:
    world = TouchWorld(tw.TouchObject("edge", tw.straight_edge(0.1)), model)
    reading = world.sense(world.sensor_pose_for_features(0.05, xi))
    assert reading.contact
    return reading


def collect(sim: FeatureSensorSim, reading: TouchReading, n: int = N) -> list[FeatureMeasurement | None]:
    return [sim.capture(k * sim.period, reading) for k in range(n)]


@pytest.mark.parametrize("beta", [0.0, 0.4])
def test_noise_statistics(model: TactileModel, beta: float) -> None:
    # The paper's white noise (the measured model's statistics: tests/test_measurement_model.py).
    cfg = MeasurementConfig(model="white", drop_probability=0.0)
    reading = reading_for(model, np.array([0.0005, beta, 0.02, 0.0195]))
    sim = FeatureSensorSim(cfg, model, np.random.default_rng(4))
    y = np.array([m.y for m in collect(sim, reading)])  # type: ignore[union-attr]
    s1, s2 = y[:, :3], y[:, 3:]
    np.testing.assert_allclose(s1[:, 0], 80.0)  # the points stay on their columns
    np.testing.assert_allclose(s2[:, 0], 240.0)
    theta = math.atan2(reading.s2[1] - reading.s1[1], 160.0)
    # Orientation error of the measured line in the image.
    orient = np.arctan2(s2[:, 1] - s1[:, 1], 160.0) - theta
    assert np.std(orient) == pytest.approx(cfg.orientation_noise_rad, rel=0.1)
    assert abs(np.mean(orient)) < 0.1 * cfg.orientation_noise_rad
    # Perpendicular offset of the line at its midpoint.
    mid = 0.5 * (s1[:, 1] + s2[:, 1]) - 0.5 * (reading.s1[1] + reading.s2[1])
    perp = mid * math.cos(theta)
    assert np.std(perp) == pytest.approx(cfg.position_noise_px, rel=0.1)
    assert abs(np.mean(perp)) < 0.1 * cfg.position_noise_px
    for measured, true in ((s1[:, 2], reading.s1[2]), (s2[:, 2], reading.s2[2])):
        assert np.std(measured - true) == pytest.approx(cfg.depth_noise_m, rel=0.1)
    assert abs(np.corrcoef(s1[:, 2], s2[:, 2])[0, 1]) < 0.05  # independent depths


def test_noiseless_measurement_is_the_truth(model: TactileModel) -> None:
    cfg = MeasurementConfig(
        model="white",
        position_noise_px=0.0,
        orientation_noise_rad=0.0,
        depth_noise_m=0.0,
        drop_probability=0.0,
    )
    reading = reading_for(model, np.array([-0.001, -0.3, 0.0, 0.0201]))
    m = FeatureSensorSim(cfg, model, np.random.default_rng(0)).capture(1.0, reading)
    assert m is not None and m.contact
    np.testing.assert_allclose(m.y, np.concatenate([reading.s1, reading.s2]), atol=1e-12)


def test_latency_range_and_drop_rate(model: TactileModel) -> None:
    cfg = MeasurementConfig()
    reading = reading_for(model, np.array([0.0, 0.0, 0.0, 0.02]))
    sim = FeatureSensorSim(cfg, model, np.random.default_rng(5))
    out = collect(sim, reading)
    kept = [m for m in out if m is not None]
    drop_rate = 1.0 - len(kept) / N
    assert drop_rate == pytest.approx(cfg.drop_probability, rel=0.1)
    latency = np.array([m.available_time - m.capture_time for m in kept])
    lo, hi = cfg.latency_s
    assert latency.min() >= lo and latency.max() <= hi
    assert latency.min() < lo + 0.001 and latency.max() > hi - 0.001
    assert np.mean(latency) == pytest.approx(0.5 * (lo + hi), rel=0.01)
    frames = np.array([m.capture_time for m in kept]) * cfg.rate_hz
    np.testing.assert_allclose(frames, np.round(frames), atol=1e-6)  # stamped at the capture instants


def test_no_contact_gives_a_nan_measurement(model: TactileModel) -> None:
    sim = FeatureSensorSim(MeasurementConfig(drop_probability=0.0), model, np.random.default_rng(6))
    m = sim.capture(0.2, TouchReading(False))
    assert m is not None and not m.contact and np.all(np.isnan(m.y)) and m.y.shape == (6,)
    assert m.capture_time == 0.2 and m.available_time > 0.2


def test_deterministic_and_independent_of_contact(model: TactileModel) -> None:
    reading = reading_for(model, np.array([0.0, 0.1, 0.0, 0.02]))
    lost = TouchReading(False)
    a = FeatureSensorSim(MeasurementConfig(), model, np.random.default_rng(7))
    b = FeatureSensorSim(MeasurementConfig(), model, np.random.default_rng(7))
    for k in range(200):
        t = k / 15.0
        ma = a.capture(t, reading)
        mb = b.capture(t, reading if k % 3 else lost)  # the same draws, whatever the contact
        assert (ma is None) == (mb is None)
        if ma is not None and mb is not None:
            assert ma.available_time == mb.available_time
            if k % 3:
                np.testing.assert_array_equal(ma.y, mb.y)


def test_next_capture_time(model: TactileModel) -> None:
    sim = FeatureSensorSim(MeasurementConfig(rate_hz=15.0), model, np.random.default_rng(0))
    assert sim.next_capture_time(0.0) == pytest.approx(1 / 15)
    assert sim.next_capture_time(1 / 15) == pytest.approx(2 / 15)
    assert sim.next_capture_time(0.1) == pytest.approx(2 / 15)
    assert sim.next_capture_time(-0.01) == pytest.approx(0.0)
    t, times = 0.0, []
    for _ in range(30):
        t = sim.next_capture_time(t)
        times.append(t)
    np.testing.assert_allclose(np.diff(times), 1 / 15, atol=1e-12)
    with pytest.raises(ValueError):
        sim.next_capture_time(math.inf)
