"""What `vbt report` leaves out of its figures: decoded messages whose values no run produces.

A recording holds what travelled on the bus, forged messages included: an estimate of 1e300, a
covariance of infinities, a stamp a century ahead. Drawn, such values break the figures' scales
(matplotlib fails on them, or every real value collapses onto one pixel) and the RMSE. Each is
skipped with its reason, counted per stream, and the report says so; the rest is reported as usual.

The limits are far beyond anything physical (features and joint angles within 1 km or 1,000 rad,
rates within 1,000 per second, variances within 1e6, image points within 1e5 px) so that no real
recording loses a message.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shared.messages import ContourMeasurement, FeatureEstimate, Message, RefereeStatus

ABSURD_VALUE = 1e3  # [m, rad, m/s, rad/s, s]: no value of a run comes near
ABSURD_VARIANCE = 1e6  # a covariance's entries [m^2, rad^2]
ABSURD_PIXEL = 1e5  # a tactile point's image coordinates [px] (the image is a few hundred wide)
# A stamp this far from its stream's median is not of the run (a forged or corrupt one) [ns].
ABSURD_STAMP_SPREAD_NS = 24 * 3600 * 10**9
# Fields that may be NaN by design: before the first contact (FeatureEstimate.initialized False,
# ContourMeasurement.contact False) the numbers mean nothing.
_WAIVED = {FeatureEstimate: "initialized", ContourMeasurement: "contact"}
# The referee's NaN says "not known here" (no contact, no nearest point): only infinities and huge
# values are skipped.
_NAN_ALLOWED = (RefereeStatus,)
_LIMITS = {"P": ABSURD_VARIANCE, "curvature_var": ABSURD_VARIANCE, "covariance": ABSURD_VARIANCE}
_LIMITS |= {"s1": ABSURD_PIXEL, "s2": ABSURD_PIXEL, "corner": ABSURD_PIXEL}


@dataclass
class Skipped:
    """The messages left out of one stream, with the first reason given."""

    count: int = 0
    first_reason: str = ""
    reasons: dict[str, int] = field(default_factory=dict)

    def add(self, reason: str) -> None:
        self.count += 1
        self.first_reason = self.first_reason or reason
        kind = reason.split(":", 1)[0]
        self.reasons[kind] = self.reasons.get(kind, 0) + 1


def _values(value: Any) -> Iterable[float] | None:
    """The float values of a field, None for a field that holds none."""
    if isinstance(value, np.ndarray) and value.dtype.kind == "f":
        return value.ravel().tolist()
    if isinstance(value, float):
        return (value,)
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, float) for v in value):
        return value
    return None


def implausible(message: Message) -> str | None:
    """Why ``message`` holds values no run produces (None: it looks like one that ran)."""
    waiver = _WAIVED.get(type(message))
    if waiver is not None and not getattr(message, waiver):
        return None  # NaN by design; nothing of it is drawn
    nan_allowed = isinstance(message, _NAN_ALLOWED)
    for name in type(message).model_fields:
        values = _values(getattr(message, name))
        if values is None:
            continue
        limit = _LIMITS.get(name, ABSURD_VALUE)
        for v in values:
            if nan_allowed and math.isnan(v):
                continue
            if not math.isfinite(v):
                return f"non-finite: {name} holds {v}"
            if abs(v) > limit:
                return f"absurd: {name} holds {v:.3g} (beyond {limit:g})"
    return None


def sane_messages(messages: Sequence[Any], skipped: Skipped) -> list[Any]:
    """``messages`` (decoded, of one stream) without the implausible ones, counted in ``skipped``:
    values (:func:`implausible`), then stamps far from the stream's median stamp."""
    kept = []
    for m in messages:
        why = implausible(m)
        if why is None:
            kept.append(m)
        else:
            skipped.add(why)
    if not kept:
        return kept
    median = int(np.median([m.header.stamp_ns for m in kept]))
    out = []
    for m in kept:
        spread = m.header.stamp_ns - median
        if abs(spread) > ABSURD_STAMP_SPREAD_NS:
            skipped.add(f"absurd stamp: {spread / 1e9:.3g} s from the stream's median")
        else:
            out.append(m)
    return out


def warning_lines(skipped: dict[str, Skipped]) -> list[str]:
    """One line per stream that lost messages, for the console and the page."""
    return [
        f"{stream}: {s.count} message(s) skipped as implausible (first: {s.first_reason})"
        for stream, s in sorted(skipped.items())
        if s.count
    ]
