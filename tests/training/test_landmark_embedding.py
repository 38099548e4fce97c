"""Landmark embedding: surface geometry helpers, and the full method on the default model."""

import numpy as np
import pytest

from fv_runtime.camera import model_to_screen
from fv_training.models.landmark_embedding import _point_on_surface, closest_surface_points, render_view
from synthetic import find_mediapipe_dir, grid_face, grid_triangles




def test_closest_surface_points_on_a_plane():
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float64)
    tris = np.array([[0, 1, 2], [1, 3, 2]])
    pts = np.array([[0.2, 0.2, 0.5], [0.9, 0.8, -1.0], [2.0, 2.0, 0.0]])
    tri, bary = closest_surface_points(pts, verts, tris)
    snapped = np.einsum("lk,lkc->lc", bary, verts[tris[tri]])
    np.testing.assert_allclose(snapped, [[0.2, 0.2, 0], [0.9, 0.8, 0], [1, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(bary.sum(1), 1)
    assert (bary >= -1e-12).all()


def test_point_on_surface_inverts_the_projection(rng):
    verts, _ = grid_face(12)
    tris = grid_triangles(12)
    pose = np.array([0.1, -0.3, 0.05, 0.5, -0.2, -40.0])
    screen = model_to_screen(verts, pose, np.array([900.0, 200, 200]))
    for t in rng.integers(0, len(tris), 20):
        lam = rng.dirichlet([2, 2, 2])
        point = lam @ verts[tris[t]].astype(np.float64)
        xy = model_to_screen(point[None], pose, np.array([900.0, 200, 200]))[0, :2]
        np.testing.assert_allclose(_point_on_surface(xy, t, screen, verts, tris), point, atol=1e-3)


@pytest.mark.skipif(find_mediapipe_dir() is None or pytest.importorskip("tflite") is None,
                    reason="the MediaPipe models (../shared/data/mediapipe) are not here")
def test_embedding_of_the_default_model_reprojects_onto_detections(tmp_path):
    import onnxruntime as ort

    from fv_export.tflite_to_onnx import convert_tflite
    from fv_runtime import FaceModel
    from fv_runtime.detect import find_faces
    from fv_training.models.landmark_embedding import build_landmark_embedding

    src = find_mediapipe_dir()
    sessions = []
    for name in ("face_detection_short_range", "face_landmark"):
        convert_tflite(src / f"{name}.tflite", tmp_path / f"{name}.onnx", name, {})
        sessions.append(ort.InferenceSession(str(tmp_path / f"{name}.onnx"), providers=["CPUExecutionProvider"]))
    model = FaceModel.load()
    face = model.evaluate()
    emb = build_landmark_embedding(face.vertices, face.colours, model.triangles, *sessions,
                                   views=((0, 0), (-20, 0), (20, 0), (0, 10)), size=384)
    assert (emb.views_seen > 0).mean() > 0.95  # a few fall in the eye and mouth openings or off the forehead
    offset = emb.depth_offset_iod
    assert offset.shape == (468,) and np.isfinite(offset).all() and np.sqrt((offset ** 2).mean()) < 0.2
    image, _, pose, camera = render_view(face.vertices, face.colours, model.triangles, 10, -5, size=384)
    detected = find_faces(image, *sessions)[0].landmarks[:, :2]
    points = np.einsum("lk,lkc->lc", emb.lm_bary, face.vertices[emb.lm_vertices])
    err = np.linalg.norm(model_to_screen(points, pose, camera)[:, :2] - detected, axis=1)
    iod = np.linalg.norm(detected[33] - detected[263])
    assert (err * emb.lm_weight).sum() / emb.lm_weight.sum() < 0.04 * iod
