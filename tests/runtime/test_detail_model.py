"""The runtime's detail model on the tiny bundle with tiny generators: map units, the graphs'
outputs and vector-Jacobian products (against torch autograd of the same generator), and
``fv-runtime sample --details``."""

import json

import numpy as np
import pytest

from fv_runtime import FaceModel
from fv_runtime.bundle import load_bundle
from fv_runtime.cli import main
from fv_runtime.contract import BundleError
from fv_runtime.detail_model import DetailModel
from fv_runtime.meshio import read_obj


@pytest.fixture(scope="module")
def details(detail_bundle_dir):
    return DetailModel(load_bundle(detail_bundle_dir))


def test_a_bundle_without_a_detail_model_says_so(tiny_bundle_dir):
    bundle = load_bundle(tiny_bundle_dir)
    assert not DetailModel.available(bundle)
    with pytest.raises(BundleError, match="has no detail model"):
        DetailModel(bundle)


def test_map_units_round_trip(details, rng):
    model = FaceModel(details.bundle)
    face = model.evaluate(**model.random_coefficients(rng))
    g = details.geometry_map(face.vertices)
    assert g.shape == (1, 3, details.resolution, details.resolution) and np.all(g[..., ~details.layout.mask] == 0)
    np.testing.assert_allclose(details.texel_positions(g), details.layout.sample(face.vertices), atol=1e-5)
    np.testing.assert_allclose(details.geometry_map(model.evaluate().vertices), 0.0, atol=1e-5)  # the mean: no offset
    t = details.texture_map(face.colours)
    assert t.min() >= -1 and t.max() <= 1
    image = details.texture_image(np.concatenate([g, t], 1))
    np.testing.assert_allclose(image[details.layout.mask] / 255.0,
                               np.clip(details.layout.sample(np.clip(face.colours, 0, 1)), 0, 1), atol=1 / 255 + 1e-6)
    c = details.exp_condition(g, face.vertices * 0.01)
    np.testing.assert_allclose(c[:, 3:], details.offset_map(face.vertices * 0.01), atol=1e-6)
    np.testing.assert_allclose(c[:, :3], g + c[:, 3:], atol=1e-6)


@pytest.mark.parametrize("kind", ["detail", "exp"])
def test_vjp_through_the_runtime_is_torch_autograd(details, kind, rng):
    """The runtime's feeds of the encoder and VJP graphs (names, order, features) give what torch
    autograd gives for the generator the fixture exported (``synthetic.tiny_generator``)."""
    import torch

    from synthetic import tiny_generator

    model = FaceModel(details.bundle)
    face = model.evaluate(**model.random_coefficients(rng))
    cond = details.detail_condition(face.vertices, face.colours)
    if kind == "exp":
        cond = details.exp_condition(cond[:, :3], face.vertices * 0.02)
    latent = details.random_latent(kind, rng)
    maps = details.generate(kind, cond, latent)
    cot = rng.standard_normal(maps.shape).astype(np.float32)
    out, grad_z, grad_noise = details.vjp(kind, cond, details.encode(kind, cond), latent, cot)
    np.testing.assert_allclose(out, maps, rtol=0, atol=1e-4 * np.abs(maps).max())

    g = tiny_generator(kind)
    z = torch.from_numpy(latent.z).requires_grad_(True)
    noise = [torch.from_numpy(n).requires_grad_(True) for n in latent.noise]
    c = torch.from_numpy(cond)
    want = g.synthesize_z(z, g.encode(c), noise, c, torch.from_numpy(details.mask))
    grads = torch.autograd.grad((want * torch.from_numpy(cot)).sum(), [z, *noise])
    np.testing.assert_allclose(maps, want.detach().numpy(), rtol=0, atol=1e-4 * np.abs(maps).max())
    for got, ref in zip((grad_z, *grad_noise), grads):
        ref = ref.numpy()
        assert np.abs(got - ref).max() <= 1e-4 * max(np.abs(ref).max(), 1e-6)
    assert np.abs(grad_z).max() > 0 and max(np.abs(g_).max() for g_ in grad_noise) > 0


def test_sample_writes_detailed_faces(detail_bundle_dir, tmp_path):
    out = tmp_path / "samples"
    assert main(["-q", "sample", "--bundle", str(detail_bundle_dir), "-n", "2", "--details", "2", "-o", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert "face_001_detail_01.obj" in names and "face_000_detail_00_texture.png" in names
    details = DetailModel(load_bundle(detail_bundle_dir))
    mesh = read_obj(out / "face_000_detail_00.obj")
    assert mesh["vertices"].shape == (details.layout.n_texels, 3)
    assert "mtllib face_000_detail_00.mtl" in (out / "face_000_detail_00.obj").read_text()[:400]
    latents = json.loads((out / "face_000_detail_01.json").read_text())
    assert set(latents) == {"detail", "exp"} and len(latents["detail"]["z"]) == details.generators["detail"]["z_dim"]
    # other codes give other details; the same seed gives the same files
    a, b = read_obj(out / "face_000_detail_00.obj")["vertices"], read_obj(out / "face_000_detail_01.obj")["vertices"]
    assert np.abs(a - b).max() > 1e-4
    again = tmp_path / "again"
    assert main(["-q", "sample", "--bundle", str(detail_bundle_dir), "-n", "1", "--details", "1", "-o", str(again)]) == 0
    assert (again / "face_000_detail_00.obj").read_text() == (out / "face_000_detail_00.obj").read_text()


def test_sample_details_need_a_detail_model(tiny_bundle_dir, tmp_path, caplog):
    assert main(["sample", "--bundle", str(tiny_bundle_dir), "--details", "1", "-o", str(tmp_path / "s")]) == 1
    assert "has no detail model" in caplog.text
    assert not (tmp_path / "s").exists()  # refused before anything was written
    assert main(["sample", "--details", "99", "-o", str(tmp_path / "s")]) == 1
    assert "details must be between 0 and 64" in caplog.text
