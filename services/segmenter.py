"""segmenter: tactile frames in, contour measurements out.

For each frame (always the newest: a frame that arrives while one is being processed replaces the
waiting one) it finds the contour line with ``method`` (NNaLF, section III.C, on the raw RGB; or
one of the classical EaLF, EaEF, CaEF of section IV.C on the normalised depth image), takes the
tactile points s1, s2 on the image columns with their depth Z and the features xi = E(s1, s2), and
publishes them stamped with the frame's capture time, with the covariance of (s1, s2) the
extractor's noise model gives (the paper's Table I NNaLF figures by default, the EKF's line model:
``EKFConfig.measurement_covariance``) and the time the frame took. No contour: ``contact`` False,
NaN arrays. Where the depth map shows a corner of the contour, the measurement carries it, and
s1, s2 come from the corner's edges (docs/design.md, "Curves and corners").

Depth: the frame's own when it has one (the simulated sensor's); otherwise reconstructed from the
RGB against a no-contact ``background`` image with the shipped colour-to-gradient model
(shared/perception/depth_from_rgb.py). Without a background file the first frame received is taken
as the background (which contact-free image the sensor saw is not knowable here); the health
answer says so.

A frame of the wrong size, or an extractor that fails, gives no measurement and an error in the
health answer; the service keeps running. Torch is imported only for NNaLF. A frame goes through
``shared/perception/frame_measure.py``, the code path of ``vbt extract`` too: the same frame and
background give the same contact and features through both. The health answer counts each frame
without a measurement in contact by its reason (``no_measurement_<reason>``: "no_contour",
"no_tactile_points" a line without the tactile points, "wrong_size", "extractor_failed").

Input: ``frame`` (TactileFrame, sensor/frame; queue 1, newest only). Output: ``measurement``
(ContourMeasurement).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import cv2
import numpy as np
from pydantic import Field, model_validator

import shared.perception
from shared.estimator import EKFConfig
from shared.messages import ContourMeasurement, Header, ServiceState, TactileFrame
from shared.perception.depth_from_rgb import ColourGradientModel
from shared.perception.extractors import Extractor, make_extractor
from shared.perception.frame_measure import REASONS, frame_depth, measure_frame
from shared.pipeline.config import NodeConfig
from shared.pipeline.node import Emit, Emits, Input, Node, Output
from shared.pipeline.zenoh_executor import run_node
from shared.tactile_model import TactileModel

COLOUR_MODEL_PATH = Path(shared.perception.__file__).parent / "data" / "colour_to_gradient.npz"
Method = Literal["nnalf", "ealf", "eaef", "caef"]
Features = tuple[np.ndarray, np.ndarray, np.ndarray]
# The health answer's no_measurement_<reason> counters: frame_measure.REASONS' and the service's own.
NO_MEASUREMENT_REASONS = (*REASONS, "wrong_size", "extractor_failed")

if TYPE_CHECKING:
    from services.graph import GraphConfig


class SegmenterConfig(NodeConfig):
    method: Method = "nnalf"
    device: Literal["auto", "cpu", "cuda"] = "auto"  # NNaLF's; auto: CUDA when torch sees one
    # NNaLF's inference: auto = ONNX Runtime on the CPU (shared/perception/nnalf_onnx.py), torch on CUDA;
    # precision "int8" is ONNX Runtime's quantized network, auto: int8 on ONNX Runtime, fp32 on torch
    backend: Literal["auto", "torch", "onnxruntime"] = "auto"
    precision: Literal["auto", "fp32", "int8"] = "auto"
    threads: int | None = Field(None, ge=1, le=256)  # torch's (NNaLF) and OpenCV's threads; None: as they are
    # NNaLF's checkpoint: a shipped one by name ("nnalf") or a file (None: "nnalf")
    weights: str | None = None
    background: str | None = None  # a no-contact PNG, for depth from RGB when frames carry no depth
    # The measurement noise the covariance reports: the paper's Table I NNaLF figures.
    position_noise_px: float = Field(10.4, gt=0.0)
    orientation_noise_rad: float = Field(0.034, gt=0.0)
    depth_noise_m: float = Field(5e-5, gt=0.0)
    # Measure the contour's corners in the depth map, and at one take s1, s2 from its edges
    # (docs/design.md, "Curves and corners"); false: the extractor's line alone, as the paper.
    corners: bool = True

    @model_validator(mode="after")
    def _nnalf_only(self) -> SegmenterConfig:
        if self.method != "nnalf" and self.weights is not None:
            raise ValueError(f"segmenter.weights are NNaLF's, but method = {self.method!r}")
        if self.method != "nnalf" and (self.backend != "auto" or self.precision not in ("auto", "fp32")):
            raise ValueError(f"segmenter.backend and precision are NNaLF's, but method = {self.method!r}")
        if self.method != "nnalf" and self.device == "cuda":
            raise ValueError(f"device 'cuda' is NNaLF's; the classical {self.method!r} runs on the CPU")
        return self

    def noise_model(self) -> EKFConfig:
        """The line extractor's noise model the covariance comes from."""
        return EKFConfig(
            meas_std_offset_px=self.position_noise_px,
            meas_std_orientation_rad=self.orientation_noise_rad,
            meas_std_z_m=self.depth_noise_m,
        )


class SegmenterNode(Node):
    service = "segmenter"
    inputs: ClassVar[Mapping[str, Input]] = {
        "frame": Input(TactileFrame, "sensor/frame", queue=1, newest_only=True)
    }
    outputs: ClassVar[Mapping[str, Output]] = {"measurement": Output(ContourMeasurement)}

    def input_max_bytes(self, port: str) -> int:
        # A frame of the sensor's declared size (RGB and depth), and its header: nothing larger.
        k = self.model.intrinsics
        return int(k.width) * int(k.height) * (3 + 4) + 4096

    def __init__(
        self,
        config: SegmenterConfig,
        extractor: Extractor,
        model: TactileModel,
        colour_model: ColourGradientModel,
        background: np.ndarray | None = None,
        device: str = "cpu",
    ) -> None:
        super().__init__(None, config.inputs)
        self.config = config
        self.extractor = extractor
        self.on_rgb = getattr(extractor, "input_kind", "depth") == "rgb"
        self.model = model
        self.noise = config.noise_model()
        self.colour_model = colour_model
        self.background = background
        self.background_source = "file" if background is not None else "none (frames with depth need none)"
        self.device = device
        self.frames = 0
        self.measurements = 0
        self.contacts = 0
        self.rejected = 0
        self.failures = 0
        # Frames without a measurement in contact, by reason (NO_MEASUREMENT_REASONS).
        self.no_measurement: dict[str, int] = {}
        self.last_failed = False
        self.processing_time_s: float | None = None

    def on_start(self, now_ns: int) -> Emits:
        # A few runs of the whole path on a flat frame before the service says it is ready: the
        # first inferences of a traced network are slow (seen: 0.6 s for the second one), and a
        # slow first frame after a restart would look like a stalled segmenter.
        k = self.model.intrinsics
        flat_rgb = np.full((k.height, k.width, 3), 128, np.uint8)
        flat_depth = np.full((k.height, k.width), k.z_rest, np.float32)
        try:
            for _ in range(3):
                self._features(flat_rgb, flat_depth)
        except Exception as error:  # a broken extractor fails on real frames too, and says so there
            self.report_error(f"warm-up: {self.config.method} failed: {type(error).__name__}: {error}")
        return []

    def on_input(self, port: str, message: Any, now_ns: int) -> Emits:
        frame: TactileFrame = message
        self.frames += 1
        k = self.model.intrinsics
        h, w = frame.rgb.shape[:2]
        self.last_failed = True
        if (w, h) != (k.width, k.height):
            self.rejected += 1
            self._count("wrong_size")
            self.report_error(
                f"frame {frame.header.seq} is {w} x {h} px, not the sensor's {k.width} x {k.height}"
            )
            return []
        start = time.perf_counter()
        try:
            depth = self._depth(frame)
            result = measure_frame(frame.rgb, depth, self.extractor, self.model, self.config.corners)
            elapsed = time.perf_counter() - start
            measurement = self._measurement(
                frame.header, result.features, elapsed, result.corner, result.extrapolated
            )
        except Exception as error:  # any extractor failure: this frame has no measurement, the next may
            self.failures += 1
            self._count("extractor_failed")
            problem = f"{type(error).__name__}: {error}"
            self.report_error(f"frame {frame.header.seq}: {self.config.method} failed: {problem}")
            return []
        self.last_failed = False
        if result.reason is not None:
            self._count(result.reason)
        self.processing_time_s = elapsed
        self.measurements += 1
        self.contacts += int(measurement.contact)
        return [Emit("measurement", measurement)]

    def _count(self, reason: str) -> None:
        self.no_measurement[reason] = self.no_measurement.get(reason, 0) + 1

    def _depth(self, frame: TactileFrame) -> np.ndarray:
        if frame.depth_m is None and self.background is None:
            self.background = np.array(frame.rgb)
            name = frame.source or f"seq {frame.header.seq}"
            self.background_source = f"the first frame ({name}), assumed without contact"
        return frame_depth(frame.rgb, frame.depth_m, self.background, self.colour_model, self.model)

    def _features(self, rgb: np.ndarray, depth_m: np.ndarray) -> Features | None:
        """The extractor's features alone (no corner), as the warm-up runs them."""
        return measure_frame(rgb, depth_m, self.extractor, self.model, corners=False).features

    def _measurement(
        self,
        frame: Header,
        found: Features | None,
        elapsed_s: float,
        corner: np.ndarray | None = None,
        extrapolated: bool = False,
    ) -> ContourMeasurement:
        header = Header(stamp_ns=frame.stamp_ns, frame_id=frame.frame_id or "gelsight")
        if found is None:
            nan3 = np.full(3, np.nan)
            s1, s2, xi, covariance = nan3, nan3, np.full(4, np.nan), np.full((6, 6), np.nan)
        else:
            s1, s2, xi = found
            # The covariance at the measured line's angle in the image.
            theta = math.atan2(s2[1] - s1[1], s2[0] - s1[0])
            covariance = self.noise.measurement_covariance(self.model, theta)
        return ContourMeasurement(
            header=header,
            contact=found is not None,
            s1=s1,
            s2=s2,
            xi=xi,
            covariance=covariance,
            processing_time_s=min(elapsed_s, 60.0),
            method=self.config.method,
            corner=corner,
            extrapolated=extrapolated and found is not None,
        )

    def health_state(self) -> ServiceState:
        if self.frames == 0:
            return ServiceState.STARTING
        return ServiceState.DEGRADED if self.last_failed else ServiceState.READY

    def health_details(self) -> dict[str, float | int | str | bool | None]:
        return {
            "method": self.config.method,
            "device": self.device,
            "frames": self.frames,
            "measurements": self.measurements,
            "contacts": self.contacts,
            "rejected": self.rejected,
            "failures": self.failures,
            **{f"no_measurement_{k}": self.no_measurement.get(k, 0) for k in NO_MEASUREMENT_REASONS},
            "processing_ms": None
            if self.processing_time_s is None
            else round(1e3 * self.processing_time_s, 2),
            "background": self.background_source,
        }


def load_background(path: str | Path, model: TactileModel) -> np.ndarray:
    """A no-contact image (RGB uint8) of the sensor's size from a PNG; ValueError otherwise."""
    p = Path(path).expanduser()
    bgr = cv2.imread(str(p), cv2.IMREAD_COLOR) if p.is_file() else None
    if bgr is None:
        raise ValueError(f"segmenter.background: {p} is not a readable PNG or JPEG image")
    k = model.intrinsics
    if bgr.shape[:2] != (k.height, k.width):
        h, w = bgr.shape[:2]
        raise ValueError(
            f"segmenter.background: {p} is {w} x {h} px, not the sensor's {k.width} x {k.height}"
        )
    return np.ascontiguousarray(bgr[..., ::-1])


def build_segmenter(config: SegmenterConfig, model: TactileModel) -> SegmenterNode:
    """The segmenter node: the extractor ``config.method`` names (NNaLF's checkpoint loaded, on
    its device), the colour model for depth from RGB and the background, if given."""
    if config.threads is not None:
        cv2.setNumThreads(config.threads)
    device = "cpu"
    if config.method == "nnalf":
        try:  # torch is imported here, by the registry: only a process that runs NNaLF loads it
            nnalf: Any = make_extractor(
                "nnalf",
                weights=config.weights,
                threads=config.threads,
                device=config.device,
                backend=config.backend,
                precision=config.precision,
            )
        except ValueError:
            raise
        except Exception as error:  # torch's loaders raise many types for a file that is no checkpoint
            where = config.weights or "the shipped weights"
            first = (str(error).splitlines() or [""])[0][:120]  # torch's texts run to many lines
            raise ValueError(
                f"segmenter.weights: cannot load {where}: {type(error).__name__}: {first}"
            ) from None
        extractor: Extractor = nnalf
        device = str(nnalf.segmenter.device)
        if nnalf.segmenter.backend != "torch":
            device += f" ({nnalf.segmenter.backend}, {nnalf.segmenter.precision})"
    else:
        extractor = make_extractor(config.method)
    background = None if config.background is None else load_background(config.background, model)
    colour_model = ColourGradientModel.load(COLOUR_MODEL_PATH)
    return SegmenterNode(config, extractor, model, colour_model, background, device)


def main(graph: GraphConfig) -> None:
    run_node(build_segmenter(graph.segmenter, TactileModel()), graph.robot, graph.bus, graph.nodes)
