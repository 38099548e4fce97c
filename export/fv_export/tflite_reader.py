"""Read a TFLite flatbuffer into small, plain Python objects.

This module only *reads*: it turns the flatbuffer (parsed with the ``tflite``
package, ``tflite.Model.GetRootAsModel``) into frozen dataclasses that the
converter in :mod:`fv_export.tflite_to_onnx` walks. Constant tensors carry
their contents as NumPy arrays in the TFLite layout and dtype (for example
float16 ``[O, KH, KW, I]`` convolution weights); nothing is converted here.

Only the builtin options of the operators the converter supports are decoded;
any other operator is still listed (with empty options) so that the converter
can refuse it with a message that names it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np
import tflite

LOG = logging.getLogger(__name__)

#: TFLite builtin operator code -> name, e.g. ``3 -> "CONV_2D"``.
BUILTIN_OP_NAMES: Mapping[int, str] = MappingProxyType(
    {
        value: name
        for name, value in vars(tflite.BuiltinOperator).items()
        if not name.startswith("_") and isinstance(value, int)
    }
)

_TENSOR_TYPE_NAMES: Mapping[int, str] = MappingProxyType(
    {
        value: name
        for name, value in vars(tflite.TensorType).items()
        if not name.startswith("_") and isinstance(value, int)
    }
)

# TFLite TensorType name -> NumPy dtype, for the types whose bytes we can read.
_NUMPY_DTYPES: Mapping[str, np.dtype] = MappingProxyType(
    {
        "FLOAT32": np.dtype("<f4"),
        "FLOAT16": np.dtype("<f2"),
        "FLOAT64": np.dtype("<f8"),
        "INT8": np.dtype("i1"),
        "UINT8": np.dtype("u1"),
        "INT16": np.dtype("<i2"),
        "INT32": np.dtype("<i4"),
        "INT64": np.dtype("<i8"),
        "BOOL": np.dtype("?"),
    }
)

# Operator name -> (options class in the ``tflite`` package, {key: getter}).
_OPTION_FIELDS: Mapping[str, tuple[str, Mapping[str, str]]] = MappingProxyType(
    {
        "CONV_2D": (
            "Conv2DOptions",
            {
                "padding": "Padding",
                "stride_h": "StrideH",
                "stride_w": "StrideW",
                "dilation_h": "DilationHFactor",
                "dilation_w": "DilationWFactor",
                "fused_activation": "FusedActivationFunction",
            },
        ),
        "DEPTHWISE_CONV_2D": (
            "DepthwiseConv2DOptions",
            {
                "padding": "Padding",
                "stride_h": "StrideH",
                "stride_w": "StrideW",
                "dilation_h": "DilationHFactor",
                "dilation_w": "DilationWFactor",
                "depth_multiplier": "DepthMultiplier",
                "fused_activation": "FusedActivationFunction",
            },
        ),
        "MAX_POOL_2D": (
            "Pool2DOptions",
            {
                "padding": "Padding",
                "stride_h": "StrideH",
                "stride_w": "StrideW",
                "filter_h": "FilterHeight",
                "filter_w": "FilterWidth",
                "fused_activation": "FusedActivationFunction",
            },
        ),
        "ADD": ("AddOptions", {"fused_activation": "FusedActivationFunction"}),
        "CONCATENATION": (
            "ConcatenationOptions",
            {"axis": "Axis", "fused_activation": "FusedActivationFunction"},
        ),
        "RESHAPE": ("ReshapeOptions", {"new_shape": "NewShapeAsNumpy"}),
    }
)


@dataclass(frozen=True)
class TFLiteTensor:
    """One tensor of the subgraph.

    Attributes:
        index: position in the subgraph's tensor list.
        name: the tensor's name (UTF-8 decoded).
        shape: static shape in the TFLite layout (NHWC for images); ``()``
            for a scalar.
        type_name: TFLite type, e.g. ``"FLOAT32"`` or ``"FLOAT16"``.
        data: contents of a constant tensor (dtype as stored, ``shape``), or
            ``None`` for an activation or graph input.
        quantized: whether the tensor carries quantization parameters.
    """

    index: int
    name: str
    shape: tuple[int, ...]
    type_name: str
    data: np.ndarray | None = field(default=None, compare=False, repr=False)
    quantized: bool = False

    @property
    def is_constant(self) -> bool:
        """True when the tensor's contents are stored in the model."""
        return self.data is not None


@dataclass(frozen=True)
class TFLiteOperator:
    """One operator of the subgraph, in execution order.

    Attributes:
        index: position in the subgraph's operator list.
        op_name: builtin name such as ``"CONV_2D"``, or ``"CUSTOM:<code>"``.
        builtin_code: the builtin operator code (``32`` for custom ops).
        inputs: tensor indices; ``-1`` marks an omitted optional input.
        outputs: tensor indices.
        options: decoded builtin options (see ``_OPTION_FIELDS``); empty for
            operators the converter does not support.
    """

    index: int
    op_name: str
    builtin_code: int
    inputs: tuple[int, ...]
    outputs: tuple[int, ...]
    options: Mapping[str, Any]


@dataclass(frozen=True)
class TFLiteGraph:
    """The single subgraph of a TFLite model, with model-level facts.

    Attributes:
        name: subgraph name, falling back to the model description.
        description: the model's description string ("" if none).
        schema_version: the TFLite schema version of the file.
        tensors: all tensors, indexed by ``TFLiteTensor.index``.
        operators: operators in execution order.
        inputs: indices of the graph inputs.
        outputs: indices of the graph outputs.
    """

    name: str
    description: str
    schema_version: int
    tensors: tuple[TFLiteTensor, ...]
    operators: tuple[TFLiteOperator, ...]
    inputs: tuple[int, ...]
    outputs: tuple[int, ...]


def _decode(raw: bytes | None) -> str:
    return raw.decode("utf-8", errors="replace") if raw else ""


def _int_tuple(length: int, as_numpy) -> tuple[int, ...]:
    """Read a flatbuffer int vector; the generated code returns 0 when empty."""
    if length == 0:
        return ()
    return tuple(int(v) for v in as_numpy())


def _buffer_bytes(model: tflite.Model, data: bytes, buffer_index: int) -> bytes | None:
    """Bytes of buffer ``buffer_index``; ``None`` when the buffer is empty."""
    if buffer_index <= 0 or buffer_index >= model.BuffersLength():
        return None
    buf = model.Buffers(buffer_index)
    if buf.DataLength() > 0:
        return buf.DataAsNumpy().tobytes()
    # Files over 2 GiB keep large buffers outside the flatbuffer; offset 1 is
    # a placeholder used by the writer.
    offset, size = int(buf.Offset()), int(buf.Size())
    if offset > 1 and size > 0:
        if offset + size > len(data):
            raise ValueError(
                f"TFLite buffer {buffer_index} points past the end of the file"
            )
        return data[offset : offset + size]
    return None


def _read_tensor(model: tflite.Model, data: bytes, tensor, index: int) -> TFLiteTensor:
    shape = _int_tuple(tensor.ShapeLength(), tensor.ShapeAsNumpy)
    type_name = _TENSOR_TYPE_NAMES.get(tensor.Type(), f"TYPE_{tensor.Type()}")
    name = _decode(tensor.Name()) or f"tensor_{index}"
    quant = tensor.Quantization()
    quantized = bool(quant is not None and quant.ScaleLength() > 0)
    raw = _buffer_bytes(model, data, tensor.Buffer())
    array = None
    if raw is not None:
        dtype = _NUMPY_DTYPES.get(type_name)
        if dtype is None:
            raise ValueError(
                f"constant tensor {name!r} has TFLite type {type_name}, which "
                "this reader cannot decode"
            )
        count = int(np.prod(shape, dtype=np.int64)) if shape else 1
        if len(raw) != count * dtype.itemsize:
            raise ValueError(
                f"constant tensor {name!r}: buffer holds {len(raw)} bytes, "
                f"shape {shape} of {type_name} needs {count * dtype.itemsize}"
            )
        array = np.frombuffer(raw, dtype=dtype).reshape(shape).copy()
        array.setflags(write=False)
    return TFLiteTensor(index, name, shape, type_name, array, quantized)


def _read_options(op, op_name: str) -> Mapping[str, Any]:
    spec = _OPTION_FIELDS.get(op_name)
    if spec is None:
        return MappingProxyType({})
    class_name, getters = spec
    table = op.BuiltinOptions()
    expected_type = getattr(tflite.BuiltinOptions, class_name)
    if table is None or op.BuiltinOptionsType() != expected_type:
        if op_name == "RESHAPE":  # new shape may come from the second input
            return MappingProxyType({})
        raise ValueError(f"{op_name} operator has no {class_name}")
    options = getattr(tflite, class_name)()
    options.Init(table.Bytes, table.Pos)
    decoded: dict[str, Any] = {}
    for key, getter in getters.items():
        value = getattr(options, getter)()
        if key == "new_shape":
            value = tuple(int(v) for v in value) if not isinstance(value, int) else ()
        decoded[key] = value
    return MappingProxyType(decoded)


def read_tflite(data: bytes) -> TFLiteGraph:
    """Parse a TFLite flatbuffer.

    Args:
        data: the whole ``.tflite`` file.

    Returns:
        The model's only subgraph as a :class:`TFLiteGraph`.

    Raises:
        ValueError: the bytes are not a TFLite model, the model has more or
            fewer than one subgraph, or a constant tensor cannot be decoded.
    """
    if len(data) < 8 or data[4:8] != b"TFL3":
        raise ValueError("not a TFLite flatbuffer (missing 'TFL3' identifier)")
    model = tflite.Model.GetRootAsModel(data, 0)
    if model.SubgraphsLength() != 1:
        raise ValueError(
            f"expected a TFLite model with one subgraph, got {model.SubgraphsLength()}"
        )
    graph = model.Subgraphs(0)
    description = _decode(model.Description())
    tensors = tuple(
        _read_tensor(model, data, graph.Tensors(i), i) for i in range(graph.TensorsLength())
    )
    op_codes = []
    for i in range(model.OperatorCodesLength()):
        code = model.OperatorCodes(i)
        # Schema 3a+: the real code is the larger of the two fields.
        builtin = max(int(code.BuiltinCode()), int(code.DeprecatedBuiltinCode()))
        name = BUILTIN_OP_NAMES.get(builtin, f"BUILTIN_{builtin}")
        if name == "CUSTOM":
            name = f"CUSTOM:{_decode(code.CustomCode())}"
        op_codes.append((builtin, name))
    operators = []
    for i in range(graph.OperatorsLength()):
        op = graph.Operators(i)
        builtin, name = op_codes[op.OpcodeIndex()]
        operators.append(
            TFLiteOperator(
                index=i,
                op_name=name,
                builtin_code=builtin,
                inputs=_int_tuple(op.InputsLength(), op.InputsAsNumpy),
                outputs=_int_tuple(op.OutputsLength(), op.OutputsAsNumpy),
                options=_read_options(op, name),
            )
        )
    result = TFLiteGraph(
        name=_decode(graph.Name()) or description,
        description=description,
        schema_version=int(model.Version()),
        tensors=tensors,
        operators=tuple(operators),
        inputs=_int_tuple(graph.InputsLength(), graph.InputsAsNumpy),
        outputs=_int_tuple(graph.OutputsLength(), graph.OutputsAsNumpy),
    )
    LOG.debug(
        "read TFLite graph %r: %d tensors, %d operators",
        result.name,
        len(tensors),
        len(operators),
    )
    return result
