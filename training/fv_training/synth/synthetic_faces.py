"""Held-out synthetic test photos drawn from the ICT prior, for fitting benchmarks.

Each :class:`TestFace` is one random face: identity ``neutral + sum_i c_i id_deltas[i]`` with
``c ~ N(0, 1)``; a sparse, moderate expression (the blendshape combinations of
:mod:`fv_training.models.sampling`, scaled down, moved onto the identity by the same deformation
transfer); a procedural albedo (:mod:`fv_training.synth.albedo`); a random pose (yaw within +-40 deg,
pitch +-20 deg, roll +-10 deg); random second-order SH light whose irradiance stays positive
over the hemisphere that faces the camera; a procedural background (a smooth gradient with
blurred colour blobs); a pinhole camera of focal ``focal_factor * size`` at a distance where the
face fills 40 to 60 % of the image.

Shading is per vertex, as the fitting graphs model it (:func:`fv_runtime.sh.shade`: albedo times
the SH irradiance at the camera-space normal, clipped to [0, 1]) and interpolated over the
triangles by :func:`fv_runtime.render.render_colours`. The face area has holes at the eyes and the
mouth (ICT keeps eyeballs and the mouth socket apart): they are painted on the background layer
as a sclera with an iris and as a dark mouth interior, so that only the holes show them.

Everything depends only on the ``rng`` passed in; benchmarks draw their faces from seeds that
training never uses (for example ``default_rng(1000 + i)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from fv_runtime.camera import camera_to_screen, euler_to_matrix, model_to_screen
from fv_runtime.render import render_colours, vertex_normals
from fv_runtime.sh import sh_basis, shade

from .albedo import generate_vertex_albedo
from ..models.ict_prior import FacePrior
from ..models.sampling import deformation_jacobians, expression_weights

NARROW_FACE_VERTICES = 6706  # ICT's narrow face (forehead to chin, no ears or neck)
YAW_DEG, PITCH_DEG, ROLL_DEG = 40.0, 20.0, 10.0
FILL_RANGE = (0.4, 0.6)  # larger side of the projected narrow face / image side
EXPRESSION_SCALE = (0.3, 0.7)  # the blendshape weights of sampling.py are scaled by this
MIN_IRRADIANCE, MAX_IRRADIANCE = 0.25, 2.0  # per channel, over the visible hemisphere
_EYES = ((36, 37, 38, 39, 40, 41), (42, 43, 44, 45, 46, 47))
_INNER_MOUTH = (60, 61, 62, 63, 64, 65, 66, 67)


@dataclass(frozen=True)
class TestFace:
    """One synthetic test photo and its ground truth.

    Attributes:
        image: ``[size, size, 3] uint8`` RGB.
        mask: ``[size, size] bool`` pixels covered by the face mesh.
        vertices: ``[n, 3] float32`` the face in the model frame (centimetres), expression included.
        triangles: ``[t, 3] int32``.
        albedo: ``[n, 3] float32`` per-vertex albedo in [0, 1].
        pose: ``[6] float64`` (rx, ry, rz radians; tx, ty, tz cm), :mod:`fv_runtime.camera`.
        camera: ``[3] float64`` ``(f, cx, cy)`` pixels.
        light: ``[27] float64`` SH coefficients, :mod:`fv_runtime.sh`.
        landmarks_2d: ``[68, 2] float32`` the 68 Multi-PIE landmark vertices projected (pixels,
            continuous: pixel (row i, column j) has its centre at (j + 0.5, i + 0.5)).
        id_coeffs: ``[n_id] float32`` identity coefficients (unit variance).
        exp_weights: ``[n_exp] float32`` blendshape weights.
    """

    __test__ = False  # not a pytest class

    image: np.ndarray
    mask: np.ndarray
    vertices: np.ndarray
    triangles: np.ndarray
    albedo: np.ndarray
    pose: np.ndarray
    camera: np.ndarray
    light: np.ndarray
    landmarks_2d: np.ndarray
    id_coeffs: np.ndarray
    exp_weights: np.ndarray


def sample_geometry(prior: FacePrior, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random identity with a moderate expression: ``(vertices [n, 3] float32, id_coeffs
    [n_id] float32, exp_weights [n_exp] float32)``."""
    coeffs = rng.standard_normal(prior.id_deltas.shape[0]).astype(np.float32)
    identity = prior.neutral + np.einsum("k,kvc->vc", coeffs, prior.id_deltas)
    weights = expression_weights(prior, 1, rng, max_active=4)[0] * np.float32(rng.uniform(*EXPRESSION_SCALE))
    offsets = np.einsum("k,kvc->vc", weights, prior.exp_deltas)
    jac = deformation_jacobians(prior.neutral, identity, prior.triangles).astype(np.float32)
    vertices = identity + np.einsum("vab,vb->va", jac, offsets)
    return vertices.astype(np.float32), coeffs, weights.astype(np.float32)


def hemisphere_normals(n: int = 2000) -> np.ndarray:
    """``[n, 3]`` unit normals spread evenly over the hemisphere facing the camera (z >= 0)."""
    i = np.arange(n) + 0.5
    z = 1.0 - i / n
    phi = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def irradiance_range(light: np.ndarray) -> tuple[float, float]:
    """Smallest and largest irradiance of ``light [27]`` over the visible hemisphere (any channel)."""
    e = sh_basis(hemisphere_normals()) @ np.asarray(light, np.float64).reshape(3, 9).T
    return float(e.min()), float(e.max())


def sample_light(rng: np.random.Generator, max_tries: int = 100) -> np.ndarray:
    """Random SH light ``[27] float64``: a slightly tinted ambient of 0.8 to 1.2 per channel,
    a first-order term from a random direction in front of the face and small random
    second-order terms; redrawn until the irradiance over the visible hemisphere lies in
    [:data:`MIN_IRRADIANCE`, :data:`MAX_IRRADIANCE`] for every channel."""
    unit = sh_basis(np.array([[0.0, 0.0, 1.0]]))[0, 0]  # band-0 basis value (constant)
    a1 = -sh_basis(np.array([[0.0, 0.0, 1.0]]))[0, 2]  # -A1 C1: band-1 basis per unit of z
    for _ in range(max_tries):
        ambient = rng.uniform(0.8, 1.2) * (1.0 + rng.normal(0.0, 0.05, 3))
        d = rng.normal(size=3) + np.array([0.0, 0.4, 1.2])
        d /= np.linalg.norm(d)
        strength = rng.uniform(0.0, 0.6)
        order2 = rng.normal(0.0, 0.08, 5)
        light = np.zeros((3, 9))
        for c in range(3):
            light[c, 0] = ambient[c] / unit
            light[c, 1:4] = -strength * ambient[c] / a1 * np.array([-d[1], d[2], -d[0]])
            light[c, 4:] = ambient[c] * (order2 + rng.normal(0.0, 0.01, 5))
        lo, hi = irradiance_range(light.reshape(-1))
        if MIN_IRRADIANCE <= lo and hi <= MAX_IRRADIANCE:
            return light.reshape(-1)
    raise RuntimeError(f"no positive SH light in {max_tries} draws")


def sample_background(rng: np.random.Generator, size: int) -> np.ndarray:
    """``[size, size, 3] uint8``: a smooth two-colour gradient, blurred colour blobs and
    low-frequency noise."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    angle = rng.uniform(0, 2 * np.pi)
    ramp = np.clip((np.cos(angle) * (xx - 0.5) + np.sin(angle) * (yy - 0.5)) + 0.5, 0, 1)[..., None]
    def colour():  # a grey level with a moderate tint
        return np.clip(rng.uniform(0.15, 0.85) + rng.normal(0.0, 0.12, 3), 0.0, 1.0)

    img = colour() * (1 - ramp) + colour() * ramp
    for _ in range(int(rng.integers(3, 9))):
        cx, cy, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.05, 0.3)
        w = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r))[..., None]
        img = img * (1 - 0.6 * w) + 0.6 * w * colour()
    noise = cv2.resize(rng.normal(0, 0.04, (8, 8, 3)).astype(np.float32), (size, size),
                       interpolation=cv2.INTER_CUBIC)
    return np.round(np.clip(img + noise, 0, 1) * 255).astype(np.uint8)


def _paint_holes(background: np.ndarray, lm2d: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Paint eyes (sclera, iris, pupil) and a dark mouth interior behind the face's holes, from
    the 68 Multi-PIE landmarks ``lm2d [68, 2]`` (continuous pixels)."""
    return paint_eyes_and_mouth(background, [lm2d[list(eye)] for eye in _EYES], lm2d[list(_INNER_MOUTH)], rng)


def paint_eyes_and_mouth(background: np.ndarray, eyes: list[np.ndarray], mouth: np.ndarray,
                         rng: np.random.Generator) -> np.ndarray:
    """Paint eyes and a mouth interior into a copy of ``background [H, W, 3] uint8``.

    Args:
        eyes: per eye, its contour ``[6, 2]`` (continuous pixels) starting at one corner, the
            opposite corner fourth (the Multi-PIE eye order).
        mouth: ``[k, 2]`` the inner lip contour.
        rng: the iris colour.
    """
    img = background.copy()
    shift = 16  # sub-pixel drawing: coordinates in 1/16 pixel
    iris = np.array([rng.uniform(40, 110), rng.uniform(25, 80), rng.uniform(15, 60)])
    if rng.random() < 0.25:  # light eyes
        iris = np.array([rng.uniform(60, 110), rng.uniform(90, 130), rng.uniform(110, 160)])
    for eye in eyes:
        pts = np.asarray(eye, np.float64) - 0.5  # continuous -> OpenCV pixel indices
        centre = pts.mean(0)
        grown = centre + 1.4 * (pts - centre)
        width = float(np.linalg.norm(pts[3] - pts[0]))
        cv2.fillPoly(img, [np.round(grown * shift).astype(np.int32)], (205, 200, 195), cv2.LINE_AA, shift=4)
        for radius, colour in ((0.26, iris), (0.11, (15, 12, 12))):
            cv2.circle(img, tuple(int(v) for v in np.round(centre * shift)), round(radius * width * shift),
                       tuple(float(c) for c in colour), -1, cv2.LINE_AA, shift=4)
    mouth = np.asarray(mouth, np.float64) - 0.5
    centre = mouth.mean(0)
    cv2.fillPoly(img, [np.round((centre + 1.5 * (mouth - centre)) * shift).astype(np.int32)],
                 (45, 18, 20), cv2.LINE_AA, shift=4)
    return img


def _place(vertices: np.ndarray, rotation: np.ndarray, focal: float, size: int, fill: float,
           offset_px: np.ndarray) -> np.ndarray:
    """Translation ``[3]`` that puts the narrow face's centre ``offset_px [2]`` from the image
    centre and its projected larger side at ``fill * size`` (refined for perspective)."""
    face = vertices[:min(len(vertices), NARROW_FACE_VERTICES)].astype(np.float64) @ rotation.T
    centre = face.mean(0)
    camera = np.array([focal, size / 2, size / 2])
    distance = focal * float((face.max(0) - face.min(0))[:2].max()) / (fill * size)

    def translation(d):
        return -centre + np.array([offset_px[0] * d / focal, -offset_px[1] * d / focal, -d])

    for _ in range(3):
        xy = camera_to_screen(face + translation(distance), camera)[:, :2]
        distance *= float((xy.max(0) - xy.min(0)).max()) / (fill * size)
    return translation(distance)


def sample_pose(vertices: np.ndarray, rng: np.random.Generator, size: int,
                focal_factor: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """A random pose of the test-photo distribution (see the module docstring) for a face of
    ``vertices [n, 3]`` in a ``size``-pixel image.

    Returns (``pose [6]``, ``camera [3]`` ``(f, cx, cy)``)."""
    angles = np.radians([rng.uniform(-PITCH_DEG, PITCH_DEG), rng.uniform(-YAW_DEG, YAW_DEG),
                         rng.uniform(-ROLL_DEG, ROLL_DEG)])
    focal = float(focal_factor) * size
    translation = _place(vertices, euler_to_matrix(angles), focal, size, rng.uniform(*FILL_RANGE),
                         rng.uniform(-0.06, 0.06, 2) * size)
    return np.r_[angles, translation], np.array([focal, size / 2, size / 2])


def make_test_face(prior: FacePrior, rng: np.random.Generator, size: int = 512, focal_factor: float = 2.0,
                   impl: str = "egl") -> TestFace:
    """Draw and render one held-out test face (see the module docstring).

    Args:
        prior: the face prior (:func:`fv_training.models.ict_prior.load_face_prior`).
        rng: the only source of randomness (a seed range distinct from training's).
        size: image side in pixels.
        focal_factor: focal length in units of ``size``.
        impl: renderer, ``"egl"`` or ``"numpy"`` (:func:`fv_runtime.render.render_colours`).
    """
    if not isinstance(size, (int, np.integer)) or size < 32:
        raise ValueError(f"size must be an integer >= 32, got {size!r}")
    if not focal_factor > 0:
        raise ValueError(f"focal_factor must be positive, got {focal_factor!r}")
    vertices, id_coeffs, exp_weights = sample_geometry(prior, rng)
    pose, camera = sample_pose(vertices, rng, size, focal_factor)
    rotation = euler_to_matrix(pose[:3])
    vuv = prior.vertex_uv()
    albedo = generate_vertex_albedo(vuv, vuv[prior.landmarks], 1, int(rng.integers(0, 2**31 - 1)))[0]
    light = sample_light(rng)
    screen = model_to_screen(vertices, pose, camera)
    normals = vertex_normals(vertices, prior.triangles) @ rotation.T.astype(np.float32)
    colours = np.clip(shade(albedo, normals, light), 0.0, 1.0).astype(np.float32)
    lm2d = screen[prior.landmarks, :2].astype(np.float32)
    background = _paint_holes(sample_background(rng, size), lm2d, rng)
    rgba = render_colours(screen, prior.triangles, size, size, colours, background=background, impl=impl)
    return TestFace(
        image=np.ascontiguousarray(rgba[..., :3]), mask=rgba[..., 3] > 0, vertices=vertices,
        triangles=prior.triangles.astype(np.int32), albedo=albedo.astype(np.float32), pose=pose,
        camera=camera, light=light, landmarks_2d=lm2d, id_coeffs=id_coeffs, exp_weights=exp_weights,
    )


def render_photo_like(vertices: np.ndarray, albedo: np.ndarray, triangles: np.ndarray, landmarks_68: np.ndarray,
                      pose: np.ndarray, camera: np.ndarray, size: int, rng: np.random.Generator,
                      impl: str = "egl", background: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Render a face as :func:`make_test_face` does (random SH light, procedural background,
    eyes and mouth painted behind the holes) at a given ``pose [6]`` and ``camera [3]``.

    ``background``: ``[size, size, 3] uint8`` to paint the holes on instead of a new
    :func:`sample_background` (which takes most of the time).

    Returns (``[size, size, 3] uint8`` RGB, screen ``[n, 3]``)."""
    rotation = euler_to_matrix(pose[:3])
    screen = model_to_screen(vertices, pose, camera)
    normals = vertex_normals(vertices, triangles) @ rotation.T.astype(np.float32)
    colours = np.clip(shade(albedo, normals, sample_light(rng)), 0.0, 1.0).astype(np.float32)
    if background is None:
        background = sample_background(rng, size)
    background = _paint_holes(background, screen[landmarks_68, :2], rng)
    rgba = render_colours(screen, triangles, size, size, colours, background=background, impl=impl)
    return np.ascontiguousarray(rgba[..., :3]), screen


__all__ = ["TestFace", "irradiance_range", "make_test_face", "paint_eyes_and_mouth", "render_photo_like", "sample_background",
           "sample_geometry", "sample_light", "sample_pose"]
