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
with it (``benchmarks/latency_sweep.py``).

Two more rules, on the newest measurement's age now (the step's time minus its capture), which
keeps growing while no frame arrives (a late frame's latency is known only once it is in):

- its age past ``full_speed_age_s`` (0.2 s: a prompt frame's latency plus a frame period stay
  under it) caps the forward speed at ``vmax * full_speed_age_s / age`` too, so the sensor slows
  while it waits for a late frame, before the safety monitor's limit (0.35 s) would stop it;
- at a corner (one the controller tracks: the features describe the contour worst there, and a
  corner passed on a stale estimate is where contact is lost) a frame overdue, the newest
  measurement's age beyond the largest latency of the window by more than ``corner_overdue_s``
  (0.15 s: two frame periods at 15 Hz, so one dropped frame is not), holds the sensor in place
  (``hold``: a zero twist, the pose and the contact kept) until a measurement captured after the
  hold began is in the estimate: the sensor has not moved since, so that frame shows the contour
  where the sensor is, however late it arrived. Then it goes on. A latency that stays high holds
  nothing (the cap above slows for it): held at every frame, the sensor would crawl through each
  corner (on the hexagon at 200-260 ms, past the trial's time limit).

It never stops the arm for safety: a measurement older than the safety monitor's limit does
that (shared/safety.py), and the monitor's stop is what leaves the corner hold behind if no
frame comes at all.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class LatencyGovernorConfig:
    """``full_speed_latency_s``: the latency up to which the forward speed is not capped [s];
    None turns that cap off. ``window_s``: how long a latency counts [s]. ``full_speed_age_s``:
    the newest measurement's age up to which the speed is not capped [s]; ``corner_overdue_s``:
    how far the age may exceed the window's largest latency before the sensor holds in place at
    a corner [s] (None: either rule off)."""

    full_speed_latency_s: float | None = 0.1
    window_s: float = 1.0
    full_speed_age_s: float | None = 0.2
    corner_overdue_s: float | None = 0.15

    def __post_init__(self) -> None:
        for name in ("full_speed_latency_s", "full_speed_age_s", "corner_overdue_s"):
            f = getattr(self, name)
            if f is not None and not (isinstance(f, int | float) and math.isfinite(f) and f > 0):
                raise ValueError(f"{name} must be a positive time [s] or None (off), got {f!r}")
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
        self._hold_since: float | None = None  # when the corner hold began [s]
        self.holds = 0  # corner holds begun

    def reset(self) -> None:
        self._latest_capture_t = None
        self._recent.clear()
        self._hold_since = None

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

    def age(self, t: float) -> float | None:
        """The newest measurement's age at time t [s] (None: none yet)."""
        capture = self._latest_capture_t
        return None if capture is None or not math.isfinite(t) else max(0.0, t - capture)

    def factor(self, t: float) -> float:
        """The cap on the forward speed at time t, as a share of vmax (1: no cap)."""
        factor = 1.0
        full = self.config.full_speed_latency_s
        latency = self.latency(t)
        if full is not None and latency is not None and latency > full:
            factor = full / latency
        full_age, age = self.config.full_speed_age_s, self.age(t)
        if full_age is not None and age is not None and age > full_age:
            factor = min(factor, full_age / age)
        return factor

    @property
    def holding(self) -> bool:
        """Whether the corner hold is on (as of the last ``hold`` call)."""
        return self._hold_since is not None

    def hold(self, t: float, at_corner: bool) -> bool:
        """Whether the sensor must hold in place at time t [s] (see the module doc). ``at_corner``:
        the controller tracks a corner. Call it once a control step, after ``observe``."""
        limit = self.config.corner_overdue_s
        capture = self._latest_capture_t
        if limit is None or not at_corner or capture is None:
            self._hold_since = None
            return False
        if self._hold_since is not None:
            if capture > self._hold_since:  # a frame of the sensor at rest: go on
                self._hold_since = None
            return self._hold_since is not None
        age, latency = self.age(t), self.latency(t)
        if age is not None and age - (latency or 0.0) > limit:
            self._hold_since = t
            self.holds += 1
            return True
        return False
