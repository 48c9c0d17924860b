"""A speed governor on the measurements' latency: the slower the features arrive, the slower the sensor.

Each measurement tells the controller where the contour was when the frame was captured; the
estimator carries it forward to now with the arm's motion, but what the contour did meanwhile
(a curve, a corner coming into view) is unseen. The distance the sensor travels on such unseen
ground is the forward speed times the latency, so past a latency the loop was built for
(``full_speed_latency_s``, 0.1 s: the feature-level simulation's 40 to 70 ms and the
pipeline's 30 to 75 ms median stay under it) the forward speed is capped at
``vmax * full_speed_latency_s / latency``, which keeps that distance what it is at full speed.
The latency is a measurement's age at the first control step that uses it (capture to the
step: the segmenter, the hops, the estimator's tick), and the governor keeps the largest over
the last ``window_s``: it slows at once on a late frame and speeds up again only after a window
of prompt ones.

At feature level on ``hexagon`` at 1 cm/s (5 trials), with the simulated latency raised to 150
to 200 ms, β's RMSE is 0.048 to 0.050 rad without the governor and within the paper's 0.046
with it (``benchmarks/latency_sweep.py``). It never stops the arm: a measurement older than the
safety monitor's limit does that (shared/safety.py).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class LatencyGovernorConfig:
    """``full_speed_latency_s``: the latency up to which the forward speed is not capped [s];
    None turns the governor off. ``window_s``: how long a latency counts [s]."""

    full_speed_latency_s: float | None = 0.1
    window_s: float = 1.0

    def __post_init__(self) -> None:
        f = self.full_speed_latency_s
        if f is not None and not (isinstance(f, int | float) and math.isfinite(f) and f > 0):
            raise ValueError(f"full_speed_latency_s must be a positive time [s] or None (off), got {f!r}")
        w = self.window_s
        if not (isinstance(w, int | float) and math.isfinite(w) and w > 0):
            raise ValueError(f"window_s must be a positive time [s], got {w!r}")


class LatencyGovernor:
    """Feed it each control step's time and the capture time of the newest measurement in the
    estimate (``observe``); ``factor`` is then the share of vmax the sensor may move at."""

    def __init__(self, config: LatencyGovernorConfig | None = None) -> None:
        self.config = LatencyGovernorConfig() if config is None else config
        self._latest_capture_t: float | None = None
        self._recent: deque[tuple[float, float]] = deque()  # (step time, latency), oldest first

    def reset(self) -> None:
        self._latest_capture_t = None
        self._recent.clear()

    def observe(self, t: float, capture_t: float | None) -> None:
        """A control step at time t [s] with an estimate built on a measurement captured at
        ``capture_t`` [s] (None: none yet). A measurement counts once, at its first step; a
        capture time after t (clocks apart) or not a number is ignored."""
        if capture_t is None or not (math.isfinite(t) and math.isfinite(capture_t)):
            return
        if self._latest_capture_t is not None and capture_t <= self._latest_capture_t:
            return
        latency = t - capture_t
        if latency < 0.0:
            return
        self._latest_capture_t = capture_t
        self._recent.append((t, latency))

    def latency(self, t: float) -> float | None:
        """The largest latency first seen within the window before t [s], or None."""
        while self._recent and self._recent[0][0] < t - self.config.window_s:
            self._recent.popleft()
        return max((latency for _, latency in self._recent), default=None)

    def factor(self, t: float) -> float:
        """The cap on the forward speed at time t, as a share of vmax (1: no cap)."""
        full = self.config.full_speed_latency_s
        latency = self.latency(t)
        if full is None or latency is None or latency <= full:
            return 1.0
        return full / latency
