"""estimator: the EKF of section III.C at ``rate_hz`` (50 Hz).

Each tick it propagates the features to now with the sensor twist the newest joint state gives
(``J_C(q) q_dot``: the arm's measured motion, not the commanded one), applies the measurements
that arrived at their capture stamps (out of order is fine; a frame stamped ahead of the clock
waits until the clock passes it, or is dropped if it is more than ``max_future_s`` ahead), and
publishes the estimate with what the safety monitor needs: the newest frame's stamp, the newest
contact's (a frame the EKF's gate rejected does not count: after a run of outliers longer than the
monitor's measurement age the arm stops), the count of frames in a row without a contour.

Inputs: ``measurement`` (ContourMeasurement, segmenter/measurement), ``joint_state`` (JointState,
bridge/joint_state). Output: ``estimate`` (FeatureEstimate).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from pydantic import Field

from shared.estimator import REASON_OUTLIER, EKFConfig, FeatureEKF
from shared.kinematics import Gen3Kinematics
from shared.kinematics_codegen import SensorKinematics
from shared.messages import ContourMeasurement, FeatureEstimate, JointState, ServiceState
from shared.pipeline.config import NodeConfig
from shared.pipeline.node import Emit, Emits, Input, Node, Output
from shared.pipeline.zenoh_executor import run_node
from shared.tactile_model import N_STATES, TactileModel

if TYPE_CHECKING:
    from services.graph import GraphConfig


# Measurements waiting for the next step: while the joint states are stale no step runs, so the
# oldest are dropped past this many (about 4 s of frames at 15 Hz, far older than any the
# delayed update can still use).
MAX_PENDING_MEASUREMENTS = 64


class EstimatorConfig(NodeConfig):
    rate_hz: float = Field(50.0, gt=0.0)
    delayed_update: bool = True  # apply measurements at their capture time (False: at arrival)
    max_future_s: float = Field(0.5, ge=0.0)  # a frame stamped further ahead than this is dropped
    max_joint_state_age_s: float = Field(0.1, gt=0.0)  # older: the arm's motion is unknown, no estimate
    ekf: dict[str, Any] = Field(default_factory=dict)  # EKFConfig fields (noise models, gate)

    def ekf_config(self) -> EKFConfig:
        fields = {k: tuple(v) if isinstance(v, list) else v for k, v in self.ekf.items()}
        return EKFConfig(delayed_update=self.delayed_update, **fields)


class EstimatorNode(Node):
    service = "estimator"
    control_path = True
    inputs: ClassVar[Mapping[str, Input]] = {
        "measurement": Input(ContourMeasurement, "segmenter/measurement", queue=16),
        "joint_state": Input(JointState, "bridge/joint_state", queue=1, newest_only=True),
    }
    outputs: ClassVar[Mapping[str, Output]] = {"estimate": Output(FeatureEstimate)}

    def __init__(
        self, config: EstimatorConfig, model: TactileModel, kinematics: Gen3Kinematics | SensorKinematics
    ) -> None:
        super().__init__(config.rate_hz, config.inputs)
        self.config = config
        self.ekf = FeatureEKF(model, config.ekf_config())
        self.kinematics = kinematics
        self.pending: list[ContourMeasurement] = []
        self.joint_state: JointState | None = None
        self.last_frame_ns: int | None = None
        self.corner: tuple[np.ndarray, int] | None = None  # the newest frame's corner, its stamp
        self.last_contact_ns: int | None = None
        self.missing_frames = 0
        self.frames = 0
        self.dropped_future = 0
        self.dropped_pending = 0  # the oldest waiting measurements, dropped past the bound
        self.init_failures = 0
        self.fault: str | None = None  # latched by an unexpected exception: no estimate again

    def on_input(self, port: str, message: Any, now_ns: int) -> Emits:
        if port == "joint_state":
            self.joint_state = message
        else:
            if len(self.pending) >= MAX_PENDING_MEASUREMENTS:
                del self.pending[0]
                self.dropped_pending += 1
            self.pending.append(message)
        return []

    def on_fault(self, reason: str, now_ns: int) -> Emits:
        # An estimate after a fault could be anything: none at all, so the controller stops
        # (no estimate) within its three periods; the reason stays in health. Only a restart clears it.
        self.fault = reason
        return []

    def on_timer(self, now_ns: int) -> Emits:
        if self.fault is not None:
            return []
        js = self.joint_state
        # Without the arm's motion no estimate is honest: the controller will stop. A joint state
        # stamped ahead of this clock by as much is no fresher (the hosts' clocks disagree).
        if js is None or abs(now_ns - js.header.stamp_ns) / 1e9 > self.config.max_joint_state_age_s:
            if js is not None and js.header.stamp_ns > now_ns:
                self.report_error(
                    "joint states stamped ahead of this clock: are the hosts' clocks synchronised?"
                )
            return []
        t = self.seconds(now_ns)
        nu = self.kinematics.sensor_twist(js.q, js.q_dot)
        if self.ekf.initialized:
            self.ekf.predict(t, nu)
        self._apply_measurements(now_ns, t, nu)
        return [Emit("estimate", self._estimate(now_ns))]

    def _apply_measurements(self, now_ns: int, t: float, nu: np.ndarray) -> None:
        due = [m for m in self.pending if m.header.stamp_ns <= now_ns]
        ahead = [m for m in self.pending if m.header.stamp_ns > now_ns]
        horizon = now_ns + round(self.config.max_future_s * 1e9)
        self.pending = [m for m in ahead if m.header.stamp_ns <= horizon]
        self.dropped_future += len(ahead) - len(self.pending)
        for m in sorted(due, key=lambda m: m.header.stamp_ns):
            self.frames += 1
            stamp = m.header.stamp_ns
            if self.last_frame_ns is None or stamp > self.last_frame_ns:
                self.last_frame_ns = stamp
                # Passed on to the controller (docs/design.md, "Curves and corners").
                self.corner = None if m.corner is None else (np.asarray(m.corner), stamp)
            if not m.contact:
                self.missing_frames += 1
                continue
            self.missing_frames = 0
            y = np.concatenate([m.s1, m.s2])
            capture_t = self.seconds(stamp)
            if not self.ekf.initialized:
                self._contact(stamp)
                try:
                    # The first frame starts the filter at its capture time; it then catches up.
                    self.ekf.initialize(capture_t, y)
                except ValueError as error:
                    self.init_failures += 1
                    self.report_error(f"cannot start from frame {m.header.seq}: {error}")
                    continue
                self.ekf.predict(t, nu)
            # A contour the gate rejects (a distractor, a jump) is no evidence that the estimate
            # holds: only the frames the filter takes keep the safety monitor's contact fresh.
            elif self.ekf.update(capture_t, y).reason != REASON_OUTLIER:
                self._contact(stamp)

    def _contact(self, stamp: int) -> None:
        if self.last_contact_ns is None or stamp > self.last_contact_ns:
            self.last_contact_ns = stamp

    def _estimate(self, now_ns: int) -> FeatureEstimate:
        if self.ekf.initialized:
            x, P = self.ekf.estimate()
            applied = self.ekf.last_update_capture_time
            applied_ns = None if applied is None else self.stamp(applied)
        else:
            x, P, applied_ns = np.full(N_STATES, np.nan), np.full((N_STATES, N_STATES), np.nan), None
        return FeatureEstimate(
            header=self.header(now_ns, "sensor"),
            initialized=self.ekf.initialized,
            x=x,
            P=P,
            last_measurement_stamp_ns=self.last_frame_ns,
            last_contact_stamp_ns=self.last_contact_ns,
            missing_frames=self.missing_frames,
            applied_measurement_stamp_ns=applied_ns,
            curvature=self.ekf.curvature if self.ekf.initialized else 0.0,
            curvature_var=self.ekf.curvature_variance if self.ekf.initialized else 0.0,
            corner=None if self.corner is None else self.corner[0],
            corner_stamp_ns=None if self.corner is None else self.corner[1],
        )

    def health_state(self) -> ServiceState:
        if self.fault is not None:
            return ServiceState.DEGRADED
        return ServiceState.READY if self.joint_state is not None else ServiceState.STARTING

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        counts = self.ekf.counts
        return {
            "initialized": self.ekf.initialized,
            "frames": self.frames,
            "missing_frames": self.missing_frames,
            "dropped_future": self.dropped_future,
            "dropped_pending": self.dropped_pending,
            "pending": len(self.pending),
            "init_failures": self.init_failures,
            "fault": self.fault,
            **{f"updates_{k}": v for k, v in counts.items()},
        }


def build(graph: GraphConfig, model: TactileModel | None = None) -> EstimatorNode:
    return EstimatorNode(graph.estimator, model or TactileModel(), SensorKinematics())


def main(graph: GraphConfig) -> None:
    run_node(build(graph), graph.robot, graph.bus, graph.nodes)
