"""Fits of exact data: the embedding points of a known face projected exactly (the landmarks a
fit is given, with MediaPipe's relative depth), and a render of that face with the fit's own
shading. The fit must find the truth to a small fraction of a pixel and of a degree, so that a
half-pixel or one-pixel offset anywhere on the way (OpenCV indices, crop, camera, pixel samples)
fails (a half-pixel shift of the photometric samples gives about 0.12 px here, of the landmarks
0.6 px). The truth is the optimum: the landmark test turns the regularisers off, the photometric
test fits the mean face (every regulariser at its minimum). Seeds are fixed: these are
convergence tests."""

import numpy as np
import pytest

from fv_runtime.camera import euler_to_matrix
from fv_runtime.fit_config import FitConfig
from fv_runtime.fitting import Fitter
from scenes import exact_scene

LANDMARK_SEEDS = (11, 12)
PHOTO_SEEDS = (11, 14)
MAX_REPROJECTION_PX = 0.05
MAX_ROTATION_DEG = 0.2


@pytest.fixture(scope="module")
def default_fitter():
    return Fitter(None, FitConfig(refine_landmarks=False, stages="base"))


def exact_config(scene: dict, **options) -> FitConfig:
    """A crop at the photo's own resolution (crop pixels = photo pixels, so the render's pixel
    samples are the crop's), MediaPipe's landmarks as given (no refiner); phase 1 only."""
    return FitConfig(refine_landmarks=False, render_size=scene["side"], stages="base", **options)


def errors(result, scene) -> tuple[float, float]:
    """(weighted mean reprojection error of the landmarks in pixels, rotation error in degrees)."""
    e = np.linalg.norm(result.landmarks_fitted - scene["xy"], axis=1)
    w = result.landmark_weight
    r = euler_to_matrix(result.params["pose"][:3]).T @ euler_to_matrix(scene["pose"][:3])
    angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
    return float((e * w).sum() / w.sum()), float(angle)


@pytest.mark.parametrize("seed", LANDMARK_SEEDS)
def test_landmark_stage_finds_the_truth(default_fitter, seed):
    """From solvePnP on the mean face to the true face, pose and expression: the landmark graph,
    its camera, the depth term and the crop's pixel bookkeeping. (The distance is not checked:
    with free shape coefficients a smaller face nearer the camera projects the same.)"""
    scene = exact_scene(default_fitter, seed)
    config = exact_config(scene, landmark_iterations=600, photo_iterations=0, w_shape=0.0, w_exp=0.0)
    result = Fitter(default_fitter.bundle, config).fit_face(scene["image"], scene["face"])
    reprojection, rotation = errors(result, scene)
    print(f"seed {seed}: reprojection {reprojection:.4f} px, rotation {rotation:.4f} deg")
    assert result.stages[0].best_step > 500  # the stage did the work (not solvePnP alone)
    assert reprojection < MAX_REPROJECTION_PX and rotation < MAX_ROTATION_DEG


@pytest.mark.parametrize("seed", PHOTO_SEEDS)
def test_photometric_stage_keeps_the_truth(default_fitter, seed):
    """The photometric stage starts at the truth with a guessed light (ambient, from the face's
    median colour) and must come back to it: its pixel samples, crop, mask and shading agree with
    the render's."""
    scene = exact_scene(default_fitter, seed, mean_face=True)
    fitter = Fitter(default_fitter.bundle, exact_config(scene, photo_iterations=150))
    result = fitter.fit_face(scene["image"], scene["face"])
    reprojection, rotation = errors(result, scene)
    print(f"seed {seed}: reprojection {reprojection:.4f} px, rotation {rotation:.4f} deg")
    assert result.stages[-1].name == "fit_photo" and not result.stages[-1].stopped
    assert reprojection < MAX_REPROJECTION_PX and rotation < MAX_ROTATION_DEG
