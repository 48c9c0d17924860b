"""The EKF of section III.C, with out-of-sequence (delayed) measurement handling.

State ``x = (s1, s2, xi)`` (R^10, see ``shared.tactile_model``), process model ``x_dot = f(x, nu)``
with ``nu`` the sensor camera's twist in C (the caller maps ``J_r(q) q_dot`` into C; the filter
knows nothing of the arm), measurement ``y = (s1, s2)`` (R^6, eq. measurement_model).

Beyond the paper:

- **Delayed updates.** A tactile frame is captured 40-70 ms before its points reach the filter,
  while the twists keep coming at 50 Hz. The filter keeps a bounded history of its states, the
  inputs and the measurements it applied; a measurement is applied at its *capture* time and the
  stored inputs (and any later measurements) are re-applied up to the present (exact
  reprocessing, so measurements may even arrive out of order). ``delayed_update=False`` applies
  each measurement to the current state at its arrival, as the paper does.
- **Points on the columns.** s1, s2 are the contour's intersections with two fixed image columns,
  so their u is a constant of the model (du/dt = 0 in the column-sliding dynamics). The filter
  pins the state's u to the columns with zero variance; a measured point off its column is slid
  along the measured line onto it. The u rows of the innovation are then exactly zero and carry no
  information, so the innovation gate uses the 4 informative degrees of freedom (v, Z per point).
- **xi stays E(s1, s2).** xi is a function of the points; after each correction the filter sets
  ``xi := E(s1, s2)`` and maps the covariance through the same linearised map,
  ``P := G P G^T`` with ``G = [[I, 0], [dE/ds, 0]]``. Point process noise is mapped into xi the
  same way, so the covariance stays on the manifold ``xi = E(s)`` and the xi block is the points'
  uncertainty seen through E.
- An innovation gate (Mahalanobis distance against a chi-square quantile) rejects outliers and
  counts them; NaN, stale (older than ``history_s``) and future measurements are rejected without
  touching the state.
- **The contour's curvature** kappa [1/m] is an 11th state (``curvature_state``, on by default):
  a random walk along the contour's length that enters the dynamics through the tactile model's
  curved twist (the contour turns under the sensor at kappa v_x, ``TactileModel.curved_twist_fn``),
  observed through how beta and the points drift against what the twist explains. The MPC
  predicts with it. The public ``x`` and ``P`` stay the paper's 10 states; ``curvature`` and
  ``curvature_variance`` give the rest. ``curvature_state=False`` is the paper's 10-state
  filter (kappa held at 0).

Pure: numbers in, numbers out; explicit time stamps in seconds; no threads, no I/O.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from shared.estimator_codegen import compiled_features, compiled_propagate
from shared.tactile_model import (
    BETA_INDEX,
    CURVATURE_INDEX,
    INFORMATIVE,
    N_AUG,
    N_INPUTS,
    N_MEASUREMENTS,
    N_STATES,
    S1,
    S2,
    U_INDICES,
    XI,
    TactileModel,
)

_TIME_EPS = 1e-9  # [s] two time stamps closer than this are the same instant
MIN_POINT_SPREAD_PX = 20.0  # measured points closer than this in u are unusable [px]

REASON_ACCEPTED = "accepted"
REASON_OUTLIER = "outlier"
REASON_TOO_OLD = "too_old"
REASON_FUTURE = "future"
REASON_NOT_FINITE = "not_finite"
REASON_INVALID = "invalid"
REASON_REACQUIRED = "reacquired"  # consecutive outliers: the filter restarted from the measurement
# Consecutive outliers that disagree with each other: no re-acquisition (counted besides the outlier).
REASON_DISCORDANT = "discordant"
REASONS = (
    REASON_ACCEPTED,
    REASON_OUTLIER,
    REASON_TOO_OLD,
    REASON_FUTURE,
    REASON_NOT_FINITE,
    REASON_INVALID,
    REASON_REACQUIRED,
    REASON_DISCORDANT,
)


# --- chi-square quantiles (no scipy in this project) ---------------------------------------------


def _regularized_lower_gamma(a: float, x: float) -> float:
    """P(a, x), by its series below a + 1 and its continued fraction above (Numerical Recipes)."""
    if x <= 0.0:
        return 0.0
    log_prefactor = -x + a * math.log(x) - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        n = a
        for _ in range(10_000):
            n += 1.0
            term *= x / n
            total += term
            if abs(term) < abs(total) * 1e-16:
                break
        return total * math.exp(log_prefactor)
    # Lentz's continued fraction for Q(a, x).
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 10_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-16:
            break
    return 1.0 - math.exp(log_prefactor) * h


def chi2_cdf(x: float, dof: int) -> float:
    """Cumulative distribution of a chi-square variable with ``dof`` degrees of freedom."""
    return _regularized_lower_gamma(dof / 2.0, x / 2.0)


def chi2_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of a chi-square distribution with ``dof`` degrees of freedom."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"chi2_quantile: p must be in (0, 1), got {p}")
    if dof < 1:
        raise ValueError(f"chi2_quantile: dof must be >= 1, got {dof}")
    lo, hi = 0.0, max(10.0, dof + 20.0 * math.sqrt(2.0 * dof))
    while chi2_cdf(hi, dof) < p:
        hi *= 2.0
    for _ in range(200):  # bisection: the CDF is monotone, and this runs once per filter
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, dof) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


# --- configuration and results --------------------------------------------------------------------


def _check_non_negative(name: str, values: tuple[float, ...], length: int) -> None:
    if len(values) != length:
        raise ValueError(f"EKFConfig.{name}: expected {length} values, got {len(values)}")
    if not all(math.isfinite(v) and v >= 0.0 for v in values):
        raise ValueError(f"EKFConfig.{name}: values must be finite and >= 0, got {values}")


@dataclass(frozen=True)
class EKFConfig:
    """Noise models and options of ``FeatureEKF``.

    Process noise, as continuous-time spectral densities (variance per second), integrated over
    each propagation step ``h``:
    ``Q = G diag(q_points) G^T h + diag(0, q_features) h + B diag(q_twist) B^T / h``, where ``G``
    maps point noise into xi through dE/ds and ``B = dx_next/dnu`` of the RK4 step (so
    ``B / h`` is the continuous input Jacobian).

    Measurement noise ``R`` (6 x 6) models a line extractor (as ``shared.sim.measurement_sim``
    corrupts the points): the fitted line is offset perpendicular to itself
    (``meas_std_offset_px``), which moves both points' v by ``offset / cos(theta)``, and rotated
    about the columns' midpoint (``meas_std_orientation_rad``), which moves them apart by
    ``(u_i - u_mid) * e / cos(theta)^2``, with theta the line's angle in the image; plus
    independent per-point v and Z noise. The filter evaluates R at the prior's theta.
    """

    # Point noise density per point coordinate (u [px^2/s], v [px^2/s], Z [m^2/s]); u is pinned
    # to its column so its entry is ignored. Models what the twist and the curvature do not
    # explain: height variation, a curvature that changes, gel compliance (10 px/sqrt(s) on v,
    # 0.1 mm/sqrt(s) on Z). Without the curvature state the v entry had to be 500 px^2/s, so that
    # the points could follow a curve's ramp the straight model does not predict; with it, 100
    # (closed loop, feature level, 5 trials: s-shape at 2 cm/s beta RMSE 0.048 against 0.050 with
    # 500, and r 0.24 against 0.26 mm).
    point_noise_density: tuple[float, float, float] = (0.0, 100.0, 1e-8)
    # Extra noise directly on xi (r [m^2/s], beta [rad^2/s], alpha [rad^2/s], delta [m^2/s]);
    # wiped out by the re-projection xi := E(s) after each correction.
    feature_noise_density: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    # Twist noise density ((m/s)^2/s for v, (rad/s)^2/s for omega): the error of the twist
    # computed from the joint states (about 0.1 mm/sqrt(s) and 3 mrad/sqrt(s)).
    twist_noise_density: tuple[float, ...] = (1e-8, 1e-8, 1e-8, 1e-5, 1e-5, 1e-5)

    # Measurement noise (standard deviations).
    meas_std_u_px: float = 0.5
    meas_std_offset_px: float = 10.4  # the paper's NNaLF position error (Table I)
    meas_std_v_point_px: float = 0.0
    meas_std_orientation_rad: float = 0.034  # as the simulated extractor (shared.sim.scenarios)
    meas_std_z_m: float = 5e-5

    # Initial covariance: per-state standard deviations (10 values; the u entries are ignored, u
    # is pinned); None derives it from R through E, as for a state built from one measurement.
    initial_std: tuple[float, ...] | None = None

    # Out-of-sequence handling.
    history_s: float = 0.5  # how far back measurements may be applied [s]
    delayed_update: bool = True  # apply at capture time (False: at arrival time, as the paper)
    max_step_s: float = 0.02  # predictions over longer intervals are sub-stepped [s]

    # The contour's curvature as a state (kappa [1/m], see the module doc): its random walk density
    # per metre travelled along the contour [(1/m)^2/m] (a curvature changes along the contour,
    # not with time: a sensor that stands still sees none change), its initial standard deviation
    # [1/m]; |kappa| is kept within max_curvature (a 5 mm radius: sharper is a corner, which no
    # curvature describes). Closed loop at feature level (5 trials of s-shape at 2 cm/s, one
    # straight edge at 0.5 cm/s): 1e6 gave beta RMSE 0.046 and 0.031 rad; 2e6, 0.046 and 0.033
    # (and a beta spike past 0.08 on the edge); a density per second instead, 3e3: 0.049 and 0.029,
    # 3e4: 0.046 and 0.036.
    curvature_state: bool = True
    curvature_noise_density: float = 1e6
    initial_curvature_std: float = 10.0
    max_curvature: float = 200.0

    # Innovation gate: reject a measurement whose NIS exceeds this chi-square quantile of the
    # informative measurement dimension (4); None disables the gate.
    gate_probability: float | None = 0.999
    # The gate guards against single bad frames. When the contour really changes faster than the
    # model predicts (a corner, a push), every frame fails it and the filter would drift away for
    # good: after this many consecutive outliers it restarts from the measurement instead.
    max_consecutive_outliers: int = 2

    # The prediction (RK4 step, Jacobians and covariance) as one compiled C function
    # (shared/estimator_codegen.py: ~30 us against ~450 us a step) where a C compiler is found;
    # the interpreted CasADi and numpy step otherwise, or with False.
    codegen: bool = True

    def __post_init__(self) -> None:
        _check_non_negative("point_noise_density", self.point_noise_density, 3)
        _check_non_negative("feature_noise_density", self.feature_noise_density, 4)
        _check_non_negative("twist_noise_density", self.twist_noise_density, N_INPUTS)
        for name in ("meas_std_offset_px", "meas_std_v_point_px", "meas_std_orientation_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"EKFConfig.{name} must be finite and >= 0, got {value}")
        for name in ("curvature_noise_density", "initial_curvature_std"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"EKFConfig.{name} must be finite and >= 0, got {value}")
        for name in ("meas_std_u_px", "meas_std_z_m", "history_s", "max_step_s", "max_curvature"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"EKFConfig.{name} must be finite and > 0, got {value}")
        if self.meas_std_offset_px == 0.0 and self.meas_std_v_point_px == 0.0:
            raise ValueError("EKFConfig: v needs some measurement noise (offset or per point)")
        if self.meas_std_v_point_px == 0.0 and self.meas_std_orientation_rad == 0.0:
            raise ValueError("EKFConfig: v1 - v2 needs some noise (orientation or per point)")
        if self.initial_std is not None:
            _check_non_negative("initial_std", tuple(self.initial_std), N_STATES)
        if self.gate_probability is not None and not 0.0 < self.gate_probability < 1.0:
            raise ValueError(f"EKFConfig.gate_probability must be in (0, 1) or None: {self.gate_probability}")

    def measurement_covariance(self, model: TactileModel, theta: float = 0.0) -> np.ndarray:
        """R (6 x 6) for y = (u1, v1, Z1, u2, v2, Z2), the line at angle theta [rad] in the image."""
        # In Python floats (the filter builds one at every correction; numpy's calls on a 2 x 2
        # block cost ten times the arithmetic), the same operations in the same order as
        # offset^2 sec^2 11^T + (orientation sec^2)^2 lever lever^T + v_point^2 I on the v's.
        c1, c2 = (float(c) for c in model.intrinsics.columns)
        middle = (c1 + c2) / 2.0
        lever = (c1 - middle, c2 - middle)  # [px] from the midpoint the line turns about
        secant2 = 1.0 / math.cos(theta) ** 2
        offset = self.meas_std_offset_px**2 * secant2
        turn = (self.meas_std_orientation_rad * secant2) ** 2
        point = self.meas_std_v_point_px**2
        R = np.zeros((N_MEASUREMENTS, N_MEASUREMENTS))
        for a, i in ((0, 1), (1, 4)):
            for b, j in ((0, 1), (1, 4)):
                R[i, j] = offset + turn * (lever[a] * lever[b]) + (point if a == b else 0.0)
        R[0, 0] = R[3, 3] = self.meas_std_u_px**2
        R[2, 2] = R[5, 5] = self.meas_std_z_m**2
        return R


@dataclass(frozen=True)
class UpdateResult:
    """What ``FeatureEKF.update`` did with one measurement."""

    accepted: bool
    reason: str  # one of REASONS
    capture_time: float
    lag_s: float  # filter time minus capture time at arrival [s]
    # y - h(x) with x the prior at the time the measurement was applied (None when not computed).
    innovation: np.ndarray | None = None
    nis: float = math.nan  # normalised innovation squared (nan when not computed)
    reprocessed_steps: int = 0  # RK4 steps re-run to bring the correction up to the present


@dataclass
class _Checkpoint:
    """Posterior at time t, including every measurement captured at or before t (x and P with
    the curvature: N_AUG)."""

    t: float
    x: np.ndarray
    P: np.ndarray


@dataclass(frozen=True)
class _Segment:
    """The twist nu, held from t0 to t1 (consecutive checkpoints)."""

    t0: float
    t1: float
    nu: np.ndarray


@dataclass(frozen=True)
class _Measurement:
    capture_time: float
    y: np.ndarray  # on the columns


@dataclass
class _History:
    checkpoints: list[_Checkpoint] = field(default_factory=list)
    segments: list[_Segment] = field(default_factory=list)  # segments[i]: checkpoints[i] -> [i + 1]
    measurements: list[_Measurement] = field(default_factory=list)  # accepted, sorted by capture time


# --- the filter -------------------------------------------------------------------------------------


class FeatureEKF:
    """EKF on x = (s1, s2, xi) driven by the sensor camera's twist, with delayed updates.

    Call ``initialize`` with a first measurement, then ``predict`` at the control rate with the
    twist held since the previous call, and ``update`` whenever a measurement arrives, with its
    capture time. ``predict`` and ``update`` before ``initialize`` raise ``RuntimeError``.
    """

    def __init__(self, model: TactileModel, config: EKFConfig | None = None) -> None:
        self.model = model
        self.config = config = config if config is not None else EKFConfig()
        self._columns = np.array(model.intrinsics.columns, dtype=float)
        self._q_points = np.tile(np.array(config.point_noise_density, dtype=float), 2)
        self._q_points[list(U_INDICES)] = 0.0
        self._q_features = np.array(config.feature_noise_density, dtype=float)
        self._q_twist = np.array(config.twist_noise_density, dtype=float)
        self._q_curvature = config.curvature_noise_density if config.curvature_state else 0.0
        self._curvature_var0 = config.initial_curvature_std**2 if config.curvature_state else 0.0
        self.gate_dof = len(INFORMATIVE)
        self.gate_threshold = (
            chi2_quantile(config.gate_probability, self.gate_dof)
            if config.gate_probability is not None
            else math.inf
        )

        # One CasADi call per step: the model's RK4 step on the curved contour and its Jacobians,
        # and dE/ds at the start.
        x = ca.SX.sym("x", N_AUG)
        nu = ca.SX.sym("nu", N_INPUTS)
        dt = ca.SX.sym("dt")
        s = ca.SX.sym("s", 6)
        xi = model.contour_features_fn(s[0:3], s[3:6])
        self._features_fn = ca.Function("features_and_jacobian", [s], [xi, ca.jacobian(xi, s)])
        x_next, A, A_curvature, B = model.rk4_curved_jacobians_fn(x[:N_STATES], x[CURVATURE_INDEX], nu, dt)
        _, dE_ds = self._features_fn(x[0:6])
        self._step_fn = ca.Function("ekf_step", [x, nu, dt], [x_next, A, A_curvature, B, dE_ds])
        if config.codegen:
            fast = compiled_propagate(self)
            if fast is not None:
                self._propagate = fast  # type: ignore[method-assign]
            features = compiled_features(self)
            if features is not None:
                self._features = features  # type: ignore[method-assign]

        self._history = _History()
        self._counts = dict.fromkeys(REASONS, 0)
        self._last_update_capture_time: float | None = None
        self._consecutive_outliers = 0
        self._outlier_streak: list[_Measurement] = []  # the consecutive outliers, newest last

    # --- state access -----------------------------------------------------------------------------

    @property
    def initialized(self) -> bool:
        return bool(self._history.checkpoints)

    def _latest(self) -> _Checkpoint:
        if not self._history.checkpoints:
            raise RuntimeError("FeatureEKF: not initialized (call initialize with a first measurement)")
        return self._history.checkpoints[-1]

    @property
    def t(self) -> float:
        """Time of the current estimate [s]."""
        return self._latest().t

    @property
    def x(self) -> np.ndarray:
        """Current state estimate (10,), a copy."""
        return self._latest().x[:N_STATES].copy()

    @property
    def P(self) -> np.ndarray:  # noqa: N802 (the paper's name)
        """Current covariance (10 x 10), a copy."""
        return self._latest().P[:N_STATES, :N_STATES].copy()

    @property
    def curvature(self) -> float:
        """The contour's curvature under the sensor [1/m] (0 without the curvature state)."""
        return float(self._latest().x[CURVATURE_INDEX])

    @property
    def curvature_variance(self) -> float:
        """Its variance [1/m^2]."""
        return float(self._latest().P[CURVATURE_INDEX, CURVATURE_INDEX])

    @property
    def last_update_capture_time(self) -> float | None:
        """Capture time of the newest measurement applied (initialize included), None before."""
        return self._last_update_capture_time

    @property
    def counts(self) -> dict[str, int]:
        """How many measurements ended with each reason (REASONS)."""
        return dict(self._counts)

    @property
    def n_outliers(self) -> int:
        return self._counts[REASON_OUTLIER]

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """(x, P) at ``self.t`` (the 10 states), copies."""
        latest = self._latest()
        return latest.x[:N_STATES].copy(), latest.P[:N_STATES, :N_STATES].copy()

    # --- public steps -------------------------------------------------------------------------------

    def initialize(self, t: float, y: np.ndarray, curvature: tuple[float, float] | None = None) -> None:
        """Start (or restart) from a measurement y = (s1, s2) taken at time t: xi = E(s1, s2);
        the curvature from ``curvature`` (mean [1/m], variance), else 0 with the initial one."""
        t = self._check_time(t, "initialize")
        y = self._check_measurement_shape(y, "initialize")
        if not np.all(np.isfinite(y)):
            raise ValueError(f"FeatureEKF.initialize: y must be finite, got {y}")
        y_columns = self._on_columns(y)
        if y_columns is None:
            raise ValueError(f"FeatureEKF.initialize: y is not a usable pair of tactile points: {y}")
        xi, dE_ds = self._features(y_columns)
        kappa, kappa_var = (0.0, self._curvature_var0) if curvature is None else curvature
        x = np.concatenate([y_columns, xi, [kappa]])
        if self.config.initial_std is None:
            G = self._manifold_map(dE_ds)[:, :6]
            P = G @ self._measurement_covariance(x) @ G.T
        else:
            P = np.zeros((N_AUG, N_AUG))
            P[:N_STATES, :N_STATES] = np.diag(np.square(np.asarray(self.config.initial_std, dtype=float)))
        P[CURVATURE_INDEX, CURVATURE_INDEX] = kappa_var
        self._pin(x, P)
        self._history = _History(checkpoints=[_Checkpoint(t, x, P)])
        self._last_update_capture_time = t
        self._consecutive_outliers = 0
        self._outlier_streak = []

    def predict(self, t: float, nu: np.ndarray) -> None:
        """Propagate from ``self.t`` to ``t`` with the twist ``nu`` (6,) held over the interval.

        Intervals longer than ``max_step_s`` are split into equal RK4 steps. Each step's input and
        posterior go into the history, which keeps ``history_s`` seconds (plus one older entry).
        ``t == self.t`` does nothing; ``t < self.t`` raises ValueError.
        """
        t = self._check_time(t, "predict")
        nu = np.asarray(nu, dtype=float)
        if nu.shape != (N_INPUTS,):
            raise ValueError(f"FeatureEKF.predict: nu must have shape ({N_INPUTS},), got {nu.shape}")
        if not np.all(np.isfinite(nu)):
            raise ValueError(f"FeatureEKF.predict: nu must be finite, got {nu}")
        latest = self._latest()
        interval = t - latest.t
        if interval < -_TIME_EPS:
            raise ValueError(f"FeatureEKF.predict: time went backwards ({t} < {latest.t})")
        if interval <= _TIME_EPS:
            return
        nu = nu.copy()
        n_steps = max(1, math.ceil(interval / self.config.max_step_s - 1e-9))
        x, P = latest.x, latest.P
        t0 = latest.t
        for i in range(1, n_steps + 1):
            t1 = t if i == n_steps else latest.t + interval * i / n_steps
            x, P = self._propagate(x, P, nu, t1 - t0)
            self._history.segments.append(_Segment(t0, t1, nu))
            self._history.checkpoints.append(_Checkpoint(t1, x, P))
            t0 = t1
        self._trim_history()

    def update(self, capture_time: float, y: np.ndarray) -> UpdateResult:
        """Correct with a measurement y = (s1, s2) (6,) captured at ``capture_time``.

        With ``delayed_update`` the correction is made at the capture time and carried to the
        present; without, it is made on the current state. Wrong shapes raise ValueError; NaN,
        stale, future, unusable and outlying measurements are rejected and leave the state as is.
        """
        y = self._check_measurement_shape(y, "update")
        latest = self._latest()
        try:
            capture_time = float(capture_time)
        except (TypeError, ValueError) as error:
            raise ValueError(
                f"FeatureEKF.update: capture_time must be a number, got {capture_time!r}"
            ) from error
        lag = latest.t - capture_time if math.isfinite(capture_time) else math.nan
        if not (math.isfinite(capture_time) and np.all(np.isfinite(y))):
            return self._reject(REASON_NOT_FINITE, capture_time, lag)
        if capture_time > latest.t + _TIME_EPS:
            return self._reject(REASON_FUTURE, capture_time, lag)
        oldest = max(latest.t - self.config.history_s, self._history.checkpoints[0].t)
        if capture_time < oldest - _TIME_EPS:
            return self._reject(REASON_TOO_OLD, capture_time, lag)
        y_columns = self._on_columns(y)
        if y_columns is None:
            return self._reject(REASON_INVALID, capture_time, lag)
        measurement = _Measurement(capture_time, y_columns)
        result = self._apply(measurement, lag)
        if result.reason != REASON_OUTLIER:
            self._consecutive_outliers = 0
            self._outlier_streak = []
            return result
        self._consecutive_outliers += 1
        n = self.config.max_consecutive_outliers
        self._outlier_streak = [*self._outlier_streak, measurement][-n:]
        if self._consecutive_outliers < n:
            return result
        return self._reacquire(lag, result)

    def _apply(self, measurement: _Measurement, lag: float) -> UpdateResult:
        if self.config.delayed_update:
            return self._update_at_capture_time(measurement, lag)
        return self._update_now(measurement, lag)

    def _reacquire(self, lag: float, outlier: UpdateResult) -> UpdateResult:
        """Restart from the oldest of the last outliers at its capture time, replay the stored
        twists to now and apply the other outliers, if every one passes the restarted filter's
        gate: they then agree on where the contour is (it moved: a corner, a push). Otherwise they
        disagree (a distractor line, a jump) and the filter stays as it was."""
        history = self._history
        saved = (history, dict(self._counts), self._last_update_capture_time)
        streak = self._outlier_streak
        seed = streak[0]
        capture_time = seed.capture_time
        t_now = history.checkpoints[-1].t
        replay = [seg for seg in history.segments if seg.t1 > capture_time + _TIME_EPS]
        if not self.config.delayed_update:
            capture_time, replay = t_now, []  # the paper's filter knows no past: restart now
        # The contour's curvature is not what jumped (a push, a corner): it carries over, less sure.
        latest = history.checkpoints[-1]
        curvature = (
            latest.x[CURVATURE_INDEX],
            latest.P[CURVATURE_INDEX, CURVATURE_INDEX] + self._curvature_var0,
        )
        self.initialize(capture_time, seed.y, curvature)
        for seg in replay:
            self.predict(seg.t1, seg.nu)
        if self.t < t_now - _TIME_EPS:  # the capture time lay inside the newest segment only
            self.predict(t_now, replay[-1].nu if replay else np.zeros(N_INPUTS))
        agree = all(self._apply(m, lag).accepted for m in streak[1:])
        self._counts = saved[1]
        if not agree:
            self._history, self._last_update_capture_time = saved[0], saved[2]
            self._outlier_streak = streak[1:]  # the next outlier tries again from the next oldest
            self._consecutive_outliers = len(self._outlier_streak)
            self._counts[REASON_DISCORDANT] += 1
            return outlier
        self._consecutive_outliers = 0
        self._outlier_streak = []
        self._counts[REASON_OUTLIER] -= 1  # counted as a re-acquisition instead
        self._counts[REASON_REACQUIRED] += 1
        return UpdateResult(
            True, REASON_REACQUIRED, outlier.capture_time, lag, outlier.innovation, outlier.nis, len(replay)
        )

    # --- the two update modes -----------------------------------------------------------------------

    def _update_now(self, measurement: _Measurement, lag: float) -> UpdateResult:
        latest = self._latest()
        accepted, x, P, innovation, nis = self._correct(latest.x, latest.P, measurement.y, gate=True)
        if not accepted:
            return self._reject(REASON_OUTLIER, measurement.capture_time, lag, innovation, nis)
        self._history.checkpoints[-1] = _Checkpoint(latest.t, x, P)
        return self._accept(measurement.capture_time, lag, innovation, nis, 0)

    def _update_at_capture_time(self, new: _Measurement, lag: float) -> UpdateResult:
        """Roll back to the capture time, correct, and replay the inputs and later measurements."""
        history = self._history
        times = [c.t for c in history.checkpoints]
        # Last checkpoint at or before the capture time (it already holds the measurements up to it).
        k = max(0, bisect.bisect_right(times, new.capture_time + _TIME_EPS) - 1)
        start = history.checkpoints[k]
        # Events to apply after the checkpoint, in capture order; the new one after equal stamps.
        later = [m for m in history.measurements if m.capture_time > start.t + _TIME_EPS]
        position = bisect.bisect_right([m.capture_time for m in later], new.capture_time)
        events = [*later[:position], new, *later[position:]]

        x, P, t_now = start.x, start.P, start.t
        new_checkpoints: list[_Checkpoint] = []
        steps = 0
        event = 0
        innovation: np.ndarray | None = None
        nis = math.nan
        # Boundaries: the start checkpoint (events exactly at it), then each later segment's end.
        boundaries: list[tuple[float, np.ndarray | None]] = [(start.t, None)]
        boundaries += [(seg.t1, seg.nu) for seg in history.segments[k:]]
        for t_end, nu in boundaries:
            while event < len(events) and events[event].capture_time <= t_end + _TIME_EPS:
                m = events[event]
                if nu is not None and m.capture_time - t_now > _TIME_EPS:
                    x, P = self._propagate(x, P, nu, m.capture_time - t_now)
                    steps += 1
                    t_now = m.capture_time
                is_new = m is new
                accepted, x_c, P_c, innov, value = self._correct(x, P, m.y, gate=is_new)
                if is_new:
                    innovation, nis = innov, value
                    if not accepted:
                        return self._reject(REASON_OUTLIER, new.capture_time, lag, innov, value)
                # Earlier measurements keep their acceptance (their gate was passed on arrival).
                x, P = x_c, P_c
                event += 1
            if nu is not None and t_end - t_now > _TIME_EPS:
                x, P = self._propagate(x, P, nu, t_end - t_now)
                steps += 1
            t_now = t_end
            new_checkpoints.append(_Checkpoint(t_end, x, P))

        history.checkpoints[k:] = new_checkpoints
        history.measurements = [*history.measurements[: len(history.measurements) - len(later)], *events]
        return self._accept(new.capture_time, lag, innovation, nis, steps)

    def _accept(
        self, capture_time: float, lag: float, innovation: np.ndarray | None, nis: float, steps: int
    ) -> UpdateResult:
        self._counts[REASON_ACCEPTED] += 1
        previous = self._last_update_capture_time
        self._last_update_capture_time = capture_time if previous is None else max(previous, capture_time)
        return UpdateResult(True, REASON_ACCEPTED, capture_time, lag, innovation, nis, steps)

    def _reject(
        self,
        reason: str,
        capture_time: float,
        lag: float,
        innovation: np.ndarray | None = None,
        nis: float = math.nan,
    ) -> UpdateResult:
        self._counts[reason] += 1
        return UpdateResult(False, reason, capture_time, lag, innovation, nis, 0)

    # --- numerics -----------------------------------------------------------------------------------

    def _propagate(
        self, x: np.ndarray, P: np.ndarray, nu: np.ndarray, h: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """One RK4 step of the mean and the covariance over h [s] with nu held."""
        x_next, A, A_curvature, B, dE_ds = self._step_fn(x, nu, h)
        F = np.eye(N_AUG)
        F[:N_STATES, :N_STATES] = A
        F[:N_STATES, CURVATURE_INDEX] = np.asarray(A_curvature).ravel()
        B_aug = np.zeros((N_AUG, N_INPUTS))
        B_aug[:N_STATES] = B
        G = self._manifold_map(np.asarray(dE_ds))[:, :6]
        Q = (G * (self._q_points * h)) @ G.T + (B_aug * (self._q_twist / h)) @ B_aug.T
        Q[XI, XI] += np.diag(self._q_features * h)
        # The curvature changes along the contour, not with time: its walk is per metre travelled.
        Q[CURVATURE_INDEX, CURVATURE_INDEX] += self._q_curvature * abs(nu[0]) * h
        P_next = F @ P @ F.T + Q
        limit = self.config.max_curvature
        x_next = np.append(np.asarray(x_next).ravel(), min(max(x[CURVATURE_INDEX], -limit), limit))
        # Keep beta in E's range (-pi/2, pi/2].
        beta = x_next[BETA_INDEX]
        if beta > np.pi / 2 or beta <= -np.pi / 2:
            x_next[BETA_INDEX] = beta - np.pi * math.floor((beta + np.pi / 2) / np.pi)
        self._pin(x_next, P_next)
        return x_next, 0.5 * (P_next + P_next.T)

    def _correct(
        self, x: np.ndarray, P: np.ndarray, y: np.ndarray, gate: bool
    ) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, float]:
        """Kalman correction with H = [I6, 0], then xi := E(s1, s2). Returns the inputs if gated out."""
        innovation = y - x[:6]
        R = self._measurement_covariance(x)
        S = P[:6, :6] + R
        S_inv = np.linalg.inv(S)
        nis = float(innovation @ S_inv @ innovation)
        if gate and not nis <= self.gate_threshold:
            return False, x, P, innovation, nis
        K = P[:, :6] @ S_inv
        x_post = x + K @ innovation
        # Joseph form: stays symmetric positive semi-definite with the singular P of the manifold.
        I_KH = np.eye(N_AUG)
        I_KH[:, :6] -= K
        P_post = I_KH @ P @ I_KH.T + K @ R @ K.T
        # Re-project: xi is a function of the points, keep the mean and the covariance on it.
        self._pin(x_post, P_post)
        xi, dE_ds = self._features(x_post[:6])
        x_post[XI] = xi
        G = self._manifold_map(dE_ds)
        P_post = G @ P_post @ G.T
        return True, x_post, 0.5 * (P_post + P_post.T), innovation, nis

    def _measurement_covariance(self, x: np.ndarray) -> np.ndarray:
        """R at the image angle of the line through the state's points (the prior's, not y's)."""
        theta = math.atan2(x[4] - x[1], x[3] - x[0])
        if abs(theta) >= 1.5:  # a line nearly along the columns: cap the 1 / cos growth
            theta = math.copysign(1.5, theta)
        return self.config.measurement_covariance(self.model, theta)

    def _features(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xi, dE_ds = self._features_fn(s)
        return np.asarray(xi).ravel(), np.asarray(dE_ds)

    @staticmethod
    def _manifold_map(dE_ds: np.ndarray) -> np.ndarray:
        """G (11 x 11): the Jacobian of x -> (s1, s2, E(s1, s2), kappa), zero on the u's."""
        G = np.zeros((N_AUG, N_AUG))
        G[:6, :6] = np.eye(6)
        G[XI, :6] = dE_ds
        G[CURVATURE_INDEX, CURVATURE_INDEX] = 1.0
        for i in U_INDICES:
            G[:, i] = 0.0
            G[i, i] = 1.0
        return G

    def _pin(self, x: np.ndarray, P: np.ndarray) -> None:
        """u1, u2 are the image columns, exactly: set them, zero their covariance (in place)."""
        x[list(U_INDICES)] = self._columns
        for i in U_INDICES:
            P[i, :] = 0.0
            P[:, i] = 0.0

    def _on_columns(self, y: np.ndarray) -> np.ndarray | None:
        """y with its points ordered (behind, ahead) and slid along their line onto the columns.

        None if the points cannot be a contour's intersections with the columns.
        """
        s_a, s_b = y[S1], y[S2]
        if s_a[0] > s_b[0]:
            s_a, s_b = s_b, s_a
        if s_a[2] <= 0.0 or s_b[2] <= 0.0:
            return None
        # Points too close in u would extrapolate their noise onto the columns.
        if s_b[0] - s_a[0] < MIN_POINT_SPREAD_PX:
            return None
        on = np.abs(np.array([s_a[0], s_b[0]]) - self._columns) <= 1e-9
        if on.all():
            return np.concatenate([s_a, s_b])
        k = self.model.intrinsics
        X_a = self.model.back_project(s_a)
        X_b = self.model.back_project(s_b)
        chord = X_b - X_a
        out = []
        for column in self._columns:
            # Point X_a + lam * chord on the plane X = c Z of the column.
            c = (column - k.cx) / k.f
            denominator = chord[0] - c * chord[2]
            if abs(denominator) < 1e-12:
                return None
            lam = (c * X_a[2] - X_a[0]) / denominator
            X = X_a + lam * chord
            if X[2] <= 0.0:
                return None
            s = self.model.project(X)
            s[0] = column  # exact, against rounding
            out.append(s)
        return np.concatenate(out)

    def _trim_history(self) -> None:
        """Keep the last checkpoint at or before t - history_s and everything after it."""
        history = self._history
        horizon = history.checkpoints[-1].t - self.config.history_s
        times = [c.t for c in history.checkpoints]
        k = bisect.bisect_right(times, horizon + _TIME_EPS) - 1
        if k > 0:
            del history.checkpoints[:k]
            del history.segments[:k]
        first = history.checkpoints[0].t
        history.measurements = [m for m in history.measurements if m.capture_time > first + _TIME_EPS]

    # --- input checks -------------------------------------------------------------------------------

    @staticmethod
    def _check_time(t: float, where: str) -> float:
        try:
            t = float(t)
        except (TypeError, ValueError) as error:
            raise ValueError(f"FeatureEKF.{where}: t must be a number, got {t!r}") from error
        if not math.isfinite(t):
            raise ValueError(f"FeatureEKF.{where}: t must be finite, got {t}")
        return t

    @staticmethod
    def _check_measurement_shape(y: np.ndarray, where: str) -> np.ndarray:
        y = np.asarray(y, dtype=float)
        if y.shape != (N_MEASUREMENTS,):
            raise ValueError(f"FeatureEKF.{where}: y must have shape ({N_MEASUREMENTS},), got {y.shape}")
        return y
