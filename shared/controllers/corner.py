"""Corners: slow down before a sharp one, turn in place about the contact point at its vertex.

At a polygon's corner the paper's features stop describing the contour: the two image columns
sit on different edges (the features are a chord across the corner) or one column crosses no
contour at all. What the tactile image shows there, the contour turning inside the field of view,
is the corner feature (``ContourMeasurement.corner``): the vertex's pixel and depth, the turn, and
the outgoing edge's heading, which is what is left to turn. Every controller handles it the same
way (docs/design.md, "Curves and corners"), so that the comparison stays fair:

- approach: the forward speed reference v_xd (eq. 10's, VBT-MPC's cost reference) is capped at
  ``approach_gain`` times the vertex's distance ahead (at least ``creep_mps``), so the sensor
  arrives at the vertex slowly; the controller's own law keeps following the incoming edge;
- turn: once the vertex is within ``turn_distance_m`` of the optical axis, the sensor turns about
  its optical axis (the contact point) until the outgoing edge lies along its x axis: w_z drives
  the heading to zero, a small twist holds the vertex under the gel's centre and the depth at
  delta_d; the controller's law resumes, with fresh memory, when the heading is below ``exit_rad``.

A corner that turns by less than ``min_turn_rad`` (the hexagon's 60 degrees) is followed by the
controller's law without stopping, told what the features will do (``gentle``): while the vertex
passes between the columns the features are the chord across it, which turns by the corner's
whole turn over the columns' spacing (9 mm at delta 20 mm), fastest as the vertex passes the
column ahead (0.19 rad/mm at 60 degrees: 1.9 rad/s at 1 cm/s, twice the w_z bound). The corner
model (``chord_features``) gives that chord from the tracked corner at the control rate, without
the filter's lag, and the law sees it in place of the estimate's r, beta and rows; its turn ahead
is an equivalent curvature for the controllers that predict (``chord_guidance``), and v_xd is
capped so that the chord turns no faster than ``chord_rate``. A sharp corner the sensor has
turned at is left to the law while it stays in view, and so is one whose outgoing edge lies
within ``turned_rad`` of the sensor's x axis already. The vertex is a point fixed on the object:
between frames it is carried along with the twist sent (``CornerTracker``).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

# A vertex seen within this distance of the tracked one is the same corner [m] (the next corner of
# a polygon is centimetres away; a frame's vertex noise is a few pixels, 0.2 mm).
SAME_CORNER_M = 3e-3

__all__ = [
    "CornerConfig",
    "CornerObservation",
    "CornerTracker",
    "TrackedCorner",
    "chord_features",
    "chord_guidance",
    "turn_in_place_twist",
]


@dataclass(frozen=True)
class CornerConfig:
    """How the controllers handle corners (see the module doc); ``enabled=False`` is the paper's."""

    enabled: bool = True
    min_turn_rad: float = 1.25  # a corner turning by more than this makes the sensor stop and turn
    approach_gain: float = 1.5  # [1/s] v_xd <= this times the vertex's distance ahead
    creep_mps: float = 0.001  # [m/s] the least v_xd cap, so that the vertex is reached
    turn_distance_m: float = 0.3e-3  # the vertex this close ahead of the optical axis: turn
    turn_gain: float = 3.0  # [1/s] w_z = gain * heading during the turn ...
    turn_rate: float = 0.8  # [rad/s] ... at most this fast
    hold_gain: float = 2.0  # [1/s] on the vertex's offset from the gel's centre and on the depth
    hold_speed_mps: float = 0.003  # [m/s] the holding twist's largest linear speed
    exit_rad: float = 0.05  # the turn ends when the outgoing heading is below this
    # A corner whose outgoing edge is this close to the x axis is not turned at (again): the
    # sensor is on the outgoing edge already, whatever its tracking says.
    turned_rad: float = 0.3
    max_age_s: float = 1.0  # a corner not seen again for this long is forgotten
    # Gentle corners (turning by less than min_turn_rad, more than gentle_min_turn_rad): the law
    # follows them, told what the features will do. While the vertex passes between the columns
    # the features are the chord across it; the corner model (``chord_features``) gives that chord
    # from the tracked corner at the control rate, without the filter's lag, blended in over
    # ``chord_blend_m`` on either side of the columns. Its rotation as the sensor advances is an
    # equivalent curvature (averaged over what the sensor covers in ``lookahead_s``) for the
    # controllers that predict, and v_xd is capped so that the chord turns at most ``chord_rate``.
    gentle: bool = True  # False: gentle corners are left to the law alone, as before
    gentle_min_turn_rad: float = 0.3
    chord_blend_m: float = 2.0e-3
    lookahead_s: float = 0.25
    chord_rate: float = 0.7  # [rad/s]
    # Each observation of the same gentle corner is blended into the tracked one with this weight
    # (the vertex is fixed on the object, its turn too: averaging lowers a frame's noise).
    observation_gain: float = 0.4
    # A corner keeps the class (sharp or gentle) it was first seen with until its averaged turn
    # is this far past min_turn_rad the other way: a corner turning by about min_turn_rad, seen a
    # little more and a little less from frame to frame, would be stopped at and passed by turns.
    hysteresis_rad: float = 0.1

    def __post_init__(self) -> None:
        for name in ("enabled", "gentle"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"corner {name} must be a bool, got {getattr(self, name)!r}")
        for name in (
            "min_turn_rad",
            "approach_gain",
            "creep_mps",
            "turn_distance_m",
            "turn_gain",
            "turn_rate",
            "hold_gain",
            "hold_speed_mps",
            "exit_rad",
            "turned_rad",
            "max_age_s",
            "gentle_min_turn_rad",
            "chord_blend_m",
            "lookahead_s",
            "chord_rate",
            "observation_gain",
            "hysteresis_rad",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"corner {name} must be positive, got {value!r}")
        if self.observation_gain > 1.0:
            raise ValueError(f"corner observation_gain must be in (0, 1], got {self.observation_gain!r}")
        room = min(self.min_turn_rad - self.gentle_min_turn_rad, math.pi - self.min_turn_rad)
        if self.hysteresis_rad >= room:
            raise ValueError(
                f"corner hysteresis_rad {self.hysteresis_rad} must leave room on both sides of min_turn_rad"
            )
        if not self.exit_rad < self.turned_rad < self.min_turn_rad < math.pi:
            raise ValueError(
                f"corner exit_rad {self.exit_rad} < turned_rad {self.turned_rad} < min_turn_rad"
                f" {self.min_turn_rad} < pi is needed"
            )


@dataclass(frozen=True, eq=False)
class CornerObservation:
    """A measured corner: ``values`` = (u [px], v [px], Z [m], turn [rad], heading [rad]) of the
    frame captured at ``capture_t`` [s] (the controller's clock)."""

    values: np.ndarray
    capture_t: float


@dataclass(frozen=True)
class TrackedCorner:
    """The corner now, in C: the vertex (X, Y, Z) [m], the turn and the outgoing heading [rad];
    ``done`` once the sensor has turned at it; ``sharp``: it is one to stop and turn at (its
    class, kept with hysteresis; by the turn alone where no tracker gave it)."""

    X: float
    Y: float
    Z: float
    turn: float
    heading: float
    done: bool = False
    sharp: bool | None = None


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class CornerTracker:
    """The newest corner seen, carried to the present with the twist the sensor moved with."""

    def __init__(
        self,
        f: float,
        cx: float,
        cy: float,
        max_age_s: float,
        gain: float = 1.0,
        sharp_from_rad: float = 0.0,
        hysteresis_rad: float = 0.0,
    ) -> None:
        self._f, self._cx, self._cy = f, cx, cy
        self.max_age_s = max_age_s
        # The weight of a new observation of the same corner: in its turn always (the object's),
        # in its vertex and heading only while it is gentle (turning by less than sharp_from_rad);
        # a sharp corner's newest vertex and heading alone (its turn in place acts on them).
        self.gain = gain
        self.sharp_from_rad = sharp_from_rad
        self.hysteresis_rad = hysteresis_rad
        self._sharp = False  # the tracked corner's class (see CornerConfig.hysteresis_rad)
        self._p: np.ndarray | None = None  # vertex (X, Y, Z) in C [m]
        self._turn = 0.0
        self._heading = 0.0
        self._t = 0.0  # the time the state is at
        self._seen_t = -math.inf  # capture time of the newest observation used
        self.done = False  # the sensor has turned at this corner

    def reset(self) -> None:
        self._p = None
        self._seen_t = -math.inf
        self.done = False

    def mark_done(self) -> None:
        """The sensor turned at the tracked corner: it stays done while it is in view."""
        self.done = self._p is not None

    def _move(self, dt: float, twist: np.ndarray) -> None:
        """A point fixed on the object moves in C as dX/dt = -v - w x X; a direction's angle in
        C's x-y plane as d(heading)/dt = -w_z."""
        if self._p is None or dt <= 0.0:
            return
        v, w = twist[:3], twist[3:]
        self._p = self._p + dt * (-v - np.cross(w, self._p))
        self._heading = _wrap(self._heading - dt * float(w[2]))

    def update(
        self, t: float, observation: CornerObservation | None, twist: np.ndarray
    ) -> TrackedCorner | None:
        """The corner at time t [s], given the newest observation (None: the newest frame showed
        none, or was lost) and the twist applied since the previous update."""
        self._move(t - self._t, twist)
        self._t = t
        if observation is not None and observation.capture_t > self._seen_t:
            u, v, Z, turn, heading = (float(a) for a in observation.values)
            previous = (self._p, self._turn, self._heading)
            self._p = np.array([(u - self._cx) * Z / self._f, (v - self._cy) * Z / self._f, Z])
            self._turn, self._heading = turn, heading
            self._seen_t = observation.capture_t
            self._t = observation.capture_t
            self._move(t - observation.capture_t, twist)  # the frame is some tens of ms old
            self._t = t
            p_prev, turn_prev, heading_prev = previous
            if p_prev is None or np.linalg.norm(self._p[:2] - p_prev[:2]) > SAME_CORNER_M:
                self.done = False  # another corner
                self._sharp = abs(turn) >= self.sharp_from_rad
            else:  # the same: average the two
                g = self.gain
                self._turn = turn_prev + g * _wrap(self._turn - turn_prev)
                if not self._sharp:
                    self._p = p_prev + g * (self._p - p_prev)
                    self._heading = _wrap(heading_prev + g * _wrap(self._heading - heading_prev))
                if self._sharp and abs(self._turn) < self.sharp_from_rad - self.hysteresis_rad:
                    self._sharp = False
                elif not self._sharp and abs(self._turn) >= self.sharp_from_rad + self.hysteresis_rad:
                    self._sharp = True
        if self._p is None or t - self._seen_t > self.max_age_s:
            self._p = None
            self.done = False
            return None
        return TrackedCorner(
            float(self._p[0]),
            float(self._p[1]),
            float(self._p[2]),
            self._turn,
            self._heading,
            self.done,
            self._sharp,
        )


def turn_in_place_twist(
    corner: TrackedCorner, config: CornerConfig, xi_desired: tuple[float, ...]
) -> np.ndarray:
    """The twist that turns the sensor about its optical axis at the vertex (see the module doc).

    Signs from the tactile model's rows (docs/design.md, "Signs"): the vertex moves as dX/dt =
    -v_x, dY/dt = -v_y, dZ/dt = -v_z; the heading as -w_z. The pitch is held (w_y = 0): at the
    vertex the estimate's alpha comes from a chord or an extended edge, nothing to steer by.
    """
    k = config.hold_gain
    cap = config.hold_speed_mps
    twist = np.zeros(6)
    twist[0] = np.clip(k * corner.X, -cap, cap)
    twist[1] = np.clip(k * corner.Y, -cap, cap)
    twist[2] = np.clip(k * (corner.Z - xi_desired[3]), -cap, cap)
    twist[5] = np.clip(config.turn_gain * corner.heading, -config.turn_rate, config.turn_rate)
    return twist


def _chords(
    corner: TrackedCorner, columns_x: tuple[float, float], advance: list[float]
) -> list[tuple[float, float, float, float]] | None:
    """(Y1, Y2, r, beta) of the chord once the sensor has advanced by each of ``advance`` [m]
    along its x axis (see ``chord_features``); None where a column would cross neither edge.
    Scalar code: for the twenty-odd chords a step, numpy's per-call cost would dominate."""
    a_in, a_out = corner.heading - corner.turn, corner.heading
    if min(math.cos(a_in), math.cos(a_out)) < 0.1:  # an edge along the columns (or backwards)
        return None
    t_in, t_out = math.tan(a_in), math.tan(a_out)
    x1, x2 = columns_x
    out = []
    for d in advance:
        vx = corner.X - d
        y1 = corner.Y + (x1 - vx) * (t_in if x1 <= vx else t_out)
        y2 = corner.Y + (x2 - vx) * (t_in if x2 <= vx else t_out)
        beta = math.atan2(y2 - y1, x2 - x1)  # |beta| < pi/2: the columns lie apart along +X
        out.append((y1, y2, -math.sin(beta) * x1 + math.cos(beta) * y1, beta))
    return out


def chord_features(corner: TrackedCorner, columns_x: tuple[float, float]) -> np.ndarray | None:
    """The corner model: the rows Y1, Y2 [m] where the columns (at X = columns_x, s1's first, in
    C's plane at the vertex depth) cross the corner's edges, and the chord's r [m] and beta [rad]
    through them, as ``TactileModel.contour_features`` defines them: (Y1, Y2, r, beta). None
    where a column crosses neither edge (an edge along the columns: too sharp for a chord).

    The incoming edge runs from behind into the vertex along heading - turn, the outgoing edge
    away from it along heading; a column behind the vertex crosses the incoming one, a column
    ahead of it the outgoing one (a gentle corner's edges each cross a column's line once).
    """
    chords = _chords(corner, columns_x, [0.0])
    return None if chords is None else np.array(chords[0])


def chord_guidance(
    corner: TrackedCorner, columns_x: tuple[float, float], speed: float, config: CornerConfig
) -> tuple[float, float, float] | None:
    """(weight, equivalent curvature [1/m], speed cap [m/s]) of a gentle corner (see
    ``CornerConfig``); None where the corner model has no chord.

    weight: 1 while the vertex lies between the columns, falling to 0 over ``chord_blend_m``
    outside them. Curvature: the chord's beta changes by d(beta)/dX_v as the vertex moves by
    dX_v = -v_x dt, i.e. like a contour of curvature kappa = -d(beta)/dX_v under the sensor (the
    tactile model's dbeta/dt = v_x kappa - w_z), averaged over the next ``lookahead_s`` at ``speed``.
    Cap: the speed at which the chord turns at ``chord_rate`` where it turns fastest within that
    distance and the next millimetre.
    """
    step = 0.2e-3
    n_avg = max(1, math.ceil(max(speed, 0.0) * config.lookahead_s / step))
    n_all = n_avg + math.ceil(1e-3 / step)
    chords = _chords(corner, columns_x, [step * j for j in range(n_all + 1)])
    if chords is None:
        return None
    x1, x2 = min(columns_x), max(columns_x)
    outside = max(corner.X - x2, x1 - corner.X, 0.0)
    weight = max(0.0, 1.0 - outside / config.chord_blend_m)
    rates = [(b[3] - a[3]) / step for a, b in itertools.pairwise(chords)]  # kappa [1/m]
    kappa = sum(rates[:n_avg]) / n_avg
    steepest = max(abs(k) for k in rates)
    cap = config.chord_rate / steepest if steepest > 1e-9 else math.inf
    return weight, kappa, cap
