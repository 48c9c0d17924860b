"""sensor: the tactile camera's frames, at its frame rate.

On each tick (``rate_hz``, the GelSight Mini's 15 Hz) it reads the camera and publishes the frame,
stamped with its capture time. The camera is one of ``source``:

- ``"sim"``: the simulated GelSight (shared/sim/camera.py), which renders the scenario's object at
  the sensor pose the arm's joint states give (so it listens to them);
- ``"folder:DIR"``: the PNG and JPEG files of a folder, in name order (shared/devices/camera.py);
- ``"video:FILE"``: the frames of a video file.

Recordings loop when ``loop`` (the default). A tick without a frame (no joint state yet, the end
of a recording, an unreadable file, a failed render) publishes nothing and counts as a miss; its
reason goes to the health answer.

Input: ``joint_state`` (JointState, bridge/joint_state; the newest only). Output: ``frame``
(TactileFrame, a FRAME stream: dropped rather than queued for a slow subscriber).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from pydantic import Field, field_validator

from shared.devices.camera import FolderCamera, TactileCamera, VideoCamera
from shared.messages import Header, JointState, ServiceState, TactileFrame
from shared.pipeline.config import NodeConfig
from shared.pipeline.node import Emit, Emits, Input, Node, Output, StreamKind

if TYPE_CHECKING:  # this module imports the simulator only when a simulated camera is asked for
    from services.graph import GraphConfig
    from shared.sim.scenarios import Scenario

SOURCE_KINDS = ("sim", "folder", "video")
FRAME_ID = "gelsight"


def parse_source(source: str) -> tuple[str, str]:
    """("sim", "") or ("folder", DIR) or ("video", FILE) from a ``source`` setting; ValueError."""
    kind, _, where = source.partition(":")
    kind = kind.strip().lower()
    if kind == "sim" and not where:
        return "sim", ""
    if kind in ("folder", "video") and where.strip():
        return kind, where.strip()
    raise ValueError(f"sensor.source must be 'sim', 'folder:DIR' or 'video:FILE', got {source!r}")


class SensorConfig(NodeConfig):
    source: str = "sim"  # sim | folder:DIR | video:FILE
    rate_hz: float = Field(15.0, gt=0.0, le=1000.0)
    loop: bool = True  # a recording starts again at its end
    # OpenCV's threads for the simulated camera's rendering (process-wide; None: OpenCV's default).
    # One on a small machine: a render split over cores that the other services use stalls.
    threads: int | None = Field(None, ge=1, le=64)

    @field_validator("source")
    @classmethod
    def _source(cls, value: str) -> str:
        parse_source(value)
        return value


class SensorNode(Node):
    service = "sensor"
    inputs: ClassVar[Mapping[str, Input]] = {
        "joint_state": Input(JointState, "bridge/joint_state", queue=1, newest_only=True, required=False)
    }
    outputs: ClassVar[Mapping[str, Output]] = {"frame": Output(TactileFrame, StreamKind.FRAME)}

    def __init__(self, config: SensorConfig, camera: TactileCamera) -> None:
        super().__init__(config.rate_hz, config.inputs)
        self.config = config
        self.camera = camera
        self.frames = 0
        self.misses = 0
        self.last_read_failed = False

    def on_start(self, now_ns: int) -> Emits:
        self.camera.connect()  # a missing folder or video stops the service here, with the reason
        return []

    def on_input(self, port: str, message: Any, now_ns: int) -> Emits:
        self.camera.on_joint_state(message)
        return []

    def on_timer(self, now_ns: int) -> Emits:
        try:
            frame = self.camera.read(now_ns)
            message = None
            if frame is not None:
                message = TactileFrame(
                    header=Header(stamp_ns=frame.stamp_ns, frame_id=FRAME_ID),
                    rgb=frame.rgb,
                    depth_m=None if frame.depth_m is None else frame.depth_m.astype(np.float32, copy=False),
                    source=frame.source[-256:],
                )
        except Exception as error:  # a device's failure (a render, a decoder) must not stop the service
            frame = message = None
            self.report_error(f"reading the camera failed: {type(error).__name__}: {error}")
        for warning in self.camera.pop_warnings():
            self.report_error(warning)
        self.last_read_failed = message is None
        if message is None:
            self.misses += 1
            return []
        self.frames += 1
        return [Emit("frame", message)]

    def close(self) -> None:
        self.camera.disconnect()

    def health_state(self) -> ServiceState:
        if self.frames == 0:
            return ServiceState.STARTING
        return ServiceState.DEGRADED if self.last_read_failed else ServiceState.READY

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        return {"source": self.config.source, "frames": self.frames, "misses": self.misses}


def build_sensor(config: SensorConfig, scenario: Scenario | None, seed: int, trial: int) -> SensorNode:
    """The sensor node with the camera ``config.source`` names. The simulated one renders the
    scenario's object, its camera noise seeded by (seed, trial)."""
    kind, where = parse_source(config.source)
    if config.threads is not None:
        import cv2

        cv2.setNumThreads(config.threads)
    camera: TactileCamera
    if kind == "sim":
        if scenario is None:
            raise ValueError("sensor.source = 'sim' renders the scenario's object: give a scenario")
        from shared.sim.camera import SimulatedGelSight  # the simulator only where it is asked for

        # Its own stream of random numbers, apart from the other simulated devices'.
        rng = np.random.default_rng([seed, trial, 3])  # 1: features, 2: the executor's links
        camera = SimulatedGelSight.for_object(scenario.build_object(), rng)
    elif kind == "folder":
        camera = FolderCamera(where, loop=config.loop)
    else:
        camera = VideoCamera(where, loop=config.loop)
    return SensorNode(config, camera)


def build(graph: GraphConfig) -> SensorNode:
    sim = graph.simulation
    trial, seed = (sim.trial, sim.seed) if sim is not None else (1, 0)
    return build_sensor(graph.sensor, graph.scenario(), seed, trial)


def main(graph: GraphConfig) -> None:
    from shared.pipeline.zenoh_executor import run_node

    run_node(build(graph), graph.robot, graph.bus, graph.nodes)
