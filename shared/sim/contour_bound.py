"""What no controller can follow: bounds from the sensor's view and the ridge, not from a failure.

The features of the paper (and the corner feature) describe one contour seen through the gel's
window. Three kinds of contour break that, whatever the controller does:

- **a corner sharper than the gel resolves.** At a vertex with interior angle phi (``pi - |turn|``)
  the two ridges, each ``ridge_width`` wide, run merged for ``ridge_width / sin(phi)`` from the
  vertex. With the sensor at the vertex, the outgoing edge is a line of its own only if that merged
  stretch ends inside the view's half-height ``rho`` (the short side at the gel's rest surface):
  ``|turn| <= pi - asin(ridge_width / rho)``, 164.7 degrees for the GelSight Mini and a 2 mm ridge;
- **a bend tighter than the columns span.** The contour must cross both image columns (``c/2``
  either side of the centre) inside the view: a circle of radius ``R`` through the centre leaves
  the view before the columns unless ``R >= ((c/2)^2 + rho^2) / (2 rho)`` (5.4 mm);
- **two pieces of the contour in one view.** Parts of the contour that are not neighbours along it
  and closer than the gel's half-diagonal are seen together: the features of one contour no longer
  exist there.

:func:`check_contour` says which of these a contour breaks. It is what the generalization benchmark
counts a contour "beyond the bound" by, before any trial runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.tactile_model import SensorIntrinsics

__all__ = ["ContourBounds", "Followability", "check_contour"]


@dataclass(frozen=True)
class ContourBounds:
    """The bounds for one sensor and ridge width [m] (see the module doc)."""

    max_turn_rad: float
    min_radius_m: float
    min_clearance_m: float

    @classmethod
    def for_sensor(
        cls, intrinsics: SensorIntrinsics | None = None, ridge_width_m: float = 0.002
    ) -> ContourBounds:
        k = intrinsics or SensorIntrinsics()
        scale = k.metres_per_pixel
        rho = 0.5 * k.height * scale  # the view's half-height at the gel's rest surface
        half_columns = 0.5 * abs(k.columns[1] - k.columns[0]) * scale
        half_diagonal = 0.5 * math.hypot(k.width, k.height) * scale
        if not 0.0 < ridge_width_m < rho:
            raise ValueError(f"ridge width must be in (0, {rho:.4f}) m, got {ridge_width_m}")
        return cls(
            max_turn_rad=math.pi - math.asin(ridge_width_m / rho),
            min_radius_m=(half_columns**2 + rho**2) / (2.0 * rho),
            min_clearance_m=half_diagonal,
        )


@dataclass(frozen=True)
class Followability:
    """Whether a contour is within the bounds, and each reason it is not."""

    reasons: tuple[str, ...]
    sharpest_turn_rad: float
    tightest_radius_m: float

    @property
    def followable(self) -> bool:
        return not self.reasons


def _turns(P: np.ndarray, closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """Each vertex's signed turn [rad] and its index (an open contour's ends have none)."""
    n = len(P)
    idx = np.arange(n) if closed else np.arange(1, n - 1)
    d_in = P[idx] - P[(idx - 1) % n]
    d_out = P[(idx + 1) % n] - P[idx]
    cross = d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0]
    return np.arctan2(cross, np.einsum("ij,ij->i", d_in, d_out)), idx


def _tightest_radius(P: np.ndarray, closed: bool, corner_rad: float, span_m: float) -> float:
    """The least radius [m] of the bends that are not corners: the turn accumulated over ``span_m``
    of contour (a polygon's straight sides bend by nothing), from vertices that turn by less than
    ``corner_rad`` each."""
    ext = np.vstack([P, P[:1]]) if closed else P
    seg = np.linalg.norm(np.diff(ext, axis=0), axis=1)
    turn, idx = _turns(P, closed)
    smooth = np.abs(turn) < corner_rad
    if not np.any(smooth):
        return math.inf
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    arcs = cum[idx]
    total = cum[-1]
    tightest = math.inf
    for a in arcs[smooth]:
        d = arcs - a
        if closed:
            d = (d + 0.5 * total) % total - 0.5 * total
        window = smooth & (np.abs(d) <= 0.5 * span_m)
        bend = abs(float(np.sum(turn[window])))
        if bend > 1e-9:
            tightest = min(tightest, span_m / bend)
    return tightest


def _closest_pieces(P: np.ndarray, closed: bool, along_m: float) -> float:
    """The least distance [m] between points of the contour more than ``along_m`` apart along it."""
    ext = np.vstack([P, P[:1]]) if closed else P
    seg = np.linalg.norm(np.diff(ext, axis=0), axis=1)
    step = 0.5e-3
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(0.0, cum[-1], step)
    Q = np.column_stack([np.interp(s, cum, ext[:, 0]), np.interp(s, cum, ext[:, 1])])
    best = math.inf
    total = cum[-1]
    for i in range(0, len(Q), 4):
        gap = np.abs(s - s[i])
        if closed:
            gap = np.minimum(gap, total - gap)
        far = gap > along_m
        if np.any(far):
            best = min(best, float(np.min(np.linalg.norm(Q[far] - Q[i], axis=1))))
    return best


def check_contour(
    points: np.ndarray, closed: bool, bounds: ContourBounds | None = None, corner_deg: float = 30.0
) -> Followability:
    """Which bounds the contour (points N x 2 or N x 3 [m], its vertices) breaks; a vertex turning
    by ``corner_deg`` or more is a corner, the rest bends."""
    bounds = bounds or ContourBounds.for_sensor()
    P = np.asarray(points, dtype=float)[:, :2]
    if len(P) < 2:
        raise ValueError("a contour needs at least 2 points")
    reasons = []
    sharpest = 0.0
    if len(P) >= 3:
        turn, _ = _turns(P, closed)
        sharpest = float(np.max(np.abs(turn))) if len(turn) else 0.0
        if sharpest > bounds.max_turn_rad:
            reasons.append(
                f"a corner turns by {math.degrees(sharpest):.0f} degrees, more than the"
                f" {math.degrees(bounds.max_turn_rad):.0f} the gel resolves"
            )
    radius = (
        _tightest_radius(P, closed, math.radians(corner_deg), span_m=2.0 * bounds.min_radius_m)
        if len(P) >= 3
        else math.inf
    )
    if radius < bounds.min_radius_m:
        reasons.append(
            f"a bend of radius {radius * 1e3:.1f} mm, tighter than {bounds.min_radius_m * 1e3:.1f} mm"
        )
    # Pieces further apart along the contour than twice the view's half-diagonal are not the same
    # stretch seen at once (a corner's two edges, near the vertex, are).
    closest = _closest_pieces(P, closed, along_m=4.0 * bounds.min_clearance_m)
    if closest < bounds.min_clearance_m:
        reasons.append(
            f"two pieces of the contour {closest * 1e3:.1f} mm apart, inside one view"
            f" ({bounds.min_clearance_m * 1e3:.1f} mm)"
        )
    return Followability(tuple(reasons), sharpest, radius)
