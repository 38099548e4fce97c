"""The embedded default bundle: present, valid, within budget, and a plausible face model."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from fv_runtime import FaceModel, default_bundle_path, load_bundle


@pytest.fixture(scope="module")
def model():
    return FaceModel.load()


def test_default_bundle_is_valid_and_small(model):
    b = load_bundle()
    b.check_graphs()
    assert b.root == default_bundle_path()
    total = sum(p.stat().st_size for p in b.root.rglob("*") if p.is_file())
    # the installed package's budget is 60 MB in all (the three packages' code is under 1 MB); the
    # bundle: detail model 14.5 MB (4.4 of it the fused step graphs), refiner 3, iris model 2.7, ARKit shapes 2.9 (docs/bundle.md)
    assert total <= 52e6
    packages = [Path(importlib.util.find_spec(n).submodule_search_locations[0])  # found, not imported
                for n in ("fv_runtime", "fv_export", "fv_training")]
    shipped = sum(f.stat().st_size for d in packages for f in d.rglob("*") if f.is_file() and "__pycache__" not in f.parts)
    assert shipped <= 60e6
    assert "MIT License" in (b.root / "LICENSE.ict-facekit.txt").read_text()
    assert model.n_vertices == 9409
    prov = b.manifest.provenance
    assert prov["build_config"]["seed"] == 0 and "ICT FaceKit" in prov["data_source"]


def test_mean_face_has_human_proportions(model):
    face = model.evaluate()
    lm = face.vertices[model.landmarks_68]
    outer_eyes = np.linalg.norm(lm[36] - lm[45])  # cm
    assert 8.0 < outer_eyes < 11.0
    nose_to_chin = np.linalg.norm(lm[30] - lm[8])
    assert 5.0 < nose_to_chin < 9.0
    assert lm[30, 2] > lm[36, 2]  # the nose tip is in front of the eyes (z towards the viewer)
    c = face.colours
    assert 0.25 < c.mean() < 0.8 and (c[:, 0] > c[:, 2]).mean() > 0.95  # skin is redder than blue


def test_random_faces_vary_plausibly(model):
    rng = np.random.default_rng(0)
    widths, tones = [], []
    for _ in range(10):
        face = model.evaluate(**model.random_coefficients(rng))
        lm = face.vertices[model.landmarks_68]
        widths.append(np.linalg.norm(lm[0] - lm[16]))
        tones.append(face.colours.mean())
        assert np.isfinite(face.vertices).all()
    assert np.std(widths) > 0.1 and np.std(tones) > 0.01


def test_default_bundle_can_fit_photos():
    b = load_bundle()
    graphs = b.manifest.graphs
    assert {"face_detector", "face_landmarks", "fit_landmarks", "fit_photo"} <= set(graphs)
    assert graphs["fit_photo"].role == "grad" and graphs["face_detector"].role == "forward"
    assert "Apache License" in (b.root / "LICENSE.mediapipe.txt").read_text()
    assert set(b.manifest.licences) == {"LICENSE.ict-facekit.txt", "LICENSE.mediapipe.txt"}
    w = b.array("lm_weight")
    assert w.shape == (468,) and 0 <= w.min() and 0.3 < w.max() <= 1 and np.median(w) > 0.05
    offset = b.array("lm_depth_offset")
    assert offset.shape == (468,) and np.isfinite(offset).all() and 0 < np.sqrt((offset ** 2).mean()) < 0.2
    assert b.manifest.model["camera"]["focal_factor"] > 0


def test_default_bundle_ships_trained_detail_generators():
    from fv_runtime.contract import DetailNames

    b = load_bundle()
    detail = b.manifest.model["detail"]
    assert set(detail["generators"]) == set(DetailNames.KINDS) and detail["resolution"] == b.manifest.dims["uv_size"]
    for kind, g in detail["generators"].items():
        assert g["meta"]["step"] >= 1000, kind  # trained, not a fresh network
        assert g["meta"]["data"]["config"]["source"] == "synthesis"  # which data trained it, for the README
        for what, role in (("encoder", "forward"), ("forward", "forward"), ("vjp", "vjp")):
            assert b.manifest.graphs[DetailNames.graph(kind, what)].role == role
    assert b.manifest.graphs["fit_detail"].role == "grad"


@pytest.mark.parametrize("yaw, pitch", [(0, 0), (-20, 5), (15, -8)])
def test_the_shipped_embedding_lies_under_mediapipes_landmarks(model, yaw, pitch):
    """Recomputed, not read from the provenance: renders of the mean face, MediaPipe's landmarks
    (the bundle's converted graphs, no refiner) against the embedding's points projected by the
    render's camera: weighted median distance under 5 % of the eye-corner distance."""
    from fv_runtime.camera import model_to_screen
    from fv_runtime.detect import LEFT_EYE_OUTER, RIGHT_EYE_OUTER, find_faces
    from fv_training.models.landmark_embedding import render_view

    b = model.bundle
    face = model.evaluate()
    image, _, pose, camera = render_view(face.vertices, face.colours, model.triangles, yaw, pitch, size=384)
    (found,) = find_faces(image, b.session("face_detector"), b.session("face_landmarks"))
    detected = found.landmarks[:, :2] + 0.5  # OpenCV indices -> continuous, as the renders' camera
    points = (face.vertices[b.array("lm_vertices")] * b.array("lm_bary")[..., None]).sum(1)
    err = np.linalg.norm(model_to_screen(points, pose, camera)[:, :2] - detected, axis=1)
    iod = np.linalg.norm(detected[RIGHT_EYE_OUTER] - detected[LEFT_EYE_OUTER])
    w = b.array("lm_weight")
    order = np.argsort(err)
    median = err[order][np.searchsorted(np.cumsum(w[order]), 0.5 * w.sum())]
    print(f"yaw {yaw} pitch {pitch}: weighted median {median / iod:.4f} IOD")
    assert median < 0.05 * iod
