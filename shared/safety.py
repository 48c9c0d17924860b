"""The safety rules (docs/design.md, "Safety"): when the controller must stop the arm, and when it
may move it again.

Two pieces, both pure:

- :func:`assess` looks at what the controller knows at time t (the newest estimate, when it
  arrived, the measurement bookkeeping carried in it) and says whether a twist may be sent:
  :data:`Verdict.OK`, :data:`Verdict.WAIT` (no contact yet: hold still, not an error) or a
  :class:`StopReason`.
- :class:`SafetyMonitor` latches a stop: RUNNING -> STOPPED(reason) at the first bad verdict;
  STOPPED -> RUNNING only when the verdict is OK again *and* a measurement in contact was captured
  after the stop began *and*, with ``resume="on_request"``, someone asked for it after the stop
  (``vbt resume``). The controller publishes zero twists while it is not RUNNING.

Times are seconds on the controller's clock; stamps of measurements are on the same clock (one
host, or synchronised clocks).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

N_STATES = 10
DELTA_INDEX = 9  # delta in x = (s1, s2, xi)


class SafetyMode(enum.StrEnum):
    WAITING = "waiting"  # no contact yet: the arm is held still
    RUNNING = "running"
    STOPPED = "stopped"


class StopReason(enum.StrEnum):
    NO_CONTACT = "no_contact"  # no contour in the last frames
    OUT_OF_BAND = "out_of_band"  # delta outside the contact band
    STALE_MEASUREMENT = "stale_measurement"  # no measurement in contact for too long
    NO_ESTIMATE = "no_estimate"  # the estimator fell silent
    INVALID_ESTIMATE = "invalid_estimate"  # NaN, infinity or an impossible state
    SOLVER_FAILURE = "solver_failure"
    FAULT = "fault"  # a handler of the controller raised unexpectedly (a bug: see its health)
    OPERATOR = "operator"  # an operator's stop (the stop service): held until an operator's resume


class Verdict(enum.StrEnum):
    OK = "ok"
    WAIT = "wait"


# The paper's contact band on delta [m]: the safety stop's (with a margin) and VBT-MPC's soft
# constraint (shared/controllers/vbt_mpc.py).
CONTACT_BAND_M = (0.0182, 0.022)


@dataclass(frozen=True)
class SafetyConfig:
    contact_band: tuple[float, float] = CONTACT_BAND_M  # delta [m]
    band_margin: float = 0.5e-3  # tolerated excursion beyond the band before stopping [m]
    max_missing_frames: int = 3  # consecutive frames without a contour
    max_measurement_age_s: float = 0.35  # about 5 frames at 15 Hz, latency included
    max_estimate_age_s: float = 0.06  # 3 control periods at 50 Hz
    resume: Literal["auto", "on_request"] = "on_request"  # a simulation graph says "auto"

    def __post_init__(self) -> None:
        lo, hi = self.contact_band
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo < hi):
            raise ValueError(f"contact_band must be 0 < lo < hi [m], got {self.contact_band}")
        for name in ("band_margin", "max_measurement_age_s", "max_estimate_age_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"SafetyConfig.{name} must be finite and >= 0, got {value}")
        if self.max_missing_frames < 1:
            raise ValueError(f"max_missing_frames must be >= 1, got {self.max_missing_frames}")
        if self.resume not in ("auto", "on_request"):
            raise ValueError(f"resume must be 'auto' or 'on_request', got {self.resume!r}")


@dataclass(frozen=True)
class EstimateView:
    """What the controller knows of the newest estimate."""

    initialized: bool
    x: np.ndarray  # (10,)
    received_t: float  # when it arrived [s]
    last_contact_t: float | None  # capture time of the newest frame with a contour [s]
    missing_frames: int  # consecutive newest frames without a contour


def assess(
    config: SafetyConfig, t: float, estimate: EstimateView | None, has_run: bool
) -> Verdict | StopReason:
    """May a twist be sent at time t [s]? ``has_run``: the controller has moved the arm before.

    Before the first contact the answer is WAIT (hold still); once the arm has moved, anything
    that is not OK is a stop.
    """
    # Before the arm first moved, no estimate or no contact yet is waiting, not a fault.
    if estimate is None or t - estimate.received_t > config.max_estimate_age_s + 1e-9:
        return StopReason.NO_ESTIMATE if has_run else Verdict.WAIT
    if estimate.missing_frames >= config.max_missing_frames:
        return StopReason.NO_CONTACT if has_run else Verdict.WAIT
    if not estimate.initialized or estimate.last_contact_t is None:
        return StopReason.NO_CONTACT if has_run else Verdict.WAIT
    x = estimate.x
    if x.shape != (N_STATES,) or not np.all(np.isfinite(x)) or x[2] <= 0 or x[5] <= 0:
        return StopReason.INVALID_ESTIMATE
    if t - estimate.last_contact_t > config.max_measurement_age_s + 1e-9:
        return StopReason.STALE_MEASUREMENT
    lo, hi = config.contact_band
    if not lo - config.band_margin <= x[DELTA_INDEX] <= hi + config.band_margin:
        return StopReason.OUT_OF_BAND
    return Verdict.OK


@dataclass(frozen=True)
class Transition:
    """A change of the safety mode."""

    t: float
    mode: SafetyMode
    reason: StopReason | None


class SafetyMonitor:
    """The safety state machine: WAITING -> RUNNING <-> STOPPED(reason)."""

    def __init__(self, config: SafetyConfig | None = None) -> None:
        self.config = config or SafetyConfig()
        self.mode = SafetyMode.WAITING
        self.reason: StopReason | None = None
        self.since = 0.0
        self.has_run = False
        self._resume_requested_t: float | None = None
        self._operator_stop_t: float | None = None  # an operator's stop not yet resumed

    def operator_stop(self, t: float) -> Transition | None:
        """An operator's stop at time t: STOPPED until an operator's resume request, whatever
        ``resume`` says (an automatic resume would undo the operator's stop at the next frame)."""
        self._operator_stop_t = t
        if self.mode is SafetyMode.STOPPED:
            self.reason = StopReason.OPERATOR
            return None
        return self._enter(t, SafetyMode.STOPPED, StopReason.OPERATOR)

    def request_resume(self, t: float) -> None:
        """An operator's resume request at time t (needed with ``resume="on_request"``); it also
        lifts an operator's stop made before it (the other stop conditions still hold)."""
        self._resume_requested_t = t
        if self._operator_stop_t is not None and t >= self._operator_stop_t:
            self._operator_stop_t = None

    def resume_blocker(self, verdict: Verdict | StopReason, last_contact_t: float | None) -> str | None:
        """Why a stopped controller may not resume now (None: it may)."""
        if self.mode is not SafetyMode.STOPPED:
            return None
        stop_t = self._operator_stop_t
        if stop_t is not None and (self._resume_requested_t is None or self._resume_requested_t < stop_t):
            return "stopped by an operator: waiting for a resume request"
        if verdict is not Verdict.OK:
            return f"the stop condition holds: {verdict.value}"
        if last_contact_t is None or last_contact_t <= self.since:
            return "no measurement in contact since the stop"
        if self.config.resume == "on_request" and (
            self._resume_requested_t is None or self._resume_requested_t < self.since
        ):
            return "waiting for a resume request (vbt resume)"
        return None

    def update(
        self, t: float, verdict: Verdict | StopReason, last_contact_t: float | None
    ) -> Transition | None:
        """Apply the verdict at time t; the transition if the mode changed (resumes included)."""
        if isinstance(verdict, StopReason):
            if self.mode is SafetyMode.STOPPED:
                if self._operator_stop_t is None:  # an operator's stop blocks first, and says so
                    self.reason = verdict  # still stopped; report what blocks now
                return None
            return self._enter(t, SafetyMode.STOPPED, verdict)
        if verdict is Verdict.WAIT:
            if self.mode is SafetyMode.RUNNING:  # assess never waits once the arm moved
                return self._enter(t, SafetyMode.STOPPED, StopReason.NO_CONTACT)
            return None
        if self.mode is SafetyMode.WAITING:
            self.has_run = True
            return self._enter(t, SafetyMode.RUNNING, None)
        if self.mode is SafetyMode.STOPPED:
            if self.resume_blocker(verdict, last_contact_t) is not None:
                return None
            return self._enter(t, SafetyMode.RUNNING, None)
        return None

    def fail(self, t: float, reason: StopReason) -> Transition | None:
        """A stop found while computing the twist (a solver failure)."""
        return self.update(t, reason, None)

    def _enter(self, t: float, mode: SafetyMode, reason: StopReason | None) -> Transition:
        self.mode, self.reason, self.since = mode, reason, t
        if mode is SafetyMode.RUNNING:
            self.has_run = True
            self._operator_stop_t = None
        return Transition(t, mode, reason)

    @property
    def running(self) -> bool:
        return self.mode is SafetyMode.RUNNING
