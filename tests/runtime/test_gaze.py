"""fv_runtime.gaze, eyes and iris: the iris residual's Jacobian against finite differences on
fresh random inputs, a known gaze recovered from its own projection, the binocular prior (the
camera fixation's angles, its Jacobian, the joint fit recovering a fixation and holding crossed
iris targets together), the eyeballs' anchoring to the iris model's eye contour (the move, the
face's contour landmarks), the ARKit eye-look mapping,
the eyeballs placed on the tiny bundle, the eye crops (the subject's left eye flipped)."""

from __future__ import annotations

import numpy as np
import pytest

from synthetic import tiny_eyeballs, tiny_model

from fv_runtime.bundle import load_bundle
from fv_runtime.eyes import EyeModel, PlacedEyes, eye_model_of, gaze_rotation
from fv_runtime.gaze import (anchor_eyes, binocular_residuals, eye_look_weights, face_contour_px, fit_eye, fit_eyes,
                             fit_gaze, fixation_angles, iris_residuals, with_eye_look)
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
    w = eye_look_weights(np.array([[17.25, 45.0], [17.25, -6.9]]))  # both turned towards +x (the face's left)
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


def _eye_pair(rng):
    """Two eyeballs ~6.2 cm apart (eye 0 at +x) and a head ~50-90 cm in front of the camera."""
    centres = np.array([[3.1, 0.0, 0.0], [-3.1, 0.0, 0.0]]) + rng.normal(0, 0.1, (2, 3))
    lever = np.array([[0.2, 0.1, 1.25], [-0.2, 0.1, 1.25]])
    placed = PlacedEyes(centres=centres, scales=rng.uniform(0.95, 1.05, 2), rest=np.zeros((2, 1, 3)), iris=lever)
    pose = np.r_[rng.uniform(-0.3, 0.3, 3), rng.normal(0, 3, 2), -rng.uniform(50, 90)]
    camera = np.array([rng.uniform(800, 1500), 320.0, 240.0])
    return placed, pose, camera


def _project_iris(placed, angles, pose, camera):
    return np.array([iris_residuals(angles[e], placed.centres[e], placed.scales[e], placed.iris[e], pose, camera,
                                    np.zeros(2))[0] for e in range(2)])


def test_fixation_angles_point_both_eyes_at_the_camera(rng):
    from fv_runtime.camera import euler_to_matrix

    for _ in range(3):
        placed, pose, _ = _eye_pair(rng)
        fix = fixation_angles(placed.centres, pose)
        head = euler_to_matrix(pose[:3])
        for e in range(2):
            origin = head @ placed.centres[e] + pose[3:]  # the eye in the camera frame
            ray = head @ gaze_rotation(*fix[e]) @ [0.0, 0.0, 1.0]
            np.testing.assert_allclose(ray, -origin / np.linalg.norm(origin), atol=1e-9)
        vergence = fix[0, 0] - fix[1, 0]  # eye 0 (+x) turns towards -x, eye 1 towards +x
        assert -9 < vergence < -3 and abs(fix[0, 1] - fix[1, 1]) < 1.0


def test_binocular_jacobian_matches_finite_differences(rng):
    a, fix = rng.uniform(-30, 30, (2, 2)), rng.uniform(-30, 30, (2, 2))
    r, j = binocular_residuals(a, fix, 2.5, 0.7)
    fd = np.stack([(binocular_residuals(a + 1e-4 * np.eye(4)[k].reshape(2, 2), fix, 2.5, 0.7)[0]
                    - binocular_residuals(a - 1e-4 * np.eye(4)[k].reshape(2, 2), fix, 2.5, 0.7)[0]) / 2e-4
                   for k in range(4)], 1)
    np.testing.assert_allclose(j, fd, atol=1e-8)
    np.testing.assert_allclose(r, [((a[0, 0] - a[1, 0]) - (fix[0, 0] - fix[1, 0])) / 2.5,
                                   ((a[0, 1] - a[1, 1]) - (fix[0, 1] - fix[1, 1])) / 0.7])


def test_the_joint_fit_recovers_a_fixation_and_holds_the_eyes_together(rng):
    placed, pose, camera = _eye_pair(rng)
    truth = fixation_angles(placed.centres, pose) + rng.uniform(-20, 20, 2)  # both eyes moved alike
    # the camera-fixation vergence is the prior's, so a gaze of its vergence is recovered exactly
    fix = fixation_angles(placed.centres, pose)
    truth = fix + (truth - fix).mean(0)
    target = _project_iris(placed, truth, pose, camera)
    got = fit_eyes(placed, pose, camera, target, sigma_px=np.full(2, 0.5), prior_deg=1e6, iterations=30)
    np.testing.assert_allclose(got, truth, atol=1e-3)
    # iris targets of eyes crossed by 5 degrees each and 5 apart vertically (disagreeing eyes): alone
    # the eyes follow them; jointly the vergence and disparity move towards the fixation's, all the
    # way under a tight prior, not at all under a vanishing one
    skewed = _project_iris(placed, truth + [[-5.0, 2.5], [5.0, -2.5]], pose, camera)
    alone = np.array([fit_eye(placed.centres[e], placed.scales[e], placed.iris[e], pose, camera, skewed[e], 0.5)
                      for e in range(2)])
    diff = lambda a: a[0] - a[1]  # noqa: E731
    joint = fit_eyes(placed, pose, camera, skewed, np.full(2, 0.5))
    tight = fit_eyes(placed, pose, camera, skewed, np.full(2, 0.5), sigma_vergence=1e-4, sigma_disparity=1e-4,
                     iterations=30)
    loose = fit_eyes(placed, pose, camera, skewed, np.full(2, 0.5), sigma_vergence=1e6, sigma_disparity=1e6,
                     iterations=30)
    assert np.abs(diff(alone) - diff(fix)).min() > 3
    np.testing.assert_allclose(diff(tight), diff(fix), atol=0.01)
    np.testing.assert_allclose(loose, alone, atol=0.01)
    assert (np.abs(diff(joint) - diff(fix)) < 0.9 * np.abs(diff(alone) - diff(fix))).all()
    np.testing.assert_allclose(tight.mean(0), alone.mean(0), atol=1.0)  # where both look: the irises'


def test_anchoring_moves_each_eyeball_by_the_contour_shift(rng):
    from types import SimpleNamespace

    placed, pose, camera = _eye_pair(rng)
    face = rng.normal(300, 20, (2, 16, 2))
    shift = np.array([[2.5, -1.0], [-1.5, 0.5]])
    eyes = [SimpleNamespace(contour=np.c_[face[e] + shift[e] - 0.5, np.zeros(16)]) for e in range(2)]  # pixel indices
    moved, moves = anchor_eyes(placed, eyes, face, pose, camera, max_move=10.0, weight=1.0, bias=(0.0, 0.0))
    for e in range(2):
        before, after = (iris_residuals(np.zeros(2), p.centres[e], 1.0, np.zeros(3), pose, camera, np.zeros(2))[0]
                         for p in (placed, moved))
        np.testing.assert_allclose(after - before, shift[e], atol=1e-6)  # the centre's projection follows the shift
    np.testing.assert_array_equal(moved.iris, placed.iris)
    _, clipped = anchor_eyes(placed, eyes, face, pose, camera, max_move=0.01, weight=1.0, bias=(0.0, 0.0))
    np.testing.assert_allclose(np.linalg.norm(clipped, axis=1), 0.01)
    np.testing.assert_allclose(clipped / 0.01, moves / np.linalg.norm(moves, axis=1, keepdims=True))
    _, half = anchor_eyes(placed, eyes, face, pose, camera, max_move=10.0, weight=0.5, bias=(0.0, 0.0))
    np.testing.assert_allclose(half, moves / 2, atol=1e-12)
    # a contour shifted by just the bias (towards the nose and down, in corner distances) moves nothing
    face[:, 0], face[:, 8] = [[400.0, 300.0], [200.0, 300.0]], [[360.0, 300.0], [240.0, 300.0]]  # eye 0 on the right
    biased = [SimpleNamespace(contour=np.c_[face[e] + [-4.0 if e == 0 else 4.0, 0.8] - 0.5, np.zeros(16)])
              for e in range(2)]
    _, none = anchor_eyes(placed, biased, face, pose, camera, weight=1.0, bias=(0.1, 0.02))
    np.testing.assert_allclose(none, 0.0, atol=1e-12)


def test_face_contour_landmarks_on_the_default_bundle(rng):
    from fv_runtime.camera import model_to_screen
    from fv_runtime.contract import Names
    from fv_runtime.iris import CONTOUR_LANDMARKS

    bundle = load_bundle(None)
    mean = bundle.array(Names.MEAN_SHAPE).astype(np.float64)
    placed, pose, camera = _eye_pair(rng)
    got = face_contour_px(bundle, mean, pose, camera)
    assert got.shape == (2, 16, 2) and len({*CONTOUR_LANDMARKS[0], *CONTOUR_LANDMARKS[1]}) == 32
    corners, bary = bundle.array(Names.LM_VERTICES), bundle.array(Names.LM_BARY)
    for e in range(2):
        points = (mean[corners[list(CONTOUR_LANDMARKS[e])]] * bary[list(CONTOUR_LANDMARKS[e])][..., None]).sum(1)
        np.testing.assert_allclose(got[e], model_to_screen(points, pose, camera)[:, :2], atol=1e-3)
        # point 0 is the outer corner, 8 the inner: the subject's left eye (0) lies at +x
        outer, inner = points[0, 0], points[8, 0]
        assert (outer > inner > 0) if e == 0 else (outer < inner < 0)
