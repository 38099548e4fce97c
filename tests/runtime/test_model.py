"""FaceModel: ONNX forward vs numpy reference, and parameter validation."""

import numpy as np
import pytest

from fv_runtime import FaceModel, ParameterError
from fv_runtime.contract import Names
from synthetic import tiny_model


@pytest.fixture(scope="module")
def model(tiny_bundle_dir):
    return FaceModel.load(tiny_bundle_dir)


def test_onnx_matches_numpy_on_fresh_random_inputs(model, rng):
    for _ in range(5):
        c = model.random_coefficients(rng, scale=3.0)
        a, b = model.evaluate(**c, engine="onnx"), model.evaluate(**c, engine="numpy")
        for x, y in ((a.vertices, b.vertices), (a.colours, b.colours)):
            assert x.shape == (40, 3) and x.dtype == np.float32
            assert np.abs(x - y).max() <= 1e-5 * np.abs(y).max()


def test_numpy_reference_is_the_model_formula(model):
    src = tiny_model()  # the float32 model the bundle was exported from
    rng = np.random.default_rng(1)
    c = model.random_coefficients(rng)
    face = model.evaluate(**c, engine="numpy")
    expected = (src.mean_shape.reshape(-1) + (c["shape"] * src.shape_std) @ src.shape_basis
                + (c["exp"] * src.exp_std) @ src.exp_basis).reshape(-1, 3)
    # bases are stored as float16: agreement to half precision, not bit-exact
    assert np.abs(face.vertices - expected).max() < 5e-3 * np.abs(expected).max()
    assert not np.allclose(face.vertices, src.mean_shape)


def test_zero_coefficients_give_the_mean(model):
    face = model.evaluate()
    np.testing.assert_allclose(face.vertices, model.bundle.array(Names.MEAN_SHAPE), atol=1e-6)
    np.testing.assert_allclose(face.colours, model.bundle.array(Names.MEAN_TEX), atol=1e-6)


def test_topology_accessors(model):
    assert model.triangles.shape == (38, 3) and model.triangles.dtype == np.int32
    assert model.tri_uv.shape == model.triangles.shape
    assert model.uv.shape[1] == 2
    assert model.landmarks_68.shape == (68,)
    assert model.dims == {"shape": 6, "exp": 4, "tex": 5}


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"shape": np.zeros(5)}, "shape: expected 6 coefficients"),
        ({"exp": np.zeros((1, 4))}, "exp: expected 4 coefficients .* got shape \\(1, 4\\)"),
        ({"tex": np.array(["a"] * 5)}, "tex: expected numbers"),
        ({"shape": np.full(6, np.nan)}, "shape: coefficients must be finite"),
    ],
)
def test_bad_parameters_are_named(model, kwargs, message):
    with pytest.raises(ParameterError, match=message):
        model.evaluate(**kwargs)


def test_unknown_impl(model):
    with pytest.raises(ValueError, match="engine must be one of onnx, numpy"):
        model.evaluate(engine="cuda")


def test_integer_and_float64_inputs_are_accepted(model):
    a = model.evaluate(shape=np.ones(6, np.int64))
    b = model.evaluate(shape=np.ones(6, np.float32))
    np.testing.assert_array_equal(a.vertices, b.vertices)
