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

from fv_runtime.camera import euler_to_matrix, model_to_camera, model_to_screen
from fv_runtime.crop import crop_box
from fv_runtime.detect import LEFT_EYE_OUTER, RIGHT_EYE_OUTER, Detection, FaceLandmarks
from fv_runtime.fit_config import FitConfig
from fv_runtime.fitting import Fitter
from fv_runtime.image_io import as_rgb_image
from fv_runtime.raster import barycentrics, rasterize
from fv_runtime.render import vertex_normals
from fv_runtime.sh import ambient_light, shade

WIDTH, HEIGHT = 260, 240
LANDMARK_SEEDS = (11, 12)
PHOTO_SEEDS = (11, 14)
MAX_REPROJECTION_PX = 0.05
MAX_ROTATION_DEG = 0.2


@pytest.fixture(scope="module")
def default_fitter():
    return Fitter(None, FitConfig(refine_landmarks=False))


def exact_scene(fitter: Fitter, seed: int, mean_face: bool = False) -> dict:
    """A random face (shape and expression at 0.5 sigma; the mean face with ``mean_face``; the
    mean albedo) at about 110 cm, turned by
    up to 25 degrees; its landmarks as MediaPipe would give them if it were exact (OpenCV pixel
    indices; z = the relative depth plus the embedding's per-landmark offset); its render with
    the runtime's rasterizer, perspective-correct interpolation and SH shading."""
    rng = np.random.default_rng(seed)
    m = fitter.model
    coeffs = m.random_coefficients(rng, 0.5)
    face = m.evaluate() if mean_face else m.evaluate(coeffs["shape"], coeffs["exp"])
    camera = fitter.camera(WIDTH, HEIGHT)
    angles = np.radians([rng.uniform(-12, 12), rng.uniform(-25, 25), rng.uniform(-8, 8)])
    offset = [rng.uniform(-2, 2), rng.uniform(-2, 2), -110.0]
    pose = np.concatenate([angles, -euler_to_matrix(angles) @ face.vertices.mean(0) + offset])
    points = fitter._landmark_points(face.vertices)
    screen = model_to_screen(points, pose, camera).astype(np.float64)
    xy, depth = screen[:, :2], screen[:, 2]
    w = fitter.lm_weight
    mean_depth = (depth * w).sum() / w.sum()
    iod = np.linalg.norm(xy[RIGHT_EYE_OUTER] - xy[LEFT_EYE_OUTER])
    z = camera[0] * (depth - mean_depth) / mean_depth + fitter.lm_depth_offset * iod
    landmarks = np.column_stack([xy - 0.5, z]).astype(np.float32)  # OpenCV pixel indices

    light = ambient_light(0.9)
    light[[1, 10, 19]] += 0.15  # some light from above
    light[[3, 12, 21]] -= 0.1
    verts_screen = model_to_screen(face.vertices, pose, camera)
    r = rasterize(verts_screen, m.triangles, WIDTH, HEIGHT, impl="numpy")
    ii, jj = np.nonzero(r.tri_id >= 0)
    bary = barycentrics(verts_screen, m.triangles, r.tri_id)[ii, jj].astype(np.float64)[..., None]
    corners = m.triangles[r.tri_id[ii, jj]]
    normals = vertex_normals(model_to_camera(face.vertices, pose), m.triangles).astype(np.float64)
    n = (normals[corners] * bary).sum(1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    image = np.full((HEIGHT, WIDTH, 3), 0.45)
    image[ii, jj] = shade((face.colours[corners] * bary).sum(1), n, light)
    image = np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)
    detection = Detection(np.zeros(4, np.float32), np.zeros((6, 2), np.float32), 1.0)
    return {"image": as_rgb_image(image, "exact"), "face": FaceLandmarks(detection, landmarks, 1.0),
            "pose": pose, "xy": xy, "side": crop_box(xy)[2]}


def exact_config(scene: dict, **options) -> FitConfig:
    """A crop at the photo's own resolution (crop pixels = photo pixels, so the render's pixel
    samples are the crop's), MediaPipe's landmarks as given (no refiner)."""
    return FitConfig(refine_landmarks=False, render_size=scene["side"], **options)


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
