"""Parity tests of fv_export.tflite_to_onnx against the LiteRT interpreter.

The two MediaPipe models live in ``shared/data/mediapipe`` (beside the
repository, or set ``FV_MEDIAPIPE_DIR``); those tests skip when the folder or
``ai_edge_litert`` is missing. The small synthetic TFLite models built here
with the flatbuffer builder need only ``tflite`` (and LiteRT for parity).

Normalisation (from the models' TFLITE_METADATA): the detector takes RGB in
[-1, 1] (mean 127.5, std 127.5); the landmark model takes RGB in [0, 1]
(mean 0, std 255).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from synthetic import find_mediapipe_dir, synthetic_face_drawing

pytest.importorskip("tflite")
import flatbuffers  # noqa: E402  (a dependency of tflite)
import tflite  # noqa: E402

from fv_export.tflite_to_onnx import (  # noqa: E402
    OPSET,
    ConvertedModel,
    convert_tflite,
    op_converter,
    tflite_to_onnx_model,
)

DETECTOR = "face_detection_short_range.tflite"
LANDMARKS = "face_landmark.tflite"
PX_TOL = 0.5  # required: outputs are pixels of the model input
FLOAT_TOL = 1e-2  # tighter guard; observed differences are ~1e-4
SIGMOID_TOL = 1e-3


def _interpreter(path: Path):
    litert = pytest.importorskip("ai_edge_litert.interpreter", reason="ai_edge_litert not installed")
    interp = litert.Interpreter(model_path=str(path), num_threads=1)
    interp.allocate_tensors()
    return interp


def _run_litert(interp, x: np.ndarray) -> dict[str, np.ndarray]:
    interp.set_tensor(interp.get_input_details()[0]["index"], x)
    interp.invoke()
    return {d["name"]: interp.get_tensor(d["index"]).copy() for d in interp.get_output_details()}


def _run_onnx(path: Path, x: np.ndarray) -> dict[str, np.ndarray]:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(None, {session.get_inputs()[0].name: x})))


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x.astype(np.float64), -80, 80)))


# ------------------------------------------------------------------ images


def _uv_visualization(size: int, folder: Path) -> np.ndarray:
    import cv2

    path = folder / "canonical_face_model_uv_visualization.png"
    if not path.is_file():
        pytest.skip(f"{path} missing")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return cv2.cvtColor(cv2.resize(bgr, (size, size), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)


MODEL_SPECS = {
    # file: (input side, normalisation lo, hi, coordinate output, score output)
    DETECTOR: (128, -1.0, 1.0, "regressors", "classificators"),
    LANDMARKS: (192, 0.0, 1.0, "conv2d_21", "conv2d_31"),
}


def _normalise(rgb: np.ndarray, lo: float, hi: float) -> np.ndarray:
    x = rgb.astype(np.float32) / 255.0 * (hi - lo) + lo
    return x[None].astype(np.float32)


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def mediapipe_dir() -> Path:
    folder = find_mediapipe_dir()
    if folder is None:
        pytest.skip("MediaPipe models not found (shared/data/mediapipe or FV_MEDIAPIPE_DIR)")
    return folder


@pytest.fixture(scope="module")
def converted(mediapipe_dir, tmp_path_factory) -> dict[str, ConvertedModel]:
    out = tmp_path_factory.mktemp("onnx")
    return {
        name: convert_tflite(mediapipe_dir / name, out / name.replace(".tflite", ".onnx"),
                             graph_name=name.removesuffix(".tflite"), metadata={"source": name})
        for name in MODEL_SPECS
    }


def _inputs(kind: str, name: str, folder: Path) -> np.ndarray:
    side, lo, hi, _, _ = MODEL_SPECS[name]
    rng = np.random.default_rng(1234 if kind == "random" else 4321)
    if kind == "synthetic_face":
        return _normalise(synthetic_face_drawing(side), lo, hi)
    if kind == "uv_visualization":
        return _normalise(_uv_visualization(side, folder), lo, hi)
    if kind == "random":
        return rng.uniform(lo, hi, (1, side, side, 3)).astype(np.float32)
    if kind == "random_pm1":  # [-1, 1] for both, outside the landmark range
        return rng.uniform(-1.0, 1.0, (1, side, side, 3)).astype(np.float32)
    raise AssertionError(kind)


# ------------------------------------------------------------------- tests
@pytest.mark.parametrize("name", list(MODEL_SPECS))
@pytest.mark.parametrize("kind", ["synthetic_face", "uv_visualization", "random", "random_pm1"])
def test_parity_with_litert(converted, mediapipe_dir, name, kind):
    _, _, _, coord_name, score_name = MODEL_SPECS[name]
    x = _inputs(kind, name, mediapipe_dir)
    ref = _run_litert(_interpreter(mediapipe_dir / name), x)
    got = _run_onnx(converted[name].onnx_path, x)
    assert set(got) == set(ref)
    for key in ref:
        assert got[key].shape == ref[key].shape and got[key].dtype == np.float32
        assert np.isfinite(got[key]).all()
    coord_diff = float(np.abs(got[coord_name] - ref[coord_name]).max())
    assert coord_diff < PX_TOL, f"{name} {coord_name}: {coord_diff} px"
    assert coord_diff < FLOAT_TOL, f"{name} {coord_name}: {coord_diff} (expected float-level parity)"
    score_diff = float(np.abs(_sigmoid(got[score_name]) - _sigmoid(ref[score_name])).max())
    assert score_diff < SIGMOID_TOL, f"{name} {score_name}: sigmoid differs by {score_diff}"
    assert float(np.abs(got[score_name] - ref[score_name]).max()) < FLOAT_TOL


def test_interface_matches_tflite(converted, mediapipe_dir):
    import onnx

    expected = {
        DETECTOR: ("input", (1, 128, 128, 3), {"regressors": (1, 896, 16), "classificators": (1, 896, 1)}),
        LANDMARKS: ("input_1", (1, 192, 192, 3), {"conv2d_21": (1, 1, 1, 1404), "conv2d_31": (1, 1, 1, 1)}),
    }
    for name, result in converted.items():
        interp = _interpreter(mediapipe_dir / name)
        detail = interp.get_input_details()[0]
        in_name, in_shape, outputs = expected[name]
        assert result.input_names == (detail["name"],) == (in_name,)
        assert result.input_shapes == (tuple(detail["shape"]),) == (in_shape,)
        litert_outputs = {d["name"]: tuple(d["shape"]) for d in interp.get_output_details()}
        assert dict(zip(result.output_names, result.output_shapes)) == litert_outputs == outputs
        model = onnx.load(str(result.onnx_path))
        onnx.checker.check_model(model, full_check=True)
        assert model.graph.name == result.graph_name == name.removesuffix(".tflite")
        assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [OPSET]
        props = {p.key: p.value for p in model.metadata_props}
        assert props["fv.graph_name"] == result.graph_name
        assert props["source"] == name
        assert props["fv.source_sha256"] == hashlib.sha256((mediapipe_dir / name).read_bytes()).hexdigest()
        assert "PRelu" not in {n.op_type for n in model.graph.node}
        assert result.sha256 == hashlib.sha256(result.onnx_path.read_bytes()).hexdigest()


def test_output_is_deterministic(converted, mediapipe_dir, tmp_path):
    for name, first in converted.items():
        again = convert_tflite(mediapipe_dir / name, tmp_path / "again.onnx",
                               graph_name=first.graph_name, metadata={"source": name})
        assert again.sha256 == first.sha256
        assert (tmp_path / "again.onnx").read_bytes() == first.onnx_path.read_bytes()


# ---------------------------------------------- synthetic TFLite flatbuffers
def _options(builder, name: str, **fields):
    getattr(tflite, f"{name}Start")(builder)
    for key, value in fields.items():
        getattr(tflite, f"{name}Add{key}")(builder, value)
    return getattr(tflite.BuiltinOptions, name), getattr(tflite, f"{name}End")(builder)


def _build_tflite(tensors, operators, inputs, outputs) -> bytes:
    """Serialise a one-subgraph TFLite model.

    ``tensors``: ``(name, shape, TensorType, data-or-None)``; ``operators``:
    ``(builtin code, version, inputs, outputs, options-callable-or-None)``.
    """
    b = flatbuffers.Builder(4096)
    codes = sorted({(op[0], op[1]) for op in operators})
    buffers = [None] + [t[3] for t in tensors if t[3] is not None]
    buffer_offsets = []
    for data in buffers:
        vec = None
        if data is not None:
            payload = np.ascontiguousarray(data).tobytes()
            b.StartVector(1, len(payload), 16)
            b.head -= len(payload)
            b.Bytes[b.head:b.head + len(payload)] = payload
            vec = b.EndVector()
        tflite.BufferStart(b)
        if vec is not None:
            tflite.BufferAddData(b, vec)
        buffer_offsets.append(tflite.BufferEnd(b))
    tensor_offsets, next_buffer = [], 1
    for name, shape, ttype, data in tensors:
        name_off = b.CreateString(name)
        shape_off = b.CreateNumpyVector(np.array(shape, np.int32))
        tflite.TensorStart(b)
        tflite.TensorAddShape(b, shape_off)
        tflite.TensorAddType(b, ttype)
        tflite.TensorAddName(b, name_off)
        tflite.TensorAddBuffer(b, next_buffer if data is not None else 0)
        next_buffer += data is not None
        tensor_offsets.append(tflite.TensorEnd(b))
    op_offsets = []
    for code, version, ins, outs, make_options in operators:
        opts = make_options(b) if make_options else None
        ins_off = b.CreateNumpyVector(np.array(ins, np.int32))
        outs_off = b.CreateNumpyVector(np.array(outs, np.int32))
        tflite.OperatorStart(b)
        tflite.OperatorAddOpcodeIndex(b, codes.index((code, version)))
        tflite.OperatorAddInputs(b, ins_off)
        tflite.OperatorAddOutputs(b, outs_off)
        if opts:
            tflite.OperatorAddBuiltinOptionsType(b, opts[0])
            tflite.OperatorAddBuiltinOptions(b, opts[1])
        op_offsets.append(tflite.OperatorEnd(b))

    def vector(offsets):
        b.StartVector(4, len(offsets), 4)
        for off in reversed(offsets):
            b.PrependUOffsetTRelative(off)
        return b.EndVector()

    tensors_vec, ops_vec = vector(tensor_offsets), vector(op_offsets)
    in_vec = b.CreateNumpyVector(np.array(inputs, np.int32))
    out_vec = b.CreateNumpyVector(np.array(outputs, np.int32))
    graph_name = b.CreateString("synthetic")
    tflite.SubGraphStart(b)
    tflite.SubGraphAddTensors(b, tensors_vec)
    tflite.SubGraphAddInputs(b, in_vec)
    tflite.SubGraphAddOutputs(b, out_vec)
    tflite.SubGraphAddOperators(b, ops_vec)
    tflite.SubGraphAddName(b, graph_name)
    subgraph = tflite.SubGraphEnd(b)
    code_offsets = []
    for code, version in codes:
        tflite.OperatorCodeStart(b)
        tflite.OperatorCodeAddDeprecatedBuiltinCode(b, min(code, 127))
        tflite.OperatorCodeAddBuiltinCode(b, code)
        tflite.OperatorCodeAddVersion(b, version)
        code_offsets.append(tflite.OperatorCodeEnd(b))
    codes_vec, graphs_vec, buffers_vec = vector(code_offsets), vector([subgraph]), vector(buffer_offsets)
    description = b.CreateString("fv synthetic test model")
    tflite.ModelStart(b)
    tflite.ModelAddVersion(b, 3)
    tflite.ModelAddOperatorCodes(b, codes_vec)
    tflite.ModelAddSubgraphs(b, graphs_vec)
    tflite.ModelAddDescription(b, description)
    tflite.ModelAddBuffers(b, buffers_vec)
    b.Finish(tflite.ModelEnd(b), file_identifier=b"TFL3")
    return bytes(b.Output())


F32, F16, I32 = tflite.TensorType.FLOAT32, tflite.TensorType.FLOAT16, tflite.TensorType.INT32
OP = tflite.BuiltinOperator
SAME, VALID = tflite.Padding.SAME, tflite.Padding.VALID
ACT = tflite.ActivationFunctionType


def _all_ops_model() -> bytes:
    """Every supported op once, on awkward shapes: odd sizes with SAME and
    stride 2 (asymmetric pads), depth multiplier 2, fused RELU6, 3-D PReLU
    alpha, broadcast constant ADD, PAD, CONCATENATION and RESHAPE."""
    rng = np.random.default_rng(7)
    w1 = rng.normal(0, 0.5, (6, 3, 3, 4)).astype(np.float16)
    b1 = rng.normal(0, 0.5, (6,)).astype(np.float16)
    tensors = [
        ("x", (1, 9, 9, 4), F32, None),                                      # 0
        ("w1_fp16", w1.shape, F16, w1), ("b1_fp16", b1.shape, F16, b1),       # 1, 2
        ("w1", w1.shape, F32, None), ("b1", b1.shape, F32, None),             # 3, 4
        ("conv", (1, 5, 5, 6), F32, None),                                    # 5
        ("alpha", (1, 1, 6), F32, rng.uniform(-0.5, 0.5, (1, 1, 6)).astype(np.float32)),  # 6
        ("prelu", (1, 5, 5, 6), F32, None),                                   # 7
        ("dw_w", (1, 3, 3, 12), F32, rng.normal(0, 0.5, (1, 3, 3, 12)).astype(np.float32)),  # 8
        ("dw_b", (12,), F32, rng.normal(0, 0.5, (12,)).astype(np.float32)),  # 9
        ("dw", (1, 3, 3, 12), F32, None),                                     # 10
        ("pool", (1, 2, 2, 12), F32, None),                                   # 11
        ("paddings", (4, 2), I32, np.array([[0, 0], [1, 0], [0, 1], [0, 2]], np.int32)),  # 12
        ("pad", (1, 3, 3, 14), F32, None),                                    # 13
        ("bias14", (14,), F32, rng.normal(0, 1, (14,)).astype(np.float32)),  # 14
        ("add", (1, 3, 3, 14), F32, None),                                    # 15
        ("relu", (1, 3, 3, 14), F32, None),                                   # 16
        ("concat", (1, 3, 3, 28), F32, None),                                 # 17
        ("shape", (3,), I32, np.array([1, 63, 4], np.int32)),                # 18
        ("reshaped", (1, 63, 4), F32, None),                                  # 19
    ]
    conv = lambda b: _options(b, "Conv2DOptions", Padding=SAME, StrideH=2, StrideW=2,  # noqa: E731
                              DilationHFactor=1, DilationWFactor=1, FusedActivationFunction=ACT.RELU6)
    dw = lambda b: _options(b, "DepthwiseConv2DOptions", Padding=SAME, StrideH=2, StrideW=2,  # noqa: E731
                            DepthMultiplier=2, DilationHFactor=1, DilationWFactor=1)
    pool = lambda b: _options(b, "Pool2DOptions", Padding=SAME, StrideH=2, StrideW=2,  # noqa: E731
                              FilterHeight=2, FilterWidth=2)
    add = lambda b: _options(b, "AddOptions", FusedActivationFunction=ACT.NONE)  # noqa: E731
    concat = lambda b: _options(b, "ConcatenationOptions", Axis=-1)  # noqa: E731
    reshape = lambda b: _options(b, "ReshapeOptions")  # noqa: E731
    operators = [
        (OP.DEQUANTIZE, 2, [1], [3], None),
        (OP.DEQUANTIZE, 2, [2], [4], None),
        (OP.CONV_2D, 1, [0, 3, 4], [5], conv),
        (OP.PRELU, 1, [5, 6], [7], None),
        (OP.DEPTHWISE_CONV_2D, 1, [7, 8, 9], [10], dw),
        (OP.MAX_POOL_2D, 1, [10], [11], pool),
        (OP.PAD, 1, [11, 12], [13], None),
        (OP.ADD, 1, [13, 14], [15], add),
        (OP.RELU, 1, [15], [16], None),
        (OP.CONCATENATION, 1, [16, 15], [17], concat),
        (OP.RESHAPE, 1, [17, 18], [19], reshape),
    ]
    return _build_tflite(tensors, operators, inputs=[0], outputs=[19, 10])


def test_synthetic_all_ops_matches_litert(tmp_path):
    litert = pytest.importorskip("ai_edge_litert.interpreter", reason="ai_edge_litert not installed")
    path = tmp_path / "all_ops.tflite"
    path.write_bytes(_all_ops_model())
    result = convert_tflite(path, tmp_path / "all_ops.onnx", graph_name="all_ops", metadata={})
    assert result.output_names == ("reshaped", "dw")
    assert result.output_shapes == ((1, 63, 4), (1, 3, 3, 12))
    interp = litert.Interpreter(model_path=str(path), num_threads=1)
    interp.allocate_tensors()
    x = np.random.default_rng(3).uniform(-1, 1, (1, 9, 9, 4)).astype(np.float32)
    ref, got = _run_litert(interp, x), _run_onnx(result.onnx_path, x)
    for key in ("reshaped", "dw"):
        np.testing.assert_allclose(got[key], ref[key], atol=1e-4, rtol=1e-4, err_msg=key)


def test_unsupported_op_in_model_raises_clear_error(tmp_path):
    data = _build_tflite(
        [("x", (1, 4), F32, None), ("y", (1, 4), F32, None)],
        [(OP.LOGISTIC, 1, [0], [1], None)], inputs=[0], outputs=[1],
    )
    path = tmp_path / "has_logistic.tflite"
    path.write_bytes(data)
    with pytest.raises(ValueError, match=r"unsupported TFLite operator LOGISTIC .*has_logistic\.tflite"):
        convert_tflite(path, tmp_path / "out.onnx", graph_name="g", metadata={})
    assert not (tmp_path / "out.onnx").exists()
    with pytest.raises(ValueError, match="LOGISTIC.*'synthetic'"):
        tflite_to_onnx_model(data)


def test_op_dispatch_rejects_unknown_op():
    with pytest.raises(ValueError, match=r"unsupported TFLite operator FAKE_OP .*'my_model'.*CONV_2D"):
        op_converter("FAKE_OP", "my_model")
    assert callable(op_converter("PRELU", "my_model"))


def test_user_errors(tmp_path):
    path = tmp_path / "m.tflite"
    path.write_bytes(_build_tflite([("x", (1, 4), F32, None), ("y", (1, 4), F32, None)],
                                   [(OP.RELU, 1, [0], [1], None)], inputs=[0], outputs=[1]))
    with pytest.raises(ValueError, match="reserved"):
        convert_tflite(path, tmp_path / "o.onnx", "g", {"fv.graph_name": "x"})
    with pytest.raises(TypeError, match="str to str"):
        convert_tflite(path, tmp_path / "o.onnx", "g", {"k": 1})
    with pytest.raises(ValueError, match="graph_name"):
        convert_tflite(path, tmp_path / "o.onnx", "", {})
    with pytest.raises(FileNotFoundError):
        convert_tflite(tmp_path / "missing.tflite", tmp_path / "o.onnx", "g", {})
    with pytest.raises(ValueError, match="not a TFLite"):
        tflite_to_onnx_model(b"definitely not a flatbuffer")
    ok = convert_tflite(path, tmp_path / "o.onnx", "g", {"k": "v"})
    assert ok.output_names == ("y",) and ok.output_shapes == ((1, 4),)
