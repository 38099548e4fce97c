"""The embedded default bundle: present, valid, within budget, and a plausible face model."""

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
    assert total <= 40e6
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
    emb = b.manifest.provenance["landmark_embedding"]
    assert emb["faces"] > 1 and emb["median_residual_iod"] < 0.05
    assert b.manifest.model["camera"]["focal_factor"] > 0
