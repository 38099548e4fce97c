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
    config = FitConfig(landmark_iterations=30, rigid_iterations=5, photo_iterations=4, refine_landmarks=False,
                       stages="base")  # phase 1 (phases 2-3: the test below)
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


def test_phase_gradients_match_autograd_through_the_generators_and_the_loss(default_detail_bundle_dir, rng,
                                                                             monkeypatch):
    """Phases 2 and 3's gradients with respect to ``z`` and the noise maps at a fresh random
    latent (the VJP graph, the map units, the albedo's clip, the noise regulariser chained by
    hand) against torch autograd through the generator rebuilt as a module, the UV-grid mesh and
    the ``fit_detail`` loss, with the same pixels."""
    import sys
    from pathlib import Path

    import torch
    from fv_export import detail_fit_graph
    from fv_export.detail_bundle import generator_from_bundle
    from fv_runtime.detail_fit import DetailFitter

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "runtime"))
    from scenes import exact_scene

    captured, fit = {}, DetailFitter.fit

    def record(self, params, context, *args, **kwargs):
        captured.update(fitter=self, params=params, context=context)
        return fit(self, params, context, *args, **kwargs)

    monkeypatch.setattr(DetailFitter, "fit", record)
    config = FitConfig(refine_landmarks=False, landmark_iterations=30, rigid_iterations=5, photo_iterations=3,
                       detail_iterations=1, exp_iterations=1)
    fitter = Fitter(default_detail_bundle_dir, config)
    scene = exact_scene(fitter, 52)
    fitter.fit_face(scene["image"], scene["face"])
    df, params = captured["fitter"], captured["params"]
    context = {**captured["context"], "pose": np.asarray(params["pose"], np.float32),
               "light": np.asarray(params["light"], np.float32)}
    d, model = df.details, fitter.model
    feeds, backend = {}, fitter.backend
    monkeypatch.setattr(fitter, "backend", lambda name, f: (feeds.update(f), backend(name, f))[1])

    neutral = model.evaluate(params["shape"], None, params["tex"])
    exp_offset = model.evaluate(params["shape"], params["exp"]).vertices - neutral.vertices
    e_map = d.offset_map(exp_offset)
    cond = d.detail_condition(neutral.vertices, neutral.colours)
    cond[:, 3:6] = 0.97 * d.mask  # a nearly white albedo: the residual generator's texture crosses 1 here and there
    detail_maps = d.generate("detail", cond, d.random_latent("detail", rng))
    cond_e = d.exp_condition(detail_maps[:, :3], exp_offset)
    albedo = df._albedo(detail_maps)
    rows, cols = torch.from_numpy(df.rows), torch.from_numpy(df.cols)
    mean = torch.from_numpy(d.mean_geometry[0].copy())
    clipped = 0
    for kind, c in (("detail", cond), ("exp", cond_e)):
        p = df._params(d.random_latent(kind, rng))
        feats = d.encode(kind, c)
        step = (df._detail_step(c, feats, e_map, context, np.random.default_rng(0)) if kind == "detail"
                else df._exp_step(c, feats, albedo, context, np.random.default_rng(0)))
        loss, grads, _ = step(p, 0)

        g = generator_from_bundle(fitter.bundle, kind)
        z = torch.from_numpy(p["z"]).requires_grad_(True)
        noise = [torch.from_numpy(p[f"noise_{i}"]).requires_grad_(True) for i in range(len(p) - 1)]
        condition = torch.from_numpy(c)
        maps = g.synthesize_z(z, g.encode(condition), noise, condition, torch.from_numpy(d.mask))[0]
        geometry = maps[:3] + (torch.from_numpy(e_map[0]) if kind == "detail" else 0.0)
        positions = (geometry / d.geometry_scale + mean)[:, rows, cols].T
        if kind == "detail":
            raw = maps[3:6, rows, cols].T
            clipped += int((raw.abs() > 1).sum())
            texel_albedo = ((raw + 1.0) * 0.5).clamp(0.0, 1.0)
        else:
            texel_albedo = torch.from_numpy(albedo)
        data = [torch.from_numpy(np.asarray(feeds[k])) for k in detail_fit_graph.STAGE.data]
        ref = detail_fit_graph.detail_render_loss(positions, texel_albedo, *data)[0]
        ref = ref + config.w_noise * sum((n.double() ** 2).mean() for n in noise)
        ref_grads = torch.autograd.grad(ref, [z, *noise])
        assert loss == pytest.approx(ref.item(), rel=1e-4), kind
        for name, r in zip(["z", *(f"noise_{i}" for i in range(len(noise)))], ref_grads):
            r = r.numpy()
            np.testing.assert_allclose(grads[name], r, atol=2e-3 * np.abs(r).max() + 1e-9, err_msg=f"{kind} {name}")
    assert clipped > 0  # the clip of the albedo is exercised
