"""One run's recording decoded into the series the figures and the summary use.

What the metadata says of the run (``Settings``, read leniently: a recording of any version), and
from the raw channels alone:

- where the truth is: the referee's status (simulation) gives the true features, the gel's contact
  point and the progress; its report the trial's metrics. Without a referee (a real robot) the
  sensor's path comes from the joint states through the Gen3's kinematics;
- the contour, if the metadata's scenario has one; the pushes, from the scenario and the trial;
- the twist the bridge applied and the one the controller commanded;
- the safety states and their stops, and the capture-to-twist latency from the twists'
  measurement stamps.

Time is seconds from the start of the motion: the referee's zero where there is one, else the
bridge's first twist that is not ``not_started`` (the graph became ready), else the first stamp.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.safety_limits import BRIDGE_BOX
from services.tools.report_files import (
    RecordingFile,
    ReportError,
    expand_paths,
    group_runs,
    read_file,
)
from services.tools.report_sanity import Skipped, sane_messages
from shared.controllers.base import ControllerConfig
from shared.kinematics import Gen3Kinematics
from shared.messages import (
    AppliedTwist,
    ContourMeasurement,
    FeatureEstimate,
    JointState,
    Message,
    MessageError,
    RefereeStatus,
    SafetyStatus,
    TrialReport,
    TwistCommand,
    decode,
)
from shared.recording import RecordedMessage, RecordingError
from shared.safety import SafetyConfig, SafetyMode
from shared.sim.scenarios import Scenario
from shared.sim.trial import trial_pushes
from shared.tactile_model import XI, SensorIntrinsics

# Where a recording's metadata leaves them out: the shipped defaults, defined where they are used.
XI_DESIRED = ControllerConfig().xi_desired
CONTACT_BAND = SafetyConfig().contact_band
BAND_MARGIN = SafetyConfig().band_margin
Z_REST = SensorIntrinsics().z_rest  # the gel at rest: the contact point without an estimate


def _json(text: str) -> dict[str, Any] | None:
    try:
        value = json.loads(text) if text else None
    except json.JSONDecodeError:
        return None
    return value if isinstance(value, dict) else None


@dataclass
class Settings:
    """What the metadata says of the run, read leniently (a recording of any version)."""

    graph: dict[str, Any] | None
    scenario: dict[str, Any] | None
    version: str
    git_commit: str
    xi_desired: np.ndarray
    bounds: tuple[np.ndarray, np.ndarray]
    contact_band: tuple[float, float]
    band_margin: float
    vmax: float | None
    trial: int | None
    seed: int | None
    controller: str | None
    level: str | None
    measurement_stream: str

    @classmethod
    def from_metadata(cls, metadata: dict[str, str]) -> Settings:
        graph = _json(metadata.get("graph", ""))
        scenario = _json(metadata.get("scenario", ""))
        g = graph or {}
        controller = g.get("controller") or {}
        overrides = controller.get("overrides") or {}
        safety = controller.get("safety") or {}
        bridge = g.get("bridge") or {}
        simulation = g.get("simulation") or {}
        default = BRIDGE_BOX  # the bridge's box where the graph names none
        lower = _floats(bridge.get("twist_lower"), 6, default.lower)
        upper = _floats(bridge.get("twist_upper"), 6, default.upper)
        vmax = controller.get("vmax_mps") or (scenario or {}).get("vmax_mps")
        nodes = g.get("nodes") or []
        inputs = (g.get("estimator") or {}).get("inputs") or {}
        return cls(
            graph=graph,
            scenario=scenario,
            version=metadata.get("version", "unknown"),
            git_commit=metadata.get("git_commit", "unknown"),
            xi_desired=np.asarray(_floats(overrides.get("xi_desired"), 4, XI_DESIRED)),
            bounds=(np.asarray(lower), np.asarray(upper)),
            contact_band=_band(safety.get("contact_band_m")),
            band_margin=_floats([safety.get("band_margin_m")], 1, (BAND_MARGIN,))[0],
            vmax=float(vmax) if isinstance(vmax, int | float) else None,
            trial=_integer(simulation.get("trial")),
            seed=_integer(simulation.get("seed")),
            controller=controller.get("name"),
            level=None if not nodes else ("image" if "sensor" in nodes else "feature"),
            measurement_stream=str(inputs.get("measurement", "segmenter/measurement")),
        )


def _integer(value: Any) -> int | None:
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def _band(value: Any) -> tuple[float, float]:
    lo, hi = _floats(value, 2, CONTACT_BAND)
    return (lo, hi) if 0 < lo < hi else CONTACT_BAND


def _floats(value: Any, n: int, default: Sequence[float]) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        return tuple(default)
    return out if len(out) == n and all(math.isfinite(v) for v in out) else tuple(default)


@dataclass
class Stop:
    start_s: float
    end_s: float | None  # None: still stopped when the recording ends
    reason: str

    def to_json(self) -> dict[str, Any]:
        duration = None if self.end_s is None else round(self.end_s - self.start_s, 3)
        return {"t": round(self.start_s, 3), "reason": self.reason, "duration_s": duration}


@dataclass
class Push:
    start_s: float
    duration_s: float
    velocity_mps: tuple[float, ...]


@dataclass
class Run:
    """One run's recording, decoded into the series the figures and the summary use."""

    label: str
    files: list[RecordingFile]
    settings: Settings
    t0_ns: int
    t_end_s: float
    rejected: int = 0  # payloads that did not decode as their channel's model
    # Decoded messages left out as implausible (non-finite, absurd values or stamps), per stream.
    skipped: dict[str, Skipped] = field(default_factory=dict)
    truth: str = "none"  # "referee report", "referee status" or "none"
    report: TrialReport | None = None
    contour: np.ndarray | None = None  # (N, 3) in B
    contour_note: str = ""
    pushes: list[Push] = field(default_factory=list)
    stops: list[Stop] = field(default_factory=list)
    series: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    def has(self, name: str) -> bool:
        return name in self.series and len(self.series[name]["t"]) > 0


def _decoded(messages: Sequence[RecordedMessage], model: type[Message]) -> tuple[list[Any], int]:
    out, rejected = [], 0
    for m in messages:
        try:
            out.append(decode(model, m.data))
        except MessageError:
            rejected += 1
    out.sort(key=lambda x: (x.header.stamp_ns, x.header.seq))
    return out, rejected


def _stream_by_schema(streams: dict[str, list[RecordedMessage]], schema: str, prefer: str) -> str | None:
    if prefer in streams and streams[prefer] and streams[prefer][0].schema_name == schema:
        return prefer
    for name, messages in sorted(streams.items()):
        if messages and messages[0].schema_name == schema:
            return name
    return None


def build_run(label: str, files: list[RecordingFile]) -> Run:
    settings = Settings.from_metadata(files[0].metadata)
    streams: dict[str, list[RecordedMessage]] = {}
    for file in files:
        for name, messages in file.streams.items():
            streams.setdefault(name, []).extend(messages)
    rejected = 0
    skipped: dict[str, Skipped] = {}

    def take(schema: str, model: type[Message], prefer: str = "") -> list[Any]:
        nonlocal rejected
        name = _stream_by_schema(streams, schema, prefer)
        if name is None:
            return []
        decoded, bad = _decoded(streams[name], model)
        rejected += bad
        return sane_messages(decoded, skipped.setdefault(name, Skipped()))

    status: list[RefereeStatus] = take("RefereeStatus", RefereeStatus, "referee/status")
    reports: list[TrialReport] = take("TrialReport", TrialReport, "referee/report")
    estimates: list[FeatureEstimate] = take("FeatureEstimate", FeatureEstimate, "estimator/estimate")
    measurements: list[ContourMeasurement] = take(
        "ContourMeasurement", ContourMeasurement, settings.measurement_stream
    )
    twists: list[TwistCommand] = take("TwistCommand", TwistCommand, "controller/twist")
    applied: list[AppliedTwist] = take("AppliedTwist", AppliedTwist, "bridge/applied_twist")
    safety: list[SafetyStatus] = take("SafetyStatus", SafetyStatus, "controller/safety")
    joints: list[JointState] = [] if status else take("JointState", JointState, "bridge/joint_state")

    t0 = _time_zero(status, applied, streams)
    stamps = [m.publish_time for ms in streams.values() for m in ms[-1:]]
    run = Run(label, files, settings, t0, (max(stamps) - t0) / 1e9 if stamps else 0.0, rejected)
    run.skipped = {n: k for n, k in skipped.items() if k.count}

    def t(stamp_ns: int | float) -> float:
        return (stamp_ns - t0) / 1e9

    if status:
        run.truth = "referee status"
        run.series["status"] = {
            "t": np.array([t(s.header.stamp_ns) for s in status]),
            "contact": np.array([s.contact for s in status]),
            "xi_true": np.array([s.xi_true for s in status], dtype=float).reshape(-1, 4),
            "contact_point": np.array([s.contact_point for s in status], dtype=float).reshape(-1, 3),
            "path_error": np.array([s.path_error_m for s in status]),
            "progress": np.array([s.progress_m for s in status]),
            "length": np.array([s.length_m for s in status]),
        }
    if reports:
        run.report = reports[-1]
        run.truth = "referee report"
    if estimates:
        x = np.array([e.x for e in estimates], dtype=float).reshape(-1, 10)
        initialized = np.array([e.initialized for e in estimates])
        x[~initialized] = np.nan
        variances = np.array([np.diag(e.P)[XI] for e in estimates], dtype=float).reshape(-1, 4)
        run.series["estimate"] = {
            "t": np.array([t(e.header.stamp_ns) for e in estimates]),
            "xi": x[:, XI],
            "std": np.sqrt(np.clip(variances, 0.0, None)),
        }
    if measurements:
        xi = np.array([m.xi for m in measurements], dtype=float).reshape(-1, 4)
        contact = np.array([m.contact for m in measurements])
        xi[~contact] = np.nan
        run.series["measurement"] = {"t": np.array([t(m.header.stamp_ns) for m in measurements]), "xi": xi}
    if twists:
        run.series["twist"] = {
            "t": np.array([t(c.header.stamp_ns) for c in twists]),
            "twist": np.array([c.twist for c in twists], dtype=float).reshape(-1, 6),
            "solve_ms": np.array([c.solve_time_s * 1e3 for c in twists]),
            "v_xd": np.array([c.forward_speed_desired for c in twists]),
            "latency_ms": _latencies(twists),
        }
    if applied:
        run.series["applied"] = {
            "t": np.array([t(a.header.stamp_ns) for a in applied]),
            "twist": np.array([a.twist for a in applied], dtype=float).reshape(-1, 6),
        }
    if safety:
        run.series["safety"] = {
            "t": np.array([t(s.header.stamp_ns) for s in safety]),
            "mode": np.array([s.mode.value for s in safety]),
        }
        run.stops = _stops(safety, t)
    if joints:
        run.series["sensor_path"] = _sensor_path(joints, estimates, t)
    _scenario_parts(run)
    return run


def _time_zero(
    status: Sequence[RefereeStatus],
    applied: Sequence[AppliedTwist],
    streams: dict[str, list[RecordedMessage]],
) -> int:
    if status:
        return status[0].header.stamp_ns - round(status[0].t_s * 1e9)
    moving = [a.header.stamp_ns for a in applied if a.reason.value != "not_started"]
    if moving:
        return min(moving)
    stamps = [m.publish_time for ms in streams.values() for m in ms[:1]]
    return min(stamps) if stamps else 0


def _latencies(twists: Sequence[TwistCommand]) -> np.ndarray:
    """Capture to twist [ms]: for each new measurement, the first twist built on it."""
    newest: int | None = None
    out = []
    for c in twists:
        stamp = c.measurement_stamp_ns
        if stamp is not None and (newest is None or stamp > newest):
            newest = stamp
            out.append((c.header.stamp_ns - stamp) / 1e6)
    return np.asarray(out, dtype=float)


def _stops(safety: Sequence[SafetyStatus], t: Any) -> list[Stop]:
    stops: list[Stop] = []
    previous: SafetyStatus | None = None
    for s in safety:
        stopped = s.mode is SafetyMode.STOPPED
        was = previous is not None and previous.mode is SafetyMode.STOPPED
        if stopped and not was:
            stops.append(Stop(t(s.since_ns), None, s.reason.value if s.reason else "unknown"))
        elif was and not stopped and stops:
            stops[-1].end_s = t(s.since_ns)
        previous = s
    return stops


def _sensor_path(joints: Sequence[JointState], estimates: Sequence[FeatureEstimate], t: Any) -> dict:
    """The gel's contact point in B from the joint states: the camera origin plus the estimated
    delta along its axis (the gel at rest before there is an estimate), as the touch world has it."""
    kinematics = Gen3Kinematics()
    # 50 Hz is plenty for a top view; the bridge's 125 Hz would only cost time.
    times = np.array([t(j.header.stamp_ns) for j in joints])
    keep = np.concatenate([[True], np.diff(np.floor(times / 0.02)) > 0]) if len(times) else np.array([], bool)
    est_t = np.array([t(e.header.stamp_ns) for e in estimates])
    est_delta = np.array([e.x[9] if e.initialized else np.nan for e in estimates], dtype=float)
    points = []
    for joint, kept, time_s in zip(joints, keep, times, strict=True):
        if not kept:
            continue
        try:
            T = kinematics.sensor_pose(joint.q)
        except ValueError:  # not a Gen3's seven joints: no path from this arm
            return {"t": np.zeros(0), "point": np.zeros((0, 3))}
        delta = Z_REST
        if len(est_t):
            i = int(np.searchsorted(est_t, time_s, side="right")) - 1
            if i >= 0 and math.isfinite(est_delta[i]):
                delta = float(est_delta[i])
        points.append(T[:3, 3] + T[:3, 2] * delta)
    return {"t": times[keep], "point": np.asarray(points, dtype=float).reshape(-1, 3)}


def _scenario_parts(run: Run) -> None:
    """The contour and the pushes, from the scenario in the metadata (simulation, or a real run
    given a scenario)."""
    if run.settings.scenario is None:
        run.contour_note = "no scenario in the recording's metadata"
        return
    try:
        scenario = Scenario.model_validate(run.settings.scenario)
    except ValueError as error:
        run.contour_note = f"the metadata's scenario does not read: {str(error).splitlines()[0]}"
        return
    try:
        run.contour = scenario.build_object().contour.points.copy()
    except (ValueError, OSError) as error:  # a contour CSV that is not on this machine
        run.contour_note = f"the scenario's contour cannot be built here: {error}"
    if run.settings.trial is not None:
        run.pushes = [
            Push(p.start_s, p.duration_s, tuple(p.velocity))
            for p in trial_pushes(scenario, run.settings.trial)
        ]


def load_runs(paths: Sequence[str | Path]) -> list[Run]:
    """Every run in the files (ReportError for bad input)."""
    if not paths:
        raise ReportError("give at least one recording (FILE.mcap, or a folder of them)")
    files: list[RecordingFile] = []
    for path in expand_paths(paths):
        try:
            files.append(read_file(path))
        except RecordingError as error:
            raise ReportError(str(error)) from None
    if not any(f.streams for f in files):
        raise ReportError(f"{', '.join(str(f.path) for f in files)}: no messages to report on")
    groups = [g for g in group_runs(files) if any(f.streams for f in g)]
    runs = []
    labels: dict[str, int] = {}
    for group in groups:
        settings = Settings.from_metadata(group[0].metadata)
        base = f"trial {settings.trial}" if settings.trial is not None else group[0].path.stem
        labels[base] = labels.get(base, 0) + 1
        label = base if labels[base] == 1 else f"{base} ({labels[base]})"
        runs.append(build_run(label, group))
    # Trials in their order, then the rest as their files came.
    runs.sort(key=lambda r: (r.settings.trial is None, r.settings.trial or 0))
    return runs
