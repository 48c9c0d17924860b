"""referee (simulation only): scores the run from the ground truth and says when it is over.

It holds its own copy of the simulated world and observes the run without taking part: at
``rate_hz`` it reads the true features at the sensor pose the joint states give, measures the
progress along the contour, and records the estimate, the applied twist, the controller's solve
time and the safety state beside them. The run is over when the contour is covered, when the gel
has been off the contour for ``contact_loss_s``, when the controller has been stopped for
``max_stop_s`` without resuming, or at the scenario's time limit; then it publishes the trial's
metrics (the fields of `vbt run`'s summary.json). Nothing it knows reaches the control nodes.

Inputs: joint states, estimates, twist commands, applied twists, safety states. Outputs:
``status`` (RefereeStatus, each tick), ``report`` (TrialReport, once, at the end).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from pydantic import Field

from shared.kinematics import Gen3Kinematics
from shared.kinematics_codegen import SensorKinematics
from shared.messages import (
    AppliedTwist,
    FeatureEstimate,
    JointState,
    RefereeStatus,
    SafetyStatus,
    ServiceState,
    TrialReport,
    TwistCommand,
)
from shared.pipeline.config import NodeConfig
from shared.pipeline.node import Emit, Emits, Input, Node, Output
from shared.pipeline.zenoh_executor import run_node
from shared.safety import SafetyMode
from shared.sim.metrics import TrialMetrics, trial_metrics
from shared.sim.touch_world import TouchReading, TouchWorld
from shared.tactile_model import XI, TactileModel

if TYPE_CHECKING:
    from services.graph import GraphConfig

COMPLETED, CONTACT_LOST, TIME_LIMIT = "completed", "contact lost", "time limit"


class RefereeConfig(NodeConfig):
    rate_hz: float = Field(50.0, gt=0.0)
    contact_loss_s: float = Field(0.2, gt=0.0)  # off the contour this long: contact lost
    # Stopped this long without resuming: the run is over (longer than a segmenter's restart).
    max_stop_s: float = Field(10.0, gt=0.0)


class RefereeNode(Node):
    service = "referee"
    inputs: ClassVar[Mapping[str, Input]] = {
        "joint_state": Input(JointState, "bridge/joint_state", queue=1, newest_only=True),
        "estimate": Input(FeatureEstimate, "estimator/estimate", queue=1, newest_only=True),
        "twist": Input(TwistCommand, "controller/twist", queue=64),
        "applied_twist": Input(AppliedTwist, "bridge/applied_twist", queue=1, newest_only=True),
        "safety": Input(SafetyStatus, "controller/safety", queue=1, newest_only=True),
    }
    outputs: ClassVar[Mapping[str, Output]] = {"status": Output(RefereeStatus), "report": Output(TrialReport)}
    requests = ("metrics",)  # the metrics so far (`vbt up` asks when it is interrupted)

    def __init__(
        self,
        config: RefereeConfig,
        world: TouchWorld,
        kinematics: Gen3Kinematics | SensorKinematics,
        xi_desired: np.ndarray,
        max_duration_s: float,
    ) -> None:
        super().__init__(config.rate_hz, config.inputs)
        self.config = config
        self.world = world
        self.kinematics = kinematics
        self.xi_desired = np.asarray(xi_desired, dtype=float)
        self.max_duration_s = max_duration_s
        self.t0_ns: int | None = None
        self.joint_state: JointState | None = None
        self.estimate: FeatureEstimate | None = None
        self.applied = np.zeros(6)
        self.command: TwistCommand | None = None
        self.safety: SafetyStatus | None = None
        self.solve_times: list[float] = []
        self.reading: TouchReading | None = None
        self.followable_length = math.nan
        self.progress = 0.0
        self.no_contact_since: float | None = None
        self.end_reason: str | None = None
        self.stops: list[dict[str, Any]] = []
        self.rows: dict[str, list] = {
            k: []
            for k in (
                "t",
                "xi_true",
                "xi_estimate",
                "twist",
                "forward_speed_desired",
                "contact_point",
                "arc_progress",
                "path_error",
                "solve_time_s",
                "safety",
            )
        }

    @property
    def done(self) -> bool:
        return self.end_reason is not None

    def on_graph_ready(self, now_ns: int) -> Emits:
        self.t0_ns = now_ns
        return []

    def on_input(self, port: str, message: Any, now_ns: int) -> Emits:
        if port == "joint_state":
            self.joint_state = message
        elif port == "estimate":
            self.estimate = message
        elif port == "applied_twist":
            self.applied = np.asarray(message.twist)
        elif port == "twist":
            self.command = message
            if message.solve_time_s > 0:
                self.solve_times.append(message.solve_time_s)
        elif port == "safety":
            previous = self.safety
            self.safety = message
            if message.mode is SafetyMode.STOPPED and (
                previous is None or previous.mode is not SafetyMode.STOPPED
            ):
                self.stops.append({"t": self._t(message.since_ns), "reason": message.reason.value})
        return []

    def on_timer(self, now_ns: int) -> Emits:
        if self.done or self.t0_ns is None or self.joint_state is None:
            return []
        t = self._t(now_ns)
        js = self.joint_state
        q = js.q + js.q_dot * ((now_ns - js.header.stamp_ns) / 1e9)
        previous = self.reading
        reading = self.reading = self.world.sense(self.kinematics.sensor_pose(q), previous)
        if previous is None:
            self.followable_length = self._followable_length(reading)
        elif reading.contact and previous.contact:
            self.progress += self.world.progress(previous.arc, reading.arc)
        self._record(t, reading)
        self._check_end(t, reading)
        out = [Emit("status", self._status(now_ns, t, reading))]
        if self.done:
            out.append(Emit("report", self.report(now_ns)))
        return out

    def on_request(self, name: str, now_ns: int) -> dict[str, Any]:
        if name != "metrics":
            return super().on_request(name, now_ns)
        if not self.rows["t"]:
            return {"end_reason": "not started", "error": "the run has not started"}
        report = self.report(now_ns)
        return {"end_reason": self.end_reason or "interrupted", "metrics": report.metrics}

    # --- scoring --------------------------------------------------------------------------------

    def _t(self, stamp_ns: int) -> float:
        return (stamp_ns - (self.t0_ns or 0)) / 1e9

    def _followable_length(self, first: TouchReading) -> float:
        """Arc length to cover: a full loop, or up to where the leading column leaves an open contour."""
        contour = self.world.contour
        if contour.closed:
            return contour.length
        k = self.world.model.intrinsics
        lead = (max(k.columns) - k.cx) * k.metres_per_pixel  # the leading column's reach ahead of centre
        start = first.arc if math.isfinite(first.arc) else 0.0
        return max(contour.length - lead - start - 1e-3, 1e-3)

    def _record(self, t: float, reading: TouchReading) -> None:
        rows = self.rows
        estimate = self.estimate
        xi_hat = estimate.x[XI] if estimate is not None and estimate.initialized else np.full(4, np.nan)
        rows["t"].append(t)
        rows["xi_true"].append(reading.xi.copy())
        rows["xi_estimate"].append(np.array(xi_hat, dtype=float))
        rows["twist"].append(self.applied.copy())
        c = self.command
        rows["forward_speed_desired"].append(0.0 if c is None else c.forward_speed_desired)
        rows["solve_time_s"].append(0.0 if c is None else c.solve_time_s)
        rows["contact_point"].append(reading.contact_point.copy())
        rows["arc_progress"].append(self.progress)
        rows["path_error"].append(reading.path_error)
        rows["safety"].append("" if self.safety is None else self.safety.mode.value)

    def _check_end(self, t: float, reading: TouchReading) -> None:
        if reading.contact:
            self.no_contact_since = None
        elif self.no_contact_since is None:
            self.no_contact_since = t
        s = self.safety
        if self.no_contact_since is not None and t - self.no_contact_since >= self.config.contact_loss_s:
            self.end_reason = CONTACT_LOST
        elif self.progress >= self.followable_length:
            self.end_reason = COMPLETED
        elif (
            s is not None
            and s.mode is SafetyMode.STOPPED
            and t - self._t(s.since_ns) >= self.config.max_stop_s
        ):
            self.end_reason = f"safety stop: {s.reason.value if s.reason else 'unknown'}"
        elif t >= self.max_duration_s:
            self.end_reason = TIME_LIMIT

    def series(self) -> dict[str, np.ndarray]:
        rows = self.rows
        return {
            "t": np.asarray(rows["t"], dtype=float),
            "xi_true": np.asarray(rows["xi_true"], dtype=float).reshape(-1, 4),
            "xi_estimate": np.asarray(rows["xi_estimate"], dtype=float).reshape(-1, 4),
            "twist": np.asarray(rows["twist"], dtype=float).reshape(-1, 6),
            "forward_speed_desired": np.asarray(rows["forward_speed_desired"], dtype=float),
            "contact_point": np.asarray(rows["contact_point"], dtype=float).reshape(-1, 3),
            "arc_progress": np.asarray(rows["arc_progress"], dtype=float),
            "path_error": np.asarray(rows["path_error"], dtype=float),
            "solve_time_s": np.asarray(rows["solve_time_s"], dtype=float),
            "safety": np.asarray(rows["safety"], dtype=str),
        }

    def metrics(self) -> TrialMetrics:
        series = self.series()
        in_contact = np.all(np.isfinite(series["xi_true"]), axis=1)
        errors = self.xi_desired - series["xi_true"][in_contact]
        if len(errors) == 0:
            errors = np.full((1, 4), np.nan)
        lost = self.end_reason not in (None, COMPLETED, TIME_LIMIT)
        return trial_metrics(
            times=series["t"][in_contact],
            feature_errors=errors,
            true_delta=series["xi_true"][in_contact][:, 3] if in_contact.any() else np.full(1, np.nan),
            arc_progress=series["arc_progress"],
            covered_length=self.progress,
            path_errors=series["path_error"][in_contact],
            solve_times_s=np.asarray(self.solve_times, dtype=float),
            contour_length=self.followable_length if math.isfinite(self.followable_length) else 1.0,
            contact_lost=lost,
            dt=1.0 / (self.rate_hz or 50.0),
        )

    def report(self, now_ns: int) -> TrialReport:
        metrics = self.metrics().to_json()
        metrics["safety_stops"] = list(self.stops)
        return TrialReport(
            header=self.header(now_ns), end_reason=self.end_reason or "not finished", metrics=metrics
        )

    def _status(self, now_ns: int, t: float, reading: TouchReading) -> RefereeStatus:
        return RefereeStatus(
            header=self.header(now_ns, "base"),
            t_s=t,
            contact=reading.contact,
            xi_true=reading.xi,
            contact_point=reading.contact_point,
            path_error_m=reading.path_error,
            progress_m=self.progress,
            length_m=self.followable_length,
            done=self.done,
            end_reason=self.end_reason,
        )

    def health_state(self) -> ServiceState:
        return ServiceState.READY if self.t0_ns is not None else ServiceState.STARTING

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        return {
            "progress_m": self.progress,
            "length_m": self.followable_length,
            "end_reason": self.end_reason,
        }


def build(graph: GraphConfig, model: TactileModel | None = None) -> RefereeNode:
    sim = graph.require_simulation("the referee")
    scenario = sim.load_scenario()
    world = TouchWorld(scenario.build_object(), model or TactileModel())
    return RefereeNode(graph.referee, world, SensorKinematics(), graph.xi_desired(), scenario.max_duration_s)


def main(graph: GraphConfig) -> None:
    run_node(build(graph), graph.robot, graph.bus, graph.nodes)
