"""What a fit feeds its gradient graphs, step by step, written out from the conventions
(docs/design.md §6) rather than from the fitting code: the camera of the photo (the bundle's
focal factor times the larger side, the principal point at the centre) and of its crop, the
targets (the refiner's points, OpenCV indices + 0.5, in crop pixels), the relative depth less the
embedding's offsets, the bundle's landmark weights, the loss weights of each stage, pixel samples
at pixel centres inside the face outline and the photo, the pose-only first steps, and Adam's
first step of each pose component."""

import dataclasses

import cv2
import numpy as np
import pytest

from fv_runtime.bundle import Bundle, load_bundle
from fv_runtime.crop import CROP_MARGIN
from fv_runtime.detect import FACE_OVAL, LEFT_EYE_OUTER, RIGHT_EYE_OUTER
from fv_runtime.fit_config import FitConfig
from fv_runtime.fitting import Fitter, OnnxBackend
from scenes import HEIGHT, WIDTH, exact_scene

FOCAL_FACTOR = 2.7  # not the default bundle's 2.0: the fit must take the bundle's
CONFIG = FitConfig(refine_landmarks=False, landmark_iterations=12, rigid_iterations=5, photo_iterations=3,
                   render_size=96, lr_angle=0.004, lr_translation=0.3, w_lms=1.3, w_lms_photo=0.4, w_depth=0.6,
                   w_shape=0.02, w_exp=0.03, w_tex=0.7, w_photo=50.0, stages="base")


class Recorder:
    """A backend that runs the bundle's graphs and keeps every call's graph name and feeds."""

    def __init__(self, bundle):
        self.inner, self.calls = OnnxBackend(bundle), []

    def __call__(self, name, feeds):
        self.calls.append((name, {k: np.array(v) for k, v in feeds.items()}))
        return self.inner(name, feeds)

    def stage(self, name):
        return [feeds for graph, feeds in self.calls if graph == name]


@pytest.fixture(scope="module")
def bundle():
    b = load_bundle(None)
    model = {**b.manifest.model, "camera": {**b.manifest.model.get("camera", {}), "focal_factor": FOCAL_FACTOR}}
    return Bundle(b.root, dataclasses.replace(b.manifest, model=model), b.sha256)


@pytest.fixture(scope="module")
def recorded(bundle):
    """A fit of an exact scene whose face sits near the photo's left edge (its crop runs off the
    photo), given refined landmarks that differ from MediaPipe's."""
    recorder = Recorder(bundle)
    fitter = Fitter(bundle, CONFIG, backend=recorder)
    scene = exact_scene(fitter, 21, shift_px=(-95.0, 10.0))
    face = scene["face"]
    mediapipe = face.landmarks + np.float32([3.0, -2.0, 5.0])  # what the refiner moved away from
    face = dataclasses.replace(face, landmarks=mediapipe, refined=face.landmarks)
    result = fitter.fit_face(scene["image"], face)
    return {"recorder": recorder, "fitter": fitter, "scene": scene, "face": face, "result": result}


def _crop(points_xy):
    """The fit's crop written out: (x0, y0, side, scale) of the square ``CROP_MARGIN`` times the
    points' larger extent around their box centre, on whole pixels."""
    lo, hi = points_xy.min(0), points_xy.max(0)
    side = int(round(CROP_MARGIN * (hi - lo).max()))
    x0, y0 = (int(round(c - side / 2)) for c in (lo + hi) / 2)
    return x0, y0, side, CONFIG.render_size / side


def test_the_photo_camera_uses_the_bundles_focal_factor_and_the_centre(recorded):
    f, cx, cy = recorded["result"].camera
    assert f == pytest.approx(FOCAL_FACTOR * max(WIDTH, HEIGHT)) and WIDTH != HEIGHT
    assert (cx, cy) == (WIDTH / 2, HEIGHT / 2)


def test_landmark_feeds(recorded, bundle):
    face = recorded["face"]
    given = face.refined[:, :2].astype(np.float64) + 0.5  # the refiner's points, continuous pixels
    x0, y0, side, s = _crop(given)
    assert x0 < 0  # the crop runs off the photo's left edge
    iod = np.linalg.norm(given[RIGHT_EYE_OUTER] - given[LEFT_EYE_OUTER])
    f = FOCAL_FACTOR * max(WIDTH, HEIGHT)
    want = {"lm_target": (given - (x0, y0)) * s,
            "lm_depth": (face.refined[:, 2] - bundle.array("lm_depth_offset") * iod) * s,
            "lm_weight": bundle.array("lm_weight"),
            "camera": [f * s, (WIDTH / 2 - x0) * s, (HEIGHT / 2 - y0) * s],
            "w_lms": CONFIG.w_lms, "w_depth": CONFIG.w_depth * CONFIG.w_lms, "w_shape": CONFIG.w_shape,
            "w_exp": CONFIG.w_exp}
    calls = recorded["recorder"].stage("fit_landmarks")
    assert len(calls) == CONFIG.landmark_iterations
    for name, value in want.items():
        np.testing.assert_allclose(calls[0][name], value, rtol=1e-5, atol=1e-4, err_msg=name)
    photo = recorded["recorder"].stage("fit_photo")[0]
    for name in ("lm_target", "lm_depth", "lm_weight", "camera"):
        np.testing.assert_allclose(photo[name], want[name], rtol=1e-5, atol=1e-4, err_msg=name)
    np.testing.assert_allclose(recorded["result"].landmarks_refined, given, atol=1e-4)
    np.testing.assert_allclose(recorded["result"].landmarks_mediapipe, face.landmarks[:, :2] + 0.5, atol=1e-4)


def test_photometric_loss_weights(recorded):
    want = {"w_photo": CONFIG.w_photo, "w_lms": CONFIG.w_lms_photo, "w_depth": CONFIG.w_depth * CONFIG.w_lms_photo,
            "w_shape": CONFIG.w_shape, "w_exp": CONFIG.w_exp, "w_tex": CONFIG.w_tex}
    for feeds in recorded["recorder"].stage("fit_photo"):
        for name, value in want.items():
            assert float(feeds[name]) == pytest.approx(value), name


def test_pixel_samples_are_centres_inside_the_face_outline_and_the_photo(recorded):
    given = recorded["face"].refined[:, :2].astype(np.float64) + 0.5
    x0, y0, side, s = _crop(given)
    hull = cv2.convexHull(((given[list(FACE_OVAL)] - (x0, y0)) * s).astype(np.float32))
    for feeds in recorded["recorder"].stage("fit_photo"):
        xy = feeds["pixel_xy"].astype(np.float64)
        assert len(xy) > 500
        np.testing.assert_array_equal(xy - 0.5, np.round(xy - 0.5))  # pixel centres
        inside = np.array([cv2.pointPolygonTest(hull, (float(x), float(y)), True) for x, y in xy])
        assert inside.min() > -1.1, inside.min()  # the outline, drawn on whole pixels (its edges included)
        # each sample's crop pixel lies wholly inside the photo (none reaches into the padding)
        left, right = x0 + (xy[:, 0] - 0.5) / s, x0 + (xy[:, 0] + 0.5) / s
        top, bottom = y0 + (xy[:, 1] - 0.5) / s, y0 + (xy[:, 1] + 0.5) / s
        assert left.min() >= -1e-6 and top.min() >= -1e-6 and right.max() <= WIDTH + 1e-6 and bottom.max() <= HEIGHT


def test_the_first_steps_move_the_pose_only_and_adams_first_step_is_the_learning_rate(recorded):
    calls = recorded["recorder"].stage("fit_landmarks")
    for feeds in calls[:CONFIG.rigid_iterations + 1]:  # the updates after steps 0..4 are pose-only
        assert not feeds["shape"].any() and not feeds["exp"].any()
    assert calls[-1]["shape"].any() and calls[-1]["exp"].any()
    step = np.abs(calls[1]["pose"].astype(np.float64) - calls[0]["pose"])
    lr = [CONFIG.lr_angle] * 3 + [CONFIG.lr_translation] * 3
    np.testing.assert_allclose(step, lr, rtol=1e-3)  # Adam's first step: lr * sign(gradient)


def test_a_photometric_stage_without_face_pixels_says_so(bundle):
    """Face-outline landmarks collapsed onto one point leave no pixel to compare: the stage stops
    at its first step saying why, and the fit keeps the landmark stage's result."""
    fitter = Fitter(bundle, CONFIG)
    scene = exact_scene(fitter, 22)
    points = scene["face"].landmarks.copy()
    points[list(FACE_OVAL), :2] = points[1, :2]  # the whole outline at the nose tip
    result = fitter.fit_face(scene["image"], dataclasses.replace(scene["face"], landmarks=points))
    photo = result.stages[-1]
    assert photo.name == "fit_photo" and photo.iterations == 0 and photo.best_step == -1
    assert "inside the face outline" in photo.stopped and "step 0" in photo.stopped
    assert all(np.isfinite(v).all() for v in result.params.values())
