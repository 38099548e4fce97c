"""fv_runtime.gaze, eyes and iris: the iris residual's Jacobian against finite differences on
fresh random inputs, a known gaze recovered from its own projection, the ARKit eye-look mapping,
the eyeballs placed on the tiny bundle, the eye crops (the subject's left eye flipped)."""

from __future__ import annotations

import numpy as np
import pytest

from synthetic import tiny_eyeballs, tiny_model

from fv_runtime.bundle import load_bundle
from fv_runtime.eyes import EyeModel, eye_model_of, gaze_rotation
from fv_runtime.gaze import eye_look_weights, fit_eye, fit_gaze, iris_residuals, with_eye_look
from fv_runtime.iris import EYE_CORNERS, eye_crop, eye_inputs


def _random_eye(rng):
    centre = rng.normal(0, 2, 3)
    lever = np.r_[rng.normal(0, 0.1, 2), 1.2 + rng.uniform(0, 0.5)]
    pose = np.r_[rng.uniform(-0.4, 0.4, 3), rng.normal(0, 2, 2), -60 + rng.normal(0, 5)]
    camera = np.array([rng.uniform(800, 2000), rng.uniform(200, 400), rng.uniform(200, 400)])
    return centre, rng.uniform(0.8, 1.2), lever, pose, camera


def test_iris_jacobian_matches_finite_differences(rng):
    for _ in range(5):
        centre, scale, lever, pose, camera = _random_eye(rng)
        angles, target = rng.uniform(-40, 40, 2), rng.normal(300, 50, 2)
        r, j = iris_residuals(angles, centre, scale, lever, pose, camera, target)
        h = 1e-4
        fd = np.stack([(iris_residuals(angles + h * np.eye(2)[k], centre, scale, lever, pose, camera, target)[0]
                        - iris_residuals(angles - h * np.eye(2)[k], centre, scale, lever, pose, camera, target)[0])
                       / (2 * h) for k in range(2)], 1)
        np.testing.assert_allclose(j, fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())


def test_a_known_gaze_is_recovered(rng):
    centre, scale, lever, pose, camera = _random_eye(rng)
    truth = rng.uniform(-30, 30, 2)
    target = iris_residuals(truth, centre, scale, lever, pose, camera, np.zeros(2))[0]
    got = fit_eye(centre, scale, lever, pose, camera, target, sigma_px=0.5, prior_deg=1e6, iterations=30)
    np.testing.assert_allclose(got, truth, atol=1e-3)


def test_gaze_rotation_and_eye_look_mapping():
    np.testing.assert_allclose(gaze_rotation(90, 0) @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(gaze_rotation(0, 90) @ [0, 0, 1], [0, 1, 0], atol=1e-12)
    w = eye_look_weights(np.array([[15.0, 45.0], [15.0, -6.0]]))  # both turned towards +x (the face's left)
    assert w["eyeLookOutLeft"] == 0.5 and w["eyeLookInLeft"] == 0.0 and w["eyeLookUpLeft"] == 1.0
    assert w["eyeLookInRight"] == 0.5 and w["eyeLookOutRight"] == 0.0 and w["eyeLookDownRight"] == 0.2
    assert len(w) == 8
    arkit = {"eyeLookOutLeft": 0.9, "jawOpen": 0.3}

    class G:
        angles = np.zeros((2, 2))

    assert with_eye_look(arkit, G()) == {"eyeLookOutLeft": 0.0, "jawOpen": 0.3}
    assert with_eye_look(arkit, None) is arkit


def test_eyes_on_the_tiny_bundle(bundle_copy, tiny_bundle_dir, rng):
    from fv_export.eye_bundle import add_eyes  # the exporter (needs the export extras)

    assert eye_model_of(load_bundle(tiny_bundle_dir)) is None
    assert fit_gaze(load_bundle(tiny_bundle_dir), np.zeros((8, 8, 3), np.uint8), np.zeros((468, 3)),
                    None, np.zeros(6), np.ones(3)) is None
    model = tiny_model()
    eyeballs, eye_deltas, face_deltas = tiny_eyeballs(model)
    add_eyes(bundle_copy, eyeballs, eye_deltas, face_deltas, source="test", socket_radius_cm=100.0)
    eyes = EyeModel(load_bundle(bundle_copy))
    c = rng.normal(size=len(face_deltas))
    placed = eyes.place(model.mean_shape + np.einsum("i,ikc->kc", c, face_deltas))
    truth = eyeballs["vertices"] + np.einsum("i,iekc->ekc", c, eye_deltas)
    np.testing.assert_allclose(placed.vertices(), truth, atol=1e-3)
    gaze = np.array([[20.0, -10.0], [-5.0, 15.0]])
    turned = placed.vertices(gaze)
    for e in range(2):  # a rotation about the centre: distances to it kept, the iris point turned
        np.testing.assert_allclose(np.linalg.norm(turned[e] - placed.centres[e], axis=1),
                                   np.linalg.norm(placed.vertices()[e] - placed.centres[e], axis=1), rtol=1e-4)
        d = placed.iris_points(gaze)[e] - placed.centres[e]
        np.testing.assert_allclose(d, placed.scales[e] * gaze_rotation(*gaze[e]) @ placed.iris[e])


def test_eye_crops_follow_the_corners(rng):
    lm = rng.uniform(100, 300, (468, 3))
    lm[list(EYE_CORNERS[0])] = [[200, 150, 0], [240, 150, 0]]
    lm[list(EYE_CORNERS[1])] = [[120, 150, 0], [160, 150, 0]]
    crop = eye_crop(lm, 0)
    assert crop.side == pytest.approx(2.3 * 40) and crop.rotation == pytest.approx(0.0)
    image = rng.integers(0, 255, (300, 400, 3), dtype=np.uint8)
    x, crops = eye_inputs(image, lm)
    assert x.shape == (2, 64, 64, 3) and x.dtype == np.float32 and 0 <= x.min() and x.max() <= 1
    x_unflipped = x[0, :, ::-1]  # the subject's left eye is flipped for the model
    assert np.abs(x[0] - x_unflipped).mean() > 0.01
    with pytest.raises(ValueError, match="468"):
        eye_crop(lm[:10], 0)


def test_frame_records_carry_a_gaze():
    from fv_runtime.track_outputs import frame_record

    gaze = {"left": {"yaw": 3.0, "pitch": -1.0}, "right": {"yaw": 2.0, "pitch": -1.5}}
    record = frame_record(0, 0.0, "tracked", np.zeros(6), np.zeros(4), None, {}, 0.5, 1.0, gaze=gaze)
    assert record["gaze"] == gaze
    assert "gaze" not in frame_record(0, 0.0, "tracked", np.zeros(6), np.zeros(4), None, {}, 0.5, 1.0)
