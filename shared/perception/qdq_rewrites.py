"""Rewrites of a statically quantized (QDQ) ONNX graph that ONNX Runtime runs faster on the CPU,
with the same outputs bit for bit. Each takes the graph as :mod:`onnxruntime.quantization` wrote
it and changes it in place; :func:`shared.perception.nnalf_onnx.quantize_int8` applies them.

Both work around a kernel choice of ONNX Runtime (1.32, CPU provider, one thread), measured on
NNaLF's int8 network: its fused uint8 max pool and its NHWC nearest-neighbour resize are generic
loops, where the blocked fp32 pool and the NCHW resize are fast. Neither changes a value: a max
commutes with rounding to a grid, and a nearest-neighbour resize copies values.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _constants(graph: Any) -> dict[str, np.ndarray]:
    from onnx import numpy_helper

    return {t.name: numpy_helper.to_array(t) for t in graph.initializer}


def _same_quantization(a: Any, b: Any, constants: dict[str, np.ndarray]) -> bool:
    """Whether two (de)quantize nodes use equal scales and zero points."""
    if len(a.input) != 3 or len(b.input) != 3:
        return False
    return all(
        x in constants and y in constants and np.array_equal(constants[x], constants[y])
        for x, y in zip(a.input[1:], b.input[1:], strict=True)
    )


class _Index:
    """Who makes and who reads each tensor of a graph, its constants and its outputs."""

    def __init__(self, graph: Any) -> None:
        self.graph = graph
        self.producer = {out: node for node in graph.node for out in node.output}
        self.readers: dict[str, list[Any]] = {}
        for node in graph.node:
            for name in node.input:
                self.readers.setdefault(name, []).append(node)
        self.constants = _constants(graph)
        self.outputs = {o.name for o in graph.output}

    def unread(self, node: Any, reader: Any) -> bool:
        """Take ``reader`` off ``node``'s readers; remove ``node`` if nothing reads it any more
        (whether it was removed)."""
        readers = self.readers[node.output[0]]
        readers.remove(reader)
        if readers or node.output[0] in self.outputs:
            return False
        self.graph.node.remove(node)
        return True


def pool_before_quantizing(graph: Any) -> int:
    """Rewire each MaxPool of a QDQ ``graph`` (onnx GraphProto, in place) that reads a
    quantize-dequantize pair of an fp32 map, and whose output is quantized with the same scale and
    zero point, to pool the fp32 map itself; returns how many were rewired.

    Why: ONNX Runtime fuses dequantize-MaxPool-quantize into its uint8 MaxPool, a generic kernel
    that took 0.7 ms of the int8 network's 4.6 ms here, where its blocked fp32 MaxPool takes 0.02.
    Rounding to a grid is monotone, so the max of the quantized values is the quantized max: the
    outputs are bit for bit the same.
    """
    index = _Index(graph)
    rewired = 0
    for pool in [n for n in graph.node if n.op_type == "MaxPool"]:
        dq = index.producer.get(pool.input[0])
        q = index.producer.get(dq.input[0]) if dq is not None and dq.op_type == "DequantizeLinear" else None
        after = index.readers.get(pool.output[0], [])
        if q is None or q.op_type != "QuantizeLinear" or [n.op_type for n in after] != ["QuantizeLinear"]:
            continue
        if not _same_quantization(q, after[0], index.constants):
            continue
        pool.input[0] = q.input[0]
        index.unread(dq, pool)
        rewired += 1
    return rewired


def upsample_per_plane(model: Any) -> int:
    """Replace each nearest-neighbour Resize of a ``model`` (onnx ModelProto, in place, static
    4-D shapes) that sits between a dequantize and a quantize of the same scale and zero point by
    reshape (one plane per channel), the same Resize on the uint8 map, reshape back; returns how
    many.

    Why: ONNX Runtime's layout optimizer moves such a Resize into NHWC beside its NHWC int8
    convolutions, where its nearest kernel took 86 us per 2x upsampling here against 8 us for
    the planar one: 0.5 ms of the int8 network's 4.6. The reshape pins the planar layout.
    """
    import onnx
    from onnx import helper, numpy_helper

    graph = model.graph
    inferred = onnx.shape_inference.infer_shapes(model).graph
    shapes = {
        v.name: [d.dim_value if d.HasField("dim_value") else 0 for d in v.type.tensor_type.shape.dim]
        for v in [*inferred.value_info, *inferred.input, *inferred.output]
    }
    index = _Index(graph)
    replaced = 0
    for resize in [n for n in graph.node if n.op_type == "Resize"]:
        attrs = {a.name: helper.get_attribute_value(a) for a in resize.attribute}
        if attrs.get("mode", b"nearest") != b"nearest":
            continue
        dq = index.producer.get(resize.input[0])
        after = index.readers.get(resize.output[0], [])
        if dq is None or dq.op_type != "DequantizeLinear" or [n.op_type for n in after] != ["QuantizeLinear"]:
            continue
        q = after[0]
        shape_in, shape_out = shapes.get(dq.output[0], []), shapes.get(resize.output[0], [])
        if not _same_quantization(dq, q, index.constants) or len(shape_in) != 4 or len(shape_out) != 4:
            continue
        if min(shape_in + shape_out) < 1 or shape_in[:2] != shape_out[:2] or q.output[0] in index.outputs:
            continue
        if shape_out[2] % shape_in[2] or shape_out[3] % shape_in[3]:  # whole scales only: exact sizes
            continue
        n, c, h, w = shape_in
        tag = f"{resize.name or 'resize'}_per_plane"
        scales = np.array([1.0, 1.0, shape_out[2] / h, shape_out[3] / w], np.float32)
        for name, value in (
            (f"{tag}/planes", np.array([n * c, 1, h, w], np.int64)),
            (f"{tag}/scales", scales),
            (f"{tag}/back", np.array(shape_out, np.int64)),
        ):
            graph.initializer.append(numpy_helper.from_array(value, name))
        nodes = [
            helper.make_node("Reshape", [dq.input[0], f"{tag}/planes"], [f"{tag}/in"]),
            helper.make_node("Resize", [f"{tag}/in", "", f"{tag}/scales"], [f"{tag}/out"], **attrs),
            helper.make_node("Reshape", [f"{tag}/out", f"{tag}/back"], [q.output[0]]),
        ]
        at = list(graph.node).index(resize)
        graph.node.remove(resize)
        graph.node.remove(q)
        if index.unread(dq, resize):
            at -= 1  # it came before the resize
        for i, node in enumerate(nodes):
            graph.node.insert(at + i, node)
        replaced += 1
    used = {name for node in graph.node for name in node.input}
    stale = [t for t in graph.initializer if t.name not in used]
    for t in stale:  # the old resizes' sizes: ONNX Runtime would warn of each at every start
        graph.initializer.remove(t)
    return replaced
