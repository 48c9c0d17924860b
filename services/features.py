"""features (simulation only): the segmenter's output without images, for feature-level runs.

Stands in for sensor + segmenter: at the measurement rate (the scenario's, 15 Hz) it reads the
touch world's ground truth at the sensor pose that the joint states give (extrapolated to the
capture instant), and corrupts it as a line extractor would (shared/sim/measurement_sim.py: line
offset and rotation, depth errors, by default NNaLF's as measured on rendered frames, worse near a
sharp corner of the contour; the scenario's latency and dropped frames). It publishes on the
segmenter's message type, so the estimator cannot tell; the graph wires the estimator to it.

Input: ``joint_state`` (JointState, bridge/joint_state). Output: ``measurement``
(ContourMeasurement).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np

from shared.estimator import EKFConfig
from shared.kinematics import Gen3Kinematics
from shared.kinematics_codegen import SensorKinematics
from shared.messages import ContourMeasurement, JointState, ServiceState
from shared.pipeline.config import NodeConfig
from shared.pipeline.node import Emit, Emits, Input, Node, Output
from shared.pipeline.zenoh_executor import run_node
from shared.sim.corner_sim import measure_corner
from shared.sim.measurement_sim import FeatureSensorSim, corner_arcs, nearest_corner
from shared.sim.scenarios import MeasurementConfig
from shared.sim.touch_world import TouchReading, TouchWorld, scalar_contour_features
from shared.tactile_model import TactileModel

if TYPE_CHECKING:
    from services.graph import GraphConfig


class FeaturesConfig(NodeConfig):
    """The measurement model is the scenario's ``[measurement]`` table; the rate is its rate.

    ``measurement_model`` overrides the table's ``model``: "measured" (NNaLF's measured errors,
    the default) or "white" (the paper's Table I noise).
    """

    measurement_model: Literal["measured", "white"] | None = None


class FeaturesNode(Node):
    service = "features"
    inputs: ClassVar[Mapping[str, Input]] = {
        "joint_state": Input(JointState, "bridge/joint_state", queue=1, newest_only=True)
    }
    outputs: ClassVar[Mapping[str, Output]] = {"measurement": Output(ContourMeasurement)}

    def __init__(
        self,
        config: FeaturesConfig,
        world: TouchWorld,
        measurement: MeasurementConfig,
        rng: np.random.Generator,
        kinematics: Gen3Kinematics | SensorKinematics,
    ) -> None:
        super().__init__(config.rate_hz or measurement.rate_hz, config.inputs)
        if config.measurement_model is not None:
            measurement = measurement.model_copy(update={"model": config.measurement_model})
        self.world = world
        self.model = world.model
        self.sensor = FeatureSensorSim(measurement, world.model, rng)
        # The measured model's errors depend on how far the nearest sharp corner is (ground truth).
        self.corners = corner_arcs(world.contour)
        # The corner feature's noise draws from a stream of its own (spawned, so the line noise's
        # stream is as it was without corners).
        self.corner_rng = rng.spawn(1)[0]
        self.kinematics = kinematics
        self.joint_state: JointState | None = None
        self.reading: TouchReading | None = None
        # What the EKF assumes of a line extractor, at the simulated noise: the covariance it reports
        # (the measured model's spread away from corners, bias included).
        offset_px, orientation_rad, depth_m = (
            (measurement.position_noise_px, measurement.orientation_noise_rad, measurement.depth_noise_m)
            if self.sensor.errors is None
            else self.sensor.errors.model.covariance_std()
        )
        self.noise = EKFConfig(
            meas_std_offset_px=max(offset_px, 1e-3),
            meas_std_orientation_rad=max(orientation_rad, 1e-6),
            meas_std_z_m=max(depth_m, 1e-9),
        )
        self.frames = 0
        self.dropped = 0

    def on_input(self, port: str, message: Any, now_ns: int) -> Emits:
        self.joint_state = message
        return []

    def on_timer(self, now_ns: int) -> Emits:
        js = self.joint_state
        if js is None:
            return []
        # The sensor moved since the joint state was taken: extrapolate the joints to now.
        q = js.q + js.q_dot * ((now_ns - js.header.stamp_ns) / 1e9)
        self.reading = self.world.sense(self.kinematics.sensor_pose(q), self.reading)
        t = self.seconds(now_ns)
        # Near a corner the errors are the segmenter's there (measured with its corner step:
        # the corner's edges where the depth map shows one, NNaLF's line elsewhere).
        near = nearest_corner(self.reading.arc, self.corners, self.world.contour)
        m = self.sensor.capture(t, self.reading, near)
        corner = measure_corner(self.reading.corner, self.corner_rng)  # the same frame's corner
        self.frames += 1
        if m is None:
            self.dropped += 1
            return []
        if m.contact:
            theta = float(np.arctan2(m.y[4] - m.y[1], m.y[3] - m.y[0]))
            covariance = self.noise.measurement_covariance(self.model, theta)
            s1, s2 = m.y[:3], m.y[3:]
            k = self.model.intrinsics  # E in Python floats: a tenth of a CasADi call
            xi = scalar_contour_features(s1, s2, k.f, k.cx, k.cy)
        else:
            covariance = np.full((6, 6), np.nan)
            s1 = s2 = np.full(3, np.nan)
            xi = np.full(4, np.nan)
        message = ContourMeasurement(
            header=self.header(now_ns, "gelsight"),
            contact=m.contact,
            s1=s1,
            s2=s2,
            xi=xi,
            covariance=covariance,
            method="simulated",
            corner=corner,
            extrapolated=bool(m.contact and self.reading.extrapolated),
        )
        return [Emit("measurement", message, delay_s=m.available_time - t)]

    def health_state(self) -> ServiceState:
        return ServiceState.READY if self.joint_state is not None else ServiceState.STARTING

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        return {
            "frames": self.frames,
            "dropped": self.dropped,
            "missed": self.sensor.misses,
            "model": self.sensor.config.model,
        }


def build(graph: GraphConfig, model: TactileModel | None = None) -> FeaturesNode:
    sim = graph.require_simulation("simulated features")
    scenario = sim.load_scenario()
    world = TouchWorld(scenario.build_object(), model or TactileModel())
    # Its own stream of random numbers, apart from the other simulated devices'.
    rng = np.random.default_rng([sim.seed, sim.trial, 1])
    return FeaturesNode(graph.features, world, scenario.measurement, rng, SensorKinematics())


def main(graph: GraphConfig) -> None:
    run_node(build(graph), graph.robot, graph.bus, graph.nodes)
