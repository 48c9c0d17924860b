"""sensor: the tactile camera's frames, at its frame rate.

On each tick (``rate_hz``, the GelSight Mini's 15 Hz) it reads the camera and publishes the frame,
stamped with its capture time. The camera is one of ``source``:

- ``"sim"``: the simulated GelSight (shared/sim/camera.py), which renders the scenario's object at
  the sensor pose the arm's joint states give (so it listens to them);
- ``"folder:DIR"``: the PNG and JPEG files of a folder, in name order (shared/devices/camera.py);
  a ``background.png`` there is the no-contact background, not a frame;
- ``"video:FILE"``: the frames of a video file;
- ``"gelsight"`` or ``"gelsight:NAME"``: a real GelSight Mini (shared/devices/gelsight.py), found
  by its video device's name (NAME, else ``[sensor.gelsight] name``), with the stream format,
  the crop, the stall timeout and the background of ``[sensor.gelsight]``.

Recordings loop when ``loop`` (the default). A tick without a frame (no joint state yet, the end
of a recording, an unreadable file, a failed render) publishes nothing and counts as a miss; its
reason goes to the health answer. A live camera (the GelSight Mini) delivers at its own rate: a
tick without a new frame is a wait; one that is absent or stalled publishes nothing (never a
stale frame: the controller's safety monitor stops the arm on its own stale-measurement rules)
and the health is DEGRADED with the reason, until the camera is back. A camera error never ends
the service: it is reported and the camera looked for again.

Depth: a frame without one (every real camera's) gets it from its RGB against the camera's
no-contact background (a folder's ``background.png``, the GelSight's captured or loaded one)
with the colour-to-gradient model (shared/perception/depth_from_rgb.py; ``colour_model``, else
the shipped one, which was fitted on the renderer's presses, not on a real sensor), when
``depth_from_rgb``. Without a background the frame goes without depth (the segmenter then
makes its own).

Input: ``joint_state`` (JointState, bridge/joint_state; the newest only). Output: ``frame``
(TactileFrame, a FRAME stream: dropped rather than queued for a slow subscriber).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import cv2
import numpy as np
from pydantic import Field, field_validator, model_validator

import shared.perception
from shared.devices.camera import FRAME_SIZE, FolderCamera, TactileCamera, VideoCamera
from shared.devices.gelsight import DEFAULT_NAME, Border, GelSightMini, StreamFormat
from shared.messages import Header, JointState, ServiceState, TactileFrame
from shared.perception.depth_from_rgb import ColourGradientModel, depth_from_rgb
from shared.pipeline.config import NodeConfig, Strict
from shared.pipeline.node import Emit, Emits, Input, Node, Output, StreamKind
from shared.pipeline.zenoh_executor import run_node
from shared.sim.camera import SimulatedGelSight

if TYPE_CHECKING:  # this module imports the simulator only when a simulated camera is asked for
    from services.graph import GraphConfig
    from shared.sim.scenarios import Scenario

SOURCE_KINDS = ("sim", "folder", "video", "gelsight")
FRAME_ID = "gelsight"
COLOUR_MODEL_PATH = Path(shared.perception.__file__).parent / "data" / "colour_to_gradient.npz"
SAVED_BACKGROUND = "gelsight-background.png"  # beside the recording, with save_background


def parse_source(source: str) -> tuple[str, str]:
    """("sim", ""), ("folder", DIR), ("video", FILE) or ("gelsight", NAME or "") from a
    ``source`` setting; ValueError."""
    kind, colon, where = source.partition(":")
    kind = kind.strip().lower()
    if kind == "sim" and not colon:
        return "sim", ""
    if kind in ("folder", "video") and where.strip():
        return kind, where.strip()
    if kind == "gelsight" and (not colon or where.strip()):
        return "gelsight", where.strip()
    raise ValueError(
        "sensor.source must be 'sim', 'folder:DIR' or 'video:FILE' (or 'gelsight', 'gelsight:NAME' "
        f"for a GelSight Mini found by its video device's name), got {source!r}"
    )


def command_line_source(source: str) -> str:
    """A ``--source`` for the graph: checked (ValueError, in the command line's words), a folder's or
    video's path made absolute, since the services may not share this working directory's
    meaning of a relative one (they read the graph from the run's folder)."""
    try:
        kind, where = parse_source(source)
    except ValueError as error:
        raise ValueError(f"--source: {str(error).removeprefix('sensor.source must be ')}") from None
    if kind in ("folder", "video"):
        return f"{kind}:{Path(where).expanduser().resolve()}"
    return source.strip()


class GelSightConfig(Strict):
    """``[sensor.gelsight]``: the real GelSight Mini (shared/devices/gelsight.py)."""

    name: str = Field(DEFAULT_NAME, min_length=1)  # what /sys/class/video4linux/videoN/name contains
    fourcc: str = "MJPG"  # the stream asked for: format, size [px], rate [Hz]
    width: int = Field(3280, ge=1, le=16384)
    height: int = Field(2464, ge=1, le=16384)
    fps: float = Field(25.0, gt=0.0, le=1000.0)
    border_fraction: float = Field(0.15, ge=0.0, lt=0.5)  # cut off each side before the resize
    border_px: int | None = Field(None, ge=0)  # instead: this many camera pixels per side
    stall_timeout_s: float = Field(1.0, gt=0.0, le=60.0)  # no new frame for longer: stalled
    retry_interval_s: float = Field(1.0, gt=0.0, le=60.0)  # how often an absent camera is looked for
    background: str | None = None  # a no-contact PNG (320 x 240); None: captured at start-up
    background_frames: int = Field(10, ge=1, le=1000)  # averaged for the captured background
    save_background: bool = False  # write the captured background beside the recording

    @field_validator("fourcc")
    @classmethod
    def _fourcc(cls, value: str) -> str:
        if len(value) != 4 or not value.isascii() or not value.isprintable():
            raise ValueError(f"a FOURCC is four ASCII characters (MJPG, YUYV), got {value!r}")
        return value

    @model_validator(mode="after")
    def _border(self) -> GelSightConfig:
        if self.border_px is not None and not 2 * self.border_px < min(self.width, self.height):
            raise ValueError(
                f"border_px {self.border_px} leaves nothing of a {self.width} x {self.height} px frame"
            )
        return self


class SensorConfig(NodeConfig):
    source: str = "sim"  # sim | folder:DIR | video:FILE | gelsight | gelsight:NAME
    rate_hz: float = Field(15.0, gt=0.0, le=1000.0)
    loop: bool = True  # a recording starts again at its end
    # OpenCV's threads for the simulated camera's rendering (process-wide; None: OpenCV's default).
    # One on a small machine: a render split over cores that the other services use stalls.
    threads: int | None = Field(None, ge=1, le=64)
    depth_from_rgb: bool = True  # a frame without depth gets it from RGB, where a background is known
    colour_model: str | None = None  # the colour-to-gradient model (.npz); None: the shipped one
    gelsight: GelSightConfig = GelSightConfig()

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

    def __init__(
        self,
        config: SensorConfig,
        camera: TactileCamera,
        colour_model: ColourGradientModel | None = None,
        background_out: Path | None = None,
    ) -> None:
        super().__init__(config.rate_hz, config.inputs)
        self.config = config
        self.camera = camera
        self.colour_model = colour_model if config.depth_from_rgb else None
        self.background_out = background_out  # where a captured background is saved (None: not)
        self.frames = 0
        self.misses = 0
        self.waits = 0  # ticks a live camera had no new frame yet (it runs at its own rate)
        self.depth_failures = 0
        self.last_read_failed = False
        self.problem: str | None = None  # why the camera gives no frame now (a live camera's)
        self._background_saved = False

    def on_start(self, now_ns: int) -> Emits:
        # A missing folder or video stops the service here, with the reason; a GelSight Mini
        # that is absent does not (it is looked for again, and the health says so).
        self.camera.connect()
        self._check_camera()
        return []

    def on_input(self, port: str, message: Any, now_ns: int) -> Emits:
        self.camera.on_joint_state(message)
        return []

    def on_timer(self, now_ns: int) -> Emits:
        raised = False
        try:
            frame = self.camera.read(now_ns)
            message = None
            if frame is not None:
                depth_m = frame.depth_m if frame.depth_m is not None else self._depth(frame.rgb)
                message = TactileFrame(
                    header=Header(stamp_ns=frame.stamp_ns, frame_id=FRAME_ID),
                    rgb=frame.rgb,
                    depth_m=None if depth_m is None else depth_m.astype(np.float32, copy=False),
                    source=frame.source[-256:],
                )
        except Exception as error:  # a device's failure (a render, a decoder) must not stop the service
            frame = message = None
            raised = True
            self.report_error(f"reading the camera failed: {type(error).__name__}: {error}")
        for warning in self.camera.pop_warnings():
            self.report_error(warning)
        self._check_camera()
        if message is None:
            # A live camera with nothing new yet is waiting, not failing.
            waiting = self.camera.live and self.problem is None and not raised
            self.last_read_failed = not waiting
            if waiting:
                self.waits += 1
            else:
                self.misses += 1
            return []
        self.last_read_failed = False
        self.frames += 1
        return [Emit("frame", message)]

    def _depth(self, rgb: np.ndarray) -> np.ndarray | None:
        """Depth [m] from the RGB against the camera's background, where both are known."""
        background = self.camera.background
        if self.colour_model is None or background is None:
            return None
        try:
            return depth_from_rgb(rgb, background, self.colour_model)
        except Exception as error:  # a frame without depth is still a frame: the segmenter makes its own
            self.depth_failures += 1
            self.report_error(f"depth from RGB failed: {type(error).__name__}: {error}")
            return None

    def _check_camera(self) -> None:
        """The camera's problem, reported once when it starts or changes kind (a stall's age
        changes every tick); the captured background saved once, if asked."""
        problem = self.camera.problem()
        if problem is not None and (self.problem is None or _kind(problem) != _kind(self.problem)):
            self.report_error(problem)
        self.problem = problem
        if (
            self.background_out is not None
            and not self._background_saved
            and self.camera.background is not None
        ):
            self._background_saved = True
            self._save_background(self.background_out)

    def _save_background(self, path: Path) -> None:
        assert self.camera.background is not None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(path), np.ascontiguousarray(self.camera.background[..., ::-1])):
                raise OSError("OpenCV could not write it")
        except OSError as error:
            self.report_error(f"saving the background to {path} failed: {error}")

    def close(self) -> None:
        self.camera.disconnect()

    def health_state(self) -> ServiceState:
        if self.problem is not None:
            return ServiceState.DEGRADED  # absent or stalled: running, and saying why
        if self.frames == 0:
            return ServiceState.STARTING
        return ServiceState.DEGRADED if self.last_read_failed else ServiceState.READY

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        details: dict[str, float | int | str | bool | None] = {
            "source": self.config.source,
            "frames": self.frames,
            "misses": self.misses,
        }
        if self.camera.live:
            details.update(waits=self.waits, problem=self.problem)
        if self.camera.background is not None or self.camera.live:
            details.update(depth_from_rgb=self.colour_model is not None, depth_failures=self.depth_failures)
        details.update(self.camera.details())
        return details


def _kind(problem: str) -> str:
    return problem.partition(":")[0]


def load_background(path: str | Path, what: str = "sensor.gelsight.background") -> np.ndarray:
    """A no-contact image (RGB uint8, 320 x 240) from a PNG or JPEG; ValueError naming ``what``."""
    p = Path(path).expanduser()
    bgr = cv2.imread(str(p), cv2.IMREAD_COLOR) if p.is_file() else None
    if bgr is None:
        raise ValueError(f"{what}: {p} is not a readable PNG or JPEG image")
    if (bgr.shape[1], bgr.shape[0]) != FRAME_SIZE:
        h, w = bgr.shape[:2]
        raise ValueError(f"{what}: {p} is {w} x {h} px, not the sensor's {FRAME_SIZE[0]} x {FRAME_SIZE[1]}")
    return np.ascontiguousarray(bgr[..., ::-1])


def load_colour_model(path: str | None) -> ColourGradientModel:
    """The colour-to-gradient model for depth from RGB: ``path``, or the shipped one; ValueError."""
    p = Path(path).expanduser() if path is not None else COLOUR_MODEL_PATH
    what = "sensor.colour_model" if path is not None else "the shipped colour model"
    if not p.is_file():
        raise ValueError(
            f"{what}: {p}: no such file (a colour-to-gradient model, .npz, as "
            "ColourGradientModel.save writes; or leave colour_model out for the shipped one)"
        )
    try:
        return ColourGradientModel.load(p)
    except Exception as error:  # numpy's loaders raise many types for a file that is no model
        raise ValueError(f"{what}: cannot load {p}: {type(error).__name__}: {error}") from None


def make_gelsight(config: GelSightConfig, name: str = "", **devices: Any) -> GelSightMini:
    """The GelSight Mini of ``[sensor.gelsight]`` (``name``: the source's, which wins); ``devices``:
    the device layer and clock to use instead of the real ones (a fake's, in tests)."""
    background = None if config.background is None else load_background(config.background)
    camera = GelSightMini(
        name=name or config.name,
        stream=StreamFormat(config.fourcc, config.width, config.height, config.fps),
        border=Border(config.border_fraction, config.border_px),
        stall_timeout_s=config.stall_timeout_s,
        retry_interval_s=config.retry_interval_s,
        background=background,
        background_frames=config.background_frames,
        **devices,
    )
    if config.background is not None:
        camera.background_source = f"file {config.background}"
    return camera


def build_sensor(
    config: SensorConfig,
    scenario: Scenario | None,
    seed: int,
    trial: int,
    recording_dir: str | Path | None = None,
    gelsight_devices: Mapping[str, Any] | None = None,
) -> SensorNode:
    """The sensor node with the camera ``config.source`` names. The simulated one renders the
    scenario's object, its camera noise seeded by (seed, trial). ``recording_dir``: where a
    captured GelSight background is saved, if ``save_background``; ``gelsight_devices``: the
    GelSight's device layer and clock instead of the real ones (a fake's; see make_gelsight)."""
    kind, where = parse_source(config.source)
    if config.threads is not None:
        cv2.setNumThreads(config.threads)
    camera: TactileCamera
    background_out = None
    if kind == "sim":
        if scenario is None:
            raise ValueError("sensor.source = 'sim' renders the scenario's object: give a scenario")

        # Its own stream of random numbers, apart from the other simulated devices'.
        rng = np.random.default_rng([seed, trial, 3])  # 1: features, 2: the executor's links
        camera = SimulatedGelSight.for_object(scenario.build_object(), rng)
    elif kind == "folder":
        camera = FolderCamera(where, loop=config.loop)
    elif kind == "video":
        camera = VideoCamera(where, loop=config.loop)
    else:
        camera = make_gelsight(config.gelsight, where, **(gelsight_devices or {}))
        if (
            config.gelsight.save_background
            and config.gelsight.background is None
            and recording_dir is not None
        ):
            background_out = Path(recording_dir) / SAVED_BACKGROUND
    colour_model = None
    if kind != "sim" and config.depth_from_rgb:
        colour_model = load_colour_model(config.colour_model)
    return SensorNode(config, camera, colour_model, background_out)


def build(graph: GraphConfig) -> SensorNode:
    sim = graph.simulation
    trial, seed = (sim.trial, sim.seed) if sim is not None else (1, 0)
    recording_dir = graph.logger.out_dir if "logger" in graph.nodes else None
    return build_sensor(graph.sensor, graph.scenario(), seed, trial, recording_dir)


def main(graph: GraphConfig) -> None:
    run_node(build(graph), graph.robot, graph.bus, graph.nodes)
