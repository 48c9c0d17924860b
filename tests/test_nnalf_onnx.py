"""NNaLF on ONNX Runtime (shared/perception/nnalf_onnx.py) against the torch reference.

The exported network must give torch's probabilities (to float32 rounding) and so the same line;
the int8 model the same line to within a small tolerance; exports are cached by the checkpoint's
digest and a stale file is never used.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from shared.perception import nnalf_onnx, qdq_rewrites
from shared.perception.dataset import make_sample
from shared.perception.lines import orientation_error_rad
from shared.perception.nnalf import DEFAULT_WEIGHTS, SHIPPED_WEIGHTS, load_segmenter
from shared.perception.nnalf_extractor import Segmenter, make_nnalf_extractor, resolve_backend
from shared.tactile_model import TactileModel

pytest.importorskip("onnxruntime")

REAL_DIR = Path(__file__).parent / "data" / "gelsight-mini-real"


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A cache of this module's own, so that the export and the quantization are made here."""
    root = tmp_path_factory.mktemp("vbt-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("VBT_CACHE_DIR", str(root))
        mp.setattr(nnalf_onnx, "CALIBRATION_FRAMES", 12)  # enough to calibrate, fewer to render
        yield root


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    """Rendered frames of Table I's test distribution and the five real Mini frames."""
    import cv2

    model = TactileModel()
    out = [make_sample(31337, i, "test", model).rgb for i in range(8)]
    for path in sorted(REAL_DIR.glob("edge_*.png")):
        out.append(np.ascontiguousarray(cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1]))
    return out


@pytest.fixture(scope="module")
def reference() -> Segmenter:
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield Segmenter(load_segmenter(DEFAULT_WEIGHTS))
    torch.set_num_threads(previous)


def test_onnxruntime_gives_torchs_probabilities_and_lines(
    cache: Path, frames: list[np.ndarray], reference: Segmenter
) -> None:
    ort_ex = make_nnalf_extractor(backend="onnxruntime", threads=1)
    assert ort_ex.segmenter.backend == "onnxruntime"
    assert ort_ex.segmenter.path.parent == cache / "onnx"
    torch_ex = make_nnalf_extractor(backend="torch")
    contacts = 0
    for rgb in frames:
        p_torch, p_ort = reference.probabilities(rgb), ort_ex.segment(rgb)
        assert p_ort.dtype == np.float32 and p_ort.shape == p_torch.shape
        np.testing.assert_allclose(p_ort, p_torch, atol=1e-4)
        a, b = torch_ex.extract_rgb(rgb), ort_ex.extract_rgb(rgb)
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            contacts += 1
            assert orientation_error_rad(a, b) < 1e-4
            assert np.abs(a.center_px - b.center_px).max() < 1e-2
    assert contacts >= 8  # the real frames and most rendered ones have a contour


@pytest.mark.parametrize("name", sorted(SHIPPED_WEIGHTS))
def test_each_shipped_int8_model_ships_beside_its_checkpoint_and_finds_its_lines(
    cache: Path, frames: list[np.ndarray], name: str
) -> None:
    int8 = make_nnalf_extractor(weights=name, backend="onnxruntime", precision="int8", threads=1)
    # Written by python -m shared.perception.nnalf_onnx --weights CKPT: none is made here.
    checkpoint = SHIPPED_WEIGHTS[name]
    assert int8.segmenter.path == checkpoint.with_name(f"{checkpoint.stem}-int8.onnx")
    fp32 = make_nnalf_extractor(weights=name, backend="onnxruntime", threads=1)
    for rgb in frames:
        a, b = fp32.extract_rgb(rgb), int8.extract_rgb(rgb)
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            assert orientation_error_rad(a, b) < 0.03
            assert a.distance_px(b.center_px[None])[0] < 2.0


def test_int8_model_finds_the_same_lines(cache: Path, frames: list[np.ndarray], tmp_path: Path) -> None:
    fp32 = make_nnalf_extractor(backend="onnxruntime", threads=1)
    # The quantization itself, from the export (12 calibration frames here).
    ckpt = tmp_path / "copy.pt"
    ckpt.write_bytes(DEFAULT_WEIGHTS.read_bytes())
    made = nnalf_onnx.onnx_model_path(ckpt, "int8")
    assert made.parent == cache / "onnx" and made.name.endswith("-int8.onnx")
    fresh = make_nnalf_extractor(weights=ckpt, backend="onnxruntime", precision="int8", threads=1)
    assert fresh.segmenter.path == made
    for rgb in frames[:3]:
        a, b = fp32.extract_rgb(rgb), fresh.extract_rgb(rgb)
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            assert orientation_error_rad(a, b) < 0.03


def test_exports_are_cached_by_digest_and_stale_ones_redone(cache: Path, tmp_path: Path) -> None:
    first = nnalf_onnx.onnx_model_path(DEFAULT_WEIGHTS)
    stamp = first.stat().st_mtime_ns
    assert nnalf_onnx.onnx_model_path(DEFAULT_WEIGHTS) == first and first.stat().st_mtime_ns == stamp
    # A checkpoint elsewhere with a file beside it that names another checkpoint: not used.
    ckpt = tmp_path / "mine.pt"
    ckpt.write_bytes(DEFAULT_WEIGHTS.read_bytes())
    stale = tmp_path / "mine.onnx"
    stale.write_bytes(first.read_bytes().replace(nnalf_onnx.file_digest(DEFAULT_WEIGHTS).encode(), b"0" * 64))
    assert nnalf_onnx.onnx_model_path(ckpt) == first  # same bytes, same digest: the cached export
    # One beside it that is of this checkpoint is used as it is.
    stale.write_bytes(first.read_bytes())
    assert nnalf_onnx.onnx_model_path(ckpt) == stale
    # A corrupt cached file is redone.
    first.write_bytes(b"not onnx")
    assert nnalf_onnx.onnx_model_path(DEFAULT_WEIGHTS) == first and first.stat().st_size > 1e6


def test_backend_choices_and_errors(tmp_path: Path) -> None:
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert resolve_backend("auto", cpu) == "onnxruntime"
    assert resolve_backend("auto", cuda) == "torch"
    assert resolve_backend("torch", cpu) == "torch"
    with pytest.raises(ValueError, match="CPU"):
        resolve_backend("onnxruntime", cuda)
    with pytest.raises(ValueError, match="backend"):
        resolve_backend("tensorrt", cpu)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="int8"):
        make_nnalf_extractor(backend="torch", precision="int8")
    assert make_nnalf_extractor(precision="auto", threads=1).segmenter.precision == "int8"  # type: ignore[union-attr]
    assert make_nnalf_extractor(backend="torch", precision="auto").segmenter.precision == "fp32"
    with pytest.raises(ValueError, match="bf16"):
        make_nnalf_extractor(backend="onnxruntime", precision="bf16")
    with pytest.raises(ValueError, match="checkpoint"):
        make_nnalf_extractor(backend="onnxruntime", weights=tmp_path / "none.pt")
    with pytest.raises(ValueError, match="threads"):
        nnalf_onnx.OnnxSegmenter(DEFAULT_WEIGHTS, threads=0)
    assert math.isfinite(nnalf_onnx.EXPORT_VERSION)


def test_the_segmenter_service_takes_the_backend(cache: Path) -> None:
    from pydantic import ValidationError

    from services.segmenter import SegmenterConfig, build_segmenter

    node = build_segmenter(
        SegmenterConfig(method="nnalf", device="cpu", backend="onnxruntime", threads=1), TactileModel()
    )
    assert node.extractor.segmenter.backend == "onnxruntime"  # type: ignore[attr-defined]
    # precision "auto" (the default): the int8 network on ONNX Runtime, fp32 on torch.
    assert node.health_details()["device"] == "cpu (onnxruntime, int8)"
    fp32_config = SegmenterConfig(method="nnalf", device="cpu", precision="fp32", threads=1)
    fp32_node = build_segmenter(fp32_config, TactileModel())
    assert fp32_node.health_details()["device"] == "cpu (onnxruntime, fp32)"
    torch_config = SegmenterConfig(method="nnalf", device="cpu", backend="torch")
    torch_node = build_segmenter(torch_config, TactileModel())
    assert torch_node.health_details()["device"] == "cpu"
    assert torch_node.extractor.segmenter.precision == "fp32"  # type: ignore[attr-defined]
    assert SegmenterConfig(method="ealf").precision == "auto"  # a classical method takes the default
    for bad in ({"backend": "onnxruntime"}, {"precision": "int8"}):
        with pytest.raises(ValidationError, match="NNaLF"):
            SegmenterConfig(method="ealf", **bad)
    with pytest.raises(ValidationError):
        SegmenterConfig(method="nnalf", backend="tensorrt")  # type: ignore[arg-type]


def _qdq_model(op: str, out_scale: float, sizes: tuple[int, ...] = (1, 8, 24, 32)) -> object:
    """x -> quantize (scale 0.05) -> dequantize -> ``op`` -> quantize (out_scale) -> dequantize:
    a MaxPool 3x3/2, or a nearest-neighbour Resize to twice the size."""
    from onnx import TensorProto, helper, numpy_helper

    consts = [
        numpy_helper.from_array(np.array(0.05, np.float32), "s_in"),
        numpy_helper.from_array(np.array(out_scale, np.float32), "s_out"),
        numpy_helper.from_array(np.array(3, np.uint8), "z_in"),
        numpy_helper.from_array(np.array(3, np.uint8), "z_out"),
        numpy_helper.from_array(np.array(sizes, np.int64), "sizes"),
    ]
    if op == "MaxPool":
        middle = helper.make_node("MaxPool", ["xd"], ["p"], kernel_shape=[3, 3], strides=[2, 2], pads=[1] * 4)
    else:
        mode = {"mode": "nearest", "coordinate_transformation_mode": "asymmetric"}
        middle = helper.make_node("Resize", ["xd", "", "", "sizes"], ["p"], **mode)
    nodes = [
        helper.make_node("QuantizeLinear", ["x", "s_in", "z_in"], ["xq"]),
        helper.make_node("DequantizeLinear", ["xq", "s_in", "z_in"], ["xd"]),
        middle,
        helper.make_node("QuantizeLinear", ["p", "s_out", "z_out"], ["pq"]),
        helper.make_node("DequantizeLinear", ["pq", "s_out", "z_out"], ["y"]),
    ]
    graph = helper.make_graph(
        nodes,
        "qdq",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 8, 12, 16])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        consts,
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


@pytest.mark.parametrize("op", ["MaxPool", "Resize"])
def test_int8_rewrites_keep_the_outputs_bit_for_bit(op: str) -> None:
    import onnx
    import onnxruntime as ort

    x = np.random.default_rng(3).normal(0.0, 4.0, (1, 8, 12, 16)).astype(np.float32)

    def run(model: object) -> np.ndarray:
        session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])  # type: ignore[attr-defined]
        return session.run(None, {"x": x})[0]

    def rewrite(model: object) -> int:
        if op == "MaxPool":
            return qdq_rewrites.pool_before_quantizing(model.graph)  # type: ignore[attr-defined]
        return qdq_rewrites.upsample_per_plane(model)

    model = _qdq_model(op, 0.05)
    before = run(model)
    rewired = onnx.ModelProto()
    rewired.CopyFrom(model)  # type: ignore[arg-type]
    assert rewrite(rewired) == 1
    kinds = [n.op_type for n in rewired.graph.node]
    if op == "MaxPool":  # the pool reads the fp32 input itself
        assert next(n for n in rewired.graph.node if n.op_type == "MaxPool").input[0] == "x"
    else:  # the resize reads the uint8 map, one plane per channel
        assert kinds == ["QuantizeLinear", "Reshape", "Resize", "Reshape", "DequantizeLinear"]
    y = run(rewired)
    assert y.shape == before.shape
    np.testing.assert_array_equal(y, before)
    # Another scale after it: not the same numbers, so it stays.
    assert rewrite(_qdq_model(op, 0.07)) == 0
    if op == "Resize":  # a scale that is no whole number: the sizes would not be exact, it stays
        assert rewrite(_qdq_model(op, 0.05, (1, 8, 25, 33))) == 0


def test_shipped_int8_models_are_rewritten() -> None:
    import onnx

    for checkpoint in SHIPPED_WEIGHTS.values():
        shipped = onnx.load(str(checkpoint.with_name(f"{checkpoint.stem}-int8.onnx")))
        producer = {o: n.op_type for n in shipped.graph.node for o in n.output}
        pools = [n for n in shipped.graph.node if n.op_type == "MaxPool"]
        assert pools and all(producer.get(n.input[0]) != "DequantizeLinear" for n in pools)
        nearest = [
            n
            for n in shipped.graph.node
            if n.op_type == "Resize" and any(a.name == "mode" and a.s == b"nearest" for a in n.attribute)
        ]
        assert nearest and all(producer.get(n.input[0]) == "Reshape" for n in nearest)
