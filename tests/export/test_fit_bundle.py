"""The fitting part of a bundle: gradient graphs from a model with a landmark embedding, and
their loss and gradients against torch autograd on fresh random inputs (default bundle too)."""

import numpy as np
import pytest

from fv_export.base_model_file import BaseModelArrays, ModelFileError
from fv_export.bundle_writer import write_base_bundle
from fv_export.fit_bundle import GRAD_TOLERANCE, autograd_reference, realistic_inputs
from fv_export.grad_graphs import STAGES
from fv_export.onnx_graphs import ExportError
from fv_runtime.bundle import load_bundle
from fv_runtime.contract import BundleError, Names
from fv_runtime.fitting import Fitter
from fv_runtime.image_io import as_rgb_image
from synthetic import tiny_model


@pytest.fixture(scope="module")
def fit_bundle(tmp_path_factory):
    return write_base_bundle(tiny_model(embedding=True), tmp_path_factory.mktemp("fit") / "bundle")


def test_bundle_with_embedding_has_the_grad_graphs(fit_bundle):
    bundle = load_bundle(fit_bundle)
    m = bundle.manifest
    assert {Names.FIT_LANDMARKS, Names.FIT_PHOTO} <= set(m.graphs) and m.dims["n_landmarks"] == 12
    assert m.graphs[Names.FIT_PHOTO].role == "grad"
    pixel = next(t for t in m.graphs[Names.FIT_PHOTO].inputs if t.name == "pixel_xy")
    assert pixel.shape == ("n_pixels", 2)
    bundle.check_graphs()  # every graph loads and matches its manifest entry
    assert bundle.array(Names.LM_VERTICES).dtype == np.int32


def test_fitter_needs_detection_graphs_for_photos(fit_bundle):
    fitter = Fitter(fit_bundle)
    with pytest.raises(BundleError, match="no face detection graphs"):
        fitter.find_faces(as_rgb_image(np.zeros((64, 64, 3), np.uint8)))


def test_detection_models_need_an_embedding(tmp_path):
    with pytest.raises(ExportError, match="no landmark embedding"):
        write_base_bundle(tiny_model(), tmp_path / "b", mediapipe_dir=tmp_path)


def test_embedding_round_trips_through_the_model_file(tmp_path):
    model = tiny_model(embedding=True)
    model.save(tmp_path / "m.npz")
    back = BaseModelArrays.load(tmp_path / "m.npz")
    np.testing.assert_array_equal(back.lm_vertices, model.lm_vertices)
    assert BaseModelArrays.load(_save(tiny_model(), tmp_path / "plain.npz")).lm_vertices is None
    with pytest.raises(ModelFileError, match="together"):
        BaseModelArrays(**{**_fields(model), "lm_bary": None})


def _save(model, path):
    model.save(path)
    return path


def _fields(model):
    from dataclasses import fields
    return {f.name: getattr(model, f.name) for f in fields(model)}


@pytest.mark.parametrize("bundle_dir", ["tiny", "default"])
@pytest.mark.parametrize("stage_name", sorted(STAGES))
def test_bundle_graphs_match_autograd_on_fresh_inputs(bundle_dir, stage_name, fit_bundle, rng):
    bundle = load_bundle(fit_bundle if bundle_dir == "tiny" else None)
    stage = STAGES[stage_name]
    arrays = {name: np.array(bundle.array(name)) for name in bundle.manifest.arrays}
    sess = bundle.session(stage_name)
    for _ in range(2):
        feeds = realistic_inputs(stage, arrays, rng, n_pixels=int(rng.integers(100, 3000)))
        got = sess.run(None, feeds)
        for name, g, w in zip(stage.outputs, got, autograd_reference(stage, feeds, arrays)):
            err = np.abs(g - w).max() / max(np.abs(w).max(), 1e-12)
            assert err <= GRAD_TOLERANCE, f"{stage_name} {name}: {err:.2e}"


def test_grad_graphs_command_traces_a_bundle_again(fit_bundle, tiny_bundle_dir, tmp_path, caplog):
    """``fv-export grad-graphs``: the graphs of a bundle are traced again in place (here the same
    losses, so the same bytes); the bundle stays valid; scratch files of an interrupted run are
    cleared; a bundle without an embedding is refused and left as it was."""
    import shutil

    from fv_export.cli import main

    copy = tmp_path / "fit"
    shutil.copytree(fit_bundle, copy)
    before = {f: (copy / f).read_bytes() for f in ("fit_landmarks.onnx", "fit_photo.onnx")}
    (copy / "fit_photo.onnx").write_bytes(b"damaged")
    with pytest.raises(BundleError, match="sha256"):
        load_bundle(copy)
    (copy / "fit_photo.onnx").write_bytes(before["fit_photo.onnx"])
    (copy / ".retrace.fit_photo.onnx").write_bytes(b"left by an interrupted run")
    assert main(["grad-graphs", "--bundle", str(copy)]) == 0
    bundle = load_bundle(copy)
    bundle.check_graphs()
    assert {f: (copy / f).read_bytes() for f in before} == before
    assert "grad_graphs_retraced_with" in bundle.manifest.provenance
    assert not list(copy.glob(".retrace*"))  # nor are new ones left

    plain = tmp_path / "plain"
    shutil.copytree(tiny_bundle_dir, plain)
    manifest = (plain / "manifest.json").read_bytes()
    assert main(["grad-graphs", "--bundle", str(plain)]) == 1
    assert "lacks the gradient graphs fit_landmarks" in caplog.text
    assert (plain / "manifest.json").read_bytes() == manifest
