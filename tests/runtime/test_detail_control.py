"""Detail control: the detailed face of any base and any detail codes, and fv-runtime transfer."""

import numpy as np
import pytest

from fv_runtime import FaceModel, detailed_face, write_fit_outputs
from fv_runtime.bundle import load_bundle
from fv_runtime.cli import main
from fv_runtime.detail_model import DetailModel
from fv_runtime.fit_config import FitConfig
from fv_runtime.fitting import Fitter
from fv_runtime.meshio import read_obj
from scenes import exact_scene

FAST = dict(refine_landmarks=False, landmark_iterations=30, rigid_iterations=10, photo_iterations=3,
            detail_iterations=4, exp_iterations=3)


@pytest.fixture(scope="module")
def fits(default_detail_bundle_dir, tmp_path_factory):
    """Two fits of two exact scenes, written as fv-runtime fit writes them, and one base-only fit."""
    root = tmp_path_factory.mktemp("fits")
    fitter = Fitter(default_detail_bundle_dir, FitConfig(**FAST))
    out = {}
    for name, seed in (("a", 41), ("b", 42)):
        scene = exact_scene(fitter, seed)
        result = fitter.fit_face(scene["image"], scene["face"])
        out[name] = (write_fit_outputs(root / name, result, scene["image"].rgb, fitter.model, texture_size=64), result)
    base_only = Fitter(default_detail_bundle_dir, FitConfig(**{**FAST, "stages": "base"}))
    scene = exact_scene(base_only, 43)
    r = base_only.fit_face(scene["image"], scene["face"])
    out["base"] = (write_fit_outputs(root / "base", r, scene["image"].rgb, base_only.model, texture_size=64), r)
    return out


def test_detailed_face_of_a_fits_codes_is_the_fit(fits, default_detail_bundle_dir):
    bundle = load_bundle(default_detail_bundle_dir)
    model, details = FaceModel(bundle), DetailModel(bundle)
    _, result = fits["a"]
    p = result.params
    face = detailed_face(model, details, p["shape"], p["exp"], p["tex"], result.detail.latents)
    np.testing.assert_allclose(face.positions, result.detail.positions, atol=1e-4)
    np.testing.assert_allclose(face.detail_maps, result.detail.detail_maps, atol=1e-5)


def test_transfer_puts_one_fits_details_on_anothers_base(fits, default_detail_bundle_dir, tmp_path):
    bundle = load_bundle(default_detail_bundle_dir)
    model, details = FaceModel(bundle), DetailModel(bundle)
    (dir_a, a), (dir_b, b) = fits["a"], fits["b"]
    out = tmp_path / "ab"
    assert main(["-q", "transfer", str(dir_a), str(dir_b), "-o", str(out), "--bundle", str(default_detail_bundle_dir)]) == 0
    got = read_obj(out / "mesh_detail.obj")["vertices"]
    want = detailed_face(model, details, a.params["shape"], a.params["exp"], a.params["tex"], b.detail.latents).positions
    np.testing.assert_allclose(got, want, atol=1e-4)
    assert np.abs(got - a.detail.positions).max() > 1e-4  # other details than a's own
    # a's base with a's details is a's detailed mesh
    same = tmp_path / "aa"
    assert main(["-q", "transfer", str(dir_a), str(dir_a / "params.json"), "-o", str(same),
                 "--bundle", str(default_detail_bundle_dir)]) == 0
    np.testing.assert_allclose(read_obj(same / "mesh_detail.obj")["vertices"],
                               read_obj(dir_a / "mesh_detail.obj")["vertices"], atol=1e-4)


def test_transfer_errors(fits, default_detail_bundle_dir, tmp_path, caplog):
    dir_a = fits["a"][0]
    bundle = ["--bundle", str(default_detail_bundle_dir)]
    assert main(["transfer", str(dir_a), str(fits["base"][0]), "-o", str(tmp_path / "x"), *bundle]) == 1
    assert "has no detail codes" in caplog.text
    assert main(["transfer", str(tmp_path / "missing"), str(dir_a), "-o", str(tmp_path / "x"), *bundle]) == 1
    assert "does not exist" in caplog.text
    (tmp_path / "bad.json").write_text("{}")
    assert main(["transfer", str(tmp_path / "bad.json"), str(dir_a), "-o", str(tmp_path / "x"), *bundle]) == 1
    assert "is not the params.json of a fit" in caplog.text
    assert not (tmp_path / "x").exists()
    # malformed detail codes: a named error, not a traceback
    import json

    params = json.loads((dir_a / "params.json").read_text())
    params["detail"]["latents"]["detail"].pop("z")
    (tmp_path / "no_z.json").write_text(json.dumps(params))
    assert main(["transfer", str(dir_a), str(tmp_path / "no_z.json"), "-o", str(tmp_path / "x"), *bundle]) == 1
    assert "are not a latent's z and noise maps" in caplog.text
    assert not (tmp_path / "x").exists()
    # an output folder that holds an input fit would replace it: refused, the fit kept
    before = sorted(p.name for p in dir_a.iterdir())
    for out in (dir_a, dir_a.parent):
        assert main(["transfer", str(dir_a), str(fits["b"][0]), "-o", str(out), *bundle]) == 1
        assert "which writing it would replace" in caplog.text
    assert sorted(p.name for p in dir_a.iterdir()) == before
