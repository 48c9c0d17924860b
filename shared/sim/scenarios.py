"""Scenarios: which object to follow, how fast, from where, with which disturbances.

A scenario is a TOML file in ``config/scenarios/`` (see the README there), validated by the
pydantic models below. ``load_scenario`` also accepts a path to a TOML file or to a contour CSV
(``x,y[,z]`` rows in metres).

Objects are built in their own frame (the contour starts at the origin heading +x, see
``shared.sim.touch_world``) and placed in the base frame B by ``origin_m`` and ``yaw_rad``.
"""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from shared.sim import touch_world as tw
from shared.tomlconfig import describe_errors, find_line
from vbt_config import CONFIG_DIR

SCENARIO_DIR = CONFIG_DIR / "scenarios"
DEFAULT_ORIGIN_M = (0.40, 0.0, 0.05)  # where contours start in B: in front of the Gen3, on a table
CSV_DEFAULT_SPEED_MPS = 0.005

Range = tuple[float, float]


def _check_range(name: str, value: Range) -> Range:
    lo, hi = value
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{name} bounds must be finite, got {value}")
    if lo > hi:
        raise ValueError(f"{name} must be (lo, hi) with lo <= hi, got {value}")
    return value


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# --- measurements and disturbances ------------------------------------------------------------------


class MeasurementConfig(_Strict):
    """Simulated feature measurements, as the segmenter delivers them.

    ``model``: "measured" (default), NNaLF's errors measured on rendered frames (biased,
    correlated frame to frame, worse near corners, with misses and jumps: the fit in
    ``error_model``, None for the shipped ``shared/sim/nnalf_errors.toml``); "white", the paper's
    Table I figures as white noise (the three ``*_noise_*`` below, used by "white" only).
    """

    rate_hz: float = Field(15.0, gt=0.0)  # the GelSight Mini's frame rate
    model: Literal["measured", "white"] = "measured"
    error_model: str | None = None  # a fitted model's TOML file (benchmarks/perception_errors.py)
    position_noise_px: float = Field(10.4, ge=0.0)  # std of the line's perpendicular offset [px]
    orientation_noise_rad: float = Field(0.034, ge=0.0)  # std of the line's orientation error [rad]
    depth_noise_m: float = Field(5e-5, ge=0.0)  # std of each point's depth Z [m]
    latency_s: Range = (0.040, 0.070)  # capture to availability, uniform in [min, max] [s]
    drop_probability: float = Field(0.05, ge=0.0, lt=1.0)

    @field_validator("latency_s")
    @classmethod
    def _latency(cls, value: Range) -> Range:
        _check_range("latency_s", value)
        if value[0] < 0.0:
            raise ValueError(f"latency_s must be >= 0, got {value}")
        return value


class StartPerturbation(_Strict):
    """Ranges (lo, hi) of the initial offsets from the desired features, and of the start arc.

    Each trial draws uniformly in these ranges: the sensor starts at
    ``sensor_pose_for_features(arc, xi_d + offset)``.
    """

    r_m: Range = (0.0, 0.0)
    beta_rad: Range = (0.0, 0.0)
    alpha_rad: Range = (0.0, 0.0)
    delta_m: Range = (0.0, 0.0)
    # 1 cm in: on an open contour the column behind the centre (about 5 mm back) must reach it.
    arc_m: Range = (0.01, 0.01)

    @field_validator("r_m", "beta_rad", "alpha_rad", "delta_m", "arc_m")
    @classmethod
    def _ranges(cls, value: Range, info: ValidationInfo) -> Range:
        return _check_range(info.field_name, value)

    @field_validator("beta_rad", "alpha_rad")
    @classmethod
    def _angles(cls, value: Range, info: ValidationInfo) -> Range:
        if max(abs(value[0]), abs(value[1])) >= math.pi / 2:
            raise ValueError(f"{info.field_name} offsets must stay within (-pi/2, pi/2), got {value}")
        return value

    def sample(self, rng: np.random.Generator) -> tuple[float, np.ndarray]:
        """(start arc [m], feature offset (4,)) for one trial; always draws 5 numbers."""
        u = rng.random(5)
        lo = np.array([self.arc_m[0], self.r_m[0], self.beta_rad[0], self.alpha_rad[0], self.delta_m[0]])
        hi = np.array([self.arc_m[1], self.r_m[1], self.beta_rad[1], self.alpha_rad[1], self.delta_m[1]])
        x = lo + u * (hi - lo)
        return float(x[0]), x[1:]


class PushConfig(_Strict):
    """An external push on the arm: a velocity added to the sensor's motion, in B."""

    trial: int | None = Field(None, ge=1)  # 1-based trial it happens in; None: every trial
    time_s: float = Field(ge=0.0)  # start, from the trial's start [s]
    duration_s: float = Field(gt=0.0)
    velocity_mps: tuple[float, float, float]

    @field_validator("velocity_mps")
    @classmethod
    def _finite(cls, value: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(v) for v in value):
            raise ValueError(f"velocity_mps must be finite, got {value}")
        return value

    def applies_to(self, trial: int) -> bool:
        return self.trial is None or self.trial == trial

    def velocity_at(self, trial: int, t: float) -> np.ndarray:
        """The push's velocity (3,) in B at time t [s] of a trial (zero outside the push)."""
        if self.applies_to(trial) and self.time_s <= t < self.time_s + self.duration_s:
            return np.array(self.velocity_mps, dtype=float)
        return np.zeros(3)


# --- objects ---------------------------------------------------------------------------------------


class _ObjectSpec(_Strict):
    """Common to every object: contact properties and the placement in B."""

    ridge_height_m: float = Field(0.003, gt=0.0)
    ridge_width_m: float = Field(0.002, gt=0.0)
    compliance: float = Field(0.0, ge=0.0, lt=1.0)
    texture_amplitude_m: float = Field(0.0, ge=0.0)
    texture_period_m: float = Field(0.003, gt=0.0)
    origin_m: tuple[float, float, float] = DEFAULT_ORIGIN_M
    yaw_rad: float = 0.0
    spacing_m: float = Field(tw.DEFAULT_SPACING, gt=0.0, le=0.002)

    def shape(self) -> tw.Contour:
        """The contour in the object's own frame."""
        raise NotImplementedError

    def contour(self) -> tw.Contour:
        """The contour placed in the base frame B."""
        return self.shape().placed(self.origin_m, self.yaw_rad)


class StraightSpec(_ObjectSpec):
    kind: Literal["straight"]
    length_m: float = Field(0.15, gt=0.0)

    def shape(self) -> tw.Contour:
        return tw.straight_edge(self.length_m, self.spacing_m)


class SShapeSpec(_ObjectSpec):
    kind: Literal["s-shape"]
    lead_m: float = Field(0.03, ge=0.0)
    radius_m: float = Field(0.03, gt=0.0)
    sweep_deg: float = Field(135.0, gt=0.0, le=180.0)
    tail_m: float = Field(0.02, ge=0.0)

    def shape(self) -> tw.Contour:
        return tw.s_shape(
            self.lead_m, self.radius_m, math.radians(self.sweep_deg), self.tail_m, self.spacing_m
        )


class HexagonSpec(_ObjectSpec):
    kind: Literal["hexagon"]
    side_m: float = Field(0.03, gt=0.0)

    def shape(self) -> tw.Contour:
        return tw.hexagon(self.side_m, self.spacing_m)


class CircleSpec(_ObjectSpec):
    kind: Literal["circle"]
    radius_m: float = Field(0.03, gt=0.0)

    def shape(self) -> tw.Contour:
        return tw.circle(self.radius_m, self.spacing_m)


class PolylineSpec(_ObjectSpec):
    """Inline points [[x, y], ...] or [[x, y, z], ...] in metres, in the object's frame, flat surface."""

    kind: Literal["polyline"]
    points_m: list[tuple[float, float] | tuple[float, float, float]]
    closed: bool = False

    def shape(self) -> tw.Contour:
        pts = [(*p, 0.0) if len(p) == 2 else p for p in self.points_m]
        return tw.polyline(np.array(pts, dtype=float), self.closed, spacing=self.spacing_m)


class CsvSpec(_ObjectSpec):
    """A contour CSV (``x,y[,z]`` rows in metres); a relative path is taken from the scenario file."""

    kind: Literal["csv"]
    path: str
    closed: bool | None = None  # None: closed when the last point equals the first

    def shape(self) -> tw.Contour:
        points, closed = read_contour_csv(self.path)
        return tw.polyline(points, closed if self.closed is None else self.closed, spacing=self.spacing_m)


class ShoeLastSpec(_ObjectSpec):
    kind: Literal["shoe-last"]
    length_m: float = Field(0.14, gt=0.0)
    width_m: float = Field(0.015, gt=0.0)
    toe_spring_m: float = Field(0.015, gt=0.0)
    tilt_start_deg: float = Field(20.0, ge=0.0, lt=80.0)
    tilt_end_deg: float = Field(45.0, ge=0.0, lt=80.0)

    def shape(self) -> tw.Contour:
        return tw.shoe_last(
            self.length_m,
            self.width_m,
            self.toe_spring_m,
            math.radians(self.tilt_start_deg),
            math.radians(self.tilt_end_deg),
            self.spacing_m,
        )


class BananaSpec(_ObjectSpec):
    kind: Literal["banana"]
    length_m: float = Field(0.18, gt=0.0)
    curvature_start_per_m: float = 4.0
    curvature_end_per_m: float = 10.0
    height_m: float = Field(0.02, gt=0.0)
    roll_deg: float = Field(17.0, ge=-60.0, le=60.0)

    def shape(self) -> tw.Contour:
        return tw.banana(
            self.length_m,
            self.curvature_start_per_m,
            self.curvature_end_per_m,
            self.height_m,
            math.radians(self.roll_deg),
            self.spacing_m,
        )


class PlateSpec(_ObjectSpec):
    kind: Literal["plate"]
    radius_m: float = Field(0.10, gt=0.0)
    sweep_deg: float = Field(120.0, gt=0.0, le=360.0)
    rim_tilt_deg: float = Field(10.0, ge=0.0, lt=80.0)

    def shape(self) -> tw.Contour:
        return tw.plate(
            self.radius_m, math.radians(self.sweep_deg), math.radians(self.rim_tilt_deg), self.spacing_m
        )


class ZipperSpec(_ObjectSpec):
    kind: Literal["zipper"]
    length_m: float = Field(0.08, gt=0.0)
    bow_m: float = 0.002
    rise_m: float = 0.004
    ridge_height_m: float = Field(0.002, gt=0.0)
    ridge_width_m: float = Field(0.006, gt=0.0)
    compliance: float = Field(0.4, ge=0.0, lt=1.0)
    texture_amplitude_m: float = Field(0.0002, ge=0.0)
    texture_period_m: float = Field(0.003, gt=0.0)

    def shape(self) -> tw.Contour:
        return tw.zipper(self.length_m, self.bow_m, self.rise_m, self.spacing_m)


class SeamSpec(_ObjectSpec):
    kind: Literal["seam"]
    length_m: float = Field(0.10, gt=0.0)
    radius_m: float = Field(0.20, gt=0.0)
    height_m: float = 0.008
    tilt_deg: float = Field(11.5, ge=-60.0, le=60.0)
    ridge_height_m: float = Field(0.001, gt=0.0)
    ridge_width_m: float = Field(0.0015, gt=0.0)
    compliance: float = Field(0.3, ge=0.0, lt=1.0)
    texture_amplitude_m: float = Field(0.0001, ge=0.0)
    texture_period_m: float = Field(0.004, gt=0.0)

    def shape(self) -> tw.Contour:
        return tw.seam(
            self.length_m, self.radius_m, self.height_m, math.radians(self.tilt_deg), self.spacing_m
        )


ObjectSpec = Annotated[
    StraightSpec
    | SShapeSpec
    | HexagonSpec
    | CircleSpec
    | PolylineSpec
    | CsvSpec
    | ShoeLastSpec
    | BananaSpec
    | PlateSpec
    | ZipperSpec
    | SeamSpec,
    Field(discriminator="kind"),
]
OBJECT_KINDS = (
    "straight",
    "s-shape",
    "hexagon",
    "circle",
    "polyline",
    "csv",
    "shoe-last",
    "banana",
    "plate",
    "zipper",
    "seam",
)


class Scenario(_Strict):
    """One experiment: an object, the speed v_max, the trials and the disturbances."""

    name: str = Field(min_length=1)
    description: str = ""
    object: ObjectSpec
    vmax_mps: float = Field(gt=0.0, le=0.05)  # the paper's desired forward speed
    max_duration_s: float = Field(gt=0.0)  # a trial stops after this long
    trials: int = Field(1, ge=1)
    start: StartPerturbation = StartPerturbation()
    push: PushConfig | None = None
    measurement: MeasurementConfig = MeasurementConfig()

    @model_validator(mode="after")
    def _push_trial(self) -> Scenario:
        if self.push is not None and self.push.trial is not None and self.push.trial > self.trials:
            raise ValueError(f"push.trial {self.push.trial} is beyond trials = {self.trials}")
        return self

    def build_object(self) -> tw.TouchObject:
        """The object, placed in B."""
        o = self.object
        return tw.TouchObject(
            name=self.name,
            contour=o.contour(),
            ridge_height=o.ridge_height_m,
            ridge_width=o.ridge_width_m,
            compliance=o.compliance,
            texture_amplitude=o.texture_amplitude_m,
            texture_period=o.texture_period_m,
        )


# --- loaders ---------------------------------------------------------------------------------------


def list_scenarios() -> list[str]:
    """Names of the shipped scenarios (``config/scenarios/*.toml``)."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A scenario by name (``config/scenarios/NAME.toml``), from a .toml file, or from a contour CSV."""
    text = str(name_or_path)
    path = Path(text).expanduser()
    if path.suffix.lower() == ".csv":
        return _scenario_from_csv(path)
    if path.suffix.lower() == ".toml" or path.is_file():
        if not path.is_file():
            raise ValueError(f"{path}: no such scenario file")
        return _scenario_from_toml(path)
    candidate = SCENARIO_DIR / f"{text}.toml"
    if re.fullmatch(r"[A-Za-z0-9_.-]+", text) and candidate.is_file():
        return _scenario_from_toml(candidate)
    raise ValueError(f"unknown scenario {text!r}: known ones are {', '.join(list_scenarios())}")


def _scenario_from_toml(path: Path) -> Scenario:
    path = path.resolve()
    try:
        raw_text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read: {e}") from e
    try:
        data = tomllib.loads(raw_text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: invalid TOML: {e}") from e
    data.setdefault("name", path.stem)
    obj = data.get("object")
    if isinstance(obj, dict) and obj.get("kind") == "csv" and isinstance(obj.get("path"), str):
        csv_path = Path(obj["path"]).expanduser()
        if not csv_path.is_absolute():
            csv_path = path.parent / csv_path
        obj["path"] = str(csv_path.resolve())
    try:
        scenario = Scenario.model_validate(data)
    except ValidationError as e:
        raise ValueError(describe_errors(path, raw_text, e, "scenario", OBJECT_KINDS)) from None
    try:
        obj = scenario.build_object()
    except ValueError as e:
        raise ValueError(f"{path}: the object cannot be built: {e}") from None
    lo, hi = scenario.start.arc_m
    if not obj.contour.closed and (lo < 0.0 or hi > obj.contour.length):
        line = find_line(raw_text, ("start", "arc_m"), OBJECT_KINDS)
        raise ValueError(
            f"{path}, line {line or '?'}: start.arc_m {scenario.start.arc_m} is outside the open "
            f"contour's [0, {obj.contour.length:.4f}] m"
        )
    return scenario


def read_contour_csv(path: str | Path) -> tuple[np.ndarray, bool]:
    """Points (N, 3) [m] of a contour CSV and whether it is closed (last point equals the first).

    Rows are ``x,y`` (z = 0) or ``x,y,z`` in metres; blank lines and ``#`` comments are skipped;
    the first non-blank line may be a header. Errors name the file and the line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read the contour CSV: {e}") from e
    rows: list[list[float]] = []
    n_columns: int | None = None
    first_content = True
    for number, line in enumerate(text.splitlines(), start=1):
        content = line.split("#", 1)[0].strip()
        if not content:
            continue
        fields = [f.strip() for f in content.split(",")]
        try:
            values = [float(f) for f in fields]
        except ValueError:
            if first_content and not any(_is_number(f) for f in fields):
                first_content = False  # a header line
                continue
            raise ValueError(f"{path}, line {number}: not a number in {content!r}") from None
        first_content = False
        if len(values) not in (2, 3):
            raise ValueError(f"{path}, line {number}: expected 2 or 3 columns (x,y[,z]), got {len(values)}")
        if n_columns is None:
            n_columns = len(values)
        elif len(values) != n_columns:
            raise ValueError(
                f"{path}, line {number}: expected {n_columns} columns like the first row, got {len(values)}"
            )
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"{path}, line {number}: coordinates must be finite, got {content!r}")
        rows.append(values if len(values) == 3 else [*values, 0.0])
    if len(rows) < 2:
        raise ValueError(f"{path}: a contour needs at least 2 points, found {len(rows)}")
    points = np.array(rows)
    extent = float(np.max(np.ptp(points, axis=0)))
    if extent > 2.0:
        raise ValueError(f"{path}: the contour spans {extent:.1f} m; coordinates must be in metres (not mm)")
    if extent < 1e-6:
        raise ValueError(f"{path}: all points coincide; a contour needs at least 2 distinct points")
    closed = len(points) > 3 and bool(np.linalg.norm(points[-1] - points[0]) <= 1e-9)
    if closed:
        points = points[:-1]
    return points, closed


def _is_number(field: str) -> bool:
    try:
        float(field)
    except ValueError:
        return False
    return True


def _scenario_from_csv(path: Path) -> Scenario:
    path = path.resolve()
    if not path.is_file():
        raise ValueError(f"{path}: no such contour CSV")
    points, closed = read_contour_csv(path)
    try:
        contour = tw.polyline(points, closed)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    vmax = CSV_DEFAULT_SPEED_MPS
    start_arc = 0.0 if contour.closed else min(0.01, 0.5 * contour.length)
    return Scenario(
        name=path.stem,
        description=f"Contour from {path.name}, placed on a flat surface, followed at 0.5 cm/s.",
        object=CsvSpec(kind="csv", path=str(path)),
        vmax_mps=vmax,
        max_duration_s=float(math.ceil(1.5 * contour.length / vmax + 10.0)),
        start=StartPerturbation(arc_m=(start_arc, start_arc)),
    )
