"""Simulated feature measurements: the two tactile points as the segmenter would deliver them.

At each capture instant (``rate_hz``, 15 Hz for a GelSight Mini) the ground-truth reading is
corrupted the way a segmented contour line is: the whole line is offset perpendicular to itself
(std ``position_noise_px``, the NNaLF position error of the paper's Table I) and rotated about its
midpoint (std ``orientation_noise_rad``); each point's depth gets independent noise
(``depth_noise_m``). The points stay on their image columns. A frame may be dropped
(``drop_probability``) and becomes available after a latency drawn uniformly in ``latency_s``.

Every call draws the same amount of randomness, so a seeded run is reproducible whatever the
contact state or the drops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.sim.scenarios import MeasurementConfig
from shared.sim.touch_world import TouchReading
from shared.tactile_model import TactileModel

__all__ = ["FeatureMeasurement", "FeatureSensorSim"]


@dataclass(frozen=True, eq=False)
class FeatureMeasurement:
    """One measured frame: y = (s1, s2) (6,), NaN without contact."""

    capture_time: float  # when the image was taken [s]
    available_time: float  # when the features reach the estimator [s]
    contact: bool
    y: np.ndarray


class FeatureSensorSim:
    """Noisy, delayed, lossy feature measurements from ground-truth touch readings."""

    def __init__(self, config: MeasurementConfig, model: TactileModel, rng: np.random.Generator) -> None:
        self.config = config
        self.model = model
        self.rng = rng
        self.period = 1.0 / config.rate_hz

    def next_capture_time(self, t: float) -> float:
        """The first capture instant (a multiple of 1 / rate_hz) strictly after t [s]."""
        if not math.isfinite(t):
            raise ValueError(f"time must be finite, got {t}")
        k = math.floor(t * self.config.rate_hz + 1e-9) + 1
        return k * self.period

    def capture(self, t: float, reading: TouchReading) -> FeatureMeasurement | None:
        """The measurement of the frame captured at t [s], or None when the frame is dropped."""
        if not math.isfinite(t):
            raise ValueError(f"capture time must be finite, got {t}")
        cfg = self.config
        u = self.rng.random(2)  # drop, latency
        e_perp, e_orient, e_z1, e_z2 = self.rng.standard_normal(4)
        if u[0] < cfg.drop_probability:
            return None
        lo, hi = cfg.latency_s
        available = t + lo + u[1] * (hi - lo)
        if not reading.contact:
            return FeatureMeasurement(t, available, False, np.full(6, np.nan))
        s1 = np.array(reading.s1, dtype=float)
        s2 = np.array(reading.s2, dtype=float)
        du = s2[0] - s1[0]
        theta = math.atan2(s2[1] - s1[1], du)  # the line's orientation in the image
        u_mid = 0.5 * (s1[0] + s2[0])
        # A perpendicular offset d moves the line by d / cos(theta) along v; a rotation by e about
        # the midpoint changes its slope from tan(theta) to tan(theta + e) (e at theta = 0).
        offset = cfg.position_noise_px * e_perp / math.cos(theta)
        slope_change = math.tan(theta + cfg.orientation_noise_rad * e_orient) - math.tan(theta)
        for s, e_z in ((s1, e_z1), (s2, e_z2)):
            s[1] += offset + (s[0] - u_mid) * slope_change
            s[2] += cfg.depth_noise_m * e_z
        return FeatureMeasurement(t, available, True, np.concatenate([s1, s2]))
