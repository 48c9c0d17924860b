"""NNaLF's network on ONNX Runtime: the same segmenter interface as the torch reference.

:class:`OnnxSegmenter` has :class:`~shared.perception.nnalf_extractor.Segmenter`'s ``probabilities(rgb)``,
``config`` and ``device``: the frame is area-resized to the input size exactly as for torch, its
fixed input normalisation is computed with numpy and OpenCV (:meth:`PerImageNormalise.numpy
<shared.perception.nnalf.PerImageNormalise.numpy>`, torch's map to float32 rounding, in a third
of the time ONNX Runtime's ops took), the network after it (:meth:`UNetPlusPlus.trunk
<shared.perception.nnalf.UNetPlusPlus.trunk>`) runs on ONNX Runtime's CPU provider, and the
logits become probabilities in numpy. Torch stays the reference (training, checkpoints, CUDA):
the ONNX model is an export of a torch checkpoint, and ``tests/test_nnalf_onnx.py`` holds its
probabilities to torch's.

Where the model comes from (nothing is downloaded): a ``<checkpoint>.onnx`` beside the checkpoint
(the shipped weights carry one) when its metadata names the checkpoint's SHA-256 and this module's
:data:`EXPORT_VERSION`; otherwise an export made at first use and cached in :func:`cache_dir`
under that digest (a changed checkpoint gets a new file, a stale one is never used).
``precision="int8"``: the fp32 model statically quantized (QDQ, per-channel int8 weights, uint8
activations, calibrated on rendered frames of :data:`CALIBRATION_SEED`), likewise cached; the
input normalisation and the first convolution stay fp32 (a log ratio of a few percent does not
survive 8 bits), and the max pool reads the fp32 map (:func:`pool_before_quantizing`).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import numpy as np

from shared.perception.dataset import make_sample
from shared.perception.nnalf import (
    DEFAULT_WEIGHTS,
    NnalfConfig,
    UNetPlusPlus,
    load_checkpoint,
    load_segmenter,
    resize_rgb,
)
from shared.perception.qdq_rewrites import pool_before_quantizing, upsample_per_plane
from shared.tactile_model import TactileModel

OnnxPrecision = Literal["fp32", "int8"]
EXPORT_VERSION = 2  # bump when the export (opset, names, graph) changes: cached files are then redone
OPSET = 17
INPUT_NAME = "normalised"  # (1, 3, h, w) float32, NCHW: PerImageNormalise's map of the RGB frame
OUTPUT_NAME = "logits"  # (1, 1, h, w) float32
CALIBRATION_SEED = 424242  # rendered frames for int8 calibration: a seed no dataset command uses
CALIBRATION_FRAMES = 48
_DIGEST_KEY = "vbt_checkpoint_sha256"
_VERSION_KEY = "vbt_export_version"


def cache_dir() -> Path:
    """Where exports are cached: ``$VBT_CACHE_DIR``, else ``$XDG_CACHE_HOME/vbt-mpc``, else
    ``~/.cache/vbt-mpc`` (a subfolder ``onnx``)."""
    root = os.environ.get("VBT_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache"), "vbt-mpc"
    )
    return Path(root) / "onnx"


def file_digest(path: str | Path) -> str:
    """The SHA-256 of a file, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _metadata(path: Path) -> dict[str, str]:
    import onnx

    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception:  # an unreadable or truncated file is as good as none: it is redone
        return {}
    return {p.key: p.value for p in model.metadata_props}


def _matches(path: Path, digest: str) -> bool:
    meta = _metadata(path) if path.is_file() else {}
    return meta.get(_DIGEST_KEY) == digest and meta.get(_VERSION_KEY) == str(EXPORT_VERSION)


def _atomic_write(data: bytes, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=target.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)  # mkstemp's 0600 would keep a shared cache to its first user
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def export_onnx(model: UNetPlusPlus, target: str | Path, digest: str) -> Path:
    """Export ``model`` (eval mode, batch 1, its input size) to ``target`` with the checkpoint's
    ``digest`` and :data:`EXPORT_VERSION` in the metadata. Batch norms are folded into the convolutions."""
    import io

    import onnx
    import torch

    class Trunk(torch.nn.Module):
        def __init__(self, net: UNetPlusPlus) -> None:
            super().__init__()
            self.net = net

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.net.trunk(x)  # type: ignore[return-value]  (eval mode: one tensor)

    w, h = model.config.input_size
    example = torch.zeros(1, 3, h, w)
    buffer = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        # The TorchScript-based exporter: the graph is the same as the dynamo one's and ORT runs
        # both equally fast, but it takes 3 s where the other takes 14 s and needs onnxscript.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            Trunk(model.eval()),
            (example,),
            buffer,
            dynamo=False,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            opset_version=OPSET,
            do_constant_folding=True,
        )
    proto = onnx.load_from_string(buffer.getvalue())
    for key, value in ((_DIGEST_KEY, digest), (_VERSION_KEY, str(EXPORT_VERSION))):
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    out = Path(target)
    _atomic_write(proto.SerializeToString(), out)
    return out


def _calibration_inputs(config: NnalfConfig, n: int) -> list[np.ndarray]:
    """Rendered frames (the training distribution, wide domain) at the network's input: their
    normalised maps, (1, 3, h, w) float32."""
    model = TactileModel()
    normalise = UNetPlusPlus.normaliser(config)
    out = []
    for i in range(n):
        rgb = make_sample(CALIBRATION_SEED, i, "train", model, "wide").rgb
        out.append(normalise.numpy(resize_rgb(rgb, config.input_size))[None])
    return out


def quantize_int8(
    fp32_path: Path, target: Path, config: NnalfConfig, digest: str, frames: int | None = None
) -> Path:
    """Static int8 quantization of an exported model (see the module docstring), calibrated on
    ``frames`` rendered frames (None: :data:`CALIBRATION_FRAMES`)."""
    import onnx
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Frames(CalibrationDataReader):
        def __init__(self, xs: list[np.ndarray]) -> None:
            self._it: Iterator[np.ndarray] = iter(xs)

        def get_next(self) -> dict[str, np.ndarray] | None:
            x = next(self._it, None)
            return None if x is None else {INPUT_NAME: x}

    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(fp32_path), str(pre))
        graph = onnx.load(str(pre)).graph
        # The first convolution reads the normalised map in fp32 (and anything before it).
        first_conv = next(i for i, n in enumerate(graph.node) if n.op_type == "Conv")
        keep_fp32 = [n.name for n in graph.node[: first_conv + 1]]
        out = Path(tmp) / "int8.onnx"
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            quantize_static(
                str(pre),
                str(out),
                Frames(_calibration_inputs(config, frames or CALIBRATION_FRAMES)),
                quant_format=QuantFormat.QDQ,
                per_channel=True,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                nodes_to_exclude=keep_fp32,
            )
        proto = onnx.load(str(out))
        pool_before_quantizing(proto.graph)
        upsample_per_plane(proto)
        del proto.metadata_props[:]
        for key, value in ((_DIGEST_KEY, digest), (_VERSION_KEY, str(EXPORT_VERSION))):
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        _atomic_write(proto.SerializeToString(), target)
    return target


def onnx_model_path(weights: str | Path, precision: OnnxPrecision = "fp32") -> Path:
    """The ONNX model of checkpoint ``weights`` at ``precision``: the one shipped beside it when it
    is of this checkpoint, else the cached one, exported (and quantized) now if need be."""
    if precision not in ("fp32", "int8"):
        raise ValueError(f"precision must be 'fp32' or 'int8' for ONNX Runtime, got {precision!r}")
    ckpt = Path(weights)
    load_checkpoint(ckpt)  # a clear error for a missing or foreign file, before any export
    digest = file_digest(ckpt)
    suffix = "" if precision == "fp32" else "-int8"
    beside = ckpt.with_name(f"{ckpt.stem}{suffix}.onnx")
    if _matches(beside, digest):
        return beside
    cached = cache_dir() / f"nnalf-{digest[:16]}-v{EXPORT_VERSION}{suffix}.onnx"  # the digest names it
    if _matches(cached, digest):
        return cached
    if precision == "fp32":
        return export_onnx(load_segmenter(ckpt), cached, digest)
    fp32 = onnx_model_path(ckpt, "fp32")
    return quantize_int8(fp32, cached, NnalfConfig.from_json(load_checkpoint(ckpt)["config"]), digest)


class OnnxSegmenter:
    """:class:`~shared.perception.nnalf_extractor.Segmenter`'s interface on ONNX Runtime (CPU).

    ``threads``: ONNX Runtime's intra-op threads for this session (None: its default, one per
    physical core), which sleep rather than spin between operators; one inter-op thread,
    operators run in sequence.
    """

    backend = "onnxruntime"

    def __init__(
        self,
        weights: str | Path,
        precision: OnnxPrecision = "fp32",
        threads: int | None = None,
    ) -> None:
        try:
            import onnxruntime as ort
        except ImportError as error:
            raise ValueError(f"the onnxruntime backend needs the onnxruntime package: {error}") from None
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        self.config = NnalfConfig.from_json(load_checkpoint(weights)["config"])
        self.precision = precision
        self.path = onnx_model_path(weights, precision)
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.inter_op_num_threads = 1
        # Workers that spin between operators take a core from the control path on a busy machine.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        if threads is not None:
            options.intra_op_num_threads = int(threads)
        self._session: Any = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        w, h = self.config.input_size
        shape = tuple(self._session.get_inputs()[0].shape)
        if shape != (1, 3, h, w):
            raise ValueError(f"{self.path}: input shape {shape}, the checkpoint's is {(1, 3, h, w)}")
        self._normalise = UNetPlusPlus.normaliser(self.config)
        for _ in range(2):  # the first runs allocate the arena
            self._session.run([OUTPUT_NAME], {INPUT_NAME: np.zeros((1, 3, h, w), np.float32)})

    @property
    def device(self) -> Any:
        import torch

        return torch.device("cpu")

    def probabilities(self, rgb: np.ndarray) -> np.ndarray:
        """Contact probabilities (h, w) float32 at the input size of one RGB frame."""
        normalised = self._normalise.numpy(resize_rgb(rgb, self.config.input_size))[None]
        p = np.multiply(self._session.run([OUTPUT_NAME], {INPUT_NAME: normalised})[0][0, 0], np.float32(0.5))
        np.tanh(p, out=p)  # the logistic as 0.5 + 0.5 tanh(x / 2): no overflow; in place, float32
        p *= np.float32(0.5)
        p += np.float32(0.5)
        return p


def write_beside(weights: str | Path, precision: OnnxPrecision) -> Path:
    """Export (and quantize) checkpoint ``weights`` to ``<checkpoint>[-int8].onnx`` beside it, the
    file :func:`onnx_model_path` takes first: how the shipped int8 model is made."""
    ckpt = Path(weights)
    source = onnx_model_path(ckpt, precision)
    target = ckpt.with_name(f"{ckpt.stem}{'' if precision == 'fp32' else '-int8'}.onnx")
    if source != target:
        _atomic_write(source.read_bytes(), target)
    return target


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="write an NNaLF checkpoint's ONNX model beside it")
    parser.add_argument("--weights", default=None, help="the checkpoint (default: the shipped one)")
    parser.add_argument("--precision", choices=("fp32", "int8"), default="int8")
    args = parser.parse_args()

    print(write_beside(args.weights or DEFAULT_WEIGHTS, args.precision))
