"""The NNaLF extractor: a trained segmenter (torch, or ONNX Runtime) on the RGB frame, then the
weighted line fit of :mod:`shared.perception.nnalf`, and the registry's factory that builds it.

The network, its weights and the line fit are in :mod:`shared.perception.nnalf`; the ONNX Runtime
segmenter in :mod:`shared.perception.nnalf_onnx`. This module imports both (and so torch): the
extractors' registry imports it only when NNaLF is asked for.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import torch

from shared.perception.lines import ContourLine, line_to_features
from shared.perception.nnalf import (
    JOIN_GAP_PX,
    Backend,
    Device,
    InferenceMode,
    MemoryLayout,
    Precision,
    UNetPlusPlus,
    Weighting,
    _memory_format,
    check_rgb,
    line_from_probability,
    load_segmenter,
    resize_rgb,
    resolve_device,
    resolve_weights,
    to_tensor,
)
from shared.perception.nnalf_onnx import OnnxSegmenter
from shared.tactile_model import TactileModel


class Segmenter:
    """Runs a trained :class:`UNetPlusPlus` on sensor frames: RGB in, probabilities out.

    ``mode="trace"`` (default) runs a ``torch.jit.trace`` of the model, frozen (batch norms folded
    into the convolutions) for the configured input size; ``"eager"`` the module itself. Both
    under ``torch.inference_mode``, with weights and activations in ``layout`` memory
    (channels_last by default: NHWC, faster on the CPU; "contiguous" is NCHW, the same numbers);
    ``precision="bf16"`` (eager only) runs the network (not its fp32 input normalisation) under
    autocast to bfloat16. ``device`` (see :func:`resolve_device`): where the weights live, the
    input tensors go and the trace is made; the probabilities come back to the CPU.
    """

    backend = "torch"

    def __init__(
        self,
        model: UNetPlusPlus,
        mode: InferenceMode = "trace",
        precision: Precision = "fp32",
        layout: MemoryLayout = "channels_last",
        device: Device = "cpu",
    ) -> None:
        if mode not in ("eager", "trace"):
            raise ValueError(f"mode must be 'eager' or 'trace', got {mode!r}")
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {precision!r}")
        if mode == "trace" and precision == "bf16":
            # torch 2.13 on the CPU: tracing under autocast never returns (seen here), and bf16
            # saves nothing at these sizes anyway (the run is op overhead, not arithmetic).
            raise ValueError("precision 'bf16' needs mode 'eager' (a bf16 trace is not supported)")
        memory_format = _memory_format(layout)
        self.device = resolve_device(device)
        self.config = model.config
        self.mode = mode
        self.precision = precision
        self.layout = layout
        model = model.eval().to(device=self.device, memory_format=memory_format)  # type: ignore[call-overload]
        self._module: Any = model
        if mode == "trace":
            w, h = self.config.input_size
            example = torch.zeros(1, 3, h, w, device=self.device).contiguous(memory_format=memory_format)
            with torch.no_grad(), warnings.catch_warnings():
                # torch 2.13 marks TorchScript deprecated (for torch.compile, which needs a C++
                # toolchain and minutes at start-up); the pinned version traces and freezes fine.
                warnings.simplefilter("ignore", DeprecationWarning)
                traced = torch.jit.trace(model, example, check_trace=False)
                self._module = torch.jit.freeze(traced.eval())
            with torch.inference_mode():
                for _ in range(2):  # the profiling executor optimises on the first runs
                    self._module(example)

    def _autocast(self) -> torch.autocast:
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16")

    def probabilities(self, rgb: np.ndarray) -> np.ndarray:
        """Contact probabilities (h, w) float32 at the input size of one RGB frame."""
        small = resize_rgb(rgb, self.config.input_size)
        with torch.inference_mode(), self._autocast():
            logits = self._module(to_tensor(small, self.layout).to(self.device))
        return torch.sigmoid(logits[0, 0].float()).cpu().numpy()


@dataclass
class NnalfExtractor:
    """The NNaLF contour extractor: the raw RGB tactile frame in, the contour line out.

    Unlike the classical extractors (whose ``extract`` takes the normalised depth image),
    ``input_kind`` is ``"rgb"``: :meth:`extract_rgb` and :meth:`extract` take the sensor's
    (H, W, 3) uint8 RGB frame and raise ValueError for a 2-D depth image. :meth:`features` adds
    the depth map (for the tactile points' Z) and returns ``line_to_features``' (s1, s2, xi).
    """

    name: ClassVar[str] = "nnalf"
    input_kind: ClassVar[str] = "rgb"

    segmenter: Segmenter  # or shared.perception.nnalf_onnx.OnnxSegmenter: the same interface
    threshold: float = 0.5
    min_area_px: float = 150.0  # [sensor px] a smaller segmented region is no contact
    weighting: Weighting = "per_length"
    join_gap_px: float = JOIN_GAP_PX  # [sensor px] see line_from_probability

    def __post_init__(self) -> None:
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"threshold must be in (0, 1), got {self.threshold}")
        if not self.min_area_px >= 0.0:
            raise ValueError(f"min_area_px must be >= 0, got {self.min_area_px}")
        if self.weighting not in ("probability", "per_length"):
            raise ValueError(f"weighting must be 'probability' or 'per_length', got {self.weighting!r}")
        if not (math.isfinite(self.join_gap_px) and self.join_gap_px >= 0.0):
            raise ValueError(f"join_gap_px must be >= 0, got {self.join_gap_px}")

    def segment(self, rgb: np.ndarray) -> np.ndarray:
        """Contact probabilities of the target contour (network size, float32 in [0, 1])."""
        return self.segmenter.probabilities(rgb)

    def extract_rgb(self, rgb: np.ndarray) -> ContourLine | None:
        """The contour line (sensor pixels) of an RGB frame, or None when there is no contact."""
        img = check_rgb(rgb)
        prob = self.segment(img)
        return line_from_probability(
            prob,
            (img.shape[1], img.shape[0]),
            self.threshold,
            self.min_area_px,
            self.weighting,
            join_gap_px=self.join_gap_px,
        )

    def extract(self, image: np.ndarray) -> ContourLine | None:
        """The :class:`~shared.perception.extractors.Extractor` entry point; the image is RGB."""
        return self.extract_rgb(image)

    def features(
        self, rgb: np.ndarray, depth_m: np.ndarray, model: TactileModel
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(s1, s2, xi) of the frame's contour, Z from ``depth_m`` [m]; None without a line."""
        line = self.extract_rgb(rgb)
        return None if line is None else line_to_features(line, depth_m, model)


def resolve_backend(backend: Backend, device: torch.device) -> str:
    """ "torch" or "onnxruntime" for ``backend`` on ``device``; ValueError for an impossible pair."""
    if backend not in ("auto", "torch", "onnxruntime"):
        raise ValueError(f"backend must be 'auto', 'torch' or 'onnxruntime', got {backend!r}")
    if backend == "onnxruntime" and device.type != "cpu":
        raise ValueError(f"the onnxruntime backend runs on the CPU, not on {device}: use backend 'torch'")
    if backend != "auto":
        return backend
    if device.type != "cpu":
        return "torch"
    try:
        import onnxruntime  # noqa: F401 (only whether it is there)
    except ImportError:
        return "torch"
    return "onnxruntime"


def make_nnalf_extractor(
    weights: str | Path | None = None,
    mode: InferenceMode = "trace",
    threads: int | None = None,
    threshold: float = 0.5,
    min_area_px: float = 150.0,
    weighting: Weighting = "per_length",
    precision: Precision | Literal["int8", "auto"] = "fp32",
    layout: MemoryLayout = "channels_last",
    device: Device = "cpu",
    join_gap_px: float = JOIN_GAP_PX,
    backend: Backend = "auto",
) -> NnalfExtractor:
    """The registry's factory: the shipped checkpoint (or ``weights``: a shipped one's name, or a
    checkpoint file, see :func:`~shared.perception.nnalf.resolve_weights`) as an extractor.

    ``threads``: if given, ``torch.set_num_threads`` (a process-wide setting, so only on request)
    and ONNX Runtime's session threads. ``backend`` (:func:`resolve_backend`): ONNX Runtime
    (``precision`` "fp32" or "int8"; ``mode`` and ``layout`` are torch's; "auto": int8 on ONNX
    Runtime, fp32 on torch, the segmenter service's default) or the torch reference
    (traced fp32 in channels_last memory by default, see the weights' README). Per-length weights;
    ``device``: see :func:`resolve_device`.
    """
    target = resolve_device(device)  # before loading anything: a bad device is a config error
    chosen = resolve_backend(backend, target)
    if precision == "auto":  # the fastest of the same accuracy on each backend (docs/perception.md)
        precision = "int8" if chosen == "onnxruntime" else "fp32"
    if threads is not None:
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        torch.set_num_threads(int(threads))
    path = resolve_weights(weights)
    segmenter: Any
    if chosen == "onnxruntime":
        if precision not in ("fp32", "int8"):
            raise ValueError(f"precision {precision!r} is torch's: ONNX Runtime runs 'fp32' or 'int8'")
        segmenter = OnnxSegmenter(path, precision, threads)  # type: ignore[arg-type]
    else:
        if precision == "int8":
            raise ValueError("precision 'int8' is ONNX Runtime's: use backend 'onnxruntime'")
        segmenter = Segmenter(load_segmenter(path), mode, precision, layout, str(target))
    return NnalfExtractor(segmenter, threshold, min_area_px, weighting, join_gap_px)
