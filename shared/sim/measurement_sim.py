"""Simulated feature measurements: the two tactile points as the segmenter would deliver them.

At each capture instant (``rate_hz``, 15 Hz for a GelSight Mini) the ground-truth reading is
corrupted the way a segmented contour line is: the whole line is offset perpendicular to itself and
rotated about its midpoint, and each point's depth Z is off. The points stay on their image
columns. A frame may be dropped (``drop_probability``) and becomes available after a latency drawn
uniformly in ``latency_s``. Two models of the errors (``MeasurementConfig.model``):

- ``"measured"`` (the default): NNaLF's errors as measured on rendered frames along closed-loop
  trajectories (``benchmarks/perception_errors.py``, the parameters in ``nnalf_errors.toml``
  beside this file, :class:`ErrorModel`). Away from corners the offset and the orientation errors
  are biased and strongly correlated from frame to frame (AR(1) per component), each Z error is
  positive and log-normal (the crest depth is read a little beside the crest); within
  ``range_m`` of a sharp corner the extractor fits one line across both edges, so the errors
  follow a measured profile over the signed distance to the corner (offset and orientation
  mirrored with the turn's sign), with their own spread; jumps (a distractor line, a far-off fit)
  and misses (no line found although in contact) at their measured rates.
- ``"white"``: the paper's Table I figures as white, unbiased noise, exactly what the EKF assumes:
  offset std ``position_noise_px``, orientation std ``orientation_noise_rad``, each Z std
  ``depth_noise_m``.

Every call draws the same amount of randomness, so a seeded run is reproducible whatever the
contact state, the drops or the situation.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.sim.scenarios import MeasurementConfig
from shared.sim.touch_world import Contour, TouchReading
from shared.tactile_model import TactileModel

__all__ = [
    "DEFAULT_ERROR_MODEL_PATH",
    "ErrorModel",
    "ErrorProcess",
    "FeatureMeasurement",
    "FeatureSensorSim",
    "FrameErrors",
    "corner_arcs",
    "error_statistics",
    "fit_error_model",
    "frame_errors",
    "load_error_model",
    "load_measured_statistics",
    "nearest_corner",
    "statistics_of",
    "write_error_model",
]

DEFAULT_ERROR_MODEL_PATH = Path(__file__).with_name("nnalf_errors.toml")
_DEPTH_FLOOR_M = 1e-9  # depth errors are taken in log space from here up


@dataclass(frozen=True, eq=False)
class FeatureMeasurement:
    """One measured frame: y = (s1, s2) (6,), NaN without contact."""

    capture_time: float  # when the image was taken [s]
    available_time: float  # when the features reach the estimator [s]
    contact: bool
    y: np.ndarray


# --- the measured error model ---------------------------------------------------------------------


@dataclass(frozen=True)
class Component:
    """One error component's AR(1) process: ``e_k = mean + std * z_k``,
    ``z_k = ar1 z_(k-1) + sqrt(1 - ar1^2) w_k`` with w white, unit normal (z is stationary N(0, 1))."""

    mean: float
    std: float
    ar1: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mean) and math.isfinite(self.std) and self.std >= 0.0):
            raise ValueError(f"an error component needs a finite mean and std >= 0, got {self}")
        if not -1.0 < self.ar1 < 1.0:
            raise ValueError(f"an AR(1) coefficient must lie in (-1, 1), got {self.ar1}")


@dataclass(frozen=True)
class Jumps:
    """Outlying frames: a line far from the contour (a distractor picked, a fit gone astray).

    A jump starts at a frame with ``probability`` and lasts ``mean_length_frames`` on average
    (geometric); it adds one draw of N(offset_mean_px, offset_std_px) and N(orientation_mean_rad,
    orientation_std_rad) to the line and of N(log_depth_mean, log_depth_std) to ln of both depth
    errors, held while it lasts. Fitted to the frames far out in the tails, it is the
    heavy-tailed part of a two-component mixture (the AR(1) processes the core).
    """

    probability: float
    mean_length_frames: float
    offset_mean_px: float
    offset_std_px: float
    orientation_mean_rad: float
    orientation_std_rad: float
    log_depth_mean: float = 0.0
    log_depth_std: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.probability < 1.0:
            raise ValueError(f"jump probability must lie in [0, 1), got {self.probability}")
        if not self.mean_length_frames >= 1.0:
            raise ValueError(f"jump mean_length_frames must be >= 1, got {self.mean_length_frames}")
        if not (self.offset_std_px >= 0.0 and self.orientation_std_rad >= 0.0 and self.log_depth_std >= 0.0):
            raise ValueError("jump sizes must be >= 0")


@dataclass(frozen=True)
class Regime:
    """The errors in one situation. ``offset`` [px] and ``orientation`` [rad] of the line,
    ``log_depth``: ln of each point's depth error [ln m]; ``miss_probability``: no line found;
    ``jumps``: the tails."""

    offset: Component
    orientation: Component
    log_depth: Component
    miss_probability: float
    jumps: Jumps

    def __post_init__(self) -> None:
        if not 0.0 <= self.miss_probability < 1.0:
            raise ValueError(f"miss_probability must lie in [0, 1), got {self.miss_probability}")


@dataclass(frozen=True)
class CornerProfile:
    """The errors' medians over the signed distance from a sharp corner [m] (positive past it),
    one row per corner angle ``turn_rad`` (the turns measured: 60 and 90 degrees).

    ``offset_px`` and ``orientation_rad`` are for a left turn (mirrored for a right one);
    ``log_depth_behind`` and ``log_depth_ahead`` are ln of the depth error of the point on the
    column behind the centre (s1) and ahead of it (s2). Linearly interpolated between the
    distances, and between the rows by the corner's angle (the nearest row beyond them).
    """

    range_m: float
    turn_rad: tuple[float, ...]
    distance_m: tuple[float, ...]
    offset_px: tuple[tuple[float, ...], ...]
    orientation_rad: tuple[tuple[float, ...], ...]
    log_depth_behind: tuple[tuple[float, ...], ...]
    log_depth_ahead: tuple[tuple[float, ...], ...]

    def __post_init__(self) -> None:
        n = len(self.distance_m)
        if not (math.isfinite(self.range_m) and self.range_m > 0.0):
            raise ValueError(f"corner range_m must be > 0, got {self.range_m}")
        if n < 2 or np.any(np.diff(self.distance_m) <= 0.0):
            raise ValueError("a corner profile needs at least 2 increasing distances")
        if len(self.turn_rad) < 1 or np.any(np.diff(self.turn_rad) <= 0.0):
            raise ValueError("a corner profile needs increasing corner angles turn_rad")
        for name in _PROFILE_TABLES:
            rows = getattr(self, name)
            if len(rows) != len(self.turn_rad) or any(
                len(r) != n or not all(math.isfinite(v) for v in r) for r in rows
            ):
                raise ValueError(
                    f"corner profile {name}: {len(self.turn_rad)} rows of {n} finite values expected"
                )

    def at(self, d: float, turn_rad: float) -> tuple[float, float, float, float]:
        """(offset, orientation, ln depth behind, ln depth ahead) at distance d [m] from a corner
        turning by |turn_rad|."""
        x = self.distance_m
        turns = self.turn_rad
        out = []
        for name in _PROFILE_TABLES:
            per_turn = [float(np.interp(d, x, row)) for row in getattr(self, name)]
            out.append(float(np.interp(abs(turn_rad), turns, per_turn)))
        return out[0], out[1], out[2], out[3]


_PROFILE_TABLES = ("offset_px", "orientation_rad", "log_depth_behind", "log_depth_ahead")


@dataclass(frozen=True)
class ErrorModel:
    """A line extractor's measured errors: away from corners (``clear``) and near them
    (``corner``, its residuals about ``profile``)."""

    clear: Regime
    corner: Regime
    profile: CornerProfile

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ErrorModel:
        def regime(d: dict[str, Any]) -> Regime:
            return Regime(
                Component(**d["offset"]),
                Component(**d["orientation"]),
                Component(**d["log_depth"]),
                float(d["miss_probability"]),
                Jumps(**d["jumps"]),
            )

        p = data["profile"]
        profile = CornerProfile(
            float(p["range_m"]),
            tuple(float(v) for v in p["turn_rad"]),
            tuple(float(v) for v in p["distance_m"]),
            *(tuple(tuple(float(v) for v in row) for row in p[k]) for k in _PROFILE_TABLES),
        )
        return cls(regime(data["clear"]), regime(data["corner"]), profile)

    def covariance_std(self) -> tuple[float, float, float]:
        """(offset [px], orientation [rad], Z [m]) standard deviations of the errors away from
        corners, bias included (what an EKF that assumes white noise should take)."""
        c = self.clear
        z = c.log_depth
        # The log-normal depth error's root mean square.
        z_rms = math.exp(z.mean + z.std**2)
        return (
            math.hypot(c.offset.mean, c.offset.std),
            math.hypot(c.orientation.mean, c.orientation.std),
            z_rms,
        )


def load_error_model(path: str | Path | None = None) -> ErrorModel:
    """The fitted model from its TOML file (None: the shipped one); ValueError naming the problem."""
    p = Path(path).expanduser() if path is not None else DEFAULT_ERROR_MODEL_PATH
    try:
        data = tomllib.loads(p.read_text())
        return ErrorModel.from_json(data["model"])
    except FileNotFoundError:
        raise ValueError(f"measurement error model: {p} does not exist") from None
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError) as error:
        raise ValueError(f"measurement error model {p}: {type(error).__name__}: {error}") from None


@dataclass
class ErrorProcess:
    """Draws the measured model's errors frame after frame (its AR(1) and jump states).

    ``step`` always draws 2 uniforms and 7 normals from ``rng``.
    """

    model: ErrorModel
    rng: np.random.Generator
    _z: np.ndarray | None = None  # the AR(1) states (offset, orientation, ln Z1, ln Z2), unit variance
    _jump: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (offset, orientation, ln Z) of a jump
    _in_jump: bool = False
    _jump_held: bool = False  # the jump's size is drawn (at its first frame)

    def step(self, corner_m: float = math.inf, turn: float = 0.0) -> tuple[bool, float, float, float, float]:
        """(missed, offset [px], orientation [rad], Z1 error [m], Z2 error [m]) of the next frame,
        ``corner_m`` from the nearest sharp corner (positive past it), ``turn`` its sign."""
        u = self.rng.random(2)  # miss, jump
        w = self.rng.standard_normal(7)  # AR innovations (4), a new jump's size (3)
        m = self.model
        near = abs(corner_m) <= m.profile.range_m
        regime = m.corner if near else m.clear
        parts = (regime.offset, regime.orientation, regime.log_depth, regime.log_depth)
        ar1 = np.array([c.ar1 for c in parts])
        # The first frame starts each process in its stationary distribution.
        self._z = w[:4].copy() if self._z is None else ar1 * self._z + np.sqrt(1.0 - ar1**2) * w[:4]
        if near:
            offset, orientation, log_z1, log_z2 = m.profile.at(corner_m, turn)
            mirror = -1.0 if turn < 0 else 1.0
            offset, orientation = mirror * offset, mirror * orientation
        else:
            offset, orientation = regime.offset.mean, regime.orientation.mean
            log_z1 = log_z2 = regime.log_depth.mean
        std = np.array([c.std for c in parts])
        e = np.array([offset, orientation, log_z1, log_z2]) + std * self._z
        j = regime.jumps
        # One uniform decides both: a jump goes on with 1 - 1 / length, or one starts with probability.
        self._in_jump = bool(u[1] < (1.0 - 1.0 / j.mean_length_frames if self._in_jump else j.probability))
        if self._in_jump and not self._jump_held:
            self._jump = np.array(
                [
                    j.offset_mean_px + j.offset_std_px * w[4],
                    j.orientation_mean_rad + j.orientation_std_rad * w[5],
                    j.log_depth_mean + j.log_depth_std * w[6],
                ]
            )
        self._jump_held = self._in_jump
        if not self._in_jump:
            self._jump = np.zeros(3)
        return (
            bool(u[0] < regime.miss_probability),
            float(e[0] + self._jump[0]),
            float(e[1] + self._jump[1]),
            float(math.exp(e[2] + self._jump[2])),
            float(math.exp(e[3] + self._jump[2])),
        )


# --- the simulated sensor ---------------------------------------------------------------------------


class FeatureSensorSim:
    """Noisy, delayed, lossy feature measurements from ground-truth touch readings.

    With the measured model, ``error_model`` is its parameters (None: loaded from
    ``config.error_model``, or the shipped file).
    """

    def __init__(
        self,
        config: MeasurementConfig,
        model: TactileModel,
        rng: np.random.Generator,
        error_model: ErrorModel | None = None,
    ) -> None:
        self.config = config
        self.model = model
        self.rng = rng
        self.period = 1.0 / config.rate_hz
        self.errors: ErrorProcess | None = None
        if config.model == "measured":
            self.errors = ErrorProcess(error_model or load_error_model(config.error_model), rng)
        self.misses = 0

    def next_capture_time(self, t: float) -> float:
        """The first capture instant (a multiple of 1 / rate_hz) strictly after t [s]."""
        if not math.isfinite(t):
            raise ValueError(f"time must be finite, got {t}")
        k = math.floor(t * self.config.rate_hz + 1e-9) + 1
        return k * self.period

    def capture(
        self, t: float, reading: TouchReading, corner: tuple[float, float] = (math.inf, 0.0)
    ) -> FeatureMeasurement | None:
        """The measurement of the frame captured at t [s], or None when the frame is dropped.

        ``corner``: (signed distance along the contour from the nearest sharp corner [m], its
        turn sign), :func:`nearest_corner`'s answer, for the measured model's corner errors.
        """
        if not math.isfinite(t):
            raise ValueError(f"capture time must be finite, got {t}")
        cfg = self.config
        u = self.rng.random(2)  # drop, latency
        if self.errors is None:
            e_perp, e_orient, e_z1, e_z2 = self.rng.standard_normal(4)
            missed = False
            offset_px = cfg.position_noise_px * e_perp
            orientation = cfg.orientation_noise_rad * e_orient
            dz1, dz2 = cfg.depth_noise_m * e_z1, cfg.depth_noise_m * e_z2
        else:
            missed, offset_px, orientation, dz1, dz2 = self.errors.step(*corner)
        if u[0] < cfg.drop_probability:
            return None
        lo, hi = cfg.latency_s
        available = t + lo + u[1] * (hi - lo)
        if not reading.contact or missed:
            self.misses += int(reading.contact)
            return FeatureMeasurement(t, available, False, np.full(6, np.nan))
        s1 = np.array(reading.s1, dtype=float)
        s2 = np.array(reading.s2, dtype=float)
        du = s2[0] - s1[0]
        theta = math.atan2(s2[1] - s1[1], du)  # the line's orientation in the image
        u_mid = 0.5 * (s1[0] + s2[0])
        # A perpendicular offset d moves the line by d / cos(theta) along v; a rotation by e about
        # the midpoint changes its slope from tan(theta) to tan(theta + e) (e at theta = 0).
        offset = offset_px / math.cos(theta)
        slope_change = math.tan(theta + orientation) - math.tan(theta)
        for s, dz in ((s1, dz1), (s2, dz2)):
            s[1] += offset + (s[0] - u_mid) * slope_change
            s[2] += dz
        return FeatureMeasurement(t, available, True, np.concatenate([s1, s2]))


# --- measuring an extractor's errors (benchmarks/perception_errors.py) ------------------------------

CORNER_TURN_RAD = math.radians(30.0)  # a contour turning more than this at one vertex is a corner
# A frame whose gel centre is this close (along the contour) to a corner sees it: the columns lie
# 5 mm either side of the centre, and the image reaches about 10 mm.
CORNER_RANGE_M = 0.008
# [px], [rad] an error beyond these is a jump (a distractor line, a fit across a corner), not noise.
JUMP_OFFSET_PX = 15.0
JUMP_ORIENTATION_RAD = 0.25
# A frame farther than this many robust standard deviations (1.4826 MAD) from its situation's core,
# in offset or orientation, is fitted as part of the tails (a jump), not of the AR(1) core.
TAIL_SCALES = 3.5


def corner_arcs(contour: Contour) -> tuple[np.ndarray, np.ndarray]:
    """(arc lengths [m], turns [rad]) of the contour's vertices that turn by more than
    ``CORNER_TURN_RAD``; a turn is positive to the left about the surface normal."""
    P, N = contour.points, contour.normals
    if contour.closed:
        before = P - np.roll(P, 1, axis=0)
        after = np.roll(P, -1, axis=0) - P
        arcs, normals = contour.arc_lengths, N
    else:
        before, after = P[1:-1] - P[:-2], P[2:] - P[1:-1]
        arcs, normals = contour.arc_lengths[1:-1], N[1:-1]
    nb = np.linalg.norm(before, axis=1)
    na = np.linalg.norm(after, axis=1)
    ok = (nb > 0) & (na > 0)
    cos = np.einsum("ij,ij->i", before[ok], after[ok]) / (nb[ok] * na[ok])
    turn = np.arccos(np.clip(cos, -1.0, 1.0))
    sign = np.where(np.einsum("ij,ij->i", np.cross(before[ok], after[ok]), normals[ok]) < 0.0, -1.0, 1.0)
    sharp = turn > CORNER_TURN_RAD
    return np.asarray(arcs[ok][sharp], dtype=float), (sign * turn)[sharp]


def nearest_corner(
    arc: float, corners: tuple[np.ndarray, np.ndarray], contour: Contour
) -> tuple[float, float]:
    """(signed distance along the contour [m] from the nearest corner to ``arc``, positive past
    it; that corner's turn [rad], positive to the left), (inf, 0) without corners or without an arc."""
    arcs, signs = corners
    if not (math.isfinite(arc) and len(arcs)):
        return math.inf, 0.0
    d = arc - arcs
    if contour.closed:
        d = (d + 0.5 * contour.length) % contour.length - 0.5 * contour.length
    i = int(np.argmin(np.abs(d)))
    return float(d[i]), float(signs[i])


@dataclass(frozen=True)
class FrameErrors:
    """One frame's extractor errors against the ground truth (NaN where not defined).

    ``offset_px``: the measured line's perpendicular distance from the true line at the columns'
    midpoint; ``orientation_rad``: its angle minus the true one; ``depth_m``: each point's Z error;
    ``xi``: the features' errors (beta wrapped to a half turn). ``sequence`` and ``k`` place the
    frame in its run (consecutive captures of one trial), for the frame-to-frame correlation.
    """

    sequence: tuple[int, int]
    k: int
    contact: bool  # the ground truth is in contact
    detected: bool  # the extractor found a line
    near_corner: bool
    corner_m: float = math.inf  # signed distance from the nearest corner [m], positive past it
    turn: float = 0.0  # that corner's turn [rad] (positive: left)
    offset_px: float = math.nan
    orientation_rad: float = math.nan
    depth_m: tuple[float, float] = (math.nan, math.nan)
    xi: tuple[float, float, float, float] = (math.nan, math.nan, math.nan, math.nan)

    @staticmethod
    def stack(frames: list[FrameErrors]) -> dict[str, np.ndarray]:
        """The frames as arrays (one entry per frame), for numpy and for an .npz file."""
        return {
            "sequence": np.array([f.sequence for f in frames], dtype=np.int64).reshape(-1, 2),
            "k": np.array([f.k for f in frames], dtype=np.int64),
            "contact": np.array([f.contact for f in frames], dtype=bool),
            "detected": np.array([f.detected for f in frames], dtype=bool),
            "near_corner": np.array([f.near_corner for f in frames], dtype=bool),
            "corner_m": np.array([f.corner_m for f in frames], dtype=float),
            "turn": np.array([f.turn for f in frames], dtype=float),
            "offset_px": np.array([f.offset_px for f in frames], dtype=float),
            "orientation_rad": np.array([f.orientation_rad for f in frames], dtype=float),
            "depth_m": np.array([f.depth_m for f in frames], dtype=float).reshape(-1, 2),
            "xi": np.array([f.xi for f in frames], dtype=float).reshape(-1, 4),
        }


def _line_angle(s1: np.ndarray, s2: np.ndarray) -> float:
    return math.atan2(s2[1] - s1[1], s2[0] - s1[0])


def _wrap_half_turn(angle: float) -> float:
    return (angle + math.pi / 2) % math.pi - math.pi / 2


def frame_errors(
    model: TactileModel,
    truth: TouchReading,
    found: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    corner: tuple[float, float] = (math.inf, 0.0),
    sequence: tuple[int, int] = (0, 0),
    k: int = 0,
) -> FrameErrors:
    """The errors of an extractor's (s1, s2, xi) (None: no line) against the touch world's truth;
    ``corner``: ``nearest_corner``'s answer for the truth's arc."""
    detected = found is not None
    near = abs(corner[0]) <= CORNER_RANGE_M
    if not (truth.contact and detected):
        return FrameErrors(sequence, k, truth.contact, detected, near, corner[0], corner[1])
    assert found is not None
    s1, s2, xi = (np.asarray(a, dtype=float) for a in found)
    t1, t2 = np.asarray(truth.s1, dtype=float), np.asarray(truth.s2, dtype=float)
    theta = _line_angle(t1, t2)
    v_mid = 0.5 * (s1[1] + s2[1]) - 0.5 * (t1[1] + t2[1])  # both pairs lie on the same columns
    xi_error = xi - np.asarray(truth.xi, dtype=float)
    xi_error[1] = _wrap_half_turn(float(xi_error[1]))
    return FrameErrors(
        sequence,
        k,
        True,
        True,
        near,
        corner[0],
        corner[1],
        offset_px=float(v_mid * math.cos(theta)),
        orientation_rad=_wrap_half_turn(_line_angle(s1, s2) - theta),
        depth_m=(float(s1[2] - t1[2]), float(s2[2] - t2[2])),
        xi=(float(xi_error[0]), float(xi_error[1]), float(xi_error[2]), float(xi_error[3])),
    )


# --- fitting the model, and the statistics it must reproduce ----------------------------------------

_PROFILE_STEP_M = 0.001  # the corner profile's bins
_TURN_CLASS_RAD = math.radians(5.0)  # corners are told apart by their angle to this
_PERCENTILES = (1, 5, 50, 95, 99)


def _mirror(turn: np.ndarray) -> np.ndarray:
    return np.where(turn < 0, -1.0, 1.0)


def _consecutive(a: dict[str, np.ndarray], mask: np.ndarray) -> np.ndarray:
    """Indices i such that frames i and i + 1 are consecutive captures of one run, both in mask."""
    seq, k = a["sequence"], a["k"]
    same = (seq[1:] == seq[:-1]).all(axis=1) & (k[1:] == k[:-1] + 1) & mask[1:] & mask[:-1]
    return np.flatnonzero(same)


def _lag1(x: np.ndarray, pairs: np.ndarray) -> float:
    """Lag-1 correlation of x over consecutive pairs (0 when undefined)."""
    if len(pairs) < 3:
        return 0.0
    a, b = x[pairs], x[pairs + 1]
    a, b = a - a.mean(), b - b.mean()
    denominator = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b / denominator) if denominator > 0.0 else 0.0


def _summary(x: np.ndarray, pairs: np.ndarray, log: bool = False) -> dict[str, float]:
    """Mean, std, percentiles and lag-1 correlation (``log``: of ln x, for a log-normal error whose
    linear correlation rests on a few frames of its tail)."""
    q = np.percentile(x, _PERCENTILES) if len(x) else np.full(len(_PERCENTILES), math.nan)
    out = {"mean": float(np.mean(x)) if len(x) else math.nan, "std": float(np.std(x)) if len(x) else math.nan}
    out.update({f"p{p}": float(v) for p, v in zip(_PERCENTILES, q, strict=True)})
    out["lag1"] = _lag1(np.log(np.maximum(x, _DEPTH_FLOOR_M)) if log else x, pairs)
    return out


def _is_outlier(offset_px: np.ndarray, orientation_rad: np.ndarray) -> np.ndarray:
    return (np.abs(offset_px) > JUMP_OFFSET_PX) | (np.abs(orientation_rad) > JUMP_ORIENTATION_RAD)


def statistics_of(a: dict[str, np.ndarray]) -> dict[str, Any]:
    """The summary the fitted model must reproduce, per situation (``clear``, ``corner``): frame
    counts, the miss rate, the outlier rate (an error beyond ``JUMP_OFFSET_PX`` or
    ``JUMP_ORIENTATION_RAD``), and per component the mean, std, percentiles and lag-1 correlation;
    offset and orientation mirrored for right turns; the depth errors of both points pooled."""
    out: dict[str, Any] = {}
    for name, near in (("clear", ~a["near_corner"]), ("corner", a["near_corner"])):
        contact = a["contact"] & near
        ok = contact & a["detected"]
        mirror = _mirror(a["turn"]) if name == "corner" else np.ones(len(ok))
        offset, orientation = a["offset_px"] * mirror, a["orientation_rad"] * mirror
        pairs = _consecutive(a, ok)
        depth = np.concatenate([a["depth_m"][ok, 0], a["depth_m"][ok, 1]])
        depth_pairs = np.concatenate([pairs, pairs + len(a["k"])])
        n_ok = int(ok.sum())
        out[name] = {
            "frames": int(contact.sum()),
            "miss_rate": float((contact & ~a["detected"]).sum() / max(int(contact.sum()), 1)),
            "false_detections": int((~a["contact"] & a["detected"] & near).sum()),
            "outlier_rate": float(_is_outlier(offset[ok], orientation[ok]).mean()) if n_ok else 0.0,
            "offset_px": _summary(offset[ok], _reindex(pairs, ok)),
            "orientation_rad": _summary(orientation[ok], _reindex(pairs, ok)),
            "depth_m": _summary(depth, _reindex(depth_pairs, np.concatenate([ok, ok])), log=True),
        }
        if name == "corner":
            # Where the corner frames lay (per corner angle and 1 mm of distance), for a sampler of
            # the model to visit the same situations as often.
            edges = np.arange(-CORNER_RANGE_M, CORNER_RANGE_M + 0.5 * _PROFILE_STEP_M, _PROFILE_STEP_M)
            angle = np.round(np.abs(a["turn"]) / _TURN_CLASS_RAD) * _TURN_CLASS_RAD
            turns = sorted({float(t) for t in angle[ok]})
            out[name]["turn_rad"] = turns
            out[name]["bin_edges_m"] = [float(e) for e in edges]
            out[name]["frames_per_bin"] = [
                [int(v) for v in np.histogram(a["corner_m"][ok & (angle == t)], edges)[0]] for t in turns
            ]
    return out


def _reindex(pairs: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Pairs of indices into the whole array as indices into its masked part."""
    position = np.cumsum(mask) - 1
    return position[pairs]


def error_statistics(frames: list[FrameErrors]) -> dict[str, Any]:
    """:func:`statistics_of` the frames' errors."""
    return statistics_of(FrameErrors.stack(frames))


def _component(x: np.ndarray, pairs: np.ndarray, robust: bool = False) -> Component:
    """Mean, std and lag-1 correlation; ``robust``: median and 1.4826 MAD (ln depth: its lower
    tail, an error of nanometres on the crest, is no Gaussian's and would inflate the std)."""
    if len(x) == 0:
        return Component(0.0, 0.0, 0.0)
    ar1 = min(max(_lag1(x, pairs), 0.0), 0.999)
    if robust:
        centre = float(np.median(x))
        return Component(centre, 1.4826 * float(np.median(np.abs(x - centre))), ar1)
    return Component(float(np.mean(x)), float(np.std(x)), ar1)


def fit_error_model(
    frames: list[FrameErrors] | dict[str, np.ndarray], range_m: float = CORNER_RANGE_M
) -> ErrorModel:
    """The :class:`ErrorModel` of measured frames (see ``benchmarks/perception_errors.py``).

    The corner profile is the median error per 1 mm of signed distance (empty bins interpolated);
    the jumps are the frames whose residual (about the clear bias or the corner profile) lies
    more than ``TAIL_SCALES`` robust standard deviations out; every component is fitted on the rest
    (``frames``: the frames, or ``FrameErrors.stack`` of them).
    """
    a = frames if isinstance(frames, dict) else FrameErrors.stack(frames)
    ok = a["contact"] & a["detected"]
    near = np.abs(a["corner_m"]) <= range_m
    mirror = _mirror(a["turn"])
    offset = np.where(near, a["offset_px"] * mirror, a["offset_px"])
    orientation = np.where(near, a["orientation_rad"] * mirror, a["orientation_rad"])
    log_depth = np.log(np.maximum(a["depth_m"], _DEPTH_FLOOR_M))

    # The corner profile: bin medians over the signed distance, per corner angle (to 5 degrees).
    edges = np.arange(-range_m, range_m + 0.5 * _PROFILE_STEP_M, _PROFILE_STEP_M)
    centres = 0.5 * (edges[:-1] + edges[1:])
    columns = [offset, orientation, log_depth[:, 0], log_depth[:, 1]]
    angle = np.round(np.abs(a["turn"]) / _TURN_CLASS_RAD) * _TURN_CLASS_RAD
    turns = sorted({float(t) for t in angle[ok & near]}) or [CORNER_TURN_RAD]
    tables: list[list[tuple[float, ...]]] = [[] for _ in columns]
    for turn in turns:
        for table, x in zip(tables, columns, strict=True):
            medians = []
            for lo, hi in itertools.pairwise(edges):
                m = (
                    ok
                    & near
                    & (angle == turn)
                    & (a["corner_m"] >= lo)
                    & (a["corner_m"] < hi)
                    & np.isfinite(x)
                )
                medians.append(float(np.median(x[m])) if m.any() else math.nan)
            v = np.array(medians)
            have = np.isfinite(v)
            if not have.any():  # no corner seen: the profile is the clear situation's mean
                v[:] = float(np.nanmean(x[ok & ~near])) if (ok & ~near).any() else 0.0
            else:
                v = np.interp(centres, centres[have], v[have])
            table.append(tuple(float(t) for t in v))
    profile = CornerProfile(
        range_m,
        tuple(turns),
        tuple(float(c) for c in centres),
        *(tuple(t) for t in tables),
    )

    # Residuals about each situation's mean.
    expected = np.zeros((len(ok), 4))
    clear = ok & ~near
    for i, x in enumerate(columns):
        expected[:, i] = float(np.mean(x[clear])) if clear.any() else 0.0
    for i in np.flatnonzero(near):
        expected[i] = profile.at(float(a["corner_m"][i]), float(a["turn"][i]))
    residual = np.column_stack(columns) - expected
    # The tails: frames far from their situation's core (robust centre and scale per situation).
    jump = np.zeros(len(ok), dtype=bool)
    for situation in (ok & ~near, ok & near):
        if situation.sum() < 10:
            continue
        far = np.zeros(len(ok), dtype=bool)
        for i in (0, 1, 2, 3):
            x = residual[situation, i]
            centre = float(np.median(x))
            scale = 1.4826 * float(np.median(np.abs(x - centre)))
            # The depth's tail is its upper one (a point read off the crest, far too deep).
            distance = np.abs(x - centre) if i < 2 else x - centre
            far[situation] |= distance > TAIL_SCALES * max(scale, 1e-12)
        jump |= far

    def jumps_of(situation: np.ndarray) -> Jumps:
        """The jumps of one situation: how often they start, how long, their size beyond its core."""
        chosen = jump & situation
        first = chosen.copy()
        first[1:] &= ~(chosen[:-1] & (a["k"][1:] == a["k"][:-1] + 1))
        n = int(first.sum())
        if n == 0:
            return Jumps(0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        core = situation & ~jump
        # ln depth: both points' residuals, pooled.
        r3 = np.column_stack([residual[:, :2], residual[:, 2:4].mean(axis=1)])
        centre = np.array([*residual[core, :2].mean(axis=0), np.median(residual[core, 2:4])])
        beyond = r3[chosen] - (centre if core.any() else 0.0)
        return Jumps(
            probability=float(n / max(int(situation.sum()), 1)),
            mean_length_frames=float(chosen.sum() / n),
            offset_mean_px=float(np.mean(beyond[:, 0])),
            offset_std_px=float(np.std(beyond[:, 0])),
            orientation_mean_rad=float(np.mean(beyond[:, 1])),
            orientation_std_rad=float(np.std(beyond[:, 1])),
            log_depth_mean=float(np.mean(beyond[:, 2])),
            log_depth_std=float(np.std(beyond[:, 2])),
        )

    def regime(mask: np.ndarray, contact: np.ndarray, is_corner: bool) -> Regime:
        good = mask & ~jump
        pairs = _reindex(_consecutive(a, good), good)
        source = residual if is_corner else np.column_stack(columns)
        depth = np.concatenate([source[good, 2], source[good, 3]])
        depth_pairs = np.concatenate([pairs, pairs + int(good.sum())])
        return Regime(
            _component(source[good, 0], pairs),
            _component(source[good, 1], pairs),
            _component(depth, depth_pairs, robust=True),
            float((contact & ~a["detected"]).sum() / max(int(contact.sum()), 1)),
            jumps_of(mask),
        )

    return ErrorModel(
        clear=regime(ok & ~near, a["contact"] & ~near, False),
        corner=regime(ok & near, a["contact"] & near, True),
        profile=profile,
    )


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value == math.inf else repr(round(value, 9)))
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise ValueError(f"cannot write {value!r} to TOML")


def _toml_tables(prefix: str, data: dict[str, Any], lines: list[str]) -> None:
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict)}
    if scalars:
        lines.append(f"\n[{prefix}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
    for k, v in data.items():
        if isinstance(v, dict):
            _toml_tables(f"{prefix}.{k}", v, lines)


def error_model_toml(model: ErrorModel, statistics: dict[str, Any], provenance: dict[str, Any]) -> str:
    """The TOML text of a fit: how it was measured, the parameters, the measured statistics."""
    lines = [
        "# NNaLF's errors on rendered frames along closed-loop trajectories, and the measurement model",
        "# fitted to them: the feature-level simulation's default (shared/sim/measurement_sim.py).",
        "# Written by benchmarks/perception_errors.py (see [provenance]); rerun it after retraining NNaLF.",
        "# [model]: the parameters (offset [px], orientation [rad], log_depth: ln of the depth error);",
        "# [measured]: the statistics the fitted model reproduces (tests/test_measurement_model.py).",
    ]
    _toml_tables("provenance", provenance, lines)
    _toml_tables("model", model.to_json(), lines)
    _toml_tables("measured", statistics, lines)
    return "\n".join(lines) + "\n"


def write_error_model(
    path: str | Path, model: ErrorModel, statistics: dict[str, Any], provenance: dict[str, Any]
) -> None:
    """Write a fit (:func:`error_model_toml`) to ``path``."""
    Path(path).write_text(error_model_toml(model, statistics, provenance))


def load_measured_statistics(path: str | Path | None = None) -> dict[str, Any]:
    """The ``[measured]`` statistics stored beside the fitted parameters."""
    p = Path(path) if path is not None else DEFAULT_ERROR_MODEL_PATH
    return tomllib.loads(p.read_text())["measured"]
