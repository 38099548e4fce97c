"""The fitting loop: its pieces (crop, initial pose, guarded Adam stages) and whole fits of
rendered faces with the embedded default bundle."""

from dataclasses import replace

import numpy as np
import pytest

from fv_runtime import fit
from fv_runtime.camera import euler_to_matrix, model_to_screen
from fv_runtime.contract import BundleError
from fv_runtime.detect import Detection, FaceLandmarks, NoFaceError
from fv_runtime.fit_config import FitConfig
from fv_runtime.fitting import Fitter, OnnxBackend, StageStop, frontal_pose, initial_pose, run_stage
from fv_runtime.image_io import ImageError, as_rgb_image
from fv_training.models.landmark_embedding import render_view

FAST = FitConfig(landmark_iterations=40, rigid_iterations=10, photo_iterations=6, stages="base")  # phase 1


@pytest.fixture(scope="module")
def fitter():
    return Fitter(None, FAST)


@pytest.fixture(scope="module")
def rendered(fitter):
    """A random face of the default model rendered at yaw 20, pitch -8 (truth kept)."""
    m = fitter.model
    c = m.random_coefficients(np.random.default_rng(7), 0.8)
    face = m.evaluate(**c)
    focal = 2.0 * 512
    img, _, pose, cam = render_view(face.vertices, face.colours, m.triangles, 20, -8, size=512, focal=focal)
    return {"image": img, "pose": pose, "camera": cam, "face": face}


def test_initial_pose_recovers_a_known_pose():
    rng = np.random.default_rng(2)
    pts = rng.normal(0, 5, (60, 3))
    cam = np.array([1000.0, 256.0, 256.0])
    pose = np.array([0.2, -0.4, 0.1, 1.0, -2.0, -55.0])
    found = initial_pose(pts, model_to_screen(pts, pose, cam)[:, :2].astype(np.float64), cam)
    np.testing.assert_allclose(euler_to_matrix(found[:3]), euler_to_matrix(pose[:3]), atol=1e-4)
    np.testing.assert_allclose(found[3:], pose[3:], atol=1e-3)


def _frontal_points(rng):
    """A face-sized point cloud (cm) seen frontally at 60 cm right of a principal point far to
    the left (a face right of the crop centre has cx < 0 in crop pixels)."""
    pts = rng.normal(0, [4.0, 5.0, 1.5], (60, 3))
    cam = np.array([400.0, -150.0, 80.0])
    pose = np.array([0.0, 0.0, 0.0, 9.0, 1.0, -60.0])
    return pts, model_to_screen(pts, pose, cam)[:, :2].astype(np.float64), cam, pose


def test_frontal_pose_recovers_position_and_distance(rng):
    pts, xy, cam, pose = _frontal_points(rng)
    found = frontal_pose(pts, xy, cam)
    assert np.all(found[:3] == 0)
    assert abs(found[5] / pose[5] - 1) < 0.05
    reproj = model_to_screen(pts, found, cam)[:, :2]
    spread = np.sqrt(((xy - xy.mean(0)) ** 2).sum(1).mean())
    assert np.linalg.norm(reproj.mean(0) - xy.mean(0)) < 0.01 * spread
    assert np.sqrt(((reproj - xy) ** 2).sum(1).mean()) < 0.1 * spread


def test_initial_pose_falls_back_soundly_when_solvepnp_fails(rng, monkeypatch, caplog):
    from fv_runtime import fitting

    pts, xy, cam, pose = _frontal_points(rng)
    monkeypatch.setattr(fitting.cv2, "solvePnP", lambda *a, **k: (False, None, None))
    found = initial_pose(pts, xy, cam)
    assert "solvePnP failed" in caplog.text
    assert abs(found[5] / pose[5] - 1) < 0.05, found
    np.testing.assert_allclose(found[3:5], pose[3:5], atol=0.05 * 60)
    # a solution behind the camera is refused the same way
    monkeypatch.setattr(fitting.cv2, "solvePnP", lambda *a, **k: (True, np.zeros((3, 1)), np.array([[0.0], [0.0], [-5.0]])))
    np.testing.assert_allclose(initial_pose(pts, xy, cam), frontal_pose(pts, xy, cam))


def quadratic(target):
    def step(p, it):
        d = p["x"] - target
        return float((d * d).sum()), {"x": 2 * d}, (it,)
    return step


def test_run_stage_converges_and_reports():
    params = {"x": np.zeros(3, np.float32)}
    seen = []
    report, aux = run_stage("q", quadratic(np.array([1.0, -2.0, 0.5])), params, {"x": 0.1}, 300, 10.0,
                            progress=lambda *a: seen.append(a))
    np.testing.assert_allclose(params["x"], [1, -2, 0.5], atol=0.05)
    assert report.iterations == 300 and report.loss_end < 1e-2 < report.loss_start and not report.stopped
    assert len(report.history) == 300 and seen[-1][:3] == ("q", 300, 300)
    assert report.loss_end == min(report.history) and aux == (report.best_step,)


def test_run_stage_returns_the_best_evaluated_parameters_with_their_loss():
    """Adam with a large step overshoots a quadratic and oscillates: the stage returns the
    parameters of its lowest evaluated loss (not Adam's last, never evaluated iterate)."""
    evaluated = []

    def step(p, it):
        evaluated.append(p["x"].copy())
        return quadratic(np.array([0.3]))(p, it)

    params = {"x": np.zeros(1, np.float32)}
    report, aux = run_stage("q", step, params, {"x": 0.25}, 12, 1e6)
    losses = np.array(report.history)
    best = int(np.argmin(losses))
    assert len(evaluated) == 12 and best < 11  # the last step is not the best here
    np.testing.assert_array_equal(params["x"], evaluated[best])
    assert report.best_step == best and aux == (best,) and report.loss_end == losses[best]
    assert report.loss_start == losses[0] and not report.stopped


def test_a_step_can_stop_the_stage_with_a_reason():
    def step(p, it):
        if it == 3:
            raise StageStop("the mesh covers only 7 pixels")
        return quadratic(np.ones(2))(p, it)

    params = {"x": np.zeros(2, np.float32)}
    report, aux = run_stage("q", step, params, {"x": 0.1}, 50, 10.0)
    assert report.iterations == 3 and report.stopped == "the mesh covers only 7 pixels at step 3"
    assert report.best_step == 2 and aux == (2,) and np.isfinite(report.loss_end)


def test_run_stage_stops_on_nan_and_keeps_the_best():
    def step(p, it):
        loss, grads, aux = quadratic(np.ones(2))(p, it)
        return (float("nan") if it == 5 else loss), grads, aux
    params = {"x": np.zeros(2, np.float32)}
    report, aux = run_stage("q", step, params, {"x": 0.1}, 50, 10.0)
    assert report.iterations == 5 and "non-finite" in report.stopped
    assert np.isfinite(params["x"]).all() and aux == (4,)


def test_run_stage_stops_on_divergence():
    def step(p, it):
        return float(10.0 ** it), {"x": np.ones(1)}, ()
    params = {"x": np.zeros(1, np.float32)}
    report, _ = run_stage("q", step, params, {"x": 0.1}, 20, 50.0)
    assert "diverged" in report.stopped and report.iterations == 4  # 3 steps in a row above 50x
    np.testing.assert_array_equal(params["x"], [0.0])  # the best (first) parameters are back


def test_frozen_parameters_do_not_move():
    params = {"x": np.zeros(2, np.float32), "y": np.zeros(2, np.float32)}

    def step(p, it):
        return float(((p["x"] - 1) ** 2).sum() + ((p["y"] - 1) ** 2).sum()), {"x": 2 * (p["x"] - 1),
                                                                               "y": 2 * (p["y"] - 1)}, ()
    run_stage("q", step, params, {"x": 0.1, "y": 0.1}, 10, 10.0, frozen=lambda it: ("y",))
    assert (params["x"] > 0.5).all() and (params["y"] == 0).all()


def test_fit_of_a_rendered_face(fitter, rendered):
    result = fitter.fit_image(as_rgb_image(rendered["image"], "render"))[0]
    assert [s.name for s in result.stages] == ["fit_landmarks", "fit_photo"]
    for s in result.stages:
        assert s.loss_end < s.loss_start and not s.stopped
    assert result.landmarks_fitted.shape == result.landmarks_mediapipe.shape == (468, 2)
    assert result.landmarks_refined is not None and result.landmarks_target is result.landmarks_refined
    # fitted landmarks follow the detected ones: within 2% of the image side (weighted mean)
    assert result.landmark_error() < 0.02 * 512
    # pose: the render's rotation within 10 degrees, distance within 10%
    r = euler_to_matrix(result.params["pose"][:3]).T @ euler_to_matrix(rendered["pose"][:3])
    angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    assert angle < 10, angle
    assert abs(result.params["pose"][5] / rendered["pose"][5] - 1) < 0.1
    np.testing.assert_allclose(result.camera, rendered["camera"], rtol=1e-6)
    assert all(np.isfinite(v).all() for v in result.params.values())
    assert result.params["light"].shape == (27,) and result.bundle_sha256 == fitter.bundle.sha256


class NamedRecorder:
    """A backend that runs the bundle's graphs and keeps, per call, the graph name, copies of the
    feeds and the outputs under the manifest's output names."""

    def __init__(self, bundle):
        self.inner, self.bundle, self.calls = OnnxBackend(bundle), bundle, []

    def __call__(self, name, feeds):
        out = self.inner(name, feeds)
        names = [t.name for t in self.bundle.manifest.graphs[name].outputs]
        assert len(names) == len(out)
        self.calls.append((name, {k: np.array(v) for k, v in feeds.items()}, dict(zip(names, out))))
        return out


def test_each_gradient_of_the_photometric_graph_moves_its_own_parameter():
    # the fitter unpacks the graph's outputs by position; Adam's first step moves each element
    # by lr * sign(gradient), so the first photometric update shows which gradient reached which
    # parameter (the light's included: it must change in the photometric stage)
    config = FitConfig(refine_landmarks=False, landmark_iterations=3, rigid_iterations=0, photo_iterations=2,
                       render_size=96, stages="base")
    fitter = Fitter(None, config)
    recorder = NamedRecorder(fitter.bundle)
    fitter.backend = recorder
    width, height = 240, 220
    camera = fitter.camera(width, height)
    face = fitter.model.evaluate()
    angles = np.array([0.05, 0.2, -0.03])
    pose = np.concatenate([angles, -euler_to_matrix(angles) @ face.vertices.mean(0) + [1.0, -2.0, -110.0]])
    xy = model_to_screen(fitter._landmark_points(face.vertices), pose, camera)[:, :2]
    landmarks = np.column_stack([xy - 0.5, np.zeros(len(xy))]).astype(np.float32)
    detection = Detection(np.zeros(4, np.float32), np.zeros((6, 2), np.float32), 1.0)
    photo = np.zeros((height, width, 3), np.uint8)
    photo[:, :, 0], photo[:, :, 1], photo[:, :, 2] = 190, 140, 110
    photo[: height // 2, :, 1] = 90  # some structure for the shape and pose
    fitter.fit_face(as_rgb_image(photo), FaceLandmarks(detection, landmarks, 1.0))
    calls = [(feeds, out) for graph, feeds, out in recorder.calls if graph == "fit_photo"]
    assert len(calls) == 2
    (before, grads), (after, _) = calls
    lr = {"shape": config.lr_shape, "exp": config.lr_exp, "tex": config.lr_tex, "light": config.lr_light,
          "pose": np.array([config.lr_angle] * 3 + [config.lr_translation] * 3)}
    for name in ("shape", "exp", "tex", "pose", "light"):
        g = grads[f"grad_{name}"].astype(np.float64)
        assert g.shape == before[name].shape, name
        clear = np.abs(g) > 1e-4  # lr * g / (|g| + eps) is lr * sign(g) to 1e-4
        assert clear.sum() >= min(3, g.size), name
        step = after[name].astype(np.float64) - before[name]
        want = -np.broadcast_to(lr[name], g.shape) * np.sign(g)
        np.testing.assert_allclose(step[clear], want[clear], rtol=2e-3, atol=1e-6, err_msg=name)
    assert np.abs(after["light"] - before["light"]).max() > 0.5 * config.lr_light


def test_fit_is_deterministic(fitter, rendered):
    a = fitter.fit_image(as_rgb_image(rendered["image"]))[0]
    b = fitter.fit_image(as_rgb_image(rendered["image"]))[0]
    for k in a.params:
        np.testing.assert_array_equal(a.params[k], b.params[k])


def test_fit_api_takes_paths_arrays_and_loaded_images(tmp_path, rendered):
    import cv2

    from fv_runtime.image_io import read_image

    path = tmp_path / "face.png"
    cv2.imwrite(str(path), rendered["image"][..., ::-1])
    config = replace(FAST, photo_iterations=0)
    from_path = fit(path, config=config)[0]
    from_array = fit(rendered["image"], config=config)[0]
    assert from_path.image_name == "face.png" and from_array.image_name == "image"
    np.testing.assert_allclose(from_path.params["pose"], from_array.params["pose"], atol=1e-5)
    assert len(from_path.stages) == 1
    fitter = Fitter(None, config)
    for given in (str(path), path, read_image(path), rendered["image"]):
        (result,) = fitter.fit_image(given)
        np.testing.assert_allclose(result.params["pose"], from_path.params["pose"], atol=1e-5)
    assert len(fitter.find_faces(str(path))) == 1
    with pytest.raises(ImageError, match="expected an image file path"):
        fitter.fit_image(42)


def test_fit_errors(tmp_path, tiny_bundle_dir):
    with pytest.raises(NoFaceError, match="no face found in image"):
        fit(np.full((200, 200, 3), 128, np.uint8), config=FAST)
    with pytest.raises(ImageError):
        fit(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ImageError, match="does not exist"):
        fit(tmp_path / "missing.jpg")
    with pytest.raises(BundleError, match="cannot fit photos"):
        Fitter(tiny_bundle_dir)

