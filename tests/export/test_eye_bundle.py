"""fv_export.eye_bundle: the iris model against LiteRT (skips without ../shared's MediaPipe models
or ai_edge_litert), ICT's eyeballs (skips without the prior), and the eye part of the tiny bundle."""

from __future__ import annotations

import json

import numpy as np
import pytest

from synthetic import find_ict_prior_dir, find_mediapipe_dir, synthetic_face_drawing, tiny_eyeballs, tiny_model

pytest.importorskip("torch")  # the exporter's extras

from fv_export.eye_bundle import (  # noqa: E402
    IRIS_SOURCE, add_eyes, add_iris_model, eyeball_frame, place, read_ict_eyeballs, rigid_placement,
)
from fv_export.onnx_graphs import ExportError  # noqa: E402
from fv_runtime.bundle import load_bundle  # noqa: E402
from fv_runtime.contract import BundleError, EyeNames, Manifest, Names  # noqa: E402


@pytest.fixture(scope="module")
def mediapipe_dir():
    folder = find_mediapipe_dir()
    if folder is None or not (folder / IRIS_SOURCE).is_file():
        pytest.skip("MediaPipe's iris model not found (shared/data/mediapipe or FV_MEDIAPIPE_DIR)")
    return folder


def _litert(path, x):
    litert = pytest.importorskip("ai_edge_litert.interpreter", reason="ai_edge_litert not installed")
    interp = litert.Interpreter(model_path=str(path), num_threads=1)
    interp.allocate_tensors()
    interp.set_tensor(interp.get_input_details()[0]["index"], x)
    interp.invoke()
    return {d["name"]: interp.get_tensor(d["index"]).copy() for d in interp.get_output_details()}


def test_iris_model_matches_litert(mediapipe_dir, bundle_copy, rng):
    """The converted iris graph in a bundle gives LiteRT's points to float precision on a drawn
    face's eye crop and on random inputs (px of the 64x64 crop)."""
    import cv2

    add_iris_model(bundle_copy, mediapipe_dir)
    bundle = load_bundle(bundle_copy)
    spec = bundle.manifest.graphs[Names.IRIS_LANDMARKS]
    assert spec.role == "forward" and [t.shape for t in spec.outputs] == [(1, 213), (1, 15)]
    session = bundle.session(Names.IRIS_LANDMARKS)
    face = synthetic_face_drawing(256)
    eye = cv2.resize(face[70:150, 40:120], (64, 64), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    for x in (eye[None], rng.uniform(0, 1, (1, 64, 64, 3)).astype(np.float32)):
        ref = _litert(mediapipe_dir / IRIS_SOURCE, x)
        got = dict(zip([o.name for o in session.get_outputs()], session.run(None, {"input_1": x})))
        assert set(got) == set(ref)
        for k in ref:
            assert got[k].shape == ref[k].shape
            assert float(np.abs(got[k] - ref[k]).max()) < 1e-2, k
    m = json.loads((bundle_copy / "manifest.json").read_text())
    assert m["provenance"]["iris_landmarks"]["source_sha256"]


def test_add_iris_refuses_a_folder_without_the_model(bundle_copy, tmp_path):
    before = (bundle_copy / "manifest.json").read_text()
    with pytest.raises(ExportError, match="iris_landmark.tflite"):
        add_iris_model(bundle_copy, tmp_path)
    assert (bundle_copy / "manifest.json").read_text() == before


def test_tiny_eyes_are_placed_exactly(bundle_copy):
    """Eyeballs whose identity modes move them rigidly with the face: the regressed placement
    reproduces them on held-out identities (to float precision) and the contract accepts the part."""
    eyeballs, eye_deltas, face_deltas = tiny_eyeballs(tiny_model())
    report = add_eyes(bundle_copy, eyeballs, eye_deltas, face_deltas, source="test", socket_radius_cm=100.0)
    assert report["placement"]["rms_mm_best_rigid"] < 1e-3
    assert report["placement"]["rms_mm_regressed"] < 1e-2 < report["placement"]["rms_mm_unplaced"]
    bundle = load_bundle(bundle_copy)
    assert bundle.array(EyeNames.VERTICES).shape == (2, len(eyeballs["uv"]), 3)
    assert bundle.array(EyeNames.TEXTURE).dtype == np.uint8
    tex = bundle.array(EyeNames.TEXTURE).astype(float)
    assert tex[tex.shape[0] // 2, tex.shape[1] // 2].mean() < 40  # the pupil at the front
    assert tex[2, 2].mean() > 180  # sclera at the back


def test_half_an_eye_part_is_refused(bundle_copy):
    eyeballs, eye_deltas, face_deltas = tiny_eyeballs(tiny_model())
    add_eyes(bundle_copy, eyeballs, eye_deltas, face_deltas, source="test", socket_radius_cm=100.0)
    m = json.loads((bundle_copy / "manifest.json").read_text())
    broken = dict(m, arrays={k: v for k, v in m["arrays"].items() if k != EyeNames.TEXTURE})
    with pytest.raises(BundleError, match="eye_texture"):
        Manifest.from_json(json.dumps(broken))
    no_info = dict(m, model={k: v for k, v in m["model"].items() if k != "eyes"})
    with pytest.raises(BundleError, match="model\\['eyes'\\]"):
        Manifest.from_json(json.dumps(no_info))
    bad = json.loads(json.dumps(m))
    bad["model"]["eyes"]["centre"] = [[0, 0, 0]]
    with pytest.raises(BundleError, match="centre"):
        Manifest.from_json(json.dumps(bad))


def test_rigid_placement_recovers_a_known_one(rng):
    rest = rng.normal(size=(30, 3))
    centre = rng.normal(size=3)
    truth = np.r_[rng.normal(size=3), rng.uniform(0.8, 1.2)]
    got = rigid_placement(rest, place(rest, centre, truth), centre)
    np.testing.assert_allclose(got, truth, atol=1e-9)


def test_ict_eyeballs(tmp_path):
    prior = find_ict_prior_dir()
    if prior is None:
        pytest.skip("ICT FaceKit Light not found (shared/data/ict-facekit-light)")
    eyes = read_ict_eyeballs(prior)
    v, t = eyes["vertices"], eyes["triangles"]
    assert v.shape == (2, 770, 3) and t.shape[0] == 2 and eyes["tri_uv"].shape == t.shape[1:]
    np.testing.assert_allclose(v[0] * [-1, 1, 1], v[1])
    for e in range(2):
        centre, axis, iris = eyeball_frame(v[e])
        n = np.cross(v[e][t[e][:, 1]] - v[e][t[e][:, 0]], v[e][t[e][:, 2]] - v[e][t[e][:, 0]])
        assert ((n * (v[e][t[e]].mean(1) - centre)).sum(1) > 0).mean() > 0.95  # wound outwards
        assert axis[2] > 0.95 and np.sign(axis[0]) == (1 if e == 0 else -1)
    with pytest.raises(ExportError, match="neutral.obj"):
        read_ict_eyeballs(tmp_path)
