"""fv_runtime.eye_outputs: the fitted eyeballs in mesh.obj (after the face, which reads back
unchanged), mesh.glb (two more nodes), params.json's gaze, and their render."""

from __future__ import annotations

import numpy as np
import pytest

from synthetic import tiny_eyeballs, tiny_model

from fv_runtime.bundle import load_bundle
from fv_runtime.camera import model_to_screen
from fv_runtime.eye_outputs import EYES_PNG, eye_meshes, render_eyes
from fv_runtime.eyes import EyeModel
from fv_runtime.fit_outputs import params_dict, write_mesh
from fv_runtime.fit_result import FitResult
from fv_runtime.gaze import GazeFit
from fv_runtime.meshio import read_obj


@pytest.fixture
def eyes_bundle(bundle_copy):
    from fv_export.eye_bundle import add_eyes

    eyeballs, eye_deltas, face_deltas = tiny_eyeballs(tiny_model())
    add_eyes(bundle_copy, eyeballs, eye_deltas, face_deltas, source="test", socket_radius_cm=100.0)
    return load_bundle(bundle_copy)


def _result(bundle, gaze_angles):
    model = tiny_model()
    placed = EyeModel(bundle).place(model.mean_shape)
    gaze = GazeFit(angles=np.asarray(gaze_angles, np.float64), iris_target=np.zeros((2, 2)),
                   iris_fitted=np.ones((2, 2)), iris_radius=np.ones(2), eyes=(None, None), placed=placed)
    n = len(model.mean_shape)
    pose = np.array([0, 0, 0, 0, 0, -40.0])
    return model, FitResult(
        image_name="x.png", image_size=(64, 64), params={"pose": pose, "light": np.zeros(27, np.float32)},
        camera=np.array([100.0, 32, 32], np.float32), vertices=model.mean_shape, colours=np.zeros((n, 3), np.float32),
        landmarks_mediapipe=np.zeros((468, 2), np.float32), landmarks_refined=None,
        landmarks_fitted=np.zeros((468, 2), np.float32), landmark_weight=np.ones(468, np.float32),
        detection_score=1.0, presence=1.0, stages=(), gaze=gaze)


def test_mesh_files_carry_the_eyes_after_the_face(eyes_bundle, tmp_path):
    import pygltflib

    model, result = _result(eyes_bundle, [[10.0, 0.0], [-5.0, 3.0]])
    eyes = eye_meshes(eyes_bundle, result)
    assert eyes is not None and eyes.vertices.shape[0] == 2
    texture = np.full((8, 8, 3), 200, np.uint8)
    write_mesh(tmp_path, result, model.triangles, model.uv, model.tri_uv, texture, eyes=eyes)
    face = read_obj(tmp_path / "mesh.obj")  # the first object: the face, as without eyes
    np.testing.assert_allclose(face["vertices"], model.mean_shape, atol=1e-5)
    np.testing.assert_array_equal(face["triangles"], model.triangles)
    text = (tmp_path / "mesh.obj").read_text()
    assert "o eye_left" in text and "o eye_right" in text and "usemtl eyes" in text
    assert sum(line.startswith("v ") for line in text.splitlines()) == len(model.mean_shape) + eyes.vertices[:, :, 0].size
    faces = [line.split()[1:] for line in text.splitlines() if line.startswith("f ")]
    top = max(int(c.split("/")[0]) for f in faces for c in f)
    assert top == len(model.mean_shape) + eyes.vertices[:, :, 0].size  # indices stay inside the file
    assert f"map_Kd {EYES_PNG}" in (tmp_path / "mesh.mtl").read_text() and (tmp_path / EYES_PNG).is_file()
    glb = pygltflib.GLTF2().load(str(tmp_path / "mesh.glb"))
    assert [n.name for n in glb.nodes] == ["face", "eye_left", "eye_right"] and len(glb.images) == 3
    assert glb.scenes[0].nodes == [0, 1, 2]
    count = glb.accessors[glb.meshes[1].primitives[0].indices].count
    assert count == 3 * len(eyes.triangles[0])
    gaze = params_dict(result, "cm")["gaze"]
    assert gaze["left"]["yaw"] == 10.0 and gaze["right"]["pitch"] == 3.0 and "convention" in gaze


def test_no_eyes_without_the_part_or_a_gaze(tiny_bundle_dir, eyes_bundle):
    _, result = _result(eyes_bundle, np.zeros((2, 2)))
    assert eye_meshes(load_bundle(tiny_bundle_dir), result) is None
    from dataclasses import replace

    assert eye_meshes(eyes_bundle, replace(result, gaze=None)) is None


def test_render_eyes_shows_both_eyeballs(eyes_bundle):
    _, result = _result(eyes_bundle, np.zeros((2, 2)))
    eyes = eye_meshes(eyes_bundle, result)
    rgba, depth = render_eyes(eyes, lambda v: model_to_screen(v, result.params["pose"], result.camera), 64, 64, "numpy")
    on = rgba[..., 3] > 0
    assert on[:, :32].any() and on[:, 32:].any()  # the right eye (-x) left in the image, the left eye right
    assert np.isfinite(depth[on]).all() and np.isinf(depth[~on]).all()


def test_the_preview_shows_the_eyes_in_the_mesh_and_textured_panels():
    """A fit of the example photo with the default bundle: with its eyes, panels (c) and (d) change
    inside the eye openings, and nowhere in (a) and (b)."""
    from pathlib import Path

    from fv_runtime import FitConfig, Fitter, read_image
    from fv_runtime.fit_outputs import make_preview, unwrap_texture

    fitter = Fitter(config=FitConfig.from_options(stages="base", landmark_iterations=20, photo_iterations=2))
    image = read_image(Path(__file__).resolve().parents[2] / "examples" / "face.jpg")
    (r,) = fitter.fit_image(image)
    m = fitter.model
    texture, visibility = unwrap_texture(r, image.rgb, m.triangles, m.uv, m.tri_uv, 256)
    args = (r, image.rgb, m.triangles, m.uv, m.tri_uv, texture)
    eyes = eye_meshes(fitter.bundle, r)
    assert eyes is not None  # the default bundle has eyes and the fit a gaze
    with_eyes = make_preview(*args, panel=128, visibility=visibility, eyes=eyes).astype(int)
    without = make_preview(*args, panel=128, visibility=visibility).astype(int)
    changed = np.abs(with_eyes - without).max(axis=2) > 0
    per_panel = [changed[:, k * 128:(k + 1) * 128].sum() for k in range(4)]
    assert per_panel[0] == per_panel[1] == 0 and per_panel[2] > 20 and per_panel[3] > 20, per_panel
