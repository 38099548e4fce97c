"""The torch reference fitter: autograd over the same losses gives the runtime's ONNX loss
and gradients, on fresh random inputs and along a whole fit (loss, gradients and
the auxiliary outputs: rendered colours, projected landmarks)."""

import numpy as np
import pytest

from fv_export.fit_bundle import realistic_inputs
from fv_export.grad_graphs import STAGES
from fv_runtime.bundle import load_bundle
from fv_runtime.fit_config import FitConfig
from fv_runtime.fitting import Fitter, OnnxBackend
from fv_runtime.image_io import as_rgb_image
from fv_training.models.landmark_embedding import render_view
from fv_training.evaluation.reference_fit import TorchBackend, reference_fitter


@pytest.fixture(scope="module")
def bundle():
    return load_bundle()


@pytest.mark.parametrize("stage_name", sorted(STAGES))
def test_torch_backend_matches_onnx_on_fresh_inputs(bundle, stage_name, rng):
    stage = STAGES[stage_name]
    arrays = {n: np.array(bundle.array(n)) for n in bundle.manifest.arrays}
    onnx_backend, torch_backend = OnnxBackend(bundle), TorchBackend(bundle)
    for _ in range(3):
        feeds = realistic_inputs(stage, arrays, rng, n_pixels=int(rng.integers(200, 4000)))
        for name, a, b in zip(stage.outputs, onnx_backend(stage_name, feeds), torch_backend(stage_name, feeds)):
            err = np.abs(a - b).max() / max(np.abs(b).max(), 1e-12)
            assert err <= 1e-4, f"{stage_name} {name}: {err:.2e}"


def test_reference_fit_follows_the_runtime_fit(bundle):
    model = Fitter(bundle).model
    face = model.evaluate(**model.random_coefficients(np.random.default_rng(3), 0.6))
    img, *_ = render_view(face.vertices, face.colours, model.triangles, -12, 5, size=320, focal=640)
    # the backends are under test, not the landmarks (both fitters get the same ones either way);
    # without the refiner this face's photometric steps keep clear of pixels whose centre sits on
    # a triangle edge, where float noise may pick another triangle and move the loss by ~0.4 %
    config = FitConfig(landmark_iterations=30, rigid_iterations=5, photo_iterations=4, refine_landmarks=False)
    image = as_rgb_image(img)
    ours = Fitter(bundle, config).fit_image(image)[0]
    ref = reference_fitter(bundle, config).fit_image(image)[0]
    for a, b in zip(ours.stages, ref.stages):
        np.testing.assert_allclose(a.history, b.history, rtol=2e-3)
    np.testing.assert_allclose(ours.params["pose"], ref.params["pose"], rtol=1e-3, atol=1e-3)


def test_reference_detail_phases_follow_the_runtimes(default_detail_bundle_dir):
    """Phases 2 and 3 with the generators' graphs and fit_detail in torch (the bundle's weights
    rebuilt as modules) give the runtime's losses and meshes."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "runtime"))
    from scenes import exact_scene

    config = FitConfig(refine_landmarks=False, landmark_iterations=30, rigid_iterations=5, photo_iterations=3,
                       detail_iterations=5, exp_iterations=4)
    ours = Fitter(default_detail_bundle_dir, config)
    ref = reference_fitter(default_detail_bundle_dir, config)
    scene = exact_scene(ours, 51)
    a = ours.fit_face(scene["image"], scene["face"])
    b = ref.fit_face(scene["image"], scene["face"])
    assert [s.name for s in a.stages][2:] == ["fit_detail", "fit_exp"] == [s.name for s in b.stages][2:]
    for x, y in zip(a.stages[2:], b.stages[2:]):
        np.testing.assert_allclose(x.history, y.history, rtol=2e-3)
    np.testing.assert_allclose(a.detail.positions, b.detail.positions, atol=2e-3)
