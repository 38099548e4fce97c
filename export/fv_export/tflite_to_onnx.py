"""Convert the MediaPipe face detector and face-landmark TFLite models to ONNX.

The converter covers exactly the builtin operators those two float models use
(see :data:`SUPPORTED_OPS`) and refuses anything else with a ``ValueError``
that names the operator and the model.

Layout: TFLite tensors are NHWC; ONNX ``Conv``/``MaxPool`` are NCHW. The ONNX
model keeps the TFLite public interface -- the same input and output names,
shapes and dtypes (float32; the input is ``[1, H, W, 3]`` NHWC) -- and
inserts ``Transpose`` nodes inside. Each 4-D activation is held in NCHW when
an NCHW producer made it, and layout-agnostic operators (ADD, RELU, PRELU,
PAD, CONCATENATION) work in whichever layout their inputs already have, so
transposes appear only at the graph boundary and around RESHAPE.

float16 weights behind ``DEQUANTIZE`` are folded into float32 initializers.
The output is deterministic: the same TFLite bytes, graph name and metadata
give the same ONNX bytes.
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from fv_runtime.contract import META_GRAPH_NAME

from fv_export.tflite_reader import TFLiteGraph, TFLiteOperator, read_tflite

LOG = logging.getLogger(__name__)

OPSET = 17
IR_VERSION = 8
PRODUCER_NAME = "fv_export.tflite_to_onnx"
PRODUCER_VERSION = "1"
#: metadata_props keys set by the converter itself.
META_SOURCE_SHA256 = "fv.source_sha256"
RESERVED_METADATA_KEYS = (META_GRAPH_NAME, META_SOURCE_SHA256)

_NATIVE = "native"  # the TFLite layout (NHWC for 4-D tensors)
_NCHW = "nchw"
_TO_NCHW = (0, 3, 1, 2)
_TO_NHWC = (0, 2, 3, 1)
_NHWC_AXIS_TO_NCHW = {0: 0, 1: 2, 2: 3, 3: 1}

# tflite.Padding and tflite.ActivationFunctionType values.
_PADDING_SAME, _PADDING_VALID = 0, 1
_ACT_NONE, _ACT_RELU, _ACT_RELU_N1_TO_1, _ACT_RELU6, _ACT_TANH = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class ConvertedModel:
    """What :func:`convert_tflite` wrote.

    Attributes:
        onnx_path: the ONNX file.
        graph_name: the ONNX graph name (also in ``metadata_props``).
        input_names / input_shapes: public inputs, TFLite names and NHWC
            shapes, all float32 (e.g. ``("input",)``, ``((1, 128, 128, 3),)``).
        output_names / output_shapes: public outputs in TFLite order, names
            and shapes, all float32.
        sha256: hex digest of the ONNX file's bytes.
    """

    onnx_path: Path
    graph_name: str
    input_names: tuple[str, ...]
    input_shapes: tuple[tuple[int, ...], ...]
    output_names: tuple[str, ...]
    output_shapes: tuple[tuple[int, ...], ...]
    sha256: str


def _same_pads(size: int, kernel: int, stride: int, dilation: int) -> tuple[int, int]:
    """TFLite SAME padding for one spatial axis: (begin, end); end gets more."""
    out = -(-size // stride)
    effective = (kernel - 1) * dilation + 1
    total = max((out - 1) * stride + effective - size, 0)
    return total // 2, total - total // 2


class _Converter:
    """Walks one :class:`TFLiteGraph` and accumulates ONNX nodes."""

    def __init__(self, graph: TFLiteGraph, model_name: str) -> None:
        self.graph = graph
        self.model_name = model_name
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self._used_names: set[str] = set()
        self._const_cache: dict[tuple, str] = {}
        # tensor index -> float32/int constant value in the TFLite layout.
        self.consts: dict[int, np.ndarray] = {}
        # tensor index -> {layout: ONNX value name}.
        self.values: dict[int, dict[str, str]] = {}
        # Public input/output names are reserved so no internal value takes them.
        self._used_names.update(graph.tensors[i].name for i in (*graph.inputs, *graph.outputs))
        for tensor in graph.tensors:
            if tensor.is_constant:
                self.consts[tensor.index] = tensor.data

    # ---------------------------------------------------------------- naming
    def _unique(self, hint: str) -> str:
        name, n = hint, 1
        while name in self._used_names:
            name, n = f"{hint}_{n}", n + 1
        self._used_names.add(name)
        return name

    def new_value(self, index: int, layout: str) -> str:
        """Name for tensor ``index`` produced in ``layout``."""
        tensor = self.graph.tensors[index]
        if layout == _NATIVE and index in self.graph.outputs:
            name = tensor.name  # public output, reserved up front
        else:
            name = self._unique(tensor.name if layout == _NATIVE else f"{tensor.name}__nchw")
        self.values.setdefault(index, {})[layout] = name
        return name

    def add_node(self, op_type: str, inputs: Sequence[str], output: str, **attrs) -> str:
        """Append one node with a deterministic name; returns ``output``."""
        node_name = f"n{len(self.nodes)}_{op_type}"
        self.nodes.append(helper.make_node(op_type, list(inputs), [output], name=node_name, **attrs))
        return output

    def temp(self, hint: str) -> str:
        """A fresh name for an intermediate value with no TFLite tensor."""
        return self._unique(hint)

    # -------------------------------------------------------------- constants
    def initializer(self, array: np.ndarray, hint: str) -> str:
        """Add (or reuse an identical) initializer; returns its name."""
        array = np.ascontiguousarray(array)
        key = (array.dtype.str, array.shape, array.tobytes())
        if key not in self._const_cache:
            name = self._unique(hint)
            self.initializers.append(numpy_helper.from_array(array, name))
            self._const_cache[key] = name
        return self._const_cache[key]

    def constant(self, index: int, op: TFLiteOperator | None, what: str) -> np.ndarray:
        """Value of constant tensor ``index`` (float16 promoted to float32).

        Raises ``ValueError`` naming ``op`` and ``what`` when it is not constant.
        """
        if index not in self.consts:
            raise ValueError(
                f"{op.op_name} (operator #{op.index}) in model {self.model_name!r}: "
                f"{what} must be a constant tensor"
            )
        value = self.consts[index]
        return value.astype(np.float32) if value.dtype == np.float16 else value

    def shape(self, index: int) -> tuple[int, ...]:
        return self.graph.tensors[index].shape

    # ---------------------------------------------------------------- layouts
    def has_layout(self, index: int, layout: str) -> bool:
        return layout in self.values.get(index, {})

    def value(self, index: int, layout: str) -> str:
        """ONNX name of tensor ``index`` in ``layout``, transposing if needed.

        A constant becomes an initializer; for NCHW it is first broadcast to
        rank 4 (NumPy rules against an NHWC tensor) and then transposed, so
        e.g. a PReLU alpha ``[1, 1, C]`` becomes ``[1, C, 1, 1]``.
        """
        tensor = self.graph.tensors[index]
        if index in self.consts:
            array = self.constant(index, None, "")
            if layout == _NCHW:
                array = array.reshape((1,) * (4 - array.ndim) + array.shape).transpose(_TO_NCHW)
            return self.initializer(array, tensor.name)
        have = self.values.get(index)
        if not have:
            raise ValueError(
                f"model {self.model_name!r}: tensor {tensor.name!r} is used before "
                "any operator produces it"
            )
        if layout not in have:
            source = next(iter(have.values()))
            perm = _TO_NCHW if layout == _NCHW else _TO_NHWC
            self.add_node("Transpose", [source], self.new_value(index, layout), perm=list(perm))
        return self.values[index][layout]

    def pick_layout(self, inputs: Sequence[int], out_rank: int) -> str:
        """NCHW when the result is 4-D and every variable input is 4-D and at
        least one already exists in NCHW; the TFLite layout otherwise."""
        variables = [i for i in inputs if i >= 0 and i not in self.consts]
        if out_rank == 4 and variables and all(len(self.shape(i)) == 4 for i in variables):
            if any(self.has_layout(i, _NCHW) for i in variables):
                return _NCHW
        return _NATIVE

    # -------------------------------------------------------------- activation
    def finish(self, op: TFLiteOperator, raw: str, out_index: int, layout: str) -> None:
        """Apply the op's fused activation to ``raw`` (from :meth:`raw_output`)."""
        act = op.options.get("fused_activation", _ACT_NONE)
        if act == _ACT_NONE:
            return  # raw_output already bound the result
        out = self.new_value(out_index, layout)
        if act == _ACT_RELU:
            self.add_node("Relu", [raw], out)
        elif act in (_ACT_RELU6, _ACT_RELU_N1_TO_1):
            low, high = (0.0, 6.0) if act == _ACT_RELU6 else (-1.0, 1.0)
            lo = self.initializer(np.array(low, np.float32), "clip_min")
            hi = self.initializer(np.array(high, np.float32), "clip_max")
            self.add_node("Clip", [raw, lo, hi], out)
        elif act == _ACT_TANH:
            self.add_node("Tanh", [raw], out)
        else:
            raise ValueError(
                f"{op.op_name} (operator #{op.index}) in model {self.model_name!r}: "
                f"unsupported fused activation {act}"
            )

    def raw_output(self, op: TFLiteOperator, layout: str) -> str:
        """Name for an op's result before its fused activation."""
        if op.options.get("fused_activation", _ACT_NONE) == _ACT_NONE:
            return self.new_value(op.outputs[0], layout)
        return self.temp(f"{self.graph.tensors[op.outputs[0]].name}__preact")


# --------------------------------------------------------------------- ops
def _spatial_pads(cv: _Converter, op: TFLiteOperator, kernel: tuple[int, int],
                  strides: tuple[int, int], dilations: tuple[int, int]) -> list[int]:
    """ONNX ``pads`` ``[top, left, bottom, right]`` for an NHWC input."""
    padding = op.options["padding"]
    if padding == _PADDING_VALID:
        return [0, 0, 0, 0]
    if padding != _PADDING_SAME:
        raise ValueError(f"{op.op_name} (operator #{op.index}): unknown padding {padding}")
    _, h, w, _ = cv.shape(op.inputs[0])
    top, bottom = _same_pads(h, kernel[0], strides[0], dilations[0])
    left, right = _same_pads(w, kernel[1], strides[1], dilations[1])
    return [top, left, bottom, right]


def _conv(cv: _Converter, op: TFLiteOperator) -> None:
    """CONV_2D / DEPTHWISE_CONV_2D: NHWC input, TFLite weights, optional bias."""
    o = op.options
    weights = cv.constant(op.inputs[1], op, "the filter")
    in_channels = cv.shape(op.inputs[0])[3]
    if op.op_name == "CONV_2D":  # [O, KH, KW, I/group] -> [O, I/group, KH, KW]
        kernel = weights.shape[1:3]
        group = in_channels // weights.shape[3]
        weights = weights.transpose(0, 3, 1, 2)
    else:  # [1, KH, KW, C*M] -> [C*M, 1, KH, KW]; output c*M+m reads input c
        kernel = weights.shape[1:3]
        group = in_channels
        weights = weights.transpose(3, 0, 1, 2)
    strides = (o["stride_h"], o["stride_w"])
    dilations = (o["dilation_h"], o["dilation_w"])
    inputs = [cv.value(op.inputs[0], _NCHW), cv.initializer(weights, f"{cv.graph.tensors[op.inputs[1]].name}__oihw")]
    if len(op.inputs) > 2 and op.inputs[2] >= 0:
        inputs.append(cv.value(op.inputs[2], _NATIVE))
    raw = cv.raw_output(op, _NCHW)
    cv.add_node(
        "Conv", inputs, raw,
        kernel_shape=list(kernel), strides=list(strides), dilations=list(dilations),
        pads=_spatial_pads(cv, op, kernel, strides, dilations), group=int(group),
    )
    cv.finish(op, raw, op.outputs[0], _NCHW)


def _max_pool(cv: _Converter, op: TFLiteOperator) -> None:
    """MAX_POOL_2D over H, W of an NHWC input (padding never wins the max)."""
    o = op.options
    kernel, strides = (o["filter_h"], o["filter_w"]), (o["stride_h"], o["stride_w"])
    raw = cv.raw_output(op, _NCHW)
    cv.add_node(
        "MaxPool", [cv.value(op.inputs[0], _NCHW)], raw, kernel_shape=list(kernel),
        strides=list(strides), pads=_spatial_pads(cv, op, kernel, strides, (1, 1)),
    )
    cv.finish(op, raw, op.outputs[0], _NCHW)


def _add(cv: _Converter, op: TFLiteOperator) -> None:
    """ADD with NumPy broadcasting, optional fused activation."""
    rank = len(cv.shape(op.outputs[0]))
    layout = cv.pick_layout(op.inputs, rank)
    a, b = (cv.value(i, layout) for i in op.inputs)
    raw = cv.raw_output(op, layout)
    cv.add_node("Add", [a, b], raw)
    cv.finish(op, raw, op.outputs[0], layout)


def _relu(cv: _Converter, op: TFLiteOperator) -> None:
    layout = cv.pick_layout(op.inputs, len(cv.shape(op.outputs[0])))
    cv.add_node("Relu", [cv.value(op.inputs[0], layout)], cv.new_value(op.outputs[0], layout))


def _prelu(cv: _Converter, op: TFLiteOperator) -> None:
    """PRELU ``max(x, 0) + alpha * min(x, 0)`` without ONNX ``PRelu``.

    onnxruntime's ``PRelu`` kernel is about twice as slow as a decomposition.
    Measured on the landmark model (onnxruntime 1.32, 2-core CPU), the form
    ``alpha * x + (1 - alpha) * Relu(x)`` (Relu, 2x Mul, Add) runs ~1.37 ms
    per call against ~1.78 ms for ``Relu(x) - alpha * Relu(-x)`` and ~3.9 ms
    for ``PRelu``, with identical outputs to 1e-6, so it is used here. Alpha
    must be constant; its TFLite shape (``[1, 1, C]`` in the landmark model,
    or ``[C]``) is broadcast against NHWC ``x`` and moved to NCHW as needed.
    """
    rank = len(cv.shape(op.outputs[0]))
    layout = cv.pick_layout(op.inputs[:1], rank)
    x = cv.value(op.inputs[0], layout)
    alpha = cv.constant(op.inputs[1], op, "alpha").astype(np.float32)
    if layout == _NCHW:
        alpha = alpha.reshape((1,) * (4 - alpha.ndim) + alpha.shape).transpose(_TO_NCHW)
    stem = cv.graph.tensors[op.outputs[0]].name
    a = cv.initializer(alpha, f"{stem}__alpha")
    one_minus_a = cv.initializer(np.float32(1.0) - alpha, f"{stem}__one_minus_alpha")
    pos = cv.add_node("Relu", [x], cv.temp(f"{stem}__relu"))
    pos = cv.add_node("Mul", [one_minus_a, pos], cv.temp(f"{stem}__relu_scaled"))
    lin = cv.add_node("Mul", [a, x], cv.temp(f"{stem}__alpha_x"))
    cv.add_node("Add", [lin, pos], cv.new_value(op.outputs[0], layout))


def _pad(cv: _Converter, op: TFLiteOperator) -> None:
    """PAD with zeros; paddings are a constant ``[rank, 2]`` int tensor."""
    paddings = cv.constant(op.inputs[1], op, "the paddings").astype(np.int64)
    rank = len(cv.shape(op.inputs[0]))
    layout = cv.pick_layout(op.inputs[:1], rank)
    if layout == _NCHW:
        paddings = paddings[list(_TO_NCHW)]
    pads = cv.initializer(np.concatenate([paddings[:, 0], paddings[:, 1]]), "pads")
    cv.add_node("Pad", [cv.value(op.inputs[0], layout), pads], cv.new_value(op.outputs[0], layout),
                mode="constant")


def _reshape(cv: _Converter, op: TFLiteOperator) -> None:
    """RESHAPE in the TFLite layout (element order matters)."""
    shape = cv.shape(op.outputs[0])
    if not shape or any(d <= 0 for d in shape):
        if len(op.inputs) > 1 and op.inputs[1] >= 0:
            shape = tuple(cv.constant(op.inputs[1], op, "the new shape").reshape(-1))
        else:
            shape = op.options.get("new_shape", ())
    target = cv.initializer(np.array(shape, np.int64), "shape")
    cv.add_node("Reshape", [cv.value(op.inputs[0], _NATIVE), target],
                cv.new_value(op.outputs[0], _NATIVE))


def _concat(cv: _Converter, op: TFLiteOperator) -> None:
    rank = len(cv.shape(op.outputs[0]))
    axis = op.options["axis"] % rank
    layout = cv.pick_layout(op.inputs, rank)
    if layout == _NCHW and any(i in cv.consts for i in op.inputs):
        layout = _NATIVE
    if layout == _NCHW:
        axis = _NHWC_AXIS_TO_NCHW[axis]
    raw = cv.raw_output(op, layout)
    cv.add_node("Concat", [cv.value(i, layout) for i in op.inputs], raw, axis=axis)
    cv.finish(op, raw, op.outputs[0], layout)


def _dequantize(cv: _Converter, op: TFLiteOperator) -> None:
    """DEQUANTIZE of a constant float16 tensor: folded to a float32 constant."""
    source = cv.graph.tensors[op.inputs[0]]
    if source.data is None or source.type_name != "FLOAT16":
        raise ValueError(
            f"DEQUANTIZE (operator #{op.index}) in model {cv.model_name!r}: only "
            f"constant FLOAT16 inputs are supported, got {source.type_name} "
            f"{'constant' if source.data is not None else 'activation'} {source.name!r}"
        )
    cv.consts[op.outputs[0]] = source.data.astype(np.float32)


_OpConverter = Callable[[_Converter, TFLiteOperator], None]

_HANDLERS: Mapping[str, _OpConverter] = {
    "ADD": _add,
    "CONCATENATION": _concat,
    "CONV_2D": _conv,
    "DEPTHWISE_CONV_2D": _conv,
    "DEQUANTIZE": _dequantize,
    "MAX_POOL_2D": _max_pool,
    "PAD": _pad,
    "PRELU": _prelu,
    "RELU": _relu,
    "RESHAPE": _reshape,
}

#: The TFLite builtin operators this converter handles.
SUPPORTED_OPS: tuple[str, ...] = tuple(sorted(_HANDLERS))


def op_converter(op_name: str, model_name: str, op_index: int | None = None) -> _OpConverter:
    """Return the converter for TFLite operator ``op_name``.

    Raises:
        ValueError: naming the operator and the model when it is unsupported.
    """
    handler = _HANDLERS.get(op_name)
    if handler is None:
        where = f" (operator #{op_index})" if op_index is not None else ""
        raise ValueError(
            f"unsupported TFLite operator {op_name}{where} in model {model_name!r}; "
            f"supported operators: {', '.join(SUPPORTED_OPS)}"
        )
    return handler


def _value_info(name: str, shape: tuple[int, ...]) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, list(shape))


def tflite_to_onnx_model(tflite_bytes: bytes, model_name: str | None = None,
                         graph_name: str | None = None) -> onnx.ModelProto:
    """Convert a float TFLite model to an ONNX model (opset 17).

    Args:
        tflite_bytes: the ``.tflite`` file contents.
        model_name: used in error messages; defaults to the subgraph name.
        graph_name: ONNX graph name; defaults to the subgraph name.

    Returns:
        A checked ``onnx.ModelProto`` whose inputs and outputs have the TFLite
        names, shapes (NHWC input) and dtype float32. ``metadata_props`` is
        left empty; :func:`convert_tflite` fills it.

    Raises:
        ValueError: unsupported operator, non-float32 interface, quantized
            activations, or a malformed model.
    """
    graph = read_tflite(tflite_bytes)
    model_name = model_name or graph.name or "<unnamed>"
    for index in (*graph.inputs, *graph.outputs):
        tensor = graph.tensors[index]
        if tensor.type_name != "FLOAT32" or tensor.quantized:
            raise ValueError(
                f"model {model_name!r}: input/output {tensor.name!r} is {tensor.type_name}"
                f"{' (quantized)' if tensor.quantized else ''}; only float32 models are supported"
            )
    for op in graph.operators:  # refuse before doing any work
        op_converter(op.op_name, model_name, op.index)
    cv = _Converter(graph, model_name)
    for index in graph.inputs:
        cv.values[index] = {_NATIVE: graph.tensors[index].name}
    for op in graph.operators:
        LOG.debug("operator #%d %s", op.index, op.op_name)
        op_converter(op.op_name, model_name, op.index)(cv, op)
    for index in graph.outputs:
        name = graph.tensors[index].name
        if cv.values.get(index, {}).get(_NATIVE) == name:
            continue
        if cv.has_layout(index, _NCHW):
            cv.add_node("Transpose", [cv.values[index][_NCHW]], name, perm=list(_TO_NHWC))
        else:
            cv.add_node("Identity", [cv.value(index, _NATIVE)], name)
    onnx_graph = helper.make_graph(
        cv.nodes,
        graph_name or graph.name or "tflite_graph",
        [_value_info(graph.tensors[i].name, graph.tensors[i].shape) for i in graph.inputs],
        [_value_info(graph.tensors[i].name, graph.tensors[i].shape) for i in graph.outputs],
        initializer=cv.initializers,
    )
    model = helper.make_model(
        onnx_graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name=PRODUCER_NAME,
        producer_version=PRODUCER_VERSION,
        ir_version=IR_VERSION,
    )
    if graph.description:
        model.doc_string = f"Converted from TFLite model {graph.description!r}"
    onnx.checker.check_model(model, full_check=True)
    LOG.info(
        "converted TFLite model %r: %d TFLite operators -> %d ONNX nodes, %d initializers",
        model_name, len(graph.operators), len(cv.nodes), len(cv.initializers),
    )
    return model


def convert_tflite(tflite_path: str | os.PathLike, onnx_path: str | os.PathLike,
                   graph_name: str, metadata: Mapping[str, str]) -> ConvertedModel:
    """Convert ``tflite_path`` and write the ONNX model to ``onnx_path``.

    Args:
        tflite_path: source ``.tflite`` file (float32 model, fp16 weights OK).
        onnx_path: destination; parent directories are created.
        graph_name: ONNX graph name, also stored as metadata ``graph_name``.
        metadata: extra ``metadata_props`` (str -> str); the keys in
            :data:`RESERVED_METADATA_KEYS` are set by the converter (the
            source's sha256 among them) and may not be given.

    Returns:
        A :class:`ConvertedModel` describing the written file.

    Raises:
        FileNotFoundError: ``tflite_path`` does not exist.
        TypeError: ``graph_name`` or a metadata key/value is not a ``str``.
        ValueError: empty ``graph_name``, a reserved metadata key, or a model
            the converter cannot handle (see :func:`tflite_to_onnx_model`).
    """
    tflite_path, onnx_path = Path(tflite_path), Path(onnx_path)
    if not isinstance(graph_name, str):
        raise TypeError(f"graph_name must be a str, got {type(graph_name).__name__}")
    if not graph_name:
        raise ValueError("graph_name must not be empty")
    for key, value in metadata.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise TypeError(f"metadata must map str to str, got {key!r}: {value!r}")
        if key in RESERVED_METADATA_KEYS:
            raise ValueError(f"metadata key {key!r} is reserved for the converter")
    if not tflite_path.is_file():
        raise FileNotFoundError(f"TFLite model not found: {tflite_path}")
    data = tflite_path.read_bytes()
    model = tflite_to_onnx_model(data, model_name=tflite_path.name, graph_name=graph_name)
    props = {META_GRAPH_NAME: graph_name, META_SOURCE_SHA256: hashlib.sha256(data).hexdigest()}
    props.update({k: metadata[k] for k in sorted(metadata)})
    helper.set_model_props(model, props)
    onnx.checker.check_model(model)
    payload = model.SerializeToString(deterministic=True)
    onnx_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = onnx_path.with_name(onnx_path.name + ".tmp")
    tmp.write_bytes(payload)
    os.replace(tmp, onnx_path)
    result = ConvertedModel(
        onnx_path=onnx_path,
        graph_name=graph_name,
        input_names=tuple(i.name for i in model.graph.input),
        input_shapes=tuple(_dims(i) for i in model.graph.input),
        output_names=tuple(o.name for o in model.graph.output),
        output_shapes=tuple(_dims(o) for o in model.graph.output),
        sha256=hashlib.sha256(payload).hexdigest(),
    )
    LOG.info("wrote %s (%d bytes, sha256 %s)", onnx_path, len(payload), result.sha256[:12])
    return result


def _dims(info: onnx.ValueInfoProto) -> tuple[int, ...]:
    return tuple(d.dim_value for d in info.type.tensor_type.shape.dim)
