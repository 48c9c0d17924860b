"""What every contour-following controller shares: its output, the twist bounds, the forward speed.

A controller maps the 10-state estimate ``x = (s1, s2, xi)`` (from the EKF) to a twist of the
sensor camera, expressed in C, once a control period. ``Controller.step`` never raises on bad
numbers: a NaN, a wrong shape or a solver failure gives a zero twist and a status saying why.
Building a controller with a bad configuration raises ``ValueError``. Corners are handled here,
the same for every controller: ``step`` caps the forward speed before a sharp corner's vertex and
turns the sensor in place at it; at a gentle one (the hexagon's 60 degrees) it gives the law the
corner model's chord instead of the lagging estimate, the chord's turn ahead as the curvature,
and a speed cap (shared/controllers/corner.py; docs/design.md, "Curves and corners").
"""

from __future__ import annotations

import abc
import enum
import math
import time
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from shared.controllers.corner import (
    CornerConfig,
    CornerObservation,
    CornerTracker,
    TrackedCorner,
    chord_features,
    chord_guidance,
    turn_in_place_twist,
)
from shared.tactile_model import N_INPUTS, N_STATES, S1, S2, XI, TactileModel

TWIST_NAMES = ("v_x", "v_y", "v_z", "w_x", "w_y", "w_z")
# Feature scales used to normalise feature errors (eq. 10 and the pseudo-inverses): 1 mm in r and
# delta, 0.1 rad in beta and alpha, i.e. errors that each matter about as much to the task.
FEATURE_SCALES = (1e-3, 0.1, 0.1, 1e-3)
# Errors that halve the desired forward speed of eq. 10, one feature at a time. Twice the feature
# scales in r, beta, alpha: the estimate's own noise (about 0.3 mm in r, 0.03 rad in beta with the
# paper's extractor) must not slow the sensor by more than a few per cent on a straight edge,
# while a corner's beta error (0.3 rad and more) still slows it to a crawl.
SPEED_SCALES = (2e-3, 0.2, 0.2, 1e-3)


class ControlStatus(enum.Enum):
    """Why a twist is what it is; anything but OK comes with a zero twist."""

    OK = "ok"
    SOLVER_FAILURE = "solver_failure"
    INVALID_INPUT = "invalid_input"


class ControllerError(RuntimeError):
    """Raised inside a controller's ``_control`` when it cannot produce a twist."""


def _six_floats(name: str, values: object) -> tuple[float, ...]:
    arr = np.asarray(values, dtype=float)
    if arr.shape != (N_INPUTS,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 6 finite numbers (v_x, v_y, v_z, w_x, w_y, w_z), got {values!r}")
    return tuple(float(v) for v in arr)


def check_twist_scales(values: object) -> tuple[float, ...]:
    """Validated twist scales of a weighted pseudo-inverse: six non-negative floats."""
    scales = _six_floats("twist_scales", values)
    if min(scales) < 0:
        raise ValueError(f"twist_scales must be non-negative, got {scales}")
    return scales


def _floats(name: str, values: object, n: int, positive: bool = False) -> tuple[float, ...]:
    arr = np.asarray(values, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be {n} finite numbers, got {values!r}")
    if positive and np.any(arr < 0):
        raise ValueError(f"{name} must be non-negative, got {values!r}")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class TwistBounds:
    """Box bounds on the sensor camera twist in C [m/s, rad/s]; the authors' values by default.

    Roll (w_x) is held at zero: it is nearly invisible in the features (docs/design.md, "Roll").
    """

    lower: tuple[float, ...] = (-1.0, -0.1, -0.01, 0.0, -0.1, -1.0)
    upper: tuple[float, ...] = (1.0, 0.1, 0.01, 0.0, 0.1, 1.0)

    def __post_init__(self) -> None:
        lower = _six_floats("TwistBounds.lower", self.lower)
        upper = _six_floats("TwistBounds.upper", self.upper)
        if any(lo > up for lo, up in zip(lower, upper, strict=True)):
            raise ValueError(f"TwistBounds: lower {lower} exceeds upper {upper}")
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)

    @property
    def lower_array(self) -> np.ndarray:
        return np.array(self.lower)

    @property
    def upper_array(self) -> np.ndarray:
        return np.array(self.upper)

    def clamp(self, twist: np.ndarray) -> np.ndarray:
        """The twist clipped into the box, component by component."""
        return np.clip(np.asarray(twist, dtype=float), self.lower_array, self.upper_array)


@dataclass(frozen=True)
class ControllerConfig:
    """Settings every controller shares.

    ``feature_weights_W`` is the W of eq. 10, ``v_xd = vmax / (1 + |xi_e|_W^2)``: 1 / scale^2 with
    the scales in ``SPEED_SCALES`` (2 mm, 0.2 rad, 0.2 rad, 1 mm), so an error of one scale in
    one feature halves the forward speed.
    """

    xi_desired: tuple[float, ...] = (0.0, 0.0, 0.0, 0.020)  # (r [m], beta [rad], alpha [rad], delta [m])
    vmax: float = 0.02  # v_x,max [m/s]
    bounds: TwistBounds = field(default_factory=TwistBounds)
    dt: float = 0.02  # control period [s] (50 Hz)
    feature_weights_W: tuple[float, ...] = tuple(1.0 / s**2 for s in SPEED_SCALES)  # noqa: N815
    # Corners: slow down before one, turn in place at its vertex (shared/controllers/corner.py); a
    # table of CornerConfig's fields in a config file.
    corners: CornerConfig = field(default_factory=CornerConfig)
    # v_x within +-vmax (eq. 10's v_x,max) as well as the box: the authors' box lets v_x reach
    # 1 m/s either way, and an estimate diverging at a slow machine's latency made the MPC use it
    # all (-1 m/s at vmax 1 cm/s, in contact). False: the box alone, as the paper.
    bound_forward_speed: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.corners, dict):
            try:
                object.__setattr__(self, "corners", CornerConfig(**self.corners))
            except TypeError as error:
                raise ValueError(f"corners: {error}") from None
        if not isinstance(self.corners, CornerConfig):
            raise ValueError(f"corners must be a CornerConfig, got {type(self.corners).__name__}")
        object.__setattr__(self, "xi_desired", _floats("xi_desired", self.xi_desired, 4))
        object.__setattr__(
            self, "feature_weights_W", _floats("feature_weights_W", self.feature_weights_W, 4, positive=True)
        )
        if not isinstance(self.bounds, TwistBounds):
            raise ValueError(f"bounds must be a TwistBounds, got {type(self.bounds).__name__}")
        if not (math.isfinite(self.vmax) and self.vmax >= 0):
            raise ValueError(f"vmax must be a non-negative speed [m/s], got {self.vmax!r}")
        if not (self.bounds.lower[0] <= self.vmax <= self.bounds.upper[0]):
            raise ValueError(f"vmax {self.vmax} lies outside the v_x bounds {self.bounds.lower[0]}..")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive period [s], got {self.dt!r}")
        if not isinstance(self.bound_forward_speed, bool):
            raise ValueError(f"bound_forward_speed must be true or false, got {self.bound_forward_speed!r}")

    @property
    def twist_bounds(self) -> TwistBounds:
        """The bounds every twist is held to: the box, and v_x within +-vmax where
        ``bound_forward_speed`` says so."""
        return self.held_bounds(1.0)

    def held_bounds(self, forward_speed_factor: float) -> TwistBounds:
        """The box, and v_x within +-``forward_speed_factor`` vmax where ``bound_forward_speed``
        says so."""
        if not self.bound_forward_speed:
            return self.bounds
        limit = forward_speed_factor * self.vmax
        lower, upper = list(self.bounds.lower), list(self.bounds.upper)
        lower[0], upper[0] = max(lower[0], -limit), min(upper[0], limit)
        return TwistBounds(tuple(lower), tuple(upper))


@dataclass(frozen=True, eq=False)
class ControlOutput:
    """One control step's result.

    ``twist``: the sensor camera twist in C (v_x, v_y, v_z, w_x, w_y, w_z), clamped to the bounds,
    zeros unless ``status`` is OK. ``forward_speed_desired``: v_xd of eq. 10 at this estimate.
    ``predicted_states``: the MPC's predicted states, (N + 1) x 10, or None.
    """

    twist: np.ndarray
    status: ControlStatus
    solve_time_s: float
    forward_speed_desired: float
    predicted_states: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return self.status is ControlStatus.OK


def contour_error(xi: np.ndarray, config: ControllerConfig) -> np.ndarray:
    """xi_e = xi_d - xi (eq. 8)."""
    return np.asarray(config.xi_desired) - np.asarray(xi, dtype=float)


def desired_forward_speed(xi: np.ndarray, config: ControllerConfig) -> float:
    """v_xd = vmax / (1 + |xi_e|_W^2) (eq. 10): fast when on the contour, slower when off it."""
    xi_e = contour_error(xi, config)
    return float(config.vmax / (1.0 + np.dot(np.asarray(config.feature_weights_W), xi_e**2)))


def weighted_pseudo_inverse(
    interaction_matrix: np.ndarray,
    twist_scales: np.ndarray,
    feature_scales: np.ndarray | None = None,
    rcond: float = 1e-9,
) -> np.ndarray:
    """Unit-consistent pseudo-inverse of an interaction matrix J (features x twist components).

    The plain pseudo-inverse minimises the Euclidean norm of a twist that mixes m/s and rad/s. Here
    the twist is normalised first (nu = D nu_n, D = diag(twist_scales)) and the features too
    (F = diag(1/feature_scales)): J^# = D (F J D)^+ F. It solves J nu = e in the least-squares
    sense (in normalised features) with the smallest normalised twist; a zero scale drops that
    twist component. The matching null-space projector is I - J^# J.
    """
    J = np.asarray(interaction_matrix, dtype=float)
    D = np.diag(np.asarray(twist_scales, dtype=float))
    F = np.eye(J.shape[0]) if feature_scales is None else np.diag(1.0 / np.asarray(feature_scales, float))
    return D @ np.linalg.pinv(F @ J @ D, rcond=rcond) @ F


def _is_sharp(corner: TrackedCorner, config: CornerConfig) -> bool:
    """A corner to stop and turn at: its tracker's class, else by its turn."""
    return corner.sharp if corner.sharp is not None else abs(corner.turn) >= config.min_turn_rad


def _usable_corner(corner: object) -> CornerObservation | None:
    """The corner observation if its numbers are usable (never raises: step does not)."""
    if not isinstance(corner, CornerObservation):
        return None
    try:
        values = np.asarray(corner.values, dtype=float)
        ok = values.shape == (5,) and bool(np.all(np.isfinite(values))) and values[2] > 0
        ok = ok and math.isfinite(float(corner.capture_t))
    except (TypeError, ValueError):
        return None
    return corner if ok else None


def valid_state(x: object) -> np.ndarray | None:
    """x as a float array if it is a usable 10-state estimate, else None (never raises)."""
    try:
        arr = np.array(x, dtype=float)
    except (TypeError, ValueError):
        return None
    if arr.shape != (N_STATES,) or not np.all(np.isfinite(arr)):
        return None
    s1, s2, xi = arr[S1], arr[S2], arr[XI]
    # Back-projection divides by nothing but scales by Z: a non-positive depth is not a contact,
    # and two points on the same column define no line.
    if s1[2] <= 0 or s2[2] <= 0 or xi[3] <= 0 or abs(s2[0] - s1[0]) < 1.0:
        return None
    return arr


class Controller(abc.ABC):
    """A contour-following controller: 10-state estimate in, sensor camera twist out.

    Call ``step`` once every control period ``config.dt`` with the current estimate. A controller
    may carry memory between steps (VBT-MPC: its warm start, the twist it sent last, a yaw
    disturbance estimate); it assumes the twist it returned is the one applied until the next
    step. If the caller skips steps or sends something else (a safety stop), the memory is stale:
    ``step`` resets it by itself when more than ``GAP_PERIODS`` periods passed since the previous
    step or time went backwards; call ``reset`` whenever the twist applied was not the returned one.

    Subclasses set ``name`` and ``config_class`` and implement ``_control``; ``step`` does the
    input checks, the timing, the clamping and the failure handling.
    """

    GAP_PERIODS: ClassVar[float] = 1.5

    name: ClassVar[str]
    config_class: ClassVar[type[ControllerConfig]] = ControllerConfig

    def __init__(self, model: TactileModel, config: ControllerConfig | None = None) -> None:
        if not isinstance(model, TactileModel):
            raise ValueError(f"model must be a TactileModel, got {type(model).__name__}")
        config = self.config_class() if config is None else config
        if not isinstance(config, self.config_class):
            raise ValueError(f"{self.name} needs a {self.config_class.__name__}, got {type(config).__name__}")
        self.model = model
        self.config = config
        self._twist_bounds = config.twist_bounds
        self._last_twist = np.zeros(N_INPUTS)
        self._last_t: float | None = None
        k = model.intrinsics
        cc = self.config.corners
        self._corners = CornerTracker(
            k.f, k.cx, k.cy, cc.max_age_s, cc.observation_gain, cc.min_turn_rad, cc.hysteresis_rad
        )
        self.turning = False  # turning in place at a corner's vertex
        self.corner_in_view = False  # the last step tracked a corner (the latency governor asks)

    @property
    def last_twist(self) -> np.ndarray:
        """The twist returned by the previous step (zeros after reset)."""
        return self._last_twist.copy()

    def reset(self) -> None:
        """Forget everything carried between steps (warm starts, the previous twist)."""
        self._last_twist = np.zeros(N_INPUTS)
        self._last_t = None
        self._corners.reset()
        self.turning = False
        self.corner_in_view = False

    def note_applied(self, twist: np.ndarray) -> None:
        """The twist the arm actually got since the last step (the bridge's, after its own clamp
        or a stop). If it is not the one this controller returned, the memory built on that one
        is stale: forget it, and remember the applied twist as the previous one."""
        applied = np.asarray(twist, dtype=float)
        if applied.shape != (N_INPUTS,) or not np.all(np.isfinite(applied)):
            return
        if not np.allclose(applied, self._last_twist, rtol=0.0, atol=1e-9):
            last_t = self._last_t
            self.reset()
            self._last_t = last_t  # the step timing is still right
            self._last_twist = applied.copy()

    def _forget_memory(self) -> None:
        """Drop what the law carried between steps (after a turn in place it is stale), keeping
        the step timing, the previous twist and the tracked corner."""
        last_t, last_twist, turning, corners = self._last_t, self._last_twist, self.turning, self._corners
        in_view = self.corner_in_view
        self._corners = CornerTracker(1.0, 0.0, 0.0, 1.0)  # reset() clears this one, not the real one
        self.reset()
        self._last_t, self._last_twist, self.turning, self._corners = last_t, last_twist, turning, corners
        self.corner_in_view = in_view

    def step(
        self,
        t: float,
        x: np.ndarray,
        curvature: float | None = None,
        corner: CornerObservation | None = None,
        speed_limit: float | None = None,
        hold: bool = False,
    ) -> ControlOutput:
        """One control step at time t [s] from the state estimate x = (s1, s2, xi) and, where the
        estimator has one, the contour's curvature under the sensor [1/m] (a controller that
        predicts uses it; None: it has none), the newest measured corner (None: none seen) and
        a cap on the desired forward speed from outside [m/s] (the latency governor's; None:
        vmax's alone). ``hold``: the estimate is too stale to act on at a corner (the latency
        governor's corner hold): while a corner is tracked the twist is zero, the sensor stays
        where it is, in contact; away from corners it has no effect."""
        start = time.perf_counter()
        state = valid_state(x)
        try:
            t_ok = math.isfinite(float(t))
        except (TypeError, ValueError):
            t_ok = False
        if t_ok:
            t = float(t)
            last_t = self._last_t
            if last_t is not None and not (0.0 < t - last_t <= self.GAP_PERIODS * self.config.dt):
                self.reset()
            self._last_t = t
        if state is None or not t_ok:
            return self._finish(None, ControlStatus.INVALID_INPUT, start, 0.0, None)
        v_xd = desired_forward_speed(state[XI], self.config)
        if curvature is not None and not math.isfinite(curvature):
            return self._finish(None, ControlStatus.INVALID_INPUT, start, v_xd, None)
        if speed_limit is not None:
            usable = isinstance(speed_limit, int | float) and math.isfinite(speed_limit) and speed_limit >= 0
            if not usable:
                return self._finish(None, ControlStatus.INVALID_INPUT, start, v_xd, None)
            v_xd = min(v_xd, float(speed_limit))
        cc = self.config.corners
        if cc.enabled:
            tracked = self._corners.update(t, _usable_corner(corner), self._last_twist)
            self.corner_in_view = tracked is not None
            if hold and tracked is not None:
                # The law's memory was built on moving: after a rest it is stale. The tracked
                # corner and the turn, if one was under way, carry on from where they are.
                self._forget_memory()
                return self._finish(np.zeros(N_INPUTS), ControlStatus.OK, start, 0.0, None)
            sharp = (
                tracked is not None
                and _is_sharp(tracked, cc)
                and abs(tracked.heading) >= cc.turned_rad
                and not tracked.done
            )
            if tracked is not None and (self.turning or sharp):
                if self.turning or tracked.X <= cc.turn_distance_m:
                    self.turning = abs(tracked.heading) >= cc.exit_rad
                    if self.turning:
                        twist = turn_in_place_twist(tracked, cc, self.config.xi_desired)
                        return self._finish(twist, ControlStatus.OK, start, 0.0, None)
                    self._corners.mark_done()
                    self._forget_memory()  # turned: the law resumes on the outgoing edge
                else:  # approaching: arrive at the vertex slowly
                    v_xd = min(v_xd, max(cc.creep_mps, cc.approach_gain * tracked.X))
            elif self.turning:  # the corner was lost from view while turning
                self.turning = False
                self._forget_memory()
            if (
                cc.gentle
                and tracked is not None
                and not self.turning
                and not _is_sharp(tracked, cc)
                and abs(tracked.turn) >= cc.gentle_min_turn_rad
            ):
                state, curvature, v_xd = self._gentle_corner(tracked, state, curvature, v_xd)
        try:
            twist, predicted = self._control(t, state, v_xd, curvature)
        except (ControllerError, RuntimeError, np.linalg.LinAlgError, FloatingPointError):
            return self._finish(None, ControlStatus.SOLVER_FAILURE, start, v_xd, None)
        twist = np.asarray(twist, dtype=float)
        if twist.shape != (N_INPUTS,) or not np.all(np.isfinite(twist)):
            return self._finish(None, ControlStatus.SOLVER_FAILURE, start, v_xd, None)
        return self._finish(twist, ControlStatus.OK, start, v_xd, predicted)

    def _gentle_corner(
        self, corner: TrackedCorner, x: np.ndarray, curvature: float | None, v_xd: float
    ) -> tuple[np.ndarray, float | None, float]:
        """A gentle corner ahead or between the columns (corner.py, ``chord_guidance``): the
        state with the corner model's chord blended in (the points' rows, r and beta), the
        curvature with the chord's turn ahead, v_xd capped so that the chord turns no faster
        than the controller can follow."""
        k, cc = self.model.intrinsics, self.config.corners
        columns_x = tuple((u - k.cx) * corner.Z / k.f for u in k.columns)
        guidance = chord_guidance(corner, columns_x, float(self._last_twist[0]), cc)
        if guidance is None:
            return x, curvature, v_xd
        weight, kappa, cap = guidance
        v_xd = min(v_xd, max(cc.creep_mps, cap))
        # The filter's curvature state learns the chord's turn as a curve and carries it past the
        # corner: while a corner is in view the model's (straight edges) replaces it.
        curvature = kappa
        if weight > 0.0:
            chord = chord_features(corner, columns_x)
            if chord is not None:
                x = x.copy()
                y1, y2, r, beta = chord
                x[1] += weight * (k.f * y1 / x[2] + k.cy - x[1])  # v1 at its own depth Z1
                x[4] += weight * (k.f * y2 / x[5] + k.cy - x[4])
                x[6] += weight * (r - x[6])
                x[7] += weight * (beta - x[7])
        return x, curvature, v_xd

    def _finish(
        self,
        twist: np.ndarray | None,
        status: ControlStatus,
        start: float,
        v_xd: float,
        predicted: np.ndarray | None,
    ) -> ControlOutput:
        twist = np.zeros(N_INPUTS) if twist is None else self._twist_bounds.clamp(twist)
        if status is not ControlStatus.OK:
            self._on_failure()
        self._last_twist = twist.copy()
        twist.setflags(write=False)
        return ControlOutput(
            twist=twist,
            status=status,
            solve_time_s=time.perf_counter() - start,
            forward_speed_desired=v_xd,
            predicted_states=predicted,
        )

    def _on_failure(self) -> None:  # noqa: B027 (an optional hook)
        """Hook: called when a step returns a zero twist (e.g. to drop a warm start)."""

    @abc.abstractmethod
    def _control(
        self, t: float, x: np.ndarray, forward_speed_desired: float, curvature: float | None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The twist (unclamped is fine) and the predicted states (or None) for a valid state x
        (``curvature``: the contour's [1/m], finite, or None when the caller has none)."""
