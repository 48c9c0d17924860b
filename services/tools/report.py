"""`vbt report`: the paper's figures, a summary and one self-contained page, from any recording.

A report reads the logger's MCAP files (one file, the files of one run after rotation, or several
trials' files) and groups them into runs: files with the same graph in their metadata whose log
times and sequence numbers carry on from one another are one run (a rotation, a logger restart);
a file whose clock went back (a new simulated trial) or whose every stream numbered from scratch
(a new pipeline) starts another. What it draws, per run, from the raw channels alone:

- where the truth is: the referee's status (simulation) gives the true features, the gel's contact
  point and the progress; its report the trial's metrics. Without a referee (a real robot) the
  sensor's path comes from the joint states through the Gen3's kinematics, and the errors are
  the estimate's (and the measurements') against the desired features: no truth, said so;
- the contour, if the metadata's scenario has one; the pushes, from the scenario and the trial;
- the twist the bridge applied and the one the controller commanded, with the bounds;
- the safety states (stops and their reasons), the capture-to-twist latency from the twists'
  measurement stamps, each stream's rate, message counts and sequence gaps
  (``shared.recording_info``).

Time is seconds from the start of the motion: the referee's zero where there is one, else the
bridge's first twist that is not ``not_started`` (the graph became ready), else the first stamp.

Writes ``DIR/summary.json`` (the fields of `vbt run`'s summary.json, plus what a recording tells),
the figures ``DIR/*.png`` and ``DIR/index.html`` (figures embedded, no external reference).
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import math
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from services.tools.report_marks import break_at_gaps, gaps, stop_labels
from services.tools.report_sanity import Skipped, sane_messages, warning_lines
from shared.frame_codec import FRAME_ENCODING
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
from shared.recording import RecordedMessage, RecordingError, RecordingReader
from shared.recording_info import RecordingInfo, info
from shared.safety import SafetyMode
from shared.tactile_model import FEATURE_NAMES, XI

FIGURES = ("path", "features", "twist", "rmse", "safety", "timing")
FIGURE_CAPTIONS = {
    "path": "Top view (base frame) of the sensor's path over the contour",
    "features": "Each feature (left) and its error (right); the contact band on delta",
    "twist": "The twist applied by the bridge and commanded by the controller, with its bounds",
    "rmse": "RMSE of each feature",
    "safety": "The controller's safety states, its stops and the pushes",
    "timing": "Capture-to-twist latency and the controller's solve time",
}
FEATURE_UNITS = (("r", "mm", 1e3), ("beta", "rad", 1.0), ("alpha", "rad", 1.0), ("delta", "mm", 1e3))
TWIST_UNITS = (
    ("v_x", "cm/s", 1e2),
    ("v_y", "cm/s", 1e2),
    ("v_z", "cm/s", 1e2),
    ("w_x", "rad/s", 1.0),
    ("w_y", "rad/s", 1.0),
    ("w_z", "rad/s", 1.0),
)
XI_DESIRED = (0.0, 0.0, 0.0, 0.020)
CONTACT_BAND = (0.0182, 0.022)
BAND_MARGIN = 0.5e-3
Z_REST = 0.022  # the gel at rest: the contact point without an estimate (as the touch world does)
MESSAGE_ENCODING = "msgpack"  # the raw channels' (services/logger.py)
FRAME_SCHEMA = "TactileFrame"  # large and of no use to the figures: counted, not kept
DPI = 110
STOP_COLOUR, PUSH_COLOUR = "tab:red", "tab:orange"


class ReportError(ValueError):
    """Input a report cannot be made from (the reason in the text)."""


# --- reading ---------------------------------------------------------------------------------------


@dataclass
class RecordingFile:
    path: Path
    info: RecordingInfo
    metadata: dict[str, str]  # name -> value
    streams: dict[str, list[RecordedMessage]]  # "service/stream" -> messages, frames without data

    @property
    def key(self) -> str:
        return self.metadata.get("graph", "")

    def first_seq(self) -> dict[str, int]:
        return {s: m[0].sequence for s, m in self.streams.items() if m}

    def last_seq(self) -> dict[str, int]:
        return {s: m[-1].sequence for s, m in self.streams.items() if m}


def _is_raw(topic: str, encoding: str) -> bool:
    """A channel as the pipeline sent it: ``vbt/<robot>/<service>/<stream>``, msgpack."""
    return (
        encoding in (MESSAGE_ENCODING, FRAME_ENCODING) and topic.startswith("vbt/") and topic.count("/") == 3
    )


def _stream_of(topic: str) -> str:
    """``vbt/<robot>/<service>/<stream>`` -> ``service/stream`` (another topic stays whole)."""
    parts = topic.split("/")
    return "/".join(parts[2:]) if len(parts) >= 4 and parts[0] == "vbt" else topic


def read_file(path: Path) -> RecordingFile:
    """One recording (complete or cut short); RecordingError for a missing file or not MCAP."""
    summary = info(path)
    reader = RecordingReader(path)
    streams: dict[str, list[RecordedMessage]] = {}
    for message in reader.messages(unpack_frames=False):  # frames are counted, not looked at
        # The pipeline's own channels only: views beside them (Foxglove's JSON) are derived data.
        if not _is_raw(message.topic, reader.channels[message.channel_id].message_encoding):
            continue
        if message.schema_name == FRAME_SCHEMA:
            message = replace(message, data=b"")
        streams.setdefault(_stream_of(message.topic), []).append(message)
    metadata = {name: values.get("value", "") for name, values in summary.metadata.items()}
    return RecordingFile(Path(path), summary, metadata, streams)


def _continues(previous: RecordingFile, file: RecordingFile) -> bool:
    """Whether ``file`` carries on ``previous``'s run (rotation or a logger restart)."""
    if file.key != previous.key:
        return False
    start, end = file.info.start_ns, previous.info.end_ns
    if start is not None and end is not None and start < end - 1_000_000_000:
        return False  # the clock went back: another (simulated) run
    before, after = previous.last_seq(), file.first_seq()
    common = set(before) & set(after)
    # Every stream numbered from scratch: every publisher started again, a new pipeline.
    return not common or any(after[s] > before[s] for s in common)


def group_runs(files: Sequence[RecordingFile]) -> list[list[RecordingFile]]:
    """Files in runs (see the module docstring), each run's files in log-time order."""
    ordered = sorted(files, key=lambda f: (f.key, f.info.start_ns if f.info.start_ns is not None else 0))
    runs: list[list[RecordingFile]] = []
    for file in ordered:
        for run in runs:
            if _continues(run[-1], file):
                run.append(file)
                break
        else:
            runs.append([file])
    return runs


# --- one run's series ------------------------------------------------------------------------------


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
        from shared.controllers.base import TwistBounds

        graph = _json(metadata.get("graph", ""))
        scenario = _json(metadata.get("scenario", ""))
        g = graph or {}
        controller = g.get("controller") or {}
        overrides = controller.get("overrides") or {}
        safety = controller.get("safety") or {}
        bridge = g.get("bridge") or {}
        simulation = g.get("simulation") or {}
        default = TwistBounds()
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
    from shared.kinematics import Gen3Kinematics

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
    from shared.sim.scenarios import Scenario
    from shared.sim.trial import trial_pushes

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
    for path in _expand(paths):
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


def _expand(paths: Sequence[str | Path]) -> list[Path]:
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise ReportError(f"{p}: a folder with no .mcap file")
            out.extend(found)
        else:
            out.append(p)
    seen: set[Path] = set()
    unique = []
    for p in out:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique


# --- the summary -----------------------------------------------------------------------------------


def _feature_errors(run: Run) -> tuple[np.ndarray, np.ndarray, str]:
    """(times, errors xi_d - xi (N, 4), what they are): the truth's where there is one."""
    xi_d = run.settings.xi_desired
    if run.has("status"):
        s = run.series["status"]
        ok = np.all(np.isfinite(s["xi_true"]), axis=1)
        return s["t"][ok], xi_d - s["xi_true"][ok], "true error (referee)"
    if run.has("estimate"):
        e = run.series["estimate"]
        ok = np.all(np.isfinite(e["xi"]), axis=1)
        return e["t"][ok], xi_d - e["xi"][ok], "estimate against desired (no ground truth)"
    return np.zeros(0), np.zeros((0, 4)), "none"


def _rmse(errors: np.ndarray) -> dict[str, float | None]:
    if len(errors) == 0:
        return dict.fromkeys(FEATURE_NAMES)
    return {n: float(np.sqrt(np.mean(errors[:, j] ** 2))) for j, n in enumerate(FEATURE_NAMES)}


def _percentiles(values: np.ndarray) -> dict[str, float | None]:
    if len(values) == 0:
        return {"median": None, "p99": None}
    return {"median": float(np.median(values)), "p99": float(np.percentile(values, 99))}


def trial_entry(run: Run, number: int) -> dict[str, Any]:
    """One trial's entry as `vbt run`'s summary.json has it: the referee's report when there is
    one, else computed from the recording (the referee's status, or the estimates). ``number``
    stands for the trial where the graph names none (a real robot's runs: their order)."""
    from shared.sim.metrics import settling_time, trial_metrics

    trial = run.settings.trial if run.settings.trial is not None else number
    if run.report is not None:
        metrics = {k: v for k, v in run.report.metrics.items() if k != "safety_stops"}
        return {"trial": trial, "end_reason": run.report.end_reason, **metrics}
    times, errors, _ = _feature_errors(run)
    solve = run.series["twist"]["solve_ms"] / 1e3 if run.has("twist") else np.zeros(0)
    solve = solve[solve > 0]
    if run.has("status") and len(times):
        s = run.series["status"]
        ok = np.all(np.isfinite(s["xi_true"]), axis=1)
        length = float(s["length"][-1]) if math.isfinite(s["length"][-1]) and s["length"][-1] > 0 else 1.0
        dt = float(np.median(np.diff(s["t"]))) if len(s["t"]) > 1 else 0.02
        m = trial_metrics(
            times=times,
            feature_errors=errors,
            true_delta=s["xi_true"][ok][:, 3],
            arc_progress=s["progress"],
            covered_length=float(s["progress"][-1]),
            path_errors=s["path_error"][ok],
            solve_times_s=solve,
            contour_length=length,
            contact_lost=False,
            dt=dt,
        )
        return {"trial": trial, "end_reason": "not finished (no report recorded)", **m.to_json()}
    # No truth: what the estimates say, with the truth-only fields unknown.
    settle = settling_time(times, errors, 0.02) if len(times) else None
    speed = None
    if settle is not None and run.has("applied"):
        a = run.series["applied"]
        after = a["t"] >= times[0] + settle
        speed = float(np.mean(a["twist"][after, 0])) if after.any() else None
    delta = run.series["estimate"]["xi"][:, 3] if run.has("estimate") else np.zeros(0)
    delta = delta[np.isfinite(delta)]
    return {
        "trial": trial,
        "end_reason": "no referee",
        "completed": None,
        "completion": None,
        "contact_lost": None,
        "settling_time_s": settle,
        "mean_forward_speed": speed,
        "rmse": _rmse(errors),
        "max_abs_error": (
            {n: float(np.max(np.abs(errors[:, j]))) for j, n in enumerate(FEATURE_NAMES)}
            if len(errors)
            else dict.fromkeys(FEATURE_NAMES)
        ),
        "delta_range_m": [float(delta.min()), float(delta.max())] if len(delta) else [None, None],
        "path_error_rms_m": None,
        "solve_time_ms": {k: v or 0.0 for k, v in _percentiles(solve * 1e3).items()},
        "duration_s": float(times[-1] - times[0]) if len(times) else 0.0,
    }


def run_entry(run: Run) -> dict[str, Any]:
    """What the recording itself says of a run: its files, streams, latency, stops, pushes."""
    streams: dict[str, dict[str, Any]] = {}
    others: dict[str, int] = {}
    for file in run.files:
        for channel in file.info.channels:
            if not _is_raw(channel.topic, channel.message_encoding):
                others[channel.topic] = others.get(channel.topic, 0) + channel.messages
                continue
            name = _stream_of(channel.topic)
            entry = streams.setdefault(
                name,
                {
                    "topic": channel.topic,
                    "schema": channel.schema_name,
                    "messages": 0,
                    "missing": 0,
                    "gaps": 0,
                },
            )
            entry["messages"] += channel.messages
            entry["missing"] += channel.missing
            entry["gaps"] += channel.gap_count
    # A gap across two files of one run (a logger that restarted) is no file's own gap.
    for previous, file in zip(run.files, run.files[1:], strict=False):
        before, after = previous.last_seq(), file.first_seq()
        for name in set(before) & set(after):
            step = (after[name] - before[name]) % 2**32
            if 1 < step < 2**31:
                streams[name]["missing"] += step - 1
                streams[name]["gaps"] += 1
    for name, entry in streams.items():
        times = sorted(m.log_time for f in run.files for m in f.streams.get(name, ()))
        span = (times[-1] - times[0]) / 1e9 if len(times) > 1 else 0.0
        entry["rate_hz"] = round((len(times) - 1) / span, 2) if span > 0 else None
    twist = run.series.get("twist")
    latency = twist["latency_ms"] if twist is not None else np.zeros(0)
    solve = twist["solve_ms"][twist["solve_ms"] > 0] if twist is not None else np.zeros(0)
    _, _, source = _feature_errors(run)
    est_rmse = None
    if run.has("estimate"):
        e = run.series["estimate"]["xi"]
        est_rmse = _rmse(run.settings.xi_desired - e[np.all(np.isfinite(e), axis=1)])
    return {
        "label": run.label,
        "trial": run.settings.trial,
        "truth": run.truth,
        "errors": source,
        "duration_s": round(run.t_end_s, 3),
        "t0_ns": run.t0_ns,
        "files": [
            {
                "path": str(f.path),
                "size_bytes": f.info.size_bytes,
                "messages": f.info.messages,
                "clean": f.info.ending.clean,
                "ending": f.info.ending.detail,
            }
            for f in run.files
        ],
        "streams": dict(sorted(streams.items())),
        "messages": sum(s["messages"] for s in streams.values()),
        "sequence_gaps": {n: s["missing"] for n, s in sorted(streams.items()) if s["missing"]},
        "rejected": run.rejected,
        "skipped": {n: {"messages": k.count, "reasons": k.reasons} for n, k in sorted(run.skipped.items())},
        "warnings": warning_lines(run.skipped),
        "other_channels": dict(sorted(others.items())),
        "rates_hz": {n: s["rate_hz"] for n, s in sorted(streams.items())},
        "latency_ms": {"capture_to_twist": _percentiles(latency)},
        "solve_time_ms": _percentiles(solve),
        "safety_stops": [s.to_json() for s in run.stops],
        "pushes": [
            {"t": p.start_s, "duration_s": p.duration_s, "velocity_mps": list(p.velocity_mps)}
            for p in run.pushes
        ],
        "estimate_rmse_vs_desired": est_rmse,
        "contour": "from the scenario" if run.contour is not None else run.contour_note,
    }


def summary_json(runs: Sequence[Run]) -> dict[str, Any]:
    """The fields of `vbt run`'s summary.json, and what the recordings tell beside them."""
    first = runs[0].settings
    scenario = first.scenario or {}
    trials = [trial_entry(r, i) for i, r in enumerate(runs, start=1)]
    rmse_mean = {}
    for name in FEATURE_NAMES:
        values = [t["rmse"].get(name) for t in trials if isinstance(t.get("rmse"), dict)]
        present = [v for v in values if v is not None]
        rmse_mean[name] = float(np.mean(present)) if present else None
    latency = np.concatenate(
        [r.series["twist"]["latency_ms"] for r in runs if r.has("twist")] or [np.zeros(0)]
    )

    def mean_of(key: str) -> float | None:
        values = [t.get(key) for t in trials]
        return float(np.mean(values)) if values and all(isinstance(v, int | float) for v in values) else None

    p99 = [t["solve_time_ms"]["p99"] for t in trials if isinstance(t.get("solve_time_ms"), dict)]
    return {
        "scenario": scenario.get("name"),
        "controller": first.controller,
        "vmax": first.vmax,
        "seed": first.seed,
        "level": first.level,
        "trials": trials,
        "aggregate": {
            "completed": sum(1 for t in trials if t.get("completed")),
            "trials": len(trials),
            "rmse_mean": rmse_mean,
            "settling_time_s_mean": mean_of("settling_time_s"),
            "mean_forward_speed_mean": mean_of("mean_forward_speed"),
            "solve_time_ms_p99_max": max((v for v in p99 if v is not None), default=None),
            # A recording holds simulated or wall time, never both: vbt run's own figure is its own.
            "realtime_factor": None,
        },
        "truth": sorted({r.truth for r in runs}),
        "latency_ms": {"capture_to_twist": _percentiles(latency)},
        "safety_stops": [{**s.to_json(), "run": r.label} for r in runs for s in r.stops],
        "recording": [str(f.path) for r in runs for f in r.files],
        "version": first.version,
        "git_commit": first.git_commit,
        "runs": [run_entry(r) for r in runs],
    }


# --- figures ---------------------------------------------------------------------------------------


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def _colours(n: int) -> list[Any]:
    plt = _plt()
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    return [cycle[i % len(cycle)] for i in range(n)]


def _mark_events(ax: Any, runs: Sequence[Run]) -> None:
    """The safety stops and the pushes as shaded spans on a time axis."""
    for run in runs:
        for stop in run.stops:
            ax.axvspan(
                stop.start_s,
                run.t_end_s if stop.end_s is None else stop.end_s,
                color=STOP_COLOUR,
                alpha=0.15,
                lw=0,
            )
        for push in run.pushes:
            ax.axvspan(push.start_s, push.start_s + push.duration_s, color=PUSH_COLOUR, alpha=0.25, lw=0)


def _event_handles(runs: Sequence[Run]) -> list[Any]:
    from matplotlib.patches import Patch

    handles = []
    stopped = [r.label for r in runs if r.stops]
    pushed = [r.label for r in runs if r.pushes]
    if stopped:
        label = "safety stop" if len(runs) == 1 else f"safety stop ({', '.join(stopped)})"
        handles.append(Patch(color=STOP_COLOUR, alpha=0.3, label=label))
    if pushed:
        label = "push" if len(runs) == 1 else f"push ({', '.join(pushed)})"
        handles.append(Patch(color=PUSH_COLOUR, alpha=0.4, label=label))
    return handles


def _save(fig: Any, path: Path) -> None:
    # Each figure's margins are set by hand: tight_layout would draw it twice (half the time here).
    plt = _plt()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def _path_points(run: Run) -> tuple[np.ndarray, np.ndarray]:
    if run.has("status"):
        s = run.series["status"]
        ok = np.all(np.isfinite(s["contact_point"]), axis=1) & s["contact"]
        return s["t"][ok], s["contact_point"][ok]
    if run.has("sensor_path"):
        return run.series["sensor_path"]["t"], run.series["sensor_path"]["point"]
    return np.zeros(0), np.zeros((0, 3))


def path_figure(runs: Sequence[Run], path: Path, title: str) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    contour = next((r.contour for r in runs if r.contour is not None), None)
    if contour is not None:
        ax.plot(contour[:, 0] * 1e3, contour[:, 1] * 1e3, color="0.6", lw=4, alpha=0.6, label="contour")
    spans = [] if contour is None else [contour[:, :2]]
    for run, colour in zip(runs, _colours(len(runs)), strict=True):
        times, points = _path_points(run)
        if not len(points):
            continue
        spans.append(points[:, :2])
        source = "contact point" if run.has("status") else "sensor (joint states)"
        ax.plot(points[:, 0] * 1e3, points[:, 1] * 1e3, lw=1.2, color=colour, label=f"{run.label}: {source}")
        ax.plot(points[0, 0] * 1e3, points[0, 1] * 1e3, "o", color=colour, ms=5)
        for stop in run.stops:
            i = min(int(np.searchsorted(times, stop.start_s)), len(times) - 1)
            ax.plot(points[i, 0] * 1e3, points[i, 1] * 1e3, "x", color=STOP_COLOUR, ms=9, mew=2)
        for push in run.pushes:
            inside = (times >= push.start_s) & (times <= push.start_s + push.duration_s)
            if inside.any():
                ax.plot(points[inside, 0] * 1e3, points[inside, 1] * 1e3, color=PUSH_COLOUR, lw=4, alpha=0.7)
    from matplotlib.lines import Line2D

    handles, _ = ax.get_legend_handles_labels()
    if any(r.stops for r in runs):
        handles.append(Line2D([], [], ls="", marker="x", color=STOP_COLOUR, mew=2, label="safety stop"))
    if any(r.pushes for r in runs):
        handles.append(Line2D([], [], color=PUSH_COLOUR, lw=4, alpha=0.7, label="push"))
    if not spans:
        ax.text(0.5, 0.5, "no path in the recording", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("x [mm] (base frame)")
    ax.set_ylabel("y [mm] (base frame)")
    if spans:
        span = np.ptp(np.vstack(spans), axis=0)
        if span.min() > 0.1 * span.max():
            ax.set_aspect("equal", adjustable="datalim")
        else:  # nearly straight: stretch the lateral axis so the deviations show
            ax.set_ylabel("y [mm] (base frame, not to scale)")
    ax.set_title(title, fontsize=10)
    if handles:
        ax.legend(handles=handles, fontsize=7, loc="best")
    fig.subplots_adjust(left=0.12, right=0.97, top=0.94, bottom=0.09)
    _save(fig, path)


def features_figure(runs: Sequence[Run], path: Path, title: str) -> None:
    plt = _plt()
    fig, axes = plt.subplots(4, 2, figsize=(11, 9), sharex=True)
    single = len(runs) == 1
    colours = _colours(len(runs))
    for run, colour in zip(runs, colours, strict=True):
        xi_d = run.settings.xi_desired
        times, errors, source = _feature_errors(run)
        rmse = _rmse(errors)
        for j, (name, unit, scale) in enumerate(FEATURE_UNITS):
            ax, ax_e = axes[j]
            if run.has("status"):
                s = run.series["status"]
                ax.plot(
                    s["t"],
                    s["xi_true"][:, j] * scale,
                    color=colour,
                    lw=1.2,
                    label=f"{run.label}: true" if j == 0 else None,
                )
            # Several runs with the truth: the truth alone (their estimates would hide it).
            if run.has("estimate") and (single or not run.has("status")):
                e = run.series["estimate"]
                ls = "--" if run.has("status") else "-"
                ax.plot(
                    e["t"],
                    e["xi"][:, j] * scale,
                    color=colour,
                    lw=0.9,
                    ls=ls,
                    label=f"{run.label}: estimate" if j == 0 else None,
                )
                if single:
                    lo = (e["xi"][:, j] - e["std"][:, j]) * scale
                    hi = (e["xi"][:, j] + e["std"][:, j]) * scale
                    label = "estimate ±1σ" if j == 0 else None
                    ax.fill_between(e["t"], lo, hi, color=colour, alpha=0.1, lw=0, label=label)
            if run.has("measurement") and single:
                m = run.series["measurement"]
                label = "measurements" if j == 0 else None
                ax.plot(m["t"], m["xi"][:, j] * scale, ".", color="0.25", ms=2.5, label=label)
                if not run.has("status"):  # no truth: the measurements' own error beside the estimate's
                    errors_m = (xi_d[j] - m["xi"][:, j]) * scale
                    ax_e.plot(m["t"], errors_m, ".", color="0.25", ms=2.5, label=label)
            if len(times):
                value = rmse[name]
                label = f"{run.label}: RMSE {value * scale:.3g} {unit}" if value is not None else run.label
                ax_e.plot(times, errors[:, j] * scale, color=colour, lw=1.0, label=label)
            elif j == 0:
                ax_e.text(
                    0.5, 0.5, "no estimate and no truth", ha="center", va="center", transform=ax_e.transAxes
                )
            if run is runs[0]:
                ax.axhline(xi_d[j] * scale, color="k", ls=":", lw=0.9, label="desired" if j == 0 else None)
                ax_e.axhline(0.0, color="0.5", lw=0.6)
                ax.set_ylabel(f"{name} [{unit}]")
                ax_e.set_ylabel(f"{name} error [{unit}]")
                ax_e.set_title(f"{source}" if j == 0 else "", fontsize=8)
        lo, hi = run.settings.contact_band
        if run is runs[0]:
            ax = axes[3][0]
            ax.axhspan(lo * 1e3, hi * 1e3, color="tab:green", alpha=0.08, label="contact band (dashed: stop)")
            margin = run.settings.band_margin
            for edge in (lo - margin, hi + margin):
                ax.axhline(edge * 1e3, color="tab:green", ls="--", lw=0.7)
    for row in axes:
        for ax in row:
            _mark_events(ax, runs)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=6, loc="upper right")
    handles = _event_handles(runs)
    if handles:
        fig.legend(handles=handles, loc="upper left", fontsize=7, ncol=2)
    for ax in axes[-1]:
        ax.set_xlabel("t [s] from the start of the motion")
    fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.09, right=0.98, top=0.93, bottom=0.06, hspace=0.12, wspace=0.3)
    _save(fig, path)


def twist_figure(runs: Sequence[Run], path: Path, title: str) -> None:
    plt = _plt()
    fig, axes = plt.subplots(3, 2, figsize=(11, 7.5), sharex=True)
    colours = _colours(len(runs))
    lower, upper = runs[0].settings.bounds
    for j, (name, unit, scale) in enumerate(TWIST_UNITS):
        ax = axes[j % 3][j // 3]
        peak = 0.0
        for run, colour in zip(runs, colours, strict=True):
            if run.has("applied"):
                a = run.series["applied"]
                ax.plot(
                    a["t"],
                    a["twist"][:, j] * scale,
                    color=colour,
                    lw=1.1,
                    label=f"{run.label}: applied" if j == 0 else None,
                )
                peak = max(peak, float(np.nanmax(np.abs(a["twist"][:, j]))) * scale)
            if run.has("twist"):
                c = run.series["twist"]
                down = gaps(c["t"])  # the controller sent nothing: not drawn across, marked
                t_c, twist_c = break_at_gaps(c["t"], c["twist"][:, j], down)
                for k, (a, b) in enumerate(down):
                    label = "no commands (controller down)" if j == 0 and k == 0 and run is runs[0] else None
                    ax.axvspan(a, b, facecolor="none", edgecolor="0.4", hatch="xx", lw=0, label=label)
                ax.plot(
                    t_c,
                    twist_c * scale,
                    color=colour,
                    lw=0.8,
                    ls="--",
                    alpha=0.8,
                    label=f"{run.label}: commanded" if j == 0 else None,
                )
                peak = max(peak, float(np.nanmax(np.abs(c["twist"][:, j]))) * scale)
                if j == 0:
                    t_d, v_xd = break_at_gaps(c["t"], c["v_xd"], down)
                    ax.plot(
                        t_d,
                        v_xd * scale,
                        color="k",
                        lw=0.7,
                        ls=":",
                        label="desired forward speed" if run is runs[0] else None,
                    )
        if j == 0 and not any(r.has("applied") or r.has("twist") for r in runs):
            ax.text(0.5, 0.5, "no twists in the recording", ha="center", va="center", transform=ax.transAxes)
        lo, hi = lower[j] * scale, upper[j] * scale
        if lo == hi:
            ax.axhline(lo, color="tab:red", lw=0.8, ls="--", label=f"bound: held at {lo:g}")
        elif peak > 0 and max(abs(lo), abs(hi)) > 4 * peak:
            # Drawn, a far bound (v_x's 1 m/s) would flatten the data: said in words instead.
            ax.plot([], [], color="tab:red", ls="--", label=f"bounds {lo:g} .. {hi:g} (off scale)")
        else:
            ax.axhline(lo, color="tab:red", lw=0.8, ls="--", label="bounds")
            ax.axhline(hi, color="tab:red", lw=0.8, ls="--")
        ax.set_ylabel(f"{name} [{unit}]")
        _mark_events(ax, runs)
        if j == 0:  # v_x's legend is the long one: above its plot, not over the data
            ax.legend(fontsize=6, loc="lower left", bbox_to_anchor=(0.0, 1.02), ncol=3, frameon=False)
        else:
            ax.legend(fontsize=6, loc="upper right", framealpha=0.6)
    handles = _event_handles(runs)
    if handles:
        fig.legend(handles=handles, loc="upper right", fontsize=7, ncol=2)
    for ax in axes[-1]:
        ax.set_xlabel("t [s] from the start of the motion")
    fig.suptitle(title + " (twist of the sensor in C)", fontsize=10)
    fig.subplots_adjust(left=0.08, right=0.98, top=0.86, bottom=0.08, hspace=0.12, wspace=0.22)
    _save(fig, path)


def rmse_figure(runs: Sequence[Run], path: Path, title: str) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 4, figsize=(11, 3.6))
    colours = _colours(len(runs))
    errors = [_feature_errors(r) for r in runs]
    for j, (name, unit, scale) in enumerate(FEATURE_UNITS):
        ax = axes[j]
        values = [_rmse(e)[name] for _, e, _ in errors]
        heights = [0.0 if v is None else v * scale for v in values]
        bars = ax.bar(range(len(runs)), heights, color=colours)
        for bar, value in zip(bars, values, strict=True):
            text = "n/a" if value is None else f"{value * scale:.3g}"
            ax.annotate(
                text,
                (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                ha="center",
                va="bottom",
                fontsize=7,
            )
        ax.set_xticks(range(len(runs)), [r.label for r in runs], rotation=30, ha="right", fontsize=7)
        ax.set_title(f"RMSE {name} [{unit}]", fontsize=9)
    sources = sorted({s for _, _, s in errors})
    fig.suptitle(f"{title}: {'; '.join(sources)}", fontsize=9)
    fig.subplots_adjust(left=0.06, right=0.99, top=0.85, bottom=0.25, wspace=0.3)
    _save(fig, path)


MODE_COLOURS = {"waiting": "0.75", "running": "tab:green", "stopped": STOP_COLOUR}


def safety_figure(runs: Sequence[Run], path: Path, title: str) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 2.0 + 0.5 * len(runs)))
    for i, run in enumerate(runs):
        y = len(runs) - 1 - i
        if run.has("safety"):
            s = run.series["safety"]
            times = np.append(s["t"], run.t_end_s)
            start = 0
            for k in range(1, len(s["mode"]) + 1):
                if k == len(s["mode"]) or s["mode"][k] != s["mode"][start]:
                    ax.broken_barh(
                        [(times[start], times[k] - times[start])],
                        (y - 0.3, 0.6),
                        color=MODE_COLOURS.get(str(s["mode"][start]), "0.5"),
                    )
                    start = k
        else:
            ax.text(0.0, y, "  no safety states recorded", va="center", fontsize=8)
        labels = stop_labels([(stop.start_s, stop.reason) for stop in run.stops], run.t_end_s)
        for k, (t_stop, text) in enumerate(labels):
            # Alternating heights: neighbouring labels of different reasons do not overlap.
            ax.annotate(text, (t_stop, y + 0.32 + 0.12 * (k % 2)), fontsize=7, color=STOP_COLOUR)
        for push in run.pushes:
            ax.broken_barh(
                [(push.start_s, push.duration_s)],
                (y - 0.45, 0.9),
                facecolor="none",
                edgecolor=PUSH_COLOUR,
                hatch="///",
                lw=1.2,
            )
    from matplotlib.patches import Patch

    handles = [Patch(color=c, label=m) for m, c in MODE_COLOURS.items()]
    if any(r.pushes for r in runs):
        handles.append(Patch(facecolor="none", edgecolor=PUSH_COLOUR, hatch="///", label="push"))
    ax.legend(handles=handles, fontsize=7, loc="upper right", ncol=len(handles))
    ax.set_yticks(range(len(runs)), [r.label for r in reversed(runs)], fontsize=8)
    ax.set_ylim(-0.7, len(runs) - 0.3 + 0.5)
    ax.set_xlabel("t [s] from the start of the motion")
    ax.set_title(f"{title}: safety states", fontsize=10)
    fig.subplots_adjust(left=0.08, right=0.99, top=0.85, bottom=0.25)
    _save(fig, path)


def timing_figure(runs: Sequence[Run], path: Path, title: str) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    colours = _colours(len(runs))
    for ax, key, what in (
        (axes[0], "latency_ms", "capture to twist [ms]"),
        (axes[1], "solve_ms", "solve time [ms]"),
    ):
        drawn = False
        for run, colour in zip(runs, colours, strict=True):
            values = run.series["twist"][key] if run.has("twist") else np.zeros(0)
            values = values[values > 0] if key == "solve_ms" else values
            if len(values):
                p = _percentiles(values)
                ax.hist(
                    values,
                    bins=40,
                    color=colour,
                    alpha=0.55,
                    label=f"{run.label}: median {p['median']:.3g}, p99 {p['p99']:.3g}",
                )
                drawn = True
        if drawn:
            ax.legend(fontsize=7)
        else:
            ax.text(
                0.5,
                0.5,
                "no twists with this in the recording",
                ha="center",
                va="center",
                transform=ax.transAxes,
            )
        ax.set_xlabel(what)
        ax.set_ylabel("twists")
    fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.06, right=0.99, top=0.88, bottom=0.15, wspace=0.15)
    _save(fig, path)


DRAW = {
    "path": path_figure,
    "features": features_figure,
    "twist": twist_figure,
    "rmse": rmse_figure,
    "safety": safety_figure,
    "timing": timing_figure,
}


# --- the page --------------------------------------------------------------------------------------


def _fmt(value: Any, scale: float = 1.0, digits: int = 3) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int) and scale == 1.0:
        return str(value)  # counts and sizes whole
    if isinstance(value, int | float):
        return "—" if not math.isfinite(value) else f"{value * scale:.{digits}g}"
    return str(value)


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in row) + "</tr>" for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


# Run once the page has loaded: how many images decoded, for tools/check_report.sh and the tests.
LOAD_CHECK = """<script>
window.addEventListener("load", function () {
  var images = document.images, loaded = 0;
  for (var i = 0; i < images.length; i++) {
    if (images[i].complete && images[i].naturalWidth > 0) loaded++;
  }
  document.body.setAttribute("data-images-loaded", loaded + "/" + images.length);
});
</script>"""

STYLE = """<style>
body { font-family: sans-serif; margin: 1.5em auto; max-width: 1200px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.2em; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.5em; text-align: left; }
th { background: #f0f0f0; }
figure { margin: 1em 0; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #555; }
pre { background: #f7f7f7; padding: 0.6em; overflow-x: auto; font-size: 0.8em; }
</style>"""


def index_html(summary: dict[str, Any], figures: dict[str, bytes], runs: Sequence[Run], title: str) -> str:
    s = runs[0].settings
    parts = [
        "<!doctype html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{html.escape(title)}</title>",
        STYLE,
        "</head><body>",
        f"<h1>{html.escape(title)}</h1>",
        "<h2>Settings</h2>",
        _table(
            ("setting", "value"),
            [
                ("scenario", summary["scenario"]),
                ("controller", summary["controller"]),
                ("level", summary["level"]),
                ("vmax [m/s]", summary["vmax"]),
                ("seed", summary["seed"]),
                ("runs", ", ".join(r.label for r in runs)),
                ("truth", ", ".join(summary["truth"])),
                ("version", s.version),
                ("git commit", s.git_commit),
                ("files", ", ".join(summary["recording"])),
            ],
        ),
        "<h2>Trials</h2>",
    ]
    trial_rows = []
    for t in summary["trials"]:
        rmse = t.get("rmse") or {}
        solve = t.get("solve_time_ms") or {}
        trial_rows.append(
            (
                t["trial"],
                t["end_reason"],
                t.get("completed"),
                t.get("completion"),
                t.get("settling_time_s"),
                None if t.get("mean_forward_speed") is None else t["mean_forward_speed"] * 100,
                None if rmse.get("r") is None else rmse["r"] * 1e3,
                rmse.get("beta"),
                rmse.get("alpha"),
                None if rmse.get("delta") is None else rmse["delta"] * 1e3,
                None if t.get("path_error_rms_m") is None else t["path_error_rms_m"] * 1e3,
                solve.get("median"),
                solve.get("p99"),
            )
        )
    parts.append(
        _table(
            (
                "trial",
                "end",
                "completed",
                "completion",
                "settling [s]",
                "mean v_x [cm/s]",
                "RMSE r [mm]",
                "RMSE β [rad]",
                "RMSE α [rad]",
                "RMSE δ [mm]",
                "path error [mm]",
                "solve median [ms]",
                "solve p99 [ms]",
            ),
            trial_rows,
        )
    )
    agg = summary["aggregate"]
    parts.append(
        _table(
            ("aggregate", "value"),
            [
                ("completed", f"{agg['completed']}/{agg['trials']}"),
                *[
                    (
                        f"RMSE {n} [{unit}] (mean)",
                        None if agg["rmse_mean"][n] is None else agg["rmse_mean"][n] * k,
                    )
                    for n, unit, k in FEATURE_UNITS
                ],
                ("settling time [s] (mean)", agg["settling_time_s_mean"]),
                ("solve time p99 [ms] (max)", agg["solve_time_ms_p99_max"]),
            ],
        )
    )
    parts.append("<h2>Figures</h2>")
    for name, data in figures.items():
        encoded = base64.b64encode(data).decode("ascii")
        parts.append(
            f'<figure id="{name}"><img src="data:image/png;base64,{encoded}" alt="{name}.png">'
            f"<figcaption>{name}.png: {html.escape(FIGURE_CAPTIONS[name])}</figcaption></figure>"
        )
    for entry in summary["runs"]:
        parts.append(f"<h2>Recording: {html.escape(entry['label'])}</h2>")
        latency = entry["latency_ms"]["capture_to_twist"]
        parts.append(
            _table(
                ("", "value"),
                [
                    ("truth", entry["truth"]),
                    ("errors", entry["errors"]),
                    ("duration [s]", entry["duration_s"]),
                    ("messages", entry["messages"]),
                    ("rejected (did not decode)", entry["rejected"]),
                    ("skipped (implausible values)", sum(k["messages"] for k in entry["skipped"].values())),
                    ("capture to twist median [ms]", latency["median"]),
                    ("capture to twist p99 [ms]", latency["p99"]),
                    ("contour", entry["contour"]),
                    (
                        "other channels (Foxglove's views)",
                        f"{len(entry['other_channels'])} channels, "
                        f"{sum(entry['other_channels'].values())} messages",
                    ),
                ],
            )
        )
        parts.append(
            _table(
                ("stream", "schema", "messages", "rate [Hz]", "missing (sequence)", "gaps"),
                [
                    (name, st["schema"], st["messages"], st["rate_hz"], st["missing"], st["gaps"])
                    for name, st in entry["streams"].items()
                ],
            )
        )
        stops = entry["safety_stops"]
        parts.append(
            "<h3>Safety stops</h3>"
            + (
                _table(
                    ("t [s]", "reason", "duration [s]"),
                    [(x["t"], x["reason"], x["duration_s"]) for x in stops],
                )
                if stops
                else "<p>none</p>"
            )
        )
        pushes = entry["pushes"]
        parts.append(
            "<h3>Pushes</h3>"
            + (
                _table(
                    ("t [s]", "duration [s]", "velocity [m/s] (base)"),
                    [
                        (p["t"], p["duration_s"], ", ".join(f"{v:g}" for v in p["velocity_mps"]))
                        for p in pushes
                    ],
                )
                if pushes
                else "<p>none</p>"
            )
        )
        parts.append(
            _table(
                ("file", "bytes", "messages", "ending"),
                [(f["path"], f["size_bytes"], f["messages"], f["ending"]) for f in entry["files"]],
            )
        )
    parts.append("<h2>The run's graph and scenario (from the recording's metadata)</h2>")
    parts.append(
        f"<details><summary>graph</summary><pre>{html.escape(json.dumps(s.graph, indent=2))}</pre></details>"
    )
    scenario = html.escape(json.dumps(s.scenario, indent=2))
    parts.append(f"<details><summary>scenario</summary><pre>{scenario}</pre></details>")
    parts.append("<h2>summary.json</h2>")
    parts.append(
        f"<details><summary>summary.json</summary><pre>{html.escape(json.dumps(summary, indent=2))}</pre>"
        "</details>"
    )
    parts.append(LOAD_CHECK)
    parts.append("</body></html>")
    return "\n".join(parts)


# --- writing ---------------------------------------------------------------------------------------


@dataclass
class Report:
    out: Path
    summary: dict[str, Any]
    figures: list[Path]
    index: Path


def default_title(runs: Sequence[Run]) -> str:
    s = runs[0].settings
    scenario = (s.scenario or {}).get("name") or "recording"
    words = [scenario]
    if s.controller:
        words.append(s.controller)
    if s.vmax is not None:
        words.append(f"vmax {s.vmax * 100:.2f} cm/s")
    return ", ".join(words)


def write_report(paths: Sequence[str | Path], out: str | Path, title: str | None = None) -> Report:
    """The report of the recordings in ``paths`` written to ``out`` (ReportError for bad input)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ReportError(f"{out}: exists and is not a folder")
    runs = load_runs(paths)
    title = title or default_title(runs)
    summary = summary_json(runs)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ReportError(f"{out}: cannot make the folder: {error.strerror or error}") from None
    figures: dict[str, bytes] = {}
    paths_out = []
    with warnings.catch_warnings():  # all-NaN stretches (no contact yet) are expected
        warnings.simplefilter("ignore", RuntimeWarning)
        for name in FIGURES:
            path = out / f"{name}.png"
            DRAW[name](runs, path, title)
            figures[name] = path.read_bytes()
            paths_out.append(path)
    summary["figures"] = [p.name for p in paths_out]
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    index = out / "index.html"
    index.write_text(index_html(summary, figures, runs, title), encoding="utf-8")
    return Report(out, summary, paths_out, index)


def write_run_report(
    files: Sequence[Path], out: Path, title: str | None = None, log: Callable[[str], None] | None = None
) -> bool:
    """The report of one run's recordings (what `vbt run` and `vbt up` end with), True if written.
    Says what went wrong (to ``log``, else stderr) rather than raise: the run's own summary stands
    whatever happens here."""

    def failed(text: str) -> bool:
        (log or (lambda t: print(t, file=sys.stderr)))(text)
        return False

    if not files:
        return failed(f"no recording in this run: no report in {out}")
    try:
        report = write_report(files, out, title)
    except (ReportError, OSError) as error:
        return failed(f"the report failed: {error}")
    except Exception as error:  # a bug here must not take the run's outputs with it
        return failed(f"the report failed: {type(error).__name__}: {error}")
    for run in report.summary["runs"]:
        for line in run["warnings"]:
            (log or print)(f"report: warning: {run['label']}: {line}")
    (log or print)(f"report in {report.index}")
    return True


def cmd_report(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else Path(args.files[0]).parent / "report"
    try:
        report = write_report(args.files, out, args.title)
    except ReportError as error:
        print(f"vbt report: {error}", file=sys.stderr)
        return 2
    runs = report.summary["runs"]
    for run in runs:
        for line in run["warnings"]:
            print(f"vbt report: warning: {run['label']}: {line}", file=sys.stderr)
    print(f"{len(runs)} run(s), {sum(r['messages'] for r in runs)} messages; report in {report.index}")
    for t in report.summary["trials"]:
        rmse = ", ".join(f"{k} {_fmt(v)}" for k, v in (t.get("rmse") or {}).items())
        print(f"  trial {t['trial']}: {t['end_reason']}, rmse {rmse}")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    report = sub.add_parser(
        "report",
        help="figures, summary.json and a self-contained index.html from recordings",
        description="The paper's figures (path over the contour, each feature with its error and "
        "the contact band, the RMSE, the twist with its bounds, safety stops and pushes marked), "
        "DIR/summary.json and one self-contained DIR/index.html, from any recording: one file, the files "
        "of one run (rotated), or several trials' files.",
    )
    report.add_argument("files", nargs="+", metavar="FILE", help="MCAP recordings (or folders of them)")
    report.add_argument("--out", default=None, help="output folder (default: report/ beside the first file)")
    report.add_argument("--title", default=None, help="the figures' and the page's title")
    report.set_defaults(func=cmd_report)
