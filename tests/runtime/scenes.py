"""Exact test scenes for the fit: a known face of the default model, the landmarks MediaPipe
would give if it were exact, and a render of the face with the fit's own shading."""

import numpy as np

from fv_runtime.camera import euler_to_matrix, model_to_camera, model_to_screen
from fv_runtime.crop import crop_box
from fv_runtime.detect import LEFT_EYE_OUTER, RIGHT_EYE_OUTER, Detection, FaceLandmarks
from fv_runtime.fitting import Fitter
from fv_runtime.image_io import as_rgb_image
from fv_runtime.raster import barycentrics, rasterize
from fv_runtime.render import vertex_normals
from fv_runtime.sh import ambient_light, shade

WIDTH, HEIGHT = 260, 240


def exact_scene(fitter: Fitter, seed: int, mean_face: bool = False, shift_px=(0.0, 0.0)) -> dict:
    """A random face (shape and expression at 0.5 sigma; the mean face with ``mean_face``; the
    mean albedo) at about 110 cm, turned by
    up to 25 degrees; its landmarks as MediaPipe would give them if it were exact (OpenCV pixel
    indices; z = the relative depth plus the embedding's per-landmark offset); its render with
    the runtime's rasterizer, perspective-correct interpolation and SH shading. ``shift_px``
    moves the face by about that many pixels (x right, y down) from the photo's centre."""
    rng = np.random.default_rng(seed)
    m = fitter.model
    coeffs = m.random_coefficients(rng, 0.5)
    face = m.evaluate() if mean_face else m.evaluate(coeffs["shape"], coeffs["exp"])
    camera = fitter.camera(WIDTH, HEIGHT)
    angles = np.radians([rng.uniform(-12, 12), rng.uniform(-25, 25), rng.uniform(-8, 8)])
    offset = [rng.uniform(-2, 2) + shift_px[0] * 110.0 / camera[0], rng.uniform(-2, 2) - shift_px[1] * 110.0 / camera[0],
              -110.0]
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
